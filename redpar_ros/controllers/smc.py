"""Discrete sliding mode control with perturbation estimation, eq. (15)-(28)."""

from __future__ import annotations

from math import exp, isfinite

import numpy as np
from redpar_ros.controllers.base import check_floats, check_reference, Controller, ParamSpec
from redpar_ros.controllers.redundancy import min_norm_and_null_for
from redpar_ros.model import _chol3, _chol_solve3

__all__ = ['SMC']


class SMC(Controller):
    r"""
    Sliding mode control with perturbation estimation (SMCPE, the paper's [4]).

    * Taylor discretisation (16)-(17) of (15) with period :math:`\delta`:
      :math:`X(k+1) = A(X(k)) + B(X(k)) u(k)`,
      :math:`A = [y + \delta \dot y + \tfrac{\delta^2}{2} f;\ \dot y + \delta f]`,
      :math:`B = [\tfrac{\delta^2}{2} g;\ \delta g]` with f, g = B(y) of eq. (8).
    * Sliding surface (23): :math:`s = C e`, :math:`e = X - X_d`,
      :math:`C = \mathrm{diag}(C^i)`, :math:`C^i = [c_1, c_2]` on the position and
      velocity of coordinate i (Jury polynomial, Tab. 1: [110, 10]).
    * Reaching law (22): :math:`s(k+1) = e^{-P\delta} s(k) - K\,\mathrm{sign}(s(k))`.
    * Perturbation estimate (26):
      :math:`\Psi(k-1) = X(k) - A(k-1) - B(k-1) u(k-1)`, used for
      :math:`\Psi(k)`.
    * Gain (28): :math:`K = \mathrm{diag}(\eta\, C |\Psi(k-1)|)`.
    * Law (25): :math:`C B(k) u(k) = -\{C[A(k) + \Psi(k) - X_d(k+1)]
      - e^{-P\delta} s(k) + K \mathrm{sign}(s(k))\}`, a 3 x 4 system solved for
      minimum energy or anti-backlash.

    Parameters: ``P`` [1/s] damping of the reaching law, ``eta`` the gain
    coefficient, ``jury`` = [c_1, c_2] [1/s, 1] (Tab. 1: 8, 1.25, [110, 10]).

    ``psi_filter`` (beta) smooths the perturbation estimate,
    :math:`\Psi_f(k) = \beta \Psi_f(k-1) + (1 - \beta) \Psi(k-1)`. The paper
    uses (26) as it stands (beta = 0) and notes that it holds while the
    perturbation varies slowly against the sampling; measurement noise does
    not, and with beta = 0 the estimate feeds the noise straight back. The
    default beta = 0.5 halves that (1e-7 m noise: 2.2 um RMS with 0, 0.9 um
    with 0.5) and also tracks a +20 % payload better (0.17 um RMS with 0.5
    against 0.78 um with 0).
    """

    name = 'smc'
    PARAMS = {
        'P': ParamSpec(8.0, 'damping of the reaching law (22) [1/s]', lo=0.0, hi=1e5,
                       lo_open=True),
        'eta': ParamSpec(1.25, 'gain coefficient of K, eq. (28)', lo=0.0, hi=100.0),
        'jury': ParamSpec((110.0, 10.0), 'Jury polynomial C^i = [c_1, c_2] of s = C e',
                          lo=0.0, hi=1e6, length=2),
        'psi_filter': ParamSpec(0.5, 'smoothing factor beta of the perturbation estimate, '
                                'Psi_f(k) = beta Psi_f(k-1) + (1 - beta) Psi(k-1); '
                                "0 is the paper's (26) as it stands", lo=0.0, hi=0.999),
    }

    def _check_combination(self, params):
        super()._check_combination(params)
        c1, c2 = params['jury']
        if c2 <= 0.0:
            from redpar_ros.controllers.base import ParameterError
            raise ParameterError(f'jury[1] (the velocity weight) must be > 0, got {c2:g}')

    def _configure(self):
        self._c1, self._c2 = (float(v) for v in self.params['jury'])
        self._decay = exp(-self.params['P'] * self.dt)
        self._eta = float(self.params['eta'])
        self._beta = float(self.params['psi_filter'])
        self._psi_est = [0.0] * 6
        self._pred = None
        self._prev = None
        self._min_norm = min_norm_and_null_for(self.model)   # in C where the model is

    def reset(self, state, u_prev=None):
        """
        Start from ``state`` (6,); Psi is estimated from the next step on.

        ValueError for a bad ``state`` or ``u_prev`` (see the base class), and
        the model's error for a pose it cannot compute, before anything changes.
        """
        x, u = self._reset_inputs(state, u_prev)
        pred = None
        if u is not None:
            # Predict the next state under the torque being applied, so that
            # Psi(k-1) is available at the first step (bumpless switching).
            A, Jq, chol, _ = self._discrete(x)
            pred = self._predict(A, Jq, chol, u)
        super().reset(state, u_prev)
        self._psi_est = [0.0] * 6
        self._pred = pred
        self._prev = None

    def applied(self, torque):
        """
        Use the applied torque (4,) in the prediction that Psi (26) compares with.

        The prediction X(k) = A(k-1) + B(k-1) u(k-1) is formed at the next step
        from ``last_u``, which this sets (the commanded torque otherwise).
        """
        super().applied(torque)

    def _discrete(self, x):
        """
        A(X) of eq. (16)-(17) and the factors of B(X).

        ``x``: the state X as 6 floats [m, m, rad, m/s, m/s, rad/s]. Returns A
        (6 floats), ``Jq`` (4 rows dq_i/dy, so that ``R^T T = Jq^T``), the
        Cholesky factor of the mass matrix M and M itself (6 floats, the upper
        triangle by rows): B(y) of eq. (8) is
        ``g = M^-1 Jq^T`` (3 x 4) and the B(X) of (17) is ``[d^2/2 g; d g]``.
        """
        d = self.dt
        Jq, Mv, h, G = self.model._fast_terms(x[:3], x[3:])
        chol = _chol3(Mv)
        f = _chol_solve3(chol, G[0] - h[0], G[1] - h[1], G[2] - h[2])   # eq. (8): f(y, ydot)
        hd2 = 0.5 * d * d
        A = [x[0] + d * x[3] + hd2 * f[0], x[1] + d * x[4] + hd2 * f[1],
             x[2] + d * x[5] + hd2 * f[2],
             x[3] + d * f[0], x[4] + d * f[1], x[5] + d * f[2]]
        return A, Jq, chol, Mv

    def _predict(self, A, Jq, chol, u):
        """X(k+1) = A + B u of eq. (16) (6 floats), B = [d^2/2 g; d g], g u = M^-1 Jq^T u."""
        d = self.dt
        t = [r[0] * u[0] + r[1] * u[1] + r[2] * u[2] + r[3] * u[3] for r in zip(*Jq)]
        gu = _chol_solve3(chol, *t)
        hd2 = 0.5 * d * d
        return [A[0] + hd2 * gu[0], A[1] + hd2 * gu[1], A[2] + hd2 * gu[2],
                A[3] + d * gu[0], A[4] + d * gu[1], A[5] + d * gu[2]]

    def step(self, state, reference):
        """
        Torques (4,) [N m] by the law (25) with Psi from (26) and K from (28).

        Parameters
        ----------
        state : (6,) array_like
            X = (y, ydot) [m, m, rad, m/s, m/s, rad/s]
        reference : ReferenceWindow
            y, ydot (n, 3); samples 0 (now) and 1 (next), which must be finite

        Raises
        ------
        ValueError
            Naming the state or the reference's field and row, before anything
            changes (a step that raises keeps no estimate).

        """
        # The inputs are validated before anything changes: the state, and the
        # reference's rows used (one sum: finite unless a value is not;
        # check_reference names the field and row, cheaper than checking each value)
        x = check_floats(state, 6, 'state')
        try:
            yd0, vd0 = reference.y[0].tolist(), reference.ydot[0].tolist()
            if len(reference.y) > 1:
                yd1, vd1 = reference.y[1].tolist(), reference.ydot[1].tolist()
            else:
                yd1, vd1 = yd0, vd0
            total = sum(yd0 + vd0 + yd1 + vd1)
            if len(yd0) != 3 or len(vd0) != 3:  # (rows 0 and 1 of an array: one length)
                raise ValueError('reference rows of 3 values expected')
        except (AttributeError, IndexError, TypeError, ValueError):
            check_reference(reference, 2)  # raises, naming what is wrong
            raise
        if not isfinite(total):
            check_reference(reference, 2)  # raises (unless the sum overflowed)
        c1, c2 = self._c1, self._c2
        A, Jq, chol, Mv = self._discrete(x)
        psi, pred = self._psi_est, self._pred
        if self._prev is not None:  # X(k) predicted at k-1 with the torque applied since
            pred = self._predict(*self._prev, self.last_u.tolist())
        if pred is not None:
            raw = [a - b for a, b in zip(x, pred)]               # eq. (26): Psi(k-1)
            beta = self._beta
            psi = [beta * p + (1.0 - beta) * r for p, r in zip(psi, raw)] if beta else raw
        decay, eta = self._decay, self._eta
        kappa = 0.5 * c1 * self.dt * self.dt + c2 * self.dt    # C B = kappa g
        sl, b = [], []
        for i in range(3):
            si = c1 * (x[i] - yd0[i]) + c2 * (x[3 + i] - vd0[i])          # eq. (23)
            Ki = eta * (c1 * abs(psi[i]) + c2 * abs(psi[3 + i]))           # eq. (28)
            Cr = c1 * (A[i] + psi[i] - yd1[i]) + c2 * (A[3 + i] + psi[3 + i] - vd1[i])
            sign = 1.0 if si > 0.0 else (-1.0 if si < 0.0 else 0.0)
            b.append(-(Cr - decay * si + Ki * sign) / kappa)               # eq. (25)
            sl.append(si)
        # C B u = kappa g u = kappa b with g = M^-1 Jq^T: the same solutions as
        # Jq^T u = M b, so the same minimum-norm u and null vector, without
        # forming g (M is positive definite).
        m00, m01, m02, m11, m12, m22 = Mv
        Mb = (m00 * b[0] + m01 * b[1] + m02 * b[2], m01 * b[0] + m11 * b[1] + m12 * b[2],
              m02 * b[0] + m12 * b[1] + m22 * b[2])
        u0, n = self._min_norm(list(zip(*Jq)), Mb)
        u, info = self.resolver.resolve_floats(u0, n)
        u = self._finish(u, info)       # (raises for a non-finite torque: nothing kept)
        self._psi_est, self._pred = psi, pred
        self._prev = (A, Jq, chol)      # for the prediction that Psi(k) compares with
        info['sliding'] = np.array(sl)
        return u
