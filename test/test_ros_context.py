"""The node's and the player's last step: shutting the rclpy context down once."""

import subprocess
import sys
import textwrap

# rclpy's signal handler shuts the context down on its own thread (rcl_shutdown, without
# rclpy's lock).  When that lands between rclpy.try_shutdown's ok() test and its shutdown
# call, rcl raises "already called": a SIGTERM at start-up then exited with code 1 and a
# traceback (CI, 2026-12-17).  Both orders are forced here, in a process of their own so
# that the default context of the test process is not touched.
RACE = textwrap.dedent("""
    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from tosm_monitor import ros_context

    rclpy.init()
    handle = rclpy.get_default_context()._Context__context

    real, raced = rclpy.try_shutdown, []

    def signal_handler_wins():
        if raced:
            return real()
        raced.append(True)
        handle.shutdown()      # the signal handler's rcl_shutdown
        handle.shutdown()      # try_shutdown's, after its ok() test passed

    rclpy.try_shutdown = signal_handler_wins
    ros_context.try_shutdown()
    rclpy.init()               # rclpy's default context was reset: a new one starts
    rclpy.shutdown()
    print('clean')
""")

OTHER = textwrap.dedent("""
    import rclpy
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from tosm_monitor import ros_context

    rclpy.init()

    def fails():
        raise _rclpy.RCLError('failed to shutdown: something else')

    rclpy.try_shutdown = fails
    try:
        ros_context.try_shutdown()
    except _rclpy.RCLError as error:
        print('raised', error)
    rclpy.shutdown()
""")


def _run(script: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          timeout=60)


def test_a_shutdown_raced_by_the_signal_handler_is_clean():
    run = _run(RACE)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == 'clean'


def test_a_shutdown_failing_while_the_context_is_up_is_still_an_error():
    run = _run(OTHER)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith('raised failed to shutdown: something else')
