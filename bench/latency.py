#!/usr/bin/env python3
"""
Benchmark the node end to end: JointState publish in one process to ~/margin in another.

The bench process publishes sensor_msgs/JointState (two 6-DoF arms, 12 joints, measured
velocities) at a fixed rate and nav_msgs/Odometry at 100 Hz (with ``--imu HZ`` also
sensor_msgs/Imu at that rate, in the reference robot's ``left_base_link``, 0.4 m off the yaw
axis and 1.28 m up, the node's ``use_imu`` on), each with its own stamp, and
receives the outputs of the target process in a second thread (its own executor, so receiving
never delays publishing).  Targets, each a separate process started by the bench:

* ``echo`` (the baseline, measured in the same run): a trivial relay with the node's QoS that
  republishes every JointState at once as ``~/margin`` (Float64) then ``~/zmp``
  (PointStamped with the input stamp), the node's order, so the same matching applies;
* ``tosm_monitor``: ``python -m tosm_monitor.ros.node`` with the reference robot's parameters
  (``log_period`` and ``markers_period`` off).

The node's per-cycle outputs are lazy (built and published only with a subscriber): the bench
subscribes to ``~/margin`` and ``~/zmp``, so the node publishes those two.  With
``--all-outputs`` it also subscribes to ``~/state``, ``~/axis_margins``,
``~/tip_over_moments`` and ``~/critical_axis`` (counted only), so the node publishes all six
(with the Kalman estimator ``~/state`` also makes it compute the prediction), as with RViz,
a controller and a recorder attached; the bench's receiving thread then takes six messages
per input instead of two.

Matching: ``~/margin`` (std_msgs/Float64) has no stamp.  Per evaluated input the target
publishes ``~/margin`` then, later in the same cycle, ``~/zmp`` with the input's stamp, both
reliable and in order from one publisher each, so the i-th margin received belongs to the
i-th zmp received: its stamp names the input (checked: equal counts).  Latency = time the
margin callback runs in the bench minus the time just before ``publish`` of the matching
input, both ``time.monotonic`` in the bench process; the zmp latency is also reported.
An input is skipped when no output carries its stamp.  Node CPU = its utime + stime
(/proc/<pid>/stat, all threads) over the measurement window / wall time [% of one core];
resident memory from /proc/<pid>/status VmRSS.

Each rate runs 1 s of warm-up (filters, discovery) before the window; before it the bench
waits (``--quiet-wait``) for other load on the host to settle, and reports the CPU used by
the target, by itself and by everything else during the window: tails measured on a busy
host say more about the host than about the node.  ``--soak`` then runs
the node 600 s at 1 kHz and reports VmRSS after warm-up, at the end and its growth, and the
skipped inputs.  Prints a table, then, as its last line, one JSON object with every figure
and whether each target is met.  ROS traffic stays on this host (``LOCALHOST`` discovery) on a
domain id derived from the process id; child processes are stopped on exit, also on error.

``--executor-overhead`` instead measures, in this process, what rclpy's executor spends per
cycle for each extra wait-set entry (a timer, QoS-event handlers such as matched-event
callbacks) and what one ``Publisher.get_subscription_count`` costs: the figures behind the
node's choice of reading the subscriber counts in every cycle rather than caching them.

Usage: ``python bench/latency.py [--rates 500 1000] [--seconds 10] [--soak]
[--soak-seconds 600] [--all-outputs] [--json-only]`` or
``python bench/latency.py --executor-overhead``.
"""

import argparse
import json
import math
import os
from pathlib import Path
import platform
import pstats
import signal
import subprocess
import sys
import tempfile
import threading
import time

from geometry_msgs.msg import PointStamped
from nav_msgs.msg import Odometry
import numpy as np
import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Imu, JointState
from std_msgs.msg import Float64, Float64MultiArray
from visualization_msgs.msg import Marker

ROOT = Path(__file__).resolve().parent.parent
PARAMS = ROOT / 'config' / 'params' / 'reference_dual_arm.yaml'
ESTIMATOR = ['kalman']          # the node's estimator (--estimator)
IMU_HZ = [0.0]                  # IMU rate [Hz] (--imu; 0: none, the node's use_imu off)
IMU_FRAME = 'left_base_link'    # rigid on the reference robot's platform, off its axis
ARMS = ('left', 'right')
JOINTS = tuple(f'{arm}_{joint}' for arm in ARMS for joint in (
    'shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
    'wrist_2_joint', 'wrist_3_joint'))
