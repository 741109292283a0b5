"""The gear pair's digital twin with its parameter file, and optionally the simulated rig.

    ros2 launch gear_vibration twin.launch.py                    # the twin, waiting for inputs
    ros2 launch gear_vibration twin.launch.py rig:=true          # plus the rig's 0 -> 5000 r/min run-up
    ros2 launch gear_vibration twin.launch.py params_file:=my.yaml

The twin subscribes to /rig/speed (r/min) and /rig/torque (N m) unless the params file says
otherwise, and publishes on /gear_vibration/prediction, /gear_vibration/summary and
/diagnostics. Needs the launch and launch_ros packages (apt: ros-jazzy-launch-ros; not on PyPI).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import ExecutableInPackage, FindPackageShare

PACKAGE = "gear_vibration"


def generate_launch_description() -> LaunchDescription:
    params_file = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument(
            "params_file", default_value=PathJoinSubstitution([FindPackageShare(PACKAGE), "config", "node.yaml"]),
            description="ROS parameters of the twin (ros__parameters under /gear_vibration)"),
        DeclareLaunchArgument("rig", default_value="false", description="also start the simulated test rig"),
        # The node's name is the params file's key (/gear_vibration).
        Node(package=PACKAGE, executable="twin_node", name="gear_vibration", output="screen",
             parameters=[params_file]),
        # The rig takes plain command-line options (no --ros-args), so it is started as a
        # process rather than a launch_ros Node, which always appends --ros-args.
        ExecuteProcess(cmd=[ExecutableInPackage(package=PACKAGE, executable="rig"), "--profile", "runup"],
                       output="screen", condition=IfCondition(LaunchConfiguration("rig"))),
    ])
