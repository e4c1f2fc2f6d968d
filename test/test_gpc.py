"""
Tests of redpar_ros.controllers.gpc: from the parameters to the closed-loop accuracy.

They cover the parameters, the exact discretisation, the predictions (4)-(5),
closed form (7) against OSQP, constraints, the drift term against the plant, and
the closed-loop accuracy on the default trajectory.
"""

import math
import time

import numpy as np
import pytest
from redpar_ros.controllers import CONTROLLERS, make_controller, ParameterError
from redpar_ros.controllers.gpc import (
    _Predictor,
    discretize,
    discretize_affine,
    GPC,
    min_norm_and_null_3x4,
    predict,
    taylor_order,
)
from redpar_ros.controllers.redundancy import min_norm_and_null
from redpar_ros.plant import Plant
from redpar_ros.sim import run, SimConfig
import scipy.linalg

DT = 0.001


def _ref_state(traj, k, dy=(0.0, 0.0, 0.0), dv=(0.0, 0.0, 0.0)):
    w = traj.window(k, 0)
    return np.concatenate([w.y[0] + dy, w.ydot[0] + dv])


def _linearisation(model, traj, k=900):
    """A_c, B_c, xdot, X0, u0 at a moving reference sample under its feedforward."""
    w = traj.window(k, 0)
    X0 = np.concatenate([w.y[0], w.ydot[0]])
    u0 = model.inverse_dynamics(w.y[0], w.ydot[0], w.yddot[0])
    A_c, B_c, xdot = model.linearize(X0, u0)
    return A_c, B_c, xdot, X0, u0


# ------------------------------------------------------------- parameters
def test_registered_and_defaults(reference_model):
    assert CONTROLLERS['gpc'] is GPC
    c = make_controller('gpc', reference_model, DT)
    assert c.name == 'gpc'
    assert c.params['lambda_'] == 1e-10 and c.params['horizon'] == 10
    assert c.params['input_penalty'] == 'feedforward' and c.params['solver'] == 'auto'


@pytest.mark.parametrize('params, match', [
    ({'lambda_': -1e-10}, 'lambda_'),
    ({'lambda_': 1e4}, 'lambda_'),
    ({'lambda_': float('nan')}, 'lambda_ must be finite'),
    ({'horizon': 0}, 'horizon'),
    ({'horizon': 201}, 'horizon'),
    ({'horizon': 2.5}, 'horizon must be an integer'),
    ({'horizon': '10'}, 'horizon'),
    ({'input_penalty': 'none'}, 'input_penalty must be one of feedforward, absolute'),
    ({'solver': 'cvxpy'}, 'solver must be one of auto, closed_form, qp'),
    ({'eps_abs': 0.0}, 'eps_abs'),
    ({'eps_rel': -1.0}, 'eps_rel'),
    ({'max_iter': 5}, 'max_iter'),
    ({'preload_margin': -1e-3}, 'preload_margin'),
    ({'null_penalty': 0.0}, 'null_penalty'),
    ({'null_penalty': 2.0}, 'null_penalty'),
    ({'redundancy': 'anti_backlash', 'preload': 19.0, 'preload_margin': 1.5},
     'preload \\+ preload_margin must be below the torque limit'),
    ({'horizont': 10}, "no parameter 'horizont'"),
])
def test_parameter_validation(reference_model, params, match):
    with pytest.raises(ParameterError, match=match):
        make_controller('gpc', reference_model, DT, **params)


def test_set_params_all_or_nothing(reference_model):
    c = make_controller('gpc', reference_model, DT)
    with pytest.raises(ParameterError, match='horizon'):
        c.set_params(lambda_=1e-8, horizon=-3)
    assert c.params['lambda_'] == 1e-10 and c.params['horizon'] == 10
    c.set_params(horizon=5)
    assert c._N == 5


# ---------------------------------------------------------- discretisation
def _taylor_bound(theta, q):
    return theta ** (q + 1) / math.factorial(q + 2) / (1 - theta / (q + 3))


def test_taylor_order_bound():
    """The order is the least one whose remainder bound is below 2^-53."""
    for theta in (1e-4, 0.005, 0.012, 0.03, 0.2, 0.45):
        p = taylor_order(theta)
        assert _taylor_bound(theta, p) <= 2.0 ** -53 < _taylor_bound(theta, p - 1)
    with pytest.raises(ValueError, match='too large'):
        taylor_order(0.6)


@pytest.mark.parametrize('variant', ['reference', 'gravity'])
def test_discretisation_matches_expm_of_augmented_matrix(reference_model, gravity_model, traj,
                                                         variant):
    model = reference_model if variant == 'reference' else gravity_model
    A_c, B_c, xdot, X0, u0 = _linearisation(model, traj)
    d = xdot - A_c @ X0 - B_c @ u0
    Phi, Gamma, c = discretize_affine(A_c, B_c, d, DT)
    aug = np.zeros((11, 11))
    aug[:6, :6], aug[:6, 6:10], aug[:6, 10] = A_c, B_c, d
    ex = scipy.linalg.expm(aug * DT)
    np.testing.assert_allclose(Phi, ex[:6, :6], rtol=0, atol=1e-15)
    np.testing.assert_allclose(Gamma, ex[:6, 6:10], rtol=0, atol=1e-14 * np.abs(Gamma).max())
    np.testing.assert_allclose(c, ex[:6, 10], rtol=0, atol=1e-14 * np.abs(c).max())


