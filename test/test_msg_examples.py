"""
msg_examples/<topic>.yaml load into their message types and pass the nodes' conversions.

The loader follows ``rosidl_runtime_py.set_message_fields`` (what ``ros2 topic
pub TOPIC TYPE "$(cat FILE)"`` calls; rosidl_runtime_py itself is not
installed here): a sequence of primitives becomes ``array.array``, a byte
field ``bytes(value)``, a nested message is filled recursively, and a list of
messages element by element; unknown field names raise. Then the conversion
the receiving node applies must accept the message. The rejections of bad
messages (wrong names, lengths, non-finite values) are pinned here too.
"""

import array
import importlib
import math
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from redpar_ros.nodes import common
from redpar_ros.nodes.common import (
    COORDINATE_NAMES,
    DRIVE_NAMES,
    feedback_from_msg,
    joint_state,
    joint_state_encoder,
    joint_values,
    MessageError,
    reference_encoder,
    reference_msg,
    reference_window_from_msg,
)
from redpar_ros.recording import TOPIC_TYPES
from redpar_ros.trajectory import Trajectory
import yaml

EXAMPLES = Path(__file__).resolve().parent.parent / 'msg_examples'
FILES = {'/redpar/reference': 'redpar_reference.yaml',
         '/redpar/joint_states': 'redpar_joint_states.yaml',
         '/redpar/command': 'redpar_command.yaml',
         '/redpar/platform_state': 'redpar_platform_state.yaml',
         '/diagnostics': 'diagnostics.yaml',
         '/clock': 'clock.yaml'}
DT = 0.001


def message_class(type_name):
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


def set_fields(msg, values):
    """Fill ``msg`` from a dict, the way rosidl_runtime_py.set_message_fields does."""
    if not isinstance(values, dict):
        raise TypeError(f'value {values!r} is expected to be a dictionary')
    slots = dict(zip(msg.get_fields_and_field_types(), msg.SLOT_TYPES))
    for name, value in values.items():
        field = getattr(msg, name)  # AttributeError for an unknown field
        kind = type(field)
        if kind is array.array:
            new = array.array(field.typecode, value)
        elif kind is type(value):
            new = value
        else:
            try:
                new = kind(value)
            except TypeError:
                new = kind()
                set_fields(new, value)
        elem = getattr(slots[name], 'value_type', None)
        if elem is not None and hasattr(elem, 'namespaces'):
            cls = getattr(importlib.import_module('.'.join(elem.namespaces)), elem.name)
            for i, item in enumerate(new):
                sub = cls()
                set_fields(sub, item)
                new[i] = sub
        if kind is bytes and len(new) != 1:
            raise TypeError(f'{name}: a byte field needs one value, got {value!r}')
        setattr(msg, name, new)
    return msg


def load(topic):
    with open(EXAMPLES / FILES[topic]) as fh:
        return set_fields(message_class(TOPIC_TYPES[topic])(), yaml.safe_load(fh))


def test_one_example_per_topic():
    for topic, name in FILES.items():
        assert (EXAMPLES / name).is_file(), name
        assert 'ros2 topic pub' in (EXAMPLES / name).read_text()
    assert sorted(p.name for p in EXAMPLES.glob('*.yaml')) == sorted(FILES.values())


def test_unknown_fields_are_refused_by_the_loader():
    with pytest.raises(AttributeError):
        set_fields(message_class('sensor_msgs/msg/JointState')(), {'efforts': [1.0]})


def test_reference_example():
    stamp, window = reference_window_from_msg(load('/redpar/reference'), DT)
    assert stamp == 1_000_000_000 and window.y.shape == (3, 3)
    traj = Trajectory.default(dt=DT)
    ref = traj.window(1000, 2)
    assert np.allclose(window.y, ref.y, atol=1e-12) and np.allclose(window.yddot, ref.yddot,
                                                                    atol=1e-12)


def test_joint_states_example():
    q, qd, effort, truth = feedback_from_msg(load('/redpar/joint_states'), 'encoders')
    assert q.shape == qd.shape == effort.shape == (4,) and truth is None
    from redpar_ros.model import RobotModel
    pose = RobotModel.default().platform_pose(q)
    assert np.allclose(pose, [-0.075023678716, 0.025950657873, 0.079862782739], atol=1e-9)


def test_command_example():
    msg = load('/redpar/command')
    u = joint_values(msg.name, DRIVE_NAMES, {'effort': msg.effort}, ('effort',))['effort']
    assert u.shape == (4,) and np.all(np.abs(u) < 20.0)


def test_platform_state_example():
    *_, truth = feedback_from_msg(load('/redpar/platform_state'), 'ground_truth')
    assert truth.shape == (6,)


