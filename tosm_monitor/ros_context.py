"""Shutting the rclpy context down once, whoever gets there first."""

import rclpy
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy


def try_shutdown() -> None:
    """
    Shut the default context down unless it already is.

    ``rclpy.try_shutdown`` tests ``ok()`` and then calls ``rcl_shutdown``; rclpy's signal
    handler runs on its own thread and can shut the context down between the two, and
    ``rcl_shutdown`` then raises "already called".  That is the shutdown asked for, so it is
    not an error; any other failure still is.
    """
    try:
        rclpy.try_shutdown()
    except _rclpy.RCLError:
        if rclpy.ok():
            raise
        rclpy.try_shutdown()      # now a no-op shutdown that resets rclpy's default context
