"""
Tests of the ``recorder`` node (redpar_ros/nodes/recorder.py).

The recorder runs as a subprocess in its own DDS domain; this process publishes
the package's topics (synthetic messages, 1 kHz, stamps k ms) once the recorder
has subscribed, then stops it with SIGINT, SIGTERM or SIGKILL. The files are
checked with rosbags (every message decodes), ``pymcap-cli doctor`` (no error)
and against what was published (nothing lost on a clean stop); a killed
recording is recovered with ``redpar-replay --recover``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest
from redpar_ros import recording as R
from redpar_ros.domains import claim_domain, DIE_WITH_PARENT
from redpar_ros.simrecord import OFFERED_QOS

rclpy = pytest.importorskip('rclpy')

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402, I100
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from test_nodes_harness import rclpy_context, recorder_counts  # noqa: E402
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint  # noqa: E402

MS = 1_000_000
N_PERIODS = 800  # ~1 s at 1 kHz
PACKAGE_TOPICS = (R.TOPIC_CLOCK, R.TOPIC_REFERENCE, R.TOPIC_JOINT_STATES,
                  R.TOPIC_PLATFORM_STATE, R.TOPIC_COMMAND)
LATCHED = '/redpar/test_latched'


DOMAIN_ID = claim_domain(87, ids=range(80, 90))  # held for the life of this process


def ros_env():
    return dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID),
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                AMENT_PREFIX_PATH=os.environ.get('AMENT_PREFIX_PATH', sys.prefix))


@pytest.fixture(scope='module')
def ros():
    with rclpy_context(DOMAIN_ID) as ctx:
        yield ctx


def loop_publisher(node, msg_type, topic):
    """
    Create a publisher of ``topic`` with the QoS the nodes offer on a loop topic.

    What the nodes offer on a loop topic (nodes/common.py): best effort, keep last 1,
    volatile, 0.1 s deadline. (test_lockstep_* checks the nodes' own offers.)
    """
    from rclpy.duration import Duration

    return node.create_publisher(msg_type, topic, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT, deadline=Duration(seconds=0.1)))


CLOCK_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)  # the lockstep plant's


class Synthetic:
    """Publishers of the package topics, with the QoS the nodes offer."""

    def __init__(self, ctx, name):
        self.node = node = rclpy.create_node(name, context=ctx)
        self.sent = 0
        try:
            self.pubs = {
                R.TOPIC_CLOCK: node.create_publisher(Clock, R.TOPIC_CLOCK, CLOCK_QOS),
                R.TOPIC_REFERENCE: loop_publisher(node, JointTrajectory, R.TOPIC_REFERENCE),
                R.TOPIC_JOINT_STATES: loop_publisher(node, JointState, R.TOPIC_JOINT_STATES),
                R.TOPIC_PLATFORM_STATE: loop_publisher(node, JointState,
                                                       R.TOPIC_PLATFORM_STATE),
                R.TOPIC_COMMAND: loop_publisher(node, JointState, R.TOPIC_COMMAND),
            }
        except BaseException:
            node.destroy_node()
            raise

    def wait_matched(self, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() for p in self.pubs.values()):
                return
            time.sleep(0.05)
        raise AssertionError('the recorder did not subscribe to every topic')

    def publish(self, k):
        stamp = rclpy.time.Time(nanoseconds=k * MS).to_msg()
        self.pubs[R.TOPIC_CLOCK].publish(Clock(clock=stamp))
        ref = JointTrajectory(joint_names=list(R.COORDINATE_NAMES), points=[
            JointTrajectoryPoint(positions=[0.001 * k, 0.0, 0.0], velocities=[1.0, 0.0, 0.0],
                                 accelerations=[0.0, 0.0, 0.0])])
        ref.header.stamp = stamp
        self.pubs[R.TOPIC_REFERENCE].publish(ref)
        for topic, names in ((R.TOPIC_JOINT_STATES, R.DRIVE_NAMES),
                             (R.TOPIC_PLATFORM_STATE, R.COORDINATE_NAMES)):
            msg = JointState(name=list(names), position=[float(k)] * len(names),
                             velocity=[0.5] * len(names))
            msg.header.stamp = stamp
            self.pubs[topic].publish(msg)
        cmd = JointState(name=list(R.DRIVE_NAMES), effort=[0.1 * k] * 4)
        cmd.header.stamp = stamp
        self.pubs[R.TOPIC_COMMAND].publish(cmd)

    def run(self, n, period=0.001):
        start = time.monotonic()
        for k in range(n):
            self.publish(k)
            self.sent = k + 1  # (read by a thread: how far the run is)
            delay = start + (k + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def close(self):
        self.node.destroy_node()


class NodeProcess:
    """
    A node as a subprocess (``python -m MODULE --ros-args -p ...``).

    Its log lines are collected by a thread.
    """

    def __init__(self, module, *params):
        args = DIE_WITH_PARENT + ['-m', module, '--ros-args']
        for p in params:
            args += ['-p', p]
        self.proc = subprocess.Popen(args, env=ros_env(), stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self.lines = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    @property
    def output(self):
        return ''.join(self.lines)

    def wait_for(self, texts, timeout=30.0):
        """Until every one of ``texts`` is in the log."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(t in self.output for t in texts):
                return
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f'no {texts} in the log:\n{self.output}')

    def wait_matched(self, topics, timeout=30.0):
        """
        Wait until the recorder's subscriptions have matched the publishers of ``topics``.

        The publisher side matching first is not enough: DDS discovery is two-way.
        """
        self.wait_for([f'{t}: 1 publisher(s) matched' for t in topics], timeout)

    def wait(self, timeout=60):
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f'the node did not stop:\n{self.output}') from None
        self.reader.join(timeout=10)
        return self.proc.returncode, self.output

    def stop(self, sig, timeout=30):
        self.proc.send_signal(sig)
        return self.wait(timeout)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def Recorder(path, *params):
    """Start the recorder node writing ``path``, chunks every 0.2 s."""
    return NodeProcess('redpar_ros.nodes.recorder', f'output:={path}', 'flush_interval:=0.2',
                       *params)


