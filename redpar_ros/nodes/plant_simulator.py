"""
The ``plant_simulator`` node: the robot's drives and mechanism, simulated.

``mode: realtime``: the plant advances on its own steady timer with the newest
valid command held (zero-order hold), like real drives; a late tick takes the
periods it owes (:class:`redpar_ros.loop.StepSchedule`); with no valid command
for ``command_timeout`` it applies zero torque (ERROR). States are stamped on
the wall-clock time line. The command answering the last state is taken when
it arrives and the next step computed then (:meth:`PlantLoop.prepare`): the
tick installs it and publishes at once, bit for bit what it would compute
itself, with the step's cost off the path from tick to state.

``mode: lockstep``: it advances only when the command answering its last state
(same ``header.stamp``) arrives, publishes ``/clock`` (sim time ``k dt``) and
re-publishes its state when no answer came within ``lockstep_retry``; the run
is deterministic and equals ``redpar-sim``'s.
"""

from itertools import islice
import math
import sys
import time

import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from redpar_ros.loop import CycleStats, PlantLoop
from redpar_ros.model import model_path, RobotModel
from redpar_ros.nodes.common import (
    CallbackErrors,
    CLOCK_QOS,
    command_decoder,
    command_from_raw,
    COORDINATE_NAMES,
    cycle_values,
    DEADLINES_MISSED,
    declare_all,
    DIAGNOSTICS_PERIOD,
    diagnostics_publisher,
    DRIVE_NAMES,
    DrivenTick,
    ERROR,
    joint_state_encoder,
    latency_values,
    LogThrottle,
    loop_publisher,
    loop_subscription,
    MessageError,
    PolledInput,
    PROBE_REPEAT,
    ReadersGate,
    Rejections,
    run_node,
    steady_clock,
    time_msg,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    WARN,
    worst,
)
from redpar_ros.nodes.parameters import MODES, PLANT
from redpar_ros.plant import Plant
from redpar_ros.trajectory import Trajectory
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

#: How far [ns] the system clock may move against the monotonic one before a real-time
#: plant's stamps follow it (see PlantSimulator._messages).
CLOCK_RESYNC_NS = 100_000


