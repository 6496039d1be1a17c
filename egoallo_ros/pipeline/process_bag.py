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

"""`process-bag`: the streaming estimator over a bag's CPF poses, without DDS, into an MCAP bag.

Why in pipeline: it runs the estimator (`pipeline.stream`); `io.bags` only reads and writes
bags, and `io.ros_convert` builds the messages the estimator node publishes, so a processed bag
and a live run carry the same messages. With `hand_source` mps or both (and guidance on), the
bag's Aria MPS wrists (`io.bags.MPS_WRIST_PALM`, from aria-to-bag) guide the windows, fed in
time order among the poses as the node receives them.
"""

from __future__ import annotations

from dataclasses import dataclass
import heapq
from pathlib import Path
import sys
import time
from typing import Any, Iterator

import numpy as np
from rosbags.interfaces import ConnectionExtRosbag2
from tqdm import tqdm

from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.aria import WristPalmSamples
from egoallo_ros.io.bags import (
    BagWriter,
    CPF_FRAME,
    DEVICE_FRAME,
    iter_messages,
    MPS_WRIST_PALM,
    open_bag,
    read_cpf_trajectory,
    read_T_device_cpf,
    read_wrist_palm,
    STREAM_QOS,
)
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.pipeline.stream import (
    FrameEstimate,
    HAND_SOURCES,
    StreamConfig,
    StreamingEstimator,
    WindowRun,
)


@dataclass
class ProcessReport:
    """What process-bag wrote."""

    path: Path
    counts: dict[str, int]
    frames: int
    windows: int
    seconds: float


def estimate_frames(traj: CpfTrajectory, config: StreamConfig = StreamConfig(),
                    denoiser: Any = None, body_model: Any = None, progress: bool = False,
                    wrists: tuple[WristPalmSamples, np.ndarray] | None = None,
                    ) -> tuple[list[FrameEstimate], list[WindowRun]]:
    """Stream a CPF trajectory through `StreamingEstimator` exactly as the node would.

    Returns the frames and what each window did. The frames left after the last full hop are
    flushed at the end, as the node does once its input goes idle, so every pose but the first
    (which only anchors the first relative motion) gets an estimate. `wrists`: MPS rows and
    T_device_cpf (7,); each row is pushed before the first pose not earlier than it.
    """
    est = StreamingEstimator(denoiser=denoiser, body_model=body_model, config=config)
    est.set_floor_z(traj.floor_z)
    rows: list[int] = []
    if wrists is not None:
        samples, T_device_cpf = wrists
        est.set_T_device_cpf(T_device_cpf)
        rows = np.argsort(samples.stamps_ns, kind="stable").tolist()[::-1]  # popped oldest first

    def push_wrists(until_ns: int | None) -> None:
        while rows and (until_ns is None or samples.stamps_ns[rows[-1]] <= until_ns):
            i = rows.pop()
            est.push_wrist(int(samples.stamps_ns[i]), samples.confidence[i], samples.wrist[i],
                           samples.palm[i], samples.palm_normal[i])
    frames: list[FrameEstimate] = []
    windows: list[WindowRun] = []

    def keep(out: list[FrameEstimate]) -> None:
        if out and est.last_window is not None:
            frames.extend(out)
            windows.append(est.last_window)

    for s, T in tqdm(zip(traj.timestamps_ns.tolist(), traj.T_world_cpf), total=len(traj),
                     desc="process-bag", unit="pose", disable=not progress, file=sys.stderr):
        push_wrists(s)
        keep(est.feed(s, T))
    push_wrists(None)
    keep(est.flush())
    return frames, windows


