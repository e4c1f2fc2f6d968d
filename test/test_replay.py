"""
Tests of redpar_ros.replay (``redpar-replay``): schedule, what-if, errors, playback.

The recordings are short offline runs (a 5 mm line, 0.2 s, 201 periods) written
by SimRecorder. The playback test runs ``redpar-replay`` as a subprocess in its
own DDS domain and subscribes from this process; it asserts ordering and counts,
never wall-clock times.
"""

from __future__ import annotations

import os
from pathlib import Path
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


def rewrite(src, dst, metadata, change=None):
    """
    Copy the recording ``src`` to ``dst`` with ``metadata`` as its only ``redpar`` record.

    ``change(topic, k, msg)`` may alter the ``k``-th message of a topic (a dict, as
    :func:`redpar_ros.recording.message_to_dict` gives it) in place. Returns ``dst``.
    """
    from mcap.reader import make_reader

    with open(src, 'rb') as f, R.McapRecorder(dst) as out:
        if metadata is not None:
            out.add_metadata(R.METADATA_NAME, metadata)
        ids, counts = {}, {}
        for schema, ch, msg in make_reader(f).iter_messages(log_time_order=True):
            if ch.topic not in ids:
                ids[ch.topic] = out.add_channel(ch.topic, schema.name,
                                                ch.metadata.get('offered_qos_profiles'))
            k = counts[ch.topic] = counts.get(ch.topic, -1) + 1
            data = msg.data
            if change is not None:
                m = R.message_to_dict(R.decode(schema.name, data))
                if change(ch.topic, k, m):
                    data = R.encode(schema.name, m)
            out.write(ids[ch.topic], data, msg.log_time, msg.publish_time)
    return dst


RECORDER_METADATA = {'source': 'redpar-recorder'}  # what the recorder node writes: no dt


def test_what_if_of_a_recorder_node_file(short, tmp_path, capsys):
    """
    Check that a what-if runs on a recording of the recorder node (metadata without dt).

    The period comes from the feedback's stamps; the same law reproduces the
    recorded commands; another law runs too.
    """
    path, res = short
    rec = rewrite(path, tmp_path / 'recorder.mcap', RECORDER_METADATA)
    r = what_if(rec, 'idc', tmp_path / 'idc.mcap')
    assert r.commands == r.compared == len(res.t) and r.skipped == 0
    assert r.max_difference <= COMMAND_TOL
    assert R.read_run(tmp_path / 'idc.mcap').metadata['dt'] == repr(res.dt)
    assert main([str(rec), '--controller', 'smc', '--out', str(tmp_path / 'smc.mcap')]) == 0
    assert f'{len(res.t)} commands (0 skipped)' in capsys.readouterr().out
    assert not list(tmp_path.glob('.*.tmp'))


@pytest.mark.parametrize('meta, match', [
    ({'dt': 'abc'}, "dt = 'abc', not a positive number"),
    ({'dt': 'nan'}, "dt = 'nan', not a positive number"),
    ({'dt': '-0.001'}, "dt = '-0.001', not a positive number"),
    ({'dt': '0.001', 'preload': 'much'}, "preload = 'much', not a finite number"),
    ({'dt': '0.001', 'strategy': 'idc', 'params': '{not json'}, "params = '{not json'"),
    ({'dt': '0.001', 'strategy': 'idc', 'params': '[1, 2]'}, 'not a JSON object'),
])
def test_bad_metadata_is_one_error_line(short, tmp_path, capsys, meta, match):
    path, _ = short
    bad = rewrite(path, tmp_path / 'bad.mcap', meta)
    out = tmp_path / 'o.mcap'
    assert main([str(bad), '--controller', 'idc', '--out', str(out)]) == 2
    line = one_error_line(capsys)
    assert str(bad) in line and match in line, line
    assert not out.exists()


def _poison(topic, k_bad, field, point=0, value=float('nan')):
    def change(t, k, m):
        if t != topic or k != k_bad:
            return False
        target = m['points'][point] if t == R.TOPIC_REFERENCE else m
        target[field][0] = value
        return True
    return change


