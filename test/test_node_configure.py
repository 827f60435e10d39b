"""
force_controller: a non-live parameter change is applied with ``configure`` (state and bias kept).

The node's commands are compared sample for sample with an offline Supervisor +
ForceControlLaw that gets the same samples and the same ``configure`` at the same point;
a rebuild would restart the filter at 0 and forget the tare bias.
"""

import pytest
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from node_harness import RosHarness, parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import SetBool, Trigger

from forcectl_ros.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.msgs import STATE_QOS
from forcectl_ros.params import resolve
from forcectl_ros.supervisor import SafetySettings, Supervisor

pytestmark = pytest.mark.ros

START_NS = 1_000_000_000


@pytest.fixture
def ros():
    harness = RosHarness()
    yield harness
    harness.close()


def test_disabled_change_is_bumpless_and_keeps_the_tare_bias(ros):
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
        send(3.0)
    for _ in range(60):
        send(13.0)                                      # 10 N after the bias: filter at ~7 N
    law, supervisor = node.law, node.supervisor
    filtered = law.filtered_force
    assert filtered == reference.law.filtered_force and filtered > 5.0
    assert supervisor.bias == 3.0
    change = {'filter.time_constant': 0.02, 'safety.contact_threshold': 1.0,
              'command.max_velocity': 0.2}
    (result,) = ros.set_parameters('force_controller', change, atomically=True)
    assert result.successful, result.reason
    changed = params.replace(**change)
    reference.law.configure(ControlLawSettings.from_params(changed))
    reference.configure(SafetySettings.from_params(changed))
    assert node.law is law and node.supervisor is supervisor   # configured, not rebuilt
    assert law.filtered_force == filtered and supervisor.bias == 3.0
    assert law.settings.filter_time_constant == 0.02
    assert supervisor.settings.contact_threshold == 1.0
    assert ros.call(SetBool, '/force_controller/enable', SetBool.Request(data=True)).success
    reference.enable(True)
    states = set()
    for i in range(300):
        state, expected = send(13.0 + 40.0 * min(1.0, i / 100.0))
        assert state.vector.z == expected.normal
        assert (state.vector.x, state.vector.y) == (reference.law.filtered_force,
                                                    reference.law.error)
        states.add(expected.state)
    assert states == {'contact'}     # the kept filter (7 N > 1 + 2 N) is in contact at once
    assert node.supervisor.status().samples == reference.status().samples == 370