def cli(name):
    exe = Path(sys.executable).parent / name
    return str(exe) if exe.exists() else shutil.which(name)


def doctor_errors(path):
    exe = cli('pymcap-cli')
    if exe is None:
        pytest.skip('pymcap-cli not installed')
    proc = subprocess.run([exe, 'doctor', str(path), '--format', 'jsonl'],
                          capture_output=True, text=True, timeout=120)
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith('{')]
    return proc.returncode, [x for x in lines if x.get('severity') == 'error']


def rosbags_messages(path):
    """
    Return (topic, log time, decoded message) of every message, by rosbags.

    Read by rosbags, which refuses data longer than the CDR encoding of the message.
    """
    from rosbags.highlevel import AnyReader
    from rosbags.highlevel.anyreader import AnyReaderError

    out, bad = [], {}
    with AnyReader([Path(path)]) as reader:
        for conn, t, raw in reader.messages():
            try:
                out.append((conn.topic, t, reader.deserialize(raw, conn.msgtype)))
            except AnyReaderError as exc:
                exact = len(R.encode(conn.msgtype, R.decode(conn.msgtype, raw)))
                entry = bad.setdefault(conn.topic, [0, len(raw) - exact, str(exc)])
                entry[0] += 1
        assert not bad, 'rosbags cannot decode ' + '; '.join(
            f'{n} messages of {topic} ({extra} bytes after the CDR data, e.g. slack of '
            f'serialize_message published raw: {err})'
            for topic, (n, extra, err) in sorted(bad.items()))
        assert len(out) == reader.message_count
    return out


