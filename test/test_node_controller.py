"""
force_controller over DDS: axes, signs, message types, QoS, services, watchdog, diagnostics.

The test node plays the sensor (WrenchStamped, one sample at a time) and the robot (it reads
``cmd_vel``); every command is compared with the same Supervisor + ForceControlLaw fed the
same samples offline, so the node adds nothing to the control law but the plumbing.
"""

import math
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist, TwistStamped, Vector3Stamped, WrenchStamped
from node_harness import parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger

from forcectl_ros.base.params import SCHEMA, resolve
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.msgs import SENSOR_QUEUE_DEPTH, STATE_QOS
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

pytestmark = pytest.mark.ros

EPOCH_NS = 1_797_000_000 * 1_000_000_000  # an epoch-sized stamp: 1.8e9 s


class Loop:
    """The test's sensor and robot around one force_controller node."""

    def __init__(self, ros, overrides, *, stamped=False, reliable_sensor=False,
                 node_class=ForceControllerNode):
        self.ros = ros
        self.values = dict(overrides)
        self.node = ros.add(node_class(
            context=ros.context,
            parameter_overrides=[parameter(k, v) for k, v in overrides.items()]))
        client = ros.client_node
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if reliable_sensor
                         else ReliabilityPolicy.BEST_EFFORT)
        self.wrench_pub = client.create_publisher(WrenchStamped, 'wrench', qos)
        self.commands = []
        self.states = []
        self.diagnostics = []
        client.create_subscription(TwistStamped if stamped else Twist, 'cmd_vel',
                                   self.commands.append, 10)
        self.by_stamp = {}
        client.create_subscription(Vector3Stamped, '/force_controller/state', self._on_state,
                                   STATE_QOS)
        client.create_subscription(DiagnosticArray, '/diagnostics', self.diagnostics.append, 10)
        ros.spin_until(lambda: self.node._wrench_sub.get_publisher_count() > 0
                       and self.wrench_pub.get_subscription_count() > 0, 10.0, 'matching')
        params = resolve({k: v for k, v in overrides.items() if k in SCHEMA})
        self.law = ForceControlLaw(ControlLawSettings.from_params(params))
        self.reference = Supervisor(self.law, SafetySettings.from_params(params))
        if params['autostart']:
            self.reference.enable(True, 0.0)
        self.k = 0

    def send(self, component_values, frame_id='', k=None):
        """
        Publish sample ``k`` (1 ms apart); return its ``~/state`` and the newest command.

        The ``~/state`` message carrying the sample's stamp identifies the node's answer to
        this very sample (in a fault the watchdog timer also publishes zero commands).
        """
        k = self.k if k is None else k
        msg = WrenchStamped()
        stamp = EPOCH_NS + k * 1_000_000
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.header.frame_id = frame_id
        for axis, value in component_values.items():
            setattr(msg.wrench.force, axis, value)
        count = len(self.commands)
        self.by_stamp.pop(stamp, None)
        self.wrench_pub.publish(msg)
        self.ros.spin_until(lambda: stamp in self.by_stamp and len(self.commands) > count, 10.0,
                            f'the answer to sample {k}')
        self.k = k + 1
        return self.by_stamp[stamp], self.commands[-1]

    def _on_state(self, msg):
        self.states.append(msg)
        stamp = msg.header.stamp
        self.by_stamp[stamp.sec * 1_000_000_000 + stamp.nanosec] = msg

    def expect(self, force, k):
        command = self.reference.on_sample(force, k * 1_000_000 / 1e9, 0.0)
        return command if command is not None else self.reference.current_command()


@pytest.mark.parametrize('axis, tangential, sign, stamped, reliable', [
    ('x', 'y', 1.0, False, False),
    ('z', 'x', -1.0, True, True),
    ('y', 'z', 1.0, True, False),
])
def test_commands_equal_the_core_on_every_axis_sign_and_type(ros, axis, tangential, sign,
                                                             stamped, reliable):
    overrides = {'autostart': True, 'axis.normal': axis, 'axis.tangential': tangential,
                 'force_sign': sign, 'command.stamped': stamped, 'command.frame_id': 'tool0',
                 'safety.wrench_timeout': 10.0}
    loop = Loop(ros, overrides, stamped=stamped, reliable_sensor=reliable)
    others = [a for a in 'xyz' if a not in (axis, tangential)]
    states = set()
    for k in range(400):
        pressing = 30.0 - 30.0 * math.cos(k / 40.0)  # from 0 N through approach into contact
        state, msg = loop.send({axis: sign * pressing, others[0]: 99.0})
        expected = loop.expect(pressing, k)
        assert state.vector.z == expected.normal
        twist = msg.twist if stamped else msg
        assert getattr(twist.linear, axis) == sign * expected.normal
        assert getattr(twist.linear, tangential) == expected.tangential
        assert getattr(twist.linear, others[0]) == 0.0
        assert (twist.angular.x, twist.angular.y, twist.angular.z) == (0.0, 0.0, 0.0)
        if stamped:
            assert msg.header.frame_id == 'tool0'
        states.add(expected.state)
    assert states == {'approach', 'contact'}
    assert abs(loop.reference.current_command().tangential) == 0.01  # v_y in contact only
    ros.spin_until(lambda: len(loop.states) >= 400, 10.0, '~/state')
    last = loop.states[399]
    assert (last.vector.x, last.vector.y) == (loop.law.filtered_force, loop.law.error)


