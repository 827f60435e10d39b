"""
Processes of ``forcectl bench``: the 1 kHz driver, the bare relay and a controller host.

Run as ``python -m forcectl_ros.bench_nodes ROLE [options] [--ros-args ...]``:

``relay``
    Subscribes ``wrench`` (geometry_msgs/WrenchStamped, sensor-data QoS, like the
    force_controller) and publishes ``cmd_vel`` (geometry_msgs/Twist) for every sample with no
    computation: the floor of what rclpy and DDS allow on the machine.  It copies ``force.z``
    (the driver's sequence number) into ``angular.z`` so the driver pairs replies exactly.
``controller``
    Hosts the real force_controller node class with a chosen executor (the node's own
    ``main()`` picks one; this lets the bench compare executors on the same node).
``driver``
    Publishes WrenchStamped at a fixed rate (header stamps on the ideal schedule, so the
    controller sees dt = 1/rate exactly), receives the Twist back and measures the round trip
    on ``time.perf_counter_ns``.  It also reads the target's CPU time from ``/proc/<pid>/stat``
    and the controller's ``/diagnostics``.  Prints one JSON document on stdout.

This is shell code: it imports rclpy.
"""

import argparse
import json
import math
import os
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped, WrenchStamped
from rclpy.executors import (
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

__all__ = [
    'EXECUTORS',
    'RelayNode',
    'DriverNode',
    'cpu_seconds',
    'make_executor',
    'percentile',
    'main',
]

EXECUTORS = ('single', 'events', 'multi', 'spin_once')
"""Executor choices: ``SingleThreadedExecutor.spin()``, rclpy's EventsExecutor (spin_once loop),
``MultiThreadedExecutor(2)``, and a ``rclpy.spin_once`` loop."""

_CLK_TCK = os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid):
    """
    Return the user + system CPU time of a process [s] from ``/proc/<pid>/stat``.

    Returns NaN if the process is gone.
    """
    try:
        with open(f'/proc/{pid}/stat', encoding='ascii') as stream:
            text = stream.read()
    except OSError:
        return math.nan
    fields = text[text.rindex(')') + 2:].split()
    # fields[0] is field 3 (state); utime is field 14, stime field 15.
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK


def percentile(values, q):
    """Return the ``q``-th percentile (0..100) of ``values`` (linear), NaN if empty."""
    data = sorted(values)
    if not data:
        return math.nan
    position = (len(data) - 1) * q / 100.0
    low = int(math.floor(position))
    high = min(low + 1, len(data) - 1)
    return data[low] + (data[high] - data[low]) * (position - low)


def make_executor(name, context=None):
    """Build the executor ``name`` (one of :data:`EXECUTORS`; ``spin_once`` gives None)."""
    if name == 'single':
        return SingleThreadedExecutor(context=context)
    if name == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if name == 'multi':
        return MultiThreadedExecutor(num_threads=2, context=context)
    if name == 'spin_once':
        return None
    raise ValueError(f'executor: must be one of {", ".join(EXECUTORS)} (got {name!r})')


def _spin(node, executor_name):
    executor = make_executor(executor_name, context=node.context)
    if executor is None:
        while rclpy.ok(context=node.context):
            rclpy.spin_once(node, timeout_sec=0.1)
        return
    executor.add_node(node)
    try:
        if executor_name == 'events':
            # EventsExecutor.spin() of rclpy 7.1.6 busy-loops without delivering messages
            # (measured: 100 % CPU, 0 callbacks); its spin_once works.
            while rclpy.ok(context=node.context):
                executor.spin_once(timeout_sec=0.1)
        else:
            executor.spin()
    finally:
        executor.shutdown()


