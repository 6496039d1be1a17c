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

"""`egoallo bench --soak SECONDS`: the real Aria walk at 1 kHz through the real nodes over DDS.

Why a soak beside the benchmarks: a live bringup fails over minutes, not over one clip (a
backlog that grows, memory that creeps, resets under overload). The real Aria walk's 1 kHz
device poses (the MPS `closed_loop_trajectory.csv`; without it the demo bag's own device poses)
are published in real time, ping-ponged (forward, then backward in time order with the
clock still running forward) so the walk stays continuous for as long as asked, into the pose
node and the estimator with their default parameters (the shipped prior), as `egoallo_bringup`
runs them (`pose_layout="process"`): the pose node in a process of its own
(`nodes.pose_process`), the estimator on a multi-threaded executor in this one. The layout
before it (`"thread"`: the pose node on a single-threaded executor thread of the estimator's
interpreter) is kept to measure the two side by side. The world outside the bringup runs in
another process (`_world`), as it does live: it publishes the bag's `/tf_static` and floor
height latched, then the poses, and receives the outputs like any consumer, so its 1 kHz
publishing and its decoding take no time from the nodes' interpreters. Times are on the one
monotonic clock the processes share.

Reported per interval: output rate, latency (a CPF grid stamp's first device pose published →
its joint state received) p50/p95/max, the estimator's load (the most `frames_behind`, as on
its /diagnostics, the worker's busy share, windows run); RSS every interval; over the run:
RSS start/end/max, the drops and degradations by cause (pose node and estimator counters),
the input lost on the way (poses sent but never received by the pose node, and the gaps both
nodes count from the stamps), and how the frames came: the largest burst (frames received
less than `BURST_GAP_S` apart), the jitter (std of the intervals between received frames),
the estimator's real-time factor (the stream seconds it published / the seconds its worker was
busy) and the foot skate of the received bodies (from the skeleton markers).

`egoallo bench --dds-latency SECONDS` (`run_dds_latency`) soaks each streaming preset of the
estimator (`stream_mode`: the old `windowed` defaults, then `low_latency`), in each asked
layout, one after the other in one run and reports these figures side by side.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

import numpy as np

from egoallo_ros.io import bags
from egoallo_ros.io import ros_convert as rc

#: Frames received closer together than this are one burst (`max_burst_frames`).
BURST_GAP_S = 0.005
#: The presets `run_dds_latency` compares, in order: the old defaults, then low latency.
DDS_LATENCY_MODES = ("windowed", "low_latency")
#: Where the pose node runs (`run_soak`): its own process (the bringup's), or a thread here.
POSE_LAYOUTS = ("process", "thread")
#: Seconds between the samples of the estimator's load (frames behind, busy time, windows).
LOAD_SAMPLE_S = 0.1


def _rss_mb() -> float:
    """Resident set size of this process now (MB), from /proc (0 where there is none)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _cpu_s(tid: int | None = None) -> float:
    """User + system CPU seconds of this process, or of its thread `tid` (0 without /proc)."""
    path = f"/proc/self/task/{tid}/stat" if tid is not None else "/proc/self/stat"
    try:
        with open(path) as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ping_pong_stamps(stamps: np.ndarray, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices into the bag's poses and their new stamps (ns) for `seconds` of walking.

    Forward, then backward, ...: each step keeps the bag's own step length, so the motion and
    the 1 kHz rate stay continuous at the turns.
    """
    steps = np.diff(stamps)
    n = len(stamps)
    order: list[int] = []
    out: list[int] = [int(stamps[0])]
    k, direction = 0, 1
    total = int(seconds * 1e9)
    order.append(0)
    while out[-1] - out[0] < total:
        if not 0 <= k + direction < n:
            direction = -direction
        step = steps[k if direction > 0 else k - 1]
        k += direction
        order.append(k)
        out.append(out[-1] + int(step))
    return np.array(order), np.array(out, dtype=np.int64)


def run_soak(seconds: float, bag: str, device_csv: str | None = None, interval_s: float = 5.0,
             log: Callable[[str], None] = print, estimator_params: dict[str, Any] | None = None,
             warmup_s: float = 0.0, pose_layout: str = "process") -> dict[str, Any]:
    """Soak the nodes for `seconds` of live input; the report (see the module docstring).

    `bag` gives `/tf_static` and the floor height (and the device poses without
    `device_csv`, an MPS trajectory of the same recording). `estimator_params` override the
    estimator's defaults; `pose_layout` is one of `POSE_LAYOUTS`. Frames of poses sent in the
    first `warmup_s` (the first window's one-off start-up) are left out of the overall latency
    and burst figures, not of the intervals. The DDS environment must already be loopback-only
    (the CLI sees to it); the pose node's process inherits it.
    """
    import multiprocessing

    import rclpy
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message

    from egoallo_ros.geometry import pose_to_wxyz_xyz
    from egoallo_ros.nodes.bag_player import message_class
    from egoallo_ros.nodes.common import stop_spinning
    from egoallo_ros.nodes.estimator_node import EstimatorNode
    from egoallo_ros.nodes.pose_node import PoseNode
    from egoallo_ros.nodes.pose_process import node_status, PoseProcess

    if pose_layout not in POSE_LAYOUTS:
        raise ValueError(f"pose_layout must be one of {POSE_LAYOUTS}, got {pose_layout!r}")
    with bags.open_bag(bag) as reader:
        records = [(c.topic, c.msgtype, bytes(raw)) for c, _, raw in bags.iter_messages(
            reader, [bags.DEVICE_POSE, bags.TF_STATIC, bags.FLOOR_HEIGHT])]
    if device_csv is not None:
        from egoallo_ros.io.aria import read_closed_loop_trajectory

        traj = read_closed_loop_trajectory(device_csv)
        pose_stamps = np.asarray(traj.timestamps_ns, dtype=np.int64)
        T_poses = np.asarray(traj.T_world_device, dtype=np.float64)
    else:
        msgs = [deserialize_message(raw, message_class(t)) for topic, t, raw in records
                if topic == bags.DEVICE_POSE]
        pose_stamps = np.array([rc.stamp_ns(m.header.stamp) for m in msgs], dtype=np.int64)
        T_poses = np.array([pose_to_wxyz_xyz(
            (m.pose.position.x, m.pose.position.y, m.pose.position.z),
            (m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z,
             m.pose.orientation.w)) for m in msgs]).reshape(-1, 7)
    if len(pose_stamps) < 2:
        raise ValueError(f"{bag}: fewer than 2 poses on {bags.DEVICE_POSE}")
    order, stamps = _ping_pong_stamps(pose_stamps, seconds)

    context = rclpy.Context()
    rclpy.init(context=context)
    single = SingleThreadedExecutor(context=context)
    multi = MultiThreadedExecutor(num_threads=3, context=context)
    nodes: list[Any] = []
    # The world outside the bringup (the device's publisher, a consumer) is another process,
    # as it is live: its 1 kHz publishing and its decoding do not take this process's GIL.
    pipe, child_end = multiprocessing.get_context("spawn").Pipe()
    world = multiprocessing.get_context("spawn").Process(
        target=_world, args=(child_end,), daemon=True, name="egoallo_soak_world")
    world.start()
    pose_process = PoseProcess(["egoallo_soak"], program="egoallo bench --soak") if (
        pose_layout == "process") else None
    threads: list[threading.Thread] = []
    try:
        if pose_process is None:
            pose = PoseNode(context=context)
            nodes.append(pose)
            single.add_node(pose)
            threads.append(threading.Thread(target=single.spin, daemon=True))
            input_topic = pose.input_topic

            def pose_status() -> dict[str, Any]:
                return {**node_status(pose), "cpu_s": _cpu_s(threads[0].native_id)}
        else:
            pose_status = pose_process.status
        est = EstimatorNode(context=context, parameter_overrides=[
            Parameter(k, value=v) for k, v in (estimator_params or {}).items()])
        nodes.append(est)
        multi.add_node(est)
        threads.append(threading.Thread(target=multi.spin, daemon=True))
        for t in threads:
            t.start()
        # Measure the backend the node settles on, not a first run's background ONNX export.
        est.backend_ready.wait(timeout=900.0)
        if pose_process is not None:
            input_topic = (pose_process.wait_up() or {})["input_topic"]
        pipe.send({"latched": [r for r in records if r[0] != bags.DEVICE_POSE],
                   "T": T_poses[order], "stamps": stamps, "input_topic": input_topic,
                   "prefix": f"/humans/bodies/{est.body_id}"})
        deadline = time.monotonic() + 60.0
        while not pose_status()["cpf_ready"] or est._floor_z is None:
            if time.monotonic() > deadline or not world.is_alive():
                raise TimeoutError("soak: the nodes never got /tf_static and the floor")
            time.sleep(0.05)
        log(f"soak: {seconds:.0f} s of {device_csv or bag} in real time (ping-pong), "
            f"{len(stamps)} poses, the pose node in a {pose_layout}")
        rss = [(0.0, _rss_mb())]
        cpu0 = (_cpu_s(), pose_status()["cpu_s"])
        pipe.send("go")
        start = time.monotonic()
        load: list[tuple[float, int, float, int]] = []
        while not pipe.poll(LOAD_SAMPLE_S):
            now = time.monotonic() - start
            load.append((now, est.frames_behind, est.worker_busy_s, est.counts["windows"]))
            if now >= rss[-1][0] + interval_s:
                rss.append((now, _rss_mb()))
        sent_wall, start, end_input = pipe.recv()
        cpu = {"process": _cpu_s() - cpu0[0], "pose_node": pose_status()["cpu_s"] - cpu0[1]}
        # Drain: the last windows and the idle flush.
        deadline = end_input + 30.0 + est.idle_flush_s
        while time.monotonic() < deadline and (est._queue or est.estimator.pending_frames):
            time.sleep(0.1)
        time.sleep(0.5)
        rss.append((time.monotonic() - start, _rss_mb()))
        pipe.send("collect")
        got, skeletons = pipe.recv()
        ps = pose_status()
        counts = {"pose": {k: ps[k] for k in ("received", "published", "resets")}
                  | ps["drops"] | {k: ps[k] for k in ("input_gaps", "input_missing")},
                  "estimator": dict(est.counts)}
        busy_s, period_s, mode = est.worker_busy_s, 1.0 / est.rate_hz, est.stream_mode
    finally:
        world.join(timeout=10.0)
        if world.is_alive():
            world.terminate()
        if pose_process is not None:
            pose_process.stop()
        stop_spinning((single, multi), threads, reversed(nodes))
        rclpy.shutdown(context=context)
    report = _report(seconds, stamps, sent_wall, start, end_input, got, rss, counts, interval_s,
                     warmup_s, load)
    report["stream_mode"], report["pose_layout"] = mode, pose_layout
    report["lost"] = {
        "sent_not_received_by_pose_node": int(len(stamps) - counts["pose"]["received"]),
        "pose_node_input_missing": counts["pose"]["input_missing"],
        "estimator_input_missing": counts["estimator"]["input_missing"]}
    report["worker_busy_s"] = busy_s
    # What this process (the estimator; with the "thread" layout the pose node too) and the
    # 1 kHz pose node used while the input ran.
    report["cpu_share_of_a_core"] = {k: v / max(report["input_seconds"], 1e-9)
                                     for k, v in cpu.items()}
    # Near 1: the estimator's worker never waited for input, so it was the bottleneck.
    report["worker_busy_share"] = busy_s / max(report["input_seconds"], 1e-9)
    published = counts["estimator"]["frames_published"]
    report["streaming_rtf"] = published * period_s / busy_s if busy_s > 0 else None
    if len(skeletons) > 1 and all(b.shape == (52, 3) for b in skeletons):
        from egoallo_ros.pipeline.metrics import foot_skate

        joints = np.stack(skeletons)
        report["foot_skate"] = foot_skate(joints)
        report["foot_skate_per_frame"] = report["foot_skate"] / (len(joints) - 1)
    else:
        report["foot_skate"] = report["foot_skate_per_frame"] = None
    return {"source": device_csv or bag, **report}


def _world(pipe: Any) -> None:
    """The soak's other process: publish the latched inputs and the poses, collect the frames.

    Protocol (`run_soak`): gets the inputs, waits for "go", publishes the poses in real time,
    sends back (send times, start, end) on the shared monotonic clock, then on "collect" the
    received (stamp, time) pairs and the skeletons (52, 3) in stamp order.
    """
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import Marker, MarkerArray

    from egoallo_ros.geometry.ros_quat import wxyz_xyz_to_pose
    from egoallo_ros.nodes.bag_player import message_class
    from egoallo_ros.nodes.common import (BURST_QOS, LATCHED_QOS, ns_to_stamp, stop_spinning,
                                          TF_STATIC_QOS)

    job = pipe.recv()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("egoallo_soak_world", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    received: list[tuple[int, float]] = []
    bodies: dict[int, np.ndarray] = {}
    lock = threading.Lock()

    def on_joints(msg: JointState) -> None:
        with lock:
            received.append((rc.stamp_ns(msg.header.stamp), time.monotonic()))

    def on_markers(msg: MarkerArray) -> None:
        spheres = [m for m in msg.markers
                   if m.action == Marker.ADD and m.type == Marker.SPHERE_LIST]
        if spheres:
            joints = np.array([[p.x, p.y, p.z] for m in spheres for p in m.points])
            with lock:
                bodies[rc.stamp_ns(spheres[0].header.stamp)] = joints

    try:
        latched = [node.create_publisher(message_class(t), topic, TF_STATIC_QOS
                                         if topic == bags.TF_STATIC else LATCHED_QOS)
                   for topic, t, _ in job["latched"]]
        for pub, (_, _, raw) in zip(latched, job["latched"]):
            pub.publish(raw)
        node.create_subscription(JointState, f"{job['prefix']}/joint_states", on_joints,
                                 BURST_QOS)
        node.create_subscription(MarkerArray, f"{job['prefix']}/markers", on_markers,
                                 BURST_QOS)
        pose_pub = node.create_publisher(PoseStamped, job["input_topic"], QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        stamps, T = job["stamps"], job["T"]
        msg = PoseStamped()
        msg.header.frame_id = bags.WORLD_FRAME
        sent_wall = np.zeros(len(stamps))
        if pipe.recv() != "go":
            return
        start = time.monotonic()
        for i, s in enumerate(stamps.tolist()):
            delay = start + (s - int(stamps[0])) * 1e-9 - time.monotonic()
            if delay > 0.002:
                time.sleep(delay)
            msg.header.stamp = ns_to_stamp(s)
            p, q = msg.pose.position, msg.pose.orientation
            (p.x, p.y, p.z), (q.x, q.y, q.z, q.w) = wxyz_xyz_to_pose(T[i])
            pose_pub.publish(msg)
            sent_wall[i] = time.monotonic()
        pipe.send((sent_wall, start, time.monotonic()))
        if pipe.recv() == "collect":
            with lock:
                pipe.send((list(received), [bodies[s] for s in sorted(bodies)]))
    finally:
        stop_spinning([executor], [spin], [node])
        rclpy.shutdown(context=context)


def _report(seconds: float, stamps: np.ndarray, sent_wall: np.ndarray, start: float,
            end_input: float, got: list[tuple[int, float]], rss: list[tuple[float, float]],
            counts: dict[str, Any], interval_s: float, warmup_s: float = 0.0,
            load: list[tuple[float, int, float, int]] | None = None) -> dict[str, Any]:
    """Rates, latencies, bursts and memory per interval and overall.

    `load`: (t, frames_behind, worker_busy_s, windows) samples of the estimator, every
    `LOAD_SAMPLE_S`: per interval the most frames behind, the worker's busy share, windows.
    """
    samples = np.array(load or [], dtype=np.float64).reshape(-1, 4)
    frame_stamps = np.array([s for s, _ in got], dtype=np.int64)
    recv = np.array([w for _, w in got])
    # A grid stamp can be emitted once the first device pose at or after it was published.
    first = np.clip(np.searchsorted(stamps, frame_stamps, side="left"), 0, len(stamps) - 1)
    latency = recv - sent_wall[first] if len(got) else np.zeros(0)
    steady = sent_wall[first] - start >= warmup_s if len(got) else np.zeros(0, bool)
    order = np.sort(recv[steady])
    gaps = np.diff(order)
    # Bursts: runs of frames received less than BURST_GAP_S apart.
    runs = np.diff(np.flatnonzero(np.r_[True, gaps >= BURST_GAP_S, True]))

    def stats(x: np.ndarray) -> dict[str, float | None]:
        if not len(x):
            return {"p50_s": None, "p95_s": None, "max_s": None}
        return {"p50_s": float(np.percentile(x, 50)), "p95_s": float(np.percentile(x, 95)),
                "max_s": float(np.max(x))}

    intervals: list[dict[str, Any]] = []
    t = 0.0
    while t < end_input - start:
        sel = (recv - start >= t) & (recv - start < t + interval_s)
        here = samples[(samples[:, 0] >= t) & (samples[:, 0] < t + interval_s)]
        busy: dict[str, float] = {}
        if len(here) > 1:
            busy = {"frames_behind_max": int(here[:, 1].max()),
                    "worker_busy_share": float((here[-1, 2] - here[0, 2])
                                               / max(here[-1, 0] - here[0, 0], 1e-9)),
                    "windows": int(here[-1, 3] - here[0, 3])}
        intervals.append({"t_s": t, "output_hz": float(sel.sum()) / interval_s,
                          **stats(latency[sel]), **busy})
        t += interval_s
    rss_mb = [m for _, m in rss]
    input_s = end_input - start
    return {
        "soak_seconds": seconds, "input_seconds": input_s,
        "input_poses": int(len(stamps)), "input_hz": float(len(stamps) / max(input_s, 1e-9)),
        "frames": int(len(got)),
        "output_hz": float(np.sum(recv <= end_input) / max(input_s, 1e-9)) if len(got) else 0.0,
        "latency": stats(latency[steady]), "warmup_s": warmup_s,
        "max_burst_frames": int(runs.max()) if len(order) else 0,
        "output_jitter_ms": float(np.std(gaps) * 1e3) if len(gaps) > 1 else None,
        "intervals": intervals,
        "rss_mb": {"start": rss_mb[0], "end": rss_mb[-1], "max": max(rss_mb),
                   "samples": [(round(t, 1), round(m, 1)) for t, m in rss]},
        "drops": counts,
    }


#: The figures `run_dds_latency` puts side by side (report key → table column).
DDS_LATENCY_COLUMNS = {"latency_p50_s": "p50 s", "latency_p95_s": "p95 s",
                       "latency_max_s": "max s", "max_burst_frames": "burst",
                       "output_jitter_ms": "jitter ms", "streaming_rtf": "RTF",
                       "worker_busy_share": "busy",
                       "output_hz": "out Hz", "foot_skate_per_frame": "skate/frame"}


def run_dds_latency(seconds: float, bag: str, device_csv: str | None = None,
                    modes: tuple[str, ...] = DDS_LATENCY_MODES, warmup_s: float = 2.0,
                    estimator_params: dict[str, Any] | None = None,
                    log: Callable[[str], None] = print,
                    layouts: tuple[str, ...] = POSE_LAYOUTS[:1]) -> dict[str, Any]:
    """Soak each `stream_mode` in each pose layout for `seconds`, one after the other.

    Latency here is what a consumer over DDS sees: a pose sent by the driver → its frame's
    joint state received, through the real pose node and estimator (`run_soak`). A row is
    named by its mode, and with more than one layout `mode/layout`. Each mode's start-up (its
    preset's `first_window` of poses) plus `warmup_s` is left out of the steady figures.
    """
    from egoallo_ros.pipeline.stream import STREAM_PRESETS

    out: dict[str, Any] = {"seconds": seconds, "warmup_s": warmup_s, "modes": {}}
    for mode in modes:
        startup_s = STREAM_PRESETS[mode].startup_frames / float(
            (estimator_params or {}).get("rate_hz", 30.0))
        for layout in layouts:
            row = mode if len(layouts) == 1 else f"{mode}/{layout}"
            out["modes"][row] = _dds_row(run_soak(
                seconds, bag, device_csv, log=log, warmup_s=startup_s + warmup_s,
                pose_layout=layout,
                estimator_params={**(estimator_params or {}), "stream_mode": mode}))
            log(f"dds latency {row}: " + format_dds_latency(out).splitlines()[-1])
    return out


def _dds_row(soak: dict[str, Any]) -> dict[str, Any]:
    """One soak's figures as a `run_dds_latency` row."""
    lat = soak["latency"]
    return {"latency_p50_s": lat["p50_s"], "latency_p95_s": lat["p95_s"],
            "latency_max_s": lat["max_s"],
            **{k: soak[k] for k in ("max_burst_frames", "output_jitter_ms", "streaming_rtf",
                                    "output_hz", "foot_skate", "foot_skate_per_frame",
                                    "frames", "input_hz", "lost", "worker_busy_s",
                                    "worker_busy_share", "pose_layout",
                                    "cpu_share_of_a_core", "warmup_s")},
            "resets": soak["drops"]["estimator"]["resets"],
            "windows_skipped": soak["drops"]["estimator"]["windows_skipped"],
            "rss_mb": soak["rss_mb"]["max"], "soak": soak}


def format_dds_latency(report: dict[str, Any]) -> str:
    """`run_dds_latency`'s figures as a plain-text table, one row per mode."""
    def cell(v: Any) -> str:
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    lines = [f"{'over DDS (' + str(round(report['seconds'])) + ' s)':22s} "
             + " ".join(f"{c:>11s}" for c in DDS_LATENCY_COLUMNS.values())]
    for mode, r in report["modes"].items():
        cells = " ".join(f"{cell(r[k]):>11s}" for k in DDS_LATENCY_COLUMNS)
        lines.append(f"{mode:22s} {cells}")
    return "\n".join(lines)
