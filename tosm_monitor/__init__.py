"""
tosm_monitor: online tip-over stability margin for wheeled mobile manipulators.

Layers, each using only those before it: ``core`` (the physics: robot model, support
polygon, tip-over moment criterion, admissible accelerations, prediction), ``estimation``
(joint and platform motion from noisy samples), the shared pipeline at the top level
(``monitor``: one state per joint state; ``alarms``; ``governor``; ``conversions``: samples
from rclpy and rosbags messages alike; ``resources``: the bundled files), then the adapters:
``ros`` (nodes, outputs, parameters) and ``offline`` (replay, checks, workspace maps).
"""

__version__ = '0.1.0'
