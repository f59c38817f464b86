"""Install tosm_monitor as a ROS 2 ament_python package (or a plain pip package)."""

import os

from setuptools import find_packages
from setuptools import setup

package_name = 'tosm_monitor'
here = os.path.dirname(os.path.abspath(__file__))


def config_data_files(top='config'):
    """List (install dir, [files]) pairs for every file under ``top``, keeping sub-folders."""
    result = []
    for dirpath, dirnames, filenames in os.walk(os.path.join(here, top)):
        dirnames[:] = sorted(
            d for d in dirnames if not d.startswith('.') and d != '__pycache__')
        rel_dir = os.path.relpath(dirpath, here)
        files = [
            os.path.join(rel_dir, name) for name in sorted(filenames)
            if not name.startswith('.') and not name.endswith(('.pyc', '~'))]
        if files:
            result.append((os.path.join('share', package_name, rel_dir), files))
    return result


setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench', 'bench.*', 'scripts']),
    package_data={package_name: ['py.typed']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
    ] + config_data_files('config') + config_data_files('bags') + config_data_files('launch'),
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='tosm_monitor developers',
    maintainer_email='tosm_monitor@example.com',
    description=(
        'Online tip-over stability margin (improved tip-over moment criterion) '
        'for wheeled mobile manipulators'),
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'tosm_check = tosm_monitor.offline.check:main',
            'tosm_monitor_node = tosm_monitor.ros.node:main',
            'tosm_monitor_lifecycle_node = tosm_monitor.ros.node:main_lifecycle',
            'tosm_governor_node = tosm_monitor.ros.governor_node:main',
            'tosm_player = tosm_monitor.offline.player:main',
            'tosm_demo = tosm_monitor.offline.demo:main',
            'tosm_replay = tosm_monitor.offline.replay:main',
            'tosm_workspace = tosm_monitor.offline.workspace_cli:main',
            'tosm_config = tosm_monitor.offline.config_init:main',
        ],
    },
)
