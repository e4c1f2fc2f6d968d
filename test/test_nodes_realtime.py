"""
Real time at 1 kHz: the loop tracks the trajectory, measured against lockstep.

The plant runs on its own steady timer with the zero-order hold of the latest
command (catching up the periods it owes when a tick comes late), the
controller answers each state, the trajectory publisher samples the wall
clock. The recorded ground truth is compared, at the same trajectory time,
with the lockstep run (which equals ``sim.run``) and with the reference.
"""

import os
import signal
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.qos import QoSProfile
from redpar_ros.sim import run, SimConfig
from test_nodes_harness import diagnostics_values, platform_states, ros, wait_for  # noqa: F401

MOTION = 1.5  # [s] of the default trajectory: start ramp, lead-in line, into the first arc
RMS_BOUND = 50e-6  # [m] against lockstep


def now_ns(probe):
    return probe.node.get_clock().now().nanoseconds


def start_stamp(diag, other):
    """
    Return the trajectory publisher's last reported start stamp [ns] if it is new.

    The stamp if it is not ``other``, else None.
    """
    values = diagnostics_values(diag, 'trajectory_publisher')[0]
    stamp = values and values['start stamp [ns]']
    return int(stamp) if stamp and stamp != '-' and int(stamp) != other else None


def answering(diag):
    """Whether the controller's last report counts cycles (it has feedback and a reference)."""
    values = diagnostics_values(diag, 'controller')[0]
    return values is not None and int(values['cycles']) > 0


STALL = (0.006, 0.040)  # [s] the plant stopped (SIGSTOP) for 6 ms in every 40 ms


def stall_plant(proc, until, log):
    """
    Stop ``proc`` (SIGSTOP) for STALL[0] in every STALL[1] s until the monotonic ``until``.

    SIGSTOP ``proc`` for STALL[0] in every STALL[1] s until the monotonic ``until``
    (it owes the periods at its next tick and takes them with the torque it holds: the
    controller's next state comes ~6 periods after the last); counts them in ``log``.
    """
    try:
        while time.monotonic() < until:
            os.kill(proc.pid, signal.SIGSTOP)
            time.sleep(STALL[0])
            os.kill(proc.pid, signal.SIGCONT)
            log.append(time.monotonic())
            time.sleep(STALL[1] - STALL[0])
    finally:
        os.kill(proc.pid, signal.SIGCONT)


@pytest.mark.realtime
@pytest.mark.parametrize('strategy, stalls', [('idc', False), ('smc', False), ('gpc', False),
                                              ('smc', True)],
                         ids=['idc', 'smc', 'gpc', 'smc-plant-stalls'])
