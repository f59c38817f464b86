"""The node's and the player's last step: shutting the rclpy context down once."""

import signal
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
    from tosm_monitor.ros import ros_context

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
    from tosm_monitor.ros import ros_context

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


# A callback that is running when SIGTERM arrives logs and publishes after it.  With rclpy's
# own signal handler the context is shut down under it (on rclpy's signal thread): the log
# line fails to reach /rosout and the publish raises.  ``SIGNALS`` picks the handling.
IN_CALLBACK = textwrap.dedent("""
    import os, signal, sys, time
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String
    from tosm_monitor.ros import ros_context

    ordered = sys.argv[1] == 'ordered'
    if ordered:
        stop = ros_context.init()
    else:
        rclpy.init()
    node = rclpy.create_node('stopped_in_a_callback')
    publisher = node.create_publisher(String, 'out', 10)
    done = []

    def callback():
        if done:
            return
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.3)            # rclpy's signal thread, if it is in charge, runs now
        node.get_logger().info('finishing the cycle')
        publisher.publish(String(data='last'))
        done.append(True)

    node.create_timer(0.01, callback)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        if ordered:
            ros_context.spin(executor, stop)
        else:
            executor.spin()
    finally:
        ros_context.ignore_late_signals()
        node.destroy_node()
        ros_context.try_shutdown()
    print('finished' if done else 'cut short', stop.requested if ordered else '')
""")


def test_a_stop_signal_lets_the_running_callback_finish():
    run = subprocess.run([sys.executable, '-c', IN_CALLBACK, 'ordered'], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ['finished', str(int(signal.SIGTERM))], run.stdout
    assert 'Failed to publish' not in run.stderr and 'Traceback' not in run.stderr, run.stderr
    assert 'finishing the cycle' in run.stderr


def test_rclpys_own_signal_handling_cuts_the_callback_short():
    """The reason for ``StopSignals``: the same script under rclpy's handler fails."""
    run = subprocess.run([sys.executable, '-c', IN_CALLBACK, 'rclpy'], capture_output=True,
                         text=True, timeout=60)
    assert (run.returncode != 0 or 'Failed to publish' in run.stderr
            or 'cut short' in run.stdout), (run.returncode, run.stdout, run.stderr)
