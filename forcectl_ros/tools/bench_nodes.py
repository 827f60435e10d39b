"""
Processes of ``forcectl bench``: the 1 kHz driver, the bare relay and a controller host.

Run as ``python -m forcectl_ros.tools.bench_nodes ROLE [options] [--ros-args ...]``:

``relay``
    Subscribes ``wrench`` (geometry_msgs/WrenchStamped, the force_controller's QoS: best
    effort, keep last 100) and publishes ``cmd_vel`` (geometry_msgs/Twist) for every sample
    with no computation: the floor of what rclpy and DDS allow on the machine.  It copies
    ``force.z`` (the driver's sequence number) into ``angular.z`` so the driver pairs replies
    exactly.
``controller``
    Hosts the real force_controller node class with a chosen executor (the node's own
    ``main()`` picks one; this lets the bench compare executors on the same node).
``recorder``
    Enables a running ``force_controller`` (``~/enable``) and records the plant's
    ``~/truth`` (and optionally the controller's ``~/state``) for a while; prints one JSON
    document.  The bench runs it on the robot host of a two-host cell
    (:mod:`forcectl_ros.tools.netns`), where the enable request crosses the network.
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
from geometry_msgs.msg import Twist, Vector3Stamped, WrenchStamped
from rclpy.executors import (
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool

from ..nodes.msgs import SENSOR_QOS
from .arguments import finite_number

__all__ = [
    'EXECUTORS',
    'PAIRINGS',
    'RelayNode',
    'DriverNode',
    'pair_replies',
    'summarise',
    'cpu_seconds',
    'make_executor',
    'percentile',
    'record_truth',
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
        self.create_subscription(WrenchStamped, 'wrench', self._on_wrench, SENSOR_QOS)

    def _on_wrench(self, msg):
        out = self._out if self._reuse else Twist()
        out.angular.z = msg.wrench.force.z
        self._pub.publish(out)


PAIRINGS = ('tag', 'state', 'order')
"""How the driver pairs a reply with its sample: the sequence number copied back (``tag``,
the relay), the stamp of the controller's ``~/state`` published with each command
(``state``), or arrival order (``order``, the controller as deployed: exact while every
sample is answered once, which the counts check)."""


def pair_replies(pairing, send_ns, replies, state_stamps=(), stamp_index=None, windows=()):
    """
    Return the round trip of every sample [ms], NaN for a sample without a reply.

    Parameters
    ----------
    pairing : str
        One of :data:`PAIRINGS`.
    send_ns : sequence of int
        Send time of sample ``k`` [ns] (``perf_counter_ns``), every sample of the run.
    replies : sequence of tuple
        ``(receive_ns, seq)`` of every reply in arrival order; ``seq`` is the copied
        sequence number (``tag``) or None.
    state_stamps : sequence of tuple
        ``state``: the ``(sec, nanosec)`` header stamps of ``~/state``, in arrival order;
        the n-th state and the n-th reply leave the controller together.
    stamp_index : dict, optional
        ``state``: sample number of each header stamp sent.
    windows : sequence of tuple
        ``order``: ``(first, count, start_ns)`` of each sending window, in order.  The
        replies received from one window's start to the next window's start answer that
        window's samples, in order; a window with as many replies as samples is paired
        exactly, one without is left unpaired (a loss shifts no other window).

    Returns
    -------
    tuple
        ``(latency_ms, unpaired)``: a list as long as ``send_ns``, and for ``order`` the
        windows left unpaired as ``{first: replies received}`` (empty for ``tag`` and
        ``state``, which are always exact).
    """
    latency = [math.nan] * len(send_ns)
    unpaired = {}
    if pairing == 'tag':
        pairs = ((receive, seq) for receive, seq in replies)
    elif pairing == 'state':
        index = stamp_index or {}
        pairs = ((receive, index.get(key)) for (receive, _), key in zip(replies, state_stamps))
    elif pairing == 'order':
        pairs = []
        bounds = [start for _, _, start in windows[1:]] + [math.inf]
        index = 0
        for (first, count, start), end in zip(windows, bounds):
            while index < len(replies) and replies[index][0] < start:
                index += 1
            answers = []
            while index < len(replies) and replies[index][0] < end:
                answers.append(replies[index][0])
                index += 1
            if len(answers) == count:
                pairs += [(receive, first + k) for k, receive in enumerate(answers)]
            else:
                unpaired[first] = len(answers)
    else:
        raise ValueError(f'pairing: must be one of {", ".join(PAIRINGS)} (got {pairing!r})')
    for receive, seq in pairs:
        if seq is not None and 0 <= seq < len(send_ns) and math.isnan(latency[seq]):
            latency[seq] = (receive - send_ns[seq]) * 1e-6
    return latency, unpaired


class DriverNode(Node):
    """
    Fixed-rate WrenchStamped source for one target that times the replies.

    The force on ``x`` is ``force + amplitude sin(2 pi 2 t)`` (a pressing force around the
    set-point, so a controller stays in contact); with ``pairing='tag'`` ``force.z`` carries
    the sequence number + 1 (only for the relay: a controller may range-check every
    component).  Several drivers (one per target namespace) share one process and executor.

    Parameters
    ----------
    namespace : str
        The target's namespace (``wrench`` and ``cmd_vel`` are relative to it).
    pairing : str
        One of :data:`PAIRINGS`.
    pid : int
        The target's process id (its CPU time is read from ``/proc``), 0 for none.
    force, amplitude : float
        Mean pressing force and 2 Hz sine amplitude [N].
    **kwargs
        Forwarded to :class:`rclpy.node.Node`.
    """

    def __init__(self, *, namespace, pairing, pid=0, force=50.0, amplitude=1.0, **kwargs):
        if pairing not in PAIRINGS:
            raise ValueError(f'pairing: must be one of {", ".join(PAIRINGS)} '
                             f'(got {pairing!r})')
        super().__init__('bench_driver', namespace=namespace, **kwargs)
        self.pairing = pairing
        self.pid = pid
        self._pub = self.create_publisher(WrenchStamped, 'wrench', qos_profile_sensor_data)
        reply_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self._sub = self.create_subscription(Twist, 'cmd_vel', self._on_reply, reply_qos)
        self.state_stamps = []   # header stamps of the controller's ~/state, in order
        if pairing == 'state':
            self.create_subscription(Vector3Stamped, 'force_controller/state', self._on_state,
                                     reply_qos)
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)
        self._msg = WrenchStamped()
        self._force = force
        self._amplitude = amplitude
        self.seq = 0
        self.next_stamp_ns = None   # header stamps: one unbroken schedule across windows
        self.send_ns = []
        self.stamp_index = {}
        self.replies = []        # (receive_ns, seq or None)
        self.windows = []        # (first seq, count, start_ns) of each sending window
        self.diagnostics_log = []

    def matched(self):
        """Whether the target's subscription and publisher are matched."""
        return self._pub.get_subscription_count() > 0 and self._sub.get_publisher_count() > 0

    def send(self, period_ns):
        """
        Publish the next sample, stamped ``period_ns`` after the previous one.

        The stamps run on one unbroken ideal schedule, also across the pauses while other
        targets are measured: the controller's law always sees ``dt = period``.
        """
        if self.next_stamp_ns is None:
            self.next_stamp_ns = time.time_ns()
        stamp_ns = self.next_stamp_ns
        self.next_stamp_ns += period_ns
        msg = self._msg
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = nsec
        t = stamp_ns * 1e-9
        msg.wrench.force.x = self._force + self._amplitude * math.sin(4.0 * math.pi * t)
        if self.pairing == 'tag':
            msg.wrench.force.z = float(self.seq + 1)
        self.stamp_index[(sec, nsec)] = self.seq
        self.send_ns.append(time.perf_counter_ns())
        self._pub.publish(msg)
        self.seq += 1

    def _on_reply(self, msg):
        now = time.perf_counter_ns()
        tag = msg.angular.z
        self.replies.append((now, int(tag) - 1 if tag >= 1.0 else None))

    def _on_state(self, msg):
        self.state_stamps.append((msg.header.stamp.sec, msg.header.stamp.nanosec))

    def _on_diagnostics(self, msg):
        now = time.perf_counter_ns()
        namespace = self.get_namespace()
        for status in msg.status:
            # /diagnostics is global: keep this target's (its fully qualified name).
            if namespace == '/' or status.hardware_id.startswith(namespace + '/'):
                values = {kv.key: kv.value for kv in status.values}
                self.diagnostics_log.append((now, status.name, values))

    def latencies(self):
        """Round trip of every sample so far [ms] (NaN: no reply) and the unpaired windows."""
        return pair_replies(self.pairing, self.send_ns, self.replies, self.state_stamps,
                            self.stamp_index, self.windows)


