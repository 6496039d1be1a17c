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

"""
Renders, plots and the RViz config of `egoallo_ros.viz`.

Files must decode with the right size and frame count and show something; everything is a few
tiny frames of the shipped body model, so the module runs in seconds.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from PIL import Image
import pytest
import torch
import yaml

from egoallo_ros.body.joints import FOOT_JOINTS_52
from egoallo_ros.body.model import BodyModel
from egoallo_ros.viz import inputs as vin
from egoallo_ros.viz import plots
from egoallo_ros.viz import render as vr
from egoallo_ros.viz.frame import FrameRenderer
from egoallo_ros.viz.options import RenderOptions
from egoallo_ros.viz.skinning import MeshPoser

REPO = Path(__file__).resolve().parents[1]
T_FRAMES = 6
SIZE = (160, 120)
OPTS = RenderOptions(width=SIZE[0], height=SIZE[1])


def _synthetic(S: int = 2, T: int = T_FRAMES) -> dict[str, np.ndarray]:
    """A body walking along +X, Z up, with swinging hips, in the official npz layout."""
    model = BodyModel.load()
    t = np.arange(T) / 30.0
    q_up = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # template +Y -> world +Z
    root = np.zeros((S, T, 7))
    root[..., :4] = q_up
    root[..., 4] = 1.2 * t
    root[..., 6] = 0.95
    quats = np.zeros((S, T, 51, 4))
    quats[..., 0] = 1.0
    swing = 0.5 * np.sin(2 * np.pi * 1.5 * t)
    for j, sign in ((0, 1.0), (1, -1.0)):  # left/right hip about the template x axis
        quats[:, :, j, 0] = np.cos(sign * swing / 2)
        quats[:, :, j, 1] = np.sin(sign * swing / 2)
    betas = np.zeros((S, T, 16))
    with torch.no_grad():
        shaped = model.with_shape(torch.as_tensor(betas, dtype=torch.float32))
        posed = shaped.with_pose(torch.as_tensor(root, dtype=torch.float32),
                                 torch.as_tensor(quats, dtype=torch.float32))
        joints = posed.joints_world().numpy()
        cpf = posed.T_world_cpf().numpy()[0]
        Ts_joint = posed.Ts_world_joint.numpy()
    floor_z = float(joints[..., 2].min() - 0.01)
    contacts = np.zeros((S, T, 21))
    contacts[:, ::2, [6, 9]] = 1.0  # left foot down on even frames
    contacts[:, 1::2, [7, 10]] = 1.0
    wrist = joints[0, :, [20, 21]].transpose(1, 0, 2) + 0.05
    wrist[::3, 1] = np.nan  # right hand unobserved now and then
    return {
        "Ts_world_cpf": cpf.astype(np.float32), "Ts_world_root": root.astype(np.float32),
        "body_quats": quats[..., :21, :].astype(np.float32),
        "left_hand_quats": quats[..., 21:36, :].astype(np.float32),
        "right_hand_quats": quats[..., 36:, :].astype(np.float32),
        "contacts": contacts.astype(np.float32), "betas": betas.astype(np.float32),
        "timestamps_ns": np.round(t * 1e9).astype(np.int64) + 10**9,
        "joints_world": joints.astype(np.float32), "floor_z": np.float64(floor_z),
        vin.WRIST_OBS_KEY: wrist, "_Ts_world_joint": Ts_joint,
    }


@pytest.fixture(scope="module")
def pred(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    d = _synthetic()
    path = tmp_path_factory.mktemp("viz") / "pred.npz"
    np.savez(path, **{k: v for k, v in d.items() if not k.startswith("_")})
    return path, d


@pytest.fixture(scope="module")
def poser() -> MeshPoser:
    return MeshPoser(OPTS.face_cell_m)


def _not_blank(img: np.ndarray) -> None:
    """An image with a body on a floor: many colours, real contrast, the body's blue."""
    assert img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 10.0
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50