def test_discretisation_large_step_uses_expm():
    rng = np.random.default_rng(3)
    A = rng.standard_normal((6, 6))
    E = rng.standard_normal((6, 5))
    for dt in (1e-3, 0.2, 2.0):                  # Taylor, Taylor (p ~ 12), expm fallback
        Phi, PsiE = discretize(A, E, dt)
        aug = np.zeros((11, 11))
        aug[:6, :6], aug[:6, 6:] = A, E
        ex = scipy.linalg.expm(aug * dt)
        scale = max(1.0, np.abs(ex).max())
        np.testing.assert_allclose(Phi, ex[:6, :6], rtol=0, atol=1e-13 * scale)
        np.testing.assert_allclose(PsiE, ex[:6, 6:], rtol=0, atol=1e-13 * scale)


def test_discretisation_every_taylor_order_matches_expm():
    """
    Check the discretisation at every Taylor order against expm.

    The Paterson-Stockmeyer evaluation in blocks of four powers, for Taylor
    orders 1..20 (one to six blocks), against expm of the augmented matrix.
    """
    rng = np.random.default_rng(11)
    A = rng.standard_normal((6, 6))
    E = rng.standard_normal((6, 5))
    base = np.abs(A).sum(axis=0).max()
    seen = set()
    for theta in np.geomspace(1e-6, 0.49, 40):
        dt = theta / base
        seen.add(taylor_order(theta))
        Phi, PsiE = discretize(A, E, dt)
        aug = np.zeros((11, 11))
        aug[:6, :6], aug[:6, 6:] = A, E
        ex = scipy.linalg.expm(aug * dt)
        np.testing.assert_allclose(Phi, ex[:6, :6], rtol=0, atol=2e-15)
        np.testing.assert_allclose(PsiE, ex[:6, 6:], rtol=0, atol=2e-15 * np.abs(ex[:6, 6:]).max())
    assert len(seen) >= 10 and max(seen) >= 13


@pytest.mark.parametrize('variant', ['reference', 'gravity'])
def test_step_discretisation_from_floats_matches_discretize(reference_model, gravity_model,
                                                            traj, variant):
    """
    Check that the step discretisation from floats matches discretize().

    GPC._discretize (Y filled from model._linearize_terms' floats, the Taylor
    order from their column sums) equals discretize() of model.linearize().
    """
    model = reference_model if variant == 'reference' else gravity_model
    c = make_controller('gpc', model, DT)
    rng = np.random.default_rng(5)
    for k in (300, 900, 1500, 2500):
        X = _ref_state(traj, k, rng.normal(0, 1e-5, 3), rng.normal(0, 1e-2, 3))
        u = rng.normal(0, 3.0, 4)
        A_c, B_c, xdot = model.linearize(X, u)
        Phi0, PsiE0 = discretize(A_c, np.column_stack([B_c, xdot - B_c @ u]), DT)
        dA, dV, Bl, acc = model._linearize_terms(X.tolist(), u.tolist())
        Phi, W = c._discretize(X.tolist(), dA, dV, Bl, acc, u.tolist())
        np.testing.assert_allclose(Phi, Phi0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(W, PsiE0, rtol=0, atol=1e-14 * np.abs(PsiE0).max())


def test_step_discretisation_large_period_falls_back_to_expm(reference_model, traj):
    """With ||A_c dt||_1 > 0.5 the step's discretisation takes expm, as discretize()."""
    dt = 0.05
    c = make_controller('gpc', reference_model, dt)
    X = _ref_state(traj, 900, (0.0, 0.0, 0.0), (0.05, -0.03, 2.0))
    u = np.array([1.0, -2.0, 0.5, 3.0])
    A_c, B_c, xdot = reference_model.linearize(X, u)
    assert np.abs(A_c * dt).sum(axis=0).max() > 0.5
    E = np.column_stack([B_c, xdot - B_c @ u])
    aug = np.zeros((11, 11))
    aug[:6, :6], aug[:6, 6:] = A_c, E
    ex = scipy.linalg.expm(aug * dt)
    dA, dV, Bl, acc = reference_model._linearize_terms(X.tolist(), u.tolist())
    Phi, W = c._discretize(X.tolist(), dA, dV, Bl, acc, u.tolist())
    np.testing.assert_allclose(Phi, ex[:6, :6], rtol=0, atol=1e-13 * np.abs(ex).max())
    np.testing.assert_allclose(W, ex[:6, 6:], rtol=0, atol=1e-13 * np.abs(ex[:6, 6:]).max())


@pytest.mark.parametrize('N', [1, 4, 10, 23])
def test_prediction_from_block_equals_predict(reference_model, traj, N):
    A_c, B_c, xdot, X0, u0 = _linearisation(reference_model, traj)
    Phi, Gamma, c = discretize_affine(A_c, B_c, xdot - B_c @ u0, DT)
    G0, f0 = predict(Phi, Gamma, c, N)
    pred = _Predictor(N)
    for _ in range(2):                        # the buffers are reused
        G, f = pred.from_block(Phi, np.column_stack([Gamma, c]))
        np.testing.assert_array_equal(G, G0)
        np.testing.assert_array_equal(f, f0)


@pytest.mark.parametrize('N', [1, 3, 10, 17])
def test_prediction_matches_stepwise_simulation(reference_model, traj, N):
    A_c, B_c, xdot, X0, u0 = _linearisation(reference_model, traj)
    Phi, Gamma, c = discretize_affine(A_c, B_c, xdot - A_c @ X0 - B_c @ u0, DT)
    U = np.random.default_rng(N).uniform(-2.0, 2.0, 4 * N)
    G, f = predict(Phi, Gamma, c, N, X0=X0)
    assert G.shape == (3 * N, 4 * N) and f.shape == (3 * N,)
    X = X0.copy()
    y = []
    for j in range(N):
        X = Phi @ X + Gamma @ U[4 * j:4 * j + 4] + c
        y.append(X[:3])
    np.testing.assert_allclose(G @ U + f, np.concatenate(y), rtol=0, atol=1e-15)
    # Causality: u(k+j) does not act on y(k+1..k+j).
    for i in range(N):
        assert not np.any(G[3 * i:3 * i + 3, 4 * (i + 1):])


def test_min_norm_and_null_3x4_matches_qr(reference_model):
    rng = np.random.default_rng(7)
    for _ in range(50):
        r, a = 0.1 * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        y = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(-0.2, 0.2)])
        Jq = reference_model._fast_terms(y.tolist(), [0.0, 0.0, 0.0])[0]
        b = rng.uniform(-3.0, 3.0, 3)
        u, n = min_norm_and_null_3x4(Jq, tuple(b))
        u_qr, _ = min_norm_and_null(np.array(Jq).T, b)
        np.testing.assert_allclose(u, u_qr, rtol=0, atol=1e-13 * np.abs(u_qr).max())
        np.testing.assert_allclose(n, reference_model.null_space(y), rtol=0, atol=1e-14)


