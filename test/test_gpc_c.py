"""
Tests of GPC's C linear algebra (``redpar_ros._gpc``) against numpy and independent references.

Unlike the model's C twin (test_dynamics_c.py, bit for bit), these functions
agree with the numpy path to round-off only: numpy's products go through BLAS,
which sums in its own order. So each is compared with the numpy path at a
relative tolerance of a few units of round-off times the problem's size, and
with a reference that shares no code with either: ``scipy.linalg.expm`` for the
discretisation, the prediction simulated period by period, LAPACK's ``dposv``
and ``numpy.linalg.solve`` for the closed form.
"""

import numpy as np
import pytest
from redpar_ros.controllers import gpc as gpc_module
from redpar_ros.controllers import make_controller
from redpar_ros.controllers.gpc import _discretize_taylor, _Predictor, taylor_order
from redpar_ros.model import PURE_PYTHON_ENV, RobotModel
from redpar_ros.sim import run, SimConfig
from redpar_ros.trajectory import Trajectory
import scipy.linalg
from scipy.linalg.lapack import dposv

_gpc = gpc_module._gpc
needs_c = pytest.mark.skipif(_gpc is None,
                             reason='redpar_ros._gpc is not built (no C compiler)')
pytestmark = needs_c

DT = 0.001
SEED = 20261217


def _y(rng, n, w, theta):
    """Return a random Y = [A dt, E dt] (n, w) whose A dt has the 1-norm theta."""
    Y = rng.standard_normal((n, w))
    Y[:, :n] *= theta / np.abs(Y[:, :n]).sum(axis=0).max()
    return Y


@pytest.mark.parametrize('n, w', [(6, 11), (3, 5), (8, 8), (1, 3)])
def test_taylor_equals_numpy_and_expm(n, w):
    """Check [Phi, Psi E] against the numpy Paterson-Stockmeyer and against expm."""
    rng = np.random.default_rng(SEED + n)
    for theta in (1e-4, 0.005, 0.03, 0.2, 0.5):
        Y = _y(rng, n, w, theta)
        p = taylor_order(theta)
        out = np.full((n, w), np.nan)
        assert _gpc.taylor(Y, p, out) is None
        Phi, PsiE = _discretize_taylor(Y, n, p)
        np.testing.assert_allclose(out, np.hstack([Phi, PsiE]), rtol=0,
                                   atol=1e-15 * np.abs(out).max())
        aug = np.zeros((w, w))
        aug[:n] = Y
        ex = scipy.linalg.expm(aug)[:n]
        np.testing.assert_allclose(out, ex, rtol=0, atol=4e-15 * np.abs(ex).max())


def test_taylor_takes_strided_input():
    """Check that a view of another array (any strides) gives what a copy gives."""
    rng = np.random.default_rng(SEED)
    big = _y(rng, 6, 22, 0.02)
    view = big[:, ::2]
    a, b = np.empty((6, 11)), np.empty((6, 11))
    _gpc.taylor(view, 6, a)
    _gpc.taylor(np.ascontiguousarray(view), 6, b)
    np.testing.assert_array_equal(a, b)


def _blocks(rng, N=10, n=6, m=4):
    Y = _y(rng, n, n + m + 1, 0.02)
    out = np.empty_like(Y)
    _gpc.taylor(Y, taylor_order(0.02), out)
    return out[:, :n], out[:, n:]


@pytest.mark.parametrize('N', [1, 2, 10, 23])
def test_predict_equals_numpy_and_the_stepwise_simulation(N):
    """Check G, f and H against _Predictor's numpy and against z(j+1) = Phi z + Gamma u + c."""
    rng = np.random.default_rng(SEED + N)
    Phi, W = _blocks(rng, N)
    G, f, H = np.full((3 * N, 4 * N), np.nan), np.full(3 * N, np.nan), np.full((3 * N, 6), np.nan)
    _gpc.predict(Phi, W, G, f, H)
    ref = _Predictor(N)
    G0, f0 = ref.from_block(Phi, W)
    H0 = ref.free_response(Phi)
    for got, want in ((G, G0), (f, f0), (H, H0)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 * np.abs(want).max())
    U = rng.uniform(-2.0, 2.0, 4 * N)
    z0 = rng.standard_normal(6) * 1e-4
    z, y = z0.copy(), []
    for j in range(N):
        z = Phi @ z + W[:, :4] @ U[4 * j:4 * j + 4] + W[:, 4]
        y.append(z[:3])
    y = np.concatenate(y)
    np.testing.assert_allclose(G @ U + f + H @ z0, y, rtol=0, atol=1e-13 * np.abs(y).max())
    for i in range(N):                              # causality: exact zeros above the blocks
        assert not np.any(G[3 * i:3 * i + 3, 4 * (i + 1):])
    G2, f2 = np.empty_like(G), np.empty_like(f)
    _gpc.predict(Phi, W, G2, f2)                    # without H: the same G and f
    np.testing.assert_array_equal(G2, G)
    np.testing.assert_array_equal(f2, f)


