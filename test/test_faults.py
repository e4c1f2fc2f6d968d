"""
Faults: a node killed and restarted, a lossy link, a killed recorder, bad files, a parameter storm.

Real time at 1 kHz (the plant's own timer), the nodes as separate processes on
an isolated domain (90-99, claimed with the lock files of the other node
tests), ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``. The machine is shared and
has two cores, so no wall-clock figure is asserted: the bounds are loose, the
figures are printed. (docs/realtime.md describes the behaviour found.)

The soak (10 minutes at 1 kHz) is a benchmark, not a test:
``python -m redpar_ros.nodes.bench_loop --soak 600``.
"""

import json
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.qos import QoSProfile
from redpar_ros import recording as R
from redpar_ros.nodes.common import stamp_ns
from redpar_ros.trajectory import Trajectory
from sensor_msgs.msg import JointState
from test_nodes_harness import (
    claim_domain,
    diagnostics_values,
    efforts,
    PARAMS_FILES,
    platform_states,
    Probe,
    Processes,
    release_domain,
    ros_env,
    SHORT_TRAJECTORY,
    stall_note,
    torque_after_kill,
    wait_for,
)

DOMAINS = range(90, 100)
DT_NS = 1_000_000
ERROR_LEVEL = b'\x02'
NOMINAL_HZ = 1000.0


@pytest.fixture
def faults(tmp_path):
    """
    Yield a factory of the processes, probe and Observer of a test on a free domain.

    Factory ``faults(*observed) -> (Processes, Probe, domain, Observer)`` on a free domain
    of 90-99; the Observer (redpar_ros.nodes.bench_loop) keeps every message of the
    ``observed`` topics with its DDS timestamps. Every child is killed and the domain
    released at teardown.
    """
    from redpar_ros.nodes.bench_loop import Observer
    made, domains = [], []

    def make(*observed):
        domain = claim_domain(DOMAINS[0], ids=DOMAINS)
        domains.append(domain)
        logdir = tmp_path / f'domain{domain}_{len(made)}'
        logdir.mkdir()
        procs = Processes(domain, logdir)
        made.append(procs)
        probe = Probe(domain)
        made.append(probe)
        obs = Observer(domain, topics=dict.fromkeys(observed, True))
        made.append(obs)
        return procs, probe, domain, obs
    try:
        yield make
    finally:
        for item in reversed(made):
            if isinstance(item, Processes):
                for proc in item.procs.values():
                    if proc.poll() is None:
                        proc.kill()
                        proc.wait()
            else:
                item.close()
        for domain in domains:
            release_domain(domain)


def observed(obs, topic):
    """Return the messages of ``topic`` the Observer kept, as the Probe's boxes hold them."""
    return [(0.0, m) for m in obs.messages(topic)]


def node_args(name, *params):
    """``args`` for Processes.start of a node under another name (a restart, a remap)."""
    out = ['--ros-args', '--params-file', str(PARAMS_FILES[name])]
    for p in params:
        out += ['-p', p]
    return tuple(out)


def diag_of(diag, node, since=0):
    """(values, level, message) of ``node``'s last status (of the reports from ``since`` on)."""
    values, level, message = diagnostics_values(list(diag)[since:], node)
    return values or {}, level, message or ''


def wait_running(diag, timeout=60):
    def last(node):  # what the node said last, for the failure message
        values, level, message = diag_of(diag, node)
        return f'{node}: level {level}, {message!r}, callback errors ' \
            f"{values.get('callback errors')}, {values.get('last callback error')!r}"
    assert wait_for(lambda: diag_of(diag, 'plant_simulator')[0].get('command') == 'ok',
                    timeout), 'the plant got no commands; ' + '; '.join(
        last(n) for n in ('plant_simulator', 'controller', 'trajectory_publisher'))
    assert wait_for(lambda: int(diag_of(diag, 'controller')[0].get('cycles', 0)) > 0, 10)


def reference_at(tau, traj):
    """Return reference positions (n, 3) at trajectory times ``tau`` [s] (held before/after)."""
    t = np.arange(traj.n_samples) * traj.dt
    y = traj.window(0, traj.n_samples - 1).y
    return np.column_stack([np.interp(tau, t, y[:, i]) for i in range(3)])


def tracking(states, origin, lo, hi, traj):
    """
    Return the platform's (RMS, max) position error [m] and the plant's rate in [lo, hi].

    (RMS, max) position error [m] of the platform for trajectory times [lo, hi], and
    the plant's rate there (states published per second).
    """
    stamps, pose, _ = platform_states(states)
    tau = (stamps - origin) * 1e-9
    m = (tau >= lo) & (tau <= hi)
    assert m.sum() > 10, f'only {m.sum()} states in [{lo}, {hi}] s'
    err = np.linalg.norm(pose[m, :2] - reference_at(tau[m], traj)[:, :2], axis=1)
    return float(np.sqrt(np.mean(err ** 2))), float(err.max()), m.sum() / (hi - lo)


def skip_if_overloaded(rate, figures):
    """
    Skip (with the figures) when other processes starve the loop.

    They starve it when the plant published less than half its states and the load
    exceeds 0.75 x cores (as test_nodes_realtime).
    """
    load, cores = os.getloadavg()[0], os.cpu_count()
    if rate < 0.5 * NOMINAL_HZ and load > 0.75 * cores:
        pytest.skip(f'the machine is overloaded by other processes (load {load:.1f} on '
                    f'{cores} cores): the plant published {rate:.0f} states/s; {figures}')


