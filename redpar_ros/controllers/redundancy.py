"""
Redundancy resolution: which of the torques that give an acceleration to apply.

The robot has one drive more than degrees of freedom, so a control law that
asks for ``A u = b`` with ``A`` of shape (3, 4) (IDC: ``B u = b``, SMC:
``C B u = b``) leaves a one-dimensional family ``u = u0 + alpha n`` with ``u0``
the minimum-norm solution and ``n`` the unit null vector of A.

* ``min_energy``: ``u0`` itself, computed by orthogonal-triangular
  decomposition (Lawson & Hanson, the paper's [5]): ``A^T = Q R``,
  ``u0 = Q_1 R_1^{-T} b``, ``n`` the last column of the complete Q.
* ``anti_backlash``: every drive keeps the sign ``sigma_i`` the null space gives
  it, at least ``preload`` away from zero: ``sigma_i u_i >= preload``, at the
  least extra energy: ``alpha`` is the value nearest 0 in the interval those
  constraints allow (``||u||^2 = ||u0||^2 + alpha^2`` since ``u0`` is orthogonal
  to ``n``).

Torque limits ``|u_i| <= limit_i`` restrict alpha too. When no alpha meets all
constraints the result says so, never silently: when the limits cannot be met
(``saturated``: ``A u = b`` no longer holds) alpha is the one that exceeds them
least and the torques are clipped to them; when the limits can be met but not
the preload with them (``preload_ok`` False) alpha is the one within the limits
that keeps the weakest drive's signed torque ``sigma_i u_i`` highest.
"""

from __future__ import annotations

from math import inf, isfinite, sqrt

import numpy as np

from redpar_ros.model import _dynamics  # the model's C twin (or None), also holding this one's

__all__ = ['RedundancyResolver', 'min_norm_and_null', 'min_norm_and_null_floats',
           'min_norm_and_null_for']


def min_norm_and_null(A, b):
    """
    Minimum-norm solution and null vector of the full-rank system A u = b.

    Orthogonal-triangular decomposition (Lawson & Hanson, the paper's [5]):
    three Householder reflections give ``A^T = Q R`` with ``R_1`` (3, 3) upper
    triangular; ``R_1^T z = b`` by forward substitution, ``u0 = Q_1 z`` and
    ``n = Q e_4`` (the last column of the complete Q), with Q applied as its
    reflections, never formed. Written on Python floats: with a 4 x 3 matrix
    numpy's per-call overhead costs several times the arithmetic (this is
    ~4x faster than ``np.linalg.qr``; the tests compare both).

    Parameters
    ----------
    A : (3, 4) array_like
        Rows of the system (e.g. B(y) of eq. (8) or C B of eq. (25)).
    b : (3,) array_like
        Right-hand side of the system.

    Returns
    -------
    u0 : (4,) ndarray
        Minimum-norm solution (orthogonal to the null space).
    n : (4,) ndarray
        Unit null vector of A (its sign is that of the QR; callers that need
        a sign pattern fix it).

    Raises
    ------
    np.linalg.LinAlgError
        When A is rank deficient.

    """
    u0, n = min_norm_and_null_floats(_rows(A), _vec3(b))
    return np.array(u0), np.array(n)


def _rows(A):
    if isinstance(A, np.ndarray):
        if A.shape != (3, 4):
            raise ValueError(f'A must have shape (3, 4), got {A.shape}')
        return A.tolist()
    return [[float(v) for v in row] for row in A]


def _vec3(b):
    return b.tolist() if isinstance(b, np.ndarray) else [float(v) for v in b]