def process_bag(inp: Path | str, out: Path | str, config: StreamConfig = StreamConfig(),
                denoiser: Any = None, body_model: Any = None,
                names: rc.OutputNames = rc.OutputNames(), progress: bool = True,
                overwrite: bool = False, hand_source: str = "images") -> ProcessReport:
    """Run the estimator on a bag's CPF poses without DDS and write inputs + outputs to MCAP.

    Deterministic for a given seed (the sampler's generator is seeded; no wall clock reaches the
    estimates): only ``/diagnostics`` carries measured seconds per window. Outputs are stamped
    with their input pose's stamp and merged with the copied-through inputs in time order.
    `hand_source` (`HAND_SOURCES`): mps or both read the bag's MPS wrists when it has them (a
    bag carries no image detections, so images alone means no hand observations).
    """
    inp, out = Path(inp), Path(out)
    if hand_source not in HAND_SOURCES:
        raise ValueError(f"hand source must be one of {HAND_SOURCES}, got {hand_source!r}")
    if hand_source != "images" and config.guidance == "off":
        raise ValueError(f"hand source {hand_source} acts through the guidance: use guidance "
                         "post or inner")
    t_start = time.perf_counter()
    traj = read_cpf_trajectory(inp)
    if len(traj) < 2:
        raise ValueError(f"{inp}: {len(traj)} CPF pose(s); at least 2 are needed (N + 1 poses "
                         "give N frames)")
    wrists = None
    samples = read_wrist_palm(inp) if hand_source != "images" else None
    if samples is not None:
        T_device_cpf = read_T_device_cpf(inp)
        if T_device_cpf is None:
            raise ValueError(f"{inp}: {MPS_WRIST_PALM} needs the {DEVICE_FRAME} -> {CPF_FRAME} "
                             "transform on /tf_static (the wrists are device-frame)")
        wrists = (samples, T_device_cpf)
    frames, windows = estimate_frames(traj, config, denoiser=denoiser, body_model=body_model,
                                      progress=progress, wrists=wrists)
    outputs: list[tuple[int, int, str, Any]] = []
    latch = rc.ShapeLatch()
    offsets = None
    for k, fr in enumerate(frames):
        shape = latch(fr.betas)
        if shape:  # the joint transforms follow the URDF in effect, as the node's do
            offsets = rc.shape_offsets(fr)
        for j, (topic, msg) in enumerate(rc.frame_messages(fr, names, shape, offsets)):
            outputs.append((int(fr.timestamp_ns), k * 100 + j, topic, msg))
    for w, run in enumerate(windows):
        outputs.append((run.stamp_ns, 10**9 + w, names.topic("diagnostics"), rc.diagnostics(
            run.stamp_ns, "egoallo_estimator: windows", names.body_id, 0, "ok",
            [("window_index", w + 1), ("seconds_per_window", run.wall_s),
             ("buffer_fill", run.buffer_fill), ("wrist_frames", run.wrist_frames),
             ("steps", config.steps), ("seed", config.seed),
             ("source", "process-bag")])))
    outputs.sort(key=lambda e: (e[0], e[1]))
    latched_out = names.latched()
    topic_types = names.topics()
    with open_bag(inp) as reader, BagWriter(out, storage="mcap", overwrite=overwrite) as writer:
        in_conns = {}
        for c in reader.connections:
            if c.topic in topic_types and topic_types[c.topic] != c.msgtype:
                raise ValueError(f"{inp}: input topic {c.topic} is {c.msgtype}, but the "
                                 f"estimator writes {topic_types[c.topic]} there")
            # A ROS 2 bag's connections all carry the rosbag2 extension, with the QoS offered.
            offered = (list(c.ext.offered_qos_profiles)
                       if isinstance(c.ext, ConnectionExtRosbag2) else [])
            in_conns[c.id] = writer.add_topic(
                c.topic, c.msgtype, qos=offered or [STREAM_QOS],
                msgdef=c.msgdef.data or None, digest=c.digest or None)
        for topic, msgtype in topic_types.items():
            writer.add_topic(topic, msgtype, latched=topic in latched_out)

        def inputs() -> Iterator[tuple[int, int, int, Any]]:
            for n, (conn, stamp, raw) in enumerate(iter_messages(reader)):
                yield stamp, 0, n, (conn, raw)

        def outs() -> Iterator[tuple[int, int, int, Any]]:
            for stamp, order, topic, msg in outputs:
                yield stamp, 1, order, (topic, msg)

        for stamp, kind, _, item in heapq.merge(inputs(), outs(), key=lambda e: e[:3]):
            if kind == 0:
                conn, raw = item
                writer.write_raw(in_conns[conn.id], stamp, raw)
            else:
                topic, msg = item
                writer.write(topic, stamp, msg, latched=topic in latched_out)
        counts = dict(writer.counts)
    return ProcessReport(out, counts, len(frames), len(windows), time.perf_counter() - t_start)