@pytest.mark.parametrize('variant', ['reference', 'gravity'])
@pytest.mark.parametrize('du, bound', [(0.0, 1e-12), (0.01, 1e-11)])
def test_drift_term_one_step_prediction_against_plant(reference_model, gravity_model, traj,
                                                      variant, du, bound):
    """
    With the exact model, X(k+1) = Phi X(k) + Gamma u(k) + c misses the plant by < 1e-12 m.

    The model is linearised at (X(k), u0) and the plant driven by u = u0 + du.
    With du = 0 what is left (~5e-13 m) are the second-order terms in the
    motion over one period; a torque change du adds the term (dB/dX) du dX
    the linearisation leaves out, ~4e-10 m per N m (0.01 N m: a large
    change from one period to the next along the trajectory).
    """
    model = reference_model if variant == 'reference' else gravity_model
    plant = Plant(model, dt=DT)
    worst, worst_no_drift = 0.0, 0.0
    for k in (300, 900, 1700, 2600):
        A_c, B_c, xdot, X0, u0 = _linearisation(model, traj, k)
        u = u0 + du * np.array([1.0, -0.5, 0.3, 0.8])
        d = xdot - A_c @ X0 - B_c @ u0
        Phi, Gamma, c = discretize_affine(A_c, B_c, d, DT)
        plant.reset(X0[:3], X0[3:])
        plant.step(u)
        pred = Phi @ X0 + Gamma @ u + c
        worst = max(worst, np.abs(pred[:3] - plant.pose).max())
        no_drift = Phi @ X0 + Gamma @ u
        worst_no_drift = max(worst_no_drift, np.abs(no_drift[:3] - plant.pose).max())
    assert worst < bound
    assert worst_no_drift > 1e-9          # the drift is what makes it exact


# ------------------------------------------------------- closed form and QP
@pytest.mark.parametrize('formulation', ['dense', 'null', 'sparse'])
@pytest.mark.parametrize('N, lam', [(5, 1e-10), (10, 1e-10), (10, 1e-7), (30, 1e-10)])
def test_closed_form_equals_qp_when_constraints_inactive(reference_model, traj, formulation,
                                                         N, lam):
    cf = make_controller('gpc', reference_model, DT, horizon=N, lambda_=lam,
                         solver='closed_form')
    qp = make_controller('gpc', reference_model, DT, horizon=N, lambda_=lam, solver='qp')
    qp.qp_formulation = formulation
    rng = np.random.default_rng(N)
    worst = 0.0
    for i, k in enumerate(range(600, 640)):
        X = _ref_state(traj, k, rng.normal(0, 2e-6, 3), rng.normal(0, 1e-4, 3))
        ref = traj.window(k, N)
        if i == 0:
            cf.reset(X)
            qp.reset(X)
        u_cf = cf.step(X, ref)
        u_qp = qp.step(X, ref)
        qp.last_u = u_cf.copy()           # the same linearisation point next step
        assert cf.last_info['solver'] == 'closed_form' and not cf.last_info['saturated']
        assert qp.last_info['solver'] == 'qp' and qp.last_info['qp_status'] == 'solved'
        if i > 0:                         # warm-started from the shifted solution
            worst = max(worst, np.abs(u_cf - u_qp).max())
    assert qp.formulation == formulation
    assert worst < 1e-6


