"""Launch motpose_node as a managed (lifecycle) node.

    ros2 launch motpose motpose.launch.py image:=/camera/color/image_raw \
        camera_info:=/camera/color/camera_info namespace:=perception

Arguments (`ros2 launch motpose motpose.launch.py --show-args`):
- `params_file`: the node's parameters, default the installed config/node.yaml;
- `image`, `camera_info`: the input topics (remaps of the node's `image` and `camera_info`);
- `namespace`, `node_name`: where the node and its `~/` outputs live;
- `autostart`: configure and activate at start (as config/node.yaml's `autostart`, default true);
  false leaves the node unconfigured for a lifecycle manager (`ros2 lifecycle set ...`);
- `log_level`: the node's log level.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """The launch arguments and the LifecycleNode running `motpose_node` with them."""
    arguments = [
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare("motpose"), "config", "node.yaml"]),
            description="parameters file of motpose_node"),
        DeclareLaunchArgument("image", default_value="image", description="input image topic"),
        DeclareLaunchArgument("camera_info", default_value="camera_info",
                              description="input camera_info topic"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        DeclareLaunchArgument("node_name", default_value="motpose_node", description="name of the node"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="configure and activate at start "
                                          "(false: wait for a lifecycle manager)"),
        DeclareLaunchArgument("log_level", default_value="info", description="log level of the node"),
    ]
    node = LifecycleNode(
        package="motpose",
        executable="motpose_node",
        name=LaunchConfiguration("node_name"),
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"), {"autostart": LaunchConfiguration("autostart")}],
        remappings=[("image", LaunchConfiguration("image")),
                    ("camera_info", LaunchConfiguration("camera_info"))],
        arguments=["--ros-args", "--log-level", LaunchConfiguration("log_level")],
        output="screen",
    )
    return LaunchDescription([*arguments, node])