def test_load_npz_picks_the_sample(pred: tuple[Path, dict]) -> None:
    path, d = pred
    inp = vin.load_input(path, sample=1)
    assert inp.num_frames == T_FRAMES and inp.has_mesh
    np.testing.assert_allclose(inp.joints_world, d["joints_world"][1], atol=1e-6)
    assert inp.local_quats.shape == (T_FRAMES, 51, 4)
    assert inp.wrist_obs.shape == (T_FRAMES, 2, 3)
    assert abs(inp.fps() - 30.0) < 0.1
    with pytest.raises(ValueError, match="--sample 5"):
        vin.load_input(path, sample=5)


def test_decimated_mesh_is_valid(poser: MeshPoser) -> None:
    mesh, model = poser.mesh, poser.model
    assert 1000 < len(mesh.faces) < model.faces.shape[0] / 2
    assert mesh.faces.min() >= 0 and mesh.faces.max() < len(mesh.keep)
    assert mesh.keep.max() < model.num_verts
    assert set(FOOT_JOINTS_52) <= set(np.unique(mesh.face_joint).tolist())


def test_png_contact_sheet(pred: tuple[Path, dict], tmp_path: Path) -> None:
    path, _ = pred
    out = tmp_path / "sheet.png"
    rep = vr.render(path, out, opts=OPTS, tiles=4, cols=2)
    img = np.asarray(Image.open(out).convert("RGB"))
    pad = 4
    assert img.shape == (2 * SIZE[1] + 3 * pad, 2 * SIZE[0] + 3 * pad, 3)
    assert rep.frames == 4 and rep.mode == "mesh"
    tiles = [img[pad + r * (SIZE[1] + pad):pad + r * (SIZE[1] + pad) + SIZE[1],
                 pad + c * (SIZE[0] + pad):pad + c * (SIZE[0] + pad) + SIZE[0]]
             for r in range(2) for c in range(2)]
    for tile in tiles:
        _not_blank(tile)
    # The body moves and the swing changes: consecutive tiles differ.
    assert np.abs(tiles[0].astype(int) - tiles[-1].astype(int)).mean() > 1.0


def test_mesh_and_skeleton_frames_differ(pred: tuple[Path, dict],
                                         poser: MeshPoser) -> None:
    inp = vin.load_input(pred[0])
    mesh = FrameRenderer(inp, OPTS, poser).frame(2)
    skel = FrameRenderer(inp, replace(OPTS, mode="skeleton")).frame(2)
    for img in (mesh, skel):
        assert img.shape == (SIZE[1], SIZE[0], 3) and img.dtype == np.uint8
        _not_blank(img)
    bluish = mesh[..., 2].astype(int) - mesh[..., 0].astype(int) > 30  # sky and floor are grey
    assert bluish.sum() > 200  # the shaded blue body is on screen
    assert np.abs(mesh.astype(int) - skel.astype(int)).mean() > 1.0


def test_gif_frame_count(pred: tuple[Path, dict], tmp_path: Path) -> None:
    out = tmp_path / "clip.gif"
    rep = vr.render(pred[0], out, opts=OPTS, fps=10.0, mode="skeleton")
    gif = Image.open(out)
    assert gif.n_frames == T_FRAMES == rep.frames
    assert gif.size == SIZE
    assert gif.info["duration"] == 100
    gif.seek(T_FRAMES - 1)
    _not_blank(np.asarray(gif.convert("RGB")))


def test_mp4_frame_count(pred: tuple[Path, dict], tmp_path: Path) -> None:
    out = tmp_path / "clip.mp4"
    rep = vr.render(pred[0], out, opts=OPTS, every=2)
    assert rep.frames == 3 and abs(rep.fps - 15.0) < 0.1
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    assert len(frames) == 3
    assert frames[0].shape == (SIZE[1], SIZE[0], 3)
    _not_blank(frames[-1])