@pytest.mark.parametrize('N, lam', [(3, 1e-10), (10, 1e-10), (10, 1e-6), (25, 1e-10)])
def test_dual_closed_form_equals_equation_7(reference_model, traj, N, lam):
    """
    Check that the dual closed form equals equation (7).

    The closed form solved as (G G^T + lambda I) z = d, U = U_ref + G^T z (3N
    equations) equals (7) itself, (G^T G + lambda I) U = G^T (w - f) + lambda U_ref.
    """
    c = make_controller('gpc', reference_model, DT, horizon=N, lambda_=lam)
    A_c, B_c, xdot, X0, u0 = _linearisation(reference_model, traj)
    Phi, Gamma, cc = discretize_affine(A_c, B_c, xdot - B_c @ u0, DT)
    G, f = predict(Phi, Gamma, cc, N)
    rng = np.random.default_rng(N)
    res = rng.normal(0.0, 1e-6, 3 * N)
    U_ref = np.tile(u0, N) + rng.normal(0.0, 1e-3, 4 * N)
    U = c._closed_form(G, res, U_ref)
    P = G.T @ G + lam * np.eye(4 * N)
    U7 = np.linalg.solve(P, G.T @ res + lam * U_ref)
    # (7)'s own solve loses ~cond(P) eps |U| (cond ~1e3); D = U - U_ref is ~1e-3.
    np.testing.assert_allclose(U, U7, rtol=0, atol=1e-10 * np.abs(U7).max())
    np.testing.assert_allclose(P @ (U - U_ref), G.T @ (res - G @ U_ref), rtol=0,
                               atol=1e-9 * np.abs(G.T @ (res - G @ U_ref)).max())


@pytest.mark.parametrize('formulation', ['dense', 'null', 'sparse'])
def test_osqp_direct_calls_equal_public_api(reference_model, traj, formulation):
    """
    Check that the direct calls into OSQP equal its public API.

    _OSQP's calls into osqp's compiled solver give bit-identical torques to
    osqp's public update / warm_start / solve.
    """
    ctrls = []
    for direct in (True, False):
        c = make_controller('gpc', reference_model, DT, redundancy='anti_backlash',
                            preload=4.0, solver='qp')
        c.qp_formulation = formulation
        ctrls.append((c, direct))
    X = _ref_state(traj, 500)
    out = {True: [], False: []}
    for c, direct in ctrls:
        c.reset(X)
        for k in range(500, 530):
            Xk = _ref_state(traj, k, (2e-6, -1e-6, 1e-5))
            if k == 501 and not direct:
                assert c._qp.prob._s is not None     # osqp 1.x: the compiled object
                c._qp.prob._s = None                 # from now on the public methods
            out[direct].append(c.step(Xk, traj.window(k, 10)))
            assert c.last_info['qp_status'] == 'solved'
    np.testing.assert_array_equal(np.array(out[True]), np.array(out[False]))


def test_auto_uses_closed_form_when_feasible(reference_model, traj):
    c = make_controller('gpc', reference_model, DT)
    X = _ref_state(traj, 700)
    c.reset(X)
    c.step(X, traj.window(700, 10))
    assert c.last_info == {'saturated': False, 'preload_ok': True, 'solver': 'closed_form',
                           'qp_status': None, 'qp_iter': 0, 'prepared': False}


@pytest.mark.parametrize('formulation', ['dense', 'null', 'sparse'])
def test_qp_meets_active_constraints(reference_model, traj, formulation):
    """A large preload (anti_backlash) and a tight torque limit are both active."""
    model = reference_model.with_payload()
    model.torque_limit = np.full(4, 7.5)
    preload = 4.0
    c = make_controller('gpc', model, DT, redundancy='anti_backlash', preload=preload)
    c.qp_formulation = formulation
    free = make_controller('gpc', model, DT, solver='closed_form')
    k = 520                               # accelerating: the preload pushes drives to the limit
    X = _ref_state(traj, k, (3e-5, -2e-5, 1e-4))
    ref = traj.window(k, 10)
    c.reset(X)
    free.reset(X)
    u = c.step(X, ref)
    info = c.last_info
    assert info['solver'] == 'qp' and info['qp_status'] == 'solved'
    sig = c.resolver.signs
    assert np.all(sig * u >= preload - 1e-9) and info['preload_ok']
    assert np.all(np.abs(u) <= 7.5 + 1e-9)
    # The constraints are active: the unconstrained optimum violates them.
    u_free = free.step(X, ref)
    assert np.any(sig * u_free < preload) or np.any(np.abs(u_free) > 7.5)
    # The whole horizon of the QP solution holds them too.
    x = c._qp.prev[0]
    U = x if formulation in ('dense', 'null') else x[60:] + c._feedforward(*c._window(ref))
    lb, ub = c._bounds()
    assert np.all(U >= lb - 1e-6) and np.all(U <= ub + 1e-6)


@pytest.mark.parametrize('N', [3, 10, 18])
def test_null_space_qp_equals_dense_qp(reference_model, traj, N):
    """
    Check that the null-space QP equals the dense QP.

    The null-space form is the dense QP rotated: with active constraints (preload,
    torque limit) both give the same torques to OSQP's accuracy.
    """
    model = reference_model.with_payload()
    model.torque_limit = np.full(4, 7.5)
    out = {}
    for form in ('dense', 'null'):
        c = make_controller('gpc', model, DT, redundancy='anti_backlash', preload=4.0,
                            solver='qp', horizon=N)
        c.qp_formulation = form
        X = _ref_state(traj, 520, (3e-5, -2e-5, 1e-4))
        c.reset(X)
        us, its = [], []
        for k in range(520, 540):
            us.append(c.step(_ref_state(traj, k, (3e-5, -2e-5, 1e-4)), traj.window(k, N)))
            assert c.last_info['qp_status'] == 'solved'
            its.append(c.last_info['qp_iter'])
        assert c.formulation == form and type(c._qp).__name__ == (
            '_DenseQP' if form == 'dense' else '_NullSpaceQP')
        out[form] = np.array(us), np.array(its)
    np.testing.assert_allclose(out['null'][0], out['dense'][0], rtol=0, atol=1e-6)
    # OSQP's inf-norm termination and rho adaptation are not rotation-invariant:
    # with these many active bounds the null form takes up to ~25 % more (cheaper)
    # iterations (in the closed loop of the default trajectory: the same).
    assert np.mean(out['null'][1]) <= 1.3 * np.mean(out['dense'][1]) + 5.0


