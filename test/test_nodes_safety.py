"""
Safety: bad inputs are rejected and counted, never applied; timeouts; clean shutdown.

Real-time mode, each test on its own domain. Bad messages come from the test
process with the nodes' QoS; parameters are set through the nodes'
set_parameters service (what ``ros2 param set`` calls).
"""

import json
import math
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.qos import QoSProfile
from redpar_ros.model import RobotModel
from redpar_ros.nodes.bringup import _stop
from redpar_ros.nodes.common import DRIVE_NAMES, ERROR, joint_state, reference_msg, stamp_ns
from redpar_ros.trajectory import Trajectory
from sensor_msgs.msg import JointState
from test_nodes_harness import (  # noqa: F401
    claim_domain,
    decoded,
    diagnostics_values,
    efforts,
    fastdds_teardown_failure,
    release_domain,
    ros,
    ros_env,
    stall_note,
    torque_after_kill,
    wait_for,
)
from trajectory_msgs.msg import JointTrajectory

NAN = math.nan
NODES = ('plant_simulator', 'controller', 'trajectory_publisher')


def start_running(procs, probe, command_timeout=None, start_delay=0.2):
    """
    All three nodes in real time, until the plant has applied the controller's commands.

    The controller gets feedback_timeout 0.1 s (default 0.01 s), and the plant
    ``command_timeout`` when given, so that the tests also work on a loaded
    machine; the stale and bad cases here are far beyond these. A long
    ``start_delay`` keeps the robot at rest (nothing to lose on a starved loop).
    """
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=1000))
    procs.start('plant_simulator', *([f'command_timeout:={command_timeout}']
                                     if command_timeout else []))
    procs.start('controller', 'feedback_timeout:=0.1')
    procs.start('trajectory_publisher', f'start_delay:={start_delay}')
    assert wait_for(lambda: (diagnostics_values(diag, 'plant_simulator')[0] or {}).get(
        'command', 'waiting') != 'waiting', 60), 'the loop did not start'
    assert wait_for(lambda: int((diagnostics_values(diag, 'controller')[0] or {}).get(
        'cycles', 0)) > 0, 10), 'no diagnostics from the controller'
    return diag


def rejected(diag, node, topic, pub, msg, reason, timeout=5.0):
    """Publish ``msg`` (or ``msg()``) until ``node`` reports its rejection for ``reason``."""
    def last():
        values = diagnostics_values(diag, node)[0] or {}
        return int(values.get(f'rejected {topic}', 0)), values.get('last rejection', '')
    before = last()[0]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pub.publish(msg() if callable(msg) else msg)  # keep last 1: the node's own stream
        # may overwrite one before it is taken, so it is sent until rejected
        time.sleep(0.01)
        count, text = last()
        if count > before and reason in text:
            return text
    raise AssertionError(f'{node} did not reject {reason!r} on {topic}: {last()}')


def wait_matched(pub):
    assert wait_for(lambda: pub.get_subscription_count() > 0, 10)
    time.sleep(0.2)


