"""Inverse dynamics control (IDC), the paper's eq. (8)-(14), in tracking form."""

from __future__ import annotations

from math import isfinite

from redpar_ros.controllers.base import check_floats, check_reference, Controller, ParamSpec
from redpar_ros.controllers.redundancy import min_norm_and_null_for

__all__ = ['IDC']


class IDC(Controller):
    r"""
    Inverse dynamics control with feedforward of the desired acceleration.

    The robot, eq. (8): :math:`\ddot y = f(y, \dot y) + B(y) u`. The law (10)
    :math:`B(y) u = q - f(y, \dot y)` with the new input (11), written for
    tracking as in (13)-(14):

    .. math::

        q = \ddot y_d + K_D (\dot y_d - \dot y) + K_P (y_d - y)

    so that the aberration obeys (14),
    :math:`\ddot{\tilde y} + K_D \dot{\tilde y} + K_P \tilde y = 0`.
    ``B`` is 3 x 4, so ``B u = q - f`` is solved by orthogonal-triangular
    decomposition for minimum energy or with the anti-backlash preload
    (:mod:`redpar_ros.controllers.redundancy`).

    Parameters (``PARAMS``): ``kp`` (3,) [1/s^2] and ``kd`` (3,) [1/s], the
    diagonals of K_P and K_D (Tab. 1: 18000 and 400); a scalar sets all three.
    ``feedforward`` chooses the desired acceleration over the held sample:
    ``sample`` uses yddot_d(k); ``zoh`` the mean of samples k and k+1, which
    removes the half-period lag of the zero-order hold.

    :meth:`held_step` is the same law with the gains scaled to a longer hold
    (the loop's answer to a state that comes after skipped periods,
    :class:`redpar_ros.loop.ControlLoop`).
    """

    name = 'idc'
    PARAMS = {
        'kp': ParamSpec((18000.0,) * 3, 'diagonal of K_P [1/s^2]', lo=0.0, hi=1e8,
                        length=3, broadcast=True),
        'kd': ParamSpec((400.0,) * 3, 'diagonal of K_D [1/s]', lo=0.0, hi=1e5,
                        length=3, broadcast=True),
        'feedforward': ParamSpec('zoh', 'desired acceleration over the held sample',
                                 choices=('sample', 'zoh')),
    }

    def _configure(self):
        self._kp = tuple(float(v) for v in self.params['kp'])
        self._kd = tuple(float(v) for v in self.params['kd'])
        self._zoh = self.params['feedforward'] == 'zoh'
        self._min_norm = min_norm_and_null_for(self.model)   # in C where the model is

    def step(self, state, reference):
        """
        Torques (4,) [N m]: eq. (10), (11) in tracking form, redundancy resolved.

        Parameters
        ----------
        state : (6,) array_like
            X = (y, ydot) [m, m, rad, m/s, m/s, rad/s]
        reference : ReferenceWindow
            y, ydot, yddot (n, 3), sample 0 = now; rows 0 and (``zoh``) 1 must
            be finite

        Raises
        ------
        ValueError
            Naming the state or the reference's field and row (wrong shape, not
            finite), before anything is computed.

        """
        return self._law(state, reference, self._kp, self._kd)

    def held_step(self, state, reference, hold):
        r"""
        Torques (4,) [N m] for a torque the drives will hold for ``hold`` [s].

        Eq. (14)'s aberration dynamics, sampled with a zero-order hold of
        period T, are stable only while :math:`K_D T < 2` (T = 5 ms at Tab. 1's
        :math:`K_D` = 400/s; at 10 ms the aberration grows 3.5 times per
        sample). For ``hold`` = T longer than :math:`1 / \max K_D` the gains
        are scaled, :math:`K_D s` and :math:`K_P s^2` with
        :math:`s = 1 / (T \max K_D)`: the damping ratio is kept, and the
        sampled loop's spectral radius is 0.88 at any T (Tab. 1's ratio
        :math:`K_P / K_D^2`). Shorter holds: :meth:`step`, bit for bit.
        """
        kd = max(self._kd)
        if not kd * hold > 1.0:
            return self._law(state, reference, self._kp, self._kd)
        s = 1.0 / (kd * hold)
        return self._law(state, reference, tuple(v * s * s for v in self._kp),
                         tuple(v * s for v in self._kd))

    def _law(self, state, reference, kp, kd):
        # The inputs are validated before anything is computed from them: the state,
        # and the reference's rows used (one sum: finite unless a value is not;
        # check_reference names the field and row, cheaper than checking each value)
        y0, y1, y2, v0, v1, v2 = check_floats(state, 6, 'state')
        rows = 2 if self._zoh else 1
        try:
            p0, p1, p2 = reference.y[0].tolist()
            w0, w1, w2 = reference.ydot[0].tolist()
            a0, a1, a2 = reference.yddot[0].tolist()
            total = p0 + p1 + p2 + w0 + w1 + w2 + a0 + a1 + a2
            if rows > 1 and len(reference.yddot) > 1:
                n0, n1, n2 = reference.yddot[1].tolist()
                total += n0 + n1 + n2
                a0, a1, a2 = 0.5 * (a0 + n0), 0.5 * (a1 + n1), 0.5 * (a2 + n2)
        except (AttributeError, IndexError, TypeError, ValueError):
            check_reference(reference, rows)  # raises, naming what is wrong
            raise
        if not isfinite(total):
            check_reference(reference, rows)  # raises (unless the sum overflowed)
        q0 = a0 + kd[0] * (w0 - v0) + kp[0] * (p0 - y0)                 # eq. (11), (13)
        q1 = a1 + kd[1] * (w1 - v1) + kp[1] * (p1 - y1)
        q2 = a2 + kd[2] * (w2 - v2) + kp[2] * (p2 - y2)
        Jq, Mv, h, G = self.model._fast_terms((y0, y1, y2), (v0, v1, v2))
        # B u = q - f  <=>  R^T T u = M q + R^T M Rdot ydot - R^T g   (eq. (8), (10))
        m00, m01, m02, m11, m12, m22 = Mv
        b = (m00 * q0 + m01 * q1 + m02 * q2 + h[0] - G[0],
             m01 * q0 + m11 * q1 + m12 * q2 + h[1] - G[1],
             m02 * q0 + m12 * q1 + m22 * q2 + h[2] - G[2])
        u0, n = self._min_norm(list(zip(*Jq)), b)    # R^T T = Jq^T (3, 4)
        u, info = self.resolver.resolve_floats(u0, n)
        return self._finish(u, info)
