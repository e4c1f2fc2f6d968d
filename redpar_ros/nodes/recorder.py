"""The ``recorder`` node: serialized messages of the package's topics into one MCAP file.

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
the loop topics, reliable for the others. Other topics are subscribed when a
graph check (every 0.5 s) finds publishers, reliable (transient local) only if
every publisher offers it. A subscription a publisher's QoS cannot match is
re-made that way. A channel's ``offered_qos_profiles`` are read from the graph
at its first message.

A stop by SIGINT or SIGTERM takes what is still queued and finishes the file;
chunks are written every ``flush_interval`` seconds, so after SIGKILL
everything up to the last one is recoverable (``redpar-replay --recover IN OUT``).

``ros2 run redpar_ros recorder --ros-args -p output:=run.mcap``
"""

from __future__ import annotations

import importlib
import signal
import struct
import time
from pathlib import Path

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions

from redpar_ros.recording import (DEFAULT_CHUNK_SIZE, TOPIC_DIAGNOSTICS, TOPIC_QOS,
                                  TOPIC_TYPES, McapRecorder, RecordingError,
                                  message_definition, qos_profile)
from redpar_ros.simrecord import OFFERED_QOS

SUBSCRIPTION_DEPTH = 1000  # keep_last depth of the subscriptions: > 1 s of a 1 kHz topic
DISCOVERY_PERIOD = 0.5  # [s] graph check for new topics
DIAGNOSTICS_PERIOD = 1.0  # [s]
EXPECTED_QOS = {**TOPIC_QOS, **OFFERED_QOS}  # what the nodes (and rcl) offer, per topic
_STAMP_TYPES = ("std_msgs/Header", "Header", "std_msgs/msg/Header", "builtin_interfaces/Time",
                "builtin_interfaces/msg/Time")


def offered_qos(info) -> dict:
    """rclpy ``TopicEndpointInfo`` -> offered profile as rosbag2 stores it."""
    q = info.qos_profile
    return qos_profile(
        history=int(q.history), depth=int(q.depth), reliability=int(q.reliability),
        durability=int(q.durability), deadline=q.deadline.nanoseconds,
        lifespan=q.lifespan.nanoseconds, liveliness=int(q.liveliness),
        liveliness_lease_duration=q.liveliness_lease_duration.nanoseconds,
        avoid_ros_namespace_conventions=bool(q.avoid_ros_namespace_conventions))