def test_null_basis_is_orthogonal_with_n_last():
    from redpar_ros.controllers.gpc import _null_basis
    rng = np.random.default_rng(2)
    for _ in range(50):
        n = rng.standard_normal(4)
        n /= np.linalg.norm(n)
        Q = _null_basis(n.tolist())
        np.testing.assert_allclose(Q @ Q.T, np.eye(4), rtol=0, atol=1e-15)
        np.testing.assert_array_equal(Q, Q.T)
        np.testing.assert_allclose(np.abs(Q[:, 3] @ n), 1.0, rtol=0, atol=1e-15)


def test_auto_formulation_by_horizon(reference_model):
    forms = {N: make_controller('gpc', reference_model, DT, horizon=N).formulation
             for N in (1, GPC.DENSE_MAX_N, GPC.DENSE_MAX_N + 1, GPC.NULL_MAX_N,
                       GPC.NULL_MAX_N + 1)}
    assert list(forms.values()) == ['dense', 'dense', 'null', 'null', 'sparse']


def test_closed_form_solver_clips_and_reports(reference_model, traj):
    c = make_controller('gpc', reference_model, DT, redundancy='anti_backlash', preload=4.0,
                        solver='closed_form')
    X = _ref_state(traj, 520, (3e-5, -2e-5, 1e-4))
    c.reset(X)
    u = c.step(X, traj.window(520, 10))
    assert c.last_info['solver'] == 'closed_form' and c.last_info['saturated']
    assert np.all(c.resolver.signs * u >= 4.0 - 1e-12)


def test_qp_failure_falls_back_to_clipped_closed_form(reference_model, traj):
    c = make_controller('gpc', reference_model, DT, redundancy='anti_backlash', preload=4.0,
                        solver='qp', max_iter=10, eps_abs=1e-12, eps_rel=0.0)
    X = _ref_state(traj, 520, (3e-5, -2e-5, 1e-4))
    c.reset(X)
    u = c.step(X, traj.window(520, 10))
    info = c.last_info
    assert info['qp_status'] not in ('solved', 'solved inaccurate')
    assert info['saturated'] and np.all(np.isfinite(u))
    assert np.all(c.resolver.signs * u >= 4.0 - 1e-12)


def test_lambda_zero_is_the_minimum_norm_limit(reference_model, traj):
    X = _ref_state(traj, 800, (1e-6, 0.0, 0.0))
    ref = traj.window(800, 10)
    u = {}
    for lam in (0.0, 1e-19):
        c = make_controller('gpc', reference_model, DT, lambda_=lam, solver='closed_form')
        c.reset(X)
        u[lam] = c.step(X, ref)
    assert np.all(np.isfinite(u[0.0]))
    # lambda = 1e-19 is well below the smallest relevant eigenvalue of G^T G
    # (~2e-16), and still well conditioned for Cholesky.
    np.testing.assert_allclose(u[0.0], u[1e-19], rtol=0, atol=1e-3)


def test_reset_seeds_last_u_and_clears_warm_start(reference_model, traj):
    c = make_controller('gpc', reference_model, DT, solver='qp')
    X = _ref_state(traj, 700)
    c.reset(X)
    c.step(X, traj.window(700, 10))
    assert c._qp.prev is not None
    u_prev = np.array([0.1, -0.2, 0.3, -0.4])
    c.reset(X, u_prev=u_prev)
    assert c._qp.prev is None
    np.testing.assert_array_equal(c.last_u, u_prev)
    assert c.last_u is not u_prev


def test_short_window_is_held(reference_model, traj):
    """A window with fewer than N + 1 rows at the end of the trajectory holds its pose."""
    c = make_controller('gpc', reference_model, DT, horizon=10)
    k = traj.n_samples - 1
    X = _ref_state(traj, k)
    c.reset(X)
    u = c.step(X, traj.window(k, 3))
    assert np.all(np.isfinite(u)) and np.abs(u).max() < 1e-3


def test_short_preview_is_extrapolated(reference_model, traj):
    """
    Check that a short preview is extrapolated.

    Mid-trajectory, a preview of 5 samples for N = 10 is extended at constant
    acceleration: the torque stays close to the one with the full preview.
    """
    k = 1200
    X = _ref_state(traj, k, (1e-7, 0.0, 0.0))
    u = {}
    for n in (10, 5):
        c = make_controller('gpc', reference_model, DT, horizon=10)
        c.reset(X)
        u[n] = c.step(X, traj.window(k, n))
    np.testing.assert_allclose(u[5], u[10], rtol=0, atol=1e-2 * np.abs(u[10]).max())