def _send_window(node, executor, rate, duration, drain=0.03):
    """Publish ``duration`` s at ``rate`` Hz to one target; return the window's record."""
    period_ns = int(round(1e9 / rate))
    first = node.seq
    replies_before = len(node.replies)
    cpu0 = cpu_seconds(node.pid) if node.pid else math.nan
    own0 = time.process_time()
    wall0 = time.perf_counter_ns()
    count = int(round(duration * rate))
    node.windows.append((first, count, wall0))
    next_ns = wall0
    for _ in range(count):
        while True:
            now = time.perf_counter_ns()
            if now >= next_ns:
                break
            executor.spin_once(timeout_sec=(next_ns - now) * 1e-9)
        node.send(period_ns)
        next_ns += period_ns
    wall1 = time.perf_counter_ns()
    cpu1 = cpu_seconds(node.pid) if node.pid else math.nan
    own1 = time.process_time()
    drain_end = time.perf_counter_ns() + int(drain * 1e9)
    while time.perf_counter_ns() < drain_end:
        executor.spin_once(timeout_sec=0.005)
    sends = node.send_ns[first:]
    return {
        'rate_hz': rate, 'first': first, 'count': count, 'wall_s': (wall1 - wall0) * 1e-9,
        'cpu_s': cpu1 - cpu0, 'own_cpu_s': own1 - own0, 'start_ns': wall0, 'end_ns': drain_end,
        'replies': len(node.replies) - replies_before,
        'send_gaps_ms': [(b - a) * 1e-6 for a, b in zip(sends, sends[1:])],
    }


