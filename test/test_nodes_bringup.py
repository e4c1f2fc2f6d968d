"""
redpar-bringup: separate processes or one composed process, lockstep and real time.

Exit code 0, no traceback, signals forwarded (the nodes run in their own
sessions, so only bringup sees the terminal's Ctrl-C and passes it on).
"""

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from redpar_ros.nodes.bringup import _stop
from redpar_ros.nodes.common import stamp_ns
from redpar_ros.sim import run, SimConfig
from sensor_msgs.msg import JointState
from test_nodes_harness import (
    claim_domain,
    decoded,
    platform_states,
    Probe,
    recorder_counts,
    release_domain,
    ros_env,
    wait_for,
)
from trajectory_msgs.msg import JointTrajectory


@pytest.fixture
def domain():
    d = claim_domain(75)
    try:
        yield d
    finally:
        release_domain(d)


_STARTED = []  # every bringup a test started, stopped after it (a failed test's too)


@pytest.fixture(autouse=True)
def _stop_what_the_test_started():
    """
    Stop every bringup the test started, after it: SIGTERM, then SIGKILL.

    A test that fails before its bringup has ended (a real-time run goes on until a
    signal) would leave the nodes running at 1 kHz through the rest of the suite:
    SIGTERM (bringup stops its nodes), then SIGKILL.
    """
    yield
    _stop(_STARTED, signal.SIGTERM, timeout=20.0)  # (bringup's own: signal, wait, SIGKILL)
    _STARTED.clear()


def bringup(domain, tmp_path, *args):
    err = open(tmp_path / 'bringup.err', 'w')
    proc = subprocess.Popen([sys.executable, '-m', 'redpar_ros.nodes.bringup', *args],
                            env=ros_env(domain), stdout=err, stderr=subprocess.STDOUT)
    _STARTED.append(proc)
    return proc


def finish(proc, tmp_path, timeout=90.0):
    try:
        code = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise
    text = (tmp_path / 'bringup.err').read_text()
    assert 'Traceback' not in text, text
    return code, text


@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_lockstep_run_ends_cleanly_and_equals_the_offline_loop(domain, tmp_path, composed):
    probe = Probe(domain)
    try:
        states = probe.record(JointState, '/redpar/platform_state', raw=True)
        drives = probe.record(JointState, '/redpar/joint_states', raw=True)
        # the plant waits for the controller and this probe (a lockstep second takes
        # about a second of wall time, less than discovery may)
        proc = bringup(domain, tmp_path, '--mode', 'lockstep', '--strategy', 'smc',
                       '--duration', '3.0', '--wait-for-subscribers', '2',
                       *(['--composed'] if composed else []))
        code, text = finish(proc, tmp_path)
        time.sleep(0.3)
    finally:
        probe.close()
    assert code == 0, text
    stamps, pose, _ = platform_states(states)
    # From (nearly) step 0: the plant waited for the probe's /redpar/joint_states reader
    # to the end; the last may be in flight. Nearly: the plant counts the probe's reader
    # once its participant has discovered it, and a best-effort reader drops what comes
    # before its own side has matched the writer (first stamp 3 ms once in CI; its
    # platform_state reader 2 ms once). The probe reads best effort in the test's own
    # thread: it may lose a few percent when the lockstep loop outruns it (2839 of 3001
    # once; in CI once the last 32, up to 2968 ms); the lockstep loop itself loses
    # nothing (it retries), and the plant says where it ended. That a recording has step
    # 0 is test_recorder_node's (a reliable reader).
    first = min(stamp_ns(m.header.stamp) for _, m in decoded(drives, JointState))
    assert first <= 10_000_000, first
    assert 'duration reached after 3000 steps' in text, text
    assert len(stamps) > 2700 and stamps[0] <= 10_000_000 and stamps[-1] >= 2_900_000_000
    k = stamps // 1_000_000
    assert np.abs(pose - run(SimConfig(strategy='smc')).pose[k]).max() <= 1e-9


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_realtime_run_stops_on_a_signal(domain, tmp_path, sig):
    probe = Probe(domain)
    try:
        states = probe.record(JointState, '/redpar/joint_states', raw=True)
        # every node up (a node still importing when the signal comes dies of it, -15)
        refs = probe.record(JointTrajectory, '/redpar/reference', raw=True)
        cmds = probe.record(JointState, '/redpar/command', raw=True)
        proc = bringup(domain, tmp_path, '--strategy', 'idc')
        assert wait_for(lambda: len(states) > 100 and refs and cmds, 60), 'the nodes did not run'
        proc.send_signal(sig)
        code, text = finish(proc, tmp_path, timeout=30)
    finally:
        probe.close()
    assert code == 0, text


