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

"""Hands: camera models, keypoint order, hand fitting, observations over time, MediaPipe.

The MediaPipe and VRS parts skip when the hands extra / projectaria-tools / the shared data are
missing; with the dev venv they run (about 20 s in all on two shared cores).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from egoallo_ros.geometry import quat_inverse, quat_multiply, so3_exp, so3_log
from egoallo_ros.hands.detector import egocentric_side, MANO_TO_OPENPOSE, OPENPOSE_TO_MANO
from egoallo_ros.hands.fitting import FitConfig, HandFitter, HandSkeleton, MANO_BONES
from egoallo_ros.hands.observations import (
    aria_wrist_observations,
    correspond,
    match_nearest_mutual,
    TimedHand,
    to_guidance,
)
from egoallo_ros.io.aria import read_wrist_and_palm_poses
from egoallo_ros.io.camera import PinholeCamera, T_camera_cpf

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "aria"
VRS = DATA / "aea" / "recording.vrs"
ONLINE = DATA / "mps_sample" / "trajectory" / "online_calibration.jsonl"
WRIST_CSV = DATA / "mps_sample" / "hand_tracking"

torch.set_num_threads(1)


def _need_vrs() -> None:
    pytest.importorskip("projectaria_tools")
    if not VRS.is_file():
        pytest.skip(f"no {VRS}")


# --- cameras ---------------------------------------------------------------------------------


def test_pinhole_from_camera_info_roundtrip() -> None:
    info = SimpleNamespace(k=[450.0, 0, 703.5, 0, 450.0, 703.5, 0, 0, 1], width=1408,
                           height=1408, d=[])
    cam = PinholeCamera.from_camera_info(info)
    assert np.allclose(cam.K, PinholeCamera.linear().K)
    pts = np.array([[0.1, -0.2, 0.5], [0.0, 0.0, 2.0]])
    px = cam.project(pts)
    assert np.allclose(px[1], [703.5, 703.5])
    assert np.allclose(cam.unproject(px) * pts[:, 2:], pts)
    with pytest.raises(ValueError):
        PinholeCamera.from_camera_info(SimpleNamespace(k=[0.0] * 9, width=10, height=10, d=[]))
    with pytest.raises(ValueError, match="distortion"):
        PinholeCamera.from_camera_info(SimpleNamespace(k=info.k, width=1408, height=1408,
                                                       d=[0.1, 0, 0, 0, 0]))


@pytest.fixture(scope="module")
def rig():
    _need_vrs()
    from egoallo_ros.io.camera import AriaRgbRig

    return AriaRgbRig.from_vrs(VRS)


@pytest.fixture(scope="module")
def rgb_frames(rig):
    """The first two RGB frames of the real VRS, rectified to the reference pinhole."""
    from projectaria_tools.core import data_provider

    provider = data_provider.create_vrs_data_provider(str(VRS))
    sid = provider.get_stream_id_from_label("camera-rgb")
    raw = [provider.get_image_data_by_index(sid, i)[0].to_numpy_array() for i in range(2)]
    rect = rig.rectifier()
    return raw, [rect(im) for im in raw]


def test_aria_fisheye_matches_projectaria(rig) -> None:
    from projectaria_tools.core import calibration

    cam = rig.fisheye
    assert (cam.width, cam.height) == (1408, 1408)
    rng = np.random.default_rng(0)
    P = rng.normal(size=(300, 3))
    P[:, 2] = np.abs(P[:, 2]) + 0.2
    uv, valid = cam.project(P)
    ref = np.array([cam.calib.project_no_checks(p) for p in P])
    assert np.abs(uv - ref).max() < 1e-6
    assert valid.any() and not valid.all()
    assert np.allclose(cam.unproject(uv[valid][:20]), P[valid][:20] / P[valid][:20, 2:])
    # The reference's linear camera: same principal point and focal length.
    lin = calibration.get_linear_camera_calibration(1408, 1408, 450, "camera-rgb",
                                                    cam.calib.get_transform_device_camera())
    assert np.allclose(lin.get_principal_point(), rig.pinhole.K[:2, 2])
    assert np.allclose(lin.get_focal_lengths(), [450, 450])


def test_T_camera_cpf_matches_calibration(rig) -> None:
    from egoallo_ros.io.aria import load_device_calibration, pose_from_matrix

    calib = load_device_calibration(VRS)
    T_cpf_cam = np.asarray(calib.get_transform_cpf_sensor("camera-rgb").to_matrix())
    assert np.allclose(pose_from_matrix(np.linalg.inv(T_cpf_cam)), rig.T_camera_cpf, atol=1e-9)
    assert np.allclose(T_camera_cpf(rig.fisheye.T_device_camera, rig.fisheye.T_device_camera),
                       [1, 0, 0, 0, 0, 0, 0], atol=1e-12)


def test_online_calibration_rescaled(rig) -> None:
    from egoallo_ros.io.camera import AriaFisheyeCamera

    if not ONLINE.is_file():
        pytest.skip(f"no {ONLINE}")
    cam = AriaFisheyeCamera.from_online_calibration(ONLINE)
    assert (cam.width, cam.height) == (1408, 1408)
    assert 550 < cam.focal < 650  # 1220 px at 2880 px, rescaled
    P = np.array([[0.1, 0.05, 1.0], [-0.3, 0.2, 0.8]])
    assert np.allclose(cam.project(P)[0], [cam.calib.project_no_checks(p) for p in P])


def test_rectifier_matches_distort_by_calibration(rig, rgb_frames) -> None:
    from projectaria_tools.core import calibration

    raw, rect = rgb_frames
    cam = rig.fisheye.calib
    lin = calibration.get_linear_camera_calibration(1408, 1408, 450, "camera-rgb",
                                                    cam.get_transform_device_camera())
    ref = calibration.distort_by_calibration(raw[0], lin, cam)
    diff = np.abs(rect[0].astype(int) - ref.astype(int))
    assert diff.mean() < 1.0
    assert ((rect[0].sum(-1) > 0) == (ref.sum(-1) > 0)).mean() > 0.998


# --- keypoint order --------------------------------------------------------------------------


def test_openpose_mano_orders() -> None:
    op = np.arange(21)
    mano = op[list(OPENPOSE_TO_MANO)]
    assert (mano[list(MANO_TO_OPENPOSE)] == op).all()
    # MANO: wrist, index 1-3 = OpenPose 5-7, thumb 1-3 = OpenPose 1-3, tips last.
    assert list(mano[:4]) == [0, 5, 6, 7] and list(mano[13:16]) == [1, 2, 3]
    assert list(mano[16:]) == [4, 8, 12, 16, 20]
    assert len(MANO_BONES) == 20 and {b for _, b in MANO_BONES} == set(range(1, 21))
    assert egocentric_side("Right") == "left" and egocentric_side("Left") == "right"
    assert egocentric_side("Right", mirrored=True) == "right"


# --- fitting ---------------------------------------------------------------------------------


@pytest.mark.parametrize("side", ["left", "right"])
def test_fit_recovers_synthetic_hand(side: str) -> None:
    torch.manual_seed(1 if side == "left" else 2)
    sk = HandSkeleton.from_body(side)
    B = 6
    comps = sk.lower + (sk.upper - sk.lower) * torch.rand(B, 15, 3, dtype=torch.float64)
    comps = 0.8 * comps
    comps[..., 2] = 0.0  # twist of a straight segment is unobservable from keypoints
    q_true = so3_exp(sk.from_anatomical(comps))
    q_wrist = so3_exp(torch.randn(B, 3, dtype=torch.float64))
    t = torch.tensor([0.05, 0.1, 0.4], dtype=torch.float64)
    t = t + 0.05 * torch.randn(B, 3, dtype=torch.float64)
    T = torch.cat((q_wrist, t), -1)
    kp = sk.keypoints(T, q_true)
    fit = HandFitter(sk, FitConfig(prior_scale=0.05, iterations_3d=25, iterations=15)).fit(
        kp, kp[..., :2] / kp[..., 2:])
    err = (fit.keypoints - kp).norm(dim=-1)
    assert err.mean() < 5e-4 and err.max() < 3e-3
    assert (fit.T_camera_wrist[:, 4:] - t).norm(dim=-1).max() < 2e-3
    wrist_err = so3_log(quat_multiply(quat_inverse(fit.T_camera_wrist[:, :4]), q_wrist))
    assert wrist_err.norm(dim=-1).max() < np.deg2rad(2.0)
    fit_comps = sk.to_anatomical(so3_log(fit.hand_quats))
    flex_err = (fit_comps[..., :2] - comps[..., :2]).abs()
    assert flex_err.median() < np.deg2rad(1.0) and flex_err.mean() < np.deg2rad(3.0)
    assert fit.reproj_px.max() < 1.0


def test_fit_rescales_a_smaller_detected_hand_to_the_model() -> None:
    """A detector whose hand is 15 % small sees it 15 % too close: the fit puts it back."""
    torch.manual_seed(4)
    sk = HandSkeleton.from_body("right")
    comps = 0.5 * (sk.lower + (sk.upper - sk.lower) * torch.rand(2, 15, 3, dtype=torch.float64))
    comps[..., 2] = 0.0
    T = torch.cat((so3_exp(torch.randn(2, 3, dtype=torch.float64)),
                   torch.tensor([[0.05, 0.1, 0.4], [-0.1, 0.05, 0.35]], dtype=torch.float64)), -1)
    kp = sk.keypoints(T, so3_exp(sk.from_anatomical(comps)))
    seen = 0.85 * kp  # same pixels, depth from a smaller hand
    fit = HandFitter(sk).fit(seen, seen[..., :2] / seen[..., 2:])
    torch.testing.assert_close(fit.scale, torch.full((2,), 1 / 0.85, dtype=torch.float64))
    assert (fit.T_camera_wrist[:, 4:] - T[:, 4:]).norm(dim=-1).max() < 3e-3
    assert fit.reproj_px.max() < 1.0
    off = HandFitter(sk, FitConfig(match_model_scale=False)).fit(seen,
                                                                 seen[..., :2] / seen[..., 2:])
    assert (off.scale == 1).all()
    assert (off.T_camera_wrist[:, 4:] - T[:, 4:]).norm(dim=-1).min() > 0.015


def test_fit_of_both_sides_in_one_batch_matches_separate_fits() -> None:
    """A stacked left + right skeleton fits each hand as its own side's fitter does."""
    torch.manual_seed(5)
    sks = [HandSkeleton.from_body(side) for side in ("left", "right")]
    kps = []
    for sk in sks:
        comps = 0.5 * (sk.lower + (sk.upper - sk.lower) * torch.rand(1, 15, 3,
                                                                     dtype=torch.float64))
        T = torch.cat((so3_exp(torch.randn(1, 3, dtype=torch.float64)),
                       torch.tensor([[0.0, 0.1, 0.4]], dtype=torch.float64)), -1)
        kps.append(sk.keypoints(T, so3_exp(sk.from_anatomical(comps))))
    kp = torch.cat(kps)
    both = HandFitter(HandSkeleton.stack(sks)).fit(kp, kp[..., :2] / kp[..., 2:])
    assert HandSkeleton.stack(sks).side == "mixed"
    for i, sk in enumerate(sks):
        one = HandFitter(sk).fit(kp[i:i + 1], kp[i:i + 1, :, :2] / kp[i:i + 1, :, 2:])
        torch.testing.assert_close(both.keypoints[i], one.keypoints[0], atol=1e-4, rtol=0)
        assert both.reproj_px[i] < 1.0