def summarise(node, windows, paired=None):
    """
    Pool the windows of one target into one summary (percentiles over every sample).

    ``paired`` is ``node.latencies()`` when the caller already has it (several summaries
    of the same run pair the replies once).

    ``lost`` counts the samples without a reply; ``extra`` the replies that answered no
    sample of these windows (watchdog commands, replies of an earlier window).  A window
    that arrival order cannot pair (replies missing or extra) adds no latency, and its
    shortfall of replies to ``lost``.
    """
    latency, unpaired = paired if paired is not None else node.latencies()
    values = [latency[k] for w in windows for k in range(w['first'], w['first'] + w['count'])]
    answered = [v for v in values if not math.isnan(v)]
    sent = sum(w['count'] for w in windows)
    partial = [w for w in windows if w['first'] in unpaired]
    lost = sent - len(answered) - sum(min(w['count'], unpaired[w['first']]) for w in partial)
    wall = sum(w['wall_s'] for w in windows)
    replies = sum(w['replies'] for w in windows)
    gaps = [g for w in windows for g in w['send_gaps_ms']]
    matching = {'tag': 'exact', 'state': 'exact_by_state_stamp',
                'order': 'arrival_order_partial' if partial else 'arrival_order'}[node.pairing]
    own = [v for t, _, v in node.diagnostics_log
           if 'latency_mean_us' in v and any(w['start_ns'] <= t <= w['end_ns'] for w in windows)]
    return {
        'rate_hz': windows[0]['rate_hz'],
        'duration_s': wall,
        'sent': sent,
        'received': sent - lost,
        'paired': len(answered),
        'lost': lost,
        'extra': max(0, replies - len(answered)),
        'matching': matching,
        'p50_ms': percentile(answered, 50),
        'p99_ms': percentile(answered, 99),
        'max_ms': max(answered) if answered else math.nan,
        'cpu_percent': 100.0 * sum(w['cpu_s'] for w in windows) / wall if wall > 0
        else math.nan,
        'driver_cpu_percent': 100.0 * sum(w['own_cpu_s'] for w in windows) / wall if wall > 0
        else math.nan,
        'send_gap_p99_ms': percentile(gaps, 99),
        'achieved_rate_hz': (sent - len(windows)) / wall if wall > 0 and sent > 1 else math.nan,
        'node_latency': {
            'windows': len(own),
            'mean_us': (sum(float(v['latency_mean_us']) for v in own) / len(own)) if own
            else math.nan,
            'max_us': max((float(v['latency_max_us']) for v in own), default=math.nan),
        },
    }


