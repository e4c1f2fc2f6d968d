"""The plant's gear backlash, and what anti-backlash control buys against it."""

import numpy as np
import pytest
from redpar_ros.model import RobotModel
from redpar_ros.plant import Plant, PlantError
from redpar_ros.sim import run, SimConfig

UM = 1e-6


def test_open_gap_transmits_no_torque(model):
    """From the centre of the gap, a torque turns the motor but not the arm."""
    plant = Plant(model, backlash=2e-3)
    plant.reset(model.home_pose)
    plant.step([5.0, 0.0, 0.0, 0.0])            # 1 ms: the motor turns 0.5 mrad
    assert np.all(np.abs(plant.velocity) == 0.0)
    assert plant.gear_gap()[0] > 0.0 and abs(plant.gear_gap()[0]) < 1e-3
    for _ in range(5):                           # the gap (1 mrad each side) closes
        plant.step([5.0, 0.0, 0.0, 0.0])
    assert np.linalg.norm(plant.velocity) > 0.0


def test_closed_gap_behaves_like_the_rigid_drive(model):
    """Preloaded into contact, the two-inertia plant follows the rigid model."""
    rigid = Plant(model)
    geared = Plant(model, backlash=1e-9)
    y0 = np.array([0.01, -0.02, 0.05])
    rigid.reset(y0)
    geared.reset(y0)
    u = np.array([0.3, -0.2, 0.25, -0.1])
    for _ in range(200):
        rigid.step(u)
        geared.step(u)
    # The gear's compliance (20000 N m/rad) shows as a tiny lag only.
    assert np.max(np.abs(rigid.pose[:2] - geared.pose[:2])) < 2e-6


def _backlash_energy(plant):
    """Kinetic (arm and motor side), gravity and gear spring energy [J] of a backlash plant."""
    half = 0.5 * plant.backlash
    gap = plant.gear_gap()
    dz = np.where(gap > half, gap - half, np.where(gap < -half, gap + half, 0.0))
    thd = np.array(plant._thd)
    arm = plant.arm_model
    return (arm.kinetic_energy(plant.pose, plant.velocity) + arm.potential_energy(plant.pose)
            + 0.5 * plant.motor_inertia * thd @ thd + 0.5 * plant.gear_stiffness * dz @ dz)


@pytest.mark.parametrize('substeps,bound', [(8, 2e-3), (32, 1e-5)])
def test_the_geared_plant_balances_energy_and_work_across_the_gap(model, traj, substeps, bound):
    """
    Without gear damping or friction, the energy gained is the drives' work.

    u is held over each period, so the work is u . (theta(k+1) - theta(k)),
    exactly. 0.3 s of the default motion under the rigid model's torques, the
    gaps closing and opening (the dead band's kinks are located: a fixed RK4
    step across them erred by 1.25 % at 8 sub-steps and 0.1 % at 32).
    """
    plant = Plant(model, backlash=5e-4, gear_damping=0.0, backlash_substeps=substeps)
    k0 = 600
    plant.reset(traj.positions[k0], traj.velocities[k0])
    e0, work, crossings = _backlash_energy(plant), 0.0, 0
    closed = np.abs(plant.gear_gap()) > 2.5e-4
    for k in range(k0, k0 + 300):
        u = model.inverse_dynamics(traj.positions[k], traj.velocities[k],
                                   traj.accelerations[k])
        th0 = np.array(plant._th)
        plant.step(u)
        work += u @ (np.array(plant._th) - th0)
        now = np.abs(plant.gear_gap()) > 2.5e-4
        crossings += int(np.sum(now != closed))
        closed = now
    assert crossings >= 4  # the gaps did open and close
    assert abs(_backlash_energy(plant) - e0 - work) <= bound * abs(work)


def test_backlash_parameters_are_validated(model):
    with pytest.raises(PlantError, match='backlash must be >= 0'):
        Plant(model, backlash=-1e-3)
    with pytest.raises(PlantError, match='gear_stiffness'):
        Plant(model, backlash=1e-3, gear_stiffness=float('nan'))