def test_fit_jacobian_matches_finite_differences() -> None:
    """The analytic LM Jacobian equals central differences of the residuals (every term)."""
    torch.manual_seed(0)
    sk = HandSkeleton.from_body("left")
    fitter = HandFitter(sk)
    B = 3
    x = 0.3 * torch.randn(B, 51, dtype=torch.float64)
    x[:, 3:6] += torch.tensor([0.0, 0.0, 0.4], dtype=torch.float64)
    x[:, 6:] *= 3.0  # past the joint limits, so the limit rows are active
    R0 = so3_exp(torch.randn(B, 3, dtype=torch.float64))
    from egoallo_ros.geometry import quat_to_matrix

    kp3 = 0.05 * torch.randn(B, 21, 3, dtype=torch.float64) + torch.tensor([0.0, 0.0, 0.4])
    args = (quat_to_matrix(R0), kp3, kp3[..., :2] / kp3[..., 2:],
            0.5 + torch.rand(B, 21, dtype=torch.float64), torch.ones(B, 1, 1, dtype=torch.float64))
    J = fitter._jacobian(x, *args)
    eps = 1e-6
    E = eps * torch.eye(51, dtype=torch.float64)
    J_fd = torch.stack([(fitter._residual(x + E[i], *args) - fitter._residual(x - E[i], *args))
                        / (2 * eps) for i in range(51)], dim=-1)
    assert J.shape == J_fd.shape == (B, 303, 51)
    assert (J_fd.abs() > 0).sum() > 0.1 * J_fd.numel()
    torch.testing.assert_close(J, J_fd, rtol=1e-5, atol=1e-6 * float(J_fd.abs().max()))