def test_record_writes_a_recording(domain, tmp_path):
    pytest.importorskip('redpar_ros.nodes.recorder')
    out = tmp_path / 'run.mcap'
    proc = bringup(domain, tmp_path, '--mode', 'lockstep', '--duration', '0.2',
                   '--record', str(out))
    code, text = finish(proc, tmp_path)
    assert code == 0, text
    assert out.is_file() and out.stat().st_size > 1000


@pytest.mark.realtime
@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_real_time_recording_has_the_whole_run(domain, tmp_path, composed):
    """
    Check that --record in real time records the whole run, from step 0.

    --record in real time: the plant's step 0 and the trajectory's time line wait for
    the recorder's readers (wait_for_subscribers, ReadersGate), so the recording has
    every state from step 0 to the last (without the wait, each of 7 runs here missed
    some: 2713-5998 of 6000 states recorded; the recorder matched the nodes 0.5-3.5 s
    late), the reference from its first message and the commands from the first.
    """
    pytest.importorskip('redpar_ros.nodes.recorder')
    from diagnostic_msgs.msg import DiagnosticArray
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from redpar_ros.nodes.recorder import leading_stamp_ns
    out = tmp_path / 'run.mcap'
    proc = bringup(domain, tmp_path, '--strategy', 'idc', '--duration', '3',
                   '--record', str(out), *(['--composed'] if composed else []))
    code, text = finish(proc, tmp_path)
    assert code == 0, text
    assert 'matched: starting' in text, text
    stamps, plant, traj, cycles = {}, {}, {}, []
    with open(out, 'rb') as f:
        for _, channel, msg in make_reader(f).iter_messages():
            if channel.topic == '/diagnostics':
                arr = deserialize_message(msg.data, DiagnosticArray)
                for st in arr.status:
                    values = {kv.key: kv.value for kv in st.values}
                    if st.name.endswith('plant_simulator'):
                        plant = values
                    elif st.name.endswith('trajectory_publisher'):
                        traj = values
                    elif st.name.endswith('controller') and 'cycles' in values:
                        cycles.append((stamp_ns(arr.header.stamp), int(values['cycles'])))
            elif channel.topic.startswith('/redpar/'):
                stamps.setdefault(channel.topic, []).append(leading_stamp_ns(msg.data))
    states = np.array(sorted(stamps['/redpar/joint_states']))
    commands = np.array(sorted(stamps['/redpar/command']))
    refs = np.array(sorted(stamps['/redpar/reference']))
    origin = int(plant['start stamp [ns]'])  # of step 0, the plant's own
    written, dropped, _ = recorder_counts(text)
    figures = (f'{len(states)} states from {(states[0] - origin) * 1e-6:.1f} to '
               f'{(states[-1] - origin) * 1e-6:.1f} ms, recorder: {written} messages '
               f'written, {dropped} dropped; '
               f'{len(commands)} commands from '
               f'{(commands[0] - states[0]) * 1e-6:.1f} ms, {len(refs)} references from '
               f'{(refs[0] - states[0]) * 1e-6:.1f} ms; waited for readers '
               f"{plant['waited for readers [s]']} s")
    print('\n' + figures)
    # from step 0 (nothing missing at the start) to the end of the run
    assert 'duration reached after 3000 steps' in text, text
    assert states[0] == origin and states[-1] >= origin + 2_990_000_000, figures
    # and on the way: the recorder's own count of the gaps in each writer's sequence
    # numbers (a period the plant skipped, seen in CI, publishes no state: not a loss)
    assert dropped <= 0.01 * written, figures
    assert float(plant['waited for readers [s]']) > 0.0, figures
    # every command answers a recorded state, once, and the commands are there from
    # the controller's first: each of the cycles its last report counts (one command
    # each) answered a state stamped before that report, so the recording has (nearly)
    # as many commands stamped up to it. Not at most as many: a state due before the
    # report but answered after it is stamped before it too (CI: 2456 against 2455)
    assert set(commands.tolist()) <= set(states.tolist()), figures
    assert len(np.unique(commands)) == len(commands), figures
    at, count = cycles[-1]
    recorded = int((commands <= at).sum())
    assert count > 500 and recorded >= 0.97 * count, (recorded, count, figures)
    # the reference from its first message, and the motion (sample 0) only start_delay
    # (1 s) after the controller's first answer (wait_for_controller)
    assert refs[0] == int(traj['first stamp [ns]']), figures
    assert int(traj['start stamp [ns]']) - commands[0] >= 0.9e9, (
        f"the motion started {(int(traj['start stamp [ns]']) - commands[0]) * 1e-6:.0f} ms "
        f'after the first command recorded; ' + figures)