def test_bad_messages_and_parameters_are_rejected(ros):  # noqa: F811
    procs, probe = ros(70)
    diag = start_running(procs, probe, command_timeout=0.2, start_delay=100.0)
    clock = probe.node.get_clock()
    five = list(DRIVE_NAMES) + ['drive_5']

    # Feedback, with the plant's good states in between.
    pub = probe.publisher(JointState, '/redpar/joint_states')
    wait_matched(pub)
    q = [0.1] * 4
    home = RobotModel.default().drive_angles(Trajectory.default().initial_pose).tolist()
    now = clock.now().nanoseconds
    for msg, reason in ((joint_state(now, DRIVE_NAMES, [NAN] + q[1:], q, q),
                         "position of ['drive_1'] is not finite"),
                        (joint_state(now, DRIVE_NAMES, q[:3], q, q),
                         'position has 3 values for 4 joints'),
                        (joint_state(now, ['x_E', 'y_E', 'psi', 'z'], q, q, q),
                         "unknown joint(s) ['x_E', 'y_E', 'psi', 'z']"),
                        (joint_state(now, five, q + [0.0], q + [0.0]),
                         "unknown joint(s) ['drive_5']"),
                        (joint_state(now - 1_000_000_000, DRIVE_NAMES, q, q, q), 'stale: '),
                        (lambda: joint_state(clock.now().nanoseconds, DRIVE_NAMES,
                                             [0.1, 2.0, -1.0, 0.5], q, q),  # fit no pose
                         'drive angles [0.1, 2.0, -1.0, 0.5]'),
                        (lambda: joint_state(clock.now().nanoseconds + 10**9, DRIVE_NAMES,
                                             q, q, q), 'in the future'),
                        (lambda: joint_state(clock.now().nanoseconds, DRIVE_NAMES, home,
                                             [0.0] * 4, [1e6, 0.0, 0.0, 0.0]),  # (saturates)
                         "effort of ['drive_1'] is beyond the torque limit 20 N m")):
        print('controller:', rejected(diag, 'controller', '/redpar/joint_states', pub, msg,
                                      reason))
    assert wait_for(lambda: diagnostics_values(diag, 'plant_simulator')[0]['command'] == 'ok',
                    10), "the plant does not apply the controller's commands any more"

    # Parameters: rejected with the core's reason, nothing changes.
    for values, reason in (({'idc.kp': -1.0}, 'kp must be in'),
                           ({'strategy': 'pid'}, "unknown strategy 'pid'"),
                           ({'preload': 100.0}, 'preload must be below the torque limit 20'),
                           ({'rate_hz': 500.0}, 'read-only'),
                           ({'smc.jury': [110.0, 0.0]}, r'jury[1]'),
                           # dynamically typed (a number or three): any type reaches the node
                           ({'idc.kp': 'abc'}, "idc: kp must be a list of 3 numbers, got 'abc'"),
                           ({'idc.kp': [b'a', b'b', b'c']}, 'idc: kp must be a list of 3'),
                           ({'idc.kd': [True, False, True]}, 'idc: kd must be a list of 3')):
        result, = probe.set_parameters('controller', values)
        assert not result.successful and reason in result.reason, result.reason
        print(f'{values}: rejected, {result.reason!r}')
    got = probe.get_parameters('controller', ['idc.kp', 'strategy', 'preload', 'rate_hz'])
    assert list(got[0]) == [18000.0] * 3 and got[1:] == ['idc', 1.0, 1000.0]
    # ... and good ones are taken: a scalar sets all three gains, an array each.
    for values in ({'idc.kp': 17000.0}, {'idc.kd': [390.0, 400.0, 410.0]},
                   {'smc.P': 9.0, 'gpc.lambda': 2e-10}):
        results = probe.set_parameters('controller', values)
        assert all(r.successful for r in results), [r.reason for r in results]
    got = probe.get_parameters('controller', ['idc.kp', 'idc.kd', 'smc.P', 'gpc.lambda'])
    assert got[0] == 17000.0 and list(got[1]) == [390.0, 400.0, 410.0] and got[2:] == [9.0, 2e-10]
    result, = probe.set_parameters('plant_simulator', {'mode': 'lockstep'})
    assert not result.successful and 'read-only' in result.reason

    # References: without the trajectory publisher every one that arrives is parsed.
    assert procs.stop('trajectory_publisher', signal.SIGTERM) == 0
    traj = Trajectory.default(dt=0.001)
    pub = probe.publisher(JointTrajectory, '/redpar/reference')
    wait_matched(pub)
    for change, reason in (('nan', "positions of ['y_E'] is not finite"),
                           ('length', 'point 0: velocities has 2 values for 3 joints'),
                           ('names', "unknown joint(s) ['x', 'y']; missing joint(s)"),
                           ('unknown', "unknown joint(s) ['z_E']"),
                           ('spacing', 'point 2 has time_from_start 0.005000 s')):
        msg = reference_msg(clock.now().nanoseconds, traj.window(0, 10), 0.001)
        if change == 'nan':
            msg.points[3].positions = [0.0, NAN, 0.0]
        elif change == 'length':
            msg.points[0].velocities = [0.0, 0.0]
        elif change == 'names':
            msg.joint_names = ['x', 'y', 'psi']
        elif change == 'unknown':
            msg.joint_names = ['x_E', 'y_E', 'psi', 'z_E']
        else:
            msg.points[2].time_from_start.nanosec = 5_000_000
        print('controller:', rejected(diag, 'controller', '/redpar/reference', pub, msg, reason))

    # Commands: without the controller, the plant takes every one at its next tick.
    assert procs.stop('controller', signal.SIGTERM) == 0
    pub = probe.publisher(JointState, '/redpar/command')
    wait_matched(pub)
    for msg, reason in ((joint_state(0, DRIVE_NAMES, effort=[NAN, 0, 0, 0]),
                         "effort of ['drive_1'] is not finite"),
                        (joint_state(0, DRIVE_NAMES, effort=[0.1] * 3),
                         'effort has 3 values for 4 joints'),
                        (joint_state(0, ['a', 'b', 'c', 'd'], effort=[0.0] * 4),
                         "unknown joint(s) ['a', 'b', 'c', 'd']; missing joint(s)"),
                        (joint_state(0, five, effort=[0.0] * 5), "unknown joint(s) ['drive_5']")):
        print('plant:', rejected(diag, 'plant_simulator', '/redpar/command', pub, msg, reason))
    plant = diagnostics_values(diag, 'plant_simulator')[0]  # none was applied
    torque = json.loads(plant['applied torque [N m]'])
    assert all(math.isfinite(v) and abs(v) <= 20.0 for v in torque), torque
    assert procs.stop('plant_simulator', signal.SIGTERM) == 0
    for name in NODES:
        assert 'Traceback' not in procs.stderr(name), procs.stderr(name)


