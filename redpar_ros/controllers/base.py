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

import array
from dataclasses import dataclass
from math import isfinite

import numpy as np
from redpar_ros.controllers.redundancy import RedundancyResolver

__all__ = ['Controller', 'ParamSpec', 'ParameterError', 'COMMON_PARAMS',
           'TORQUE_LIMIT_TOLERANCE', 'check_floats', 'check_reference', 'check_reference_row',
           'check_torque', 'torque_bounds']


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
        """
        Return ``value`` converted to its type, or raise ParameterError naming ``name``.

        A number is an int or a float (Python or numpy), never a bool; a vector
        is a list, tuple or 1-D array of numbers (a single number when
        ``broadcast``). Anything else (a string, bytes, a dict, None, nested
        lists) is refused with the value given, never converted.
        """
        if self.choices:
            if not isinstance(value, str) or value not in self.choices:
                raise ParameterError(
                    f'{name} must be {self.range_text()}, got {value!r}')
            return value
        if self.length:
            items = self._vector(name, value)
            for v in items:
                self._check_number(name, v)
            return tuple(items)
        if not _is_number(value):
            raise ParameterError(f'{name} must be a number in {self.range_text()}, '
                                 f'got {value!r}')
        try:
            f = float(value)
        except OverflowError:  # an int beyond the floats: out of any range here
            raise ParameterError(f'{name} must be in {self.range_text()}, got {value}') \
                from None
        self._check_number(name, f)    # finite and in range, before int() (inf, nan)
        if self.integer:
            if f != int(f):
                raise ParameterError(f'{name} must be an integer, got {value!r}')
            return int(f)
        return f

    def _vector(self, name, value):
        """Return the ``length`` floats of a vector parameter (see :meth:`validate`)."""
        if isinstance(value, np.ndarray) and value.ndim == 0:
            value = value.item()
        if _is_number(value):
            if not self.broadcast:
                raise ParameterError(f'{name} must be a list of {self.length} numbers, '
                                     f'got {value!r}')
            items = [value] * self.length
        elif isinstance(value, (str, bytes, bytearray, dict)) or not hasattr(value, '__len__'):
            raise ParameterError(f'{name} must be a list of {self.length} numbers, '
                                 f'got {value!r}')
        else:
            items = list(value)
            if not all(map(_is_number, items)):
                raise ParameterError(f'{name} must be a list of {self.length} numbers, '
                                     f'got {_shown(value)}')
            if len(items) != self.length:
                raise ParameterError(f'{name} must have {self.length} values, '
                                     f'got {len(items)}: {_shown(value)}')
        try:
            return [float(v) for v in items]
        except OverflowError:
            raise ParameterError(f'{name} must be {self.range_text()}, got {_shown(value)}') \
                from None

    def _check_number(self, name, v):
        if not isfinite(v):
            raise ParameterError(f'{name} must be finite, got {v}')
        if self.lo is not None and (v < self.lo or (self.lo_open and v <= self.lo)):
            raise ParameterError(f'{name} must be in {self.range_text()}, got {v:g}')
        if self.hi is not None and v > self.hi:
            raise ParameterError(f'{name} must be in {self.range_text()}, got {v:g}')


def _is_number(value):
    """Return True for an int or float (Python or numpy), False for a bool and all else."""
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, bool))


def _shown(value):
    """``repr`` of a parameter value for a message; array-likes as a list."""
    if isinstance(value, (np.ndarray, array.array)):
        return repr(value.tolist())
    return repr(value)


#: How far a reported torque may exceed the drive's limit (round-off): relative,
#: absolute [N m]. The drives saturate, so a torque applied beyond is corrupt.
TORQUE_LIMIT_TOLERANCE = (1e-9, 1e-12)

_NUMERIC_KINDS = frozenset('fiu')  # ndarray dtype kinds of numbers (not bool, str, object)


def check_floats(value, n, name):
    """
    Return ``value`` as a list of ``n`` finite floats, or raise ValueError naming ``name``.

    ``value``: a 1-D array of numbers (not bools) or a list / tuple of ints and
    floats. The message says what was expected and what came (the shape, or
    the values when one is not finite).
    """
    if type(value) is np.ndarray and value.dtype.kind == 'f' and value.shape == (n,):
        x = value.tolist()                       # the hot path: a float array
        if isfinite(sum(x)):                     # (finite unless a value is not, or overflow)
            return x
    x = _number_list(value, n, name)
    if not all(map(isfinite, x)):
        raise ValueError(f'{name} must be finite, got {x}')
    return x


def _number_list(value, n, name):
    """:func:`check_floats` without the finiteness check."""
    if isinstance(value, np.ndarray):
        kind = value.dtype.kind
        if kind not in _NUMERIC_KINDS:
            raise ValueError(f'{name} must be {n} numbers, got {_shown(value)}')
        if value.shape != (n,):
            raise ValueError(f'{name} must have shape ({n},), got {value.shape}')
        return value.tolist() if kind == 'f' else [float(v) for v in value.tolist()]
    if isinstance(value, (list, tuple, array.array)) and all(map(_is_number, value)):
        if len(value) != n:
            raise ValueError(f'{name} must have shape ({n},), got ({len(value)},)')
        try:
            return [float(v) for v in value]
        except OverflowError:  # an int beyond the floats
            raise ValueError(f'{name} must be finite, got {_shown(value)}') from None
    raise ValueError(f'{name} must be {n} numbers, got {_shown(value)}')


def torque_bounds(limit):
    """Return the largest |torque| [N m] a drive can report: ``limit`` (4,) plus round-off."""
    rtol, atol = TORQUE_LIMIT_TOLERANCE
    return [float(v) * (1.0 + rtol) + atol for v in limit]