@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_a_recorder_that_cannot_record_stops_the_run(domain, tmp_path, composed):
    """
    Check that a recorder that cannot record stops the run: both exit 1, saying why.

    --record to a file that cannot be made: the recorder says why and exits 1 (no
    traceback); the nodes, which wait for its subscriptions, would wait for ever, so
    bringup stops them and exits 1, saying so.
    """
    pytest.importorskip('redpar_ros.nodes.recorder')
    blocker = tmp_path / 'file'
    blocker.write_text('')  # a file where the recording's folder should be
    proc = bringup(domain, tmp_path, '--strategy', 'idc', '--duration', '3',
                   '--record', str(blocker / 'run.mcap'), *(['--composed'] if composed else []))
    code, text = finish(proc, tmp_path, timeout=60)
    assert code == 1, text
    assert 'recorder: cannot record:' in text, text
    assert 'the recorder exited with 1 before the run ended: stopping' in text, text
    assert 'duration reached' not in text, text


def test_trajectory_publisher_parameters(tmp_path):
    """
    Check the trajectory publisher's parameters.

    preview and loop change while it runs; the range is enforced; start_delay read-only.
    """
    from test_nodes_harness import decoded, Processes
    from trajectory_msgs.msg import JointTrajectory
    d = claim_domain(76)
    procs, probe = Processes(d, tmp_path), Probe(d)
    try:
        refs = probe.record(JointTrajectory, '/redpar/reference', raw=True)
        procs.start('trajectory_publisher')  # config: preview 10, publish_every 5
        assert wait_for(lambda: len(refs) > 10, 30)
        # the current sample, the preview, 4 more up to the next message, 2 to spare
        assert len(decoded(refs[-1:], JointTrajectory)[0][1].points) == 11 + 4 + 2
        n, t0 = len(refs), time.monotonic()
        time.sleep(1.0)
        rate = (len(refs) - n) / (time.monotonic() - t0)
        assert 50 < rate < 260, rate  # every 5th period of 1 ms: 200 a second
        result, = probe.set_parameters('trajectory_publisher', {'preview': 15})
        assert result.successful
        n = len(refs)
        assert wait_for(lambda: len(refs) > n + 10, 10)
        assert len(decoded(refs[-1:], JointTrajectory)[0][1].points) == 16 + 4 + 2
        for values, reason in (({'preview': -1}, 'out of range'),
                               ({'start_delay': 0.0}, 'read-only'),
                               ({'publish_every': 1}, 'read-only')):
            result, = probe.set_parameters('trajectory_publisher', values)
            assert not result.successful and reason in result.reason, result.reason
        assert procs.stop('trajectory_publisher') == 0
        assert 'Traceback' not in procs.stderr('trajectory_publisher')
    finally:
        procs.stop_all()
        probe.close()
        release_domain(d)


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_nodes_stop_on_a_signal_at_any_moment_without_a_message(tmp_path, sig):
    """
    Check that the nodes stop on SIGINT or SIGTERM at any moment, without a message.

    SIGINT/SIGTERM at random moments of the 1 kHz loop: exit 0, nothing on stderr
    but the nodes' logs (no traceback, no "Exception ignored in ... Future.__del__":
    rclpy's own signal handler raised KeyboardInterrupt inside a half-built Task).
    """
    from test_nodes_harness import Processes
    d = claim_domain(77)
    rng = np.random.default_rng(0)
    names = ('plant_simulator', 'controller', 'trajectory_publisher')
    try:
        for attempt in range(2):
            procs = Processes(d, tmp_path / f'{attempt}')
            (tmp_path / f'{attempt}').mkdir()
            try:
                for name in names:
                    procs.start(name, 'publish_every:=1') if name == 'trajectory_publisher' \
                        else procs.start(name)
                time.sleep(4.0)  # running: the plant waits for commands, or is commanded
                for name in names:
                    time.sleep(float(rng.uniform(0.0, 0.05)))
                    assert procs.stop(name, sig=sig, timeout=15.0) == 0, procs.stderr(name)
                for name in names:
                    err = procs.stderr(name)
                    assert 'Traceback' not in err and 'Exception ignored' not in err, err
            finally:
                procs.stop_all()
    finally:
        release_domain(d)


