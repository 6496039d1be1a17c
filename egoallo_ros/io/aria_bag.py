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

"""Aria MPS/VRS → ROS 2 bag: device poses, CPF, floor, points, calibration and rectified RGB.

Why a module of its own: conversion needs projectaria-tools, the floor fit and the camera model
(`io.camera`), none of which reading or writing a bag (`io.bags`) does. RGB frames are
rectified with `io.camera.Rectifier` (one ``cv2.remap`` table, built once), the same resampler
the hand pipeline uses.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
import json
from pathlib import Path
import sys
from typing import Any, Callable, Literal

import numpy as np
from tqdm import tqdm

from egoallo_ros.geometry import numpy_se3 as np_se3
from egoallo_ros.io import aria
from egoallo_ros.io import ros_convert as rc
from egoallo_ros.io.bags import (
    BagWriter,
    CALIBRATION,
    CPF_FRAME,
    CPF_POSE,
    DEVICE_FRAME,
    DEVICE_POSE,
    FLOOR_HEIGHT,
    MPS_WRIST_PALM,
    POINTS,
    RGB_FRAME,
    RGB_IMAGE,
    RGB_INFO,
    TF,
    TF_STATIC,
    WORLD_FRAME,
)
from egoallo_ros.io.camera import AriaFisheyeCamera, PinholeCamera, Rectifier, RGB_LABEL
from egoallo_ros.io.floor import (
    filter_points_from_confidence,
    find_points_file,
    fit_floor,
    read_points,
)


def find_trajectory_csv(mps: Path | str) -> Path:
    """``closed_loop_trajectory.csv`` in an MPS folder, its ``trajectory/``/``slam/``, or below."""
    mps = Path(mps)
    if mps.is_file():
        return mps
    name = "closed_loop_trajectory.csv"
    for cand in (mps / name, mps / "trajectory" / name, mps / "slam" / name):
        if cand.is_file():
            return cand
    found = sorted(mps.rglob("closed_loop_trajectory.csv")) if mps.is_dir() else []
    if len(found) != 1:
        raise FileNotFoundError(f"expected one closed_loop_trajectory.csv under {mps}, "
                                f"found {len(found)}")
    return found[0]


@dataclass
class AriaBagReport:
    """What aria-to-bag wrote (for the CLI and tests)."""

    path: Path
    counts: dict[str, int] = field(default_factory=dict)
    floor_z: float = 0.0
    image_offset_ns: int | None = None
    start_ns: int = 0
    end_ns: int = 0


def _rgb_frames(vrs: Path, rectifier: Rectifier, quality: int) -> list[tuple[int, bytes]]:
    """The VRS's RGB frames rectified to the pinhole, as JPEG, at their VRS capture stamps."""
    import cv2
    from projectaria_tools.core import data_provider

    provider = data_provider.create_vrs_data_provider(str(vrs))
    if provider is None:
        raise ValueError(f"{vrs}: cannot open as an Aria VRS recording")
    sid = provider.get_stream_id_from_label(RGB_LABEL)
    frames = []
    for i in range(provider.get_num_data(sid)):
        image, record = provider.get_image_data_by_index(sid, i)
        rect = rectifier(image.to_numpy_array())
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rect, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError(f"{vrs}: JPEG encoding of RGB frame {i} failed")
        frames.append((int(record.capture_timestamp_ns), jpeg.tobytes()))
    return frames


def _device_tf(stamp: int, T_world_device: np.ndarray) -> Any:
    """The /tf message of one device pose."""
    return rc.tf_message([rc.transform_stamped(stamp, WORLD_FRAME, DEVICE_FRAME, T_world_device)])