def check_torque(value, name, bounds=None, drives=None):
    """
    Return a torque (4,) [N m] as a new float array, or raise ValueError naming ``name``.

    :func:`check_floats`, and with ``bounds`` (:func:`torque_bounds` of the
    torque limits) every |value| within them: a torque the drives applied or
    report never exceeds their limit (they saturate). The message names the
    drives beyond it by ``drives`` (4 names; default drive_1..drive_4).
    """
    if bounds is None:
        return np.array(check_floats(value, 4, name))
    if type(value) is np.ndarray and value.dtype.kind == 'f' and value.shape == (4,):
        u = np.array(value, dtype=float)         # the hot path: a float array (a copy)
        x0, x1, x2, x3 = x = u.tolist()
    else:
        x0, x1, x2, x3 = x = _number_list(value, 4, name)
        u = np.array(x)
    b0, b1, b2, b3 = bounds
    # (NaN and inf fail the comparisons too: one test for both)
    if -b0 <= x0 <= b0 and -b1 <= x1 <= b1 and -b2 <= x2 <= b2 and -b3 <= x3 <= b3:
        return u
    check_floats(x, 4, name)                     # raises for a value that is not finite
    rtol, atol = TORQUE_LIMIT_TOLERANCE
    limit = [(b - atol) / (1.0 + rtol) for b in bounds]
    names = drives or [f'drive_{i + 1}' for i in range(4)]
    beyond = [names[i] for i, (v, b) in enumerate(zip(x, bounds)) if not abs(v) <= b]
    raise ValueError(f'{name} of {beyond} is beyond the torque limit '
                     f'{_limit_text(limit)} N m: got {x}')


def _limit_text(limit):
    """Return one limit ``'20'`` when the drives share it, else the list."""
    first = f'{limit[0]:.9g}'
    return first if all(f'{v:.9g}' == first for v in limit) else str(
        [float(f'{v:.9g}') for v in limit])


_REFERENCE_FIELDS = ('y', 'ydot', 'yddot')


def check_reference(reference, rows):
    """
    Return rows 0..``rows``-1 of a reference window's y, ydot and yddot, validated.

    Parameters
    ----------
    reference : ReferenceWindow
        ``y``, ``ydot``, ``yddot`` arrays (n, 3), n >= 1.
    rows : int
        Rows the law uses (fewer when the window has fewer).

    Returns
    -------
    y, ydot, yddot : lists of rows, each a list of 3 floats

    Raises
    ------
    TypeError
        For an object without the three fields.
    ValueError
        Naming the field, and the row of a value that is not finite (nothing
        is computed from it).

    """
    try:
        fields = (reference.y, reference.ydot, reference.yddot)
    except AttributeError:
        raise TypeError(f'reference must be a ReferenceWindow, got '
                        f'{type(reference).__name__}') from None
    out = []
    n = None
    for name, arr in zip(_REFERENCE_FIELDS, fields):
        if not (isinstance(arr, np.ndarray) and arr.dtype.kind in _NUMERIC_KINDS):
            raise ValueError(f'reference {name} must be an array of numbers (n, 3), '
                             f'got {_shown(arr)}')
        shape = arr.shape
        if len(shape) != 2 or shape[1] != 3 or shape[0] == 0 or (n is not None
                                                                 and shape[0] != n):
            raise ValueError(f'reference {name} must have shape (n, 3) with n >= 1 rows, '
                             f'as many as y, got {shape}')
        n = shape[0]
        out.append(arr[:rows].tolist())
    y, yd, ydd = out
    # one sum: finite unless a value is not (or the sum overflows: then the rows are looked at)
    if not isfinite(sum(map(sum, y)) + sum(map(sum, yd)) + sum(map(sum, ydd))):
        _check_rows(out)
    return y, yd, ydd


def _check_rows(fields):
    """Raise ValueError naming the first field and row with a value that is not finite."""
    for name, values in zip(_REFERENCE_FIELDS, fields):
        for i, row in enumerate(values):
            if not all(map(isfinite, row)):
                raise ValueError(f'reference {name}[{i}] must be finite, got {row}')


def check_reference_row(i, row):
    """
    Check row ``i`` of a window given as 9 floats (y, ydot, yddot), as :func:`check_reference`.

    Raises ValueError naming the field and the row when a value is not finite.
    """
    if not all(map(isfinite, row)):
        for name, part in zip(_REFERENCE_FIELDS, (row[0:3], row[3:6], row[6:9])):
            if not all(map(isfinite, part)):
                raise ValueError(f'reference {name}[{i}] must be finite, got {part}')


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
        self._torque_bounds = torque_bounds(model.torque_limit)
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
        Raises ValueError naming ``state`` or ``u_prev`` (wrong size, not
        numbers, not finite) before anything changes.
        """
        x, u = self._reset_inputs(state, u_prev)
        if self.resolver.signs is None:
            self.resolver.fix_signs(self.model.null_space(x[:3]))
        self.last_u = np.zeros(4) if u is None else np.array(u)

    def _reset_inputs(self, state, u_prev):
        """Return the state (6 floats) and ``u_prev`` (4 floats or None), validated."""
        x = check_floats(state, 6, 'state')
        return x, None if u_prev is None else check_floats(u_prev, 4, 'u_prev')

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

        Raises ValueError, changing nothing, for a torque that is not 4 finite
        numbers or beyond the drives' torque limit (:func:`check_torque`: the
        drives saturate, so such a report is corrupt). Then
        :meth:`take_applied`, which a strategy extends to act on it.
        """
        self.take_applied(check_torque(torque, 'torque', self._torque_bounds))  # (a copy)

    def take_applied(self, torque):
        """:meth:`applied` of a torque checked already: a (4,) float array [N m], kept."""
        self.last_u = torque

    # -------------------------------------------------------------- helpers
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