@pytest.mark.parametrize('N, lam', [(1, 1e-10), (10, 1e-10), (10, 1e-6), (25, 1e-10)])
def test_dual_equals_dposv_and_solve(N, lam):
    """Check Z = (G G^T + lam I)^-1 R and G^T Z against LAPACK's dposv and numpy's solve."""
    rng = np.random.default_rng(SEED + N)
    Phi, W = _blocks(rng, N)
    G, f = np.empty((3 * N, 4 * N)), np.empty(3 * N)
    _gpc.predict(Phi, W, G, f)
    R = rng.standard_normal((3 * N, 7)) * 1e-6
    K = G @ G.T + lam * np.eye(3 * N)
    _, Z_lapack, info = dposv(K, R)
    assert info == 0
    Z_solve = np.linalg.solve(K, R)
    Z, GZ = R.copy(), np.full((4 * N, 7), np.nan)
    assert _gpc.dual(G, lam, Z, GZ) == 0
    scale = np.abs(Z_solve).max()
    cond = np.linalg.cond(K)
    tol = 1e-15 * cond * scale * 3 * N
    np.testing.assert_allclose(Z, Z_lapack, rtol=0, atol=tol)
    np.testing.assert_allclose(Z, Z_solve, rtol=0, atol=tol)
    np.testing.assert_allclose(GZ, G.T @ Z_solve, rtol=0,
                               atol=tol * np.abs(G).max() * 3 * N)
    # One right-hand side as a vector: the same as its column.
    z, gz = R[:, 0].copy(), np.empty(4 * N)
    assert _gpc.dual(G, lam, z, gz) == 0
    np.testing.assert_allclose(z, Z[:, 0], rtol=0, atol=tol)
    np.testing.assert_allclose(gz, GZ[:, 0], rtol=0, atol=tol * np.abs(G).max() * 3 * N)


def test_dual_reports_an_indefinite_matrix_and_leaves_its_outputs():
    """Check dposv's pivot number, and R and GZ untouched, when K is not positive definite."""
    rng = np.random.default_rng(SEED)
    G = rng.standard_normal((6, 8))
    G[3] = 0.0                                  # K's 4th pivot is lam = 0
    R, GZ = rng.standard_normal((6, 2)), np.full((8, 2), 7.0)
    before = R.copy()
    assert _gpc.dual(G, 0.0, R, GZ) == 4
    np.testing.assert_array_equal(R, before)
    assert (GZ == 7.0).all()
    G[0, 0] = np.nan                           # not finite: the first pivot fails
    assert _gpc.dual(G, 1e-3, R, GZ) == 1
    np.testing.assert_array_equal(R, before)


