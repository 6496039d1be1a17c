"""`process-bag`: the streaming estimator over a bag's CPF poses, without DDS, into an MCAP bag.

Why in pipeline: it runs the estimator (`pipeline.stream`); `io.bags` only reads and writes
bags, and `io.ros_convert` builds the messages the estimator node publishes, so a processed bag
and a live run carry the same messages.
"""

from __future__ import annotations

from dataclasses import dataclass
import heapq
from pathlib import Path
import sys
import time
from typing import Any, Iterator

from tqdm import tqdm

from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.bags import (
    BagWriter,
    iter_messages,
    open_bag,
    read_cpf_trajectory,
    STREAM_QOS,
)
from egoallo_ros.io.trajectory import CpfTrajectory
from egoallo_ros.pipeline.stream import (
    FrameEstimate,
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
                    ) -> tuple[list[FrameEstimate], list[WindowRun]]:
    """Stream a CPF trajectory through `StreamingEstimator` exactly as the node would.

    Returns the frames and what each window did. The frames left after the last full hop are
    flushed at the end, as the node does once its input goes idle, so every pose but the first
    (which only anchors the first relative motion) gets an estimate.
    """
    est = StreamingEstimator(denoiser=denoiser, body_model=body_model, config=config)
    est.set_floor_z(traj.floor_z)
    frames: list[FrameEstimate] = []
    windows: list[WindowRun] = []

    def keep(out: list[FrameEstimate]) -> None:
        if out and est.last_window is not None:
            frames.extend(out)
            windows.append(est.last_window)

    for s, T in tqdm(zip(traj.timestamps_ns.tolist(), traj.T_world_cpf), total=len(traj),
                     desc="process-bag", unit="pose", disable=not progress, file=sys.stderr):
        keep(est.feed(s, T))
    keep(est.flush())
    return frames, windows


def process_bag(inp: Path | str, out: Path | str, config: StreamConfig = StreamConfig(),
                denoiser: Any = None, body_model: Any = None,
                names: rc.OutputNames = rc.OutputNames(), progress: bool = True,
                overwrite: bool = False) -> ProcessReport:
    """Run the estimator on a bag's CPF poses without DDS and write inputs + outputs to MCAP.

    Deterministic for a given seed (the sampler's generator is seeded; no wall clock reaches the
    estimates): only ``/diagnostics`` carries measured seconds per window. Outputs are stamped
    with their input pose's stamp and merged with the copied-through inputs in time order.
    """
    inp, out = Path(inp), Path(out)
    t_start = time.perf_counter()
    traj = read_cpf_trajectory(inp)
    if len(traj) < 2:
        raise ValueError(f"{inp}: {len(traj)} CPF pose(s); at least 2 are needed (N + 1 poses "
                         "give N frames)")
    frames, windows = estimate_frames(traj, config, denoiser=denoiser, body_model=body_model,
                                      progress=progress)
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
             ("buffer_fill", run.buffer_fill), ("steps", config.steps), ("seed", config.seed),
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
            in_conns[c.id] = writer.add_topic(
                c.topic, c.msgtype, qos=list(c.ext.offered_qos_profiles) or [STREAM_QOS],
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
