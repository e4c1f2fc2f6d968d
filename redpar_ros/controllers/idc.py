"""Inverse dynamics control (IDC), the paper's eq. (8)-(14), in tracking form."""

from __future__ import annotations

import numpy as np

from redpar_ros.controllers.base import Controller, ParamSpec
from redpar_ros.controllers.redundancy import min_norm_and_null

__all__ = ["IDC"]


class IDC(Controller):
    r"""Inverse dynamics control with feedforward of the desired acceleration.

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
    """

    name = "idc"
    PARAMS = {
        "kp": ParamSpec((18000.0,) * 3, "diagonal of K_P [1/s^2]", lo=0.0, hi=1e8,
                        length=3, broadcast=True),
        "kd": ParamSpec((400.0,) * 3, "diagonal of K_D [1/s]", lo=0.0, hi=1e5,
                        length=3, broadcast=True),
        "feedforward": ParamSpec("zoh", "desired acceleration over the held sample",
                                 choices=("sample", "zoh")),
    }

    def _configure(self):
        self._kp = np.array(self.params["kp"])
        self._kd = np.array(self.params["kd"])
        self._zoh = self.params["feedforward"] == "zoh"

    def step(self, state, reference):
        """Torques (4,) [N m]: eq. (10), (11) in tracking form, redundancy resolved."""
        X = self._check_state(state)
        y, yd = X[:3], X[3:]
        yref, vref, aref = reference.y[0], reference.ydot[0], reference.yddot[0]
        if self._zoh and len(reference.yddot) > 1:
            aref = 0.5 * (aref + reference.yddot[1])
        q = aref + self._kd * (vref - yd) + self._kp * (yref - y)       # eq. (11), (13)
        Jq, Mv, h, G = self.model._fast_terms(y.tolist(), yd.tolist())
        # B u = q - f  <=>  R^T T u = M q + R^T M Rdot ydot - R^T g   (eq. (8), (10))
        m00, m01, m02, m11, m12, m22 = Mv
        b = np.array([m00 * q[0] + m01 * q[1] + m02 * q[2] + h[0] - G[0],
                      m01 * q[0] + m11 * q[1] + m12 * q[2] + h[1] - G[1],
                      m02 * q[0] + m12 * q[1] + m22 * q[2] + h[2] - G[2]])
        u0, n = min_norm_and_null(np.array(Jq).T, b)
        u, info = self.resolver.resolve_family(u0, n)
        return self._finish(u, info)