def test_priorities_of_the_nodes():
    from redpar_ros.nodes import bringup
    args = bringup.build_parser().parse_args(['--rt-priority', '20'])
    assert bringup.priorities(args) == {'plant_simulator': '20:-10', 'controller': '20:-10',
                                        'trajectory_publisher': '19:-5'}
    assert bringup.node_env('controller', args)['REDPAR_RT_PRIORITY'] == '20:-10'
    assert 'REDPAR_RT_PRIORITY' not in bringup.node_env('recorder', args)
    plain = bringup.build_parser().parse_args([])
    assert bringup.priorities(plain) == {}
    assert 'REDPAR_RT_PRIORITY' not in bringup.node_env('plant_simulator', plain)


def test_the_recorder_runs_ahead_of_the_nodes_in_lockstep_only(tmp_path):
    """
    Check that the recorder runs ahead of the nodes in lockstep only.

    Lockstep: the recorder's process starts with nice -5 (where permitted: a lockstep
    loop takes both cores, and a stalled recorder loses messages); real time: the normal
    policy, below the loop.
    """
    from redpar_ros.nodes import bringup
    expected = bringup.RECORDER_NICE if os.geteuid() == 0 else os.nice(0)
    for mode, nice in (('lockstep', expected), ('realtime', os.nice(0))):
        args = bringup.build_parser().parse_args(
            ['--mode', mode, '--record', str(tmp_path / f'{mode}.mcap')])
        proc = bringup._recorder(args)
        try:
            with open(f'/proc/{proc.pid}/stat') as f:
                got = int(f.read().rsplit(')', 1)[1].split()[16])  # field 19: nice
        finally:
            proc.kill()
            proc.wait()
        assert got == nice, (mode, got)


def test_composed_real_time_publishes_asynchronously_unless_told_otherwise():
    """
    Check that composed real time publishes asynchronously unless told otherwise.

    Only composed, real time, with in-process delivery: there the loop does not wait
    for DDS. A mode the user set is kept; the loop writers then queue 16 samples.
    """
    from redpar_ros.nodes import bringup, common
    from redpar_ros.nodes.bringup import build_parser, publication_mode
    from redpar_ros.nodes.common import ASYNC_WRITER_DEPTH, loop_publisher_qos
    # bringup names the variable itself (it imports no rclpy at the top)
    assert bringup.PUBLICATION_MODE_ENV == common.PUBLICATION_MODE_ENV
    assert bringup.PRIORITY_ENV == common.PRIORITY_ENV

    def mode(*argv, **env):
        return publication_mode(build_parser().parse_args(argv), environ=env)
    assert mode('--composed') == 'ASYNCHRONOUS'
    assert mode('--composed', '--rt-priority', '10', '--record', 'x.mcap') == 'ASYNCHRONOUS'
    assert mode() is None                                   # separate: over DDS, synchronous
    assert mode('--composed', '--mode', 'lockstep') is None  # the lockstep loop is DDS's
    assert mode('--composed', '--no-intra-process') is None
    assert mode('--composed', RMW_FASTRTPS_PUBLICATION_MODE='SYNCHRONOUS') is None
    sync, queued = loop_publisher_qos({}), loop_publisher_qos(
        {'RMW_FASTRTPS_PUBLICATION_MODE': 'ASYNCHRONOUS'})
    assert (sync.depth, queued.depth) == (1, ASYNC_WRITER_DEPTH)
    assert (queued.reliability, queued.durability, queued.deadline) == (
        sync.reliability, sync.durability, sync.deadline)


BURST_WRITER = """
import sys, time
import rclpy
from sensor_msgs.msg import JointState
from redpar_ros.nodes.common import loop_publisher
bursts, size = int(sys.argv[1]), int(sys.argv[2])
rclpy.init()
node = rclpy.create_node("burst_writer", start_parameter_services=False)
pub = loop_publisher(node, JointState, "/redpar/burst")
end = time.monotonic() + 30.0
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.01)
time.sleep(1.0)  # the reader's side of the match too
for b in range(bursts):
    for i in range(size):  # back to back, as the loop's topics leave one cycle
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = b, i
        pub.publish(msg)
    time.sleep(0.02)
time.sleep(0.5)
print("sent", bursts * size, flush=True)
"""


