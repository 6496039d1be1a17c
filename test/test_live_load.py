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

"""Live load over real DDS: an idle bringup sleeps, an overload burst degrades without a reset.

The idle test runs `egoallo_bringup` as a subprocess (tiny random model, the synthetic body of
`test_nodes`) and reads its CPU time from /proc. The burst test sends the estimator poses far
faster than its windows run, through rclpy on loopback.
"""

from __future__ import annotations

import os
from pathlib import Path
import time
from typing import Any

import pytest

rclpy = pytest.importorskip("rclpy")
pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs not generated: run tools/gen_tf2_msgs.py")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import PoseStamped  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, String  # noqa: E402

from test_nodes import (  # noqa: E402
    BASE_NS,
    body_npz,
    child_pids,
    diag_values,
    Graph,
    graph,
    PERIOD_NS,
    pose_msg,
    running_bringup,
    T_world_device,
    wait_for,
)

from egoallo_ros.nodes.common import (  # noqa: E402
    CPF_STREAM_QOS,
    DEFAULT_QOS,
    LATCHED_QOS,
    stamp_to_ns,
)
from egoallo_ros.nodes.estimator_node import EstimatorNode  # noqa: E402
from egoallo_ros.pipeline.stream import LOW_LATENCY  # noqa: E402

__all__ = ["body_npz", "graph"]  # fixtures shared with test_nodes


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs /proc")
def test_idle_bringup_uses_little_cpu(body_npz: Path) -> None:
    """No busy polling: with no input, the bringup's processes sleep (< 10 % of a core)."""
    # Eager: backend auto's one-time background ONNX export would be counted as busy.
    with running_bringup(body_npz, "egoallo_estimator:backend:=eager") as (proc, _):
        # The pose node's process too (and multiprocessing's resource tracker).
        pids = [proc.pid, *child_pids(proc.pid)]
        assert len(pids) >= 2, pids
        # Start-up work (discovery, a child still importing) ends within seconds, later on a
        # loaded machine: measure after the first quiet second. Busy polling never has one,
        # and is then measured after 20 s all the same.
        cpu0, wall0 = sum(map(_cpu_s, pids)), time.monotonic()
        deadline = wall0 + 20.0
        while True:
            time.sleep(1.0)
            cpu, wall = sum(map(_cpu_s, pids)), time.monotonic()
            quiet = (cpu - cpu0) / (wall - wall0) < 0.10
            cpu0, wall0 = cpu, wall
            if quiet or wall > deadline:
                break
        time.sleep(4.0)
        cpu1, wall1 = sum(map(_cpu_s, pids)), time.monotonic()
        proc.terminate()
        proc.wait(timeout=20)
    share = (cpu1 - cpu0) / (wall1 - wall0)
    assert share < 0.10, f"idle bringup used {share:.1%} of a core"


def test_overload_burst_degrades_without_a_reset(graph: Graph, body_npz: Path) -> None:
    """300 CPF poses at once into slow windows: degraded, counted, never reset.

    Windows merge (several hops each), the queue bound drops and bridges, every kept pose
    gets its frame, and the counters are on /diagnostics.
    """
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            "checkpoint": "random:tiny", "backend": "eager",
            "body_model": str(body_npz), "steps": 20,
            "stream_mode": "windowed", "warm_steps": 20, "max_queue": 120,
            "diagnostics_period_s": 0.2}.items()]))
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    urdfs = graph.collect(String, "/humans/bodies/wearer/urdf", LATCHED_QOS)
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    pub = graph.probe.create_publisher(PoseStamped, "egoallo/cpf_pose", CPF_STREAM_QOS)
    wait_for(lambda: pub.get_subscription_count() >= 1, 10, "the estimator to subscribe")
    stamps = [BASE_NS + round(k * PERIOD_NS) for k in range(300)]
    for s in stamps:
        pub.publish(pose_msg(s, T_world_device((s - BASE_NS) * 1e-9)))
    seen: list[tuple[int, float]] = []

    def drained() -> bool:
        """Everything received, nothing queued or pending, no new frame for 2 s."""
        if est.counts["received"] < len(stamps) or est._queue or est.estimator.pending_frames:
            seen.clear()
            return False
        if not seen or seen[-1][0] != est.counts["frames_published"]:
            seen.append((est.counts["frames_published"], time.monotonic()))
        return time.monotonic() - seen[-1][1] > 2.0

    wait_for(drained, 300, f"the burst to drain ({est.counts})")
    c: dict[str, Any] = dict(est.counts)
    assert c["resets"] == 0 and c["window_errors"] == 0, c
    assert c["windows_skipped"] > 0, c  # one window emitted several hops
    # The queue bound's drops are gaps of our own: crossed, each run of drops once.
    assert (c["gaps_bridged"] >= 1) == (c["dropped_queue_full"] > 0), c
    # Every pose the queue kept has its frame (the first anchors), in stamp order.
    assert c["frames_published"] == len(stamps) - 1 - c["dropped_queue_full"], str(c)
    wait_for(lambda: len(joints) == c["frames_published"], 20, "every joint state")
    js = [stamp_to_ns(m.header.stamp) for m in joints]
    assert js == sorted(set(js)) and set(js) <= set(stamps[1:])
    assert len(urdfs) == 1  # one body, sent once
    wait_for(lambda: any(d.get("windows_skipped") == str(c["windows_skipped"])
                         and d.get("gaps_bridged") == str(c["gaps_bridged"])
                         and d.get("resets") == "0"
                         for d in diag_values(diags, "estimator")), 5,
             "the back-pressure counters on /diagnostics")