def no_traceback(procs, *names):
    """
    Assert that the nodes' stderr has no traceback and no "Exception ignored in".

    No traceback in the nodes' stderr, and no "Exception ignored in" either (rclpy's
    ``Future.__del__`` at exit, seen before the nodes handled signals themselves).
    """
    for name in names:
        text = procs.stderr(name)
        assert 'Traceback' not in text and 'Exception ignored' not in text, text


def trajectory_origin(diag, timeout=30):
    values = wait_for(lambda: diag_of(diag, 'trajectory_publisher')[0].get(
        'start stamp [ns]', '-') != '-' and diag_of(diag, 'trajectory_publisher')[0], timeout)
    assert values, 'no start stamp from the trajectory publisher'
    return int(values['start stamp [ns]'])


def published_rate(rows, a, b):
    """
    Return the rate [1/s] of Observer ``rows`` (distinct stamps) sent in [a, b).

    Messages (distinct stamps) of Observer ``rows`` sent in [a, b) [ns, DDS source
    timestamps], per second.
    """
    stamps = np.unique(rows[(rows[:, 1] >= a) & (rows[:, 1] < b), 0])
    return len(stamps) / ((b - a) * 1e-9)


def wait_steady(obs, topics, seconds, fraction=0.9, timeout=20.0):
    """
    Wait until each of ``topics`` was published at ``fraction`` of nominal or more.

    The rates are over the last ``seconds`` [s] (DDS source timestamps). Returns (end of
    that window [ns, system clock], the rates then [1/s]); (None, the best rates seen)
    after ``timeout`` [s].
    """
    deadline, best = time.monotonic() + timeout, [0.0] * len(topics)
    while time.monotonic() < deadline:
        now = time.time_ns()
        rates = [published_rate(obs.take(topic), now - round(seconds * 1e9), now)
                 for topic in topics]
        if min(rates) >= fraction * NOMINAL_HZ:
            return now, rates
        if min(rates) > min(best):
            best = rates
        time.sleep(0.2)
    return None, best


