"""Controllers: parameters, redundancy resolution and the laws' defining properties."""

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS, make_controller, ParameterError
from redpar_ros.controllers.redundancy import min_norm_and_null, RedundancyResolver
import scipy.linalg


def test_registry_has_the_paper_strategies():
    assert {'idc', 'smc'} <= set(CONTROLLERS)


def test_unknown_strategy_is_named(model):
    with pytest.raises(ParameterError, match="unknown strategy 'pid'"):
        make_controller('pid', model)


@pytest.mark.parametrize('name,params,match', [
    ('idc', {'kp': -1.0}, 'kp must be in'),
    ('idc', {'kd': [1.0, 2.0]}, 'kd must have 3 values'),
    ('idc', {'kp': float('nan')}, 'kp must be finite'),
    ('idc', {'redundancy': 'max_energy'}, 'redundancy must be one of'),
    ('idc', {'preload': 25.0}, 'preload must be below the torque limit'),
    ('idc', {'gain': 1.0}, "no parameter 'gain'"),
    ('smc', {'P': 0.0}, 'P must be in'),
    ('smc', {'jury': [110.0]}, 'jury must have 2 values'),
    ('smc', {'jury': [110.0, 0.0]}, 'jury\\[1\\]'),
    ('smc', {'eta': 'high'}, 'eta must be a number'),
    ('smc', {'psi_filter': 1.0}, 'psi_filter must be in'),
])
def test_bad_parameters_are_rejected_by_name(model, name, params, match):
    with pytest.raises(ParameterError, match=match):
        make_controller(name, model, **params)


def test_set_params_is_all_or_nothing(model):
    ctrl = make_controller('idc', model)
    before = dict(ctrl.params)
    with pytest.raises(ParameterError, match='kd'):
        ctrl.set_params(kp=1000.0, kd=-5.0)
    assert ctrl.params == before
    ctrl.set_params(kp=1000.0)
    assert ctrl.params['kp'] == (1000.0,) * 3


def test_tab1_defaults(model):
    idc = make_controller('idc', model)
    smc = make_controller('smc', model)
    assert idc.params['kp'] == (18000.0,) * 3 and idc.params['kd'] == (400.0,) * 3
    assert smc.params['P'] == 8.0 and smc.params['eta'] == 1.25
    assert smc.params['jury'] == (110.0, 10.0)


# ------------------------------------------------------------- redundancy
def _random_system(rng):
    A = rng.normal(size=(3, 4))
    b = rng.normal(size=3)
    return A, b


def test_min_norm_solution_matches_lstsq_and_null_space():
    rng = np.random.default_rng(1)
    for _ in range(20):
        A, b = _random_system(rng)
        u0, n = min_norm_and_null(A, b)
        ref = np.linalg.lstsq(A, b, rcond=None)[0]        # minimum-norm by SVD
        np.testing.assert_allclose(u0, ref, atol=1e-12)
        ns = scipy.linalg.null_space(A)[:, 0]
        assert abs(abs(n @ ns) - 1.0) < 1e-12
        np.testing.assert_allclose(A @ n, 0.0, atol=1e-12)


