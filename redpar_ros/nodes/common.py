"""What the nodes share: QoS profiles, message <-> array conversions, diagnostics, parameters.

QoS, chosen here and nowhere else (one profile per kind of stream):

==================  =========================================================
``LOOP_QOS``        ``/redpar/reference``, ``/redpar/joint_states``,
                    ``/redpar/command``, ``/redpar/platform_state``: best effort,
                    keep last 1, volatile. A sample that comes late is worth
                    nothing (the next one supersedes it), so it is never resent
                    and never queued. Publishers offer a deadline of
                    ``LOOP_DEADLINE`` and count missed deadlines (a stalled
                    loop). Subscriptions request no deadline, so any publisher
                    can connect (``ros2 topic pub``, ``ros2 bag play``); the
                    nodes watch their inputs with their own steady-clock
                    timeouts (``command_timeout``, ``feedback_timeout``).
``CLOCK_QOS``       ``/clock``: keep last 1, volatile, reliable: it matches
                    the best-effort subscription of rclpy's/rclcpp's time
                    source and reliable ones (a recorder) alike.
``DIAGNOSTICS_QOS`` ``/diagnostics``: reliable, keep last 10, volatile, like
                    diagnostic_updater: 2 Hz, every report counts.
==================  =========================================================

Conversions match joints by name and return arrays in the canonical order
(drives ``drive_1..drive_4``, coordinates ``x_E, y_E, psi``); an unknown,
missing or repeated name, a wrong length or a non-finite value raises
:class:`MessageError` with the reason, and nothing is applied.
"""

from __future__ import annotations

import array
import collections
import math
import struct
import time
from types import SimpleNamespace

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from redpar_ros.controllers import CONTROLLERS
from redpar_ros.loop import shift_window
from redpar_ros.recording import encode
from redpar_ros.recording import (COORDINATE_NAMES, DRIVE_NAMES, TOPIC_CLOCK, TOPIC_COMMAND,
                                  TOPIC_DIAGNOSTICS, TOPIC_JOINT_STATES, TOPIC_PLATFORM_STATE,
                                  TOPIC_REFERENCE)
from redpar_ros.trajectory import ReferenceWindow

__all__ = ["LOOP_QOS", "CLOCK_QOS", "DIAGNOSTICS_QOS", "LOOP_DEADLINE", "DIAGNOSTICS_PERIOD",
           "MessageError", "DRIVE_NAMES", "COORDINATE_NAMES", "TOPIC_CLOCK", "TOPIC_COMMAND",
           "TOPIC_DIAGNOSTICS", "TOPIC_JOINT_STATES", "TOPIC_PLATFORM_STATE", "TOPIC_REFERENCE",
           "OK", "WARN", "ERROR", "steady_clock", "loop_publisher", "loop_subscription",
           "stamp_ns", "time_msg", "joint_values", "joint_state", "reference_msg",
           "reference_window_from_msg", "diagnostic_status", "worst", "declare",
           "descriptor", "strategy_parameters", "declare_strategy_parameters", "to_ros",
           "Rejections", "ReferenceInput", "FixedEncoder", "joint_state_encoder",
           "reference_encoder", "feedback_from_msg", "cycle_values", "switch_values",
           "spec_descriptor", "diagnostic_array", "diagnostics_publisher", "declare_all",
           "DEADLINES_MISSED", "create", "PolledInput", "latency_values"]

LOOP_DEADLINE = 0.1
"""Offered deadline of the loop topics [s]: 100 periods at 1 kHz, a stall."""
DIAGNOSTICS_PERIOD = 0.5
"""Period of the /diagnostics reports [s] (2 Hz)."""

LOOP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)
_LOOP_PUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE,
                           deadline=Duration(seconds=LOOP_DEADLINE))
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)

OK, WARN, ERROR = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR


class MessageError(ValueError):
    """A message the node refuses (nothing of it is applied); the text says why."""


