"""
The physics core (numpy and Pinocchio, no ROS): what every other layer computes with.

``robot``: the robot model and its configuration; ``polygon``: the support polygon and its
tip-over axes; ``stability``: the tip-over moment criterion (README "The computation");
``acceleration_limits``: the admissible base accelerations; ``prediction``: the margin at a
horizon; ``plan_check``: a planned trajectory's margins; ``ik_ur``: closed-form UR inverse
kinematics for the workspace maps.
"""
