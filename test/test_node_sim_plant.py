"""
sim_plant over DDS: the published wrench and truth, axes and signs, lockstep, command timeout.

The test node plays the controller; the plant's samples are compared with a
PlantSimulator stepped offline with the same commands.
"""

import math
import time

import pytest
from geometry_msgs.msg import Twist, TwistStamped, WrenchStamped
from node_harness import parameter
from std_msgs.msg import Float64MultiArray

from forcectl_ros.analysis.command_lag import command_lag
from forcectl_ros.base.params import resolve
from forcectl_ros.nodes.msgs import SENSOR_QOS, STATE_QOS
from forcectl_ros.nodes.sim_plant import TRUTH_FIELDS, SimPlantNode
from forcectl_ros.runtime.plant import PlantSimulator

pytestmark = pytest.mark.ros


def _plant(ros, **values):
    node = ros.add(SimPlantNode(context=ros.context, parameter_overrides=[
        parameter(k, v) for k, v in values.items()]))
    return node, resolve(values)


@pytest.mark.parametrize('axis, tangential, sign, stamped', [
    ('x', 'y', 1.0, False),
    ('z', 'x', -1.0, True),
])
def test_lockstep_samples_equal_the_plant_stepped_offline(ros, axis, tangential, sign, stamped):
    values = {'lockstep': True, 'axis.normal': axis, 'axis.tangential': tangential,
              'force_sign': sign, 'command.stamped': stamped, 'sensor.frame_id': 'ft',
              'plant.initial_penetration': 0.005, 'surface.profile': 'sine',
              'surface.amplitude': 0.002, 'surface.wavelength': 0.02,
              'sensor.noise_std': 0.5, 'sensor.seed': 3}
    node, params = _plant(ros, **values)
    wrenches, truths = [], []
    client = ros.client_node
    command_type = TwistStamped if stamped else Twist
    pub = client.create_publisher(command_type, 'cmd_vel', 10)

    def velocity(k):
        return 0.02 * math.sin(k / 30.0), 0.05

    def on_wrench(msg):
        wrenches.append(msg)
        v_n, v_t = velocity(len(wrenches) - 1)
        cmd = command_type()
        linear = cmd.twist.linear if stamped else cmd.linear
        setattr(linear, axis, sign * v_n)
        setattr(linear, tangential, v_t)
        pub.publish(cmd)

    client.create_subscription(WrenchStamped, 'wrench', on_wrench, SENSOR_QOS)
    client.create_subscription(Float64MultiArray, '/sim_plant/truth', truths.append, STATE_QOS)
    ros.spin_until(lambda: len(wrenches) >= 300 and len(truths) >= 300, 30.0, '300 samples')
    offline = PlantSimulator.from_params(params)
    first = wrenches[0].header.stamp
    first_ns = first.sec * 1_000_000_000 + first.nanosec
    assert node.lockstep
    for k in range(300):
        msg = wrenches[k]
        ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert ns - first_ns == k * 1_000_000
        assert msg.header.frame_id == 'ft'
        force = msg.wrench.force
        assert getattr(force, axis) == sign * offline.measured_force
        assert getattr(force, tangential) == 0.0
        truth = dict(zip(TRUTH_FIELDS, truths[k].data))
        assert truth == {'time': k * 1_000_000 * 1e-9, 'true_force': offline.true_force,
                         'measured_force': offline.measured_force, 'x': offline.x,
                         'y': offline.y, 'surface_x': offline.surface_x,
                         'stiffness': offline.active_stiffness,
                         'stamp': msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9,
                         # the command that made this sample: the answer to the one before
                         'command_normal': velocity(k - 1)[0] if k else 0.0}
        offline.step(*velocity(k))
    assert truths[0].layout.dim[0].label == ','.join(TRUTH_FIELDS)
    # Lockstep applies each command in the step after its sample: no lag; every step known but
    # samples 0 and 1 (no command yet, and the zero answer to sample 0: zeros are left out).
    stamps = [msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9 for msg in wrenches[:300]]
    lag = command_lag([t.data[7] for t in truths[:300]], [t.data[8] for t in truths[:300]],
                      stamps, [velocity(k)[0] for k in range(300)], 1e-3)
    assert (lag.mean, lag.largest, lag.matched, lag.steps) == (0.0, 0.0, 298, 300)
    assert truths[0].data[1] == pytest.approx(15.0)  # 0.005 m pressed in at 3000 N/m