def test_fit_prior_keeps_limits_and_3d_only() -> None:
    sk = HandSkeleton.from_body("right")
    q_wrist = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    T = torch.cat((q_wrist, torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)), -1)
    kp = sk.keypoints(T, so3_exp(torch.zeros(1, 15, 3, dtype=torch.float64)))
    noisy = kp + 0.003 * torch.randn(1, 21, 3, generator=torch.Generator().manual_seed(0),
                                     dtype=torch.float64)
    fit = HandFitter(sk).fit(noisy)
    assert torch.isnan(fit.reproj_px).all()
    comps = sk.to_anatomical(so3_log(fit.hand_quats))
    assert (comps <= sk.upper + 0.1).all() and (comps >= sk.lower - 0.1).all()
    assert fit.rms_3d_m.item() < 0.005


# --- observations over time ------------------------------------------------------------------


def test_match_nearest_mutual() -> None:
    targets = np.array([0, 10, 20, 30, 40]) * 1_000_000
    sources = np.array([1, 19, 21, 41]) * 1_000_000
    idx = match_nearest_mutual(targets, sources)
    # 10 ms's nearest is 1 ms, whose nearest target is 0 ms: not mutual. 20 takes 19 or 21.
    assert list(idx) == [0, -1, 1, -1, 3]
    assert list(match_nearest_mutual(targets, np.array([], np.int64))) == [-1] * 5


