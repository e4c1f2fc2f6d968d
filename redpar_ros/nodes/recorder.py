"""
The ``recorder`` node: serialized messages of the package's topics into one MCAP file.

Like ``ros2 bag record`` with the MCAP storage plugin: it subscribes raw (no
deserialization) to the package's topics plus ``/diagnostics``,
``/parameter_events``, ``/rosout`` and ``/clock``, and writes them through
:class:`redpar_ros.recording.McapRecorder` (profile ``ros2``, ``ros2msg``
schemas, ``cdr``, ``offered_qos_profiles`` and ``topic_type_hash`` channel
metadata, zstd chunks, indexes). Log time = receive time on the node's clock
(simulated time with ``use_sim_time``); publish time = the message's stamp when
its first field is a ``Header`` or a ``Time``.

QoS: the topics of :data:`~redpar_ros.recording.TOPIC_TYPES` are subscribed at
start, before their publishers exist (so the first messages of a run started
after the recorder are not missed), with what the nodes offer: best effort for
the loop topics, reliable for the others; ``/diagnostics`` and ``/clock``
first, the probes of the nodes' ``wait_for_subscribers``
(:class:`~redpar_ros.nodes.common.ReadersGate`). Other topics are subscribed when a
graph check (every 0.5 s) finds publishers, reliable (transient local) only if
every publisher offers it. A subscription a publisher's QoS cannot match is
re-made that way. A channel's ``offered_qos_profiles`` are read from the graph
at its first message.

Batches, not one wake-up per message: the subscriptions live on a hidden helper
node that no executor spins, and a timer every ``drain_period`` seconds (15 ms)
takes every message waiting in each subscription (``take_message`` until
none; the subscriptions keep ``SUBSCRIPTION_DEPTH`` = 1000, > 1 s of a 1 kHz
topic) and writes the batch in reception order. Log time = the DDS reception
time of each message (``received_timestamp``, the system clock); with
``use_sim_time`` the simulated time of the newest ``/clock`` message received
before it (the node's clock while ``/clock`` is not recorded). Lost samples
(the ``message_lost`` QoS event) and incompatible offers are polled too. The
loop's four 1 kHz topics cost the recorder ~0.1 core this way instead of
0.3-0.6 (docs/realtime.md).

A stop by SIGINT or SIGTERM takes what is still queued (drains until nothing
came for 0.3 s) and finishes the file; chunks are written every
``flush_interval`` seconds, so after SIGKILL everything up to the last one is
recoverable (``redpar-replay --recover IN OUT``).

An existing output file is refused (one line naming it, exit 1, the file left
as it is), as ``ros2 bag record`` refuses an existing bag, unless
``overwrite`` is true. A parameter of the wrong type (``-p chunk_size:=1.5``)
or out of range is refused the same way.

``ros2 run redpar_ros recorder --ros-args -p output:=run.mcap``
"""

from __future__ import annotations

import importlib
from pathlib import Path
import signal
import struct
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import QoSSubscriptionEventType
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from redpar_ros.nodes.common import freeze_heap, make_executor, shutdown_executor, teardown
from redpar_ros.recording import (
    DEFAULT_CHUNK_SIZE,
    McapRecorder,
    message_definition,
    qos_profile,
    RecordingError,
    TOPIC_CLOCK,
    TOPIC_DIAGNOSTICS,
    TOPIC_QOS,
    TOPIC_TYPES,
)
from redpar_ros.simrecord import OFFERED_QOS

SUBSCRIPTION_DEPTH = 1000  # keep_last depth of the subscriptions: > 1 s of a 1 kHz topic
DRAIN_PERIOD = 0.015  # [s] default of ``drain_period``: the batches' period
DISCOVERY_PERIOD = 0.5  # [s] graph check for new topics
DIAGNOSTICS_PERIOD = 1.0  # [s]
RELIABLE_FIRST = (TOPIC_DIAGNOSTICS, TOPIC_CLOCK)  # subscribed before the others (the probes)
EXPECTED_QOS = {**TOPIC_QOS, **OFFERED_QOS}  # what the nodes (and rcl) offer, per topic
_STAMP_TYPES = ('std_msgs/Header', 'Header', 'std_msgs/msg/Header', 'builtin_interfaces/Time',
                'builtin_interfaces/msg/Time')


def offered_qos(info) -> dict:
    """Convert an rclpy ``TopicEndpointInfo`` to the offered profile as rosbag2 stores it."""
    q = info.qos_profile
    return qos_profile(
        history=int(q.history), depth=int(q.depth), reliability=int(q.reliability),
        durability=int(q.durability), deadline=q.deadline.nanoseconds,
        lifespan=q.lifespan.nanoseconds, liveliness=int(q.liveliness),
        liveliness_lease_duration=q.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions))


