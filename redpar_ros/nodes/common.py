"""
What the nodes share: QoS profiles, message <-> array conversions, diagnostics, parameters.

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
import contextlib
import faulthandler
import gc
import math
import os
import signal
import struct
import time
from types import SimpleNamespace

from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from redpar_ros.controllers import CONTROLLERS
from redpar_ros.loop import WindowShifter
from redpar_ros.recording import (
    COORDINATE_NAMES,
    DRIVE_NAMES,
    encode,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_DIAGNOSTICS,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    TOPIC_REFERENCE,
)
from redpar_ros.trajectory import ReferenceWindow
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

__all__ = ['LOOP_QOS', 'CLOCK_QOS', 'DIAGNOSTICS_QOS', 'LOOP_DEADLINE', 'DIAGNOSTICS_PERIOD',
           'MessageError', 'DRIVE_NAMES', 'COORDINATE_NAMES', 'TOPIC_CLOCK', 'TOPIC_COMMAND',
           'TOPIC_DIAGNOSTICS', 'TOPIC_JOINT_STATES', 'TOPIC_PLATFORM_STATE', 'TOPIC_REFERENCE',
           'OK', 'WARN', 'ERROR', 'steady_clock', 'loop_publisher', 'loop_subscription',
           'stamp_ns', 'time_msg', 'joint_values', 'joint_state', 'reference_msg',
           'reference_window_from_msg', 'diagnostic_status', 'worst', 'declare',
           'descriptor', 'strategy_parameters', 'declare_strategy_parameters', 'to_ros',
           'Rejections', 'CallbackErrors', 'ReferenceInput', 'ReferenceDecoder', 'FixedEncoder',
           'FixedDecoder', 'joint_state_encoder',
           'reference_encoder', 'feedback_from_msg', 'cycle_values', 'switch_values',
           'spec_descriptor', 'diagnostic_array', 'diagnostics_publisher', 'declare_all',
           'DEADLINES_MISSED', 'create', 'PolledInput', 'latency_values', 'init',
           'make_executor', 'freeze_heap', 'spin', 'DrivenTick',
           'drive_ticks', 'shutdown_executor', 'set_priority',
           'priority_from_env', 'PRIORITY_ENV', 'EXECUTOR_ENV', 'feedback_decoder',
           'feedback_from_raw', 'command_decoder', 'command_from_raw', 'LogThrottle']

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
PUBLICATION_MODE_ENV = 'RMW_FASTRTPS_PUBLICATION_MODE'
"""rmw_fastrtps's choice of publication mode: ``SYNCHRONOUS`` (its default),
``ASYNCHRONOUS`` or ``AUTO``, read when rclpy initialises it."""
ASYNC_WRITER_DEPTH = 16
"""Writer history of a loop publisher when rmw_fastrtps publishes asynchronously
(``RMW_FASTRTPS_PUBLICATION_MODE=ASYNCHRONOUS``, the composed layout's default:
``bringup.publication_mode``). ``publish`` then only queues the sample in the
writer's history and Fast DDS's own thread sends it; with keep last 1 a sample the
thread had not sent yet was replaced by the next (a composed run's recorder lost 12
of ~31 000 messages in 10 s, 0 with 16, in 2 runs). The readers keep their depth of 1:
it is theirs that makes the newest state or command supersede an older one."""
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
    """
    Build the node ``cls(**kwargs)`` for a ``main()``.

    Returns ``(node, None)``, or ``(None, exit code)``: 1 with a one-line
    fatal log for a bad parameter or file (ValueError, OSError, and rclpy's
    ParameterException: a ``-p`` override of the wrong type or out of its
    range, e.g. ``initial_pose:=[a, b, c]`` or ``takeover_time:=-1.0``), 0 when
    SIGINT/SIGTERM came while it was starting. Other errors propagate.
    """
    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException
    try:
        return cls(**kwargs), None
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    except Exception as exc:  # noqa: BLE001 - sorted below
        if rclpy.ok() and not isinstance(exc, (ValueError, OSError, ParameterException)):
            raise
        code = 1 if rclpy.ok() else 0
        if code:
            rclpy.logging.get_logger(name).fatal(f'cannot start: {exc}')
    rclpy.try_shutdown()
    return None, code


EXECUTOR_ENV = 'REDPAR_EXECUTOR'
"""Environment variable choosing the executor of :func:`spin`: ``events`` (default) or
``single`` (rclpy's ``SingleThreadedExecutor``, for comparison)."""
SPIN_TIMEOUT = 0.1
"""[s] longest time :func:`spin` stays in the executor: how soon a signal is seen."""


def init(args=None, name='rclpy'):
    """
    ``rclpy.init`` for a ``main()``; returns the stop list (SIGINT/SIGTERM append to it).

    rclpy's own signal handlers are not installed: they shut the context down
    at once (nothing more can be published, not even a last state) and let
    Python raise ``KeyboardInterrupt`` wherever the main thread happens to
    be - inside rclpy's ``Task.__init__``, for one, which left a half-built
    Task whose ``__del__`` printed ``Exception ignored in: Future.__del__ ...
    'Task' object has no attribute '_exception'`` at exit. Here a signal
    only sets a flag, and :func:`spin` returns at its next check.

    Arguments rcl refuses (``--params-file`` of a missing or malformed file, a bad
    ``--ros-args`` rule, a non-numeric ``ROS_DOMAIN_ID``): one FATAL log line
    ``cannot start: ...`` from the logger ``name``, then ``SystemExit(1)``
    (rcl logs its own ERROR line before it).
    """
    import re

    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.signals import SignalHandlerOptions
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, _frame: stop.append(signum))
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as exc:
        # (without rcl's source locations, ", at /project/src/parser.c:271")
        text = ' '.join(re.sub(r',? at \S+:\d+', '', str(exc)).split())
        rclpy.logging.get_logger(name).fatal(f'cannot start: {text}')
        for sig in (signal.SIGINT, signal.SIGTERM):  # exit 1, also when a signal comes
            signal.signal(sig, signal.SIG_IGN)       # while the interpreter shuts down
        raise SystemExit(1) from None
    return stop


