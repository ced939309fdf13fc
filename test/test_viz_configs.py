"""
The viewer configurations the package installs load and show what the learner publishes.

``config/reward_map.rviz`` (RViz 2) and ``config/foxglove_layout.json`` (Foxglove) are
checked against the interface table (``elirl_ros.interfaces``: topic names, the
reward map's QoS) and the parameter table (the learner's default ``frame_id``), so a
renamed topic or a changed QoS fails here rather than in a viewer. Both launch files
declare ``use_sim_time`` (``test_ros2cli.py`` asks the real ``ros2 launch``).
"""

import ast
import json
from pathlib import Path

import yaml

from elirl_ros import interfaces
from elirl_ros.engine.parameters import PARAMETERS

REPO = Path(__file__).resolve().parents[1]
_DURABILITY = {'transient_local': 'Transient Local', 'volatile': 'Volatile'}


def test_rviz_config_shows_the_reward_map_as_the_learner_publishes_it():
    doc = yaml.safe_load((REPO / 'config' / 'reward_map.rviz').read_text())
    manager = doc['Visualization Manager']
    maps = [d for d in manager['Displays'] if d['Class'] == 'rviz_default_plugins/Map']
    assert len(maps) == 1 and maps[0]['Enabled'] is True
    topic, qos = maps[0]['Topic'], interfaces.qos('reward_map')
    assert topic['Value'] == '/' + interfaces.topic('reward_map').name
    assert topic['Durability Policy'] == _DURABILITY[qos.durability]
    assert topic['Depth'] == qos.depth and topic['Reliability Policy'] == 'Reliable'
    assert manager['Global Options']['Fixed Frame'] == PARAMETERS['frame_id'].default
    assert all(d['Class'].startswith('rviz_default_plugins/') for d in manager['Displays'])


def _panels(layout):
    if isinstance(layout, str):
        return [layout]
    return _panels(layout['first']) + _panels(layout['second'])


def test_foxglove_layout_panels_exist_and_name_the_learners_topics():
    doc = json.loads((REPO / 'config' / 'foxglove_layout.json').read_text())
    panels = _panels(doc['layout'])
    assert sorted(panels) == sorted(doc['configById'])        # every panel shown, and only those
    three_d = doc['configById']['3D!rewardmap']
    assert three_d['topics']['/reward_map']['visible'] is True
    assert three_d['followTf'] == PARAMETERS['frame_id'].default
    named = {c.get('topicPath') or c.get('topicToRender') for c in doc['configById'].values()}
    named.discard(None)
    known = {'/' + t.name for t in interfaces.TOPICS.values()} | {'/diagnostics'}
    assert named <= known and {'/task_rewards', '/rejections', '/diagnostics'} <= named


def test_both_launch_files_declare_use_sim_time():
    for name in ('learner.launch.py', 'multi_robot.launch.py'):
        tree = ast.parse((REPO / 'launch' / name).read_text())
        declared = {node.args[0].value for node in ast.walk(tree)
                    if isinstance(node, ast.Call) and getattr(node.func, 'id', '')
                    == 'DeclareLaunchArgument'}
        assert 'use_sim_time' in declared, name


def test_setup_installs_the_viewer_configs():
    setup = (REPO / 'setup.py').read_text()
    assert "glob('config/*.rviz')" in setup and "glob('config/*.json')" in setup