def create(cls, name, **kwargs):
    """Build the node ``cls(**kwargs)`` for a ``main()``.

    Returns ``(node, None)``, or ``(None, exit code)``: 1 with a one-line
    fatal log for a bad parameter or file (ValueError, OSError), 0 when
    SIGINT/SIGTERM came while it was starting. Other errors propagate.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    try:
        return cls(**kwargs), None
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:  # noqa: BLE001 - sorted below
        if rclpy.ok() and not isinstance(exc, (ValueError, OSError)):
            raise
        code = 1 if rclpy.ok() else 0
        if code:
            rclpy.logging.get_logger(name).fatal(f"cannot start: {exc}")
    rclpy.try_shutdown()
    return None, code


def run_node(cls, name, args=None, until=None, linger=0.25):
    """The standard ``main()`` shell of a node: init, create, spin, clean shutdown.

    Spins until SIGINT/SIGTERM, or until the future ``until(node)`` completes
    when given; then goes on spinning for ``linger`` seconds, so that the last
    messages (best effort: sent once) leave the process before it exits and
    late requests are still answered. Returns the exit code: 0, or 1 for a bad
    parameter or file. SIGINT and SIGTERM end it without a traceback.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    rclpy.init(args=args)
    node, code = create(cls, name)
    if node is None:
        return code
    try:
        if until is None:
            rclpy.spin(node)
        else:
            rclpy.spin_until_future_complete(node, until(node))
            end = time.monotonic() + linger
            while rclpy.ok() and time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=max(0.0, end - time.monotonic()))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001
        if rclpy.ok():  # not a callback caught by the SIGINT/SIGTERM shutdown: a real error
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def steady_clock():
    """A steady (monotonic) clock for the real-time timers."""
    return Clock(clock_type=ClockType.STEADY_TIME)


# ------------------------------------------------------------------------- QoS
DEADLINES_MISSED = collections.Counter()
"""Offered deadlines missed, by topic (this process's loop publishers)."""


def loop_publisher(node, msg_type, topic):
    """Publisher of a loop topic; missed deadlines are counted in :data:`DEADLINES_MISSED`."""
    events = PublisherEventCallbacks(
        deadline=lambda info: DEADLINES_MISSED.update({topic: info.total_count_change}),
        incompatible_qos=lambda info: node.get_logger().warn(
            f"{topic}: a subscription requests an incompatible QoS "
            f"(policy {info.last_policy_kind})", throttle_duration_sec=5.0))
    return node.create_publisher(msg_type, topic, _LOOP_PUB_QOS, event_callbacks=events)


def loop_subscription(node, msg_type, topic, callback, raw=False):
    """Subscription of a loop topic (best effort, keep last 1, no deadline requested).

    ``raw``: the callback gets the serialized bytes (deserialize only when needed).
    """
    events = SubscriptionEventCallbacks(
        incompatible_qos=lambda info: node.get_logger().warn(
            f"{topic}: a publisher offers an incompatible QoS "
            f"(policy {info.last_policy_kind})", throttle_duration_sec=5.0))
    return node.create_subscription(msg_type, topic, callback, LOOP_QOS,
                                    event_callbacks=events, raw=raw)


class PolledInput:
    """The newest message of a loop topic, taken when the node asks for it.

    For inputs a node needs only at its own cycle (the plant's command at its
    tick, the controller's reference when the preview runs out): the
    subscription lives on a hidden helper node (``_<node>_<topic>``) that no
    executor spins, so a message costs no executor wake-up (~0.1-0.25 ms of
    Python each at 1 kHz); DDS keeps the newest one (keep last 1) until
    :meth:`take`. The helper node is destroyed with the context.
    """

    def __init__(self, node, msg_type, topic, raw=False):
        import rclpy
        name = f"_{node.get_name()}_{topic.strip('/').replace('/', '_')}"
        self._node = rclpy.create_node(name, context=node.context, enable_rosout=False,
                                       start_parameter_services=False)
        self._sub = self._node.create_subscription(msg_type, topic, lambda _msg: None,
                                                   LOOP_QOS, raw=raw)
        node.context.on_shutdown(self._node.destroy_node)

    def take(self):
        """The newest message since the last take (bytes when raw), or None."""
        sub = self._sub
        with sub.handle:
            info = sub.handle.take_message(sub.msg_type, sub.raw)
        return None if info is None else info[0]


# ------------------------------------------------------------------------- time
def stamp_ns(stamp):
    """builtin_interfaces/Time -> integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def time_msg(ns):
    """Integer nanoseconds -> builtin_interfaces/Time."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return TimeMsg(sec=sec, nanosec=nsec)


