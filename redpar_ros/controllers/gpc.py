"""
Generalized predictive control (GPC), the paper's eq. (3)-(7), with constraints by QP.

See :class:`GPC` for the control law. The module also holds the pieces it is
built from, public so that the tests can check them one by one:
:func:`taylor_order` and :func:`discretize` / :func:`discretize_affine` (the
exact discretisation, eq. (3)), :func:`predict` (eq. (4)-(5)) and
:func:`min_norm_and_null_3x4` (the feedforward's minimum-norm torque and null
vector).

QP formulation and step times
-----------------------------
Three formulations of the same QP are implemented; ``GPC.qp_formulation =
"auto"`` (the default) takes the dense one for N <= ``GPC.DENSE_MAX_N`` = 12,
the null-space one for N <= ``GPC.NULL_MAX_N`` = 30 and the sparse one beyond.

* dense (condensed): the 4N inputs are the variables; ``P = (G^T G + lambda
  I)/s`` is dense (its upper triangle, 8N^2 + 2N entries, updated in place
  every step with q), the constraint matrix is the constant identity (a box).
  OSQP's KKT matrix holds the dense 4N x 4N block: its factorisation grows
  like N^3.
* null (condensed, rotated): each input u(k+j) in the coordinates of an
  orthogonal Q whose last column is the null vector n of the drives. Since
  G (I x n) = 0 the dense block shrinks to 3N x 3N (the null components only
  get lambda on the diagonal) and the box becomes the block-diagonal
  constraint matrix I x Q (updated in place). The same QP rotated, so about
  the same iterations: ~(3/4)^3 of the factorisation and ~(3/4)^2 of each
  iteration's solve, for ~15 more numpy calls a step (which is why it only
  pays from N ~ 15). See :class:`_NullSpaceQP`.
* sparse: the 6N predicted state errors and the 4N input deviations are the
  variables, the dynamics are 6N banded equality constraints whose Phi and
  Gamma blocks (~70N entries) are updated in place, P is constant (diagonal).
  The KKT matrix is banded: its factorisation grows like N, but each ADMM
  iteration costs more and OSQP needs about twice the iterations (40-50
  against 20-25).

Measured step times [us] of the whole step (linearisation included), with
OSQP at every step (``solver="qp"``), anti_backlash, on the first 800 states
of a closed-loop run of the default trajectory replayed through each
formulation, the better of two interleaved passes (2 vCPUs shared with other
jobs, load average ~1.5-2: the p99 is noisy):

=====  ===============  ===============  ===============
N      dense med / p99  null med / p99   sparse med / p99
=====  ===============  ===============  ===============
5      185 / 294        198 / 345        245 / 411
10     234 / 380        235 / 581        321 / 523
20     525 / 762        472 / 727        546 / 749
30     1060 / 1565      856 / 1357       871 / 1528
40     1879 / 2324      1386 / 2054      1192 / 2160
=====  ===============  ===============  ===============

Dense wins at small N (fewest numpy calls), null from N ~ 15 to 30 (at
N = 30 by 20 % over dense), sparse beyond (at N = 40 by 14 % over null),
hence the switches at 12 and 30. At N = 10 the dense QP costs ~70 us of the
step (the update of P, i.e. OSQP's refactorisation of the KKT matrix, ~20 us;
~20 ADMM iterations ~50 us); at N = 40 the sparse QP's solve is ~85 % of its
step. All agree with the closed form (7) on inactive constraints to <= 2e-8
N m (eps_abs = eps_rel = 1e-8). In the closed loop the QP is rarely needed
(``solver="auto"``): with the default ``preload_margin`` it runs at 2 % of the
steps of the anti_backlash run (65 of 3394 at N = 10; 25 % at N = 20), and
the step is then ~150 us median at N = 10 (min_energy, closed form every
step: ~145 us); the p99 of that run is the QP steps'. In the closed loop of
``redpar-bench`` (the plant steps in between, so caches are colder) the
figures are ~10-20 % higher.

OSQP settings (:data:`OSQP_SETTINGS`): no polishing; warm start from the
previous solution shifted by one period; termination checked every 5
iterations; no Ruiz equilibration (``scaling=0``), because both problems are
scaled by hand (cost J/(2s), torques in N m, states in um): this halves the
update-plus-solve time (dense, N = 10: 86 -> 58 us) at the same accuracy.
Other rho (0.03-30), check_termination (1-10), sigma or alpha gave no fewer
iterations at the same tolerance. The QP is set up once and then only
updated (:class:`_OSQP` calls the compiled solver directly: osqp's Python
``solve`` copies its whole info struct into a namespace every call).

Where the time of a step goes (N = 10, anti_backlash, ``solver="auto"``,
medians of each section over the closed-loop states, ~150 us in all): the
linearisation ``model._linearize_terms`` ~45 us (30 %; its own scalar pass
~30 us, the model's ``_fast_terms`` ~15 us); the feedforward ~39 us (26 %: one
new reference sample per step, the model's ``_fast_terms``, the minimum-norm
torque and null vector, and in anti_backlash ``resolve_family``); the
discretisation ~17 us (11 %); the prediction G, f ~16 us (11 %); the closed
form (7) ~14 us (9 %); the rest (window, bounds, checks) ~17 us. What is left
is mostly numpy's per-call overhead (~1 us a call on these 6 x 6 to 40 x 40
arrays, ~50 calls a step) and the scalar model code. Scalar model code runs
~3 times faster on Python floats than on numpy scalars (``_fast_terms``: 9
against 31 us), so the step passes ``.tolist()`` values.

Both parts then moved to C, where the package was built with a compiler: the
model's scalar code (``redpar_ros._dynamics``, the same floats) and, on a
model that runs it, this module's small dense linear algebra
(``redpar_ros._gpc``): the discretisation's series (:func:`_discretize_taylor`
by Horner), the prediction G, f and the free response H (:class:`_Predictor`),
the dual closed form (7) (:meth:`GPC._closed_form`, :meth:`GPC.prepare`:
K = G G^T + lambda I, its Cholesky factor and the right-hand sides) and the
prepared step's arithmetic (:meth:`GPC._c_prepared`), one call each
instead of ~5-15 numpy calls. These agree with the numpy path to round-off,
not bit for bit (numpy's products go through BLAS, which sums in its own
order; test/test_gpc_c.py compares both paths and each with an independent
reference). Measured on the default trajectory, offline, min_energy
(``redpar-bench --only controllers`` and the sections timed one by one;
numpy / C, median us): the discretisation 17 -> 8, G, f and H 26 -> 5, the
whole step 93 -> 59, the preparation 99 -> 56, the prepared step 27 -> 9.
"""

from __future__ import annotations

from bisect import bisect_left
from math import factorial, isfinite, sqrt
import signal
import threading

import numpy as np
import osqp
from redpar_ros.controllers.base import (
    check_floats,
    check_reference,
    check_reference_row,
    Controller,
    ParameterError,
    ParamSpec,
)
from redpar_ros.controllers.redundancy import RedundancyResolver
from redpar_ros.model import _floats, _solve_sym3, ModelError
import scipy.linalg
from scipy.linalg.lapack import dposv
import scipy.sparse

try:  # GPC's small dense linear algebra in C (optional: setup.py builds it where it can)
    from redpar_ros import _gpc
except ImportError:  # pragma: no cover - built without a C compiler
    _gpc = None

__all__ = ['GPC', 'taylor_order', 'discretize', 'discretize_affine', 'predict',
           'min_norm_and_null_3x4']

_EPS = np.finfo(float).eps / 2.0          # unit round-off, 2^-53
_TAYLOR_MAX_THETA = 0.5                   # beyond ||A dt||_1 = 0.5: scipy.linalg.expm
_FACT = [float(factorial(j)) for j in range(48)]

# Units of the sparse QP's state variables: positions in um, velocities in um
# per sampling period, so that the scaled transition matrix has entries ~1.
_POS_UNIT = 1e6

# A closed-form input counts as violating a bound only beyond this [N m]; a
# violation below it is round-off and is clipped away.
_BOUND_TOL = 1e-9

_QP_OK = ('solved', 'solved inaccurate')
#: OSQP's status when ``time_limit`` ends a solve: not a solution (the step takes the
#: clipped closed form), but the iterate reached warm-starts the next QP.
_QP_TIME_LIMIT = 'run time limit reached'
_QP_WARM = _QP_OK + (_QP_TIME_LIMIT,)
#: OSQP's own default time limit [s]: none in practice.
_NO_TIME_LIMIT = 1e10


# ----------------------------------------------------------------- discretisation
def _taylor_bound(theta, p):
    """Return the bound of :func:`taylor_order` on the remainder of the order-p series."""
    return theta ** (p + 1) / _FACT[p + 2] / (1.0 - theta / (p + 3))


def _theta_limits(p_max=20):
    """Largest theta each order p = 1..p_max covers (bisection on the bound)."""
    out = []
    for p in range(1, p_max + 1):
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _taylor_bound(mid, p) <= _EPS else (lo, mid)
        out.append(lo)
    return out


_THETA_LIMITS = _theta_limits()


def taylor_order(theta):
    r"""
    Least order p with a Taylor remainder of the exponential below round-off.

    With :math:`X = A\,dt` and :math:`\theta = \|X\|_1`, the series
    :math:`S = \sum_{j=0}^{p} X^j/(j+1)!` gives :math:`e^{X} = I + X S` and
    :math:`\int_0^{dt} e^{A\tau}\,d\tau = dt\,S`. Its remainder is bounded by

    .. math::

        \Big\|\sum_{j>p} \frac{X^j}{(j+1)!}\Big\|_1
        \le \frac{\theta^{p+1}}{(p+2)!}\;\frac{1}{1 - \theta/(p+3)}

    (a geometric majorant of the tail), and the one of :math:`e^X` by
    :math:`\theta` times that. ``p`` is the least order that makes the bound
    <= 2^-53, the unit round-off; since :math:`\|S\|_1 \ge 1 - \theta/2` it is a
    relative bound. At the reference robot's 1 ms period theta is 0.005-0.03,
    which gives p = 5-7 (p = 6 covers theta <= 0.0239, p = 7 theta <= 0.0502).

    Raises
    ------
    ValueError
        When theta > 0.5 (no order up to 20 is tabulated for it).

    """
    theta = float(theta)
    p = bisect_left(_THETA_LIMITS, theta) + 1
    if p > len(_THETA_LIMITS) or theta > _TAYLOR_MAX_THETA:
        raise ValueError(f'||A dt||_1 = {theta:g} is too large for the Taylor series')
    return p


