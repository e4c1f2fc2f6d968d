"""
The ``controller`` node: drive torques from the encoders and the reference.

Triggered by the feedback (read, compute, write in one cycle, like a drive bus
cycle): each /redpar/joint_states message is answered by one /redpar/command
stamped with the feedback's stamp. The per-cycle logic is
:class:`redpar_ros.loop.ControlLoop`, the one ``redpar-sim`` runs. With
``use_sim_time`` (lockstep) it answers only with the reference of the same
stamp; in real time it re-samples the reference at the feedback's time and
deserializes a new reference message only when the preview of the last one
no longer covers the horizon. Strategy and gains change at run time.
"""

import sys
import time

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from redpar_ros.controllers import COMMON_PARAMS, ParameterError
from redpar_ros.controllers.base import check_torque, torque_bounds
from redpar_ros.loop import (
    check_takeover_time,
    check_timeout,
    ControlLoop,
    CycleStats,
    LawTimes,
)
from redpar_ros.model import model_path, ModelError, RobotModel
from redpar_ros.nodes.common import (
    CallbackErrors,
    cycle_values,
    DEADLINES_MISSED,
    declare,
    declare_all,
    declare_strategy_parameters,
    DIAGNOSTICS_PERIOD,
    diagnostics_publisher,
    DRIVE_NAMES,
    ERROR,
    feedback_decoder,
    feedback_from_raw,
    joint_state_encoder,
    LogThrottle,
    loop_publisher,
    loop_subscription,
    PolledInput,
    PROBE_REPEAT,
    ReadersGate,
    ReferenceInput,
    Rejections,
    run_node,
    steady_clock,
    switch_values,
    TOPIC_COMMAND,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    TOPIC_REFERENCE,
    WARN,
    worst,
)
from redpar_ros.nodes.parameters import CONTROLLER, SOURCES
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

STATE_TOPIC = dict(zip(SOURCES, (TOPIC_JOINT_STATES, TOPIC_PLATFORM_STATE)))


