"""Stopping an rclpy process on SIGINT / SIGTERM in order, and shutting its context down once."""

import signal
from types import FrameType
from typing import List, Optional

import rclpy
from rclpy.executors import Executor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

#: longest wait for work in one executor turn [s]: how late a stop signal is seen when idle
STOP_POLL_S = 0.1


class StopSignals:
    """
    SIGINT and SIGTERM ask the spin loop to stop; the nodes go first, the context after them.

    rclpy's own handler shuts the context down on its signal thread at once, while a callback
    may still be running: its next log line then fails to reach ``/rosout`` ("publisher's
    context is invalid", printed to stderr) and a publish raises.  Measured: 2 of 15 runs of
    ``test_node.py::test_sigterm_under_load_exits_cleanly`` (CI, 2026-12-24).  :func:`init`
    starts rclpy without its handler and installs this instead: a signal only sets
    :attr:`requested`; :func:`spin` returns at the end of the running callback; the caller
    destroys its nodes and then shuts the context down.

    Before :func:`spin` starts (nodes being built) no callback runs, and a signal raises
    ``KeyboardInterrupt`` as Python's default SIGINT handler does, for either signal.
    """

    def __init__(self) -> None:
        self.requested: Optional[int] = None
        self.spinning = False
        for number in (signal.SIGINT, signal.SIGTERM):
            signal.signal(number, self._handle)

    def _handle(self, number: int, frame: Optional[FrameType]) -> None:
        self.requested = number
        if not self.spinning:
            raise KeyboardInterrupt


def init(args: Optional[List[str]] = None) -> StopSignals:
    """Start rclpy's default context with ``args``, without its signal handler; return ours."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    return StopSignals()


def spin(executor: Executor, stop: StopSignals) -> None:
    """
    Execute callbacks until a stop signal, or until the context is shut down otherwise.

    The same loop as ``Executor.spin``, one ``spin_once`` per turn, with a timeout so that a
    signal arriving while no message does is seen within :data:`STOP_POLL_S`.
    """
    stop.spinning = True
    try:
        while stop.requested is None and executor.context.ok():
            executor.spin_once(timeout_sec=STOP_POLL_S)
    finally:
        stop.spinning = False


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

    Called first in the clean-up, so that a second Ctrl-C cannot cut it short.  Measured
    under rclpy's own signal handling (before :class:`StopSignals`): a SIGINT while the node
    was being built was handled, ``main`` returned 0, and yet the process died of SIGINT at
    interpreter exit (exit -2) in 4 of 6 trials; with the signals ignored, 1 of 6.
    Ignoring is safe: nothing is left to stop.
    """
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_IGN)
