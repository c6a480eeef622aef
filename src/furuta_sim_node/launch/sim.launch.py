"""The simulator alone, in place of the real pendulum (full ROS 2 install):

    ros2 launch furuta_sim_node sim.launch.py [sim_params:=FILE] [mode:=realtime]
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("furuta_sim_node")
    return LaunchDescription([
        DeclareLaunchArgument("sim_params", default_value=os.path.join(share, "config", "sim.yaml")),
        DeclareLaunchArgument("mode", default_value="realtime"),
        Node(package="furuta_sim_node", executable="furuta_sim", name="furuta_sim",
             parameters=[LaunchConfiguration("sim_params"), {"mode": LaunchConfiguration("mode")}]),
    ])
