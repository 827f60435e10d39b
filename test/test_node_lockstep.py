"""
Lockstep over DDS equals the offline simulation, sample for sample.

sim_plant (``lockstep: true``) and force_controller run in-process in one private context;
the test records ``/sim_plant/truth`` (true and sensor force per sample) and
``/force_controller/state`` (filtered force, error and command per sample) and compares them
with ``forcectl_ros.runtime.simulation.simulate(params, 'step', supervised=True)`` for the same
parameters: the same PlantSimulator, ForceControlLaw and Supervisor in the same order.
"""

import numpy as np
import pytest
from geometry_msgs.msg import Vector3Stamped
from node_harness import PAPER_YAML, RosHarness, parameter
from std_msgs.msg import Float64MultiArray

from forcectl_ros.base.params import load_params_file, resolve
from forcectl_ros.nodes.force_controller import ADAPTATION_FIELDS, ForceControllerNode
from forcectl_ros.nodes.msgs import STATE_QOS
from forcectl_ros.nodes.sim_plant import TRUTH_FIELDS, SimPlantNode
from forcectl_ros.runtime.simulation import simulate

pytestmark = pytest.mark.ros

DURATION = 2.5  # s of simulated time: approach, contact, the step's overshoot and settling
RTOL = 1e-9
RTOL_ADAPTIVE = 1e-8
"""The node's sample times come from integer-nanosecond stamps, the offline run's from
``k / rate``: they differ in the last bit, and the stiffness estimator amplifies that where it
restarts a lock-in from empty filters (a quotient of small sums): 1.6e-9 of the command at
most (2e-10 without those restarts)."""


def _values(**changes):
    values = load_params_file(PAPER_YAML)
    values.update({
        'surface.profile': 'flat',        # the 'step' scenario's surface
        'autostart': True,
        'lockstep': True,
        # Judged on the wall clock: generous so that a loaded test machine cannot trip it.
        'safety.wrench_timeout': 10.0,
    })
    values.update(changes)
    return values


class Recorder:
    def __init__(self, node):
        self.truth = {}
        self.state = {}
        node.create_subscription(Float64MultiArray, '/sim_plant/truth', self._on_truth,
                                 STATE_QOS)
        node.create_subscription(Vector3Stamped, '/force_controller/state', self._on_state,
                                 STATE_QOS)
        self.adaptation = {}
        node.create_subscription(Float64MultiArray, '/force_controller/adaptation',
                                 self._on_adaptation, STATE_QOS)
        self.epoch = None
        self.adapt_epoch = None

    def _on_truth(self, msg):
        k = int(round(msg.data[0] * 1000.0))
        self.truth[k] = tuple(msg.data)

    def _on_state(self, msg):
        ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if self.epoch is None:
            self.epoch = ns
        k = (ns - self.epoch) // 1_000_000
        self.state[k] = (msg.vector.x, msg.vector.y, msg.vector.z)

    def _on_adaptation(self, msg):
        stamp = msg.data[0]
        if self.adapt_epoch is None:
            self.adapt_epoch = stamp
        self.adaptation[int(round((stamp - self.adapt_epoch) * 1000.0))] = tuple(msg.data)


ADAPTIVE = {  # the paper's PD meets a 15 000 N/m region 5 mm after contact, noise 0.2 N;
    # the tool slows down with the gain scale (its y over DDS is the offline one)
    'adapt.mode': 'schedule', 'adapt.dither_amplitude': 0.02, 'sensor.noise_std': 0.2,
    'adapt.scale_speed': True,
    'sensor.seed': 3, 'surface.stiffness_positions': [0.005],
    'surface.stiffness_values': [15000.0]}


@pytest.mark.parametrize('changes', [
    {},                                                            # PD of Table 1
    {'pid.kp': 0.0053947, 'pid.kd': 0.0005154, 'pid.ki': 0.01411,  # PID, with sensor noise
     'sensor.noise_std': 0.3, 'sensor.seed': 7},
    ADAPTIVE,                                                      # adapt.mode: schedule
], ids=['PD', 'PID-noise', 'PD-schedule'])
def test_lockstep_force_trace_equals_simulate(changes):
    values = _values(**changes)
    ros = RosHarness()
    try:
        overrides = [parameter(k, v) for k, v in values.items()]
        recorder = Recorder(ros.client_node)
        ros.add(ForceControllerNode(context=ros.context, parameter_overrides=overrides))
        plant = ros.add(SimPlantNode(context=ros.context, parameter_overrides=overrides))
        n = int(round(DURATION * 1000.0)) + 1
        adaptive = values.get('adapt.mode', 'off') != 'off'
        ros.spin_until(lambda: len(recorder.truth) >= n and len(recorder.state) >= n
                       and (not adaptive or len(recorder.adaptation) >= n),
                       timeout=60.0, what=f'{n} lockstep samples')
        assert plant.steps >= n - 1
    finally:
        ros.close()
    offline = simulate(resolve(values), 'step', DURATION, supervised=True)
    assert len(offline.t) == n
    truth = np.array([recorder.truth[k] for k in range(n)])
    state = np.array([recorder.state[k] for k in range(n)])
    columns = {name: truth[:, i] for i, name in enumerate(TRUTH_FIELDS)}
    np.testing.assert_allclose(columns['time'], offline.t, rtol=0, atol=1e-12)
    worst = 0.0
    for name, dds, reference in [
        ('true_force', columns['true_force'], offline.true_force),
        ('measured_force', columns['measured_force'], offline.measured_force),
        ('x', columns['x'], offline.x),
        ('y', columns['y'], offline.y),
        ('filtered_force', state[:, 0], offline.filtered_force),
        ('command', state[:, 2], offline.command),
    ]:
        scale = np.maximum(np.abs(reference), 1e-12 + 1e-6 * np.max(np.abs(reference)))
        relative = np.max(np.abs(dds - reference) / scale)
        worst = max(worst, relative)
        assert relative <= (RTOL_ADAPTIVE if adaptive else RTOL), \
            f'{name}: max relative difference {relative:.3g}'
    print(f'lockstep max relative difference {worst:.3g} over {n} samples')
    if adaptive:
        adaptation = np.array([recorder.adaptation[k] for k in range(n)])
        fields = {name: adaptation[:, i] for i, name in enumerate(ADAPTATION_FIELDS)}
        np.testing.assert_allclose(fields['stiffness_estimate'], offline.stiffness_estimate,
                                   rtol=RTOL, atol=0)
        np.testing.assert_allclose(fields['gain_scale'], offline.gain_scale, rtol=RTOL, atol=0)
        np.testing.assert_allclose(columns['stiffness'], offline.true_stiffness, rtol=0, atol=0)
        # a real run: the region is found and the gains follow it, without a fault
        assert offline.true_stiffness[-1] == 15000.0
        assert offline.stiffness_estimate[-1] == pytest.approx(15000.0, rel=0.05)
        assert offline.gain_scale[-1] < 0.25 and not any(offline.fault)
        assert offline.tangential_command[-1] < 0.6 * 0.01   # slowed down on the hard part
        return
    # A real run, not a trivial one: a gentle approach, then contact and the force at f_d.
    assert offline.state[0] == 'approach' and offline.state[-1] == 'contact'
    assert np.max(np.abs(offline.command[offline.true_force < 2.0])) <= 0.01
    assert abs(offline.true_force[-1] - 50.0) < 1.0