def subscription_qos(profiles) -> QoSProfile:
    """Reliable / transient local only if every offered profile is (nothing refused)."""
    reliable = all(p['reliability'] == 'reliable' for p in profiles)
    latched = all(p['durability'] == 'transient_local' for p in profiles)
    return QoSProfile(
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def has_leading_stamp(type_name: str) -> bool:
    """Return True if the first field of the type is a Header or a Time (stamp at bytes 4..12)."""
    for line in message_definition(type_name).splitlines():
        line = line.split('#', 1)[0].strip()
        if line:
            return line.split()[0] in _STAMP_TYPES and '=' not in line
    return False


def leading_stamp_ns(data: bytes) -> int | None:
    """Stamp [ns] of CDR data whose first field is a Time, or None."""
    if len(data) < 12:
        return None
    sec, nanosec = struct.unpack_from('<iI' if data[1] else '>iI', data, 4)
    return sec * 1_000_000_000 + nanosec if sec >= 0 and nanosec < 1_000_000_000 else None


def message_class(type_name: str):
    """Return the rclpy message class of ``pkg/msg/Type``."""
    pkg, _, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


class Recorder(Node):
    """Subscribes raw to the recorded topics and writes an MCAP file."""

    def __init__(self):
        super().__init__('recorder')
        ro = {'read_only': True}
        out = self.declare_parameter('output', '', ParameterDescriptor(
            description='output file; default runs/redpar_<date>.mcap; an existing file is '
            'refused unless overwrite is true', **ro)).value
        overwrite = self.declare_parameter('overwrite', False, ParameterDescriptor(
            description='replace an existing output file (default false: refused)',
            **ro)).value
        topics = self.declare_parameter('topics', list(TOPIC_TYPES), ParameterDescriptor(
            description='topics to record (absolute names)', **ro)).value
        chunk = self.declare_parameter('chunk_size', DEFAULT_CHUNK_SIZE, ParameterDescriptor(
            description='chunk size [bytes of uncompressed records], > 0', **ro)).value
        flush = self.declare_parameter('flush_interval', 0.5, ParameterDescriptor(
            description='longest time a chunk is kept before it is written [s], > 0',
            **ro)).value
        drain = self.declare_parameter('drain_period', DRAIN_PERIOD, ParameterDescriptor(
            description='period of the batches: every subscription is emptied this often '
            '[s], 0.001-0.5', **ro)).value
        if chunk <= 0 or not flush > 0:
            raise ValueError(f'chunk_size and flush_interval must be > 0, got {chunk}, {flush}')
        if not 0.001 <= drain <= 0.5:
            raise ValueError(f'drain_period must be in [0.001, 0.5] s, got {drain}')
        self.path = Path(out or time.strftime('runs/redpar_%Y%m%d_%H%M%S.mcap'))
        if self.path.is_dir():
            raise RecordingError(f'{self.path}: is a directory, not a file')
        if not overwrite and (self.path.exists() or self.path.is_symlink()):
            raise RecordingError(f'{self.path}: the output file exists, not overwritten '
                                 '(-p overwrite:=true replaces it)')
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.wanted = list(dict.fromkeys('/' + t.lstrip('/') for t in topics or TOPIC_TYPES))
        self.rec = McapRecorder(self.path, chunk_size=chunk, flush_interval_ns=None,
                                overwrite=overwrite)
        self.rec.add_metadata('redpar', {'source': 'redpar-recorder'})
        self.subs, self.types, self.cids, self.last_seq = {}, {}, {}, {}
        self.stamped, self.events = {}, {}
        self.skipped, self.remake, self.matched = set(), set(), {}
        self.received = self.flushed_at = self.batches = 0
        # lost samples per topic, as DDS reports them (message_lost) and as the gaps in
        # the only publisher's sequence numbers show them: mostly the same losses, seen
        # twice, so a topic's count is the larger of the two (dropped); plus the
        # messages that could not be written
        self.lost_reported, self.lost_gaps, self.unwritten = {}, {}, {}
        self.sim_time = bool(self.get_parameter('use_sim_time').value)
        self.sim_now = None  # lockstep: the newest /clock received [ns]
        # the subscriptions' node: never spun (no wake-up per message), drained by a timer
        self.sub_node = rclpy.create_node(f'_{self.get_name()}_subscriptions',
                                          context=self.context, enable_rosout=False,
                                          start_parameter_services=False)
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        # the reliable topics first: a node's ReadersGate counts this recorder's loop
        # readers, and then needs its reliable probe's match with it made already
        for topic in sorted(self.wanted, key=lambda t: t not in RELIABLE_FIRST):
            if topic in TOPIC_TYPES:
                self.subscribe(topic, TOPIC_TYPES[topic], EXPECTED_QOS[topic])
        self.create_timer(drain, self.drain, clock=steady)
        self.create_timer(DISCOVERY_PERIOD, self.discover, clock=steady)
        self.create_timer(flush, self.flush, clock=steady)
        self.create_timer(DIAGNOSTICS_PERIOD, self.publish_diagnostics, clock=steady)
        self.discover()
        self.get_logger().info(f'recording {len(self.wanted)} topics to {self.path}')

    def subscribe(self, topic, type_name, profiles):
        """(Re)create the raw subscription of ``topic`` for the offered ``profiles``."""
        try:
            msg_type = message_class(type_name)
            stamped = has_leading_stamp(type_name)
        except (RecordingError, ImportError, AttributeError, ValueError) as exc:
            self.skipped.add(topic)
            return self.get_logger().error(f'cannot record {topic} ({type_name}): {exc}')
        if topic in self.subs:
            self.drain([topic])  # what the old subscription holds is kept
            self.events.pop(topic, None)
            self.sub_node.destroy_subscription(self.subs.pop(topic))
        self.types[topic], self.stamped[topic] = type_name, stamped
        sub = self.sub_node.create_subscription(msg_type, topic, lambda _msg: None,
                                                subscription_qos(profiles), raw=True)
        self.subs[topic] = sub
        self.events[topic] = {kind: self._event(sub, kind) for kind in (
            QoSSubscriptionEventType.RCL_SUBSCRIPTION_MESSAGE_LOST,
            QoSSubscriptionEventType.RCL_SUBSCRIPTION_REQUESTED_INCOMPATIBLE_QOS)}

    @staticmethod
    def _event(sub, kind):
        """Return a QoS event of ``sub`` to poll (``take_event``), or None where not supported."""
        try:
            with sub.handle:
                return _rclpy.EventHandle(sub.handle, kind)
        except Exception:  # noqa: BLE001 - UnsupportedEventTypeError (rmw without it)
            return None

    def poll_events(self):
        """Count lost samples; mark topics whose publisher offers an incompatible QoS."""
        lost = QoSSubscriptionEventType.RCL_SUBSCRIPTION_MESSAGE_LOST
        for topic, events in self.events.items():
            for kind, handle in events.items():
                if handle is None:
                    continue
                with handle:
                    status = handle.take_event()
                change = getattr(status, 'total_count_change', 0) if status else 0
                if change and kind == lost:
                    self.lost_reported[topic] = self.lost_reported.get(topic, 0) + change
                elif change:
                    self.remake.add(topic)

    def drain(self, topics=None):
        """
        Take every message waiting in the subscriptions and write them; returns how many.

        The batch is written in reception order (DDS ``received_timestamp``),
        each message with its reception time as log time (see the module
        docstring for simulated time).
        """
        batch = []
        for topic in self.subs if topics is None else topics:
            sub = self.subs[topic]
            take, msg_type = sub.handle.take_message, sub.msg_type
            n = len(batch)
            with sub.handle:
                while (got := take(msg_type, True)) is not None:
                    batch.append((got[1].get('received_timestamp', 0), topic, got[0], got[1]))
            if len(batch) > n:
                self._count_gaps(topic, sub, batch[n:])
        if not batch:
            return 0
        if all(r[0] > 0 for r in batch):
            batch.sort(key=lambda r: r[0])  # stable: a topic's messages keep their order
        self.received += len(batch)
        self.batches += 1
        self._write(batch)
        return len(batch)

    def _count_gaps(self, topic, sub, rows):
        """Gaps in the publication sequence numbers of the only publisher: lost samples."""
        single = sub.get_publisher_count() == 1
        last = self.last_seq.get(topic)
        for row in rows:
            seq = row[3].get('publication_sequence_number')
            if single and seq and last and seq > last + 1:
                self.lost_gaps[topic] = self.lost_gaps.get(topic, 0) + seq - last - 1
            last = seq if single else None
        self.last_seq[topic] = last

    def _write(self, batch):
        now = self.get_clock().now().nanoseconds
        for recv, topic, data, _info in batch:
            if not self.sim_time:
                log_ns = recv if recv > 0 else now
            else:  # sim time at reception: the newest /clock before it (the batch is in order)
                if topic == TOPIC_CLOCK:
                    self.sim_now = leading_stamp_ns(data)
                log_ns = self.sim_now if self.sim_now is not None else now
            pub_ns = leading_stamp_ns(data) if self.stamped[topic] else None
            try:
                cid = self.cids.get(topic)
                cid = self.channel(topic) if cid is None else cid
                self.rec.write(cid, data, log_ns, log_ns if pub_ns is None else pub_ns)
            except RecordingError as exc:
                self.unwritten[topic] = self.unwritten.get(topic, 0) + 1
                self.get_logger().error(f'{topic}: {exc}', throttle_duration_sec=5.0)

    def discover(self):
        """Subscribe to new topics, re-make subscriptions a publisher cannot match."""
        self.poll_events()
        for topic in self.wanted:
            infos = self.get_publishers_info_by_topic(topic)
            matched = self.subs[topic].get_publisher_count() if topic in self.subs else 0
            if matched != self.matched.get(topic, 0):
                self.get_logger().info(f'{topic}: {matched} publisher(s) matched')
                self.matched[topic] = matched
            if topic in self.skipped or not infos or (topic in self.subs
                                                      and topic not in self.remake):
                continue
            type_name = infos[0].topic_type
            if any(i.topic_type != type_name for i in infos):
                self.get_logger().error(f'{topic}: publishers of several types, not recorded',
                                        throttle_duration_sec=10.0)
                continue
            self.remake.discard(topic)
            self.subscribe(topic, type_name, [offered_qos(i) for i in infos])
            self.get_logger().info(f'recording {topic} [{type_name}]')

    def channel(self, topic):
        """Channel of ``topic``, added at its first message with the offered QoS."""
        infos = self.get_publishers_info_by_topic(topic)
        profiles = [offered_qos(i) for i in infos] or EXPECTED_QOS.get(topic)
        self.cids[topic] = cid = self.rec.add_channel(topic, self.types[topic], profiles)
        return cid

    def dropped_by_topic(self) -> dict[str, int]:
        """
        Return the messages lost per topic (topics with none left out).

        The larger of DDS's ``message_lost`` count and the sequence-number gaps (the
        same losses, seen both ways, are not counted twice), plus those that could not
        be written.
        """
        out = {}
        for topic in {*self.lost_reported, *self.lost_gaps, *self.unwritten}:
            n = max(self.lost_reported.get(topic, 0), self.lost_gaps.get(topic, 0)) \
                + self.unwritten.get(topic, 0)
            if n:
                out[topic] = n
        return dict(sorted(out.items()))

    def flush(self):
        """Write the chunk in progress (bounds the loss on SIGKILL)."""
        self.drain()
        if self.rec.message_count != self.flushed_at:
            self.rec.flush()
            self.flushed_at = self.rec.message_count

    def publish_diagnostics(self):
        written, by_topic = self.rec.message_count, self.dropped_by_topic()
        dropped = sum(by_topic.values())
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if dropped else DiagnosticStatus.OK,
            name='redpar/recorder', hardware_id='redpar',
            message=f'{written} messages written, {dropped} dropped',
            values=[KeyValue(key=k, value=str(v)) for k, v in (
                ('messages written', written), ('messages dropped', dropped),
                ('dropped per topic', ' '.join(f'{t}:{n}' for t, n in by_topic.items())),
                ('topics', ' '.join(sorted(self.cids))), ('file', self.path))])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def drain_all(self, executor, quiet=0.3, limit=5.0):
        """At the stop: drain until no message came for ``quiet`` s (at most ``limit`` s)."""
        start = last_change = time.monotonic()
        while time.monotonic() - last_change < quiet and time.monotonic() - start < limit:
            executor.spin_once(timeout_sec=0.02)  # discovery, services
            if self.drain():
                last_change = time.monotonic()
        self.poll_events()

    def close(self):
        """Finish the file: last chunk, summary, index."""
        try:
            self.drain()
        except Exception as exc:  # noqa: BLE001 - the context is gone: the file still closes
            self.get_logger().warn(f'last drain failed: {exc}')
        self.rec.close()
        by_topic = self.dropped_by_topic()
        self.get_logger().info(
            f'{self.path}: {self.rec.message_count} messages written, '
            f'{sum(by_topic.values())} dropped' + (' (' + ', '.join(
                f'{t} {n}' for t, n in by_topic.items()) + ')' if by_topic else ''))


def main(args=None):
    """Run the recorder until SIGINT or SIGTERM, then finish the file."""
    stop = []
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    node = executor = None
    try:
        try:
            node = Recorder()
        except (OSError, ValueError, RecordingError, ParameterException) as exc:
            # a bad output (an existing file, a folder that cannot be made) or parameter
            # (ParameterException: -p chunk_size:=1.5, the wrong type)
            print(f"recorder: cannot record: {' '.join(str(exc).split())}", file=sys.stderr)
            return 1
        executor = make_executor()
        executor.add_node(node)
        freeze_heap()
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.drain_all(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        shutdown_executor(executor)
        if node is not None:
            node.close()  # the file is complete before the DDS teardown starts
        teardown(None, [] if node is None else [node.sub_node, node])


if __name__ == '__main__':
    sys.exit(main())
