"""
The ``trajectory_publisher`` node: the reference sample and its preview.

Each /redpar/reference message carries the current sample (``points[0]``) and
the next ``preview`` samples, ``dt`` apart, with positions, velocities and
accelerations; ``header.stamp`` is the time of the current sample. In real
time it publishes on a steady timer at ``rate_hz`` / ``publish_every``, the
trajectory starting ``start_delay`` after its first message (which waits, with
``wait_for_subscribers`` N, until N readers have matched: ``ReadersGate``); with
``wait_for_controller`` NAME the motion rests at the start pose (its start keeps
moving on, ``start_delay`` ahead) until the controller NAME answers, as its
/diagnostics status says (``cycles`` > 0), so that it never starts before the
loop is closed (the controller's own wait for its readers can end after the
trajectory's: CI once saw it 1.3 s later, and the robot then had to catch up a
reference 15 cm away at full torque); with
``publish_every`` n a message carries ``preview + n - 1`` samples after its
current one, plus :data:`PREVIEW_SPARE` (the controller re-samples the newest
reference at each feedback stamp, so it still sees ``preview`` samples ahead at
every period, and parses a message only when the preview of the last one runs
out). With ``use_sim_time``
(lockstep) it publishes the sample of each /clock tick (``publish_every`` is
not used), the trajectory starting at sim time ``start_delay``.
"""

import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.node import Node
from redpar_ros.loop import CycleStats, reference_window
from redpar_ros.model import RobotModel
from redpar_ros.nodes.common import (
    CallbackErrors,
    cycle_values,
    DEADLINES_MISSED,
    declare_all,
    DIAGNOSTICS_PERIOD,
    diagnostics_publisher,
    DIAGNOSTICS_QOS,
    DrivenTick,
    loop_publisher,
    loop_subscription,
    OK,
    PROBE_REPEAT,
    ReadersGate,
    reference_encoder,
    run_node,
    stamp_ns,
    steady_clock,
    TOPIC_CLOCK,
    TOPIC_DIAGNOSTICS,
    TOPIC_REFERENCE,
    WARN,
    worst,
)
from redpar_ros.nodes.parameters import TRAJECTORY
from redpar_ros.trajectory import Trajectory
from rosgraph_msgs.msg import Clock as ClockMsg
from trajectory_msgs.msg import JointTrajectory

PREVIEW_SPARE = 2
"""Real time: samples a message carries beyond ``preview + publish_every - 1``.

The controller prepares the next period's window from the message in use right
after its command, before the message of that period is out (one sample), and a
message can reach it after the state of its period (one more). Without them GPC
found its preview short, and extrapolated it, in a third of its real-time cycles
(2056 of 5601, 2026-12-16). Lockstep: none (each message is used at its stamp).
"""