def test_diagnostics_and_clock_examples():
    diag = load('/diagnostics')
    assert diag.status[0].level == common.OK and diag.status[0].values[0].key == 'strategy'
    assert common.stamp_ns(load('/clock').clock) == 1_000_000_000


# ---------------------------------------------------------------- rejections
def js(names, **fields):
    return joint_state(0, names, **fields)


@pytest.mark.parametrize('msg, match', [
    (js(['drive_1', 'drive_2', 'drive_3'], effort=[1.0] * 3), r"missing joint\(s\) \['drive_4'\]"),
    (js(list(DRIVE_NAMES) + ['drive_5'], effort=[1.0] * 5), r"unknown joint\(s\) \['drive_5'\]"),
    (js(['drive_1', 'drive_1', 'drive_3', 'drive_4'], effort=[1.0] * 4), 'repeated joint names'),
    (js(['x_E', 'drive_2', 'drive_3', 'drive_4'], effort=[1.0] * 4),
     r"unknown joint\(s\) \['x_E'\]; missing joint\(s\) \['drive_1'\]"),
    (js(DRIVE_NAMES, effort=[1.0] * 3), 'effort has 3 values for 4 joints'),
    (js(DRIVE_NAMES, effort=[1.0, math.nan, 1.0, math.inf]),
     r"effort of \['drive_2', 'drive_4'\] is not finite"),
    (js(DRIVE_NAMES), 'effort has 0 values for 4 joints'),
])
def test_bad_commands_are_rejected_with_the_reason(msg, match):
    with pytest.raises(MessageError, match=match):
        joint_values(msg.name, DRIVE_NAMES, {'effort': msg.effort}, ('effort',))


def test_joints_are_matched_by_name():
    msg = js(['drive_3', 'drive_1', 'drive_4', 'drive_2'], position=[3.0, 1.0, 4.0, 2.0],
             velocity=[30.0, 10.0, 40.0, 20.0])
    q, qd, effort, _ = feedback_from_msg(msg, 'encoders')
    assert q.tolist() == [1.0, 2.0, 3.0, 4.0] and qd.tolist() == [10.0, 20.0, 30.0, 40.0]
    assert effort is None
    with pytest.raises(MessageError, match='velocity has 0 values'):
        feedback_from_msg(js(DRIVE_NAMES, position=[0.0] * 4), 'encoders')


def _reference(n=3, **change):
    traj = Trajectory.default(dt=DT)
    msg = reference_msg(5, traj.window(100, n - 1), DT)
    for key, value in change.items():
        if key == 'joint_names':
            msg.joint_names = value
        else:
            i, field, v = value
            setattr(msg.points[i], field, v)
    return msg


@pytest.mark.parametrize('msg, match', [
    (_reference(joint_names=['x_E', 'y_E', 'phi']), r"unknown joint\(s\) \['phi'\]"),
    (_reference(p=(1, 'positions', [0.0, 0.0])), 'point 1: positions has 2 values for 3'),
    (_reference(p=(2, 'accelerations', [0.0, math.nan, 0.0])),
     r"accelerations of \['y_E'\] is not finite"),
    (_reference(p=(1, 'velocities', [])), 'point 1: velocities has 0 values'),
    (_reference(p=(2, 'time_from_start', common.DurationMsg(sec=0, nanosec=3_000_000))),
     'point 2 has time_from_start 0.003000 s, expected 0.002000 s'),
])
def test_bad_references_are_rejected_with_the_reason(msg, match):
    with pytest.raises(MessageError, match=match):
        reference_window_from_msg(msg, DT)


def test_empty_reference_is_rejected():
    msg = _reference()
    msg.points = []
    with pytest.raises(MessageError, match='no points'):
        reference_window_from_msg(msg, DT)


# ---------------------------------------------------------------- fast encoders
def test_fixed_encoders_equal_the_ordinary_messages():
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory
    traj = Trajectory.default(dt=DT)
    w = traj.window(1234, 10)
    enc = reference_encoder(11, DT)
    data = enc(1_797_000_000_123_456_789, np.concatenate([w.y.ravel(), w.ydot.ravel(),
                                                          w.yddot.ravel()]))
    assert deserialize_message(data, JointTrajectory) == reference_msg(
        1_797_000_000_123_456_789, w, DT)
    rng = np.random.default_rng(1)
    v = rng.normal(size=12)
    enc = joint_state_encoder(DRIVE_NAMES)
    assert deserialize_message(enc(42, v), JointState) == joint_state(
        42, DRIVE_NAMES, v[:4], v[4:8], v[8:])
    enc = joint_state_encoder(COORDINATE_NAMES, ('position', 'velocity'))
    assert deserialize_message(enc(7, v[:6]), JointState) == joint_state(
        7, COORDINATE_NAMES, v[:3], v[3:6])