@pytest.mark.parametrize('mode', ['ASYNCHRONOUS', 'SYNCHRONOUS'])
def test_asynchronous_loop_writers_queue_a_burst(domain, mode):
    """
    Check that a loop writer under asynchronous publication delivers whole bursts.

    A loop writer under rmw_fastrtps's asynchronous publication (composed real
    time's mode) keeps what it has not sent yet: bursts of 8 samples written back to
    back all arrive. With a writer history of 1 a sample still queued was replaced by
    the next (a composed run's recorder lost 12 of ~31 000 messages in 10 s).
    """
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    bursts, size = 50, 8
    probe = Probe(domain)
    try:
        box = probe.record(JointState, '/redpar/burst', QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT))
        env = dict(ros_env(domain), RMW_FASTRTPS_PUBLICATION_MODE=mode)
        out = subprocess.run([sys.executable, '-c', BURST_WRITER, str(bursts), str(size)],
                             env=env, capture_output=True, text=True, timeout=120)
        assert out.returncode == 0 and 'sent' in out.stdout, out.stderr
        time.sleep(0.3)
        got = {(m.header.stamp.sec, m.header.stamp.nanosec) for _, m in list(box)}
    finally:
        probe.close()
    lost = bursts * size - len(got)
    print(f'\n{mode}: {len(got)} of {bursts * size} received, {lost} lost')
    assert lost <= 0.01 * bursts * size


