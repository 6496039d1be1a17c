# Copyright 2026 egoallo_ros developers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""Bag player node: replays a ROS 2 bag (MCAP or sqlite3) onto DDS, without rosbag2_py.

Why its own player: ros2cli/rosbag2_py are not on PyPI. rosbags reads the bag; the raw CDR bytes
are published as they are on rclpy publishers (`publish(bytes)`), so nothing is re-serialized
(and rclpy's serializer, whose output rosbags can reject, is never involved). Latched topics (a
transient-local offered QoS in the bag) are published transient-local, with a depth that keeps
every latched message of the topic; a start offset still sends them first. Before playing, the
player waits until each played topic has a matched subscriber (up to `wait_timeout_s`), since
volatile messages published before discovery completes are lost.

`/clock` (rosgraph_msgs/Clock) carries each message's bag time just before the message, so nodes
with `use_sim_time:=true` follow the bag.
"""

from __future__ import annotations

from collections import Counter
import importlib
import threading
import time
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from egoallo_ros.io.bags import is_latched, iter_messages, open_bag
from egoallo_ros.nodes.common import declare, ns_to_stamp, reject, stop_spinning


def message_class(msgtype: str) -> type:
    """The rclpy message class of ``pkg/msg/Name``."""
    pkg, kind, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"message type {msgtype} is not importable here: {exc}") from None


class BagPlayer(Node):
    """Publish a bag's messages at bag pace (times `rate`), with `/clock` and latched QoS."""

    def __init__(self, *, node_name: str = "egoallo_bag_player", **kwargs: Any) -> None:
        """Declare and check the parameters, open the bag's index and create the publishers."""
        super().__init__(node_name, **kwargs)
        self.bag: str = declare(self, "bag", "", "Bag folder, .mcap or .db3 file to play.")
        self.rate: float = declare(self, "rate", 1.0, "Playback speed factor.",
                                   float_range=(0.001, 1000.0))
        self.loop: bool = declare(self, "loop", False, "Play again from the start at the end.")
        self.start_offset: float = declare(
            self, "start_offset", 0.0, "Skip this many seconds from the bag start (latched "
            "messages are still sent).", float_range=(0.0, 1e9))
        self.publish_clock: bool = declare(self, "clock", False,
                                           "Publish /clock with the bag time.")
        self.wait_timeout_s: float = declare(
            self, "wait_timeout_s", 10.0, "Wait up to this long for a matched subscriber on "
            "every played topic (0: do not wait); afterwards play anyway, with a warning.",
            float_range=(0.0, 3600.0))
        self.settle_s: float = declare(
            self, "settle_s", 0.3, "Pause after subscribers matched (lets the subscriber side "
            "finish matching too).", float_range=(0.0, 60.0))
        self.queue_depth: int = declare(
            self, "queue_depth", 1000, "Depth of the non-latched publishers (reliable: deep "
            "enough that a burst is not overwritten before it is acknowledged).",
            int_range=(1, 100000))
        topics = self.declare_parameter("topics", Parameter.Type.STRING_ARRAY).value
        self.topics: list[str] | None = list(topics) if topics else None
        if not self.bag:
            reject(self, "bag", self.bag, "must name a bag to play")
        self._stop = threading.Event()
        self.published: Counter[str] = Counter()
        self.loops_done = 0

        with open_bag(self.bag) as reader:
            conns = list(reader.connections)
            self._start_ns = int(reader.start_time)
        available = {c.topic for c in conns}
        if self.topics is not None:
            missing = sorted(set(self.topics) - available)
            if missing:
                reject(self, "topics", self.topics, f"names topics not in the bag: {missing} "
                       f"(has {sorted(available)})")
        self._conns = [c for c in conns if self.topics is None or c.topic in self.topics]
        self._latched = {c.topic for c in self._conns if is_latched(c)}
        self._pubs: dict[str, Any] = {}
        for c in self._conns:
            if c.topic in self._pubs:
                continue
            self._pubs[c.topic] = self.create_publisher(message_class(c.msgtype), c.topic,
                                                        self._qos_for(c))
        self._clock_pub = (self.create_publisher(Clock, "/clock", QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE)) if self.publish_clock else None)
        self.get_logger().info(
            f"playing {self.bag}: {len(self._pubs)} topics ({len(self._latched)} latched), "
            f"rate {self.rate}, start offset {self.start_offset} s"
            f"{', loop' if self.loop else ''}{', /clock' if self.publish_clock else ''}")

    def _qos_for(self, conn: Any) -> QoSProfile:
        profiles = list(getattr(conn.ext, "offered_qos_profiles", []) or [])
        best_effort = bool(profiles) and all(p.reliability.name == "BEST_EFFORT"
                                             for p in profiles)
        reliability = ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE
        if conn.topic in self._latched:
            depth = max(1, sum(c.msgcount for c in self._conns if c.topic == conn.topic))
            return QoSProfile(depth=depth, reliability=reliability,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL,
                              history=HistoryPolicy.KEEP_LAST)
        return QoSProfile(depth=self.queue_depth, reliability=reliability,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

    @property
    def played_topics(self) -> list[str]:
        """Topics this player publishes (after the topic filter)."""
        return sorted(self._pubs)

    def stop(self) -> None:
        """Ask `play` to return (thread-safe)."""
        self._stop.set()

    def wait_for_subscribers(self) -> list[str]:
        """Wait until every played topic has a subscriber; return those still without one."""
        deadline = time.monotonic() + self.wait_timeout_s
        while True:
            missing = [t for t, p in self._pubs.items() if p.get_subscription_count() == 0]
            if not missing or time.monotonic() >= deadline or self._stop.is_set():
                break
            time.sleep(0.02)
        if missing:
            if self.wait_timeout_s > 0:
                self.get_logger().warn(f"no subscriber after {self.wait_timeout_s} s on "
                                       f"{missing}: playing anyway")
        elif self.settle_s > 0:
            time.sleep(self.settle_s)
        return missing

    def play(self) -> int:
        """Play the bag after waiting for subscribers, looping if asked; return the count sent."""
        self.wait_for_subscribers()
        total = 0
        while not self._stop.is_set():
            total += self._play_once()
            self.loops_done += 1
            if not self.loop:
                break
        return total

    def _sleep_until(self, t: float) -> bool:
        """Sleep until monotonic time `t`; False if stopped meanwhile."""
        while True:
            dt = t - time.monotonic()
            if dt <= 0:
                return not self._stop.is_set()
            if self._stop.wait(min(dt, 0.1)):
                return False

    def _publish(self, topic: str, stamp: int, raw: bytes) -> None:
        if self._clock_pub is not None:
            self._clock_pub.publish(Clock(clock=ns_to_stamp(stamp)))
        self._pubs[topic].publish(bytes(raw))
        self.published[topic] += 1

    def _play_once(self) -> int:
        start = self._start_ns + int(round(self.start_offset * 1e9))
        n = 0
        with open_bag(self.bag) as reader:
            conns = [c for c in reader.connections if c.topic in self._pubs]
            if start > self._start_ns and self._latched:
                for conn, stamp, raw in iter_messages(reader, self._latched, stop=start):
                    self._publish(conn.topic, stamp, raw)
                    n += 1
            wall0 = time.monotonic()
            for conn, stamp, raw in iter_messages(reader, [c.topic for c in conns], start=start):
                if not self._sleep_until(wall0 + (stamp - start) * 1e-9 / self.rate):
                    break
                self._publish(conn.topic, stamp, raw)
                n += 1
        return n


def run_player(args: list[str] | None = None,
               overrides: list[Parameter] | None = None) -> int:
    """Play a bag once and return how many messages were published (console script and CLI)."""
    rclpy.init(args=args)
    node = None
    executor = SingleThreadedExecutor()
    spinner = threading.Thread(target=executor.spin, daemon=True)
    n = 0
    try:
        node = BagPlayer(parameter_overrides=overrides or [])
        executor.add_node(node)
        spinner.start()
        n = node.play()
        time.sleep(0.5)  # let reliable deliveries finish before the publishers go
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop_spinning([executor], [spinner], [] if node is None else [node], timeout_s=None)
        rclpy.try_shutdown()
    return n


def main(args: list[str] | None = None) -> None:
    """Run the player (console entry): ``--ros-args -p bag:=BAG [-p rate:=2.0] ...``."""
    run_player(args)


if __name__ == "__main__":
    main()
