"""Launch the egoallo_ros nodes as three processes (real ROS 2 installs; PyPI has no launch).

`ros2 launch egoallo_ros egoallo.launch.py [params_file:=...] [body_id:=...] [world_frame:=...]
[one_process:=true]`
With one_process:=true it starts `egoallo_bringup` instead (all nodes, one executor).
"""

# isort: skip_file  (isort takes the repo's launch/ folder for the launch package)
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    """Three nodes sharing one params file; the body id and the world frame as arguments."""
    default_params = os.path.join(get_package_share_directory("egoallo_ros"), "config",
                                  "egoallo.yaml")
    params = LaunchConfiguration("params_file")
    body_id = LaunchConfiguration("body_id")
    world_frame = LaunchConfiguration("world_frame")
    one = LaunchConfiguration("one_process")
    overrides = {"body_id": body_id, "world_frame": world_frame}
    nodes = [
        Node(package="egoallo_ros", executable="pose_node", name="egoallo_pose",
             parameters=[params, {"world_frame": world_frame}], output="screen",
             condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="estimator_node", name="egoallo_estimator",
             parameters=[params, overrides], output="screen", condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="image_node", name="egoallo_image",
             parameters=[params], output="screen", condition=UnlessCondition(one)),
        Node(package="egoallo_ros", executable="egoallo_bringup",  # no name: it would rename all
             arguments=["--ros-args", "--params-file", params,
                        "-p", ["egoallo_estimator:body_id:=", body_id],
                        "-p", ["egoallo_estimator:world_frame:=", world_frame],
                        "-p", ["egoallo_pose:world_frame:=", world_frame]],
             output="screen", condition=IfCondition(one)),
    ]
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="Node parameters (config/egoallo.yaml)."),
        DeclareLaunchArgument("body_id", default_value="wearer",
                              description="REP-155 body id."),
        DeclareLaunchArgument("world_frame", default_value="world",
                              description="Fixed frame of the poses and every output."),
        DeclareLaunchArgument("one_process", default_value="false",
                              description="Run egoallo_bringup instead of three processes."),
        *nodes,
    ])