def discretize(A_c, E, dt):
    r"""
    Exact zero-order-hold discretisation: :math:`\Phi = e^{A_c dt}` and :math:`\Psi E`.

    Parameters
    ----------
    A_c : (n, n) ndarray
        System matrix of the continuous-time model.
    E : (n, m) ndarray
        Columns held constant over the period (input matrix, drift).
    dt : float [s]
        Sampling period.

    Returns
    -------
    Phi : (n, n) ndarray
        :math:`e^{A_c dt}`.
    PsiE : (n, m) ndarray
        :math:`\int_0^{dt} e^{A_c \tau}\,d\tau\;E`.

    Notes
    -----
    The truncated Taylor series :math:`S = \sum_{j=0}^{p} X^j/(j+1)!` of
    :func:`taylor_order` (X = A_c dt, remainder below round-off) is evaluated
    by Paterson-Stockmeyer in blocks of four powers: with
    :math:`P = (I, X, X^2, X^3)`, :math:`S = B_0 + X^4 (B_1 + X^4 (B_2 + ...))`,
    each :math:`B_b` a combination of P (one product of a coefficient
    matrix with the stacked P for all of them). S is a polynomial in X, so it
    commutes with X: :math:`\Phi = I + S X` and :math:`\Psi E = S E\,dt`
    come from the one product :math:`S\,[X, E\,dt]`. At p = 5-7: 6 matrix
    products instead of Horner's p + 2, ~7 against ~11 us (6 x 6). When
    :math:`\|A_c dt\|_1 > 0.5` (not at the robot's periods) it takes
    ``scipy.linalg.expm`` of the augmented matrix ``[[A_c, E], [0, 0]] dt``.

    """
    n = A_c.shape[0]
    X = A_c * dt
    theta = float(np.abs(X).sum(axis=0).max())
    if theta > _TAYLOR_MAX_THETA:
        m = E.shape[1]
        aug = np.zeros((n + m, n + m))
        aug[:n, :n] = X
        aug[:n, n:] = E * dt
        ex = scipy.linalg.expm(aug)
        return ex[:n, :n], ex[:n, n:]
    p = bisect_left(_THETA_LIMITS, theta) + 1
    return _discretize_taylor(np.concatenate((X, E * dt), axis=1), n, p)


def _discretize_taylor(Y, n, p):
    """
    Phi (n, n) and Psi E (n, m) from Y = [A_c dt, E dt] (n, n + m) and the order p.

    The Taylor part of :func:`discretize` (see there), for callers that have
    Y and p already.
    """
    pw, coef, eye_y = _ps_workspace(n, p, Y.shape[1])
    X = pw[1]
    X[...] = Y[:, :n]
    np.matmul(X, X, out=pw[2])
    np.matmul(pw[2], X, out=pw[3])
    B = (coef @ pw.reshape(4, n * n)).reshape(-1, n, n)
    S = B[-1]
    if len(B) > 1:
        X4 = pw[2] @ pw[2]
        for b in range(len(B) - 2, -1, -1):
            S = X4 @ S
            S += B[b]
    SY = S @ Y                                          # S [X, E dt] ...
    SY += eye_y                                         # ... + [I, 0]
    return SY[:, :n], SY[:, n:]


_PS_WORK = threading.local()


def _ps_workspace(n, p, width):
    """
    Return the workspace (pw, coef, eye_y) of :func:`discretize`.

    The stack (I, X, X^2, X^3) (4, n, n), the identity in place, the
    coefficients (nb, 4), ``coef[b, i] = 1/(4b+i+1)!`` for 4b + i <= p (else 0),
    and [I, 0] (n, width); cached per (n, p, width) and per thread.
    """
    key = (n, p, width)
    cache = _PS_WORK.__dict__
    out = cache.get(key)
    if out is None:
        pw = np.zeros((4, n, n))
        pw[0] = np.eye(n)
        nb = p // 4 + 1
        coef = np.zeros((nb, 4))
        for j in range(p + 1):
            coef[j // 4, j % 4] = 1.0 / _FACT[j + 1]
        eye_y = np.zeros((n, width))
        eye_y[:, :n] = np.eye(n)
        out = cache[key] = (pw, coef, eye_y)
    return out


def discretize_affine(A_c, B_c, d, dt):
    r"""
    Discretise :math:`\dot X = A_c X + B_c u + d` exactly at the period dt (ZOH).

    Returns ``Phi`` (n, n), ``Gamma`` (n, m) and ``c`` (n,) with
    :math:`X(j+1) = \Phi X(j) + \Gamma u(j) + c`, :math:`\Phi = e^{A_c dt}`,
    :math:`\Gamma = \int_0^{dt} e^{A_c\tau}d\tau\,B_c`,
    :math:`c = \int_0^{dt} e^{A_c\tau}d\tau\,d`; equal to the blocks of
    ``expm([[A_c, B_c, d], [0, 0, 0]] dt)``.
    """
    E = np.column_stack([B_c, d])
    Phi, PsiE = discretize(A_c, E, dt)
    return Phi, PsiE[:, :-1], PsiE[:, -1]


def _times_powers(Phi, T, N):
    """T[j] = Phi^j T[0] for j = 0..N-1, in place: doubling, log2(N) batched products."""
    done, Q = 1, Phi
    while done < N:
        k = min(done, N - done)
        np.matmul(Q, T[:k], out=T[done:done + k])
        done += k
        if done < N:
            Q = Q @ Q


class _Predictor:
    """
    Workspace of :func:`predict` for one horizon N (index arrays and buffers).

    With ``c`` (the module ``redpar_ros._gpc``) :meth:`from_block` and
    :meth:`with_free_response` run in C (``_gpc.predict``, one call, fresh
    output arrays; the same to round-off), else in numpy.
    """

    def __init__(self, N, n=6, m=4, n_out=3, c=None):
        self.N, self.n, self.m, self.n_out = N, n, m, n_out
        self.c = c
        i = np.arange(N)
        blk = i[:, None] - i[None, :]               # block (i, j) of G is H_{i-j} ...
        blk[blk < 0] = N                            # ... or the zero block N
        a = np.arange(n_out)[None, :, None, None]
        b = np.arange(m)[None, None, None, :]
        # Buffers T (N+1, n, cols) of the products Phi^j [Gamma, c(, Phi X0)], their
        # last block kept zero, and the flat index into T of every entry of G
        # (n_out N, m N): G is gathered from T in one np.take.
        self.powers = np.zeros((N, n, n))           # Phi^1 .. Phi^N (free_response)
        self.T, self.flat = {}, {}
        for cols in (m + 1, m + 2):
            self.T[cols] = np.zeros((N + 1, n, cols))
            self.flat[cols] = (blk[:, None, :, None] * (n * cols) + a * cols + b).reshape(
                n_out * N, m * N)

    def __call__(self, Phi, Gamma, c, X0=None):
        m = self.m
        cols = m + 1 if X0 is None else m + 2
        T = self.T[cols]
        T[0, :, :m] = Gamma
        T[0, :, m] = c
        if X0 is not None:
            T[0, :, m + 1] = Phi @ X0
        return self._run(Phi, T, cols)

    def free_response(self, Phi):
        """
        H (n_out N, n): the rows C Phi^j for j = 1..N (how z(0) moves the outputs).

        The part of eq. (4)-(5) that a non-zero initial deviation z(0) adds to
        f: ``f(z0) = f(0) + H z0``. Doubling, like :meth:`_run`.
        """
        N, n, n_out = self.N, self.n, self.n_out
        P = self.powers
        P[0] = Phi
        _times_powers(Phi, P, N)                     # P[j] = Phi^(j+1)
        return P[:, :n_out, :].reshape(n_out * N, n)    # a copy (not contiguous)

    def from_block(self, Phi, W):
        """G, f for W = [Gamma, c] (n, m + 1) in one block (X0 = 0)."""
        if self.c is not None:
            return self._c_predict(Phi, W, free=False)
        T = self.T[self.m + 1]
        T[0] = W
        return self._run(Phi, T, self.m + 1)

    def with_free_response(self, Phi, W):
        """G, f of :meth:`from_block` and H of :meth:`free_response`, in one call in C."""
        if self.c is None:
            G, f = self.from_block(Phi, W)
            return G, f, self.free_response(Phi)
        return self._c_predict(Phi, W, free=True)

    def _c_predict(self, Phi, W, free):
        """G, f (and H with ``free``) in one ``_gpc.predict`` call, into fresh arrays."""
        N, m, n_out = self.N, self.m, self.n_out
        out = [np.empty((n_out * N, m * N)), np.empty(n_out * N)]
        if free:
            out.append(np.empty((n_out * N, self.n)))
        self.c.predict(Phi, W, *out)
        return tuple(out)

    def _run(self, Phi, T, cols):
        N, m, n_out = self.N, self.m, self.n_out
        _times_powers(Phi, T, N)                     # T[j] = Phi^j W, j = 0..N-1
        G = np.take(T, self.flat[cols])             # blocks C Phi^(i-j) Gamma
        f = np.cumsum(T[:N, :n_out, m], axis=0)
        if cols == m + 2:
            f += T[:N, :n_out, m + 1]
        return G, f.reshape(-1)


def predict(Phi, Gamma, c, N, X0=None, n_out=3):
    r"""
    Prediction matrices of eq. (4)-(5): :math:`\hat y = G U + f` over k+1..k+N.

    For :math:`X(j+1) = \Phi X(j) + \Gamma u(j) + c`, :math:`y = C X` with C
    selecting the first ``n_out`` states (the positions) and
    :math:`U = (u(k), \dots, u(k+N-1))`:

    .. math::

        \hat y(k+i) = C\Phi^i X(k)
        + \sum_{j=0}^{i-1} C\Phi^{i-1-j}\Gamma\,u(k+j)
        + \sum_{m=0}^{i-1} C\Phi^m c, \qquad i = 1..N.

    G is block lower-triangular Toeplitz in the Markov parameters
    :math:`H_m = C\Phi^m\Gamma`, m = 0..N-1. The N products
    :math:`\Phi^m [\Gamma, c, \Phi X(k)]` are formed by doubling (log2 N
    batched matrix products), G is gathered from them with one precomputed
    flat index (``np.take``) and f is a cumulative sum: no Python loop over N
    or N^2.

    Parameters
    ----------
    Phi : (n, n)
        The transition matrix of :math:`X(j+1) = \Phi X(j) + \Gamma u(j) + c`.
    Gamma : (n, m)
        Its input matrix.
    c : (n,)
        Its constant term.
    N : int
        Horizon: the samples k+1..k+N are predicted.
    X0 : (n,) optional
        The state X(k); zero when not given (deviation coordinates).
    n_out : int
        Number of first states that are outputs (the positions).

    Returns
    -------
    G : (n_out N, m N) ndarray
    f : (n_out N,) ndarray

    """
    n, m = Gamma.shape
    return _Predictor(N, n, m, n_out)(Phi, Gamma, c, X0)


def _null_3x4(Jq):
    """
    Return the unit null vector (list of 4 floats) of the 3 x 4 A = Jq^T.

    Drive_1's entry is positive.
    """
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2), (d0, d1, d2) = Jq
    m0 = b0 * (c1 * d2 - c2 * d1) - c0 * (b1 * d2 - b2 * d1) + d0 * (b1 * c2 - b2 * c1)
    m1 = a0 * (c1 * d2 - c2 * d1) - c0 * (a1 * d2 - a2 * d1) + d0 * (a1 * c2 - a2 * c1)
    m2 = a0 * (b1 * d2 - b2 * d1) - b0 * (a1 * d2 - a2 * d1) + d0 * (a1 * b2 - a2 * b1)
    m3 = a0 * (b1 * c2 - b2 * c1) - b0 * (a1 * c2 - a2 * c1) + c0 * (a1 * b2 - a2 * b1)
    norm = sqrt(m0 * m0 + m1 * m1 + m2 * m2 + m3 * m3)
    if not (norm > 0.0 and norm < float('inf')):
        raise ModelError('the input matrix is rank deficient: the pose is singular')
    scale = (1.0 if m0 > 0 else -1.0) / norm          # drive_1 positive, as null_space
    return [m0 * scale, -m1 * scale, m2 * scale, -m3 * scale]


