"""
force_controller over DDS against a hostile sensor driver and a careless operator (issue 10).

The test node publishes WrenchStamped samples with the stamps a lying driver would choose, 1 ms
apart on the wall clock, and calls the services in every state; the node's answers (``~/state``
carries the stamp of the sample it answers) and its supervisor say what it did.
"""

import time

import pytest
from geometry_msgs.msg import Twist, Vector3Stamped, WrenchStamped
from node_harness import parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger

from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.msgs import STATE_QOS

pytestmark = pytest.mark.ros

EPOCH_NS = 1_797_000_000 * 1_000_000_000


class Driver:
    """A sensor driver publishing whatever stamps it likes, one sample per ~1 ms."""

    def __init__(self, ros, overrides):
        self.ros = ros
        self.node = ros.add(ForceControllerNode(
            context=ros.context,
            parameter_overrides=[parameter(k, v) for k, v in overrides.items()]))
        client = ros.client_node
        self.pub = client.create_publisher(WrenchStamped, 'wrench', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.answers = {}
        self.commands = []
        client.create_subscription(Vector3Stamped, '/force_controller/state', self._on_state,
                                   STATE_QOS)
        client.create_subscription(Twist, 'cmd_vel', self.commands.append, 100)
        ros.spin_until(lambda: self.node._wrench_sub.get_publisher_count() > 0
                       and self.pub.get_subscription_count() > 0, 10.0, 'matching')
        self.k = 0

    def _on_state(self, msg):
        stamp = msg.header.stamp
        self.answers[stamp.sec * 1_000_000_000 + stamp.nanosec] = msg

    def send(self, force, stamp_ns=None, frame_id=''):
        """Publish one sample (stamp ``EPOCH + k ms`` unless given; 0 = unstamped)."""
        if stamp_ns is None:
            stamp_ns = EPOCH_NS + self.k * 1_000_000
        self.k += 1
        msg = WrenchStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = frame_id
        msg.wrench.force.x = float(force)
        count = len(self.commands)
        self.answers.pop(stamp_ns, None)
        self.pub.publish(msg)
        self.ros.spin_until(lambda: stamp_ns in self.answers and len(self.commands) > count,
                            10.0, 'the answer')
        self.ros.spin_for(0.0008)   # ~1 ms between samples on the receive clock
        return self.answers[stamp_ns], self.commands[-1]

    def call(self, srv_type, name, request):
        return self.ros.call(srv_type, f'/force_controller/{name}', request)


def _in_contact(driver, samples=250):
    for _ in range(samples):
        driver.send(50.0)
    assert driver.node.state == 'contact'


@pytest.mark.parametrize('lie, mode', [('frozen', 'event'), ('frozen', 'timer'),
                                       ('step_back', 'event'), ('future_outlier', 'event'),
                                       ('zero_stamps', 'event'), ('step_back', 'timer')])
def test_a_lying_stamp_never_freezes_the_loop(ros, lie, mode):
    # Issue 10 item 1: after one badly stamped sample every later sample was dropped, the
    # node's watchdog was fed by the dropped ones and the last command stood for ever.
    # The frozen stamp's trip is timed against 0.05 s; the others must re-anchor within
    # safety.max_bad_samples dropped samples, which feed no watchdog: 0.25 s, so that the
    # ten round trips of a test process held beside another xdist worker do not trip
    # sensor_timeout (seen once: step_back-event).
    timeout = 0.05 if lie == 'frozen' else 0.25
    driver = Driver(ros, {'autostart': True, 'safety.wrench_timeout': timeout,
                          'control.mode': mode})
    _in_contact(driver)
    supervisor = driver.node.supervisor
    last_good = EPOCH_NS + (driver.k - 1) * 1_000_000
    started = time.monotonic()
    if lie == 'future_outlier':
        driver.send(50.0, last_good + 10**15)            # one stamp 11.6 days ahead
    k = 0
    while time.monotonic() - started < 1.0:
        k += 1
        stamp = {'frozen': last_good,
                 'step_back': last_good - 10**10 + k * 1_000_000,
                 'future_outlier': last_good + k * 1_000_000,
                 'zero_stamps': 0}[lie]
        state, command = driver.send(50.0, stamp)
        status = supervisor.status()
        if lie == 'frozen':
            if status.fault:
                break
        elif status.reanchors:
            break
    status = supervisor.status()
    if lie == 'frozen':
        # No accepted sample: sensor_timeout one wrench_timeout after the last fresh one.
        assert status.fault == 'sensor_timeout'
        assert 'dropped for their stamp' in status.reason
        # The trip may come from the watchdog tick between two samples: its zero command
        # follows the last answer.
        ros.spin_until(lambda: driver.commands[-1].linear.x == 0.0, 5.0, 'the zero command')
        tripped = status.last_transition.time
        assert timeout < tripped - supervisor.watchdog_time < timeout + 0.1  # + scheduling
    else:
        # A consistent new timeline: re-anchored after safety.max_bad_samples samples.
        assert status.fault == '' and status.reanchors == 1
        assert k == 10
        before = status.samples - status.dropped_stamp
        for j in range(k + 1, k + 21):
            stamp = 0 if lie == 'zero_stamps' else (
                last_good - 10**10 + j * 1_000_000 if lie == 'step_back'
                else last_good + j * 1_000_000)
            driver.send(50.0, stamp)
        status = supervisor.status()
        assert status.samples - status.dropped_stamp == before + 20   # all reach the law
        assert status.state == 'contact' and status.fault == ''


def test_the_watchdog_is_fed_only_by_accepted_samples(ros):
    driver = Driver(ros, {'autostart': True, 'safety.wrench_timeout': 0.05,
                          'safety.max_bad_samples': 1000})
    _in_contact(driver)
    supervisor = driver.node.supervisor
    for _ in range(500):                                # a NaN stream, bad_samples far away
        driver.send(float('nan'))
        if supervisor.fault_name:
            break
    status = supervisor.status()
    assert status.fault == 'sensor_timeout' and 'bad' in status.reason
    assert status.dropped_bad < 200                     # ~50 samples, not 1000


def test_tare_is_refused_in_a_fault_and_above_the_contact_threshold(ros):
    # Issue 10 item 2: in over_force at ~200 N a tare took the force as its bias, the reset
    # was then accepted and the controller held 230 N of true force in contact.
    driver = Driver(ros, {'autostart': True, 'safety.wrench_timeout': 10.0,
                          'sensor.tare_samples': 20})
    _in_contact(driver)
    for _ in range(40):
        driver.send(200.0)
    assert driver.node.supervisor.fault_name == 'over_force'
    reply = driver.call(Trigger, 'tare', Trigger.Request())
    assert not reply.success and reply.message.startswith('cannot tare in fault over_force')
    for _ in range(25):
        driver.send(200.0)
    assert driver.node.supervisor.bias == 0.0
    reply = driver.call(Trigger, 'reset', Trigger.Request())
    assert not reply.success and 'still above the limit 100.0 N' in reply.message
    for _ in range(300):
        driver.send(50.0)                               # the force comes back below the limit
    assert driver.call(Trigger, 'reset', Trigger.Request()).success
    _in_contact(driver, 20)
    # Disabled at rest with 5 N on the sensor: still refused (a bias must not hide contact).
    assert driver.call(SetBool, 'enable', SetBool.Request(data=False)).success
    driver.send(5.0)
    reply = driver.call(Trigger, 'tare', Trigger.Request())
    assert not reply.success and 'above safety.contact_threshold 2 N' in reply.message
    assert driver.node.supervisor.bias == 0.0


def test_reset_of_frame_mismatch_is_refused_while_the_frame_is_still_wrong(ros):
    # Issue 10 item 6: the reset said "cleared" and the next sample faulted again.
    driver = Driver(ros, {'autostart': True, 'safety.wrench_timeout': 10.0,
                          'sensor.frame_id': 'ft_sensor'})
    for _ in range(20):
        driver.send(10.0, frame_id='ft_sensor')
    driver.send(10.0, frame_id='tool0')
    assert driver.node.supervisor.fault_name == 'frame_mismatch'
    reply = driver.call(Trigger, 'reset', Trigger.Request())
    assert not reply.success
    assert reply.message.startswith("wrench samples still arrive in frame 'tool0', expected "
                                    "'ft_sensor'")
    driver.send(10.0, frame_id='ft_sensor')
    reply = driver.call(Trigger, 'reset', Trigger.Request())
    assert reply.success and reply.message == 'frame_mismatch cleared; state approach'