def make_executor(context=None, kind=None):
    """
    Return the nodes' executor: an EventsExecutor unless ``kind`` is ``single``.

    The nodes' executor: ``rclpy.experimental.EventsExecutor`` unless ``kind`` (or
    ``$REDPAR_EXECUTOR``) is ``single``.

    The EventsExecutor costs a third of the SingleThreadedExecutor's CPU per
    callback with the nodes' entities (docs/realtime.md): it keeps its entity
    list instead of rebuilding a wait set for every callback. It fires
    timers (steady and ROS clocks), subscriptions (raw too), services and QoS
    events. Its ``spin()`` never returns to the interpreter (so no signal is
    seen): :func:`spin` calls ``spin_once`` in a loop instead.
    """
    kind = kind or os.environ.get(EXECUTOR_ENV, 'events')
    if kind == 'single':
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    if kind != 'events':
        raise ValueError(f'{EXECUTOR_ENV} must be events or single, got {kind!r}')
    from rclpy.experimental import EventsExecutor
    return EventsExecutor(context=context)


def freeze_heap():
    """
    Collect once, then move every object alive to the permanent generation.

    Called after the nodes are built, before spinning: the ~60 000 start-up
    objects are never walked again by the collector (a full collection of them
    took 21-112 ms here, a stall of 20-110 periods); the loop itself keeps no
    objects (docs/realtime.md), so the young generations stay small.
    """
    gc.collect()
    gc.freeze()


