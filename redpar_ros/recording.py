r"""
Recording core: MCAP files in the ROS 2 (rosbag2) profile, without ROS imports.

This module writes and reads the recordings of the package. It is part of the
numerical core: it never imports ``rclpy`` or a ROS message package. It deals in
serialized CDR bytes and in message definitions read from the ``.msg`` / ``.json``
files that the ROS message packages install (``share/<pkg>/msg/<Type>.msg``).

File format
-----------
A recording is a single chunked, indexed MCAP file that ``ros2 bag info FILE.mcap``
and ``ros2 bag play FILE.mcap`` (ROS 2 Jazzy, rosbag2 0.26, storage plugin
``rosbag2_storage_mcap``) accept, written the way that plugin writes it:

* Header profile ``ros2``.
* One Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data =
  the full concatenated definition built by :func:`message_definition` (the
  top-level ``.msg`` text, then for every dependency, depth first in sorted order
  and each once: ``"\n" + "=" * 80 + "\nMSG: pkg/Type\n"`` and its ``.msg`` text,
  as rosbag2's ``LocalMessageDefinitionSource::get_full_text``).
* One Channel per topic, message encoding ``cdr``, with the two metadata keys of
  rosbag2's ``MCAPStorage::create_topic``:

  ``offered_qos_profiles``
      the YAML string of ``rosbag2_storage::serialize_rclcpp_qos_vector``
      (metadata version 9: policy names as strings), e.g.::

          - history: keep_last
            depth: 10
            reliability: reliable
            durability: volatile
            deadline:
              sec: 9223372036
              nsec: 854775807
            lifespan:
              sec: 9223372036
              nsec: 854775807
            liveliness: automatic
            liveliness_lease_duration:
              sec: 9223372036
              nsec: 854775807
            avoid_ros_namespace_conventions: false

      (``sec: 9223372036, nsec: 854775807`` is ``RMW_DURATION_INFINITE``, what
      Fast DDS reports for an unset duration.) See :func:`qos_profile` and
      :func:`qos_profiles_yaml`.
  ``topic_type_hash``
      the ``RIHS01_...`` type hash (:func:`type_hash`).

* Messages in zstd-compressed chunks, with message indexes, chunk indexes,
  statistics, repeated schemas/channels, metadata indexes and summary offsets
  (the ``mcap`` package's :class:`mcap.writer.Writer`).
* A Metadata record named ``rosbag2`` with the single key ``serialized_metadata``:
  the YAML of ``rosbag2_storage::BagMetadata`` (version 9, ``storage_identifier:
  mcap``, ``ros_distro: jazzy``, topics with message counts, ``files``,
  ``custom_data``...), as ``MCAPStorage::update_metadata`` writes it since rosbag2
  0.25 ("Store serialized metadata in MCAP file", ros2/rosbag2#1423). Like
  rosbag2 it is written twice: when the file is opened and when it is closed;
  readers take the last one. (Older rosbag2 wrote a key ``ROS_DISTRO`` instead;
  Jazzy still reads it but no longer writes it.)
* Package convention: Metadata records named ``redpar`` (:data:`METADATA_NAME`)
  hold the run description (strategy, controller parameters...) as string
  key/values, written with :meth:`McapRecorder.add_metadata`; :func:`read_run`
  merges them into :attr:`Run.metadata`.

Durability
----------
:class:`McapRecorder` ends the current chunk when it holds ``chunk_size`` bytes or
spans ``flush_interval_ns`` of log time (0.5 s by default), writes it and flushes
the file object, so a process killed with SIGKILL loses at most the chunk in
progress (and the summary section). Such a file has no footer: the readers here
raise :class:`RecordingError`, and :func:`recover` rewrites everything up to the
last complete chunk into a valid indexed file (like ``pymcap-cli recover`` or
``mcap recover``).

Topics
------
The package's topics are the ``TOPIC_*`` constants (:data:`TOPIC_TYPES` maps them
to their message types). Joint arrays are always matched by joint name, never by
position (:data:`DRIVE_NAMES`, :data:`COORDINATE_NAMES`).

Units: SI; times are integer nanoseconds (since the epoch, or since the start of
the simulation for simulated time) unless said otherwise.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
import dataclasses
import functools
import io
import json
import math
import operator
import os
from pathlib import Path
import re
import struct
import sys
import threading
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as _McapWriter
from mcap_ros2._dynamic import generate_dynamic
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import yaml

__all__ = [
    'COORDINATE_NAMES',
    'DEFAULT_CHUNK_SIZE',
    'DEFAULT_FLUSH_INTERVAL_NS',
    'DEFAULT_QOS',
    'DRIVE_NAMES',
    'McapRecorder',
    'METADATA_NAME',
    'REQUIRED_TOPICS',
    'ROS_DISTRO',
    'RUN_TOPICS',
    'RecordingError',
    'RecoveryResult',
    'Run',
    'TOPIC_CLOCK',
    'TOPIC_COMMAND',
    'TOPIC_DIAGNOSTICS',
    'TOPIC_JOINT_STATES',
    'TOPIC_PARAMETER_EVENTS',
    'TOPIC_PLATFORM_STATE',
    'TOPIC_QOS',
    'TOPIC_REFERENCE',
    'TOPIC_ROSOUT',
    'TOPIC_TYPES',
    'clock_msg',
    'decode',
    'encode',
    'iter_messages',
    'joint_state_msg',
    'message_definition',
    'message_to_dict',
    'parse_qos_profiles_yaml',
    'qos_profile',
    'qos_profiles_yaml',
    'read_run',
    'recover',
    'reference_msg',
    'stamp_to_ns',
    'time_msg',
    'type_hash',
]

# --------------------------------------------------------------------------------------
# Names and constants
# --------------------------------------------------------------------------------------

TOPIC_REFERENCE = '/redpar/reference'
"""trajectory_msgs/msg/JointTrajectory; joint_names ``x_E, y_E, psi``; ``points[0]``
is the current sample (positions/velocities/accelerations), further points are the
preview; ``header.stamp`` = sample time."""
TOPIC_JOINT_STATES = '/redpar/joint_states'
"""sensor_msgs/msg/JointState for ``drive_1..drive_4``: position [rad], velocity
[rad/s], effort = applied torque [N m]."""
TOPIC_COMMAND = '/redpar/command'
"""sensor_msgs/msg/JointState for ``drive_1..drive_4``: effort = commanded torque
[N m]; ``header.stamp`` = the stamp of the feedback it answers."""
TOPIC_PLATFORM_STATE = '/redpar/platform_state'
"""sensor_msgs/msg/JointState for ``x_E, y_E, psi`` ground truth: position [m, m,
rad], velocity [m/s, m/s, rad/s]."""
TOPIC_DIAGNOSTICS = '/diagnostics'
TOPIC_CLOCK = '/clock'
TOPIC_PARAMETER_EVENTS = '/parameter_events'
TOPIC_ROSOUT = '/rosout'

TOPIC_TYPES: dict[str, str] = {
    TOPIC_REFERENCE: 'trajectory_msgs/msg/JointTrajectory',
    TOPIC_JOINT_STATES: 'sensor_msgs/msg/JointState',
    TOPIC_COMMAND: 'sensor_msgs/msg/JointState',
    TOPIC_PLATFORM_STATE: 'sensor_msgs/msg/JointState',
    TOPIC_DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
    TOPIC_CLOCK: 'rosgraph_msgs/msg/Clock',
    TOPIC_PARAMETER_EVENTS: 'rcl_interfaces/msg/ParameterEvent',
    TOPIC_ROSOUT: 'rcl_interfaces/msg/Log',
}
"""Message type of every topic the package records."""

RUN_TOPICS = (TOPIC_REFERENCE, TOPIC_JOINT_STATES, TOPIC_COMMAND, TOPIC_PLATFORM_STATE)
"""Topics loaded by :func:`read_run`."""
REQUIRED_TOPICS = (TOPIC_REFERENCE, TOPIC_JOINT_STATES, TOPIC_COMMAND)
"""Topics :func:`read_run` requires by default (the ground truth
:data:`TOPIC_PLATFORM_STATE` exists only in simulation)."""

DRIVE_NAMES = ('drive_1', 'drive_2', 'drive_3', 'drive_4')
COORDINATE_NAMES = ('x_E', 'y_E', 'psi')

ROS_DISTRO = 'jazzy'
METADATA_NAME = 'redpar'
"""Name of the Metadata records holding the run description."""
ROSBAG2_METADATA_NAME = 'rosbag2'
ROSBAG2_METADATA_VERSION = 9

DEFAULT_CHUNK_SIZE = 768 * 1024
"""Default chunk size [bytes of uncompressed records], as the MCAP C++ writer used
by rosbag2."""
DEFAULT_FLUSH_INTERVAL_NS = 500_000_000
"""Default longest log-time span of a chunk before it is written [ns]."""

_MAGIC = b'\x89MCAP0\r\n'
_FOOTER_AND_MAGIC = 1 + 8 + 20 + 8
_LIBRARY = 'redpar_ros.recording (mcap-python)'
_UINT64_MAX = 2**64 - 1


class RecordingError(ValueError):
    """
    A recording is unreadable, incomplete or not what the package expects.

    Also raised for message definitions that cannot be found and messages that
    cannot be encoded. The message is meant for the user (no traceback needed).
    """


# --------------------------------------------------------------------------------------
# Message definitions and type hashes
# --------------------------------------------------------------------------------------

_ROS_NAME = r'[A-Za-z][A-Za-z0-9_]*'
_TYPE_NAME_RE = re.compile(rf'^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$')
# Same expressions as rosbag2's local_message_definition_source.cpp.
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_DEFINITION_PRIMITIVES = frozenset(
    'bool byte char float32 float64 int8 uint8 int16 uint16 int32 uint32 int64 uint64 '
    'string'.split()
)
_DELIMITER = '=' * 80


def _split_type(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into (package, namespace, type)."""
    m = _TYPE_NAME_RE.match(type_name) if isinstance(type_name, str) else None
    if m is None:
        raise RecordingError(
            f"invalid message type name {type_name!r}: expected 'pkg/msg/Type' or 'pkg/Type'"
        )
    return m.group(1), m.group(2) or 'msg', m.group(3)