def test_anti_backlash_removes_the_error_spikes_of_min_energy():
    """With 0.5 mrad of backlash, min_energy's torque sign changes open the gaps."""
    me = run(SimConfig(strategy='idc', redundancy='min_energy', backlash=5e-4))
    ab = run(SimConfig(strategy='idc', redundancy='anti_backlash', backlash=5e-4))
    assert sum(me.metrics['torque_sign_changes']) > 0
    assert ab.metrics['torque_sign_changes'] == [0, 0, 0, 0]
    assert ab.metrics['rms_position_error_m'] <= 1.0 * UM
    assert me.metrics['max_position_error_m'] > 2.0 * ab.metrics['max_position_error_m']
    assert me.metrics['rms_position_error_m'] > 5.0 * ab.metrics['rms_position_error_m']
    # The spikes sit at the sign changes: the worst error of min_energy is
    # within 50 ms after a drive's torque changed sign.
    err = np.hypot(*(me.pose[:, :2] - me.ref[:, :2]).T)
    flips = np.nonzero(np.any(np.diff(np.sign(me.applied), axis=0) != 0, axis=1))[0]
    k = int(np.argmax(err))
    assert np.any((k - flips >= 0) & (k - flips <= 50))


def test_torque_limits_use_the_null_space_before_saturating():
    """
    Below the min-norm peak (1.42 N m) the spare drive keeps every drive in its limit.

    With a 1.3 N m limit the redundancy resolution moves along the null space
    and tracking is unchanged; at 1.1 N m no torque vector can give the
    acceleration, the drives saturate and the run says so.
    """
    free = run(SimConfig(strategy='idc'))
    tight_model = RobotModel.default()
    tight_model.torque_limit[:] = 1.3
    tight = run(SimConfig(strategy='idc'), model=tight_model)
    assert free.metrics['max_abs_torque_nm'] > 1.3
    assert tight.metrics['max_abs_torque_nm'] <= 1.3 + 1e-12
    assert tight.metrics['saturated_steps'] == 0
    assert tight.metrics['rms_position_error_m'] == pytest.approx(
        free.metrics['rms_position_error_m'], rel=1e-3)
    too_tight = RobotModel.default()
    too_tight.torque_limit[:] = 1.1
    sat = run(SimConfig(strategy='idc', preload=0.5), model=too_tight)
    assert sat.metrics['saturated_steps'] > 0
    assert np.all(np.abs(sat.applied) <= 1.1 + 1e-12)


def test_unmodelled_friction_is_rejected_best_by_smc():
    idc = run(SimConfig(strategy='idc', friction=0.05)).metrics
    smc = run(SimConfig(strategy='smc', friction=0.05)).metrics
    assert smc['rms_position_error_m'] < idc['rms_position_error_m']


@pytest.mark.parametrize('substeps', [0, -3, 2.5, float('nan')])
def test_backlash_substeps_must_be_a_positive_integer(model, substeps):
    """0 divided by zero in the step, -3 integrated nothing while the time advanced."""
    with pytest.raises(PlantError, match=r'backlash_substeps must be an integer >= 1, got'):
        Plant(model, backlash=1e-3, backlash_substeps=substeps)


def test_a_backlash_plant_steps_before_reset_from_the_home_pose(model):
    """Without reset() the plant starts at rest at the home pose, as after reset(home)."""
    fresh = Plant(model, backlash=1e-3)
    reset = Plant(model, backlash=1e-3)
    reset.reset(model.home_pose)
    np.testing.assert_array_equal(fresh.gear_gap(), np.zeros(4))
    for _ in range(20):
        fresh.step([2.0, -1.0, 0.5, 0.0])
        reset.step([2.0, -1.0, 0.5, 0.0])
    np.testing.assert_array_equal(fresh.state, reset.state)
    np.testing.assert_array_equal(fresh.gear_gap(), reset.gear_gap())