def subscription_qos(profiles) -> QoSProfile:
    """Reliable / transient local only if every offered profile is (nothing refused)."""
    reliable = all(p["reliability"] == "reliable" for p in profiles)
    latched = all(p["durability"] == "transient_local" for p in profiles)
    return QoSProfile(
        depth=SUBSCRIPTION_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def has_leading_stamp(type_name: str) -> bool:
    """True if the first field of the type is a Header or a Time (stamp at bytes 4..12)."""
    for line in message_definition(type_name).splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            return line.split()[0] in _STAMP_TYPES and "=" not in line
    return False


def leading_stamp_ns(data: bytes) -> int | None:
    """Stamp [ns] of CDR data whose first field is a Time, or None."""
    if len(data) < 12:
        return None
    sec, nanosec = struct.unpack_from("<iI" if data[1] else ">iI", data, 4)
    return sec * 1_000_000_000 + nanosec if sec >= 0 and nanosec < 1_000_000_000 else None


def message_class(type_name: str):
    """The rclpy message class of ``pkg/msg/Type``."""
    pkg, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


class Recorder(Node):
    """Subscribes raw to the recorded topics and writes an MCAP file."""

    def __init__(self):
        super().__init__("recorder")
        ro = dict(read_only=True)
        out = self.declare_parameter("output", "", ParameterDescriptor(
            description="output file; default runs/redpar_<date>.mcap", **ro)).value
        topics = self.declare_parameter("topics", list(TOPIC_TYPES), ParameterDescriptor(
            description="topics to record (absolute names)", **ro)).value
        chunk = self.declare_parameter("chunk_size", DEFAULT_CHUNK_SIZE, ParameterDescriptor(
            description="chunk size [bytes of uncompressed records], > 0", **ro)).value
        flush = self.declare_parameter("flush_interval", 0.5, ParameterDescriptor(
            description="longest time a chunk is kept before it is written [s], > 0",
            **ro)).value
        if chunk <= 0 or not flush > 0:
            raise ValueError(f"chunk_size and flush_interval must be > 0, got {chunk}, {flush}")
        self.path = Path(out or time.strftime("runs/redpar_%Y%m%d_%H%M%S.mcap"))
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.wanted = list(dict.fromkeys("/" + t.lstrip("/") for t in topics or TOPIC_TYPES))
        self.rec = McapRecorder(self.path, chunk_size=chunk, flush_interval_ns=None)
        self.rec.add_metadata("redpar", {"source": "redpar-recorder"})
        self.subs, self.types, self.cids, self.last_seq = {}, {}, {}, {}
        self.skipped, self.remake, self.matched = set(), set(), {}
        self.received = self.dropped = self.flushed_at = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, 10)
        for topic in self.wanted:
            if topic in TOPIC_TYPES:
                self.subscribe(topic, TOPIC_TYPES[topic], EXPECTED_QOS[topic])
        self.create_timer(DISCOVERY_PERIOD, self.discover, clock=steady)
        self.create_timer(flush, self.flush, clock=steady)
        self.create_timer(DIAGNOSTICS_PERIOD, self.publish_diagnostics, clock=steady)
        self.discover()
        self.get_logger().info(f"recording {len(self.wanted)} topics to {self.path}")

    def subscribe(self, topic, type_name, profiles):
        """(Re)create the raw subscription of ``topic`` for the offered ``profiles``."""
        try:
            msg_type = message_class(type_name)
            stamped = has_leading_stamp(type_name)
        except (RecordingError, ImportError, AttributeError, ValueError) as exc:
            self.skipped.add(topic)
            return self.get_logger().error(f"cannot record {topic} ({type_name}): {exc}")
        if topic in self.subs:
            self.destroy_subscription(self.subs.pop(topic))
        events = SubscriptionEventCallbacks(
            message_lost=self.on_lost, incompatible_qos=lambda _s: self.remake.add(topic))
        self.types[topic] = type_name
        self.subs[topic] = self.create_subscription(
            msg_type, topic, self.make_callback(topic, stamped), subscription_qos(profiles),
            raw=True, event_callbacks=events)

    def discover(self):
        """Subscribe to new topics, re-make subscriptions a publisher cannot match."""
        for topic in self.wanted:
            infos = self.get_publishers_info_by_topic(topic)
            matched = self.subs[topic].get_publisher_count() if topic in self.subs else 0
            if matched != self.matched.get(topic, 0):
                self.get_logger().info(f"{topic}: {matched} publisher(s) matched")
                self.matched[topic] = matched
            if topic in self.skipped or not infos or (topic in self.subs
                                                      and topic not in self.remake):
                continue
            type_name = infos[0].topic_type
            if any(i.topic_type != type_name for i in infos):
                self.get_logger().error(f"{topic}: publishers of several types, not recorded",
                                        throttle_duration_sec=10.0)
                continue
            self.remake.discard(topic)
            self.subscribe(topic, type_name, [offered_qos(i) for i in infos])
            self.get_logger().info(f"recording {topic} [{type_name}]")

    def channel(self, topic):
        """Channel of ``topic``, added at its first message with the offered QoS."""
        infos = self.get_publishers_info_by_topic(topic)
        profiles = [offered_qos(i) for i in infos] or EXPECTED_QOS.get(topic)
        self.cids[topic] = cid = self.rec.add_channel(topic, self.types[topic], profiles)
        return cid

    def make_callback(self, topic, stamped):
        def callback(data, info):
            self.received += 1
            log_ns = self.get_clock().now().nanoseconds
            pub_ns = leading_stamp_ns(data) if stamped else None
            seq, last = info.get("publication_sequence_number"), self.last_seq.get(topic)
            single = self.subs[topic].get_publisher_count() == 1
            if single and seq and last and seq > last + 1:
                self.dropped += seq - last - 1  # a gap from the only publisher
            self.last_seq[topic] = seq if single else None
            try:
                cid = self.cids.get(topic)
                cid = self.channel(topic) if cid is None else cid
                self.rec.write(cid, data, log_ns, log_ns if pub_ns is None else pub_ns)
            except RecordingError as exc:
                self.dropped += 1
                self.get_logger().error(f"{topic}: {exc}", throttle_duration_sec=5.0)
        return callback

    def on_lost(self, status):
        self.dropped += status.total_count_change

    def flush(self):
        """Write the chunk in progress (bounds the loss on SIGKILL)."""
        if self.rec.message_count != self.flushed_at:
            self.rec.flush()
            self.flushed_at = self.rec.message_count

    def publish_diagnostics(self):
        written = self.rec.message_count
        status = DiagnosticStatus(
            level=DiagnosticStatus.WARN if self.dropped else DiagnosticStatus.OK,
            name="redpar/recorder", hardware_id="redpar",
            message=f"{written} messages written, {self.dropped} dropped",
            values=[KeyValue(key=k, value=str(v)) for k, v in (
                ("messages written", written), ("messages dropped", self.dropped),
                ("topics", " ".join(sorted(self.cids))), ("file", self.path))])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(msg)

    def drain(self, executor, quiet=0.3, limit=5.0):
        """Take the messages still queued: spin until none came for ``quiet`` s."""
        start = last_change = time.monotonic()
        seen = self.received
        while time.monotonic() - last_change < quiet and time.monotonic() - start < limit:
            executor.spin_once(timeout_sec=0.02)
            if self.received != seen:
                seen, last_change = self.received, time.monotonic()

    def close(self):
        """Finish the file: last chunk, summary, index."""
        self.rec.close()
        self.get_logger().info(
            f"{self.path}: {self.rec.message_count} messages written, {self.dropped} dropped")


def main(args=None):
    """Run the recorder until SIGINT or SIGTERM, then finish the file."""
    stop = []
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda signum, frame: stop.append(signum))
    node = None
    try:
        node = Recorder()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        node.drain(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
