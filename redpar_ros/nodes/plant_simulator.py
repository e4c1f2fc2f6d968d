"""The ``plant_simulator`` node: the robot's drives and mechanism, simulated.

``mode: realtime`` -- the plant advances on its own steady timer with the
latest valid command held (zero-order hold), like real drives: a late tick
takes the periods it owes (:class:`redpar_ros.loop.StepSchedule`). With no
valid command for ``command_timeout`` it applies zero torque (ERROR). States
are stamped on the wall-clock time line, ``t_start + k dt``.

``mode: lockstep`` -- the plant advances only when the command answering its
last state (same ``header.stamp``) arrives; it publishes ``/clock`` (sim time
``k dt`` from 0) and re-publishes its state when no answer came within
``lockstep_retry``. The run is deterministic and equals ``redpar-sim``'s.
"""

import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState

from redpar_ros import config_path
from redpar_ros.loop import CommandHold, CycleStats, StepSchedule
from redpar_ros.model import RobotModel
from redpar_ros.nodes.common import (CLOCK_QOS, COORDINATE_NAMES, DIAGNOSTICS_PERIOD,
                                     DIAGNOSTICS_QOS, DRIVE_NAMES, ERROR, TOPIC_CLOCK,
                                     TOPIC_COMMAND, TOPIC_DIAGNOSTICS, TOPIC_JOINT_STATES,
                                     TOPIC_PLATFORM_STATE, WARN, MessageError, Rejections,
                                     cycle_values, declare, diagnostic_array,
                                     diagnostic_status, joint_state_encoder, joint_values,
                                     loop_publisher, loop_subscription, stamp_ns,
                                     steady_clock, time_msg, worst)
from redpar_ros.plant import Plant, PlantError
from redpar_ros.trajectory import Trajectory

MODES = ("realtime", "lockstep")
PLANT_OPTIONS = (("noise_std_m", "encoder noise std at the arm tips [m]", 0.01),
                 ("payload_fraction", "extra payload / platform mass and inertia", 10.0),
                 ("joint_friction", "viscous drive friction [N m s/rad]", 100.0),
                 ("backlash", "gear backlash of each drive [rad] (0: none)", 0.1))