def min_norm_and_null_3x4(Jq, b):
    r"""
    Minimum-norm u (4,) with :math:`J_q^T u = b` and the unit null vector of :math:`J_q^T`.

    ``Jq`` holds the four rows dq_i/dy (4 x 3, as ``model._fast_terms`` gives
    them). The same result as :func:`redpar_ros.controllers.redundancy.min_norm_and_null`
    on floats, without a QR: the null vector from the four signed 3 x 3 minors
    (:math:`n_i = (-1)^i \det A_{\setminus i}`, A = J_q^T, normalised, drive_1's
    entry positive like ``model.null_space``), the minimum-norm solution
    :math:`u = A^T (A A^T)^{-1} b` by Cholesky of the 3 x 3 :math:`A A^T`. In
    the working region cond(A) is 17-33 (psi is in rad, x and y in m), so the
    normal equations, with cond^2 ~ 1e3, stay within ~1e-13 relative of the QR
    (measured: 1e-15). 3-4 times faster than the QR (~6 against ~21 us).

    Raises
    ------
    ModelError
        When A A^T is not positive definite (a singular pose).

    """
    u, n = _min_norm_and_null_3x4_floats(Jq, b)
    return np.array(u), np.array(n)


def _min_norm_and_null_3x4_floats(Jq, b):
    """:func:`min_norm_and_null_3x4` on floats: (u, n) as lists of 4 floats."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2), (d0, d1, d2) = Jq
    n = _null_3x4(Jq)
    # A A^T (3 x 3, symmetric): sum over drives of the outer products of the rows.
    g00 = a0 * a0 + b0 * b0 + c0 * c0 + d0 * d0
    g01 = a0 * a1 + b0 * b1 + c0 * c1 + d0 * d1
    g02 = a0 * a2 + b0 * b2 + c0 * c2 + d0 * d2
    g11 = a1 * a1 + b1 * b1 + c1 * c1 + d1 * d1
    g12 = a1 * a2 + b1 * b2 + c1 * c2 + d1 * d2
    g22 = a2 * a2 + b2 * b2 + c2 * c2 + d2 * d2
    try:
        z0, z1, z2 = _solve_sym3((g00, g01, g02, g11, g12, g22), b[0], b[1], b[2])
    except ValueError as exc:                 # math domain error: not positive definite
        raise ModelError('the input matrix is rank deficient: the pose is singular') from exc
    u = [a0 * z0 + a1 * z1 + a2 * z2, b0 * z0 + b1 * z1 + b2 * z2,
         c0 * z0 + c1 * z1 + c2 * z2, d0 * z0 + d1 * z1 + d2 * z2]
    return u, n


# ----------------------------------------------------------------------- QPs
#: OSQP settings besides the tolerances (see the module docstring): no
#: polishing, warm starts, termination checked every 5 iterations, and no Ruiz
#: equilibration, because both formulations are scaled by hand.
OSQP_SETTINGS = {'polishing': False, 'verbose': False, 'warm_starting': True, 'scaling': 0,
                 'check_termination': 5}


class _OSQP:
    """
    One OSQP problem: set up once, then updated in place, warm-started and solved.

    osqp 1.x's Python methods wrap a compiled solver object (``OSQP._solver``)
    and add per-call work this loop does not need: ``solve`` copies every
    field of the info struct into a namespace (~10 us) and converts four
    arrays, ``update`` keeps the data for its derivative API. Those calls go
    to the compiled object directly (the same C calls, bit-identical
    results: ~20 us less per QP at N = 10); when it is not there (another
    osqp version) the public methods are used.

    OSQP's solver installs its own SIGINT listener while it solves: a Ctrl-C
    (or the SIGINT of ``ros2 launch`` and bringup) that arrives then is
    swallowed ("Solver interrupted", status ``interrupted``), and a node
    would not stop. :meth:`solve` passes such an interrupt on to the
    process (``signal.raise_signal``), so that its own handler sees it.
    """

    _METHODS = ('update_data_vec', 'update_data_mat', 'warm_start', 'solve', 'info',
                'solution')

    def __init__(self, P, q, A, lo, u, settings):
        self.prob = osqp.OSQP()
        self.prob.setup(P, q, A, lo, u, **settings)
        s = getattr(self.prob, '_solver', None)
        self._s = s if s is not None and all(hasattr(s, m) for m in self._METHODS) else None

    def update(self, Px=None, q=None, Ax=None, lo=None, u=None):
        """Set new values of P (upper triangle) / A in their fixed patterns, q, lo, u."""
        s = self._s
        if s is None:
            kw = {'Px': Px, 'q': q, 'Ax': Ax, 'l': lo, 'u': u}
            self.prob.update(**{k: v for k, v in kw.items() if v is not None})
            return
        if q is not None or lo is not None or u is not None:
            s.update_data_vec(q=q, l=lo, u=u)
        if Px is not None or Ax is not None:
            s.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)

    def warm_start(self, x, y):
        if self._s is None:
            self.prob.warm_start(x=x, y=y)
        else:
            self._s.warm_start(x, y)

    def solve(self):
        """(x, y, status, iterations); x and y are OSQP's buffers (copy to keep them)."""
        s = self._s
        if s is None:
            res = self.prob.solve(raise_error=False)
            info, sol = res.info, res
        else:
            s.solve()
            info, sol = s.info, s.solution
        if info.status == 'interrupted':  # OSQP caught a SIGINT meant for the program
            signal.raise_signal(signal.SIGINT)
        return sol.x, sol.y, info.status, int(info.iter)


def _box(v, lo, hi):
    """Return v clipped to [lo, hi] elementwise (np.clip without its overhead)."""
    return np.minimum(np.maximum(v, lo), hi)


def _shift(v, block):
    """Shift a stacked vector forward by one block, repeating the last block."""
    return v.take(_shift_index(v.shape[0], block))


_SHIFT_INDEX = {}


def _shift_index(n, block):
    """Index of :func:`_shift` for n entries in blocks of ``block`` (cached)."""
    idx = _SHIFT_INDEX.get((n, block))
    if idx is None:
        idx = np.concatenate([np.arange(block, n), np.arange(n - block, n)])
        idx = _SHIFT_INDEX[(n, block)] = idx
    return idx


class _Step:
    """
    What one GPC step hands to a QP backend (all in SI units, U in N m).

    Phi (6, 6), Gamma (6, 4), c (6,): the discrete model in deviation
    coordinates; R (N+1, 6): the reference states of samples k..k+N minus
    X(k) (None for the condensed forms, which do not use it); U_ref, U_cf, lb,
    ub (4N,); P (4N, 4N) and r (4N,) of eq. (7): P U = r (with the
    null-space weight applied); scale: the cost scale s;
    null (4,) and null_w: the null vector and the weight lambda (1 - rho)
    taken off its component of U - U_ref (null_w = 0: lambda I).
    """

    __slots__ = ('Phi', 'Gamma', 'c', 'R', 'U_ref', 'U_cf', 'P', 'r', 'scale', 'lb', 'ub',
                 'null', 'null_w', 'G', 'res')


class _Prepared:
    """
    A step prepared by :meth:`GPC.prepare` for the reference window ``ref``.

    X (6,): the predicted state X_hat(k+1) the model is linearised at; u: the
    u(k) (4 floats) of that linearisation; Phi (6, 6), W (6, 5): its discrete
    model; U0 (4N,) [N m]: the closed form (7) for z0 = 0; M (4N, 6): its
    change per unit of z0, ``U_cf = U0 - M z0``.
    """

    __slots__ = ('ref', 'X', 'u', 'Phi', 'W', 'U0', 'M')


class _DenseQP:
    r"""
    Condensed QP on the 4N inputs: min 1/2 U^T P U + q^T U, lb <= U <= ub.

    ``P = (G^T G + lambda I) / s`` (dense, its upper triangle in CSC order) and
    ``q = -r / s`` change every step; the constraint matrix is the constant
    identity (a box), so only Px, q (and l, u when the bounds change) are updated.
    """

    def __init__(self, N, settings):
        n = 4 * N
        self.n = n
        r, cidx = np.tril_indices(n)          # row-major lower = CSC order of the upper
        self._flat = cidx * n + r             # P[i, j] with i = cidx <= j = r
        self._indices = cidx.astype(np.int64)
        self._indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))]).astype(np.int64)
        self.settings = settings
        self.prob = None
        self._lb = self._ub = None
        self.prev = None                      # (x, y) of the last solve, for the shift

    def solve(self, ctx):
        """Solve; returns U (4N,) [N m], the OSQP status and its iteration count."""
        n = self.n
        inv_s = 1.0 / ctx.scale
        Px = ctx.P.ravel()[self._flat] * inv_s
        q = ctx.r * -inv_s
        lb, ub = ctx.lb, ctx.ub
        if self.prob is None:
            P = scipy.sparse.csc_matrix((Px, self._indices, self._indptr), shape=(n, n))
            self.prob = _OSQP(P, q, scipy.sparse.identity(n, format='csc'), lb, ub,
                              self.settings)
            self._lb, self._ub = lb, ub
        elif lb is self._lb and ub is self._ub:
            self.prob.update(Px=Px, q=q)
        else:
            self.prob.update(Px=Px, q=q, lo=lb, u=ub)
            self._lb, self._ub = lb, ub
        if self.prev is not None:
            x, y = self.prev
            self.prob.warm_start(_shift(x, 4), _shift(y, 4))
        else:
            self.prob.warm_start(_box(ctx.U_cf, lb, ub), np.zeros(n))
        x, y, status, iters = self.prob.solve()
        x = np.array(x)
        self.prev = (x, np.array(y)) if status in _QP_WARM else None
        return x, status, iters


