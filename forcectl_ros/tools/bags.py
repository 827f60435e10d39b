"""
rosbag2 bags: record the loop's topics (MCAP) and read an identification record back.

Both sides use `rosbags <https://gitlab.com/ternaris/rosbags>`_ (pinned in
``requirements.txt``): its rosbag2 writer produces the ``metadata.yaml`` + MCAP (or
sqlite3) directory that ``ros2 bag``, Foxglove and PlotJuggler open, with each topic's
message definition and type hash; its reader opens MCAP and sqlite3 bags as
``ros2 bag record`` writes them on a real cell.  The recorder takes the serialized
messages as they arrive (``raw=True`` subscriptions): nothing is serialised by hand.

Reading (:func:`read_series`) turns a bag into the rows of ``forcectl identify``:

- the force: ``force_sign * wrench.force.<axis.normal>`` of ``WrenchStamped`` at the
  header stamp (the bag's receive time when the stamp is zero);
- the command: ``force_sign * linear.<axis.normal>`` of ``Twist`` or ``TwistStamped``
  (the velocity into the surface), or ``vector.z`` of the controller's ``~/state``
  (``Vector3Stamped``, already the normal command, stamped with its wrench sample:
  paired exactly; a sample whose wrench message the bag lost keeps its command, with no
  force, a lost state holds the command before it).  A ``Twist`` carries no stamp: the
  command answering sample ``k`` is the last one the bag received before sample ``k + 1``
  (receive order, so it
  works in real time and in lockstep alike), with the index offset between the two
  streams median-filtered so that a command the bag received just after the next sample
  still answers its own (:func:`_pair_by_receive_order`).
"""

import importlib
import math
import os
import threading
from dataclasses import dataclass, field

import numpy as np

from ..base.errors import RecordingError

__all__ = [
    'STORAGES',
    'check_new_bag_path',
    'COMMAND_TYPES',
    'WRENCH_TYPE',
    'BagSeries',
    'find_topic',
    'read_series',
    'write_series',
    'BagRecorder',
]

STORAGES = ('mcap', 'sqlite3')
"""Storage plugins a bag is written with."""

WRENCH_TYPE = 'geometry_msgs/msg/WrenchStamped'
COMMAND_TYPES = ('geometry_msgs/msg/Twist', 'geometry_msgs/msg/TwistStamped',
                 'geometry_msgs/msg/Vector3Stamped')
"""Command topic types :func:`read_series` reads (the last: the controller's ``~/state``)."""


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True)
class BagSeries:
    """
    The identification rows read from a bag.

    Attributes
    ----------
    t : ndarray
        Wrench sample times (header stamps) [s], from the first sample.
    command : ndarray
        Normal velocity command for each sample [m/s] (``nan`` before the first command).
    force : ndarray
        Pressing force [N].
    wrench_topic, command_topic : str
        The topics read.
    command_type : str
    info : dict
        Counts and the pairing used (for the document's ``source``).
    """

    t: np.ndarray = field(repr=False)
    command: np.ndarray = field(repr=False)
    force: np.ndarray = field(repr=False)
    wrench_topic: str = ''
    command_topic: str = ''
    command_type: str = ''
    info: dict = field(default_factory=dict)


def find_topic(topics, name):
    """
    Return the bag topic meant by ``name``: exact, with a leading ``/``, or a unique suffix.

    Parameters
    ----------
    topics : iterable of str
        Topics of the bag.
    name : str
        ``wrench``, ``/wrench``, ``/ns/wrench``...

    Raises
    ------
    RecordingError
        When no topic or several match (the message lists the bag's topics).
    """
    topics = sorted(topics)
    for candidate in (name, '/' + name.lstrip('/')):
        if candidate in topics:
            return candidate
    suffix = '/' + name.strip('/')
    matches = [topic for topic in topics if topic.endswith(suffix)]
    if len(matches) == 1:
        return matches[0]
    listing = ', '.join(topics) or 'none'
    if matches:
        raise RecordingError(f'--bag: topic {name!r} is ambiguous: {", ".join(matches)} '
                             '(name one in full)')
    raise RecordingError(f'--bag: no topic {name!r} in the bag (topics: {listing})')