class PlantSimulator(Node):
    """Simulated drives: /redpar/command in, /redpar/joint_states and ground truth out."""

    def __init__(self, **kwargs):
        super().__init__('plant_simulator', **kwargs)
        p = declare_all(self, PLANT)
        if p.mode not in MODES:
            raise ValueError(f'mode must be one of {MODES}, got {p.mode!r}')
        self.mode, self.retry, self.lockstep = p.mode, p.lockstep_retry, p.mode == 'lockstep'
        self.add_post_set_parameters_callback(self._on_set)  # command_timeout may change
        self.dt, self.dt_ns = 1.0 / p.rate_hz, round(1e9 / p.rate_hz)
        extra = {'backlash': p.backlash} if p.backlash else {}  # only when asked for
        self.plant = Plant(RobotModel.default(), dt=self.dt, noise_std_m=p.noise_std_m,
                           seed=p.seed, payload_fraction=p.payload_fraction,
                           joint_friction=p.joint_friction, **extra)
        self.plant.reset(Trajectory.from_yaml(p.trajectory_file, dt=self.dt).initial_pose
                         if p.initial_pose is None else list(p.initial_pose))
        self.loop = PlantLoop(self.plant, p.command_timeout, round(p.duration / self.dt))
        self.clock, self.stats = steady_clock(), CycleStats(self.dt)
        self.rejected = Rejections(self)
        self.errors = CallbackErrors(self)  # an unexpected exception: ERROR, not a deaf node
        self.log = LogThrottle(self.get_logger(), 1.0)  # in the loop: cheap, throttled
        self.log_once = LogThrottle(self.get_logger(), math.inf)
        self.finished = Future()  # done at the end of ``duration``
        self.origin, self.stamp, self.msgs, self.sent_at, self.latency = 0, None, (), 0.0, []
        self.retries = self.fresh = 0
        self.delivered = 0.0  # [s] spent in in-process listeners this tick (not the plant's)
        self.accepted = None  # (stamp, torque) of the last command taken: duplicates dropped
        self.accepted_raw = None  # its bytes: the same bytes again are dropped undecoded
        self.listeners = {}  # topic -> callables given each state sent (in-process delivery)
        self.commands = None  # PolledInput of the commands, with in-process delivery
        self.encode = (joint_state_encoder(DRIVE_NAMES),
                       joint_state_encoder(COORDINATE_NAMES, ('position', 'velocity')))
        self.topics = [TOPIC_JOINT_STATES, TOPIC_PLATFORM_STATE]
        self.pubs = [loop_publisher(self, JointState, t) for t in self.topics]
        self.state_pub = self.pubs[0]
        self.diagnose = diagnostics_publisher(self)
        self.decode = command_decoder()  # the controller's layout, else by name
        self.command_sub = loop_subscription(self, JointState, TOPIC_COMMAND, self._on_command,
                                             True, self.errors)
        self.timer = None  # the tick's rclpy timer (real time), until drive_ticks()
        if self.lockstep:  # /clock first: the reference is then on its way
            self.pubs.insert(0, self.create_publisher(ClockMsg, TOPIC_CLOCK, CLOCK_QOS))
            self.topics.insert(0, TOPIC_CLOCK)
        # hold the first state until this many readers (controller, recorder) have matched
        # the state writers: lockstep, the /clock of step 0 is the probe (sent alone first);
        # real time, a /diagnostics status (the first tick, and with it step 0, waits)
        self.gate = ReadersGate(
            self, self.state_pub, p.wait_for_subscribers, TOPIC_JOINT_STATES,
            *((self.pubs[0], lambda: self.msgs[0]) if self.lockstep else
              (self.diagnose.publisher, None, PROBE_REPEAT)))
        if self.lockstep:
            self.create_timer(self.retry / 2, self.errors.guard('retry', self._on_retry),
                              clock=self.clock)
            self._publish()
        else:  # each command on arrival: the answer to the last state prepares the next step
            self.origin = None  # the wall-clock time of step 0, at the first tick
            self.grid_ns = None  # the monotonic time [ns] of step 0's grid point, idem
            self.clock_offset = self.clock_resyncs = 0  # system - monotonic clock [ns]
            self.timer = self.create_timer(self.dt, self.errors.guard('tick', self._on_tick),
                                           clock=self.clock)
        self.create_timer(DIAGNOSTICS_PERIOD,
                          self.errors.guard('diagnostics', self._publish_diagnostics),
                          clock=self.clock)
        self.get_logger().info(f'{self.mode} at {p.rate_hz:g} Hz from pose '
                               f'{np.round(self.plant.pose, 6).tolist()}, '
                               f'{model_path(self.plant.model)}')

    def _now(self):
        return time.monotonic()  # = self.clock (CLOCK_MONOTONIC), without rclpy's Time objects

    def _on_set(self, params):
        hold = self.loop.hold
        hold.timeout = {p.name: p.value for p in params}.get('command_timeout', hold.timeout)

    def use_intra_process(self, topic, on_state):
        """
        Composed with a controller in this process: in-process delivery both ways.

        ``on_state(raw)`` is called with the serialized bytes of each state
        published on ``topic``, right after it is published. Returns the
        callable that takes the controller's commands (serialized bytes, the
        same decoder and checks as the subscription, guarded by this node's
        :class:`CallbackErrors`), or None for a lockstep plant (nothing changed).

        The DDS subscription of /redpar/command (whose copies of the in-process
        commands would cost an executor wake-up each) is replaced by a
        :class:`PolledInput` that the tick reads: a command from another
        process is still taken, at the tick; the in-process ones, delivered
        again by DDS, are dropped there as duplicates.
        """
        if self.lockstep:
            return None
        if self.commands is None:
            self.destroy_subscription(self.command_sub)
            self.command_sub = None
            self.commands = PolledInput(self, JointState, TOPIC_COMMAND, raw=True)
        self.listeners.setdefault(topic, []).append(on_state)
        return self.errors.guard(TOPIC_COMMAND, self._on_command)

    def _on_command(self, raw):
        if raw == self.accepted_raw:
            return  # the same bytes again: composed, in-process and then by DDS (~15 us)
        try:
            stamp, u = command_from_raw(raw, self.decode)
        except MessageError as exc:
            return self.rejected(TOPIC_COMMAND, str(exc))
        accepted = self.accepted
        if accepted is not None and accepted[0] == stamp and np.array_equal(accepted[1], u):
            return  # the same command again (in-process and DDS delivery, or re-sent)
        now = self._now()
        answers = stamp == self.stamp  # answers the last state published
        if self.lockstep and not answers:
            return  # an answer to an older state, re-sent: already applied
        self.loop.hold.accept(u, now)
        self.accepted = (stamp, self.loop.hold.u)
        self.accepted_raw = bytes(raw) if isinstance(raw, (bytes, bytearray)) else None
        if self.lockstep:  # latency: state published -> its answer
            self.latency.append(now - self.sent_at)
            self._advance(u)
        else:  # latency: state measured -> its answer applied
            self.latency.append((self.get_clock().now().nanoseconds - stamp) * 1e-9)
            if answers and self.origin is not None and not self.finished.done():
                self.loop.prepare(self.loop.hold.u, after=self._messages)
        self.fresh += answers

    def drive_ticks(self):
        """
        Hand the tick over to the runner: its rclpy timer is cancelled.

        The :class:`~redpar_ros.nodes.common.DrivenTick` returned (a list, empty in
        lockstep) is called by :func:`~redpar_ros.nodes.common.spin` when due.

        ``run_node`` and ``redpar-bringup --composed`` do this: the tick then
        runs ~0.08 ms sooner after its due time (median) and costs one thread
        hop less than through the EventsExecutor's timer. A plant spun by any
        other executor keeps its timer.
        """
        if self.timer is None:  # lockstep (no tick), or handed over already
            return []
        tick = DrivenTick.from_timer(self, self.timer, self.errors.guard('tick', self._tick_at))
        self.timer = None
        return [tick]

    def _on_tick(self):  # the rclpy timer's callback (no parameter: no TimerInfo passed)
        self._tick_at(None)

    def _tick_at(self, due):
        """
        Run one tick.

        ``due``: the time [s, monotonic] it was due on its grid, or None
        (from the rclpy timer: found from the timer's next call).
        """
        if self.finished.done():  # lingering before exit: nothing more to send
            return
        now = self._now()
        if self.origin is None and not self.gate.ready(now):
            return  # step 0 waits for the readers (wait_for_subscribers)
        self.stats.start(now)
        t0 = time.perf_counter()
        first, k = self.origin is None, self.loop.k
        # Each tick is placed on its timer's grid (the time it was due): the time line
        # starts at the first tick's grid point (the stamps are the times the ticks were
        # due, what the deadline stamp + dt of a command means), and the steps owed are
        # counted between grid points, rounded: a tick takes exactly its own step
        # whatever its jitter and however late the first callback ran.
        due_at = now - self._tick_lateness() if due is None else min(due, now)
        if first:
            self.grid_ns = round(due_at * 1e9)
            self.clock_offset = time.time_ns() - time.monotonic_ns()  # system - monotonic
            self.origin = self.clock_offset + self.grid_ns
            now = due_at
        else:
            now = due_at + 0.5 * self.dt
        if self.commands is not None:  # composed: a command from another process
            msg = self.commands.take()
            if msg is not None:
                self._on_command(msg)
        if self.loop.tick(now):
            self.log('error', 'timeout', 'no valid command within command_timeout: zero torque')
        self.delivered = 0.0
        if self.loop.prepared_result is not None:  # computed when the answer came
            self.stamp, self.msgs = self.loop.prepared_result
            self._send()
        elif first or self.loop.k != k:  # no step, no new state: nothing to send
            self._publish()
        self._check_end()
        self.stats.work(time.perf_counter() - t0 - self.delivered)

    def _tick_lateness(self):
        """How long after its place on the timer's grid [s] this tick runs, in [0, dt)."""
        try:
            until = self.timer.time_until_next_call()
        except Exception:  # noqa: BLE001 - no grid to align to: start now
            until = None
        if until is None:
            return 0.0
        return (self.dt - until * 1e-9) % self.dt

    def _on_retry(self):
        now = self._now()
        self.loop.state = self.loop.hold.torque(now)[1]
        if self.msgs and now - self.sent_at > self.retry and not self.finished.done():
            self.retries += self.gate.open
            self._send()

    def _advance(self, u):
        if self.loop.advance(u):
            self._publish()
        self._check_end()

    def _check_end(self):
        if self.loop.fault and not self.finished.done():
            self.log_once('error', 'stopped', lambda: f'plant stopped: {self.loop.fault}')
        elif self.loop.done and not self.finished.done():
            self.get_logger().info(f'duration reached after {self.loop.k} steps')
            self.finished.set_result(self.loop.k)

    def _messages(self):
        """(stamp [ns], (joint state, platform state) serialized) of the plant as it is now."""
        n = self.loop.k + self.loop.schedule.skipped
        if self.lockstep:
            stamp = self.origin + n * self.dt_ns
        else:
            # The system clock's time (ROS time) of step n's grid point: the ticks keep
            # the monotonic clock, and the system clock can run at another rate (slewed:
            # 5 ms/s seen on this VM). Every node compares stamps with the system clock
            # (the controller's feedback age, the reference's time line): stamps counted
            # on from step 0's made each state 5 ms older a second, and after 2 s the
            # controller refused them all as stale. The offset between the two clocks is
            # read each time and taken over once it has moved CLOCK_RESYNC_NS: stamps on
            # the grid of step 0's (n periods apart), within 0.1 ms of the system clock.
            # (the system clock read between two monotonic reads: a read that the
            # machine interrupted for more than 20 us is not taken for a moved clock)
            m0 = time.monotonic_ns()
            wall = time.time_ns()
            m1 = time.monotonic_ns()
            offset = wall - ((m0 + m1) >> 1)
            if m1 - m0 < 20_000 and abs(offset - self.clock_offset) > CLOCK_RESYNC_NS:
                self.log_once('warn', 'clock', lambda o=offset - self.clock_offset: (
                    f'the system clock moved {o * 1e-6:+.3f} ms against the monotonic one: '
                    'the stamps follow the system clock'))
                self.clock_offset = offset
                self.clock_resyncs += 1
            stamp = self.clock_offset + self.grid_ns + n * self.dt_ns
        q, qd = self.plant.encoders()
        return stamp, (self.encode[0](stamp, np.concatenate([q, qd, self.loop.applied])),
                       self.encode[1](stamp, self.plant.state))

    def _publish(self):
        self.stamp, self.msgs = self._messages()
        if self.lockstep:
            self.msgs = (ClockMsg(clock=time_msg(self.stamp)),) + self.msgs
        self._send()

    def _send(self):
        first = 0
        if not self.gate.open:  # lockstep, before the first state: the retry timer tries again
            if not self.gate.ready(self._now()):
                return
            first = 1  # the /clock of step 0 is out already (the probe)
        self.sent_at = self._now()
        for topic, pub, msg in islice(zip(self.topics, self.pubs, self.msgs), first, None):
            pub.publish(msg)
            for deliver in self.listeners.get(topic, ()):  # in-process: the controller now
                t0 = time.perf_counter()
                deliver(msg)
                self.delivered += time.perf_counter() - t0

    def _publish_diagnostics(self):
        now, loop, lockstep = self._now(), self.loop, self.lockstep
        state = loop.state
        s, latency, self.latency = self.stats.snapshot(now), latency_values(self.latency), []
        action = 'waiting' if lockstep else 'zero torque'
        level, text = worst([
            (ERROR, f'plant stopped: {loop.fault}') if loop.fault else None,
            self.errors.status(),
            (ERROR, f'no valid command for {loop.hold.watchdog.age(now) * 1e3:.0f} ms: {action}')
            if state == 'timeout' else None,
            (WARN, self.gate.text) if not self.gate.open else
            (WARN, f'waiting for the first command: {action}') if state == 'waiting' else None,
            (WARN, f"{s['late']} late cycles") if s['late'] else None])
        values = {'mode': self.mode, 'sim time [s]': loop.k * self.dt, 'steps': loop.k,
                  'command': state, 'command timeouts': loop.hold.timeouts,
                  'applied torque [N m]': np.round(loop.applied, 4).tolist(),
                  'saturated steps': loop.saturated, **cycle_values(s),
                  'answers in time': self.fresh, 'prepared steps': loop.prepared_used,
                  'waited for readers [s]': self.gate.waited,
                  'start stamp [ns]': self.origin if self.origin is not None else '-',
                  **latency, 'deadline missed':
                  DEADLINES_MISSED[TOPIC_JOINT_STATES] + DEADLINES_MISSED[TOPIC_PLATFORM_STATE],
                  **self.rejected.values(), **self.errors.values()}
        values.update({'re-published states': self.retries} if lockstep else
                      {'skipped periods': loop.schedule.skipped})
        self.diagnose(level, text, values)


def main(args=None):
    """Run the plant until SIGINT/SIGTERM or the end of ``duration``; 1 for a bad setup."""
    return run_node(PlantSimulator, 'plant_simulator', args, until=lambda node: node.finished)


if __name__ == '__main__':
    sys.exit(main())
