"""
The raw readers (``msgs.WrenchReader``, ``msgs.TwistReader``) read what serializers write.

The controller subscribes to ``wrench`` raw and reads the stamp, frame and one force
component from the bytes; sim_plant reads ``cmd_vel`` the same way.  The references are two
serializers they share no code with: rclpy's (the typed message the nodes used to take,
little endian) and rosbags' (also big endian).  Bytes that are no such message give
``None``, never an exception; over DDS a wrench of them is a bad sample the supervisor
drops, a command of them is ignored by the plant.
"""

import math
import struct

import pytest
from geometry_msgs.msg import Twist, TwistStamped, WrenchStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from node_harness import parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message

from forcectl_ros.nodes.msgs import TwistReader, TwistWriter, WrenchReader

INT32 = st.integers(-2**31, 2**31 - 1)
UINT32 = st.integers(0, 2**32 - 1)
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
FRAMES = st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'),
                 max_size=40)


def _message(sec, nanosec, frame, force, torque=(0.0, 0.0, 0.0)):
    msg = WrenchStamped()
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = frame
    msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = force
    msg.wrench.torque.x, msg.wrench.torque.y, msg.wrench.torque.z = torque
    return msg


def _same(value, expected):
    return value == expected or (math.isnan(value) and math.isnan(expected))


@settings(max_examples=300, deadline=None)
@given(sec=INT32, nanosec=UINT32, frame=FRAMES, force=st.tuples(FLOATS, FLOATS, FLOATS),
       torque=st.tuples(FLOATS, FLOATS, FLOATS))
def test_reads_what_rclpy_serializes(sec, nanosec, frame, force, torque):
    data = serialize_message(_message(sec, nanosec, frame, force, torque))
    for index, axis in enumerate('xyz'):
        reader = WrenchReader(axis)
        got = reader.read(data)
        assert got[:3] == (sec, nanosec, frame)
        assert _same(got[3], force[index])
        library = reader._library(data)     # rclpy's own deserializer, the fallback
        assert library[:3] == got[:3] and _same(library[3], got[3])


@settings(max_examples=150, deadline=None)
@given(sec=INT32, nanosec=UINT32, frame=FRAMES, force=st.tuples(FLOATS, FLOATS, FLOATS),
       little=st.booleans())
def test_reads_what_rosbags_serializes_in_either_byte_order(sec, nanosec, frame, force, little):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    Time = store.types['builtin_interfaces/msg/Time']
    Header = types['std_msgs/msg/Header']
    Vector3 = types['geometry_msgs/msg/Vector3']
    Wrench = types['geometry_msgs/msg/Wrench']
    Stamped = types['geometry_msgs/msg/WrenchStamped']
    msg = Stamped(Header(Time(sec, nanosec), frame),
                  Wrench(Vector3(*force), Vector3(1.0, 2.0, 3.0)))
    data = bytes(store.serialize_cdr(msg, 'geometry_msgs/msg/WrenchStamped',
                                     little_endian=little))
    assert data[1] == (1 if little else 0)
    got = WrenchReader('z').read(data)
    assert got[:3] == (sec, nanosec, frame) and _same(got[3], force[2])


@pytest.mark.parametrize('frame', ['', 'a', 'tool0', 'abcdefg', 'ft_sensor_link', 'ünï'])
def test_every_truncation_is_refused(frame):
    # the string's length moves the force's 8-byte alignment: every cut of every layout
    data = serialize_message(_message(7, 8, frame, (1.0, 2.0, 3.0)))
    reader = WrenchReader('x')
    assert reader.read(data) == (7, 8, frame, 1.0)
    for size in range(len(data)):
        assert reader.read(data[:size]) is None, size


@pytest.mark.parametrize(('name', 'edit'), [
    ('no NUL after the frame', lambda d: d[:21] + b'X' + d[22:]),
    ('frame longer than the message', lambda d: d[:12] + struct.pack('<I', 2**31) + d[16:]),
    ('zero-length string', lambda d: d[:12] + struct.pack('<I', 0) + d[16:]),
    ('frame not UTF-8', lambda d: d[:16] + b'\xff\xfe\xfd\xfc\xfb' + d[21:]),
])
def test_a_broken_message_is_refused(name, edit):
    data = serialize_message(_message(1, 2, 'tool0', (4.0, 5.0, 6.0)))
    assert WrenchReader('z').read(data) == (1, 2, 'tool0', 6.0)
    assert WrenchReader('z').read(edit(data)) is None, name


@settings(max_examples=500, deadline=None)
@given(data=st.binary(max_size=120))
def test_any_bytes_give_a_sample_or_none_never_an_exception(data):
    result = WrenchReader('z').read(data)
    assert result is None or (len(result) == 4 and isinstance(result[3], float))


def test_the_frame_is_decoded_once_while_it_does_not_change():
    reader = WrenchReader('z')
    first = reader.read(serialize_message(_message(1, 0, 'tool0', (0.0, 0.0, 1.0))))
    second = reader.read(serialize_message(_message(2, 0, 'tool0', (0.0, 0.0, 2.0))))
    assert first[2] is second[2]
    other = reader.read(serialize_message(_message(3, 0, 'flange', (0.0, 0.0, 3.0))))
    assert other == (3, 0, 'flange', 3.0)