def _normalize_type(type_name: str) -> str:
    pkg, ns, name = _split_type(type_name)
    return f'{pkg}/{ns}/{name}'


def _search_prefixes() -> list[Path]:
    """
    Return the install prefixes searched for ``share/<pkg>/``.

    AMENT_PREFIX_PATH, then this interpreter's prefix (the venv, where the ROS
    wheels install the share files).
    """
    prefixes: list[Path] = []
    for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if entry:
            prefixes.append(Path(entry))
    for extra in (sys.prefix, sys.base_prefix):
        p = Path(extra)
        if p not in prefixes:
            prefixes.append(p)
    return prefixes


def _find_share_file(pkg: str, namespace: str, filename: str) -> Path:
    prefixes = _search_prefixes()
    for prefix in prefixes:
        candidate = prefix / 'share' / pkg / namespace / filename
        if candidate.is_file():
            return candidate
    searched = ', '.join(str(p) for p in prefixes) or '(none)'
    raise RecordingError(
        f'cannot find share/{pkg}/{namespace}/{filename} under the install prefixes '
        f'{searched} (set AMENT_PREFIX_PATH to the prefix holding the ROS message packages)'
    )


@functools.lru_cache(maxsize=None)
def _msg_text(type_name: str) -> str:
    pkg, ns, name = _split_type(type_name)
    path = _find_share_file(pkg, ns, name + '.msg')
    return path.read_text(encoding='utf-8')


def _definition_dependencies(text: str, package: str) -> set[str]:
    deps: set[str] = set()
    for m in _MSG_FIELD_TYPE_RE.finditer(text):
        typ = m.group(1)
        if typ in _DEFINITION_PRIMITIVES:
            continue
        deps.add(typ if '/' in typ else f'{package}/{typ}')
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    r"""
    Full ``ros2msg`` definition of a message type, as rosbag2 stores it.

    Parameters
    ----------
    type_name : str
        Message type, ``"pkg/msg/Type"`` (or ``"pkg/Type"``), e.g.
        ``"sensor_msgs/msg/JointState"``.

    Returns
    -------
    str
        The ``.msg`` file text of the type followed, for every dependency (depth
        first, in sorted order, each once), by ``"\n"``, a line of 80 ``=``, a line
        ``MSG: pkg/Type`` and that type's ``.msg`` text.

    Raises
    ------
    RecordingError
        If the type name is malformed or a ``.msg`` file cannot be found. Files are
        looked up as ``share/<pkg>/msg/<Type>.msg`` under each entry of
        ``AMENT_PREFIX_PATH`` (split on ``os.pathsep``) and then under
        ``sys.prefix``.

    Notes
    -----
    Cached per process (``message_definition.cache_clear()`` resets it).

    """
    root = _normalize_type(type_name)
    seen: set[str] = set()

    def append_recursive(name: str, depth: int) -> str:
        if depth <= 0:
            raise RecordingError(f'max recursion depth reached resolving definition of {root}')
        text = _msg_text(_normalize_type(name))
        result = text
        for dep in sorted(_definition_dependencies(text, _split_type(name)[0])):
            if dep not in seen:
                seen.add(dep)
                result += '\n' + _DELIMITER + '\nMSG: ' + dep + '\n'
                result += append_recursive(dep, depth - 1)
        return result

    return append_recursive(root, 50)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """
    RIHS01 type hash of a message type.

    Parameters
    ----------
    type_name : str
        Message type, ``"pkg/msg/Type"`` or ``"pkg/Type"``.

    Returns
    -------
    str
        ``"RIHS01_<64 hex digits>"``, read from the ``type_hashes`` list of
        ``share/<pkg>/msg/<Type>.json`` (searched like :func:`message_definition`).

    Raises
    ------
    RecordingError
        If the file or the entry is missing.

    """
    pkg, ns, name = _split_type(type_name)
    full = f'{pkg}/{ns}/{name}'
    path = _find_share_file(pkg, ns, name + '.json')
    try:
        data = json.loads(path.read_text(encoding='utf-8'))
        for entry in data['type_hashes']:
            if entry['type_name'] == full:
                return str(entry['hash_string'])
    except (ValueError, KeyError, TypeError) as exc:
        raise RecordingError(f'{path}: unreadable type description ({exc})') from exc
    raise RecordingError(f'{path}: no type hash for {full}')


# --------------------------------------------------------------------------------------
# QoS profiles (rosbag2's offered_qos_profiles)
# --------------------------------------------------------------------------------------

_INFINITE_DURATION = (9223372036, 854775807)  # RMW_DURATION_INFINITE
_QOS_NAMES = {
    # rmw_qos_*_policy_to_str names, indexed by the rmw enum values
    'history': ('system_default', 'keep_last', 'keep_all', 'unknown'),
    'reliability': ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available'),
    'durability': ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available'),
    'liveliness': (
        'system_default',
        'automatic',
        'manual_by_node',
        'manual_by_topic',
        'unknown',
        'best_available',
    ),
}
_QOS_KEYS = (
    'history',
    'depth',
    'reliability',
    'durability',
    'deadline',
    'lifespan',
    'liveliness',
    'liveliness_lease_duration',
    'avoid_ros_namespace_conventions',
)


def _qos_duration(value: Any, what: str) -> dict[str, int]:
    if value is None:
        sec, nsec = _INFINITE_DURATION
    elif isinstance(value, Mapping):
        sec, nsec = int(value['sec']), int(value['nsec'])
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        sec, nsec = int(value[0]), int(value[1])
    elif isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        sec, nsec = divmod(int(value), 1_000_000_000)
    else:
        raise RecordingError(
            f'QoS {what}: expected None (infinite), {{sec, nsec}}, (sec, nsec) or integer '
            f'nanoseconds, got {value!r}'
        )
    if sec < 0 or not 0 <= nsec <= 0xFFFFFFFF:
        raise RecordingError(f'QoS {what}: invalid duration sec={sec} nsec={nsec}')
    return {'sec': sec, 'nsec': nsec}


def _qos_policy(value: Any, what: str) -> str:
    names = _QOS_NAMES[what]
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        if 0 <= int(value) < len(names):
            return names[int(value)]
    elif isinstance(value, str) and value.lower() in names:
        return value.lower()
    raise RecordingError(f'QoS {what}: invalid value {value!r} (expected one of {names})')


