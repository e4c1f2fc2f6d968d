"""Redundancy resolution: which of the torques that give an acceleration to apply.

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
constraints the torques are clipped to the limits, and the result says so
(``saturated``, ``preload_ok``): never silently.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RedundancyResolver", "min_norm_and_null"]


def min_norm_and_null(A, b):
    """Minimum-norm solution and null vector of the full-rank system A u = b.

    Parameters
    ----------
    A : (3, 4) ndarray
    b : (3,) ndarray

    Returns
    -------
    u0 : (4,) ndarray
        Minimum-norm solution (orthogonal to the null space).
    n : (4,) ndarray
        Unit null vector of A.

    Raises
    ------
    np.linalg.LinAlgError
        When A is rank deficient.
    """
    Q, R = np.linalg.qr(A.T, mode="complete")       # A^T = Q R, R (4, 3) upper
    R1 = R[:3]
    d = np.abs(np.diag(R1))
    if d.min() <= 1e-12 * d.max():
        raise np.linalg.LinAlgError("A is rank deficient: the pose is singular")
    # R1^T z = b (lower triangular), u0 = Q_1 z.
    z = np.empty(3)
    z[0] = b[0] / R1[0, 0]
    z[1] = (b[1] - R1[0, 1] * z[0]) / R1[1, 1]
    z[2] = (b[2] - R1[0, 2] * z[0] - R1[1, 2] * z[1]) / R1[2, 2]
    return Q[:, :3] @ z, Q[:, 3]


def _interval(coef, rhs, lo=-np.inf, hi=np.inf):
    """The interval of alpha with coef_i * alpha >= rhs_i for all i.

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
    """Resolve ``A u = b`` (3 x 4) for the drive torques.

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
        if mode not in ("min_energy", "anti_backlash"):
            raise ValueError(f"redundancy must be min_energy or anti_backlash, got {mode!r}")
        self.mode = mode
        self.preload = float(preload)
        self.limit = np.asarray(torque_limit, float).reshape(4)
        self.signs = None if signs is None else np.sign(np.asarray(signs, float))
        self.orientation = 1.0 if orientation >= 0 else -1.0

    def fix_signs(self, null_vector):
        """Fix each drive's anti-backlash sign from a null vector (4,)."""
        n = np.asarray(null_vector, float)
        if np.any(np.abs(n) < 1e-9):
            raise ValueError(f"null vector {n} has a zero entry: a drive cannot be preloaded")
        self.signs = self.orientation * np.sign(n)

    def resolve(self, A, b):
        """Torques (4,) [N m] with ``A u = b`` as the mode asks, and a report.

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
        """Choose u = u0 + alpha n for a min-norm u0 (4,) and null vector n (4,)."""
        lim = self.limit
        # Box: -lim <= u0 + alpha n <= lim.
        lo, hi = _interval(np.concatenate([-n, n]),
                           np.concatenate([u0 - lim, -lim - u0]))
        preload_ok = True
        if self.mode == "anti_backlash":
            if self.signs is None:
                self.fix_signs(n)
            if self.signs @ n < 0:
                n = -n
                lo, hi = -hi, -lo
            plo, phi_ = _interval(self.signs * n, self.preload - self.signs * u0, lo, hi)
            if plo <= phi_:
                lo, hi = plo, phi_
            else:
                preload_ok = False
        if lo <= hi:
            alpha = min(max(0.0, lo), hi)
            u = u0 + alpha * n
            # Round-off can leave u a hair beyond a bound it sits on.
            u = np.clip(u, -lim, lim)
            saturated = False
        else:
            # No alpha satisfies the limits: the demanded acceleration cannot be
            # produced. Take the alpha that least exceeds them, then clip.
            with np.errstate(divide="ignore", invalid="ignore"):
                cand = np.concatenate([(lim - u0) / n, (-lim - u0) / n])
            cand = cand[np.isfinite(cand)]
            excess = [np.max(np.abs(u0 + a * n) - lim) for a in cand]
            alpha = float(cand[int(np.argmin(excess))]) if len(cand) else 0.0
            u = np.clip(u0 + alpha * n, -lim, lim)
            saturated = True
        if self.mode == "anti_backlash" and preload_ok:
            preload_ok = bool(np.all(self.signs * u >= self.preload - 1e-9))
        return u, {"saturated": saturated, "preload_ok": preload_ok, "alpha": alpha, "null": n}
