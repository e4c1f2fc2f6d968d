"""The ``trajectory_publisher`` node: the reference sample and its preview.

Each /redpar/reference message carries the current sample (``points[0]``) and
the next ``preview`` samples, ``dt`` apart, with positions, velocities and
accelerations; ``header.stamp`` is the time of the current sample. In real
time it publishes on a steady timer at ``rate_hz``, the trajectory starting
``start_delay`` after the node; with ``use_sim_time`` (lockstep) it publishes
the sample of each /clock tick, the trajectory starting at sim time
``start_delay``.
"""

import sys
import time

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock as ClockMsg
from trajectory_msgs.msg import JointTrajectory

from redpar_ros import config_path
from redpar_ros.loop import CycleStats, reference_window
from redpar_ros.model import RobotModel
from redpar_ros.nodes.common import (DIAGNOSTICS_PERIOD, DIAGNOSTICS_QOS, TOPIC_CLOCK,
                                     TOPIC_DIAGNOSTICS, TOPIC_REFERENCE, OK, WARN, declare,
                                     diagnostic_array, diagnostic_status, loop_publisher,
                                     loop_subscription, reference_encoder, stamp_ns,
                                     steady_clock, worst)
from redpar_ros.trajectory import Trajectory


class TrajectoryPublisher(Node):
    """Samples a trajectory file and publishes it with a preview window."""

    def __init__(self, **kwargs):
        super().__init__("trajectory_publisher", **kwargs)
        path = declare(self, "trajectory_file", str(config_path("trajectory.yaml")),
                       "trajectory YAML (lines and arcs, see redpar_ros.trajectory)",
                       read_only=True)
        rate = declare(self, "rate_hz", 1000.0, "sampling and publishing rate [Hz]",
                       lo=1.0, hi=10000.0, read_only=True)
        self.preview = declare(self, "preview", 10, "samples after the current one in each "
                               "message (>= the GPC horizon)", lo=0, hi=1000, integer=True)
        self.loop = declare(self, "loop", False, "repeat: forward, then backward, and again")
        delay = declare(self, "start_delay", 1.0, "rest at the start pose before the motion "
                        "[s] (sim time in lockstep)", lo=0.0, hi=3600.0, read_only=True)
        self.dt, self.dt_ns = 1.0 / rate, round(1e9 / rate)
        self.traj = Trajectory.from_yaml(path, dt=self.dt)
        self.traj.validate(RobotModel.default())
        self.delay_ns = round(delay * 1e9)
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self.origin = self.delay_ns if self.sim_time else None
        self.k, self.deadline_missed, self.encoder = None, 0, None
        self.add_on_set_parameters_callback(self._on_set)
        self.clock = steady_clock()
        self.stats = CycleStats(self.dt)
        self.pub = loop_publisher(self, JointTrajectory, TOPIC_REFERENCE, self._on_deadline)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                              DIAGNOSTICS_QOS)
        if self.sim_time:
            loop_subscription(self, ClockMsg, TOPIC_CLOCK, self._on_clock)
        else:
            self.create_timer(self.dt, self._on_tick, clock=self.clock)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, clock=self.clock)
        self.get_logger().info(f"{path}: {self.traj.duration:.3f} s, {self.traj.n_samples} "
                               f"samples at {rate:g} Hz, preview {self.preview}")

    def _on_set(self, params):
        for p in params:  # ranges are checked by the descriptors
            if p.name == "preview":
                self.preview = p.value
            elif p.name == "loop":
                self.loop = p.value
        return SetParametersResult(successful=True)

    def _on_deadline(self, topic):
        self.deadline_missed += 1

    def _on_tick(self):
        now = self.get_clock().now().nanoseconds
        if self.origin is None:
            self.origin = now + self.delay_ns
        self._publish_at(now)

    def _on_clock(self, msg):
        self._publish_at(stamp_ns(msg.clock))

    def _publish_at(self, t_ns):
        self.stats.start(self.clock.now().nanoseconds * 1e-9)
        t0 = time.perf_counter()
        self.k = (t_ns - self.origin) // self.dt_ns
        w = reference_window(self.traj, self.k, self.preview, self.loop)
        if self.encoder is None or self.encoder.n != w.y.size * 3:
            self.encoder = reference_encoder(len(w.t), self.dt)
        self.pub.publish(self.encoder(self.origin + self.k * self.dt_ns,
                                      np.concatenate([w.y.ravel(), w.ydot.ravel(),
                                                      w.yddot.ravel()])))
        self.stats.work(time.perf_counter() - t0)

    def _publish_diagnostics(self):
        s = self.stats.snapshot(self.clock.now().nanoseconds * 1e-9)
        k, n = self.k, self.traj.n_samples
        if k is None:
            state = "waiting for " + ("/clock" if self.sim_time else "the first tick")
        elif k < 0:
            state = f"at rest, motion starts in {-k * self.dt:.3f} s"
        elif k < n or self.loop:
            state = "looping" if self.loop and k >= n else "running"
        else:
            state = "finished: holding the final pose"
        level, text = worst([(WARN, state) if k is None else None,
                             (WARN, f"{s['late']} late cycles") if s["late"] else None])
        values = {"state": state, "sample": k if k is not None else "-", "samples": n,
                  "trajectory time [s]": (k or 0) * self.dt,
                  "start stamp [ns]": self.origin if self.origin is not None else "-",
                  "preview": self.preview, "loop": self.loop,
                  "rate achieved [Hz]": s["rate_hz"],
                  "compute median [ms]": s["compute_median_s"] * 1e3,
                  "compute max [ms]": s["compute_max_s"] * 1e3,
                  "late cycles": s["late_total"], "deadline missed": self.deadline_missed}
        if level == OK:
            text = state
        self.diag_pub.publish(diagnostic_array(self, [diagnostic_status(self, level, text,
                                                                        values)]))


def main(args=None):
    """Run the trajectory publisher until SIGINT/SIGTERM; 1 for a bad trajectory."""
    rclpy.init(args=args)
    node = None
    try:
        node = TrajectoryPublisher()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as exc:
        if node is not None:
            raise
        rclpy.logging.get_logger("trajectory_publisher").fatal(f"cannot start: {exc}")
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
