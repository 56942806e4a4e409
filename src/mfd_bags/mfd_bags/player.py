"""Republish a bag's messages on their topics, with the recorded timing or faster.

The CDR bytes are published as recorded (`Publisher.publish` takes bytes),
each topic with the QoS its original publishers offered.  Timing is relative:
message i goes out (t_i - t_0) / rate seconds after the start; rate <= 0
publishes as fast as possible.
"""

from __future__ import annotations

import threading
import time

from rclpy.duration import Duration
from std_msgs.msg import String

from mfd_bags.storage import Bag, rclpy_profile


class BagPlayer:
    def __init__(self, node, bag: Bag, topics: set[str] | None = None, rate: float = 1.0):
        self.bag = bag
        self.rate = rate
        self.messages = [m for m in bag.messages if topics is None or m.topic in topics]
        names = sorted({m.topic for m in self.messages})
        self.publishers = {t: node.create_publisher(String, t, rclpy_profile(t, bag.qos.get(t, []))) for t in names}

    def wait_for_subscribers(self, count: int, timeout_s: float) -> bool:
        """Until every topic has `count` matched subscribers (messages before that would be lost)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(p.get_subscription_count() >= count for p in self.publishers.values()):
                return True
            time.sleep(0.01)
        return False

    def play(self, stop: threading.Event | None = None, ack_timeout_s: float = 5.0) -> int:
        """Publish the messages; returns how many went out before `stop` was set."""
        stop = stop or threading.Event()
        if not self.messages:
            return 0
        t0_bag = self.messages[0].timestamp_ns
        t0 = time.monotonic()
        sent = 0
        for m in self.messages:
            if self.rate > 0:
                due = t0 + (m.timestamp_ns - t0_bag) / 1e9 / self.rate
                while not stop.is_set() and (left := due - time.monotonic()) > 0:
                    stop.wait(min(left, 0.1))
            if stop.is_set():
                break
            self.publishers[m.topic].publish(m.cdr)
            sent += 1
        # reliable writers still hold unacknowledged samples: give the readers time to take them
        for p in self.publishers.values():
            p.wait_for_all_acked(Duration(seconds=ack_timeout_s))
        return sent