@pytest.mark.parametrize('topic, field, point, match', [
    (R.TOPIC_REFERENCE, 'positions', 0, 'non-finite positions of point 0 (x_E = nan)'),
    (R.TOPIC_REFERENCE, 'velocities', 3, 'non-finite velocities of point 3 (x_E = nan)'),
    (R.TOPIC_COMMAND, 'effort', 0, 'non-finite effort (drive_1 = nan)'),
    (R.TOPIC_PLATFORM_STATE, 'position', 0, 'non-finite position (x_E = nan)'),
])
def test_non_finite_recorded_values_are_refused(short, tmp_path, capsys, topic, field, point,
                                                match):
    """A NaN in the reference, a command or the platform state: an error naming it."""
    path, res = short
    bad = rewrite(path, tmp_path / 'nan.mcap', RECORDER_METADATA,
                  _poison(topic, 57, field, point))
    out = tmp_path / 'o.mcap'
    assert main([str(bad), '--controller', 'idc', '--out', str(out)]) == 2
    line = one_error_line(capsys)
    assert f'{topic}: message at stamp {stamp_ns(57, res.dt)} ns has {match}' in line, line
    assert 'nan N m' not in line and not out.exists()


@pytest.mark.parametrize('field, value', [('position', float('nan')),
                                          ('velocity', float('nan')),
                                          ('effort', float('nan')), ('effort', 1e6)])
def test_a_rejected_joint_state_gets_no_command(short, tmp_path, capsys, field, value):
    """As the controller node does: a feedback with a NaN, or an effort beyond the limit."""
    path, res = short
    bad = rewrite(path, tmp_path / 'glitch.mcap', RECORDER_METADATA,
                  _poison(R.TOPIC_JOINT_STATES, 57, field, value=value))
    out = tmp_path / 'o.mcap'
    assert main([str(bad), '--controller', 'idc', '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert (f'{len(res.t) - 1} commands (1 skipped, 1 of them with a non-finite value or an '
            'effort beyond the torque limit, which the controller node rejects)' in text), text
    assert 'nan' not in text.replace(str(tmp_path), '')
    assert stamp_ns(57, res.dt) not in R.read_run(out).t_cmd_ns


def test_what_if_output_errors_name_the_output(short, tmp_path, capsys):
    path, _ = short
    blocker = tmp_path / 'file'
    blocker.write_text('')
    for out, match in ((blocker / 'x.mcap', 'is not a directory'),
                       (tmp_path, 'is a directory'),
                       (Path('/dev/null/x.mcap'), 'is not a directory')):
        assert main([str(path), '--controller', 'idc', '--out', str(out)]) == 2
        line = one_error_line(capsys)
        assert line.startswith(f'redpar-replay: error: {out}: cannot write the what-if output')
        assert match in line and 'corrupt' not in line, line
    kept = tmp_path / 'kept.mcap'
    kept.write_bytes(b'old')
    bad = rewrite(path, tmp_path / 'nan.mcap', None, _poison(R.TOPIC_COMMAND, 3, 'effort'))
    assert main([str(bad), '--controller', 'idc', '--out', str(kept)]) == 2
    one_error_line(capsys)
    assert kept.read_bytes() == b'old'  # an error changes nothing
    assert not list(tmp_path.glob('.*.tmp'))


def test_playback_option_errors(short, capsys):
    path, _ = short
    for argv, match in (([str(path), '--delay', 'nan'], '--delay'),
                        ([str(path), '--delay', '-1'], '--delay'),
                        ([str(path), '--delay', 'inf'], '--delay'),
                        ([str(path), '--wait-for-subscribers', 'nan'], '--wait-for-subscribers'),
                        ([str(path), '--wait-for-subscribers', '-2'], '--wait-for-subscribers')):
        assert main(argv) == 2, argv
        assert match in one_error_line(capsys)


def test_topics_before_the_file_is_explained(short, capsys):
    path, _ = short
    with pytest.raises(SystemExit) as exc:
        main(['--topics', R.TOPIC_COMMAND, str(path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert 'put FILE before --topics or end the topics with --' in err, err
    assert str(path) in err and 'Traceback' not in err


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