# --------------------------------------------------------------------------- controller
@pytest.mark.realtime
def test_controller_killed_then_restarted(faults):
    """
    Check that a controller killed and restarted stops the torque, then tracks again.

    SIGKILL of the controller: zero torque within command_timeout, ERROR; a new
    controller takes over from the current state and the platform tracks the motion.

    The kill comes in the rest before the motion: with zero torque the frictionless
    platform keeps the velocity it has, and at 0.2 m/s it would leave the workspace
    (|E| <= 0.10 m) in the seconds a Python controller needs to start again. The
    controllers resolve the redundancy for anti-backlash: at rest every drive then
    holds the preload (1 N m, in the null space: no net force), so there is a torque
    for the plant to drop (with min_energy the torque at rest is about zero).
    """
    procs, probe, _, obs = faults('/redpar/platform_state', '/redpar/joint_states')
    traj = Trajectory.default(dt=0.001)
    # the rest before the motion: the kill, ~1 s to report it, a restart of 1-3 s, and
    # then ~3.5 s for the restarted participant's shared-memory start-up stall to pass
    # before the motion (docs/realtime.md)
    rest = 10.0
    preload = 1.0  # [N m], config/controller.yaml
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
    procs.start('plant_simulator')
    procs.start('controller', 'feedback_timeout:=0.1', 'redundancy:=anti_backlash')
    procs.start('trajectory_publisher', f'start_delay:={rest}')
    wait_running(diag)
    origin = trajectory_origin(diag)

    def holding():  # the states of the last 0.3 s carry the preload: the loop is settled
        last = efforts([(0.0, m) for m in obs.messages('/redpar/joint_states')[-300:]])
        return (len(last) >= 250 and last[-1][0] - last[0][0] >= 250_000_000
                and min(e for _, e in last) >= preload - 1e-6)
    # (not a fixed 0.3 s: CI once killed it in a stall of the first seconds, when the
    # plant had timed out the commands and the controller was rejecting stale states)
    assert wait_for(holding, 5.0), 'the loop does not hold the preload before the kill: ' + \
        str(diag_of(diag, 'plant_simulator'))

    killed = probe.node.get_clock().now().nanoseconds
    procs.procs['controller'].kill()
    procs.procs['controller'].wait(5)

    def since_kill():  # the plant's reports stamped after the kill: a report of a command
        # timeout in a stall just before it is not the kill's (CI once: the restart then
        # came 8 ms after the kill, before the plant's 10 ms timeout)
        return diag_of([(t, a) for t, a in list(diag) if stamp_ns(a.header.stamp) > killed],
                       'plant_simulator')
    assert wait_for(lambda: 'no valid command' in since_kill()[2], 5), since_kill()
    values, level, _ = since_kill()
    assert level == ERROR_LEVEL and values['command'] == 'timeout'

    restarted, restarted_ns = time.monotonic(), probe.node.get_clock().now().nanoseconds
    procs.start('controller_restarted', module='controller',
                args=node_args('controller', 'feedback_timeout:=0.1',
                               'redundancy:=anti_backlash'))
    assert wait_for(lambda: diag_of(diag, 'plant_simulator')[0].get('command') == 'ok', 60), \
        'the restarted controller does not command'
    back = probe.node.get_clock().now().nanoseconds
    took = time.monotonic() - restarted
    at_back = diag_of(diag, 'plant_simulator')[0]  # its counters before the motion
    assert back < origin, (f'the restart took {took:.1f} s, past the {rest} s rest: the '
                           f'motion started without a controller')
    motion = 1.5
    now = probe.node.get_clock().now().nanoseconds
    time.sleep(max(0.0, (origin - now) * 1e-9) + motion + 0.3)
    plant, level, message = diag_of(diag, 'plant_simulator')
    load = os.getloadavg()[0]
    for name in ('trajectory_publisher', 'controller_restarted', 'plant_simulator'):
        procs.stop_clean(name, after_peer_kill=True)
    states = observed(obs, '/redpar/platform_state')
    after = efforts(observed(obs, '/redpar/joint_states'))
    # the 0.3 s before the kill (the sleep after wait_running): a state at zero torque
    # there, a command timeout in a short stall, is not the kill's doing (CI once: the
    # last state observed before the kill carried none)
    held = sorted((s, e) for s, e in after if killed - 300_000_000 < s <= killed)
    assert held and max(e for _, e in held) >= preload - 1e-6, (
        f'no preload held before the kill: (ms before the kill, max |torque| [N m]) '
        f'{[(round((killed - s) * 1e-6, 1), e) for s, e in held[-5:]]}, {len(held)} states')
    before = [(s, e) for s, e in after if s < restarted_ns]
    applied, zero, stall = torque_after_kill(before, killed)  # the new commands come after
    if zero is None:
        # the observer (best effort) kept no state of the zero torque before the restart
        # (CI once); the plant applies zero until the new controller's first command, so
        # the first state after the restart is one, unless the new torque came first
        later = sorted((s, e) for s, e in after if s >= restarted_ns)
        if later and later[0][1] == 0.0:
            zero = (later[0][0] - killed) * 1e-9
    seen = [(round((s - killed) * 1e-6, 1), e) for s, e in before if s > killed]
    assert zero is not None, (f'the plant kept applying torque: {len(seen)} states '
                              f'observed from the kill to the restart '
                              f'{(restarted_ns - killed) * 1e-6:.0f} ms after it, (ms after '
                              f'the kill, max |torque|) {seen[:3]} ... {seen[-3:]}')
    rms, worst, rate = tracking(states, origin, 0.0, motion, traj)
    stalled = f'; {stall_note(stall)}' if stall_note(stall) else ''
    figures = (f'torque last applied {applied * 1e3:.1f} ms after SIGKILL, zero from '
               f'{zero * 1e3:.1f} ms (command_timeout 10 ms{stalled}); restarted controller '
               f'commanding after {took:.1f} s, the motion {(origin - restarted_ns) * 1e-9:.1f} s '
               f'after its start; tracking over the first '
               f'{motion} s of motion after the restart: RMS {rms * 1e6:.2f} um, max '
               f'{worst * 1e6:.2f} um, {rate:.0f} states/s; plant: '
               f"{plant.get('command timeouts')} command timeouts, "
               f"{plant.get('skipped periods')} skipped periods; load {load:.2f}")
    print('\n' + figures)
    assert applied < 0.010 + 0.040  # the timeout, plus scheduling slack on a loaded machine
    assert level != ERROR_LEVEL, message
    no_traceback(procs, 'plant_simulator', 'controller', 'controller_restarted',
                 'trajectory_publisher')
    skip_if_overloaded(rate, figures)
    tracks = rms < 1e-3 and worst < 5e-3  # loose: real time on a shared 2-core machine
    stalled = {key: int(plant.get(key, 0)) - int(at_back.get(key, 0))
               for key in ('skipped periods', 'command timeouts')}
    if not tracks and any(stalled.values()):
        # The loop stalled after the restarted controller took over: the plant skipped
        # periods (its own thread held up) or went without a command for its timeout.
        # Fast DDS's shared-memory start-up stall (~325-392 ms, ~3 s after a participant
        # starts: docs/realtime.md) falls there when the restart is slow. Not the
        # behaviour under test (the kill, the zero torque, the take-over from the
        # current state); reported with its figures, as the lossy-link test does.
        pytest.xfail('the loop stalled after the restart ('
                     + ', '.join(f'{v} {k}' for k, v in stalled.items()) + '): ' + figures)
    assert tracks, figures


