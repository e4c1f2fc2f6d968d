"""
ROS side of ``redpar-replay``: publish a recording's serialized messages on time.

:mod:`redpar_ros.replay` reads the file and makes the schedule (core, no ROS);
this module only creates one raw publisher per topic with the recorded QoS
(:func:`redpar_ros.replay.playback_qos`) and publishes each event's bytes when
it is due.
"""

from __future__ import annotations

import signal
import time

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from redpar_ros.nodes.common import teardown
from redpar_ros.nodes.recorder import message_class
from redpar_ros.recording import TOPIC_CLOCK
from redpar_ros.replay import playback_qos
from rosgraph_msgs.msg import Clock

CLOCK_QOS = QoSProfile(depth=100)  # reliable: matches reliable and best-effort subscribers


def qos_from(spec: dict) -> QoSProfile:
    """Build the rclpy profile from :func:`redpar_ros.replay.playback_qos`'s dict."""
    qos = QoSProfile(
        depth=spec['depth'],
        reliability=(ReliabilityPolicy.RELIABLE if spec['reliability'] == 'reliable'
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec['durability'] == 'transient_local'
                    else DurabilityPolicy.VOLATILE))
    if spec['lifespan_ns']:
        qos.lifespan = Duration(nanoseconds=spec['lifespan_ns'])
    if spec['deadline_ns']:
        qos.deadline = Duration(nanoseconds=spec['deadline_ns'])
    return qos


class Player(Node):
    """One raw publisher per recorded topic (and /clock)."""

    def __init__(self, channels, clock):
        super().__init__('redpar_replay')
        self.pubs = {ch.topic: self.create_publisher(message_class(ch.type_name), ch.topic,
                                                     qos_from(playback_qos(ch.qos)))
                     for ch in channels}
        if clock and TOPIC_CLOCK not in self.pubs:
            self.pubs[TOPIC_CLOCK] = self.create_publisher(Clock, TOPIC_CLOCK, CLOCK_QOS)

    def wait_for_subscribers(self, timeout):
        """Wait until every publisher has a subscriber (True) or ``timeout`` s passed."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in self.pubs.values()):
                return True
            time.sleep(0.05)
        return False

    def play(self, events):
        """Publish ``(offset [s], topic, bytes)`` events at start + offset."""
        start = time.monotonic()
        count = 0
        for offset, topic, data in events:
            delay = start + offset - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self.pubs[topic].publish(data)
            count += 1
        return count

    def wait_acked(self, timeout=2.0):
        """Give reliable subscribers time to receive the last messages."""
        for pub in self.pubs.values():
            pub.wait_for_all_acked(Duration(seconds=timeout))


def play(channels, events, *, loop=False, delay=0.0, wait_for_subscribers=None, clock=False,
         args=None):
    """
    Publish the recording; ``events()`` makes a fresh schedule for each pass.

    SIGINT and SIGTERM stop it between two messages (also during a wait).
    """
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    previous = {sig: signal.signal(sig, interrupt) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        node = Player(channels, clock)
        if wait_for_subscribers is not None and not node.wait_for_subscribers(
                wait_for_subscribers):
            node.get_logger().warning('not every topic has a subscriber; playing anyway')
        time.sleep(max(0.0, delay))
        while True:
            count = node.play(events())
            node.get_logger().info(f'published {count} messages')
            if not loop:
                break
        node.wait_acked()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        teardown(None, [] if node is None else [node])  # played or stopped: all sent
    return 0
