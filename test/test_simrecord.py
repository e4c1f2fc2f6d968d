"""
Tests of redpar_ros.simrecord: ``redpar-sim`` runs written as ROS recordings.

One full ``redpar-sim --strategy idc`` run (3394 periods) is recorded once per
module; the file is checked against the SimResult of the same run, against
metrics.json, with an independent reader (rosbags) and with ``pymcap-cli doctor``.
"""

from __future__ import annotations

import json
from pathlib import Path
import shutil
import subprocess
import sys

import numpy as np
import pytest
from redpar_ros import recording as R
from redpar_ros import sim
from redpar_ros.metrics import METRIC_KEYS, run_metrics
from redpar_ros.model import RobotModel
from redpar_ros.simrecord import (
    applied_torques,
    clock_bytes,
    JointStateEncoder,
    OFFERED_QOS,
    PREVIEW,
    ReferenceEncoder,
    SIM_TOPICS,
    stamp_ns,
)

JS = 'sensor_msgs/msg/JointState'
JT = 'trajectory_msgs/msg/JointTrajectory'


@pytest.fixture(scope='module')
def sim_run(tmp_path_factory):
    """``redpar-sim --strategy idc --out DIR``; returns (DIR, SimResult)."""
    out = tmp_path_factory.mktemp('sim')
    results = []
    real_run = sim.run

    def capture(*args, **kwargs):
        results.append(real_run(*args, **kwargs))
        return results[-1]

    mp = pytest.MonkeyPatch()
    mp.setattr(sim, 'run', capture)
    try:
        assert sim.main(['--strategy', 'idc', '--out', str(out)]) == 0
    finally:
        mp.undo()
    (result,) = results
    return out, result


@pytest.fixture(scope='module')
def recorded(sim_run):
    """read_run of the recorded file (with the ground truth)."""
    return R.read_run(sim_run[0] / 'run.mcap', require=R.RUN_TOPICS)


# --------------------------------------------------------------------------------------
# Encoders: the same bytes as the generic CDR encoder
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize('n_points', [1, 2, 11])
def test_reference_encoder_matches_generic_encode(n_points):
    rng = np.random.default_rng(n_points)
    y, yd, ydd = rng.normal(size=(3, n_points, 3))
    stamp = 3_394_000_001
    expected = R.encode(JT, R.reference_msg(stamp, y, yd, ydd, dt_ns=1_000_000))
    assert ReferenceEncoder(1_000_000).encode(stamp, y, yd, ydd) == expected


@pytest.mark.parametrize('sizes', [(4, 4, 4), (0, 0, 4), (3, 3, 0), (0, 0, 0)])
def test_joint_state_encoder_matches_generic_encode(sizes):
    rng = np.random.default_rng(sum(sizes))
    names = R.DRIVE_NAMES if 4 in sizes else R.COORDINATE_NAMES
    values = [rng.normal(size=n) for n in sizes]
    expected = R.encode(JS, R.joint_state_msg(12_345, names, *values, frame_id='base'))
    assert JointStateEncoder(names, frame_id='base').encode(12_345, *values) == expected


def test_clock_bytes_and_stamps():
    assert clock_bytes(2_500_000_001) == R.encode(
        'rosgraph_msgs/msg/Clock', R.clock_msg(2_500_000_001))
    assert [stamp_ns(k, 0.001) for k in (0, 1, 3, 1001)] == [0, 1_000_000, 3_000_000,
                                                             1_001_000_000]
    with pytest.raises(R.RecordingError, match='columns'):
        ReferenceEncoder(1_000_000).encode(0, np.zeros(2), np.zeros(2), np.zeros(2))


# --------------------------------------------------------------------------------------
# The recorded run
# --------------------------------------------------------------------------------------


def test_arrays_equal_the_sim_result(sim_run, recorded):
    out, res = sim_run
    run = recorded
    n = len(res.t)
    stamps = np.array([stamp_ns(k, res.dt) for k in range(n)])
    for name in ('t_ref_ns', 't_state_ns', 't_cmd_ns', 't_js_ns'):
        np.testing.assert_array_equal(getattr(run, name), stamps, err_msg=name)
    # float64 round trip: exactly equal
    np.testing.assert_array_equal(run.pose, res.pose)
    np.testing.assert_array_equal(run.velocity, res.velocity)
    np.testing.assert_array_equal(run.ref_y, res.ref)
    np.testing.assert_array_equal(run.ref_ydot, res.ref_vel)
    np.testing.assert_array_equal(run.ref_yddot, res.ref_acc)
    np.testing.assert_array_equal(run.q, res.q)
    np.testing.assert_array_equal(run.qdot, res.qdot)
    np.testing.assert_array_equal(run.torque_cmd, res.command)
    # joint_states effort at t_k: the torque held over [t_{k-1}, t_k)
    np.testing.assert_array_equal(run.effort_applied[0], np.zeros(4))
    np.testing.assert_array_equal(run.effort_applied[1:], res.applied[:-1])
    model = RobotModel.default()
    np.testing.assert_array_equal(applied_torques(run, model.torque_limit), res.applied)


