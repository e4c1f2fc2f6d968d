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


# ------------------------------------------------------------- bad input
NAN, INF = float('nan'), float('inf')
STRATEGIES_ALL = sorted(CONTROLLERS)


@pytest.mark.parametrize('name,params,match', [
    ('idc', {'kp': 'abc'}, r"kp must be a list of 3 numbers, got 'abc'"),
    ('idc', {'kp': ['a', 'b', 'c']}, r"kp must be a list of 3 numbers, got \['a', 'b', 'c'\]"),
    ('idc', {'kp': [b'a', b'b', b'c']}, r'kp must be a list of 3 numbers'),  # a ROS byte array
    ('idc', {'kp': {'a': 1}}, r"kp must be a list of 3 numbers, got \{'a': 1\}"),
    ('idc', {'kp': None}, r'kp must be a list of 3 numbers, got None'),
    ('idc', {'kp': True}, r'kp must be a list of 3 numbers, got True'),
    ('idc', {'kd': [True, False, True]}, r'kd must be a list of 3 numbers, got \[True'),
    ('idc', {'kd': np.array([True, False, True])}, r'kd must be a list of 3 numbers'),
    ('idc', {'kp': [[1.0, 2.0, 3.0]]}, r'kp must be a list of 3 numbers'),
    ('idc', {'kp': [1.0, 2.0, 3.0, 4.0]}, r'kp must have 3 values, got 4'),
    ('smc', {'jury': 110.0}, r'jury must be a list of 2 numbers, got 110.0'),  # no broadcast
    ('smc', {'eta': True}, r'eta must be a number in \[0, 100\], got True'),
    ('smc', {'P': None}, r'P must be a number'),
    ('smc', {'P': [8.0]}, r'P must be a number'),
    ('gpc', {'horizon': NAN}, r'horizon must be finite, got nan'),
    ('gpc', {'horizon': INF}, r'horizon must be finite, got inf'),
    ('gpc', {'horizon': -INF}, r'horizon must be finite, got -inf'),
    ('gpc', {'horizon': 10 ** 400}, r'horizon must be in \[1, 200\]'),
    ('gpc', {'horizon': np.float64(NAN)}, r'horizon must be finite'),
    ('gpc', {'horizon': True}, r'horizon must be a number'),
    ('gpc', {'horizon': '10'}, r"horizon must be a number in \[1, 200\], got '10'"),
    ('gpc', {'max_iter': INF}, r'max_iter must be finite, got inf'),
    ('gpc', {'max_iter': NAN}, r'max_iter must be finite, got nan'),
    ('gpc', {'lambda_': b'1'}, r'lambda_ must be a number'),
])
def test_parameters_of_a_wrong_type_are_refused_by_name(model, name, params, match):
    """Strings, bytes, dicts, None, bools, nested lists and non-finite integers: ParameterError."""
    ctrl = make_controller(name, model)
    before = dict(ctrl.params)
    with pytest.raises(ParameterError, match=match):
        ctrl.set_params(**params)
    assert ctrl.params == before
    with pytest.raises(ParameterError, match=match):
        make_controller(name, model, **params)


@pytest.mark.parametrize('value', [
    [1e3, 2e3, 3e3], (1e3, 2e3, 3e3), np.array([1e3, 2e3, 3e3]), [1000, 2000, 3000],
    np.array([1000, 2000, 3000]), [np.float32(1e3), np.int64(2000), 3e3]])
def test_vector_parameters_take_any_sequence_of_numbers(model, value):
    ctrl = make_controller('idc', model)
    ctrl.set_params(kp=value)
    assert ctrl.params['kp'] == (1e3, 2e3, 3e3)
    assert all(type(v) is float for v in ctrl.params['kp'])
    ctrl.set_params(kp=np.int64(500))                  # a numpy scalar broadcasts too
    assert ctrl.params['kp'] == (500.0,) * 3


def test_integer_parameters_are_ints(model):
    ctrl = make_controller('gpc', model)
    ctrl.set_params(horizon=12.0, max_iter=np.int64(100))
    assert ctrl.params['horizon'] == 12 and type(ctrl.params['horizon']) is int
    assert ctrl.params['max_iter'] == 100 and type(ctrl.params['max_iter']) is int


