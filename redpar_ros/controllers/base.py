"""
The interface every control strategy shares, and validated parameters.

A controller is a plain object (no ROS): ``reset(state)`` and
``step(state, reference) -> torques (4,)``. The state is X = (y, ydot) (6,)
[m, m, rad, m/s, m/s, rad/s]; the reference is a
:class:`redpar_ros.trajectory.ReferenceWindow` whose row 0 is the current
sample k and rows 1..n the next samples. Parameters are declared once in
``PARAMS`` with their type, range and description; :meth:`Controller.set_params`
validates all of them before it changes any.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite

import numpy as np
from redpar_ros.controllers.redundancy import RedundancyResolver

__all__ = ['Controller', 'ParamSpec', 'ParameterError', 'COMMON_PARAMS']


class ParameterError(ValueError):
    """A controller parameter with a wrong type or outside its range."""


@dataclass(frozen=True)
class ParamSpec:
    """
    Declaration of one controller parameter.

    Attributes
    ----------
    default : float, int, str or tuple
    description : str (with units)
    lo, hi : float, optional
        Inclusive range of a number, or of every element of a vector.
    choices : tuple of str, optional
        Allowed values of a string.
    length : int, optional
        Length of a vector parameter; a scalar is broadcast when ``broadcast``.
    integer : bool

    """

    default: object
    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple = ()
    length: int | None = None
    integer: bool = False
    broadcast: bool = False
    lo_open: bool = False

    def range_text(self):
        """Human-readable range, for error messages and documentation."""
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        lo = '-inf' if self.lo is None else f'{self.lo:g}'
        hi = 'inf' if self.hi is None else f'{self.hi:g}'
        left = '(' if self.lo_open else '['
        text = f'{left}{lo}, {hi}]'
        if self.length:
            text = f'{self.length} values in {text}'
        return text

    def validate(self, name, value):
        """Return ``value`` converted to its type, or raise ParameterError."""
        if self.choices:
            if not isinstance(value, str) or value not in self.choices:
                raise ParameterError(
                    f'{name} must be {self.range_text()}, got {value!r}')
            return value
        if self.length:
            arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
            if arr is None or arr.ndim > 1:
                raise ParameterError(f'{name} must be a list of {self.length} numbers, '
                                     f'got {value!r}')
            if arr.ndim == 0 and self.broadcast:
                arr = np.full(self.length, float(arr))
            if arr.shape != (self.length,):
                raise ParameterError(f'{name} must have {self.length} values, got {value!r}')
            for v in arr:
                self._check_number(name, v)
            return tuple(float(v) for v in arr)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise ParameterError(f'{name} must be a number in {self.range_text()}, '
                                 f'got {value!r}')
        if self.integer:
            if float(value) != int(value):
                raise ParameterError(f'{name} must be an integer, got {value!r}')
            value = int(value)
        else:
            value = float(value)
        self._check_number(name, value)
        return value

    def _check_number(self, name, v):
        if not np.isfinite(v):
            raise ParameterError(f'{name} must be finite, got {v}')
        if self.lo is not None and (v < self.lo or (self.lo_open and v <= self.lo)):
            raise ParameterError(f'{name} must be in {self.range_text()}, got {v:g}')
        if self.hi is not None and v > self.hi:
            raise ParameterError(f'{name} must be in {self.range_text()}, got {v:g}')


COMMON_PARAMS = {
    'redundancy': ParamSpec('min_energy', 'use of the redundant drive',
                            choices=('min_energy', 'anti_backlash')),
    'preload': ParamSpec(1.0, 'anti-backlash preload: least |torque| of every drive [N m]',
                         lo=0.0, hi=1e3),
    'preload_pattern': ParamSpec('null_space', 'anti-backlash sign pattern: that of the '
                                 'null vector (drive_1 positive) or its opposite',
                                 choices=('null_space', 'opposite')),
}


class Controller:
    """
    Base class of the control strategies.

    Parameters
    ----------
    model : RobotModel
        The controller's model of the robot.
    dt : float [s]
        Sampling period.
    **params
        Strategy parameters, see ``PARAMS`` of each class (validated).

    Attributes
    ----------
    last_info : dict
        What the last step did: ``saturated`` (bool, a torque was clipped or a
        constraint could not be met), ``preload_ok`` (bool) and
        strategy-specific entries.
    realtime : bool
        False (default): every step computes its exact result, whatever it
        takes (offline runs, lockstep, replay: deterministic). True (set by
        the real-time controller node, through ``ControlLoop.realtime``): a
        strategy may bound a step's time (GPC: ``qp_time_limit``).

    """

    name = 'base'
    PARAMS: dict = {}
    realtime = False

    def __init__(self, model, dt=None, **params):
        self.model = model
        self.dt = float(model.dt_default if dt is None else dt)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f'dt must be a positive period in s, got {dt}')
        self.specs = {**COMMON_PARAMS, **self.PARAMS}
        defaults = {k: s.default for k, s in self.specs.items()}
        defaults.update(self._model_defaults(model))
        self.params = {}
        self.set_params(**{**defaults, **params})
        self.last_info = {'saturated': False, 'preload_ok': True}
        self.last_u = np.zeros(4)

    def _model_defaults(self, model):
        """Defaults from the robot file's ``controllers.<name>`` section."""
        section = dict(model.controller_defaults.get(self.name, {}))
        return {k: v for k, v in section.items() if k in self.specs}

    @classmethod
    def describe(cls):
        """Return the mapping name -> (default, range text, description) of all parameters."""
        specs = {**COMMON_PARAMS, **cls.PARAMS}
        return {k: (s.default, s.range_text(), s.description) for k, s in specs.items()}

    def validate_params(self, **params):
        """
        Validate ``params`` without applying them; returns the converted values.

        Raises
        ------
        ParameterError
            Naming the first bad parameter, its range and the value given.

        """
        out = {}
        for key, value in params.items():
            if key not in self.specs:
                raise ParameterError(f'{self.name} has no parameter {key!r}; '
                                     f"known: {', '.join(sorted(self.specs))}")
            out[key] = self.specs[key].validate(key, value)
        self._check_combination({**self.params, **out})
        return out

    def _check_combination(self, params):
        """Cross-parameter checks; raise ParameterError."""
        lim = float(np.min(self.model.torque_limit))
        if params.get('preload', 0.0) >= lim:
            raise ParameterError(f'preload must be below the torque limit {lim:g} N m, '
                                 f"got {params['preload']:g}")

    def set_params(self, **params):
        """Validate all of ``params``, then apply them together (all or nothing)."""
        checked = self.validate_params(**params)
        self.params.update(checked)
        orientation = -1 if self.params['preload_pattern'] == 'opposite' else 1
        old = getattr(self, 'resolver', None)
        keep = old is not None and old.orientation == orientation
        self.resolver = RedundancyResolver(self.params['redundancy'], self.params['preload'],
                                           self.model.torque_limit,
                                           signs=old.signs if keep else None,
                                           orientation=orientation)
        self._configure()

    def _configure(self):
        """Derive internal constants from ``self.params`` (subclasses)."""

    # ------------------------------------------------------------ interface
    def reset(self, state, u_prev=None):
        """
        Start from ``state`` (6,); ``u_prev`` (4,) is the torque applied last.

        Fixes the anti-backlash sign of each drive from the null space at the
        current pose (if not fixed yet) so that it holds for the whole motion.
        """
        X = np.asarray(state, float)
        if self.resolver.signs is None:
            self.resolver.fix_signs(self.model.null_space(X[:3]))
        self.last_u = np.zeros(4) if u_prev is None else np.asarray(u_prev, float).copy()

    def resume(self, state, u):
        """
        Take over again after a cycle another law answered.

        This is ``ControlLoop``'s gap fallback: ``state`` (6,) was that cycle's,
        ``u`` (4,) [N m] its torque, applied from then on. As ``reset(state, u)``,
        and ready to :meth:`prepare` the next step (GPC: its linearisation at ``state``, ``u``).
        """
        self.reset(state, u)

    def step(self, state, reference):
        """Torques (4,) [N m] for the state (6,) and the reference window."""
        raise NotImplementedError

    def prepare(self, reference):
        """
        Do what the next step can do before its state is known (real time).

        ``reference``: the ReferenceWindow the next :meth:`step` will get
        (row 0 = its sample). Returns True when something was prepared; the
        base class prepares nothing (IDC and SMC need the state for all their
        work); :class:`~redpar_ros.controllers.gpc.GPC` does.
        """
        return False

    def applied(self, torque):
        """
        Tell the controller the torque (4,) [N m] actually applied since its last step.

        It differs from the last command when the drives saturated it, or when
        the controller runs on recorded data (what-if replay). Strategies whose
        next step depends on the last input (SMC's perturbation estimate, GPC's
        linearisation point) use it instead of their own command.
        """
        u = np.array(torque, dtype=float)        # a copy
        if u.shape == (4,) and all(map(isfinite, u.tolist())):
            self.last_u = u

    # -------------------------------------------------------------- helpers
    @staticmethod
    def _check_state(state):
        """Return the state as a float array (6,); ValueError for a wrong size or non-finite."""
        X = np.asarray(state, dtype=float)
        if X.shape != (6,):
            raise ValueError(f'state must have shape (6,), got {X.shape}')
        if not np.isfinite(X).all():
            raise ValueError(f'state must be finite, got {X.tolist()}')
        return X

    @staticmethod
    def _state_floats(state):
        """
        Return the state (6,) as a list of 6 floats.

        ValueError for a wrong size or non-finite.
        """
        X = np.asarray(state, dtype=float)
        if X.shape != (6,):
            raise ValueError(f'state must have shape (6,), got {X.shape}')
        x = X.tolist()
        if not all(map(isfinite, x)):
            raise ValueError(f'state must be finite, got {x}')
        return x

    def _finish(self, u, info):
        """
        Guard: a non-finite torque is never returned.

        ``u``: (4,) ndarray or a list of 4 floats [N m]; returns a (4,) ndarray.
        """
        if isinstance(u, list):
            if not all(map(isfinite, u)):
                raise FloatingPointError(f'{self.name} computed a non-finite torque {u}')
            u = np.array(u)
        elif not np.all(np.isfinite(u)):
            raise FloatingPointError(f'{self.name} computed a non-finite torque {u}')
        self.last_u = u
        self.last_info = info
        return u
