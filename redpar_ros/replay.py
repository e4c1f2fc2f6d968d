"""
Replay of recordings, ``redpar-replay``: republish, what-if, recovery.

Three modes:

``redpar-replay FILE.mcap [--rate R] [--loop] [--topics T ...] [--clock [HZ]]``
    Republish the recorded serialized messages with the recorded timing, like
    ``ros2 bag play``: message ``i`` goes out ``(log_i - log_0) / R`` seconds after
    the start, on a publisher with the QoS the recording stores in
    ``offered_qos_profiles`` (:func:`playback_qos`). ``--clock`` publishes
    ``/clock`` from the recorded log time (at ``HZ`` of recorded time, 100 by
    default, or with each message for ``--clock 0``) instead of the recorded
    ``/clock``. The ROS side is :mod:`redpar_ros.nodes.player`; this module only
    reads the file and makes the schedule (:func:`playback_events`).

``redpar-replay FILE.mcap --controller STRATEGY [--param k=v ...] --out OUT.mcap``
    What-if, offline and without ROS (:func:`what_if`): the recorded feedback
    (``/redpar/joint_states``) and reference (``/redpar/reference``) go through
    a :class:`~redpar_ros.loop.ControlLoop` (the encoder state estimator and the
    control law, as the controller node runs them); OUT holds the recorded
    topics with the commands it would have produced on ``/redpar/command``
    (the recorded commands move to :data:`TOPIC_RECORDED_COMMAND`) and a
    ``redpar`` metadata record with ``whatif = true`` and the strategy. It is
    open loop: the states are the recorded ones, only the commands differ.

``redpar-replay --recover IN.mcap OUT.mcap``
    Salvage a recording whose recorder was killed (no summary, last chunk cut):
    :func:`redpar_ros.recording.recover`.

A file that is not an MCAP file, is truncated or lacks the topics gives a
one-line error on stderr and exit code 2; so does, for the what-if, a
non-finite value in the reference, a command or the platform state (named by
topic and stamp), bad ``redpar`` metadata (``dt``, ``preload``, ``params``) or
an output that cannot be written. A joint state with a non-finite value gets
no command, as the controller node rejects it (counted as skipped).
"""

from __future__ import annotations

import argparse
import bisect
from collections.abc import Iterable, Iterator, Mapping, Sequence
import dataclasses
import json
import math
import os
from pathlib import Path
import sys
from typing import Any

from mcap.reader import make_reader
import numpy as np
from redpar_ros import recording as R
from redpar_ros.controllers import COMMON_PARAMS, CONTROLLERS, ParameterError
from redpar_ros.controllers.base import check_torque, torque_bounds
from redpar_ros.loop import ControlLoop, shift_window
from redpar_ros.model import ModelError, RobotModel
from redpar_ros.recording import (
    COORDINATE_NAMES,
    DRIVE_NAMES,
    McapRecorder,
    METADATA_NAME,
    RecordingError,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    TOPIC_REFERENCE,
    TOPIC_TYPES,
)
from redpar_ros.simrecord import clock_bytes, JointStateEncoder, OFFERED_QOS
from redpar_ros.trajectory import ReferenceWindow
import yaml

__all__ = [
    'DEFAULT_CLOCK_HZ',
    'PlayChannel',
    'TOPIC_RECORDED_COMMAND',
    'WhatIfResult',
    'build_parser',
    'main',
    'play_channels',
    'playback_events',
    'playback_qos',
    'what_if',
]

TOPIC_RECORDED_COMMAND = '/redpar/recorded/command'
"""Where a what-if file keeps the commands of the recording it was made from."""
DEFAULT_CLOCK_HZ = 100.0
"""``/clock`` rate of ``--clock`` without a value [Hz of recorded time]."""
PLAYBACK_DEPTH = 1000
"""keep_last depth of the replay publishers (the recorded depth is usually unknown)."""

_INFINITE_NS = 9223372036854775807


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def _corrupt(path: Any, exc: BaseException) -> RecordingError:
    return RecordingError(f'{path}: corrupt MCAP data ({type(exc).__name__}: {exc})')


def _summary(path: str | Path):
    f = R._open_checked(path)  # missing file, not an MCAP file, no footer
    try:
        summary = make_reader(f).get_summary()
    except Exception as exc:  # McapError, struct.error, zstd errors...
        raise _corrupt(path, exc) from exc
    finally:
        f.close()
    if summary is None:
        raise RecordingError(f'{path}: MCAP file without a summary section (not indexed)')
    return summary