ODOM_HZ = 100.0
# The per-cycle outputs besides ~/margin and ~/zmp, subscribed with --all-outputs.
OTHER_OUTPUTS = (('state', JointState), ('axis_margins', Float64MultiArray),
                 ('tip_over_moments', Float64MultiArray), ('critical_axis', Marker))
WARMUP_S = 1.0
DRAIN_S = 0.5
TARGET_P99_MS = 2.0            # margin latency at 1 kHz
TARGET_CPU_PERCENT = 50.0      # node CPU at 500 Hz, % of one core
TARGET_RSS_GROWTH_MB = 5.0     # soak
QUIET_PERCENT = 15.0           # host load [% of a core] below which a window may start
# Input QoS of a typical joint_state_broadcaster (reliable, depth 10); the node subscribes
# best effort.  Outputs are reliable: keep a deep reader history so none is overwritten.
PUBLISH_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE)
RECEIVE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE)
CLOCK_TICK = os.sysconf('SC_CLK_TCK')


# -- the baseline relay (run in its own process with --echo) -----------------------------------

def run_echo() -> int:
    """Relay every JointState as ~/margin then ~/zmp, with the node's names and QoS."""
    from tosm_monitor.ros.node import INPUT_QOS, OUTPUT_QOS
    rclpy.init()
    node = rclpy.create_node('tosm_monitor')
    margin_pub = node.create_publisher(Float64, '~/margin', OUTPUT_QOS)
    zmp_pub = node.create_publisher(PointStamped, '~/zmp', OUTPUT_QOS)
    margin, zmp = Float64(), PointStamped()
    zmp.header.frame_id = 'base_link'

    def relay(msg: JointState) -> None:
        margin.data = msg.position[0]
        margin_pub.publish(margin)
        zmp.header.stamp = msg.header.stamp
        zmp_pub.publish(zmp)

    node.create_subscription(JointState, 'joint_states', relay, INPUT_QOS)
    node.create_subscription(Odometry, 'odom', lambda msg: None, INPUT_QOS)
    node.create_subscription(Imu, 'imu', lambda msg: None, INPUT_QOS)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


# -- target processes ------------------------------------------------------------------------

