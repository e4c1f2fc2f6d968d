"""
Offline runs written as ROS recordings: ``redpar-sim`` output in the recorder's format.

:class:`SimRecorder` is the ``recorder`` callback of :func:`redpar_ros.sim.run`.
It writes the offline closed loop into an MCAP file laid out exactly like a
recording of the ROS nodes in lockstep mode made by the ``recorder`` node (same
topics, message types, schemas, QoS and type-hash metadata, stamps and log
times), so that :func:`redpar_ros.recording.read_run`, ``redpar-analyze`` and
``redpar-replay`` treat both alike. No ROS imports: messages are serialized by
precompiled CDR layouts (:class:`JointStateEncoder`, :class:`ReferenceEncoder`)
that produce the bytes of :func:`redpar_ros.recording.encode`, about 50 times
faster.

Time base: simulated time from 0, as the lockstep ROS run publishes it on
``/clock``. Period ``k`` has the stamp ``t_k = round(k * dt * 1e9)`` [ns], and
every message of the period is logged (log time and publish time) at ``t_k``,
in this order:

=========================  ===================================================
``/clock``                 ``clock = t_k``
``/redpar/reference``      ``points[0]`` = sample k, then the next
                           :data:`PREVIEW` samples (or the controller's horizon
                           if longer), ``time_from_start = j * dt``, as the
                           trajectory publisher sends them
``/redpar/joint_states``   ``drive_1..4``: encoder angles [rad], velocities
                           [rad/s]; effort = the torque being applied when the
                           encoders are read, i.e. the (saturated) torque held
                           over ``[t_{k-1}, t_k)`` (zero at k = 0), as the plant
                           node publishes it
``/redpar/platform_state`` ``x_E, y_E, psi`` ground truth: pose, velocity
``/redpar/command``        ``drive_1..4`` effort = commanded torque u(k);
                           ``header.stamp = t_k``, the stamp of the feedback it
                           answers
``/diagnostics``           every 0.5 s of simulated time (k = 0, 500, ... at
                           1 kHz), statuses named like the nodes':
                           ``redpar/controller`` (strategy, redundancy,
                           cycles) and ``redpar/plant_simulator`` (steps,
                           saturated steps so far)
=========================  ===================================================

plus a Metadata record ``redpar`` (:data:`redpar_ros.recording.METADATA_NAME`)
with the run description (:func:`run_metadata`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import json
import os
from pathlib import Path
import struct
from typing import Any

import numpy as np
from redpar_ros import config_path
from redpar_ros.recording import (
    COORDINATE_NAMES,
    DEFAULT_CHUNK_SIZE,
    DEFAULT_FLUSH_INTERVAL_NS,
    DRIVE_NAMES,
    encode,
    McapRecorder,
    METADATA_NAME,
    qos_profile,
    RecordingError,
    TOPIC_CLOCK,
    TOPIC_COMMAND,
    TOPIC_DIAGNOSTICS,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    TOPIC_REFERENCE,
    TOPIC_TYPES,
)

__all__ = [
    'DIAGNOSTICS_PERIOD',
    'PREVIEW',
    'JointStateEncoder',
    'LOOP_DEADLINE_NS',
    'OFFERED_QOS',
    'ReferenceEncoder',
    'SIM_TOPICS',
    'SimRecorder',
    'applied_torques',
    'clock_bytes',
    'run_metadata',
    'stamp_ns',
]

SIM_TOPICS = (
    TOPIC_CLOCK,
    TOPIC_REFERENCE,
    TOPIC_JOINT_STATES,
    TOPIC_PLATFORM_STATE,
    TOPIC_COMMAND,
    TOPIC_DIAGNOSTICS,
)
"""Topics of an offline recording, in the order they are written each period."""

DIAGNOSTICS_PERIOD = 0.5
"""Period of the ``/diagnostics`` summary [s of simulated time] (2 Hz, as the nodes)."""
PREVIEW = 10
"""Samples after the current one in each reference message (the trajectory
publisher's default ``preview``; more if the controller's horizon is longer)."""


def _offered(reliability: str, deadline_ns: int | None = None) -> dict[str, Any]:
    # What rmw_fastrtps reports for a discovered publisher (and so what the
    # recorder node stores): history and depth are not part of DDS discovery
    # (history "unknown", depth 0), unset durations are RMW_DURATION_INFINITE.
    return qos_profile(history='unknown', depth=0, reliability=reliability,
                       durability='volatile', deadline=deadline_ns)


LOOP_DEADLINE_NS = 100_000_000
"""Deadline the nodes offer on the loop topics [ns] (``nodes/common.py``: 0.1 s)."""

OFFERED_QOS: dict[str, list[dict[str, Any]]] = {
    TOPIC_CLOCK: [_offered('reliable')],
    TOPIC_REFERENCE: [_offered('best_effort', LOOP_DEADLINE_NS)],
    TOPIC_JOINT_STATES: [_offered('best_effort', LOOP_DEADLINE_NS)],
    TOPIC_PLATFORM_STATE: [_offered('best_effort', LOOP_DEADLINE_NS)],
    TOPIC_COMMAND: [_offered('best_effort', LOOP_DEADLINE_NS)],
    TOPIC_DIAGNOSTICS: [_offered('reliable')],
}
"""Offered QoS stored per topic, as the recorder node reads it from the graph of
a ROS run: one publisher per topic, with the profiles of ``nodes/common.py``
(loop topics best effort with a 0.1 s deadline; ``/clock`` and
``/diagnostics`` reliable; all volatile)."""

_ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR little endian, options 0


def stamp_ns(k: int, dt: float) -> int:
    """Stamp of period ``k`` [ns]: ``round(k * dt * 1e9)``, simulated time from 0."""
    return int(round(k * dt * 1e9))


# --------------------------------------------------------------------------------------
# Precompiled CDR layouts
# --------------------------------------------------------------------------------------


class _Layout:
    """
    A ``struct`` format for a fixed CDR (XCDR1, little endian) message layout.

    Offsets count from the end of the 4-byte encapsulation header, as CDR
    alignment does; alignment padding is written as zero bytes (``x``), like
    :func:`redpar_ros.recording.encode`.
    """

    def __init__(self) -> None:
        self.parts = ['<4s']
        self.offset = 0
        self.double_offsets: list[int] = []  # body offset of every double, in order

    def _align(self, size: int) -> None:
        pad = -self.offset % size
        if pad:
            self.parts.append(f'{pad}x')
            self.offset += pad

    def prim(self, code: str) -> None:
        size = struct.calcsize(code)
        self._align(size)
        self.parts.append(code)
        self.offset += size

    def string(self, text: bytes) -> tuple[int, bytes]:
        """Add a string; returns its pack arguments (length with NUL, bytes)."""
        self.prim('I')
        self.parts.append(f'{len(text) + 1}s')  # struct pads the NUL
        self.offset += len(text) + 1
        return len(text) + 1, text

    def doubles(self, n: int) -> None:
        self.prim('I')
        if n:
            self._align(8)
            self.parts.append(f'{n}d')
            self.double_offsets.extend(range(self.offset, self.offset + 8 * n, 8))
            self.offset += 8 * n

    def header(self, frame_id: str, names: Sequence[str]) -> tuple:
        """``std_msgs/Header`` after the stamp, then a string sequence; pack args."""
        self.prim('i')  # stamp.sec
        self.prim('I')  # stamp.nanosec
        args = list(self.string(frame_id.encode('utf-8')))
        self.prim('I')
        args.append(len(names))
        for name in names:
            args.extend(self.string(name.encode('utf-8')))
        return tuple(args)

    def compile(self) -> struct.Struct:  # noqa: A003
        return struct.Struct(''.join(self.parts))


def _split_stamp(stamp: int) -> tuple[int, int]:
    sec, nanosec = divmod(int(stamp), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise RecordingError(f'stamp {stamp} ns does not fit builtin_interfaces/Time')
    return sec, nanosec


class JointStateEncoder:
    """
    Fast CDR serializer of ``sensor_msgs/msg/JointState`` for fixed joint names.

    Parameters
    ----------
    names : sequence of str
        Joint names (``name`` field).
    frame_id : str, optional

    Examples
    --------
    >>> enc = JointStateEncoder(DRIVE_NAMES)
    >>> data = enc.encode(1_000_000, q, qdot, tau)        # doctest: +SKIP
    >>> data == encode("sensor_msgs/msg/JointState",
    ...                joint_state_msg(1_000_000, DRIVE_NAMES, q, qdot, tau))  # doctest: +SKIP
    True

    """

    def __init__(self, names: Sequence[str], frame_id: str = '') -> None:
        self.names = tuple(names)
        self.frame_id = frame_id
        self._layouts: dict[tuple[int, int, int], tuple[struct.Struct, tuple]] = {}

    def _layout(self, sizes: tuple[int, int, int]) -> tuple[struct.Struct, tuple]:
        layout = _Layout()
        mid = layout.header(self.frame_id, self.names)
        for n in sizes:
            layout.doubles(n)
        entry = (layout.compile(), mid)
        self._layouts[sizes] = entry
        return entry

    def encode(self, stamp: int, position: Any = (), velocity: Any = (),
               effort: Any = ()) -> bytes:
        """
        CDR bytes of the message.

        Parameters
        ----------
        stamp : int
            ``header.stamp`` [ns].
        position, velocity, effort : array_like, shape (m,) or empty
            Values per joint [rad, rad/s, N m] (or [m, m/s] for coordinates).

        """
        pos = np.asarray(position, dtype=float).ravel().tolist()
        vel = np.asarray(velocity, dtype=float).ravel().tolist()
        eff = np.asarray(effort, dtype=float).ravel().tolist()
        sizes = (len(pos), len(vel), len(eff))
        s, mid = self._layouts.get(sizes) or self._layout(sizes)
        sec, nanosec = _split_stamp(stamp)
        return s.pack(_ENCAPSULATION, sec, nanosec, *mid,
                      sizes[0], *pos, sizes[1], *vel, sizes[2], *eff)


class ReferenceEncoder:
    """
    Fast CDR serializer of the ``trajectory_msgs/msg/JointTrajectory`` reference.

    The layout of :func:`redpar_ros.recording.reference_msg`: ``points[j]`` has
    positions, velocities and accelerations (3 each), no effort, and
    ``time_from_start = j * dt_ns``.

    Parameters
    ----------
    dt_ns : int
        Sample period [ns].
    joint_names : sequence of str, optional
        Default ``x_E, y_E, psi``.
    frame_id : str, optional

    """

    def __init__(self, dt_ns: int, joint_names: Sequence[str] = COORDINATE_NAMES,
                 frame_id: str = '') -> None:
        self.dt_ns = int(dt_ns)
        self.joint_names = tuple(joint_names)
        self.frame_id = frame_id
        self._layouts: dict[int, tuple[bytes, np.ndarray]] = {}

    def _layout(self, n: int) -> tuple[bytes, np.ndarray]:
        # The whole message is packed once with zero values; encode() then only
        # writes the stamp and the doubles (all 8-aligned in the body) into a copy.
        m = len(self.joint_names)
        layout = _Layout()
        mid = layout.header(self.frame_id, self.joint_names) + (n,)
        layout.prim('I')  # number of points
        args: list = []
        for j in range(n):
            for width in (m, m, m, 0):
                layout.doubles(width)
                args += [width] + [0.0] * width
            layout.prim('i')  # time_from_start.sec
            layout.prim('I')  # time_from_start.nanosec
            args += _split_stamp(j * self.dt_ns)
        template = layout.compile().pack(_ENCAPSULATION, 0, 0, *mid, *args)
        index = np.array(layout.double_offsets, dtype=np.intp) // 8
        entry = self._layouts[n] = (template, index)
        return entry

    def encode(self, stamp: int, y: Any, ydot: Any, yddot: Any) -> bytes:
        """
        CDR bytes of the message.

        Parameters
        ----------
        stamp : int
            ``header.stamp`` = time of row 0 [ns].
        y, ydot, yddot : array_like, shape (n, 3) or (3,)
            Pose, velocity and acceleration of the current sample (row 0) and
            the preview.

        """
        rows = np.hstack([np.atleast_2d(np.asarray(a, dtype=float)) for a in (y, ydot, yddot)])
        m = len(self.joint_names)
        if rows.shape[1] != 3 * m:
            raise RecordingError(
                f'reference: y, ydot, yddot must have {m} columns each, got {rows.shape[1]} in all'
            )
        n = rows.shape[0]
        template, index = self._layouts.get(n) or self._layout(n)
        buf = bytearray(template)
        body = np.frombuffer(buf, dtype='<f8', offset=4, count=(len(buf) - 4) // 8)
        body[index] = rows.ravel()  # rows: y, ydot, yddot of each point, in field order
        _STAMP.pack_into(buf, 4, *_split_stamp(stamp))
        return bytes(buf)


_STAMP = struct.Struct('<iI')
_CLOCK = struct.Struct('<4siI')


def clock_bytes(ns: int) -> bytes:
    """CDR bytes of ``rosgraph_msgs/msg/Clock`` with ``clock`` = ``ns`` [ns]."""
    return _CLOCK.pack(_ENCAPSULATION, *_split_stamp(ns))


# --------------------------------------------------------------------------------------
# The recorder callback
# --------------------------------------------------------------------------------------


def _file_name(path: str | os.PathLike | None, default: str) -> str:
    return str(Path(path)) if path is not None else str(config_path(default))


def run_metadata(config: Any, trajectory: Any, *, robot_file: Any = None,
                 trajectory_file: Any = None, robot_name: str | None = None) -> dict[str, str]:
    """
    Return the ``redpar`` Metadata record of an offline run.

    Parameters
    ----------
    config : redpar_ros.sim.SimConfig
        The run's configuration.
    trajectory : redpar_ros.trajectory.Trajectory
        The run's reference (its ``dt`` and ``n_samples``).
    robot_file, trajectory_file : path, optional
        The YAML files given to ``redpar-sim`` (default: the packaged
        ``config/robot.yaml`` and ``config/trajectory.yaml``).
    robot_name : str, optional
        The robot's name, written as ``robot`` when given.

    Returns
    -------
    dict of str to str
        ``source = "redpar-sim"``, ``strategy``, ``redundancy``, ``preload``
        [N m], ``noise`` [m], ``mismatch``, ``friction`` [N m s/rad], ``backlash``
        [rad], ``seed``, ``ground_truth``, ``params`` (JSON of the extra
        controller parameters), ``dt`` [s], ``steps``, ``robot_file``,
        ``trajectory_file`` (and ``robot``, the robot's name, when given;
        ``changes``, JSON ``[[k, {name: value}], ...]``, when the run had any;
        ``miss_fraction``, ``stalls`` (JSON ``[[k, n, every], ...]``) and
        ``gap_fallback`` when states were missed or the fallback is off;
        ``answer_times``, JSON ``{law: [median, p99]}`` [s], and ``gap_fallback``
        when the run emulated the real-time loop's timing).
        Numbers are ``repr`` strings, so ``float(value)`` is exact.

    """
    meta = {
        'source': 'redpar-sim',
        'strategy': str(config.strategy),
        'redundancy': str(config.redundancy),
        'preload': repr(float(config.preload)),
        'noise': repr(float(config.noise)),
        'mismatch': repr(float(config.mismatch)),
        'friction': repr(float(config.friction)),
        'backlash': repr(float(getattr(config, 'backlash', 0.0))),
        'seed': str(int(config.seed)),
        'ground_truth': 'true' if config.ground_truth else 'false',
        'params': json.dumps(dict(config.params), sort_keys=True, default=_json_default),
        'dt': repr(float(trajectory.dt)),
        'steps': str(int(trajectory.n_samples)),
        'robot_file': _file_name(robot_file, 'robot.yaml'),
        'trajectory_file': _file_name(trajectory_file, 'trajectory.yaml'),
    }
    if robot_name:
        meta['robot'] = str(robot_name)
    changes = getattr(config, 'changes', ())
    if changes:  # JSON [[k, {name: value}], ...], a gain named "law.name" as the node does
        meta['changes'] = json.dumps(
            [[int(k), {'.'.join(key) if isinstance(key, tuple) else key: value
                       for key, value in dict(change).items()}] for k, change in changes],
            default=_json_default)
    missed = getattr(config, 'miss_fraction', 0.0) or getattr(config, 'stalls', ())
    fallback = getattr(config, 'gap_fallback', True)
    answer_times = getattr(config, 'answer_times', None)
    if missed or not fallback:
        meta['miss_fraction'] = repr(float(getattr(config, 'miss_fraction', 0.0)))
        meta['stalls'] = json.dumps([[int(v) for v in s] for s in getattr(config, 'stalls', ())])
    if answer_times:
        meta['answer_times'] = json.dumps({str(law): [float(v) for v in value]
                                           for law, value in sorted(answer_times.items())})
    if missed or not fallback or answer_times:
        meta['gap_fallback'] = 'true' if fallback else 'false'
    return meta


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f'cannot store {type(value).__name__} in the params metadata')


class SimRecorder:
    """
    Write an offline run (:func:`redpar_ros.sim.run`) as a ROS 2 MCAP recording.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (``DIR/run.mcap`` for ``redpar-sim``); created or truncated.
    config : redpar_ros.sim.SimConfig
    trajectory : redpar_ros.trajectory.Trajectory
        Gives the period ``dt`` [s].
    robot_file, trajectory_file : path, optional
        Recorded in the metadata (see :func:`run_metadata`).
    robot_name : str, optional
    preview : int, optional
        Samples after the current one in each reference message (default
        :data:`PREVIEW`; the controller's window is used if it is longer).
    chunk_size : int, optional
        Chunk size [bytes] (:class:`redpar_ros.recording.McapRecorder`).

    Notes
    -----
    Use :meth:`record` as the ``recorder`` argument of :func:`redpar_ros.sim.run`
    and call :meth:`close` afterwards (or use the object as a context manager).
    Chunks are written every 0.5 s of simulated time, like the recorder node.

    Examples
    --------
    >>> with SimRecorder("run.mcap", config, traj) as rec:       # doctest: +SKIP
    ...     result = run(config, model, traj, recorder=rec.record)

    """

    def __init__(self, path: str | os.PathLike, config: Any, trajectory: Any, *,
                 robot_file: Any = None, trajectory_file: Any = None,
                 robot_name: str | None = None, preview: int = PREVIEW,
                 chunk_size: int = DEFAULT_CHUNK_SIZE) -> None:
        dt = float(trajectory.dt)
        if not (np.isfinite(dt) and dt > 0):
            raise RecordingError(f'trajectory.dt must be a positive period in s, got {dt}')
        if int(preview) != preview or preview < 0:
            raise RecordingError(f'preview must be an integer >= 0, got {preview!r}')
        self.dt = dt
        self.preview = int(preview)
        self.strategy = str(config.strategy)
        self.redundancy = str(config.redundancy)
        self._traj = trajectory
        self._diag_every = max(1, int(round(DIAGNOSTICS_PERIOD / dt)))
        self._js = JointStateEncoder(DRIVE_NAMES)
        self._pose = JointStateEncoder(COORDINATE_NAMES)
        self._ref = ReferenceEncoder(int(round(dt * 1e9)))
        self._prev_applied = np.zeros(len(DRIVE_NAMES))
        self._steps = self._cycles = 0  # (periods; states the controller answered)
        self._saturated = 0
        self._rec = McapRecorder(path, chunk_size=chunk_size,
                                 flush_interval_ns=DEFAULT_FLUSH_INTERVAL_NS)
        try:
            self._rec.add_metadata(METADATA_NAME, run_metadata(
                config, trajectory, robot_file=robot_file,
                trajectory_file=trajectory_file, robot_name=robot_name))
            self._cid = {topic: self._rec.add_channel(topic, TOPIC_TYPES[topic],
                                                      OFFERED_QOS[topic])
                         for topic in SIM_TOPICS}
        except BaseException:
            self._rec.close()
            raise

    @property
    def path(self) -> Path:
        """Output file."""
        return self._rec.path

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._rec.message_count

    def record(self, k: int, t: float, fields: Mapping[str, Any]) -> None:
        """
        Write period ``k`` (the ``recorder`` callback of :func:`redpar_ros.sim.run`).

        Parameters
        ----------
        k : int
            Period index.
        t : float
            ``k * dt`` [s] (the stamp is computed from ``k``).
        fields : mapping
            ``ref`` (ReferenceWindow), ``pose`` (3,) and ``velocity`` (3,) ground
            truth, ``q`` (4,) and ``qdot`` (4,) encoder readings, ``command`` (4,)
            and ``applied`` (4,) torques [N m] (applied over ``[t_k, t_k+1)``).
            A state the controller missed has ``command`` None (no command is
            written) and may have ``ref`` None (the trajectory's window of k).

        """
        stamp = stamp_ns(k, self.dt)
        rec, cid = self._rec, self._cid
        ref = fields['ref']
        if ref is None or len(ref.t) < self.preview + 1:  # the publisher's longer preview
            ref = self._traj.window(k, self.preview)
        command = fields['command']
        applied = np.asarray(fields['applied'], dtype=float)
        rec.write(cid[TOPIC_CLOCK], clock_bytes(stamp), stamp, stamp)
        rec.write(cid[TOPIC_REFERENCE], self._ref.encode(stamp, ref.y, ref.ydot, ref.yddot),
                  stamp, stamp)
        rec.write(cid[TOPIC_JOINT_STATES],
                  self._js.encode(stamp, fields['q'], fields['qdot'], self._prev_applied),
                  stamp, stamp)
        rec.write(cid[TOPIC_PLATFORM_STATE],
                  self._pose.encode(stamp, fields['pose'], fields['velocity']), stamp, stamp)
        if command is not None:
            command = np.asarray(command, dtype=float)
            rec.write(cid[TOPIC_COMMAND], self._js.encode(stamp, (), (), command), stamp,
                      stamp)
            self._saturated += int(np.any(command != applied))
            self._cycles += 1
        self._prev_applied = applied.copy()
        self._steps += 1
        if k % self._diag_every == 0:
            rec.write(cid[TOPIC_DIAGNOSTICS], self._diagnostics(stamp), stamp, stamp)

    def _diagnostics(self, stamp: int) -> bytes:
        controller = {'strategy': self.strategy, 'redundancy': self.redundancy,
                      'cycles': self._cycles}
        plant = {'mode': 'redpar-sim', 'sim time [s]': stamp * 1e-9, 'steps': self._steps,
                 'saturated steps': self._saturated}
        status = [
            {'level': 0, 'name': f'redpar/{name}', 'message': 'ok', 'hardware_id': 'redpar',
             'values': [{'key': key, 'value': f'{v:.6g}' if isinstance(v, float) else str(v)}
                        for key, v in values.items()]}
            for name, values in (('controller', controller), ('plant_simulator', plant))]
        return encode(TOPIC_TYPES[TOPIC_DIAGNOSTICS],
                      {'header': {'stamp': stamp, 'frame_id': ''}, 'status': status})

    def close(self) -> None:
        """Finish the file (last chunk, summary, index). Idempotent."""
        self._rec.close()

    def __enter__(self) -> SimRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def applied_torques(run: Any, torque_limit: Any) -> np.ndarray:
    """
    Return the applied torque per command, from a recording.

    ``/redpar/joint_states`` at ``t_k`` carries the torque applied over
    ``[t_{k-1}, t_k)``; so the torque applied over ``[t_k, t_{k+1})``, in
    answer to the command stamped ``t_k``, is the effort of the next joint
    state. The last command has no next joint state: its torque is the command
    saturated at ``torque_limit``, as the plant does.

    Parameters
    ----------
    run : redpar_ros.recording.Run
        The recording, as :func:`redpar_ros.recording.read_run` gives it.
    torque_limit : float or (4,) array_like [N m]
        The plant's torque limit, which saturates the last command.

    Returns
    -------
    (k, 4) ndarray [N m]
        Row i is the torque applied in answer to ``run.torque_cmd[i]``.

    """
    lim = np.asarray(torque_limit, dtype=float)
    by_stamp = {int(t): i for i, t in enumerate(run.t_js_ns)}
    stamps = run.t_js_ns
    out = np.clip(run.torque_cmd, -lim, lim)
    for i, t in enumerate(run.t_cmd_ns):
        j = by_stamp.get(int(t))
        if j is not None and j + 1 < len(stamps):
            out[i] = run.effort_applied[j + 1]
    return out