def _doubles(values):
    return array.array("d", np.asarray(values, float).tobytes())


# ------------------------------------------------------------------------- joints
def _order(names, expected):
    """Indices that put ``names`` in the order ``expected``; MessageError when they differ."""
    names = list(names)
    if len(set(names)) != len(names):
        raise MessageError(f"repeated joint names in {names}")
    unknown = [n for n in names if n not in expected]
    missing = [n for n in expected if n not in names]
    if unknown or missing:
        parts = ([f"unknown joint(s) {unknown}"] if unknown else []) + (
            [f"missing joint(s) {missing}"] if missing else [])
        raise MessageError(f"{'; '.join(parts)} (expected {list(expected)})")
    return [names.index(e) for e in expected]


def _check_finite(field, arr, expected, where=""):
    bad = np.flatnonzero(~np.isfinite(arr))
    if len(bad):
        joints = sorted({expected[i % len(expected)] for i in bad})
        raise MessageError(f"{where}{field} of {joints} is not finite")


def joint_values(names, expected, fields, required=()):
    """Values of a joint message in the canonical order ``expected``.

    Parameters
    ----------
    names : sequence of str
        The message's joint names.
    expected : sequence of str
        The canonical names, in order.
    fields : dict
        Field name -> sequence of values, one per name (or empty).
    required : tuple of str
        Fields that must not be empty.

    Returns
    -------
    dict
        Field name -> (len(expected),) ndarray, or None for an empty optional field.

    Raises
    ------
    MessageError
        Naming the unknown, missing or repeated joints, the field with a wrong
        number of values or the joints whose value is not finite.
    """
    order = _order(names, expected)
    out = {}
    for field, values in fields.items():
        if len(values) == 0 and field not in required:
            out[field] = None
            continue
        if len(values) != len(order):
            raise MessageError(f"{field} has {len(values)} values for {len(order)} joints")
        arr = np.asarray(values, float)[order]
        _check_finite(field, arr, expected)
        out[field] = arr
    return out


def feedback_from_msg(msg, source):
    """State feedback of a JointState: (q, qdot, effort, truth), arrays or None.

    ``source`` ``encoders``: /redpar/joint_states (q, qdot required, effort
    optional); ``ground_truth``: /redpar/platform_state, truth = (pose, velocity) (6,).
    """
    if source == "encoders":
        v = joint_values(msg.name, DRIVE_NAMES, {"position": msg.position, "velocity":
                         msg.velocity, "effort": msg.effort}, ("position", "velocity"))
        return v["position"], v["velocity"], v["effort"], None
    v = joint_values(msg.name, COORDINATE_NAMES, {"position": msg.position,
                     "velocity": msg.velocity}, ("position", "velocity"))
    return None, None, None, np.concatenate([v["position"], v["velocity"]])


def joint_state(stamp, names, position=(), velocity=(), effort=()):
    """sensor_msgs/JointState with ``header.stamp`` = ``stamp`` [ns]."""
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = (_doubles(position), _doubles(velocity),
                                              _doubles(effort))
    return msg


