"""Shutting the rclpy context down once, whoever gets there first."""

import signal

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


def ignore_late_signals() -> None:
    """
    Ignore SIGINT and SIGTERM from here on: the process is shutting down.

    Measured: a SIGINT while the node was being built (after ``rclpy.init``) was handled,
    ``main`` returned 0, and yet the process then died of SIGINT at interpreter exit (exit
    -2, no traceback) in 4 of 6 trials; with the signals ignored once the context is shut
    down, in 1 of 6.  The rest happens inside rclpy's signal handling or CPython's
    finalisation and is not explained here.  Ignoring is safe: nothing is left to stop.
    """
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_IGN)
