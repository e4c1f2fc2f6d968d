"""
Tests of the nodes' fast raw decoders (nodes.common).

FixedDecoder, feedback_from_raw, command_from_raw, ReferenceDecoder.

The fast path reads the layout the nodes' own FixedEncoders write; any other
message takes the ordinary way (deserialize + the conversion by name), so the
values and the rejection reasons are those of the full conversion, and a
message is never matched by position alone.
"""

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from redpar_ros.loop import reference_window
from redpar_ros.nodes.common import (
    command_decoder,
    command_from_raw,
    COORDINATE_NAMES,
    DRIVE_NAMES,
    feedback_decoder,
    feedback_from_msg,
    feedback_from_raw,
    FixedDecoder,
    joint_state,
    joint_state_encoder,
    MessageError,
    reference_encoder,
    reference_msg,
    reference_window_from_msg,
    ReferenceDecoder,
)
from redpar_ros.trajectory import Trajectory
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

DT = 0.001
STAMP = 1_700_000_000_123_456_789


def full(raw, source):
    """Return what the ordinary way gives: (stamp, feedback) or the MessageError text."""
    msg = deserialize_message(raw, JointState)
    try:
        return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, feedback_from_msg(
            msg, source)
    except MessageError as exc:
        return str(exc)


def same(a, b):
    if isinstance(a, str) or isinstance(b, str):
        return a == b
    return a[0] == b[0] and all((x is None and y is None) or
                                (x.tobytes() == y.tobytes()) for x, y in zip(a[1], b[1]))


def via_raw(raw, source, decoder):
    try:
        return feedback_from_raw(raw, source, decoder)
    except MessageError as exc:
        return str(exc)


@pytest.mark.parametrize('source', ['encoders', 'ground_truth'])
def test_the_plants_layout_takes_the_fast_path_and_equals_the_full_conversion(source):
    rng = np.random.default_rng(1)
    if source == 'encoders':
        enc, n = joint_state_encoder(DRIVE_NAMES), 12
    else:
        enc, n = joint_state_encoder(COORDINATE_NAMES, ('position', 'velocity')), 6
    dec = feedback_decoder(source)
    for _ in range(20):
        v = rng.normal(size=n) * 10.0 ** rng.integers(-8, 4)
        raw = enc(STAMP + int(rng.integers(10**9)), v)
        fast = dec(raw)
        assert fast is not None and fast[1].tobytes() == v.tobytes()
        assert same(via_raw(raw, source, dec), full(raw, source))


def drive_msg(names=DRIVE_NAMES, position=None, velocity=None, effort=None, frame=''):
    v = np.arange(1.0, 13.0)
    msg = joint_state(STAMP, names, v[:4] if position is None else position,
                      v[4:8] if velocity is None else velocity,
                      v[8:] if effort is None else effort)
    msg.header.frame_id = frame
    return serialize_message(msg)


@pytest.mark.parametrize('raw', [
    drive_msg(names=list(reversed(DRIVE_NAMES))),                     # other order: by name
    drive_msg(frame='base'),                                         # another frame id
    drive_msg(effort=[]),                                            # effort is optional
    drive_msg(names=['drive_1', 'drive_2', 'drive_3', 'drive_9']),   # unknown joint
    drive_msg(names=['drive_1', 'drive_2', 'drive_3']),               # missing joint
    drive_msg(position=[1.0, 2.0, 3.0]),                             # wrong length
    drive_msg(velocity=[1.0, np.nan, 3.0, 4.0]),                     # not finite
    drive_msg(effort=[1.0, 2.0, np.inf, 4.0]),                       # not finite
], ids=['reordered', 'frame_id', 'no_effort', 'unknown', 'missing', 'length', 'nan', 'inf'])
def test_other_messages_are_converted_by_name_with_the_same_reasons(raw):
    dec = feedback_decoder('encoders')
    assert same(via_raw(raw, 'encoders', dec), full(raw, 'encoders'))


def test_a_message_of_the_plants_shape_with_other_names_is_not_matched_by_position():
    dec = feedback_decoder('encoders')
    names = ['drive_4', 'drive_2', 'drive_3', 'drive_1']  # same lengths, other order
    raw = drive_msg(names=names)
    assert dec(raw) is None
    stamp, (q, _, _, _) = feedback_from_raw(raw, 'encoders', dec)
    assert q.tolist() == [4.0, 2.0, 3.0, 1.0]  # drive_1 is the 4th value sent
    nan = joint_state_encoder(DRIVE_NAMES)(STAMP, np.r_[np.nan, np.ones(11)])
    with pytest.raises(MessageError, match=r"position of \['drive_1'\] is not finite"):
        feedback_from_raw(nan, 'encoders', dec)


def test_garbage_is_a_message_error():
    for dec, fn in ((feedback_decoder('encoders'), lambda r, d: feedback_from_raw(
            r, 'encoders', d)), (command_decoder(), command_from_raw)):
        with pytest.raises(MessageError, match='not a sensor_msgs/JointState'):
            fn(b'\x00\x01\x00\x00' + b'\xff' * 7, dec)


def test_commands():
    enc, dec = joint_state_encoder(DRIVE_NAMES, ('effort',)), command_decoder()
    u = np.array([0.5, -1.25, 3e-7, 42.0])
    assert command_from_raw(enc(STAMP, u), dec)[0] == STAMP
    assert command_from_raw(enc(STAMP, u), dec)[1].tobytes() == u.tobytes()
    other = serialize_message(joint_state(STAMP, list(reversed(DRIVE_NAMES)), effort=u))
    assert dec(other) is None
    assert command_from_raw(other, dec)[1].tolist() == u[::-1].tolist()
    for msg, reason in ((joint_state(STAMP, DRIVE_NAMES, effort=u[:3]), 'effort has 3 values'),
                        (joint_state(STAMP, DRIVE_NAMES, effort=[1, 2, np.nan, 4]),
                         r"effort of \['drive_3'\] is not finite"),
                        (joint_state(STAMP, ['a', 'b', 'c', 'd'], effort=u),
                         'unknown joint')):
        with pytest.raises(MessageError, match=reason):
            command_from_raw(serialize_message(msg), dec)