def _warmed(name, model, traj, k0=1000, n=5, **params):
    """Return a controller reset on the reference, stepped n times off it, the torque applied."""
    ctrl = make_controller(name, model, **params)
    w = traj.window(k0, 10)
    ctrl.reset(np.concatenate([w.y[0], w.ydot[0]]))
    for k in range(n):
        w = traj.window(k0 + k, 10)
        ctrl.step(np.concatenate([w.y[0] + 1e-5, w.ydot[0]]), w)
        ctrl.applied(ctrl.last_u)
    w = traj.window(k0 + n, 10)
    return ctrl, np.concatenate([w.y[0] + 1e-5, w.ydot[0]]), w


def _with(window, field, row, col, value):
    """Return a copy of ``window`` with one value of ``field`` replaced."""
    from redpar_ros.trajectory import ReferenceWindow
    arrays = {f: getattr(window, f).copy() for f in ('y', 'ydot', 'yddot')}
    arrays[field][row, col] = value
    return ReferenceWindow(window.t, arrays['y'], arrays['ydot'], arrays['yddot'])


def _the_same_after(name, model, traj, bad, match, error=ValueError, **params):
    """
    Check that a step refused for ``bad`` (a function of (ctrl, X, w)) changes nothing.

    The controller's next two steps are bit for bit those of one that never saw it.
    """
    clean, X, w = _warmed(name, model, traj, **params)
    dirty, _, _ = _warmed(name, model, traj, **params)
    with pytest.raises(error, match=match):
        bad(dirty, X, w)
    for k in range(2):
        u_clean, u_dirty = clean.step(X, w), dirty.step(X, w)
        assert np.array_equal(u_clean, u_dirty), (u_clean, u_dirty)
        assert clean.last_info.keys() == dirty.last_info.keys()
        clean.applied(u_clean)
        dirty.applied(u_dirty)
        w = traj.window(1006 + k, 10)
        X = np.concatenate([w.y[0] + 1e-5, w.ydot[0]])


# (strategy, what is wrong, the message): every law refuses its state, and the rows of
# the reference it uses (IDC zoh: rows 0-1 of yddot, 0 of y and ydot; SMC: rows 0-1 of y
# and ydot; GPC: rows 0..N of all three), naming the field and row.
BAD_STEPS = [
    (s, 'state nan', lambda c, X, w: c.step(np.r_[NAN, X[1:]], w), r'state must be finite')
    for s in STRATEGIES_ALL] + [
    (s, 'state inf', lambda c, X, w: c.step(np.r_[X[:5], INF], w), r'state must be finite')
    for s in STRATEGIES_ALL] + [
    (s, 'state (5,)', lambda c, X, w: c.step(X[:5], w),
     r'state must have shape \(6,\), got \(5,\)') for s in STRATEGIES_ALL] + [
    (s, 'state str', lambda c, X, w: c.step('abcdef', w), r"state must be 6 numbers, got 'abcdef'")
    for s in STRATEGIES_ALL] + [
    (s, 'y[0] nan', lambda c, X, w: c.step(X, _with(w, 'y', 0, 0, NAN)),
     r'reference y\[0\] must be finite, got \[nan') for s in STRATEGIES_ALL] + [
    (s, 'ydot[0] inf', lambda c, X, w: c.step(X, _with(w, 'ydot', 0, 2, -INF)),
     r'reference ydot\[0\] must be finite') for s in STRATEGIES_ALL] + [
    (s, 'y (11, 2)', lambda c, X, w: c.step(X, type(w)(w.t, w.y[:, :2], w.ydot, w.yddot)),
     r'reference y must have shape \(n, 3\)') for s in STRATEGIES_ALL] + [
    (s, 'no rows', lambda c, X, w: c.step(X, type(w)(w.t[:0], w.y[:0], w.ydot[:0], w.yddot[:0])),
     r'reference y must have shape \(n, 3\) with n >= 1 rows, .*got \(0, 3\)')
    for s in STRATEGIES_ALL] + [
    ('idc', 'yddot[0] nan', lambda c, X, w: c.step(X, _with(w, 'yddot', 0, 1, NAN)),
     r'reference yddot\[0\] must be finite'),
    ('idc', 'yddot[1] nan', lambda c, X, w: c.step(X, _with(w, 'yddot', 1, 1, NAN)),
     r'reference yddot\[1\] must be finite'),
    ('idc', 'held yddot[1] nan',
     lambda c, X, w: c.held_step(X, _with(w, 'yddot', 1, 1, NAN), 0.01),
     r'reference yddot\[1\] must be finite'),
    ('smc', 'y[1] nan', lambda c, X, w: c.step(X, _with(w, 'y', 1, 2, NAN)),
     r'reference y\[1\] must be finite'),
    ('smc', 'ydot[1] nan', lambda c, X, w: c.step(X, _with(w, 'ydot', 1, 1, NAN)),
     r'reference ydot\[1\] must be finite'),
    ('gpc', 'ydot[1] nan', lambda c, X, w: c.step(X, _with(w, 'ydot', 1, 1, NAN)),
     r'reference ydot\[1\] must be finite'),
    ('gpc', 'y[5] nan', lambda c, X, w: c.step(X, _with(w, 'y', 5, 1, NAN)),
     r'reference y\[5\] must be finite'),
    ('gpc', 'yddot[10] inf', lambda c, X, w: c.step(X, _with(w, 'yddot', 10, 2, INF)),
     r'reference yddot\[10\] must be finite'),
]