class PlantSimulator(Node):
    """Simulated drives: /redpar/command in, /redpar/joint_states and ground truth out."""

    def __init__(self, **kwargs):
        super().__init__("plant_simulator", **kwargs)
        self.mode = declare(self, "mode", "realtime", "realtime: own timer, zero-order hold; "
                            "lockstep: step on each answer, publish /clock", choices=MODES,
                            read_only=True)
        rate = declare(self, "rate_hz", 1000.0, "simulation rate [Hz]", lo=1.0, hi=10000.0,
                       read_only=True)
        timeout = declare(self, "command_timeout", 0.01, "no valid command for this long [s]: "
                          "zero torque (default 10 periods at 1 kHz)", lo=1e-4, hi=60.0)
        opts = {k: declare(self, k, 0.0, text, lo=0.0, hi=hi, read_only=True)
                for k, text, hi in PLANT_OPTIONS}
        seed = declare(self, "seed", 0, "noise seed", lo=0, hi=2**31 - 1, integer=True,
                       read_only=True)
        path = declare(self, "trajectory_file", str(config_path("trajectory.yaml")),
                       "trajectory whose start is the default initial pose", read_only=True)
        pose = self.declare_parameter("initial_pose", Parameter.Type.DOUBLE_ARRAY).value
        duration = declare(self, "duration", 0.0, "simulated time after which the plant "
                           "stops and the node exits [s] (0: run forever)", lo=0.0, hi=1e6,
                           read_only=True)
        self.retry = declare(self, "lockstep_retry", 0.05, "lockstep: re-publish the state "
                             "when no answer came within this [s]", lo=1e-3, hi=10.0)
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        self.dt, self.dt_ns = 1.0 / rate, round(1e9 / rate)
        opts = {k: v for k, v in opts.items() if v or k != "backlash"}
        self.plant = Plant(RobotModel.default(), dt=self.dt, seed=seed, **opts)
        self.plant.reset(Trajectory.from_yaml(path, dt=self.dt).initial_pose
                         if pose is None else list(pose))
        self.steps, self.hold = round(duration / self.dt), CommandHold(timeout)
        self.clock, self.stats, self.rejected = steady_clock(), CycleStats(self.dt), Rejections(self)
        self.schedule, self.finished = StepSchedule(self.dt), Future()
        self.k, self.origin, self.stamp, self.msgs, self.sent_at = 0, None, None, (), 0.0
        self.applied, self.latency, self.hold_state = np.zeros(4), [], "waiting"
        self.fault, self.saturated, self.retries, self.fresh, self.missed = "", 0, 0, 0, 0
        self.encode = (joint_state_encoder(DRIVE_NAMES),
                       joint_state_encoder(COORDINATE_NAMES, ("position", "velocity")))
        self.pubs = [loop_publisher(self, JointState, t, self._on_deadline)
                     for t in (TOPIC_JOINT_STATES, TOPIC_PLATFORM_STATE)]
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              DIAGNOSTICS_QOS)
        loop_subscription(self, JointState, TOPIC_COMMAND, self._on_command)
        if self.mode == "lockstep":  # /clock first: the reference is then on its way
            self.pubs.insert(0, self.create_publisher(ClockMsg, TOPIC_CLOCK, CLOCK_QOS))
            self.create_timer(self.retry / 2, self._on_retry, clock=self.clock)
            self._publish()
        else:
            self.create_timer(self.dt, self._on_tick, clock=self.clock)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=self.clock)
        self.get_logger().info(f"{self.mode} at {rate:g} Hz from pose "
                               f"{np.round(self.plant.pose, 6).tolist()}")

    def _now(self):
        return self.clock.now().nanoseconds * 1e-9

    def _on_deadline(self, topic):
        self.missed += 1

    def _on_command(self, msg):
        try:
            u = joint_values(msg.name, DRIVE_NAMES, {"effort": msg.effort}, ("effort",))["effort"]
        except MessageError as exc:
            return self.rejected(TOPIC_COMMAND, str(exc))
        stamp, now = stamp_ns(msg.header.stamp), self._now()
        answers = stamp == self.stamp  # answers the last state published
        if self.mode == "lockstep" and not answers:
            return  # an answer to an older state, re-sent: already applied
        self.hold.accept(u, now)
        if answers:
            self.fresh += 1
            self.latency.append(now - self.sent_at)
        if self.mode == "lockstep":
            self._advance(u)

    def _on_tick(self):
        now = self._now()
        self.stats.start(now)
        t0 = time.perf_counter()
        if self.origin is None:
            self.origin = self.get_clock().now().nanoseconds
        for _ in range(self.schedule.due(now)):
            u, state = self.hold.torque(now)
            if state == "timeout" and self.hold_state != "timeout":
                self.get_logger().error(f"no valid command for {self.hold.timeout * 1e3:g} ms:"
                                        " zero torque")
            self.hold_state = state
            self._advance(u, publish=False)
        self._publish()
        self.stats.work(time.perf_counter() - t0)

    def _on_retry(self):
        now = self._now()
        self.hold_state = self.hold.torque(now)[1]
        if self.msgs and now - self.sent_at > self.retry and not self.finished.done():
            self.retries += 1
            self._send()

    def _advance(self, u, publish=True):
        if self.fault or self.finished.done():
            return
        try:
            res = self.plant.step(u)
        except PlantError as exc:
            self.fault = str(exc)
            return self.get_logger().error(f"plant stopped: {exc}")
        self.k, self.applied = self.k + 1, res.applied
        self.saturated += bool(res.saturated.any())
        if publish:
            self._publish()
        if self.steps and self.k >= self.steps:
            self._publish()
            self.get_logger().info(f"duration reached after {self.k} steps")
            self.finished.set_result(self.k)

    def _publish(self):
        offset = 0 if self.mode == "lockstep" else self.origin + round(self.schedule.offset * 1e9)
        self.stamp = offset + self.k * self.dt_ns
        q, qd = self.plant.encoders()
        self.msgs = (self.encode[0](self.stamp, np.concatenate([q, qd, self.applied])),
                     self.encode[1](self.stamp, self.plant.state))
        if self.mode == "lockstep":
            self.msgs = (ClockMsg(clock=time_msg(self.stamp)),) + self.msgs
        self._send()

    def _send(self):
        self.sent_at = self._now()
        for pub, msg in zip(self.pubs, self.msgs):
            pub.publish(msg)

    def _publish_diagnostics(self):
        now, state, lockstep = self._now(), self.hold_state, self.mode == "lockstep"
        s, lat = self.stats.snapshot(now), sorted(self.latency) or [0.0]
        self.latency = []
        level, text = worst([
            (ERROR, f"plant stopped: {self.fault}") if self.fault else None,
            (ERROR, f"no valid command for {self.hold.watchdog.age(now) * 1e3:.0f} ms: "
                    + ("waiting" if lockstep else "zero torque")) if state == "timeout" else None,
            (WARN, "waiting for the first command" + ("" if lockstep else ": zero torque"))
            if state == "waiting" else None,
            (WARN, f"{s['late']} late cycles") if s["late"] else None])
        values = {"mode": self.mode, "sim time [s]": self.k * self.dt, "steps": self.k,
                  "command": state, "command timeouts": self.hold.timeouts,
                  "applied torque [N m]": np.round(self.applied, 4).tolist(),
                  "saturated steps": self.saturated, **cycle_values(s),
                  "answers in time": self.fresh, "latency median [ms]": lat[len(lat) // 2] * 1e3,
                  "latency max [ms]": lat[-1] * 1e3, "deadline missed": self.missed,
                  **self.rejected.values()}
        values.update({"re-published states": self.retries} if lockstep else
                      {"skipped periods": self.schedule.skipped})
        self.diag_pub.publish(diagnostic_array(self, [diagnostic_status(self, level, text,
                                                                        values)]))


def main(args=None):
    """Run the plant until SIGINT/SIGTERM or the end of ``duration``; 1 for a bad setup."""
    rclpy.init(args=args)
    node = None
    try:
        node = PlantSimulator()
        rclpy.spin_until_future_complete(node, node.finished)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as exc:
        if node is not None:
            raise
        rclpy.logging.get_logger("plant_simulator").fatal(f"cannot start: {exc}")
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
