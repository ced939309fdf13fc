r"""
Start the ELIRL learner (``elirl_learner``) with the installed parameters.

    ros2 launch elirl_ros learner.launch.py [namespace:=robot1] \
        [params_file:=/path/to/learner.yaml] [knowledge_base:=/var/lib/elirl/kb] \
        [log_level:=info] [use_sim_time:=true] [managed:=true]

Launch arguments, each NAME:=VALUE:

namespace       the learner's namespace; every name but /diagnostics is relative, so
                its topics and services move under it (default: none)
params_file     parameters file (default: share/elirl_ros/config/learner.yaml; its
                ``/**`` key applies under any namespace)
knowledge_base  directory to persist to and resume from; '' = no persistence
                (default: '', or the params file's value when it sets one)
log_level       debug, info, warn, error or fatal (default: info)
use_sim_time    true: the learner's clock is /clock (a bag replayed with a clock,
                ``ros2 bag play --clock``; default: false)
managed         true: the managed (lifecycle) learner ``managed_learner``, which starts
                unconfigured and is driven by ``ros2 lifecycle set`` or a lifecycle
                manager (configure, activate, ...); default: false, the plain learner

The learner exits on SIGINT after its running fit finishes (and saves when
persistent); launch then ends with it.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue


def generate_launch_description():
    """Return the launch description: six arguments and the learner node."""
    default_params = os.path.join(get_package_share_directory('elirl_ros'), 'config',
                                  'learner.yaml')
    namespace = LaunchConfiguration('namespace')
    params_file = LaunchConfiguration('params_file')
    knowledge_base = LaunchConfiguration('knowledge_base')
    log_level = LaunchConfiguration('log_level')
    sim_time = {'use_sim_time': ParameterValue(LaunchConfiguration('use_sim_time'),
                                               value_type=bool)}
    has_kb = PythonExpression(["'", knowledge_base, "' != ''"])
    executable = PythonExpression(["'managed_learner' if '", LaunchConfiguration('managed'),
                                   "'.lower() in ('true', '1') else 'learner'"])

    def learner(condition, parameters):
        return Node(package='elirl_ros', executable=executable, name='elirl_learner',
                    namespace=namespace, parameters=parameters, output='screen',
                    emulate_tty=False, ros_arguments=['--log-level', log_level],
                    condition=condition)

    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='',
                              description="the learner's namespace (default: none)"),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameters file (default: the installed '
                                          'config/learner.yaml)'),
        DeclareLaunchArgument('knowledge_base', default_value='',
                              description="knowledge-base directory; '' = the params "
                                          "file's value (none by default)"),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='debug, info, warn, error or fatal'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='true: use /clock (a bag played with --clock)'),
        DeclareLaunchArgument('managed', default_value='false',
                              description='true: the managed (lifecycle) learner, started '
                                          'unconfigured'),
        # knowledge_base given: it overrides the params file; not given: the file decides
        learner(IfCondition(has_kb), [params_file, {'knowledge_base': knowledge_base},
                                      sim_time]),
        learner(UnlessCondition(has_kb), [params_file, sim_time]),
    ])
