"""Launch mcloc_node (a managed node) with a parameters file.

    ros2 launch mcloc_ros mcloc.launch.py params_file:=/path/to/mcloc.yaml namespace:=robot1 use_sim_time:=true

Arguments:
    params_file   parameters YAML (default: share/mcloc_ros/config/mcloc.yaml; its
                  '/**/mcloc_node' key matches the node in any namespace)
    namespace     namespace of the node and of its relative topics (image, camera_info,
                  prior_pose, odom, initialpose, ~/pose, ...)
    use_sim_time  use /clock (e.g. while a bag plays with --clock)
    autostart     the node configures and activates itself (true); false when a lifecycle
                  manager (e.g. nav2_lifecycle_manager with 'mcloc_node' in node_names) does it
    use_respawn   restart the node if it exits (respawn_delay 2 s), as in nav2_bringup
    log_level     rcutils log level of the node (debug, info, warn, error, fatal)

Middleware: when neither FASTDDS_DEFAULT_PROFILES_FILE nor FASTRTPS_DEFAULT_PROFILES_FILE is
set, the node gets share/mcloc_ros/config/fastdds.xml (an 8 MB shared-memory segment: FastDDS's
default 512 kB loses almost every image of 640x480 rgb8 or larger). The camera's publisher needs
the same profile (export it before launching the camera driver).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description() -> LaunchDescription:
    share = get_package_share_directory("mcloc_ros")
    default_params = os.path.join(share, "config", "mcloc.yaml")
    middleware = []  # the package's FastDDS profile, unless the user has chosen one
    if not (os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")):
        middleware.append(SetEnvironmentVariable("FASTDDS_DEFAULT_PROFILES_FILE",
                                                 os.path.join(share, "config", "fastdds.xml")))
    params_file = LaunchConfiguration("params_file")
    namespace = LaunchConfiguration("namespace")
    use_sim_time = LaunchConfiguration("use_sim_time")
    autostart = LaunchConfiguration("autostart")
    use_respawn = LaunchConfiguration("use_respawn")
    log_level = LaunchConfiguration("log_level")
    return LaunchDescription([
        *middleware,
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="parameters YAML of mcloc_node"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node and its topics"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="use /clock"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="configure and activate by itself (false under a lifecycle manager)"),
        DeclareLaunchArgument("use_respawn", default_value="false", description="respawn the node if it exits"),
        DeclareLaunchArgument("log_level", default_value="info", description="log level"),
        Node(
            package="mcloc_ros",
            executable="mcloc_node",
            name="mcloc_node",
            namespace=namespace,
            output="screen",
            emulate_tty=True,
            respawn=use_respawn,
            respawn_delay=2.0,
            arguments=["--ros-args", "--log-level", log_level],
            parameters=[params_file, {"use_sim_time": ParameterValue(use_sim_time, value_type=bool),
                                      "autostart": ParameterValue(autostart, value_type=bool)}],
        ),
    ])