def test_frame_mismatch_faults_and_reset_clears_it(ros):
    # 3 N: pressing, below the contact threshold plus hysteresis, so the loop stays in
    # approach (the filter starts at the first sample); the approach bound well away.
    loop = Loop(ros, {'autostart': True, 'sensor.frame_id': 'ft_sensor',
                      'safety.wrench_timeout': 10.0, 'safety.max_approach_distance': 0.05})
    for _ in range(5):
        loop.send({'x': 3.0}, frame_id='ft_sensor')
    assert loop.node.state == 'approach'
    state, _ = loop.send({'x': 3.0}, frame_id='world')
    assert loop.node.state == 'fault' and loop.node.supervisor.fault_name == 'frame_mismatch'
    assert state.vector.z == 0.0
    assert (loop.commands[-1].linear.x, loop.commands[-1].linear.y) == (0.0, 0.0)
    state, _ = loop.send({'x': 3.0}, frame_id='ft_sensor')
    assert state.vector.z == 0.0 and loop.node.state == 'fault'
    reply = ros.call(Trigger, '/force_controller/reset', Trigger.Request())
    assert reply.success, reply.message
    assert loop.node.state == 'approach'
    state, _ = loop.send({'x': 3.0}, frame_id='ft_sensor')
    assert state.vector.z > 0.0


def test_enable_tare_and_diagnostics(ros):
    loop = Loop(ros, {'sensor.tare_samples': 20, 'safety.wrench_timeout': 10.0,
                      'diagnostics.rate': 20.0})
    # Disabled: zero commands whatever the force.
    assert loop.send({'x': 1.5})[0].vector.z == 0.0
    assert loop.node.state == 'disabled'
    reply = ros.call(Trigger, '/force_controller/tare', Trigger.Request())
    assert reply.success and '20 samples' in reply.message
    for _ in range(20):
        loop.send({'x': 1.5})
    assert loop.node.supervisor.bias == 1.5
    reply = ros.call(SetBool, '/force_controller/enable', SetBool.Request(data=True))
    assert reply.success and 'approach' in reply.message
    state, cmd = loop.send({'x': 1.5})  # 1.5 N minus the 1.5 N bias: no force, approach speed
    assert 0.0 < state.vector.z <= 0.01 and cmd.linear.x == state.vector.z

    def status():
        for msg in reversed(loop.diagnostics):
            for s in msg.status:
                if s.name == 'force_controller: force control':
                    return {kv.key: kv.value for kv in s.values}
        return None

    # The diagnostics timer runs on its own: a message published just before the last
    # sample was taken (21 received) can arrive after that sample's reply; wait for the
    # count to reach the samples sent (it must not pass them).
    ros.spin_until(lambda: status() is not None and status()['state'] == 'approach'
                   and int(status()['samples_received']) >= 22, 10.0,
                   'diagnostics in approach with the 22 samples')
    values = status()
    for key in ('input_rate_hz', 'filtered_force', 'error_rms', 'latency_mean_us',
                'dropped_bad_samples', 'dropped_stamp_samples', 'fault', 'tare_bias'):
        assert key in values
    assert float(values['tare_bias']) == 1.5
    assert values['tare_result'] == 'tare done: bias 1.500 N from 20 samples'
    assert int(values['samples_received']) == 22


def test_bad_and_duplicate_samples_hold_the_command_then_fault(ros):
    loop = Loop(ros, {'autostart': True, 'safety.max_bad_samples': 3,
                      'safety.wrench_timeout': 10.0})
    for _ in range(30):
        loop.send({'x': 10.0})
    held = loop.commands[-1].linear.x
    assert held > 0.0
    duplicate = loop.k - 1
    loop.by_stamp.clear()
    assert loop.send({'x': 10.0}, k=duplicate)[0].vector.z == held     # duplicate stamp
    assert loop.send({'x': math.nan})[0].vector.z == held              # bad sample 1
    assert loop.send({'x': 1e6})[0].vector.z == held                   # bad sample 2 (range)
    assert loop.send({'x': math.inf})[0].vector.z == 0.0               # 3 in a row: fault
    assert loop.node.supervisor.fault_name == 'bad_samples'
    status = loop.node.supervisor.status()
    assert (status.dropped_bad, status.dropped_stamp) == (3, 1)