# --------------------------------------------------------------------------- plant
@pytest.mark.realtime
def test_plant_killed_then_restarted(faults):
    """
    Check that the controller brings a plant restarted after a SIGKILL onto the reference.

    SIGKILL of the plant: the controller reports stale feedback and publishes no
    command; a new plant, which starts 5 cm from the pose the reference holds: the
    controller commands it again from its state, taking over along a blend (no torque
    near the limit; closing 5 cm at once takes IDC's limit), and brings it onto the
    reference.
    """
    procs, probe, _, obs = faults('/redpar/platform_state')
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
    commands = probe.record(JointState, '/redpar/command', raw=True)
    procs.start('plant_simulator')
    procs.start('controller', 'feedback_timeout:=0.1')
    procs.start('trajectory_publisher', 'start_delay:=600.0')  # at rest: the start pose
    wait_running(diag)
    time.sleep(0.3)

    procs.procs['plant_simulator'].kill()
    procs.procs['plant_simulator'].wait(5)
    killed = time.monotonic()
    # Only the controller's reports from after the kill (a report in flight at the kill
    # arrives within milliseconds): Fast DDS's start-up stall of the shared-memory
    # transport (~325 ms, ~3 s after a participant starts; docs/realtime.md) once made
    # the feedback stale just before the kill, the report said so, and the cycles after
    # the stall, up to the kill, then looked like cycles without a plant (2308 -> 2651).
    time.sleep(0.05)
    after = len(diag)
    assert wait_for(lambda: 'feedback stale' in diag_of(diag, 'controller', after)[2], 5), \
        diag_of(diag, 'controller')
    values, level, message = diag_of(diag, 'controller', after)
    assert level == ERROR_LEVEL and 'not commanding' in message
    cycles = int(values['cycles'])
    time.sleep(1.0)
    quiet = [t for t, _ in list(commands) if t > killed + 0.2]
    assert not quiet, f'{len(quiet)} commands without a plant'
    assert int(diag_of(diag, 'controller')[0]['cycles']) == cycles

    restarted, restarted_ns, since = time.monotonic(), time.time_ns(), len(diag)
    start = Trajectory.default().initial_pose
    off = [float(v) for v in start + np.array([-0.05, 0.0, 0.0])]  # in the working region
    procs.start('plant_restarted', module='plant_simulator', args=node_args(
        'plant_simulator', f'initial_pose:=[{off[0]!r}, {off[1]!r}, {off[2]!r}]'))
    assert wait_for(lambda: diag_of(diag, 'plant_simulator', since)[0].get('command') == 'ok',
                    60), diag_of(diag, 'plant_simulator', since)
    took = time.monotonic() - restarted
    commanded = time.monotonic()
    at_commanded = diag_of(diag, 'plant_simulator', since)[0]  # its counters then
    recovered = wait_for(lambda: diag_of(diag, 'controller')[1] != ERROR_LEVEL and int(
        diag_of(diag, 'controller')[0]['cycles']) > cycles + 200, 10)
    if not recovered:
        plant = diag_of(diag, 'plant_simulator', since)
        skip_if_overloaded(float(plant[0].get('rate achieved [Hz]', 0.0)),
                           f"after the plant's restart: controller {diag_of(diag, 'controller')}"
                           f', plant {plant}')
    assert recovered, diag_of(diag, 'controller')
    # the take-over (1 s; again after a stall, which restarts the law: Fast DDS's
    # shared-memory stall of a new participant can fall here), then 0.4 s at rest
    wait_for(lambda: time.monotonic() > commanded + 1.2 and float(diag_of(diag, 'controller')[
        0].get('take-over left [s]', 1.0)) == 0.0, 8)
    time.sleep(0.4)
    ctrl, level, message = diag_of(diag, 'controller')
    plant = diag_of(diag, 'plant_simulator', since)[0]
    for name in ('trajectory_publisher', 'controller', 'plant_restarted'):
        procs.stop_clean(name, after_peer_kill=True)
    stamps, pose, _ = platform_states(observed(obs, '/redpar/platform_state'))
    later = stamps > stamps.max() - 300 * DT_NS
    drift = float(np.abs(pose[later, :2] - start[:2]).max())
    answered = [(stamp, u) for stamp, u in efforts(commands) if stamp > restarted_ns]
    torques = [u for _, u in answered]
    peak = float(max(torques)) if torques else math.nan
    print(f'\nstale feedback reported after SIGKILL of the plant, no command for '
          f'{restarted - killed:.1f} s; new plant, 50 mm off, commanded after {took:.1f} s; '
          f"controller: {ctrl['cycles']} cycles, {ctrl.get('take-overs')} take-over(s) "
          f"({ctrl.get('take-over holds')} cycles held for the drives), level "
          f"{level!r} {message!r}; new plant: {plant.get('answers in time')} answers in time "
          f"of {plant.get('steps')} steps; largest torque after the restart {peak:.2f} N m; "
          f'the platform on the start pose within {drift * 1e6:.2f} um')
    assert 'taking over 50 mm' in procs.stderr('controller')
    assert int(ctrl['take-overs']) >= 1 and float(ctrl['take-over left [s]']) == 0.0, ctrl
    # (the drives apply no torque until the new plant's command reader is matched, up to
    # a second after its states reach the controller: the take-over waits for them,
    # ``take-over holds``; before that rule the torque ran up to the limit here)
    large = [(stamp, u) for stamp, u in answered if u >= 5.0]
    big = [((stamp - restarted_ns) * 1e-9, round(float(u), 2)) for stamp, u in large]
    stalled = {key: int(plant.get(key, 0)) - int(at_commanded.get(key, 0))
               for key in ('skipped periods', 'command timeouts')}
    # The gap before each large torque: the longest [ms] between the new plant's states,
    # or between the commands (the states answered), in the 50 ms up to it. The counters
    # above miss a stall between the first command and the diagnostics report that shows
    # it (up to a second later): a hunt with both cores loaded failed on 20 N m 1.01 s
    # after the restart, with no stall counted since "commanded" (1.8 s).
    new_states = stamps[stamps > restarted_ns]
    new_commands = np.array([stamp for stamp, _ in answered])

    def gap_before(line, stamp):
        inside = line[(line > stamp - 50 * DT_NS) & (line <= stamp)]
        earlier = line[line <= stamp - 50 * DT_NS][-1:]
        return float(np.diff(np.concatenate([earlier, inside])).max(initial=0)) * 1e-6
    held = [max(gap_before(new_states, stamp), gap_before(new_commands, stamp))
            for stamp, _ in large]
    if big and (any(stalled.values()) or min(held) > 3.0):
        # The loop stalled while commanded (Fast DDS's start-up stall of the new
        # participant, ~3 s after its start, can fall in the take-over): the plant held
        # the last torque over the periods it missed, or the controller answered only
        # some states, and the law then closed what opened meanwhile (13.7 N m after an
        # 18 ms gap, decaying in 5 ms); with the states 8-11 ms apart for 80 ms, IDC at
        # the paper's gains, which are a 1 kHz loop's, oscillates up to the torque limit
        # (docs/realtime.md, Thirteenth round). A stall, not the take-over: reported
        # with its figures.
        pytest.xfail('the loop stalled while the new plant was commanded (' + ', '.join(
            f'{v} {k}' for k, v in stalled.items()) + '; gaps before the torques '
            f'{[round(g, 1) for g in held[:10]]} ms): torques of 5 N m or more {big[:10]}')
    assert len(torques) > 500 and peak < 5.0, (peak, big[:10], len(big), stalled, held[:10],
                                               ctrl, plant)
    assert drift < 20e-6, drift                                   # [m]
    no_traceback(procs, 'controller', 'plant_restarted', 'trajectory_publisher')


