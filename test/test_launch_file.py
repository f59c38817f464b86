"""
The launch file and the RViz config, without ``launch`` or RViz (not on PyPI).

The launch file read with ``ast``: its arguments, the node's package, executable and name,
the params files its default names for every bundled robot, and its installation by
``setup.py``.  The RViz config: its displays draw the node's outputs, of their types, with
their QoS (the README's topic table).
"""

import ast
from pathlib import Path
import re

from node_helpers import readme_topic_table
from tosm_monitor.core.robot import load_robot_config
from tosm_monitor.offline.replay import bundled_robots
from tosm_monitor.ros.parameters import load_params_file, parameter_table
import yaml

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / 'launch' / 'tosm_monitor.launch.py'


def _calls(name: str) -> list:
    """Return the keyword arguments (literal values, or the source text) of calls to ``name``."""
    source = LAUNCH.read_text()
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and getattr(node.func, 'id', None) == name:
            args = {}
            for keyword in node.keywords:
                try:
                    args[keyword.arg] = ast.literal_eval(keyword.value)
                except ValueError:
                    args[keyword.arg] = ast.get_source_segment(source, keyword.value)
            args['_positional'] = [ast.literal_eval(a) for a in node.args
                                   if isinstance(a, ast.Constant)]
            found.append(args)
    return found


def test_the_node_it_starts_is_installed():
    """The plain node unless ``lifecycle``, the managed one if it: both installed."""
    scripts = re.findall(r"'(\w+) = tosm_monitor\.[\w.]+:main\w*'",
                         (ROOT / 'setup.py').read_text())
    source = LAUNCH.read_text()
    assert "parameters = [LaunchConfiguration('params_file')" in source
    assert "'use_sim_time'" in source
    for call, executable, condition in (
            ('Node', 'tosm_monitor_node', "UnlessCondition(LaunchConfiguration('lifecycle'))"),
            ('LifecycleNode', 'tosm_monitor_lifecycle_node',
             "IfCondition(LaunchConfiguration('lifecycle'))")):
        (node,) = _calls(call)
        assert node['package'] == 'tosm_monitor' == re.search(
            r'<name>(\w+)</name>', (ROOT / 'package.xml').read_text()).group(1)
        assert node['executable'] == executable and executable in scripts
        assert node['name'] == 'tosm_monitor'
        assert "LaunchConfiguration('namespace')" in node['namespace']
        assert node['parameters'] == 'parameters'
        assert node['condition'] == condition


def test_its_arguments_are_declared_and_used():
    declared = {call['_positional'][0]: call for call in _calls('DeclareLaunchArgument')}
    assert set(declared) == {'robot', 'params_file', 'namespace', 'use_sim_time', 'lifecycle'}
    used = set(re.findall(r"LaunchConfiguration\('(\w+)'\)", LAUNCH.read_text()))
    assert used == set(declared)
    assert declared['robot']['default_value'] in bundled_robots()
    assert declared['use_sim_time']['default_value'] == 'false'
    assert declared['lifecycle']['default_value'] == 'false'


def test_the_default_params_file_of_every_bundled_robot_applies():
    source = LAUNCH.read_text()
    assert "'config', 'params', [robot, '.yaml']" in source
    for robot in bundled_robots():
        path = ROOT / 'config' / 'params' / f'{robot}.yaml'
        if not path.exists():
            continue
        values = load_params_file(path)                 # '/**' applies to the node
        assert values['robot_config'] == robot
        table = parameter_table(load_robot_config(
            ROOT / 'config' / 'robots' / f'{robot}.yaml'))
        assert set(values) <= set(table) | {'use_sim_time'}, robot
    assert (ROOT / 'config' / 'params' / 'reference_dual_arm.yaml').exists()


def test_it_is_installed_into_the_share_folder():
    assert "config_data_files('launch')" in (ROOT / 'setup.py').read_text()
    package = (ROOT / 'package.xml').read_text()
    assert '<exec_depend>launch_ros</exec_depend>' in package


# RViz2 display classes and the message types they draw
RVIZ_TYPES = {'rviz_default_plugins/MarkerArray': 'visualization_msgs/MarkerArray',
              'rviz_default_plugins/Marker': 'visualization_msgs/Marker',
              'rviz_default_plugins/PointStamped': 'geometry_msgs/PointStamped'}


def _readme_topics() -> dict:
    """Return {topic: (type, QoS)} of the README's node topic table (``~`` = /tosm_monitor)."""
    return {topic.replace('~', '/tosm_monitor'): row
            for topic, row in readme_topic_table().items()}


def test_the_rviz_config_draws_the_node_outputs_with_their_qos():
    config = yaml.safe_load((ROOT / 'config' / 'rviz' / 'tosm_monitor.rviz').read_text())
    displays = config['Visualization Manager']['Displays']
    outputs = _readme_topics()
    drawn = {}
    for display in displays:
        if display['Class'] not in RVIZ_TYPES:
            continue
        topic = display['Topic']
        kind, qos = outputs[topic['Value']]
        assert kind == RVIZ_TYPES[display['Class']], topic['Value']
        assert topic['Reliability Policy'].lower() in qos and \
            topic['Durability Policy'].lower() in qos, topic['Value']
        drawn[display['Name']] = topic['Value']
    assert set(drawn.values()) == {'/tosm_monitor/markers', '/tosm_monitor/critical_axis',
                                   '/tosm_monitor/zmp'}
    assert config['Visualization Manager']['Global Options']['Fixed Frame'] == \
        load_robot_config(ROOT / 'config' / 'robots' / 'reference_dual_arm.yaml').base_frame