def test_silent_sensor_trips_the_watchdog_on_receive_time(ros):
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': 0.05,
                      'safety.max_approach_distance': 0.05})   # 3 N: approach throughout
    for _ in range(10):
        loop.send({'x': 3.0})
    count = len(loop.commands)
    ros.spin_until(lambda: loop.node.supervisor.fault_name == 'sensor_timeout', 5.0,
                   'sensor_timeout')
    ros.spin_until(lambda: len(loop.commands) > count, 5.0, 'the zero command')
    assert loop.commands[count].linear.x == 0.0
    assert all(c.linear.x == 0.0 for c in loop.commands[count:])
    # Fresh samples resume (not latched by default).
    state, _ = loop.send({'x': 3.0})
    assert loop.node.state == 'approach' and state.vector.z > 0.0


def test_watchdog_runs_on_the_steady_clock_under_sim_time(ros):
    # use_sim_time with nobody publishing /clock: ROS time stands still at 0. A watchdog
    # timer on the node's (ROS) clock would never fire; on the steady clock it trips after
    # safety.wrench_timeout of receive time like without sim time.
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': 0.05, 'use_sim_time': True})
    assert loop.node.get_clock().now().nanoseconds == 0
    for _ in range(5):
        loop.send({'x': 10.0})
    silent_from = time.monotonic()
    ros.spin_until(lambda: loop.node.supervisor.fault_name == 'sensor_timeout', 5.0,
                   'sensor_timeout under sim time')
    assert 0.05 <= time.monotonic() - silent_from < 1.0


def test_wrench_timeout_changes_before_the_first_sample(ros):
    # The watchdog counts from the start until a sample comes: re-arming it for a new
    # timeout before any sample must work too (not only after one).
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': 5.0})
    results = ros.set_parameters('force_controller', {'safety.wrench_timeout': 0.2})
    assert [r.successful for r in results] == [True]
    ros.spin_for(0.05)
    # Re-armed for the new timeout, counted from the start (not left at the old 5 s).
    assert 0 < loop.node._tick_timer.timer_period_ns <= 200_000_000
    state, _ = loop.send({'x': 10.0})
    assert loop.node.params['safety.wrench_timeout'] == 0.2
    assert state.vector.z > 0.0


class _TickCounter(ForceControllerNode):
    """The node with its watchdog ticks counted (the timer is created with this method)."""

    ticks = 0

    def _on_tick(self):
        self.ticks += 1
        super()._on_tick()


def test_event_mode_watchdog_ticks_about_once_per_timeout_while_samples_flow(ros):
    # The watchdog re-arms itself for one timeout after the newest sample: while samples
    # flow it ticks about once per safety.wrench_timeout, neither per sample nor at
    # control.rate (a free-running 1 kHz tick cost a third of a core).
    # A gap between two samples longer than the timeout (the test process held on a loaded
    # machine) rightly switches the tick to control.rate until samples return: 0.1 s, so
    # that a held test is not counted (at 0.02 s a run beside another worker ticked 19
    # times in 0.305 s, 142 samples).
    timeout = 0.1
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': timeout},
                node_class=_TickCounter)
    loop.send({'x': 10.0})
    start, ticks0 = time.monotonic(), loop.node.ticks
    while time.monotonic() - start < 0.6:
        loop.send({'x': 10.0})   # one sample every few ms, each answered
    elapsed = time.monotonic() - start
    samples = loop.k - 1
    assert loop.node.supervisor.fault_name == ''
    assert samples > 30
    assert 1 <= loop.node.ticks - ticks0 <= elapsed / timeout + 2 < samples / 2, \
        (loop.node.ticks - ticks0, samples, elapsed)


def test_timer_mode_runs_the_law_on_the_newest_sample_at_the_control_rate(ros):
    loop = Loop(ros, {'autostart': True, 'control.mode': 'timer', 'control.rate': 250.0,
                      'safety.wrench_timeout': 10.0})
    msg = WrenchStamped()
    stamps = []
    for k in range(40):  # a burst: several samples per control period
        stamp = EPOCH_NS + k * 1_000_000
        stamps.append(stamp)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.wrench.force.x = 10.0
        loop.wrench_pub.publish(msg)
    ros.spin_until(lambda: stamps[-1] in loop.by_stamp, 10.0, 'the newest sample used')
    used = [s for s in stamps if s in loop.by_stamp]
    assert 1 <= len(used) < len(stamps)          # only the newest sample of each period
    assert loop.node.supervisor.status().samples == len(used)
    count = len(loop.commands)
    ros.spin_until(lambda: len(loop.commands) >= count + 5, 10.0, 'the steady command stream')
    held = loop.node.supervisor.current_command().normal
    assert held > 0.0
    assert all(c.linear.x == held for c in loop.commands[count:count + 5])


