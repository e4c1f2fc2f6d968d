"""
Tests of redpar_ros.plant: integration accuracy, saturation and input checks.

Also the encoders with seeded noise, and model mismatch (payload, friction).
"""

from conftest import TOL
import numpy as np
import pytest
from redpar_ros.plant import Plant, PlantError, StepResult
from scipy.integrate import solve_ivp

DT = 0.001
LIMIT = 20.0


@pytest.fixture(scope='module')
def feedforward(reference_model, traj):
    """u_k = inverse_dynamics at reference sample k, for all samples."""
    P, V, A = traj.positions, traj.velocities, traj.accelerations
    return np.array([reference_model.inverse_dynamics(P[k], V[k], A[k])
                     for k in range(traj.n_samples)])


def _windows(traj, n):
    """Start samples of two 1 s windows: from rest, and the one with the most junctions."""
    jt = np.asarray(traj.junction_times)
    starts = np.arange(0, traj.n_samples - n, 50)
    counts = [np.sum((jt > k * traj.dt) & (jt < (k + n) * traj.dt)) for k in starts]
    busiest = int(starts[int(np.argmax(counts))])
    return [0, busiest], int(max(counts))


# ------------------------------------------------------------------ accuracy
def test_rk4_matches_dop853_reference_under_feedforward(reference_model, traj, feedforward):
    """
    Check that RK4 at 1 ms matches a DOP853 reference under feedforward.

    RK4 at 1 ms (one substep) against DOP853 (rtol 1e-13, atol 1e-15) over each
    1 ms interval with the same held torque, for 1 s of motion: error < 1e-9 per s.
    """
    model = reference_model
    n = int(round(1.0 / DT))
    starts, n_junctions = _windows(traj, n)
    assert n_junctions >= 2

    def rhs_for(u):
        return lambda t, Z: np.concatenate([Z[3:], model.forward_dynamics(Z[:3], Z[3:], u)])

    for k0 in starts:
        plant = Plant(model, dt=DT)
        fine = Plant(model, dt=DT, substeps=8)
        X = np.concatenate([traj.positions[k0], traj.velocities[k0]])
        plant.reset(X[:3], X[3:])
        fine.reset(X[:3], X[3:])
        err = np.zeros(6)
        err8 = np.zeros(6)
        for k in range(k0, k0 + n):
            u = feedforward[k]
            sol = solve_ivp(rhs_for(u), (0.0, DT), X, method='DOP853', rtol=1e-13, atol=1e-15)
            assert sol.success
            X = sol.y[:, -1]
            plant.step(u)
            fine.step(u)
            err = np.maximum(err, np.abs(plant.state - X))
            err8 = np.maximum(err8, np.abs(fine.state - plant.state))
        seconds = n * DT
        assert plant.time == pytest.approx(seconds)
        # Positions [m, m, rad] and velocities [m/s, m/s, rad/s].
        assert err[:3].max() < TOL.plant_err_per_s * seconds, (k0, err)
        assert err[3:].max() < TOL.plant_err_per_s * seconds, (k0, err)
        # Eight substeps agree with one.
        assert err8.max() < TOL.plant_err_per_s * seconds, (k0, err8)
        # It did move along the trajectory (open loop: it drifts a little from it).
        assert np.abs(plant.pose - traj.positions[k0 + n]).max() < 1e-3
        assert np.abs(plant.pose - traj.positions[k0]).max() > 0.05


def test_step_advances_time_and_counts(reference_model):
    plant = Plant(reference_model, dt=DT)
    plant.reset([0.01, 0.0, 0.0], time=2.0)
    for _ in range(5):
        plant.step(np.zeros(4))
    assert plant.steps == 5
    assert plant.time == pytest.approx(2.005, abs=1e-15)


# ---------------------------------------------------------------- saturation
def test_torques_beyond_the_limit_are_clipped_and_reported(reference_model):
    y0 = np.array([0.02, -0.01, 0.05])
    cmd = np.array([25.0, -30.0, 5.0, LIMIT])
    plant = Plant(reference_model, dt=DT)
    plant.reset(y0)
    res = plant.step(cmd)
    assert isinstance(res, StepResult)
    np.testing.assert_array_equal(res.applied, [LIMIT, -LIMIT, 5.0, LIMIT])
    np.testing.assert_array_equal(res.saturated, [True, True, False, False])
    assert res.saturated.dtype == bool
    np.testing.assert_array_equal(plant.last_applied, res.applied)
    # The plant moved exactly as under the clipped torques.
    other = Plant(reference_model, dt=DT)
    other.reset(y0)
    res2 = other.step(res.applied)
    assert not res2.saturated.any()
    np.testing.assert_array_equal(plant.state, other.state)