@pytest.mark.parametrize('formulation', ['dense', 'null', 'sparse'])
def test_null_penalty_keeps_the_unconstrained_optimum(reference_model, traj, formulation):
    """G (I x n) = 0: a smaller weight on the null-space part changes only the QP."""
    cf = make_controller('gpc', reference_model, DT, solver='closed_form')
    qp = make_controller('gpc', reference_model, DT, solver='qp', null_penalty=1e-3)
    qp.qp_formulation = formulation
    X = _ref_state(traj, 640, (2e-6, -1e-6, 3e-6))
    cf.reset(X)
    qp.reset(X)
    for k in range(640, 650):
        ref = traj.window(k, 10)
        u_cf = cf.step(X, ref)
        u_qp = qp.step(X, ref)
        qp.last_u = u_cf.copy()
        X = _ref_state(traj, k + 1, (2e-6, -1e-6, 3e-6))
    assert qp.last_info['qp_status'] == 'solved'
    # The part that moves the robot agrees to OSQP's accuracy; along the null
    # vector the curvature is only 1e-3 lambda, so the tolerance is ~1e3 looser.
    n = reference_model.null_space(X[:3])
    d = u_qp - u_cf
    np.testing.assert_allclose(d - (d @ n) * n, 0.0, rtol=0, atol=1e-6)
    assert abs(d @ n) < 1e-4


def test_preload_margin_spares_the_qp(reference_model, traj):
    """
    U_ref with preload + margin: the closed form meets the preload by itself.

    On the reference states along the trajectory (u(k-1) seeded with the
    feedforward, as in the closed loop), without the margin the closed form
    leaves the preload at most samples (U_ref sits on it), with 1e-3 N m never.
    """
    used = {0.0: 0, 1e-3: 0}
    for k in range(100, 3300, 200):
        X = _ref_state(traj, k)
        ref = traj.window(k, 10)
        for margin in used:
            c = make_controller('gpc', reference_model, DT, redundancy='anti_backlash',
                                preload_margin=margin)
            c.reset(X)
            u_prev = c._feedforward(*c._window(ref))[:4]
            c.reset(X, u_prev=u_prev)
            u = c.step(X, ref)
            used[margin] += c.last_info['solver'] == 'qp'
            assert np.all(c.resolver.signs * u >= 1.0 - 1e-9)
    assert used[0.0] >= 8 and used[1e-3] == 0, used


# ------------------------------------------------------------- closed loop
def _check_accuracy(m, rms, peak):
    assert m['rms_position_error_m'] <= rms, m['rms_position_error_m']
    assert m['max_position_error_m'] <= peak, m['max_position_error_m']
    assert m['saturated_steps'] == 0


def test_closed_loop_exact_model_min_energy():
    r = run(SimConfig(strategy='gpc', redundancy='min_energy'))
    _check_accuracy(r.metrics, 1e-6, 5e-6)


def test_closed_loop_exact_model_anti_backlash():
    preload = 1.0
    r = run(SimConfig(strategy='gpc', redundancy='anti_backlash', preload=preload))
    m = r.metrics
    _check_accuracy(m, 1e-6, 5e-6)
    assert m['torque_sign_changes'] == [0, 0, 0, 0]
    assert min(m['min_abs_torque_nm']) >= preload - 1e-6


@pytest.mark.parametrize('redundancy, params, rms', [
    ('min_energy', {}, 2e-6),
    ('anti_backlash', {}, 2e-6),
    ('anti_backlash', {'null_penalty': 1e-3}, 0.2e-6),
])
def test_closed_loop_noise(redundancy, params, rms):
    r = run(SimConfig(strategy='gpc', redundancy=redundancy, noise=1e-7, params=params))
    assert r.metrics['rms_position_error_m'] <= rms, r.metrics['rms_position_error_m']
    assert np.all(np.isfinite(r.command))
    if redundancy == 'anti_backlash':
        assert r.metrics['torque_sign_changes'] == [0, 0, 0, 0]


# ------------------------------------------------------------ real-time split (prepare)
def test_free_response_is_the_powers_of_phi(reference_model, traj):
    A_c, B_c, xdot, X0, u0 = _linearisation(reference_model, traj)
    Phi, _ = discretize(A_c, B_c, DT)
    N = 7
    H = _Predictor(N).free_response(Phi)
    ref = np.vstack([np.linalg.matrix_power(Phi, j)[:3] for j in range(1, N + 1)])
    np.testing.assert_allclose(H, ref, rtol=1e-13, atol=1e-15)


def _prepared_pair(model, traj, k, z0, redundancy='min_energy'):
    """Return u of a step prepared at sample k+1 and of the full step, both at X_hat + z0."""
    w0, w1 = traj.window(k, 10), traj.window(k + 1, 10)
    X = _ref_state(traj, k)
    a = make_controller('gpc', model, DT, redundancy=redundancy)
    b = make_controller('gpc', model, DT, redundancy=redundancy)
    for c in (a, b):
        c.reset(X, model.inverse_dynamics(w0.y[0], w0.ydot[0], w0.yddot[0]))
        c.step(X, w0)
    assert a.prepare(w1)
    X1 = a._prep.X + z0                       # the measured state: prediction + deviation
    ua = a.step(X1, w1)
    ub = b.step(X1, w1)
    return ua, ub, a.last_info, b.last_info