@dataclasses.dataclass(frozen=True)
class PlayChannel:
    """
    A recorded topic to republish.

    Attributes
    ----------
    topic : str
    type_name : str
        ``pkg/msg/Type``.
    qos : list of dict
        The recorded offered profiles (:func:`redpar_ros.recording.qos_profile`).
    count : int
        Recorded messages.

    """

    topic: str
    type_name: str
    qos: list
    count: int


def play_channels(path: str | Path, topics: Iterable[str] | None = None) -> list[PlayChannel]:
    """
    Return the ROS 2 (``cdr`` / ``ros2msg``) topics of a recording that have messages.

    Parameters
    ----------
    path : str or Path
        Recording (MCAP file).
    topics : iterable of str, optional
        Only these; each must be in the recording with at least one message.

    Raises
    ------
    RecordingError
        Not an MCAP file, truncated, corrupt, no ROS 2 messages, or a topic of
        ``topics`` missing.

    """
    summary = _summary(path)
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    found: dict[str, PlayChannel] = {}
    for ch in summary.channels.values():
        schema = summary.schemas.get(ch.schema_id)
        if ch.message_encoding != 'cdr' or schema is None or schema.encoding != 'ros2msg':
            continue
        try:
            qos = R.parse_qos_profiles_yaml(ch.metadata.get('offered_qos_profiles', ''))
        except RecordingError:
            qos = []
        n = int(counts.get(ch.id, 0))
        if n and ch.topic not in found:
            found[ch.topic] = PlayChannel(ch.topic, schema.name, qos, n)
    if topics is not None:
        wanted = list(dict.fromkeys(topics))
        missing = [t for t in wanted if t not in found]
        if missing:
            raise RecordingError(
                f"{path}: no messages on topic(s) {', '.join(missing)} "
                f"(recorded: {', '.join(sorted(found)) or 'none'})")
        return [found[t] for t in wanted]
    if not found:
        raise RecordingError(f'{path}: the recording has no ROS 2 (cdr) messages')
    return sorted(found.values(), key=lambda c: c.topic)


