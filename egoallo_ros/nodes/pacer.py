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

"""Output pacing: the estimator's messages leave in order, its frames never in a clump.

Why: a window emits its frames at once, and a window that ran late is followed at once by the
next, so a consumer would get several frames within a millisecond and then nothing. A teleop
consumer wants them as the head poses came. The pacer publishes on a thread of its own, in
the order the worker produced them, with at least `min_interval_s` between two frames (the
node uses a third of the input period): a backlog after a late window drains at three times
the input rate instead of all at once, and on time frames are delayed by at most that
interval. Other messages (the latched shape, a marker reset) keep their place in the order
and go without delay. Nothing here knows about ROS: an item is a callable that publishes.
"""

from __future__ import annotations

from collections import deque
import threading
import time
from typing import Callable


class OutputPacer:
    """Run publish callables in order on one thread, frames at least `min_interval_s` apart."""

    def __init__(self, min_interval_s: float, on_error: Callable[[Exception], None],
                 name: str = "egoallo_output_pacer") -> None:
        """Start the thread; `on_error` gets whatever a publish callable raises."""
        if not min_interval_s >= 0.0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self.min_interval_s = min_interval_s
        self._on_error = on_error
        self._items: deque[tuple[Callable[[], None], bool]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self._busy = False
        self._frames_waiting = 0
        self._last_frame = -float("inf")
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @property
    def frames_waiting(self) -> int:
        """Frames handed over but not published yet."""
        with self._cond:
            return self._frames_waiting

    def put(self, publish: Callable[[], None], frame: bool) -> None:
        """Queue one publish; `frame` ones are spaced, the others only keep their order."""
        with self._cond:
            if self._closed:
                return
            self._items.append((publish, frame))
            self._frames_waiting += frame
            self._cond.notify()

    def drain(self, timeout_s: float) -> bool:
        """Wait until everything queued so far is published; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._items or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self) -> None:
        """Publish nothing more (what is queued is dropped) and stop the thread."""
        with self._cond:
            self._closed = True
            self._items.clear()
            self._frames_waiting = 0
            self._cond.notify_all()
        if threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                publish, frame = self._items[0]
                if frame:
                    wait = self._last_frame + self.min_interval_s - time.monotonic()
                    if wait > 0:  # re-check after the wait: close() may come meanwhile
                        self._cond.wait(wait)
                        continue
                self._items.popleft()
                self._busy = True
            try:
                publish()
            except Exception as exc:  # noqa: B902 - reported; the next message still goes
                self._on_error(exc)
            with self._cond:
                self._busy = False
                if frame:
                    self._frames_waiting -= 1
                    self._last_frame = time.monotonic()
                self._cond.notify_all()