def qos_profile(
    *,
    history: str | int = 'keep_last',
    depth: int = 10,
    reliability: str | int = 'reliable',
    durability: str | int = 'volatile',
    deadline: Any = None,
    lifespan: Any = None,
    liveliness: str | int = 'automatic',
    liveliness_lease_duration: Any = None,
    avoid_ros_namespace_conventions: bool = False,
) -> dict[str, Any]:
    """
    One offered QoS profile in rosbag2's (metadata version 9) form.

    Parameters
    ----------
    history, reliability, durability, liveliness : str or int
        Policy names (``keep_last``, ``keep_all``; ``reliable``, ``best_effort``;
        ``volatile``, ``transient_local``; ``automatic``, ``manual_by_topic``; or
        ``system_default``) or the rmw enum values.
    depth : int
        History depth.
    deadline, lifespan, liveliness_lease_duration : None, dict, tuple or int
        ``None`` for infinite (``sec 9223372036, nsec 854775807``), ``{"sec", "nsec"}``,
        ``(sec, nsec)`` or integer nanoseconds.
    avoid_ros_namespace_conventions : bool
        The QoS setting of that name.

    Returns
    -------
    dict
        Keys in rosbag2's order: history, depth, reliability, durability, deadline,
        lifespan, liveliness, liveliness_lease_duration, avoid_ros_namespace_conventions.

    """
    depth_i = operator.index(depth)
    if depth_i < 0:
        raise RecordingError(f'QoS depth must be >= 0, got {depth}')
    return {
        'history': _qos_policy(history, 'history'),
        'depth': depth_i,
        'reliability': _qos_policy(reliability, 'reliability'),
        'durability': _qos_policy(durability, 'durability'),
        'deadline': _qos_duration(deadline, 'deadline'),
        'lifespan': _qos_duration(lifespan, 'lifespan'),
        'liveliness': _qos_policy(liveliness, 'liveliness'),
        'liveliness_lease_duration': _qos_duration(
            liveliness_lease_duration, 'liveliness_lease_duration'
        ),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


DEFAULT_QOS = qos_profile()
"""rclcpp/rclpy default publisher QoS (keep_last 10, reliable, volatile) as offered."""

TOPIC_QOS: dict[str, list[dict[str, Any]]] = {
    TOPIC_ROSOUT: [
        qos_profile(depth=1000, durability='transient_local', lifespan=(10, 0))
    ],  # rcl_qos_profile_rosout_default
    TOPIC_PARAMETER_EVENTS: [qos_profile(depth=1000)],  # rmw_qos_profile_parameter_events
}
"""Offered QoS used by :meth:`McapRecorder.add_channel` when none is given
(others: ``[DEFAULT_QOS]``)."""


def _normalize_qos_profile(item: Any) -> dict[str, Any]:
    if not isinstance(item, Mapping):
        raise RecordingError(f'QoS profile must be a mapping, got {item!r}')
    missing = [k for k in _QOS_KEYS if k not in item]
    if missing:
        raise RecordingError(f'QoS profile lacks the key(s) {missing}')
    return qos_profile(**{k: item[k] for k in _QOS_KEYS})


def parse_qos_profiles_yaml(text: str) -> list[dict[str, Any]]:
    """
    Parse an ``offered_qos_profiles`` YAML string.

    Parameters
    ----------
    text : str
        YAML list of profiles (policy names as strings, as rosbag2 >= version 9
        writes, or as rmw enum integers, as older versions wrote). ``""`` means no
        profile.

    Returns
    -------
    list of dict
        Normalized profiles (see :func:`qos_profile`).

    Raises
    ------
    RecordingError
        If the text is not such a list.

    """
    if text is None or not str(text).strip():
        return []
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise RecordingError(f'offered_qos_profiles is not valid YAML: {exc}') from exc
    if data is None:
        return []
    if isinstance(data, Mapping):
        data = [data]
    if not isinstance(data, list):
        raise RecordingError(f'offered_qos_profiles must be a YAML list, got {data!r}')
    return [_normalize_qos_profile(item) for item in data]


def qos_profiles_yaml(profiles: Any = None) -> str:
    """
    Serialize offered QoS profiles as rosbag2 stores them in channel metadata.

    Parameters
    ----------
    profiles : None, dict, list of dict or str
        Profiles (see :func:`qos_profile`); ``None`` means ``[DEFAULT_QOS]``; a
        string is parsed first (:func:`parse_qos_profiles_yaml`).

    Returns
    -------
    str
        Block-style YAML as yaml-cpp's ``YAML::Dump`` prints it (no trailing
        newline; ``[]`` for no profile).

    """
    if profiles is None:
        items = [DEFAULT_QOS]
    elif isinstance(profiles, str):
        items = parse_qos_profiles_yaml(profiles)
    elif isinstance(profiles, Mapping):
        items = [_normalize_qos_profile(profiles)]
    else:
        items = [_normalize_qos_profile(p) for p in profiles]
    return _yaml_dump(items)


# --------------------------------------------------------------------------------------
# A tiny YAML emitter in yaml-cpp's block style (for rosbag2-identical metadata)
# --------------------------------------------------------------------------------------

_PLAIN_SAFE_RE = re.compile(r'^[A-Za-z_/][A-Za-z0-9_./+-]*$')
_YAML_RESERVED = frozenset(
    'true false yes no on off null y n ~'.split()
)


def _yaml_scalar(value: Any) -> str:
    if value is None:
        return '~'
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if math.isnan(v):
            return '.nan'
        if math.isinf(v):
            return '.inf' if v > 0 else '-.inf'
        return repr(v)
    s = str(value)
    if s and _PLAIN_SAFE_RE.match(s) and s.lower() not in _YAML_RESERVED:
        return s
    return json.dumps(s, ensure_ascii=False)


def _yaml_lines(obj: Any, indent: int) -> list[str]:
    pad = ' ' * indent
    lines: list[str] = []
    if isinstance(obj, Mapping):
        for key, value in obj.items():
            k = _yaml_scalar(key)
            if isinstance(value, (Mapping, list, tuple)) and len(value):
                lines.append(f'{pad}{k}:')
                lines.extend(_yaml_lines(value, indent + 2))
            else:
                lines.append(f'{pad}{k}: {_yaml_inline(value)}')
    else:
        for item in obj:
            if isinstance(item, (Mapping, list, tuple)) and len(item):
                sub = _yaml_lines(item, indent + 2)
                sub[0] = f'{pad}- {sub[0][indent + 2:]}'
                lines.extend(sub)
            else:
                lines.append(f'{pad}- {_yaml_inline(item)}')
    return lines


def _yaml_inline(value: Any) -> str:
    if isinstance(value, Mapping):
        return '{}'
    if isinstance(value, (list, tuple)):
        return '[]'
    return _yaml_scalar(value)


def _yaml_dump(obj: Any) -> str:
    if isinstance(obj, (Mapping, list, tuple)) and not len(obj):
        return _yaml_inline(obj)
    return '\n'.join(_yaml_lines(obj, 0))


# --------------------------------------------------------------------------------------
# CDR (XCDR1 little endian, as rmw_fastrtps) encoding from plain Python data
# --------------------------------------------------------------------------------------

_PRIM_FORMATS = {
    'bool': ('?', 1, np.bool_),
    'byte': ('B', 1, np.uint8),
    'char': ('B', 1, np.uint8),
    'int8': ('b', 1, np.int8),
    'uint8': ('B', 1, np.uint8),
    'int16': ('h', 2, np.dtype('<i2')),
    'uint16': ('H', 2, np.dtype('<u2')),
    'int32': ('i', 4, np.dtype('<i4')),
    'uint32': ('I', 4, np.dtype('<u4')),
    'int64': ('q', 8, np.dtype('<i8')),
    'uint64': ('Q', 8, np.dtype('<u8')),
    'float32': ('f', 4, np.dtype('<f4')),
    'float64': ('d', 8, np.dtype('<f8')),
}
_TIME_TYPES = ('builtin_interfaces/msg/Time', 'builtin_interfaces/msg/Duration')
_FIELD_TYPE_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_/]*)(?:<=(\d+))?(?:\[(<=)?(\d*)\])?$')
_CONSTANT_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]*\s*=')


@dataclasses.dataclass(frozen=True)
class _Field:
    name: str
    base: str  # primitive name, "string", "wstring" or a full "pkg/msg/Type"
    array: str | None  # None, "seq" (unbounded or bounded) or "fixed"
    size: int | None  # bound of a bounded sequence or length of a fixed array


@functools.lru_cache(maxsize=None)
def _fields(type_name: str) -> tuple[_Field, ...]:
    pkg, _, _ = _split_type(type_name)
    fields = []
    for raw in _msg_text(type_name).splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            raise RecordingError(f'{type_name}: cannot parse definition line {raw!r}')
        type_tok, rest = parts
        if _CONSTANT_RE.match(rest):
            continue  # constant
        name = rest.split()[0]
        m = _FIELD_TYPE_RE.match(type_tok)
        if m is None:
            raise RecordingError(f'{type_name}: cannot parse field type {type_tok!r}')
        base, _strbound, bounded, count = m.groups()
        if base in _PRIM_FORMATS or base in ('string', 'wstring'):
            pass
        elif base == 'Header':
            base = 'std_msgs/msg/Header'
        elif '/' in base:
            base = _normalize_type(base)
        else:
            base = f'{pkg}/msg/{base}'
        if '[' not in type_tok:
            array, size = None, None
        elif count == '':
            array, size = 'seq', None
        elif bounded:
            array, size = 'seq', int(count)
        else:
            array, size = 'fixed', int(count)
        fields.append(_Field(name, base, array, size))
    return tuple(fields)


def _get(value: Any, name: str) -> Any:
    if value is None:
        return None
    if type(value) is dict or isinstance(value, Mapping):
        return value.get(name)
    return getattr(value, name, None)


class _CdrWriter:
    __slots__ = ('buf', 'pad')

    def __init__(self, pad: int = 0) -> None:
        self.buf = bytearray(b'\x00\x01\x00\x00')  # CDR_LE encapsulation, options 0
        self.pad = pad

    def align(self, size: int) -> None:
        rem = (len(self.buf) - 4) % size
        if rem:
            self.buf += bytes([self.pad]) * (size - rem)

    def pack(self, fmt: str, size: int, *values: Any) -> None:
        if size > 1:
            self.align(size)
        self.buf += struct.pack('<' + fmt, *values)

    def string(self, value: Any, where: str) -> None:
        if value is None:
            value = ''
        if isinstance(value, (bytes, bytearray)):
            data = bytes(value)
        elif isinstance(value, str):
            data = value.encode('utf-8')
        else:
            raise RecordingError(f'{where}: expected a string, got {type(value).__name__}')
        self.pack('I', 4, len(data) + 1)
        self.buf += data + b'\x00'


def _primitive_array(value: Any, base: str, where: str) -> np.ndarray:
    _, _, dtype = _PRIM_FORMATS[base]
    if value is None:
        return np.zeros(0, dtype=dtype)
    if base in ('float64', 'float32') and not isinstance(value, (bytes, bytearray, memoryview)):
        try:  # fast path for the common case
            arr = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise RecordingError(f'{where}: cannot convert to {base}[] ({exc})') from exc
        if arr.ndim != 1:
            raise RecordingError(f'{where}: expected a 1-D sequence, got shape {arr.shape}')
        return arr
    if isinstance(value, (bytes, bytearray, memoryview)):
        if base not in ('byte', 'char', 'uint8', 'int8'):
            raise RecordingError(f'{where}: bytes given for a {base}[] field')
        return np.frombuffer(bytes(value), dtype=dtype)
    if isinstance(value, (list, tuple)) and value and isinstance(value[0], (bytes, bytearray)):
        return np.frombuffer(b''.join(bytes(v) for v in value), dtype=dtype)  # rclpy byte[]
    try:
        arr = np.asarray(value)
        if arr.dtype.kind in 'fc' and base not in ('float32', 'float64'):
            if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
                raise RecordingError(f'{where}: non-integer values for a {base}[] field')
        if arr.size and arr.dtype.kind in 'iu' and base not in ('float32', 'float64', 'bool'):
            info = np.iinfo(dtype)
            if arr.min() < info.min or arr.max() > info.max:
                raise RecordingError(f'{where}: values out of range for {base}')
        arr = arr.astype(dtype, copy=False)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, RecordingError):
            raise
        raise RecordingError(f'{where}: cannot convert to {base}[] ({exc})') from exc
    if arr.ndim != 1:
        raise RecordingError(f'{where}: expected a 1-D sequence, got shape {arr.shape}')
    return arr


