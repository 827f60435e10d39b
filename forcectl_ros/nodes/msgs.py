"""
Message plumbing shared by the nodes: QoS profiles, stamps, axes, reused messages.

The per-sample helpers allocate nothing: a :class:`TwistWriter` fills one
message object again and again, and :func:`axis_reader` returns a bound
attribute getter for the configured axis.  :class:`WrenchReader` reads the
``wrench`` samples from their serialized bytes (a raw subscription).
"""

import operator
import struct

from geometry_msgs.msg import Twist, TwistStamped, WrenchStamped
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

__all__ = [
    'AXES',
    'SENSOR_QUEUE_DEPTH',
    'SENSOR_QOS',
    'COMMAND_QOS',
    'SENSOR_PUBLISHER_QOS',
    'STATE_QOS',
    'stamp_to_seconds',
    'set_stamp',
    'axis_reader',
    'TwistWriter',
    'WrenchWriter',
    'WrenchReader',
    'TwistReader',
]

AXES = ('x', 'y', 'z')

SENSOR_QUEUE_DEPTH = 100
"""Samples the ``wrench`` subscription holds while the process is busy (0.1 s at 1 kHz)."""

SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SENSOR_QUEUE_DEPTH,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
"""Subscriptions to ``wrench``: best effort like ``qos_profile_sensor_data``, which matches
reliable and best-effort publishers alike, but keep last 100 instead of 5.

With depth 5 a stall of the process longer than 5 ms at 1 kHz (the scheduler on a loaded
2-core machine, a garbage collection) overwrote samples in the queue: 15-41 of 20000 lost in
20 s, and the bare relay lost as many. With 100 the samples wait and are processed in stamp
order when the process runs again (measured: 0 of 20000). Every sample counts for the law's
integral and filter; the burst of commands after a stall ends with the freshest one.
"""

SENSOR_PUBLISHER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                                  reliability=ReliabilityPolicy.RELIABLE,
                                  durability=DurabilityPolicy.VOLATILE)
"""The sim plant's ``wrench`` publisher: reliable so that reliable subscribers (rqt, bags)
match too; a best-effort subscriber gets best-effort delivery."""

COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
"""``cmd_vel``: reliable, small depth (a stale command must not pile up)."""

STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
"""``~/state`` and ``~/truth``: reliable with room for bursts, for plotting and tests."""


def stamp_to_seconds(stamp):
    """Return a ``builtin_interfaces/Time`` as seconds (float)."""
    return stamp.sec + stamp.nanosec * 1e-9


def set_stamp(stamp, nanoseconds):
    """Write an integer time in nanoseconds into a ``builtin_interfaces/Time`` in place."""
    sec, nanosec = divmod(int(nanoseconds), 1_000_000_000)
    stamp.sec = sec
    stamp.nanosec = nanosec


def axis_reader(axis):
    """
    Return a getter of one component of a ``geometry_msgs/Vector3``.

    Parameters
    ----------
    axis : str
        ``'x'``, ``'y'`` or ``'z'``.
    """
    if axis not in AXES:
        raise ValueError(f'axis must be one of x, y, z (got {axis!r})')
    return operator.attrgetter(axis)


class TwistWriter:
    """
    One reused ``Twist``/``TwistStamped`` filled with a normal and a tangential velocity.

    Parameters
    ----------
    stamped : bool
        ``TwistStamped`` (MoveIt Servo, most drivers) instead of ``Twist``.
    normal_axis, tangential_axis : str
        Axes of the normal and the tangential velocity.
    sign : float
        ``force_sign``: +1 publishes the normal velocity as is (positive = into the
        surface), -1 flips it.
    frame_id : str
        ``header.frame_id`` of stamped commands.
    """

    def __init__(self, *, stamped, normal_axis, tangential_axis, sign, frame_id=''):
        if normal_axis == tangential_axis:
            raise ValueError('normal and tangential axes must differ')
        self.stamped = bool(stamped)
        self.msg = TwistStamped() if self.stamped else Twist()
        self._linear = self.msg.twist.linear if self.stamped else self.msg.linear
        if self.stamped:
            self.msg.header.frame_id = frame_id
        self._normal = normal_axis
        self._tangential = tangential_axis
        self._sign = float(sign)

    @property
    def msg_type(self):
        """The message class (``Twist`` or ``TwistStamped``)."""
        return type(self.msg)

    def fill(self, normal, tangential, stamp_ns=None):
        """
        Write the velocities [m/s] (and the stamp of a stamped command) and return the message.

        Parameters
        ----------
        normal : float
            Normal velocity, positive = into the surface (before ``force_sign``).
        tangential : float
            Velocity along ``tangential_axis``.
        stamp_ns : int, optional
            Header stamp in nanoseconds (stamped commands only).
        """
        setattr(self._linear, self._normal, self._sign * normal)
        setattr(self._linear, self._tangential, float(tangential))
        if self.stamped and stamp_ns is not None:
            set_stamp(self.msg.header.stamp, stamp_ns)
        return self.msg