def _stamp_ns(header):
    """Header stamp in integer nanoseconds (a float of epoch seconds keeps only ~0.2 us)."""
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def read_series(path, *, wrench_topic='wrench', cmd_topic='cmd_vel', axis='x',
                force_sign=1.0):
    """
    Read the force and command of a rosbag2 bag (MCAP or sqlite3) as identification rows.

    Parameters
    ----------
    path : str
        The bag directory (``metadata.yaml`` and the storage files).
    wrench_topic, cmd_topic : str
        Topics (matched as :func:`find_topic` does).
    axis : str
        ``axis.normal``: ``'x'``, ``'y'`` or ``'z'``.
    force_sign : float
        ``force_sign`` (+1 or -1): turns the reading into pressing force and the
        published velocity into the velocity into the surface.

    Returns
    -------
    BagSeries

    Raises
    ------
    RecordingError
        For a missing or unreadable bag, a missing topic, an unsupported type, no samples.
    """
    from pathlib import Path

    from rosbags.highlevel import AnyReader

    path = os.fspath(path)
    if not os.path.isdir(path):
        what = 'no such directory' if not os.path.exists(path) else 'not a directory'
        raise RecordingError(f'--bag: {what}: {path} (a rosbag2 bag is a directory with '
                             'metadata.yaml)')
    if not os.path.isfile(os.path.join(path, 'metadata.yaml')):
        raise RecordingError(f'--bag: {path} has no metadata.yaml: not a rosbag2 bag')
    if axis not in ('x', 'y', 'z'):
        raise RecordingError(f'axis.normal: must be x, y or z (got {axis!r})')
    try:
        reader = AnyReader([Path(path)], default_typestore=_typestore())
        reader.open()
    except Exception as error:  # noqa: BLE001 - rosbags raises several kinds; one line
        raise RecordingError(f'--bag: cannot read {path}: {_one_line(error)}') from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        wrench = find_topic(topics, wrench_topic)
        command = find_topic(topics, cmd_topic)
        if topics[wrench] != WRENCH_TYPE:
            raise RecordingError(f'--bag: topic {wrench} is {topics[wrench]}, not '
                                 f'{WRENCH_TYPE}')
        command_type = topics[command]
        if command_type not in COMMAND_TYPES:
            raise RecordingError(f'--bag: topic {command} is {command_type}; the command must '
                                 'be ' + ', '.join(COMMAND_TYPES))
        connections = [c for c in reader.connections if c.topic in (wrench, command)]
        w_log, w_stamp, w_force = [], [], []
        c_log, c_stamp, c_value = [], [], []
        for connection, timestamp, raw in reader.messages(connections=connections):
            try:
                msg = reader.deserialize(raw, connection.msgtype)
            except Exception as error:  # noqa: BLE001 - a corrupt message: one line
                raise RecordingError(f'--bag: cannot decode a {connection.msgtype} message '
                                     f'on {connection.topic}: {_one_line(error)}') from None
            if connection.topic == wrench:
                w_log.append(timestamp)
                w_stamp.append(_stamp_ns(msg.header))
                w_force.append(force_sign * getattr(msg.wrench.force, axis))
            elif command_type.endswith('Vector3Stamped'):
                c_log.append(timestamp)
                c_stamp.append(_stamp_ns(msg.header))
                c_value.append(msg.vector.z)
            else:
                twist = msg.twist if command_type.endswith('TwistStamped') else msg
                c_log.append(timestamp)
                c_stamp.append(0)
                c_value.append(force_sign * getattr(twist.linear, axis))
    except RecordingError:
        raise
    except Exception as error:  # noqa: BLE001 - storage errors surface while iterating
        raise RecordingError(f'--bag: cannot read {path}: {_one_line(error)}') from None
    finally:
        reader.close()
    if not w_log:
        raise RecordingError(f'--bag: no message on {wrench}')
    if not c_log:
        raise RecordingError(f'--bag: no message on {command}')
    w_log = np.asarray(w_log, dtype=np.int64)
    stamps = np.asarray(w_stamp, dtype=np.int64)
    times_ns = np.where(stamps > 0, stamps, w_log)      # receive time for an unset stamp
    forces = np.asarray(w_force, dtype=float)
    values = np.asarray(c_value, dtype=float)
    if command_type.endswith('Vector3Stamped'):
        # one row per stamp of either topic: a sample whose wrench message the bag lost still
        # has its command (the state), a lost state holds the command before it
        c_stamps = np.asarray(c_stamp, dtype=np.int64)
        all_ns = np.union1d(times_ns, c_stamps[c_stamps > 0])
        force_at = dict(zip(times_ns.tolist(), forces))
        command_at = dict(zip(c_stamps.tolist(), values))
        forces = np.array([force_at.get(key, math.nan) for key in all_ns.tolist()])
        commands = np.array([command_at.get(key, math.nan) for key in all_ns.tolist()])
        commands = _hold(commands)
        times_ns = all_ns
        pairing = 'stamp'
    else:
        commands, disagree = _pair_by_receive_order(w_log, np.asarray(c_log, dtype=np.int64),
                                                    values)
        pairing = 'receive order'
    origin_ns = int(np.min(times_ns))
    times = (times_ns - origin_ns) * 1e-9
    origin = origin_ns * 1e-9
    info = {'bag': os.path.abspath(path), 'wrench_topic': wrench, 'command_topic': command,
            'command_type': command_type, 'wrench_messages': int(len(w_log)),
            'command_messages': int(len(c_log)), 'pairing': pairing,
            'paired': int(np.count_nonzero(np.isfinite(commands))),
            'time_origin': origin}
    if pairing == 'receive order':
        info['pairing_outliers'] = disagree
        if disagree > 0.05:
            info['pairing_warning'] = (
                f'{100 * disagree:.0f} % of the commands were received out of step with the '
                'samples (a lockstep run faster than real time, or a loaded recorder): the '
                "pairing may be off by a sample; record the controller's ~/state and pass "
                '--cmd-topic /force_controller/state for an exact pairing')
    return BagSeries(t=times, command=commands, force=forces, wrench_topic=wrench,
                     command_topic=command, command_type=command_type, info=info)