def aria_to_bag(mps: Path | str, out: Path | str, vrs: Path | str | None = None,
                storage: str | None = None, rate: Literal["30", "full"] = "30",
                max_seconds: float | None = None, jpeg_quality: int = 80,
                progress: bool = True, overwrite: bool = False,
                floor_seed: int = 0) -> AriaBagReport:
    """Write an Aria MPS trajectory (+ VRS calibration and RGB frames) as a ROS 2 bag.

    Device time is kept as the stamp of every message. ``rate="30"`` subsamples the ~1 kHz
    closed-loop poses like the reference (every ``int(fps // 30)``-th pose); ``"full"`` keeps
    all. ``max_seconds`` crops from the first pose. Latched topics (``/tf_static``, floor height,
    points, calibration) are written once at the first stamp.

    The VRS (factory calibration) gives ``T_device_cpf``, ``T_device_camera`` and the RGB camera.
    Its frames may come from another recording (as in the Aria sample): their device stamps are
    then shifted by one constant so the first frame lands on the first pose, their spacing is
    kept, frames past the last pose are dropped, and the shift is recorded in
    ``/aria/calibration`` (``rgb_time_mapping``). Without a VRS only the device poses, floor,
    points and ``/tf`` are written (no CPF is known).
    """
    csv = find_trajectory_csv(mps)
    traj = aria.read_closed_loop_trajectory(csv)
    t_first = int(traj.timestamps_ns[0])
    if max_seconds is not None:
        if max_seconds <= 0:
            raise ValueError(f"max_seconds must be positive, got {max_seconds}")
        keep = traj.timestamps_ns <= t_first + int(round(max_seconds * 1e9))
        traj = aria.DeviceTrajectory(traj.timestamps_ns[keep], traj.T_world_device[keep])
    if len(traj) < 2:
        raise ValueError(f"{csv}: fewer than 2 poses in the first {max_seconds} s")
    if rate == "30":
        traj = aria.subsample_stride(traj, 30.0)
    elif rate != "full":
        raise ValueError(f"rate must be '30' or 'full', got {rate!r}")
    t0, t_end = int(traj.timestamps_ns[0]), int(traj.timestamps_ns[-1])

    points = read_points(find_points_file(csv.parent))
    fit = fit_floor(points, seed=floor_seed)
    shown = filter_points_from_confidence(points, *fit.thresholds)

    calib_info: dict[str, Any] = {
        "source_mps_trajectory": str(csv.name),
        "floor": {"floor_z": fit.floor_z, "thresholds": list(fit.thresholds),
                  "num_points": fit.num_points, "noise_retries": fit.noise_retries,
                  "fallback_to_less_filtered": fit.fallback, "seed": floor_seed},
        "frames": {"world": WORLD_FRAME, "device": DEVICE_FRAME, "cpf": CPF_FRAME,
                   "rgb": RGB_FRAME},
        "pose_rate": rate,
    }
    T_device_cpf = T_device_cam = None
    pinhole = PinholeCamera.linear()  # the reference's rectified RGB camera
    images: list[tuple[int, bytes]] = []
    report = AriaBagReport(Path(out), floor_z=fit.floor_z, start_ns=t0, end_ns=t_end)
    if vrs is not None:
        from projectaria_tools.core import calibration as pa_calib

        device_calib = aria.load_device_calibration(vrs)
        T_device_cpf = aria.T_device_cpf_from_calibration(device_calib)
        T_device_cam = aria.T_device_camera_from_calibration(device_calib, RGB_LABEL)
        fisheye = AriaFisheyeCamera.from_calibration(aria.camera_calibration(device_calib,
                                                                             RGB_LABEL))
        raw_frames = _rgb_frames(Path(vrs), Rectifier(fisheye, pinhole), jpeg_quality)
        offset = t0 - raw_frames[0][0] if raw_frames else 0
        images = [(s + offset, jpeg) for s, jpeg in raw_frames if s + offset <= t_end]
        report.image_offset_ns = offset
        calib_info.update({
            "source_vrs": Path(vrs).name,
            "device_calibration": json.loads(pa_calib.device_calibration_to_json_string(
                device_calib)),
            "T_device_cpf_wxyz_xyz": T_device_cpf.tolist(),
            "T_device_camera_rgb_wxyz_xyz": T_device_cam.tolist(),
            "rgb_source_model": str(fisheye.calib.get_model_name()),
            "rgb_rectified": {"model": "pinhole", "width": pinhole.width,
                              "height": pinhole.height, "fx": float(pinhole.K[0, 0]),
                              "fy": float(pinhole.K[1, 1]), "cx": float(pinhole.K[0, 2]),
                              "cy": float(pinhole.K[1, 2])},
            "rgb_time_mapping": {
                "offset_ns": int(offset), "frames_in_vrs": len(raw_frames),
                "frames_written": len(images),
                "note": ("RGB frames are from the VRS recording, which may differ from the MPS "
                         "recording: bag stamp = VRS capture stamp + offset_ns, placing the "
                         "first frame on the first pose; frame spacing kept; frames after the "
                         "last pose dropped. Image content need not match the trajectory.")},
        })
    else:
        print(f"aria-to-bag: no --vrs: no {CPF_POSE}, CPF transform or RGB images written",
              file=sys.stderr)

    # Latched first, then the streams in time order.
    events: list[tuple[int, int, str, Callable[[], Any], bool]] = []
    seq = 0

    def add(stamp: int, topic: str, make: Callable[[], Any], latched: bool = False) -> None:
        nonlocal seq
        events.append((stamp, seq, topic, make, latched))
        seq += 1

    statics = []
    if T_device_cpf is not None and T_device_cam is not None:  # both from the VRS
        statics.append(rc.transform_stamped(t0, DEVICE_FRAME, CPF_FRAME, T_device_cpf))
        statics.append(rc.transform_stamped(t0, DEVICE_FRAME, RGB_FRAME, T_device_cam))
        add(t0, TF_STATIC, lambda: rc.tf_message(statics), True)
    add(t0, FLOOR_HEIGHT, lambda: rc.float64(fit.floor_z), True)
    add(t0, CALIBRATION, lambda: rc.json_string(calib_info), True)
    add(t0, POINTS, lambda: rc.point_cloud2(t0, WORLD_FRAME, shown.positions), True)
    T_cpf = (np_se3.se3_compose(traj.T_world_device, T_device_cpf[None])
             if T_device_cpf is not None else None)
    stream: list[tuple[int, int, str, Callable[[], Any]]] = []
    for i, s in enumerate(traj.timestamps_ns.tolist()):
        T_dev = traj.T_world_device[i]
        stream.append((s, 0, DEVICE_POSE, partial(rc.pose_stamped, s, WORLD_FRAME, T_dev)))
        stream.append((s, 1, TF, partial(_device_tf, s, T_dev)))
        if T_cpf is not None:
            stream.append((s, 2, CPF_POSE, partial(rc.pose_stamped, s, WORLD_FRAME, T_cpf[i])))
    (fx, _, cx), (_, fy, cy) = pinhole.K[:2].tolist()
    for s, jpeg in images:
        stream.append((s, 3, RGB_IMAGE, partial(rc.compressed_image, s, RGB_FRAME, jpeg)))
        stream.append((s, 4, RGB_INFO, partial(rc.camera_info, s, RGB_FRAME, pinhole.width,
                                               pinhole.height, fx, fy, cx, cy)))
    hands = _wrist_palm_rows(csv, t0, t_end)
    if hands is not None:
        for i, s in enumerate(hands.stamps_ns.tolist()):
            stream.append((s, 5, MPS_WRIST_PALM, partial(
                rc.wrist_palm_array, s, hands.confidence[i], hands.wrist[i], hands.palm[i],
                hands.palm_normal[i])))
    stream.sort(key=lambda e: (e[0], e[1]))
    for s, _, topic, make in stream:
        add(s, topic, make)

    with BagWriter(out, storage=storage, overwrite=overwrite) as writer:
        for topic, msgtype, latched in _aria_topic_table(T_device_cpf is not None, bool(images),
                                                         hands is not None):
            writer.add_topic(topic, msgtype, latched=latched)
        for stamp, _, topic, make, latched in tqdm(events, desc="aria-to-bag", unit="msg",
                                                   disable=not progress, file=sys.stderr):
            writer.write(topic, stamp, make(), latched=latched)
        report.counts = dict(writer.counts)
    return report


