"""The package's layers: each imports only those before it, and the pure ones no ROS at all."""

import ast
from pathlib import Path
import subprocess
import sys

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / 'tosm_monitor'

# Layer of every top-level name of the package; a module may import only its own layer and
# those before it.  'shared' is the pipeline at the package's top level (monitor, alarms, ...).
ORDER = ['resources', 'core', 'estimation', 'shared', 'ros', 'offline']
SHARED = ['monitor', 'alarms', 'governor', 'conversions']
PURE = ['resources', 'core', 'estimation', 'shared']     # numpy and Pinocchio, no ROS
ROS_MODULES = ('rclpy', 'rosidl_runtime_py', 'std_msgs', 'sensor_msgs', 'nav_msgs',
               'geometry_msgs', 'diagnostic_msgs', 'visualization_msgs', 'rosbags')


def _layer(dotted: str) -> str:
    """Return the layer of ``tosm_monitor.<...>`` (``dotted`` without the package's name)."""
    top = dotted.split('.')[0]
    return 'shared' if top in SHARED else top


def _modules():
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(PACKAGE).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        if parts:
            yield path, '.'.join(parts)


def _imported(path: Path):
    """Return the tosm_monitor modules ``path`` imports (``a.b`` of ``tosm_monitor.a.b``)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == 'tosm_monitor':
                found.update(alias.name for alias in node.names)
            elif node.module.startswith('tosm_monitor.'):
                found.add(node.module[len('tosm_monitor.'):])
        elif isinstance(node, ast.Import):
            found.update(alias.name[len('tosm_monitor.'):] for alias in node.names
                         if alias.name.startswith('tosm_monitor.'))
    return found


def test_every_module_belongs_to_a_layer():
    layers = {_layer(name) for _, name in _modules()}
    assert layers <= set(ORDER), layers - set(ORDER)


@pytest.mark.parametrize('path,name', list(_modules()), ids=[n for _, n in _modules()])
def test_a_module_imports_only_its_layer_and_those_before_it(path, name):
    own = ORDER.index(_layer(name))
    later = sorted(other for other in _imported(path) if ORDER.index(_layer(other)) > own)
    assert not later, f'{name} ({_layer(name)}) imports {later}'


def test_the_pure_layers_import_no_ros():
    """Core, estimation and the shared pipeline load without rclpy or any message package."""
    pure = [f'tosm_monitor.{name}' for _, name in _modules() if _layer(name) in PURE]
    code = ('import sys\n' + ''.join(f'import {m}\n' for m in pure)
            + f'print(sorted({{m.split(".")[0] for m in sys.modules}} & {set(ROS_MODULES)!r}))')
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == '[]', (pure, run.stdout)
