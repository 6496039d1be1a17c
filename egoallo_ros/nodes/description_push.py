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

"""Hand each latched URDF to a robot_state_publisher as its `robot_description` parameter.

Why: Jazzy's robot_state_publisher reads the description only from that parameter (reading it
from a topic came in a later release), and the body's URDF exists only once the first window
has run, and changes when the held shape does. So with `publish_joint_tf: false` the estimator
sets the parameter over the publisher's parameter service each time it latches a URDF (the
publisher re-parses it and republishes its fixed transforms), and the joint transforms come from
robot_state_publisher and `joint_states`.
"""

from __future__ import annotations

import threading
from typing import Any

from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient

#: The parameter robot_state_publisher reads its URDF from.
DESCRIPTION_PARAMETER = "robot_description"


class DescriptionPush:
    """The newest URDF, sent to `target`'s parameter service once it is up.

    A send that gets no answer is retried every `retry_s` (the publisher may start after the
    estimator, or restart); a refused one (the publisher rejects the URDF) is counted and
    logged, not retried. Only the newest URDF is ever sent: an older one waiting is replaced.
    """

    def __init__(self, node: Node, target: str, retry_s: float = 1.0,
                 callback_group: Any = None) -> None:
        """`target`: the robot_state_publisher's node name (relative names use our namespace)."""
        self._node = node
        self.target = target
        self._client = AsyncParameterClient(node, target)
        self._lock = threading.Lock()
        self._pending: str | None = None
        self._in_flight = False
        #: On the estimator's /diagnostics.
        self.counts = {"description_sent": 0, "description_refused": 0,
                       "description_unanswered": 0}
        self._waiting_logged = False
        node.create_timer(retry_s, self._try_send, callback_group=callback_group)

    def offer(self, urdf_text: str) -> None:
        """Send `urdf_text` now if the service is up, else as soon as it is (any thread)."""
        with self._lock:
            self._pending = urdf_text
        self._try_send()

    def _try_send(self) -> None:
        with self._lock:
            if self._pending is None or self._in_flight:
                return
            if not self._client.services_are_ready():
                if not self._waiting_logged:
                    self._waiting_logged = True
                    self._node.get_logger().info(
                        f"waiting for {self.target}'s parameter service to give it the URDF "
                        f"(start robot_state_publisher with that node name)")
                return
            text, self._pending, self._in_flight = self._pending, None, True
        future = self._client.set_parameters([Parameter(DESCRIPTION_PARAMETER, value=text)])
        future.add_done_callback(lambda f: self._done(f, text))

    def _done(self, future: Any, text: str) -> None:
        exc = future.exception()
        results = [] if exc is not None else list(future.result().results)
        refused = [r.reason for r in results if not r.successful]
        with self._lock:
            self._in_flight = False
            if exc is not None or not results:
                self.counts["description_unanswered"] += 1
                if self._pending is None:
                    self._pending = text  # retried by the timer, unless a newer one came
            elif refused:
                self.counts["description_refused"] += 1
            else:
                self.counts["description_sent"] += 1
        if exc is not None or not results:
            self._node.get_logger().warn(
                f"{self.target} did not answer setting {DESCRIPTION_PARAMETER} "
                f"({exc!r}); retrying", throttle_duration_sec=10.0)
        elif refused:
            self._node.get_logger().error(
                f"{self.target} refused the URDF as {DESCRIPTION_PARAMETER}: {refused[0]}")
