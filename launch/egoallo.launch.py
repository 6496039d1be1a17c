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

"""Launch the egoallo_ros nodes as three processes (real ROS 2 installs; PyPI has no launch).

`ros2 launch egoallo_ros egoallo.launch.py [params_file:=...] [namespace:=...] [body_id:=...]
[world_frame:=...] [use_sim_time:=true] [one_process:=true]`
With one_process:=true it starts `egoallo_bringup` instead (two processes: the pose node in
its own, the estimator and image nodes on one executor).

The arguments reach the nodes as `/**` parameters (launch_ros writes them so, and the bringup
gets them as plain `-p name:=value`), so they apply under any namespace: a node-name prefix
(`egoallo_estimator:body_id:=...`) would not match `/<namespace>/egoallo_estimator` and would be
ignored. config/egoallo.yaml uses `/**/<node>` keys for the same reason. The REP-155 topics
(`/humans/bodies/...`), `/tf` and `/diagnostics` stay absolute; everything else (the CPF
stream, hand observations, teleop topics) moves into the namespace.
"""

# isort: skip_file  (isort takes the repo's launch/ folder for the launch package)
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    """Three nodes sharing one params file; namespace, body id, world frame and sim time."""
    default_params = os.path.join(get_package_share_directory("egoallo_ros"), "config",
                                  "egoallo.yaml")
    params = LaunchConfiguration("params_file")
    namespace = LaunchConfiguration("namespace")
    body_id = LaunchConfiguration("body_id")
    world_frame = LaunchConfiguration("world_frame")
    use_sim_time = LaunchConfiguration("use_sim_time")
    one = LaunchConfiguration("one_process")
    sim_time = {"use_sim_time": ParameterValue(use_sim_time, value_type=bool)}
    frames = {"world_frame": world_frame, **sim_time}
    nodes = [
        Node(package="egoallo_ros", executable="pose_node", name="egoallo_pose",
             namespace=namespace, parameters=[params, frames], output="screen",
             condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="estimator_node", name="egoallo_estimator",
             namespace=namespace, parameters=[params, {"body_id": body_id, **frames}],
             output="screen", condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="image_node", name="egoallo_image",
             namespace=namespace, parameters=[params, sim_time], output="screen",
             condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="egoallo_bringup",  # no name: it would rename all
             namespace=namespace,
             arguments=["--ros-args", "--params-file", params,
                        "-p", ["body_id:=", body_id],
                        "-p", ["world_frame:=", world_frame],
                        "-p", ["use_sim_time:=", use_sim_time]],
             output="screen", condition=IfCondition(one)),
    ]
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="Node parameters (config/egoallo.yaml)."),
        DeclareLaunchArgument("namespace", default_value="",
                              description="Namespace of the nodes (e.g. one per wearer)."),
        DeclareLaunchArgument("body_id", default_value="wearer",
                              description="REP-155 body id."),
        DeclareLaunchArgument("world_frame", default_value="world",
                              description="Fixed frame of the poses and every output."),
        DeclareLaunchArgument("use_sim_time", default_value="false",
                              description="Follow /clock (a replayed bag) instead of wall time."),
        DeclareLaunchArgument("one_process", default_value="false",
                              description="Run egoallo_bringup (two processes) instead of three."),
        *nodes,
    ])