class FixedEncoder:
    """Fast serialization of messages of one fixed shape (names and lengths fixed).

    ``build(stamp, values)`` makes the message the ordinary way from a stamp
    [ns] and a flat array of ``n`` doubles. It is built and serialized once
    with sentinel values; their byte offsets in the CDR data are where the
    values go. Afterwards a message costs a copy of the template, the stamp and
    a few numpy stores instead of building an rclpy message and converting it
    (~5 us against ~150 us for a 11-point reference). ``pub.publish(bytes)``
    publishes it; deserialized, it equals ``build(stamp, values)`` (tested).
    """

    _SEC, _NSEC = 0x5A5A5A5A, 0x3A5A5A5A  # stamp sentinel (nanosec < 1e9)

    def __init__(self, build, n):
        sentinels = (np.arange(n, dtype=np.uint64) + np.uint64(0x7FE5A5A5A5A50000)).view("<f8")
        msg = build(self._SEC * 1_000_000_000 + self._NSEC, sentinels)
        # The exact CDR bytes (zero padding, no trailing slack): rclpy's
        # serialize_message leaves padding uninitialised and adds slack bytes,
        # which strict readers (rosbags) of a recording refuse.
        module = type(msg).__module__.split(".")[0]
        data = encode(f"{module}/msg/{type(msg).__name__}", msg)
        self._stamp = self._find(data, struct.pack("<iI", self._SEC, self._NSEC))
        offsets = np.array([self._find(data, v.tobytes()) for v in sentinels], dtype=np.int64)
        self.template = bytearray(data)
        if len(offsets) and np.all(offsets % 8 == offsets[0] % 8):
            self._base = int(offsets[0] % 8)
            self._idx = (offsets - self._base) // 8
        else:  # pragma: no cover - CDR aligns doubles to 8 bytes
            raise ValueError("doubles of the message are not 8-byte aligned alike")
        self.n = n

    @staticmethod
    def _find(data, pattern):
        at = data.find(pattern)
        if at < 0 or data.find(pattern, at + 1) >= 0:
            raise ValueError("sentinel not found exactly once in the serialized message")
        return at

    def __call__(self, stamp, values):
        """CDR bytes of ``build(stamp, values)``; ``values`` (n,) doubles."""
        buf = bytearray(self.template)
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        struct.pack_into("<iI", buf, self._stamp, sec, nsec)
        view = np.frombuffer(buf, dtype="<f8", offset=self._base,
                             count=(len(buf) - self._base) // 8)
        view[self._idx] = values
        return bytes(buf)


def joint_state_encoder(names, fields=("position", "velocity", "effort")):
    """FixedEncoder of a JointState of ``names``; values = the fields concatenated."""
    m = len(names)

    def build(stamp, v):
        return joint_state(stamp, names, **{f: v[i * m:(i + 1) * m]
                                            for i, f in enumerate(fields)})
    return FixedEncoder(build, m * len(fields))


def reference_encoder(rows, dt):
    """FixedEncoder of a reference of ``rows`` points; values = y, ydot, yddot raveled."""
    n = 3 * rows

    def build(stamp, v):
        y, yd, ydd = (v[i * n:(i + 1) * n].reshape(rows, 3) for i in range(3))
        return reference_msg(stamp, ReferenceWindow(np.arange(rows) * dt, y, yd, ydd), dt)
    return FixedEncoder(build, 3 * n)


# ------------------------------------------------------------------------- reference
def reference_msg(stamp, window, dt):
    """trajectory_msgs/JointTrajectory of a window; ``stamp`` [ns] = time of row 0."""
    msg = JointTrajectory()
    msg.header.stamp = time_msg(stamp)
    msg.joint_names = list(COORDINATE_NAMES)
    dt_ns = round(dt * 1e9)
    y, yd, ydd = window.y.tolist(), window.ydot.tolist(), window.yddot.tolist()
    msg.points = [JointTrajectoryPoint(
        positions=y[i], velocities=yd[i], accelerations=ydd[i],
        time_from_start=DurationMsg(sec=i * dt_ns // 1_000_000_000,
                                    nanosec=i * dt_ns % 1_000_000_000))
        for i in range(len(y))]
    return msg


def reference_window_from_msg(msg, dt, tolerance=1e-6):
    """(stamp [ns], ReferenceWindow) of a /redpar/reference message.

    Points must be ``dt`` apart (``time_from_start = i dt`` within
    ``tolerance`` s) and carry positions, velocities and accelerations of the
    three coordinates (matched by ``joint_names``).

    Raises
    ------
    MessageError
    """
    points = msg.points
    if not points:
        raise MessageError("the reference has no points")
    order = _order(msg.joint_names, COORDINATE_NAMES)
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in points])
    bad = np.flatnonzero(np.abs(t - dt * np.arange(len(points))) > tolerance)
    if len(bad):
        i = int(bad[0])
        raise MessageError(f"point {i} has time_from_start {t[i]:.6f} s, expected "
                           f"{i * dt:.6f} s (points {dt:g} s apart)")
    out = []
    for field in ("positions", "velocities", "accelerations"):
        rows = [getattr(p, field) for p in points]
        for i, row in enumerate(rows):
            if len(row) != len(order):
                raise MessageError(f"point {i}: {field} has {len(row)} values for "
                                   f"{len(order)} joints")
        arr = np.array(rows, float)[:, order]
        _check_finite(field, arr.ravel(), COORDINATE_NAMES)
        out.append(arr)
    t0 = stamp_ns(msg.header.stamp)
    return t0, ReferenceWindow(t0 * 1e-9 + t, *out)


