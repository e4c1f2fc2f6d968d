r"""
Reference trajectories of the platform: line and arc paths, timed at constant speed.

A trajectory is a planar path of the platform centre E made of straight lines and
circular arcs joined with a common tangent (the paper's Sec. IV, its Fig. 4-5),
travelled at a constant path speed between a start and a stop ramp, plus an
orientation profile ``psi(s)`` written as a function of the path parameter (arc
length) ``s``. It is sampled once, at construction, at the sampling period ``dt``
into ``y = (x_E, y_E, psi)``, ``ydot`` and ``yddot``; :meth:`Trajectory.window`
then only slices those arrays (it is called every control period).

All derivatives are analytic, through the chain rule on ``s(t)``:

.. math::

    \dot y = y'(s)\,\dot s, \qquad
    \ddot y = y''(s)\,\dot s^2 + y'(s)\,\ddot s

with ``p'(s) = (cos theta, sin theta)`` and ``p''(s) = kappa (-sin theta, cos theta)``
for the position ``p = (x_E, y_E)``, heading ``theta`` and curvature ``kappa``
(0 on a line, ``+-1/r`` on an arc).

YAML format
-----------
SI units (m, rad, s) unless a key ends in ``_deg``. Segments are numbered from 0 in
the order of the ``segments`` list; every error names the segment by that number
and its type, e.g. ``segment 2 (arc): heading jumps by 0.3 rad at its start``.

.. code-block:: yaml

    start:
      position: [-0.08, 0.0]     # E at t = 0 [m]
      heading: 0.0               # direction of travel at t = 0 [rad] (or heading_deg)
    speed: 0.2                   # cruise path speed V [m/s]              (default 0.2)
    ramp_time: 0.5               # duration T_r of each ramp [s]           (default 0.5)
    tangent_tolerance: 1.0e-3    # allowed heading jump at a junction [rad] (default 1e-3)
    position_tolerance: 1.0e-4   # allowed gap at a junction [m]            (default 1e-4)
    sampling_period: 0.001       # dt [s], optional; an explicit dt argument wins
    psi: {type: sine, amplitude: 0.08, cycles: 1.0, offset: 0.0}  # or {type: constant, value: 0}
    segments:
      - {type: line, length: 0.05}               # relative: along the current heading
      - {type: arc, radius: 0.04, angle: 3.14}   # relative: signed angle, + = CCW (left)
      - {type: arc, radius: 0.04, angle_deg: -90}
      - {type: line, to: [0.05, 0.02]}           # absolute: end point [m]
      - {type: arc, center: [0.0, 0.0], angle: 1.0}   # absolute: centre [m], signed angle

Relative segments (``line: length``, ``arc: radius, angle``) start where the
previous one ends, along its end heading, so they are tangent-continuous by
construction. Absolute segments (``line: to``; ``arc: center, angle``) fix their own
direction at their start (the line's direction; the arc's tangent at the previous
end point), which is checked against the previous end heading to within
``tangent_tolerance``. Any segment may carry ``from: [x, y]``, checked against the
previous end point to within ``position_tolerance``. ``start.heading`` may be left
out when the first segment is absolute, ``start.position`` when the first segment
has ``from``. Unknown keys, unknown segment types, non-positive lengths and radii,
zero arc angles, missing keys and non-finite numbers are rejected with
:class:`TrajectoryError`.

The psi profile ``sine`` is ``psi(s) = offset + amplitude * sin(2 pi cycles s / L)``
with the total path length ``L``; with an integer or half-integer ``cycles`` it
ends where it starts. Because it is a function of ``s``, psi rests when the path
rests.

Speed profile (the ramp)
------------------------
The path speed rises from rest to ``V`` in ``T_r`` along a squared sine, cruises at
``V`` and falls back symmetrically:

.. math::

    \dot s(t) = V \sin^2\left(\frac{\pi t}{2 T_r}\right), \qquad
    \ddot s(t) = \frac{\pi V}{2 T_r} \sin\left(\frac{\pi t}{T_r}\right),
    \qquad 0 \le t \le T_r,

so ``s(T_r) = V T_r / 2`` and the duration is ``L / V + T_r``. It is chosen because
the path acceleration is continuous, bounded by ``pi V / (2 T_r)`` and zero both at
rest and where the cruise begins: the ramps themselves add no torque jumps, they
start and end at rest with zero acceleration, and the only jumps left are the
centripetal ones, ``V^2 / r``, where a line meets an arc or one arc meets another,
as in the paper's Fig. 6-7. Those are intended and not smoothed.

Samples ``k = 0 .. n_samples - 1`` are at ``t = k dt``; the last one is the first at
or after the end of the motion, so it is at rest. Beyond it, windows hold the final
pose with zero velocity and acceleration.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

__all__ = [
    'ReferenceWindow',
    'Segment',
    'Trajectory',
    'TrajectoryError',
    'DEFAULT_CONFIG_DIR',
]

#: Directory holding ``trajectory.yaml`` and ``robot.yaml`` in the source tree.
DEFAULT_CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config'

_DEFAULT_DT = 0.001
_DEFAULTS = {
    'speed': 0.2,
    'ramp_time': 0.5,
    'tangent_tolerance': 1.0e-3,
    'position_tolerance': 1.0e-4,
}
_TOP_KEYS = {'start', 'segments', 'psi', 'sampling_period', *_DEFAULTS}
_TORQUE_RTOL = 1e-9


class TrajectoryError(ValueError):
    """A trajectory description is malformed or the trajectory is not feasible."""


@dataclass(frozen=True)
class ReferenceWindow:
    """
    The current reference sample and its preview.

    Row 0 is the current sample ``k``, row ``j`` the sample ``k + j``.

    Attributes
    ----------
    t : (n+1,) ndarray
        Sample times [s].
    y : (n+1, 3) ndarray
        Poses ``(x_E, y_E, psi)`` [m, m, rad].
    ydot : (n+1, 3) ndarray
        Velocities [m/s, m/s, rad/s].
    yddot : (n+1, 3) ndarray
        Accelerations [m/s^2, m/s^2, rad/s^2].

    """

    t: np.ndarray
    y: np.ndarray
    ydot: np.ndarray
    yddot: np.ndarray


@dataclass(frozen=True)
class Segment:
    """
    One line or arc of the path, parameterised by its local arc length ``u``.

    Attributes
    ----------
    index : int
        Position in the ``segments`` list (from 0).
    kind : {"line", "arc"}
        Segment type.
    start : (2,) tuple of float
        Start point [m].
    heading : float
        Direction of travel at the start [rad].
    length : float
        Arc length [m], > 0.
    curvature : float
        Signed curvature [1/m]: 0 for a line, ``+1/r`` for a CCW arc, ``-1/r`` for CW.
    s_start : float
        Path parameter at the start of the segment [m].

    """

    index: int
    kind: str
    start: tuple
    heading: float
    length: float
    curvature: float
    s_start: float

    @property
    def s_end(self) -> float:
        """Path parameter at the end of the segment [m]."""
        return self.s_start + self.length

    @property
    def radius(self) -> float:
        """Arc radius [m] (``inf`` for a line)."""
        return math.inf if self.curvature == 0.0 else 1.0 / abs(self.curvature)

    @property
    def end_heading(self) -> float:
        """Direction of travel at the end [rad]."""
        return self.heading + self.curvature * self.length

    @property
    def end(self) -> tuple:
        """End point [m], (2,) tuple of float."""
        p, _, _ = self.evaluate(np.array([self.length]))
        return (float(p[0, 0]), float(p[0, 1]))

    @property
    def label(self) -> str:
        """``"segment <index> (<kind>)"``, the prefix of error messages."""
        return f'segment {self.index} ({self.kind})'

    def evaluate(self, u: np.ndarray):
        """
        Point and its first two arc-length derivatives.

        Parameters
        ----------
        u : (m,) ndarray
            Local arc length from the segment start [m].

        Returns
        -------
        p : (m, 2) ndarray
            Points [m].
        dp : (m, 2) ndarray
            Unit tangents ``dp/ds`` [-].
        ddp : (m, 2) ndarray
            ``d^2 p / ds^2`` [1/m] (``kappa`` times the left normal).

        """
        u = np.asarray(u, dtype=float)
        k = self.curvature
        theta = self.heading + k * u
        half = 0.5 * k * u
        chord = u * np.sinc(half / np.pi)  # 2 sin(k u / 2) / k, exact also for k = 0
        mid = self.heading + half
        p = np.column_stack((self.start[0] + chord * np.cos(mid),
                             self.start[1] + chord * np.sin(mid)))
        c, s = np.cos(theta), np.sin(theta)
        return p, np.column_stack((c, s)), np.column_stack((-k * s, k * c))


@dataclass(frozen=True)
class _SpeedProfile:
    """Path parameter ``s(t)``: sin^2 ramp up, cruise at ``speed``, ramp down."""

    length: float
    speed: float
    ramp_time: float

    @property
    def duration(self) -> float:
        return self.length / self.speed + self.ramp_time

    def evaluate(self, t):
        """Return ``s, sdot, sddot`` at the times ``t`` ((m,) ndarray [s])."""
        t = np.asarray(t, dtype=float)
        V, Tr, L, T = self.speed, self.ramp_time, self.length, self.duration
        w = np.pi / Tr
        tc = np.clip(t, 0.0, T)
        s = np.empty_like(tc)
        sd = np.empty_like(tc)
        sdd = np.empty_like(tc)
        up = tc < Tr
        down = tc > T - Tr
        mid = ~(up | down)
        a = tc[up]
        s[up] = V * (0.5 * a - np.sin(w * a) / (2.0 * w))
        sd[up] = V * np.sin(0.5 * w * a) ** 2
        sdd[up] = 0.5 * V * w * np.sin(w * a)
        s[mid] = V * (tc[mid] - 0.5 * Tr)
        sd[mid] = V
        sdd[mid] = 0.0
        b = T - tc[down]
        s[down] = L - V * (0.5 * b - np.sin(w * b) / (2.0 * w))
        sd[down] = V * np.sin(0.5 * w * b) ** 2
        sdd[down] = -0.5 * V * w * np.sin(w * b)
        s = np.clip(s, 0.0, L)
        outside = (t <= 0.0) | (t >= T)
        sd[outside] = 0.0
        sdd[outside] = 0.0
        return s, sd, sdd

    def time_at(self, s: float) -> float:
        """Return the time [s] at which the path parameter reaches ``s`` [m] (bisection)."""
        lo, hi = 0.0, self.duration
        for _ in range(80):
            m = 0.5 * (lo + hi)
            if self.evaluate(np.array([m]))[0][0] < s:
                lo = m
            else:
                hi = m
        return 0.5 * (lo + hi)


@dataclass(frozen=True)
class _PsiProfile:
    """``psi(s) = offset + amplitude * sin(2 pi cycles s / length)``."""

    amplitude: float
    cycles: float
    offset: float
    length: float

    def evaluate(self, s):
        """Return ``psi, dpsi/ds, d2psi/ds2`` at ``s`` ((m,) ndarray [m])."""
        w = 2.0 * np.pi * self.cycles / self.length
        arg = w * np.asarray(s, dtype=float)
        A = self.amplitude
        return (self.offset + A * np.sin(arg), A * w * np.cos(arg),
                -A * w * w * np.sin(arg))


class Trajectory:
    """
    A sampled line/arc reference trajectory of the platform.

    Usually built with :meth:`from_yaml`, :meth:`from_dict` or :meth:`default`; see
    the module docstring for the format and the speed profile.

    Parameters
    ----------
    segments : sequence of Segment
        Tangent-continuous path, in order, with consistent ``s_start``.
    speed : float
        Cruise path speed V [m/s], > 0.
    ramp_time : float
        Duration of each of the start and stop ramps [s], > 0,
        ``V * ramp_time <= path length``.
    psi : dict, optional
        ``{"type": "sine", "amplitude", "cycles", "offset"}`` or
        ``{"type": "constant", "value"}`` [rad]; default constant 0.
    dt : float, optional
        Sampling period [s], > 0 (default 0.001).

    """

    def __init__(self, segments: Sequence[Segment], speed: float, ramp_time: float,
                 psi: Mapping[str, Any] | None = None, dt: float = _DEFAULT_DT):
        if not segments:
            raise TrajectoryError('segments: the path needs at least one segment')
        self._segments = tuple(segments)
        self._dt = _positive(dt, 'dt')
        length = self._segments[-1].s_end
        speed = _positive(speed, 'speed')
        ramp_time = _positive(ramp_time, 'ramp_time')
        if speed * ramp_time > length * (1.0 + 1e-12):
            raise TrajectoryError(
                f'ramp_time: the two ramps need speed * ramp_time = '
                f'{speed * ramp_time:.4g} m of path, but the path is only {length:.4g} m')
        self._timing = _SpeedProfile(length, speed, ramp_time)
        self._psi = _parse_psi(psi, length)
        self._s_starts = np.array([seg.s_start for seg in self._segments])

        n = int(math.ceil(self._timing.duration / self._dt - 1e-9)) + 1
        times = np.arange(n) * self._dt
        y, yd, ydd = self._evaluate(times)
        self._times = times
        self._y, self._yd, self._ydd = y, yd, ydd
        self._seg_ids = self._segment_ids(self._timing.evaluate(times)[0])
        self._junction_times = np.array(
            [self._timing.time_at(seg.s_start) for seg in self._segments[1:]])
        for arr in (self._times, self._y, self._yd, self._ydd, self._seg_ids,
                    self._junction_times):
            arr.setflags(write=False)

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_dict(cls, d: Mapping[str, Any], dt: float | None = None) -> 'Trajectory':
        """
        Build a trajectory from a parsed YAML mapping (see the module docstring).

        Parameters
        ----------
        d : mapping
            The description.
        dt : float, optional
            Sampling period [s]; default the description's ``sampling_period`` or 0.001.

        Raises
        ------
        TrajectoryError
            On a malformed description or a non-tangent junction.

        """
        if not isinstance(d, Mapping):
            raise TrajectoryError(f'trajectory description: expected a mapping, got '
                                  f'{type(d).__name__}')
        _check_keys(d, _TOP_KEYS, required={'segments'}, where='trajectory')
        opts = {k: _finite(d.get(k, v), k) for k, v in _DEFAULTS.items()}
        period = _positive(d.get('sampling_period', _DEFAULT_DT), 'sampling_period')
        if dt is None:
            dt = period
        segments = _build_segments(d.get('start'), d['segments'],
                                   _positive(opts['tangent_tolerance'], 'tangent_tolerance'),
                                   _positive(opts['position_tolerance'], 'position_tolerance'))
        return cls(segments, opts['speed'], opts['ramp_time'], d.get('psi'), dt)

    @classmethod
    def from_yaml(cls, path, dt: float | None = None) -> 'Trajectory':
        """
        Load a trajectory from a YAML file.

        Parameters
        ----------
        path : str or os.PathLike
            The YAML file.
        dt : float, optional
            Sampling period [s]; default the file's ``sampling_period`` or 0.001.

        Raises
        ------
        TrajectoryError
            Naming the file: not UTF-8 text, not valid YAML, or a malformed
            description. A file that cannot be opened raises its OSError.

        """
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding='utf-8'))
        except UnicodeDecodeError as exc:
            raise TrajectoryError(f'{path}: not UTF-8 text ({exc})') from exc
        except (yaml.YAMLError, ValueError) as exc:  # (ValueError: a bad date)
            raise TrajectoryError(f'{path}: not valid YAML: {exc}') from exc
        try:
            return cls.from_dict(data, dt)
        except TrajectoryError as exc:
            raise TrajectoryError(f'{path}: {exc}') from exc

    @classmethod
    def default(cls, dt: float | None = None) -> 'Trajectory':
        """Return the default trajectory, ``config/trajectory.yaml``."""
        return cls.from_yaml(_config_file('trajectory.yaml'), dt)

    # ---------------------------------------------------------------- properties
    @property
    def dt(self) -> float:
        """Return the sampling period [s]."""
        return self._dt

    @property
    def duration(self) -> float:
        """Time from the start to the end of the motion [s] (``L / V + T_r``)."""
        return self._timing.duration

    @property
    def n_samples(self) -> int:
        """
        Return the number of samples.

        Sample ``k`` is at ``t = k * dt``, the last one at rest.
        """
        return len(self._times)

    @property
    def times(self) -> np.ndarray:
        """(n_samples,) sample times [s] (read-only)."""
        return self._times

    @property
    def positions(self) -> np.ndarray:
        """(n_samples, 3) sampled poses ``(x_E, y_E, psi)`` [m, m, rad] (read-only)."""
        return self._y

    @property
    def velocities(self) -> np.ndarray:
        """(n_samples, 3) sampled velocities [m/s, m/s, rad/s] (read-only)."""
        return self._yd

    @property
    def accelerations(self) -> np.ndarray:
        """(n_samples, 3) sampled accelerations [m/s^2, m/s^2, rad/s^2] (read-only)."""
        return self._ydd

    @property
    def segment_ids(self) -> np.ndarray:
        """(n_samples,) index of the segment each sample lies on (read-only)."""
        return self._seg_ids

    @property
    def segments(self) -> tuple:
        """Return the path segments, tuple of :class:`Segment`."""
        return self._segments

    @property
    def length(self) -> float:
        """Total path length L [m]."""
        return self._timing.length

    @property
    def speed(self) -> float:
        """Cruise path speed V [m/s]."""
        return self._timing.speed

    @property
    def ramp_time(self) -> float:
        """Duration of each ramp T_r [s]."""
        return self._timing.ramp_time

    @property
    def max_path_acceleration(self) -> float:
        """Largest tangential (path) acceleration ``pi V / (2 T_r)`` [m/s^2]."""
        return 0.5 * np.pi * self.speed / self.ramp_time

    @property
    def junction_times(self) -> np.ndarray:
        """(n_segments - 1,) times at which each segment after the first begins [s]."""
        return self._junction_times

    @property
    def initial_pose(self) -> np.ndarray:
        """(3,) pose at rest at t = 0 [m, m, rad]."""
        return self._y[0].copy()

    @property
    def final_pose(self) -> np.ndarray:
        """(3,) pose at rest at the end [m, m, rad]."""
        return self._y[-1].copy()

    def __repr__(self) -> str:
        kinds = ', '.join(s.kind for s in self._segments)
        return (f'Trajectory([{kinds}], length={self.length:.4g} m, '
                f'duration={self.duration:.4g} s, dt={self.dt:g} s)')

    # ------------------------------------------------------------------ sampling
    def path_parameter(self, t):
        """
        Path parameter and its derivatives.

        Parameters
        ----------
        t : float or (m,) array_like
            Times [s]; before 0 and after :attr:`duration` the path rests.

        Returns
        -------
        s, sdot, sddot : ndarray, same shape as ``t``
            [m], [m/s], [m/s^2].

        """
        t_arr = np.atleast_1d(np.asarray(t, dtype=float))
        out = self._timing.evaluate(t_arr.ravel())
        return tuple(o.reshape(np.shape(t)) for o in out)

    def sample(self, t: float):
        """
        Evaluate the trajectory analytically at one time.

        Parameters
        ----------
        t : float
            Time [s]; before 0 the start pose and after :attr:`duration` the final
            pose are held, at rest.

        Returns
        -------
        y : (3,) ndarray
            Pose ``(x_E, y_E, psi)`` [m, m, rad].
        ydot : (3,) ndarray
            Velocity [m/s, m/s, rad/s].
        yddot : (3,) ndarray
            Acceleration [m/s^2, m/s^2, rad/s^2].

        """
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f't: expected a finite time, got {t}')
        y, yd, ydd = self._evaluate(np.array([t]))
        return y[0], yd[0], ydd[0]

    def window(self, k: int, n: int) -> ReferenceWindow:
        """
        Sample ``k`` and the preview of the next ``n`` samples.

        Parameters
        ----------
        k : int
            Current sample index, >= 0 (may be past the end).
        n : int
            Preview length, >= 0.

        Returns
        -------
        ReferenceWindow
            ``n + 1`` rows, ``k .. k + n``; rows past the last sample hold the final
            pose with zero velocity and acceleration. The arrays are read-only.

        """
        if k < 0 or n < 0:
            raise ValueError(f'window: expected k >= 0 and n >= 0, got k={k}, n={n}')
        stop = k + n + 1
        N = len(self._times)
        if stop <= N:
            return ReferenceWindow(self._times[k:stop], self._y[k:stop],
                                   self._yd[k:stop], self._ydd[k:stop])
        # The last sample is at rest, so clipping the index holds the final pose.
        idx = np.minimum(np.arange(k, stop), N - 1)
        return ReferenceWindow(np.arange(k, stop) * self._dt, self._y[idx],
                               self._yd[idx], self._ydd[idx])

    # ---------------------------------------------------------------- validation
    def validate(self, model=None, working_region=None) -> None:
        """
        Check the trajectory against the working region and the torque limits.

        Parameters
        ----------
        model : RobotModel, optional
            Supplies ``inverse_dynamics(pose, vel, acc) -> (4,)`` (minimum-norm
            torques [N m]), ``torque_limit`` (scalar or (4,) [N m]) and the working
            region (``model.working_region``, a mapping or object with
            ``max_radius`` [m] and ``max_abs_psi`` [rad]; else the model's own
            ``max_radius`` and ``max_abs_psi`` attributes; else
            ``model.in_working_region(pose)``). Without a model only the working
            region of ``config/robot.yaml`` is checked.
        working_region : mapping, optional
            ``{"max_radius": ..., "max_abs_psi": ...}``, overrides the model's.

        Raises
        ------
        TrajectoryError
            Naming the segment, the time and the offending pose or drive.

        Notes
        -----
        Both checks run on the sampled trajectory (every ``dt``), so they see the
        path to within ``speed * dt`` (0.2 mm at the defaults) and both sides of
        every acceleration jump.

        """
        self._check_region(model, working_region)
        if model is not None:
            self._check_torques(model)

    def _check_region(self, model, working_region) -> None:
        region = working_region
        if region is None and model is not None:
            region = getattr(model, 'working_region', None)
            if region is None and hasattr(model, 'max_radius') and hasattr(model, 'max_abs_psi'):
                region = model
            if region is None and hasattr(model, 'in_working_region'):
                for k, pose in enumerate(self._y):
                    if not model.in_working_region(pose):
                        raise TrajectoryError(
                            f"{self._where(k)}: pose {_fmt(pose)} leaves the model's "
                            f'working region')
                return
        if region is None:
            with open(_config_file('robot.yaml')) as fh:
                region = yaml.safe_load(fh)['working_region']
        r_max = _positive(_get(region, 'max_radius'), 'working_region.max_radius')
        psi_max = _positive(_get(region, 'max_abs_psi'), 'working_region.max_abs_psi')
        radius = np.hypot(self._y[:, 0], self._y[:, 1])
        bad = np.flatnonzero(radius > r_max)
        if bad.size:
            k = bad[0]
            raise TrajectoryError(
                f'{self._where(k)}: |E| = {radius[k]:.4g} m leaves the working region '
                f'|E| <= {r_max:g} m at E = {_fmt(self._y[k, :2])}')
        bad = np.flatnonzero(np.abs(self._y[:, 2]) > psi_max)
        if bad.size:
            k = bad[0]
            raise TrajectoryError(
                f'{self._where(k)}: psi = {self._y[k, 2]:.4g} rad leaves the working '
                f'region |psi| <= {psi_max:g} rad')

    def _check_torques(self, model) -> None:
        limit = np.broadcast_to(np.asarray(model.torque_limit, dtype=float), (4,))
        names = list(getattr(model, 'drive_names', None) or
                     [f'drive_{i + 1}' for i in range(4)])
        for k in range(len(self._times)):
            try:
                u = np.asarray(model.inverse_dynamics(self._y[k], self._yd[k], self._ydd[k]),
                               dtype=float)
            except TrajectoryError:
                raise
            except ValueError as exc:
                raise TrajectoryError(f'{self._where(k)}: pose {_fmt(self._y[k])} is not '
                                      f'feasible: {exc}') from exc
            excess = np.abs(u) - limit * (1.0 + _TORQUE_RTOL)
            if not np.all(np.isfinite(u)) or np.any(excess > 0.0):
                i = int(np.nanargmax(np.where(np.isfinite(u), excess, np.inf)))
                raise TrajectoryError(
                    f'{self._where(k)}: {names[i]} needs {u[i]:.4g} N m, more than its '
                    f'torque limit {limit[i]:g} N m')

    def _where(self, k: int) -> str:
        return f'{self._segments[self._seg_ids[k]].label} at t = {self._times[k]:.4f} s'

    # ------------------------------------------------------------------ internals
    def _segment_ids(self, s: np.ndarray) -> np.ndarray:
        ids = np.searchsorted(self._s_starts, s, side='right') - 1
        return np.clip(ids, 0, len(self._segments) - 1)

    def _evaluate(self, t: np.ndarray):
        s, sd, sdd = self._timing.evaluate(t)
        ids = self._segment_ids(s)
        m = len(t)
        p, dp, ddp = np.empty((m, 2)), np.empty((m, 2)), np.empty((m, 2))
        for i in np.unique(ids):
            seg = self._segments[i]
            mask = ids == i
            p[mask], dp[mask], ddp[mask] = seg.evaluate(s[mask] - seg.s_start)
        psi, dpsi, ddpsi = self._psi.evaluate(s)
        y = np.column_stack((p, psi))
        d1 = np.column_stack((dp, dpsi))
        d2 = np.column_stack((ddp, ddpsi))
        yd = d1 * sd[:, None]
        ydd = d2 * (sd * sd)[:, None] + d1 * sdd[:, None]
        return y, yd, ydd


# ---------------------------------------------------------------------- parsing
_SEGMENT_KEYS = {
    'line': {'type', 'length', 'to', 'from'},
    'arc': {'type', 'radius', 'center', 'angle', 'angle_deg', 'from'},
}


def _build_segments(start, items, tangent_tol: float, position_tol: float) -> list:
    """Turn the ``start`` mapping and ``segments`` list into :class:`Segment` objects."""
    if not isinstance(items, list) or not items:
        raise TrajectoryError('segments: expected a non-empty list of segments')
    start = {} if start is None else start
    if not isinstance(start, Mapping):
        raise TrajectoryError('start: expected a mapping with position and heading')
    _check_keys(start, {'position', 'heading', 'heading_deg'}, where='start')

    first = items[0] if isinstance(items[0], Mapping) else {}
    if 'position' in start:
        pos = _point(start['position'], 'start.position')
    elif 'from' in first:
        pos = _point(first['from'], 'segment 0: from')
    else:
        raise TrajectoryError("start: missing key 'position'")
    heading = _angle(start, 'heading', 'heading_deg', 'start', required=False)

    segments = []
    s = 0.0
    for i, item in enumerate(items):
        if not isinstance(item, Mapping):
            raise TrajectoryError(f'segment {i}: expected a mapping, got {item!r}')
        kind = item.get('type')
        if kind not in _SEGMENT_KEYS:
            raise TrajectoryError(f'segment {i}: unknown segment type {kind!r} '
                                  f"(expected 'line' or 'arc')")
        label = f'segment {i} ({kind})'
        _check_keys(item, _SEGMENT_KEYS[kind], where=label)
        if 'from' in item:
            frm = _point(item['from'], f'{label}: from')
            gap = math.hypot(frm[0] - pos[0], frm[1] - pos[1])
            if gap > position_tol:
                prev = 'the start position' if i == 0 else f'the end of segment {i - 1}'
                raise TrajectoryError(f"{label}: 'from' {_fmt(frm)} is {gap:.3g} m away "
                                      f'from {prev} {_fmt(pos)}')
        length, curvature, own_heading = _segment_geometry(item, kind, label, pos)
        if own_heading is not None:
            if heading is not None:
                jump = _wrap(own_heading - heading)
                if abs(jump) > tangent_tol:
                    raise TrajectoryError(f'{label}: heading jumps by {jump:.3g} rad at '
                                          f'its start (tangent_tolerance {tangent_tol:g})')
            heading = own_heading
        elif heading is None:
            raise TrajectoryError("start: missing key 'heading' (needed because segment 0 "
                                  'is relative)')
        seg = Segment(i, kind, pos, float(heading), length, curvature, s)
        segments.append(seg)
        pos, heading, s = seg.end, seg.end_heading, seg.s_end
    return segments


def _segment_geometry(item, kind, label, pos):
    """Return ``(length, curvature, heading or None)`` of one segment description."""
    if kind == 'line':
        if ('length' in item) == ('to' in item):
            raise TrajectoryError(f"{label}: give exactly one of 'length' or 'to'")
        if 'length' in item:
            return _positive(item['length'], f'{label}: length'), 0.0, None
        to = _point(item['to'], f'{label}: to')
        dx, dy = to[0] - pos[0], to[1] - pos[1]
        length = math.hypot(dx, dy)
        if length <= 0.0:
            raise TrajectoryError(f"{label}: 'to' equals its start point {_fmt(pos)}")
        return length, 0.0, math.atan2(dy, dx)
    angle = _angle(item, 'angle', 'angle_deg', label, required=True)
    if angle == 0.0:
        raise TrajectoryError(f'{label}: angle must be non-zero')
    if ('radius' in item) == ('center' in item):
        raise TrajectoryError(f"{label}: give exactly one of 'radius' or 'center'")
    sign = 1.0 if angle > 0.0 else -1.0
    if 'radius' in item:
        radius = _positive(item['radius'], f'{label}: radius')
        return radius * abs(angle), sign / radius, None
    c = _point(item['center'], f'{label}: center')
    rx, ry = pos[0] - c[0], pos[1] - c[1]
    radius = math.hypot(rx, ry)
    if radius <= 0.0:
        raise TrajectoryError(f'{label}: center {_fmt(c)} is its start point, radius 0')
    heading = math.atan2(ry, rx) + sign * 0.5 * math.pi
    return radius * abs(angle), sign / radius, heading


def _parse_psi(psi, length: float) -> _PsiProfile:
    if psi is None:
        return _PsiProfile(0.0, 0.0, 0.0, length)
    if not isinstance(psi, Mapping):
        raise TrajectoryError(f'psi: expected a mapping, got {psi!r}')
    kind = psi.get('type')
    if kind == 'constant':
        _check_keys(psi, {'type', 'value'}, required={'value'}, where='psi (constant)')
        return _PsiProfile(0.0, 0.0, _finite(psi['value'], 'psi.value'), length)
    if kind == 'sine':
        _check_keys(psi, {'type', 'amplitude', 'cycles', 'offset'},
                    required={'amplitude'}, where='psi (sine)')
        return _PsiProfile(_finite(psi['amplitude'], 'psi.amplitude'),
                           _finite(psi.get('cycles', 1.0), 'psi.cycles'),
                           _finite(psi.get('offset', 0.0), 'psi.offset'), length)
    raise TrajectoryError(f"psi: unknown type {kind!r} (expected 'sine' or 'constant')")


def _check_keys(d: Mapping, allowed, required=(), where: str = '') -> None:
    unknown = sorted(set(map(str, d)) - set(allowed))
    if unknown:
        raise TrajectoryError(f"{where}: unknown key(s) {', '.join(map(repr, unknown))} "
                              f"(allowed: {', '.join(sorted(allowed))})")
    for key in sorted(required):
        if key not in d:
            raise TrajectoryError(f'{where}: missing key {key!r}')


def _finite(value, name: str) -> float:
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            pass
        else:  # PyYAML (YAML 1.1) reads 1e-3 as text; 1.0e-3 is a number
            raise TrajectoryError(f'{name}: expected a number, got the string {value!r} '
                                  f'(write exponents with a dot, e.g. 1.0e-3)')
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise TrajectoryError(f'{name}: expected a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value):
        raise TrajectoryError(f'{name}: expected a finite number, got {value}')
    return value


def _positive(value, name: str) -> float:
    value = _finite(value, name)
    if value <= 0.0:
        raise TrajectoryError(f'{name}: expected a positive number, got {value:g}')
    return value


def _point(value, name: str) -> tuple:
    if not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 2:
        raise TrajectoryError(f'{name}: expected a point [x, y] in m, got {value!r}')
    return (_finite(value[0], name), _finite(value[1], name))


def _angle(d: Mapping, key: str, key_deg: str, where: str, required: bool):
    if key in d and key_deg in d:
        raise TrajectoryError(f'{where}: give only one of {key!r} or {key_deg!r}')
    if key in d:
        return _finite(d[key], f'{where}: {key}')
    if key_deg in d:
        return math.radians(_finite(d[key_deg], f'{where}: {key_deg}'))
    if required:
        raise TrajectoryError(f'{where}: missing key {key!r} (or {key_deg!r})')
    return None


def _get(region, key: str):
    if isinstance(region, Mapping):
        if key not in region:
            raise TrajectoryError(f'working_region: missing key {key!r}')
        return region[key]
    if not hasattr(region, key):
        raise TrajectoryError(f'working_region: missing attribute {key!r}')
    return getattr(region, key)


def _config_file(name: str) -> Path:
    """``config/<name>`` of the package share directory, else of the source tree."""
    try:
        from redpar_ros import config_path
        path = Path(config_path(name))
        if path.is_file():
            return path
    except (ImportError, FileNotFoundError):
        pass
    return DEFAULT_CONFIG_DIR / name


def _wrap(angle: float) -> float:
    """Wrap an angle to [-pi, pi) [rad]."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _fmt(v) -> str:
    return '(' + ', '.join(f'{float(x):.4g}' for x in v) + ')'
