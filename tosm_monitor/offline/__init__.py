"""
Offline tools: recorded bags and analyses, with exactly the node's computation.

``replay`` (with ``bag_reading``, ``cdr_bulk``, ``scored_bag``, ``coverage``,
``series_digest``, ``plots``, ``fleet``): scoring rosbags; ``check``: checking one posture
or a planned trajectory; ``workspace`` and ``workspace_cli``: margin maps over an arm's
workspace; ``config_init``: a robot config from a URDF; ``player``: a bag played on ROS
topics; ``demo``: the bundled example (the node beside the player).
"""
