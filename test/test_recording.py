"""
Tests of redpar_ros.recording (MCAP recording core).

The tests that compare with rclpy need AMENT_PREFIX_PATH=<venv> (the Makefile sets
it); they are skipped when rclpy cannot be imported.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from redpar_ros import recording as R  # noqa: E402, I100
from redpar_ros.recording import RecordingError  # noqa: E402

JS = 'sensor_msgs/msg/JointState'
JT = 'trajectory_msgs/msg/JointTrajectory'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
CLOCK = 'rosgraph_msgs/msg/Clock'
STRING = 'std_msgs/msg/String'
PEVENT = 'rcl_interfaces/msg/ParameterEvent'
LOG = 'rcl_interfaces/msg/Log'
MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000  # an epoch time [ns]


# --------------------------------------------------------------------------------------
# Sample messages (plain dicts) for every type the package records
# --------------------------------------------------------------------------------------


def diag_msg(t):
    return {
        'header': {'stamp': t, 'frame_id': ''},
        'status': [
            {
                'level': 1,
                'name': 'redpar: controller',
                'message': 'saturated',
                'hardware_id': 'sim',
                'values': [{'key': 'solve_time_ms', 'value': '0.42'}, {'key': 'k', 'value': ''}],
            },
            {'level': 0, 'name': 'redpar: plant', 'message': 'ok', 'hardware_id': '',
             'values': []},
        ],
    }


def param_event_msg(t):
    return {
        'stamp': t,
        'node': '/redpar_controller',
        'new_parameters': [
            {'name': 'gain', 'value': {'type': 3, 'double_value': 2.5}},
            {
                'name': 'arrays',
                'value': {
                    'type': 9,
                    'byte_array_value': b'\x01\x02\x03',
                    'bool_array_value': [True, False, True],
                    'integer_array_value': [1, -2, 3],
                    'double_array_value': [0.5],
                    'string_array_value': ['a', 'bc'],
                },
            },
        ],
        'changed_parameters': [{'name': 'strategy', 'value': {'type': 4, 'string_value': 'gpc'}}],
        'deleted_parameters': [],
    }


def log_msg(t):
    return {
        'stamp': t,
        'level': 20,
        'name': 'redpar_controller',
        'msg': 'started — GPC, horizon 20',
        'file': 'controller.py',
        'function': 'main',
        'line': 42,
    }


def sample_messages(t):
    """(type, dict) for each message type, at time t [ns]."""
    return {
        JS: R.joint_state_msg(t, R.DRIVE_NAMES, [0.1, 0.2, 0.3, 0.4], [1, 2, 3, 4],
                              [-1.5, 0, 2, 3]),
        JT: R.reference_msg(
            t,
            [[0.1, 0.2, 0.05], [0.11, 0.21, 0.051]],
            [[0.0, 0.1, 0.0], [0.01, 0.1, 0.0]],
            [[0.0, 0.0, 0.2], [0.0, 0.0, 0.2]],
            dt_ns=MS,
        ),
        DIAG: diag_msg(t),
        CLOCK: R.clock_msg(t),
        STRING: {'data': 'hello, redpar'},
        PEVENT: param_event_msg(t),
        LOG: log_msg(t),
    }


def write_full_recording(path, n=300, dt_ns=MS, *, flush_every=None, names_cmd=None, **kw):
    """Write a recording with every topic; returns the expected arrays."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=(n, 4))
    qd = rng.normal(size=(n, 4))
    tau = rng.normal(size=(n, 4))
    tau_cmd = rng.normal(size=(n, 4))
    y = rng.normal(size=(n, 3))
    yd = rng.normal(size=(n, 3))
    ydd = rng.normal(size=(n, 3))
    pose = rng.normal(size=(n, 3))
    vel = rng.normal(size=(n, 3))
    names_cmd = list(names_cmd or R.DRIVE_NAMES)
    perm = [list(R.DRIVE_NAMES).index(nm) for nm in names_cmd]
    sizes = []
    with R.McapRecorder(path, **kw) as rec:
        rec.add_metadata(R.METADATA_NAME, {'strategy': 'gpc', 'dt': 0.001, 'seed': 3})
        cid = {topic: rec.add_channel(topic, typ) for topic, typ in R.TOPIC_TYPES.items()}
        for k in range(n):
            t = T0 + k * dt_ns
            rec.write(cid[R.TOPIC_CLOCK], R.encode(CLOCK, R.clock_msg(t)), t)
            rec.write(
                cid[R.TOPIC_REFERENCE],
                R.encode(JT, R.reference_msg(t, y[k], yd[k], ydd[k])),
                t,
            )
            rec.write(
                cid[R.TOPIC_JOINT_STATES],
                R.encode(JS, R.joint_state_msg(t, R.DRIVE_NAMES, q[k], qd[k], tau[k])),
                t,
            )
            rec.write(
                cid[R.TOPIC_PLATFORM_STATE],
                R.encode(JS, R.joint_state_msg(t, R.COORDINATE_NAMES, pose[k], vel[k])),
                t,
            )
            rec.write(
                cid[R.TOPIC_COMMAND],
                R.encode(JS, R.joint_state_msg(t, names_cmd, effort=tau_cmd[k][perm])),
                t + 1000,
                t + 500,
            )
            if k % 50 == 0:
                rec.write(cid[R.TOPIC_DIAGNOSTICS], R.encode(DIAG, diag_msg(t)), t)
                rec.write(cid[R.TOPIC_ROSOUT], R.encode(LOG, log_msg(t)), t)
            if k == 0:
                rec.write(cid[R.TOPIC_PARAMETER_EVENTS], R.encode(PEVENT, param_event_msg(t)), t)
            if flush_every and (k + 1) % flush_every == 0:
                rec.flush()
                sizes.append(os.path.getsize(path))
        count = rec.message_count
    t = T0 + np.arange(n) * dt_ns
    return {
        't_ns': t, 'q': q, 'qdot': qd, 'effort': tau, 'torque_cmd': tau_cmd, 'y': y, 'ydot': yd,
        'yddot': ydd,
        'pose': pose, 'velocity': vel, 'count': count, 'sizes': sizes,
    }