def test_stale_feedback_stops_commanding_until_it_is_fresh(ros):  # noqa: F811
    """
    Freeze the plant (SIGSTOP): ERROR, no commands; thaw it: the controller resumes.

    At rest (a long start_delay): a moving reference would have run on while
    the plant stood still, and resuming would start from a large error.
    """
    procs, probe = ros(71)
    diag = start_running(procs, probe, start_delay=100.0)
    plant = procs.procs['plant_simulator']
    commands = probe.record(JointState, '/redpar/command', raw=True)
    assert wait_for(lambda: len(commands) > 10, 20)
    cycles = int(diagnostics_values(diag, 'controller')[0]['cycles'])
    plant.send_signal(signal.SIGSTOP)
    # A state published before the freeze is answered within feedback_timeout (0.1 s
    # here) of its stamp or rejected as stale: the controller's reports stamped 0.15 s
    # after the freeze must all show the same count. (An earlier report can say
    # "feedback stale" too, from a stall before the freeze: seen in CI, cycles 2412, then
    # 2482.)
    frozen = time.time_ns() + 150_000_000

    def controller_reports():  # (cycles, level, message) of the statuses after the freeze
        return [(int(kv['cycles']), level, text) for kv, level, text in (
            diagnostics_values([m], 'controller') for m in list(diag)
            if stamp_ns(m[1].header.stamp) >= frozen) if kv is not None]
    try:
        assert wait_for(lambda: 'feedback stale' in (diagnostics_values(diag, 'controller')[2]
                                                     or ''), 5)
        assert diagnostics_values(diag, 'controller')[1] == ERROR
        # The controller's own count, not the probe's reception: the probe (one
        # executor thread in the loaded test process) may get commands that were
        # published before the freeze a few hundred ms late.
        assert wait_for(lambda: len(controller_reports()) >= 3, 5)
        reports = controller_reports()
        assert all(level == ERROR and 'feedback stale' in text for _, level, text in reports)
        assert len({c for c, _, _ in reports}) == 1, \
            f'the controller commanded without feedback: cycles {[c for c, _, _ in reports]}'
        n = len(commands)
    finally:
        plant.send_signal(signal.SIGCONT)
    assert wait_for(lambda: diagnostics_values(diag, 'controller')[1] != ERROR and int(
        diagnostics_values(diag, 'controller')[0]['cycles']) > cycles + 100, 10), \
        'the controller did not resume'
    assert wait_for(lambda: len(commands) > n, 5)
    for name in NODES:
        assert procs.stop(name, signal.SIGTERM) == 0
        assert 'Traceback' not in procs.stderr(name), procs.stderr(name)