def _hand(stamp_ms: int, side: str, wrist: tuple[float, float, float]) -> TimedHand:
    kp = np.zeros((21, 3))
    kp[0] = wrist
    return TimedHand(stamp_ms * 1_000_000, side, np.array([1.0, 0, 0, 0, *wrist]),
                     np.tile([1.0, 0, 0, 0], (15, 1)), kp, 0.9)


def test_correspond_dedup_and_rate() -> None:
    targets = np.arange(0, 300, 33) * 1_000_000  # ~30 Hz
    dets = []
    for ms in range(0, 300, 50):  # 20 Hz detections
        dets.append(_hand(ms, "left", (-0.2, 0.1, 0.4)))
        dets.append(_hand(ms, "right", (0.2, 0.1, 0.4)))
    dets.append(_hand(100, "right", (-0.2, 0.1, 0.4)))  # a left hand labelled both ways
    frames = correspond(targets, dets)
    assert len(frames) == len(targets)
    matched = [i for i, (a, b) in enumerate(frames) if a is not None or b is not None]
    assert 4 <= len(matched) <= 6
    # Frames within the ±15 window of the duplicate lose their left hand (too close to it).
    assert all(a is None for a, _ in frames)
    assert any(b is not None for _, b in frames)
    with pytest.raises(ValueError, match="Hz"):
        correspond(targets, [_hand(0, "left", (0, 0, 0.4)), _hand(1000, "left", (0, 0, 0.4))])
    obs = to_guidance(frames, np.array([1.0, 0, 0, 0, 0, 0, 0]))
    assert obs.detected.shape == (len(targets), 2)
    assert obs.detected[:, 1].sum() == sum(b is not None for _, b in frames)


def test_mps_wrist_and_palm() -> None:
    if not (WRIST_CSV / "wrist_and_palm_poses_v2.csv").is_file():
        pytest.skip("no MPS hand tracking sample")
    v1 = read_wrist_and_palm_poses(WRIST_CSV / "wrist_and_palm_poses.csv")
    v2 = read_wrist_and_palm_poses(WRIST_CSV / "wrist_and_palm_poses_v2.csv")
    assert len(v1.stamps_ns) == len(v2.stamps_ns) == 122
    assert np.isnan(v1.palm_normal).all()
    good = v2.confidence > 0.7
    assert good.any()
    assert np.allclose(np.linalg.norm(v2.palm_normal[good], axis=-1), 1.0, atol=1e-3)
    # Cross-check one row against projectaria-tools' reader.
    mps = pytest.importorskip("projectaria_tools.core.mps")
    with pytest.warns(UserWarning):  # projectaria-tools deprecates this reader
        ref = mps.hand_tracking.read_wrist_and_palm_poses(
            str(WRIST_CSV / "wrist_and_palm_poses_v2.csv"))
    i, side = (int(v[0]) for v in np.nonzero(good))
    r = ref[i].right_hand if side else ref[i].left_hand
    assert r is not None and np.isclose(r.confidence, v2.confidence[i, side])
    assert np.allclose(r.wrist_position_device, v2.wrist[i, side])
    assert np.allclose(r.wrist_and_palm_normal_device.palm_normal_device, v2.palm_normal[i, side],
                       atol=1e-5)
    # At the CSV stamps with an identity device pose and a 90° yaw.
    t = v2.stamps_ns[[i, i]]
    T = np.array([[1.0, 0, 0, 0, 0, 0, 0], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4), 1, 2, 3]])
    obs = aria_wrist_observations(v2, t, T)
    assert bool(obs.valid[0, side]) and bool(obs.valid[1, side])
    assert np.allclose(obs.wrist[0, side].numpy(), v2.wrist[i, side])
    w = v2.wrist[i, side]
    assert np.allclose(obs.wrist[1, side].numpy(), [1 - w[1], 2 + w[0], 3 + w[2]])
    assert np.isclose(float(obs.confidence[0, side]), v2.confidence[i, side])
    assert not aria_wrist_observations(v1, t, T).valid.any()  # v1: no normals
    far = aria_wrist_observations(v2, t + 50_000_000, T)  # 50 ms > 1/30 s
    assert not far.valid[:, side].any()