class WrenchWriter:
    """
    One reused ``WrenchStamped`` carrying the pressing force on the normal axis.

    Parameters
    ----------
    normal_axis : str
        Axis of the force.
    sign : float
        ``force_sign``: the published component is ``sign * pressing_force``.
    frame_id : str
        ``header.frame_id``.
    """

    def __init__(self, *, normal_axis, sign, frame_id=''):
        self.msg = WrenchStamped()
        self.msg.header.frame_id = frame_id
        self._force = self.msg.wrench.force
        axis_reader(normal_axis)  # validates the axis name
        self._normal = normal_axis
        self._sign = float(sign)

    def fill(self, force, stamp_ns):
        """Write the pressing force [N] and the stamp [ns]; return the message."""
        setattr(self._force, self._normal, self._sign * force)
        set_stamp(self.msg.header.stamp, stamp_ns)
        return self.msg


_CDR_HEAD = {0: struct.Struct('>iII'), 1: struct.Struct('<iII')}   # sec, nanosec, len(frame)
_CDR_VECTOR = {0: struct.Struct('>3d'), 1: struct.Struct('<3d')}


class _FrameCache:
    """The last ``header.frame_id`` decoded (a stream keeps its frame: decoded once)."""

    __slots__ = ('raw', 'text')

    def __init__(self):
        self.raw = b''
        self.text = ''


def _deserialized(data, msg_type):
    """``msg_type`` from serialized ``data`` by rclpy's deserializer, ``None`` if it cannot."""
    from rclpy.serialization import deserialize_message

    try:
        return deserialize_message(bytes(data), msg_type)
    except Exception:  # noqa: BLE001 - any bytes rmw cannot read are not a message
        return None


def _read_header(data, kind, payload, cache):
    """
    Read a ``std_msgs/Header`` at the start of a plain-CDR message.

    Returns ``(sec, nanosec, frame_id, start)``, ``start`` the offset of the next 8-aligned
    field after the header with ``payload`` more bytes available there, or ``None`` when
    the bytes are too short or the frame is not a NUL-terminated UTF-8 string.
    """
    size = len(data)
    if size < 16:
        return None
    sec, nanosec, length = _CDR_HEAD[kind].unpack_from(data, 4)
    end = 16 + length
    start = 4 + ((end - 4 + 7) & ~7)        # 8-aligned from the end of the encapsulation
    if length == 0 or start + payload > size or data[end - 1] != 0:
        return None
    frame = data[16:end - 1]
    if frame != cache.raw:
        try:
            text = frame.decode('utf-8')
        except UnicodeDecodeError:
            return None
        cache.raw, cache.text = frame, text
    return sec, nanosec, cache.text, start