def playback_qos(profiles: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """
    Return the publisher QoS for replaying a topic, from its recorded offered profiles.

    Reliable (transient local) only if every recorded publisher was; keep_last
    with the largest recorded depth, at least :data:`PLAYBACK_DEPTH`; the finite
    lifespan and deadline of the first profile are kept (``/rosout``'s 10 s).

    Returns
    -------
    dict
        ``reliability`` ("reliable" or "best_effort"), ``durability``
        ("volatile" or "transient_local"), ``depth`` (int), ``lifespan_ns`` and
        ``deadline_ns`` (int or None for infinite).

    """
    profiles = list(profiles) or [R.DEFAULT_QOS]
    reliable = all(p['reliability'] == 'reliable' for p in profiles)
    latched = all(p['durability'] == 'transient_local' for p in profiles)

    def duration(key: str) -> int | None:
        d = profiles[0][key]
        ns = int(d['sec']) * 1_000_000_000 + int(d['nsec'])
        return None if ns >= _INFINITE_NS or ns == 0 else ns

    return {
        'reliability': 'reliable' if reliable else 'best_effort',
        'durability': 'transient_local' if latched else 'volatile',
        'depth': max([PLAYBACK_DEPTH] + [int(p['depth']) for p in profiles]),
        'lifespan_ns': duration('lifespan'),
        'deadline_ns': duration('deadline'),
    }


def _check_timing(rate: float, clock_hz: float | None) -> None:
    if not (rate > 0 and np.isfinite(rate)):
        raise RecordingError(f'--rate must be a positive number, got {rate}')
    if clock_hz is not None and not (clock_hz >= 0 and np.isfinite(clock_hz)):
        raise RecordingError(f'--clock must be >= 0 Hz, got {clock_hz}')


def playback_events(
    path: str | Path,
    topics: Iterable[str] | None = None,
    *,
    rate: float = 1.0,
    clock_hz: float | None = None,
) -> Iterator[tuple[float, str, bytes]]:
    """
    Yield the publication schedule of a recording, lazily, in log-time order.

    Parameters
    ----------
    path : str or Path
        Recording (MCAP file).
    topics : iterable of str, optional
        Only these topics (default all).
    rate : float
        Playback speed (2 plays twice as fast), > 0.
    clock_hz : float, optional
        Add ``/clock`` from the recorded log time: at this rate of recorded time
        [Hz], or before each message with a new log time for 0. The recorded
        ``/clock`` is then left out. None (default): no added clock.

    Yields
    ------
    offset : float
        When to publish, after the start of playback [s of wall time].
    topic : str
    data : bytes
        Serialized message (CDR).

    """
    _check_timing(rate, clock_hz)
    topic_list = None if topics is None else list(topics)
    period_ns = int(round(1e9 / clock_hz)) if clock_hz else 0
    f = R._open_checked(path)

    def generate() -> Iterator[tuple[float, str, bytes]]:
        first = tick = last_clock = None
        try:
            for _schema, channel, msg in make_reader(f).iter_messages(
                    topics=topic_list, log_time_order=True):
                if clock_hz is not None and channel.topic == TOPIC_CLOCK:
                    continue
                t = msg.log_time
                if first is None:
                    first = tick = t
                if period_ns:
                    while tick <= t:
                        yield (tick - first) * 1e-9 / rate, TOPIC_CLOCK, clock_bytes(tick)
                        tick += period_ns
                elif clock_hz is not None and t != last_clock:
                    yield (t - first) * 1e-9 / rate, TOPIC_CLOCK, clock_bytes(t)
                    last_clock = t
                yield (t - first) * 1e-9 / rate, channel.topic, msg.data
        except RecordingError:
            raise
        except Exception as exc:
            raise _corrupt(path, exc) from exc
        finally:
            f.close()

    return generate()


# --------------------------------------------------------------------------------------
# What-if
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class WhatIfResult:
    """
    Outcome of :func:`what_if`.

    Attributes
    ----------
    out : Path
    strategy : str
    params : dict
        Controller parameters used (besides the robot file's defaults).
    commands : int
        Commands computed (one per usable joint state).
    skipped : int
        Joint states without a reference, whose angles fit no pose, or that the
        controller node rejects (``rejected``).
    compared : int
        Commands with a recorded command of the same stamp.
    rms_difference, max_difference : float [N m]
        Over all drives, against the recorded commands (NaN if none compared).
    rms_per_drive : (4,) ndarray [N m]
    recorded_strategy : str
    rejected : int
        Of ``skipped``: joint states with a non-finite value or an effort beyond
        the torque limit, which the controller node rejects (no command).

    """

    out: Path
    strategy: str
    params: dict
    commands: int
    skipped: int
    compared: int
    rms_difference: float
    max_difference: float
    rms_per_drive: np.ndarray
    recorded_strategy: str
    rejected: int = 0


class _Matcher:
    """Column order by joint name (cached per name tuple)."""

    def __init__(self, canonical: Sequence[str], topic: str, path: Any) -> None:
        self.canonical, self.topic, self.path = tuple(canonical), topic, path
        self.cache: dict[tuple, list[int]] = {}

    def __call__(self, names: Sequence[str], values: Any, field: str, stamp: int,
                 finite: bool = True, point: int | None = None) -> np.ndarray:
        """Values in the canonical order; RecordingError for a non-finite one if ``finite``."""
        key = tuple(names)
        perm = self.cache.get(key)
        if perm is None:
            if sorted(key) != sorted(self.canonical):
                raise RecordingError(f'{self.path}: {self.topic}: joint names {list(key)}, '
                                     f'expected {list(self.canonical)}')
            perm = self.cache[key] = [key.index(n) for n in self.canonical]
        where = '' if point is None else f' of point {point}'
        arr = np.asarray(values, dtype=float)
        if arr.shape != (len(perm),):
            raise RecordingError(f'{self.path}: {self.topic}: message at stamp {stamp} ns has '
                                 f'{arr.size} {field} values{where} for {len(perm)} joints')
        arr = arr[perm]
        bad = R._nonfinite_text(self.canonical, arr) if finite else None
        if bad:
            raise RecordingError(f'{self.path}: {self.topic}: message at stamp {stamp} ns has '
                                 f'non-finite {field}{where} ({bad}); a recording of the '
                                 "package's nodes holds none")
        return arr


@dataclasses.dataclass
class _Recorded:
    meta: dict
    js: list  # (stamp, log time, q (4,), qdot (4,), effort (4,) or None), log-time order
    # (with a non-finite value: q None; the controller node rejects such a state)
    refs: dict  # stamp -> (y (m,3), ydot, yddot), the points of the message
    ref_log: list  # (log time, stamp) of the references, log-time order
    cmd: dict  # stamp -> recorded command (4,), the first one of a stamp
    truth: dict  # stamp -> X (6,) ground truth (runs made with ground_truth only)


def _load(path: Path, summary: Any) -> _Recorded:
    meta: dict[str, str] = {}
    for record in R._read_metadata_records(path):
        if record.name == METADATA_NAME:
            meta.update(record.metadata)
    ground_truth = meta.get('ground_truth') == 'true'
    needed = [TOPIC_JOINT_STATES, TOPIC_REFERENCE]
    if ground_truth:  # the run fed the controller the true state
        needed.append(TOPIC_PLATFORM_STATE)
    present = {ch.topic for ch in summary.channels.values()}
    missing = [t for t in needed if t not in present]
    if missing:
        raise RecordingError(f"{path}: the recording lacks {', '.join(missing)} "
                             f'(what-if needs the feedback and the reference)')
    topics = [TOPIC_JOINT_STATES, TOPIC_REFERENCE, TOPIC_COMMAND, TOPIC_PLATFORM_STATE]
    js_m = _Matcher(DRIVE_NAMES, TOPIC_JOINT_STATES, path)
    cmd_m = _Matcher(DRIVE_NAMES, TOPIC_COMMAND, path)
    ref_m = _Matcher(COORDINATE_NAMES, TOPIC_REFERENCE, path)
    ps_m = _Matcher(COORDINATE_NAMES, TOPIC_PLATFORM_STATE, path)
    rec = _Recorded(meta, [], {}, [], {}, {})
    for topic, type_name, log, msg in R.iter_messages(path, topics=topics):
        if type_name != TOPIC_TYPES[topic]:
            raise RecordingError(f'{path}: {topic} has type {type_name}, '
                                 f'expected {TOPIC_TYPES[topic]}')
        stamp = R.stamp_to_ns(msg.header.stamp)
        if topic == TOPIC_JOINT_STATES:
            effort = (js_m(msg.name, msg.effort, 'effort', stamp, False) if len(msg.effort)
                      else None)
            q = js_m(msg.name, msg.position, 'position', stamp, False)
            qd = js_m(msg.name, msg.velocity, 'velocity', stamp, False)
            if not (np.isfinite(q).all() and np.isfinite(qd).all()
                    and (effort is None or np.isfinite(effort).all())):
                q = None  # the controller node rejects it: no command
            rec.js.append((stamp, log, q, qd, effort))
        elif topic == TOPIC_REFERENCE:
            if not msg.points:
                continue
            rec.refs[stamp] = tuple(
                np.array([ref_m(msg.joint_names, getattr(p, f), f, stamp, point=i)
                          for i, p in enumerate(msg.points)])
                for f in ('positions', 'velocities', 'accelerations'))
            rec.ref_log.append((log, stamp))
        elif topic == TOPIC_COMMAND:
            u = cmd_m(msg.name, msg.effort, 'effort', stamp)
            rec.cmd.setdefault(stamp, u)
        else:  # TOPIC_PLATFORM_STATE: its values checked, used with ground_truth only
            X = [ps_m(msg.name, getattr(msg, f), f, stamp) for f in ('position', 'velocity')
                 if ground_truth or len(getattr(msg, f))]
            if ground_truth:
                rec.truth[stamp] = np.concatenate(X)
    if not rec.js or not rec.refs:
        raise RecordingError(f'{path}: no messages on {TOPIC_JOINT_STATES} or {TOPIC_REFERENCE}')
    return rec


def _latest_reference(rec: _Recorded, stamp: int, log: int) -> int | None:
    """
    Return the stamp of the reference the controller node would use for feedback ``stamp``.

    It is the one of the same stamp, else the latest one logged before the feedback.
    """
    if stamp in rec.refs:
        return stamp
    i = bisect.bisect_right(rec.ref_log, (log, math.inf)) - 1
    return rec.ref_log[i][1] if i >= 0 else None


def _window(rec: _Recorded, stamp: int, rows: int, dt: float) -> ReferenceWindow:
    """
    Return ``rows`` rows ``dt`` apart from the reference stamped ``stamp``.

    Its points, then the current samples of the later references, holding the last
    row available.

    Times as the controller node computes them (``stamp + i dt``).
    """
    y, yd, ydd = rec.refs[stamp]
    t = stamp * 1e-9 + dt * np.arange(rows)
    if len(y) >= rows:
        return ReferenceWindow(t, y[:rows], yd[:rows], ydd[:rows])
    dt_ns = int(round(dt * 1e9))
    parts = [(y, yd, ydd)]
    for j in range(len(y), rows):
        later = rec.refs.get(stamp + j * dt_ns)
        parts.append(tuple(a[:1] for a in later) if later is not None else
                     tuple(a[-1:] for a in parts[-1]))
    return ReferenceWindow(t, *(np.concatenate([part[i] for part in parts]) for i in range(3)))


def _robot(path: Path, meta: Mapping[str, str], robot: str | Path | None) -> RobotModel:
    if robot is not None:
        return RobotModel.from_yaml(robot)
    recorded = meta.get('robot_file')
    if recorded and Path(recorded).is_file():
        return RobotModel.from_yaml(recorded)
    if recorded:
        print(f'redpar-replay: note: {path}: robot file {recorded} not found, using the '
              'packaged robot (give --robot FILE)', file=sys.stderr)
    return RobotModel.default()


def _meta_number(path: Path, meta: Mapping[str, str], key: str, positive: bool = False) -> float:
    """Return the metadata ``key`` as a finite float (> 0 if ``positive``); else RecordingError."""
    text = meta[key]
    try:
        value = float(text)
    except (TypeError, ValueError):
        value = math.nan
    if not math.isfinite(value) or (positive and value <= 0):
        kind = 'positive number' if positive else 'finite number'
        raise RecordingError(f'{path}: the {METADATA_NAME!r} metadata has {key} = {text!r}, '
                             f'not a {kind}')
    return value


def _dt(path: Path, rec: _Recorded, model: RobotModel) -> float:
    """Return the recorded period: the metadata ``dt``, else the median feedback stamp step."""
    if 'dt' in rec.meta:
        return _meta_number(path, rec.meta, 'dt', positive=True)
    # a recorder node's file ({'source': 'redpar-recorder'}, no dt)
    stamps = np.array([js[0] for js in rec.js], dtype=np.int64)
    steps = np.diff(stamps)
    steps = steps[steps > 0]
    return float(np.median(steps)) * 1e-9 if len(steps) else float(model.dt_default)


def _recorded_params(path: Path, meta: Mapping[str, str], strategy: str) -> dict[str, Any]:
    """Return the recorded ``redundancy``, ``preload`` and (same strategy) ``params``."""
    chosen: dict[str, Any] = {}
    if meta.get('strategy') == strategy and meta.get('params'):
        try:
            params = json.loads(meta['params'])
        except ValueError:
            params = None
        if not isinstance(params, dict):
            raise RecordingError(f'{path}: the {METADATA_NAME!r} metadata has params = '
                                 f"{meta['params']!r}, not a JSON object (give --param "
                                 'NAME=VALUE, or run another strategy)')
        chosen.update(params)
    if 'redundancy' in meta:
        chosen['redundancy'] = meta['redundancy']
    if 'preload' in meta:
        chosen['preload'] = _meta_number(path, meta, 'preload')
    return chosen


def what_if(path: str | Path, strategy: str, out: str | Path, *,
            params: Mapping[str, Any] | None = None,
            robot: str | Path | None = None) -> WhatIfResult:
    """
    Run a controller on a recording's feedback and reference; write the result.

    Parameters
    ----------
    path : str or Path
        Recording (by the recorder node or ``redpar-sim``) with
        ``/redpar/joint_states`` and ``/redpar/reference``.
    strategy : str
        A name of :data:`redpar_ros.controllers.CONTROLLERS`.
    out : str or Path
        Output MCAP file (must differ from ``path``).
    params : mapping, optional
        Controller parameters. On top of the robot file's defaults the recorded
        ``redundancy`` and ``preload`` apply, and, for the recorded strategy,
        the recorded ``params``; ``params`` overrides all of them.
    robot : path, optional
        Robot YAML (default: the recorded ``robot_file`` if it exists, else the
        packaged robot).

    Returns
    -------
    WhatIfResult

    Notes
    -----
    It does what the controller node does with each ``/redpar/joint_states``
    message (:class:`~redpar_ros.loop.ControlLoop`): the reference is the one
    of the same stamp, else the latest one logged before, re-sampled at the
    feedback's stamp (:func:`~redpar_ros.loop.shift_window`); the state is
    estimated from the encoders, the first forward kinematics seeded with the
    reference pose (the recorded ground truth instead for a ``redpar-sim --ground-truth``
    run); the joint state's effort is the applied torque of a bumpless start;
    a re-sent state (same stamp) gets the same command again. One difference:
    a law whose horizon needs more points than a message has gets them from
    the later messages' current samples (the node would repeat the last point).
    The command is stamped with its joint state and logged at its log time.

    """
    src, dst = Path(path), Path(out)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError('what-if: the output file must differ from the input file')
    if dst.is_dir():
        raise RecordingError(f'{dst}: cannot write the what-if output: is a directory')
    if not dst.parent.is_dir():
        raise RecordingError(f'{dst}: cannot write the what-if output: {dst.parent} is not '
                             'a directory')
    if strategy not in CONTROLLERS:
        raise ParameterError(f'unknown strategy {strategy!r}; known: '
                             f"{', '.join(sorted(CONTROLLERS))}")
    summary = _summary(src)
    rec = _load(src, summary)
    meta = rec.meta
    model = _robot(src, meta, robot)
    dt = _dt(src, rec, model)
    chosen = _recorded_params(src, meta, strategy)
    chosen.update(params or {})
    gains = {k: v for k, v in chosen.items() if k not in COMMON_PARAMS}
    common = {k: v for k, v in chosen.items() if k in COMMON_PARAMS}
    loop = ControlLoop(model, dt, strategy, gains, **common)

    commands: dict[int, tuple[int, np.ndarray]] = {}  # joint-state index -> (stamp, u)
    skipped = rejected = 0
    answered = last = None
    t0 = rec.js[0][0] if rec.js else 0  # the time axis of take-overs, as the node's
    bounds = torque_bounds(model.torque_limit)
    for i, (stamp, log, q, qd, effort) in enumerate(rec.js):
        if q is None:  # a non-finite value: the node rejects the message
            skipped += 1
            rejected += 1
            continue
        if effort is not None:
            try:  # an effort beyond the drives' limit: the node rejects the message too
                effort = check_torque(effort, 'effort', bounds)
            except ValueError:
                skipped += 1
                rejected += 1
                continue
        if stamp == answered:  # a state the plant re-sent: answered with the same command
            commands[i] = (stamp, last)
            continue
        ref_stamp = _latest_reference(rec, stamp, log)
        if ref_stamp is None:
            skipped += 1
            continue
        offset = (stamp - ref_stamp) * 1e-9
        lead = max(int(math.floor(offset / dt + 1e-6)), 0)  # rows shift_window drops
        window = shift_window(_window(rec, ref_stamp, loop.horizon + 1 + lead, dt), offset, dt)
        try:
            X = rec.truth[stamp] if rec.truth else loop.estimate(q, qd, guess=window.y[0])
        except (ModelError, KeyError):
            skipped += 1
            continue
        u = np.array(loop.step(X, window, u_applied=effort, t=(stamp - t0) * 1e-9),
                     dtype=float)
        commands[i] = (stamp, u)
        answered, last = stamp, u
    ctrl = loop.ctrl

    _write_what_if(src, dst, summary, rec, commands, {
        'source': 'redpar-replay --controller',
        'whatif': 'true',
        'whatif_input': str(src),
        'strategy': strategy,
        'redundancy': str(ctrl.params['redundancy']),
        'preload': repr(float(ctrl.params['preload'])),
        'params': json.dumps({k: v for k, v in chosen.items()
                              if k not in ('redundancy', 'preload')},
                             sort_keys=True, default=str),
        'recorded_strategy': meta.get('strategy', ''),
        'recorded_source': meta.get('source', ''),
        'dt': repr(dt),
    })
    diffs = np.array([u - rec.cmd[s] for s, u in commands.values() if s in rec.cmd])
    if len(diffs):
        rms, worst = float(np.sqrt(np.mean(diffs ** 2))), float(np.max(np.abs(diffs)))
        per_drive = np.sqrt(np.mean(diffs ** 2, axis=0))
    else:
        rms = worst = float('nan')
        per_drive = np.full(len(DRIVE_NAMES), np.nan)
    return WhatIfResult(dst, strategy, chosen, len(commands), skipped, len(diffs), rms, worst,
                        per_drive, meta.get('strategy', ''), rejected)


def _write_what_if(src: Path, dst: Path, summary: Any, rec: _Recorded,
                   commands: Mapping[int, tuple[int, np.ndarray]],
                   whatif_meta: Mapping[str, str]) -> None:
    """
    Copy the recording to ``dst`` with ``commands`` on /redpar/command.

    Written to a temporary file next to ``dst``, renamed to ``dst`` once complete: on
    an error ``dst`` is left as it was.
    """
    topics = {ch.topic for ch in summary.channels.values()}
    enc = JointStateEncoder(DRIVE_NAMES)
    tmp = dst.with_name(f'.{dst.name}.tmp')
    try:
        out = McapRecorder(tmp)
    except OSError as exc:
        raise RecordingError(f'{dst}: cannot write the what-if output '
                             f'({exc.strerror or exc})') from exc
    done = False
    f = None
    try:
        f = R._open_checked(src)
        reader = make_reader(f)
        with out:
            for record in R._read_metadata_records(src):
                if record.name != R.ROSBAG2_METADATA_NAME:
                    out.add_metadata(record.name, record.metadata)
            out.add_metadata(METADATA_NAME, whatif_meta)
            cids: dict[int, int | None] = {}
            cmd_qos: Any = OFFERED_QOS[TOPIC_COMMAND]
            for ch in summary.channels.values():
                schema = summary.schemas.get(ch.schema_id)
                if schema is None or ch.message_encoding != 'cdr':
                    cids[ch.id] = None  # not a ROS 2 channel: left out
                    continue
                topic = ch.topic
                qos = ch.metadata.get('offered_qos_profiles') or None
                if topic == TOPIC_COMMAND:
                    cmd_qos = qos or cmd_qos
                    if TOPIC_RECORDED_COMMAND in topics:  # a what-if of a what-if
                        cids[ch.id] = None
                        continue
                    topic = TOPIC_RECORDED_COMMAND
                cids[ch.id] = out.add_channel(topic, schema.name, qos)
            cmd_cid = out.add_channel(TOPIC_COMMAND, TOPIC_TYPES[TOPIC_COMMAND], cmd_qos)
            index = 0
            for _schema, ch, msg in reader.iter_messages(log_time_order=True):
                cid = cids.get(ch.id)
                if cid is not None:
                    out.write(cid, msg.data, msg.log_time, msg.publish_time,
                              sequence=msg.sequence)
                if ch.topic == TOPIC_JOINT_STATES:
                    entry = commands.get(index)
                    index += 1
                    if entry is not None:
                        stamp, u = entry
                        out.write(cmd_cid, enc.encode(stamp, (), (), u), msg.log_time, stamp)
        os.replace(tmp, dst)
        done = True
    except RecordingError:
        raise
    except OSError as exc:  # writing (the input was read once already)
        raise RecordingError(f'{dst}: writing the what-if output failed '
                             f'({exc.strerror or exc})') from exc
    except Exception as exc:
        raise _corrupt(src, exc) from exc
    finally:
        if f is not None:
            f.close()
        if not done:
            try:
                out.close()
            except Exception:  # noqa: BLE001 - the error being raised says more
                pass
            tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """Build the parser of the command-line options of ``redpar-replay``."""
    p = argparse.ArgumentParser(
        prog='redpar-replay',
        description='Republish a recording with its timing (like ros2 bag play), run a '
                    'what-if controller on it offline (--controller), or recover a file '
                    'whose recorder was killed (--recover IN OUT).')
    p.add_argument('file', nargs='?', type=Path, help='recording (.mcap)')
    play = p.add_argument_group('playback')
    play.add_argument('--rate', type=float, default=1.0, metavar='R',
                      help='playback speed factor (default 1)')
    play.add_argument('--loop', action='store_true', help='play again from the start')
    play.add_argument('--topics', nargs='+', metavar='T', help='only these topics')
    play.add_argument('--clock', type=float, nargs='?', const=DEFAULT_CLOCK_HZ, default=None,
                      metavar='HZ', help='publish /clock from the recorded log time, at HZ '
                      f'of recorded time (default {DEFAULT_CLOCK_HZ:g}; 0: with each message)')
    play.add_argument('--delay', type=float, default=0.0, metavar='S',
                      help='wait S seconds before playing (discovery)')
    play.add_argument('--wait-for-subscribers', type=float, nargs='?', const=10.0,
                      default=None, metavar='S',
                      help='wait (at most S s, default 10) until every topic has a subscriber')
    wi = p.add_argument_group('what-if (offline, no ROS)')
    wi.add_argument('--controller', choices=sorted(CONTROLLERS), metavar='STRATEGY',
                    help='strategy to run on the recorded data '
                         f"({', '.join(sorted(CONTROLLERS))})")
    wi.add_argument('--param', action='append', default=[], metavar='NAME=VALUE',
                    help='controller parameter (repeatable)')
    wi.add_argument('--robot', type=Path, metavar='FILE',
                    help='robot YAML (default: the recorded robot_file, else the packaged one)')
    wi.add_argument('--out', type=Path, metavar='OUT.mcap', help='what-if output file')
    p.add_argument('--recover', nargs=2, type=Path, metavar=('IN', 'OUT'),
                   help='rewrite the complete chunks of a truncated recording as a valid file')
    return p


def _parse_params(items: Sequence[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, val = item.partition('=')
        if not sep or not key.strip():
            raise ParameterError(f'--param takes NAME=VALUE, got {item!r}')
        try:
            out[key.strip()] = yaml.safe_load(val)
        except yaml.YAMLError as exc:
            raise ParameterError(f'--param {key}: cannot parse {val!r}') from exc
    return out


def _one_line(exc: BaseException) -> str:
    return ' '.join(str(exc).split())


def _check_waits(delay: float, wait: float | None) -> None:
    if not (math.isfinite(delay) and delay >= 0):
        raise RecordingError(f'--delay must be a number of seconds >= 0, got {delay}')
    if wait is not None and not (math.isfinite(wait) and wait >= 0):
        raise RecordingError(f'--wait-for-subscribers must be a number of seconds >= 0, '
                             f'got {wait}')


def _run(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if args.recover is not None:
        if args.file is not None or args.controller:
            parser.error('--recover IN OUT takes no other file or mode')
        res = R.recover(*args.recover)
        state = 'complete' if res.complete else f'truncated: {res.detail}'
        print(f'{args.recover[0]} ({state}) -> {args.recover[1]}: {res.messages} messages '
              f'in {res.chunks} chunks, {res.channels} channels')
        return 0
    if args.file is None:
        if args.topics:  # nargs='+' took the file too
            parser.error('a recording FILE is required: --topics takes every argument after '
                         f'it (here {" ".join(args.topics)}); put FILE before --topics or '
                         'end the topics with --')
        parser.error('a recording FILE is required (or --recover IN OUT)')
    if args.controller:
        if args.out is None:
            parser.error('--controller needs --out OUT.mcap')
        res = what_if(args.file, args.controller, args.out,
                      params=_parse_params(args.param), robot=args.robot)
        vs = res.recorded_strategy or 'recorded'
        rejected = (f', {res.rejected} of them with a non-finite value or an effort beyond '
                    'the torque limit, which the controller node rejects' if res.rejected else '')
        print(f'what-if {res.strategy} on {args.file}: {res.commands} commands '
              f'({res.skipped} skipped{rejected}) -> {res.out}')
        if res.compared:
            drives = ', '.join(f'{v:.3g}' for v in res.rms_per_drive)
            print(f'vs the {vs} commands ({res.compared} compared): RMS difference '
                  f'{res.rms_difference:.4g} N m (per drive {drives}), max '
                  f'{res.max_difference:.4g} N m')
        else:
            print(f'no recorded {TOPIC_COMMAND} to compare with')
        return 0
    if args.param or args.out or args.robot:
        parser.error('--param, --out and --robot belong to --controller')
    _check_timing(args.rate, args.clock)
    _check_waits(args.delay, args.wait_for_subscribers)
    channels = play_channels(args.file, args.topics)
    topics = [c.topic for c in channels]

    def events() -> Iterator[tuple[float, str, bytes]]:
        return playback_events(args.file, topics, rate=args.rate, clock_hz=args.clock)

    try:
        from redpar_ros.nodes import player
    except ImportError as exc:
        raise RecordingError(f'playback needs rclpy and the message packages ({exc})') from exc
    return player.play(channels, events, loop=args.loop, delay=args.delay,
                       wait_for_subscribers=args.wait_for_subscribers,
                       clock=args.clock is not None)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``redpar-replay``; returns the exit code (2 on an error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _run(args, parser)
    except (RecordingError, ParameterError, ModelError, FloatingPointError, OSError) as exc:
        print(f'redpar-replay: error: {_one_line(exc)}', file=sys.stderr)
        return 2


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