@pytest.fixture(scope='module')
def full_recording(tmp_path_factory):
    path = tmp_path_factory.mktemp('rec') / 'run.mcap'
    expected = write_full_recording(path)
    return path, expected


def _find_cli(name):
    exe = Path(sys.executable).parent / name
    if exe.exists():
        return str(exe)
    return shutil.which(name)


# --------------------------------------------------------------------------------------
# Core constraints
# --------------------------------------------------------------------------------------


def test_module_imports_no_ros_packages():
    code = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        import redpar_ros.recording
        ros = {{"rclpy", "sensor_msgs", "std_msgs", "trajectory_msgs", "geometry_msgs",
               "diagnostic_msgs", "rosgraph_msgs", "rcl_interfaces", "builtin_interfaces",
               "rosidl_runtime_py", "rosbags", "ament_index_python"}}
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ros)
        print(",".join(bad))
        """
    )
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ''


# --------------------------------------------------------------------------------------
# Message definitions, type hashes, QoS
# --------------------------------------------------------------------------------------


def _share(pkg, name):
    for prefix in R._search_prefixes():
        p = prefix / 'share' / pkg / 'msg' / name
        if p.is_file():
            return p
    raise AssertionError(f'{pkg}/{name} not installed')


def test_message_definition_format_joint_state():
    text = R.message_definition(JS)
    js_msg = _share('sensor_msgs', 'JointState.msg').read_text()
    header = _share('std_msgs', 'Header.msg').read_text()
    time_msg = _share('builtin_interfaces', 'Time.msg').read_text()
    sep = '\n' + '=' * 80 + '\n'
    assert text == (
        js_msg + sep + 'MSG: std_msgs/Header\n' + header + sep + 'MSG: builtin_interfaces/Time\n'
        + time_msg
    )
    assert R.message_definition('sensor_msgs/JointState') == text


def test_message_definition_dependency_order_and_dedup():
    text = R.message_definition(JT)
    msg_lines = [line for line in text.splitlines() if line.startswith('MSG: ')]
    assert msg_lines == [
        'MSG: std_msgs/Header',
        'MSG: builtin_interfaces/Time',
        'MSG: trajectory_msgs/JointTrajectoryPoint',
        'MSG: builtin_interfaces/Duration',
    ]
    # ParameterEvent: Parameter -> ParameterValue, each once; Time once
    msg_lines = [line for line in R.message_definition(PEVENT).splitlines()
                 if line.startswith('MSG:')]
    assert msg_lines == [
        'MSG: builtin_interfaces/Time',
        'MSG: rcl_interfaces/Parameter',
        'MSG: rcl_interfaces/ParameterValue',
    ]


def test_message_definition_errors():
    with pytest.raises(RecordingError, match='invalid message type'):
        R.message_definition('not a type')
    with pytest.raises(RecordingError, match='cannot find'):
        R.message_definition('no_such_pkg/msg/Nothing')


def test_type_hash_matches_json_and_rosbags():
    from rosbags.typesys import get_typestore, Stores

    store = get_typestore(Stores.ROS2_JAZZY)
    for typ in (JS, JT, DIAG, CLOCK, STRING, PEVENT, LOG):
        h = R.type_hash(typ)
        assert h.startswith('RIHS01_') and len(h) == 7 + 64
        assert h == store.hash_rihs01(typ)
    assert R.type_hash(JS) == ('RIHS01_'
                               'a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e')


def test_qos_yaml_format_and_roundtrip():
    text = R.qos_profiles_yaml()
    assert text == textwrap.dedent(
        """\
        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: automatic
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false"""
    )
    assert R.parse_qos_profiles_yaml(text) == [R.DEFAULT_QOS]
    # rmw enum integers (rosbag2 metadata version <= 8) are normalized to names
    old = yaml.safe_dump([dict(R.DEFAULT_QOS, history=1, reliability=2, durability=1,
                               liveliness=1)])
    (p,) = R.parse_qos_profiles_yaml(old)
    assert (p['history'], p['reliability'], p['durability']) == ('keep_last', 'best_effort',
                                                                 'transient_local')
    # rosbags reads it
    from rosbags.interfaces import QosDurability, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    (q,) = parse_qos(R.qos_profiles_yaml(R.TOPIC_QOS[R.TOPIC_ROSOUT]))
    assert q.depth == 1000 and q.durability == QosDurability.TRANSIENT_LOCAL
    assert (q.reliability == QosReliability.RELIABLE
            and (q.lifespan.sec, q.lifespan.nsec) == (10, 0))
    with pytest.raises(RecordingError):
        R.parse_qos_profiles_yaml('- history: keep_last\n  depth: 1\n')  # keys missing
    with pytest.raises(RecordingError):
        R.qos_profile(reliability='sometimes')
    assert R.qos_profiles_yaml([]) == '[]'


# --------------------------------------------------------------------------------------
# CDR encoding
# --------------------------------------------------------------------------------------


def _padding_mask(typ, msg):
    a = R._encode(typ, msg, pad=0x00)
    b = R._encode(typ, msg, pad=0xFF)
    assert len(a) == len(b)
    return a, {i for i in range(len(a)) if a[i] != b[i]}


def _to_plain(obj):
    """Convert numpy arrays -> lists, tuples -> lists (for mcap_ros2's encoder)."""
    if isinstance(obj, dict):
        return {k: _to_plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (list, tuple)):
        return [_to_plain(v) for v in obj]
    return obj


def _expand_times(obj, typ):
    """Replace integer-ns Time fields by {sec, nanosec} dicts (for other encoders)."""
    if typ in (PEVENT, LOG):
        return dict(obj, stamp=R.time_msg(obj['stamp']))
    if typ == DIAG:
        return dict(obj, header=dict(obj['header'], stamp=R.time_msg(obj['header']['stamp'])))
    return obj


@pytest.mark.parametrize('typ', [JS, JT, DIAG, CLOCK, STRING, PEVENT, LOG])
def test_encode_decode_roundtrip_and_other_encoders(typ):
    msg = sample_messages(T0 + 123)[typ]
    data = R.encode(typ, msg)
    assert data[:4] == b'\x00\x01\x00\x00'
    decoded = R.decode(typ, data)
    # re-encoding the decoded object gives the same bytes
    assert R.encode(typ, decoded) == data
    # mcap_ros2's dynamic serializer gives the same bytes
    from mcap_ros2._dynamic import serialize_dynamic

    enc = serialize_dynamic(typ, R.message_definition(typ))[typ]
    assert enc(_to_plain(_expand_times(msg, typ))) == data
    # rosbags deserializes it and serializes it back to the same bytes
    from rosbags.typesys import get_typestore, Stores

    store = get_typestore(Stores.ROS2_JAZZY)
    obj = store.deserialize_cdr(data, typ)
    assert bytes(store.serialize_cdr(obj, typ, little_endian=True)) == data


def _rclpy():
    os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    return pytest.importorskip('rclpy.serialization')


def _rclpy_message(typ, values):
    """Build the rclpy message of type typ from a dict (nested dicts / lists)."""
    import importlib

    pkg, _, name = typ.split('/')
    cls = getattr(importlib.import_module(f'{pkg}.msg'), name)
    msg = cls()
    for field, ftype in cls.get_fields_and_field_types().items():
        if field not in values:
            continue
        v = values[field]
        if (ftype in ('builtin_interfaces/Time', 'builtin_interfaces/Duration')
                and isinstance(v, int)):
            v = R.time_msg(v)
        if isinstance(v, dict):
            v = _rclpy_message(_qualify(ftype), v)
        elif ftype.startswith('sequence<') and '/' in ftype:
            inner = ftype[len('sequence<'):-1]
            v = [_rclpy_message(_qualify(inner), x) for x in v]
        elif ftype == 'sequence<octet>':
            v = [bytes([x]) for x in v]
        elif ftype == 'octet':
            v = bytes([v])
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        setattr(msg, field, v)
    return msg


def _qualify(ftype):
    pkg, name = ftype.split('/')
    return f'{pkg}/msg/{name}'


@pytest.mark.parametrize('typ', [JS, JT, DIAG, CLOCK, STRING, PEVENT, LOG])
def test_cdr_bytes_match_rclpy(typ):
    ser = _rclpy()
    import importlib

    values = sample_messages(T0 + 987_654_321)[typ]
    rmsg = _rclpy_message(typ, values)
    ref = ser.serialize_message(rmsg)
    for source in (values, rmsg):  # from the dict, and from the rclpy message object
        mine, pad = _padding_mask(typ, source)
        # rmw_fastrtps leaves alignment padding uninitialized and appends the slack of
        # its size estimate (e.g. 8 bytes per empty float64 sequence): compare all
        # other bytes exactly.
        assert len(ref) >= len(mine)
        assert len(ref) - len(mine) <= 64
        diff = [i for i in range(len(mine)) if i not in pad and ref[i] != mine[i]]
        assert diff == [], f'bytes differ at {diff[:10]}'
        pkg, _, name = typ.split('/')
        cls = getattr(importlib.import_module(f'{pkg}.msg'), name)
        assert ser.deserialize_message(mine, cls) == rmsg


def test_cdr_bytes_equal_rclpy_without_slack():
    """
    Check that the CDR bytes equal rclpy's without empty float64 sequences.

    Without empty float64 sequences rmw's size estimate is exact: bytes are identical
    except alignment padding.
    """
    ser = _rclpy()
    from sensor_msgs.msg import JointState

    values = R.joint_state_msg(T0 + 5, R.DRIVE_NAMES, [1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12],
                               'base')
    ref = ser.serialize_message(_rclpy_message(JS, values))
    mine, pad = _padding_mask(JS, values)
    assert len(ref) == len(mine)
    assert all(ref[i] == mine[i] for i in range(len(mine)) if i not in pad)
    assert ser.deserialize_message(mine, JointState) == _rclpy_message(JS, values)


def test_encode_errors():
    with pytest.raises(RecordingError, match='nanosec'):
        R.encode(CLOCK, {'clock': {'sec': 1, 'nanosec': -1}})
    with pytest.raises(RecordingError, match='float'):
        R.encode(CLOCK, {'clock': 1.5})
    with pytest.raises(RecordingError, match='position'):
        R.encode(JS, {'position': [[1.0, 2.0]]})
    with pytest.raises(RecordingError, match='name'):
        R.encode(JS, {'name': 'drive_1'})  # a string is not a sequence of strings
    with pytest.raises(RecordingError):
        R.decode(JS, b'\x00\x01\x00\x00\x01')


# --------------------------------------------------------------------------------------
# Writing: structure, rosbags, pymcap-cli doctor, rosbag2 metadata
# --------------------------------------------------------------------------------------


def test_file_structure_and_channel_metadata(full_recording):
    from mcap.reader import make_reader

    path, expected = full_recording
    with open(path, 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert summary.statistics.message_count == expected['count']
        assert summary.statistics.chunk_count >= 1 and summary.chunk_indexes
        assert all(ci.compression == 'zstd' for ci in summary.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)
        topics = {}
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            topics[ch.topic] = schema.name
            assert ch.message_encoding == 'cdr'
            assert schema.encoding == 'ros2msg'
            assert schema.data.decode() == R.message_definition(schema.name)
            assert set(ch.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert ch.metadata['topic_type_hash'] == R.type_hash(schema.name)
            assert R.parse_qos_profiles_yaml(ch.metadata['offered_qos_profiles'])
        assert topics == R.TOPIC_TYPES
        # one schema per type
        assert len(summary.schemas) == len(set(R.TOPIC_TYPES.values()))
        records = list(reader.iter_metadata())
    bag = [m for m in records if m.name == 'rosbag2']
    assert len(bag) == 2  # at open and at close, like rosbag2
    assert set(bag[-1].metadata) == {'serialized_metadata'}
    meta = yaml.safe_load(bag[-1].metadata['serialized_metadata'])
    assert meta['version'] == 9
    assert meta['storage_identifier'] == 'mcap'
    assert meta['ros_distro'] == 'jazzy'
    assert meta['message_count'] == expected['count']
    assert meta['relative_file_paths'] == ['run.mcap']
    assert meta['files'][0]['message_count'] == expected['count']
    assert meta['starting_time']['nanoseconds_since_epoch'] == T0
    by_topic = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert set(by_topic) == set(R.TOPIC_TYPES)
    js = by_topic[R.TOPIC_JOINT_STATES]
    assert js['message_count'] == len(expected['t_ns'])
    assert js['topic_metadata']['type'] == JS
    assert js['topic_metadata']['serialization_format'] == 'cdr'
    assert js['topic_metadata']['type_description_hash'] == R.type_hash(JS)
    assert js['topic_metadata']['offered_qos_profiles'] == [R.DEFAULT_QOS]
    assert meta['custom_data'] is None
    (redpar,) = [m for m in records if m.name == R.METADATA_NAME]
    assert redpar.metadata == {'strategy': 'gpc', 'dt': '0.001', 'seed': '3'}


@pytest.mark.parametrize('store', ['file', 'jazzy'])
def test_rosbags_reads_every_message(full_recording, store):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores

    path, expected = full_recording
    kwargs = {'default_typestore': get_typestore(Stores.ROS2_JAZZY)} if store == 'jazzy' else {}
    n = 0
    with AnyReader([path], **kwargs) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == R.TOPIC_TYPES
        assert reader.message_count == expected['count']
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            n += 1
            if conn.topic == R.TOPIC_COMMAND and n < 20:
                assert list(msg.name) == list(R.DRIVE_NAMES)
        qos = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    assert n == expected['count']
    assert qos[R.TOPIC_ROSOUT][0].depth == 1000


def _doctor(path):
    exe = _find_cli('pymcap-cli')
    if exe is None:
        pytest.skip('pymcap-cli not installed')
    out = subprocess.run(
        [exe, 'doctor', str(path), '--format', 'jsonl'], capture_output=True, text=True
    )
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{')]
    return out, lines


def test_pymcap_doctor_accepts_file(full_recording):
    path, _ = full_recording
    out, lines = _doctor(path)
    errors = [x for x in lines if x.get('severity') == 'error']
    assert out.returncode == 0, out.stdout + out.stderr
    assert errors == []
    (summary,) = [x for x in lines if x.get('type') == 'summary']
    assert summary['errors'] == 0 and summary['complete'] is True
    # plain text output too
    exe = _find_cli('pymcap-cli')
    txt = subprocess.run([exe, 'doctor', str(path)], capture_output=True, text=True)
    assert txt.returncode == 0
    assert ' 0 errors' in txt.stdout


def test_pymcap_doctor_accepts_empty_recording(tmp_path):
    p = tmp_path / 'empty.mcap'
    with R.McapRecorder(p):
        pass
    out, lines = _doctor(p)
    assert out.returncode == 0 and not [x for x in lines if x.get('severity') == 'error']
    p2 = tmp_path / 'nomsg.mcap'
    with R.McapRecorder(p2) as rec:
        rec.add_channel(R.TOPIC_CLOCK, CLOCK)
    out, lines = _doctor(p2)
    assert out.returncode == 0 and not [x for x in lines if x.get('severity') == 'error']
    assert list(R.iter_messages(p2)) == []


def test_recorder_options_and_errors(tmp_path):
    p = tmp_path / 'a.mcap'
    with R.McapRecorder(p, compression='lz4', custom_data={'robot': 'redpar'}) as rec:
        cid = rec.add_channel('/x', STRING, R.qos_profiles_yaml([R.qos_profile(depth=1)]))
        assert rec.add_channel('/x', 'std_msgs/String') == cid
        with pytest.raises(RecordingError, match='already recorded'):
            rec.add_channel('/x', CLOCK)
        with pytest.raises(RecordingError, match='unknown channel'):
            rec.write(99, b'', 0)
        with pytest.raises(RecordingError):
            rec.write(cid, b'', -1)
        with pytest.raises(TypeError):
            rec.write(cid, b'', 1.5)
        with pytest.raises(RecordingError):
            rec.add_metadata('rosbag2', {})
        with pytest.raises(RecordingError):
            rec.add_metadata('redpar', {'x': [1]})
        rec.write(cid, R.encode(STRING, {'data': 'a'}), 5)
        assert rec.channels == {'/x': cid}
    assert rec.closed
    rec.close()  # idempotent
    with pytest.raises(RecordingError, match='closed'):
        rec.write(cid, b'', 0)
    from mcap.reader import make_reader

    with open(p, 'rb') as f:
        reader = make_reader(f)
        assert reader.get_summary().chunk_indexes[0].compression == 'lz4'
        bag = [m for m in reader.iter_metadata() if m.name == 'rosbag2'][-1]
    meta = yaml.safe_load(bag.metadata['serialized_metadata'])
    assert meta['custom_data'] == {'robot': 'redpar'}
    assert meta['topics_with_message_count'][0]['topic_metadata'][
        'offered_qos_profiles'][0]['depth'] == 1
    with pytest.raises(RecordingError, match='compression'):
        R.McapRecorder(tmp_path / 'b.mcap', compression='bz2')


def test_context_manager_finishes_file_on_exception(tmp_path):
    p = tmp_path / 'exc.mcap'
    with pytest.raises(RuntimeError):
        with R.McapRecorder(p) as rec:
            cid = rec.add_channel(R.TOPIC_CLOCK, CLOCK)
            rec.write(cid, R.encode(CLOCK, R.clock_msg(7)), 7)
            raise RuntimeError('boom')
    assert [(t, ln) for t, _, ln, _ in R.iter_messages(p)] == [(R.TOPIC_CLOCK, 7)]


def test_chunks_end_by_size_and_by_log_time(tmp_path):
    from mcap.reader import make_reader

    def chunk_stats(p):
        with open(p, 'rb') as f:
            s = make_reader(f).get_summary()
        return [(ci.message_start_time, ci.message_end_time, ci.uncompressed_size)
                for ci in s.chunk_indexes]

    data = R.encode(STRING, {'data': 'x' * 100})
    p1 = tmp_path / 'time.mcap'
    with R.McapRecorder(p1, chunk_size=10**9, flush_interval_ns=500 * MS) as rec:
        cid = rec.add_channel('/s', STRING)
        for k in range(3001):
            rec.write(cid, data, k * MS)
    chunks = chunk_stats(p1)
    assert len(chunks) == 6
    assert all(end - start == 500 * MS for start, end, _ in chunks[:-1])
    assert chunks[-1][1] - chunks[-1][0] <= 500 * MS
    p2 = tmp_path / 'size.mcap'
    with R.McapRecorder(p2, chunk_size=20_000, flush_interval_ns=None) as rec:
        cid = rec.add_channel('/s', STRING)
        for k in range(1000):
            rec.write(cid, data, k * MS)
    chunks = chunk_stats(p2)
    assert len(chunks) >= 6
    assert all(size < 20_000 + 500 for _, _, size in chunks)


def test_chunk_is_on_disk_after_flush(tmp_path):
    p = tmp_path / 'live.mcap'
    rec = R.McapRecorder(p, flush_interval_ns=None)
    cid = rec.add_channel(R.TOPIC_CLOCK, CLOCK)
    for k in range(10):
        rec.write(cid, R.encode(CLOCK, R.clock_msg(k)), k)
    rec.flush()
    # the file is still open: it has no footer, but recover() finds the chunk
    with pytest.raises(RecordingError, match='recover'):
        R.iter_messages(p)
    res = R.recover(p, tmp_path / 'fixed.mcap')
    assert (res.messages, res.chunks, res.complete) == (10, 1, False)
    rec.close()


def test_thread_safe_writes(tmp_path):
    p = tmp_path / 'threads.mcap'
    n = 400
    with R.McapRecorder(p, chunk_size=4096, flush_interval_ns=MS) as rec:
        ids = [rec.add_channel(f'/t{i}', CLOCK) for i in range(4)]

        def work(cid, offset):
            for k in range(n):
                t = k * MS + offset
                rec.write(cid, R.encode(CLOCK, R.clock_msg(t)), t)

        threads = [threading.Thread(target=work, args=(cid, i)) for i, cid in enumerate(ids)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
    got = {}
    for topic, _, log_ns, msg in R.iter_messages(p):
        assert R.stamp_to_ns(msg.clock) == log_ns
        got.setdefault(topic, []).append(log_ns)
    assert {t: len(v) for t, v in got.items()} == {f'/t{i}': n for i in range(4)}
    out, lines = _doctor(p)
    assert out.returncode == 0


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def test_read_run_arrays(full_recording):
    path, e = full_recording
    run = R.read_run(path, require=R.RUN_TOPICS)
    np.testing.assert_array_equal(run.t_ref_ns, e['t_ns'])
    np.testing.assert_allclose(run.t_ref, e['t_ns'] * 1e-9)
    np.testing.assert_array_equal(run.ref_y, e['y'])
    np.testing.assert_array_equal(run.ref_ydot, e['ydot'])
    np.testing.assert_array_equal(run.ref_yddot, e['yddot'])
    np.testing.assert_array_equal(run.t_state_ns, e['t_ns'])
    np.testing.assert_array_equal(run.pose, e['pose'])
    np.testing.assert_array_equal(run.velocity, e['velocity'])
    np.testing.assert_array_equal(run.t_cmd_ns, e['t_ns'])
    np.testing.assert_array_equal(run.torque_cmd, e['torque_cmd'])
    np.testing.assert_array_equal(run.t_js_ns, e['t_ns'])
    np.testing.assert_array_equal(run.q, e['q'])
    np.testing.assert_array_equal(run.qdot, e['qdot'])
    np.testing.assert_array_equal(run.effort_applied, e['effort'])
    assert run.metadata == {'strategy': 'gpc', 'dt': '0.001', 'seed': '3'}
    assert run.q.shape == (len(e['t_ns']), 4) and run.pose.shape == (len(e['t_ns']), 3)


def test_iter_messages_filters(full_recording):
    path, e = full_recording
    t = e['t_ns']
    msgs = list(R.iter_messages(path, topics=R.TOPIC_JOINT_STATES, start_time_ns=t[10],
                                end_time_ns=t[20]))
    assert [m[2] for m in msgs] == list(t[10:20])
    assert {m[0] for m in msgs} == {R.TOPIC_JOINT_STATES} and {m[1] for m in msgs} == {JS}
    everything = list(R.iter_messages(path))
    assert len(everything) == e['count']
    logs = [m[2] for m in everything]
    assert logs == sorted(logs)
    (pe,) = [m for m in everything if m[0] == R.TOPIC_PARAMETER_EVENTS]
    d = R.message_to_dict(pe[3])
    assert d['new_parameters'][1]['value']['byte_array_value'] == b'\x01\x02\x03'
    assert d['changed_parameters'][0]['value']['string_value'] == 'gpc'


def test_joint_names_matched_by_name(tmp_path):
    p = tmp_path / 'perm.mcap'
    names = ['drive_3', 'drive_1', 'drive_4', 'drive_2']
    e = write_full_recording(p, n=20, names_cmd=names)
    run = R.read_run(p)
    np.testing.assert_array_equal(run.torque_cmd, e['torque_cmd'])


def _write_run_topics(path, *, js_names=R.DRIVE_NAMES, js_pos=(1, 2, 3, 4), skip=(), extra=None,
                      ref_vel=(0, 0, 0), pose=(3, 1, 2), cmd=(1, 2, 3, 4)):
    with R.McapRecorder(path) as rec:
        for topic in R.RUN_TOPICS:
            if topic in skip:
                continue
            typ = R.TOPIC_TYPES[topic]
            cid = rec.add_channel(topic, typ)
            if topic == R.TOPIC_REFERENCE:
                msg = R.reference_msg(0, [1, 2, 3], ref_vel, [0, 0, 0])
            elif topic == R.TOPIC_JOINT_STATES:
                msg = R.joint_state_msg(0, js_names, js_pos)
            elif topic == R.TOPIC_COMMAND:
                msg = R.joint_state_msg(0, R.DRIVE_NAMES, effort=cmd)
            else:
                msg = R.joint_state_msg(0, ['psi', 'x_E', 'y_E'], pose)
            rec.write(cid, R.encode(typ, msg), 0)
        if extra:
            topic, typ, msg = extra
            cid = rec.add_channel(topic, typ)
            rec.write(cid, R.encode(typ, msg), 0)


def test_joint_name_errors(tmp_path):
    ok = tmp_path / 'ok.mcap'
    _write_run_topics(ok)
    run = R.read_run(ok, require=R.RUN_TOPICS)
    np.testing.assert_array_equal(run.pose, [[1, 2, 3]])
    np.testing.assert_array_equal(run.q, [[1, 2, 3, 4]])
    assert np.isnan(run.qdot).all()  # empty velocity -> NaN
    assert np.isnan(run.ref_yddot).sum() == 0

    bad = tmp_path / 'unknown.mcap'
    _write_run_topics(bad, js_names=['drive_1', 'drive_2', 'drive_3', 'drive_5'])
    with pytest.raises(RecordingError, match=r"unknown name\(s\) \['drive_5'\]"
                                             r".*missing name\(s\) \['drive_4'\]"):
        R.read_run(bad)
    missing = tmp_path / 'missing.mcap'
    _write_run_topics(missing, js_names=['drive_1', 'drive_2', 'drive_3'], js_pos=[1, 2, 3])
    with pytest.raises(RecordingError, match='missing name'):
        R.read_run(missing)
    dup = tmp_path / 'dup.mcap'
    _write_run_topics(dup, js_names=['drive_1', 'drive_2', 'drive_3', 'drive_3'])
    with pytest.raises(RecordingError, match='duplicate'):
        R.read_run(dup)
    length = tmp_path / 'length.mcap'
    _write_run_topics(length, js_pos=[1, 2, 3])
    with pytest.raises(RecordingError, match='3 position values for 4 names'):
        R.read_run(length)


def test_non_finite_values(tmp_path):
    """Refused in the reference, the platform state and the commands; kept in the feedback."""
    inf, nan = float('inf'), float('nan')
    for name, kw, match in (
            ('ref', {'ref_vel': [0, inf, 0]},
             r'/redpar/reference: message at stamp 0 ns has non-finite velocities \(y_E = inf\)'),
            ('pose', {'pose': [nan, 1, 2]},
             r'/redpar/platform_state: .* non-finite position \(psi = nan\)'),
            ('cmd', {'cmd': [1, 2, 3, -inf]},
             r'/redpar/command: .* non-finite effort \(drive_4 = -inf\)')):
        p = tmp_path / f'{name}.mcap'
        _write_run_topics(p, **kw)
        with pytest.raises(RecordingError, match=match):
            R.read_run(p)
    p = tmp_path / 'js.mcap'
    _write_run_topics(p, js_pos=[1, nan, 3, 4])
    run = R.read_run(p)
    assert run.js_nonfinite_ns.tolist() == [0] and np.isnan(run.q[0, 1])
    ok = tmp_path / 'ok.mcap'
    _write_run_topics(ok)
    assert R.read_run(ok).js_nonfinite_ns.size == 0


def test_recorder_can_refuse_an_existing_file(tmp_path):
    p = tmp_path / 'precious.mcap'
    p.write_bytes(b'precious')
    with pytest.raises(RecordingError, match='precious.mcap: the file exists'):
        R.McapRecorder(p, overwrite=False)
    assert p.read_bytes() == b'precious'
    with pytest.raises(RecordingError, match='is a directory'):
        R.McapRecorder(tmp_path, overwrite=False)
    new = tmp_path / 'new.mcap'
    with R.McapRecorder(new, overwrite=False) as rec:
        rec.add_channel(R.TOPIC_CLOCK, R.TOPIC_TYPES[R.TOPIC_CLOCK])
    assert new.stat().st_size > 0
    R.McapRecorder(p).close()  # the default: truncated
    assert p.read_bytes()[:8] == b'\x89MCAP0\r\n'


def test_required_topics_and_types(tmp_path):
    p = tmp_path / 'nocmd.mcap'
    _write_run_topics(p, skip=(R.TOPIC_COMMAND,))
    with pytest.raises(RecordingError, match='/redpar/command'):
        R.read_run(p)
    p2 = tmp_path / 'nostate.mcap'
    _write_run_topics(p2, skip=(R.TOPIC_PLATFORM_STATE,))
    run = R.read_run(p2)
    assert run.pose.shape == (0, 3) and run.t_state.shape == (0,)
    with pytest.raises(RecordingError, match='platform_state'):
        R.read_run(p2, require=R.RUN_TOPICS)
    p3 = tmp_path / 'wrongtype.mcap'
    with R.McapRecorder(p3) as rec:
        cid = rec.add_channel(R.TOPIC_COMMAND, STRING)
        rec.write(cid, R.encode(STRING, {'data': 'x'}), 0)
    with pytest.raises(RecordingError, match='expected sensor_msgs/msg/JointState'):
        R.read_run(p3)


def test_not_an_mcap_file(tmp_path):
    p = tmp_path / 'notes.mcap'
    p.write_text('this is not a recording\n' * 10)
    for fn in (R.read_run, R.iter_messages):
        with pytest.raises(RecordingError, match='not an MCAP file'):
            fn(p)
    with pytest.raises(RecordingError, match='not an MCAP file'):
        R.recover(p, tmp_path / 'out.mcap')
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    with pytest.raises(RecordingError):
        R.read_run(empty)
    with pytest.raises(RecordingError, match='no such file'):
        R.read_run(tmp_path / 'missing.mcap')
    with pytest.raises(RecordingError, match='is a directory, not a recording'):
        R.read_run(tmp_path)
    assert issubclass(RecordingError, ValueError)


def test_corrupt_chunk_raises_recording_error(tmp_path, full_recording):
    src, _ = full_recording
    p = tmp_path / 'corrupt.mcap'
    data = bytearray(src.read_bytes())
    from mcap.reader import make_reader

    with open(src, 'rb') as f:
        ci = make_reader(f).get_summary().chunk_indexes[0]
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid:mid + 64] = b'\xff' * 64
    p.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match='corrupt'):
        R.read_run(p)


# --------------------------------------------------------------------------------------
# Truncated files and recovery
# --------------------------------------------------------------------------------------


def test_truncated_file_and_recover(tmp_path):
    from mcap.reader import make_reader

    full = tmp_path / 'full.mcap'
    per_batch = 20
    e = write_full_recording(full, n=400, flush_every=per_batch, flush_interval_ns=None,
                             chunk_size=10**9)
    with open(full, 'rb') as f:
        chunk_indexes = sorted(make_reader(f).get_summary().chunk_indexes,
                               key=lambda c: c.chunk_start_offset)
    assert len(chunk_indexes) == 400 // per_batch
    data = full.read_bytes()
    cut = int(len(data) * 0.7)
    cut_path = tmp_path / 'cut.mcap'
    cut_path.write_bytes(data[:cut])

    with pytest.raises(RecordingError, match='truncated.*recover'):
        R.read_run(cut_path)
    with pytest.raises(RecordingError, match='truncated'):
        R.iter_messages(cut_path)

    complete = [c for c in chunk_indexes if c.chunk_start_offset + c.chunk_length <= cut]
    out = tmp_path / 'recovered.mcap'
    res = R.recover(cut_path, out)
    assert not res.complete and res.detail
    assert res.chunks == len(complete)
    n_rows = len(complete) * per_batch
    run = R.read_run(out, require=R.RUN_TOPICS)
    assert len(run.t_js_ns) == n_rows
    np.testing.assert_array_equal(run.t_js_ns, e['t_ns'][:n_rows])
    np.testing.assert_array_equal(run.q, e['q'][:n_rows])
    np.testing.assert_array_equal(run.torque_cmd, e['torque_cmd'][:n_rows])
    np.testing.assert_array_equal(run.ref_y, e['y'][:n_rows])
    assert run.metadata['strategy'] == 'gpc'
    msgs = list(R.iter_messages(out))
    assert len(msgs) == res.messages
    full_msgs = list(R.iter_messages(full))
    assert [(m[0], m[2]) for m in msgs] == [(m[0], m[2]) for m in full_msgs[: len(msgs)]]
    # channels, QoS and hashes are kept; the rosbag2 metadata is rewritten
    with open(out, 'rb') as f:
        reader = make_reader(f)
        s = reader.get_summary()
        assert {c.topic for c in s.channels.values()} == set(R.TOPIC_TYPES)
        bag = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
    meta = yaml.safe_load(bag[-1].metadata['serialized_metadata'])
    assert meta['message_count'] == res.messages and meta['ros_distro'] == 'jazzy'
    out_doc, lines = _doctor(out)
    assert out_doc.returncode == 0, out_doc.stdout
    # rosbags reads the recovered file
    from rosbags.highlevel import AnyReader

    with AnyReader([out]) as reader:
        assert sum(1 for _ in reader.messages()) == res.messages
    # a complete file is copied whole
    res_full = R.recover(full, tmp_path / 'copy.mcap')
    assert res_full.complete and res_full.messages == e['count']
    with pytest.raises(RecordingError, match='differ'):
        R.recover(full, full)


@pytest.mark.parametrize('fraction', [0.05, 0.33, 0.5, 0.9, 0.999])
def test_recover_any_cut(tmp_path, full_recording, fraction):
    src, e = full_recording
    data = src.read_bytes()
    p = tmp_path / 'cut.mcap'
    p.write_bytes(data[: int(len(data) * fraction)])
    res = R.recover(p, tmp_path / 'out.mcap')
    assert 0 <= res.messages <= e['count']
    got = list(R.iter_messages(tmp_path / 'out.mcap'))
    assert len(got) == res.messages


SIGKILL_CHILD = """
import sys, time
sys.path.insert(0, {root!r})
from redpar_ros import recording as R
rec = R.McapRecorder({path!r})
rec.add_metadata("redpar", {{"strategy": "idc"}})
cid = rec.add_channel(R.TOPIC_JOINT_STATES, "sensor_msgs/msg/JointState")
for k in range({n}):
    t = k * 1_000_000
    rec.write(cid, R.encode("sensor_msgs/msg/JointState",
                            R.joint_state_msg(t, R.DRIVE_NAMES, [k, 0, 0, 0])), t)
print("written", flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not hasattr(signal, 'SIGKILL'), reason='needs SIGKILL')
def test_sigkill_loses_at_most_the_last_chunk(tmp_path):
    path = tmp_path / 'killed.mcap'
    n = 3200  # 3.2 s of log time at 1 kHz, chunks end every 0.5 s of log time
    code = SIGKILL_CHILD.format(root=str(ROOT), path=str(path), n=n)
    proc = subprocess.Popen([sys.executable, '-c', code], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == 'written'
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    with pytest.raises(RecordingError, match='recover'):
        R.read_run(path)
    out = tmp_path / 'recovered.mcap'
    res = R.recover(path, out)
    assert not res.complete
    # at most one flush interval (501 messages at 1 kHz) is lost
    assert n - 501 <= res.messages < n
    got = [R.stamp_to_ns(m.header.stamp) for _, _, _, m in R.iter_messages(out)]
    assert got == [k * MS for k in range(res.messages)]
    first = next(R.iter_messages(out))[3]
    assert list(first.name) == list(R.DRIVE_NAMES)
    meta = {}
    from mcap.reader import make_reader

    with open(out, 'rb') as f:
        for m in make_reader(f).iter_metadata():
            meta.setdefault(m.name, m.metadata)
    assert meta['redpar'] == {'strategy': 'idc'}