def test_prepared_step_differs_from_the_full_step_at_second_order(reference_model, traj):
    """
    The prepared step linearises at the prediction, the full one at the measured state.

    Both are the same closed form (7) of the same linear model to first order in
    the deviation z0: the difference must shrink 100-fold for a 10-fold smaller z0.
    """
    v = np.array([1.0, -0.7, 3.0, 40.0, -25.0, 90.0])   # [m, m, rad, m/s, m/s, rad/s]
    diffs = []
    for s in (1e-5, 1e-6):
        ua, ub, ia, ib = _prepared_pair(reference_model, traj, 900, s * v)
        assert ia['prepared'] and not ib['prepared']
        diffs.append(np.abs(ua - ub).max())
    assert diffs[0] > 1e-9                                # z0 = 1e-5: a visible difference
    assert 50 < diffs[0] / diffs[1] < 200, diffs          # second order


def test_prepared_step_equals_the_full_step_when_the_deviation_is_zero(reference_model, traj):
    ua, ub, ia, ib = _prepared_pair(reference_model, traj, 1500, np.zeros(6), 'anti_backlash')
    assert ia['prepared']
    np.testing.assert_allclose(ua, ub, rtol=0, atol=1e-9)


@pytest.mark.parametrize('config, prepared', [
    ({}, 0.99), ({'noise': 1e-7}, 0.98), ({'redundancy': 'anti_backlash'}, 0.95),
    ({'mismatch': 0.2}, 0.99),
    # the noise pushes drives onto the preload: the QP (the full step) at most steps
    ({'redundancy': 'anti_backlash', 'noise': 1e-7, 'params': {'null_penalty': 1e-3}}, 0.05),
], ids=['exact', 'noise', 'anti_backlash', 'mismatch', 'anti_noise_rho'])
def test_prepared_closed_loop_equals_the_full_steps(config, prepared):
    """
    The offline loop split as the real-time node splits it tracks as the full steps do.

    ``prepared``: the least share of the steps that take the prepared path.
    """
    full = run(SimConfig(strategy='gpc', **config))
    split = run(SimConfig(strategy='gpc', prepare=True, **config))
    n = len(split.t)
    assert split.metrics['prepared_steps'] >= prepared * n, split.metrics['prepared_steps']
    assert full.metrics['prepared_steps'] == 0
    np.testing.assert_allclose(split.command, full.command, rtol=0, atol=1e-4)   # [N m]
    np.testing.assert_allclose(split.pose, full.pose, rtol=0, atol=1e-9)         # [m]
    assert split.metrics['rms_position_error_m'] == pytest.approx(
        full.metrics['rms_position_error_m'], rel=1e-3, abs=1e-10)
    assert np.isfinite(split.command).all()


def test_prepared_step_is_dropped_when_it_does_not_apply(reference_model, traj):
    """Each reason to leave the prepared path gives exactly the full step."""
    w0, w1 = traj.window(900, 10), traj.window(901, 10)
    X = _ref_state(traj, 900)
    X1 = X.copy()
    X1[:3] += X[3:] * DT

    def pair(**params):
        a = make_controller('gpc', reference_model, DT, **params)
        b = make_controller('gpc', reference_model, DT, **params)
        for c in (a, b):
            c.reset(X)
            c.step(X, w0)
        return a, b

    def other_torque(c):
        c.applied(c.last_u + 1e-3)

    # (what happens to both controllers after the preparation, window, state)
    cases = {
        'another window object': (None, traj.window(901, 10), X1),
        'another torque applied': (other_torque, w1, X1),
        'deviation too large': (None, w1, 'far'),
        'after reset': (lambda c: c.reset(X1), w1, X1),
    }
    for name, (event, window, state) in cases.items():
        a, b = pair()
        assert a.prepare(w1), name
        if isinstance(state, str):
            state = a._prep.X + np.array([2e-4, 0, 0, 0, 0, 0])
        if event is not None:
            event(a)
            event(b)
        ua, ub = a.step(state, window), b.step(state, window)
        assert not a.last_info['prepared'], name
        np.testing.assert_array_equal(ua, ub, err_msg=name)
    # the QP solver and lambda = 0 prepare nothing
    for params in ({'solver': 'qp'}, {'lambda_': 0.0}):
        a, _ = pair(**params)
        assert not a.prepare(w1), params
    # a non-finite state still fails as the full step does
    a, _ = pair()
    assert a.prepare(w1)
    with pytest.raises(Exception, match='finite'):
        a.step(np.full(6, np.nan), w1)


def test_prepared_step_leaves_active_constraints_to_the_qp(reference_model, traj):
    """A preload the prepared closed form would violate: the full step and its QP."""
    k = 900
    w0, w1 = traj.window(k, 10), traj.window(k + 1, 10)
    X = _ref_state(traj, k)
    params = {'redundancy': 'anti_backlash', 'preload': 1.0, 'preload_margin': 0.0}
    a = make_controller('gpc', reference_model, DT, **params)
    b = make_controller('gpc', reference_model, DT, **params)
    for c in (a, b):
        c.reset(X)
        c.step(X, w0)
    assert a.prepare(w1)
    X1 = a._prep.X + np.array([3e-5, -3e-5, 1e-4, 0.0, 0.0, 0.0])  # pulls a drive below
    ua, ub = a.step(X1, w1), b.step(X1, w1)
    assert b.last_info['solver'] == 'qp'
    assert not a.last_info['prepared'] and a.last_info['solver'] == 'qp'
    np.testing.assert_array_equal(ua, ub)