@pytest.mark.parametrize('name,what,bad,match', BAD_STEPS,
                         ids=[f'{s}-{what}' for s, what, _, _ in BAD_STEPS])
def test_a_refused_step_names_its_input_and_changes_nothing(model, traj, name, what, bad,
                                                            match):
    _the_same_after(name, model, traj, bad, match)


@pytest.mark.parametrize('name', STRATEGIES_ALL)
def test_a_step_without_a_window_is_a_type_error(model, traj, name):
    _the_same_after(name, model, traj, lambda c, X, w: c.step(X, None),
                    'reference must be a ReferenceWindow, got NoneType', error=TypeError)


@pytest.mark.parametrize('redundancy', ['min_energy', 'anti_backlash'])
def test_gpc_refuses_a_bad_reference_in_every_formulation(model, traj, redundancy):
    """The QP's paths, the absolute penalty (no feedforward) and a short preview too."""
    for params in ({'solver': 'qp'}, {'input_penalty': 'absolute'}, {'horizon': 30}):
        _the_same_after('gpc', model, traj,
                        lambda c, X, w: c.step(X, _with(w, 'ydot', 7, 0, NAN)),
                        r'reference ydot\[7\] must be finite', redundancy=redundancy, **params)


def test_gpc_nan_state_keeps_its_linearisation_and_prepared_step(model, traj):
    """A NaN state neither drops GPC's linearisation (for prepare) nor its prepared step."""
    clean, X, w = _warmed('gpc', model, traj)
    dirty, _, _ = _warmed('gpc', model, traj)
    lin = dirty._lin
    with pytest.raises(ValueError, match='state must be finite'):
        dirty.step(np.r_[X[:2], NAN, X[3:]], w)
    assert dirty._lin is lin
    assert clean.prepare(w) and dirty.prepare(w)
    prep = dirty._prep
    with pytest.raises(ValueError, match='state must be finite'):
        dirty.step(np.full(6, NAN), w)      # (not the prepared path: not finite)
    assert dirty._prep is prep and dirty._lin is lin
    u_clean, u_dirty = clean.step(X, w), dirty.step(X, w)
    assert dirty.last_info['prepared'] and np.array_equal(u_clean, u_dirty)