class DrivenTick:
    """
    A node's periodic loop callback, called by :func:`spin` instead of an rclpy timer.

    rclpy's EventsExecutor runs a timer's callback through its timer thread
    and its event queue, and calls ``inspect.signature`` on the callback each
    time: at 1 kHz (SCHED_FIFO, this VM) an empty callback ran 0.10-0.16 ms
    (median) after the time it was due and took 10.8-14.0 % of a core.
    :func:`spin` instead waits in the executor's ``spin_once`` (its callbacks
    run meanwhile) until the due time and calls ``callback(due)`` itself:
    0.05-0.06 ms late, 5.0-6.0 % of a core (docs/realtime.md, Fifth round).

    ``due`` is the time on the tick's grid [s, ``time.monotonic``] the call
    was due. A call later than a whole period gets the latest grid time
    passed and the next one comes a period after it: periods missed are not
    called again, as with rclpy's timers.

    Parameters
    ----------
    period : float
        [s] the grid's spacing, > 0.
    callback : callable
        ``callback(due)``, ``due`` in [s].
    start : float, optional
        [s] the first due time (default: one period from now).

    """

    def __init__(self, period, callback, start=None):
        if not period > 0.0:
            raise ValueError(f'period must be > 0, got {period!r}')
        self.period, self.callback = float(period), callback
        self.due = time.monotonic() + self.period if start is None else float(start)

    @classmethod
    def from_timer(cls, node, timer, callback):
        """
        Return the tick that replaces ``node``'s rclpy ``timer``, at the timer's period.

        The timer is cancelled and destroyed here; ``callback(due)`` as above.
        """
        period = timer.timer_period_ns * 1e-9
        timer.cancel()
        node.destroy_timer(timer)
        return cls(period, callback)

    def fire(self, now):
        """Call the callback for the latest grid time at or before ``now`` [s] (when due)."""
        if now < self.due:
            return False
        behind = now - self.due
        if behind >= self.period:
            self.due += (behind // self.period) * self.period
        due, self.due = self.due, self.due + self.period
        self.callback(due)
        return True


def spin(executor, stop, until=None, linger=0.25, ticks=()):
    """
    Spin ``executor`` until a signal, the context's end or ``until``; then linger.

    Spin ``executor`` until ``stop`` is non-empty (a signal) or the context ends, or
    until the future ``until`` is done; then ``linger`` s more (unless stopped), so that
    the last messages (best effort: sent once) leave the process and late requests are
    still answered. ``ticks``: :class:`DrivenTick` objects, called when due.

    The executor runs one callback per ``spin_once``, which waits at most
    until the next tick is due (or :data:`SPIN_TIMEOUT`, how soon a signal is
    seen): a tick is late by at most the callback running when it comes due,
    and a tick that overran its period still lets one waiting callback run
    before the next. (``spin_until_future_complete`` would cost ~11 us less
    per callback, but rclpy's EventsExecutor checks its timeout only when its
    queue is empty: a tick could wait behind a burst of events.)
    """
    from rclpy.task import Future
    ok, once, ticks, monotonic = executor.context.ok, executor.spin_once, list(ticks), \
        time.monotonic

    def run(target, end):
        check = 0.0  # when to ask the context next: Context.ok takes a lock and calls
        # into rcl, at every callback before; once per SPIN_TIMEOUT is enough, since
        # spin_once raises ExternalShutdownException on a context shut down anyway
        while not stop and not target.done():
            now = monotonic()
            if now >= check:
                if not ok():
                    return
                check = now + SPIN_TIMEOUT
            if now >= end:
                return
            timeout = min(SPIN_TIMEOUT, end - now)
            for tick in ticks:
                if tick.fire(now):
                    now = monotonic()
                timeout = min(timeout, tick.due - now)
            once(timeout_sec=max(timeout, 0.0))

    run(Future() if until is None else until, math.inf)
    if until is not None and linger > 0.0:
        run(Future(), monotonic() + linger)


PRIORITY_ENV = 'REDPAR_RT_PRIORITY'
"""Environment variable: a real-time priority (1-99) for :func:`run_node`'s process
(``redpar-bringup --rt-priority``, the launch file's ``rt_priority``)."""


def set_priority(priority, nice=-10):
    """
    Give this process (its threads created from now on) a real-time priority.

    ``SCHED_FIFO`` at ``priority`` (1-99) when permitted (root or
    CAP_SYS_NICE, an ``rtprio`` limit), else the ``nice`` value when
    permitted, else nothing. Linux applies both per thread and new threads
    inherit them: call it before ``rclpy.init`` so that the DDS threads get
    it too. Returns what was set, as text (``"SCHED_FIFO 10"``,
    ``"nice -10"``, ``"none (...)"``).
    """
    priority = int(priority)
    if priority <= 0:
        return 'none'
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, 99)))
        return f'SCHED_FIFO {min(priority, 99)}'
    except (AttributeError, OSError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
        return f'nice {nice}'
    except OSError as exc:
        return f'none (neither SCHED_FIFO nor nice {nice} permitted: {exc.strerror})'


def priority_from_env():
    """:func:`set_priority` of ``$REDPAR_RT_PRIORITY`` (``N`` or ``N:NICE``), or None."""
    text = os.environ.get(PRIORITY_ENV, '').strip()
    if not text or text == '0':
        return None
    prio, _, nice = text.partition(':')
    try:
        return set_priority(int(prio), int(nice) if nice else -10)
    except ValueError:
        return f'none (${PRIORITY_ENV}={text!r} is not N or N:NICE)'


def run_node(cls, name, args=None, until=None, linger=0.25):
    """
    Run the standard ``main()`` shell of a node: init, create, spin, clean shutdown.

    Spins (:func:`make_executor`, :func:`spin`) until SIGINT/SIGTERM, or until
    the future ``until(node)`` completes when given; then goes on spinning for
    ``linger`` seconds, so that the last messages (best effort: sent once)
    leave the process before it exits and late requests are still answered.
    The heap is frozen (:func:`freeze_heap`) before spinning; with
    ``$REDPAR_RT_PRIORITY`` set, the process first gets that real-time
    priority (:func:`priority_from_env`). Returns the exit
    code: 0, or 1 for a bad parameter or file (ROS arguments rcl refuses, a
    missing or malformed ``--params-file`` among them: one FATAL line, :func:`init`).
    SIGINT and SIGTERM end it without a traceback.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    priority = priority_from_env()  # before rclpy starts its threads
    try:
        stop = init(args, name)
    except SystemExit as exc:  # (init logged why)
        return exc.code
    node, code = create(cls, name)
    if node is None:
        return code
    if priority is not None:
        node.get_logger().info(f'priority: {priority}')
    executor = None
    try:
        executor = make_executor()
        executor.add_node(node)
        freeze_heap()
        spin(executor, stop, None if until is None else until(node), linger, drive_ticks(node))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: BLE001
        if rclpy.ok():  # not a callback caught by a shutdown: a real error
            raise
    finally:
        teardown(executor, [node])
    return 0


#: [s] the longest a node's middleware teardown may take (:func:`bounded_teardown`).
TEARDOWN_TIMEOUT = 5.0


@contextlib.contextmanager
def bounded_teardown(timeout=None):
    """
    End the process (exit code 1) if the block, a node's DDS teardown, takes too long.

    That is, longer than ``timeout`` [s] (default :data:`TEARDOWN_TIMEOUT`); every
    thread's Python stack is dumped to stderr first (``Timeout (0:00:05)!`` and the
    stacks, from :func:`faulthandler.dump_traceback_later`).

    After a peer's SIGKILL, Fast DDS 2.14 sometimes livelocks in the participant's
    teardown: ``DomainParticipant::set_listener`` spins at 100 % of a core, holding
    the GIL, waiting for a discovery callback that waits for a lock it cannot get
    (gdb: the callback in ``onReaderDiscovery``, a second thread in
    ``PDP::check_remote_participant_liveliness``; Fast DDS #6513 is the spin). It
    never returns: without this, the node would burn a core until it is killed.
    The fault handler's watchdog is a C thread, which needs no GIL. Whatever the
    node had to send or write is done before its teardown starts (the recorder
    closes its file first).
    """
    faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT if timeout is None else timeout,
                                      exit=True)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()


def teardown(executor, nodes):
    """
    End a process's nodes: stop the executor, destroy the nodes, shut the context down.

    Stop ``executor`` (None: none to stop), destroy ``nodes`` in order, shut the
    default context down, all within :func:`bounded_teardown`. Whatever the process
    had to send or write must be done.
    """
    import rclpy
    with bounded_teardown():
        shutdown_executor(executor)
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown()


def drive_ticks(*nodes):
    """
    Return the :class:`DrivenTick` objects of ``nodes`` that hand their tick to :func:`spin`.

    They are the nodes' loop ticks, from a node's ``drive_ticks()`` (e.g. the plant
    simulator's).
    """
    return [t for n in nodes if hasattr(n, 'drive_ticks') for t in n.drive_ticks()]


def shutdown_executor(executor, timeout=1.0):
    """
    Stop ``executor`` and detach its nodes before they are destroyed.

    Destroying the nodes while an EventsExecutor still holds them sometimes
    (1 exit in 8 here) hung the process for good: the last node's
    ``rmw_destroy_node`` destroys the DDS participant, whose ``set_listener``
    waits for a discovery callback that waits for the executor, while the main
    thread holds the GIL (seen with py-spy in a node stopped by SIGINT).
    """
    if executor is None:
        return
    try:
        executor.shutdown(timeout_sec=timeout)
    except Exception:  # noqa: BLE001 - already shut down with the context
        pass


def steady_clock():
    """Return a steady (monotonic) clock for the real-time timers."""
    return Clock(clock_type=ClockType.STEADY_TIME)


# ------------------------------------------------------------------------- QoS
DEADLINES_MISSED = collections.Counter()
"""Offered deadlines missed, by topic (this process's loop publishers)."""


def loop_publisher(node, msg_type, topic):
    """
    Create the publisher of a loop topic.

    Missed deadlines are counted in :data:`DEADLINES_MISSED`.
    """
    events = PublisherEventCallbacks(
        deadline=lambda info: DEADLINES_MISSED.update({topic: info.total_count_change}),
        incompatible_qos=lambda info: node.get_logger().warn(
            f'{topic}: a subscription requests an incompatible QoS '
            f'(policy {info.last_policy_kind})', throttle_duration_sec=5.0))
    return node.create_publisher(msg_type, topic, loop_publisher_qos(), event_callbacks=events)


def loop_publisher_qos(environ=os.environ):
    """
    Return the QoS of a loop publisher: best effort, volatile, the loop's deadline, keep last 1.

    Keep last :data:`ASYNC_WRITER_DEPTH` when rmw_fastrtps publishes asynchronously.
    """
    if environ.get(PUBLICATION_MODE_ENV) != 'ASYNCHRONOUS':  # (rmw_fastrtps's own spelling)
        return _LOOP_PUB_QOS
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=ASYNC_WRITER_DEPTH,
                      reliability=_LOOP_PUB_QOS.reliability,
                      durability=_LOOP_PUB_QOS.durability, deadline=_LOOP_PUB_QOS.deadline)


def loop_subscription(node, msg_type, topic, callback, raw=False, errors=None):
    """
    Subscription of a loop topic (best effort, keep last 1, no deadline requested).

    ``raw``: the callback gets the serialized bytes (deserialize only when needed).
    ``errors``: a :class:`CallbackErrors` that guards the callback.
    """
    if errors is not None:
        callback = errors.guard(topic, callback)
    events = SubscriptionEventCallbacks(
        incompatible_qos=lambda info: node.get_logger().warn(
            f'{topic}: a publisher offers an incompatible QoS '
            f'(policy {info.last_policy_kind})', throttle_duration_sec=5.0))
    return node.create_subscription(msg_type, topic, callback, LOOP_QOS,
                                    event_callbacks=events, raw=raw)


class PolledInput:
    """
    The newest message of a loop topic, taken when the node asks for it.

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
        """Return the newest message since the last take, or None (bytes when raw)."""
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
    return array.array('d', np.asarray(values, float).tobytes())


# ------------------------------------------------------------------------- joints
def _order(names, expected):
    """
    Return the indices that put ``names`` in the order ``expected``.

    MessageError when they differ.
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise MessageError(f'repeated joint names in {names}')
    unknown = [n for n in names if n not in expected]
    missing = [n for n in expected if n not in names]
    if unknown or missing:
        parts = ([f'unknown joint(s) {unknown}'] if unknown else []) + (
            [f'missing joint(s) {missing}'] if missing else [])
        raise MessageError(f"{'; '.join(parts)} (expected {list(expected)})")
    return [names.index(e) for e in expected]


def _check_finite(field, arr, expected, where=''):
    bad = np.flatnonzero(~np.isfinite(arr))
    if len(bad):
        joints = sorted({expected[i % len(expected)] for i in bad})
        raise MessageError(f'{where}{field} of {joints} is not finite')


def joint_values(names, expected, fields, required=()):
    """
    Values of a joint message in the canonical order ``expected``.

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
            raise MessageError(f'{field} has {len(values)} values for {len(order)} joints')
        arr = np.asarray(values, float)[order]
        _check_finite(field, arr, expected)
        out[field] = arr
    return out


def feedback_from_msg(msg, source):
    """
    State feedback of a JointState: (q, qdot, effort, truth), arrays or None.

    ``source`` ``encoders``: /redpar/joint_states (q, qdot required, effort
    optional); ``ground_truth``: /redpar/platform_state, truth = (pose, velocity) (6,).
    """
    if source == 'encoders':
        v = joint_values(msg.name, DRIVE_NAMES, {'position': msg.position, 'velocity':
                         msg.velocity, 'effort': msg.effort}, ('position', 'velocity'))
        return v['position'], v['velocity'], v['effort'], None
    v = joint_values(msg.name, COORDINATE_NAMES, {'position': msg.position,
                     'velocity': msg.velocity}, ('position', 'velocity'))
    return None, None, None, np.concatenate([v['position'], v['velocity']])


def _deserialize_joint_state(raw):
    try:
        return deserialize_message(raw, JointState)
    except Exception as exc:  # noqa: BLE001 - rclpy raises several kinds
        raise MessageError(f'not a sensor_msgs/JointState ({type(exc).__name__}: {exc})') \
            from None


def feedback_decoder(source):
    """:class:`FixedDecoder` of the plant's feedback for ``source`` (what it publishes)."""
    if source == 'encoders':
        return FixedDecoder(joint_state_encoder(DRIVE_NAMES))
    return FixedDecoder(joint_state_encoder(COORDINATE_NAMES, ('position', 'velocity')))


def feedback_from_raw(raw, source, decoder):
    """
    ``(stamp [ns], (q, qdot, effort, truth))`` of serialized feedback.

    The plant's own layout takes ``decoder``'s fast path; any other message is
    deserialized and converted by :func:`feedback_from_msg` (by name; a
    MessageError with the reason when it does not convert).
    """
    fast = decoder(raw)
    if fast is not None:
        stamp, v = fast
        if source == 'encoders':
            return stamp, (v[0:4], v[4:8], v[8:12], None)
        return stamp, (None, None, None, v)
    msg = _deserialize_joint_state(raw)
    return stamp_ns(msg.header.stamp), feedback_from_msg(msg, source)


def command_decoder():
    """:class:`FixedDecoder` of the controller's command (effort of the four drives)."""
    return FixedDecoder(joint_state_encoder(DRIVE_NAMES, ('effort',)))


def command_from_raw(raw, decoder):
    """
    Return ``(stamp [ns], torques (4,))`` of a serialized command.

    ``decoder``'s fast path for the controller's layout, else deserialized and
    matched by name (MessageError).
    """
    fast = decoder(raw)
    if fast is not None:
        return fast
    msg = _deserialize_joint_state(raw)
    u = joint_values(msg.name, DRIVE_NAMES, {'effort': msg.effort}, ('effort',))['effort']
    return stamp_ns(msg.header.stamp), u


def joint_state(stamp, names, position=(), velocity=(), effort=()):
    """sensor_msgs/JointState with ``header.stamp`` = ``stamp`` [ns]."""
    msg = JointState()
    msg.header.stamp = time_msg(stamp)
    msg.name = list(names)
    msg.position, msg.velocity, msg.effort = (_doubles(position), _doubles(velocity),
                                              _doubles(effort))
    return msg


class FixedEncoder:
    """
    Fast serialization of messages of one fixed shape (names and lengths fixed).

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
        sentinels = (np.arange(n, dtype=np.uint64) + np.uint64(0x7FE5A5A5A5A50000)).view('<f8')
        msg = build(self._SEC * 1_000_000_000 + self._NSEC, sentinels)
        # The exact CDR bytes (zero padding, no trailing slack): rclpy's
        # serialize_message leaves padding uninitialised and adds slack bytes,
        # which strict readers (rosbags) of a recording refuse.
        module = type(msg).__module__.split('.')[0]
        data = encode(f'{module}/msg/{type(msg).__name__}', msg)
        self._stamp = self._find(data, struct.pack('<iI', self._SEC, self._NSEC))
        offsets = np.array([self._find(data, v.tobytes()) for v in sentinels], dtype=np.int64)
        self.template = bytearray(data)
        if len(offsets) and np.all(offsets % 8 == offsets[0] % 8):
            self._base = int(offsets[0] % 8)
            self._idx = (offsets - self._base) // 8
        else:  # pragma: no cover - CDR aligns doubles to 8 bytes
            raise ValueError('doubles of the message are not 8-byte aligned alike')
        self.n = n

    @staticmethod
    def _find(data, pattern):
        at = data.find(pattern)
        if at < 0 or data.find(pattern, at + 1) >= 0:
            raise ValueError('sentinel not found exactly once in the serialized message')
        return at

    def __call__(self, stamp, values):
        """CDR bytes of ``build(stamp, values)``; ``values`` (n,) doubles."""
        buf = bytearray(self.template)
        sec, nsec = divmod(int(stamp), 1_000_000_000)
        struct.pack_into('<iI', buf, self._stamp, sec, nsec)
        view = np.frombuffer(buf, dtype='<f8', offset=self._base,
                             count=(len(buf) - self._base) // 8)
        view[self._idx] = values
        return bytes(buf)


class FixedDecoder:
    """
    Fast parsing of the messages a :class:`FixedEncoder` makes (names and lengths fixed).

    ``decoder(raw)`` returns ``(stamp [ns], values)`` - the ``n`` doubles of
    ``encoder``, a new array - when ``raw`` has exactly the encoder's layout:
    the same length and the same bytes everywhere but the stamp and the
    doubles (encapsulation, frame id, the joint names in their order, the
    sequence lengths), and every value is finite. Anything else returns
    None, and the caller parses the message the ordinary way (deserialize +
    the by-name conversion), which accepts it (other order, other frame id,
    big endian) or rejects it with the reason. So a message is never matched
    by position alone: its names are compared byte for byte.
    """

    def __init__(self, encoder):
        tpl = bytes(encoder.template)
        fixed = np.ones(len(tpl), bool)
        fixed[encoder._stamp:encoder._stamp + 8] = False
        for i in encoder._idx:
            at = encoder._base + 8 * int(i)
            fixed[at:at + 8] = False
        # the fixed bytes as a few contiguous (start, end, bytes) runs
        edges = np.flatnonzero(np.diff(np.concatenate([[0], fixed.view(np.int8), [0]])))
        self._runs = [(int(a), int(b), tpl[a:b]) for a, b in zip(edges[::2], edges[1::2])]
        self._size, self._stamp = len(tpl), encoder._stamp
        self._base, self._idx = encoder._base, encoder._idx
        # The doubles as one struct format from the first (the bytes between them
        # skipped): one unpack into floats instead of numpy's frombuffer, take and
        # isfinite, ~3 times faster (and on the path from the state to the torque,
        # where each further library's code runs cold after the publish before it)
        # (where the values lie in the bytes' order; a reference's do not: numpy then)
        idx = [int(i) for i in encoder._idx]
        self._values = None
        if idx and all(j < i for j, i in zip(idx, idx[1:])):
            self._values = struct.Struct('<' + ''.join(
                'd' if i == j + 1 else f'{8 * (i - j - 1)}xd'
                for j, i in zip([idx[0] - 1] + idx[:-1], idx)))
            self._first = encoder._base + 8 * idx[0]
        self._count = (len(tpl) - encoder._base) // 8
        self.n = encoder.n

    def __call__(self, raw):
        """``(stamp, values)`` of ``raw`` (bytes) in the fixed layout, else None."""
        if len(raw) != self._size:
            return None
        for a, b, ref in self._runs:
            if raw[a:b] != ref:
                return None
        if self._values is not None:
            values = self._values.unpack_from(raw, self._first)
            if not all(map(math.isfinite, values)):
                return None  # the full path names the field and the joints
            values = np.array(values)
        else:
            values = np.frombuffer(raw, '<f8', count=self._count, offset=self._base)[self._idx]
            if not np.isfinite(values).all():
                return None
        sec, nsec = struct.unpack_from('<iI', raw, self._stamp)
        return sec * 1_000_000_000 + nsec, values


def joint_state_encoder(names, fields=('position', 'velocity', 'effort')):
    """Make the FixedEncoder of a JointState of ``names``; values = the fields concatenated."""
    m = len(names)

    def build(stamp, v):
        return joint_state(stamp, names, **{f: v[i * m:(i + 1) * m]
                                            for i, f in enumerate(fields)})
    return FixedEncoder(build, m * len(fields))


def reference_encoder(rows, dt):
    """Make the FixedEncoder of a reference of ``rows`` points; values = y, ydot, yddot raveled."""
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
    """
    (stamp [ns], ReferenceWindow) of a /redpar/reference message.

    Points must be ``dt`` apart (``time_from_start = i dt`` within
    ``tolerance`` s) and carry positions, velocities and accelerations of the
    three coordinates (matched by ``joint_names``).

    Raises
    ------
    MessageError

    """
    points = msg.points
    if not points:
        raise MessageError('the reference has no points')
    order = _order(msg.joint_names, COORDINATE_NAMES)
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in points])
    bad = np.flatnonzero(np.abs(t - dt * np.arange(len(points))) > tolerance)
    if len(bad):
        i = int(bad[0])
        raise MessageError(f'point {i} has time_from_start {t[i]:.6f} s, expected '
                           f'{i * dt:.6f} s (points {dt:g} s apart)')
    out = []
    for field in ('positions', 'velocities', 'accelerations'):
        rows = [getattr(p, field) for p in points]
        for i, row in enumerate(rows):
            if len(row) != len(order):
                raise MessageError(f'point {i}: {field} has {len(row)} values for '
                                   f'{len(order)} joints')
        arr = np.array(rows, float)[:, order]
        _check_finite(field, arr.ravel(), COORDINATE_NAMES)
        out.append(arr)
    t0 = stamp_ns(msg.header.stamp)
    return t0, ReferenceWindow(t0 * 1e-9 + t, *out)


class ReferenceDecoder:
    """
    :func:`reference_window_from_msg` of serialized references, with a fast path.

    The fast path is for the trajectory publisher's own layout.

    ``decoder(raw)`` returns ``(stamp [ns], ReferenceWindow)``. The first
    message of each size is parsed the ordinary way (deserialize + the checks
    by name, MessageError with the reason); when it converts, a
    :class:`FixedDecoder` of :func:`reference_encoder`'s layout with as many
    points is kept for that size, and later messages whose bytes match it
    (the names, the times ``i dt``, the lengths; every value finite) are read
    straight from the bytes. The window is the same, bit for bit (tested).
    """

    MAX_LAYOUTS = 8

    def __init__(self, dt):
        self.dt = dt
        self._layouts = {}  # message size -> (FixedDecoder, t relative to the stamp, rows)

    def __call__(self, raw):
        layout = self._layouts.get(len(raw))
        if layout is not None:
            fast = layout[0](raw)
            if fast is not None:
                stamp, v = fast
                n = 3 * layout[2]
                return stamp, ReferenceWindow(stamp * 1e-9 + layout[1], v[:n].reshape(-1, 3),
                                              v[n:2 * n].reshape(-1, 3),
                                              v[2 * n:].reshape(-1, 3))
        try:
            msg = deserialize_message(raw, JointTrajectory)
        except Exception as exc:  # noqa: BLE001 - rclpy raises several kinds
            raise MessageError(f'not a trajectory_msgs/JointTrajectory ({type(exc).__name__}: '
                               f'{exc})') from None
        out = reference_window_from_msg(msg, self.dt)
        if len(raw) not in self._layouts and len(self._layouts) < self.MAX_LAYOUTS:
            self._learn(len(raw), len(out[1].t))
        return out

    def _learn(self, size, rows):
        enc = reference_encoder(rows, self.dt)
        if len(enc.template) != size:
            return  # another publisher's layout: always the ordinary way
        points = deserialize_message(bytes(enc.template), JointTrajectory).points
        # t exactly as reference_window_from_msg computes it
        t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in points])
        self._layouts[size] = (FixedDecoder(enc), t, rows)


class ReferenceInput:
    """
    The /redpar/reference stream of a controller, re-sampled at feedback stamps.

    Messages come in raw (``raw=True`` subscription), each parsed once, at the
    first :meth:`window` after it arrived (the fast decoder, ~5-10 us; the
    controller asks in its preparation, off the path). :meth:`window` returns
    the reference re-sampled at a feedback stamp from the newest message that
    starts at or before the stamp (forward interpolation within one period;
    a newer message starting after the stamp is used only when the current
    one no longer covers the rows needed, or there is none). So consecutive
    stamps get windows that share their rows bit for bit, also across
    messages (the same fraction of a period, :meth:`WindowShifter.at_ns`, and
    the same samples), which GPC's feedforward cache compares; a message
    never reaches its last row, which has no jerk estimate, while its
    successor has started. With ``strict`` (lockstep) only a message of
    exactly that stamp is used.

    Parameters
    ----------
    dt : float [s]
    reject : callable
        ``reject(topic, reason)`` for a message that does not convert.

    """

    def __init__(self, dt, reject):
        self.dt, self.reject = dt, reject
        self.dt_ns = round(dt * 1e9)
        self.decode = ReferenceDecoder(dt)
        self.raw = self.parsed = self.newest = None
        self.stale = self.unread = 0

    def put(self, raw):
        """Store a new message (serialized bytes) that arrived."""
        self.unread += self.raw is not None
        self.raw = raw

    @property
    def rows(self):
        """Points of the message in use (0 before the first)."""
        return 0 if self.parsed is None else len(self.parsed[1].t)

    def window(self, stamp, rows, strict=False, count=True):
        """
        Return the ReferenceWindow at ``stamp`` [ns] with >= 1 row, or None (none yet, or stale).

        At most ``rows`` rows (the law's horizon); re-sampled by a
        :class:`redpar_ros.loop.WindowShifter` of the message in use (see the
        class). ``count``: a stale answer counts in :attr:`stale` (not for a
        look ahead).
        """
        if self.raw is not None:
            raw, self.raw = self.raw, None
            try:
                parsed = self.decode(raw)
                self.newest = (parsed, WindowShifter(parsed[1], self.dt))
            except MessageError as exc:
                self.reject(TOPIC_REFERENCE, str(exc))
        if self.newest is not None and (strict or self.parsed is None
                                        or self.newest[0][0] <= stamp):
            (self.parsed, self.shifter), self.newest = self.newest, None
        if self.parsed is None or (strict and self.parsed[0] != stamp):
            return None
        w = self.shifter.at_ns(stamp - self.parsed[0], self.dt_ns, rows)
        if (w is None or len(w.t) < rows) and self.newest is not None:
            # the current one runs out: the newer one, although it starts after the stamp
            (self.parsed, self.shifter), self.newest = self.newest, None
            w = self.shifter.at_ns(stamp - self.parsed[0], self.dt_ns, rows)
        self.stale += count and w is None
        return w


# ------------------------------------------------------------------------- diagnostics
def _fmt(value):
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def diagnostic_status(node, level, message, values):
    """Build the DiagnosticStatus of ``node`` (name ``redpar/<node name>``, hardware id redpar)."""
    return DiagnosticStatus(level=level, name=f'redpar/{node.get_name()}', message=message,
                            hardware_id='redpar',
                            values=[KeyValue(key=k, value=_fmt(v)) for k, v in values.items()])


def diagnostic_array(node, statuses):
    """Build a DiagnosticArray stamped with the node's clock."""
    arr = DiagnosticArray(status=list(statuses))
    arr.header.stamp = node.get_clock().now().to_msg()
    return arr


def diagnostics_publisher(node):
    """
    Return ``publish(level, message, values)`` of the node's status on /diagnostics.

    (Its ``publisher`` attribute: the rclpy publisher, for :class:`ReadersGate`.)
    """
    pub = node.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)

    def publish(level, message, values):
        pub.publish(diagnostic_array(node, [diagnostic_status(node, level, message, values)]))
    publish.publisher = pub
    return publish


READERS_TIMEOUT = 10.0  # [s] the longest wait for the readers' side of the matches
PROBE_REPEAT = 0.05  # [s] real time: a ReadersGate's probe is sent again this often


class ReadersGate:
    """
    Holds a node's start until the readers of its writers have matched them.

    ``writer``: the writer whose subscriptions are counted (the writer's side
    of each match), until it has ``count``. That is not enough: a reader that
    has not matched the writer yet (discovery is done by each side) drops what
    it is sent. In lockstep, a recorder started beside three nodes, which
    starved its discovery, matched the plant's writers 0.8 s after the plant
    had counted it and lost the first 226 states of a demo run (1 run in ~6);
    in real time the recorder matched the nodes 0.5-3.5 s after their start
    (2026-12-15: 7 runs of 6000 states recorded 2713-5998 of them). So then
    one sample of ``probe``, a reliable writer that the node created after
    the writers to be recorded, goes out (``probe_msg()``), and the gate opens
    once every reliable reader
    of it has acknowledged it. A reader can only do that once its side has
    matched the probe's writer, and discovery announces a participant's
    writers in the order they were created: the readers have then matched
    the earlier writers too. The recorder subscribes to its reliable topics
    (``/diagnostics``, ``/clock``) before the loop's, so that by the time the
    count includes its loop readers, the probe's match with it has been made
    on the writer's side. ``repeat`` [s]: the probe is sent again this often
    (a new sample carries a heartbeat: a reader that missed the first sample,
    not matched yet, asks for it at once instead of at the writer's next
    periodic heartbeat, 3 s in Fast DDS: real time waited 3.2-3.4 s without
    it); None: once (lockstep's /clock of step 0, which must not be doubled).
    At most ``timeout`` s after the probe, then it opens with a warning; the
    count has no time limit (bringup starts the recorder itself).

    :meth:`ready` is called from the node's timer or tick: no blocking.

    Parameters
    ----------
    node : rclpy.node.Node
        For its logger.
    writer : rclpy.publisher.Publisher
        Whose subscriptions are counted.
    count : int
        Subscriptions to wait for; 0: open from the start.
    topic : str
        ``writer``'s topic, for the log lines.
    probe : rclpy.publisher.Publisher
        A reliable writer created after the writers to be recorded.
    probe_msg : callable, optional
        ``probe_msg()`` -> the message to send on ``probe``; default: a
        /diagnostics status of ``node``, WARN :attr:`text` (for a ``probe``
        that is the node's diagnostics writer).
    repeat : float or None
        [s] how often the probe is sent again; None: once.
    timeout : float
        [s] the longest wait after the first probe.

    Attributes: ``open`` (bool), ``waited`` [s] from the first :meth:`ready` to
    the opening, ``text`` ("waiting for N subscription(s) on TOPIC", for the
    node's diagnostics).

    """

    def __init__(self, node, writer, count, topic, probe, probe_msg=None, repeat=None,
                 timeout=READERS_TIMEOUT):
        self.node, self.writer, self.count, self.topic = node, writer, int(count), topic
        self.text = f'waiting for {self.count} subscription(s) on {topic}'
        if probe_msg is None:
            def probe_msg():
                return diagnostic_array(node, [diagnostic_status(node, WARN, self.text, {})])
        self.probe, self.probe_msg, self.timeout = probe, probe_msg, float(timeout)
        self.repeat = repeat
        self.probe_at = self.sent_at = None  # [s] when the probe went out first, last
        self.open = self.count <= 0
        self.waited = 0.0  # [s] from the first call to the opening
        self.first = None
        if not self.open:
            node.get_logger().info(f'{self.text} before the first step')

    def ready(self, now):
        """Whether the node may start; ``now``: a monotonic time [s]."""
        if self.open:
            return True
        if self.first is None:
            self.first = now
        counted = self.writer.get_subscription_count() >= self.count
        if not counted and self.probe_at is None:
            return False
        if counted and (self.probe_at is None or (self.repeat is not None
                                                  and now - self.sent_at >= self.repeat)):
            self.probe.publish(self.probe_msg())
            self.sent_at = now
            self.probe_at = now if self.probe_at is None else self.probe_at
        # (the timeout runs from the first probe even if the count drops again after
        # it, as a reader re-made or lost by discovery can make it: a CI run's controller
        # waited its whole 60 s so, the timeout checked only while counted)
        if counted and self.probe.wait_for_all_acked(Duration(seconds=0)):
            self.node.get_logger().info(f'{self.count} subscription(s) on {self.topic}, '
                                        'matched: starting')
        elif now - self.probe_at > self.timeout:
            self.node.get_logger().warning(
                f'{self.probe.topic_name} probe not acknowledged by every reader after '
                f'{self.timeout:g} s: starting anyway')
        else:
            return False
        self.open, self.waited = True, now - self.first
        return True


def worst(conditions):
    """Return (level, message) for the worst of the (level, text) conditions; OK when none."""
    conditions = [c for c in conditions if c is not None]
    if not conditions:
        return OK, 'ok'
    top = max(c[0] for c in conditions)
    return top, '; '.join(text for level, text in conditions if level == top)


def cycle_values(s):
    """Diagnostic key/values of a :meth:`redpar_ros.loop.CycleStats.snapshot`."""
    return {'rate achieved [Hz]': s['rate_hz'], 'compute median [ms]': s['compute_median_s']
            * 1e3, 'compute max [ms]': s['compute_max_s'] * 1e3, 'late cycles': s['late_total'],
            'late cycles (last window)': s['late']}


def latency_values(samples):
    """``latency median [ms]`` and ``latency max [ms]`` of ``samples`` [s] (0 when empty)."""
    lat = sorted(samples) or [0.0]
    return {'latency median [ms]': lat[len(lat) // 2] * 1e3, 'latency max [ms]': lat[-1] * 1e3}


def switch_values(switches):
    """Diagnostic key/values of the strategy switches (the last one and the worst bump)."""
    if not switches:
        return {'switches': 0}
    last = switches[-1]
    out = {'switches': len(switches),
           'last switch': f'{last.source}->{last.target} at cycle {last.cycle}',
           'switch bump [N m]': last.bump, 'switch jump [N m]': last.jump,
           'steady step of new law [N m]': last.steady, 'bump / steady step': last.ratio}
    measured = [r for r in switches if r.ratio is not None]
    if measured:
        w = max(measured, key=lambda r: r.bump)
        out.update({'worst switch bump [N m]': w.bump, 'worst switch': f'{w.source}->'
                    f'{w.target} at cycle {w.cycle}', 'worst bump / steady step': w.ratio})
    return out


class LogThrottle:
    """
    At most one message per ``period`` [s] and key, without rclpy's cost per call.

    rclpy's logger identifies its caller on every call that passes the severity
    (``inspect`` and file-system look-ups, for its ``once``/``throttle``
    filters): ~265 us per call here, paid even when the message is then
    throttled out. A fault that repeats every period (a rejected message, a
    failing law) would pay it every period, in the loop's thread, just when the
    loop is in trouble. This keeps the time of the last message per key and
    calls the logger only when one is due (``period`` inf: once per key).
    """

    def __init__(self, logger, period=1.0, clock=time.monotonic):
        self.logger, self.period, self.clock = logger, float(period), clock
        self._next = {}
        self.suppressed = 0

    def __call__(self, level, key, text):
        """
        Log ``text`` at ``level`` unless ``key`` logged within the period.

        ``level``: debug, info, warn, error, fatal. ``text`` may be a callable
        (formatted only when logged). Returns True when logged.
        """
        now = self.clock()
        if now < self._next.get(key, -math.inf):
            self.suppressed += 1
            return False
        self._next[key] = now + self.period
        text = text() if callable(text) else text
        # one call site per severity: rclpy refuses a call site that changes severity
        # ("Logger severity cannot be changed between calls")
        if level == 'error':
            self.logger.error(text)
        elif level == 'warn':
            self.logger.warn(text)
        elif level == 'info':
            self.logger.info(text)
        elif level == 'fatal':
            self.logger.fatal(text)
        else:
            self.logger.debug(text)
        return True


class CallbackErrors:
    """
    Exceptions caught in a node's callbacks: counted, logged (throttled) and reported.

    rclpy's EventsExecutor logs an exception that escapes a callback and then
    never calls that subscription's callback again: the node would run on,
    its diagnostics alive, and deaf. The nodes' subscriptions and timers run
    through :meth:`guard`: an unexpected exception is counted, logged at
    most once a second per callback, and the node's diagnostics report ERROR
    (:meth:`status`); the next message or tick is handled again. Expected
    faults (a bad message, a failing law) are handled where they occur;
    this is for the rest (a bug). KeyboardInterrupt and SystemExit pass.
    """

    def __init__(self, node):
        self.log = LogThrottle(node.get_logger(), 1.0)
        self.count = 0
        self.last = ''
        self._reported = 0

    def guard(self, name, callback):
        """Wrap ``callback``: it never raises an Exception into the executor (None instead)."""
        def guarded(*args):
            try:
                return callback(*args)
            except Exception as exc:  # noqa: BLE001 - reported, and the callback stays alive
                self.count += 1
                self.last = f'{name}: {type(exc).__name__}: {exc}'
                self.log('error', name, lambda: f'callback {self.last} '
                         '(caught; the node goes on and reports ERROR)')
                return None
        guarded.__wrapped__ = callback
        return guarded

    def status(self):
        """(ERROR, text) when errors were caught since the last call, else None."""
        if self.count == self._reported:
            return None
        new, self._reported = self.count - self._reported, self.count
        return ERROR, f'{new} callback errors, last {self.last}'

    def values(self):
        """Diagnostic key/values."""
        out = {'callback errors': self.count}
        if self.last:
            out['last callback error'] = self.last
        return out


class Rejections:
    """
    Counts rejected messages per topic and logs the reason.

    The reason is logged at most once a second per topic (:class:`LogThrottle`).
    """

    def __init__(self, node):
        self.node = node
        self.counts = {}
        self.last_reason = ''
        self.log = LogThrottle(node.get_logger(), 1.0)

    def __call__(self, topic, reason):
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.last_reason = f'{topic}: {reason}'
        self.log('warn', topic, lambda: f'rejected a message on {topic}: {reason}')

    @property
    def total(self):
        return sum(self.counts.values())

    def values(self):
        """Diagnostic key/values."""
        out = {f'rejected {t}': n for t, n in sorted(self.counts.items())}
        out['rejected total'] = self.total
        if self.last_reason:
            out['last rejection'] = self.last_reason
        return out


# ------------------------------------------------------------------------- parameters
def descriptor(description, lo=None, hi=None, integer=False, read_only=False, choices=(),
               dynamic=False):
    """Build a ParameterDescriptor with a range (both ends given), choices text and flags."""
    d = ParameterDescriptor(description=description, read_only=read_only,
                            dynamic_typing=dynamic)
    if choices:
        d.additional_constraints = 'one of: ' + ', '.join(choices)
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
    """
    Declare the parameters of ``table`` and return their values by name.

    ``table`` rows: ``(name, default, description, options)`` with the
    options of :func:`descriptor`; a default may be a ``Parameter.Type`` (no
    default value, e.g. an optional array).
    """
    return SimpleNamespace(**{name: declare(node, name, default, text, **options)
                              for name, default, text, options in table})


def to_ros(value):
    """Convert a core parameter value to a ROS parameter value (tuples -> lists of float)."""
    if isinstance(value, (tuple, list, array.array)):
        return [float(v) for v in value]
    return value


def declare_strategy_parameters(node, loop):
    """
    Declare every strategy's gains (:func:`strategy_parameters`) on ``node``.

    Defaults are the live controllers' values (robot file, then ``PARAMS``);
    values from a params file that differ are staged on ``loop`` (validated:
    ParameterError for a bad one, naming it, also for a value of the wrong type,
    which a vector's dynamic typing lets through: ``idc.kp:=['a','b','c']``).
    Returns the ROS name -> (strategy, key) map.
    """
    names, changed = {}, {}
    for name, (strategy, key, spec) in strategy_parameters().items():
        default = to_ros(loop.params(strategy)[key])
        value = node.declare_parameter(name, default, spec_descriptor(spec)).value
        try:
            same = to_ros(value) == default
        except (TypeError, ValueError):  # not numbers: loop.request says why, by name
            same = False
        if not same:
            changed[(strategy, key)] = value
        names[name] = (strategy, key)
    loop.request(changed)
    return names


def strategy_parameters():
    """
    ROS names of every strategy's gains, from the controllers' ``PARAMS``.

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
    """Build the ParameterDescriptor of a controller ParamSpec (its range and description)."""
    text = f'{spec.description}; range {spec.range_text()}'
    if spec.length and spec.broadcast:
        text += ' (a single number sets all)'
    scalar = not spec.length
    return descriptor(text, lo=spec.lo if scalar else None, hi=spec.hi, integer=spec.integer,
                      choices=spec.choices, dynamic=bool(spec.length and spec.broadcast))