def min_norm_and_null_floats(A, b):
    """
    :func:`min_norm_and_null` on floats: A as 3 rows of 4 floats, b 3 floats.

    Returns (u0, n) as lists of 4 floats. The columns of ``A^T`` are the rows
    of A; reflection j maps column j's entries j..3 onto ``r_jj e_j``.
    """
    c0 = list(A[0])
    c1 = list(A[1])
    c2 = list(A[2])
    # -- reflection 0 on rows 0..3: v0 = x - r00 e0, H0 = I - t0 v0 v0^T
    x0, x1, x2, x3 = c0
    nrm = sqrt(x0 * x0 + x1 * x1 + x2 * x2 + x3 * x3)
    r00 = -nrm if x0 >= 0.0 else nrm
    v0 = (x0 - r00, x1, x2, x3)
    vv = v0[0] * v0[0] + x1 * x1 + x2 * x2 + x3 * x3
    t0 = 2.0 / vv if vv > 0.0 else 0.0
    s = t0 * (v0[0] * c1[0] + x1 * c1[1] + x2 * c1[2] + x3 * c1[3])
    c1 = [c1[0] - s * v0[0], c1[1] - s * x1, c1[2] - s * x2, c1[3] - s * x3]
    s = t0 * (v0[0] * c2[0] + x1 * c2[1] + x2 * c2[2] + x3 * c2[3])
    c2 = [c2[0] - s * v0[0], c2[1] - s * x1, c2[2] - s * x2, c2[3] - s * x3]
    r01, r02 = c1[0], c2[0]
    # -- reflection 1 on rows 1..3
    x1, x2, x3 = c1[1], c1[2], c1[3]
    nrm = sqrt(x1 * x1 + x2 * x2 + x3 * x3)
    r11 = -nrm if x1 >= 0.0 else nrm
    w1 = x1 - r11
    vv = w1 * w1 + x2 * x2 + x3 * x3
    t1 = 2.0 / vv if vv > 0.0 else 0.0
    v1 = (w1, x2, x3)
    s = t1 * (w1 * c2[1] + x2 * c2[2] + x3 * c2[3])
    c2 = [c2[0], c2[1] - s * w1, c2[2] - s * x2, c2[3] - s * x3]
    r12 = c2[1]
    # -- reflection 2 on rows 2..3
    x2, x3 = c2[2], c2[3]
    nrm = sqrt(x2 * x2 + x3 * x3)
    r22 = -nrm if x2 >= 0.0 else nrm
    w2 = x2 - r22
    vv = w2 * w2 + x3 * x3
    t2 = 2.0 / vv if vv > 0.0 else 0.0
    d0, d1, d2 = abs(r00), abs(r11), abs(r22)
    dmax = max(d0, d1, d2)
    if not (min(d0, d1, d2) > 1e-12 * dmax) or not isfinite(dmax):
        raise np.linalg.LinAlgError('A is rank deficient: the pose is singular')
    # R1^T z = b (lower triangular)
    z0 = b[0] / r00
    z1 = (b[1] - r01 * z0) / r11
    z2 = (b[2] - r02 * z0 - r12 * z1) / r22
    # u0 = H0 H1 H2 (z0, z1, z2, 0) and n = H0 H1 H2 e3, right to left.
    u = [z0, z1, z2, 0.0]
    n = [0.0, 0.0, 0.0, 1.0]
    for vec in (u, n):
        s = t2 * (w2 * vec[2] + x3 * vec[3])
        vec[2] -= s * w2
        vec[3] -= s * x3
        s = t1 * (v1[0] * vec[1] + v1[1] * vec[2] + v1[2] * vec[3])
        vec[1] -= s * v1[0]
        vec[2] -= s * v1[1]
        vec[3] -= s * v1[2]
        s = t0 * (v0[0] * vec[0] + v0[1] * vec[1] + v0[2] * vec[2] + v0[3] * vec[3])
        vec[0] -= s * v0[0]
        vec[1] -= s * v0[1]
        vec[2] -= s * v0[2]
        vec[3] -= s * v0[3]
    return u, n