def _as_list(value: Any, where: str) -> list:
    if value is None:
        return []
    if isinstance(value, (str, bytes, Mapping)):
        raise RecordingError(f'{where}: expected a sequence, got {type(value).__name__}')
    try:
        return list(value)
    except TypeError as exc:
        raise RecordingError(f'{where}: expected a sequence ({exc})') from exc


def _encode_value(w: _CdrWriter, base: str, value: Any, where: str) -> None:
    if base in _PRIM_FORMATS:
        fmt, size, _ = _PRIM_FORMATS[base]
        if value is None:
            value = False if base == 'bool' else 0
        if isinstance(value, (bytes, bytearray)) and len(value) == 1:
            value = value[0]  # rclpy byte / char fields
        try:
            if fmt in 'fd':
                value = float(value)
            elif fmt == '?':
                value = bool(value)
            else:
                value = operator.index(value)
            w.pack(fmt, size, value)
        except (TypeError, struct.error, OverflowError) as exc:
            raise RecordingError(f'{where}: invalid {base} value {value!r} ({exc})') from exc
    elif base == 'string':
        w.string(value, where)
    elif base == 'wstring':
        raise RecordingError(f'{where}: wstring fields are not supported')
    else:
        if base in _TIME_TYPES and isinstance(value, (int, np.integer)) and not isinstance(
            value, (bool, np.bool_)
        ):
            value = time_msg(int(value))
        elif base in _TIME_TYPES and isinstance(value, float):
            raise RecordingError(
                f'{where}: give times as integer nanoseconds or {{sec, nanosec}}, not float'
            )
        _encode_struct(w, base, value, where)


def _encode_struct(w: _CdrWriter, type_name: str, value: Any, where: str) -> None:
    fields = _fields(type_name)
    if not fields:
        w.pack('B', 1, 0)  # structure_needs_at_least_one_member
        return
    for f in fields:
        v = _get(value, f.name)
        fw = f'{where}.{f.name}'
        if f.array is None:
            _encode_value(w, f.base, v, fw)
            continue
        if f.base in _PRIM_FORMATS:
            arr = _primitive_array(v, f.base, fw)
            n = arr.shape[0]
            if f.array == 'fixed':
                if n != f.size:
                    raise RecordingError(f'{fw}: expected {f.size} values, got {n}')
            else:
                if f.size is not None and n > f.size:
                    raise RecordingError(f'{fw}: at most {f.size} values allowed, got {n}')
                w.pack('I', 4, n)
            if n:
                size = _PRIM_FORMATS[f.base][1]
                if size > 1:
                    w.align(size)
                w.buf += arr.tobytes()
        else:
            items = _as_list(v, fw)
            if f.array == 'fixed':
                if len(items) != f.size:
                    raise RecordingError(f'{fw}: expected {f.size} values, got {len(items)}')
            else:
                if f.size is not None and len(items) > f.size:
                    raise RecordingError(
                        f'{fw}: at most {f.size} values allowed, got {len(items)}'
                    )
                w.pack('I', 4, len(items))
            for i, item in enumerate(items):
                _encode_value(w, f.base, item, f'{fw}[{i}]')


def _encode(type_name: str, msg: Any, pad: int = 0) -> bytes:
    t = _normalize_type(type_name)
    w = _CdrWriter(pad)
    _encode_struct(w, t, msg, t.rsplit('/', 1)[-1])
    return bytes(w.buf)


def encode(type_name: str, msg: Any) -> bytes:
    """
    Serialize a message to CDR bytes without rclpy.

    Parameters
    ----------
    type_name : str
        Message type, e.g. ``"sensor_msgs/msg/JointState"``; the layout comes from
        the installed ``.msg`` files (see :func:`message_definition`).
    msg : mapping or object
        Field values by name: a dict (nested dicts for nested messages), an object
        with attributes (a decoded message, or an rclpy message), or a mix.
        Missing fields are zero / empty. Sequences may be lists, tuples or numpy
        arrays. ``builtin_interfaces`` Time/Duration fields also accept integer
        nanoseconds.

    Returns
    -------
    bytes
        Little-endian CDR (encapsulation ``00 01 00 00``), the bytes rmw_fastrtps
        produces: field for field as ``rclpy.serialization.serialize_message``,
        with zeroed alignment padding and without the size-estimate slack rmw
        appends (rclpy leaves both uninitialized).

    Raises
    ------
    RecordingError
        If the type is unknown or a value does not fit its field.

    """
    return _encode(type_name, msg)


@functools.lru_cache(maxsize=None)
def _decoder(type_name: str):
    t = _normalize_type(type_name)
    decoders = generate_dynamic(t, message_definition(t))
    return decoders[t]


def decode(type_name: str, data: bytes) -> Any:
    """
    Deserialize CDR bytes (inverse of :func:`encode`).

    Parameters
    ----------
    type_name : str
        Message type.
    data : bytes
        CDR serialized message.

    Returns
    -------
    object
        A message object with attribute access (``msg.header.stamp.sec``), the
        same kind as :func:`iter_messages` yields (mcap_ros2's dynamic decoder);
        :func:`message_to_dict` turns it into plain dicts.

    Raises
    ------
    RecordingError
        If the bytes do not decode as that type.

    """
    try:
        return _decoder(type_name)(bytes(data))
    except RecordingError:
        raise
    except Exception as exc:  # struct.error, IndexError, UnicodeDecodeError...
        raise RecordingError(f'cannot decode {len(data)} bytes as {type_name}: {exc}') from exc


def message_to_dict(msg: Any) -> Any:
    """Convert a decoded message (nested objects) to plain dicts and lists."""
    if hasattr(msg, '__slots__') and not isinstance(msg, (str, bytes)):
        return {k: message_to_dict(getattr(msg, k)) for k in msg.__slots__}
    if isinstance(msg, (list, tuple)):
        return [message_to_dict(v) for v in msg]
    return msg


# --------------------------------------------------------------------------------------
# Message builders (plain dicts for encode())
# --------------------------------------------------------------------------------------