class WrenchReader:
    """
    Read a ``geometry_msgs/WrenchStamped`` from its serialized bytes: stamp, frame, one force.

    For the 1 kHz ``wrench`` subscription (``raw=True``).  rclpy's typed take builds every
    message as Python objects (the message, its header, stamp, wrench and two vectors, each
    constructed twice by the conversion): on the two-core bench machine a subscriber paid
    about 65 us of CPU per sample more for it than for the bytes, 6.5 % of a core at 1 kHz.
    The plain CDR encodings (XCDR1, little or big endian: what Fast DDS and Cyclone DDS send
    for ROS types) are read directly: the encapsulation header, then ``int32 sec``,
    ``uint32 nanosec``, ``string frame_id`` (``uint32`` length with the terminating NUL), the
    force ``float64[3]`` aligned to 8 bytes from the end of the header, the torque after
    it.  Any other encapsulation goes through rclpy's own deserializer, as the typed take
    would.  A message that does not read (truncated, a frame without its NUL or not UTF-8)
    is ``None``: the node takes it as a bad sample.

    Parameters
    ----------
    normal_axis : str
        ``'x'``, ``'y'`` or ``'z'``: the force component returned.
    """

    __slots__ = ('_axis', '_cache')

    def __init__(self, normal_axis):
        axis_reader(normal_axis)  # validates the axis name
        self._axis = AXES.index(normal_axis)
        self._cache = _FrameCache()

    def read(self, data):
        """
        Return ``(sec, nanosec, frame_id, force)`` of one serialized message, or ``None``.

        Parameters
        ----------
        data : bytes
            The serialized message (CDR with its 4-byte encapsulation header).

        Returns
        -------
        tuple or None
            Header stamp (``int``, ``int``), ``header.frame_id`` (``str``) and the
            ``wrench.force`` component of ``normal_axis`` [N, as published]; ``None``
            when the bytes are not a ``WrenchStamped``.
        """
        if len(data) >= 4 and data[0] == 0 and data[1] <= 1:
            kind = data[1]
            header = _read_header(data, kind, 48, self._cache)   # force and torque follow
            if header is None:
                return None
            sec, nanosec, frame, start = header
            return sec, nanosec, frame, _CDR_VECTOR[kind].unpack_from(data, start)[self._axis]
        return self._library(data)

    def _library(self, data):
        msg = _deserialized(data, WrenchStamped)
        if msg is None:
            return None
        stamp = msg.header.stamp
        force = msg.wrench.force
        return stamp.sec, stamp.nanosec, msg.header.frame_id, (force.x, force.y,
                                                               force.z)[self._axis]


class TwistReader:
    """
    Read the normal and tangential velocity of a serialized ``Twist`` or ``TwistStamped``.

    For ``sim_plant``'s ``cmd_vel`` subscription (``raw=True``), as :class:`WrenchReader` for
    the controller: plain CDR read directly (``Twist``: ``linear`` then ``angular``, three
    ``float64`` each, from the end of the encapsulation header; ``TwistStamped``: a header
    first), other encapsulations through rclpy's deserializer, ``None`` for bytes that do
    not read.  The inverse of :meth:`TwistWriter.fill`: the normal velocity times ``sign``.

    Parameters
    ----------
    stamped : bool
        ``TwistStamped`` instead of ``Twist``.
    normal_axis, tangential_axis : str
    sign : float
        ``force_sign``.
    """

    __slots__ = ('_stamped', '_normal', '_tangential', '_sign', '_cache')

    def __init__(self, stamped, normal_axis, tangential_axis, sign):
        axis_reader(normal_axis)
        axis_reader(tangential_axis)
        self._stamped = bool(stamped)
        self._normal = AXES.index(normal_axis)
        self._tangential = AXES.index(tangential_axis)
        self._sign = float(sign)
        self._cache = _FrameCache()

    @property
    def msg_type(self):
        """``TwistStamped`` or ``Twist``."""
        return TwistStamped if self._stamped else Twist

    def read(self, data):
        """Return ``(normal, tangential)`` [m/s] of one serialized command, or ``None``."""
        if len(data) >= 4 and data[0] == 0 and data[1] <= 1:
            kind = data[1]
            if self._stamped:
                header = _read_header(data, kind, 48, self._cache)
                if header is None:
                    return None
                start = header[3]
            else:
                start = 4
                if len(data) < start + 48:
                    return None
            linear = _CDR_VECTOR[kind].unpack_from(data, start)
            return self._sign * linear[self._normal], linear[self._tangential]
        return self._library(data)

    def _library(self, data):
        msg = _deserialized(data, self.msg_type)
        if msg is None:
            return None
        linear = msg.twist.linear if self._stamped else msg.linear
        values = (linear.x, linear.y, linear.z)
        return self._sign * values[self._normal], values[self._tangential]
