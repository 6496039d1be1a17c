#!/usr/bin/env python3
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
Generate and install the ``hri_msgs`` (ROS4HRI) message subset this package uses into a venv.

Why: the estimator publishes ``/humans/bodies/tracked`` (``hri_msgs/IdsList``, REP-155), and
PyPI has no ``hri_msgs`` wheel. Only ``IdsList`` is generated, from
``egoallo_ros/assets/msg/IdsList.msg`` (ros4hri/hri_msgs' definition, Apache-2.0), the file
`io/ros_convert.py` registers into rosbags' typestore, so both type systems read one
definition; a real install uses ``ros-jazzy-hri-msgs`` instead. The build is
`tools/gen_msgs.py`'s (same template, same stamp check, idempotent).

Usage: ``python3 tools/gen_hri_msgs.py [VENV] [--force] [--jobs N] [--no-install]``
"""

from __future__ import annotations

from pathlib import Path
import sys

from gen_msgs import main, MsgPackage

IDS_LIST = Path(__file__).resolve().parents[1] / "egoallo_ros" / "assets" / "msg" / "IdsList.msg"

HRI_MSGS = MsgPackage(
    name="hri_msgs",
    version="2.0.0",
    description="ROS4HRI messages, the IdsList subset (generated locally by egoallo_ros\n"
                "    tools/gen_hri_msgs.py because PyPI has no hri_msgs wheel; definition as in\n"
                "    ros4hri/hri_msgs).",
    license_id="Apache-2.0",
    depends=("std_msgs",),
    msgs={"IdsList.msg": IDS_LIST.read_text()},
    verify_code=(
        "import hri_msgs.msg as m;"
        "x = m.IdsList(ids=['wearer']);"
        "from rclpy.serialization import serialize_message, deserialize_message;"
        "assert deserialize_message(serialize_message(x), m.IdsList).ids == ['wearer']"
    ),
)

if __name__ == "__main__":
    sys.exit(main(HRI_MSGS))