def _driver(options, ros_args):
    """Interleave 1 s slices of the targets at each rate, then sweep each target."""
    rclpy.init(args=ros_args)
    nodes = {}
    for name, namespace, pid, pairing in options.target:
        nodes[name] = DriverNode(namespace=namespace, pairing=pairing, pid=int(pid),
                                 force=options.force, amplitude=options.amplitude)
    executor = make_executor(options.executor) or SingleThreadedExecutor()
    for node in nodes.values():
        executor.add_node(node)
    result = {'targets': {}}
    try:
        deadline = time.monotonic() + options.discovery_timeout
        while time.monotonic() < deadline and not all(n.matched() for n in nodes.values()):
            executor.spin_once(timeout_sec=0.02)
        missing = [name for name, node in nodes.items() if not node.matched()]
        if missing:
            result['error'] = (f'{", ".join(missing)} not discovered within '
                               f'{options.discovery_timeout:.1f} s')
            return _emit(result)
        for node in nodes.values():
            _send_window(node, executor, options.rates[0], options.warmup)
        slices = max(1, int(round(options.duration / options.slice)))
        for name in nodes:
            result['targets'][name] = {'phases': [], 'sweep': []}
        for rate in options.rates:
            windows = {name: [] for name in nodes}
            for _ in range(slices):
                for name, node in nodes.items():
                    windows[name].append(_send_window(node, executor, rate,
                                                      options.duration / slices))
            for name, node in nodes.items():
                paired = node.latencies()
                phase = summarise(node, windows[name], paired)
                phase['slice_p99_ms'] = [summarise(node, [w], paired)['p99_ms']
                                         for w in windows[name]]
                result['targets'][name]['phases'].append(phase)
        for name, node in nodes.items():
            if options.sweep_targets and name not in options.sweep_targets:
                continue
            failures = 0
            for rate in options.sweep:
                phase = summarise(node, [_send_window(node, executor, rate,
                                                      options.sweep_duration)])
                result['targets'][name]['sweep'].append(phase)
                ok = phase['lost'] == 0 and phase['p99_ms'] < options.p99_limit_ms
                failures = 0 if ok else failures + 1
                if failures >= 2:  # two rates in a row missed the criterion: stop
                    break
    finally:
        executor.shutdown()
        for node in nodes.values():
            node.destroy_node()
        rclpy.try_shutdown()
    return _emit(result)


