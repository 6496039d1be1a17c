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

"""Record topics off DDS into an MCAP bag as they arrive (the demo's recorder node).

Why raw: the bytes are what the publishers sent (rosbags-serialized by the estimator); they are
decoded with rosbags here (which also checks them), never re-serialized by rclpy, whose
serializer can append bytes rosbags rejects (ros_facts.md).

Log time is the header stamp, so a replay in Foxglove shows each output at the instant it
estimates, however late the estimator computed it. The latched shape outputs (URDF, β, height)
carry no header: each is logged at the stamp of the first joint state its publisher sent after
it, which is the first frame of the window that made it (the estimator sends a window's shape
before its frames), found from DDS's source timestamps, so cross-topic delivery order does not
matter. Anything else without a usable stamp (no header, or wall-clock `/diagnostics`) gets
the latest stamp seen before it. The callbacks only queue what arrives, so taking messages off
DDS is never held up; one writer thread logs them in arrival order.
"""

from __future__ import annotations

from bisect import bisect_left
from collections import Counter
from functools import partial
from pathlib import Path
import queue
import threading
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from egoallo_ros.io import bags
from egoallo_ros.io.ros_convert import stamp_ns
from egoallo_ros.nodes.bag_player import message_class

#: Slack around the bag's span within which a header stamp counts as bag time.
SPAN_SLACK_NS = 10**9


def header_stamp(msg: Any) -> int | None:
    """The stamp a message carries (its header, or its first transform's or marker's)."""
    header = getattr(msg, "header", None)
    if header is not None:
        return stamp_ns(header.stamp)
    for name in ("transforms", "markers"):
        items = getattr(msg, name, None)
        if items:
            return stamp_ns(items[0].header.stamp)
    return None


class Recorder(Node):
    """Subscribe to topics, keep what arrives, and log it into a bag at receive time."""

    def __init__(self, topics: dict[str, tuple[str, bool]], span: tuple[int, int],
                 path: Path | str | None = None, *, shape_topics: frozenset[str] = frozenset(),
                 joint_topic: str = "", **kwargs: Any) -> None:
        """Subscribe reliable to every `topic → (type, latched)`; latched ones transient-local.

        `span`: the input bag's first and last stamps (what counts as bag time). `path`: the
        MCAP bag to write (replaced), or None to only keep the messages. `shape_topics`: the
        headerless latched outputs logged at the next `joint_topic` stamp (module docstring).
        """
        super().__init__("egoallo_demo_recorder", **kwargs)
        self.types = {t: m for t, (m, _) in topics.items()}
        self.latched = {t for t, (_, latched) in topics.items() if latched}
        self._span = (span[0] - SPAN_SLACK_NS, span[1] + SPAN_SLACK_NS)
        self._latest = int(span[0])
        self._shape_topics = shape_topics
        self._joint_topic = joint_topic
        #: Source timestamps and header stamps of the joint states, in publishing order.
        self._joint_sent: list[int] = []
        self._joint_stamps: list[int] = []
        #: Shape messages whose next joint state has not arrived: (source time, topic, raw).
        self._pending: list[tuple[int, str, bytes]] = []
        self._lock = threading.Lock()
        self._records: list[tuple[str, bytes]] = []
        self._counts: Counter[str] = Counter()
        self._writer: bags.BagWriter | None = None
        self._conns: dict[str, Any] = {}
        #: (topic, raw, source time) as received, for the writer thread; None stops it.
        self._inbox: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._log_thread: threading.Thread | None = None
        if path is not None:
            self._writer = bags.BagWriter(path, storage="mcap", overwrite=True).__enter__()
            for topic, msgtype in self.types.items():
                self._conns[topic] = self._writer.add_topic(topic, msgtype,
                                                            latched=topic in self.latched)
            self._log_thread = threading.Thread(target=self._log_inbox, daemon=True)
            self._log_thread.start()
        for topic, (msgtype, latched) in topics.items():
            qos = QoSProfile(depth=10 if latched else 10000,
                             history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                                         else DurabilityPolicy.VOLATILE))
            # rclpy passes (message, message info) to a callback whose signature takes exactly
            # two arguments (a lambda with a default would bind one and get only the message).
            self.create_subscription(message_class(msgtype), topic, partial(self._on, topic),
                                     qos, raw=True)

    def _on(self, topic: str, raw: bytes, info: dict[str, int]) -> None:
        raw = bytes(raw)
        with self._lock:
            self._records.append((topic, raw))
            self._counts[topic] += 1
        if self._log_thread is not None:
            self._inbox.put((topic, raw, int(info["source_timestamp"])))

    def _log_inbox(self) -> None:
        """The writer thread: log each received message, in arrival order, until None."""
        while (item := self._inbox.get()) is not None:
            topic, raw, sent = item
            stamp = header_stamp(bags.deserialize(raw, self.types[topic], topic))
            if topic in self._shape_topics:
                self._pending.append((sent, topic, raw))
            elif (stamp is not None and self._span[0] <= stamp <= self._span[1]
                  and topic != "/diagnostics"):
                self._latest = max(self._latest, stamp)
                self._log(topic, stamp, raw)
            else:
                self._log(topic, self._latest, raw)
            if topic == self._joint_topic and stamp is not None:
                self._joint_sent.append(sent)
                self._joint_stamps.append(stamp)
            self._log_pending()

    def _log(self, topic: str, stamp: int, raw: bytes) -> None:
        if self._writer is not None:
            self._writer.write_raw(self._conns[topic], stamp, raw)

    def _log_pending(self) -> None:
        """Log each pending shape message whose next joint state has arrived, at its stamp."""
        waiting = []
        for sent, topic, raw in self._pending:
            k = bisect_left(self._joint_sent, sent)
            if k < len(self._joint_sent):
                self._log(topic, self._joint_stamps[k], raw)
            else:
                waiting.append((sent, topic, raw))
        self._pending = waiting

    def count(self, topic: str) -> int:
        """Messages received so far on `topic`."""
        with self._lock:
            return self._counts[topic]

    def counts(self) -> dict[str, int]:
        """Messages received per topic."""
        with self._lock:
            return dict(self._counts)

    def messages(self, topic: str) -> list[Any]:
        """The rosbags messages received on `topic`, in arrival order."""
        with self._lock:
            raws = [r for t, r in self._records if t == topic]
        return [bags.deserialize(r, self.types[topic], topic) for r in raws]

    def close(self) -> dict[str, int]:
        """Finish the bag (a shape message no joint state followed: the latest stamp).

        Returns the per-topic counts written (empty without a bag).
        """
        if self._log_thread is None or self._writer is None:
            return {}
        self._inbox.put(None)
        self._log_thread.join()
        self._log_thread = None
        for _, topic, raw in self._pending:
            self._log(topic, self._latest, raw)
        self._pending = []
        writer, self._writer = self._writer, None
        writer.__exit__(None, None, None)
        return dict(writer.counts)