def test_low_latency_mode_streams_frame_by_frame_with_latency_on_diagnostics(
        graph: Graph, body_npz: Path) -> None:
    """stream_mode low_latency over DDS: ≤ 2 frames per window, latency and loss on /diagnostics.

    CPF poses at their 30 Hz pace; three of them never sent (as DDS would lose them): the
    estimator counts one gap of three missing poses. The idle flush waits 5 s, not 1 s: a
    loaded CI machine once stalled this process for over a second after the fourth pose, and
    the (correct) idle flush then broke the start-up window this test counts.
    """
    est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
        Parameter(k, value=v) for k, v in {
            "checkpoint": "random:tiny", "backend": "eager",
            "body_model": str(body_npz), "stream_mode":
            "low_latency", "back_pressure": False, "diagnostics_period_s": 0.2,
            "idle_flush_s": 5.0}.items()]))
    assert (est.hop, est.lookahead, est.estimator.config.guidance) == (
        LOW_LATENCY.hop, LOW_LATENCY.lookahead, "live")
    joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
    diags = graph.collect(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
    floor = graph.probe.create_publisher(Float64, "/aria/floor_height", LATCHED_QOS)
    floor.publish(Float64(data=0.0))
    pub = graph.probe.create_publisher(PoseStamped, "egoallo/cpf_pose", CPF_STREAM_QOS)
    wait_for(lambda: pub.get_subscription_count() >= 1, 10, "the estimator to subscribe")
    stamps = [BASE_NS + round(k * PERIOD_NS) for k in range(60)]
    start = time.monotonic()
    for k, s in enumerate(stamps[:40]):
        time.sleep(max(0.0, start + k / 30.0 - time.monotonic()))
        pub.publish(pose_msg(s, T_world_device((s - BASE_NS) * 1e-9)))
    wait_for(lambda: len(joints) >= 39 - est.lookahead - 1, 120, "the frames of 40 poses")
    wait_for(lambda: est.counts["frames_published"] == 39, 30, "the idle flush")
    wait_for(lambda: len(joints) == 39, 10, "every joint state")
    # The start-up window publishes all but the lookahead of its `first_window` frames; every
    # window after it at most hop frames, but the final flush (the lookahead).
    first = list(est.window_first_stamps)
    js = [stamp_to_ns(m.header.stamp) for m in joints]
    assert js == stamps[1:40]
    runs = np.diff([js.index(s) for s in first] + [len(js)])
    assert runs[0] == LOW_LATENCY.startup_frames - est.lookahead, runs
    assert max(runs[1:-1]) <= 2 and runs[-1] <= 2 + est.lookahead, runs
    wait_for(lambda: any(float(d.get("latency_p95_s", 0)) > 0 and d.get("frames_behind") == "0"
                         for d in diag_values(diags, "estimator")), 5,
             "latency percentiles and frames behind on /diagnostics")
    d = [d for d in diag_values(diags, "estimator") if float(d.get("latency_p95_s", 0)) > 0][-1]
    assert 0 < float(d["latency_p50_s"]) <= float(d["latency_p95_s"])
    assert float(d["worker_busy_s"]) > 0
    for s in stamps[43:]:  # 40, 41, 42 lost on the way
        pub.publish(pose_msg(s, T_world_device((s - BASE_NS) * 1e-9)))
    wait_for(lambda: est.counts["input_gaps"] == 1, 10, "the lost poses to be counted")
    assert est.counts["input_missing"] == 3
    wait_for(lambda: any(d.get("input_missing") == "3" for d in diag_values(diags, "estimator")),
             5, "the counted loss on /diagnostics")


def test_soak_reports_rate_latency_memory_and_losses(body_npz: Path) -> None:
    """A short `egoallo bench --soak` (tiny random model): the figures #19 asks for are there.

    The pose node runs in its own process, as the bringup runs it.
    """
    from egoallo_ros.io.demo_data import demo_bag
    from egoallo_ros.soak import run_soak

    report = run_soak(3.0, str(demo_bag()), interval_s=1.0, log=lambda s: None,
                      estimator_params={"checkpoint": "random:tiny", "backend": "eager",
                                        "body_model": str(body_npz), "steps": 2})
    assert report["frames"] > 0 and report["input_hz"] > 20  # the bag's own device poses
    assert report["intervals"] and {"output_hz", "p95_s", "frames_behind_max",
                                    "worker_busy_share"} <= set(report["intervals"][0])
    assert report["pose_layout"] == "process" and report["cpu_share_of_a_core"]["pose_node"] > 0
    assert {"start", "end", "max"} <= set(report["rss_mb"])
    assert report["latency"]["p95_s"] is not None and report["max_burst_frames"] >= 1
    lost = report["lost"]
    assert lost["sent_not_received_by_pose_node"] == (
        report["input_poses"] - report["drops"]["pose"]["received"])
    assert {"pose_node_input_missing", "estimator_input_missing"} <= set(lost)
    assert report["streaming_rtf"] > 0 and report["foot_skate"] is not None
