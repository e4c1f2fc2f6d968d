"""
Launch the plant simulator, the controller and the trajectory publisher.

    ros2 launch redpar_ros redpar.launch.py
    ros2 launch redpar_ros redpar.launch.py mode:=lockstep strategy:=smc duration:=3.4
    ros2 launch redpar_ros redpar.launch.py controller_params:=/path/to/my_gains.yaml
    ros2 launch redpar_ros redpar.launch.py record:=run.mcap
    ros2 launch redpar_ros redpar.launch.py rt_priority:=10

Each node spins rclpy's EventsExecutor. ``rt_priority:=N`` (N >= 1) runs the
plant and the controller with SCHED_FIFO priority N and the trajectory
publisher with N - 1 (nice -10 / -5 where SCHED_FIFO is not permitted; see
docs/realtime.md), like ``redpar-bringup --rt-priority N``; the recorder keeps
the normal policy.

Each node reads its params file (by default the package's share/config/<node>.yaml),
then the launch arguments as overrides. In lockstep every node runs on the
plant's /clock (use_sim_time) and the trajectory starts at sim time 0, so that
the run equals ``redpar-sim``'s. With ``record:=FILE`` the plant's step 0 (and in
real time the trajectory's time line and the controller's first answer) waits
for the recorder's readers (``wait_for_subscribers``), and a recorder that exits
ends the launch. In real time the motion starts only ``start_delay`` after the
controller's first answer (the trajectory publisher's ``wait_for_controller``).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, Shutdown
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

NODES = {'plant_simulator': 'plant_params', 'controller': 'controller_params',
         'trajectory_publisher': 'trajectory_params'}


def generate_launch_description():
    """Launch arguments, one Node action per node, and the recorder on request."""
    config = os.path.join(get_package_share_directory('redpar_ros'), 'config')
    mode = LaunchConfiguration('mode')
    record = LaunchConfiguration('record')
    lockstep = PythonExpression(["'", mode, "' == 'lockstep'"])
    arguments = [
        DeclareLaunchArgument('mode', default_value='realtime',
                              choices=['realtime', 'lockstep'],
                              description='plant mode; lockstep runs every node on /clock'),
        DeclareLaunchArgument('strategy', default_value='idc',
                              choices=['gpc', 'idc', 'smc'], description='control law'),
        DeclareLaunchArgument('duration', default_value='0.0',
                              description='simulated seconds, then the plant exits (0: run)'),
        DeclareLaunchArgument('start_delay', default_value='1.0',
                              description='real time: rest before the motion [s]'),
        DeclareLaunchArgument('record', default_value='',
                              description='MCAP file to record to (empty: no recording)'),
        DeclareLaunchArgument('rt_priority', default_value='0',
                              description='SCHED_FIFO priority of the plant and the controller '
                                          '(trajectory publisher: one less); 0: normal'),
    ] + [DeclareLaunchArgument(arg, default_value=os.path.join(config, f'{name}.yaml'),
                               description=f'params file of {name}')
         for name, arg in NODES.items()]
    recording = ["'", record, "' != ''"]
    real_time_wait = PythonExpression(
        ['2 if ', *recording, " and '", mode, "' != 'lockstep' else 0"])
    overrides = {
        # with record:=FILE the plant's step 0 waits for the controller's and the
        # recorder's readers, and in real time the trajectory's time line and the
        # controller's first answer too (wait_for_subscribers, as redpar-bringup
        # --record): the file has the whole run
        'plant_simulator': {'mode': mode, 'duration': LaunchConfiguration('duration'),
                            'wait_for_subscribers': PythonExpression(
                                ['2 if ', *recording, ' else 0'])},
        'controller': {'strategy': LaunchConfiguration('strategy'),
                       'wait_for_subscribers': real_time_wait},
        'trajectory_publisher': {
            'start_delay': PythonExpression(
                ["0.0 if '", mode, "' == 'lockstep' else ", LaunchConfiguration('start_delay')]),
            'wait_for_subscribers': real_time_wait,
            # real time: the motion only once the controller answers (no effect on /clock)
            'wait_for_controller': 'controller'},
    }
    prio = LaunchConfiguration('rt_priority')
    # $REDPAR_RT_PRIORITY of each node ("N:NICE", "0": normal; redpar_ros.nodes.common)
    priority = {name: PythonExpression([
        "'%d:%d' % (max(int(", prio, ') - ', str(less), ', 1), ', str(nice), ') if int(', prio,
        ") > 0 else '0'"]) for name, less, nice in (('plant_simulator', 0, -10),
                                                    ('controller', 0, -10),
                                                    ('trajectory_publisher', 1, -5))}
    nodes = [Node(package='redpar_ros', executable=name, name=name, output='screen',
                  emulate_tty=True, parameters=[LaunchConfiguration(arg),
                                                {**overrides[name], 'use_sim_time': lockstep}],
                  additional_env={'REDPAR_RT_PRIORITY': priority[name]})
             for name, arg in NODES.items()]
    # the recorder is required (launch's on_exit=Shutdown()): the nodes wait for it, so a
    # recorder that exits (it cannot write its file) ends the launch, as in redpar-bringup
    nodes.append(Node(package='redpar_ros', executable='recorder', name='recorder',
                      output='screen', parameters=[{'output': record, 'use_sim_time': lockstep}],
                      condition=IfCondition(PythonExpression(recording)),
                      on_exit=Shutdown(reason='the recorder exited: the nodes wait for it')))
    return LaunchDescription(arguments + nodes)