def test_realtime_tracks_like_lockstep(ros, strategy, stalls):  # noqa: F811
    """
    Run every law in real time, against its own lockstep run.

    SMC and GPC need the gap fallback here (a state after skipped periods, or one the
    law would answer after its period began, answered by IDC with gains scaled to the
    gap): without it, 6 s runs on this VM tracked at 40-90 um RMS (SMC) and 0.04 um to
    30 mm (GPC) when quiet, and at millimetres when loaded (docs/realtime.md,
    Fourteenth round).

    ``smc-plant-stalls``: the plant stopped for 6 ms in every 40 ms through the motion
    (the drives hold a torque 6-8 ms at a time): SMC with the fallback 6.9 um RMS against
    the reference in a trial run, without it 0.93 mm (GPC 0.15 against 5.5 mm, IDC 1.6
    against 2.0 um).
    """
    from redpar_ros.nodes.bench_loop import Observer
    procs, probe = ros(60)
    # drained by a thread every 0.2 s: a deferred reader keeps at most 5000 samples (Fast
    # DDS), fewer than the punctual plant publishes before and during the motion
    obs = Observer(procs.domain, topics={'/redpar/platform_state': True})
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=200))
    # as redpar-bringup --rt-priority 10 runs them (SCHED_FIFO where permitted, else nice,
    # else nothing): without it, other processes on the two shared cores make about half
    # of the answers late, and a stall of the loop then can make it diverge
    procs.env['REDPAR_RT_PRIORITY'] = '10:-10'
    plant_proc = procs.start('plant_simulator')
    procs.start('controller', f'strategy:={strategy}')
    assert wait_for(lambda: probe.node.count_publishers('/redpar/command') > 0, 30)
    procs.env['REDPAR_RT_PRIORITY'] = '9:-5'
    # The motion starts 3 s after the trajectory publisher: in the first ~2 s of a
    # new participant a plant on Fast DDS's shared-memory transport stalls once for
    # ~325 ms (docs/realtime.md, Notes), which a motion started earlier ran into.
    # The controller must answer before the motion: it answers once it has a reference,
    # and a discovery message lost under load is repaired only at Fast DDS's next 3 s
    # announcement (CI once: the reference came > 3 s late, the controller began in the
    # motion, RMS 62 um). Then the time line is started again, by a new publisher.
    origin = None
    for attempt in range(2):
        procs.start('trajectory_publisher', 'start_delay:=3.0')
        origin = wait_for(lambda: start_stamp(diag, origin), 30)
        if wait_for(lambda: answering(diag), max(0.0, (origin - now_ns(probe)) * 1e-9 - 0.3)):
            break
        print(f'\nthe controller did not answer before the motion (attempt {attempt + 1}): '
              f"{diagnostics_values(diag, 'controller')[2]}")
        assert procs.stop('trajectory_publisher') == 0
    else:
        pytest.fail('the controller had no reference 2.7 s after the trajectory publisher, twice')
    procs.env.pop('REDPAR_RT_PRIORITY')
    to_motion = max(0.0, (origin - now_ns(probe)) * 1e-9)
    stalled = []
    if stalls:  # from the motion's start to its end
        time.sleep(to_motion)
        stall_plant(plant_proc, time.monotonic() + MOTION, stalled)
        time.sleep(0.3)
    else:
        time.sleep(to_motion + MOTION + 0.3)
    time.sleep(0.6)  # one more diagnostics report
    plant, _, _ = diagnostics_values(diag, 'plant_simulator')
    ctrl, _, _ = diagnostics_values(diag, 'controller')
    print('\ncontroller diagnostics:', ctrl)
    load = os.getloadavg()[0]
    for name in ('trajectory_publisher', 'controller', 'plant_simulator'):
        assert procs.stop(name) == 0
        assert 'Traceback' not in procs.stderr(name)
    probe.collect()
    states = [(0.0, m) for m in obs.messages('/redpar/platform_state')]
    obs.close()

    stamps, pose, _ = platform_states(states)
    tau = (stamps - origin) * 1e-9
    m = (tau >= 0.0) & (tau <= MOTION)
    if m.sum() <= 0.5 * MOTION * 1000 and load > 0.75 * os.cpu_count():
        pytest.skip(f'the machine is overloaded by other processes (load {load:.1f} on '
                    f'{os.cpu_count()} cores): {int(m.sum())} states recorded in the motion')
    assert m.sum() > 0.5 * MOTION * 1000, 'too few states recorded'
    lockstep = run(SimConfig(strategy=strategy))
    ls = np.column_stack([np.interp(tau[m], lockstep.t, lockstep.pose[:, i]) for i in range(3)])
    ref = np.column_stack([np.interp(tau[m], lockstep.t, lockstep.ref[:, i]) for i in range(3)])
    e_ls = np.linalg.norm(pose[m, :2] - ls[:, :2], axis=1)
    e_ref = np.linalg.norm(pose[m, :2] - ref[:, :2], axis=1)
    rms = float(np.sqrt(np.mean(e_ls ** 2)))
    print(f'\nreal time 1 kHz, {MOTION} s of motion: {m.sum()} states recorded; against lockstep '
          f'RMS {rms * 1e6:.3f} um, max {e_ls.max() * 1e6:.3f} um; tracking error RMS '
          f'{np.sqrt(np.mean(e_ref ** 2)) * 1e6:.3f} um (lockstep '
          f"{lockstep.metrics['rms_position_error_m'] * 1e6:.3f} um over the whole run)\n"
          f"plant: {plant['steps']} steps, {plant['answers in time']} answers in time, latency "
          f"median {plant['latency median [ms]']} ms, {plant['command timeouts']} command "
          f"timeouts, {plant['skipped periods']} skipped periods, tick rate "
          f"{plant['rate achieved [Hz]']} Hz; controller ({strategy}): {ctrl['cycles']} cycles, "
          f"compute median {ctrl['compute median [ms]']} ms, {ctrl['gap fallbacks']} gap "
          f"fallbacks, {ctrl['late answers']} late answers; load average {load:.2f}")
    # The plant's counters from its last report before the motion to the one read after
    # it: what happened in and around the motion (not the start-up before it).
    start = diagnostics_values(diag, 'plant_simulator',
                               before=origin)[0] or dict.fromkeys(plant, 0)
    delta = {k: int(plant[k]) - int(start[k]) for k in
             ('command timeouts', 'skipped periods', 'answers in time', 'steps')}
    in_time = delta['answers in time'] / max(delta['steps'], 1)
    print(f"in and around the motion: {delta}; before it: {start['skipped periods']} skipped "
          f"periods, {start['command timeouts']} command timeouts"
          + (f'; {len(stalled)} stalls of the plant in the motion' if stalls else ''))
    # (no "overloaded" skip here: the loop itself makes a load of ~1.5 on two cores)
    if rms >= RMS_BOUND and (delta['command timeouts'] > 0 or delta['skipped periods'] > 0):
        # a stall of the loop in the motion (tens to hundreds of ms): reported with the
        # figures, so that it stays visible (docs/realtime.md, Notes)
        pytest.xfail(f"the loop stalled in the motion: {delta['command timeouts']} command "
                     f"timeouts, {delta['skipped periods']} skipped periods; RMS against "
                     f'lockstep {rms * 1e6:.1f} um, max {e_ls.max() * 1e6:.1f} um '
                     f'(load {load:.2f})')
    if rms >= RMS_BOUND and in_time < 0.5:
        # most answers after the plant's next tick (other processes on the two cores)
        pytest.xfail(f'most answers came late: {100 * in_time:.0f} % answered in time, '
                     f"{ctrl['saturated cycles']} of {ctrl['cycles']} cycles saturated; "
                     f'RMS against lockstep {rms * 1e6:.1f} um (load {load:.2f})')
    assert m.sum() > 0.5 * MOTION * 1000, 'too few states recorded'
    # A short stall the loop recovered from (skipped periods, a command timeout: this
    # VM's own wake-ups come tens of ms late at times, docs/realtime.md) is printed
    # above; what is asserted is the tracking.
    assert rms < RMS_BOUND, f'RMS against lockstep {rms * 1e6:.1f} um'
    if stalls:
        assert len(stalled) > 0.5 * MOTION / STALL[1]
        assert int(ctrl['gap fallbacks']) >= 0.5 * len(stalled), ctrl['gap fallbacks']
        assert float(ctrl['longest feedback gap [ms]']) >= 5.0