def test_real_time_plant_holds_still_when_commands_stop(ros):
    node, _ = _plant(ros, **{'command.timeout': 0.05, 'plant.initial_penetration': 0.01})
    pub = ros.client_node.create_publisher(Twist, 'cmd_vel', 10)
    ros.spin_until(lambda: node._command_sub.get_publisher_count() > 0, 10.0, 'matching')
    cmd = Twist()
    cmd.linear.x = 0.02
    # The robot follows the command (tau 50 ms: 0.015 m/s after about 0.1 s of it). Published
    # every 5 ms until then: a process held longer than command.timeout on a loaded machine
    # lets the plant zero the command meanwhile, so a fixed count of steps is no measure.
    deadline = time.monotonic() + 10.0
    while node.plant.normal_velocity <= 0.015 and time.monotonic() < deadline:
        pub.publish(cmd)
        ros.spin_for(0.005)
    assert node.plant.normal_velocity > 0.015
    assert node.command_age() < 0.05
    # Silence: after command.timeout the plant treats the command as zero and stops.
    ros.spin_until(lambda: node.command_age() > 0.05 and node.plant.normal_velocity < 1e-6,
                   10.0, 'the plant to stop')
    x = node.plant.x
    steps = node.steps
    ros.spin_until(lambda: node.steps > steps + 200, 10.0, '200 more steps')
    assert abs(node.plant.x - x) < 1e-7


def test_a_surface_switch_over_the_parameter_service_makes_no_force_step(ros):
    # The demo's sine -> ramp switch, at a point where the sine is far from zero (4.7 mm):
    # replacing the profile outright made the force jump by K * 4.7 mm = 14 N.
    node, _ = _plant(ros, **{'lockstep': True, 'plant.initial_penetration': 50.0 / 3000.0,
                             'surface.profile': 'sine', 'surface.amplitude': 0.01,
                             'surface.wavelength': 0.025, 'surface.start': 0.0})
    client = ros.client_node
    pub = client.create_publisher(Twist, 'cmd_vel', 10)
    truths = []

    def on_wrench(msg):
        cmd = Twist()
        cmd.linear.y = 0.01
        pub.publish(cmd)

    client.create_subscription(WrenchStamped, 'wrench', on_wrench, SENSOR_QOS)
    client.create_subscription(Float64MultiArray, '/sim_plant/truth',
                               lambda msg: truths.append(list(msg.data)), STATE_QOS)
    # Slide 2 mm (a fifth of a wavelength: x_d = 10 mm * sin(0.5 rad)) before the switch.
    ros.spin_until(lambda: node.plant.y >= 0.002, 60.0, 'the tool 2 mm along the sine')
    before = node.plant.surface_x
    assert before > 0.004
    assert all(r.successful for r in ros.set_parameters('sim_plant', {
        'surface.profile': 'ramp', 'surface.slope': 0.314, 'surface.start': node.plant.y}))
    switched = len(truths)
    ros.spin_until(lambda: len(truths) >= switched + 200, 30.0, '200 samples on the ramp')
    forces = [row[1] for row in truths]
    steps = [abs(b - a) for a, b in zip(forces, forces[1:])]
    # 10 um per sample along surfaces of slope <= 2.52: at most 0.076 N per sample.
    assert max(steps) < 0.08, max(steps)
    assert node.plant.surface_offset == pytest.approx(before, abs=2e-4)


def test_a_held_process_is_reported_as_its_timer_lateness(ros):
    # The process held (a stall of the machine) for 0.3 s: the next tick catches up 300
    # steps at once and publishes only the last few; /diagnostics says how late the timer ran.
    import time

    from diagnostic_msgs.msg import DiagnosticArray

    node, _ = _plant(ros, **{'diagnostics.rate': 20.0})
    records = []
    ros.client_node.create_subscription(DiagnosticArray, '/diagnostics', records.append, 10)
    ros.spin_until(lambda: node.steps > 100, 10.0, '100 steps')
    time.sleep(0.3)                      # nobody spins: the plant's process is held
    ros.spin_until(lambda: node.steps > 500, 10.0, 'the catch-up')

    def values():
        for msg in reversed(records):
            for status in msg.status:
                pairs = {kv.key: kv.value for kv in status.values}
                if 'largest_catch_up' in pairs:
                    return pairs
        return None

    ros.spin_until(lambda: values() is not None
                   and float(values()['largest_catch_up']) >= 0.29, 10.0, 'the lateness')
    late, at = float(values()['largest_catch_up']), float(values()['largest_catch_up_at'])
    assert 0.29 <= late < 1.0
    assert late < at <= node.steps * 0.001 + 1e-9
