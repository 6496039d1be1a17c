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

"""Hostile input, property-based: every file reader and every node input, attacked at random.

Files: real valid inputs (a trajectory npz, the shipped body model, an MPS CSV, the demo bag, a
tiny checkpoint's YAML and safetensors) are truncated or have bytes overwritten by hypothesis;
the reader either returns or raises a ValueError / FileNotFoundError naming the file, which
`egoallo` prints as one line (exit 2). Nodes: hostile CPF poses and floor heights, drawn by
hypothesis, go over real DDS into the estimator between the poses of a good 30 Hz stream: each
is a counted drop, no stream is reset, and every good pose still gets its frame. Images: random
bytes and raw-image headers into the image node's decoder: an image or a ValueError.
"""

from __future__ import annotations

import math
from pathlib import Path
import shutil
import time
from typing import Any, Callable

import pytest

hypothesis = pytest.importorskip("hypothesis")
rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseStamped  # noqa: E402, I100
from hypothesis import given, HealthCheck, Phase, settings, strategies as st  # noqa: E402
import numpy as np  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CompressedImage, Image, JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from test_nodes import (  # noqa: E402
    BASE_NS,
    body_npz,
    Graph,
    graph,
    PERIOD_NS,
    pose_msg,
    T_world_device,
    wait_for,
)
import torch  # noqa: E402