class ControllerNode(Node):
    """Estimator + control law between /redpar/joint_states and /redpar/command."""

    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        p = declare_all(self, CONTROLLER)
        self.source = p.state_source
        common = {k: declare(self, k, s.default, s.description, lo=s.lo, hi=s.hi,
                             choices=s.choices) for k, s in COMMON_PARAMS.items()}
        if self.source not in SOURCES:
            raise ValueError(f'state_source must be one of {list(SOURCES)}, got {self.source!r}')
        self.dt = 1.0 / p.rate_hz
        self.loop = ControlLoop(RobotModel.default(), self.dt, p.strategy, **common,
                                feedback_timeout=p.feedback_timeout,
                                takeover_time=p.takeover_time, gap_fallback=p.gap_fallback)
        self.gains = declare_strategy_parameters(self, self.loop)  # idc.kp, gpc.lambda, ...
        self.effort_bounds = torque_bounds(self.loop.model.torque_limit)  # (round-off added)
        self.add_on_set_parameters_callback(self._on_set)
        self.strict = bool(self.get_parameter('use_sim_time').value)
        self.loop.realtime = not self.strict  # bounded steps (gpc.qp_time_limit) in real time
        self.clock, self.stats = steady_clock(), CycleStats(self.dt)
        self.rejected = Rejections(self)
        self.errors = CallbackErrors(self)  # an unexpected exception: ERROR, not a deaf node
        self.log = LogThrottle(self.get_logger(), 1.0)  # in the loop: cheap, throttled
        self.ref = ReferenceInput(self.dt, self.rejected)
        self.fb = self.last_cmd = self.answered = self.next = None
        self.dt_ns = round(self.dt * 1e9)
        self.t0_ns = None  # the first state's stamp: origin of the loop's time axis (take-overs)
        self.law_times = LawTimes()  # (strategy, prepared step) -> its cycle time [ns]
        self.law_ns = self.law_times.times  # (the estimates themselves)
        self.takeovers_logged = 0
        self.staged_sets = 0  # parameter sets staged since the last line about them
        self.fault, self.saturated, self.prepare_failures = '', 0, 0
        self.encode = joint_state_encoder(DRIVE_NAMES, ('effort',))
        self.pub = loop_publisher(self, JointState, TOPIC_COMMAND)
        self.diagnose = diagnostics_publisher(self)
        # real time: the first answer waits until the readers (plant, recorder) have
        # matched the command writer (the probe: a /diagnostics status, created after it)
        self.gate = ReadersGate(self, self.pub, 0 if self.strict else p.wait_for_subscribers,
                                TOPIC_COMMAND, self.diagnose.publisher, repeat=PROBE_REPEAT)
        self.decode = feedback_decoder(self.source)  # the plant's layout, else by name
        self.listeners = []  # callables given each command sent (in-process delivery)
        self.feedback_sub = loop_subscription(self, JointState, STATE_TOPIC[self.source],
                                              self._on_feedback, True, self.errors)
        if self.strict:  # lockstep: compute when the reference of the stamp arrives
            loop_subscription(self, JointTrajectory, TOPIC_REFERENCE, self._on_reference, True,
                              self.errors)
        else:  # real time: read when the cycle needs it (no wake-up per reference)
            self.ref_input = PolledInput(self, JointTrajectory, TOPIC_REFERENCE, raw=True)
        self.create_timer(DIAGNOSTICS_PERIOD,
                          self.errors.guard('diagnostics', self._publish_diagnostics),
                          clock=self.clock)
        self.get_logger().info(f'{p.strategy} at {p.rate_hz:g} Hz, state from {self.source}, '
                               f"{'lockstep (sim time)' if self.strict else 'real time'}, "
                               f'{model_path(self.loop.model)}')

    def _now(self):
        return time.monotonic()  # = self.clock (CLOCK_MONOTONIC), without rclpy's Time objects

    def _on_set(self, params):
        changes, named = {}, {}  # (the loop's keys; the parameters' names, for the log)
        for p in params:
            if p.name in self.gains:
                changes[self.gains[p.name]] = named[p.name] = p.value
            elif p.name == 'strategy' or p.name in COMMON_PARAMS:
                changes[p.name] = named[p.name] = p.value
        try:  # everything validated before anything is applied
            takeover = [check_takeover_time(p.value) for p in params
                        if p.name == 'takeover_time']
            timeout = [check_timeout('feedback_timeout', p.value) for p in params
                       if p.name == 'feedback_timeout']
            self.loop.request(changes)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # noqa: BLE001 - no parameter set may stop the node
            return SetParametersResult(successful=False, reason=(
                f'invalid value for {sorted(p.name for p in params)}: '
                f'{type(exc).__name__}: {exc}'))
        for p in params:
            if p.name == 'gap_fallback':  # (a bool: rclpy rejects another type)
                self.loop.gap_fallback = bool(p.value)
        if timeout:
            self.loop.feedback.timeout = timeout[-1]
        if takeover:
            self.loop.takeover_time = takeover[-1]  # (the next take-over's)
        if changes:  # throttled: rclpy's logger costs ~0.3-0.7 ms a call, in the loop's
            # thread (with a line per set, CI's storm of 100 sets a second made 5 % of the
            # periods late); every change is on /parameter_events all the same
            self.staged_sets += 1
            if self.log('info', 'staged', lambda: f'staged for the next cycle: {named}' + (
                    f' ({self.staged_sets - 1} more since the last such line: '
                    f'/parameter_events has them all)' if self.staged_sets > 1 else '')):
                self.staged_sets = 0
        return SetParametersResult(successful=True)

    def use_intra_process(self, plant):
        """
        Composed with ``plant`` (a :class:`PlantSimulator`, real time): in-process delivery.

        Like rclcpp's intra-process communication: the plant hands each state
        to :meth:`_on_feedback` right after publishing it, and each command
        goes to the plant (:meth:`PlantSimulator.use_intra_process`) right
        after it is published, with the same bytes, decoders and checks as
        over DDS, each side guarded by its own node's CallbackErrors; every
        message is still published (recorder, other processes). The controller's own
        DDS subscription of the state is dropped (its copies would cost an
        executor wake-up each): the composed controller hears only its plant.
        Returns False (nothing changed) for a lockstep plant.
        """
        topic = STATE_TOPIC[self.source]
        take_command = plant.use_intra_process(topic, self.errors.guard(topic, self._on_feedback))
        if take_command is None:
            return False
        if self.feedback_sub is not None:
            self.destroy_subscription(self.feedback_sub)
            self.feedback_sub = None
        self.listeners.append(take_command)
        return True

    def _on_feedback(self, raw):
        if not self.gate.open and not self.gate.ready(self._now()):
            return  # the first answer waits for the readers (wait_for_subscribers)
        topic = STATE_TOPIC[self.source]
        try:
            stamp, data = feedback_from_raw(raw, self.source, self.decode)
            if data[2] is not None:  # the drives saturate: an effort beyond is corrupt
                check_torque(data[2], 'effort', self.effort_bounds, DRIVE_NAMES)
        except ValueError as exc:  # MessageError, or the effort (nothing of it is used)
            return self.rejected(topic, str(exc))
        if not self.strict:  # real time: ROS time is the system clock (no rclpy Time, ~10 us)
            age = (time.time_ns() - stamp) * 1e-9
            if abs(age) > self.loop.feedback.timeout:
                return self.rejected(topic, f'stale: {age * 1e3:.1f} ms old' if age > 0 else
                                     f'stamped {-age * 1e3:.1f} ms in the future')
        self.loop.note_feedback(self._now(), restart=not self.strict)
        if stamp == self.answered:
            if self.strict and self.last_cmd is not None:
                self.pub.publish(self.last_cmd)  # the plant re-sent its state: answer again
            return
        self.fb = (stamp, data)
        self._cycle()

    def _on_reference(self, raw):
        self.ref.put(raw)
        if self.strict:
            self._cycle()

    def _cycle(self):
        if self.fb is None:
            return
        stamp, (q, qd, effort, truth) = self.fb
        nxt, self.next = self.next, None
        if nxt is not None and nxt[0] == stamp and nxt[1] == self.loop.rows_needed:
            window = nxt[2]  # read and re-sampled after the last cycle (_prepare)
        else:
            window = self._window(stamp)
        self.loop.max_horizon = self.ref.rows - 1 if self.ref.rows else None
        if window is None:
            return
        self.fb = None
        if self.t0_ns is None:
            self.t0_ns = stamp
        self.stats.start(self._now())
        t0 = time.perf_counter()
        try:
            X = truth if truth is not None else self.loop.estimate(q, qd, guess=window.y[0])
        except ModelError as exc:  # well-formed, but the four angles fit no pose
            return self.rejected(STATE_TOPIC[self.source], str(exc))
        try:
            late, key = self._deadline(stamp, window)
            t1 = time.perf_counter_ns()
            u = self.loop.step(X, window, u_applied=effort, t=self._loop_time(stamp),
                               late=late)
        except Exception as exc:  # noqa: BLE001 - a failing law must not stop the node
            self.fault = f'{type(exc).__name__}: {exc}'
            return self.log('error', 'no command', lambda: f'no command: {self.fault}')
        self.stats.work(time.perf_counter() - t0)
        self.saturated += bool(self.loop.last_info.get('saturated', False))
        self.last_cmd = self.encode(stamp, u)
        self.pub.publish(self.last_cmd)
        self.answered, self.fault = stamp, ''
        for deliver in self.listeners:
            deliver(self.last_cmd)
        if not self.strict:  # (the law's step to its command handed on: what the deadline
            self._time_law(key, time.perf_counter_ns() - t1)  # waits for)
        if self.loop.takeovers != self.takeovers_logged:  # started by this cycle (rare;
            self.takeovers_logged = self.loop.takeovers      # said after the command is out)
            self._log_takeover(self.loop.takeover)
        if self.loop.cycles == 1 and not self.strict:
            self._publish_diagnostics()  # at once: a trajectory's wait_for_controller reads it
        if not self.strict:
            self._prepare(stamp + self.dt_ns, law=time.time_ns() <= stamp + self.dt_ns)
        # (the law prepares only after a command in time: one after its deadline is
        # applied a period late, the next feedback reports another torque and a
        # prepared step would not apply; also where it is in time, composed: GPC's
        # preparation costs ~20 % more work, and a loop already behind its time
        # line sheds it this way. The reference window and the estimate's
        # kinematics do not depend on the command: prepared anyway, they leave
        # the next cycle's path, which would do them otherwise: there the reference
        # re-sampled took 29 us median, 119 us with a new message to read, composed)

    def _deadline(self, stamp, window):
        """
        Return (late, key): whether the active law's torque would come late (real time).

        Real time: (late, key). ``late``: the active law's torque would come after the
        period it is for has begun (``stamp`` + dt), at the rate its cycles took lately
        from here to the command published and handed on (prepared or full steps, as this
        one will be): the drives would apply it a period late, so the gap fallback answers
        (ControlLoop.step). ``key``: the estimate's.
        """
        if self.strict:
            return False, None
        key = (self.loop.strategy, self.loop.prepared_for(window))
        return self.law_times.late(time.time_ns(), stamp, self.dt_ns, key), key

    def _time_law(self, key, ns):
        """
        Learn the cycle time ``ns`` (step to command handed on) of the law under ``key``.

        A fallback's cycle decays the law's estimates instead.
        """
        info = self.loop.last_info
        self.law_times.learn((key[0], bool(info.get('prepared', False))), ns,
                             fallback=bool(info.get('fallback')))

    def _window(self, stamp):
        """
        Return the reference window at ``stamp`` in a cycle that was not prepared for it.

        Real time: from the message in use when it covers the rows needed; a new
        message is read (and its re-sampler built: ~90 us, composed) only when it
        does not. Otherwise the new one waits for the preparation after the
        command, as in a prepared cycle (at most one period). Most such cycles
        follow a late tick of the plant, whose state skips a period, and are
        among the slowest already.
        """
        rows = self.loop.rows_needed
        if not self.strict:
            if self.ref.rows:
                window = self.ref.window(stamp, rows, count=False)
                if window is not None and len(window.t) >= rows:
                    return window
            self._read_reference()
        return self.ref.window(stamp, rows, self.strict)

    def _read_reference(self):
        """Real time: hand the newest reference message, if one came, to the input."""
        raw = self.ref_input.take()
        if raw is not None:
            self.ref.put(raw)

    def _prepare(self, stamp, law=True):
        """
        After the command is out: the next cycle's reference window and the law's preparation.

        The feedback expected next is stamped one period later (the plant's
        time line). What needs no state is done now, in the idle time before
        it: read a new reference message, re-sample the window at ``stamp``,
        and ``ControlLoop.prepare`` (GPC linearises at its own prediction of
        the next state, see ``GPC.prepare``). A state with another stamp takes
        the full cycle. A reference message that arrives after this is read
        by the next cycle's preparation (at most one period later). Without
        ``law`` (the command was late) the law does not prepare.
        """
        self._read_reference()
        rows = self.loop.rows_needed
        window = self.ref.window(stamp, rows, count=False)
        if window is None:
            return
        self.next = (stamp, rows, window)  # (a change of horizon staged since: not used)
        try:
            self.loop.prepare(window, estimate=self.source == 'encoders', law=law,
                              t=self._loop_time(stamp))
        except Exception as exc:  # noqa: BLE001 - a failed preparation leaves the full cycle
            self.prepare_failures += 1
            # (bound now: ``exc`` is unbound once the except clause ends)
            self.log('warn', 'prepare', lambda exc=exc: f'preparation failed, full cycles: {exc}')

    def _loop_time(self, stamp):
        """
        Return the loop's time [s] of a feedback ``stamp`` [ns], since the first state's.

        (The time axis of ControlLoop.step and prepare, for take-overs.)
        """
        return (stamp - self.t0_ns) * 1e-9

    def _log_takeover(self, takeover):
        """Log a take-over that started (rare: the first cycle or a restart): say how far off."""
        self.get_logger().info(
            f'taking over {np.linalg.norm(takeover.e_p[:2]) * 1e3:.3g} mm, '
            f'{abs(takeover.e_p[2]) * 1e3:.3g} mrad, '
            f'{np.linalg.norm(takeover.e_v[:2]) * 1e3:.3g} mm/s off the reference: '
            f'blending onto it in {takeover.T:.3g} s (takeover_time {self.loop.takeover_time:g})')

    def _publish_diagnostics(self):
        now = self._now()
        loop, age = self.loop, self.loop.feedback.age(now)
        stale = loop.feedback_stale(now)
        s = self.stats.snapshot(now)
        level, text = worst([
            (ERROR, f'controller fault: {self.fault}') if self.fault else None,
            self.errors.status(),
            (ERROR, f'feedback stale ({age * 1e3:.0f} ms): not commanding') if stale else None,
            (WARN, self.gate.text) if not self.gate.open else
            (WARN, 'waiting for feedback and reference') if loop.cycles == 0 else None,
            (WARN, f"{s['late']} late cycles") if s['late'] else None])
        law = loop.ctrl.params
        values = {'strategy': loop.strategy, 'redundancy': law.get('redundancy', ''),
                  'preload [N m]': law.get('preload', ''), 'pending changes': len(loop.pending),
                  'cycles': loop.cycles, **cycle_values(s), 'saturated cycles': self.saturated,
                  'feedback age [ms]': age * 1e3, 'reference stale': self.ref.stale,
                  'references superseded unread': self.ref.unread,
                  'preview short': loop.short, 'prepared cycles': loop.prepared,
                  'take-overs': loop.takeovers, 'take-over holds': loop.takeover_holds,
                  'take-over left [s]': (
                      0.0 if loop.takeover is None or self.answered is None else
                      loop.takeover.left(self._loop_time(self.answered))),
                  'gap fallbacks': loop.fallbacks, 'late answers': loop.late_steps,
                  'longest feedback gap [ms]': loop.longest_gap * 1e3,
                  'preparations failed': self.prepare_failures,
                  'deadline missed': DEADLINES_MISSED[TOPIC_COMMAND],
                  **switch_values(loop.switches), **self.rejected.values(),
                  **self.errors.values()}
        self.diagnose(level, text, values)


def main(args=None):
    """Run the controller node until SIGINT/SIGTERM; 1 for a bad parameter."""
    return run_node(ControllerNode, 'controller', args)


if __name__ == '__main__':
    sys.exit(main())
