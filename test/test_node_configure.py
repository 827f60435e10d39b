"""
force_controller: run-time parameter changes are applied with ``configure`` (state and bias kept).

The node's commands are compared sample for sample with an offline Supervisor +
ForceControlLaw that gets the same samples and the same ``configure`` at the same point;
a rebuild would restart the filter at 0 and forget the tare bias.  Changes are accepted
while disabled and while enabled in contact; in contact every published command stays
within the documented bound (``|dv| <= command.max_acceleration * dt``, or a slow-down
when a lower ``command.max_velocity`` cuts it).
"""

import math

import pytest
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from node_harness import parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger

from forcectl_ros.base.params import resolve
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.msgs import STATE_QOS
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

pytestmark = pytest.mark.ros

START_NS = 1_000_000_000


def _node_and_reference(ros):
    """
    Start the node, a wrench publisher and a ``~/state`` recorder; build the offline twin.

    Returns ``(node, publisher, answers by stamp [ns], params, reference Supervisor)``.
    """
    overrides = {'sensor.tare_samples': 10, 'safety.wrench_timeout': 10.0}
    node = ros.add(ForceControllerNode(
        context=ros.context, parameter_overrides=[parameter(k, v) for k, v in overrides.items()]))
    client = ros.client_node
    pub = client.create_publisher(WrenchStamped, 'wrench',
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
    answers = {}

    def on_state(msg):
        answers[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = msg

    client.create_subscription(Vector3Stamped, '/force_controller/state', on_state, STATE_QOS)
    ros.spin_until(lambda: node._wrench_sub.get_publisher_count() > 0
                   and pub.get_subscription_count() > 0, 10.0, 'matching')
    params = resolve(overrides)
    reference = Supervisor(ForceControlLaw(ControlLawSettings.from_params(params)),
                           SafetySettings.from_params(params))
    return node, pub, answers, params, reference


def test_disabled_change_is_bumpless_and_keeps_the_tare_bias(ros):
    node, pub, answers, params, reference = _node_and_reference(ros)
    k = 0

    def send(force):
        nonlocal k
        stamp = START_NS + k * 1_000_000
        msg = WrenchStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.wrench.force.x = force
        pub.publish(msg)
        ros.spin_until(lambda: stamp in answers, 10.0, f'the answer to sample {k}')
        expected = reference.on_sample(force, k * 1_000_000 / 1e9, 0.0)  # as the node
        k += 1
        return answers[stamp], expected

    assert ros.call(Trigger, '/force_controller/tare', Trigger.Request()).success
    reference.tare_start(10)
    for _ in range(10):
        send(1.5)
    for _ in range(60):
        send(11.5)                                      # 10 N after the bias: filter at ~7 N
    law, supervisor = node.law, node.supervisor
    filtered = law.filtered_force
    assert filtered == reference.law.filtered_force and filtered > 5.0
    assert supervisor.bias == 1.5
    change = {'filter.time_constant': 0.02, 'safety.contact_threshold': 1.0,
              'command.max_velocity': 0.2}
    (result,) = ros.set_parameters('force_controller', change, atomically=True)
    assert result.successful, result.reason
    changed = params.replace(**change)
    reference.law.configure(ControlLawSettings.from_params(changed))
    reference.configure(SafetySettings.from_params(changed))
    assert node.law is law and node.supervisor is supervisor   # configured, not rebuilt
    assert law.filtered_force == filtered and supervisor.bias == 1.5
    assert law.settings.filter_time_constant == 0.02
    assert supervisor.settings.contact_threshold == 1.0
    assert ros.call(SetBool, '/force_controller/enable', SetBool.Request(data=True)).success
    reference.enable(True)
    states = set()
    for i in range(300):
        state, expected = send(11.5 + 40.0 * min(1.0, i / 100.0))
        assert state.vector.z == expected.normal
        assert (state.vector.x, state.vector.y) == (reference.law.filtered_force,
                                                    reference.law.error)
        states.add(expected.state)
    assert states == {'contact'}     # the kept filter (7 N > 1 + 2 N) is in contact at once
    assert node.supervisor.status().samples == reference.status().samples == 370


def _within_bound(previous, command, max_acceleration, dt=0.001):
    # The supervisor's documented bound: a change within max_acceleration * dt, or a
    # slow-down (same sign or zero, smaller magnitude).
    if abs(command - previous) <= max_acceleration * dt * (1.0 + 1e-9):
        return True
    return previous * command >= 0.0 and abs(command) <= abs(previous)


def test_live_changes_in_contact_are_bumpless_and_keep_the_tare_bias(ros):
    node, pub, answers, params, reference = _node_and_reference(ros)
    k = 0
    trace = []   # (command published, max_acceleration in force, state)

    def send(force):
        nonlocal k
        stamp = START_NS + k * 1_000_000
        msg = WrenchStamped()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        msg.wrench.force.x = force
        pub.publish(msg)
        ros.spin_until(lambda: stamp in answers, 10.0, f'the answer to sample {k}')
        expected = reference.on_sample(force, k * 1_000_000 / 1e9, 0.0)
        k += 1
        state = answers[stamp]
        assert state.vector.z == expected.normal, k
        assert (state.vector.x, state.vector.y) == (reference.law.filtered_force,
                                                    reference.law.error), k
        trace.append((expected.normal, reference.settings.max_acceleration, expected.state))
        return state

    def change(values):
        nonlocal params
        (result,) = ros.set_parameters('force_controller', values, atomically=True)
        assert result.successful, result.reason
        params = params.replace(**values)
        reference.law.configure(ControlLawSettings.from_params(params))
        reference.configure(SafetySettings.from_params(params))

    assert ros.call(Trigger, '/force_controller/tare', Trigger.Request()).success
    reference.tare_start(10)
    for _ in range(10):
        send(1.5)
    assert ros.call(SetBool, '/force_controller/enable', SetBool.Request(data=True)).success
    reference.enable(True)
    for _ in range(200):
        send(11.5)                                     # 10 N after the bias
    law, supervisor = node.law, node.supervisor
    assert supervisor.state == 'contact' and supervisor.bias == 1.5
    before = law.command
    filtered = law.filtered_force
    assert before > 0.15 and 9.0 < filtered < 10.0     # Kp (50 - 9.8) = 0.17 m/s, unsaturated
    samples = supervisor.status().samples

    # 1. Filter and velocity limit while in contact at 0.17 m/s.
    change({'filter.time_constant': 0.02, 'command.max_velocity': 0.1})
    assert node.law is law and node.supervisor is supervisor   # configured, not rebuilt
    assert law.filtered_force == filtered                      # the filter keeps its value
    assert law.command == 0.1 and supervisor.current_command().normal == 0.1   # cut at once
    assert supervisor.state == 'contact' and supervisor.bias == 1.5
    assert supervisor.status().samples == samples
    first = send(11.5).vector.z
    assert first == 0.1                                # a slow-down, never a reversal
    # The filter went on from ~9.8 N with the new pole; a rebuilt one would restart at 0.
    alpha = 1.0 - math.exp(-0.001 / 0.02)
    assert law.filtered_force == pytest.approx(filtered + alpha * (10.0 - filtered), rel=1e-12)

    # 2. Derivative source and filter, rate limit, safety keys during a force ramp.
    for i in range(50):
        send(11.5 + 40.0 * i / 100.0)
    change({'pid.derivative_on': 'measurement', 'pid.derivative_filter_time_constant': 0.002,
            'command.max_acceleration': 2.0, 'safety.contact_threshold': 1.0,
            'safety.oscillation_window': 0.3})
    assert supervisor.settings.contact_threshold == 1.0 and supervisor.bias == 1.5
    for i in range(50, 300):
        send(11.5 + 40.0 * min(1.0, i / 100.0))

    assert {state for _, _, state in trace[210:]} == {'contact'}
    for (previous, _, _), (command, max_acceleration, _) in zip(trace[209:], trace[210:]):
        assert abs(command) <= 0.1
        assert _within_bound(previous, command, max_acceleration), (previous, command)
    assert node.supervisor.bias == 1.5
    assert node.supervisor.status().samples == reference.status().samples == 511