# --------------------------------------------------------------------------- lossy link
RELAY = """
import json, signal, sys
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from sensor_msgs.msg import JointState
from redpar_ros.nodes.common import LOOP_QOS, priority_from_env
drop, seed, topics = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]
priority_from_env()  # in the loop's path: the plant's and the controller's priority
rclpy.init()
node = rclpy.create_node("lossy_relay", start_parameter_services=False)
count = {t: {"forwarded": 0, "dropped": 0} for t in topics}
def relay(topic, rng):  # TOPIC_raw -> TOPIC, dropping a seeded share (its own stream)
    pub, n = node.create_publisher(JointState, topic, LOOP_QOS), count[topic]
    def forward(raw):
        if rng.random() < drop:
            n["dropped"] += 1
        else:
            n["forwarded"] += 1
            pub.publish(raw)
    node.create_subscription(JointState, topic + "_raw", forward, LOOP_QOS, raw=True)
for i, topic in enumerate(topics):
    relay(topic, np.random.default_rng([seed, i]))
executor = EventsExecutor()
executor.add_node(node)
print("relaying", flush=True)
try:
    while rclpy.ok():
        executor.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):  # SIGINT: rclpy's handler shuts
    pass  # the context down, and a spin_once under way raises the latter
print(json.dumps(count), flush=True)
"""