def _min_norm_and_null_c(A, b):
    """:func:`min_norm_and_null_floats` in C (the same floats); its error where C cannot."""
    r = _dynamics.min_norm_null(A, b)
    return r if r is not None else min_norm_and_null_floats(A, b)


def min_norm_and_null_for(model):
    """
    Return :func:`min_norm_and_null_floats` for a controller of ``model``.

    Its C twin (``redpar_ros._dynamics.min_norm_null``: the same expressions,
    the same floats, ~10 times faster) where the model runs its hot path in C
    (``model.accelerated``), else the Python.
    """
    return _min_norm_and_null_c if model.accelerated else min_norm_and_null_floats


def _max_min_alpha(slopes, margins, lo, hi):
    """
    Return the alpha in [lo, hi] that maximises min_i (margins_i + alpha slopes_i).

    The least of four lines is concave and piecewise linear, so its maximum is
    at an end of the interval or where two lines cross; of several maxima the
    one nearest 0 (the least energy). ``lo``, ``hi`` finite, ``lo <= hi``.
    """
    cand = [lo, hi, min(max(0.0, lo), hi)]
    for i in range(4):
        for j in range(i + 1, 4):
            ds = slopes[i] - slopes[j]
            if abs(ds) > 1e-15:
                x = (margins[j] - margins[i]) / ds
                if lo <= x <= hi:
                    cand.append(x)
    values = [min(m + x * c for m, c in zip(margins, slopes)) for x in cand]
    best = max(values)
    return min((x for x, v in zip(cand, values) if v >= best - 1e-12), key=abs)


def _interval(coef, rhs, lo=-inf, hi=inf):
    """
    Return the interval of alpha with coef_i * alpha >= rhs_i for all i.

    Returns (lo, hi); lo > hi when empty.
    """
    for c, r in zip(coef, rhs):
        if c > 1e-15:
            lo = max(lo, r / c)
        elif c < -1e-15:
            hi = min(hi, r / c)
        elif r > 1e-12:
            return 1.0, -1.0
    return lo, hi