from egoallo_ros.body.model import BodyModel  # noqa: E402
from egoallo_ros.io.aria import read_closed_loop_trajectory  # noqa: E402
from egoallo_ros.io.bags import read_cpf_trajectory  # noqa: E402
from egoallo_ros.io.trajectory import CpfTrajectory  # noqa: E402
from egoallo_ros.model.checkpoint import load_denoiser, save_checkpoint  # noqa: E402
from egoallo_ros.model.config import TINY  # noqa: E402
from egoallo_ros.model.network import EgoDenoiser  # noqa: E402
from egoallo_ros.nodes.common import CPF_STREAM_QOS, LATCHED_QOS, stamp_to_ns  # noqa: E402
from egoallo_ros.nodes.estimator_node import EstimatorNode  # noqa: E402
from egoallo_ros.nodes.image_node import decode_image  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: Deterministic, no example database, no shrinking (a failure shows the attack as drawn):
#: the suite's runtime stays bounded.
FILE_SETTINGS = settings(max_examples=15, deadline=None, derandomize=True, database=None,
                         phases=[Phase.generate],
                         suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def mutations(draw: st.DrawFn, size: int) -> list[tuple[str, int, int]]:
    """A few edits of a `size`-byte file: truncate at n, or overwrite byte n with v."""
    edit = st.tuples(st.sampled_from(["truncate", "set"]), st.integers(0, size - 1),
                     st.integers(0, 255))
    return draw(st.lists(edit, min_size=1, max_size=6))


def mutate(data: bytes, edits: list[tuple[str, int, int]]) -> bytes:
    """Apply `mutations`' edits in order."""
    out = bytearray(data)
    for kind, n, value in edits:
        if kind == "truncate":
            del out[min(n, len(out)):]
        elif n < len(out):
            out[n] = value
    return bytes(out)


def check_reader(read: Callable[[Path], Any], path: Path) -> None:
    """`read(path)` returns, or fails with a ValueError / FileNotFoundError naming the file."""
    try:
        read(path)
    except (ValueError, FileNotFoundError) as exc:
        assert path.name in str(exc), f"{type(exc).__name__} does not name the file: {exc}"


@pytest.fixture(scope="module")
def valid_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One valid file of every kind a CLI command reads."""
    root = tmp_path_factory.mktemp("valid")
    t = 10**9 + np.arange(60) * 33_333_333
    T = np.tile([1.0, 0, 0, 0, 0, 0, 1.6], (60, 1))
    T[:, 4] = 0.03 * np.arange(60)
    files = {"npz": CpfTrajectory(t, T, 0.0).save(root / "traj.npz"),
             "body": Path(shutil.copy(REPO / "egoallo_ros" / "assets" / "body_model.npz",
                                      root / "body.npz")),
             "bag": Path(shutil.copy(REPO / "data" / "demo" / "aria_sample.mcap",
                                     root / "demo.mcap"))}
    rows = ["tracking_timestamp_us,tx_world_device,ty_world_device,tz_world_device,"
            "qx_world_device,qy_world_device,qz_world_device,qw_world_device"]
    rows += [f"{1000 * k},{0.001 * k},0,1.6,0,0,0,1" for k in range(200)]
    files["csv"] = root / "closed_loop_trajectory.csv"
    files["csv"].write_text("\n".join(rows) + "\n")
    torch.manual_seed(0)
    files["checkpoint"] = save_checkpoint(root / "ckpt", 1, EgoDenoiser(TINY))
    return files


def _fresh(tmp_path: Path, src: Path, edits: list[tuple[str, int, int]]) -> Path:
    path = tmp_path / f"attacked{len(list(tmp_path.iterdir()))}{src.suffix}"
    path.write_bytes(mutate(src.read_bytes(), edits))
    return path


@FILE_SETTINGS
@given(data=st.data())
def test_trajectory_npz_body_model_and_csv_readers(data: st.DataObject, tmp_path: Path,
                                                   valid_files: dict[str, Path]) -> None:
    """Attacked npz (trajectory, body model) and MPS CSV files: a result or a clear error."""
    for key, read in (("npz", CpfTrajectory.load), ("body", BodyModel.load),
                      ("csv", read_closed_loop_trajectory)):
        src = valid_files[key]
        edits = data.draw(mutations(src.stat().st_size), label=key)
        check_reader(read, _fresh(tmp_path, src, edits))


@FILE_SETTINGS
@given(data=st.data())
def test_bag_reader(data: st.DataObject, tmp_path: Path, valid_files: dict[str, Path]) -> None:
    """An attacked MCAP bag: its CPF trajectory or a clear error."""
    src = valid_files["bag"]
    check_reader(read_cpf_trajectory, _fresh(tmp_path, src, data.draw(mutations(
        src.stat().st_size))))


@FILE_SETTINGS
@given(data=st.data(), which=st.sampled_from(["model_config.yaml", "model.safetensors"]))
def test_checkpoint_reader(data: st.DataObject, which: str, tmp_path: Path,
                           valid_files: dict[str, Path]) -> None:
    """An attacked checkpoint (its YAML config or its safetensors weights): loads or fails."""
    ckpt = valid_files["checkpoint"]
    copy = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
    shutil.copytree(ckpt.parent, copy)
    target = (copy / which) if which.endswith(".yaml") else (copy / ckpt.name / which)
    target.write_bytes(mutate(target.read_bytes(), data.draw(mutations(target.stat().st_size))))
    check_reader(lambda p: load_denoiser(p / ckpt.name), copy)


# -- images ----------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          phases=[Phase.generate])
@given(raw=st.binary(max_size=4096), fmt=st.sampled_from(["jpeg", "png", "", "bmp"]),
       header=st.sampled_from([b"", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xe0"]))
def test_compressed_image_decoder(raw: bytes, fmt: str, header: bytes) -> None:
    """Random bytes (some with a PNG or JPEG signature): an RGB image or a ValueError."""
    try:
        rgb = decode_image(CompressedImage(format=fmt, data=header + raw), max_pixels=10**6)
    except ValueError:
        return
    assert rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          phases=[Phase.generate])
@given(width=st.integers(0, 70_000), height=st.integers(0, 70_000), step=st.integers(0, 300),
       encoding=st.sampled_from(["rgb8", "bgr8", "rgba8", "mono8", "16UC1", ""]),
       size=st.integers(0, 2000))
def test_raw_image_decoder(width: int, height: int, step: int, encoding: str,
                           size: int) -> None:
    """Raw images whose header lies about their size: an RGB image or a ValueError."""
    msg = Image(width=width, height=height, step=step, encoding=encoding, data=bytes(size))
    try:
        rgb = decode_image(msg, max_pixels=10**6)
    except ValueError:
        return
    assert rgb.shape == (height, width, 3)


# -- the estimator over DDS ------------------------------------------------------------------
__all__ = ["body_npz", "graph"]  # fixtures shared with test_nodes

HUGE = st.sampled_from([math.nan, math.inf, -math.inf, 1e39, -1e39, 1e10, 1e300])
COORD = st.floats(-5.0, 5.0)


@st.composite
def hostile_pose(draw: st.DrawFn) -> tuple[str, dict[str, Any]]:
    """One attack on `egoallo/cpf_pose`: (what it breaks, the fields it sets)."""
    kind = draw(st.sampled_from(["position", "quaternion", "frame", "duplicate", "backwards"]))
    fields: dict[str, Any] = {}
    if kind == "position":
        fields[draw(st.sampled_from(["x", "y", "z"]))] = draw(HUGE)
    elif kind == "quaternion":
        fields["q"] = draw(st.one_of(
            st.just((0.0, 0.0, 0.0, 0.0)), st.tuples(HUGE, COORD, COORD, COORD),
            st.tuples(st.floats(2.0, 100.0), COORD, COORD, COORD)))
    elif kind == "frame":
        fields["frame"] = draw(st.text(min_size=1, max_size=12).filter(
            lambda s: s not in ("world", "")))
    return kind, fields


def _attack_msg(kind: str, fields: dict[str, Any], good_ns: int) -> PoseStamped:
    """The hostile message sent right after the good pose stamped `good_ns`."""
    stamp = {"duplicate": good_ns, "backwards": good_ns - 5 * 10**6}.get(kind, good_ns + 10**6)
    msg = pose_msg(stamp, T_world_device((stamp - BASE_NS) * 1e-9), fields.get("frame", "world"))
    for axis in "xyz":
        if axis in fields:
            setattr(msg.pose.position, axis, fields[axis])
    if "q" in fields:
        o = msg.pose.orientation
        o.w, o.x, o.y, o.z = (float(v) for v in fields["q"])
    return msg


@settings(max_examples=4, deadline=None, derandomize=True, database=None,
          phases=[Phase.generate], suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(attacks=st.lists(st.tuples(st.integers(4, 38), hostile_pose()), min_size=1,
                        max_size=8),
       floors=st.lists(HUGE, max_size=2))
def test_hostile_cpf_poses_and_floors_over_dds(graph: Graph, body_npz: Path,
                                               attacks: list[tuple[int, Any]],
                                               floors: list[float]) -> None:
    """Hostile poses between good ones, hostile floors: counted, no reset, every frame.

    Each example is a fresh 40-pose stream segment (4 s after the last), its attacks placed
    right after good pose i >= 4, once the segment's first poses have confirmed the new stream
    (an attack while a restart is still being confirmed may cost the poses held for it);
    duplicate and backwards stamps repeat or precede pose i's.
    """
    if not hasattr(graph, "est"):
        graph.est = graph.add(EstimatorNode(context=graph.context, parameter_overrides=[
            Parameter(k, value=v) for k, v in {
                "checkpoint": "random:tiny", "backend": "eager",
                "body_model": str(body_npz), "steps": 2,
                "stream_mode": "windowed", "back_pressure": False,
                # Not shorter: a process stalled for longer than this (a loaded machine)
                # between a segment's first poses expires the one held for the restart.
                "idle_flush_s": 2.0}.items()]))
        graph.joints = graph.collect(JointState, "/humans/bodies/wearer/joint_states")
        graph.pub = graph.probe.create_publisher(PoseStamped, "egoallo/cpf_pose",
                                                 CPF_STREAM_QOS)
        graph.floor_pub = graph.probe.create_publisher(Float64, "/aria/floor_height",
                                                       LATCHED_QOS)
        graph.segment = 0
        wait_for(lambda: graph.pub.get_subscription_count() >= 1
                 and graph.floor_pub.get_subscription_count() >= 1, 10, "subscriptions")
    est = graph.est
    before = dict(est.counts)
    for n, value in enumerate(floors, 1):  # depth 1: one at a time
        graph.floor_pub.publish(Float64(data=value))
        wait_for(lambda: est.counts["floor_dropped_invalid"]
                 == before["floor_dropped_invalid"] + n, 30, f"floor drop {n}")
    start = BASE_NS + graph.segment * 4 * 10**9
    graph.segment += 1
    stamps = [start + round(k * PERIOD_NS) for k in range(40)]
    # Before the first pose: on a busy CPU the estimator emits frames while poses still go out.
    seen = len(graph.joints)
    by_index: dict[int, list[Any]] = {}
    for i, attack in attacks:
        by_index.setdefault(i, []).append(attack)
    for i, s in enumerate(stamps):
        good = pose_msg(s, T_world_device((s - BASE_NS) * 1e-9))
        graph.pub.publish(good)
        for kind, fields in by_index.get(i, []):
            graph.pub.publish(_attack_msg(kind, fields, s))
        time.sleep(0.002)
    n_msgs = len(stamps) + len(attacks)
    wait_for(lambda: est.counts["received"] - before["received"] == n_msgs
             and len(graph.joints) - seen >= len(stamps) - 1, 120,
             f"the segment's frames ({est.counts})")
    c = est.counts
    drops = sum(c[k] - before[k] for k in c if k.startswith("dropped_"))
    assert drops == len(attacks), (attacks, c)
    assert c["floor_dropped_invalid"] - before["floor_dropped_invalid"] == len(floors)
    assert c["window_errors"] == 0
    # The segment starts 2 s after the last: one (counted) reset per segment after the first.
    assert c["resets"] - before["resets"] == (0 if start == BASE_NS else 1)
    js = [stamp_to_ns(m.header.stamp) for m in graph.joints[seen:]]
    assert js == stamps[1:]
    assert all(np.all(np.isfinite(m.position)) for m in graph.joints[seen:])
