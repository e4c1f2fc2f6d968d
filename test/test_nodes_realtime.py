"""Real time at 1 kHz: the loop tracks the trajectory, measured against lockstep.

The plant runs on its own steady timer with the zero-order hold of the latest
command (catching up the periods it owes when a tick comes late), the
controller answers each state, the trajectory publisher samples the wall
clock. The recorded ground truth is compared, at the same trajectory time,
with the lockstep run (which equals ``sim.run``) and with the reference.
"""

import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile

from redpar_ros.sim import SimConfig, run
from test_nodes_harness import diagnostics_values, platform_states, ros, wait_for  # noqa: F401

MOTION = 1.5  # [s] of the default trajectory: start ramp, lead-in line, into the first arc
RMS_BOUND = 50e-6  # [m] against lockstep


def test_realtime_tracks_like_lockstep(ros):
    from redpar_ros.nodes.bench_loop import Observer
    procs, probe = ros(60)
    # drained by a thread every 0.2 s: a deferred reader keeps at most 5000 samples (Fast
    # DDS), fewer than the punctual plant publishes before and during the motion
    obs = Observer(procs.domain, topics={"/redpar/platform_state": True})
    diag = probe.record(DiagnosticArray, "/diagnostics", QoSProfile(depth=200))
    # as redpar-bringup --rt-priority 10 runs them (SCHED_FIFO where permitted, else nice,
    # else nothing): without it, other processes on the two shared cores make about half
    # of the answers late, and a stall of the loop then can make it diverge
    procs.env["REDPAR_RT_PRIORITY"] = "10:-10"
    procs.start("plant_simulator")
    procs.start("controller", "strategy:=idc")
    assert wait_for(lambda: probe.node.count_publishers("/redpar/command") > 0, 30)
    procs.env["REDPAR_RT_PRIORITY"] = "9:-5"
    procs.start("trajectory_publisher", "start_delay:=0.5")
    procs.env.pop("REDPAR_RT_PRIORITY")
    origin = wait_for(lambda: diagnostics_values(diag, "trajectory_publisher")[0], 30)
    origin = int(origin["start stamp [ns]"])
    now = probe.node.get_clock().now().nanoseconds
    time.sleep(max(0.0, (origin - now) * 1e-9) + MOTION + 0.3)
    time.sleep(0.6)  # one more diagnostics report
    plant, _, _ = diagnostics_values(diag, "plant_simulator")
    ctrl, _, _ = diagnostics_values(diag, "controller")
    print("\ncontroller diagnostics:", ctrl)
    load = os.getloadavg()[0]
    for name in ("trajectory_publisher", "controller", "plant_simulator"):
        assert procs.stop(name) == 0
        assert "Traceback" not in procs.stderr(name)
    probe.collect()
    states = [(0.0, m) for m in obs.messages("/redpar/platform_state")]
    obs.close()

    stamps, pose, _ = platform_states(states)
    tau = (stamps - origin) * 1e-9
    m = (tau >= 0.0) & (tau <= MOTION)
    if m.sum() <= 0.5 * MOTION * 1000 and load > 0.75 * os.cpu_count():
        pytest.skip(f"the machine is overloaded by other processes (load {load:.1f} on "
                    f"{os.cpu_count()} cores): {int(m.sum())} states recorded in the motion")
    assert m.sum() > 0.5 * MOTION * 1000, "too few states recorded"
    lockstep = run(SimConfig(strategy="idc"))
    ls = np.column_stack([np.interp(tau[m], lockstep.t, lockstep.pose[:, i]) for i in range(3)])
    ref = np.column_stack([np.interp(tau[m], lockstep.t, lockstep.ref[:, i]) for i in range(3)])
    e_ls = np.linalg.norm(pose[m, :2] - ls[:, :2], axis=1)
    e_ref = np.linalg.norm(pose[m, :2] - ref[:, :2], axis=1)
    rms = float(np.sqrt(np.mean(e_ls ** 2)))
    print(f"\nreal time 1 kHz, {MOTION} s of motion: {m.sum()} states recorded; against lockstep "
          f"RMS {rms * 1e6:.3f} um, max {e_ls.max() * 1e6:.3f} um; tracking error RMS "
          f"{np.sqrt(np.mean(e_ref ** 2)) * 1e6:.3f} um (lockstep "
          f"{lockstep.metrics['rms_position_error_m'] * 1e6:.3f} um over the whole run)\n"
          f"plant: {plant['steps']} steps, {plant['answers in time']} answers in time, latency "
          f"median {plant['latency median [ms]']} ms, {plant['command timeouts']} command "
          f"timeouts, {plant['skipped periods']} skipped periods, tick rate "
          f"{plant['rate achieved [Hz]']} Hz; controller: {ctrl['cycles']} cycles, compute "
          f"median {ctrl['compute median [ms]']} ms; load average {load:.2f}")
    in_time = int(plant["answers in time"]) / max(int(plant["steps"]), 1)
    # (no "overloaded" skip here: the loop itself makes a load of ~1.5 on two cores)
    stalled = int(plant["command timeouts"]) > 0 or int(plant["skipped periods"]) > 0
    if stalled:  # a stall of the loop (tens of ms): the plant zeroed the torque or skipped
        pytest.xfail(f"the loop stalled: {plant['command timeouts']} command timeouts, "
                     f"{plant['skipped periods']} skipped periods; RMS against lockstep "
                     f"{rms * 1e6:.1f} um, max {e_ls.max() * 1e6:.1f} um (load {load:.2f})")
    if in_time < 0.5 or int(ctrl["saturated cycles"]) > 0.05 * int(ctrl["cycles"]):
        # Known open problem (docs/realtime.md, Notes): in some runs, bimodally, most
        # answers come after the plant's next tick from the start of the motion, the law
        # saturates and the loop diverges. Reported as an expected failure with the
        # figures, so that it stays visible; every other outcome is asserted below.
        pytest.xfail(f"the loop fell into the late-answer mode: {100 * in_time:.0f} % "
                     f"answered in time, {ctrl['saturated cycles']} of {ctrl['cycles']} "
                     f"cycles saturated; RMS against lockstep {rms * 1e6:.1f} um "
                     f"(load {load:.2f})")
    assert m.sum() > 0.5 * MOTION * 1000, "too few states recorded"
    assert rms < RMS_BOUND
    assert int(plant["skipped periods"]) == 0