def _null_basis(n):
    """
    Return a symmetric orthogonal Q (4, 4) whose last column is -sign(n_4) n.

    Columns 0-2 of Q span the complement of the unit vector n (4 floats),
    column 3 is -sign(n_4) n.

    The Householder reflection I - 2 w w^T / (w^T w), w = sign(n_4) n + e_4, that
    exchanges e_4 and -sign(n_4) n (no cancellation in w); built on floats.
    """
    sg = 1.0 if n[3] >= 0.0 else -1.0
    w0, w1, w2, w3 = sg * n[0], sg * n[1], sg * n[2], sg * n[3] + 1.0
    k = -2.0 / (w0 * w0 + w1 * w1 + w2 * w2 + w3 * w3)
    a0, a1, a2, a3 = k * w0, k * w1, k * w2, k * w3
    q01, q02, q03, q12, q13, q23 = a0 * w1, a0 * w2, a0 * w3, a1 * w2, a1 * w3, a2 * w3
    return np.array([a0 * w0 + 1.0, q01, q02, q03,        # exactly symmetric
                     q01, a1 * w1 + 1.0, q12, q13,
                     q02, q12, a2 * w2 + 1.0, q23,
                     q03, q13, q23, a3 * w3 + 1.0]).reshape(4, 4)


class _NullSpaceQP:
    r"""
    The condensed QP in the drives' null-space coordinates.

    It has the same optimum as :class:`_DenseQP`, with a 3N x 3N dense block
    instead of 4N x 4N.

    Per input block j, :math:`u(k+j) = Q x_j`, Q (4 x 4) symmetric orthogonal
    (:func:`_null_basis`: columns 0-2 span the complement of the null vector n
    of the drives at X(k), column 3 is +-n), :math:`x_j = Q u(k+j) = (v_j,
    \alpha_j)`. Since :math:`\Gamma n = 0` (:math:`B_c n = 0`),
    :math:`G (I \otimes n) = 0` and the criterion (6), divided by 2s, separates:

    .. math::

        \tfrac{1}{2s}\big(\|G_q x - (w - f)\|^2 + \lambda\|v - v_{ref}\|^2
        + \rho\lambda\|\alpha - \alpha_{ref}\|^2\big),
        \qquad G_q = G (I \otimes Q),\; x_{ref} = (I \otimes Q) U_{ref},

    where the columns of G_q along the alphas vanish, subject to
    :math:`lb \le (I \otimes Q)\,x \le ub` (rho = ``null_penalty``). Variables
    ``x = (x_1..x_N)``, 4 a block. P holds the v-v entries of
    :math:`(G_q^T G_q + \lambda I)/s` (upper triangle, a dense 3N x 3N pattern)
    and :math:`\rho\lambda/s` on the alphas' diagonal; P, q and the constraint
    matrix :math:`I \otimes Q` (16N entries, same pattern) are updated in place
    every step. It is the dense form's QP rotated (the dropped v-alpha terms
    of P are G's round-off along n), so OSQP takes nearly the dense form's
    iterations (its termination test uses inf-norms, which are not
    rotation-invariant), but the factorisation of the KKT matrix (its dense
    block) costs ~(3/4)^3 and each iteration's solve ~(3/4)^2 of the dense
    form's. The warm start is the previous u and y (the constraint rows are
    u's, so y is in u-space) shifted by one period, u rotated into the
    current Q.
    """

    def __init__(self, N, lam, rho, cost_scale, settings):
        self.N = N
        n = 4 * N
        self.n = n
        # P's pattern: v-v pairs (i <= j, neither an alpha) and the alphas' diagonal,
        # column by column (CSC order), as flat indices into the 4N x 4N matrix.
        flat, rows, indptr = [], [], [0]
        for j in range(n):
            rs = [j] if j % 4 == 3 else [i for i in range(j + 1) if i % 4 != 3]
            rows.extend(rs)
            flat.extend(i * n + j for i in rs)
            indptr.append(len(rows))
        self._flat = np.array(flat, np.int64)
        self._rows = np.array(rows, np.int64)
        self._indptr = np.array(indptr, np.int64)
        self._Px = np.empty(len(flat))
        w = np.tile([lam, lam, lam, rho * lam], N)
        self._lam_diag = np.diag(w)           # lambda on the v, rho lambda on the alphas
        self._lam_vec = w
        self._A_rows = (4 * np.repeat(np.arange(N), 4)[:, None] + np.arange(4)).ravel()
        self._Ax = np.empty(16 * N)
        self._A_indptr = np.arange(0, 4 * n + 1, 4, dtype=np.int64)
        self.settings = settings
        self.prob = None
        self._lb = self._ub = None
        self.prev = None                      # (U, y) of the last solve, in u-space

    def solve(self, ctx):
        """Solve; returns U (4N,) [N m], the OSQP status and its iteration count."""
        N, n = self.N, self.n
        inv_s = 1.0 / ctx.scale
        Q = _null_basis(ctx.null)
        Gq = (ctx.G.reshape(-1, 4) @ Q).reshape(3 * N, n)
        P4 = Gq.T @ Gq
        P4 += self._lam_diag
        Px = np.take(P4, self._flat, out=self._Px)
        Px *= inv_s
        q = Gq.T @ ctx.res
        q += self._lam_vec * (ctx.U_ref.reshape(N, 4) @ Q).reshape(-1)
        q *= -inv_s
        Ax = self._Ax                         # column (j, i): Q[:, i] = Q[i] (symmetric)
        Ax.reshape(N, 16)[:] = Q.reshape(-1)
        lb, ub = ctx.lb, ctx.ub
        if self.prob is None:
            P = scipy.sparse.csc_matrix((Px, self._rows, self._indptr), shape=(n, n))
            A = scipy.sparse.csc_matrix((Ax, self._A_rows, self._A_indptr), shape=(n, n))
            self.prob = _OSQP(P, q, A, lb, ub, self.settings)
            self._lb, self._ub = lb, ub
        elif lb is self._lb and ub is self._ub:
            self.prob.update(Px=Px, q=q, Ax=Ax)
        else:
            self.prob.update(Px=Px, q=q, Ax=Ax, lo=lb, u=ub)
            self._lb, self._ub = lb, ub
        if self.prev is not None:
            U0, y0 = self.prev
            U0, y0 = _shift(U0, 4), _shift(y0, 4)
        else:
            U0, y0 = _box(ctx.U_cf, lb, ub), np.zeros(n)
        self.prob.warm_start((U0.reshape(N, 4) @ Q).reshape(-1), y0)
        x, y, status, iters = self.prob.solve()
        U = (np.asarray(x).reshape(N, 4) @ Q).reshape(-1)
        self.prev = (U, np.array(y)) if status in _QP_WARM else None
        return U, status, iters


class _SparseQP:
    r"""
    Sparse QP: states and inputs as variables, banded equality constraints.

    Variables ``x = (E_1..E_N, V_0..V_{N-1})``, 10N of them: the predicted
    state errors :math:`E_i = D\,(X(k+i) - X_d(k+i))` (positions in um,
    velocities in um per period: ``D = diag(1e6, 1e6, 1e6, 1e6 dt, 1e6 dt,
    1e6 dt)``) and the input deviations :math:`V_j = u(k+j) - U_{ref}(j)`
    [N m]. Constraints, from :math:`X(j+1) = \Phi X(j) + \Gamma u(j) + c`:

    .. math::

        E_{j+1} - \tilde\Phi E_j - \tilde\Gamma V_j
        = D\,(\Phi R_j + \Gamma U_{ref}(j) + c - R_{j+1}),
        \qquad lb - U_{ref} \le V \le ub - U_{ref}

    (6N + 4N rows; :math:`\tilde\Phi = D\Phi D^{-1}`, :math:`\tilde\Gamma = D\Gamma`;
    R_j the reference state of sample k+j relative to X(k); :math:`E_0` is the
    current error, moved to the right-hand side). The right-hand side is the
    model's one-step miss along the reference under the feedforward, so every
    variable and datum is small and OSQP's relative tolerances stay tight.
    The cost is J/(2s) as in the dense form, ``1e-12/s`` per um^2 of position
    error and ``lambda/s`` per (N m)^2, so q = 0 and P is constant (unless
    ``null_penalty`` < 1: then its 4 x 4 input blocks change with n). Each
    step updates the Phi~ and Gamma~ entries of the constraint matrix in place
    (same pattern, ~70N entries), l and u. The previous solution, shifted by
    one block, is a consistent warm start (errors do not depend on X(k)).
    """

    def __init__(self, N, dt, cost_scale, lam, settings):
        self.N = N
        nz, nv = 6 * N, 4 * N
        self.nz, self.nv = nz, nv
        self.D = np.array([_POS_UNIT] * 3 + [_POS_UNIT * dt] * 3)
        self.Dinv = 1.0 / self.D
        # P: the position errors on the diagonal; each V_j a 4 x 4 block
        # lambda/s (I - (1 - rho) n n^T), its upper triangle in CSC order.
        wpos = 1.0 / (cost_scale * _POS_UNIT ** 2)
        self._lam_s = lam / cost_scale
        prow, pcol = [], []
        for i in range(N):
            for a in range(3):
                prow.append(6 * i + a)
                pcol.append(6 * i + a)
        bcol, brow = np.triu_indices(4)[::-1]           # CSC order: column-major upper
        order = np.lexsort((brow, bcol))
        self._brow, self._bcol = brow[order], bcol[order]
        for i in range(N):
            prow.extend(nz + 4 * i + self._brow)
            pcol.extend(nz + 4 * i + self._bcol)
        self._pvals = np.empty(len(prow))
        self._pvals[:3 * N] = wpos
        self._pvals[3 * N:] = np.tile(np.where(self._brow == self._bcol, self._lam_s, 0.0), N)
        self.P = scipy.sparse.csc_matrix((self._pvals, (np.array(prow), np.array(pcol))),
                                         shape=(nz + nv,) * 2)
        # Every block entry is explicit and _pvals is in CSC order (the pattern never changes).
        assert self.P.nnz == len(prow) and np.array_equal(self.P.data, self._pvals)
        self._P_identity = True
        self.q = np.zeros(nz + nv)
        # Pattern of the constraint matrix, column by column, and the source of
        # each entry in self._vals: 0 -> +1, 1 + 6b + a -> -Phi~[b, a],
        # 37 + 4b + a -> -Gamma~[b, a]. Built once; explicit entries even where
        # a value happens to be zero, so the pattern never changes.
        rows, src, indptr = [], [], [0]
        for i in range(N):                     # columns of E_{i+1}
            for a in range(6):
                rows.append(6 * i + a)
                src.append(0)
                if i + 1 < N:
                    rows.extend(6 * (i + 1) + b for b in range(6))
                    src.extend(1 + 6 * b + a for b in range(6))
                indptr.append(len(rows))
        for i in range(N):                     # columns of V_i
            for a in range(4):
                rows.extend(6 * i + b for b in range(6))
                src.extend(37 + 4 * b + a for b in range(6))
                rows.append(nz + 4 * i + a)
                src.append(0)
                indptr.append(len(rows))
        self._rows = np.array(rows, np.int64)
        self._src = np.array(src, np.int64)
        self._indptr = np.array(indptr, np.int64)
        self._vals = np.empty(61)
        self._vals[0] = 1.0
        self.settings = settings
        self.prob = None
        self.prev = None

    def solve(self, ctx):
        """Solve; returns U (4N,) [N m], the OSQP status and its iteration count."""
        N, nz, nv = self.N, self.nz, self.nv
        D = self.D
        Phi, Gamma, R = ctx.Phi, ctx.Gamma, ctx.R
        Phit = (D[:, None] * Phi) * self.Dinv
        Gamt = D[:, None] * Gamma
        vals = self._vals
        vals[1:37] = Phit.ravel()
        vals[37:61] = Gamt.ravel()
        vals[1:61] *= -1.0
        Ax = vals[self._src]
        Uref = ctx.U_ref
        beq = (R[:-1] @ Phi.T + Uref.reshape(N, 4) @ Gamma.T + ctx.c - R[1:]) * D
        beq[0] -= Phit @ (R[0] * D)            # E_0 = -D R_0
        beq = beq.ravel()
        lo = np.concatenate([beq, ctx.lb - Uref])
        hi = np.concatenate([beq, ctx.ub - Uref])
        Px = None
        if ctx.null_w > 0.0 or not self._P_identity:
            # The input blocks lambda/s (I - (1 - rho) n n^T) with this step's n.
            blk = np.eye(4) * self._lam_s
            if ctx.null_w > 0.0:
                blk -= (ctx.null_w / ctx.scale) * np.outer(ctx.null, ctx.null)
            self._pvals[3 * N:] = np.tile(blk[self._brow, self._bcol], N)
            Px = self._pvals
            self._P_identity = ctx.null_w == 0.0
        if self.prob is None:
            A = scipy.sparse.csc_matrix((Ax, self._rows, self._indptr), shape=(nz + nv,) * 2)
            self.prob = _OSQP(self.P, self.q, A, lo, hi, self.settings)
            if Px is not None:
                self.prob.update(Px=Px)
        elif Px is not None:
            self.prob.update(Px=Px, Ax=Ax, lo=lo, u=hi)
        else:
            self.prob.update(Ax=Ax, lo=lo, u=hi)
        if self.prev is not None:
            x, y = self.prev
            self.prob.warm_start(np.concatenate([_shift(x[:nz], 6), _shift(x[nz:], 4)]),
                                 np.concatenate([_shift(y[:nz], 6), _shift(y[nz:], 4)]))
        else:
            # From the clipped closed form and the errors it predicts.
            U = _box(ctx.U_cf, ctx.lb, ctx.ub)
            G6, f6 = predict(Phi, Gamma, ctx.c, N, n_out=6)
            Z = ((G6 @ U + f6).reshape(N, 6) - R[1:]) * D
            self.prob.warm_start(np.concatenate([Z.ravel(), U - Uref]), np.zeros(nz + nv))
        x, y, status, iters = self.prob.solve()
        x = np.array(x)
        self.prev = (x, np.array(y)) if status in _QP_WARM else None
        return x[nz:] + Uref, status, iters