def test_fixed_decoder_reads_what_the_encoder_wrote():
    enc = joint_state_encoder(DRIVE_NAMES, ('position', 'effort'))
    dec = FixedDecoder(enc)
    v = np.linspace(-1, 1, 8)
    stamp, got = dec(enc(5 * 10**9 + 7, v))
    assert stamp == 5 * 10**9 + 7 and got.tobytes() == v.tobytes()
    assert dec(enc(1, v)[:-1]) is None and dec(enc(1, v) + b'\0') is None
    assert dec._values is not None                  # one struct unpack, not numpy
    signed = np.array([-0.0, 0.0, 5e-324, -1e308, 1e308, 1.0, -1.0, 2.0])
    assert dec(enc(1, signed))[1].tobytes() == signed.tobytes()   # bit for bit
    for bad in (np.inf, -np.inf, np.nan):
        w = v.copy()
        w[5] = bad
        assert dec(enc(1, w)) is None                   # the full path names the field


@pytest.mark.parametrize('preview', [0, 10, 14])
def test_reference_decoder_equals_the_full_parse_bit_for_bit(preview):
    traj = Trajectory.default(dt=DT)
    dec = ReferenceDecoder(DT)
    for i, k in enumerate((-5, 0, 700, 3000)):
        w = reference_window(traj, k, preview)
        raw = reference_encoder(len(w.t), DT)(STAMP + k * 10**6, np.concatenate(
            [w.y.ravel(), w.ydot.ravel(), w.yddot.ravel()]))
        a = dec(raw)
        b = reference_window_from_msg(deserialize_message(raw, JointTrajectory), DT)
        assert a[0] == b[0]
        for f in ('t', 'y', 'ydot', 'yddot'):
            assert getattr(a[1], f).tobytes() == getattr(b[1], f).tobytes(), f
        assert len(dec._layouts) == 1  # learnt from the first, the fast path afterwards


def test_reference_decoder_falls_back_with_the_reasons():
    traj = Trajectory.default(dt=DT)
    w = reference_window(traj, 100, 4)
    dec = ReferenceDecoder(DT)
    good = reference_encoder(len(w.t), DT)(STAMP, np.concatenate(
        [w.y.ravel(), w.ydot.ravel(), w.yddot.ravel()]))
    dec(good)
    assert len(dec._layouts) == 1
    # same size, other names: the fast path refuses it, the full parse matches by name
    msg = deserialize_message(good, JointTrajectory)
    msg.joint_names = ['psi', 'x_E', 'y_E']
    for p in msg.points:
        p.positions = [p.positions[2], p.positions[0], p.positions[1]]
        p.velocities = [p.velocities[2], p.velocities[0], p.velocities[1]]
        p.accelerations = [p.accelerations[2], p.accelerations[0], p.accelerations[1]]
    _, win = dec(serialize_message(msg))
    assert win.y.tobytes() == w.y.tobytes()
    bad = reference_msg(STAMP, w, DT)
    bad.points[2].velocities = [0.0, float('nan'), 0.0]
    with pytest.raises(MessageError, match='velocities of .* is not finite'):
        dec(serialize_message(bad))
    bad = reference_msg(STAMP, w, DT)
    bad.points[1].time_from_start.nanosec = 2_000_000
    with pytest.raises(MessageError, match='point 1 has time_from_start'):
        dec(serialize_message(bad))
    with pytest.raises(MessageError, match='not a trajectory_msgs/JointTrajectory'):
        dec(b'\x00\x01\x00\x00\xff')


def test_log_throttle_logs_once_per_period_and_key():
    """Throttled logging without rclpy's per-call caller look-up (~265 us a call)."""
    from redpar_ros.nodes.common import LogThrottle, Rejections
    calls, now = [], [0.0]

    class Logger:
        def warn(self, text):
            calls.append(('warn', text))

        def error(self, text):
            calls.append(('error', text))
    log = LogThrottle(Logger(), 1.0, clock=lambda: now[0])
    formatted = []
    for i in range(1000):  # 1 kHz for 1 s, two keys
        now[0] = i * 1e-3
        log('warn', 'a', 'first')
        log('error', 'b', lambda: formatted.append(i) or f'b {i}')
    now[0] = 1.0
    log('warn', 'a', 'again')
    assert calls == [('warn', 'first'), ('error', 'b 0'), ('warn', 'again')]
    assert formatted == [0] and log.suppressed == 1998
    once = LogThrottle(Logger(), math.inf, clock=lambda: now[0])
    now[0] = 1e9
    assert once('error', 'k', 'x') and not once('error', 'k', 'x')

    class Node:
        def get_logger(self):
            return Logger()
    rej = Rejections(Node())
    for _ in range(50):
        rej('/t', 'bad')
    assert rej.counts == {'/t': 50} and rej.log.suppressed == 49
    # an rclpy logger refuses a call site that changes severity: each level has its own
    import rclpy.logging
    real = LogThrottle(rclpy.logging.get_logger('test_log_throttle'), 0.0)
    for level in ('warn', 'error', 'info', 'debug', 'warn', 'error'):
        assert real(level, level, f'{level} message')