def record_truth(namespace, duration, *, enable=True, samples=None, state=False,
                 wrench=False, actions=(), timeout=30.0, args=None, from_motion=False):
    """
    Enable the controller of ``namespace`` and record the plant's ``~/truth``.

    Runs in its own context; the controller and the plant run elsewhere (processes, possibly
    on another host).

    Parameters
    ----------
    namespace : str
        Namespace of ``force_controller`` and ``sim_plant`` (``''`` or ``'/'``: the root).
    duration : float
        Recording time after the enable request succeeded [s] (wall clock).
    enable : bool
        Call ``force_controller/enable`` first (False: record only, e.g. ``autostart``).
    samples : int, optional
        Stop as soon as this many truth samples (and ``~/state`` samples with ``state``)
        have arrived, before ``duration`` (lockstep runs).
    state : bool
        Also record ``force_controller/state`` (a subscriber makes the controller serialise
        it for every sample).
    wrench : bool
        Also record the plant's ``wrench`` (best effort, as the controller subscribes it).
    actions : sequence of tuple
        ``(seconds after enable, {parameter: value})``: set these controller parameters
        then, in one ``set_parameters_atomically`` request each.
    timeout : float
        Longest wait for the controller's service (discovery) and the enable reply [s].
    args : list of str, optional
        ``rclpy.init`` arguments.
    from_motion : bool
        Count ``duration`` from the first truth sample in which the tool has moved
        (``x > 0``), waited for up to ``timeout`` s after the enable reply: the controller
        may answer its services before the plant's samples reach it or its commands reach
        the plant (DDS matching; a recording of a fixed length after the enable held a
        motionless plant in about one run of ten).

    Returns
    -------
    dict
        ``truth``: ``{sample index: [time, true_force, measured_force, x, y, surface_x]}``
        (the index is ``round(time * 1000)``); ``state``: ``{header stamp [ns]:
        [filtered_force, error, command]}``; ``wrench``: ``{header stamp [ns]: [force.x,
        force.y, force.z]}`` (the stamps are the plant's, the state carries the stamp of the
        sample it answers); ``actions``: per action ``[seconds, successful, reason]``;
        ``enable_wait_s``: from the start to the enable reply [s]; ``error``: why the
        recording failed, or ``''``.
    """
    from rcl_interfaces.srv import SetParametersAtomically
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    prefix = '' if namespace in ('', '/') else namespace.rstrip('/')
    context = Context()
    rclpy.init(args=args or [], context=context)
    node = rclpy.create_node('bench_recorder', context=context)
    # The EventsExecutor (spin_once only, see _spin) keeps up with a lockstep loop, which
    # runs as fast as its round trip; a SingleThreadedExecutor fell behind by more than the
    # plant's ~/truth history (100) on a loaded machine and lost samples.
    executor = make_executor('events', context=context)
    executor.add_node(node)
    result = {'truth': {}, 'state': {}, 'wrench': {}, 'actions': [], 'enable_wait_s': math.nan,
              'error': ''}
    truth, states, wrenches = result['truth'], result['state'], result['wrench']
    recording = [not enable]

    moved = [False]

    def on_truth(msg):
        if recording[0]:
            data = list(msg.data)
            truth[int(round(data[0] * 1000.0))] = data
            moved[0] = moved[0] or data[3] > 0.0

    def on_state(msg):
        if recording[0]:
            ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            states[ns] = [msg.vector.x, msg.vector.y, msg.vector.z]

    def on_wrench(msg):
        if recording[0]:
            ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            force = msg.wrench.force
            wrenches[ns] = [force.x, force.y, force.z]

    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(Float64MultiArray, f'{prefix}/sim_plant/truth', on_truth, qos)
    if state:
        node.create_subscription(Vector3Stamped, f'{prefix}/force_controller/state', on_state,
                                 qos)
    if wrench:
        node.create_subscription(WrenchStamped, f'{prefix}/wrench', on_wrench, SENSOR_QOS)

    def spin_until(condition, seconds):
        deadline = time.monotonic() + seconds
        while not condition() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
        return condition()

    def complete():
        return (samples is not None and len(truth) >= samples
                and (not state or len(states) >= samples))

    start = time.monotonic()
    try:
        if enable:
            client = node.create_client(SetBool, f'{prefix}/force_controller/enable')
            if not spin_until(client.service_is_ready, timeout):
                seen = sorted(f'{ns.rstrip("/")}/{name}'
                              for name, ns in node.get_node_names_and_namespaces())
                result['error'] = (f'{prefix}/force_controller/enable not discovered within '
                                   f'{timeout:g} s')
                result['nodes_seen'] = seen
                return result
            future = client.call_async(SetBool.Request(data=True))
            recording[0] = True
            if not spin_until(future.done, timeout) or not future.result().success:
                result['error'] = 'force_controller/enable refused or unanswered'
                return result
            result['enable_wait_s'] = time.monotonic() - start
        if from_motion and not spin_until(lambda: moved[0], timeout):
            result['error'] = (f'the plant did not move within {timeout:g} s after the '
                               'enable reply (no command arrived)')
            return result
        begin = time.monotonic()
        pending = sorted(actions, key=lambda action: action[0])
        setter = node.create_client(SetParametersAtomically,
                                    f'{prefix}/force_controller/set_parameters_atomically')
        replies = []
        end = begin + duration
        while not complete() and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.002 if pending else 0.01)
            while pending and time.monotonic() - begin >= pending[0][0]:
                _, values = pending.pop(0)
                request = SetParametersAtomically.Request(parameters=[
                    Parameter(key, value=value).to_parameter_msg()
                    for key, value in values.items()])
                replies.append((time.monotonic() - begin, setter.call_async(request)))
        spin_until(lambda: all(future.done() for _, future in replies), timeout)
        for sent, future in replies:
            reply = future.result() if future.done() else None
            result['actions'].append([sent, bool(reply and reply.result.successful),
                                      reply.result.reason if reply else 'no reply'])
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return result


def _parameter_value(text):
    """``'0.01'`` -> 0.01, ``'true'`` -> True, anything else stays a string."""
    lowered = text.lower()
    if lowered in ('true', 'false'):
        return lowered == 'true'
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def _recorder(options, ros_args):
    actions = []
    for at, *assignments in options.set_at:
        values = {}
        for assignment in assignments:
            key, _, value = assignment.partition('=')
            values[key] = _parameter_value(value)
        actions.append((float(at), values))
    result = record_truth(options.namespace, options.duration, enable=not options.no_enable,
                          samples=options.samples, state=options.state, wrench=options.wrench,
                          actions=actions, timeout=options.timeout, args=ros_args,
                          from_motion=options.from_motion)
    return _emit(result)


