"""
``forcectl record``: record a running controller's topics as a rosbag2 bag (MCAP).

Joins the ROS graph (``ROS_DOMAIN_ID`` and discovery as the environment sets them),
waits for the topics to appear, and records them with
:class:`forcectl_ros.tools.bags.BagRecorder` until ``--duration`` has passed or Ctrl-C.
The default topics are what identification and a replay need: ``wrench``, ``cmd_vel``,
``/force_controller/state`` and ``/diagnostics``.  The bag opens in ``ros2 bag``,
Foxglove and PlotJuggler, and ``forcectl identify --bag DIR`` reads it.
"""

import signal
import sys
import threading
import time

from ..base.errors import RecordingError
from .arguments import finite_number

__all__ = ['DEFAULT_TOPICS', 'add_arguments', 'run', 'record', 'checked_topics']

DEFAULT_TOPICS = ('wrench', 'cmd_vel', '/force_controller/state', '/diagnostics')
"""Topics ``forcectl record`` records unless ``--topic`` names others."""


def add_arguments(parser):
    """Add the options of ``forcectl record`` to its sub-parser."""
    parser.add_argument('--out', metavar='DIR', required=True,
                        help='bag directory to create (must not exist)')
    parser.add_argument('--topic', action='append', default=[], metavar='TOPIC',
                        help='topic to record (repeatable; default: ' + ', '.join(DEFAULT_TOPICS)
                             + ')')
    parser.add_argument('--duration', type=finite_number, default=None, metavar='S',
                        help='stop after this many seconds (default: at Ctrl-C)')
    parser.add_argument('--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='rosbag2 storage (default: mcap)')
    parser.add_argument('--wait', type=finite_number, default=10.0, metavar='S',
                        help='wait this long for every topic to have a publisher (default: 10)')


def _discover(node, topics, wait, stop):
    """
    Return ``{topic: type}`` once every topic has a publisher (or raise after ``wait``).

    ``None`` if ``stop`` (a :class:`threading.Event`) is set first.
    """
    deadline = time.monotonic() + wait
    resolved = {topic: node.resolve_topic_name(topic) for topic in topics}
    while not stop.is_set():
        known = dict(node.get_topic_names_and_types())
        found = {topic: known[name][0] for topic, name in resolved.items() if known.get(name)}
        if len(found) == len(topics):
            return found
        if time.monotonic() > deadline:
            missing = ', '.join(resolved[t] for t in topics if t not in found)
            raise RecordingError(f'record: no publisher of {missing} after {wait:g} s '
                                 '(same ROS_DOMAIN_ID? node running?)')
        stop.wait(0.1)
    return None


def checked_topics(topics, node_name='forcectl_record'):
    """
    Return ``topics`` (a list) if each is a valid ROS topic name, none named twice.

    Relative names and ``~`` resolve as rcl resolves them for a node ``node_name`` in the
    root namespace; two names that resolve to the same topic are one topic named twice.

    Raises
    ------
    ParameterError
        ``--topic: <name>: <what rcl says is wrong>``, or the topic named twice.
    """
    from rclpy.exceptions import NameValidationException
    from rclpy.expand_topic_name import expand_topic_name
    from rclpy.validate_full_topic_name import validate_full_topic_name

    from ..base.errors import ParameterError

    topics = list(topics)
    if not topics:
        raise ParameterError('--topic', 'at least one topic to record')
    seen = {}
    for topic in topics:
        try:
            full = expand_topic_name(topic, node_name, '/')
            validate_full_topic_name(full)
        except (ValueError, NameValidationException) as error:   # expand, validate
            reason = str(error).split(', at /')[0].split('\n')[0]
            reason = reason.split(' is invalid: ')[-1].replace('Invalid topic name: ', '')
            raise ParameterError('--topic', f'{topic!r} is not a topic name: '
                                 f'{reason.rstrip(":")}') from None
        if full in seen:
            raise ParameterError('--topic', f'{full} named twice ({seen[full]!r} and {topic!r})')
        seen[full] = topic
    return topics


def record(out, topics=DEFAULT_TOPICS, *, duration=None, storage='mcap', wait=10.0,
           node_name='forcectl_record', log=None):
    """
    Record ``topics`` into a new bag ``out``; return ``{topic: messages}``.

    Parameters
    ----------
    out : str
        New bag directory.
    topics : sequence of str
    duration : float, optional
        [s]; ``None`` until SIGINT (Ctrl-C) or SIGTERM.
    storage : {'mcap', 'sqlite3'}
    wait : float
        Longest wait for the topics' publishers [s] (>= 0; ``inf``: until they appear).

    Raises
    ------
    ParameterError
        A topic name rcl would refuse or one named twice (:func:`checked_topics`), a
        ``wait`` below 0 or NaN, a ``duration`` not > 0.
    RecordingError
        ``out`` exists already, or its folder does not exist or is not writable (before
        the wait for publishers).

    Notes
    -----
    In the main thread SIGINT and SIGTERM only set a flag that the loop checks between two
    callbacks, and the bag is closed: a ``KeyboardInterrupt`` raised in the middle of a
    write left the MCAP writer's last chunk a record short (rosbags: "Truncated record"),
    and SIGTERM ended the process without ``metadata.yaml``.
    """
    from ..base.errors import ParameterError
    from .bags import check_new_bag_path

    topics = checked_topics(topics, node_name)
    check_new_bag_path(out)     # before waiting for any publisher
    if not wait >= 0.0:
        raise ParameterError('--wait', f'must be >= 0 (got {wait!r})')
    if duration is not None and not duration > 0.0:
        raise ParameterError('--duration', f'must be > 0 (got {duration!r})')
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    try:
        return _record(out, topics, duration, storage, wait, node_name, log, stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _record(out, topics, duration, storage, wait, node_name, log, stop):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from ..nodes.environment import check_ros_environment, executor_choice
    from ..nodes.runner import make_executor
    from .bags import BagRecorder

    check_ros_environment()     # the graph it joins: one line for a bad variable, exit 2
    choice = executor_choice('single')
    events = choice == 'events'
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node(node_name, context=context)
    executor = make_executor(choice, context)
    executor.add_node(node)
    recorder = None
    try:
        types = _discover(node, list(topics), wait, stop)
        if types is None:       # interrupted before the topics had publishers: no bag
            raise KeyboardInterrupt
        # The EventsExecutor cannot hand a raw subscription its message info (rclpy 7.1.6):
        # its bag is stamped when each callback runs, not when the message arrived.
        recorder = BagRecorder(node, out, types, storage=storage, arrival_stamps=not events)
        if log:
            log(f'recording {", ".join(recorder.counts)} into {recorder.path}'
                + (' (EventsExecutor: stamped at each callback)' if events else ''))
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            executor.spin_once(timeout_sec=0.05)
        return dict(recorder.counts)
    finally:
        if recorder is not None:
            recorder.close()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def run(args):
    """Run ``forcectl record``; return the exit status."""
    counts = record(args.out, args.topic or DEFAULT_TOPICS, duration=args.duration,
                    storage=args.storage, wait=args.wait,
                    log=lambda text: sys.stdout.write(f'forcectl record: {text}\n'))
    for topic, count in counts.items():
        sys.stdout.write(f'  {topic:<32} {count:>8} messages\n')
    sys.stdout.write(f'bag written to {args.out}\n')
    return 0
