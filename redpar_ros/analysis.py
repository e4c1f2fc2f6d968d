"""
Analysis of recorded runs, ``redpar-analyze``: metrics, the paper's figures, a comparison.

Reads one or more MCAP recordings (written by the ROS recorder or by
``redpar-sim``; see :mod:`redpar_ros.recording`) and writes to ``DIR``:

* ``metrics.json``: the figures of merit of :func:`redpar_ros.metrics.run_metrics`,
  with the keys of redpar-sim's ``metrics.json`` (one object for one file, an
  object keyed by run name for several);
* ``comparison.md``: a markdown table of the runs;
* PNG figures reproducing the paper's Sec. IV, Fig. 4-12 (see :func:`figures`).

No ROS: this module is part of the numerical core. It draws with matplotlib's
object-oriented API (:class:`matplotlib.figure.Figure`, Agg canvas), without
pyplot, so it neither changes the caller's backend nor keeps figures alive.

Alignment
---------
The samples of a run are the stamps (``header.stamp``, integer ns) present in
both :data:`~redpar_ros.recording.TOPIC_PLATFORM_STATE` (ground truth) and
:data:`~redpar_ros.recording.TOPIC_REFERENCE` (``points[0]``): the true pose at
``t_k`` is compared with the desired pose at the same ``t_k``, as redpar-sim does.
The torque of sample ``k`` is the one applied over ``[t_k, t_k + dt)``, taken
from the ``effort`` of :data:`~redpar_ros.recording.TOPIC_JOINT_STATES`. The plant
node and ``redpar-sim``'s recorder (:mod:`redpar_ros.simrecord`) publish at ``t_k``
the torque being applied when the encoders are read, i.e. the one held over
``[t_{k-1}, t_k)``, so that torque is read from the joint state stamped
``t_{k+1}``; a recording whose joint states at ``t_k`` already carry the torque of
``[t_k, t_k + dt)`` is read as is. Which of the two a file follows is decided by
comparing the efforts with the commands (stamped with the feedback they answer,
:data:`~redpar_ros.recording.TOPIC_COMMAND`): the lag (0 or 1 period) with the
smaller mean difference wins. A sample whose applied torque is never reported
(with the lag: the last one) takes its command saturated at the robot's torque
limit, as the plant applies it; a sample with neither is dropped. Duplicate
stamps keep their first message. Times ``t`` count from the first reference
sample.

Controller compute time
-----------------------
``step_time_us`` comes from ``/diagnostics`` when the controller publishes it
there, in any ``DiagnosticStatus``, as a ``KeyValue`` named
``step_time_<unit>`` (also accepted: ``compute_time_<unit>``,
``solve_time_<unit>``; ``<unit>`` one of ``ns``, ``us``, ``ms``, ``s``) whose
value is one number or a comma/space separated list of per-step times since the
previous message. Without per-step values, the last published
``step_time_median_<unit>`` and ``step_time_p99_<unit>`` are used. Otherwise
both entries are ``null``.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Mapping, Sequence
import dataclasses
import json
import math
from pathlib import Path
import re
import sys
from typing import Any

import numpy as np
from redpar_ros.metrics import run_metrics
from redpar_ros.recording import (
    iter_messages,
    read_run,
    RecordingError,
    Run,
    TOPIC_DIAGNOSTICS,
    TOPIC_JOINT_STATES,
    TOPIC_PARAMETER_EVENTS,
    TOPIC_PLATFORM_STATE,
    TOPIC_REFERENCE,
)

__all__ = [
    'ANALYSIS_REQUIRED_TOPICS',
    'AnalyzedRun',
    'FIGURE_FILES',
    'U4_ZOOM_WINDOW_S',
    'aberration_file_names',
    'analyze',
    'build_parser',
    'comparison_table',
    'figures',
    'find_junctions',
    'load_run',
    'main',
    'plot_aberrations',
    'plot_anti_backlash_torques',
    'plot_desired_path',
    'plot_kinematics',
    'plot_torques',
    'plot_u4_zoom',
    'run_names',
]

ANALYSIS_REQUIRED_TOPICS = (TOPIC_REFERENCE, TOPIC_PLATFORM_STATE, TOPIC_JOINT_STATES)
"""Topics a recording needs for the analysis (the command topic is optional)."""

FIGURE_FILES = {
    'desired_path.png': 'Fig. 4',
    'kinematics.png': 'Fig. 5',
    'torques.png': 'Fig. 6-7',
    'u4_zoom.png': 'Fig. 8',
    'anti_backlash_torques.png': 'Fig. 9',
    'aberrations_<strategy>.png': 'Fig. 10-12',
}
"""Figure files written by :func:`figures` and the paper figures they reproduce."""

U4_ZOOM_WINDOW_S = (2.0, 2.25)
"""Time window of the u4 zoom (the paper's Fig. 8) [s]."""

_STRATEGY_COLORS = {'gpc': 'tab:blue', 'idc': 'tab:orange', 'smc': 'tab:green'}
_FALLBACK_COLORS = ('tab:red', 'tab:purple', 'tab:brown', 'tab:pink', 'tab:olive',
                    'tab:cyan', 'tab:gray')
_REDUNDANCY_STYLES = {'min_energy': '-', 'anti_backlash': '--'}
_REDUNDANCY_LABELS = {'min_energy': 'min. energy', 'anti_backlash': 'anti-backlash'}
_DRIVE_COLORS = ('tab:blue', 'tab:orange', 'tab:green', 'tab:red')
_DPI = 130
_PROG = 'redpar-analyze'


# --------------------------------------------------------------------------------------
# Loading and aligning a run
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class AnalyzedRun:
    """
    One run, aligned on common stamps (see the module docstring), and its metrics.

    Attributes
    ----------
    name : str
        Run name (labels, keys of ``metrics.json``, file names).
    path : str
        The MCAP file.
    strategy, redundancy : str
        From the ``redpar`` metadata (empty if not recorded).
    preload : float or None
        Anti-backlash preload from the metadata [N m].
    dt : float
        Sampling period, the median stamp difference [s].
    t : (n,) ndarray
        Sample times, relative to the first sample [s].
    t_ns : (n,) ndarray of int64
        Sample stamps [ns] (as recorded).
    ref, ref_vel, ref_acc : (n, 3) ndarray
        Desired pose, velocity, acceleration [m, m, rad], [m/s, m/s, rad/s],
        [m/s^2, m/s^2, rad/s^2].
    pose, velocity : (n, 3) ndarray
        True platform pose and velocity.
    torque : (n, 4) ndarray
        Applied torque over ``[t_k, t_k + dt)`` [N m].
    step_time_s : (m,) ndarray or None
        Controller compute times from ``/diagnostics`` [s].
    step_time_summary_us : dict or None
        ``{"median", "p99"}`` published by the controller [us], when there are no
        per-step values.
    effort_lag : int
        Periods by which the joint-state stamps lag the torque they report (0 or 1).
    junction_times : (j,) ndarray
        Times of the segment junctions of the desired path [s] (see
        :func:`find_junctions`).
    metrics : dict
        :func:`redpar_ros.metrics.run_metrics` of the aligned samples.
    notes : list of str
        Warnings about the recording (printed by ``redpar-analyze``).
    metadata : dict
        The merged ``redpar`` metadata.

    """

    name: str
    path: str
    strategy: str
    redundancy: str
    preload: float | None
    dt: float
    t: np.ndarray
    t_ns: np.ndarray
    ref: np.ndarray
    ref_vel: np.ndarray
    ref_acc: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray
    step_time_s: np.ndarray | None
    step_time_summary_us: dict | None
    effort_lag: int
    junction_times: np.ndarray
    metrics: dict
    notes: list
    metadata: dict

    @property
    def label(self) -> str:
        """Legend label: ``"IDC (min. energy)"``."""
        return _run_label(self.strategy, self.redundancy, self.name)

    @property
    def position_error(self) -> np.ndarray:
        """(n,) ``|E - E_d|`` [m]."""
        return np.hypot(self.pose[:, 0] - self.ref[:, 0], self.pose[:, 1] - self.ref[:, 1])

    @property
    def psi_error(self) -> np.ndarray:
        """(n,) ``psi - psi_d`` [rad]."""
        return self.pose[:, 2] - self.ref[:, 2]


def _run_label(strategy: str, redundancy: str, name: str) -> str:
    if not strategy:
        return name
    red = _REDUNDANCY_LABELS.get(redundancy, redundancy)
    return f'{strategy.upper()} ({red})' if red else strategy.upper()


def _first_unique(stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted unique stamps and the index of the first message of each."""
    values, index = np.unique(np.asarray(stamps, dtype=np.int64), return_index=True)
    return values, index


def _metadata_float(metadata: Mapping[str, str], *keys: str) -> float | None:
    for key in keys:
        if key in metadata:
            try:
                value = float(metadata[key])
            except (TypeError, ValueError):
                continue
            if math.isfinite(value):
                return value
    return None


def _effort_lag(run: Run, dt_ns: int) -> int:
    """
    Return the effort lag of a run's joint states: 0 or 1.

    0 if joint states stamped t_k report the torque applied from t_k, 1 if they
    report the torque applied over the previous period (decided against the
    commands, which are stamped with the feedback they answer).
    """
    if len(run.t_cmd_ns) == 0 or dt_ns <= 0:
        return 0
    cmd_t, cmd_i = _first_unique(run.t_cmd_ns)
    js_t, js_i = _first_unique(run.t_js_ns)
    best, best_err = 0, math.inf
    for lag in (0, 1):
        common, ci, ji = np.intersect1d(cmd_t, js_t - lag * dt_ns, assume_unique=True,
                                        return_indices=True)
        if len(common) == 0:
            continue
        diff = np.abs(run.effort_applied[js_i[ji]] - run.torque_cmd[cmd_i[ci]])
        if not np.isfinite(diff).any():
            continue
        err = float(np.nanmean(diff))
        if err < best_err:
            best, best_err = lag, err
    return best


def _recorded_model(metadata: Mapping[str, str]):
    """
    Return the robot of a recording.

    Its ``robot_file`` metadata when readable, else the reference robot
    (:meth:`redpar_ros.model.RobotModel.default`).
    """
    from redpar_ros.model import RobotModel

    robot_file = metadata.get('robot_file')
    if robot_file and Path(robot_file).is_file():
        try:
            return RobotModel.from_yaml(robot_file)
        except Exception:  # noqa: BLE001 - an unreadable robot file: the reference robot
            pass
    return RobotModel.default()


def _torque_limit(metadata: Mapping[str, str]) -> np.ndarray:
    """Drive torque limits (4,) [N m] of the recorded robot."""
    return np.asarray(_recorded_model(metadata).torque_limit, float)


def _applied_torque(run: Run, stamps: np.ndarray, dt_ns: int, metadata: Mapping[str, str],
                    notes: list) -> tuple[np.ndarray, int]:
    """
    Return the torque applied over each period and the effort lag used.

    (n, 4) torque applied over ``[t_k, t_k + dt)`` for each stamp (NaN where
    unknown) and the effort lag used (see the module docstring).
    """
    n = len(stamps)
    torque = np.full((n, 4), np.nan)
    cmd_t, cmd_i = _first_unique(run.t_cmd_ns)
    js_t, js_i = _first_unique(run.t_js_ns)
    effort = run.effort_applied[js_i]
    whatif = str(metadata.get('whatif', '')).lower() == 'true'
    if whatif:
        # A what-if file (redpar-replay --controller): its joint states carry the
        # recorded run's torques; the commands are the new controller's.
        effort = np.full((0, 4), np.nan)
    if not np.isfinite(effort).any():
        if len(cmd_t) == 0:
            return torque, 0
        notes.append('what-if recording: the torques are its commands saturated at the limit'
                     if whatif else
                     f'{TOPIC_JOINT_STATES} has no effort: using the commanded torque '
                     'saturated at the torque limit')
        lag, js_t, effort = 0, np.zeros(0, np.int64), np.zeros((0, 4))
    else:
        lag = _effort_lag(run, dt_ns)
    _, si, ji = np.intersect1d(stamps, js_t - lag * dt_ns, assume_unique=True,
                               return_indices=True)
    torque[si] = effort[ji]
    missing = ~np.isfinite(torque).all(axis=1)
    if missing.any() and len(cmd_t):
        # With lagged efforts the last command's torque is never reported: it is
        # the command saturated at the limit, as the plant applies it.
        _, mi, ci = np.intersect1d(stamps[missing], cmd_t, assume_unique=True,
                                   return_indices=True)
        if len(mi):
            lim = _torque_limit(metadata)
            rows = np.flatnonzero(missing)[mi]
            torque[rows] = np.clip(run.torque_cmd[cmd_i[ci]], -lim, lim)
            expected = lag if rows.max(initial=-1) == n - 1 else 0
            if len(rows) > expected and effort.size:
                notes.append(f'{len(rows) - expected} sample(s) without a reported '
                             'applied torque: used the saturated command')
    return torque, lag


def find_junctions(ydot: np.ndarray, yddot: np.ndarray, min_speed_fraction: float = 0.02,
                   max_junctions: int = 50) -> np.ndarray:
    """
    Return the indices of the samples where a new path segment begins.

    A path of lines and arcs has a piecewise constant curvature
    ``kappa = (xdot yddot - ydot xddot) / |v|^3``; a junction is where it jumps
    (line-arc, arc-line, arc-arc), between two samples moving faster than
    ``min_speed_fraction`` of the top speed.

    Parameters
    ----------
    ydot, yddot : (n, 3) array_like
        Desired velocity and acceleration [m/s], [m/s^2] (columns x_E, y_E, psi).
    min_speed_fraction : float
        Samples slower than this fraction of the top speed are ignored.
    max_junctions : int
        If more jumps than this are found the path is not made of lines and arcs
        and no junction is returned.

    Returns
    -------
    (j,) ndarray of int
        Index of the first sample of each segment after the first.

    """
    v = np.asarray(ydot, float)[:, :2]
    a = np.asarray(yddot, float)[:, :2]
    if len(v) < 3 or not (np.isfinite(v).all() and np.isfinite(a).all()):
        return np.zeros(0, dtype=int)
    speed = np.hypot(v[:, 0], v[:, 1])
    top = float(np.max(speed))
    if top <= 0.0:
        return np.zeros(0, dtype=int)
    moving = np.flatnonzero(speed > min_speed_fraction * top)
    if len(moving) < 2:
        return np.zeros(0, dtype=int)
    vm, am, sm = v[moving], a[moving], speed[moving]
    kappa = (vm[:, 0] * am[:, 1] - vm[:, 1] * am[:, 0]) / sm ** 3
    scale = float(np.max(np.abs(kappa)))
    if scale <= 0.0:
        return np.zeros(0, dtype=int)
    jumps = np.flatnonzero(np.abs(np.diff(kappa)) > 0.05 * scale)
    # A jump is only a junction between consecutive moving samples.
    jumps = jumps[np.diff(moving)[jumps] == 1]
    if len(jumps) > max_junctions:
        return np.zeros(0, dtype=int)
    return moving[jumps + 1]


_TIME_KEY_RE = re.compile(
    r'^(step|compute|solve)_time(?:_(median|p99))?_(ns|us|ms|s)$', re.IGNORECASE)
#: The nodes' own form, e.g. ``compute median [ms]`` (only the controller's status
#: counts: the plant reports its step's compute time the same way).
_NODE_TIME_KEY_RE = re.compile(r'^(compute) (median|p99) \[(ns|us|ms|s)\]$', re.IGNORECASE)
_TIME_UNITS = {'ns': 1e-9, 'us': 1e-6, 'ms': 1e-3, 's': 1.0}
_TIME_PRIORITY = ('step', 'compute', 'solve')


def _diagnostic_step_times(path: str) -> tuple[np.ndarray | None, dict | None]:
    """
    Return the per-step compute times and the last median/p99 in ``/diagnostics``.

    Per-step compute times [s] and the last published median/p99 [us] found in
    ``/diagnostics`` (see the module docstring); ``None`` where absent.
    """
    samples: dict[str, list[float]] = {}
    summary: dict[str, dict[str, float]] = {}
    for _topic, _type, _log, msg in iter_messages(path, topics=[TOPIC_DIAGNOSTICS]):
        for status in getattr(msg, 'status', ()):
            controller = _is_controller(status)
            for kv in getattr(status, 'values', ()):
                key = str(kv.key).strip()
                m = _TIME_KEY_RE.match(key) or (_NODE_TIME_KEY_RE.match(key) if controller
                                                else None)
                if m is None:
                    continue
                base, stat, unit = m.group(1).lower(), m.group(2), m.group(3).lower()
                try:
                    values = [float(x) for x in re.split(r'[,\s;]+', str(kv.value).strip())
                              if x]
                except ValueError:
                    continue
                values = [v * _TIME_UNITS[unit] for v in values if math.isfinite(v)]
                if not values:
                    continue
                if stat is None:
                    samples.setdefault(base, []).extend(values)
                else:
                    summary.setdefault(base, {})[stat.lower()] = values[-1] * 1e6
    for base in _TIME_PRIORITY:
        if samples.get(base):
            return np.asarray(samples[base], float), None
    for base in _TIME_PRIORITY:
        s = summary.get(base, {})
        if 'median' in s or 'p99' in s:
            return None, {'median': s.get('median'), 'p99': s.get('p99')}
    return None, None


#: The run-description keys taken from the controller's parameters when a
#: recording has no ``redpar`` metadata (a recorder node's file).
_DESCRIBED_PARAMETERS = ('strategy', 'redundancy', 'preload')


#: The controller node's /diagnostics keys that describe the run.
_DIAGNOSTIC_DESCRIPTION = {'strategy': 'strategy', 'redundancy': 'redundancy',
                           'preload [N m]': 'preload'}


def _is_controller(status) -> bool:
    return re.split(r'[:/]', str(status.name))[-1].strip() == 'controller'


def _controller_description(path: str) -> dict[str, str]:
    """
    Describe what the controller ran, from the recording itself.

    The last value of each of :data:`_DESCRIBED_PARAMETERS` in
    ``/parameter_events`` of a node named ``controller``, and the ``strategy``
    of its ``/diagnostics``.

    When the strategy changed during the run the values are joined by ``->`` in
    order (e.g. ``idc->smc``). Empty when the recording holds neither.
    """
    seen: dict[str, list[str]] = {}

    def note(key: str, value: str) -> None:
        values = seen.setdefault(key, [])
        if value and (not values or values[-1] != value):
            values.append(value)

    topics = [TOPIC_PARAMETER_EVENTS, TOPIC_DIAGNOSTICS]
    for topic, _type, _log, msg in iter_messages(path, topics=topics):
        if topic == TOPIC_PARAMETER_EVENTS:
            if str(getattr(msg, 'node', '')).rsplit('/', 1)[-1] != 'controller':
                continue
            for p in (*getattr(msg, 'new_parameters', ()),
                      *getattr(msg, 'changed_parameters', ())):
                if p.name in _DESCRIBED_PARAMETERS:
                    v = p.value
                    text = (v.string_value if v.type == 4 else
                            f'{v.double_value:g}' if v.type == 3 else '')
                    note(p.name, text)
            continue
        for status in getattr(msg, 'status', ()):
            if not _is_controller(status):
                continue
            for kv in status.values:
                key = _DIAGNOSTIC_DESCRIPTION.get(kv.key)
                if key is not None:
                    note(key, str(kv.value))
    out = {}
    for key, values in seen.items():
        if values:
            out[key] = '->'.join(values) if key == 'strategy' else values[-1]
    return out


def _reference_at(run: Run, ref_t: np.ndarray, ref_i: np.ndarray, st_t: np.ndarray):
    """
    Return the reference at the stamps ``st_t`` [ns] by cubic Hermite interpolation.

    Positions from positions and velocities, velocities from velocities and
    accelerations, accelerations linearly; the error is O(dt^4) in position
    (below 1e-12 m at 1 ms on the default trajectory away from the junctions).
    Returns (inside mask, y, ydot, yddot) or None with fewer than 2 references.
    """
    if len(ref_t) < 2:
        return None
    inside = (st_t >= ref_t[0]) & (st_t <= ref_t[-1])
    t = st_t[inside]
    j = np.clip(np.searchsorted(ref_t, t, side='right') - 1, 0, len(ref_t) - 2)
    t0, t1 = ref_t[j], ref_t[j + 1]
    h = (t1 - t0).astype(float) / 1e9
    s = ((t - t0).astype(float) / 1e9 / h)[:, None]
    h = h[:, None]
    r0, r1 = ref_i[j], ref_i[j + 1]

    def hermite(p0, p1, m0, m1):
        h00 = 2 * s ** 3 - 3 * s ** 2 + 1
        h10 = s ** 3 - 2 * s ** 2 + s
        h01 = -2 * s ** 3 + 3 * s ** 2
        h11 = s ** 3 - s ** 2
        return h00 * p0 + h10 * h * m0 + h01 * p1 + h11 * h * m1

    y = hermite(run.ref_y[r0], run.ref_y[r1], run.ref_ydot[r0], run.ref_ydot[r1])
    v = hermite(run.ref_ydot[r0], run.ref_ydot[r1], run.ref_yddot[r0], run.ref_yddot[r1])
    a = (1 - s) * run.ref_yddot[r0] + s * run.ref_yddot[r1]
    return inside, y, v, a


def _require_values(path: str, topic: str, field: str, stamps: np.ndarray,
                    values: np.ndarray) -> None:
    """Raise a RecordingError naming the first message whose ``field`` is empty (NaN rows)."""
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        t_ns = int(stamps[int(np.argmax(bad))])
        raise RecordingError(f'{path}: {topic}: message at stamp {t_ns} ns has no {field}; '
                             'the analysis needs them')


def load_run(path: str | Path, name: str | None = None) -> AnalyzedRun:
    """
    Read a recording, align it and compute its metrics.

    Parameters
    ----------
    path : str or Path
        MCAP recording with :data:`ANALYSIS_REQUIRED_TOPICS`.
    name : str, optional
        Run name (default: the file name without ``.mcap``).

    Returns
    -------
    AnalyzedRun

    Raises
    ------
    RecordingError
        Not an MCAP file, truncated or corrupt, a required topic missing, a
        non-finite value in the reference, the platform state or a command
        (:func:`~redpar_ros.recording.read_run`), a used reference or platform
        state without positions, or no sample stamped alike in the reference,
        the platform state and the joint states. A joint state with a
        non-finite value is kept out (its effort unused) with a note.

    """
    path = str(path)
    run = read_run(path, require=ANALYSIS_REQUIRED_TOPICS)
    md = dict(run.metadata)
    if not md.get('strategy'):  # a recorder node's file: ask the recording itself
        md = {**_controller_description(path), **{k: v for k, v in md.items() if v}}
    notes: list[str] = []
    if len(run.js_nonfinite_ns):
        # feedback the controller node rejects (a driver's NaN): its effort is not
        # used, the sample takes its saturated command like one without an effort
        bad = np.isin(run.t_js_ns, run.js_nonfinite_ns)
        run.effort_applied = np.where(bad[:, None], np.nan, run.effort_applied)
        notes.append(f'{len(run.js_nonfinite_ns)} {TOPIC_JOINT_STATES} message(s) with a '
                     f'non-finite value (the first at stamp {int(run.js_nonfinite_ns[0])} ns; '
                     'the controller node rejects them): their efforts are not used')
    ref_t, ref_i = _first_unique(run.t_ref_ns)
    st_t, st_i = _first_unique(run.t_state_ns)
    common, ri, si = np.intersect1d(ref_t, st_t, assume_unique=True, return_indices=True)
    interpolated = None
    if len(common) < 0.5 * len(st_t):
        # A realtime run: the plant's and the trajectory publisher's timers are not
        # in step, so the reference is interpolated at the platform-state stamps.
        interpolated = _reference_at(run, ref_t, ref_i, st_t)
        if interpolated is not None:
            inside, ref_y_i, ref_v_i, ref_a_i = interpolated
            common, st_rows = st_t[inside], st_i[inside]
            notes.append(f'{TOPIC_REFERENCE} and {TOPIC_PLATFORM_STATE} are not stamped '
                         'alike (a realtime run): the reference is interpolated '
                         '(cubic Hermite) at the platform-state stamps')
    if len(common) < 2:
        raise RecordingError(
            f'{path}: {len(common)} sample(s) stamped alike in {TOPIC_REFERENCE} and '
            f'{TOPIC_PLATFORM_STATE}; need at least 2 to analyze')
    dt_ns = int(np.median(np.diff(common)))
    if interpolated is None:
        ref_rows, st_rows = ref_i[ri], st_i[si]
        ref_y_i, ref_v_i, ref_a_i = (run.ref_y[ref_rows], run.ref_ydot[ref_rows],
                                     run.ref_yddot[ref_rows])
        _require_values(path, TOPIC_REFERENCE, 'positions', run.t_ref_ns[ref_rows], ref_y_i)
    else:  # every reference is interpolated from: positions and velocities needed
        _require_values(path, TOPIC_REFERENCE, 'positions', run.t_ref_ns, run.ref_y)
        _require_values(path, TOPIC_REFERENCE, 'velocities (the interpolation needs them)',
                        run.t_ref_ns, run.ref_ydot)
    _require_values(path, TOPIC_PLATFORM_STATE, 'position', run.t_state_ns[st_rows],
                    run.pose[st_rows])
    torque, lag = _applied_torque(run, common, dt_ns, md, notes)
    keep = np.isfinite(torque).all(axis=1)
    if keep.sum() < 2:
        raise RecordingError(
            f'{path}: {int(keep.sum())} sample(s) with an applied torque in '
            f'{TOPIC_JOINT_STATES} at the stamps of {TOPIC_REFERENCE} and '
            f'{TOPIC_PLATFORM_STATE}; need at least 2')
    if not keep.all():
        notes.append(f'{int((~keep).sum())} sample(s) without an applied torque were dropped')
        common, st_rows, torque = common[keep], st_rows[keep], torque[keep]
        ref_y_i, ref_v_i, ref_a_i = ref_y_i[keep], ref_v_i[keep], ref_a_i[keep]
    step_s, step_summary = _diagnostic_step_times(path)
    strategy = md.get('strategy', '')
    redundancy = md.get('redundancy', '')
    dt = dt_ns / 1e9
    pose, ref = run.pose[st_rows], ref_y_i
    metrics = run_metrics(pose, ref, torque, dt, strategy, redundancy, step_s)
    if step_summary is not None:
        metrics['step_time_us'] = dict(step_summary)
    t = (common - ref_t[0]) / 1e9  # from the first reference sample
    ref_vel, ref_acc = ref_v_i, ref_a_i
    junctions = find_junctions(ref_vel, ref_acc)
    if name is None:
        name = Path(path).name
        if name.endswith('.mcap'):
            name = name[: -len('.mcap')]
    return AnalyzedRun(
        name=name, path=path, strategy=strategy, redundancy=redundancy,
        preload=_metadata_float(md, 'preload', 'preload_nm'), dt=dt, t=t, t_ns=common,
        ref=ref, ref_vel=ref_vel, ref_acc=ref_acc, pose=pose,
        velocity=run.velocity[st_rows], torque=torque, step_time_s=step_s,
        step_time_summary_us=step_summary, effort_lag=lag, junction_times=t[junctions],
        metrics=metrics, notes=notes, metadata=md)


def run_names(paths: Sequence[str | Path]) -> list[str]:
    """
    Return unique names of runs.

    The file name without ``.mcap``; where two files share it (``a/run.mcap``,
    ``b/run.mcap``) their folder is used (``a``, ``b``), then ``folder/stem``,
    then a ``#i`` suffix.

    Parameters
    ----------
    paths : sequence of str or Path
        Paths of the recordings.

    Returns
    -------
    list of str

    """
    ps = [Path(p) for p in paths]
    stems = [p.name[:-5] if p.name.endswith('.mcap') else p.name for p in ps]

    def unique(names):
        return len(set(names)) == len(names)

    candidates = [
        stems,
        [p.resolve().parent.name or s for p, s in zip(ps, stems)],
        [f'{p.resolve().parent.name}/{s}' for p, s in zip(ps, stems)],
    ]
    for names in candidates:
        if unique(names):
            return names
    out, seen = [], {}
    for s in stems:
        seen[s] = seen.get(s, 0) + 1
        out.append(s if seen[s] == 1 else f'{s}#{seen[s]}')
    return out


# --------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------


def _new_figure(nrows: int, ncols: int, size: tuple[float, float], **kw):
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=_DPI, layout='constrained')
    # Leave a strip at the bottom for the caption line.
    fig.get_layout_engine().set(rect=(0.0, 0.035, 1.0, 0.965))
    axes = fig.subplots(nrows, ncols, squeeze=False, **kw)
    return fig, axes


def _caption(fig, text: str) -> None:
    fig.text(0.01, 0.008, text, ha='left', va='bottom', fontsize=7.5, color='0.25')


def _runs_caption(runs: Sequence[AnalyzedRun], prefix: str = 'Run',
                  junctions: bool = True) -> str:
    if len(runs) == 1:
        r = runs[0]
        text = (f'{prefix}: {r.name} ({r.path}); {r.label}; {len(r.t)} samples, '
                f'dt = {r.dt * 1e3:g} ms')
    else:
        text = f'{prefix}s: ' + ', '.join(f'{r.name} ({r.label})' for r in runs)
    if junctions and len(runs[0].junction_times):
        text += '. Dotted lines: segment junctions of the path'
    return text


def _colors(runs: Sequence[AnalyzedRun]) -> list[str]:
    """Return a colour per run: by strategy, distinct within the list."""
    out, used = [], set()
    spare = iter(_FALLBACK_COLORS * 4)
    for r in runs:
        c = _STRATEGY_COLORS.get(r.strategy)
        if c is None or (c, r.redundancy) in used:
            c = next(spare)
        used.add((c, r.redundancy))
        out.append(c)
    return out


def _style(r: AnalyzedRun) -> str:
    return _REDUNDANCY_STYLES.get(r.redundancy, '-')


def _widths(n: int, thin: float = 0.9, step: float = 0.7) -> list[float]:
    """
    Return line widths decreasing along the list.

    So that lines lying on each other stay visible (the first drawn is the widest).
    """
    return [thin + step * (n - 1 - i) for i in range(n)]


def _labels(runs: Sequence[AnalyzedRun]) -> list[str]:
    labels = [r.label for r in runs]
    if len(set(labels)) < len(labels):
        labels = [f'{lab} [{r.name}]' for lab, r in zip(labels, runs)]
    return labels


def _mark_junctions(ax, times: Iterable[float]) -> None:
    for tj in times:
        ax.axvline(tj, color='0.55', lw=0.8, ls=':', zorder=0)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI)
    return path


def plot_desired_path(runs: Sequence[AnalyzedRun]):
    """
    Plot the desired path x_E-y_E with its segment junctions, actual paths overlaid.

    The paper's Fig. 4.

    Parameters
    ----------
    runs : sequence of AnalyzedRun
        The desired path is the first run's reference (plus any run whose reference
        differs from it).

    Returns
    -------
    matplotlib.figure.Figure

    """
    fig, axes = _new_figure(1, 1, (9.0, 6.2))
    ax = axes[0, 0]
    base = runs[0]
    refs = [base]
    for r in runs[1:]:
        if r.ref.shape != base.ref.shape or np.max(np.abs(r.ref - base.ref)) > 1e-9:
            refs.append(r)
    for i, r in enumerate(refs):
        lab = 'desired path' if len(refs) == 1 else f'desired path [{r.name}]'
        ax.plot(r.ref[:, 0] * 1e3, r.ref[:, 1] * 1e3, color='black' if i == 0 else '0.45',
                lw=4.0 if i == 0 else 2.5, label=lab, zorder=2, solid_capstyle='butt')
    for r, c, lab, lw in zip(runs, _colors(runs), _labels(runs), _widths(len(runs))):
        ax.plot(r.pose[:, 0] * 1e3, r.pose[:, 1] * 1e3, color=c, lw=lw, ls=_style(r),
                label=f'actual, {lab}', zorder=3)
    # Direction of travel: arrows at 1/8, 3/8, 5/8, 7/8 of the samples.
    xy = base.ref[:, :2] * 1e3
    for f in (0.125, 0.375, 0.625, 0.875):
        k = int(f * (len(xy) - 2))
        if np.hypot(*(xy[k + 1] - xy[k])) > 0:
            ax.annotate('', xy=xy[k + 1], xytext=xy[k], zorder=4,
                        arrowprops={'arrowstyle': '-|>', 'color': '0.15', 'lw': 0,
                                    'mutation_scale': 16})
    jidx = np.searchsorted(base.t, base.junction_times)
    if len(jidx):
        ax.plot(xy[jidx, 0], xy[jidx, 1], 'o', ms=8, mfc='white', mec='crimson', mew=2.0,
                label='segment junction', zorder=5)
        for n, k in enumerate(jidx, start=1):
            ax.annotate(f'J{n} (t = {base.t[k]:.2f} s)', xy[k], textcoords='offset points',
                        xytext=(8, 6), fontsize=8.5, color='crimson', zorder=6,
                        bbox={'boxstyle': 'round,pad=0.15', 'fc': 'white', 'ec': 'none',
                              'alpha': 0.8})
    ax.plot(*xy[0], 'o', color='tab:green', ms=8, label='start', zorder=6)
    ax.plot(*xy[-1], 's', color='tab:red', ms=7, label='end', zorder=6)
    ax.set_aspect('equal', adjustable='datalim')
    ax.margins(0.08)
    ax.set_xlabel('$x_E$ [mm]')
    ax.set_ylabel('$y_E$ [mm]')
    ax.grid(True, alpha=0.35)
    ax.legend(loc='upper left', bbox_to_anchor=(1.02, 1.0), fontsize=8.5, borderaxespad=0)
    worst = max(float(np.max(r.position_error)) for r in runs)
    ax.set_title('Desired path of the platform centre E (paper Fig. 4)\n'
                 f'actual paths overlaid: max |E - E_d| = {worst * 1e6:.3g} µm, '
                 'not visible at this scale', fontsize=10.5)
    _caption(fig, _runs_caption(runs, junctions=False) + '. Arrows: direction of travel')
    return fig


def plot_kinematics(runs: Sequence[AnalyzedRun]):
    """
    Plot the desired positions, velocities and accelerations of x_E, y_E, psi vs t.

    The paper's Fig. 5, from the first run's reference.

    Returns
    -------
    matplotlib.figure.Figure

    """
    r = runs[0]
    fig, axes = _new_figure(3, 3, (11.0, 7.6), sharex=True)
    symbols = (('x_E', r'\dot x_E', r'\ddot x_E'), ('y_E', r'\dot y_E', r'\ddot y_E'),
               (r'\psi', r'\dot\psi', r'\ddot\psi'))
    units = (('m', 'm/s', 'm/s²'), ('m', 'm/s', 'm/s²'), ('rad', 'rad/s', 'rad/s²'))
    titles = ('$x_E$', '$y_E$', r'$\psi$')
    rows = (r.ref, r.ref_vel, r.ref_acc)
    for i, data in enumerate(rows):
        for j in range(3):
            ax = axes[i, j]
            ax.plot(r.t, data[:, j], color=('tab:blue', 'tab:orange', 'tab:green')[j],
                    lw=1.3)
            _mark_junctions(ax, r.junction_times)
            ax.set_ylabel(f'${symbols[j][i]}$ [{units[j][i]}]')
            ax.grid(True, alpha=0.35)
            if i == 0:
                ax.set_title(titles[j])
            if i == 2:
                ax.set_xlabel('t [s]')
    fig.suptitle('Kinematic characteristics of the desired trajectory: positions, '
                 'velocities, accelerations (paper Fig. 5)', fontsize=11)
    _caption(fig, _runs_caption([r], 'Reference of run'))
    return fig


def _torque_axes(runs: Sequence[AnalyzedRun], title: str, band: float | None = None):
    fig, axes = _new_figure(4, 1, (10.0, 8.6), sharex=True)
    colors, labels = _colors(runs), _labels(runs)
    widths = _widths(len(runs), thin=1.0, step=0.6)
    for d in range(4):
        ax = axes[d, 0]
        if band is not None:
            ax.axhspan(-band, band, color='crimson', alpha=0.12, lw=0,
                       label=f'|u| < preload = {band:g} N m (excluded)')
            ax.axhline(band, color='crimson', lw=0.6, alpha=0.6)
            ax.axhline(-band, color='crimson', lw=0.6, alpha=0.6)
        ax.axhline(0.0, color='0.3', lw=0.6)
        for r, c, lab, lw in zip(runs, colors, labels, widths):
            ax.plot(r.t, r.torque[:, d], color=c if len(runs) > 1 else _DRIVE_COLORS[d],
                    ls=_style(r) if len(runs) > 1 else '-', lw=lw, label=lab)
        _mark_junctions(ax, runs[0].junction_times)
        ax.set_ylabel(f'$u_{d + 1}$ [N m]')
        ax.grid(True, alpha=0.35)
    axes[-1, 0].set_xlabel('t [s]')
    if len(runs) > 1 or band is not None:
        n_entries = len(axes[0, 0].get_legend_handles_labels()[1])
        axes[0, 0].legend(loc='lower center', bbox_to_anchor=(0.5, 1.01),
                          ncol=min(4, n_entries), fontsize=8.5, frameon=False,
                          borderaxespad=0.2)
    fig.suptitle(title, fontsize=11)
    return fig, axes


def plot_torques(runs: Sequence[AnalyzedRun]):
    """
    Plot the four drive torques u1..u4 vs t (the paper's Fig. 6-7), one line per run.

    Returns
    -------
    matplotlib.figure.Figure

    """
    fig, _ = _torque_axes(runs, 'Drive torques $u_1$-$u_4$ (paper Fig. 6-7)')
    cap = _runs_caption(runs)
    if len(runs) > 1:
        cap += '. Lines lying on each other: see u4_zoom.png'
    _caption(fig, cap)
    return fig


def _feedforward_u4(r: AnalyzedRun, mask: np.ndarray) -> np.ndarray:
    """
    Return the ideal feed-forward u4 of the desired trajectory per period [N m].

    u4 of the minimum-norm inverse dynamics of the desired trajectory averaged
    over each period, ``(u_ff(t_k) + u_ff(t_k+1)) / 2`` [N m] (the held torque an
    ideal feed-forward would apply over ``[t_k, t_k+1)``).
    """
    model = _recorded_model(r.metadata)
    rows = np.flatnonzero(mask)
    ext = np.append(rows, min(rows[-1] + 1, len(r.t) - 1))
    ff = np.array([model.inverse_dynamics(r.ref[k], r.ref_vel[k], r.ref_acc[k])[3]
                   for k in ext])
    return 0.5 * (ff[:-1] + ff[1:])


def plot_u4_zoom(runs: Sequence[AnalyzedRun], window: tuple[float, float] = U4_ZOOM_WINDOW_S):
    """
    Plot the torque u4 of every run in ``window`` (the paper's Fig. 8).

    Drawn as held over each period; one line per run, labelled by strategy.

    The first axes holds the torques. Below it, for the minimum-energy runs, each
    run's u4 minus the minimum-norm inverse-dynamics torque of the desired
    trajectory averaged over the period (the ideal feed-forward) [mN m]: at full
    scale the strategies lie on each other, there their differences (multi-step
    smoothness, chattering) show.

    Returns
    -------
    matplotlib.figure.Figure

    """
    t0, t1 = window
    masks = [(r.t >= t0 - 0.5 * r.dt) & (r.t <= t1 + 0.5 * r.dt) for r in runs]
    dev_runs = [i for i, r in enumerate(runs)
                if r.redundancy != 'anti_backlash' and masks[i].any()]
    deviation = bool(dev_runs)
    fig, axes = _new_figure(2 if deviation else 1, 1, (9.5, 7.8 if deviation else 5.2),
                            sharex=True, **({'height_ratios': (3, 2)} if deviation else {}))
    ax = axes[0, 0]
    colors, labels = _colors(runs), _labels(runs)
    widths = _widths(len(runs), thin=1.1, step=0.5)
    for r, m, c, lab, lw in zip(runs, masks, colors, labels, widths):
        ax.plot(r.t[m], r.torque[m, 3], color=c, ls=_style(r), lw=lw,
                drawstyle='steps-post', label=lab)
    ax.set_ylabel('$u_4$ [N m]')
    ax.legend(loc='best', fontsize=9, framealpha=0.9)
    ax.set_title(f'Zoom of drive 4 torque $u_4$ at t = {t0:g}-{t1:g} s, all runs '
                 '(paper Fig. 8)', fontsize=11)
    if deviation:
        dev = axes[1, 0]
        for i in dev_runs:
            r, m = runs[i], masks[i]
            d = (r.torque[m, 3] - _feedforward_u4(r, m)) * 1e3
            dev.plot(r.t[m], d, color=colors[i], ls=_style(r), lw=1.3, zorder=3,
                     drawstyle='steps-post', label=labels[i])
        dev.axhline(0.0, color='0.6', lw=0.6, zorder=1)
        dev.set_ylabel('$u_4 - u_{4,\\mathrm{ff}}$ [mN m]')
        dev.set_title('minimum-energy runs: $u_4$ minus the ideal feed-forward (minimum-norm '
                      'inverse dynamics of the desired trajectory, period mean)', fontsize=9.5)
    for a in axes[:, 0]:
        a.grid(True, alpha=0.35)
        _mark_junctions(a, [tj for tj in runs[0].junction_times if t0 <= tj <= t1])
        a.set_xlim(t0, t1)
    axes[-1, 0].set_xlabel('t [s]')
    cap = _runs_caption(runs, junctions=False) + '. Torques held over each period'
    empty = [r.name for r, m in zip(runs, masks) if not m.any()]
    if empty:
        cap += f"; no samples in the window: {', '.join(empty)}"
    if len(empty) == len(runs):
        ax.text(0.5, 0.5, 'no samples in this window (the runs are shorter)',
                transform=ax.transAxes, ha='center', va='center', color='0.4')
    _caption(fig, cap)
    return fig


def plot_anti_backlash_torques(runs: Sequence[AnalyzedRun]):
    """
    Plot the torques of anti-backlash runs with the band ``|u| < preload`` shaded.

    The paper's Fig. 9.

    Parameters
    ----------
    runs : sequence of AnalyzedRun
        Anti-backlash runs; the band is the smallest preload among them (none if
        no run recorded its preload).

    Returns
    -------
    matplotlib.figure.Figure

    """
    preloads = [r.preload for r in runs if r.preload is not None]
    band = min(preloads) if preloads else None
    fig, _ = _torque_axes(runs, 'Drive torques with anti-backlash redundancy resolution '
                                '(paper Fig. 9)', band=band)
    cap = _runs_caption(runs)
    if band is None:
        cap += '; preload not recorded, band not drawn'
    elif len(set(preloads)) > 1:
        cap += f'; preloads {sorted(set(preloads))} N m, band = smallest'
    _caption(fig, cap)
    return fig


def _scaled(values: np.ndarray, units: Sequence[tuple[float, str]]) -> tuple[np.ndarray, str]:
    """``values`` in the first unit (factor, name) in which its peak is >= 0.1."""
    peak = float(np.max(np.abs(values))) if len(values) else 0.0
    for factor, name in units:
        if peak * factor >= 0.1:
            return values * factor, name
    factor, name = units[-1]
    return values * factor, name


def plot_aberrations(r: AnalyzedRun):
    """
    Plot the aberration of one run (the paper's Fig. 10-12).

    ``|E - E_d|`` [µm] and ``psi - psi_d`` (µrad, or nrad when below 0.1 µrad)
    vs t, and the actual vs desired path velocity and winding velocity.

    Returns
    -------
    matplotlib.figure.Figure

    """
    fig, axes = _new_figure(2, 2, (11.0, 7.2), sharex=True)
    err = r.position_error * 1e6
    epsi, unit = _scaled(r.psi_error, ((1e6, 'µrad'), (1e9, 'nrad')))
    ax = axes[0, 0]
    ax.plot(r.t, err, color='tab:blue', lw=0.9)
    rms = float(np.sqrt(np.mean(err ** 2)))
    ax.axhline(rms, color='tab:red', lw=1.0, ls='--', label=f'RMS {rms:.3g} µm')
    ax.set_ylabel('$|E - E_d|$ [µm]')
    ax.set_title(f'position aberration (max {np.max(err):.3g} µm)', fontsize=10)
    ax.legend(loc='upper right', fontsize=8)
    ax = axes[0, 1]
    ax.plot(r.t, epsi, color='tab:purple', lw=0.9)
    ax.axhline(0.0, color='0.3', lw=0.6)
    ax.set_ylabel(rf'$\psi - \psi_d$ [{unit}]')
    ax.set_title(f'winding aberration (max |·| {np.max(np.abs(epsi)):.3g} {unit})',
                 fontsize=10)
    v = np.hypot(r.velocity[:, 0], r.velocity[:, 1])
    vd = np.hypot(r.ref_vel[:, 0], r.ref_vel[:, 1])
    ax = axes[1, 0]
    ax.plot(r.t, vd, color='black', lw=2.6, label='desired')
    ax.plot(r.t, v, color='tab:orange', lw=1.1, ls='--', label='actual')
    ax.set_ylabel('path velocity $|v_E|$ [m/s]')
    ax.set_title(f'path velocity (max |actual - desired| = '
                 f'{np.max(np.abs(v - vd)) * 1e6:.3g} µm/s)', fontsize=10)
    ax.legend(loc='center', fontsize=8)
    ax = axes[1, 1]
    ax.plot(r.t, r.ref_vel[:, 2], color='black', lw=2.6, label='desired')
    ax.plot(r.t, r.velocity[:, 2], color='tab:green', lw=1.1, ls='--', label='actual')
    ax.set_ylabel(r'winding velocity $\dot\psi$ [rad/s]')
    dpsi = np.max(np.abs(r.velocity[:, 2] - r.ref_vel[:, 2]))
    ax.set_title(f'winding velocity (max |actual - desired| = {dpsi * 1e6:.3g} µrad/s)',
                 fontsize=10)
    ax.legend(loc='upper center', fontsize=8)
    for ax in axes.ravel():
        ax.grid(True, alpha=0.35)
        _mark_junctions(ax, r.junction_times)
    for ax in axes[1]:
        ax.set_xlabel('t [s]')
    fig.suptitle(f'Aberrations of the trajectory, {r.label} (paper Fig. 10-12)',
                 fontsize=11)
    _caption(fig, _runs_caption([r]))
    return fig


def aberration_file_names(runs: Sequence[AnalyzedRun]) -> list[str]:
    """
    Return the file name of each run's aberration figure.

    ``aberrations_<strategy>.png``; ``aberrations_<strategy>_<redundancy>.png``
    when a strategy occurs more than once, and the run name appended if that is
    still ambiguous.

    Returns
    -------
    list of str

    """
    def clean(s):
        return re.sub(r'[^A-Za-z0-9_.-]+', '_', s).strip('_') or 'run'

    names = [f'aberrations_{clean(r.strategy or r.name)}' for r in runs]
    for suffix in (lambda r: r.redundancy, lambda r: r.name):
        dupes = {n for n in names if names.count(n) > 1}
        names = [f'{n}_{clean(suffix(r))}' if n in dupes and suffix(r) else n
                 for n, r in zip(names, runs)]
    return [n + '.png' for n in names]


def _as_analyzed(runs) -> list[AnalyzedRun]:
    if isinstance(runs, (str, Path, AnalyzedRun)):
        runs = [runs]
    runs = list(runs)
    if not runs:
        raise ValueError('figures: runs is empty; give at least one run')
    paths = [r for r in runs if not isinstance(r, AnalyzedRun)]
    names = iter(run_names(paths))
    return [r if isinstance(r, AnalyzedRun) else load_run(r, next(names)) for r in runs]


def figures(runs, out_dir: str | Path) -> dict[str, Path]:
    """
    Write the PNG figures of the paper's Fig. 4-12 for the given runs.

    Parameters
    ----------
    runs : sequence of AnalyzedRun or of MCAP paths
        The runs; a path is read with :func:`load_run`, named by :func:`run_names`.
    out_dir : str or Path
        Created if needed.

    Returns
    -------
    dict of str to Path
        File name -> path of every figure written: ``desired_path.png`` (Fig. 4),
        ``kinematics.png`` (Fig. 5), ``torques.png`` (Fig. 6-7: the minimum-energy
        runs, or all runs if there is none), ``u4_zoom.png`` (Fig. 8, all runs),
        ``anti_backlash_torques.png`` (Fig. 9, only with an anti-backlash run) and
        one ``aberrations_<strategy>.png`` per run (Fig. 10-12, see
        :func:`aberration_file_names`).

    """
    runs = _as_analyzed(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}

    def save(name, fig):
        written[name] = _save(fig, out / name)

    save('desired_path.png', plot_desired_path(runs))
    save('kinematics.png', plot_kinematics(runs))
    min_energy = [r for r in runs if r.redundancy != 'anti_backlash'] or runs
    save('torques.png', plot_torques(min_energy))
    save('u4_zoom.png', plot_u4_zoom(runs))
    ab = [r for r in runs if r.redundancy == 'anti_backlash']
    if ab:
        save('anti_backlash_torques.png', plot_anti_backlash_torques(ab))
    for r, fname in zip(runs, aberration_file_names(runs)):
        save(fname, plot_aberrations(r))
    return written


# --------------------------------------------------------------------------------------
# Comparison table, metrics file, command line
# --------------------------------------------------------------------------------------


def _fmt(x: Any, scale: float = 1.0, digits: int = 4) -> str:
    if x is None:
        return '–'
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return f'{x * scale:.{digits}g}'


def comparison_table(runs: Sequence[AnalyzedRun]) -> str:
    """
    Markdown table comparing the runs, one row per run, units in the header.

    Returns
    -------
    str

    """
    header = ('run', 'strategy', 'redundancy', 'samples', 'RMS \\|E-E_d\\| [µm]',
              'max \\|E-E_d\\| [µm]', 'RMS \\|ψ-ψ_d\\| [µrad]', 'max \\|ψ-ψ_d\\| [µrad]',
              'max \\|u\\| [N m]', 'min \\|u_i\\| per drive 1-4 [N m]',
              'sign changes per drive 1-4', 'effort Σu²Δt [N² m² s]',
              'step time median / p99 [µs]')
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for r in runs:
        m = r.metrics
        st = m.get('step_time_us') or {}
        row = (
            r.name.replace('|', '\\|'), m['strategy'] or '–', m['redundancy'] or '–',
            str(m['steps']),
            _fmt(m['rms_position_error_m'], 1e6), _fmt(m['max_position_error_m'], 1e6),
            _fmt(m['rms_psi_error_rad'], 1e6), _fmt(m['max_psi_error_rad'], 1e6),
            _fmt(m['max_abs_torque_nm']),
            ', '.join(_fmt(v, digits=3) for v in m['min_abs_torque_nm']),
            ', '.join(str(v) for v in m['torque_sign_changes']),
            _fmt(m['torque_effort']),
            f"{_fmt(st.get('median'), digits=3)} / {_fmt(st.get('p99'), digits=3)}",
        )
        lines.append('| ' + ' | '.join(row) + ' |')
    return '\n'.join(lines) + '\n'


def _comparison_md(runs: Sequence[AnalyzedRun]) -> str:
    files = '\n'.join(f'- `{r.name}`: `{r.path}`' for r in runs)
    return (
        '# Comparison of the runs\n\n'
        'Written by `redpar-analyze`. Aberration: true platform pose (platform_state) '
        'against the reference at equal stamps; torques: applied torque (joint_states '
        'effort); effort = Σ u_i² Δt over the run; sign changes: of each drive torque; '
        'step time: controller compute time from /diagnostics (– when not recorded).\n\n'
        + comparison_table(runs) + '\nFiles:\n\n' + files + '\n')


def analyze(paths: Sequence[str | Path] | str | Path, out_dir: str | Path) -> dict:
    """
    Analyze recordings: ``metrics.json``, ``comparison.md`` and the figures.

    Parameters
    ----------
    paths : path or sequence of paths
        MCAP recordings (all are read before anything is written).
    out_dir : str or Path
        Output folder, created if needed.

    Returns
    -------
    dict
        ``metrics``: what ``metrics.json`` holds (the single metrics object for one
        file, else an object keyed by run name, in input order); ``runs``: run name
        -> :class:`AnalyzedRun`; ``figures``: file name -> path (see
        :func:`figures`); ``metrics_json``, ``comparison_md``: paths.

    Raises
    ------
    RecordingError
        A file is missing, not an MCAP recording, truncated, or lacks a topic.
    ValueError
        No path given.

    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise ValueError('analyze: no recording given')
    runs = [load_run(p, n) for p, n in zip(paths, run_names(paths))]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    by_name = {r.name: r.metrics for r in runs}
    metrics = runs[0].metrics if len(runs) == 1 else by_name
    metrics_json = out / 'metrics.json'
    with open(metrics_json, 'w', encoding='utf-8') as fh:
        json.dump(metrics, fh, indent=2)
        fh.write('\n')
    comparison_md = out / 'comparison.md'
    comparison_md.write_text(_comparison_md(runs), encoding='utf-8')
    figs = figures(runs, out)
    return {'metrics': metrics, 'runs': {r.name: r for r in runs}, 'figures': figs,
            'metrics_json': metrics_json, 'comparison_md': comparison_md}


def build_parser() -> argparse.ArgumentParser:
    """Build the parser of the command-line options of ``redpar-analyze``."""
    p = argparse.ArgumentParser(
        prog=_PROG,
        description='Analyze recorded runs (MCAP): DIR/metrics.json (the keys of '
                    "redpar-sim's metrics.json), DIR/comparison.md and the paper's "
                    'Fig. 4-12 as PNG files.')
    p.add_argument('files', nargs='+', type=Path, metavar='FILE.mcap',
                   help='recordings (ROS recorder or redpar-sim)')
    p.add_argument('--out', type=Path, default=Path('out/analysis'), metavar='DIR',
                   help='output folder (default out/analysis)')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``redpar-analyze``; returns the exit code (2 on a bad file)."""
    args = build_parser().parse_args(argv)
    try:
        result = analyze(args.files, args.out)
    except (RecordingError, OSError) as exc:
        msg = ' '.join(str(exc).split())
        print(f'{_PROG}: error: {msg}', file=sys.stderr)
        return 2
    for r in result['runs'].values():
        for note in r.notes:
            print(f'{_PROG}: warning: {r.name}: {note}', file=sys.stderr)
        m = r.metrics
        print(f"{r.name} ({r.label}): {m['steps']} samples, "
              f"RMS {m['rms_position_error_m'] * 1e6:.4g} um, "
              f"max {m['max_position_error_m'] * 1e6:.4g} um, "
              f"effort {m['torque_effort']:.4g} N^2 m^2 s")
    print(f"-> {args.out}/metrics.json, comparison.md, {len(result['figures'])} figures")
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