def test_torques_within_the_limit_are_applied_unchanged(reference_model):
    plant = Plant(reference_model, dt=DT)
    plant.reset([0.0, 0.0, 0.0])
    cmd = np.array([-19.999, 3.0, -0.5, 19.999])
    res = plant.step(cmd)
    np.testing.assert_array_equal(res.applied, cmd)
    assert not res.saturated.any()


@pytest.mark.parametrize('bad', [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, -np.inf, 0],
                                 [1.0, 2.0, 3.0], [0.0] * 5, [[0.0] * 4]],
                         ids=['nan', 'inf', '-inf', 'short', 'long', '2d'])
def test_bad_torque_raises_and_leaves_the_state(reference_model, bad):
    plant = Plant(reference_model, dt=DT)
    plant.reset([0.02, -0.01, 0.05], [0.1, 0.05, 0.2])
    plant.step([1.0, -1.0, 2.0, 0.5])
    before = (plant.state.copy(), plant.time, plant.steps, plant.last_applied.copy())
    with pytest.raises(PlantError):
        plant.step(bad)
    np.testing.assert_array_equal(plant.state, before[0])
    assert plant.time == before[1] and plant.steps == before[2]
    np.testing.assert_array_equal(plant.last_applied, before[3])


def test_leaving_the_workspace_raises_and_leaves_the_state(reference_model):
    plant = Plant(reference_model, dt=DT)
    # Near the stretched-leg boundary (legs 3 and 4), moving outwards at 10 m/s.
    plant.reset([0.0, -0.225, 0.0], [0.0, -10.0, 0.0])
    for _ in range(20):
        before = (plant.state.copy(), plant.steps, plant.time)
        try:
            plant.step(np.zeros(4))
        except PlantError as exc:
            assert 'workspace' in str(exc) and 'leg' in str(exc)
            break
    else:
        pytest.fail('the plant did not leave the workspace')
    np.testing.assert_array_equal(plant.state, before[0])
    assert (plant.steps, plant.time) == before[1:]


@pytest.mark.parametrize('kwargs', [{'dt': 0.0}, {'dt': np.nan}, {'substeps': 0},
                                    {'payload_fraction': -1.0}, {'joint_friction': -0.1},
                                    {'noise_std_m': -1e-6}, {'noise_std_m': np.nan}])
def test_bad_plant_options(reference_model, kwargs):
    with pytest.raises(PlantError):
        Plant(reference_model, **kwargs)


def test_reset_checks_the_pose(reference_model):
    plant = Plant(reference_model, dt=DT)
    with pytest.raises(PlantError):
        plant.reset([np.nan, 0.0, 0.0])
    with pytest.raises(PlantError):
        plant.reset([0.0, 0.0])
    with pytest.raises(ValueError, match='leg'):
        plant.reset([0.5, 0.0, 0.0])


# ------------------------------------------------------------------ encoders
def _readings(plant, n, torque=(0.0, 0.0, 0.0, 0.0)):
    out = []
    for _ in range(n):
        q, qd = plant.encoders()
        out.append(np.concatenate([q, qd]))
        plant.step(torque)
    return np.array(out)