@pytest.mark.parametrize('call, match', [
    (lambda: _gpc.taylor(np.zeros((6, 11), np.float32), 5, np.empty((6, 11))), 'float64'),
    (lambda: _gpc.taylor(np.zeros((6, 11)), 5, np.empty((6, 10))), '6 x 11'),
    (lambda: _gpc.taylor(np.zeros((6, 11)), -1, np.empty((6, 11))), 'order p'),
    (lambda: _gpc.taylor(np.zeros((6, 11)), 41, np.empty((6, 11))), 'order p'),
    (lambda: _gpc.taylor(np.zeros((6, 5)), 5, np.empty((6, 5))), 'n <= w'),
    (lambda: _gpc.taylor(np.zeros(6), 5, np.empty(6)), '2-dimensional'),
    (lambda: _gpc.taylor(np.zeros((6, 11)), 5, np.empty((11, 6)).T), 'C-contiguous'),
    (lambda: _gpc.predict(np.eye(6), np.zeros((6, 5)), np.empty((30, 39)), np.empty(30)),
     'G must be'),
    (lambda: _gpc.predict(np.eye(6), np.zeros((6, 5)), np.empty((30, 40)), np.empty(29)),
     'f must be'),
    (lambda: _gpc.predict(np.eye(6), np.zeros((5, 5)), np.empty((30, 40)), np.empty(30)),
     'W must be'),
    (lambda: _gpc.predict(np.eye(6), np.zeros((6, 5)), np.empty((30, 40)), np.empty(30),
                          np.empty((30, 5))), 'H must be'),
    (lambda: _gpc.dual(np.eye(3), -1.0, np.zeros(3), np.zeros(3)), 'lam'),
    (lambda: _gpc.dual(np.eye(3), float('nan'), np.zeros(3), np.zeros(3)), 'lam'),
    (lambda: _gpc.dual(np.eye(3), 1.0, np.zeros(4), np.zeros(3)), 'R must be'),
    (lambda: _gpc.dual(np.eye(3), 1.0, np.zeros((3, 2)), np.zeros(3)), 'GZ must be'),
    (lambda: _gpc.dual(np.eye(3), 1.0, np.zeros((3, 1)), np.zeros(3)), 'both'),
])
def test_bad_arguments_are_refused(call, match):
    """Check that a wrong type, shape or layout raises a clear error."""
    with pytest.raises((TypeError, ValueError), match=match):
        call()


def test_a_read_only_output_is_refused_and_left():
    """Check that an output that cannot be written is refused, unchanged."""
    out = np.zeros((6, 11))
    out.setflags(write=False)
    with pytest.raises((TypeError, ValueError, BufferError)):
        _gpc.taylor(np.zeros((6, 11)), 5, out)
    assert (out == 0.0).all()


@pytest.fixture
def pair(monkeypatch):
    """Make GPC controllers with and without the C linear algebra: (c, numpy)."""
    model = RobotModel.default()

    def make(**params):
        c = make_controller('gpc', model, DT, **params)
        with monkeypatch.context() as mp:
            mp.setattr(gpc_module, '_gpc', None)
            ref = make_controller('gpc', model, DT, **params)
        assert c._c is not None and ref._c is None
        return c, ref
    return make


@pytest.mark.parametrize('redundancy', ['min_energy', 'anti_backlash'])
def test_step_and_prepare_agree_with_the_numpy_path(pair, redundancy):
    """Check the torques of full, prepared and QP steps with and without C: within 1e-9 N m."""
    traj = Trajectory.default(dt=DT)
    c, ref = pair(redundancy=redundancy)
    rng = np.random.default_rng(SEED)
    kinds = set()
    for k in range(600, 3000, 97):
        w0, w1 = traj.window(k, 10), traj.window(k + 1, 10)
        X = np.concatenate([w0.y[0], w0.ydot[0]])
        X[:3] += rng.normal(0.0, 2e-4 if k % 3 == 0 else 1e-8, 3)   # some far: the QP
        for ctl in (c, ref):
            ctl.reset(X)
        u_c, u_r = c.step(X, w0), ref.step(X, w0)
        np.testing.assert_allclose(u_c, u_r, rtol=0, atol=1e-9)
        assert c.last_info['solver'] == ref.last_info['solver']
        kinds.add(c.last_info['solver'])
        assert c.prepare(w1) == ref.prepare(w1)
        if c._prep is not None:
            X1 = c._prep.X + rng.normal(0.0, 1e-8, 6)
            u_c, u_r = c.step(X1, w1), ref.step(X1, w1)
            np.testing.assert_allclose(u_c, u_r, rtol=0, atol=1e-9)
            assert c.last_info['prepared'] == ref.last_info['prepared']
            kinds.add('prepared' if c.last_info['prepared'] else 'full')
    assert {'closed_form', 'prepared'} <= kinds, kinds


def test_the_closed_loop_agrees_with_the_numpy_path(monkeypatch):
    """Check an offline GPC run with and without the C linear algebra: the same to 1e-9."""
    traj = Trajectory.default(dt=DT)
    config = SimConfig(strategy='gpc', redundancy='anti_backlash', noise=1e-7)
    out = []
    for c in (_gpc, None):
        monkeypatch.setattr(gpc_module, '_gpc', c)
        res = run(config, model=RobotModel.default(), trajectory=traj)
        out.append(res)
    a, b = out[0].metrics, out[1].metrics
    assert a['rms_position_error_m'] == pytest.approx(b['rms_position_error_m'], rel=1e-9)
    assert a['max_position_error_m'] == pytest.approx(b['max_position_error_m'], rel=1e-9)
    assert a['torque_effort'] == pytest.approx(b['torque_effort'], rel=1e-9)
    assert 0.0 < a['rms_position_error_m'] < 5e-6              # 1e-7 m of noise