def test_no_command_means_zero_torque_and_clean_shutdown(ros):  # noqa: F811
    procs, probe = ros(72)
    timeout = 0.05  # s; the default 0.01 works too, but not on a starved machine
    # The probe's reader before the nodes start: one created later may wait for seconds
    # to receive (the SHM start-up stall, docs/realtime.md; seen once in 40 runs here).
    states = probe.record(JointState, '/redpar/joint_states', raw=True)
    diag = start_running(procs, probe, command_timeout=timeout)

    # No command: kill the controller while it moves the robot: zero torque within the timeout.
    assert wait_for(lambda: len(states) > 50 and np.abs(decoded(states[-1:], JointState)[0][1]
                                                        .effort).max() > 0.0, 20), \
        'no torque applied before the controller is killed'
    killed, before = probe.node.get_clock().now().nanoseconds, len(states)
    procs.procs['controller'].kill()
    procs.procs['controller'].wait(5)

    def received():  # (stamp, max |effort|) of the states received after the kill
        return efforts(list(states)[before:])
    assert wait_for(lambda: any(s > killed and e == 0.0 for s, e in received()), 5), \
        'the plant kept applying torque'
    time.sleep(0.1)
    applied, zero, stall = torque_after_kill(received(), killed)
    print(f'torque last applied {applied * 1e3:.1f} ms after the controller was killed, '
          f'zero from {zero * 1e3:.1f} ms (command_timeout {timeout * 1e3:g} ms)')
    if stall_note(stall):
        print(stall_note(stall))
    assert applied < timeout + 0.030  # the timeout, plus scheduling slack on a loaded machine
    assert wait_for(lambda: 'no valid command' in (diagnostics_values(
        diag, 'plant_simulator')[2] or ''), 3)
    assert diagnostics_values(diag, 'plant_simulator')[1] == ERROR

    # SIGTERM and SIGINT: exit code 0, no traceback (the controller's SIGKILL may make
    # Fast DDS crash in the participant's teardown: Processes.stop_clean).
    procs.stop_clean('plant_simulator', signal.SIGTERM, after_peer_kill=True)
    procs.stop_clean('trajectory_publisher', signal.SIGINT, after_peer_kill=True)
    for name in ('plant_simulator', 'trajectory_publisher', 'controller'):
        assert 'Traceback' not in procs.stderr(name), procs.stderr(name)


def test_torque_after_kill_reads_the_plants_time_line():
    """torque_after_kill on made-up states: the last torque, the first zero, the stall."""
    ms, killed = 1_000_000, 10**12
    normal = [(killed - ms, 1.0), (killed + ms, 0.8), (killed + 50 * ms, 0.5),
              (killed + 51 * ms, 0.0), (killed + 52 * ms, 0.0)]
    assert np.allclose(torque_after_kill(normal, killed), (0.050, 0.051, 0.049))
    stalled = [(killed + ms, 0.8), (killed + 1002 * ms, 0.0)]  # the 1 s lock timeout
    assert np.allclose(torque_after_kill(stalled, killed), (0.001, 1.002, 1.001))
    late = [(killed + ms, 0.8), (killed + 1002 * ms, 0.3), (killed + 1003 * ms, 0.0)]
    assert torque_after_kill(late, killed)[0] == pytest.approx(1.002)  # what the tests refuse
    with pytest.raises(AssertionError, match='torque again'):
        torque_after_kill(normal + [(killed + 60 * ms, 0.1)], killed)
    assert torque_after_kill([(killed - ms, 1.0)], killed) == (0.0, None, 0.0)


#: Python's fault handler on the Fast DDS teardown crash (plant_simulator, a CI run).
TEARDOWN_CRASH = """\
[ERROR] [1797318833.274739597] [plant_simulator]: no valid command within command_timeout
Fatal Python error: Segmentation fault

Current thread 0x00007efeac496740 (most recent call first):
  File "/x/.venv/lib/python3.11/site-packages/rclpy/node.py", line 1965 in destroy_node
  File "/x/redpar_ros/nodes/common.py", line 282 in run_node
  File "/x/redpar_ros/nodes/plant_simulator.py", line 275 in main
"""