def _hold(values):
    """Replace each ``nan`` by the last finite value before it (``nan`` before the first)."""
    index = np.where(np.isfinite(values), np.arange(len(values)), -1)
    np.maximum.accumulate(index, out=index)
    return np.where(index >= 0, values[np.maximum(index, 0)], np.nan)


def _pair_by_receive_order(w_log, c_log, values, window=101):
    """
    Return the command answering each wrench sample, from the receive times alone.

    Command ``j`` nominally answers the last sample received before it, ``i(j)``.  In a
    burst the recorder can receive a sample before the command answering the one
    before it; such an inversion shows as an outlier of the index offset ``i(j) - j``,
    which is therefore median-filtered over ``window`` commands (one command per sample,
    the controller's event mode, gives a constant offset between losses).  Sample ``k``
    gets the last command paired with it, or holds the one before (``nan`` before the
    first command).  Also returns the share of commands whose own offset disagrees with
    the filtered one (a few per cent in a real-time run; many: the receive times do not
    order the two streams).
    """
    w_order = np.argsort(w_log, kind='stable')
    c_order = np.argsort(c_log, kind='stable')
    w_sorted, c_sorted, v_sorted = w_log[w_order], c_log[c_order], values[c_order]
    nominal = np.searchsorted(w_sorted, c_sorted, side='right') - 1
    offset = nominal - np.arange(len(c_sorted))
    half = window // 2
    padded = np.pad(offset, half, mode='edge')
    smooth = np.median(np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1), axis=1)
    partner = np.arange(len(c_sorted)) + np.round(smooth).astype(np.int64)
    commands_sorted = np.full(len(w_sorted), np.nan)
    valid = (partner >= 0) & (partner < len(w_sorted))
    commands_sorted[partner[valid]] = v_sorted[valid]      # the last one wins
    held = _hold(commands_sorted)                         # a lost command: the one before
    commands = np.empty(len(w_sorted))
    commands[w_order] = held
    outliers = float(np.mean(offset != np.round(smooth))) if len(offset) else 0.0
    return commands, outliers


def _one_line(error):
    return ' '.join(str(error).split()) or type(error).__name__