def _emit(result):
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
    from ..nodes import force_controller

    return _host(force_controller.ForceControllerNode, options.executor, ros_args)


def _relay(options, ros_args):
    return _host(lambda: RelayNode(reuse=not options.no_reuse), options.executor, ros_args)


def _parser():
    parser = argparse.ArgumentParser(prog='python -m forcectl_ros.tools.bench_nodes')
    sub = parser.add_subparsers(dest='role', required=True)
    relay = sub.add_parser('relay', help='bare WrenchStamped -> Twist relay')
    relay.add_argument('--executor', choices=EXECUTORS, default='single')
    relay.add_argument('--no-reuse', action='store_true', help='new Twist per sample')
    ctrl = sub.add_parser('controller', help='force_controller node with a chosen executor')
    ctrl.add_argument('--executor', choices=EXECUTORS, default='single')
    recorder = sub.add_parser('recorder', help='enable the controller, record ~/truth')
    recorder.add_argument('--namespace', default='')
    recorder.add_argument('--duration', type=finite_number, default=3.0, help='[s] after enable')
    recorder.add_argument('--samples', type=int, default=None,
                          help='stop after this many truth samples')
    recorder.add_argument('--state', action='store_true', help='also record ~/state')
    recorder.add_argument('--wrench', action='store_true', help='also record wrench')
    recorder.add_argument('--set-at', nargs='+', action='append', default=[],
                          metavar=('SECONDS', 'NAME=VALUE'),
                          help='set controller parameters this long after enable')
    recorder.add_argument('--no-enable', action='store_true', help='do not call ~/enable')
    recorder.add_argument('--from-motion', action='store_true',
                          help='count --duration and --set-at from the first sample in which '
                               'the tool moved (DDS matching can delay the first command)')
    recorder.add_argument('--timeout', type=finite_number, default=30.0, help='[s]')
    driver = sub.add_parser('driver', help='fixed-rate source and round-trip timer')
    driver.add_argument('--target', nargs=4, action='append', required=True,
                        metavar=('NAME', 'NAMESPACE', 'PID', 'PAIRING'),
                        help=f'a target (pairing: {", ".join(PAIRINGS)}); several are '
                        'measured in interleaved slices')
    driver.add_argument('--executor', choices=('single', 'events'), default='events')
    driver.add_argument('--rates', type=finite_number, nargs='+', default=[1000.0])
    driver.add_argument('--duration', type=finite_number, default=5.0,
                        help='per rate and target [s]')
    driver.add_argument('--slice', type=finite_number, default=1.0,
                        help='interleaving slice [s]: the targets take turns')
    driver.add_argument('--warmup', type=finite_number, default=0.5, help='[s]')
    driver.add_argument('--force', type=finite_number, default=50.0, help='mean force [N]')
    driver.add_argument('--amplitude', type=finite_number, default=1.0, help='2 Hz sine [N]')
    driver.add_argument('--sweep', type=finite_number, nargs='*', default=[],
                        help='rates tried after the main phases, up to two failures in a row')
    driver.add_argument('--sweep-duration', type=finite_number, default=2.0, help='per rate [s]')
    driver.add_argument('--sweep-targets', nargs='*', default=[],
                        help='sweep only these targets (default all)')
    driver.add_argument('--p99-limit-ms', type=finite_number, default=2.0,
                        help='sweep: a rate is sustained with no loss and p99 below this')
    driver.add_argument('--discovery-timeout', type=finite_number, default=10.0)
    return parser


def main(argv=None):
    """Entry point: ``python -m forcectl_ros.tools.bench_nodes ROLE ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ros_args = []
    if '--ros-args' in argv:
        index = argv.index('--ros-args')
        argv, ros_args = argv[:index], argv[index:]
    options = _parser().parse_args(argv)
    handler = {'relay': _relay, 'controller': _controller, 'driver': _driver,
               'recorder': _recorder}[options.role]
    return handler(options, ['bench_nodes'] + ros_args)


if __name__ == '__main__':
    sys.exit(main())