# ------------------------------------------------------------------ controller
class GPC(Controller):
    r"""
    Generalized predictive control on the linearised robot, eq. (3)-(7).

    Every period k:

    1. **Linearisation** of eq. (2) at the estimated state X(k) and the torque
       applied last, u(k-1) (``last_u``; seeded by ``reset(state, u_prev)``):
       ``A_c, B_c, xdot = model.linearize(X(k), u(k-1))`` (the step takes the
       same from ``model._linearize_terms`` as floats), so that
       :math:`\dot X \approx A_c X + B_c u + d` with the drift
       :math:`d = \dot x - A_c X(k) - B_c u(k-1)`.
    2. **Discretisation**, eq. (3), exact for the zero-order hold at the period
       dt, drift included: :math:`X(j+1) = \Phi X(j) + \Gamma u(j) + c` with
       :math:`\Phi = e^{A_c dt}`, :math:`\Gamma = \int_0^{dt} e^{A_c\tau}d\tau\,B_c`,
       :math:`c = \int_0^{dt} e^{A_c\tau}d\tau\,d` (:func:`discretize`: a
       Taylor series with its remainder below round-off). It is written in the
       deviation :math:`z = X - X(k)`, where the constant is
       :math:`\int_0^{dt} e^{A_c\tau}d\tau\,(\dot x - B_c u(k-1))` and
       :math:`z(0) = 0`: the same model (:math:`\Phi - I = A_c\Psi`), without
       the cancellation of the large X(k). The drift carries the exact
       one-step motion of the nonlinear robot under u(k-1) into the
       prediction; without it the prediction would start from the wrong
       acceleration.
    3. **Prediction**, eq. (4)-(5), over k+1..k+N: :math:`\hat y = G U + f`,
       :math:`y = C X` the three positions, :math:`U = (u(k), ..., u(k+N-1))`
       (4N) (:func:`predict`).
    4. **Criterion**, eq. (6):
       :math:`J = (\hat y - w)^T(\hat y - w) + \lambda (U - U_{ref})^T(U - U_{ref})`
       with w the reference positions of samples k+1..k+N.
    5. **Closed form**, eq. (7):
       :math:`U = (G^T G + \lambda I)^{-1}(G^T(w - f) + \lambda U_{ref})` by
       Cholesky (LAPACK ``dposv``); only the first input u(k) is applied.

    What lambda penalises (``input_penalty``):

    * ``"absolute"``: :math:`U_{ref} = 0`, the paper's (6) literally. In SI
      units lambda = 1e-10 (Tab. 1) is *not* negligible: the entries of G are
      1e-7 to 1e-5 m per N m (m = 0: :math:`C\Gamma \approx dt^2 B/2`), so
      :math:`G^T G` has eigenvalues from ~1e-16 to ~5e-8 and lambda outweighs
      most of them. The penalty then pulls the whole torque towards zero and
      biases the tracking by ~10 um on the default trajectory (measured: RMS
      2.0 um, max 9.2 um).
    * ``"feedforward"`` (default): :math:`U_{ref}` is the inverse-dynamics
      torque of the reference, resolved like every torque of the redundancy
      mode (minimum norm, ``model.inverse_dynamics``; anti_backlash:
      ``self.resolver.resolve_family`` of the minimum-norm torque and the null
      vector at the reference pose), for the held periods k..k+N-1 (the mean
      of samples k+j and k+j+1). This is the paper's "combination of
      feedback~feedforward parts": lambda acts only on the feedback
      deviation, which is small, so it no longer biases the tracking (RMS
      ~0.03 um), and lambda still regularises the redundant direction (the
      null space of the drives, where G has no gain) and the smoothness of
      the correction. In anti_backlash mode U_ref is resolved with the
      preload plus ``preload_margin`` (1e-3 N m): U_ref then keeps a drive
      just above the preload rather than on it, so that the feedback
      correction (median 1e-5 N m on the default trajectory) does not push
      it below, and (7) itself meets the constraints at ~98 % of the steps
      instead of ~10 % (the QP solves the rest; the extra effort is 0.1 %).

    Constraints: torque limits :math:`|u_i| \le` ``model.torque_limit``, and in
    anti_backlash mode the preload :math:`\sigma_i u_i \ge` ``preload`` with the
    signs :math:`\sigma` = ``self.resolver.signs`` fixed at reset, on every
    input of the horizon. ``solver``:

    * ``"auto"``: the closed form; when it violates a constraint anywhere in
      the horizon (beyond 1e-9 N m), the QP. (If the closed form is feasible
      it is the QP's optimum, so both give the same u(k).)
    * ``"qp"``: always the QP.
    * ``"closed_form"``: never the QP; u(k) is clipped to the constraints and
      ``saturated`` reported.

    The QP is solved by OSQP, set up once at first use (again after a
    parameter change) and then updated in place every step with the same
    sparsity pattern, warm-started from the previous solution shifted by one
    period (or from the clipped closed form after a step without QP, or after
    ``reset``). The cost is normalised to J/(2 s) with
    s = lambda + 1e-12 m^2/(N m)^2, torques in N m (positions in um in the sparse
    form), so that OSQP's tolerances (``eps_abs``, ``eps_rel``, 1e-8) mean
    something: on inactive constraints the QP agrees with (7) to ~1e-8 N m.
    Dense, null-space or sparse formulation: see the module docstring. If OSQP fails
    (status other than "solved"/"solved inaccurate"), u(k) is the closed form
    clipped to the constraints, ``saturated`` is set and ``qp_status`` tells
    why. A non-finite torque is never returned.

    ``null_penalty`` (rho, default 1: the criterion (6) as it stands) weighs
    the component of each u(k+j) - U_ref(j) along the null vector n of the
    drives at X(k) with rho lambda instead of lambda. Because G (I x n) = 0
    this leaves the unconstrained optimum (7) unchanged (only the QP sees
    it), but with rho << 1 the QP meets the preload by moving along n, which
    moves nothing, instead of giving up tracking: with 1e-7 m noise the
    anti_backlash RMS error drops from 1.25 um to 0.06 um (rho = 1e-3), with
    a 20 % payload mismatch from 2.31 to 1.43 um, both as in min_energy.
    The null component is then solved to ~1e-5 N m only (its curvature is
    rho lambda), which moves nothing.

    ``lambda_ = 0`` is allowed: (7) is then singular (the null space), and its
    limit lambda -> 0+ is taken, U_ref plus the minimum-norm least-squares
    correction; the QP is then not strictly convex, and with active
    constraints OSQP may stop at ``max_iter`` (the fallback above applies).

    ``last_info``: ``saturated`` (a torque at its limit, a clipped closed form
    or a failed QP), ``preload_ok``, ``solver`` ("closed_form" or "qp"),
    ``qp_status`` (None without QP), ``qp_iter``, ``prepared`` (the step took
    the path :meth:`prepare` made ready).

    Real time: :meth:`prepare` after a step, with the next step's window,
    moves the linearisation, discretisation, prediction, feedforward and the
    factorisation of (7) off the path from the measured state to the torque
    (the real-time iteration scheme); the step then costs ~25 us instead of
    ~140 us, and differs from the full step at second order in the one-step
    prediction error only.

    Parameters (``PARAMS``): ``lambda_`` [m^2/(N m)^2], ``horizon`` N,
    ``input_penalty``, ``solver``, ``preload_margin`` [N m], ``null_penalty``,
    ``eps_abs``, ``eps_rel``, ``max_iter``.
    """

    name = 'gpc'
    PARAMS = {
        'lambda_': ParamSpec(1e-10, 'penalisation lambda of the inputs in (6) '
                             '[m^2/(N m)^2] (Tab. 1: 1e-10)', lo=0.0, hi=1e3),
        'horizon': ParamSpec(10, 'prediction horizon N [samples] (Tab. 1: 10)',
                             lo=1, hi=200, integer=True),
        'input_penalty': ParamSpec('feedforward', 'what lambda penalises: the deviation '
                                   'from the feedforward torque, or the torque itself '
                                   "(the paper's (6) literally)",
                                   choices=('feedforward', 'absolute')),
        'solver': ParamSpec('auto', 'closed form (7) unless it violates a constraint, '
                            'then the QP (auto); always the QP; never the QP '
                            '(closed form, clipped)', choices=('auto', 'closed_form', 'qp')),
        'preload_margin': ParamSpec(1e-3, 'anti_backlash: extra preload of the feedforward '
                                    'torque U_ref, so that the feedback correction rarely '
                                    'meets the preload and (7) needs no QP [N m]',
                                    lo=0.0, hi=1e3),
        'null_penalty': ParamSpec(1.0, 'weight of lambda on the null-space component of '
                                  'U - U_ref in the QP, relative (1: lambda I as in (6)); '
                                  'below 1 the QP meets the preload along the null space '
                                  'instead of by the tracking', lo=1e-6, hi=1.0),
        'eps_abs': ParamSpec(1e-8, 'OSQP absolute tolerance (scaled problem)',
                             lo=1e-12, hi=1e-3),
        'eps_rel': ParamSpec(1e-8, 'OSQP relative tolerance', lo=0.0, hi=1e-3),
        'max_iter': ParamSpec(4000, 'OSQP iteration limit', lo=10, hi=1e6, integer=True),
        'qp_time_limit': ParamSpec(2.5e-4, "real time only: OSQP's time limit for one QP "
                                   'solve [s], 0 for none; when it is reached the step '
                                   'takes the clipped closed form and the next QP starts '
                                   'from the iterate reached (offline and lockstep runs '
                                   'ignore it: deterministic)', lo=0.0, hi=1.0),
    }

    #: QP formulation: "dense" (condensed), "null" (condensed, in the drives'
    #: null-space coordinates), "sparse" (states as variables) or "auto": dense
    #: up to DENSE_MAX_N, null up to NULL_MAX_N, sparse beyond (see the module
    #: docstring). Read when the QP is set up (first use after a parameter change).
    qp_formulation = 'auto'
    DENSE_MAX_N = 12
    NULL_MAX_N = 30

    def _check_combination(self, params):
        super()._check_combination(params)
        lim = float(np.min(self.model.torque_limit))
        total = params.get('preload', 0.0) + params.get('preload_margin', 0.0)
        if params.get('redundancy') == 'anti_backlash' and total >= lim:
            raise ParameterError(f'preload + preload_margin must be below the torque limit '
                                 f'{lim:g} N m, got {total:g}')

    def _configure(self):
        p = self.params
        N = int(p['horizon'])
        self._N = N
        self._lam = float(p['lambda_'])
        self._ff = p['input_penalty'] == 'feedforward'
        self._solver = p['solver']
        # Cost scale of the QP, J / (2 s) with s = lambda + 1e-12 m^2/(N m)^2:
        # the tracking error weighs 1e-12/s per um^2, the inputs lambda/s per (N m)^2.
        self._cost_scale = self._lam + 1e-12
        self._settings = dict(OSQP_SETTINGS, eps_abs=p['eps_abs'], eps_rel=p['eps_rel'],
                              max_iter=int(p['max_iter']), time_limit=self._time_limit())
        # The C path of the linear algebra (redpar_ros._gpc) goes with the model's:
        # REDPAR_PURE_PYTHON=1 (or no compiler) runs both in Python and numpy.
        self._c = _gpc if _gpc is not None and self.model.accelerated else None
        self._predict = _Predictor(N, c=self._c)
        self._lam_eye_y = np.eye(3 * N) * self._lam      # lambda I of (7), dual and primal
        self._lam_eye_u = np.eye(4 * N) * self._lam
        # [A_c, B_c, xdot - B_c u(k-1)] dt (6, 11): rows 0-2 are (0, dt I, 0, ydot dt).
        self._Y = np.zeros((6, 11))
        self._Y[0:3, 3:6] = np.eye(3) * self.dt
        self._block_index = np.arange(N)
        self._qp = None                       # set up at first use
        self._ff_rows = None
        self._ff_tau = None
        self._bounds_key = None
        self._ff_resolver = None
        self._ff_signs = None
        self._lim_tol = self.model.torque_limit - _BOUND_TOL
        self._anti = p['redundancy'] == 'anti_backlash'
        # (X_base, Phi, W, z0) of the last step, for prepare; z0 (or None) the
        # deviation a prepared step measured from X_base, applied there (off the path)
        self._lin = None
        self._prep = None                     # a _Prepared step

    def _time_limit(self):
        """Return OSQP's ``time_limit`` [s]: ``qp_time_limit`` in real time, else none."""
        limit = float(self.params['qp_time_limit'])
        return limit if self._realtime and limit > 0.0 else _NO_TIME_LIMIT

    _realtime = False  # until set (the base class's __init__ configures before that)

    @property
    def realtime(self):
        """Return True in a real-time loop: the QP gets ``qp_time_limit`` (see the base class)."""
        return self._realtime

    @realtime.setter
    def realtime(self, on):
        self._realtime = bool(on)
        limit = self._time_limit()
        if self._settings.get('time_limit') != limit:
            self._settings['time_limit'] = limit
            self._qp = None                   # set up again with the new limit

    def reset(self, state, u_prev=None):
        """
        Start from ``state`` (6,); ``u_prev`` (4,) seeds u(k-1) (bumpless switching).

        Forgets the QP's warm start, the feedforward cache and a prepared step.
        """
        super().reset(state, u_prev)
        if self._qp is not None:
            self._qp.prev = None
        self._ff_rows = None
        self._ff_tau = None
        self._lin = self._prep = None

    def resume(self, state, u):
        """
        Take over again: reset, and linearise at ``state`` and ``u`` for :meth:`prepare`.

        ``reset(state, u)``, and eq. (2)-(3) linearised at ``state`` and ``u`` (as a
        step from ``state`` that commanded ``u``), so that :meth:`prepare` can prepare
        the next step: the cycle after a fallback is then a prepared one (off its path,
        the discretisation; the real-time loop has no time for a full step there).
        """
        self.reset(state, u)
        Xl = _floats(state, 6, 'state')
        ul = _floats(self.last_u, 4, 'u')
        dA, dV, Bl, acc = self.model._linearize_terms(Xl, ul)
        Phi, W = self._discretize(Xl, dA, dV, Bl, acc, ul)
        self._lin = (np.asarray(state, float), Phi, W, None)

    @property
    def formulation(self):
        """Return the QP formulation in use: "dense", "null" or "sparse"."""
        form = self.qp_formulation
        if form == 'auto':
            N = self._N
            form = ('dense' if N <= self.DENSE_MAX_N else
                    'null' if N <= self.NULL_MAX_N else 'sparse')
        return form

    # ------------------------------------------------------------ pieces
    def _bounds(self):
        """Box lb, ub (4N,) [N m]: torque limits, and the preload in anti_backlash."""
        signs = self.resolver.signs
        key = (None if signs is None else tuple(signs), self.params['redundancy'],
               self.params['preload'])
        if key != self._bounds_key:
            lim = self.model.torque_limit
            lo, hi = -lim, lim
            if self.params['redundancy'] == 'anti_backlash':
                pre = self.params['preload']
                lo = np.where(signs > 0, pre, -lim)
                hi = np.where(signs > 0, lim, -pre)
            self._lb = np.tile(lo, self._N)
            self._ub = np.tile(hi, self._N)
            self._lb_tol = self._lb - _BOUND_TOL
            self._ub_tol = self._ub + _BOUND_TOL
            self._bounds_key = key
        return self._lb, self._ub

    def _violates(self, U):
        """Return True when U (4N,) [N m] leaves the :meth:`_bounds` box by more than 1e-9 N m."""
        return bool((U < self._lb_tol).any() or (U > self._ub_tol).any())

    def _tau(self, row):
        """
        Feedforward torque [N m] of one reference sample, redundancy resolved.

        ``row``: the sample's 9 floats, pose [m, m, rad], velocity and
        acceleration. Returns 4 floats (min_energy) or a (4,) array (anti_backlash).

        The minimum-norm inverse-dynamics torque (what ``model.inverse_dynamics``
        returns) and the null vector at the reference pose (``model.null_space``)
        from the model's terms and :func:`min_norm_and_null_3x4`, in one pass;
        in anti_backlash mode then resolved by ``resolve_family`` of a resolver
        with the drive signs of ``self.resolver`` and the preload
        ``preload + preload_margin``.
        """
        # Python floats: the model's scalar code runs ~3 times slower on numpy scalars.
        a0, a1, a2 = row[6:9]
        Jq, Mv, h, G = self.model._fast_terms(row[0:3], row[3:6])
        m00, m01, m02, m11, m12, m22 = Mv
        b = (m00 * a0 + m01 * a1 + m02 * a2 + h[0] - G[0],
             m01 * a0 + m11 * a1 + m12 * a2 + h[1] - G[1],
             m02 * a0 + m12 * a1 + m22 * a2 + h[2] - G[2])
        u0, n = _min_norm_and_null_3x4_floats(Jq, b)
        if not self._anti:
            return u0
        signs = self.resolver.signs
        if self._ff_resolver is None or self._ff_signs is not signs:
            self._ff_resolver = RedundancyResolver(
                'anti_backlash', self.params['preload'] + self.params['preload_margin'],
                self.model.torque_limit, signs=signs)
            self._ff_signs = signs
        return self._ff_resolver.resolve_family(u0, n)[0]

    def _feedforward(self, ry, rv, ra, n_real=None, rows=None):
        """
        U_ref (4N,) [N m]: the mean feedforward torque over each held period.

        ``tau_j`` is the torque of reference sample k+j (:meth:`_tau`); the
        torque held over [t_{k+j}, t_{k+j+1}) is taken as (tau_j + tau_{j+1})/2.
        The tau of the window are cached: when the window moved on by s >= 0
        samples (its first row equal to row s of the last one, value by
        value), the tau of the leading rows both share unchanged are taken
        over and only the others computed: the same values a full
        computation gives. (The rows are compared as lists of Python floats,
        cheaper than numpy's comparisons on these (11, 9) arrays.) In real
        time the state can come two periods after the last (the plant caught
        up a late tick), and a window re-sampled from a new message differs
        from the last one's extrapolated end: then two or three, not N + 1,
        new samples.
        Rows from ``n_real`` on are extrapolated (:meth:`_window`); they get the
        tau of the last given sample. ``rows``: the given rows as lists of 9
        floats, when :meth:`_checked_window` made them. A row computed from
        with a value that is not finite raises ValueError naming its field and
        row (before the cache changes).
        """
        N = self._N
        m = N + 1 if n_real is None else n_real
        if rows is None:
            rows = np.concatenate((ry[:m], rv[:m], ra[:m]), axis=1).tolist()   # m rows of 9
        old = self._ff_rows
        keep = shift = 0
        if old is not None:
            row0 = rows[0]
            for s in [i for i, row in enumerate(old) if row == row0]:
                n = min(len(old) - s, m)                 # rows shared
                if rows[:n] == old[s:s + n]:
                    k = n
                else:                                    # the equal leading rows
                    k = next(i for i in range(n) if rows[i] != old[s + i])
                if k > keep:
                    keep, shift = k, s
                if keep == n:
                    break
        if keep == m and shift == 0 and len(old) == m:
            tau = self._ff_tau
        else:
            tau = np.empty((m, 4))
            if keep:
                tau[:keep] = self._ff_tau[shift:shift + keep]
            for j in range(keep, m):  # (the rows kept equal rows checked before)
                row = rows[j]
                if not isfinite(sum(row)):      # finite unless a value is not (or overflow)
                    check_reference_row(j, row)  # raises, naming the field and row
                tau[j] = self._tau(row)
        self._ff_rows, self._ff_tau = rows, tau
        if m < N + 1:
            tau = np.concatenate([tau, np.repeat(tau[-1:], N + 1 - m, axis=0)])
        return (0.5 * (tau[:N] + tau[1:])).reshape(-1)

    def _window(self, reference):
        """
        Return reference rows 0..N: positions, velocities, accelerations, and how many are given.

        A window with fewer than N + 1 rows (a shorter preview than the horizon)
        is extended from its last row at constant acceleration; at the end of a
        trajectory (at rest) that holds the final pose. The rows given are
        validated (:meth:`_checked_window`).
        """
        return self._checked_window(reference)[:4]

    def _checked_window(self, reference, full=True):
        """
        :meth:`_window`, and the given rows as lists of 9 floats (y, ydot, yddot).

        Raises ValueError (TypeError for an object that is no window) naming the
        field and the row of a value that is not finite, or the wrong shape, in
        any row the horizon uses: before anything is computed from them.
        Without ``full`` the values are left to :meth:`_feedforward`, which
        checks each row it computes from (the others equal rows it checked).
        """
        N = self._N
        try:
            ry = np.asarray(reference.y, float)
            rv = np.asarray(reference.ydot, float)
            ra = np.asarray(reference.yddot, float)
            m = ry.shape[0]
            k = m if m < N + 1 else N + 1
            given = np.concatenate((ry[:k], rv[:k], ra[:k]), axis=1)   # k rows of 9
            ok = m > 0 and ry.shape == rv.shape == ra.shape and given.shape == (k, 9)
        except (AttributeError, TypeError, ValueError, IndexError):
            ok = False
        if not ok:
            check_reference(reference, N + 1)        # raises, naming what is wrong
            raise ValueError('reference must have y, ydot, yddot of one shape (n, 3)')
        rows = given.tolist()
        # one sum: finite unless a value is not (or the sum overflows: then the rows are looked at)
        if full and not isfinite(sum(map(sum, rows))):
            for i, row in enumerate(rows):
                check_reference_row(i, row)       # raises, naming the field and row
        if m >= N + 1:
            return ry[:N + 1], rv[:N + 1], ra[:N + 1], N + 1, rows
        tau = (np.arange(1, N + 2 - m) * self.dt)[:, None]
        y1, v1, a1 = ry[-1], rv[-1], ra[-1]
        ry = np.vstack([ry, y1 + v1 * tau + 0.5 * a1 * tau ** 2])
        rv = np.vstack([rv, v1 + a1 * tau])
        ra = np.vstack([ra, np.repeat(a1[None], N + 1 - m, axis=0)])
        return ry, rv, ra, m, rows

    def _discretize(self, Xl, dA, dV, Bl, acc, u):
        """
        Phi (6, 6) and Psi [B_c, d] (6, 5) of eq. (3) from the linearisation's floats.

        ``d = xdot - B_c u(k-1)``. Fills the buffer Y = [A_c, B_c, d] dt (its
        constant rows are set once) and takes the Taylor order from the column
        sums of |A_c dt| (:func:`taylor_order`) on floats, then
        :func:`_discretize_taylor`; the same as :func:`discretize`.
        """
        dt = self.dt
        u0, u1, u2, u3 = u
        B0, B1, B2 = Bl
        a0, a1, a2 = acc
        Y = self._Y
        Yf = Y.reshape(-1)
        Yf[33:] = [*dA[0], *dV[0], *B0, a0 - (B0[0] * u0 + B0[1] * u1 + B0[2] * u2 + B0[3] * u3),
                   *dA[1], *dV[1], *B1, a1 - (B1[0] * u0 + B1[1] * u1 + B1[2] * u2 + B1[3] * u3),
                   *dA[2], *dV[2], *B2, a2 - (B2[0] * u0 + B2[1] * u1 + B2[2] * u2 + B2[3] * u3)]
        Y[3:] *= dt
        Yf[10] = Xl[3] * dt
        Yf[21] = Xl[4] * dt
        Yf[32] = Xl[5] * dt
        a, b, c = dA
        d, e, f = dV[0], dV[1], dV[2]
        theta = dt * max(abs(a[0]) + abs(b[0]) + abs(c[0]), abs(a[1]) + abs(b[1]) + abs(c[1]),
                         abs(a[2]) + abs(b[2]) + abs(c[2]),
                         1.0 + abs(d[0]) + abs(e[0]) + abs(f[0]),
                         1.0 + abs(d[1]) + abs(e[1]) + abs(f[1]),
                         1.0 + abs(d[2]) + abs(e[2]) + abs(f[2]))
        if theta > _TAYLOR_MAX_THETA:
            return discretize(Y[:, :6] / dt, Y[:, 6:] / dt, dt)
        p = bisect_left(_THETA_LIMITS, theta) + 1
        if self._c is not None:                  # Horner in C, the same series
            out = np.empty((6, 11))
            self._c.taylor(Y, p, out)
            return out[:, :6], out[:, 6:]
        return _discretize_taylor(Y, 6, p)

    def _make_qp(self):
        if self.formulation == 'dense':
            return _DenseQP(self._N, self._settings)
        if self.formulation == 'null':
            return _NullSpaceQP(self._N, self._lam, self.params['null_penalty'],
                                self._cost_scale, self._settings)
        return _SparseQP(self._N, self.dt, self._cost_scale, self._lam, self._settings)

    def _closed_form(self, G, res, U_ref):
        r"""
        Eq. (7), U (4N,) [N m], in its dual form: 3N equations instead of 4N.

        With U = U_ref + D, (7) is :math:`(G^T G + \lambda I) D = G^T d`,
        :math:`d = (w - f) - G U_{ref}` (3N,), and by the push-through identity
        :math:`(G^T G + \lambda I)^{-1} G^T = G^T (G G^T + \lambda I)^{-1}`:
        :math:`D = G^T z` with :math:`(G G^T + \lambda I) z = d`, solved by
        Cholesky (LAPACK ``dposv``; 3N x 3N instead of 4N x 4N: ~3 against
        ~8 us at N = 10). The same optimum; the small correction D is solved
        for itself, not as the difference of two large U.

        With lambda = 0, G^T G is singular (G (I x n) = 0 for the null vector n
        of the drives), and the limit lambda -> 0+ of (7) is taken: U_ref plus
        the minimum-norm least-squares correction.
        """
        d = res - G @ U_ref
        if self._lam > 0.0 and self._c is not None:
            D = np.empty(G.shape[1])
            if self._c.dual(G, self._lam, d, D) == 0:    # d becomes z; D = G^T z
                return U_ref + D                 # (a failed call leaves d as it was)
        elif self._lam > 0.0:
            K = G @ G.T
            K += self._lam_eye_y
            _, z, fail = dposv(K, d, overwrite_a=1, overwrite_b=1)   # K symmetric
            if fail == 0:
                return U_ref + z @ G
        return U_ref + scipy.linalg.lstsq(G, d, check_finite=False)[0]

    # ------------------------------------------------------------ real-time split
    #: The prepared path is taken only while the measured state is this close
    #: to the predicted one ([m] and [rad] of the pose, [m/s] and [rad/s] of
    #: the velocity): its difference from the full step is second order in
    #: that deviation (see :meth:`prepare`).
    PREPARED_MAX_DEVIATION = (1e-4, 1e-2)

    def prepare(self, reference):
        r"""
        Prepare the next step for ``reference``, its window (real-time iteration).

        Splits the next period's work (like the real-time iteration of
        nonlinear MPC) into what can be done before its state is measured and
        what cannot. Here, after step k, with the window of step k+1: eq. (2)
        is linearised at the state this step's own model predicts,
        :math:`\hat X(k+1) = X(k) + \Gamma u(k) + c`, and u(k); then eq. (3)
        (Phi, Gamma, c), eq. (4)-(5) (G, f, and the free response
        :math:`H = [C \Phi^j]_{j=1..N}`), the feedforward U_ref, and the
        closed form (7) in its dual form (:meth:`_closed_form`) as an affine
        function of the deviation :math:`z_0 = X(k+1) - \hat X(k+1)`:
        :math:`U = U_0 - M z_0` with :math:`U_0 = U_{ref} + G^T K^{-1} d_0`,
        :math:`M = G^T K^{-1} H`, :math:`K = G G^T + \lambda I` (one Cholesky
        factorisation, seven right-hand sides) and :math:`d_0 = w - C\hat X -
        f - G U_{ref}`. The next :meth:`step` with this same window object and
        u(k) applied then only measures z_0 and takes :math:`U_0 - M z_0`:
        one 4N x 6 product and the constraint check. The prediction of
        (4)-(5) is the same linear model in the deviation from
        :math:`\hat X` with z(0) = z_0 instead of 0, so the only difference
        from the full step is where the model is linearised: second order in
        z_0, the one-period prediction error (~1e-12 m without noise). In the
        closed loop of the default trajectory the commands agree with the full
        steps' to 4e-10 N m without noise and 1.5e-5 N m with 1e-7 m noise
        (tests).

        The prepared path is left for the full step when u(k) was not what the
        drives applied (``applied``), z_0 exceeds ``PREPARED_MAX_DEVIATION``,
        the closed form violates a constraint (the QP needs the model at X(k+1)),
        ``solver`` is "qp", or lambda is 0. Changes of parameters, ``reset``
        and a different window object drop it.

        Parameters
        ----------
        reference : ReferenceWindow
            The window the next step will get (row 0 = sample k+1).

        Returns
        -------
        bool
            True when a step was prepared.

        Raises
        ------
        ValueError
            For a window with a value that is not finite in the rows the
            horizon uses (as :meth:`step`), before anything changes (when it
            would prepare: the cases above that do not look at the window return
            False).

        """
        lin = self._lin
        if lin is None or self._solver == 'qp' or not self._lam > 0.0:
            self._prep = None
            return False
        ry, rv, ra, n_real, rows = self._checked_window(reference)   # (raises first)
        self._prep = None
        Xb, Phi0, W0, z0 = lin
        if z0 is not None:                           # after a prepared step: X_hat(k) + Phi z0
            Xb = Xb + Phi0 @ np.asarray(z0, float)
        u = self.last_u
        Xn = Xb + W0[:, :4] @ u + W0[:, 4]          # X_hat(k+1) = X(k) + Gamma u(k) + c
        Xl, ul = Xn.tolist(), u.tolist()
        if not all(map(isfinite, Xl)) or not all(map(isfinite, ul)):
            return False
        try:
            dA, dV, Bl, acc = self.model._linearize_terms(Xl, ul)
        except ModelError:
            return False
        Phi, W = self._discretize(Xl, dA, dV, Bl, acc, ul)
        G, f, H = self._predict.with_free_response(Phi, W)
        U_ref = (self._feedforward(ry, rv, ra, n_real, rows) if self._ff
                 else np.zeros(4 * self._N))
        rhs = np.empty((G.shape[0], 7))
        rhs[:, 0] = (ry[1:] - Xn[:3]).reshape(-1)
        rhs[:, 0] -= f
        rhs[:, 0] -= G @ U_ref                           # d0
        rhs[:, 1:] = H
        if self._c is not None:
            GZ = np.empty((G.shape[1], 7))
            if self._c.dual(G, self._lam, rhs, GZ) != 0:    # G^T K^-1 [d0, H]
                return False
        else:
            K = G @ G.T
            K += self._lam_eye_y
            _, Z, fail = dposv(K, rhs, overwrite_a=1, overwrite_b=1)   # K^-1 [d0, H]
            if fail != 0:
                return False
            GZ = G.T @ Z                                 # (4N, 7)
        p = _Prepared()
        p.ref, p.X, p.u, p.Phi, p.W = reference, Xn, ul, Phi, W
        p.U0 = U_ref + GZ[:, 0]
        p.M = GZ[:, 1:]
        self._prep = p
        return True

    def _prepared_step(self, p, state):
        """Return the step from a _Prepared one, or None when it does not apply (see prepare)."""
        try:
            X = np.asarray(state, float)
        except (TypeError, ValueError):
            return None                      # (the full step says why)
        if X.shape != (6,) or self.last_u.tolist() != p.u:
            return None
        out = self._c_prepared(p, X) if self._c is not None else self._py_prepared(p, X)
        if out is None:
            return None
        u, saturated, z0 = out
        if self._qp is not None:
            self._qp.prev = None
        self._lin = (p.X, p.Phi, p.W, z0)   # X_hat(k+1) + Phi z0 (+ Gamma u + c next)
        info = {'saturated': saturated, 'preload_ok': True, 'solver': 'closed_form',
                'qp_status': None, 'qp_iter': 0, 'prepared': True}
        return self._finish(u, info)

    def _py_prepared(self, p, X):
        """Return the prepared step's (u, saturated, z0) in numpy; None if it does not apply."""
        z0 = X - p.X
        dp, dv = self.PREPARED_MAX_DEVIATION
        # not (a <= b) is also True for NaN: a non-finite state takes the full step (and its error)
        if not (np.abs(z0[:3]).max() <= dp and np.abs(z0[3:]).max() <= dv):
            return None
        U_cf = p.U0 - p.M @ z0
        lb, ub = self._bounds()
        if self._violates(U_cf):
            return None                              # the QP: the full step
        u = _box(U_cf[:4], lb[:4], ub[:4])
        if not np.isfinite(u).all():
            return None
        return u, bool((np.abs(u) >= self._lim_tol).any()), z0

    def _c_prepared(self, p, X):
        """Run :meth:`_py_prepared` in one C call (``_gpc.prepared``; the same to round-off)."""
        lb, ub = self._bounds()
        dp, dv = self.PREPARED_MAX_DEVIATION
        return self._c.prepared(X, p.X, dp, dv, p.U0, p.M, self._lb_tol, self._ub_tol, lb, ub,
                                self._lim_tol)

    # ------------------------------------------------------------ the law
    def step(self, state, reference):
        """
        Torques u(k) (4,) [N m]: the first input of the optimum of (6).

        After :meth:`prepare` with this ``reference`` object: the prepared
        path where it applies (``last_info["prepared"]``), else the full step.

        Raises ValueError, before anything changes, for a state that is not 6
        finite numbers or a reference window with a value that is not finite
        in rows 0..N (the rows the horizon uses; the message names the field
        and row), and the model's ModelError for a pose it cannot compute.
        """
        p = self._prep
        if p is not None and reference is p.ref:   # (its window validated by prepare)
            # None, changing nothing, where it does not apply: also for a state that
            # is not finite (outside PREPARED_MAX_DEVIATION), which the full step refuses
            u = self._prepared_step(p, state)
            if u is not None:
                self._prep = None
                return u
        # The full step's inputs are validated before anything changes (ValueError
        # naming them): the state, the window's shape and (by _feedforward when it
        # runs, on the rows it computes from) its values.
        Xl = check_floats(state, 6, 'state')
        ry, rv, ra, n_real, rows = self._checked_window(reference, full=not self._ff)
        X = np.asarray(state, float)
        N = self._N
        lam = self._lam
        u_lin = self.last_u
        # Eq. (2) linearised at X(k), u(k-1): Xdot ~ xdot + A_c (X - X(k)) + B_c (u - u(k-1)),
        # on Python floats (model._linearize_terms: the lower blocks of A_c and B_c, a).
        u0, u1, u2, u3 = _floats(u_lin, 4, 'u(k-1)')
        dA, dV, Bl, acc = self.model._linearize_terms(Xl, [u0, u1, u2, u3])
        if self._anti and self.resolver.signs is None:
            self.resolver.fix_signs(self.model.null_space(X[:3]))
        # Eq. (3), exact at dt, in the deviation z = X - X(k) (z(0) = 0):
        # z(j+1) = Phi z(j) + Gamma u(j) + c,  c = Psi (xdot - B_c u(k-1)), from
        # Y = [A_c, B_c, xdot - B_c u(k-1)] dt (6, 11); xdot - B_c u(k-1) = (ydot, f(y, ydot)).
        Phi, W = self._discretize(Xl, dA, dV, Bl, acc, (u0, u1, u2, u3))
        Gamma, c = W[:, :4], W[:, 4]
        # Eq. (4)-(5): y_hat - C X(k) = G U + f over k+1..k+N.
        G, f = self._predict.from_block(Phi, W)
        res = (ry[1:] - X[:3]).reshape(-1)               # w - C X(k) ...
        res -= f                                         # ... - f: w - y_hat(U = 0)
        U_ref = self._feedforward(ry, rv, ra, n_real, rows) if self._ff else np.zeros(4 * N)
        # (a state or reference pose the model cannot compute raised by now: nothing changed)
        self._prep = self._lin = None
        lb, ub = self._bounds()
        # Eq. (6)-(7): (G^T G + lambda I) U = G^T (w - f) + lambda U_ref.
        U_cf = self._closed_form(G, res, U_ref)
        viol = self._violates(U_cf)
        info = {'saturated': False, 'preload_ok': True, 'solver': 'closed_form',
                'qp_status': None, 'qp_iter': 0, 'prepared': False}
        if self._solver == 'qp' or (self._solver == 'auto' and viol):
            if self._qp is None:
                self._qp = self._make_qp()
            if isinstance(self._qp, _NullSpaceQP):
                P = r = None                   # it builds its own, 3N x 3N
            else:
                P = G.T @ G
                r = G.T @ res
                if lam > 0.0:
                    P += self._lam_eye_u
                    r += lam * U_ref
            ctx = _Step()
            ctx.G, ctx.res = G, res
            ctx.Phi, ctx.Gamma, ctx.c = Phi, Gamma, c
            # The reference states relative to X(k): only the sparse form uses them.
            ctx.R = (np.concatenate((ry - X[:3], rv - X[3:]), axis=1)
                     if isinstance(self._qp, _SparseQP) else None)
            ctx.U_ref, ctx.U_cf, ctx.P, ctx.r = U_ref, U_cf, P, r
            ctx.scale, ctx.lb, ctx.ub = self._cost_scale, lb, ub
            ctx.null_w = 0.0
            rho = self.params['null_penalty']
            if P is None:
                ctx.null = _null_3x4(list(zip(*Bl)))       # null vector of B(y), floats
            elif rho < 1.0 and lam > 0.0:
                # lambda (I - (1 - rho) n n^T) on each block: G (I x n) = 0, so the
                # unconstrained optimum (7) is the same, only the QP changes.
                n = np.array(_null_3x4(list(zip(*Bl))))         # null vector of B(y)
                w_n = lam * (1.0 - rho)
                idx = self._block_index
                P.reshape(N, 4, N, 4)[idx, :, idx, :] -= w_n * np.outer(n, n)
                r -= w_n * ((U_ref.reshape(N, 4) @ n)[:, None] * n).reshape(-1)
                ctx.null, ctx.null_w = n, w_n
            try:
                U, status, iters = self._qp.solve(ctx)
            except (ValueError, RuntimeError) as exc:   # OSQP refused the data
                U, status, iters = U_cf, f'error: {exc}', 0
                self._qp = None                          # set up afresh next time
            info.update(solver='qp', qp_status=status, qp_iter=iters)
            if status in _QP_OK and np.all(np.isfinite(U[:4])):
                # The box holds to OSQP's primal tolerance; project onto it.
                u = _box(U[:4], lb[:4], ub[:4])
            else:
                u = _box(U_cf[:4], lb[:4], ub[:4])
                info['saturated'] = True
        else:
            u = _box(U_cf[:4], lb[:4], ub[:4])
            info['saturated'] = viol
            if self._qp is not None:
                self._qp.prev = None        # its last solution is stale now
        if not np.isfinite(u).all():
            fallback = U_ref[:4] if np.isfinite(U_ref[:4]).all() else self.last_u
            u = _box(np.nan_to_num(fallback), lb[:4], ub[:4])
            info['saturated'] = True
        if (np.abs(u) >= self._lim_tol).any():
            info['saturated'] = True
        # u lies in the box [lb, ub], which holds the preload in anti_backlash
        # mode: preload_ok is True by construction (kept for the interface).
        u = self._finish(u, info)
        self._lin = (X, Phi, W, None)            # for prepare: X_hat(k+1) = X + Gamma u + c
        return u