def test_render_rejects_bad_requests(pred: tuple[Path, dict], tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=".mp4, .gif or .png"):
        vr.render(pred[0], tmp_path / "x.avi", opts=OPTS)
    gt = tmp_path / "gt.npz"
    d = pred[1]
    np.savez(gt, Ts_world_cpf=d["Ts_world_cpf"], joints_world=d["joints_world"][0],
             floor_z=d["floor_z"])
    with pytest.raises(ValueError, match="--skeleton"):
        vr.render(gt, tmp_path / "x.png", mode="mesh", opts=OPTS)
    rep = vr.render(gt, tmp_path / "gt.png", opts=OPTS, tiles=1)  # auto: skeleton
    assert rep.mode == "skeleton"
    _not_blank(np.asarray(Image.open(tmp_path / "gt.png").convert("RGB")))


def _write_processed_bag(path: Path, d: dict[str, np.ndarray], markers: bool = True) -> None:
    """What `process-bag` writes for these frames (sample 0), plus the Aria floor topic.

    `markers=False`: as recorded from a node with `publish_markers: false`.
    """
    from egoallo_ros.io import ros_convert as rc
    from egoallo_ros.io.bags import BagWriter, FLOOR_HEIGHT
    from egoallo_ros.pipeline.stream import FrameEstimate

    names = rc.OutputNames()
    latch = rc.ShapeLatch()
    with BagWriter(path) as writer:
        writer.write(FLOOR_HEIGHT, int(d["timestamps_ns"][0]) - 1, rc.float64(d["floor_z"]),
                     latched=True)
        for t in range(T_FRAMES):
            local = np.concatenate([d["body_quats"][0, t], d["left_hand_quats"][0, t],
                                    d["right_hand_quats"][0, t]]).astype(np.float64)
            fr = FrameEstimate(
                timestamp_ns=int(d["timestamps_ns"][t]),
                T_world_cpf=d["Ts_world_cpf"][t].astype(np.float64),
                T_world_root=d["Ts_world_root"][0, t].astype(np.float64), local_quats=local,
                Ts_world_joint=d["_Ts_world_joint"][0, t].astype(np.float64),
                joints_world=d["joints_world"][0, t].astype(np.float64),
                betas=d["betas"][0, t].astype(np.float64),
                contacts=d["contacts"][0, t].astype(np.float64), window_index=0)
            for topic, msg in rc.frame_messages(fr, names, shape=latch(fr.betas)):
                if not markers and topic == names.topic("markers"):
                    continue
                writer.write(topic, fr.timestamp_ns, msg, latched=topic in names.latched())


def test_bag_input_matches_the_npz(pred: tuple[Path, dict], tmp_path: Path) -> None:
    _, d = pred
    bag = tmp_path / "processed.mcap"
    _write_processed_bag(bag, d)
    inp = vin.load_input(bag)
    ref = vin.load_input(pred[0], sample=0)
    assert inp.num_frames == T_FRAMES and inp.has_mesh
    np.testing.assert_array_equal(inp.timestamps_ns, ref.timestamps_ns)
    np.testing.assert_allclose(inp.joints_world, ref.joints_world, atol=1e-5)
    np.testing.assert_allclose(inp.Ts_world_cpf, ref.Ts_world_cpf, atol=1e-5)
    dots = np.abs(np.sum(inp.local_quats * ref.local_quats, -1))  # q and -q are one rotation
    np.testing.assert_allclose(dots, 1.0, atol=1e-5)
    np.testing.assert_allclose(inp.contacts[:, [6, 7, 9, 10]],
                               ref.contacts[:, [6, 7, 9, 10]], atol=1e-6)
    assert abs(inp.floor_z - ref.floor_z) < 1e-6
    out = tmp_path / "bag.png"
    vr.render(bag, out, opts=OPTS, tiles=2)
    _not_blank(np.asarray(Image.open(out).convert("RGB")))