def test_a_sigint_during_the_qp_reaches_the_program():
    """
    Check that a SIGINT during the QP reaches the program.

    OSQP swallows a SIGINT that arrives while it solves (its own listener); _OSQP passes
    it on, so that a node's signal handler still stops the node.
    """
    import os
    import signal
    import threading

    from redpar_ros.controllers.gpc import _OSQP, OSQP_SETTINGS
    import scipy.sparse as sp
    rng = np.random.default_rng(0)
    n = 1500                                   # a QP that takes long enough to interrupt
    M = sp.random(n, n, density=0.01, random_state=1)
    P = sp.triu(M @ M.T + sp.eye(n) * 1e-3, format='csc')
    A = sp.vstack([sp.eye(n), sp.random(n, n, density=0.01, random_state=2)], format='csc')
    lo, hi = -np.ones(2 * n), np.ones(2 * n)
    settings = dict(OSQP_SETTINGS, eps_abs=1e-14, eps_rel=1e-14, max_iter=10**7,
                    check_termination=1)
    qp = _OSQP(P, rng.standard_normal(n) * 100, A, lo, hi, settings)
    got = []
    old = signal.signal(signal.SIGINT, lambda *_: got.append('SIGINT'))
    timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
    try:
        timer.start()
        t0 = time.monotonic()
        _, _, status, _ = qp.solve()
        elapsed = time.monotonic() - t0
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, old)
    if status != 'interrupted':
        pytest.skip(f'the QP ended before the signal ({status} after {elapsed:.2f} s)')
    assert got == ['SIGINT']


def test_feedforward_cache_equals_a_full_computation(reference_model, traj):
    """
    Check that the feedforward cache equals a full computation.

    U_ref from the cache (windows moved by 0-3 samples, short previews, a re-sampled
    end that differs) is bit for bit what a controller without cache computes.
    """
    cached = make_controller('gpc', reference_model, DT)
    windows = []
    for k in (900, 901, 903, 903, 904, 907, 908):
        windows.append(traj.window(k, 10))
    short = traj.window(909, 10)
    windows.append(type(short)(short.t[:9], short.y[:9], short.ydot[:9], short.yddot[:9]))
    w = traj.window(910, 10)                      # its 9th row re-sampled otherwise
    ydd = w.yddot.copy()
    ydd[8:] += 1e-3
    windows.append(type(w)(w.t, w.y, w.ydot, ydd))
    windows.append(traj.window(911, 10))
    calls = []
    real_tau = cached._tau
    cached._tau = lambda *a: calls.append(1) or real_tau(*a)
    for i, win in enumerate(windows):
        fresh = make_controller('gpc', reference_model, DT)
        n = len(calls)
        got = cached._feedforward(*cached._window(win)[:3], cached._window(win)[3])
        want = fresh._feedforward(*fresh._window(win)[:3], fresh._window(win)[3])
        np.testing.assert_array_equal(got, want, err_msg=f'window {i}')
        if i:
            print(f'window {i}: {len(calls) - n} new samples')
    assert len(calls) < 11 + 3 * (len(windows) - 1)   # far fewer than 11 a window


def test_qp_time_limit_bounds_the_real_time_qp_only(reference_model, traj):
    """
    Check that qp_time_limit bounds the real-time QP only.

    Real time: a QP that reaches ``qp_time_limit`` gives the clipped closed form (the
    torques a ``solver: closed_form`` controller gives), reported, within the limits,
    and its iterate warm-starts the next QP. Offline the limit is not applied: the
    same step solves the QP.
    """
    w = traj.window(900, 10)
    X = _ref_state(traj, 900, dy=(5e-3, -5e-3, 0.0))    # far off: the limits are active

    def gpc(**params):
        c = make_controller('gpc', reference_model, DT, **params)
        c.reset(X)
        return c
    rt = gpc(qp_time_limit=1e-9)
    rt.realtime = True
    u = rt.step(X, w)
    assert rt.last_info['solver'] == 'qp', rt.last_info
    assert rt.last_info['qp_status'] == 'run time limit reached', rt.last_info
    assert rt.last_info['saturated'] and np.isfinite(u).all()
    assert (np.abs(u) <= reference_model.torque_limit).all()
    np.testing.assert_array_equal(u, gpc(solver='closed_form').step(X, w))
    assert rt._qp.prev is not None                       # the next QP starts from it

    offline = gpc(qp_time_limit=1e-9)                    # realtime False (the default)
    offline.step(X, w)
    assert offline.last_info['qp_status'] == 'solved', offline.last_info
    assert offline._settings['time_limit'] == 1e10
    none = gpc(qp_time_limit=0.0)                        # 0: no limit, also in real time
    none.realtime = True
    none.step(X, w)
    assert none.last_info['qp_status'] == 'solved' and none._settings['time_limit'] == 1e10


def test_control_loop_passes_real_time_to_its_controllers(reference_model):
    from redpar_ros.loop import ControlLoop
    loop = ControlLoop(reference_model, DT, 'gpc')
    assert not loop.realtime and not loop.ctrl.realtime
    loop.realtime = True
    assert loop.ctrl.realtime and loop.ctrl._settings['time_limit'] == pytest.approx(2.5e-4)
    assert loop.controller('idc').realtime                 # built later: real time too
    loop.realtime = False
    assert not loop.ctrl.realtime and loop.ctrl._settings['time_limit'] == 1e10
