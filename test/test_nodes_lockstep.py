"""
Lockstep over ROS equals the offline loop; strategy switching while it runs.

The three nodes run as separate processes on an isolated domain; the test
process records the ground truth /redpar/platform_state. In lockstep the plant
steps only on the command answering its last state, so the recorded motion
must equal ``sim.run`` with the same configuration (to 1e-9 m; it is in fact
bit for bit the same). A short trajectory (0.64 s: ramps, a line and an arc)
keeps the runs short.
"""

import struct
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rclpy.qos import QoSProfile
from redpar_ros.controllers import CONTROLLERS
from redpar_ros.sim import run, SimConfig
from redpar_ros.trajectory import Trajectory
from sensor_msgs.msg import JointState
from test_nodes_harness import (  # noqa: F401
    diagnostics_values,
    EQUAL,
    platform_states,
    ros,
    SHORT_TRAJECTORY,
    wait_for,
)

STRATEGIES = [s if s in CONTROLLERS else pytest.param(s, marks=pytest.mark.skip(
    reason=f'{s} is not registered')) for s in ('idc', 'smc', 'gpc')]


@pytest.fixture(scope='module')
def short_trajectory(tmp_path_factory):
    path = tmp_path_factory.mktemp('traj') / 'short.yaml'
    path.write_text(SHORT_TRAJECTORY)
    return path


def lockstep(procs, probe, strategy, steps, trajectory=None, timeout=120.0):
    """Run the nodes in lockstep for ``steps`` periods; return the recorded boxes."""
    states = probe.record(JointState, '/redpar/platform_state', raw=True)
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=200))
    traj = [f'trajectory_file:={trajectory}'] if trajectory else []
    procs.start('plant_simulator', 'mode:=lockstep', 'use_sim_time:=true',
                f'duration:={steps / 1000}', *traj)
    # The plant re-publishes state 0 until it is answered: once the probe has it,
    # the probe is connected before anything moves.
    assert wait_for(lambda: len(states) > 0, 30), 'no state from the plant'
    procs.start('controller', f'strategy:={strategy}', 'use_sim_time:=true')
    procs.start('trajectory_publisher', 'use_sim_time:=true', 'start_delay:=0.0', *traj)
    t0 = time.monotonic()
    assert procs.procs['plant_simulator'].wait(timeout) == 0
    wall = time.monotonic() - t0
    # a last diagnostics report of the controller (2 Hz, on the steady clock; a probe
    # that matched the controller's diagnostics writer late, on a loaded machine, had
    # none after 0.7 s in a CI run: wait for one)
    time.sleep(0.7)
    wait_for(lambda: diagnostics_values(diag, 'controller')[0] is not None, 15)
    return states, diag, wall


@pytest.mark.parametrize('strategy, domain', list(zip(STRATEGIES, (50, 51, 52))))
def test_lockstep_equals_the_offline_loop(ros, short_trajectory, strategy, domain):  # noqa: F811
    traj = Trajectory.from_yaml(short_trajectory, dt=0.001)
    n = traj.n_samples
    offline = run(SimConfig(strategy=strategy), trajectory=traj)
    procs, probe = ros(domain)
    states, diag, wall = lockstep(procs, probe, strategy, n - 1, short_trajectory)
    stamps, pose, _ = platform_states(states)
    k = stamps // 1_000_000
    assert np.array_equal(stamps, k * 1_000_000) and k[-1] == n - 1
    assert len(k) >= 0.9 * n, f'only {len(k)} of {n} states received'
    err = np.abs(pose - offline.pose[k]).max()
    print(f'\n{strategy}: {n} lockstep steps in {wall:.1f} s ({1e3 * wall / n:.2f} ms/step), '
          f'{len(k)} states received, max |ROS - sim.run| = {err:.3g} m')
    assert err <= EQUAL
    values, level, message = diagnostics_values(diag, 'controller')
    assert values is not None, 'no diagnostics report of the controller reached the probe'
    assert values['strategy'] == strategy and int(values['rejected total']) == 0
    for name in ('plant_simulator', 'controller', 'trajectory_publisher'):
        assert 'Traceback' not in procs.stderr(name)