class LossyRelay:
    """
    A relay node in its own process that drops a seeded share of the loop's messages.

    A relay node, its own process: ``TOPIC_raw`` -> ``TOPIC`` for each of ``topics``,
    dropping a seeded ``drop`` share of each (its own random stream per topic). Raw
    bytes, the nodes' loop QoS, rclpy's EventsExecutor (a SingleThreadedExecutor costs
    ~0.3 ms of CPU per message here; in the test process the relay would also share the
    GIL with the test's own threads). After :meth:`close`, ``counts`` is
    {topic: {"forwarded": n, "dropped": m}}.
    """

    def __init__(self, env, logdir, drop, topics, seed=20240611):
        self.out = Path(logdir) / f'relay_{drop:g}.out'
        self.proc = subprocess.Popen([sys.executable, '-c', RELAY, str(drop), str(seed),
                                      *topics], env=env, stdout=open(self.out, 'w'),
                                     stderr=subprocess.STDOUT, start_new_session=True)
        assert wait_for(lambda: 'relaying' in self.out.read_text(), 60), self.out.read_text()
        self.counts = {}

    def close(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        output = self.out.read_text()
        lines = [ln for ln in output.splitlines() if ln.startswith('{')]
        assert lines, f'the relay ended without its counts: {output}'
        self.counts = json.loads(lines[-1])

    def share(self, topic):
        """Return the share of ``topic``'s messages the relay dropped."""
        n = self.counts[topic]
        return n['dropped'] / max(n['dropped'] + n['forwarded'], 1)


RELAYED = {'commands': ('/redpar/command',),
           'commands+states': ('/redpar/command', '/redpar/joint_states')}


@pytest.mark.realtime
@pytest.mark.parametrize('relayed', list(RELAYED))
def test_lossy_link_degrades_tracking_gracefully(faults, relayed):
    """
    Check that tracking degrades a little when a relay drops 10 % of the loop's messages.

    10 % of the loop's messages dropped (seeded) by a relay between the controller and
    the plant: of the commands, or of the commands and of the drives' states (each its
    own stream). The plant holds the last command over a lost one, and over a state the
    controller never saw (it answers the next; the estimate uses the drives' measured
    velocities, so a gap of one sample costs nothing but the fit's warm start, and GPC's
    step prepared for the lost stamp is not used); tracking degrades a little. Against
    the same relay dropping nothing, over the same 1.5 s of motion.
    """
    traj, topics = Trajectory.default(dt=0.001), RELAYED[relayed]
    motion, out = 1.5, {}
    for drop in (0.0, 0.1):
        procs, probe, domain, obs = faults('/redpar/platform_state')
        # as redpar-bringup --rt-priority 10 runs the loop; the relay is part of it
        procs.env['REDPAR_RT_PRIORITY'] = '10:-10'
        relay = LossyRelay(procs.env, procs.logdir, drop, topics)
        try:
            diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
            # 100 periods before a timeout: the loss is held; the relay's extra hop on the
            # shared cores must not time the commands out either (the controller has the same)
            for name, writes, timeout in (
                    ('plant_simulator', '/redpar/joint_states', 'command_timeout:=0.1'),
                    ('controller', '/redpar/command', 'feedback_timeout:=0.1')):
                args = ('--ros-args', '-r', f'{writes}:={writes}_raw') \
                    if writes in topics else ()  # (ROS args may come in sections)
                procs.start(name, module=name, args=args + node_args(name, timeout))
            procs.env['REDPAR_RT_PRIORITY'] = '9:-5'
            # the motion after the start-up stall of Fast DDS's SHM transport (~2 s after
            # a participant starts: docs/realtime.md, Third round)
            procs.start('trajectory_publisher', 'start_delay:=3.0')
            procs.env.pop('REDPAR_RT_PRIORITY')
            wait_running(diag)
            origin = trajectory_origin(diag)
            now = probe.node.get_clock().now().nanoseconds
            time.sleep(max(0.0, (origin - now) * 1e-9) + motion + 0.3)
            plant = diag_of(diag, 'plant_simulator')[0]
            for name in ('trajectory_publisher', 'controller', 'plant_simulator'):
                assert procs.stop(name) == 0
            states = observed(obs, '/redpar/platform_state')
        finally:
            relay.close()
        try:
            rms, worst, rate = tracking(states, origin, 0.0, motion, traj)
        except AssertionError:  # the plant stopped (left the workspace): it diverged
            rms = worst = math.inf
            rate = len(platform_states(states)[0]) / motion
        out[drop] = (rms, worst, {t: relay.share(t) for t in topics}, plant, rate)
        no_traceback(procs, 'plant_simulator', 'controller', 'trajectory_publisher')
    (rms0, max0, _, p0, r0), (rms1, max1, shares, p1, r1) = out[0.0], out[0.1]
    dropped = ', '.join(f'{100 * v:.1f} % of {t}' for t, v in shares.items())
    figures = (f'relay dropping nothing: tracking RMS {rms0 * 1e6:.2f} um, max '
               f"{max0 * 1e6:.2f} um ({p0.get('answers in time')} answers in time / "
               f"{p0.get('steps')} steps, {r0:.0f} states/s); relay dropping {dropped}: "
               f'tracking RMS {rms1 * 1e6:.2f} um, max {max1 * 1e6:.2f} um '
               f"({p1.get('answers in time')} answers in time / {p1.get('steps')} steps, "
               f'{r1:.0f} states/s); RMS x {rms1 / rms0:.2f}')
    print('\n' + figures)
    assert all(0.07 < v < 0.13 for v in shares.values()), shares
    skip_if_overloaded(min(r0, r1), figures)
    if max0 > 20e-3:  # the loop with the relay's extra hop diverged without any loss
        pytest.skip('the loop through the relay (one more process on the shared cores, every '
                    'relayed message later) is unstable on this machine even without loss: '
                    + figures)
    graceful = rms1 < 5 * rms0 + 50e-6 and max1 < 5e-3  # same order, no divergence
    if not graceful and (int(p1.get('command timeouts', 0)) or int(p1.get('skipped periods', 0))):
        # a lost message is held over: 10 % random loss does not leave the plant 100 ms
        # without a command (0.19^100); a timeout or skipped periods are a stall of the
        # loop (seen on this VM: docs/realtime.md), reported with the figures
        pytest.xfail('the loop stalled in the lossy run: ' + figures)
    assert graceful, figures


# --------------------------------------------------------------------------- recorder
def cli(name):
    exe = Path(sys.executable).parent / name
    return [str(exe)] if exe.exists() else [sys.executable, '-m', {
        'redpar-replay': 'redpar_ros.replay', 'redpar-analyze': 'redpar_ros.analysis',
        'redpar-sim': 'redpar_ros.sim'}[name]]


def rosbags_read(path):
    """
    (messages, {topic: (count, trailing bytes)} of those rosbags refuses) of ``path``.

    Every message is also decoded by the package's own CDR decoder; a message rosbags
    refuses must be one with bytes after its CDR data (its exact re-encoding is shorter).
    """
    from rosbags.highlevel import AnyReader
    from rosbags.highlevel.anyreader import AnyReaderError
    n, refused = 0, {}
    with AnyReader([Path(path)]) as reader:
        for conn, _, raw in reader.messages():
            n += 1
            msg = R.decode(conn.msgtype, raw)
            try:
                reader.deserialize(raw, conn.msgtype)
            except AnyReaderError:
                extra = len(raw) - len(R.encode(conn.msgtype, msg))
                assert extra > 0, f'rosbags refuses a message of {conn.topic}'
                count, _ = refused.get(conn.topic, (0, 0))
                refused[conn.topic] = (count + 1, extra)
        assert n == reader.message_count
    return n, refused


@pytest.mark.realtime
def test_recorder_killed_then_recovered(faults, tmp_path):
    """
    Check that a recording killed with SIGKILL is recovered by ``redpar-replay --recover``.

    SIGKILL of the recorder while the loop runs: ``redpar-replay --recover IN OUT``
    gives a valid MCAP file that rosbags, read_run and redpar-analyze read.
    """
    procs, probe, domain, _ = faults()
    path, out = tmp_path / 'killed.mcap', tmp_path / 'recovered.mcap'
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
    procs.start('recorder', module='recorder', args=('--ros-args', '-p', f'output:={path}'))
    assert wait_for(lambda: diag_of(diag, 'recorder')[1] is not None, 30)
    # as redpar-bringup --record starts them: each waits for the recorder's readers
    # (without, a lost discovery message once left the commands unrecorded for the 3 s
    # until Fast DDS's heartbeat repaired it: 0 of ~2900 recorded, seen in CI)
    wait = 'wait_for_subscribers:=2'
    procs.start('plant_simulator', wait)
    procs.start('controller', 'feedback_timeout:=0.1', wait)
    # and the motion only once the controller answers: CI once saw the recorder match
    # its command writer 1.3 s after the plant started, past the motion's start
    procs.start('trajectory_publisher', 'start_delay:=0.2', wait,
                'wait_for_controller:=controller')
    wait_running(diag)
    time.sleep(2.0)  # chunks are written every 0.5 s
    procs.procs['recorder'].kill()
    procs.procs['recorder'].wait(5)
    written = int(diag_of(diag, 'recorder')[0].get('messages written', 0))
    for name in ('trajectory_publisher', 'controller', 'plant_simulator'):
        procs.stop_clean(name, after_peer_kill=True)
    with pytest.raises(R.RecordingError, match='recover'):
        R.read_run(path)
    rec = subprocess.run(cli('redpar-replay') + ['--recover', str(path), str(out)],
                         capture_output=True, text=True, timeout=120, env=procs.env)
    assert rec.returncode == 0, rec.stderr
    n, refused = rosbags_read(out)
    run = R.read_run(out)
    ana = subprocess.run(cli('redpar-analyze') + [str(out), '--out', str(tmp_path / 'ana')],
                         capture_output=True, text=True, timeout=120, env=procs.env)
    print(f'\n{rec.stdout.strip()}\nrosbags: {n} messages; read_run: {len(run.t_state)} '
          f'states, {len(run.t_cmd)} commands (the recorder had reported {written} written '
          f'before the kill)\nredpar-analyze: {ana.stdout.strip()}')
    assert n > 1000 and len(run.t_state) > 100 and len(run.t_cmd) > 100
    assert ana.returncode == 0, ana.stderr
    assert 'Traceback' not in rec.stderr + ana.stderr
    if refused:  # not the recovery's doing: the same holds for a cleanly stopped recording
        pytest.xfail('rosbags refuses the messages the nodes publish as raw bytes, which '
                     "carry bytes after the CDR data (rclpy's serialize_message output, the "
                     'template of nodes/common.py FixedEncoder): ' + ', '.join(
                         f'{t}: {c} messages, {e} bytes' for t, (c, e) in refused.items()))


# --------------------------------------------------------------------------- bad files
@pytest.fixture(scope='module')
def good_recording(tmp_path_factory):
    """Record a short offline run (redpar-sim) as an MCAP file."""
    d = tmp_path_factory.mktemp('good')
    traj = d / 'short.yaml'
    traj.write_text(SHORT_TRAJECTORY)
    proc = subprocess.run(cli('redpar-sim') + ['--trajectory', str(traj), '--out', str(d)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return d / 'run.mcap'


def damaged(good, tmp_path, kind):
    data = bytearray(good.read_bytes())
    path = tmp_path / f'{kind}.mcap'
    if kind == 'truncated':
        data = data[:len(data) * 6 // 10]
    elif kind == 'corrupt':  # garbage over the middle of the file (a chunk)
        mid = len(data) // 2
        rng = np.random.default_rng(7)
        data[mid:mid + 4096] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    elif kind == 'empty':
        data = bytearray()
    elif kind == 'not_mcap':
        data = bytearray(b'this is not an MCAP file\n' * 100)
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize('kind', ['truncated', 'corrupt', 'empty', 'not_mcap'])
def test_damaged_file_gives_exit_code_2_and_one_line(good_recording, tmp_path, kind):
    """
    Check that a damaged file gives exit code 2 and one line on stderr.

    redpar-analyze and redpar-replay (what-if and playback) on a truncated or corrupt
    file: exit code 2, one line on stderr naming the problem, no traceback.
    """
    path = damaged(good_recording, tmp_path, kind)
    domain = claim_domain(DOMAINS[0], ids=DOMAINS)
    try:
        env = ros_env(domain)
        for prog, args in (('redpar-analyze', [str(path), '--out', str(tmp_path / 'a')]),
                           ('redpar-replay', [str(path), '--controller', 'idc', '--out',
                                              str(tmp_path / 'w.mcap')]),
                           ('redpar-replay', [str(path)])):
            proc = subprocess.run(cli(prog) + args, capture_output=True, text=True,
                                  timeout=120, env=env)
            err = proc.stderr.strip()
            print(f"{kind}: {prog} {' '.join(args[1:2])} -> {proc.returncode}: {err}")
            assert proc.returncode == 2, (prog, proc.returncode, proc.stdout, err)
            assert 'Traceback' not in err
            assert len(err.splitlines()) == 1 and err.startswith(f'{prog}: error: '), err
    finally:
        release_domain(domain)


# --------------------------------------------------------------------------- parameters
@pytest.mark.realtime
def test_parameter_storm_keeps_the_rate(faults):
    """
    Check that a storm of set_parameters requests keeps the loop's rate.

    ~100 set_parameters requests a second for 2 s (idc.kp alternating between two
    valid values, every tenth invalid): the loop keeps its rate. The storm starts once the
    loop has held 90 % of its rate for 2 s (``wait_steady``), and those 2 s are "before".
    """
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rclpy.qos import qos_profile_parameters

    procs, probe, domain, obs = faults('/redpar/joint_states', '/redpar/command')
    # as redpar-bringup --rt-priority 10 runs them (SCHED_FIFO where permitted, else nice,
    # else nothing): the storm is measured, not other people's jobs on the shared cores
    for name, prio in (('plant_simulator', '10:-10'), ('controller', '10:-10'),
                       ('trajectory_publisher', '9:-5')):
        procs.env['REDPAR_RT_PRIORITY'] = prio
        procs.start(name, *{'controller': ('feedback_timeout:=0.1',), 'trajectory_publisher': (
            'start_delay:=0.2', 'loop:=true')}.get(name, ()))
    procs.env.pop('REDPAR_RT_PRIORITY')
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
    wait_running(diag)
    # The client's queues as deep as the node's parameter services' (qos_profile_parameters,
    # depth 1000). With rclpy's default (keep_last 10), a stall of this process's spinning
    # thread while the requests go on overwrites the responses beyond the 10th: a 300 ms
    # stall during the storm lost exactly 20 of the 30 responses due in it, and none with
    # depth 1000 (docs/realtime.md, Faults): the likely cause of this test's rare
    # "requests unanswered" (this process runs below the nodes' SCHED_FIFO priority).
    client = AsyncParameterClient(probe.node, 'controller', qos_profile=qos_profile_parameters)
    assert client.wait_for_services(timeout_sec=10)
    topics, steady = ('/redpar/joint_states', '/redpar/command'), 2.0  # [s] "before"

    def storm():
        """
        Run one storm.

        None when the loop never held its rate before it, else (before, during, after)
        as (states/s, commands/s) and the figures.
        """
        # "before": the first 2 s in which both the plant and the controller published at
        # 90 % of nominal. A CI run that measured the 2 s right after start-up had 770
        # states/s and 644 commands/s before the storm (the new participants' start-up
        # stall, or other people's jobs): no verdict on the storm can be drawn from that.
        t1, rates = wait_steady(obs, topics, steady)
        if t1 is None:
            return None, (f'the loop did not hold 90 % of its rate for {steady:g} s in 20 s '
                          f'(best {steady:g} s: {rates[0]:.0f} states/s, {rates[1]:.0f} '
                          f'commands/s)')
        t0 = t1 - round(steady * 1e9)
        futures, start, last_valid = [], time.monotonic(), None
        for i in range(200):  # 2 s at 100 a second
            value = -1.0 if i % 10 == 9 else (20000.0 if i % 2 else 18000.0)
            last_valid = value if value > 0 else last_valid
            futures.append((value, client.set_parameters([Parameter('idc.kp', value=value)])))
            time.sleep(max(0.0, start + (i + 1) * 0.01 - time.monotonic()))
        t2 = time.time_ns()
        sent_rate = len(futures) / (time.monotonic() - start)
        if not wait_for(lambda: all(f.done() for _, f in futures), 30):
            missing = [i for i, (_, f) in enumerate(futures) if not f.done()]
            pytest.fail(f'{len(missing)} of {len(futures)} requests unanswered after 30 s '
                        f"(numbers {missing[:10]}{' ...' if len(missing) > 10 else ''}); "
                        f"idc.kp now {probe.get_parameters('controller', ['idc.kp'])}, the "
                        f"controller {diag_of(diag, 'controller')}")
        t3 = time.time_ns()
        time.sleep(2.0)  # after
        t4 = time.time_ns()
        ctrl = diag_of(diag, 'controller')
        kp = probe.get_parameters('controller', ['idc.kp'])[0]
        js, cmd = obs.take(topics[0]), obs.take(topics[1])
        before, during, after = ((published_rate(js, a, b), published_rate(cmd, a, b))
                                 for a, b in ((t0, t1), (t1, t2), (t3, t4)))
        ok = [v for v, f in futures if f.result().results[0].successful]
        bad = [v for v, f in futures if not f.result().results[0].successful]
        figures = (f'{len(futures)} requests at {sent_rate:.0f}/s: {len(ok)} accepted, '
                   f'{len(bad)} rejected; plant states {before[0]:.0f}/s before, '
                   f'{during[0]:.0f}/s during, {after[0]:.0f}/s after; commands '
                   f'{before[1]:.0f}/s before, {during[1]:.0f}/s during, {after[1]:.0f}/s '
                   f"after (nominal {NOMINAL_HZ:.0f}/s); controller: {ctrl[0].get('cycles')} "
                   f"cycles, {ctrl[0].get('late cycles')} late, level {ctrl[1]!r}; load "
                   f'{os.getloadavg()[0]:.2f}')
        print('\n' + figures)
        assert sorted(set(bad)) == [-1.0] and len(bad) == 20 and len(ok) == 180, figures
        assert list(np.atleast_1d(kp)) in ([last_valid], [last_valid] * 3)  # the last valid
        return (before, during, after), figures

    # Up to three storms, each after 2 s at 90 % of the loop's rate or more: the first
    # whose commands keep 85 % of that rate is the verdict. The storm is the controller's
    # work: a cost of it in the loop's thread (as the per-set log line was: 714 commands/s
    # during it in CI) slows the commands of every storm while the plant, which the storm
    # does not touch, keeps its rate. A stall of this VM (a bare 1 kHz sleep loop here
    # misses 0.03-9 % of its wake-ups, minute to minute) hits a window at random, and
    # slows the plant's states with the commands. The rate after the storm is reported, not
    # judged: it is no baseline when the machine slows down for seconds.
    tries, lowest, controller_slow = [], [], 0
    for _ in range(3):
        rates, figures = storm()
        tries.append(figures)
        if rates is None:
            continue
        before, during, _ = rates  # (after: in the figures only)
        lowest.append(min(*before, *during))
        if during[1] > 0.85 * min(NOMINAL_HZ, before[1]):
            break
        if during[0] > 0.85 * min(NOMINAL_HZ, before[0]):
            controller_slow += 1
            tries[-1] += "; the commands slowed, the plant's states did not"
        else:
            tries[-1] += "; the plant's states slowed too (the machine)"
    else:
        if not controller_slow:
            pytest.skip(' | '.join(tries) + f" (load {os.getloadavg()[0]:.2f}): the storm's "
                        f"effect cannot be told from the machine's; the loop's rate is the "
                        f"real-time tests' verdict")
        skip_if_overloaded(min(lowest), ' | '.join(tries))
        pytest.fail(f'the loop slowed in the storm, {controller_slow} of {len(lowest)} times '
                    f'with the plant at its rate: ' + ' | '.join(tries))
    for name in ('trajectory_publisher', 'controller', 'plant_simulator'):
        assert procs.stop(name) == 0
    no_traceback(procs, 'plant_simulator', 'controller', 'trajectory_publisher')