def test_min_norm_on_the_robots_systems_and_rank_deficiency(model):
    """The float Householder QR on B(y) of the robot (badly scaled: psi in rad)."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        pose = np.array([*rng.uniform(-0.06, 0.06, 2), rng.uniform(-0.1, 0.1)])
        B = model.B(pose)
        b = B @ rng.normal(scale=5.0, size=4)
        u0, n = min_norm_and_null(B, b)
        ref = np.linalg.lstsq(B, b, rcond=None)[0]
        np.testing.assert_allclose(u0, ref, rtol=1e-11, atol=1e-12 * np.abs(ref).max())
        assert abs(abs(n @ model.null_space(pose)) - 1.0) < 1e-12
    A = np.array([[1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0], [0.0, 1.0, 0.0, 1.0]])
    with pytest.raises(np.linalg.LinAlgError, match='rank deficient'):
        min_norm_and_null(A, np.ones(3))
    with pytest.raises(ValueError, match='shape'):
        min_norm_and_null(np.ones((4, 3)), np.ones(3))


def test_anti_backlash_keeps_signs_and_preload_at_least_energy():
    rng = np.random.default_rng(2)
    for _ in range(20):
        A, b = _random_system(rng)
        u0, n = min_norm_and_null(A, b)
        res = RedundancyResolver('anti_backlash', 0.5, np.full(4, 1e3))
        res.fix_signs(n)
        u, info = res.resolve(A, b)
        assert info['preload_ok'] and not info['saturated']
        np.testing.assert_allclose(A @ u, b, atol=1e-10)
        assert np.all(res.signs * u >= 0.5 - 1e-9)
        # Brute force over the null-space family: no feasible u has less energy.
        n = info['null']  # (the null vector as used: alpha is its coefficient)
        alphas = info['alpha'] + np.linspace(-5.0, 5.0, 200001)
        fam = u0[None] + alphas[:, None] * n[None]
        ok = np.all(res.signs * fam >= 0.5, axis=1)
        assert ok.any()
        best = np.min(np.sum(fam[ok] ** 2, axis=1))
        assert u @ u <= best + 1e-6


def test_min_energy_respects_limits_through_the_null_space():
    A = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]])
    b = np.array([6.0, 4.0, 0.0])          # min-norm u0 = (3.5, -0.5, 1.5, 1.5)
    res = RedundancyResolver('min_energy', 0.0, np.full(4, 3.0))
    u, info = res.resolve(A, b)
    assert not info['saturated']
    assert np.all(np.abs(u) <= 3.0 + 1e-12)
    np.testing.assert_allclose(A @ u, b, atol=1e-12)


def test_infeasible_limits_are_reported_not_hidden():
    A = np.eye(3, 4)
    b = np.array([30.0, 0.0, 0.0])
    res = RedundancyResolver('min_energy', 0.0, np.full(4, 20.0))
    u, info = res.resolve(A, b)
    assert info['saturated']
    assert np.all(np.abs(u) <= 20.0)


def test_preload_beyond_limits_is_reported():
    A = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]])
    b = np.zeros(3)
    res = RedundancyResolver('anti_backlash', 5.0, np.full(4, 3.0), signs=[1, 1, -1, -1])
    u, info = res.resolve(A, b)
    assert not info['preload_ok']


def test_preload_out_of_reach_keeps_the_weakest_drive_highest_within_the_limits():
    """Limits met, preload not: alpha maximises min_i sigma_i u_i (brute force)."""
    A = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -1.0]])
    b = np.array([0.0, 0.0, 5.5])  # u0 = (0, 0, 2.75, -2.75), n = (1, 1, -1, -1) / 2
    signs = np.array([1.0, 1.0, -1.0, -1.0])
    res = RedundancyResolver('anti_backlash', 1.0, np.full(4, 3.0), signs=signs)
    u, info = res.resolve(A, b)
    assert not info['preload_ok'] and not info['saturated']
    np.testing.assert_allclose(u, [0.25, 0.25, 2.5, -3.0], atol=1e-12)
    np.testing.assert_allclose(A @ u, b, atol=1e-12)
    u0, n = min_norm_and_null(A, b)
    fam = u0[None] + np.linspace(-20.0, 20.0, 400001)[:, None] * n[None]
    fam = fam[np.all(np.abs(fam) <= 3.0 + 1e-12, axis=1)]
    assert np.min(signs * u) >= np.max(np.min(signs * fam, axis=1)) - 1e-9
    rng = np.random.default_rng(5)  # random systems, preload out of reach
    for _ in range(200):
        A, b = _random_system(rng)
        sg = rng.choice([-1.0, 1.0], 4)
        res = RedundancyResolver('anti_backlash', 2.0, np.full(4, 2.5), signs=sg)
        u, info = res.resolve(A, b)
        u0, n = min_norm_and_null(A, b)
        fam = u0[None] + np.linspace(-30.0, 30.0, 60001)[:, None] * n[None]
        fam = fam[np.all(np.abs(fam) <= 2.5, axis=1)]
        if info['saturated'] or info['preload_ok'] or not len(fam):
            continue
        assert np.all(np.abs(u) <= 2.5 + 1e-12)
        np.testing.assert_allclose(A @ u, b, atol=1e-9)
        assert np.min(sg * u) >= np.max(np.min(sg * fam, axis=1)) - 1e-9


def test_the_sign_pattern_does_not_depend_on_the_null_vectors_sign(model, traj):
    """fix_signs(n) = fix_signs(-n); a law stepped without reset() takes the same pattern."""
    n = model.null_space(traj.positions[0])
    for orientation in (1, -1):
        a = RedundancyResolver('anti_backlash', 1.0, np.full(4, 20.0), orientation=orientation)
        b = RedundancyResolver('anti_backlash', 1.0, np.full(4, 20.0), orientation=orientation)
        a.fix_signs(n)
        b.fix_signs(-n)
        np.testing.assert_array_equal(a.signs, b.signs)
        np.testing.assert_array_equal(a.signs, orientation * np.sign(n))
    for name in ('idc', 'smc'):
        for pattern in ('null_space', 'opposite'):
            X, w = _state_on_reference(traj, 0)
            stepped, reset = (make_controller(name, model, redundancy='anti_backlash',
                                              preload_pattern=pattern) for _ in range(2))
            reset.reset(X)
            stepped.step(X, w)
            reset.step(X, w)
            np.testing.assert_array_equal(stepped.resolver.signs, reset.resolver.signs)
            assert stepped.resolver.signs[0] == (1.0 if pattern == 'null_space' else -1.0)


# ------------------------------------------------------------------- laws
def _state_on_reference(traj, k):
    w = traj.window(k, 10)
    return np.concatenate([w.y[0], w.ydot[0]]), w


@pytest.mark.parametrize('k', [100, 1200, 2500])
def test_idc_on_reference_gives_inverse_dynamics(model, traj, k):
    ctrl = make_controller('idc', model, feedforward='sample')
    X, w = _state_on_reference(traj, k)
    ctrl.reset(X)
    u = ctrl.step(X, w)
    np.testing.assert_allclose(u, model.inverse_dynamics(w.y[0], w.ydot[0], w.yddot[0]),
                               atol=1e-9)


def test_idc_error_dynamics_follow_eq14(model, traj):
    """With an initial offset, the commanded acceleration is q of eq. (11)."""
    ctrl = make_controller('idc', model, feedforward='sample')
    X, w = _state_on_reference(traj, 1500)
    X = X + np.array([1e-5, -2e-5, 1e-4, 1e-3, 0.0, -1e-3])
    ctrl.reset(X)
    u = ctrl.step(X, w)
    acc = model.forward_dynamics(X[:3], X[3:], u)
    q = w.yddot[0] + 400.0 * (w.ydot[0] - X[3:]) + 18000.0 * (w.y[0] - X[:3])
    np.testing.assert_allclose(acc, q, atol=1e-9)


def test_smc_reaching_law_holds_one_step_ahead(model, traj):
    """Without perturbation, s(k+1) = exp(-P dt) s(k) - K sign(s(k)) with K = 0 (22)."""
    from redpar_ros.plant import Plant
    ctrl = make_controller('smc', model, psi_filter=0.0)
    X, w = _state_on_reference(traj, 1500)
    X = X + np.array([2e-6, -1e-6, 1e-5, 1e-4, 2e-4, 0.0])
    ctrl.reset(X)
    u = ctrl.step(X, w)
    s0 = ctrl.last_info['sliding']
    plant = Plant(model)
    plant.reset(X[:3], X[3:])
    plant.step(u)
    X1 = plant.state
    Xd1 = np.concatenate([w.y[1], w.ydot[1]])
    s1 = 110.0 * (X1[:3] - Xd1[:3]) + 10.0 * (X1[3:] - Xd1[3:])
    # The second-order Taylor discretisation (16)-(17) leaves a residual of
    # c1 dt^3/6 + c2 dt^2/2 times the jerk the correction itself causes: ~1 %
    # of s here, which the perturbation estimate (26) removes from step 2 on.
    assert np.max(np.abs(s1 - np.exp(-8.0 * 1e-3) * s0)) < 0.02 * np.max(np.abs(s0))
    u2 = ctrl.step(X1, traj.window(1501, 10))
    plant.step(u2)
    X2 = plant.state
    w2 = traj.window(1502, 10)
    s2 = 110.0 * (X2[:3] - w2.y[0]) + 10.0 * (X2[3:] - w2.ydot[0])
    s1_ctrl = ctrl.last_info['sliding']
    psi = ctrl._psi_est
    K = 1.25 * (110.0 * np.abs(psi[:3]) + 10.0 * np.abs(psi[3:]))
    pred = np.exp(-8.0 * 1e-3) * s1_ctrl - K * np.sign(s1_ctrl)
    assert np.max(np.abs(s2 - pred)) < 0.1 * np.max(np.abs(s1 - np.exp(-8e-3) * s0))


@pytest.mark.parametrize('name', sorted(CONTROLLERS))
def test_controllers_never_return_non_finite(model, traj, name):
    ctrl = make_controller(name, model)
    X, w = _state_on_reference(traj, 10)
    ctrl.reset(X)
    with pytest.raises((ValueError, FloatingPointError)):
        ctrl.step(np.full(6, np.nan), w)
