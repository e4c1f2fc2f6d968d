"""Launch the plant simulator, the controller and the trajectory publisher.

    ros2 launch redpar_ros redpar.launch.py
    ros2 launch redpar_ros redpar.launch.py mode:=lockstep strategy:=smc duration:=3.4
    ros2 launch redpar_ros redpar.launch.py controller_params:=/path/to/my_gains.yaml
    ros2 launch redpar_ros redpar.launch.py record:=run.mcap

Each node reads its params file (by default the package's share/config/<node>.yaml),
then the launch arguments as overrides. In lockstep every node runs on the
plant's /clock (use_sim_time) and the trajectory starts at sim time 0, so that
the run equals ``redpar-sim``'s.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

NODES = {"plant_simulator": "plant_params", "controller": "controller_params",
         "trajectory_publisher": "trajectory_params"}


def generate_launch_description():
    """Launch arguments, one Node action per node, and the recorder on request."""
    config = os.path.join(get_package_share_directory("redpar_ros"), "config")
    mode = LaunchConfiguration("mode")
    record = LaunchConfiguration("record")
    lockstep = PythonExpression(["'", mode, "' == 'lockstep'"])
    arguments = [
        DeclareLaunchArgument("mode", default_value="realtime",
                              choices=["realtime", "lockstep"],
                              description="plant mode; lockstep runs every node on /clock"),
        DeclareLaunchArgument("strategy", default_value="idc",
                              choices=["gpc", "idc", "smc"], description="control law"),
        DeclareLaunchArgument("duration", default_value="0.0",
                              description="simulated seconds, then the plant exits (0: run)"),
        DeclareLaunchArgument("start_delay", default_value="1.0",
                              description="real time: rest before the motion [s]"),
        DeclareLaunchArgument("record", default_value="",
                              description="MCAP file to record to (empty: no recording)"),
    ] + [DeclareLaunchArgument(arg, default_value=os.path.join(config, f"{name}.yaml"),
                               description=f"params file of {name}")
         for name, arg in NODES.items()]
    overrides = {
        "plant_simulator": {"mode": mode, "duration": LaunchConfiguration("duration")},
        "controller": {"strategy": LaunchConfiguration("strategy")},
        "trajectory_publisher": {"start_delay": PythonExpression(
            ["0.0 if '", mode, "' == 'lockstep' else ", LaunchConfiguration("start_delay")])},
    }
    nodes = [Node(package="redpar_ros", executable=name, name=name, output="screen",
                  emulate_tty=True, parameters=[LaunchConfiguration(arg),
                                                {**overrides[name], "use_sim_time": lockstep}])
             for name, arg in NODES.items()]
    nodes.append(Node(package="redpar_ros", executable="recorder", name="recorder",
                      output="screen", parameters=[{"output": record, "use_sim_time": lockstep}],
                      condition=IfCondition(PythonExpression(["'", record, "' != ''"]))))
    return LaunchDescription(arguments + nodes)