def test_gpc_nan_reference_is_about_the_reference_not_the_pose(model, traj):
    from redpar_ros.model import SingularPoseError
    ctrl, X, w = _warmed('gpc', model, traj)
    with pytest.raises(ValueError, match=r'reference y\[0\] must be finite') as err:
        ctrl.step(X, _with(w, 'y', 0, 0, NAN))
    assert not isinstance(err.value, SingularPoseError)
    with pytest.raises(ValueError, match=r'reference yddot\[3\] must be finite'):
        ctrl.prepare(_with(w, 'yddot', 3, 0, NAN))


def test_gpc_reference_pose_out_of_reach_changes_nothing(model, traj):
    """A reachable state, a reference the model cannot compute: its error, nothing changed."""
    from redpar_ros.model import SingularPoseError
    from redpar_ros.trajectory import ReferenceWindow
    _the_same_after('gpc', model, traj,
                    lambda c, X, w: c.step(X, ReferenceWindow(w.t, w.y + 10.0, w.ydot, w.yddot)),
                    'outside the reachable set', error=SingularPoseError)


_X = object()  # (the good state, in BAD_RESETS)
BAD_RESETS = [
    ((np.full(6, NAN),), {}, r'state must be finite'),
    ((np.zeros(5),), {}, r'state must have shape \(6,\), got \(5,\)'),
    (('abc',), {}, r"state must be 6 numbers, got 'abc'"),
    ((None,), {}, r'state must be 6 numbers, got None'),
    ((_X,), {'u_prev': [NAN, 0.0, 0.0, 0.0]}, r'u_prev must be finite, got \[nan'),
    ((_X,), {'u_prev': [0.0, 0.0, 0.0]}, r'u_prev must have shape \(4,\), got \(3,\)'),
    ((_X,), {'u_prev': 'abcd'}, r"u_prev must be 4 numbers, got 'abcd'"),
]


@pytest.mark.parametrize('name', STRATEGIES_ALL)
@pytest.mark.parametrize('args,kwargs,match', BAD_RESETS,
                         ids=['state-nan', 'state-5', 'state-str', 'state-none', 'u-nan', 'u-3',
                              'u-str'])
def test_a_refused_reset_names_its_input_and_changes_nothing(model, traj, name, args, kwargs,
                                                             match):
    def bad(c, X, w):
        c.reset(*(X if a is _X else a for a in args), **kwargs)
    _the_same_after(name, model, traj, bad, match)
    _the_same_after(name, model, traj, lambda c, X, w: c.resume(*(
        X if a is _X else a for a in args), kwargs.get('u_prev', np.zeros(4))), match)


@pytest.mark.parametrize('name', STRATEGIES_ALL)
@pytest.mark.parametrize('torque,match', [
    ([NAN, 0.0, 0.0, 0.0], r'torque must be finite, got \[nan'),
    ([0.0, 0.0, 0.0], r'torque must have shape \(4,\), got \(3,\)'),
    ([1e6, 0.0, 0.0, -1e300], r"torque of \['drive_1', 'drive_4'\] is beyond the torque limit "
                              r'20 N m: got \[1000000.0'),
    ([0.0, 20.001, 0.0, 0.0], r"torque of \['drive_2'\] is beyond the torque limit 20 N m"),
], ids=['nan', 'short', 'huge', 'just-beyond'])
def test_an_applied_torque_that_cannot_be_is_refused(model, traj, name, torque, match):
    _the_same_after(name, model, traj, lambda c, X, w: c.applied(torque), match)


def test_an_applied_torque_at_the_limit_is_taken(model):
    """The plant's saturated torques, exactly at the limit (and a hair beyond by round-off)."""
    from redpar_ros.plant import Plant
    ctrl = make_controller('smc', model)
    plant = Plant(model)
    applied = plant.saturate([1e3, -1e3, 20.0, -5.0]).applied
    assert applied.tolist() == [20.0, -20.0, 20.0, -5.0]
    ctrl.applied(applied)
    assert ctrl.last_u.tolist() == [20.0, -20.0, 20.0, -5.0]
    ctrl.applied([20.0 * (1 + 1e-10), -20.0, 0.0, 0.0])    # round-off: within 1e-9 relative
    assert ctrl.last_u[0] == 20.0 * (1 + 1e-10)