def test_metrics_recomputed_from_the_file_equal_metrics_json(sim_run, recorded):
    out, res = sim_run
    saved = json.loads((out / 'metrics.json').read_text())
    run = recorded
    meta = run.metadata
    torque = applied_torques(run, RobotModel.default().torque_limit)
    again = run_metrics(run.pose, run.ref_y, torque, float(meta['dt']), meta['strategy'],
                        meta['redundancy'])
    for key in METRIC_KEYS:
        if key != 'step_time_us':
            assert again[key] == saved[key], key
    # the last /diagnostics summary counts the saturated steps
    diags = [m for _, _, _, m in R.iter_messages(out / 'run.mcap', R.TOPIC_DIAGNOSTICS)]
    assert len(diags) == int(np.ceil(len(res.t) / 500))
    status = {s.name: {kv.key: kv.value for kv in s.values} for s in diags[-1].status}
    assert status['redpar/controller']['strategy'] == 'idc'
    assert status['redpar/controller']['redundancy'] == 'min_energy'
    assert int(status['redpar/plant_simulator']['steps']) == 500 * (len(diags) - 1) + 1
    assert int(status['redpar/plant_simulator']['saturated steps']) == \
        saved['saturated_steps'] == 0


def test_metadata_and_channels(sim_run, recorded):
    out, res = sim_run
    meta = recorded.metadata
    assert meta['source'] == 'redpar-sim'
    assert meta['strategy'] == 'idc' and meta['redundancy'] == 'min_energy'
    assert float(meta['preload']) == 1.0 and float(meta['noise']) == 0.0
    assert float(meta['mismatch']) == 0.0 and int(meta['seed']) == 0
    assert float(meta['dt']) == res.dt and int(meta['steps']) == len(res.t)
    assert json.loads(meta['params']) == {}
    assert Path(meta['robot_file']).name == 'robot.yaml'
    assert Path(meta['trajectory_file']).name == 'trajectory.yaml'
    assert meta['robot'] == 'reference_4rrr'

    from mcap.reader import make_reader

    with open(out / 'run.mcap', 'rb') as f:
        summary = make_reader(f).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == set(SIM_TOPICS)
    for topic, ch in channels.items():
        schema = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, schema.encoding) == ('cdr', 'ros2msg')
        assert schema.name == R.TOPIC_TYPES[topic]
        assert schema.data.decode() == R.message_definition(schema.name)
        assert ch.metadata['topic_type_hash'] == R.type_hash(schema.name)
        assert R.parse_qos_profiles_yaml(ch.metadata['offered_qos_profiles']) == \
            OFFERED_QOS[topic]
    n = len(res.t)
    counts = summary.statistics.channel_message_counts
    assert {channels[t].id: counts[channels[t].id] for t in SIM_TOPICS[:5]} == \
        {channels[t].id: n for t in SIM_TOPICS[:5]}
    # the reference carries the trajectory publisher's preview: samples k .. k+10
    first = next(R.iter_messages(out / 'run.mcap', R.TOPIC_REFERENCE))[3]
    assert len(first.points) == PREVIEW + 1 == 11
    assert [R.stamp_to_ns(p.time_from_start) for p in first.points] == \
        [j * 1_000_000 for j in range(11)]
    np.testing.assert_array_equal([p.positions for p in first.points], res.ref[:11])
    np.testing.assert_array_equal([p.accelerations for p in first.points], res.ref_acc[:11])


def test_rosbags_decodes_every_message(sim_run):
    from rosbags.highlevel import AnyReader

    out, res = sim_run
    n = 0
    per_topic: dict[str, int] = {}
    with AnyReader([out / 'run.mcap']) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == \
            {t: R.TOPIC_TYPES[t] for t in SIM_TOPICS}
        last = {}
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            per_topic[conn.topic] = per_topic.get(conn.topic, 0) + 1
            stamp = msg.clock if conn.topic == R.TOPIC_CLOCK else msg.header.stamp
            assert stamp.sec * 1_000_000_000 + stamp.nanosec == t
            assert t >= last.get(conn.topic, -1)
            last[conn.topic] = t
            n += 1
        assert n == reader.message_count
    assert per_topic[R.TOPIC_JOINT_STATES] == len(res.t)
    assert per_topic[R.TOPIC_DIAGNOSTICS] == int(np.ceil(len(res.t) / 500))


def test_pymcap_doctor_finds_no_error(sim_run):
    out, _ = sim_run
    exe = Path(sys.executable).parent / 'pymcap-cli'
    exe = str(exe) if exe.exists() else shutil.which('pymcap-cli')
    if exe is None:
        pytest.skip('pymcap-cli not installed')
    proc = subprocess.run([exe, 'doctor', str(out / 'run.mcap'), '--format', 'jsonl'],
                          capture_output=True, text=True, timeout=120)
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith('{')]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert [x for x in lines if x.get('severity') == 'error'] == []
    (summary,) = [x for x in lines if x.get('type') == 'summary']
    assert summary['errors'] == 0 and summary['complete'] is True
