"""
Launch the tip-over monitor beside a robot's controller.

    ros2 launch tosm_monitor tosm_monitor.launch.py robot:=tiago_dual namespace:=robot1

Arguments: ``robot`` (a bundled robot: its ``config/params/<robot>.yaml`` is the default
``params_file``), ``params_file`` (any parameters file; the bundled ones are keyed ``/**`` so
they apply under any namespace), ``namespace``, ``use_sim_time``, ``lifecycle`` (``true``:
the managed ``tosm_monitor_lifecycle_node``, which starts unconfigured until a lifecycle
manager or ``ros2 lifecycle set`` brings it up).  ``launch`` and
``launch_ros`` come with a ROS 2 install (not on PyPI: ``test/test_launch_file.py`` checks
that everything named here exists).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import LifecycleNode, Node
from launch_ros.descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    """Return the monitor node (plain or managed) with its robot's parameters, in a namespace."""
    robot = LaunchConfiguration('robot')
    parameters = [LaunchConfiguration('params_file'),
                  {'use_sim_time': ParameterValue(LaunchConfiguration('use_sim_time'),
                                                  value_type=bool)}]
    default_params = PathJoinSubstitution(
        [FindPackageShare('tosm_monitor'), 'config', 'params', [robot, '.yaml']])
    return LaunchDescription([
        DeclareLaunchArgument('robot', default_value='reference_dual_arm',
                              description='bundled robot whose params file is the default'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameters file of the monitor'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of the monitor node'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='use /clock (simulation) time'),
        DeclareLaunchArgument('lifecycle', default_value='false',
                              description='run the managed (lifecycle) node instead'),
        Node(package='tosm_monitor', executable='tosm_monitor_node', name='tosm_monitor',
             namespace=LaunchConfiguration('namespace'), output='screen',
             parameters=parameters, condition=UnlessCondition(LaunchConfiguration('lifecycle'))),
        LifecycleNode(package='tosm_monitor', executable='tosm_monitor_lifecycle_node',
                      name='tosm_monitor', namespace=LaunchConfiguration('namespace'),
                      output='screen', parameters=parameters,
                      condition=IfCondition(LaunchConfiguration('lifecycle'))),
    ])
