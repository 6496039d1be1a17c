"""Per-frame latency of the hand pipeline on this CPU: rectify, MediaPipe detect, hand fit.

Uses the real Aria VRS frames (shared data): each frame is rectified to the reference pinhole,
detected with MediaPipe (static-image mode: palm detection every frame, the CLI's setting; and
tracking mode, the image node's) and the detected hands are fitted. Reports the median and the
best over `--repeats` passes over the frames, and the fit alone for batches of synthetic hands.

    .venv/bin/python bench/bench_hands.py
    .venv/bin/python bench/bench_hands.py --repeats 3 --json out/bench_hands.json
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from egoallo_ros.hands.fitting import FitConfig, HandFitter, HandSkeleton  # noqa: E402
from egoallo_ros.io.camera import AriaRgbRig  # noqa: E402

DEFAULT_VRS = Path(__file__).resolve().parents[2] / "shared/data/aria/aea/recording.vrs"


def _ms(samples: list[float]) -> dict[str, float]:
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
    out.update({k: _ms(v) for k, v in times.items() if v})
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
        from egoallo_ros.geometry import so3_exp

        kp = sk.keypoints(T, so3_exp(sk.from_anatomical(0.8 * comps)))
        samples = []
        for _ in range(repeats):
            t = time.perf_counter()
            fitter.fit(kp, kp[..., :2] / kp[..., 2:])
            samples.append(time.perf_counter() - t)
        res = _ms(samples)
        res["per_hand_ms"] = res["median_ms"] / B
        out[f"fit_B{B}"] = res
    return out


def main(argv: list[str] | None = None) -> int:
    """Run and print the table; optionally write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vrs", type=Path, default=DEFAULT_VRS)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 2, 8])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = bench_fit(args.batches, args.repeats)
    if args.vrs.is_file():
        try:
            rows.update(bench_frames(args.vrs, args.repeats))
        except ImportError as exc:
            print(f"skipping detection: {exc}")
    else:
        print(f"skipping detection: no {args.vrs}")
    print(f"{'stage':28s} {'median ms':>10s} {'best ms':>9s} {'n':>4s}")
    for k, v in rows.items():
        extra = f"  ({v['per_hand_ms']:.1f} ms/hand)" if "per_hand_ms" in v else ""
        print(f"{k:28s} {v['median_ms']:10.1f} {v['best_ms']:9.1f} {v['n']:4d}{extra}")
    meta = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "load_avg_1m": os.getloadavg()[0]}
    print(f"cpu cores {meta['cores']}, torch threads {meta['torch_threads']}, "
          f"1-min load {meta['load_avg_1m']:.1f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
