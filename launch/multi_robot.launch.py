r"""
Start one ELIRL learner per robot namespace (two robots, two learners).

    ros2 launch elirl_ros multi_robot.launch.py [robots:=robot1,robot2] \
        [knowledge_base_root:=/var/lib/elirl] [params_file:=...] [log_level:=info] \
        [use_sim_time:=true]

Design: a learner's shared basis L is learned from every task it hears, so one
learner serves one *family* of tasks that should share L. This example starts one
learner per namespace (``/robot1/elirl_learner``, ``/robot2/elirl_learner``), each
with its own topics (``/robot1/tasks``, ``/robot1/demonstrations``, ...), services
and, with ``knowledge_base_root`` set, its own knowledge base
``<root>/<robot>``: robots whose tasks differ (other feature spaces, other
families) learn independently. Robots that should *share* L instead publish into
one learner's namespace: start ``learner.launch.py namespace:=fleet`` and remap each
robot's publishers (``-r tasks:=/fleet/tasks -r demonstrations:=/fleet/demonstrations``);
task ids must then be unique across the robots.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _learners(context):
    robots = [r.strip() for r in LaunchConfiguration('robots').perform(context).split(',')
              if r.strip()]
    if not robots:
        raise ValueError("robots must name at least one namespace, e.g. robots:=robot1,robot2")
    root = LaunchConfiguration('knowledge_base_root').perform(context)
    params_file = LaunchConfiguration('params_file').perform(context)
    log_level = LaunchConfiguration('log_level').perform(context)
    sim_time = LaunchConfiguration('use_sim_time').perform(context).strip().lower()
    if sim_time not in ('true', 'false'):
        raise ValueError(f'use_sim_time must be true or false; got {sim_time!r}')
    nodes = []
    for robot in robots:
        parameters = [params_file, {'use_sim_time': sim_time == 'true'}]
        if root:
            parameters.append({'knowledge_base': os.path.join(root, robot)})
        nodes.append(Node(package='elirl_ros', executable='learner', name='elirl_learner',
                          namespace=robot, parameters=parameters, output='screen',
                          ros_arguments=['--log-level', log_level]))
    return nodes


def generate_launch_description():
    """Return the launch description: one learner per name in ``robots``."""
    default_params = os.path.join(get_package_share_directory('elirl_ros'), 'config',
                                  'learner.yaml')
    return LaunchDescription([
        DeclareLaunchArgument('robots', default_value='robot1,robot2',
                              description='comma-separated robot namespaces'),
        DeclareLaunchArgument('knowledge_base_root', default_value='',
                              description="each learner persists to <root>/<robot>; '' = "
                                          'no persistence'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameters file for every learner'),
        DeclareLaunchArgument('log_level', default_value='info',
                              description='debug, info, warn, error or fatal'),
        DeclareLaunchArgument('use_sim_time', default_value='false',
                              description='true: every learner uses /clock (a bag played '
                                          'with --clock)'),
        OpaqueFunction(function=_learners),
    ])
