"""
Tests of redpar_ros.replay (``redpar-replay``): schedule, what-if, errors, playback.

The recordings are short offline runs (a 5 mm line, 0.2 s, 201 periods) written
by SimRecorder. The playback test runs ``redpar-replay`` as a subprocess in its
own DDS domain and subscribes from this process; it asserts ordering and counts,
never wall-clock times.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest
from redpar_ros import recording as R
from redpar_ros.controllers import CONTROLLERS
from redpar_ros.domains import claim_domain, DIE_WITH_PARENT
from redpar_ros.replay import (
    main,
    play_channels,
    playback_events,
    playback_qos,
    TOPIC_RECORDED_COMMAND,
    what_if,
)
from redpar_ros.sim import run, SimConfig
from redpar_ros.simrecord import SIM_TOPICS, SimRecorder, stamp_ns
from redpar_ros.trajectory import Trajectory

MS = 1_000_000
# Same data, same law: the what-if commands equal the recorded ones up to rounding.
COMMAND_TOL = 1e-9  # [N m]
SHORT_LINE = {'start': {'position': [0.0, 0.0], 'heading': 0.0}, 'speed': 0.05,
              'ramp_time': 0.1, 'segments': [{'type': 'line', 'length': 0.005}]}


DOMAIN_ID = claim_domain(86, ids=range(80, 90))  # held for the life of this process


def record_short(path, strategy='idc', **config):
    traj = Trajectory.from_dict(SHORT_LINE)
    cfg = SimConfig(strategy=strategy, **config)
    with SimRecorder(path, cfg, traj) as rec:
        result = run(cfg, trajectory=traj, recorder=rec.record)
    return result


@pytest.fixture(scope='module')
def short(tmp_path_factory):
    """Record a short idc run with encoder noise; returns (path, SimResult)."""
    path = tmp_path_factory.mktemp('replay') / 'short_idc.mcap'
    return path, record_short(path, noise=1e-7, seed=3)


def topic_counts(path):
    counts = {}
    for topic, _, _, _ in R.iter_messages(path):
        counts[topic] = counts.get(topic, 0) + 1
    return counts


# --------------------------------------------------------------------------------------
# Schedule and QoS (no ROS)
# --------------------------------------------------------------------------------------


def test_playback_schedule_follows_log_time(short):
    path, res = short
    n = len(res.t)
    events = list(playback_events(path, rate=10.0))
    assert len(events) == sum(topic_counts(path).values())
    offsets = [e[0] for e in events]
    assert offsets == sorted(offsets)
    js = [(off, data) for off, topic, data in events if topic == R.TOPIC_JOINT_STATES]
    assert len(js) == n
    # message k at (t_k - t_0) / rate, its stamp t_k: spacing dt / 10
    for k in (0, 1, 57, n - 1):
        off, data = js[k]
        assert off == pytest.approx(stamp_ns(k, res.dt) * 1e-9 / 10.0, abs=1e-12)
        msg = R.decode(R.TOPIC_TYPES[R.TOPIC_JOINT_STATES], data)
        assert R.stamp_to_ns(msg.header.stamp) == stamp_ns(k, res.dt)


def test_playback_clock_replaces_the_recorded_clock(short):
    path, res = short
    n = len(res.t)
    clock_type = R.TOPIC_TYPES[R.TOPIC_CLOCK]
    # 100 Hz of recorded time: t = 0, 10, ..., 200 ms
    ev = [e for e in playback_events(path, clock_hz=100.0) if e[1] == R.TOPIC_CLOCK]
    ticks = [R.stamp_to_ns(R.decode(clock_type, d).clock) for _, _, d in ev]
    assert ticks == [10 * MS * j for j in range(21)]
    assert [off for off, _, _ in ev] == pytest.approx([0.01 * j for j in range(21)])
    # with each message: one tick per recorded log time
    ev = [e for e in playback_events(path, clock_hz=0) if e[1] == R.TOPIC_CLOCK]
    assert len(ev) == n
    # no --clock: the recorded /clock
    ev = list(playback_events(path, [R.TOPIC_CLOCK]))
    assert len(ev) == n


def test_play_channels_and_qos(short):
    path, _ = short
    chans = play_channels(path)
    assert {c.topic for c in chans} == set(SIM_TOPICS)
    assert {c.topic: c.type_name for c in chans} == {t: R.TOPIC_TYPES[t] for t in SIM_TOPICS}
    assert [c.topic for c in play_channels(path, [R.TOPIC_COMMAND, R.TOPIC_CLOCK])] == \
        [R.TOPIC_COMMAND, R.TOPIC_CLOCK]
    qos = {c.topic: playback_qos(c.qos) for c in chans}
    assert qos[R.TOPIC_CLOCK] == {'reliability': 'reliable', 'durability': 'volatile',
                                  'depth': 1000, 'lifespan_ns': None, 'deadline_ns': None}
    assert qos[R.TOPIC_JOINT_STATES] == {'reliability': 'best_effort', 'durability': 'volatile',
                                         'depth': 1000, 'lifespan_ns': None,
                                         'deadline_ns': 100_000_000}
    rosout = R.TOPIC_QOS[R.TOPIC_ROSOUT] + [R.qos_profile(reliability='best_effort')]
    q = playback_qos(rosout)
    assert q['reliability'] == 'best_effort' and q['durability'] == 'volatile'
    assert playback_qos(R.TOPIC_QOS[R.TOPIC_ROSOUT]) == {
        'reliability': 'reliable', 'durability': 'transient_local', 'depth': 1000,
        'lifespan_ns': 10_000_000_000, 'deadline_ns': None}


# --------------------------------------------------------------------------------------
# What-if
# --------------------------------------------------------------------------------------


def test_what_if_same_law_reproduces_the_recorded_commands(short, tmp_path, capsys):
    path, res = short
    out = tmp_path / 'whatif_idc.mcap'
    assert main([str(path), '--controller', 'idc', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert '201 commands' in text and 'RMS difference' in text
    original = R.read_run(path)
    again = R.read_run(out)
    np.testing.assert_array_equal(again.t_cmd_ns, original.t_cmd_ns)
    np.testing.assert_allclose(again.torque_cmd, res.command, rtol=0, atol=COMMAND_TOL)
    np.testing.assert_array_equal(again.q, original.q)  # recorded topics copied
    assert again.metadata['whatif'] == 'true' and again.metadata['strategy'] == 'idc'
    assert again.metadata['recorded_strategy'] == 'idc'
    assert again.metadata['noise'] == original.metadata['noise']
    counts = topic_counts(out)
    assert counts[TOPIC_RECORDED_COMMAND] == counts[R.TOPIC_COMMAND] == len(res.t)
    res2 = what_if(path, 'idc', tmp_path / 'again.mcap')
    assert res2.compared == res2.commands == len(res.t) and res2.skipped == 0
    assert res2.max_difference <= COMMAND_TOL


@pytest.mark.parametrize('strategy', sorted(set(CONTROLLERS) - {'idc'}))
def test_what_if_reproduces_every_strategy(tmp_path, strategy):
    """GPC (10-sample preview, QP warm starts) and SMC (internal state) too."""
    path = tmp_path / f'short_{strategy}.mcap'
    res = record_short(path, strategy, noise=1e-7, redundancy='anti_backlash')
    r = what_if(path, strategy, tmp_path / 'again.mcap')
    assert r.compared == len(res.t) and r.max_difference <= COMMAND_TOL
    assert r.params['redundancy'] == 'anti_backlash'


def test_what_if_other_strategies(short, tmp_path):
    from rosbags.highlevel import AnyReader

    path, res = short
    out = tmp_path / 'whatif_smc.mcap'
    r = what_if(path, 'smc', out, params={'eta': 1.5})
    assert r.commands == len(res.t) and r.recorded_strategy == 'idc'
    assert r.rms_difference > 1e-3  # another law, other commands
    assert r.params['eta'] == 1.5 and r.params['redundancy'] == 'min_energy'
    run_ = R.read_run(out)
    assert run_.metadata['strategy'] == 'smc' and run_.metadata['whatif'] == 'true'
    with AnyReader([out]) as reader:  # every message decodes with another reader
        assert sum(1 for c, _, raw in reader.messages()
                   if reader.deserialize(raw, c.msgtype) is not None) == reader.message_count
    if 'gpc' in CONTROLLERS:  # horizon 10 > the recorded preview: extended from later samples
        g = what_if(path, 'gpc', tmp_path / 'whatif_gpc.mcap')
        assert g.commands == len(res.t) and np.isfinite(g.rms_difference)


# --------------------------------------------------------------------------------------
# Errors and recovery
# --------------------------------------------------------------------------------------


def one_error_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith('redpar-replay: error: '), err
    return err[0]


def test_errors_are_one_line_with_exit_code_2(short, tmp_path, capsys):
    path, _ = short
    text = tmp_path / 'notes.mcap'
    text.write_text('not a recording\n' * 10)
    assert main([str(text)]) == 2
    assert 'not an MCAP file' in one_error_line(capsys)
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    for argv in ([str(cut)], [str(cut), '--controller', 'idc', '--out', str(tmp_path / 'o')]):
        assert main(argv) == 2
        line = one_error_line(capsys)
        assert 'truncated' in line and '--recover' in line
    assert main([str(tmp_path / 'missing.mcap')]) == 2
    assert 'no such file' in one_error_line(capsys)
    assert main([str(path), '--topics', '/redpar/nothing']) == 2
    assert '/redpar/nothing' in one_error_line(capsys)
    only_clock = tmp_path / 'clock.mcap'
    with R.McapRecorder(only_clock) as rec:
        cid = rec.add_channel(R.TOPIC_CLOCK, R.TOPIC_TYPES[R.TOPIC_CLOCK])
        rec.write(cid, R.encode(R.TOPIC_TYPES[R.TOPIC_CLOCK], R.clock_msg(0)), 0)
    assert main([str(only_clock), '--controller', 'idc', '--out', str(tmp_path / 'o')]) == 2
    assert 'lacks /redpar/joint_states, /redpar/reference' in one_error_line(capsys)
    assert main([str(path), '--controller', 'idc', '--out', str(tmp_path / 'o'),
                 '--param', 'kp=-1']) == 2
    assert 'kp' in one_error_line(capsys)
    assert main([str(path), '--rate', '0']) == 2
    assert '--rate' in one_error_line(capsys)
    with pytest.raises(SystemExit) as exc:  # usage errors: argparse's exit code 2
        main([str(path), '--controller', 'idc'])
    assert exc.value.code == 2


def test_cli_error_has_no_traceback(tmp_path):
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(b'\x89MCAP0\r\n' + b'\x00' * 100)
    proc = subprocess.run([sys.executable, '-m', 'redpar_ros.replay', str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'Traceback' not in proc.stderr
    assert proc.stderr.count('\n') == 1 and 'truncated' in proc.stderr


def test_recover_option(short, tmp_path, capsys):
    path, res = short
    cut = tmp_path / 'cut.mcap'
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) - 200])  # the summary is lost, the chunk complete
    out = tmp_path / 'recovered.mcap'
    assert main(['--recover', str(cut), str(out)]) == 0
    assert 'truncated' in capsys.readouterr().out
    assert topic_counts(out) == topic_counts(path)
    np.testing.assert_array_equal(R.read_run(out).torque_cmd, res.command)


# --------------------------------------------------------------------------------------
# Playback through ROS
# --------------------------------------------------------------------------------------


@pytest.fixture
def ros_context(monkeypatch):
    rclpy = pytest.importorskip('rclpy')
    monkeypatch.setenv('ROS_DOMAIN_ID', str(DOMAIN_ID))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    yield rclpy, ctx
    ctx.try_shutdown()


def test_replay_publishes_in_order_at_rate_10(short, ros_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    rclpy, ctx = ros_context
    path, res = short
    n = len(res.t)
    node = rclpy.create_node('replay_test_listener', context=ctx)
    received = []
    # best effort, as the loop topics are offered (a reliable one would not match)
    qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.BEST_EFFORT)
    for topic, typ in ((R.TOPIC_JOINT_STATES, JointState), (R.TOPIC_COMMAND, JointState),
                       (R.TOPIC_CLOCK, Clock)):
        node.create_subscription(typ, topic, lambda m, t=topic: received.append((t, m)), qos)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.Popen(
        DIE_WITH_PARENT + ['-m', 'redpar_ros.replay', str(path), '--rate', '10',
                           '--topics', R.TOPIC_JOINT_STATES, R.TOPIC_COMMAND, '--clock',
                           '--wait-for-subscribers', '30'],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):  # what is still queued
            executor.spin_once(timeout_sec=0.02)
    finally:
        if proc.poll() is None:
            proc.kill()
        output = proc.communicate(timeout=30)[0]
        node.destroy_node()
    assert proc.returncode == 0, output
    stamps = {t: [] for t in (R.TOPIC_JOINT_STATES, R.TOPIC_COMMAND, R.TOPIC_CLOCK)}
    for topic, msg in received:
        stamp = msg.clock if topic == R.TOPIC_CLOCK else msg.header.stamp
        stamps[topic].append(stamp.sec * 1_000_000_000 + stamp.nanosec)
    expected = [stamp_ns(k, res.dt) for k in range(n)]
    assert stamps[R.TOPIC_JOINT_STATES] == expected, output
    assert stamps[R.TOPIC_COMMAND] == expected
    assert stamps[R.TOPIC_CLOCK] == [10 * MS * j for j in range(21)]
    # the data is the recorded data
    js = [m for t, m in received if t == R.TOPIC_JOINT_STATES]
    np.testing.assert_array_equal(np.array([m.position for m in js]), res.q)