# --- MediaPipe on the real frames ------------------------------------------------------------


@pytest.fixture(scope="module")
def detections(rig, rgb_frames):
    pytest.importorskip("mediapipe")
    from egoallo_ros.hands.detector import HandPipeline, MediaPipeHandDetector

    det = MediaPipeHandDetector(static_image_mode=True)
    pipe = HandPipeline(det)
    _, rect = rgb_frames
    out = [(pipe.detector.detect(im, rig.pinhole), im) for im in rect]
    flipped = [det.detect(np.ascontiguousarray(im[:, ::-1]), rig.pinhole) for im in rect]
    fits = [pipe.fit(d, rig.pinhole) for d, _ in out]
    det.close()
    return out, flipped, fits, pipe


def test_mediapipe_real_frames_left_hand(rig, detections) -> None:
    out, flipped, fits, pipe = detections
    for (dets, _), flip, obs in zip(out, flipped, fits):
        # The wearer's left hand (reaching from the lower left, back of the hand up):
        # MediaPipe's selfie convention calls it "Right".
        assert [d.side for d in dets] == ["left"]
        assert dets[0].label == "Right" and dets[0].score > 0.9
        assert [d.side for d in flip] == ["right"]  # a mirrored image shows a right hand
        d = dets[0]
        assert d.keypoints_cam.shape == (21, 3) and (d.keypoints_cam[:, 2] > 0.1).all()
        assert (d.keypoints_cam[:, 2] < 0.6).all()  # an arm's length
        assert np.allclose(rig.pinhole.project(d.keypoints_cam), d.keypoints_px, atol=1e-6)
        assert d.pnp_error_px < 25.0
        assert len(obs) == 1 and obs[0].side == "left"
        assert obs[0].reproj_px < 12.0
        assert obs[0].hand_quats.shape == (15, 4) and obs[0].T_camera_wrist.shape == (7,)
        # MediaPipe's metric hand differs in size from the model's (±15 % on these frames): the
        # keypoints are rescaled to the model's hand about the camera (pixels stay), and the
        # fitted wrist lands near the rescaled detection.
        scale = fits_scale(pipe, d, rig)
        assert 0.8 < scale < 1.25, scale
        assert np.linalg.norm(obs[0].T_camera_wrist[4:] - scale * d.keypoints_cam[0]) < 0.04


def fits_scale(pipe, d, rig) -> float:
    """The scale the pipeline's fitter applies to detection `d`."""
    kp3 = torch.as_tensor(d.keypoints_cam[None])
    kp2 = torch.as_tensor(rig.pinhole.normalize(d.keypoints_px)[None])
    return float(pipe.fitters[d.side].fit(kp3, kp2).scale[0])


def test_fit_prefers_the_detected_side(rig, detections) -> None:
    out, _, _, pipe = detections
    for dets, _ in out:
        d = dets[0]
        kp3 = torch.as_tensor(d.keypoints_cam[None])
        kp2 = torch.as_tensor(rig.pinhole.normalize(d.keypoints_px)[None])
        own = pipe.fitters[d.side].fit(kp3, kp2).cost.item()
        other = pipe.fitters["right" if d.side == "left" else "left"].fit(kp3, kp2).cost.item()
        assert own * 2 < other  # the mirrored hand cannot bend its fingers that way


def test_cli_image(tmp_path: Path, rgb_frames) -> None:
    pytest.importorskip("mediapipe")
    import cv2

    from egoallo_ros.cli import hands as cli
    from egoallo_ros.hands.observations import read_hands_npz

    img = tmp_path / "frame.png"
    cv2.imwrite(str(img), cv2.cvtColor(rgb_frames[1][1], cv2.COLOR_RGB2BGR))
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["detect-hands", str(img), "--out", str(tmp_path / "h.npz"),
                              "--png", str(tmp_path / "png")])
    assert args.func(args) == 0
    z = np.load(tmp_path / "h.npz")
    assert z["detected"].tolist() == [[True, False]]
    assert np.allclose(z["K"], PinholeCamera.linear().K)
    assert (tmp_path / "png" / "000000.png").is_file()
    hands, T_cc = read_hands_npz(tmp_path / "h.npz")
    assert [h.side for h in hands] == ["left"] and T_cc is None