class Target:
    """
    One process under test, stopped (SIGINT, then SIGKILL) when closed.

    Parameters
    ----------
    name
        ``echo`` or ``tosm_monitor``.
    log_dir
        Where its stdout and stderr go.
    profile
        If given, run the node under cProfile with its stats written to this file.

    """

    def __init__(self, name: str, log_dir: str, profile: str = ''):
        self.name = name
        if name == 'echo':
            command = [sys.executable, str(Path(__file__).resolve()), '--echo']
        else:
            command = [sys.executable] + (['-m', 'cProfile', '-o', profile] if profile else [])
            command += ['-m', 'tosm_monitor.ros.node', '--ros-args', '--params-file', str(PARAMS),
                        '-p', 'log_period:=0.0', '-p', 'markers_period:=0.0',
                        '-p', f'estimator:={ESTIMATOR[0]}',
                        '-p', f"use_imu:={'true' if IMU_HZ[0] else 'false'}"]
        self.log_path = Path(log_dir) / f'{name}.log'
        self._log = open(self.log_path, 'wb')
        self.process = subprocess.Popen(command, cwd=ROOT, env=dict(os.environ),
                                        stdout=self._log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        self.pid = self.process.pid

    def alive(self) -> bool:
        """Return whether the process is still running."""
        return self.process.poll() is None

    def cpu_seconds(self) -> float:
        """Return the process's user + system CPU time, all threads [s]."""
        with open(f'/proc/{self.pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / CLOCK_TICK

    def rss_mb(self) -> float:
        """Return the resident set size [MB]."""
        with open(f'/proc/{self.pid}/status') as f:
            for line in f:
                if line.startswith('VmRSS:'):
                    return int(line.split()[1]) / 1024.0
        return math.nan

    def log_tail(self, lines: int = 20) -> str:
        """Return the end of the process's output."""
        self._log.flush()
        return '\n'.join(self.log_path.read_text(errors='replace').splitlines()[-lines:])

    def close(self) -> None:
        """Stop the process: SIGINT, then SIGKILL after 5 s."""
        if self.alive():
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(5.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5.0)
        self._log.close()


# -- the bench side --------------------------------------------------------------------------

class Receiver:
    """
    Receive ~/margin and ~/zmp in a thread of its own; record arrival times.

    With ``all_outputs`` also subscribe to the other per-cycle outputs and count them.
    """

    def __init__(self, context, capacity: int, all_outputs: bool = False):
        self.node = rclpy.create_node('tosm_latency_receiver', context=context,
                                      start_parameter_services=False)
        self.margin_t = np.full(capacity, np.nan)
        self.zmp_t = np.full(capacity, np.nan)
        self.zmp_stamp = np.zeros(capacity, dtype=np.int64)
        self.margins = 0
        self.zmps = 0
        monotonic = time.monotonic

        def on_margin(_msg) -> None:
            self.margin_t[self.margins] = monotonic()
            self.margins += 1

        def on_zmp(msg) -> None:
            t = monotonic()
            self.zmp_stamp[self.zmps] = msg.header.stamp.sec * 1_000_000_000 \
                + msg.header.stamp.nanosec
            self.zmp_t[self.zmps] = t
            self.zmps += 1

        # Created first: when both are ready, the executor takes the margin first.
        # No QoS event handlers: a smaller wait set, less executor overhead per message.
        quiet = SubscriptionEventCallbacks(use_default_callbacks=False)
        self.margin_sub = self.node.create_subscription(
            Float64, '/tosm_monitor/margin', on_margin, RECEIVE_QOS, event_callbacks=quiet)
        self.zmp_sub = self.node.create_subscription(
            PointStamped, '/tosm_monitor/zmp', on_zmp, RECEIVE_QOS, event_callbacks=quiet)
        self.other_counts = {name: 0 for name, _ in OTHER_OUTPUTS} if all_outputs else {}
        self.other_subs = []

        def counter(name):
            def on_message(_msg) -> None:
                self.other_counts[name] += 1
            return on_message

        for name, msg_type in OTHER_OUTPUTS if all_outputs else ():
            self.other_subs.append(self.node.create_subscription(
                msg_type, f'/tosm_monitor/{name}', counter(name), RECEIVE_QOS,
                event_callbacks=quiet))
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def close(self) -> None:
        """Stop the thread and destroy the node."""
        self.executor.shutdown()
        self.thread.join(2.0)
        self.node.destroy_node()


class Publisher:
    """Publish JointState at a fixed rate, Odometry at 100 Hz (and Imu) from this thread."""

    def __init__(self, context):
        self.node = rclpy.create_node('tosm_latency_publisher', context=context,
                                      start_parameter_services=False)
        quiet = PublisherEventCallbacks(use_default_callbacks=False)
        self.joint_pub = self.node.create_publisher(JointState, 'joint_states', PUBLISH_QOS,
                                                    event_callbacks=quiet)
        self.odom_pub = self.node.create_publisher(Odometry, 'odom', PUBLISH_QOS,
                                                   event_callbacks=quiet)
        self.joint = JointState()
        self.joint.name = list(JOINTS)
        self.odom = Odometry()
        self.odom.header.frame_id = 'odom'
        self.odom.child_frame_id = 'base_link'
        self.odom.twist.twist.linear.x = 0.2
        self.odom.twist.twist.angular.z = 0.1
        self.imu_pub = self.node.create_publisher(Imu, 'imu', PUBLISH_QOS,
                                                  event_callbacks=quiet)
        self.imu = Imu()
        self.imu.header.frame_id = IMU_FRAME
        self.imu.orientation.w = 1.0
        self.imu.angular_velocity.z = 0.1
        self.imu.linear_acceleration.z = 9.81
        rng = np.random.default_rng(0)
        self._q0 = rng.uniform(-1.0, 1.0, len(JOINTS))
        self._amplitude = rng.uniform(0.1, 0.5, len(JOINTS))
        self._omega = 2.0 * math.pi * rng.uniform(0.2, 1.0, len(JOINTS))

    def close(self) -> None:
        """Destroy the node."""
        self.node.destroy_node()

    def run(self, rate: float, count: int, on_tick=None) -> dict:
        """
        Publish up to ``count`` joint states at ``rate``; return stamps and publish times.

        Input k is due at start + k / rate and stamped with its due time.  A slot more than
        one period overdue (the bench was descheduled) is dropped, not sent late: a driver
        keeps its rate, and a burst of catch-up messages would overflow the node's input
        queue for reasons of the bench's own.  ``on_tick(k)`` runs at each slot (keep it
        short); ``publish_t[k]`` is NaN for a dropped slot.
        """
        period = 1.0 / rate
        period_ns = round(1e9 / rate)
        odom_every = max(1, round(rate / ODOM_HZ))
        imu_every = max(1, round(rate / IMU_HZ[0])) if IMU_HZ[0] else 0
        imu, imu_header, imu_publish = self.imu, self.imu.header, self.imu_pub.publish
        publish_t = np.full(count, np.nan)
        joint, odom = self.joint, self.odom
        header, odom_header = joint.header, odom.header
        q0, amplitude, omega = self._q0, self._amplitude, self._omega
        monotonic, sleep = time.monotonic, time.sleep
        joint_publish, odom_publish = self.joint_pub.publish, self.odom_pub.publish
        epoch_ns = time.time_ns() + 100_000_000
        start = monotonic() + 0.1
        dropped = 0
        for k in range(count):
            deadline = start + k * period
            delay = deadline - monotonic()
            if delay > 0.0:
                sleep(delay)
            if on_tick is not None:
                on_tick(k)
            if delay < -period:
                dropped += 1
                continue
            stamp_ns = epoch_ns + k * period_ns
            sec, nanosec = divmod(stamp_ns, 1_000_000_000)
            if k % odom_every == 0:
                odom_header.stamp.sec, odom_header.stamp.nanosec = sec, nanosec
                odom_publish(odom)
            if imu_every and k % imu_every == 0:
                imu_header.stamp.sec, imu_header.stamp.nanosec = sec, nanosec
                # a vibration-like wobble of 0.02 m/s², the realistic IMU's σ
                imu.linear_acceleration.x = 0.02 * math.sin(1.7 * k)
                imu_publish(imu)
            phase = omega * (k * period)
            joint.position = (q0 + amplitude * np.sin(phase)).tolist()
            joint.velocity = (amplitude * omega * np.cos(phase)).tolist()
            header.stamp.sec, header.stamp.nanosec = sec, nanosec
            publish_t[k] = monotonic()
            joint_publish(joint)
        sent = publish_t[np.isfinite(publish_t)]
        return {'epoch_ns': epoch_ns, 'period_ns': period_ns, 'publish_t': publish_t,
                'dropped': dropped, 'achieved_hz': (sent.size - 1) / (sent[-1] - sent[0])
                if sent.size > 1 else math.nan}


def _system_cpu() -> tuple:
    """Return (busy, total) jiffies of all CPUs from /proc/stat."""
    with open('/proc/stat') as f:
        values = [int(v) for v in f.readline().split()[1:9]]   # guest time is in user
    idle = values[3] + values[4]          # idle + iowait
    return sum(values) - idle, sum(values)


def _own_cpu_seconds() -> float:
    times = os.times()
    return times.user + times.system


def _percentiles(values: np.ndarray) -> dict:
    if values.size == 0:
        return {'p50': math.nan, 'p99': math.nan, 'max': math.nan, 'mean': math.nan}
    ms = values * 1e3
    return {'p50': float(np.percentile(ms, 50)), 'p99': float(np.percentile(ms, 99)),
            'max': float(ms.max()), 'mean': float(ms.mean())}


def wait_for_graph(publisher: Publisher, receiver: Receiver, target: Target,
                   timeout: float = 30.0) -> None:
    """Wait until the target's endpoints match the bench's, or raise."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if not target.alive():
            raise RuntimeError(f'{target.name} exited early:\n{target.log_tail()}')
        if (publisher.joint_pub.get_subscription_count() >= 1
                and publisher.odom_pub.get_subscription_count() >= 1
                and (not IMU_HZ[0] or publisher.imu_pub.get_subscription_count() >= 1)
                and receiver.margin_sub.get_publisher_count() >= 1
                and receiver.zmp_sub.get_publisher_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in receiver.other_subs)):
            time.sleep(0.5)              # let both sides finish matching
            return
        time.sleep(0.05)
    raise RuntimeError(f'{target.name}: endpoints not matched within {timeout:.0f} s:\n'
                       f'{target.log_tail()}')


class _Marks:
    """CPU, memory and host counters at one instant of a run."""

    def __init__(self, target: Target):
        self.wall = time.monotonic()
        self.target_cpu = target.cpu_seconds()
        self.bench_cpu = _own_cpu_seconds()
        self.system = _system_cpu()
        self.rss = target.rss_mb()

    def usage(self, later: '_Marks') -> dict:
        """Return CPU use between this and ``later`` [% of one core] and the RSS then [MB]."""
        wall = later.wall - self.wall
        busy, total = (b - a for b, a in zip(later.system, self.system))
        target = 100.0 * (later.target_cpu - self.target_cpu) / wall
        bench = 100.0 * (later.bench_cpu - self.bench_cpu) / wall
        host = 100.0 * (os.cpu_count() or 1) * busy / max(total, 1)
        return {'cpu_percent': target, 'bench_cpu_percent': bench,
                'other_cpu_percent': max(0.0, host - target - bench), 'rss_mb': later.rss}


def measure(target: Target, publisher: Publisher, receiver: Receiver, rate: float,
            seconds: float, trace_every: float = 0.0) -> dict:
    """
    Run warm-up and one measurement window at ``rate``; return its figures.

    With ``trace_every`` [s] also a trace of the window in segments of that length.
    """
    warm = round(WARMUP_S * rate)
    window = round(seconds * rate)
    first_output = receiver.zmps
    other_before = dict(receiver.other_counts)
    step = round(trace_every * rate) if trace_every > 0 else 0
    marks = {}

    def on_tick(k: int) -> None:
        if k == warm or (step and k > warm and (k - warm) % step == 0):
            marks[k] = _Marks(target)

    sent = publisher.run(rate, warm + window, on_tick)
    marks[warm + window] = _Marks(target)
    time.sleep(DRAIN_S)
    if not target.alive():
        raise RuntimeError(f'{target.name} died during the run:\n{target.log_tail()}')
    last_output = receiver.zmps
    stamps = receiver.zmp_stamp[first_output:last_output]
    zmp_t = receiver.zmp_t[first_output:last_output]
    margin_t = receiver.margin_t[first_output:last_output]
    paired = receiver.margins == receiver.zmps
    index = (stamps - sent['epoch_ns']) // sent['period_ns']
    exact = (stamps - sent['epoch_ns']) % sent['period_ns'] == 0
    mine = exact & (index >= warm) & (index < warm + window)
    index, zmp_t, margin_t = index[mine], zmp_t[mine], margin_t[mine]
    publish_t = sent['publish_t']
    got = np.zeros(warm + window, dtype=bool)
    got[index] = True
    was_sent = np.isfinite(publish_t)
    latency = margin_t - publish_t[index] if paired else np.array([])
    zmp_latency = zmp_t - publish_t[index]

    def figures(lo: int, hi: int) -> dict:
        inputs = int(was_sent[lo:hi].sum())
        answered = int((got & was_sent)[lo:hi].sum())
        here = (index >= lo) & (index < hi)
        return {'inputs': inputs, 'dropped_slots': int(hi - lo - inputs),
                'outputs': int(here.sum()), 'skipped': inputs - answered,
                'output_share': answered / inputs if inputs else math.nan,
                'latency_ms': _percentiles(latency[here] if paired else latency),
                'zmp_latency_ms': _percentiles(zmp_latency[here])}

    result = {'target': target.name, 'rate_hz': rate, 'seconds': seconds,
              **figures(warm, warm + window), 'margin_zmp_paired': bool(paired),
              **marks[warm].usage(marks[warm + window]),
              'rss_mb_start': marks[warm].rss,
              'rss_growth_mb': marks[warm + window].rss - marks[warm].rss,
              'publish_hz': sent['achieved_hz'],
              'outputs_subscribed': ['margin', 'zmp'] + list(receiver.other_counts),
              'other_outputs_received': {name: count - other_before[name]
                                         for name, count in receiver.other_counts.items()},
              'zmp_received': last_output - first_output}
    if step:
        keys = sorted(marks)
        result['trace'] = [{'t_s': (lo - warm) / rate, **figures(lo, hi),
                            **marks[lo].usage(marks[hi])} for lo, hi in zip(keys, keys[1:])]
    return result


def wait_until_quiet(max_wait: float, threshold: float = QUIET_PERCENT) -> float:
    """Wait up to ``max_wait`` for a 1-s interval with the host below ``threshold``."""
    end = time.monotonic() + max_wait
    while True:
        start = _system_cpu()
        time.sleep(1.0)
        busy, total = (b - a for b, a in zip(_system_cpu(), start))
        load = 100.0 * (os.cpu_count() or 1) * busy / max(total, 1)
        if load <= threshold or time.monotonic() > end:
            return load


def run_target(name: str, rates, seconds: float, log_dir: str, context,
               soak_seconds: float = 0.0, profile: str = '', quiet_wait: float = 0.0,
               all_outputs: bool = False) -> list:
    """Start one target, measure every rate (and the soak), stop it."""
    capacity = round(sum(r * (seconds + WARMUP_S) for r in rates)
                     + (1000.0 * (soak_seconds + WARMUP_S) if soak_seconds else 0.0)) + 1000
    target = Target(name, log_dir, profile)
    publisher = receiver = None
    try:
        publisher = Publisher(context)
        receiver = Receiver(context, capacity, all_outputs)
        wait_for_graph(publisher, receiver, target)
        rows = []
        for rate in rates:
            if quiet_wait:
                wait_until_quiet(quiet_wait)
            rows.append(measure(target, publisher, receiver, rate, seconds))
        if soak_seconds:
            if quiet_wait:
                wait_until_quiet(quiet_wait)
            soak = measure(target, publisher, receiver, 1000.0, soak_seconds, trace_every=10.0)
            soak['soak'] = True
            rows.append(soak)
        return rows
    finally:
        target.close()
        if receiver is not None:
            receiver.close()
        if publisher is not None:
            publisher.close()


# -- executor overhead per wait-set entry (--executor-overhead) --------------------------------

OVERHEAD_VARIANTS = {
    'bare node': 'a node with its parameter services and one guard condition',
    '+ 1 timer': 'a 0.5 s timer (a cached subscriber count refreshed by a timer)',
    '+ 5 matched-event handlers': '5 publishers with a matched-event callback each',
    '+ 6 default QoS-event handlers': "3 publishers with rclpy's default handlers",
    '+ 5 publishers, no handlers': '5 publishers with use_default_callbacks=False',
}


def _executor_cycle_us(variant: str, cycles: int) -> float:
    """Return the CPU time of one executor cycle [µs] with ``variant``'s extra entries."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('tosm_executor_overhead', context=context)
    quiet = PublisherEventCallbacks(use_default_callbacks=False)
    matched = PublisherEventCallbacks(matched=lambda _info: None, use_default_callbacks=False)
    if variant == '+ 1 timer':
        node.create_timer(0.5, lambda: None)
    for i in range({'+ 5 matched-event handlers': 5, '+ 6 default QoS-event handlers': 3,
                    '+ 5 publishers, no handlers': 5}.get(variant, 0)):
        callbacks = {'+ 5 matched-event handlers': {'event_callbacks': matched},
                     '+ 5 publishers, no handlers': {'event_callbacks': quiet}}.get(variant, {})
        node.create_publisher(Float64, f'overhead_{i}', 10, **callbacks)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    guard = None

    def again() -> None:            # every cycle runs one callback and re-arms it
        guard.trigger()

    guard = node.create_guard_condition(again)
    guard.trigger()
    try:
        for _ in range(500):
            executor.spin_once(timeout_sec=1.0)
        start = time.process_time()
        for _ in range(cycles):
            executor.spin_once(timeout_sec=1.0)
        return (time.process_time() - start) / cycles * 1e6
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def _subscription_count_us(calls: int) -> float:
    """Return the wall time of one ``Publisher.get_subscription_count`` call [µs]."""
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('tosm_count_overhead', context=context)
    try:
        publisher = node.create_publisher(
            Float64, 'overhead_count', 10,
            event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))
        count = publisher.get_subscription_count
        start = time.perf_counter()
        for _ in range(calls):
            count()
        return (time.perf_counter() - start) / calls * 1e6
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def executor_overhead(json_only: bool = False, repeats: int = 5, cycles: int = 20000) -> int:
    """Print the executor's CPU per cycle for each variant (median of ``repeats`` runs)."""
    runs = {variant: [] for variant in OVERHEAD_VARIANTS}
    for _ in range(repeats):                  # interleaved: drifts of the host hit all alike
        for variant in OVERHEAD_VARIANTS:
            runs[variant].append(_executor_cycle_us(variant, cycles))
    median = {variant: float(np.median(times)) for variant, times in runs.items()}
    count_us = float(np.median([_subscription_count_us(100_000) for _ in range(repeats)]))
    bare = median['bare node']
    if not json_only:
        print(f'rclpy SingleThreadedExecutor, CPU per cycle (median of {repeats} x {cycles} '
              f'cycles, python {platform.python_version()}, {os.cpu_count()} CPUs)')
        print(f"{'variant':<32}{'µs/cycle':>10}{'added':>9}  what")
        for variant, what in OVERHEAD_VARIANTS.items():
            print(f'{variant:<32}{median[variant]:>10.2f}{median[variant] - bare:>+9.2f}  {what}')
        print(f'Publisher.get_subscription_count: {count_us:.2f} µs per call')
    print(json.dumps({'benchmark': 'executor_overhead', 'repeats': repeats, 'cycles': cycles,
                      'cycle_us': median, 'runs_us': runs,
                      'get_subscription_count_us': count_us}))
    return 0


def _row(r: dict) -> str:
    lat, zmp = r['latency_ms'], r['zmp_latency_ms']
    return (f"{r['target']:<14}{r['rate_hz']:>7.0f}{r['seconds']:>6.0f}{r['inputs']:>8d}"
            f"{100 * r['output_share']:>8.2f}{r['skipped']:>6d}{lat['p50']:>8.3f}"
            f"{lat['p99']:>8.3f}{lat['max']:>8.2f}{zmp['p99']:>9.3f}{r['cpu_percent']:>7.1f}"
            f"{r['bench_cpu_percent']:>7.1f}{r['other_cpu_percent']:>7.1f}{r['rss_mb']:>8.1f}"
            f"{r['rss_growth_mb']:>+8.2f}{r['publish_hz']:>9.1f}{r['dropped_slots']:>6d}")


def main(argv=None) -> int:
    """Run the benchmark and print the table and the JSON line."""
    parser = argparse.ArgumentParser(description='End-to-end latency of tosm_monitor_node.')
    parser.add_argument('--estimator', default='kalman', choices=['kalman', 'lowpass'],
                        help="the node's estimator (default: %(default)s, the node's default)")
    parser.add_argument('--rates', type=float, nargs='+', default=[500.0, 1000.0],
                        help='JointState rates [Hz]')
    parser.add_argument('--imu', type=float, default=0.0, metavar='HZ',
                        help='also publish sensor_msgs/Imu at HZ and run the node with '
                        "use_imu (default 0: no IMU, the node's default)")
    parser.add_argument('--seconds', type=float, default=10.0,
                        help='measurement window per rate [s]')
    parser.add_argument('--soak', action='store_true',
                        help='also run the node --soak-seconds at 1 kHz')
    parser.add_argument('--soak-seconds', type=float, default=600.0, help=argparse.SUPPRESS)
    parser.add_argument('--json-only', action='store_true', help='print only the JSON line')
    parser.add_argument('--all-outputs', action='store_true',
                        help='subscribe to six per-cycle outputs of the node (~/state too), '
                        'not only ~/margin and ~/zmp (the node publishes only subscribed outputs)')
    parser.add_argument('--executor-overhead', action='store_true',
                        help="measure rclpy's executor cost per extra wait-set entry and of "
                        'get_subscription_count in this process, instead of the latency')
    parser.add_argument('--quiet-wait', type=float, default=60.0, metavar='S',
                        help='before each window wait up to S s for other load on the host '
                        f'to drop below {QUIET_PERCENT:.0f}%% of a core (0: do not wait)')
    parser.add_argument('--profile', metavar='FILE', default='',
                        help='run the node under cProfile (stats to FILE; its figures are '
                        'then not representative), skip the baseline, print the top entries')
    parser.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    ESTIMATOR[0] = args.estimator
    IMU_HZ[0] = args.imu
    if args.echo:
        return run_echo()

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    # Before rclpy.init; the target processes inherit both.
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(100 + os.getpid() % 100))
    if args.executor_overhead:
        return executor_overhead(args.json_only)
    sys.setswitchinterval(1e-4)           # publisher and receiver threads share the GIL
    context = rclpy.Context()
    rclpy.init(context=context)
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix='tosm_latency_') as log_dir:
            if not args.profile:
                rows += run_target('echo', args.rates, args.seconds, log_dir, context,
                                   quiet_wait=args.quiet_wait)
            rows += run_target('tosm_monitor', args.rates, args.seconds, log_dir, context,
                               args.soak_seconds if args.soak else 0.0,
                               str(Path(args.profile).resolve()) if args.profile else '',
                               args.quiet_wait, args.all_outputs)
    finally:
        rclpy.try_shutdown(context=context)

    def find(target, rate, soak=False):
        for r in rows:
            if (r['target'] == target and r['rate_hz'] == rate
                    and bool(r.get('soak')) == soak):
                return r
        return None

    node_1k, node_500 = find('tosm_monitor', 1000.0), find('tosm_monitor', 500.0)
    targets = {}
    if node_1k:
        targets['p99_le_2ms_at_1khz'] = node_1k['latency_ms']['p99'] <= TARGET_P99_MS
    if node_500:
        targets['none_skipped_at_500hz'] = node_500['skipped'] == 0
        targets['cpu_le_50pct_at_500hz'] = node_500['cpu_percent'] <= TARGET_CPU_PERCENT
    soak = find('tosm_monitor', 1000.0, soak=True)
    if soak:
        targets['soak_rss_growth_lt_5mb'] = soak['rss_growth_mb'] < TARGET_RSS_GROWTH_MB
        targets['soak_none_skipped'] = soak['skipped'] == 0
    if not args.json_only:
        header = (f"{'target':<14}{'rate':>7}{'s':>6}{'inputs':>8}{'out [%]':>8}{'skip':>6}"
                  f"{'p50 ms':>8}{'p99 ms':>8}{'max ms':>8}{'zmp p99':>9}{'CPU %':>7}"
                  f"{'bench':>7}{'other':>7}{'RSS MB':>8}{'ΔRSS':>8}{'pub Hz':>9}{'drop':>6}")
        print('JointState publish -> ~/margin received, separate processes, '
              + (f'IMU at {args.imu:g} Hz in {IMU_FRAME} (use_imu on), ' if args.imu else '')
              + f'(python {platform.python_version()}, {os.cpu_count()} CPUs, RMW '
              f"{os.environ.get('RMW_IMPLEMENTATION', 'default')}, domain "
              f"{os.environ['ROS_DOMAIN_ID']}); echo = baseline relay; CPU % of one core: "
              'target process, bench process, other processes on the host')
        print(header)
        print('-' * len(header))
        for r in rows:
            print(_row(r) + ('  (soak)' if r.get('soak') else '')
                  + ('  (six outputs subscribed, ~/state too)'
                     if r['other_outputs_received'] else ''))
            if not r['margin_zmp_paired']:
                print('  margin/zmp counts differ: margin latency not paired')
        for r in rows:
            base = find('echo', r['rate_hz'])
            if r['target'] == 'tosm_monitor' and base and not r.get('soak'):
                print(f"{r['rate_hz']:.0f} Hz: tosm_monitor adds "
                      f"{r['latency_ms']['p50'] - base['latency_ms']['p50']:+.3f} ms (p50), "
                      f"{r['latency_ms']['p99'] - base['latency_ms']['p99']:+.3f} ms (p99) "
                      'to the transport baseline')
        if soak:
            trace = soak['trace']
            bad = [seg for seg in trace if seg['skipped']]
            print(f"soak: VmRSS {soak['rss_mb_start']:.1f} -> {soak['rss_mb']:.1f} MB "
                  f"({soak['rss_growth_mb']:+.2f} MB), {soak['skipped']} inputs skipped in "
                  f'{len(bad)} of {len(trace)} segments of 10 s')
            for seg in sorted(bad, key=lambda seg: -seg['skipped'])[:5]:
                print(f"  t = {seg['t_s']:5.0f} s: {seg['skipped']} skipped, p99 "
                      f"{seg['latency_ms']['p99']:.2f} ms, node {seg['cpu_percent']:.0f}%, "
                      f"bench {seg['bench_cpu_percent']:.0f}%, other "
                      f"{seg['other_cpu_percent']:.0f}% of a core, "
                      f"{seg['dropped_slots']} slots dropped by the bench")
        for name, met in targets.items():
            print(f"target {name}: {'met' if met else 'NOT met'}")
        if args.profile:
            stats = pstats.Stats(args.profile)
            stats.sort_stats('tottime').print_stats(25)
            stats.sort_stats('cumulative').print_stats(40)
    print(json.dumps({'benchmark': 'latency', 'rates': args.rates, 'seconds': args.seconds,
                      'warmup_s': WARMUP_S, 'odom_hz': ODOM_HZ, 'imu_hz': args.imu,
                      'imu_frame': IMU_FRAME if args.imu else None, 'joints': len(JOINTS),
                      'cpus': os.cpu_count(), 'results': rows, 'targets': targets}))
    return 0


if __name__ == '__main__':
    sys.exit(main())
