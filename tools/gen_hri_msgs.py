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
PyPI has no ``hri_msgs`` wheel. Only ``IdsList`` is generated, with the definition of
ros4hri/hri_msgs (Apache-2.0); a real install uses ``ros-jazzy-hri-msgs`` instead. The build
is `tools/gen_tf2_msgs.py`'s (same wheels, same stamp check, idempotent).

Usage: ``python3 tools/gen_hri_msgs.py [VENV] [--force] [--jobs N] [--no-install]``
"""

from __future__ import annotations

import sys

from gen_tf2_msgs import main, MsgPackage

HRI_MSGS = MsgPackage(
    name="hri_msgs",
    package_xml="""<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd"
  schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hri_msgs</name>
  <version>2.0.0</version>
  <description>ROS4HRI messages, the IdsList subset (generated locally by egoallo_ros
    tools/gen_hri_msgs.py because PyPI has no hri_msgs wheel; definition as in
    ros4hri/hri_msgs).</description>
  <maintainer email="noreply@example.com">egoallo_ros</maintainer>
  <license>Apache-2.0</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>std_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
""",
    cmakelists="""cmake_minimum_required(VERSION 3.16)
project(hri_msgs)
find_package(ament_cmake REQUIRED)
find_package(std_msgs REQUIRED)
find_package(rosidl_default_generators REQUIRED)
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/IdsList.msg"
  DEPENDENCIES std_msgs
)
ament_export_dependencies(rosidl_default_runtime)
ament_package()
""",
    msgs={"IdsList.msg": (
        "# A list of the IDs of the currently tracked faces, bodies, voices or persons.\n"
        "std_msgs/Header header\n"
        "string[] ids\n")},
    verify_code=(
        "import hri_msgs.msg as m;"
        "x = m.IdsList(ids=['wearer']);"
        "from rclpy.serialization import serialize_message, deserialize_message;"
        "assert deserialize_message(serialize_message(x), m.IdsList).ids == ['wearer']"
    ),
)

if __name__ == "__main__":
    sys.exit(main(package=HRI_MSGS))