def test_pure_python_runs_the_numpy_path(monkeypatch):
    """Check that REDPAR_PURE_PYTHON=1 leaves GPC's linear algebra to numpy, with the model's."""
    monkeypatch.setenv(PURE_PYTHON_ENV, '1')
    c = make_controller('gpc', RobotModel.default(), DT)
    assert c._c is None and c._predict.c is None


@pytest.mark.parametrize('redundancy', ['min_energy', 'anti_backlash'])
def test_the_prepared_step_in_c_equals_numpy(redundancy):
    """
    Check GPC's prepared step in C against its numpy path, state by state.

    The same verdict (taken, or left for the full step: a deviation past
    ``PREPARED_MAX_DEVIATION``, a NaN, a bound the closed form would leave) and
    the same torques to 1e-12 N m.
    """
    traj = Trajectory.default(dt=DT)
    c = make_controller('gpc', RobotModel.default(), DT, redundancy=redundancy)
    dp, dv = c.PREPARED_MAX_DEVIATION
    rng = np.random.default_rng(SEED)
    verdicts = []
    for k in range(700, 3000, 211):
        w0, w1 = traj.window(k, 10), traj.window(k + 1, 10)
        X = np.concatenate([w0.y[0], w0.ydot[0]])
        c.reset(X)
        c.step(X, w0)
        assert c.prepare(w1)
        p, u_before = c._prep, c.last_u.copy()
        offsets = [np.zeros(6), rng.normal(0.0, 1e-7, 6),
                   np.r_[0.0, dp * 0.999, 0.0, 0.0, 0.0, 0.0],
                   np.r_[0.0, 0.0, dp * 1.001, 0.0, 0.0, 0.0],
                   np.r_[0.0, 0.0, 0.0, 0.0, -dv * 1.001, 0.0],
                   np.r_[np.nan, 0.0, 0.0, 0.0, 0.0, 0.0],
                   np.r_[3e-5, -3e-5, 0.0, 0.0, 0.0, 0.0]]      # far: large torques
        for dz in offsets:
            got = []
            for lib in (_gpc, None):
                c._c, c.last_u = lib, u_before.copy()
                u = c._prepared_step(p, p.X + dz)
                got.append(None if u is None else (u.copy(), c.last_info['saturated'],
                                                   c._lin[0] + p.Phi @ np.asarray(c._lin[3])))
            c._c = _gpc
            assert (got[0] is None) == (got[1] is None), dz
            verdicts.append(got[0] is not None)
            if got[0] is not None:
                np.testing.assert_allclose(got[0][0], got[1][0], rtol=0, atol=1e-12)
                assert got[0][1] == got[1][1]
                np.testing.assert_allclose(got[0][2], got[1][2], rtol=0, atol=1e-15)
    assert any(verdicts) and not all(verdicts)


def test_prepared_refuses_bad_arguments():
    """Check the shapes prepared() takes: a wrong one raises, nothing computed."""
    z, U, M = np.zeros(6), np.zeros(8), np.zeros((8, 6))
    lim = np.ones(4)
    with pytest.raises(ValueError, match='M must be'):
        _gpc.prepared(z, z, 1.0, 1.0, U, np.zeros((8, 5)), U, U, U, U, lim)
    with pytest.raises(ValueError, match='X must be'):
        _gpc.prepared(np.zeros(5), z, 1.0, 1.0, U, M, U, U, U, U, lim)
    with pytest.raises(ValueError, match='lim must'):
        _gpc.prepared(z, z, 1.0, 1.0, U, M, U, U, U, U, np.ones(9))
    with pytest.raises(TypeError):
        _gpc.prepared(z, z, 1.0, 1.0, U, M, U, U, U, U)
    u, sat, z0 = _gpc.prepared(z, z, 1.0, 1.0, U + 0.5, M, U - 1, U + 1, U, U + 1, lim)
    assert u == [0.5] * 4 and sat is False and z0 == [0.0] * 6


def test_the_extension_is_built_where_a_compiler_is():
    """Check that GPC runs its C linear algebra on an accelerated model (setup.py: optional)."""
    c = make_controller('gpc', RobotModel.default(), DT)
    assert c.model.accelerated and c._c is _gpc and c._predict.c is _gpc