#: bounded_teardown's dump on the Fast DDS teardown livelock (the format of
#: faulthandler.dump_traceback_later; the frames of a hung plant_simulator, from py-spy).
TEARDOWN_LIVELOCK = """\
[ERROR] [1797328157.777992719] [plant_simulator]: no valid command within command_timeout
Timeout (0:00:05)!
Thread 0x00007f19b3fff6c0 (most recent call first):
  File "/usr/lib/python3.11/threading.py", line 327 in wait
Thread 0x00007f19d5dcf740 (most recent call first):
  File "/x/.venv/lib/python3.11/site-packages/rclpy/node.py", line 1965 in destroy_node
  File "/x/redpar_ros/nodes/common.py", line 360 in run_node
  File "/x/redpar_ros/nodes/plant_simulator.py", line 297 in main
"""


def test_only_the_fastdds_teardown_failures_are_accepted():
    """
    Check that stop_clean accepts the two upstream teardown failures after a peer's SIGKILL.

    The two upstream teardown failures that stop_clean accepts after a peer's SIGKILL,
    and nothing else: another exit code or signal, a failure in the loop, or one
    outside the node's shutdown.
    """
    segv = -signal.SIGSEGV
    assert fastdds_teardown_failure(segv, TEARDOWN_CRASH)
    assert not fastdds_teardown_failure(-signal.SIGABRT, TEARDOWN_CRASH)
    assert not fastdds_teardown_failure(1, TEARDOWN_CRASH)
    in_loop = TEARDOWN_CRASH.replace('node.py\", line 1965 in destroy_node',
                                     'executors.py\", line 10 in spin_once')
    assert not fastdds_teardown_failure(segv, in_loop)
    elsewhere = TEARDOWN_CRASH.replace('redpar_ros/nodes/common.py', 'test/some_test.py')
    assert not fastdds_teardown_failure(segv, elsewhere)
    assert not fastdds_teardown_failure(segv, 'Segmentation fault')

    assert fastdds_teardown_failure(1, TEARDOWN_LIVELOCK)
    assert not fastdds_teardown_failure(0, TEARDOWN_LIVELOCK)
    assert not fastdds_teardown_failure(segv, TEARDOWN_LIVELOCK)
    in_loop = TEARDOWN_LIVELOCK.replace('node.py\", line 1965 in destroy_node',
                                        'executors.py\", line 10 in spin_once')
    assert not fastdds_teardown_failure(1, in_loop)
    assert not fastdds_teardown_failure(1, TEARDOWN_LIVELOCK.replace('Timeout (0:00:05)!', ''))
    assert not fastdds_teardown_failure(1, TEARDOWN_LIVELOCK.replace(
        'redpar_ros/nodes/common.py', 'test/some_test.py'))


#: A node whose teardown never returns and holds the GIL, as the Fast DDS livelock does
#: (ctypes.PyDLL calls C without releasing the GIL).
HUNG_TEARDOWN = """
import ctypes, sys
from rclpy.node import Node
from rclpy.task import Future
from redpar_ros.nodes import common

class Hung(Node):
    def __init__(self):
        super().__init__("hung_teardown")
        self.done = Future()
        self.done.set_result(True)

    def destroy_node(self):
        ctypes.PyDLL(None).sleep(60)
        return super().destroy_node()

common.TEARDOWN_TIMEOUT = 1.0
sys.exit(common.run_node(Hung, "hung_teardown", until=lambda node: node.done, linger=0.0))
"""


def test_a_hung_teardown_ends_the_node_with_its_stacks():
    """
    Check that bounded_teardown ends a node whose teardown does not return.

    bounded_teardown: a node's teardown that does not return (the Fast DDS livelock
    after a peer's SIGKILL) ends the process with exit code 1 and every thread's stack,
    which stop_clean's recogniser reads; without it the node would hang for good.
    """
    domain = claim_domain(73)
    try:
        proc = subprocess.run([sys.executable, '-c', HUNG_TEARDOWN], env=ros_env(domain),
                              capture_output=True, text=True,
                              timeout=30)  # the sleep is 60 s: only the watchdog ends it
    finally:
        release_domain(domain)
    assert proc.returncode == 1, proc.stderr
    assert 'Timeout (0:00:01)!' in proc.stderr, proc.stderr
    assert 'in destroy_node' in proc.stderr and 'redpar_ros/nodes/common.py' in proc.stderr


