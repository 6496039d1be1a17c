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

"""The venv ROS setup works end to end: generated tf2_msgs, rclpy over loopback-only DDS."""

from __future__ import annotations

import os
from pathlib import Path
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

rclpy = pytest.importorskip("rclpy")
tf2_msgs_msg = pytest.importorskip(
    "tf2_msgs.msg", reason="tf2_msgs not generated: run tools/gen_tf2_msgs.py")

from geometry_msgs.msg import TransformStamped  # noqa: E402, I100
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from egoallo_ros.nodes import dds_env  # noqa: E402

TFMessage = tf2_msgs_msg.TFMessage
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
JOINTS = ["pelvis_0", "left_hip_0", "right_hip_0"]


def test_env_is_loopback_only() -> None:
    """The conftest forced the loopback DDS settings and a per-run domain."""
    assert os.environ["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert 1 <= int(os.environ["ROS_DOMAIN_ID"]) <= 101
    profile = Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"])
    text = profile.read_text()
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in text
    assert "127.0.0.1" in text


def test_shell_env_is_the_one_declaration() -> None:
    """tools/ros_env.sh sets dds_env's variables, keeps a chosen domain, drops the deprecated."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "VIRTUAL_ENV": sys.prefix, "ROS_DOMAIN_ID": "42",
           "ROS_LOCALHOST_ONLY": "1", "RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    out = subprocess.run(["bash", "-c", ". tools/ros_env.sh && env -0"], cwd=root, env=env,
                         capture_output=True, text=True, check=True, timeout=120).stdout
    got = dict(item.split("=", 1) for item in out.split("\0") if "=" in item)
    want = {**dds_env.loopback_env(pid=0), "ROS_DOMAIN_ID": "42"}
    assert {k: got.get(k) for k in want} == want
    assert "ROS_LOCALHOST_ONLY" not in got
    assert Path(want["FASTDDS_DEFAULT_PROFILES_FILE"]) == root / "config" / dds_env.PROFILE_NAME


def test_ament_index_finds_packages() -> None:
    """AMENT_PREFIX_PATH points at a prefix that holds the interface packages."""
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("tf2_msgs"))
    assert (share / "msg" / "TFMessage.msg").is_file() or (share / "package.xml").is_file()
    assert Path(get_package_share_directory("sensor_msgs")).is_dir()


def _make_tf(stamp_ns: int) -> TFMessage:
    t = TransformStamped()
    t.header.stamp.sec, t.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    t.header.frame_id = "world"
    t.child_frame_id = "aria_device"
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = 1., 2., 3.
    t.transform.rotation.w = 1.0
    return TFMessage(transforms=[t])


def _make_joints() -> JointState:
    msg = JointState()
    msg.header.frame_id = "body_0"
    msg.name = list(JOINTS)
    msg.position = [0.1, -0.2, 0.3]
    return msg


def _udp_sockets_of_this_process() -> list[tuple[str, int, str]]:
    """
    (local address, port, remote address) of this process's UDPv4 sockets, from /proc.

    Why: a cheap check without tcpdump. Traffic counters would be shared with everything else
    on the host; socket bindings are this process's own.
    """
    inodes = set()
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])

    def ip(hex_addr: str) -> str:
        return socket.inet_ntoa(struct.pack("<I", int(hex_addr, 16)))

    out = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            local, port_hex = fields[1].split(":")
            remote = fields[2].split(":")[0]
            out.append((ip(local), int(port_hex, 16), ip(remote)))
    return out


def test_two_nodes_exchange_tf_and_joint_states(ros_context: object) -> None:
    """A publisher node and a subscriber node exchange TFMessage and JointState over DDS."""
    pub_node = Node("egoallo_test_pub", context=ros_context)
    sub_node = Node("egoallo_test_sub", context=ros_context)
    got_tf: list[TFMessage] = []
    got_js: list[JointState] = []
    done = threading.Event()

    def on_tf(msg: TFMessage) -> None:
        got_tf.append(msg)
        if got_js:
            done.set()

    def on_js(msg: JointState) -> None:
        got_js.append(msg)
        if got_tf:
            done.set()

    sub_node.create_subscription(TFMessage, "/tf", on_tf, TF_QOS)
    sub_node.create_subscription(JointState, "/humans/bodies/b0/joint_states", on_js, 10)
    tf_pub = pub_node.create_publisher(TFMessage, "/tf", TF_QOS)
    js_pub = pub_node.create_publisher(JointState, "/humans/bodies/b0/joint_states", 10)
    stamp_ns = 1_686_767_222_002_923_694

    def tick() -> None:
        # Keep publishing until both arrive: discovery takes a moment and volatile QoS drops
        # whatever is sent before the match.
        tf_pub.publish(_make_tf(stamp_ns))
        js_pub.publish(_make_joints())

    pub_node.create_timer(0.05, tick)
    executor = MultiThreadedExecutor(num_threads=2, context=ros_context)
    executor.add_node(pub_node)
    executor.add_node(sub_node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        assert done.wait(timeout=20.0), "no TFMessage/JointState received within 20 s"
        sockets = _udp_sockets_of_this_process()
    finally:
        executor.shutdown(timeout_sec=5.0)
        spinner.join(timeout=5.0)
        pub_node.destroy_node()
        sub_node.destroy_node()

    tf = got_tf[0].transforms[0]
    assert tf.header.frame_id == "world" and tf.child_frame_id == "aria_device"
    assert (tf.header.stamp.sec, tf.header.stamp.nanosec) == divmod(stamp_ns, 1_000_000_000)
    assert (tf.transform.translation.x, tf.transform.translation.z) == (1.0, 3.0)
    js = got_js[0]
    assert list(js.name) == JOINTS and js.header.frame_id == "body_0"
    assert list(js.position) == pytest.approx([0.1, -0.2, 0.3])

    # Loopback only. Every DDS listening port of this domain (RTPS well-known ports:
    # 7400 + 250 * domain + offset) is bound to 127.0.0.1, and no UDP socket is connected to a
    # remote host. (rmw_fastrtps's LOCALHOST range also opens unbound-peer send sockets on each
    # interface; with discovery confined to 127.0.0.1 they have nobody to send to: measured 0
    # packets on eth0 during this test.)
    domain = int(os.environ["ROS_DOMAIN_ID"])
    base = 7400 + 250 * domain
    dds_ports = [(a, p) for a, p, _ in sockets if base <= p < base + 250]
    assert dds_ports, f"no DDS listening socket in domain {domain}: {sockets}"
    assert all(a == "127.0.0.1" for a, _ in dds_ports), sockets
    assert all(r in ("0.0.0.0", "127.0.0.1") for _, _, r in sockets), sockets


def test_context_fixture_is_fresh(ros_context: object) -> None:
    """Each test gets its own initialised context (init/shutdown per test works twice)."""
    assert ros_context.ok()
    node = Node("egoallo_test_ctx", context=ros_context)
    try:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not node.get_node_names():
            time.sleep(0.05)
        assert "egoallo_test_ctx" in node.get_node_names()
    finally:
        node.destroy_node()