def test_encoders_without_noise_are_exact(reference_model):
    y0, v0 = np.array([0.03, -0.02, 0.1]), np.array([0.1, -0.05, 0.3])
    plant = Plant(reference_model, dt=DT, noise_std_m=0.0)
    plant.reset(y0, v0)
    q, qd = plant.encoders()
    np.testing.assert_allclose(q, reference_model.drive_angles(y0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(qd, reference_model.drive_velocities(y0, v0), rtol=0, atol=1e-14)
    for _ in range(20):
        plant.step([1.0, -1.0, 0.5, 0.0])
        q, qd = plant.encoders()
        np.testing.assert_allclose(q, reference_model.drive_angles(plant.pose), atol=1e-15)
        np.testing.assert_allclose(qd, reference_model.drive_velocities(plant.pose,
                                                                        plant.velocity),
                                   atol=1e-14)


def test_encoder_noise_is_seeded(reference_model):
    def run(seed):
        plant = Plant(reference_model, dt=DT, noise_std_m=1e-6, seed=seed)
        plant.reset([0.01, 0.02, 0.0], [0.05, 0.0, 0.1])
        return _readings(plant, 30)

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.0
    # The noise is at the noise level: the readings of both seeds are close.
    assert np.abs(a[:, :4] - c[:, :4]).max() < 20 * 1e-6 / reference_model.l1


def test_reset_restarts_the_noise_sequence(reference_model):
    plant = Plant(reference_model, dt=DT, noise_std_m=1e-6, seed=3)
    plant.reset([0.0, 0.0, 0.0])
    first = _readings(plant, 5)
    plant.reset([0.0, 0.0, 0.0])
    np.testing.assert_array_equal(_readings(plant, 5), first)


@pytest.mark.parametrize('noise_m', [1e-7, 1e-4])
def test_encoder_noise_statistics(reference_model, noise_m):
    y0 = np.array([0.02, -0.03, 0.05])
    plant = Plant(reference_model, dt=DT, noise_std_m=noise_m, seed=11)
    plant.reset(y0)
    n = 2000
    reads = np.array([np.concatenate(plant.encoders()) for _ in range(n)])
    dq = reads[:, :4] - reference_model.drive_angles(y0)
    dqd = reads[:, 4:]                     # at rest
    std_q = noise_m / reference_model.l1
    std_qd = np.sqrt(2.0) * std_q / DT
    assert plant.noise_std_rad == pytest.approx(std_q, rel=1e-12)
    assert np.std(dq) == pytest.approx(std_q, rel=TOL.noise_std_rtol)
    assert np.std(dqd) == pytest.approx(std_qd, rel=TOL.noise_std_rtol)
    # Each drive has the noise, with zero mean (4 sigma of the sample mean).
    for d in range(4):
        assert np.std(dq[:, d]) == pytest.approx(std_q, rel=3 * TOL.noise_std_rtol)
        assert abs(np.mean(dq[:, d])) < 4 * std_q / np.sqrt(n)
    # Independent across drives.
    corr = np.corrcoef(dq.T)
    assert np.abs(corr - np.eye(4)).max() < 0.1


def test_velocity_noise_is_the_differenced_angle_noise(reference_model):
    """By default the velocity reading carries (n_k - n_{k-1}) / dt of the angle noise."""
    y0, v0 = np.array([0.01, 0.0, 0.02]), np.array([0.05, -0.02, 0.1])
    plant = Plant(reference_model, dt=DT, noise_std_m=1e-5, seed=2)
    plant.reset(y0, v0)
    prev = None
    for k in range(20):
        q, qd = plant.encoders()
        nq = q - reference_model.drive_angles(plant.pose)
        nqd = qd - reference_model.drive_velocities(plant.pose, plant.velocity)
        if prev is None:
            np.testing.assert_allclose(nqd, 0.0, atol=1e-12)
        else:
            np.testing.assert_allclose(nqd, (nq - prev) / DT, rtol=1e-6, atol=1e-9)
        prev = nq
        plant.step([0.5, 0.0, -0.5, 0.0])


def test_noise_std_rad_overrides_noise_std_m(reference_model):
    plant = Plant(reference_model, dt=DT, noise_std_m=1e-3, noise_std_rad=2e-6,
                  noise_std_rad_s=0.0, seed=1)
    plant.reset([0.0, 0.0, 0.0])
    reads = np.array([np.concatenate(plant.encoders()) for _ in range(2000)])
    assert np.std(reads[:, :4] - reference_model.drive_angles([0, 0, 0])) == pytest.approx(
        2e-6, rel=TOL.noise_std_rtol)
    np.testing.assert_array_equal(reads[:, 4:], 0.0)


def test_noise_does_not_disturb_the_true_state(reference_model):
    u = [2.0, -1.0, 0.5, 1.0]
    quiet = Plant(reference_model, dt=DT)
    noisy = Plant(reference_model, dt=DT, noise_std_m=1e-4, seed=5)
    for p in (quiet, noisy):
        p.reset([0.01, 0.01, 0.0])
    _readings(quiet, 50, u)
    _readings(noisy, 50, u)
    np.testing.assert_array_equal(quiet.state, noisy.state)


# ------------------------------------------------------------------ mismatch
def test_payload_changes_the_acceleration(reference_model):
    y0 = np.array([0.02, -0.01, 0.05])
    u = np.array([3.0, -2.0, 1.0, 4.0])
    nominal = Plant(reference_model, dt=DT)
    heavy = Plant(reference_model, dt=DT, payload_fraction=0.2)
    assert heavy.model.m_E == pytest.approx(1.2 * reference_model.m_E)
    assert heavy.model.I_E == pytest.approx(1.2 * reference_model.I_E)
    assert heavy.nominal is reference_model
    for p in (nominal, heavy):
        p.reset(y0)
        p.step(u)
    a_nom = nominal.velocity / DT
    a_heavy = heavy.velocity / DT
    a_model = reference_model.forward_dynamics(y0, np.zeros(3), u)
    a_payload = reference_model.with_payload(0.2 * reference_model.m_E,
                                             0.2 * reference_model.I_E).forward_dynamics(
        y0, np.zeros(3), u)
    # Over one step from rest, velocity / dt is the acceleration to O(dt).
    scale = np.abs(a_model).max()
    assert np.abs(a_nom - a_model).max() < 1e-2 * scale
    assert np.abs(a_heavy - a_payload).max() < 1e-2 * scale
    # The payload plant accelerates differently from the nominal model, by percents.
    assert np.abs(a_heavy - a_model).max() > 0.02 * scale
    # The nominal model is untouched.
    assert reference_model.m_E == 3.0


def test_friction_dissipates_energy(reference_model):
    b = 0.2
    y0, v0 = np.array([0.0, 0.0, 0.0]), np.array([0.1, 0.05, 0.3])
    model = reference_model
    frictionless = Plant(model, dt=DT)
    plant = Plant(model, dt=DT, joint_friction=b)
    for p in (frictionless, plant):
        p.reset(y0, v0)
    ke, ke0 = [model.kinetic_energy(y0, v0)], [model.kinetic_energy(y0, v0)]
    rates = []
    for _ in range(200):
        qd = model.drive_velocities(plant.pose, plant.velocity)
        rates.append(-b * qd @ qd)                          # dE/dt = -b |qdot|^2
        plant.step(np.zeros(4))
        frictionless.step(np.zeros(4))
        ke.append(model.kinetic_energy(plant.pose, plant.velocity))
        ke0.append(model.kinetic_energy(frictionless.pose, frictionless.velocity))
    ke, ke0, rates = np.array(ke), np.array(ke0), np.array(rates)
    assert np.all(np.diff(ke) < 0.0)
    assert ke[-1] < 0.9 * ke[0]
    # Without friction the kinetic energy stays (RK4 at 1 ms).
    assert np.abs(ke0 - ke0[0]).max() < 1e-9 * ke0[0]
    # The loss per step matches the dissipated power (trapezoid rule, O(dt^2)).
    rates = np.append(rates, -b * np.sum(model.drive_velocities(plant.pose, plant.velocity) ** 2))
    predicted = 0.5 * (rates[1:] + rates[:-1]) * DT
    np.testing.assert_allclose(np.diff(ke), predicted, rtol=1e-3)


# Options the plant used to refuse with a raw TypeError/ValueError, or to take
# (audit 2026-12-16, item 11): a PlantError naming the option and the value.
@pytest.mark.parametrize('kwargs,match', [
    ({'dt': 'x'}, r"dt must be a finite number, got 'x'"),
    ({'dt': None}, r'dt must be a finite number, got None'),
    ({'dt': -0.001}, r'dt must be a positive period in s, got -0\.001'),
    ({'substeps': np.nan}, r'substeps must be an integer >= 1, got nan'),
    ({'substeps': 2.5}, r'substeps must be an integer >= 1, got 2\.5'),
    ({'substeps': -3}, r'substeps must be an integer >= 1, got -3'),
    ({'substeps': '2'}, r"substeps must be an integer >= 1, got '2'"),
    ({'noise_std_m': 'a'}, r"noise_std_m must be a finite number, got 'a'"),
    ({'seed': -1}, r'seed must be an integer >= 0 \(or None\), got -1'),
    ({'seed': 'abc'}, r"seed must be an integer >= 0 \(or None\), got 'abc'"),
], ids=['dt-string', 'dt-none', 'dt-negative', 'substeps-nan', 'substeps-fraction',
        'substeps-negative', 'substeps-string', 'noise-string', 'seed-negative', 'seed-string'])
def test_bad_plant_options_are_named(reference_model, kwargs, match):
    with pytest.raises(PlantError, match=match):
        Plant(reference_model, **kwargs)


def test_integral_float_substeps_are_taken(reference_model):
    assert Plant(reference_model, substeps=2.0).substeps == 2


@pytest.mark.parametrize('time', [np.nan, np.inf, 'soon'])
def test_reset_checks_the_time_and_changes_nothing(reference_model, time):
    plant = Plant(reference_model, dt=DT)
    plant.reset([0.01, 0.0, 0.0], time=1.0)
    plant.step([0.1, 0.0, 0.0, 0.0])
    before = plant.snapshot()
    with pytest.raises(PlantError, match=r'time must be a finite number, got'):
        plant.reset([0.0, 0.0, 0.0], time=time)
    assert plant.snapshot()[:6] == before[:6]


@pytest.mark.parametrize('torque', [['1', '2', '3', '4'], [True, False, True, True], 'abcd',
                                    [None, 0.0, 0.0, 0.0]])
def test_a_torque_that_is_not_numbers_is_refused_and_changes_nothing(model, torque):
    plant = Plant(model)
    plant.reset(model.home_pose)
    before = plant.snapshot()
    with pytest.raises(PlantError, match='torque must be 4 numbers'):
        plant.step(torque)
    assert plant.snapshot()[:6] == before[:6]