class TrajectoryPublisher(Node):
    """Samples a trajectory file and publishes it with a preview window."""

    def __init__(self, **kwargs):
        super().__init__('trajectory_publisher', **kwargs)
        p = declare_all(self, TRAJECTORY)
        rate, path, self.preview, self.loop = p.rate_hz, p.trajectory_file, p.preview, p.loop
        self.dt, self.dt_ns = 1.0 / rate, round(1e9 / rate)
        self.traj = Trajectory.from_yaml(path, dt=self.dt)
        self.traj.validate(RobotModel.default())
        self.delay_ns = round(p.start_delay * 1e9)
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self.origin = self.delay_ns if self.sim_time else None
        self.k, self.encoder = None, None
        self.every = 1 if self.sim_time else p.publish_every
        self.spare = 0 if self.sim_time else PREVIEW_SPARE
        self.add_post_set_parameters_callback(self._on_set)
        self.clock = steady_clock()
        self.stats = CycleStats(self.dt * self.every)
        self.pub = loop_publisher(self, JointTrajectory, TOPIC_REFERENCE)
        self.diagnose = diagnostics_publisher(self)
        # real time: the time line starts once the readers (controller, recorder) matched
        self.gate = ReadersGate(self, self.pub, 0 if self.sim_time else p.wait_for_subscribers,
                                TOPIC_REFERENCE, self.diagnose.publisher, repeat=PROBE_REPEAT)
        self.errors = CallbackErrors(self)  # an unexpected exception: ERROR, not a deaf node
        # real time: the motion waits for the controller's first answer (its diagnostics)
        self.awaited = '' if self.sim_time else p.wait_for_controller.strip()
        self.first = None        # stamp [ns] of the first message
        self.waited = 0.0        # [s] the motion waited for the controller
        self.diag_sub = None
        if self.awaited:
            self.diag_sub = self.create_subscription(
                DiagnosticArray, TOPIC_DIAGNOSTICS,
                self.errors.guard('diagnostics in', self._on_diagnostics), DIAGNOSTICS_QOS)
        self.timer = None  # real time: the tick's rclpy timer, until drive_ticks()
        if self.sim_time:
            loop_subscription(self, ClockMsg, TOPIC_CLOCK, self._on_clock, errors=self.errors)
        else:
            self.timer = self.create_timer(self.dt * self.every,
                                           self.errors.guard('tick', self._on_tick),
                                           clock=self.clock)
        self.create_timer(DIAGNOSTICS_PERIOD,
                          self.errors.guard('diagnostics', self._publish_diagnostics),
                          clock=self.clock)
        self.get_logger().info(f'{path}: {self.traj.duration:.3f} s, {self.traj.n_samples} '
                               f'samples at {rate:g} Hz, preview {self.preview}'
                               + (f', every {self.every}th sample published' if self.every > 1
                                  else ''))

    def _on_set(self, params):
        """After a change was accepted (the descriptors check the ranges): use it."""
        for p in params:
            if p.name in ('preview', 'loop'):
                setattr(self, p.name, p.value)

    def drive_ticks(self):
        """
        Hand the tick over to the runner, as ``PlantSimulator.drive_ticks`` does.

        The rclpy timer is cancelled and a ``DrivenTick`` returned (none on sim time).
        """
        if self.timer is None:
            return []
        tick = DrivenTick.from_timer(self, self.timer,
                                     self.errors.guard('tick', lambda _due: self._on_tick()))
        self.timer = None
        return [tick]

    def _on_diagnostics(self, msg):
        """
        Note when the controller answers (real time, ``wait_for_controller``).

        Real time, ``wait_for_controller``: the controller answers once its status
        counts cycles; the motion then starts ``start_delay`` later (:meth:`_on_tick`).
        """
        name = f'redpar/{self.awaited}'
        for st in msg.status:
            if st.name == name and any(kv.key == 'cycles' and kv.value.isdigit()
                                       and int(kv.value) > 0 for kv in st.values):
                self.awaited = ''  # the subscription goes in the next tick
                return

    def _on_tick(self):
        if self.origin is None and not self.gate.ready(time.monotonic()):
            return
        now = self.get_clock().now().nanoseconds
        if self.origin is None:
            self.origin = now + self.delay_ns
            self.first = now
        elif self.awaited:  # the motion waits: its start moves on, by whole periods
            behind = now + self.delay_ns - self.origin
            if behind > 0:
                self.origin += -(-behind // self.dt_ns) * self.dt_ns
        elif self.diag_sub is not None:
            self.destroy_subscription(self.diag_sub)
            self.diag_sub = None
            self.waited = (now - self.first) * 1e-9
            self.get_logger().info(f'the controller answers after {self.waited:.3f} s: the '
                                   f'motion starts in {self.delay_ns * 1e-9:g} s')
        self._publish_at(now)

    def _on_clock(self, msg):
        self._publish_at(stamp_ns(msg.clock))

    def _publish_at(self, t_ns):
        self.stats.start(time.monotonic())  # the steady clock's time base
        t0 = time.perf_counter()
        self.k = (t_ns - self.origin) // self.dt_ns
        w = reference_window(self.traj, self.k, self.preview + self.every - 1 + self.spare,
                             self.loop)
        if self.encoder is None or self.encoder.n != w.y.size * 3:
            self.encoder = reference_encoder(len(w.t), self.dt)
        self.pub.publish(self.encoder(self.origin + self.k * self.dt_ns,
                                      np.concatenate([w.y.ravel(), w.ydot.ravel(),
                                                      w.yddot.ravel()])))
        self.stats.work(time.perf_counter() - t0)

    def _publish_diagnostics(self):
        s = self.stats.snapshot(time.monotonic())
        k, n = self.k, self.traj.n_samples
        if k is None:
            state = (self.gate.text if not self.gate.open else
                     'waiting for ' + ('/clock' if self.sim_time else 'the first tick'))
        elif self.awaited:
            state = f'at rest until {self.awaited} answers, then {self.delay_ns * 1e-9:g} s'
        elif k < 0:
            state = f'at rest, motion starts in {-k * self.dt:.3f} s'
        elif k < n or self.loop:
            state = 'looping' if self.loop and k >= n else 'running'
        else:
            state = 'finished: holding the final pose'
        level, text = worst([self.errors.status(),
                             (WARN, state) if k is None or self.awaited else None,
                             (WARN, f"{s['late']} late cycles") if s['late'] else None])
        values = {'state': state, 'sample': k if k is not None else '-', 'samples': n,
                  'trajectory time [s]': (k or 0) * self.dt,
                  'start stamp [ns]': self.origin if self.origin is not None else '-',
                  'first stamp [ns]': self.first if self.first is not None else '-',
                  'waited for the controller [s]': self.waited,
                  'preview': self.preview, 'publish every': self.every, 'loop': self.loop,
                  **cycle_values(s),
                  'deadline missed': DEADLINES_MISSED[TOPIC_REFERENCE], **self.errors.values()}
        if level == OK:
            text = state
        self.diagnose(level, text, values)


def main(args=None):
    """Run the trajectory publisher until SIGINT/SIGTERM; 1 for a bad trajectory."""
    return run_node(TrajectoryPublisher, 'trajectory_publisher', args)


if __name__ == '__main__':
    sys.exit(main())