class ReferenceInput:
    """The /redpar/reference stream of a controller, deserialized only when needed.

    Messages come in raw (``raw=True`` subscription). :meth:`window` returns the
    reference re-sampled at a feedback stamp: from the message parsed last while
    its preview still covers the rows needed, else from the newest message (a
    1 kHz reference with a 10-sample preview is parsed about once in nine).
    With ``strict`` (lockstep) only a message of exactly that stamp is used.

    Parameters
    ----------
    dt : float [s]
    reject : callable
        ``reject(topic, reason)`` for a message that does not convert.
    """

    def __init__(self, dt, reject):
        self.dt, self.reject = dt, reject
        self.raw = self.parsed = None
        self.stale = self.unread = 0

    def put(self, raw):
        """A new message (serialized bytes) arrived."""
        self.unread += self.raw is not None
        self.raw = raw

    @property
    def rows(self):
        """Points of the last message parsed (0 before the first)."""
        return 0 if self.parsed is None else len(self.parsed[1].t)

    def window(self, stamp, rows, strict=False):
        """ReferenceWindow at ``stamp`` [ns] with >= 1 row, or None (none yet, or stale)."""
        if self.parsed is not None and not strict:
            w = shift_window(self.parsed[1], (stamp - self.parsed[0]) * 1e-9, self.dt)
            if w is not None and len(w.t) >= rows:
                return w  # the preview still covers the horizon
        if self.raw is not None:
            raw, self.raw = self.raw, None
            try:
                self.parsed = reference_window_from_msg(
                    deserialize_message(raw, JointTrajectory), self.dt)
            except MessageError as exc:
                self.reject(TOPIC_REFERENCE, str(exc))
        if self.parsed is None or (strict and self.parsed[0] != stamp):
            return None
        w = shift_window(self.parsed[1], (stamp - self.parsed[0]) * 1e-9, self.dt)
        self.stale += w is None
        return w


# ------------------------------------------------------------------------- diagnostics
def _fmt(value):
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def diagnostic_status(node, level, message, values):
    """DiagnosticStatus of ``node`` (name ``redpar/<node name>``, hardware id redpar)."""
    return DiagnosticStatus(level=level, name=f"redpar/{node.get_name()}", message=message,
                            hardware_id="redpar",
                            values=[KeyValue(key=k, value=_fmt(v)) for k, v in values.items()])


def diagnostic_array(node, statuses):
    """DiagnosticArray stamped with the node's clock."""
    arr = DiagnosticArray(status=list(statuses))
    arr.header.stamp = node.get_clock().now().to_msg()
    return arr


def diagnostics_publisher(node):
    """``publish(level, message, values)`` of the node's status on /diagnostics."""
    pub = node.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)

    def publish(level, message, values):
        pub.publish(diagnostic_array(node, [diagnostic_status(node, level, message, values)]))
    return publish


def worst(conditions):
    """(level, message) of the worst (level, text) conditions; OK when none."""
    conditions = [c for c in conditions if c is not None]
    if not conditions:
        return OK, "ok"
    top = max(c[0] for c in conditions)
    return top, "; ".join(text for level, text in conditions if level == top)


def cycle_values(s):
    """Diagnostic key/values of a :meth:`redpar_ros.loop.CycleStats.snapshot`."""
    return {"rate achieved [Hz]": s["rate_hz"], "compute median [ms]": s["compute_median_s"]
            * 1e3, "compute max [ms]": s["compute_max_s"] * 1e3, "late cycles": s["late_total"],
            "late cycles (last window)": s["late"]}