def test_set_priority_falls_back_to_nice_then_nothing():
    """
    Check that set_priority falls back to nice, then to nothing.

    In a child process (not this one): SCHED_FIFO where permitted, else nice, else
    nothing, and the text says which.
    """
    code = ('import os, sys; from redpar_ros.nodes.common import set_priority; '
            'r = set_priority(int(sys.argv[1]), -3); '
            'pol = os.sched_getscheduler(0); nice = os.getpriority(os.PRIO_PROCESS, 0); '
            'print(r, pol == os.SCHED_FIFO, nice)')
    out = subprocess.run([sys.executable, '-c', code, '5'], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    text, fifo, nice = out.stdout.rsplit(None, 2)
    if text.startswith('SCHED_FIFO'):
        assert text == 'SCHED_FIFO 5' and fifo == 'True'
    elif text.startswith('nice'):
        assert text == 'nice -3' and nice == '-3'
    else:
        assert text.startswith('none (') and fifo == 'False'
    out = subprocess.run([sys.executable, '-c', code, '0'], capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.startswith('none False')


def unseen_answers(answered, fed, period_ns=1_000_000):
    """
    Return the command stamps (ns) that answer no state the observer received.

    Each is checked to lie in a gap of more than 1.5 periods between received states
    (a state the observer lost): an answer to a stamp that was never published fails.
    """
    got = np.array(sorted(fed), dtype=np.int64)
    unseen = sorted(set(answered) - fed)
    for s in unseen:
        k = int(np.searchsorted(got, s))
        assert 0 < k < len(got), f'answer {s} outside the states received'
        assert got[k] - got[k - 1] > 1.5 * period_ns, (
            f'answer {s} names no state published: the states received around it are '
            f'{got[k - 1]} and {got[k]}, one period apart')
    return unseen


def test_unseen_answers_are_the_states_the_observer_lost():
    fed = {0, 1_000_000, 2_000_000, 4_000_000, 5_000_000}  # 3 ms lost
    assert unseen_answers([1_000_000, 3_000_000, 4_000_000], fed) == [3_000_000]
    with pytest.raises(AssertionError, match='names no state published'):
        unseen_answers([1_500_000], fed)
    with pytest.raises(AssertionError, match='outside'):
        unseen_answers([9_000_000], fed)


@pytest.mark.realtime
def test_composed_real_time_delivers_in_process_and_tracks(domain, tmp_path):
    """
    Check that --composed in real time delivers in-process and the motion tracks.

    --composed in real time: states and commands go in-process (and still over DDS,
    published asynchronously); the plant installs the step it prepared when the answer
    came; the motion tracks.
    """
    from redpar_ros.nodes.bench_loop import Observer
    from redpar_ros.sim import run, SimConfig
    params = tmp_path / 'start.yaml'  # the motion after start-up (test_nodes_realtime.py)
    params.write_text('trajectory_publisher:\n  ros__parameters:\n    start_delay: 3.0\n')
    obs = Observer(domain, topics={'/redpar/platform_state': True,
                                   '/redpar/joint_states': False, '/redpar/command': False})
    try:
        # the plant's step 0 waits for 2 readers: this test's observer and the recorder
        # (bringup's 1, composed, would be the observer's alone)
        proc = bringup(domain, tmp_path, '--composed', '--strategy', 'idc', '--duration', '6',
                       '--params-file', str(params), '--rt-priority', '10',
                       '--record', str(tmp_path / 'run.mcap'), '--wait-for-subscribers', '2')
        code, text = finish(proc, tmp_path)
        time.sleep(0.3)
        plant = obs.diagnostics('plant_simulator')[3]
        origin = int(obs.diagnostics('trajectory_publisher')[3]['start stamp [ns]'])
        states = [(0.0, m) for m in obs.messages('/redpar/platform_state')]
        fed = set(obs.take('/redpar/joint_states')[:, 0].tolist())
        answered = obs.take('/redpar/command')[:, 0].tolist()
    finally:
        obs.close()
    assert code == 0, text
    assert 'states and commands delivered in-process, DDS publication asynchronous' in text
    written, dropped, _ = recorder_counts(text)
    steps, prepared = int(plant['steps']), int(plant['prepared steps'])
    figures = (f"{steps} steps, {prepared} prepared, {plant['answers in time']} answers in "
               f"time, {plant['skipped periods']} skipped periods, {plant['command timeouts']} "
               f'command timeouts; {len(answered)} of {len(fed)} states answered; recorder: '
               f'{written} messages written, {dropped} dropped')
    stalled = int(plant['skipped periods']) or int(plant['command timeouts'])
    # every command published answers a state published (its stamp); the observer reads
    # best effort, so a state it lost (seen once in CI, in a run whose recorder dropped
    # 710) may be answered: such a stamp must lie in a gap of the states it did receive
    assert len(fed) > 3000 and answered, figures
    unseen = unseen_answers(answered, fed)
    assert len(unseen) <= 0.01 * len(answered), f'{len(unseen)} unseen; {figures}'
    # The controller answers once it has a reference, and the trajectory publisher
    # waits for the recorder's reference reader itself (up to ~3 s under load, a lost
    # discovery message repaired at Fast DDS's heartbeat): the states are counted from
    # the first answer on.
    first = min(answered)
    since = {s for s in fed if s >= first}
    figures += (f'; first answer {(first - min(fed)) * 1e-6:.0f} ms after the first state, '
                f'{len(answered)} of the {len(since)} states since')
    print('\n' + figures)
    assert len(since) > 2500, figures
    # a stalled minute of this VM (seen in CI: 1849 of 5790 answered, after 392 skipped
    # periods); a controller that answers hardly anything fails all the same
    if 0.2 * len(since) < len(answered) <= 0.8 * len(since) and stalled:
        pytest.xfail(f'the loop stalled: {figures}')
    assert len(answered) > 0.8 * len(since), figures  # nearly all are answered
    # (the recorder's figures are printed, not asserted: the plant's wait may have
    # counted this test's observer instead of the recorder, and Fast DDS's start-up
    # stall can hit the recorder's participant and cost it ~380 periods of every topic,
    # seen once; the whole recording is test_real_time_recording_has_the_whole_run, the
    # asynchronous writers' queue test_asynchronous_loop_writers_queue_a_burst)
    assert prepared > 0.5 * len(since), figures
    stamps, pose, _ = platform_states(states)
    tau = (stamps - origin) * 1e-9
    m = (tau >= 0.0) & (tau <= 1.5)
    lockstep = run(SimConfig(strategy='idc'))
    ls = np.column_stack([np.interp(tau[m], lockstep.t, lockstep.pose[:, i]) for i in range(2)])
    rms = float(np.sqrt(np.mean(np.sum((pose[m, :2] - ls) ** 2, axis=1))))
    print(f'{m.sum()} states in the motion, RMS against lockstep {rms * 1e6:.3f} um')
    assert m.sum() > 750
    if rms >= 50e-6 and stalled:
        pytest.xfail(f'the loop stalled: RMS against lockstep {rms * 1e6:.1f} um; {figures}')
    assert rms < 50e-6


#: [s] The composed process stopped (SIGSTOP) this long, at these times after the
#: motion's start (both in an arc at 0.2 m/s, 0.95 and 1.2 m/s^2 of acceleration).
PROCESS_STALL, STALLS_AT = 0.05, (1.2, 2.0)


@pytest.mark.realtime
def test_a_stalled_composed_process_recovers_within_half_a_second(domain, tmp_path):
    """
    Check that a stalled composed process is back within 50 um of the reference in 0.5 s.

    The composed process (plant, controller, trajectory publisher) stopped for 50 ms
    twice in the motion, as a stall of the machine stops it: its plant catches up every
    period owed when it runs again (the drives held the last command until
    command_timeout, then no torque: the robot coasted), its controller finds the
    feedback stale and takes over from the state it finds, each error blended out within
    its acceleration budget. The robot is never more than 5 mm off the reference and is
    within 50 um of it 0.5 s after each stall. (Before the fifteenth round the plant
    froze the robot for all but 10 of the periods owed, and the take-over's blend of the
    velocity error carried it 10-20 mm away, then took the whole second back.)
    """
    from redpar_ros.nodes.bench_loop import Observer
    from redpar_ros.trajectory import Trajectory
    params = tmp_path / 'start.yaml'
    params.write_text('trajectory_publisher:\n  ros__parameters:\n    start_delay: 3.0\n')
    obs = Observer(domain, topics={'/redpar/platform_state': True,
                                   '/redpar/joint_states': False})
    try:
        # (the plant's step 0 waits for 2 readers of its states: the observer, the recorder)
        proc = bringup(domain, tmp_path, '--composed', '--strategy', 'idc', '--duration', '8',
                       '--params-file', str(params), '--rt-priority', '10',
                       '--record', str(tmp_path / 'run.mcap'), '--wait-for-subscribers', '2')

        def origin():
            d = obs.diagnostics('trajectory_publisher')
            running = d is not None and d[3].get('state') == 'running'
            return int(d[3]['start stamp [ns]']) if running else None
        assert wait_for(lambda: origin() is not None, 30), obs.diagnostics('trajectory_publisher')
        start = origin() * 1e-9                       # [s] on the system clock (real time)
        stalls = []
        for at in STALLS_AT:
            time.sleep(max(start + at - time.time(), 0.0))
            stalls.append(time.time())
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(PROCESS_STALL)
            os.kill(proc.pid, signal.SIGCONT)
        code, text = finish(proc, tmp_path)
        time.sleep(0.3)
        ctrl = obs.diagnostics('controller')[3]
        states = [(0.0, m) for m in obs.messages('/redpar/platform_state')]
    finally:
        obs.close()
    assert code == 0, text
    stamps, pose, _ = platform_states(states)
    tau = stamps * 1e-9 - start
    traj = Trajectory.default(dt=1e-3)
    ref = np.column_stack([np.interp(tau, traj.times, traj.positions[:, i]) for i in range(2)])
    err = np.linalg.norm(pose[:, :2] - ref, axis=1)
    gaps = np.flatnonzero(np.diff(tau) > 0.02)           # the states' gaps over 20 ms
    # each stop's gap: the gap nearest to it, within 0.1 s (a stall of the machine's own
    # next to it is not counted as ours: CI once, a gap at 1.139 s beside the stop at 1.2)
    ours = []
    for s in stalls:
        near = [g for g in gaps if abs(tau[g] - (s - start)) < 0.1]
        if near:
            ours.append(min(near, key=lambda g, s=s: abs(tau[g] - (s - start))))
    figures = (f'{len(tau)} states, {tau.min():.3f} to {tau.max():.3f} s; '
               f'state gaps over 20 ms at {np.round(tau[gaps], 3).tolist()} s of the motion '
               f'(stalls at {[round(s - start, 3) for s in stalls]}); controller: '
               f"{ctrl.get('take-overs')} take-overs, {ctrl.get('gap fallbacks')} gap "
               f"fallbacks, longest feedback gap {ctrl.get('longest feedback gap [ms]')} ms")
    after = []
    for g in ours:
        window = (tau > tau[g]) & (tau <= tau[g] + 0.5)
        settled = (tau > tau[g] + 0.5) & (tau <= tau[g] + 0.6)
        after.append((float(err[window].max()),
                      float(err[settled].max()) if settled.any() else np.inf))
    figures += '; per stall (max, 0.5-0.6 s after) [um]: ' + ', '.join(
        f'({a * 1e6:.0f}, {b * 1e6:.1f})' for a, b in after)
    print('\n' + figures)
    assert len(ours) == len(STALLS_AT), figures
    if len(gaps) > len(ours) and any(b >= 50e-6 for _, b in after):
        pytest.xfail(f'the machine stalled the loop too: {figures}')
    for worst, settled in after:
        assert worst < 5e-3 and settled < 50e-6, figures
    assert int(ctrl['take-overs']) >= 1, figures  # (a stall off the reference: stale, taken over)


@pytest.mark.parametrize('argv,match', [
    (['--rt-priority', '500'], r'argument --rt-priority: expected a SCHED_FIFO priority 2-99 '
                               r'\(or 0: normal scheduling\), got 500'),
    (['--rt-priority', '1'], r'argument --rt-priority: .* got 1'),
    (['--rt-priority', 'high'], r"argument --rt-priority: expected an integer, got 'high'"),
    (['--params-file', 'missing.yaml'], r'argument --params-file: missing\.yaml: no such file'),
], ids=['priority-500', 'priority-1', 'priority-text', 'params-missing'])
def test_bad_options_are_refused_before_anything_starts(capsys, argv, match):
    from redpar_ros.nodes import bringup
    with pytest.raises(SystemExit) as exc:
        bringup.build_parser().parse_args(argv)
    assert exc.value.code == 2
    assert re.search(match, capsys.readouterr().err)
    assert bringup.build_parser().parse_args(['--rt-priority', '99']).rt_priority == 99


def test_an_existing_recording_is_refused_before_anything_starts(capsys, tmp_path, monkeypatch):
    """--record onto an existing file: one usage line, exit 2, no node started, file kept."""
    from redpar_ros.nodes import bringup
    old = tmp_path / 'run.mcap'
    old.write_bytes(b'precious')
    started = []
    monkeypatch.setattr(bringup, 'run_processes', lambda args: started.append(args) or 0)
    with pytest.raises(SystemExit) as exc:
        bringup.main(['--record', str(old), '--duration', '1'])
    assert exc.value.code == 2 and not started
    assert re.search(r'--record .*run\.mcap: the file exists .*--overwrite',
                     capsys.readouterr().err)
    assert old.read_bytes() == b'precious'
    assert bringup.main(['--record', str(old), '--overwrite']) == 0 and started
    commands = []
    monkeypatch.setattr(bringup.subprocess, 'Popen', lambda cmd, **kw: commands.append(cmd))
    bringup._recorder(started[0])  # the recorder is told to replace the file
    assert commands and commands[0][-2:] == ['-p', 'overwrite:=true']


@pytest.mark.parametrize('composed', [False, True], ids=['processes', 'composed'])
def test_a_malformed_params_file_is_one_fatal_line_per_node(domain, tmp_path, composed):
    """Check that a file rcl refuses is one line per node, no traceback, exit code 1."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text('garbage: [\n')
    proc = bringup(domain, tmp_path, '--mode', 'lockstep', '--duration', '0.1',
                   '--params-file', str(bad), *(['--composed'] if composed else []))
    code, text = finish(proc, tmp_path, timeout=60)   # (no 'Traceback' in it)
    assert code == 1, text
    why = rf"Couldn't parse params file: '--params-file {re.escape(str(bad))}'"
    if composed:
        assert re.search(rf'redpar-bringup: cannot start: .*{why}', text), text
    else:  # (the first node to fail ends the run: the others may be stopped before init)
        failed = re.findall(rf'\[FATAL\] \[[\d.]+\] \[(\w+)\]: cannot start: .*{why}', text)
        assert failed, text
        for name in failed:
            assert f'redpar-bringup: {name} exited with 1' in text, text
    assert ', at /' not in text, text               # (rcl's source locations dropped)


def test_a_node_with_a_missing_params_file_says_so_in_one_line(domain, tmp_path):
    missing = tmp_path / 'missing.yaml'
    out = subprocess.run([sys.executable, '-m', 'redpar_ros.nodes.trajectory_publisher',
                          '--ros-args', '--params-file', str(missing)], env=ros_env(domain),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1, out.stderr
    assert 'Traceback' not in out.stderr, out.stderr
    fatal = [line for line in out.stderr.splitlines() if '[FATAL]' in line]
    assert len(fatal) == 1, out.stderr
    assert re.search(rf"\[trajectory_publisher\]: cannot start: .*Couldn't parse params file: "
                     rf"'--params-file {re.escape(str(missing))}'\. Error: Error opening YAML "
                     rf'file$', fatal[0]), fatal