def time_msg(ns: int) -> dict[str, int]:
    """``builtin_interfaces/msg/Time`` dict from integer nanoseconds (floor split)."""
    sec, nanosec = divmod(operator.index(ns), 1_000_000_000)
    return {'sec': sec, 'nanosec': nanosec}


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a Time/Duration (object or dict with sec, nanosec)."""
    return int(_get(stamp, 'sec')) * 1_000_000_000 + int(_get(stamp, 'nanosec'))


def joint_state_msg(
    stamp_ns: int,
    names: Sequence[str],
    position: Any = (),
    velocity: Any = (),
    effort: Any = (),
    frame_id: str = '',
) -> dict[str, Any]:
    """
    ``sensor_msgs/msg/JointState`` dict.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` [ns].
    names : sequence of str
        Joint names, in the order of the value arrays.
    position, velocity, effort : array_like
        Values per joint (or empty).
    frame_id : str
        ``header.frame_id``.

    """
    return {
        'header': {'stamp': time_msg(stamp_ns), 'frame_id': frame_id},
        'name': list(names),
        'position': np.asarray(position, dtype=float).ravel(),
        'velocity': np.asarray(velocity, dtype=float).ravel(),
        'effort': np.asarray(effort, dtype=float).ravel(),
    }


def reference_msg(
    stamp_ns: int,
    y: Any,
    ydot: Any,
    yddot: Any,
    *,
    dt_ns: int | None = None,
    joint_names: Sequence[str] = COORDINATE_NAMES,
    frame_id: str = '',
) -> dict[str, Any]:
    """
    ``trajectory_msgs/msg/JointTrajectory`` dict for :data:`TOPIC_REFERENCE`.

    Parameters
    ----------
    stamp_ns : int
        ``header.stamp`` = time of the current sample [ns].
    y, ydot, yddot : array_like, shape (3,) or (n, 3)
        Reference pose, velocity and acceleration; row 0 is the current sample
        (``points[0]``), further rows the preview window.
    dt_ns : int, optional
        Sample period [ns], for ``time_from_start = k * dt_ns`` of point k
        (required when there is more than one row).
    joint_names : sequence of str
        Names of the columns (default ``x_E, y_E, psi``).
    frame_id : str
        ``header.frame_id``.

    """
    y2 = np.atleast_2d(np.asarray(y, dtype=float))
    yd2 = np.atleast_2d(np.asarray(ydot, dtype=float))
    ydd2 = np.atleast_2d(np.asarray(yddot, dtype=float))
    if not (y2.shape == yd2.shape == ydd2.shape) or y2.shape[1] != len(joint_names):
        raise RecordingError(
            f'reference_msg: y, ydot, yddot must have the same shape (n, {len(joint_names)}), '
            f'got {y2.shape}, {yd2.shape}, {ydd2.shape}'
        )
    if y2.shape[0] > 1 and dt_ns is None:
        raise RecordingError('reference_msg: dt_ns is required for more than one point')
    points = [
        {
            'positions': y2[k],
            'velocities': yd2[k],
            'accelerations': ydd2[k],
            'effort': (),
            'time_from_start': time_msg(k * int(dt_ns or 0)),
        }
        for k in range(y2.shape[0])
    ]
    return {
        'header': {'stamp': time_msg(stamp_ns), 'frame_id': frame_id},
        'joint_names': list(joint_names),
        'points': points,
    }


def clock_msg(ns: int) -> dict[str, Any]:
    """``rosgraph_msgs/msg/Clock`` dict from integer nanoseconds."""
    return {'clock': time_msg(ns)}


# --------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class _ChannelInfo:
    topic: str
    type_name: str
    serialization_format: str
    qos: list
    type_hash: str
    count: int = 0
    sequence: int = 0


def _compression(compression: str | None) -> CompressionType:
    name = 'none' if compression is None else str(compression).lower()
    table = {
        'zstd': CompressionType.ZSTD,
        'lz4': CompressionType.LZ4,
        'none': CompressionType.NONE,
        '': CompressionType.NONE,
    }
    if name not in table:
        raise RecordingError(f"unknown compression {compression!r} (use 'zstd', 'lz4' or 'none')")
    return table[name]


def _metadata_strings(name: str, data: Mapping[str, Any]) -> dict[str, str]:
    if not isinstance(name, str) or not name:
        raise RecordingError('metadata name must be a non-empty string')
    out: dict[str, str] = {}
    for key, value in data.items():
        if not isinstance(key, str):
            raise RecordingError(f'metadata {name!r}: key {key!r} is not a string')
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, (bool, np.bool_)):
            out[key] = 'true' if value else 'false'
        elif isinstance(value, (int, float, np.integer, np.floating)):
            out[key] = repr(value.item() if hasattr(value, 'item') else value)
        else:
            raise RecordingError(
                f'metadata {name!r}: value of {key!r} must be a string or a number, '
                f'got {type(value).__name__}'
            )
    return out


class McapRecorder:
    """
    Write a ROS 2 MCAP recording (rosbag2 Jazzy layout) from serialized messages.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (conventionally ``*.mcap``); created or truncated (see
        ``overwrite``).
    chunk_size : int, optional
        A chunk is ended and written once it holds this many bytes of
        (uncompressed) records [bytes].
    compression : {"zstd", "lz4", "none"}, optional
        Chunk compression.
    flush_interval_ns : int or None, optional
        A chunk is also ended and written once its messages span this much log
        time [ns] (default 0.5 s); ``None`` disables the time criterion.
    fsync : bool, optional
        Also ``os.fsync`` the file after each chunk (survives power loss, not only
        SIGKILL; costs latency).
    custom_data : mapping of str to str, optional
        rosbag2 ``custom_data`` (shown by ``ros2 bag info``, kept by ``ros2 bag
        convert``).
    ros_distro : str, optional
        ``ros_distro`` written in the rosbag2 metadata.
    overwrite : bool, optional
        False: an existing ``path`` is refused (RecordingError, the file is left
        as it is; the file is created exclusively, so two recorders cannot both
        write it). True (default): it is truncated.

    Notes
    -----
    Usable as a context manager (``with McapRecorder(p) as rec: ...``), which
    calls :meth:`close` on exit, also on an exception. All methods are
    thread-safe (one lock). A recorder that is never closed leaves a file
    without summary; see :func:`recover`.

    Examples
    --------
    >>> with McapRecorder("run.mcap") as rec:                      # doctest: +SKIP
    ...     cid = rec.add_channel(TOPIC_CLOCK, TOPIC_TYPES[TOPIC_CLOCK])
    ...     rec.write(cid, encode("rosgraph_msgs/msg/Clock", clock_msg(0)), 0)

    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str | None = 'zstd',
        flush_interval_ns: int | None = DEFAULT_FLUSH_INTERVAL_NS,
        fsync: bool = False,
        custom_data: Mapping[str, str] | None = None,
        ros_distro: str = ROS_DISTRO,
        overwrite: bool = True,
        _initial_rosbag2_metadata: bool = True,
    ) -> None:
        self._chunk_size = operator.index(chunk_size)
        if self._chunk_size <= 0:
            raise RecordingError(f'chunk_size must be positive, got {chunk_size}')
        self._flush_interval = None if flush_interval_ns is None else operator.index(
            flush_interval_ns
        )
        comp = _compression(compression)
        self._fsync = bool(fsync)
        self._custom_data = (
            None if not custom_data else _metadata_strings('custom_data', custom_data)
        )
        self._ros_distro = str(ros_distro)
        self._path = Path(path)
        self._lock = threading.RLock()
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[int, _ChannelInfo] = {}
        self._topic_ids: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_first_log: int | None = None
        self._message_count = 0
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._closed = False
        try:
            self._file = open(self._path, 'wb' if overwrite else 'xb')
        except FileExistsError:
            what = 'is a directory' if self._path.is_dir() else 'the file exists'
            raise RecordingError(f'{self._path}: {what} (not overwritten)') from None
        try:
            # The mcap writer's own size criterion is disabled: this class decides when
            # a chunk ends, so that it can flush the file right after writing it.
            self._writer = _McapWriter(
                self._file,
                chunk_size=2**62,
                compression=comp,
                # No attachment index: the recorder writes no attachments, and the mcap
                # writer would add a summary offset to an empty group (invalid).
                index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                repeat_channels=True,
                repeat_schemas=True,
                use_chunking=True,
                use_statistics=True,
                use_summary_offsets=True,
                enable_crcs=True,
            )
            self._writer.start(profile='ros2', library=_LIBRARY)
            if _initial_rosbag2_metadata:
                self._write_rosbag2_metadata()
            self._file.flush()
        except BaseException:
            self._file.close()
            self._closed = True
            raise

    # -- properties --------------------------------------------------------------------

    @property
    def path(self) -> Path:
        """Output file path."""
        return self._path

    @property
    def closed(self) -> bool:
        """Return True once :meth:`close` has run."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Return the number of messages written so far."""
        return self._message_count

    @property
    def channels(self) -> dict[str, int]:
        """Channel id by topic."""
        with self._lock:
            return dict(self._topic_ids)

    # -- channels ----------------------------------------------------------------------

    def add_channel(
        self, topic: str, type_name: str, qos_profiles_yaml: Any = None
    ) -> int:
        """
        Register a topic (and its message type's schema, once per type).

        Parameters
        ----------
        topic : str
            Topic name, e.g. :data:`TOPIC_JOINT_STATES`.
        type_name : str
            Message type, ``"pkg/msg/Type"``.
        qos_profiles_yaml : str, list of dict or None, optional
            The publishers' offered QoS: a rosbag2 ``offered_qos_profiles`` YAML
            string, or profiles as :func:`qos_profile` dicts. ``None`` uses
            :data:`TOPIC_QOS` for the topic, else ``[DEFAULT_QOS]``. Stored
            normalized (see :func:`qos_profiles_yaml`).

        Returns
        -------
        int
            Channel id for :meth:`write`. Adding the same topic again with the same
            type returns the existing id.

        Raises
        ------
        RecordingError
            Unknown type, bad QoS, or a topic already added with another type.

        """
        if not isinstance(topic, str) or not topic:
            raise RecordingError(f'invalid topic name {topic!r}')
        full = _normalize_type(type_name)
        if qos_profiles_yaml is None:
            qos = [dict(p) for p in TOPIC_QOS.get(topic, [DEFAULT_QOS])]
        elif isinstance(qos_profiles_yaml, str):
            qos = parse_qos_profiles_yaml(qos_profiles_yaml)
        elif isinstance(qos_profiles_yaml, Mapping):
            qos = [_normalize_qos_profile(qos_profiles_yaml)]
        else:
            qos = [_normalize_qos_profile(p) for p in qos_profiles_yaml]
        definition = message_definition(full).encode('utf-8')
        thash = type_hash(full)
        with self._lock:
            self._check_open()
            existing = self._topic_ids.get(topic)
            if existing is not None:
                info = self._channels[existing]
                if info.type_name != full:
                    raise RecordingError(
                        f'topic {topic} already recorded with type {info.type_name}, not {full}'
                    )
                return existing
            cid = self._register(
                topic=topic,
                schema=(full, 'ros2msg', definition),
                message_encoding='cdr',
                metadata={'offered_qos_profiles': _yaml_dump(qos), 'topic_type_hash': thash},
                info=_ChannelInfo(topic, full, 'cdr', qos, thash),
            )
            self._topic_ids[topic] = cid
            return cid

    def _register(
        self,
        *,
        topic: str,
        schema: tuple[str, str, bytes] | None,
        message_encoding: str,
        metadata: dict[str, str],
        info: _ChannelInfo,
    ) -> int:
        """Register a schema (deduplicated) and a channel; caller holds the lock."""
        schema_id = 0
        if schema is not None:
            schema_id = self._schemas.get(schema, 0)
            if not schema_id:
                schema_id = self._outside_chunks(self._writer.register_schema, *schema)
                self._schemas[schema] = schema_id
        cid = self._outside_chunks(
            self._writer.register_channel,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata,
        )
        self._channels[cid] = info
        return cid

    def _outside_chunks(self, fn: Any, *args: Any, **kwargs: Any) -> Any:
        # mcap.writer.Writer puts Schema and Channel records into the current chunk,
        # and never writes a chunk without messages: a channel added after the last
        # message would then be missing from the data section (invalid MCAP). Like the
        # MCAP C++ writer used by rosbag2, write them in the data section instead, by
        # registering them while the writer has no chunk builder (they are written
        # before the next chunk, or before DataEnd).
        w = self._writer
        attr = '_Writer__chunk_builder'
        builder = getattr(w, attr, None)
        if builder is None:
            return fn(*args, **kwargs)
        setattr(w, attr, None)
        try:
            return fn(*args, **kwargs)
        finally:
            setattr(w, attr, builder)

    # -- writing -----------------------------------------------------------------------

    def write(
        self,
        channel_id: int,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        sequence: int | None = None,
    ) -> None:
        """
        Write one serialized message.

        Parameters
        ----------
        channel_id : int
            From :meth:`add_channel`.
        data : bytes
            CDR serialized message (:func:`encode`, or the bytes a subscription
            received with ``raw=True``).
        log_time_ns : int
            Receive time [nanoseconds since epoch, or simulated time]; rosbag2
            plays messages in this order and timing.
        publish_time_ns : int, optional
            Send time [ns]; defaults to ``log_time_ns``.
        sequence : int, optional
            Message sequence number; defaults to a per-channel counter from 1.

        Notes
        -----
        Ends and writes the current chunk (and flushes the file) when it reaches
        ``chunk_size`` or spans ``flush_interval_ns`` of log time.

        """
        log_time = operator.index(log_time_ns)
        publish_time = log_time if publish_time_ns is None else operator.index(publish_time_ns)
        if not (0 <= log_time <= _UINT64_MAX and 0 <= publish_time <= _UINT64_MAX):
            raise RecordingError(
                f'message times must be in [0, 2**64) ns, got log {log_time}, '
                f'publish {publish_time}'
            )
        payload = bytes(data)
        with self._lock:
            self._check_open()
            info = self._channels.get(channel_id)
            if info is None:
                raise RecordingError(f'unknown channel id {channel_id!r}')
            if sequence is None:
                info.sequence = (info.sequence + 1) & 0xFFFFFFFF
                seq = info.sequence
            else:
                seq = operator.index(sequence) & 0xFFFFFFFF
            self._writer.add_message(
                channel_id=channel_id,
                log_time=log_time,
                data=payload,
                publish_time=publish_time,
                sequence=seq,
            )
            info.count += 1
            self._message_count += 1
            self._start_ns = log_time if self._start_ns is None else min(self._start_ns, log_time)
            self._end_ns = log_time if self._end_ns is None else max(self._end_ns, log_time)
            if self._chunk_first_log is None:
                self._chunk_first_log = log_time
            self._chunk_bytes += 31 + len(payload)
            if self._chunk_bytes >= self._chunk_size or (
                self._flush_interval is not None
                and log_time - self._chunk_first_log >= self._flush_interval
            ):
                self._flush_locked()

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """
        Write a Metadata record (key/value strings).

        Parameters
        ----------
        name : str
            Record name; the package uses :data:`METADATA_NAME` (``"redpar"``) for
            the run description, read back by :func:`read_run`.
        data : mapping of str to str
            Values; ``int``/``float``/``bool`` are converted (``repr``,
            ``"true"``/``"false"``).

        """
        strings = _metadata_strings(name, data)
        if name == ROSBAG2_METADATA_NAME:
            raise RecordingError("the 'rosbag2' metadata record is written by the recorder itself")
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, strings)
            self._file.flush()

    def flush(self) -> None:
        """End the current chunk, write it and flush the file (fsync if enabled)."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_locked(self) -> None:
        self._writer.flush()  # finishes the chunk (if it has messages), flushes the stream
        if self._fsync:
            os.fsync(self._file.fileno())
        self._chunk_bytes = 0
        self._chunk_first_log = None

    def close(self) -> None:
        """
        Write the last chunk, the rosbag2 metadata and the summary; close the file.

        Idempotent.
        """
        with self._lock:
            if self._closed:
                return
            try:
                self._writer.flush()
                self._write_rosbag2_metadata()
                self._avoid_empty_summary_groups()
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._closed = True
                self._file.close()

    finish = close

    def _avoid_empty_summary_groups(self) -> None:
        # mcap.writer.Writer writes a Summary Offset for every enabled group, even an
        # empty one, which the MCAP spec does not allow (pymcap-cli doctor flags it).
        # Empty groups only occur in a recording without channels or messages.
        w = self._writer
        if not self._channels:
            for attr in ('_Writer__repeat_schemas', '_Writer__repeat_channels'):
                if hasattr(w, attr):
                    setattr(w, attr, False)
        elif not self._schemas:
            if hasattr(w, '_Writer__repeat_schemas'):
                setattr(w, '_Writer__repeat_schemas', False)
        if self._message_count == 0 and hasattr(w, '_Writer__index_types'):
            setattr(w, '_Writer__index_types', IndexType.METADATA)

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f'{self._path}: recorder is closed')

    # -- rosbag2 metadata --------------------------------------------------------------

    def _bag_metadata(self) -> dict[str, Any]:
        start = self._start_ns or 0
        duration = 0 if self._start_ns is None else self._end_ns - self._start_ns
        name = self._path.name
        return {
            'version': ROSBAG2_METADATA_VERSION,
            'storage_identifier': 'mcap',
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': self._message_count,
            'topics_with_message_count': [
                {
                    'topic_metadata': {
                        'name': info.topic,
                        'type': info.type_name,
                        'serialization_format': info.serialization_format,
                        'offered_qos_profiles': info.qos,
                        'type_description_hash': info.type_hash,
                    },
                    'message_count': info.count,
                }
                for info in self._channels.values()
            ],
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [name],
            'files': [
                {
                    'path': name,
                    'starting_time': {'nanoseconds_since_epoch': start},
                    'duration': {'nanoseconds': duration},
                    'message_count': self._message_count,
                }
            ],
            'custom_data': self._custom_data,
            'ros_distro': self._ros_distro,
        }

    def _write_rosbag2_metadata(self) -> None:
        text = _yaml_dump(self._bag_metadata())
        self._writer.add_metadata(ROSBAG2_METADATA_NAME, {'serialized_metadata': text})


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


_RECOVER_HINT = ('redpar-replay --recover IN OUT (redpar_ros.recording.recover()) salvages '
                 'its complete chunks')


def _open_checked(path: str | os.PathLike) -> io.BufferedReader:
    """Open an MCAP file for reading after checking its start and end magic."""
    p = Path(path)
    if not p.is_file():
        if p.is_dir():
            raise RecordingError(f'{p}: is a directory, not a recording (MCAP file)')
        if p.exists():
            raise RecordingError(f'{p}: not a regular file')
        raise RecordingError(f'{p}: no such file')
    size = p.stat().st_size
    f = open(p, 'rb')
    try:
        if f.read(8) != _MAGIC:
            raise RecordingError(f'{p}: not an MCAP file (bad magic bytes at the start)')
        if size < 8 + _FOOTER_AND_MAGIC:
            raise RecordingError(
                f'{p}: truncated MCAP file ({size} bytes, no footer); {_RECOVER_HINT}'
            )
        f.seek(-_FOOTER_AND_MAGIC, io.SEEK_END)
        tail = f.read(_FOOTER_AND_MAGIC)
        if tail[-8:] != _MAGIC or tail[0] != Opcode.FOOTER or tail[1:9] != struct.pack('<Q', 20):
            raise RecordingError(
                f'{p}: truncated or corrupt MCAP file (no footer at the end; the recording '
                f'was probably interrupted); {_RECOVER_HINT}'
            )
        f.seek(0)
        return f
    except BaseException:
        f.close()
        raise


def _read_error(path: Any, exc: BaseException) -> RecordingError:
    return RecordingError(f'{path}: corrupt MCAP data ({type(exc).__name__}: {exc}); '
                          f'{_RECOVER_HINT}')


def iter_messages(
    path: str | os.PathLike,
    topics: Iterable[str] | str | None = None,
    start_time_ns: int | None = None,
    end_time_ns: int | None = None,
) -> Iterator[tuple[str, str, int, Any]]:
    """
    Iterate over the decoded messages of a recording, lazily, in log-time order.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP file.
    topics : str or iterable of str, optional
        Only these topics (default: all topics with ``cdr``/``ros2msg`` data;
        other channels are skipped).
    start_time_ns, end_time_ns : int, optional
        Half-open log-time range ``[start, end)`` [ns].

    Yields
    ------
    topic : str
    type_name : str
        Schema name, ``"pkg/msg/Type"``.
    log_time_ns : int
        Log (receive) time [ns].
    message : object
        Decoded message (attribute access), by mcap_ros2's ``DecoderFactory``.

    Raises
    ------
    RecordingError
        If the file is not an MCAP file, is truncated (no footer: see
        :func:`recover`) or corrupt. The file checks are done at the call; data
        errors are raised during iteration.

    """
    f = _open_checked(path)
    if isinstance(topics, str):
        topics = [topics]
    topic_list = None if topics is None else list(topics)

    def generate() -> Iterator[tuple[str, str, int, Any]]:
        try:
            factory = DecoderFactory()
            decoders: dict[int, Any] = {}
            reader = make_reader(f)
            try:
                it = reader.iter_messages(
                    topics=topic_list,
                    log_time_order=True,
                    starting_at=start_time_ns,
                    ending_before=end_time_ns,
                )
                for schema, channel, message in it:
                    decoder = decoders.get(channel.id)
                    if decoder is None:
                        decoder = factory.decoder_for(channel.message_encoding, schema)
                        if decoder is None:
                            if topic_list is not None:
                                raise RecordingError(
                                    f'{path}: topic {channel.topic} has encoding '
                                    f'{channel.message_encoding!r} / schema '
                                    f"{getattr(schema, 'encoding', None)!r}, not cdr/ros2msg"
                                )
                            decoders[channel.id] = False
                            continue
                        decoders[channel.id] = decoder
                    elif decoder is False:
                        continue
                    yield channel.topic, schema.name, message.log_time, decoder(message.data)
            except RecordingError:
                raise
            except (McapError, struct.error, ValueError, KeyError, EOFError, OSError) as exc:
                raise _read_error(path, exc) from exc
            except Exception as exc:  # zstandard.ZstdError, IndexError in decoding...
                raise _read_error(path, exc) from exc
        finally:
            f.close()

    return generate()


def _read_metadata_records(path: str | os.PathLike) -> list[Metadata]:
    f = _open_checked(path)
    try:
        return list(make_reader(f).iter_metadata())
    except RecordingError:
        raise
    except Exception as exc:
        raise _read_error(path, exc) from exc
    finally:
        f.close()


@dataclasses.dataclass
class Run:
    """
    Arrays of one recorded run (see :func:`read_run`).

    Times ``t_*`` are ``header.stamp`` in seconds (float64), ``t_*_ns`` the same
    as integer nanoseconds; rows are in log-time order. Columns follow
    :data:`COORDINATE_NAMES` (``x_E, y_E, psi``) or :data:`DRIVE_NAMES`
    (``drive_1..drive_4``) whatever the order in the messages. Values a message
    left empty (e.g. no velocities) are NaN. Every recorded value of the
    reference, the platform state and the commands is finite (:func:`read_run`
    refuses others); a joint state may hold a non-finite value (a driver's, which
    the controller node rejects): its stamp is in ``js_nonfinite_ns``.
    """

    t_ref: np.ndarray  # (n,) [s]
    t_ref_ns: np.ndarray  # (n,) int64 [ns]
    ref_y: np.ndarray  # (n, 3) [m, m, rad]
    ref_ydot: np.ndarray  # (n, 3) [m/s, m/s, rad/s]
    ref_yddot: np.ndarray  # (n, 3) [m/s^2, m/s^2, rad/s^2]
    t_state: np.ndarray  # (m,) [s]
    t_state_ns: np.ndarray  # (m,) int64 [ns]
    pose: np.ndarray  # (m, 3) ground truth [m, m, rad]
    velocity: np.ndarray  # (m, 3) ground truth [m/s, m/s, rad/s]
    t_cmd: np.ndarray  # (k,) [s]; stamp of the feedback each command answers
    t_cmd_ns: np.ndarray  # (k,) int64 [ns]
    torque_cmd: np.ndarray  # (k, 4) commanded torque [N m]
    t_js: np.ndarray  # (j,) [s]
    t_js_ns: np.ndarray  # (j,) int64 [ns]
    q: np.ndarray  # (j, 4) drive angles [rad]
    qdot: np.ndarray  # (j, 4) drive velocities [rad/s]
    effort_applied: np.ndarray  # (j, 4) applied torque [N m]
    metadata: dict[str, str]  # merged "redpar" metadata records
    path: str = ''
    # stamps of the joint states with a non-finite value (kept as recorded) [ns]
    js_nonfinite_ns: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros(0, np.int64))


def _nonfinite_text(names: Sequence[str], arr: np.ndarray) -> str | None:
    """Return ``"x_E = nan, psi = inf"`` for the non-finite entries of ``arr``, else None."""
    bad = np.flatnonzero(~np.isfinite(arr))
    if not len(bad):
        return None
    return ', '.join(f'{names[i]} = {arr[i]}' for i in bad)


class _NameMatcher:
    """Reorder per-joint arrays to a canonical joint order, by name."""

    def __init__(self, canonical: Sequence[str], topic: str, path: Any) -> None:
        self.canonical = tuple(canonical)
        self.topic = topic
        self.path = path
        self._perms: dict[tuple[str, ...], np.ndarray] = {}

    def perm(self, names: Sequence[str], t_ns: int) -> np.ndarray:
        key = tuple(names)
        perm = self._perms.get(key)
        if perm is None:
            unknown = [n for n in key if n not in self.canonical]
            missing = [n for n in self.canonical if n not in key]
            dupes = sorted({n for n in key if key.count(n) > 1})
            if unknown or missing or dupes:
                parts = []
                if unknown:
                    parts.append(f'unknown name(s) {unknown}')
                if missing:
                    parts.append(f'missing name(s) {missing}')
                if dupes:
                    parts.append(f'duplicate name(s) {dupes}')
                raise RecordingError(
                    f'{self.path}: {self.topic}: message at stamp {t_ns} ns has '
                    f"{', '.join(parts)}; expected exactly {list(self.canonical)}"
                )
            perm = np.array([key.index(n) for n in self.canonical], dtype=np.intp)
            self._perms[key] = perm
        return perm

    def values(self, perm: np.ndarray, values: Any, field: str, t_ns: int,
               finite: bool = True) -> np.ndarray:
        """Values in the canonical order; RecordingError for a non-finite one if ``finite``."""
        arr = np.asarray(values, dtype=float)
        if arr.size == 0:
            return np.full(len(self.canonical), np.nan)
        if arr.shape != (len(perm),):
            raise RecordingError(
                f'{self.path}: {self.topic}: message at stamp {t_ns} ns has {arr.size} '
                f'{field} values for {len(perm)} names'
            )
        arr = arr[perm]
        bad = _nonfinite_text(self.canonical, arr) if finite else None
        if bad:
            raise RecordingError(
                f'{self.path}: {self.topic}: message at stamp {t_ns} ns has non-finite '
                f"{field} ({bad}); a recording of the package's nodes holds none"
            )
        return arr


def _stack(rows: list, width: int) -> np.ndarray:
    if not rows:
        return np.zeros((0, width))
    return np.vstack(rows)


def read_run(
    path: str | os.PathLike, *, require: Iterable[str] = REQUIRED_TOPICS
) -> Run:
    """
    Load a recorded run into numpy arrays.

    Parameters
    ----------
    path : str or os.PathLike
        MCAP file written by :class:`McapRecorder` (or by ``ros2 bag record``).
    require : iterable of str, optional
        Topics that must be present with at least one message (default
        :data:`REQUIRED_TOPICS`; add :data:`TOPIC_PLATFORM_STATE` for simulated
        runs).

    Returns
    -------
    Run
        Arrays from :data:`TOPIC_REFERENCE` (``points[0]``),
        :data:`TOPIC_PLATFORM_STATE`, :data:`TOPIC_COMMAND` and
        :data:`TOPIC_JOINT_STATES`, with columns matched by joint name; and the
        merged ``redpar`` metadata.

    Raises
    ------
    RecordingError
        Not an MCAP file, truncated or corrupt (see :func:`recover`), a required
        topic missing or empty, a topic with an unexpected type, joint names
        that are unknown, missing or duplicated, or a non-finite value in the
        reference (``points[0]``), the platform state or a command (named with
        its topic and stamp). A joint state's non-finite values are kept (see
        :attr:`Run.js_nonfinite_ns`).

    """
    required = list(require)
    metadata: dict[str, str] = {}
    for record in _read_metadata_records(path):
        if record.name == METADATA_NAME:
            metadata.update(record.metadata)

    ref_m = _NameMatcher(COORDINATE_NAMES, TOPIC_REFERENCE, path)
    state_m = _NameMatcher(COORDINATE_NAMES, TOPIC_PLATFORM_STATE, path)
    cmd_m = _NameMatcher(DRIVE_NAMES, TOPIC_COMMAND, path)
    js_m = _NameMatcher(DRIVE_NAMES, TOPIC_JOINT_STATES, path)
    t_ref, ref_y, ref_yd, ref_ydd = [], [], [], []
    t_state, pose, vel = [], [], []
    t_cmd, torque = [], []
    t_js, q, qdot, eff = [], [], [], []
    js_nonfinite = []
    counts = dict.fromkeys(RUN_TOPICS, 0)

    for topic, type_name, _log_ns, msg in iter_messages(path, topics=RUN_TOPICS):
        expected = TOPIC_TYPES[topic]
        if type_name != expected:
            raise RecordingError(
                f'{path}: topic {topic} has type {type_name}, expected {expected}'
            )
        counts[topic] += 1
        t_ns = stamp_to_ns(msg.header.stamp)
        if topic == TOPIC_REFERENCE:
            if not msg.points:
                raise RecordingError(f'{path}: {topic}: message at stamp {t_ns} ns has no points')
            p = ref_m.perm(msg.joint_names, t_ns)
            pt = msg.points[0]
            t_ref.append(t_ns)
            ref_y.append(ref_m.values(p, pt.positions, 'positions', t_ns))
            ref_yd.append(ref_m.values(p, pt.velocities, 'velocities', t_ns))
            ref_ydd.append(ref_m.values(p, pt.accelerations, 'accelerations', t_ns))
        elif topic == TOPIC_PLATFORM_STATE:
            p = state_m.perm(msg.name, t_ns)
            t_state.append(t_ns)
            pose.append(state_m.values(p, msg.position, 'position', t_ns))
            vel.append(state_m.values(p, msg.velocity, 'velocity', t_ns))
        elif topic == TOPIC_COMMAND:
            p = cmd_m.perm(msg.name, t_ns)
            t_cmd.append(t_ns)
            torque.append(cmd_m.values(p, msg.effort, 'effort', t_ns))
        else:  # TOPIC_JOINT_STATES
            p = js_m.perm(msg.name, t_ns)
            t_js.append(t_ns)
            row = [js_m.values(p, getattr(msg, f), f, t_ns, finite=False)
                   for f in ('position', 'velocity', 'effort')]
            if any(len(getattr(msg, f)) and not np.isfinite(v).all()
                   for f, v in zip(('position', 'velocity', 'effort'), row)):
                js_nonfinite.append(t_ns)
            q.append(row[0])
            qdot.append(row[1])
            eff.append(row[2])

    missing = [t for t in required if counts.get(t, 0) == 0]
    if missing:
        seen = {t: counts[t] for t in RUN_TOPICS}
        raise RecordingError(
            f'{path}: missing or empty required topic(s) {missing} (message counts: {seen})'
        )

    def times(ns: list) -> tuple[np.ndarray, np.ndarray]:
        arr = np.asarray(ns, dtype=np.int64)
        return arr.astype(np.float64) * 1e-9, arr

    t_ref_s, t_ref_ns = times(t_ref)
    t_state_s, t_state_ns = times(t_state)
    t_cmd_s, t_cmd_ns = times(t_cmd)
    t_js_s, t_js_ns = times(t_js)
    return Run(
        t_ref=t_ref_s,
        t_ref_ns=t_ref_ns,
        ref_y=_stack(ref_y, 3),
        ref_ydot=_stack(ref_yd, 3),
        ref_yddot=_stack(ref_ydd, 3),
        t_state=t_state_s,
        t_state_ns=t_state_ns,
        pose=_stack(pose, 3),
        velocity=_stack(vel, 3),
        t_cmd=t_cmd_s,
        t_cmd_ns=t_cmd_ns,
        torque_cmd=_stack(torque, 4),
        t_js=t_js_s,
        t_js_ns=t_js_ns,
        q=_stack(q, 4),
        qdot=_stack(qdot, 4),
        effort_applied=_stack(eff, 4),
        metadata=metadata,
        path=str(path),
        js_nonfinite_ns=np.asarray(js_nonfinite, dtype=np.int64),
    )


# --------------------------------------------------------------------------------------
# Recovery of truncated files
# --------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RecoveryResult:
    """
    Outcome of :func:`recover`.

    Attributes
    ----------
    messages : int
        Messages copied.
    chunks : int
        Complete chunks read.
    channels : int
        Channels copied.
    metadata_records : int
        Metadata records copied (besides the rewritten ``rosbag2`` one).
    complete : bool
        True if the input was read to its footer (nothing was lost).
    stopped_at : int
        File offset where reading stopped [bytes].
    detail : str
        Why reading stopped (empty when complete).

    """

    messages: int
    chunks: int
    channels: int
    metadata_records: int
    complete: bool
    stopped_at: int
    detail: str


class _Truncated(Exception):
    pass


def _iter_records(data_reader: Any, end: int, offset: int) -> Iterator[tuple[int, int, bytes]]:
    """
    Yield (offset, opcode, body) of the records in ``[offset, end)``.

    Raise _Truncated where a record does not fit.
    """
    while offset < end:
        head = data_reader(offset, 9)
        if len(head) < 9:
            raise _Truncated(f'record header cut at offset {offset}')
        opcode, length = struct.unpack('<BQ', head)
        if offset + 9 + length > end:
            raise _Truncated(
                f'record (opcode 0x{opcode:02x}, {length} bytes) at offset {offset} cut by the end'
            )
        body = data_reader(offset + 9, length)
        if len(body) < length:
            raise _Truncated(f'record at offset {offset} cut by the end')
        yield offset, opcode, body
        offset += 9 + length


def recover(path_in: str | os.PathLike, path_out: str | os.PathLike) -> RecoveryResult:
    """
    Rewrite a truncated or interrupted recording as a valid indexed MCAP file.

    A recorder killed with SIGKILL (or a power cut) leaves a file without summary
    and footer, whose last chunk may be cut. This reads the file sequentially
    from the start without using the summary, keeps every complete record up to
    the first damaged one (in practice: all chunks but the one being written) and
    writes them to ``path_out`` with :class:`McapRecorder`, i.e. with the same
    schemas, channels (QoS and type-hash metadata), messages (log/publish times
    and sequence numbers) and Metadata records, new indexes, statistics and
    summary, and a fresh ``rosbag2`` metadata record with the recovered counts
    (keeping ``ros_distro`` and ``custom_data`` of the original). A complete file
    is simply copied.

    Parameters
    ----------
    path_in : str or os.PathLike
        Damaged MCAP file (read only).
    path_out : str or os.PathLike
        Output file (created or overwritten; must differ from ``path_in``).

    Returns
    -------
    RecoveryResult

    Raises
    ------
    RecordingError
        If ``path_in`` is not an MCAP file (bad magic) or is ``path_out``.

    Examples
    --------
    From a shell::

        python -c "from redpar_ros.recording import recover; \
                   print(recover('killed.mcap', 'killed_recovered.mcap'))"

    >>> res = recover("killed.mcap", "killed_recovered.mcap")   # doctest: +SKIP
    >>> res.complete, res.messages, res.detail                     # doctest: +SKIP
    (False, 12345, 'damaged chunk at offset 4587520 (...)')

    """
    src = Path(path_in)
    dst = Path(path_out)
    if not src.is_file():
        raise RecordingError(f'{src}: no such file')
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError('recover: the output file must differ from the input file')
    size = src.stat().st_size
    with open(src, 'rb') as f:
        if f.read(8) != _MAGIC:
            raise RecordingError(f'{src}: not an MCAP file (bad magic bytes at the start)')

        def read_at(offset: int, n: int) -> bytes:
            f.seek(offset)
            return f.read(n)

        schemas: dict[int, Schema] = {}
        channel_map: dict[int, int] = {}
        pending_channels: dict[int, Channel] = {}
        bag_info: dict[str, Any] = {}
        n_msgs = n_chunks = n_meta = 0
        complete = False
        detail = ''
        stopped_at = 8
        rec = McapRecorder(dst, _initial_rosbag2_metadata=False)
        try:

            def on_channel(ch: Channel) -> None:
                if ch.id in channel_map:
                    return
                schema = schemas.get(ch.schema_id) if ch.schema_id else None
                if ch.schema_id and schema is None:
                    pending_channels[ch.id] = ch
                    return
                meta = dict(ch.metadata)
                try:
                    qos = parse_qos_profiles_yaml(meta.get('offered_qos_profiles', ''))
                except RecordingError:
                    qos = []
                info = _ChannelInfo(
                    ch.topic,
                    schema.name if schema is not None else '',
                    ch.message_encoding,
                    qos,
                    meta.get('topic_type_hash', ''),
                )
                with rec._lock:
                    channel_map[ch.id] = rec._register(
                        topic=ch.topic,
                        schema=(
                            None
                            if schema is None
                            else (schema.name, schema.encoding, schema.data)
                        ),
                        message_encoding=ch.message_encoding,
                        metadata=meta,
                        info=info,
                    )

            def on_message(msg: Message) -> None:
                nonlocal n_msgs
                if msg.channel_id not in channel_map and msg.channel_id in pending_channels:
                    on_channel(pending_channels[msg.channel_id])
                cid = channel_map.get(msg.channel_id)
                if cid is None:
                    return  # message of an unknown channel: cannot be written
                rec.write(cid, msg.data, msg.log_time, msg.publish_time, sequence=msg.sequence)
                n_msgs += 1

            def handle(opcode: int, body: bytes, in_chunk: bool) -> None:
                nonlocal n_meta
                stream = ReadDataStream(io.BytesIO(body))
                if opcode == Opcode.SCHEMA:
                    s = Schema.read(stream)
                    schemas.setdefault(s.id, s)
                    for cid_in, ch in list(pending_channels.items()):
                        if ch.schema_id == s.id:
                            del pending_channels[cid_in]
                            on_channel(ch)
                elif opcode == Opcode.CHANNEL:
                    on_channel(Channel.read(stream))
                elif opcode == Opcode.MESSAGE:
                    on_message(Message.read(stream, len(body)))
                elif opcode == Opcode.METADATA and not in_chunk:
                    md = Metadata.read(stream)
                    if md.name == ROSBAG2_METADATA_NAME:
                        try:
                            parsed = yaml.safe_load(md.metadata.get('serialized_metadata', ''))
                        except yaml.YAMLError:
                            parsed = None
                        if isinstance(parsed, Mapping):
                            bag_info.update(parsed)
                        if 'ROS_DISTRO' in md.metadata:
                            bag_info['ros_distro'] = md.metadata['ROS_DISTRO']
                    elif md.name:
                        rec.add_metadata(md.name, md.metadata)
                        n_meta += 1

            try:
                for offset, opcode, body in _iter_records(read_at, size, 8):
                    if opcode == Opcode.CHUNK:
                        chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
                        try:
                            stream, n = get_chunk_data_stream(chunk, validate_crc=True)
                            if n != chunk.uncompressed_size:
                                raise _Truncated('chunk data shorter than declared')
                            inner = stream.read(n) if n else b''
                            records = list(
                                _iter_records(lambda o, k: inner[o:o + k], len(inner), 0)
                            )
                        except Exception as exc:
                            raise _Truncated(
                                f'damaged chunk at offset {offset} ({type(exc).__name__}: {exc})'
                            ) from exc
                        for _, op, b in records:
                            handle(op, b, True)
                        n_chunks += 1
                    elif opcode == Opcode.FOOTER:
                        complete = True
                        stopped_at = offset + 9 + len(body)
                        break
                    else:
                        handle(opcode, body, False)
                    stopped_at = offset + 9 + len(body)
                else:
                    detail = f'file ends at offset {size} without a footer'
            except _Truncated as exc:
                detail = str(exc)
            except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
                detail = (
                    f'unreadable record after offset {stopped_at} '
                    f'({type(exc).__name__}: {exc})'
                )
            for ch in list(pending_channels.values()):  # schema never seen: write schemaless
                on_channel(
                    Channel(
                        id=ch.id,
                        topic=ch.topic,
                        message_encoding=ch.message_encoding,
                        metadata=ch.metadata,
                        schema_id=0,
                    )
                )
            if 'ros_distro' in bag_info:
                rec._ros_distro = str(bag_info['ros_distro'])
            custom = bag_info.get('custom_data')
            if isinstance(custom, Mapping) and custom:
                rec._custom_data = {str(k): str(v) for k, v in custom.items()}
        finally:
            rec.close()
    return RecoveryResult(
        messages=n_msgs,
        chunks=n_chunks,
        channels=len(channel_map),
        metadata_records=n_meta,
        complete=complete,
        stopped_at=stopped_at,
        detail=detail,
    )