class RedundancyResolver:
    """
    Resolve ``A u = b`` (3 x 4) for the drive torques.

    Parameters
    ----------
    mode : {"min_energy", "anti_backlash"}
    preload : float [N m]
        Least torque magnitude of every drive in anti_backlash mode.
    torque_limit : (4,) array_like [N m]
    signs : (4,) array_like of +1/-1, optional
        The drive torque signs for anti_backlash; fixed from the null space at
        the first pose by :meth:`fix_signs` when not given.
    orientation : +1 or -1
        Which of the two sign patterns the null space allows: that of the null
        vector (drive_1 positive, :meth:`RobotModel.null_space`) or its opposite.

    """

    def __init__(self, mode, preload, torque_limit, signs=None, orientation=1):
        if mode not in ('min_energy', 'anti_backlash'):
            raise ValueError(f'redundancy must be min_energy or anti_backlash, got {mode!r}')
        self.mode = mode
        self.preload = float(preload)
        self.limit = np.asarray(torque_limit, float).reshape(4)
        self._lim = self.limit.tolist()
        self.signs = None if signs is None else np.sign(np.asarray(signs, float))
        self.orientation = 1.0 if orientation >= 0 else -1.0

    def fix_signs(self, null_vector):
        """
        Fix each drive's anti-backlash sign from a null vector (4,) of either sign.

        The pattern is that of the null vector with drive_1 positive
        (:meth:`RobotModel.null_space`'s), or its opposite for ``orientation`` -1.
        """
        n = np.asarray(null_vector, float)
        if np.any(np.abs(n) < 1e-9):
            raise ValueError(f'null vector {n} has a zero entry: a drive cannot be preloaded')
        signs = np.sign(n)
        if signs[0] < 0.0:  # the null vector's own sign is arbitrary (a QR's, say)
            signs = -signs  # the pattern is that of drive_1 positive (orientation 1)
        self.signs = self.orientation * signs

    def resolve(self, A, b):
        """
        Torques (4,) [N m] with ``A u = b`` as the mode asks, and a report.

        Returns
        -------
        u : (4,) ndarray [N m]
        info : dict
            ``saturated`` (a limit was hit and A u = b no longer holds),
            ``preload_ok`` (anti_backlash constraints met), ``alpha`` (the
            null-space component), ``null`` (4,) the null vector used.

        """
        u0, n = min_norm_and_null(A, b)
        return self.resolve_family(u0, n)

    def resolve_family(self, u0, n):
        """
        Choose u = u0 + alpha n for a min-norm u0 (4,) and null vector n (4,).

        ``u0`` and ``n`` are arrays or sequences of 4 floats. Returns
        (u (4,) ndarray [N m], info) as :meth:`resolve`.
        """
        u, info = self.resolve_floats(u0, n)
        return np.array(u), info

    def resolve_floats(self, u0, n):
        """
        :meth:`resolve_family` on Python floats: u is returned as a list of 4 floats.

        Python floats are cheaper than numpy for 4 entries.
        """
        u0 = u0.tolist() if isinstance(u0, np.ndarray) else [float(v) for v in u0]
        n = n.tolist() if isinstance(n, np.ndarray) else [float(v) for v in n]
        lim = self._lim
        # Box: -lim <= u0 + alpha n <= lim, as an interval of alpha.
        lo, hi = -inf, inf
        for a, v, m in zip(u0, n, lim):
            if v > 1e-15:
                t = (-m - a) / v
                if t > lo:
                    lo = t
                t = (m - a) / v
                if t < hi:
                    hi = t
            elif v < -1e-15:
                t = (m - a) / v
                if t > lo:
                    lo = t
                t = (-m - a) / v
                if t < hi:
                    hi = t
            elif abs(a) - m > 1e-12:
                lo, hi = 1.0, -1.0
                break
        preload_ok = True
        anti = self.mode == 'anti_backlash'
        if anti:
            if self.signs is None:
                self.fix_signs(n)
            sg = self.signs.tolist()
            if sg[0] * n[0] + sg[1] * n[1] + sg[2] * n[2] + sg[3] * n[3] < 0.0:
                n = [-v for v in n]
                lo, hi = -hi, -lo
            pre = self.preload
            slopes = [g * v for g, v in zip(sg, n)]
            margins = [g * a for g, a in zip(sg, u0)]  # sigma_i u_i at alpha = 0
            plo, phi_ = _interval(slopes, [pre - m for m in margins], lo, hi)
            if plo <= phi_:
                lo, hi = plo, phi_
            else:
                preload_ok = False
                if lo <= hi:  # within the limits: the weakest drive's preload at its best
                    lo = hi = _max_min_alpha(slopes, margins, lo, hi)
        if lo <= hi:
            alpha = min(max(0.0, lo), hi)
            # Round-off can leave u a hair beyond a bound it sits on: clip.
            u = [min(max(a + alpha * v, -m), m) for a, v, m in zip(u0, n, lim)]
            saturated = False
        else:
            # No alpha satisfies the limits: the demanded acceleration cannot be
            # produced. Take the alpha that least exceeds them, then clip.
            cand = [(s * m - a) / v for s in (1.0, -1.0)
                    for a, v, m in zip(u0, n, lim) if v != 0.0]
            best, alpha = inf, 0.0
            for c in cand:
                excess = max(abs(a + c * v) - m for a, v, m in zip(u0, n, lim))
                if excess < best:
                    best, alpha = excess, c
            u = [min(max(a + alpha * v, -m), m) for a, v, m in zip(u0, n, lim)]
            saturated = True
        if anti and preload_ok:
            floor = self.preload - 1e-9
            preload_ok = all(g * x >= floor for g, x in zip(sg, u))
        return u, {'saturated': saturated, 'preload_ok': preload_ok,
                   'alpha': alpha, 'null': np.array(n)}