def test_unstamped_samples_fall_back_on_receive_time(ros):
    # kd = 0: with the derivative on the error the sign of the command would depend on the
    # (receive-time) intervals between the samples; Kp * e > 0 does not.
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': 10.0, 'pid.kd': 0.0})
    msg = WrenchStamped()  # stamp 0: a driver that does not stamp its samples
    for n in range(1, 6):
        msg.wrench.force.x = 0.0 if n == 1 else 10.0   # the filter starts at the first
        loop.wrench_pub.publish(msg)
        ros.spin_until(lambda n=n: loop.node.supervisor.status().samples >= n, 10.0,
                       f'unstamped sample {n}')
    status = loop.node.supervisor.status()
    assert (status.samples, status.dropped_stamp, status.dropped_bad) == (5, 0, 0)
    assert 0.0 < loop.node.law.filtered_force < 10.0   # the filter moved: dt > 0 each time
    assert loop.node.supervisor.current_command().normal > 0.0


def _diagnostic_values(loop):
    for msg in reversed(loop.diagnostics):
        for status in msg.status:
            if status.name == 'force_controller: force control':
                return {kv.key: kv.value for kv in status.values}
    return None


def test_stamp_discontinuities_are_counted_in_diagnostics(ros):
    loop = Loop(ros, {'autostart': True, 'safety.wrench_timeout': 10.0,
                      'diagnostics.rate': 20.0})
    for _ in range(20):
        loop.send({'x': 10.0})
    ros.spin_until(lambda: (_diagnostic_values(loop) or {}).get('samples_received') == '20',
                   10.0, 'diagnostics after 20 samples')
    values = _diagnostic_values(loop)
    assert (values['stamp_discontinuities'], values['last_stamp_discontinuity_s']) == ('0', 'nan')
    for k in range(20):
        loop.expect(10.0, k)
    # Stamps jump by 12.5 s then 30 s (above safety.wrench_timeout = 10 s); 1 ms otherwise.
    for k in (12519, 12520, 42520, 42521):
        state, _ = loop.send({'x': 10.0}, k=k)
        assert state.vector.z == loop.expect(10.0, k).normal
    status = loop.node.supervisor.status()
    assert (status.samples, status.discontinuities) == (24, 2)
    assert status.last_discontinuity == pytest.approx(30.0, abs=1e-9)
    ros.spin_until(lambda: (_diagnostic_values(loop) or {}).get('samples_received') == '24',
                   10.0, 'diagnostics after the jumps')
    values = _diagnostic_values(loop)
    assert values['stamp_discontinuities'] == '2'
    assert values['last_stamp_discontinuity_s'] == '30.000000'
    assert loop.reference.status().discontinuities == 2


@pytest.mark.parametrize('depth_override, expected_kept', [
    (None, 60),   # SENSOR_QOS keeps 100: a 60-sample burst waits whole (depth 5 kept 5)
    (4, 4),       # qos_overrides./wrench.subscription.depth: the newest 4 only
])
def test_a_burst_waits_in_the_wrench_queue_and_is_processed_in_order(ros, depth_override,
                                                                      expected_kept):
    overrides = {'autostart': True, 'safety.wrench_timeout': 10.0}
    if depth_override is not None:
        overrides['qos_overrides./wrench.subscription.depth'] = depth_override
    loop = Loop(ros, overrides)
    assert loop.node._wrench_sub.qos_profile.depth == (depth_override or SENSOR_QUEUE_DEPTH)
    burst = ros.client_node.create_publisher(
        WrenchStamped, 'wrench', QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    ros.spin_until(lambda: burst.get_subscription_count() > 0, 10.0, 'the burst publisher')
    msg = WrenchStamped()
    msg.wrench.force.x = 10.0
    stamps = [EPOCH_NS + k * 1_000_000 for k in range(60)]
    for stamp in stamps:  # the node does not spin meanwhile: a 60 ms stall at 1 kHz
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        burst.publish(msg)
    ros.spin_until(lambda: stamps[-1] in loop.by_stamp, 10.0, 'the newest sample')
    ros.spin_for(0.2)
    kept = [s for s in stamps if s in loop.by_stamp]
    assert kept == stamps[-expected_kept:]
    assert [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
            for m in loop.states] == kept                   # once each, in stamp order
    assert loop.node.supervisor.status().samples == expected_kept