class SwitchGate:
    """
    A relay in the probe that holds the loop at the sim times ``at`` [ms].

    A relay in the probe: the controller's commands (remapped to
    ``/redpar/command_raw``) go on to the plant, except that the command answering
    the state at each of ``at`` [ms] is held until :meth:`switch` has set the
    parameter. The lockstep plant waits for that command, so the request lands
    between two cycles at the sim time chosen, however slow or fast the machine
    (a request timed by the wall clock landed 100-1100 periods late on a loaded
    machine: the loop runs as fast as it can).
    """

    def __init__(self, probe, at):
        from redpar_ros.nodes.common import LOOP_QOS
        self.probe, self.targets = probe, [int(a) * 1_000_000 for a in at]
        self.held, self.cond = None, threading.Condition()
        self.pub = probe.node.create_publisher(JointState, '/redpar/command', LOOP_QOS)
        probe.node.create_subscription(JointState, '/redpar/command_raw', self._forward,
                                       LOOP_QOS, raw=True)

    def _forward(self, raw):
        assert raw[1] == 1, 'not little-endian CDR'
        sec, nanosec = struct.unpack_from('<iI', raw, 4)  # header.stamp after the CDR header
        with self.cond:
            if self.held is not None:  # holding (a re-sent answer of the held state too)
                return
            if self.targets and sec * 1_000_000_000 + nanosec >= self.targets[0]:
                self.held = raw
                self.cond.notify_all()
                return
        self.pub.publish(raw)

    def switch(self, values, timeout=90.0):
        """Wait for the next held command, set ``values`` on the controller, release it."""
        with self.cond:
            assert self.cond.wait_for(lambda: self.held is not None, timeout), \
                f'no command for the state at {self.targets[0] * 1e-6:.0f} ms'
        result, = self.probe.set_parameters('controller', values)
        with self.cond:
            raw, self.held = self.held, None
            self.targets.pop(0)
        self.pub.publish(raw)  # (if lost, the plant re-sends its state and gets it again)
        return result


@pytest.mark.skipif('gpc' not in CONTROLLERS, reason='gpc is not registered')
def test_switching_gpc_idc_smc_keeps_tracking(ros):  # noqa: F811
    """
    Switch GPC -> IDC -> SMC with the parameter service while the loop runs.

    Each request lands at the sim time chosen (a gate holds the loop), the switch is
    bumpless and the motion tracks.
    """
    procs, probe = ros(53)
    traj = Trajectory.default(dt=0.001)
    steps = 1700  # ends before the junction at 1.80 s; 0.6 s after the last switch
    # Switch at these sim times [ms], away from the path junctions (0.81 s, 1.80 s) where
    # the laws' feedforward of the acceleration step differs (see docs/nodes.md).
    at = (600, 1100)
    states = probe.record(JointState, '/redpar/platform_state', raw=True)
    probe.record(JointState, '/redpar/joint_states', raw=True)
    diag = probe.record(DiagnosticArray, '/diagnostics', QoSProfile(depth=200))
    gate = SwitchGate(probe, at)
    # the plant waits for the controller and this probe: a probe that discovers the
    # nodes late sees the run only after it has passed the switch times
    procs.start('plant_simulator', 'mode:=lockstep', 'use_sim_time:=true',
                f'duration:={steps / 1000}', 'wait_for_subscribers:=2')
    procs.start('controller', 'strategy:=gpc', 'use_sim_time:=true',
                args=('--ros-args', '-r', '/redpar/command:=/redpar/command_raw'))
    assert wait_for(lambda: len(states) > 0, 30)
    probe.parameter_client('controller')  # its services matched before the run
    procs.start('trajectory_publisher', 'use_sim_time:=true', 'start_delay:=0.0')
    for target in ('idc', 'smc'):
        result = gate.switch({'strategy': target})
        assert result.successful, result.reason
    assert procs.procs['plant_simulator'].wait(120) == 0
    time.sleep(0.7)
    assert probe.get_parameters('controller', ['strategy']) == ['smc']
    stamps, pose, _ = platform_states(states)
    k = stamps // 1_000_000
    err = np.linalg.norm(pose[:, :2] - traj.positions[k, :2], axis=1)
    values, level, message = diagnostics_values(diag, 'controller')
    worst_k = k[np.argmax(err)]
    print(f'\nworst error at k = {worst_k}; errors at k = 0, 200, ..: '
          f'{[round(float(e) * 1e6, 3) for e in err[::200]]} um; diagnostics {values}')
    bump, ratio = float(values['worst switch bump [N m]']), float(
        values['worst bump / steady step'])
    print(f"\nswitches requested at k = {at}: {values['switches']} switches, last "
          f"{values['last switch']}; worst bump {bump:.3g} N m ({values['worst switch']}), "
          f"{ratio:.3g} x the new law's steady step; tracking error RMS "
          f'{np.sqrt(np.mean(err**2)) * 1e6:.3f} um, max {err.max() * 1e6:.3f} um')
    assert values['strategy'] == 'smc' and values['switches'] == '2'
    # the request made while the command answering the state at 1100 ms was held
    # applies in the next cycle, the one of the state at 1101 ms
    assert values['last switch'] == f'idc->smc at cycle {at[1] + 1}'
    assert bump < 0.01  # N m: bumpless, < 0.05 % of the torque limit
    assert ratio < 1.0  # smaller than the new law's own step in steady tracking
    assert err.max() < 2e-6 and np.sqrt(np.mean(err**2)) < 1e-6
    # and the run with its switches is the offline loop with the same changes at the
    # same steps (SimConfig.changes), as a lockstep run without switches is
    offline = run(SimConfig(strategy='gpc', changes=tuple(
        (a + 1, {'strategy': target}) for a, target in zip(at, ('idc', 'smc')))))
    assert np.array_equal(stamps, k * 1_000_000) and k[-1] == steps
    diff = np.abs(pose - offline.pose[k]).max()
    print(f'max |ROS - sim.run with the same switches| = {diff:.3g} m over {len(k)} states')
    assert len(k) >= 0.9 * steps and diff <= EQUAL