def write_series(path, t, command, force, *, storage='mcap', command_type='Twist', axis='x',
                 force_sign=1.0, wrench_topic='/wrench', cmd_topic='/cmd_vel',
                 command_delay=2e-4):
    """
    Write a time series as a rosbag2 bag, as the nodes would have published it.

    For tests and conversions: each row becomes a ``WrenchStamped`` stamped ``t`` and a
    command ``command_delay`` later (``Twist``, ``TwistStamped`` or the controller's
    ``Vector3Stamped`` state), serialised by rosbags.

    Parameters
    ----------
    path : str
        New bag directory (must not exist).
    t, command, force : array_like
        Rows [s], [m/s] (into the surface), [N] (pressing).
    storage : {'mcap', 'sqlite3'}
    command_type : {'Twist', 'TwistStamped', 'Vector3Stamped'}
    axis : str
    force_sign : float
    command_delay : float or array_like
        Receive time of each command after its sample [s] (one per row allowed).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if storage not in STORAGES:
        raise RecordingError(f'storage: must be one of {", ".join(STORAGES)} (got {storage!r})')
    store = _typestore()
    types = store.types
    time_type = types['builtin_interfaces/msg/Time']
    header_type = types['std_msgs/msg/Header']
    vector = types['geometry_msgs/msg/Vector3']

    def header(ns):
        return header_type(stamp=time_type(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                           frame_id='')

    def vec(value):
        values = {'x': 0.0, 'y': 0.0, 'z': 0.0}
        values[axis] = float(value)
        return vector(**values)

    msgtype = f'geometry_msgs/msg/{command_type}'
    plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
    base_ns = 1_700_000_000 * 1_000_000_000
    delays = np.broadcast_to(np.round(np.asarray(command_delay, float) * 1e9).astype(np.int64),
                             np.shape(t))
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        w_conn = writer.add_connection(wrench_topic, WRENCH_TYPE, typestore=store)
        c_conn = writer.add_connection(cmd_topic, msgtype, typestore=store)
        zero = vector(x=0.0, y=0.0, z=0.0)
        for ti, ui, fi, delay_ns in zip(np.asarray(t, float), np.asarray(command, float),
                                        np.asarray(force, float), delays.tolist()):
            stamp = base_ns + int(round(ti * 1e9))
            wrench = types[WRENCH_TYPE](header=header(stamp), wrench=types[
                'geometry_msgs/msg/Wrench'](force=vec(force_sign * fi), torque=zero))
            writer.write(w_conn, stamp, store.serialize_cdr(wrench, WRENCH_TYPE))
            if command_type == 'Vector3Stamped':
                msg = types[msgtype](header=header(stamp), vector=vector(x=fi, y=0.0, z=ui))
            else:
                twist = types['geometry_msgs/msg/Twist'](linear=vec(force_sign * ui),
                                                          angular=zero)
                msg = (types[msgtype](header=header(stamp + delay_ns), twist=twist)
                       if command_type == 'TwistStamped' else twist)
            writer.write(c_conn, stamp + delay_ns, store.serialize_cdr(msg, msgtype))


def check_new_bag_path(path):
    """
    Refuse a bag directory that cannot be created (``RecordingError``, one line).

    A bag is written into a new directory: ``path`` must not exist, and its folder must
    exist and be writable.
    """
    full = os.path.abspath(path)
    if os.path.exists(full):
        raise RecordingError(f'{path}: exists already (a bag is written into a new directory)')
    parent = os.path.dirname(full)
    if not os.path.isdir(parent):
        raise RecordingError(f'{path}: its folder {parent} does not exist')
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RecordingError(f'{path}: its folder {parent} is not writable')


class BagRecorder:
    """
    Record topics of a running ROS graph into a rosbag2 bag (MCAP by default).

    A guest on the caller's node: it creates one ``raw=True`` subscription per topic and
    writes each serialized message with the time it reached the process (rmw's
    ``received_timestamp``, as ``ros2 bag record`` does; the node's clock if missing, or
    when ``arrival_stamps`` is false) through rosbags' writer.  The subscription's
    reliability follows the publishers' (reliable when every publisher is, best effort
    otherwise), so it matches sensor drivers and the nodes alike.

    Parameters
    ----------
    node : rclpy.node.Node
        Spins the subscriptions.
    path : str
        New bag directory (must not exist).
    topics : mapping of str to str
        Topic name -> message type (``'geometry_msgs/msg/WrenchStamped'``).
    storage : {'mcap', 'sqlite3'}
    depth : int
        Queue depth of the subscriptions.
    arrival_stamps : bool
        Stamp each message with rmw's ``received_timestamp`` (the callbacks take the message
        info).  False: with the node's clock when the callback runs, for rclpy's
        EventsExecutor, which in rclpy 7.1.6 cannot pass the message info to a raw
        subscription (``SystemError: null argument to internal routine``).
    taps : mapping of str to callable, optional
        Topic -> ``callback(message)``: each message of that topic, written to the bag, is
        also handed to the callback deserialized (in the executor's thread, after the
        write), so a caller that needs the messages too does not subscribe a second time
        (the same message delivered and called back twice).  A tapped topic is subscribed
        reliable unless a publisher already is best effort.
    """

    def __init__(self, node, path, topics, *, storage='mcap', depth=1000, arrival_stamps=True,
                 taps=None):
        from rosbags.rosbag2 import StoragePlugin, Writer

        if storage not in STORAGES:
            raise RecordingError(f'--storage: must be one of {", ".join(STORAGES)} '
                                 f'(got {storage!r})')
        check_new_bag_path(path)
        taps = dict(taps or {})
        unknown = sorted(set(taps) - set(topics))
        if unknown:
            raise RecordingError(f'{unknown[0]}: a tap on a topic that is not recorded')
        self.node = node
        self.path = os.path.abspath(path)
        self._lock = threading.Lock()
        self._store = _typestore()
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        self._writer = Writer(self.path, version=9, storage_plugin=plugin)
        self._writer.open()
        self._closed = False
        self.counts = {}
        self._subscriptions = []
        self._clock = node.get_clock()
        self._arrival_stamps = bool(arrival_stamps)
        for topic, msgtype in topics.items():
            self.add(topic, msgtype, depth=depth, tap=taps.get(topic))

    def add(self, topic, msgtype, *, depth=1000, tap=None):
        """Record one more topic (its messages from now on); ``tap`` as in the class."""
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        if msgtype not in self._store.types:
            raise RecordingError(f'{topic}: unknown message type {msgtype!r}')
        package, _, name = msgtype.split('/')
        msg_class = getattr(importlib.import_module(f'{package}.msg'), name)
        resolved = self.node.resolve_topic_name(topic)
        publishers = self.node.get_publishers_info_by_topic(resolved)
        reliable = (bool(publishers) or tap is not None) and all(
            info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in publishers)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                         reliability=(ReliabilityPolicy.RELIABLE if reliable
                                      else ReliabilityPolicy.BEST_EFFORT))
        with self._lock:
            connection = self._writer.add_connection(resolved, msgtype, typestore=self._store)
            self.counts[resolved] = 0
        self._subscriptions.append(self.node.create_subscription(
            msg_class, resolved, self._writer_for(connection, resolved, msg_class, tap), qos,
            raw=True))

    def _writer_for(self, connection, name, msg_class, tap):
        from rclpy.serialization import deserialize_message

        clock = self._clock

        def write(data, stamp):
            with self._lock:
                if self._closed:
                    return
                self._writer.write(connection, int(stamp), data)
                self.counts[name] += 1
            if tap is not None:
                tap(deserialize_message(data, msg_class))

        def on_message(data, info):
            # the time the message reached this process (rmw's received_timestamp, as
            # ros2 bag records it): the order of arrival, not the order the executor ran the
            # callbacks in (which mixes topics of a burst)
            stamp = info.get('received_timestamp') if isinstance(info, dict) else None
            write(data, stamp or clock.now().nanoseconds)

        def on_message_now(data):
            write(data, clock.now().nanoseconds)

        return on_message if self._arrival_stamps else on_message_now

    def close(self):
        """Stop recording and finish the bag (``metadata.yaml``); safe to call twice."""
        for subscription in self._subscriptions:
            self.node.destroy_subscription(subscription)
        self._subscriptions = []
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()
        return self.path