def test_bag_without_markers_is_posed_by_forward_kinematics(pred: tuple[Path, dict],
                                                            tmp_path: Path) -> None:
    _, d = pred
    bag = tmp_path / "no_markers.mcap"
    _write_processed_bag(bag, d, markers=False)
    from egoallo_ros.io.bags import bag_summary

    assert "/humans/bodies/wearer/markers" not in bag_summary(bag)
    inp = vin.load_input(bag)
    ref = vin.load_input(pred[0], sample=0)
    assert inp.num_frames == T_FRAMES and inp.has_mesh
    np.testing.assert_array_equal(inp.timestamps_ns, ref.timestamps_ns)
    np.testing.assert_allclose(inp.joints_world, ref.joints_world, atol=1e-4)


def test_cli_render(pred: tuple[Path, dict], tmp_path: Path) -> None:
    from egoallo_ros.cli import viz

    parser = argparse.ArgumentParser()
    viz.register(parser.add_subparsers(dest="command"))
    out = tmp_path / "cli.png"
    args = parser.parse_args(["render", str(pred[0]), "--out", str(out), "--skeleton",
                              "--size", "120x90", "--tiles", "2", "--sample", "1"])
    assert args.func(args) == 0
    assert Image.open(out).size == (2 * 120 + 3 * 4, 90 + 2 * 4)


def test_plots_write_pngs(pred: tuple[Path, dict], tmp_path: Path) -> None:
    gt = pred[1]["joints_world"][0].astype(np.float64)
    noisy = gt + np.random.default_rng(0).normal(0, 0.02, gt.shape)
    out = plots.plot_joint_errors(noisy, gt, tmp_path / "err.png")
    img = np.asarray(Image.open(out).convert("RGB"))
    assert out.stat().st_size > 10_000 and img.std() > 10
    lat = list(np.random.default_rng(1).lognormal(np.log(0.05), 0.2, 200)) + [0.9]
    out = plots.plot_latency(lat, tmp_path / "lat.png")
    img = np.asarray(Image.open(out).convert("RGB"))
    assert out.stat().st_size > 10_000 and img.std() > 10
    with pytest.raises(ValueError):
        plots.plot_joint_errors(gt[:, :22], gt, tmp_path / "bad.png")
    with pytest.raises(ValueError):
        plots.plot_latency([], tmp_path / "bad.png")


def test_rviz_config_references_the_topics() -> None:
    cfg = yaml.safe_load((REPO / "config" / "egoallo.rviz").read_text())
    assert {p["Class"] for p in cfg["Panels"]} >= {"rviz_common/Displays", "rviz_common/Views"}
    vm = cfg["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == "world"
    by_class: dict[str, list[dict]] = {}
    for disp in vm["Displays"]:
        assert disp["Class"].startswith("rviz_default_plugins/") and "Name" in disp
        by_class.setdefault(disp["Class"].split("/")[1], []).append(disp)
    (robot,) = by_class["RobotModel"]
    assert robot["Description Source"] == "Topic"
    assert robot["Description Topic"]["Value"] == "/humans/bodies/wearer/urdf"
    assert robot["Description Topic"]["Durability Policy"] == "Transient Local"  # latched URDF
    assert "TF" in by_class

    def topics(kind: str) -> set[str]:
        return {d["Topic"]["Value"] for d in by_class[kind]}

    assert topics("MarkerArray") == {"/humans/bodies/wearer/markers"}
    assert "/aria/cpf_pose" in topics("Pose")
    assert topics("PointCloud2") == {"/aria/points"}
    (cloud,) = by_class["PointCloud2"]
    assert cloud["Topic"]["Durability Policy"] == "Transient Local"  # latched in the bags
    assert topics("Image") == {"/aria/camera_rgb/image/compressed"}
    # Every topic the config names is one the package publishes or the Aria bags carry.
    from egoallo_ros.io import bags
    from egoallo_ros.io.ros_convert import OUTPUT_TOPICS

    known = set(OUTPUT_TOPICS) | {bags.CPF_POSE, bags.POINTS, bags.RGB_IMAGE}
    for disp in vm["Displays"]:
        for key in ("Topic", "Description Topic"):
            if key in disp:
                assert disp[key]["Value"] in known, disp["Name"]
