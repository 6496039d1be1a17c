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

"""Per-frame latency of the hand pipeline: rectify, MediaPipe detect, hand fit.

`bench_frames` runs on real Aria VRS frames: each frame is rectified to the reference pinhole,
detected with MediaPipe (static-image mode: palm detection every frame, the CLI's setting; and
tracking mode, the image node's) and the detected hands are fitted. `bench_fit` times the fit
alone on batches of synthetic hands. Medians and bests over `repeats` passes.
"""

from __future__ import annotations

from pathlib import Path
import statistics
import time

import torch

from egoallo_ros.geometry import so3_exp
from egoallo_ros.hands.fitting import FitConfig, HandFitter, HandSkeleton
from egoallo_ros.io.camera import AriaRgbRig


def ms_stats(samples: list[float]) -> dict[str, float]:
    """Median and best milliseconds of `samples` (seconds), and their count."""
    return {"median_ms": 1e3 * statistics.median(samples), "best_ms": 1e3 * min(samples),
            "n": len(samples)}


def bench_frames(vrs: Path, repeats: int) -> dict[str, dict[str, float]]:
    """Rectify / detect (static and tracking) / fit, per frame, on the VRS frames."""
    from projectaria_tools.core import data_provider

    from egoallo_ros.hands.detector import HandPipeline, MediaPipeHandDetector

    rig = AriaRgbRig.from_vrs(vrs)
    t = time.perf_counter()
    rect = rig.rectifier()
    table_s = time.perf_counter() - t
    provider = data_provider.create_vrs_data_provider(str(vrs))
    sid = provider.get_stream_id_from_label("camera-rgb")
    raw = [provider.get_image_data_by_index(sid, i)[0].to_numpy_array()
           for i in range(provider.get_num_data(sid))]
    out: dict[str, dict[str, float]] = {"rectify_table": {"median_ms": 1e3 * table_s,
                                                          "best_ms": 1e3 * table_s, "n": 1}}
    times: dict[str, list[float]] = {"rectify": [], "detect_static": [], "detect_tracking": [],
                                     "fit_per_frame_with_hands": []}
    frames = []
    for im in raw:
        t = time.perf_counter()
        frames.append(rect(im))
        times["rectify"].append(time.perf_counter() - t)
    static = HandPipeline(MediaPipeHandDetector(static_image_mode=True))
    tracking = MediaPipeHandDetector(static_image_mode=False)
    static.detector.detect(frames[0], rig.pinhole)  # warm-up (graph start)
    tracking.detect(frames[0], rig.pinhole)
    for _ in range(repeats):
        for im in frames:
            t = time.perf_counter()
            hands = static.detector.detect(im, rig.pinhole)
            times["detect_static"].append(time.perf_counter() - t)
            if hands:
                t = time.perf_counter()
                static.fit(hands, rig.pinhole)
                times["fit_per_frame_with_hands"].append(time.perf_counter() - t)
        for im in frames:
            t = time.perf_counter()
            tracking.detect(im, rig.pinhole)
            times["detect_tracking"].append(time.perf_counter() - t)
    static.detector.close()
    tracking.close()
    out.update({k: ms_stats(v) for k, v in times.items() if v})
    return out


def bench_fit(batches: list[int], repeats: int) -> dict[str, dict[str, float]]:
    """The LM fit alone (2 stages, default iterations) on B synthetic hands."""
    sk = HandSkeleton.from_body("right")
    fitter = HandFitter(sk, FitConfig())
    gen = torch.Generator().manual_seed(0)
    out = {}
    for B in batches:
        comps = sk.lower + (sk.upper - sk.lower) * torch.rand(B, 15, 3, generator=gen,
                                                              dtype=torch.float64)
        q = torch.nn.functional.normalize(torch.randn(B, 4, generator=gen,
                                                      dtype=torch.float64), dim=-1)
        T = torch.cat((q, torch.tensor([[0.0, 0.1, 0.4]], dtype=torch.float64).expand(B, 3)),
                      -1)
        kp = sk.keypoints(T, so3_exp(sk.from_anatomical(0.8 * comps)))
        samples = []
        for _ in range(repeats):
            t = time.perf_counter()
            fitter.fit(kp, kp[..., :2] / kp[..., 2:])
            samples.append(time.perf_counter() - t)
        res = ms_stats(samples)
        res["per_hand_ms"] = res["median_ms"] / B
        out[f"fit_B{B}"] = res
    return out