@pytest.mark.ros
def test_the_controller_drops_bytes_that_are_no_wrench_as_bad_samples(ros):
    from forcectl_ros.nodes.force_controller import ForceControllerNode

    node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=[
        parameter('autostart', True), parameter('safety.wrench_timeout', 10.0)]))
    publisher = ros.client_node.create_publisher(WrenchStamped, 'wrench', QoSProfile(
        depth=50, reliability=ReliabilityPolicy.RELIABLE))
    ros.spin_until(lambda: node._wrench_sub.get_publisher_count() > 0
                   and publisher.get_subscription_count() > 0, 10.0, 'matching')
    good = serialize_message(_message(1_797_000_000, 0, '', (10.0, 0.0, 0.0)))
    publisher.publish(good)
    ros.spin_until(lambda: node.supervisor.status().samples == 1, 10.0, 'the first sample')
    for _ in range(3):
        publisher.publish(good[:30])             # a truncated message, raw bytes over DDS
    ros.spin_until(lambda: node.unreadable_samples == 3, 10.0, 'three unreadable samples')
    status = node.supervisor.status()
    assert status.samples == 4 and status.dropped_bad == 3
    values = {kv.key: kv.value for kv in node.diagnostic_status().values}
    assert values['unreadable_samples'] == '3' and values['dropped_bad_samples'] == '3'
    assert node.commands_published == 4          # the previous command stood for each


def _twist(stamped, linear, angular=(0.5, 0.25, -0.125), frame='base', stamp=(3, 4)):
    msg = TwistStamped() if stamped else Twist()
    body = msg.twist if stamped else msg
    body.linear.x, body.linear.y, body.linear.z = linear
    body.angular.x, body.angular.y, body.angular.z = angular
    if stamped:
        msg.header.frame_id = frame
        msg.header.stamp.sec, msg.header.stamp.nanosec = stamp
    return msg


@settings(max_examples=200, deadline=None)
@given(stamped=st.booleans(), linear=st.tuples(FLOATS, FLOATS, FLOATS), frame=FRAMES,
       normal=st.sampled_from('xyz'), tangential=st.sampled_from('xyz'),
       sign=st.sampled_from([1.0, -1.0]))
def test_twist_reader_reads_what_rclpy_serializes(stamped, linear, frame, normal, tangential,
                                                 sign):
    data = serialize_message(_twist(stamped, linear, frame=frame))
    reader = TwistReader(stamped, normal, tangential, sign)
    got = reader.read(data)
    axes = 'xyz'
    assert _same(got[0], sign * linear[axes.index(normal)])
    assert _same(got[1], linear[axes.index(tangential)])
    library = reader._library(data)
    assert _same(library[0], got[0]) and _same(library[1], got[1])


@pytest.mark.parametrize('stamped', [False, True])
@pytest.mark.parametrize('little', [True, False])
def test_twist_reader_reads_what_rosbags_serializes(stamped, little):
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    vector = types['geometry_msgs/msg/Vector3']
    twist = types['geometry_msgs/msg/Twist'](vector(0.1, -0.2, 0.3), vector(1.0, 2.0, 3.0))
    if stamped:
        header = types['std_msgs/msg/Header'](types['builtin_interfaces/msg/Time'](5, 6),
                                              'tool0_frame')
        msg, name = types['geometry_msgs/msg/TwistStamped'](header, twist), \
            'geometry_msgs/msg/TwistStamped'
    else:
        msg, name = twist, 'geometry_msgs/msg/Twist'
    data = bytes(store.serialize_cdr(msg, name, little_endian=little))
    assert TwistReader(stamped, 'z', 'y', -1.0).read(data) == (-0.3, -0.2)


@pytest.mark.parametrize('stamped', [False, True])
def test_twist_reader_is_the_inverse_of_the_writer_and_refuses_every_truncation(stamped):
    writer = TwistWriter(stamped=stamped, normal_axis='x', tangential_axis='y', sign=-1.0,
                         frame_id='base_link')
    data = serialize_message(writer.fill(0.004, 0.025, 1_797_000_000_000_000_000))
    reader = TwistReader(stamped, 'x', 'y', -1.0)
    assert reader.read(data) == (0.004, 0.025)
    for size in range(len(data)):
        assert reader.read(data[:size]) is None, size


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=120), stamped=st.booleans())
def test_twist_reader_gives_a_command_or_none_for_any_bytes(data, stamped):
    result = TwistReader(stamped, 'x', 'y', 1.0).read(data)
    assert result is None or (len(result) == 2 and all(isinstance(v, float) for v in result))


@pytest.mark.ros
def test_sim_plant_ignores_command_bytes_that_are_no_twist(ros):
    from forcectl_ros.nodes.msgs import COMMAND_QOS
    from forcectl_ros.nodes.sim_plant import SimPlantNode

    plant = ros.add(SimPlantNode(context=ros.context, parameter_overrides=[
        parameter('lockstep', False)]))
    publisher = ros.client_node.create_publisher(Twist, 'cmd_vel', COMMAND_QOS)
    ros.spin_until(lambda: plant._command_sub.get_publisher_count() > 0
                   and publisher.get_subscription_count() > 0, 10.0, 'matching')
    good = serialize_message(_twist(False, (0.002, 0.0, 0.0)))
    publisher.publish(good)
    ros.spin_until(lambda: plant.commands_received == 1, 10.0, 'the command')
    assert plant._v_normal == pytest.approx(0.002)
    publisher.publish(good[:20])
    ros.spin_until(lambda: plant.unreadable_commands == 1, 10.0, 'the unreadable command')
    assert plant.commands_received == 1 and plant._v_normal == pytest.approx(0.002)