def periods_of(by_topic, topic):
    """Return the periods (stamp / 1 ms) of ``topic``'s recorded messages, in file order."""
    return [stamp_of(topic, m) // MS for m in by_topic.get(topic, [])]


TAIL = 50  # periods: the last 50 ms before the stop, which the stop itself must not lose


def check_losses(by_topic, out, n=N_PERIODS):
    """
    Check that each package topic is in order, once each, with its last ``TAIL`` periods.

    Each package topic in order, once each, with its last ``TAIL`` periods (the stop
    loses nothing); any other message missing was lost on the way, and the recorder
    reported it (its count per topic is the gaps after its first message: no loss
    counted twice). Returns the missing periods per topic.
    """
    _, _, reported = recorder_counts(out)
    missing = {}
    for topic in PACKAGE_TOPICS:
        got = periods_of(by_topic, topic)
        assert got == sorted(set(got)) and got, topic  # in order, once each
        missing[topic] = sorted(set(range(n)) - set(got))
        assert not set(missing[topic]) & set(range(n - TAIL, n)), (topic, missing[topic][-5:])
        after_first = [k for k in missing[topic] if k > got[0]]
        assert len(after_first) == reported.get(topic, 0), (topic, len(after_first), out)
    return {t: m for t, m in missing.items() if m}


def stamp_of(topic, msg):
    from redpar_ros.nodes.common import stamp_ns
    return stamp_ns(msg.clock if topic == R.TOPIC_CLOCK else msg.header.stamp)


@pytest.mark.realtime
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_clean_stop_loses_nothing(ros, tmp_path, sig):
    path = tmp_path / 'run.mcap'
    # a latched message published before the recorder exists: recorded only if the
    # recorder subscribes transient_local, as the (only) publisher offers
    latched = rclpy.create_node('latched_source', context=ros)
    pub = latched.create_publisher(String, LATCHED, QoSProfile(
        depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    pub.publish(String(data='hello'))
    topics = 'topics:=[' + ', '.join(f"'{t}'" for t in list(R.TOPIC_TYPES) + [LATCHED]) + ']'
    recorder = Recorder(path, topics)
    source = Synthetic(ros, 'synthetic_source')
    try:
        source.wait_matched()
        recorder.wait_matched(PACKAGE_TOPICS)
        source.run(N_PERIODS)
        rc, out = recorder.stop(sig)  # at once: what is queued must still be written
    finally:
        recorder.kill()
        source.close()
        latched.destroy_node()
    assert rc == 0, out
    msgs = rosbags_messages(path)  # every message decodes
    by_topic = {}
    for topic, _t, msg in msgs:
        by_topic.setdefault(topic, []).append(msg)
    # nothing lost, in order; a recorder that the machine starves for more than ~0.1 s
    # loses messages before they reach it (Fast DDS's shared-memory buffers, seen once
    # in CI: 55 of 800): those must be reported, and not the last ones
    lost = check_losses(by_topic, out)
    assert [m.data for m in by_topic[LATCHED]] == ['hello']
    # publish time = header stamp; log time = receive time (system clock here)
    from mcap.reader import make_reader

    with open(path, 'rb') as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        js = [(m.publish_time, m.log_time) for _, c, m in reader.iter_messages(
            topics=[R.TOPIC_JOINT_STATES])]
    assert [p for p, _ in js] == [k * MS for k in periods_of(by_topic, R.TOPIC_JOINT_STATES)]
    assert all(log > 1_600_000_000 * 10**9 for _, log in js)
    channels = {c.topic: c for c in summary.channels.values()}
    qos = {t: R.parse_qos_profiles_yaml(c.metadata['offered_qos_profiles'])
           for t, c in channels.items()}
    # as the nodes offer them, and as redpar-sim's recordings store them
    assert {t: qos[t] for t in PACKAGE_TOPICS} == {t: OFFERED_QOS[t] for t in PACKAGE_TOPICS}
    assert [q['reliability'] for q in qos[R.TOPIC_JOINT_STATES]] == ['best_effort']
    assert [q['durability'] for q in qos[LATCHED]] == ['transient_local']
    for t, c in channels.items():
        assert c.metadata['topic_type_hash'].startswith('RIHS01_')
        assert summary.schemas[c.schema_id].encoding == 'ros2msg'
    # the recorder reports what it wrote in /diagnostics
    diag = [s for m in by_topic[R.TOPIC_DIAGNOSTICS] for s in m.status
            if s.name == 'redpar/recorder']
    assert diag, out
    values = {kv.key: kv.value for kv in diag[-1].values}
    assert int(values['messages dropped']) <= recorder_counts(out)[1]
    assert int(values['messages written']) > 0
    rc, errors = doctor_errors(path)
    assert rc == 0 and errors == []
    if lost:  # the stop lost nothing, the losses were reported: the machine stalled
        pytest.xfail('the recorder was starved and lost messages on the way, all reported: '
                     + ', '.join(f'{t} {len(m)} (periods {m[0]}-{m[-1]})'
                                 for t, m in lost.items()))


@pytest.mark.realtime
@pytest.mark.skipif(not hasattr(signal, 'SIGSTOP'), reason='needs SIGSTOP')
def test_a_starved_recorder_reports_exactly_what_it_lost(ros, tmp_path):
    """
    Check that a starved recorder counts each message it lost once and loses no other.

    The recorder stopped (SIGSTOP) for 0.3 s in the middle of a run, as a scheduler
    that starves it would: what Fast DDS's buffers could not hold is lost before it
    reaches the recorder (with the wheels' defaults ~0.1 s of these five 1 kHz topics
    is kept). The recorder counts each such message once, per topic, and loses none
    of the rest. Before, every loss was counted twice (DDS's ``message_lost`` event
    and the sequence-number gap saw the same samples).
    """
    path = tmp_path / 'starved.mcap'
    recorder = Recorder(path)
    source = Synthetic(ros, 'synthetic_source')

    window = []  # the periods published when the recorder was stopped, and resumed

    def starve():
        time.sleep(0.2)
        os.kill(recorder.proc.pid, signal.SIGSTOP)
        window.append(source.sent)
        try:
            time.sleep(0.3)
        finally:
            window.append(source.sent)
            os.kill(recorder.proc.pid, signal.SIGCONT)

    try:
        source.wait_matched()
        recorder.wait_matched(PACKAGE_TOPICS)
        stall = threading.Thread(target=starve)
        stall.start()
        source.run(N_PERIODS)
        stall.join()
        rc, out = recorder.stop(signal.SIGINT)
    finally:
        recorder.kill()
        source.close()
    assert rc == 0, out
    by_topic = {}
    for topic, _t, msg in rosbags_messages(path):
        by_topic.setdefault(topic, []).append(msg)
    lost = check_losses(by_topic, out)  # the tail there, each loss reported once
    print(f'\nrecorder stopped from period {window[0]} to {window[1]}; lost: ' + ', '.join(
        f'{t} {len(m)} (periods {m[0]}-{m[-1]})' for t, m in lost.items()))
    # the losses lie in the stop (give or take the periods around each end: the source
    # publishes between its readings of the window, the recorder resumes with a full
    # port); and a stop that spans more than the ~100 periods the buffers hold is felt
    # (unless this process, the source, was itself held up then)
    assert all(window[0] - 5 <= m[0] and m[-1] <= window[1] + 20 for m in lost.values()), \
        (window, lost)
    assert lost or window[1] - window[0] < 150, window


def recorder_refuses(*params, timeout=60):
    """Run the recorder with ``params``; return its (exit code, stderr) once it exits."""
    args = DIE_WITH_PARENT + ['-m', 'redpar_ros.nodes.recorder', '--ros-args']
    for p in params:
        args += ['-p', p]
    proc = subprocess.run(args, env=ros_env(), capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stderr


def test_an_existing_output_file_is_refused(tmp_path):
    """
    Check that the recorder refuses an existing output, as ros2 bag record does.

    One line naming the file, exit 1, the file unchanged; ``overwrite:=true``
    replaces it with a complete recording.
    """
    path = tmp_path / 'precious.mcap'
    path.write_bytes(b'an earlier run')
    code, err = recorder_refuses(f'output:={path}')
    assert code == 1 and 'Traceback' not in err, err
    assert err.strip().splitlines() == [
        f'recorder: cannot record: {path}: the output file exists, not overwritten '
        '(-p overwrite:=true replaces it)'], err
    assert path.read_bytes() == b'an earlier run'
    code, err = recorder_refuses(f'output:={tmp_path}')
    assert code == 1 and err.strip().splitlines() == [
        f'recorder: cannot record: {tmp_path}: is a directory, not a file'], err
    recorder = Recorder(path, 'overwrite:=true')
    try:
        recorder.wait_for(['recording'])
        code, out = recorder.stop(signal.SIGINT)
    finally:
        recorder.kill()
    assert code == 0, out
    assert R.read_run(path, require=()).metadata == {'source': 'redpar-recorder'}


@pytest.mark.parametrize('param, name', [('chunk_size:=1.5', 'chunk_size'),
                                         ('topics:=[1,2]', 'topics'),
                                         ('overwrite:=3', 'overwrite'),
                                         ('flush_interval:=abc', 'flush_interval')])
def test_a_parameter_of_the_wrong_type_is_one_line(tmp_path, param, name):
    path = tmp_path / 'run.mcap'
    code, err = recorder_refuses(f'output:={path}', param)
    assert code == 1 and 'Traceback' not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('recorder: cannot record: '), err
    assert name in lines[0], err
    assert not path.exists()


@pytest.mark.skipif(not hasattr(signal, 'SIGKILL'), reason='needs SIGKILL')
def test_sigkill_then_recover_keeps_the_complete_chunks(ros, tmp_path):
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    path = tmp_path / 'killed.mcap'
    recorder = Recorder(path)
    source = Synthetic(ros, 'synthetic_killed')
    try:
        source.wait_matched()
        recorder.wait_matched(PACKAGE_TOPICS)
        source.run(N_PERIODS)  # chunks are written every 0.2 s
        recorder.proc.send_signal(signal.SIGKILL)  # mid-run: the source keeps publishing
        source.run(100)
        recorder.proc.wait(timeout=30)
    finally:
        recorder.kill()
        source.close()
    with pytest.raises(R.RecordingError, match='recover'):
        R.read_run(path)
    # messages of the complete chunks, counted by mcap's own stream reader
    complete = 0
    with open(path, 'rb') as f:
        try:
            for record in StreamReader(f).records:
                complete += isinstance(record, Message)
        except Exception:  # noqa: BLE001 - the cut chunk (or footer) ends the file
            pass
    assert complete > 0
    out = tmp_path / 'recovered.mcap'
    exe = cli('redpar-replay')
    cmd = [exe] if exe else [sys.executable, '-m', 'redpar_ros.replay']
    rec = subprocess.run(cmd + ['--recover', str(path), str(out)], capture_output=True,
                         text=True, timeout=60)
    assert rec.returncode == 0, rec.stderr
    assert f'{complete} messages' in rec.stdout
    msgs = rosbags_messages(out)
    assert len(msgs) == complete
    js = [stamp_of(t, m) for t, _, m in msgs if t == R.TOPIC_JOINT_STATES]
    assert js == [k * MS for k in range(len(js))] and len(js) > 0
    rc, errors = doctor_errors(out)
    assert rc == 0 and errors == []


SHORT_LINE_YAML = """\
start: {position: [0.0, 0.0], heading: 0.0}
speed: 0.05
ramp_time: 0.1
segments:
  - {type: line, length: 0.005}
"""
NODES = ('redpar_ros.nodes.plant_simulator', 'redpar_ros.nodes.controller',
         'redpar_ros.nodes.trajectory_publisher')


def nodes_exist():
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in NODES)


@pytest.fixture(scope='module')
def lockstep(tmp_path_factory):
    """
    Run the three nodes in lockstep and record them, and the same run offline.

    The three nodes in lockstep on a 0.2 s trajectory, recorded with sim time and
    stopped with SIGINT; and the same run offline. Returns (ROS file, offline
    file, the recorder's output).
    """
    if not nodes_exist():
        pytest.skip('the nodes are not there yet')
    from redpar_ros.sim import run, SimConfig
    from redpar_ros.simrecord import SimRecorder
    from redpar_ros.trajectory import Trajectory

    tmp = tmp_path_factory.mktemp('lockstep')
    traj_file = tmp / 'short.yaml'
    traj_file.write_text(SHORT_LINE_YAML)
    path = tmp / 'lockstep.mcap'
    sim_time = 'use_sim_time:=true'
    recorder = Recorder(path, sim_time)
    procs = [recorder]
    try:
        # Started one by one, each matched by the recorder before the next: the
        # controller (idle without feedback), the trajectory publisher (idle without
        # /clock), then the plant, which holds its first state until the controller and
        # the recorder subscribe (wait_for_subscribers, as redpar-bringup --record does).
        recorder.wait_for(['recording 8 topics'])
        procs.append(NodeProcess(NODES[1], sim_time))
        recorder.wait_matched([R.TOPIC_COMMAND])
        procs.append(NodeProcess(NODES[2], sim_time, 'start_delay:=0.0',
                                 f'trajectory_file:={traj_file}'))
        recorder.wait_matched([R.TOPIC_REFERENCE])
        plant = NodeProcess(NODES[0], 'mode:=lockstep', 'duration:=0.2',
                            f'trajectory_file:={traj_file}', 'wait_for_subscribers:=2')
        procs.append(plant)
        rc, out = plant.wait(timeout=60)  # exits after 200 steps
        assert rc == 0, out
        for proc in (procs[1], procs[2]):
            proc.stop(signal.SIGINT)
        rc, out = recorder.stop(signal.SIGINT)
        assert rc == 0, out
    finally:
        for proc in procs:
            proc.kill()
    traj = Trajectory.from_yaml(traj_file)
    config = SimConfig()
    offline = tmp / 'offline.mcap'
    with SimRecorder(offline, config, traj) as rec:
        run(config, trajectory=traj, recorder=rec.record)
    return path, offline, out


def first_by_stamp(path):
    """Map topic -> stamp -> first message (mcap_ros2's decoder), checking the order."""
    first = {}
    for topic, _type, _log, msg in R.iter_messages(path, topics=PACKAGE_TOPICS):
        stamps = first.setdefault(topic, {})
        stamp = stamp_of(topic, msg)
        assert not stamps or stamp >= max(stamps), (topic, stamp)
        stamps.setdefault(stamp, msg)  # a lockstep plant re-sends unanswered states
    return first


def test_lockstep_nodes_recording_equals_redpar_sim(lockstep):
    """
    Check that the nodes' recording holds every period and equals SimRecorder's file.

    Every period 0..200 ms of every loop topic is there, and the file holds the data,
    stamps and channel metadata SimRecorder writes offline.

    The reference may miss its first periods: its publisher, started last, starts the
    loop, so the recorder and the controller discover it at the same time (DDS
    discovery; on a loaded machine the recorder can be a second late). Nothing is lost
    after that, nor at the stop. (The synthetic tests above check exact counts.)
    """
    from mcap.reader import make_reader
    from redpar_ros.simrecord import SIM_TOPICS

    path, offline, log = lockstep
    expected = [k * MS for k in range(201)]
    first, sim_msgs = first_by_stamp(path), first_by_stamp(offline)
    for topic in PACKAGE_TOPICS:
        assert topic in first, f"no {topic} recorded; the recorder's log:\n{log}"
        if topic == R.TOPIC_REFERENCE:
            got = sorted(first[topic])  # a tail of the run: nothing lost once matched
            assert got == expected[-len(got):], got[:5]
        else:
            assert sorted(first[topic]) == expected, topic
    fields = {R.TOPIC_JOINT_STATES: ('position', 'velocity', 'effort'),
              R.TOPIC_PLATFORM_STATE: ('position', 'velocity'),
              R.TOPIC_COMMAND: ('effort',)}
    for topic, names in fields.items():
        for stamp in expected:
            a, b = first[topic][stamp], sim_msgs[topic][stamp]
            assert list(a.name) == list(b.name)
            for f in names:  # bit for bit
                assert list(getattr(a, f)) == list(getattr(b, f)), (topic, stamp, f)
    for stamp in first[R.TOPIC_REFERENCE]:
        a, b = first[R.TOPIC_REFERENCE][stamp], sim_msgs[R.TOPIC_REFERENCE][stamp]
        assert len(a.points) == len(b.points) == 11
        for pa, pb in zip(a.points, b.points):
            assert list(pa.positions) == list(pb.positions)
            assert list(pa.accelerations) == list(pb.accelerations)
            assert R.stamp_to_ns(pa.time_from_start) == R.stamp_to_ns(pb.time_from_start)

    def channel_metadata(p):
        with open(p, 'rb') as f:
            return {c.topic: c.metadata for c in make_reader(f).get_summary().channels.values()}

    ros_meta, sim_meta = channel_metadata(path), channel_metadata(offline)
    for topic in SIM_TOPICS:  # /diagnostics: one publisher offline, one per node here
        if topic != R.TOPIC_DIAGNOSTICS:
            assert ros_meta[topic] == sim_meta[topic], topic
    rc, errors = doctor_errors(path)
    assert rc == 0 and errors == []


def test_lockstep_nodes_messages_decode_with_rosbags(lockstep):
    """Show that rosbags reads the nodes' recording as it reads SimRecorder's (exact CDR sizes)."""
    path, offline, _ = lockstep
    assert len(rosbags_messages(offline)) > 0
    assert len(rosbags_messages(path)) > 0
