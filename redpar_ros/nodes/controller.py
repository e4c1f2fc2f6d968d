"""The ``controller`` node: drive torques from the encoders and the reference.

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

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from redpar_ros.controllers import COMMON_PARAMS, CONTROLLERS, ParameterError
from redpar_ros.loop import ControlLoop, CycleStats, shift_window
from redpar_ros.model import RobotModel
from redpar_ros.nodes.common import (DIAGNOSTICS_PERIOD, DIAGNOSTICS_QOS, DRIVE_NAMES, ERROR,
                                     TOPIC_COMMAND, TOPIC_DIAGNOSTICS, TOPIC_JOINT_STATES,
                                     TOPIC_PLATFORM_STATE, TOPIC_REFERENCE, WARN, MessageError,
                                     Rejections, cycle_values, declare, diagnostic_array,
                                     diagnostic_status, feedback_from_msg, joint_state_encoder,
                                     loop_publisher, loop_subscription,
                                     reference_window_from_msg, spec_descriptor, stamp_ns,
                                     steady_clock, strategy_parameters, switch_values, to_ros,
                                     worst)

SOURCES = {"encoders": TOPIC_JOINT_STATES, "ground_truth": TOPIC_PLATFORM_STATE}


class ControllerNode(Node):
    """Estimator + control law between /redpar/joint_states and /redpar/command."""

    def __init__(self, **kwargs):
        super().__init__("controller", **kwargs)
        rate = declare(self, "rate_hz", 1000.0, "control rate [Hz]; the law's period is 1/rate",
                       lo=1.0, hi=10000.0, read_only=True)
        self.source = declare(self, "state_source", "encoders", "state from the 4 drive "
                              "encoders (estimated) or the plant's ground truth",
                              choices=tuple(SOURCES), read_only=True)
        timeout = declare(self, "feedback_timeout", 0.01, "feedback older than this [s] is "
                          "stale: the controller stops commanding", lo=1e-4, hi=10.0)
        strategy = declare(self, "strategy", "idc", "control law",
                           choices=tuple(sorted(CONTROLLERS)))
        common = {k: declare(self, k, s.default, s.description, lo=s.lo, hi=s.hi,
                             choices=s.choices) for k, s in COMMON_PARAMS.items()}
        if self.source not in SOURCES:
            raise ValueError(f"state_source must be one of {list(SOURCES)}, got {self.source!r}")
        self.dt = 1.0 / rate
        self.loop = ControlLoop(RobotModel.default(), self.dt, strategy, **common,
                                feedback_timeout=timeout)
        self.gains, changed = strategy_parameters(), {}
        for name, (s, key, spec) in self.gains.items():  # defaults: the live controllers'
            default = to_ros(self.loop.params(s)[key])
            value = self.declare_parameter(name, default, spec_descriptor(spec)).value
            if to_ros(value) != default:
                changed[(s, key)] = value
        self.loop.request(changed)  # from the params file; raises ParameterError
        self.add_on_set_parameters_callback(self._on_set)
        self.strict = bool(self.get_parameter("use_sim_time").value)
        self.clock, self.stats, self.rejected = steady_clock(), CycleStats(self.dt), Rejections(self)
        self.fb = self.ref = self.ref_raw = self.last_cmd = self.answered = None
        self.fault, self.saturated, self.ref_stale, self.ref_unread, self.missed = "", 0, 0, 0, 0
        self.encode = joint_state_encoder(DRIVE_NAMES, ("effort",))
        self.pub = loop_publisher(self, JointState, TOPIC_COMMAND, self._on_deadline)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              DIAGNOSTICS_QOS)
        loop_subscription(self, JointState, SOURCES[self.source], self._on_feedback)
        loop_subscription(self, JointTrajectory, TOPIC_REFERENCE, self._on_reference, raw=True)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=self.clock)
        self.get_logger().info(f"{strategy} at {rate:g} Hz, state from {self.source}, "
                               f"{'lockstep (sim time)' if self.strict else 'real time'}")

    def _now(self):
        return self.clock.now().nanoseconds * 1e-9

    def _on_deadline(self, topic):
        self.missed += 1

    def _on_set(self, params):
        changes = {}
        for p in params:
            if p.name in self.gains:
                changes[self.gains[p.name][:2]] = p.value
            elif p.name == "strategy" or p.name in COMMON_PARAMS:
                changes[p.name] = p.value
        try:
            self.loop.request(changes)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        for p in params:
            if p.name == "feedback_timeout":
                self.loop.feedback.timeout = p.value
        if changes:
            self.get_logger().info(f"staged for the next cycle: {changes}")
        return SetParametersResult(successful=True)

    def _on_feedback(self, msg):
        topic = SOURCES[self.source]
        try:
            data = feedback_from_msg(msg, self.source)
        except MessageError as exc:
            return self.rejected(topic, str(exc))
        stamp = stamp_ns(msg.header.stamp)
        age = (self.get_clock().now().nanoseconds - stamp) * 1e-9
        if not self.strict and age > self.loop.feedback.timeout:
            return self.rejected(topic, f"stale: {age * 1e3:.1f} ms old")
        now = self._now()
        if not self.strict:
            self.loop.feedback_stale(now)  # after a gap longer than the timeout: restart
        self.loop.note_feedback(now)
        if stamp == self.answered:
            if self.strict and self.last_cmd is not None:
                self.pub.publish(self.last_cmd)  # the plant re-sent its state: answer again
            return
        self.fb = (stamp, data)
        self._cycle()

    def _on_reference(self, raw):
        self.ref_unread += self.ref_raw is not None
        self.ref_raw = raw
        if self.strict:
            self._cycle()

    def _window(self, stamp):
        """Reference window at ``stamp`` [ns], or None (none yet, or stale)."""
        rows = self.loop.rows_needed
        if self.ref is not None and not self.strict:
            window = shift_window(self.ref[1], (stamp - self.ref[0]) * 1e-9, self.dt)
            if window is not None and len(window.t) >= rows:
                return window  # the preview still covers the horizon
        if self.ref_raw is not None:
            raw, self.ref_raw = self.ref_raw, None
            try:
                self.ref = reference_window_from_msg(deserialize_message(raw, JointTrajectory),
                                                     self.dt)
                self.loop.max_horizon = len(self.ref[1].t) - 1
            except MessageError as exc:
                self.rejected(TOPIC_REFERENCE, str(exc))
        if self.ref is None or (self.strict and self.ref[0] != stamp):
            return None
        window = shift_window(self.ref[1], (stamp - self.ref[0]) * 1e-9, self.dt)
        self.ref_stale += window is None
        return window

    def _cycle(self):
        if self.fb is None:
            return
        stamp, (q, qd, effort, truth) = self.fb
        window = self._window(stamp)
        if window is None:
            return
        self.fb = None
        self.stats.start(self._now())
        t0 = time.perf_counter()
        try:
            X = truth if truth is not None else self.loop.estimate(q, qd, guess=window.y[0])
            u = self.loop.step(X, window, u_applied=effort)
        except Exception as exc:  # noqa: BLE001 - a failing law must not stop the node
            self.fault = f"{type(exc).__name__}: {exc}"
            return self.get_logger().error(f"no command: {self.fault}", throttle_duration_sec=1)
        self.stats.work(time.perf_counter() - t0)
        self.saturated += bool(self.loop.last_info.get("saturated", False))
        self.last_cmd = self.encode(stamp, u)
        self.pub.publish(self.last_cmd)
        self.answered, self.fault = stamp, ""

    def _publish_diagnostics(self):
        now = self._now()
        loop, age = self.loop, self.loop.feedback.age(now)
        stale = loop.cycles > 0 and (loop.feedback.expired(now) if self.strict
                                     else loop.feedback_stale(now))
        s = self.stats.snapshot(now)
        level, text = worst([
            (ERROR, f"controller fault: {self.fault}") if self.fault else None,
            (ERROR, f"feedback stale ({age * 1e3:.0f} ms): not commanding") if stale else None,
            (WARN, "waiting for feedback and reference") if loop.cycles == 0 else None,
            (WARN, f"{s['late']} late cycles") if s["late"] else None])
        values = {"strategy": loop.strategy, "pending changes": len(loop.pending),
                  "cycles": loop.cycles, **cycle_values(s), "saturated cycles": self.saturated,
                  "feedback age [ms]": age * 1e3, "reference stale": self.ref_stale,
                  "references superseded unread": self.ref_unread,
                  "preview padded": loop.padded, "deadline missed": self.missed,
                  **switch_values(loop.switches), **self.rejected.values()}
        self.diag_pub.publish(diagnostic_array(self, [diagnostic_status(self, level, text,
                                                                        values)]))


def main(args=None):
    """Run the controller node until SIGINT/SIGTERM; 1 for a bad parameter."""
    rclpy.init(args=args)
    node = None
    try:
        node = ControllerNode()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ValueError as exc:
        if node is not None:
            raise
        rclpy.logging.get_logger("controller").fatal(f"cannot start: {exc}")
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
