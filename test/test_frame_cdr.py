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

"""`ros_convert.FrameCdr` (the node's fast per-frame serializer) = `to_cdr(frame_outputs(...))`.

Every output, every flag the node passes, default and custom names: the patched templates must
decode to the very messages the rosbags builders make, for frames of any values.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from egoallo_ros.io import ros_convert as rc
from egoallo_ros.pipeline.stream import FrameEstimate


def random_frame(seed: int) -> FrameEstimate:
    """A frame of arbitrary (unit-quaternion) values at any stamp a ROS Time holds."""
    rng = np.random.default_rng(seed)

    def quats(n: int) -> np.ndarray:
        q = rng.normal(size=(n, 4))
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    def poses(n: int) -> np.ndarray:
        return np.concatenate([quats(n), rng.normal(scale=50.0, size=(n, 3))], axis=-1)

    return FrameEstimate(
        timestamp_ns=int(rng.integers(0, 2**31 * 1_000_000_000)), T_world_cpf=poses(1)[0],
        T_world_root=poses(1)[0], local_quats=quats(51), Ts_world_joint=poses(51),
        joints_world=rng.normal(size=(52, 3)), betas=rng.normal(size=16),
        contacts=rng.normal(size=21), window_index=int(rng.integers(0, 100)))


def assert_same(a: Any, b: Any, path: str = "msg") -> None:
    """Field by field: equal, floats to 1e-12 (numpy and math may differ in the last bit)."""
    if hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), path
        for name in a.__dataclass_fields__:
            assert_same(getattr(a, name), getattr(b, name), f"{path}.{name}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, path
        assert np.allclose(a, b, rtol=0, atol=1e-12) if a.dtype.kind == "f" else (
            np.array_equal(a, b)), path
    elif isinstance(a, float):
        assert abs(a - b) <= 1e-12, (path, a, b)
    else:
        assert a == b, (path, a, b)


@pytest.mark.parametrize("names", [
    rc.OutputNames(),
    rc.OutputNames(body_id="alice", world_frame="map", head_frame="vr_head",
                   left_wrist_frame="l", right_wrist_frame="right_hand_target"),
])
def test_fast_frame_bytes_decode_to_the_builders_messages(names: rc.OutputNames) -> None:
    """Same keys in the same order, same lengths, same decoded messages, every flag."""
    fast = rc.FrameCdr(names)
    for seed in range(3):
        frame = random_frame(seed)
        latched = rc.shape_offsets(random_frame(seed + 10))
        for flags in ({}, {"joint_tf": False}, {"tf": False, "markers": False},
                      {"offsets": latched}):
            want = {k: rc.to_cdr(m) for k, m in rc.frame_outputs(frame, names, **flags).items()}
            got = fast(frame, **flags)
            assert list(got) == list(want), flags
            for key, data in got.items():
                assert len(data) == len(want[key]), (key, flags)
                msgtype = rc.OUTPUT_KEYS[key][1]
                assert_same(rc.TYPESTORE.deserialize_cdr(data, msgtype),
                            rc.TYPESTORE.deserialize_cdr(want[key], msgtype), key)


def test_fast_frame_bytes_are_the_builders_bytes_and_rclpy_reads_the_same_tf() -> None:
    """What the estimator publishes now: the very bytes it published before.

    And a ROS subscriber (rclpy) decodes /tf into the TFMessage the builders made.
    """
    from rclpy.serialization import deserialize_message

    TFMessage = pytest.importorskip(
        "tf2_msgs.msg", reason="tf2_msgs not generated: run tools/gen_tf2_msgs.py").TFMessage
    names = rc.OutputNames()
    fast = rc.FrameCdr(names)
    for seed in range(20):
        frame = random_frame(100 + seed)
        for flags in ({}, {"joint_tf": False}):
            built = rc.frame_outputs(frame, names, **flags)
            got = fast(frame, **flags)
            assert got == {k: rc.to_cdr(m) for k, m in built.items()}, flags
            msg = deserialize_message(got["tf"], TFMessage)
            ref = built["tf"].transforms
            assert len(msg.transforms) == len(ref) > 0
            for t, r in zip(msg.transforms, ref):
                assert (t.header.frame_id, t.child_frame_id) == (r.header.frame_id,
                                                                 r.child_frame_id)
                assert (t.header.stamp.sec, t.header.stamp.nanosec) == (
                    r.header.stamp.sec, r.header.stamp.nanosec)
                a, b = t.transform, r.transform
                assert [getattr(a.translation, k) for k in "xyz"] + [
                    getattr(a.rotation, k) for k in "xyzw"] == [
                    getattr(b.translation, k) for k in "xyz"] + [
                    getattr(b.rotation, k) for k in "xyzw"]