def _wrist_palm_rows(csv: Path, t0: int, t_end: int) -> aria.WristPalmSamples | None:
    """
    The MPS hand tracking rows within the bag's time span, or None without hand tracking.

    Looks for ``hand_tracking/wrist_and_palm_poses_v2.csv`` (with palm normals), else v1, in
    the MPS folder that holds the trajectory CSV (beside its ``trajectory/`` or in it).
    """
    for folder in (csv.parent.parent / "hand_tracking", csv.parent / "hand_tracking"):
        for name in ("wrist_and_palm_poses_v2.csv", "wrist_and_palm_poses.csv"):
            if (folder / name).is_file():
                rows = aria.read_wrist_and_palm_poses(folder / name)
                keep = (rows.stamps_ns >= t0) & (rows.stamps_ns <= t_end)
                return aria.WristPalmSamples(rows.stamps_ns[keep], rows.confidence[keep],
                                             rows.wrist[keep], rows.palm[keep],
                                             rows.palm_normal[keep])
    return None


def _aria_topic_table(with_cpf: bool, with_images: bool,
                      with_hands: bool = False) -> list[tuple[str, str, bool]]:
    """(topic, type, latched) of an Aria bag, in registration order."""
    table = [(DEVICE_POSE, rc.POSE_STAMPED, False), (TF, rc.TF_MESSAGE, False),
             (FLOOR_HEIGHT, rc.FLOAT64, True), (POINTS, rc.POINT_CLOUD2, True),
             (CALIBRATION, rc.STRING, True)]
    if with_cpf:
        table += [(CPF_POSE, rc.POSE_STAMPED, False), (TF_STATIC, rc.TF_MESSAGE, True)]
    if with_images:
        table += [(RGB_IMAGE, rc.COMPRESSED_IMAGE, False), (RGB_INFO, rc.CAMERA_INFO, False)]
    if with_hands:
        table += [(MPS_WRIST_PALM, rc.FLOAT64_ARRAY, False)]
    return table