def latency_values(samples):
    """``latency median [ms]`` and ``latency max [ms]`` of ``samples`` [s] (0 when empty)."""
    lat = sorted(samples) or [0.0]
    return {"latency median [ms]": lat[len(lat) // 2] * 1e3, "latency max [ms]": lat[-1] * 1e3}


def switch_values(switches):
    """Diagnostic key/values of the strategy switches (the last one and the worst bump)."""
    if not switches:
        return {"switches": 0}
    last = switches[-1]
    out = {"switches": len(switches),
           "last switch": f"{last.source}->{last.target} at cycle {last.cycle}",
           "switch bump [N m]": last.bump, "switch jump [N m]": last.jump,
           "steady step of new law [N m]": last.steady, "bump / steady step": last.ratio}
    measured = [r for r in switches if r.ratio is not None]
    if measured:
        w = max(measured, key=lambda r: r.bump)
        out.update({"worst switch bump [N m]": w.bump, "worst switch": f"{w.source}->"
                    f"{w.target} at cycle {w.cycle}", "worst bump / steady step": w.ratio})
    return out


class Rejections:
    """Counts rejected messages per topic and logs the reason, throttled."""

    def __init__(self, node):
        self.node = node
        self.counts = {}
        self.last_reason = ""

    def __call__(self, topic, reason):
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.last_reason = f"{topic}: {reason}"
        self.node.get_logger().warn(f"rejected a message on {topic}: {reason}",
                                    throttle_duration_sec=1.0)

    @property
    def total(self):
        return sum(self.counts.values())

    def values(self):
        """Diagnostic key/values."""
        out = {f"rejected {t}": n for t, n in sorted(self.counts.items())}
        out["rejected total"] = self.total
        if self.last_reason:
            out["last rejection"] = self.last_reason
        return out


# ------------------------------------------------------------------------- parameters
def descriptor(description, lo=None, hi=None, integer=False, read_only=False, choices=(),
               dynamic=False):
    """ParameterDescriptor with a range (both ends given), choices text and flags."""
    d = ParameterDescriptor(description=description, read_only=read_only,
                            dynamic_typing=dynamic)
    if choices:
        d.additional_constraints = "one of: " + ", ".join(choices)
    if lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi):
        if integer:
            d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif not dynamic:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                         to_value=float(hi), step=0.0)]
    return d


def declare(node, name, default, description, **kw):
    """Declare a parameter (see :func:`descriptor`) and return its value."""
    return node.declare_parameter(name, default, descriptor(description, **kw)).value


def declare_all(node, table):
    """Declare the parameters of ``table`` and return their values by name.

    ``table`` rows: ``(name, default, description, options)`` with the
    options of :func:`descriptor`; a default may be a ``Parameter.Type`` (no
    default value, e.g. an optional array).
    """
    return SimpleNamespace(**{name: declare(node, name, default, text, **options)
                              for name, default, text, options in table})


def to_ros(value):
    """A core parameter value as a ROS parameter value (tuples -> lists of float)."""
    if isinstance(value, (tuple, list, array.array)):
        return [float(v) for v in value]
    return value


def declare_strategy_parameters(node, loop):
    """Declare every strategy's gains (:func:`strategy_parameters`) on ``node``.

    Defaults are the live controllers' values (robot file, then ``PARAMS``);
    values from a params file that differ are staged on ``loop`` (validated:
    ParameterError for a bad one). Returns the ROS name -> (strategy, key) map.
    """
    names, changed = {}, {}
    for name, (strategy, key, spec) in strategy_parameters().items():
        default = to_ros(loop.params(strategy)[key])
        value = node.declare_parameter(name, default, spec_descriptor(spec)).value
        if to_ros(value) != default:
            changed[(strategy, key)] = value
        names[name] = (strategy, key)
    loop.request(changed)
    return names


def strategy_parameters():
    """ROS names of every strategy's gains, from the controllers' ``PARAMS``.

    Returns
    -------
    dict
        ``"<strategy>.<name>"`` -> ``(strategy, core name, ParamSpec)``; a
        trailing underscore of the core name is dropped (GPC's ``lambda_`` is
        ``gpc.lambda``).
    """
    out = {}
    for strategy, cls in sorted(CONTROLLERS.items()):
        for key, spec in cls.PARAMS.items():
            out[f"{strategy}.{key.rstrip('_')}"] = (strategy, key, spec)
    return out


def spec_descriptor(spec):
    """ParameterDescriptor of a controller ParamSpec (its range and description)."""
    text = f"{spec.description}; range {spec.range_text()}"
    if spec.length and spec.broadcast:
        text += " (a single number sets all)"
    scalar = not spec.length
    return descriptor(text, lo=spec.lo if scalar else None, hi=spec.hi, integer=spec.integer,
                      choices=spec.choices, dynamic=bool(spec.length and spec.broadcast))