@pytest.mark.parametrize('node, override, says', [
    ('controller', 'takeover_time:=-1.0', 'takeover_time out of range'),
    ('controller', 'feedback_timeout:=fast', "expecting type 'DOUBLE'"),
    ('controller', "idc.kp:=['a','b','c']", "idc: kp must be a list of 3 numbers, got ['a'"),
    ('plant_simulator', "initial_pose:=['a','b','c']", "expecting type 'DOUBLE_ARRAY'"),
    ('trajectory_publisher', 'preview:=2.5', "expecting type 'INTEGER'"),
], ids=['out-of-range', 'controller-type', 'gain-type', 'plant-type', 'trajectory-type'])
def test_a_bad_parameter_at_start_is_one_line_and_exit_1(tmp_path, node, override, says):
    """
    Check that a bad parameter at start gives one FATAL line and exit code 1.

    ``ros2 run redpar_ros NODE --ros-args -p NAME:=VALUE`` with a value of the wrong
    type or out of its range: one FATAL line naming it, exit code 1, no traceback
    (rclpy raises its ParameterException while the node declares it).
    """
    d = claim_domain(74)
    try:
        proc = subprocess.run([sys.executable, '-m', f'redpar_ros.nodes.{node}', '--ros-args',
                               '-p', override], env=ros_env(d), capture_output=True,
                              text=True, timeout=60)
    finally:
        release_domain(d)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text
    assert 'Traceback' not in text, text
    assert f'[{node}]: cannot start: ' in text and says in text, text


def _loaded(pid, library):
    """
    Return True once the process ``pid`` has mapped a matching shared library.

    True once the process ``pid`` has mapped a shared library whose path contains
    ``library`` (its import has begun).
    """
    try:
        with open(f'/proc/{pid}/maps') as fh:
            return library in fh.read()
    except OSError:
        return False


@pytest.mark.parametrize('moment,inherited', [
    ('importing', signal.SIG_DFL), ('importing', signal.SIG_IGN), ('started', signal.SIG_DFL),
    ('started', signal.SIG_IGN)], ids=['importing', 'importing-ignored', 'started',
                                       'started-ignored'])
def test_a_sigint_during_start_up_ends_the_node_quietly(tmp_path, moment, inherited):
    """
    Check that a SIGINT during start-up ends each node quietly (exit code 0, no traceback).

    SIGINT while a node is still importing (numpy mapped, rclpy still to come: before
    its main() installs its handlers), or 1.5 s after its start: exit code 0 and no
    traceback, for each node. (CI once saw a KeyboardInterrupt traceback from a node
    that ``redpar-bringup`` stopped right after starting it, its recorder having
    failed. A SIGINT in the interpreter's own first ~50 ms, before it has imported
    this package, still gets Python's default.) Also with SIGINT inherited ignored, as
    a background job of a non-interactive shell has it (kept across exec): the node
    honours SIGINT from its start, as its main() does (before, the signal was lost
    in the imports and the node ran on: a 30 s hang of this test, run so).
    """
    d = claim_domain(74)
    names = ('plant_simulator', 'controller', 'trajectory_publisher')

    def start(name):
        return subprocess.Popen([sys.executable, '-m', f'redpar_ros.nodes.{name}'],
                                env=ros_env(d), stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, inherited))
    procs = {}
    try:
        if moment == 'importing':  # one at a time, each signalled in its imports
            for name in names:
                procs[name] = proc = start(name)
                assert wait_for(lambda: _loaded(proc.pid, '_multiarray_umath'), 30, 0.001)
                proc.send_signal(signal.SIGINT)
                proc.wait(30)
        else:
            procs = {name: start(name) for name in names}
            time.sleep(1.5)
            for proc in procs.values():
                proc.send_signal(signal.SIGINT)
        for name, proc in procs.items():
            out, _ = proc.communicate(timeout=30)
            assert proc.returncode == 0, (name, out)
            assert 'Traceback' not in out and 'Exception ignored' not in out, (name, out)
    finally:
        # none left running (a failed run's node held a core through the suite)
        _stop(list(procs.values()), signal.SIGKILL)
        release_domain(d)