class RelayNode(Node):
    """
    Bare relay: every WrenchStamped on ``wrench`` becomes one Twist on ``cmd_vel``.

    Parameters
    ----------
    reuse : bool
        Publish one preallocated Twist (True) or build a new message per sample.
    **kwargs
        Forwarded to :class:`rclpy.node.Node` (``context``, ``cli_args``...).
    """

    def __init__(self, *, reuse=True, **kwargs):
        super().__init__('bench_relay', **kwargs)
        self._reuse = reuse
        self._out = Twist()
        self._pub = self.create_publisher(Twist, 'cmd_vel', 10)
        self.create_subscription(WrenchStamped, 'wrench', self._on_wrench,
                                 qos_profile_sensor_data)

    def _on_wrench(self, msg):
        out = self._out if self._reuse else Twist()
        out.angular.z = msg.wrench.force.z
        self._pub.publish(out)


class DriverNode(Node):
    """
    Fixed-rate WrenchStamped source that times the Twist replies.

    The force on ``x`` is ``force + amplitude sin(2 pi 2 t)`` (a pressing force around the
    set-point, so a controller stays in contact); with ``tag`` ``force.z`` carries the sequence
    number + 1 (only for the relay: a controller may range-check every component).
    Replies are paired with their sample exactly when they carry the sequence number
    (``angular.z``, the relay) or the sample's stamp (TwistStamped), else in arrival order.
    """

    def __init__(self, *, stamped=False, tag=False, state_topic='', force=50.0, amplitude=1.0,
                 **kwargs):
        super().__init__('bench_driver', **kwargs)
        self._pub = self.create_publisher(WrenchStamped, 'wrench', qos_profile_sensor_data)
        reply_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        reply_type = TwistStamped if stamped else Twist
        self._sub = self.create_subscription(reply_type, 'cmd_vel', self._on_reply, reply_qos)
        self.state_stamps = []   # header stamps of the controller's ~/state, in order
        if state_topic:
            self.create_subscription(Vector3Stamped, state_topic, self._on_state, reply_qos)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        self._msg = WrenchStamped()
        self._force = force
        self._amplitude = amplitude
        self._stamped = stamped
        self._tag = tag
        self.seq = 0
        self.send_ns = []
        self.stamp_index = {}
        self.replies = []        # (receive_ns, tag) with tag = seq, ('stamp', s, ns) or None
        self.diagnostics = {}
        self.diagnostics_log = []

    def wait_for_peer(self, executor, timeout):
        """Spin until the target's subscription and publisher are matched (or timeout)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._pub.get_subscription_count() > 0 and self._sub.get_publisher_count() > 0:
                return True
            executor.spin_once(timeout_sec=0.02)
        return False

    def send(self, stamp_ns):
        """Publish the next sample with header stamp ``stamp_ns`` [ns]."""
        msg = self._msg
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = nsec
        t = stamp_ns * 1e-9
        msg.wrench.force.x = self._force + self._amplitude * math.sin(4.0 * math.pi * t)
        if self._tag:
            msg.wrench.force.z = float(self.seq + 1)
        self.stamp_index[(sec, nsec)] = self.seq
        self.send_ns.append(time.perf_counter_ns())
        self._pub.publish(msg)
        self.seq += 1

    def _on_reply(self, msg):
        now = time.perf_counter_ns()
        if self._stamped:
            key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
            self.replies.append((now, self.stamp_index.get(key)))
            return
        tag = msg.angular.z
        self.replies.append((now, int(tag) - 1 if tag >= 1.0 else None))

    def _on_state(self, msg):
        self.state_stamps.append((msg.header.stamp.sec, msg.header.stamp.nanosec))

    def _on_diagnostics(self, msg):
        now = time.perf_counter_ns()
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            self.diagnostics[status.name] = values
            self.diagnostics_log.append((now, status.name, values))


def _run_phase(node, executor, rate, duration, target_pid, drain=0.03):
    period_ns = int(round(1e9 / rate))
    first = node.seq
    node.replies.clear()
    node.state_stamps.clear()
    start_index = len(node.send_ns)
    cpu0 = cpu_seconds(target_pid) if target_pid else math.nan
    own0 = time.process_time()
    wall0 = time.perf_counter_ns()
    stamp0 = time.time_ns()
    count = int(round(duration * rate))
    next_ns = wall0
    for k in range(count):
        while True:
            now = time.perf_counter_ns()
            if now >= next_ns:
                break
            executor.spin_once(timeout_sec=(next_ns - now) * 1e-9)
        node.send(stamp0 + k * period_ns)
        next_ns += period_ns
    wall1 = time.perf_counter_ns()
    cpu1 = cpu_seconds(target_pid) if target_pid else math.nan
    own1 = time.process_time()
    drain_end = time.perf_counter_ns() + int(drain * 1e9)
    while time.perf_counter_ns() < drain_end:
        executor.spin_once(timeout_sec=0.005)
    sends = node.send_ns[start_index:]
    replies = list(node.replies)
    latencies = []
    tagged = [r for r in replies if r[1] is not None and first <= r[1] < first + count]
    states = list(node.state_stamps)
    received = len(replies)
    if len(tagged) == len(replies) and replies:
        matching = 'exact'
        for receive_ns, seq in tagged:
            latencies.append((receive_ns - sends[seq - first]) * 1e-6)
    elif states and abs(len(states) - len(replies)) <= 1:
        # cmd_vel and ~/state leave the controller together, both reliable: the n-th of
        # each belong to the same sample, whose stamp names it (a watchdog command carries
        # the node's clock and names none; the last state may still be in flight).
        matching = 'exact_by_state_stamp'
        answered = 0
        for (receive_ns, _), key in zip(replies, states):
            seq = node.stamp_index.get(key)
            if seq is not None and first <= seq < first + count:
                latencies.append((receive_ns - sends[seq - first]) * 1e-6)
                answered += 1
        received = answered
    else:
        matching = 'arrival_order'
        for (receive_ns, _), send_ns in zip(replies, sends):
            latencies.append((receive_ns - send_ns) * 1e-6)
    wall = (wall1 - wall0) * 1e-9
    gaps = [(b - a) * 1e-6 for a, b in zip(sends, sends[1:])]
    # The controller's own receive -> publish time from its /diagnostics windows (1 Hz).
    own = [v for t, name, v in node.diagnostics_log
           if wall0 <= t <= drain_end and 'latency_mean_us' in v]
    node_latency = {
        'windows': len(own),
        'mean_us': (sum(float(v['latency_mean_us']) for v in own) / len(own)) if own
        else math.nan,
        'max_us': max((float(v['latency_max_us']) for v in own), default=math.nan),
    }
    return {
        'rate_hz': rate,
        'duration_s': wall,
        'sent': count,
        'received': received,
        'lost': max(0, count - received),
        'extra': max(0, len(replies) - received),
        'matching': matching,
        'p50_ms': percentile(latencies, 50),
        'p99_ms': percentile(latencies, 99),
        'max_ms': max(latencies) if latencies else math.nan,
        'cpu_percent': 100.0 * (cpu1 - cpu0) / wall if wall > 0 else math.nan,
        'driver_cpu_percent': 100.0 * (own1 - own0) / wall if wall > 0 else math.nan,
        'send_gap_p99_ms': percentile(gaps, 99),
        'achieved_rate_hz': (count - 1) / wall if wall > 0 and count > 1 else math.nan,
        'node_latency': node_latency,
    }


def _driver(options, ros_args):
    rclpy.init(args=ros_args)
    node = DriverNode(stamped=options.stamped, tag=options.tag,
                      state_topic=options.state_topic, force=options.force,
                      amplitude=options.amplitude)
    executor = make_executor(options.executor) or SingleThreadedExecutor()
    executor.add_node(node)
    result = {'target_pid': options.target_pid, 'phases': []}
    try:
        if not node.wait_for_peer(executor, options.discovery_timeout):
            result['error'] = 'target not discovered within %.1f s' % options.discovery_timeout
        else:
            _run_phase(node, executor, options.rates[0], options.warmup, options.target_pid)
            for rate in options.rates:
                phase = _run_phase(node, executor, rate, options.duration, options.target_pid)
                result['phases'].append(phase)
            result['sweep'] = []
            failures = 0
            for rate in options.sweep:
                phase = _run_phase(node, executor, rate, options.sweep_duration,
                                   options.target_pid)
                result['sweep'].append(phase)
                ok = phase['lost'] == 0 and phase['p99_ms'] < options.p99_limit_ms
                failures = 0 if ok else failures + 1
                if failures >= 2:  # two rates in a row missed the criterion: stop
                    break
            # Let one more diagnostics message arrive (1 Hz default).
            deadline = time.monotonic() + options.diagnostics_wait
            while time.monotonic() < deadline and not node.diagnostics:
                executor.spin_once(timeout_sec=0.05)
        result['diagnostics'] = node.diagnostics
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    json.dump(result, sys.stdout)
    sys.stdout.write('\n')
    return 0


def _host(node_factory, executor, ros_args):
    """Run one node on the chosen executor until Ctrl-C or shutdown (the demos' pattern)."""
    rclpy.init(args=ros_args)
    node = node_factory()
    try:
        _spin(node, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _controller(options, ros_args):
    from .nodes import force_controller

    return _host(force_controller.ForceControllerNode, options.executor, ros_args)


def _relay(options, ros_args):
    return _host(lambda: RelayNode(reuse=not options.no_reuse), options.executor, ros_args)


def _parser():
    parser = argparse.ArgumentParser(prog='python -m forcectl_ros.bench_nodes')
    sub = parser.add_subparsers(dest='role', required=True)
    relay = sub.add_parser('relay', help='bare WrenchStamped -> Twist relay')
    relay.add_argument('--executor', choices=EXECUTORS, default='single')
    relay.add_argument('--no-reuse', action='store_true', help='new Twist per sample')
    ctrl = sub.add_parser('controller', help='force_controller node with a chosen executor')
    ctrl.add_argument('--executor', choices=EXECUTORS, default='single')
    driver = sub.add_parser('driver', help='fixed-rate source and round-trip timer')
    driver.add_argument('--executor', choices=('single', 'events'), default='events')
    driver.add_argument('--rates', type=float, nargs='+', default=[1000.0])
    driver.add_argument('--duration', type=float, default=5.0, help='per rate [s]')
    driver.add_argument('--warmup', type=float, default=0.5, help='[s]')
    driver.add_argument('--target-pid', type=int, default=0)
    driver.add_argument('--stamped', action='store_true', help='replies are TwistStamped')
    driver.add_argument('--tag', action='store_true', help='sequence number in force.z')
    driver.add_argument('--state-topic', default='',
                        help="the controller's ~/state topic: pairs replies with samples")
    driver.add_argument('--force', type=float, default=50.0, help='mean force [N]')
    driver.add_argument('--amplitude', type=float, default=1.0, help='2 Hz sine [N]')
    driver.add_argument('--sweep', type=float, nargs='*', default=[],
                        help='rates tried after the main phases, up to two failures in a row')
    driver.add_argument('--sweep-duration', type=float, default=2.0, help='per rate [s]')
    driver.add_argument('--p99-limit-ms', type=float, default=2.0,
                        help='sweep: a rate is sustained with no loss and p99 below this')
    driver.add_argument('--discovery-timeout', type=float, default=10.0)
    driver.add_argument('--diagnostics-wait', type=float, default=0.0)
    return parser


def main(argv=None):
    """Entry point: ``python -m forcectl_ros.bench_nodes ROLE ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if '--ros-args' in argv:
        index = argv.index('--ros-args')
        argv, ros_args = argv[:index], argv[index:]
    options = _parser().parse_args(argv)
    handler = {'relay': _relay, 'controller': _controller, 'driver': _driver}[options.role]
    return handler(options, ['bench_nodes'] + ros_args)


if __name__ == '__main__':
    sys.exit(main())
