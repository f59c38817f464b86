"""
The ROS 2 adapters (rclpy): thin layers over the core and ``monitor``.

``node``: the monitor node (and its lifecycle variant); ``governor_node``: the base
acceleration governor; ``outputs``: the messages the node
publishes; ``parameters``: parameters and params files; ``foxglove_view``: the live view;
``ros_context``: start-up and ordered shutdown of an rclpy process.
"""
