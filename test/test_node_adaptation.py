"""
The stiffness adaptation on the nodes: parameters at start and at run time, diagnostics.

Real nodes in a private context (node_harness); the lockstep equality with the offline run is
in test_node_lockstep.py (case PD-schedule).
"""

import re

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import WrenchStamped
from node_harness import PAPER_YAML, parameter, run_to_exit

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import load_parameters, load_params_file
from forcectl_ros.nodes.force_controller import ForceControllerNode, check_schedule_margin
from forcectl_ros.nodes.msgs import SENSOR_PUBLISHER_QOS
from forcectl_ros.nodes.sim_plant import SimPlantNode
from forcectl_ros.runtime.adaptation import Adaptation, AdaptSettings

pytestmark = pytest.mark.ros


@pytest.mark.parametrize('executable, args, message', [
    ('force_controller', ['-p', 'adapt.min_scale:=2.0'],
     'force_controller: error: adapt.min_scale: must be <= adapt.max_scale (got 2.0 > 1.0)'),
    ('force_controller', ['-p', 'adapt.mode:=on'],
     'force_controller: error: adapt.mode: must be one of off, monitor, schedule (got True: '
     'YAML reads on/off'),
    ('force_controller', ['-p', 'adapt.dither_amplitude:=0.2'],
     'force_controller: error: adapt.dither_amplitude: must be <= command.max_velocity / 2'),
    ('force_controller', ['-p', 'adapt.mode:=schedule', '-p', 'adapt.max_scale:=2.0'],
     'force_controller: error: adapt.max_scale: the schedule would run the gains x2'),
    ('sim_plant', ['-p', 'surface.stiffness_positions:=[0.04, 0.02]',
                   '-p', 'surface.stiffness_values:=[1.0, 2.0]'],
     'sim_plant: error: surface.stiffness_positions: must be strictly increasing'),
    ('sim_plant', ['-p', 'surface.stiffness_positions:=[0.02]',
                   '-p', 'surface.stiffness_values:=[1.0, 2.0]'],
     'sim_plant: error: surface.stiffness_values: must have as many values'),
])
def test_bad_values_at_start_exit_with_one_line_naming_the_key(executable, args, message):
    status, output = run_to_exit(executable, *args)
    assert status == 2, output
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(message), output


@pytest.mark.parametrize('values, needle', [
    ({'adapt.min_scale': 2.0}, 'adapt.min_scale: must be <= adapt.max_scale'),
    ({'adapt.max_stiffness': 50.0}, 'adapt.min_stiffness: must be < adapt.max_stiffness'),
    ({'adapt.reference_stiffness': float('nan')}, 'adapt.reference_stiffness'),  # rclpy's range
    ({'adapt.dither_frequency': 400.0}, 'adapt.dither_frequency: must be < control.rate / 4'),
])
def test_bad_values_at_run_time_are_refused_naming_the_key(ros, values, needle):
    node = ros.add(ForceControllerNode(context=ros.context))
    (result,) = ros.set_parameters('force_controller', values, atomically=True)
    assert not result.successful and needle in result.reason
    assert node.params['adapt.mode'] == 'off' and node.supervisor.adaptation is None



# The PD of Table 1 at 3 000 N/m: continuous gain margin 3.58 (the gate's), so x1.79 is the
# most the gate accepts with design.min_gain_margin 2; its sampled margin 3.376 (the live one).
@pytest.mark.parametrize('values, key, rule', [
    ({'adapt.max_scale': 2.0}, 'adapt.max_scale',
     'the schedule would run the gains x2 (adapt.max_scale 2 on plant.stiffness 3000 N/m): '
     'gain margin 1.79 below design.min_gain_margin 2'),
    ({'adapt.reference_stiffness': 6000.0}, 'adapt.reference_stiffness',
     'the schedule would run the gains x2 (K_ref 6000 N/m on plant.stiffness 3000 N/m): '
     'gain margin 1.79 below design.min_gain_margin 2'),
    ({'adapt.reference_stiffness': 60000.0, 'adapt.max_scale': 3.0},
     'adapt.reference_stiffness', 'the schedule would run the gains x20'),
    ({'adapt.max_scale': 1.5, 'design.min_gain_margin': 2.5}, 'adapt.max_scale',
     'the schedule would run the gains x1.5 (adapt.max_scale 1.5 on plant.stiffness 3000 N/m): '
     'gain margin 2.39 below design.min_gain_margin 2.5'),
])
def test_a_schedule_that_could_exceed_the_margin_gate_is_refused(values, key, rule):
    items = [f'{k}={v}' for k, v in {'adapt.mode': 'schedule', **values}.items()]
    params = load_parameters(None, items)
    with pytest.raises(ParameterError, match='^' + re.escape(f'{key}: {rule}')):
        check_schedule_margin(params, tuple(values))
    # the same values are inert until the schedule runs them, and the override accepts them
    check_schedule_margin(params.replace(**{'adapt.mode': 'monitor'}), tuple(values))
    check_schedule_margin(params.replace(**{'safety.allow_low_margin': True}), tuple(values))


@pytest.mark.parametrize('values', [{'adapt.max_scale': 1.5}, {'adapt.max_scale': 1.0},
                                    {'adapt.reference_stiffness': 5000.0}])
def test_a_schedule_within_the_margin_gate_is_accepted(values):
    items = [f'{k}={v}' for k, v in {'adapt.mode': 'schedule', **values}.items()]
    check_schedule_margin(load_parameters(None, items), ('adapt.mode', *values))


LIVE = 'the running gains would have a live gain margin '


@pytest.mark.parametrize('mode, estimate, values, refused', [
    ('schedule', 15000.0, {'adapt.mode': 'monitor'}, 'adapt.mode: ' + LIVE + '0.675 at the '
     'stiffness estimate 15000 N/m (gain scale 1), below design.min_gain_margin 2'),
    ('schedule', 15000.0, {'adapt.mode': 'off'}, 'adapt.mode: ' + LIVE + '0.675'),
    ('schedule', 15000.0, {'adapt.min_scale': 1.0}, 'adapt.min_scale: ' + LIVE + '0.675'),
    ('schedule', 15000.0, {'adapt.min_scale': 0.5}, 'adapt.min_scale: ' + LIVE + '1.35'),
    ('schedule', 15000.0, {'adapt.max_stiffness': 4000.0},
     'adapt.max_stiffness: ' + LIVE + '0.9 at the stiffness estimate 15000 N/m (gain scale '
     '0.75)'),
    ('schedule', 15000.0, {'adapt.reference_stiffness': 5000.0}, None),   # 2.03: enough
    ('schedule', 4000.0, {'adapt.mode': 'off'}, None),           # live margin 2.53: fine
    ('schedule', 15000.0, {'adapt.min_scale': 0.3}, None),       # 2.25
    ('schedule', 15000.0, {'pid.kp': 0.008}, None),              # still scaled
    ('monitor', 15000.0, {'pid.kp': 0.005}, 'pid.kp: ' + LIVE),
    ('monitor', 15000.0, {'pid.kp': 0.003}, None),               # lower than running: allowed
    ('monitor', 15000.0, {'adapt.mode': 'off'}, None),           # the same gains
    ('monitor', 2000.0, {'pid.kp': 0.005}, None),                # softer: the gate's business
])
def test_run_time_changes_are_judged_at_the_stiffness_estimate(mode, estimate, values, refused):
    params = load_parameters(None, [f'adapt.mode={mode}'])
    adaptation = Adaptation(AdaptSettings.from_params(params))
    adaptation._estimator.value = estimate     # as if it had measured the surface
    if mode == 'schedule':
        adaptation._scale = min(1.0, 3000.0 / estimate)     # and scheduled the gains for it
    candidate = params.replace(**values)
    if refused is None:
        check_schedule_margin(candidate, tuple(values), params, adaptation)
        return
    with pytest.raises(ParameterError, match='^' + re.escape(refused)):
        check_schedule_margin(candidate, tuple(values), params, adaptation)
    check_schedule_margin(candidate.replace(**{'safety.allow_low_margin': True}),
                          tuple(values), params, adaptation)

@pytest.mark.parametrize('mode', ['monitor', 'schedule'])
def test_a_change_that_keeps_the_running_gains_is_never_refused(mode):
    # "no lower than the live margin now" must hold for the same gains at any estimate: the
    # two margins are computed in another order (a demo run was refused monitor -> off at
    # 12 498 N/m on rounding; 16 of 2 000 estimates between 3 100 and 30 000 N/m were)
    params = load_parameters(None, [f'adapt.mode={mode}'])
    adaptation = Adaptation(AdaptSettings.from_params(params))
    change = {'adapt.mode': 'off'} if mode == 'monitor' else {'adapt.max_scale': 1.0}
    for estimate in np.linspace(3100.0, 30000.0, 2000):
        adaptation._estimator.value = float(estimate)
        if mode == 'schedule':
            adaptation._scale = min(1.0, 3000.0 / float(estimate))
        check_schedule_margin(params.replace(**change), tuple(change), params, adaptation)


def test_sim_plant_refuses_a_bad_profile_at_run_time_and_applies_a_good_one(ros):
    node = ros.add(SimPlantNode(context=ros.context, parameter_overrides=[
        parameter('plant.initial_penetration', 0.005)]))
    (result,) = ros.set_parameters('sim_plant', {'surface.stiffness_positions': [0.02, 0.01],
                                                 'surface.stiffness_values': [1.0, 2.0]},
                                   atomically=True)
    assert not result.successful
    assert 'surface.stiffness_positions: must be strictly increasing' in result.reason
    force = node.plant.true_force
    (result,) = ros.set_parameters('sim_plant', {'surface.stiffness_positions': [-1.0],
                                                 'surface.stiffness_values': [12000]},
                                   atomically=True)     # integers: a ROS integer array
    assert result.successful, result.reason
    assert node.plant.active_stiffness == 12000.0
    assert node.plant.true_force == pytest.approx(force, rel=1e-12)   # continuous
    (result,) = ros.set_parameters('sim_plant', {'surface.stiffness_positions': [],
                                                 'surface.stiffness_values': []},
                                   atomically=True)
    assert result.successful, result.reason and node.plant.active_stiffness == 3000.0


def _status(messages):
    for msg in reversed(messages):
        for status in msg.status:
            if status.name.endswith('force control'):
                return status
    return None


def test_live_mode_switch_diagnostics_and_the_warning(ros):
    # The controller believes 3 000 N/m; a 15 000 N/m surface rings it. Samples come from the
    # test (a sine of 4 N at the phase crossover on 50 N), not from a plant: the estimate is not
    # the point here, the parameters and the diagnostics are.
    values = load_params_file(PAPER_YAML)
    values.update({'autostart': True, 'diagnostics.rate': 20.0, 'safety.wrench_timeout': 5.0})
    node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=[
        parameter(k, v) for k, v in values.items()]))
    diagnostics = []
    client = ros.client_node
    client.create_subscription(DiagnosticArray, '/diagnostics', diagnostics.append, 10)
    pub = client.create_publisher(WrenchStamped, '/wrench', SENSOR_PUBLISHER_QOS)
    ros.spin_until(lambda: pub.get_subscription_count() > 0, 10.0, 'wrench subscription')
    assert node.supervisor.adaptation is None
    ros.spin_until(lambda: _status(diagnostics) is not None, 10.0, 'diagnostics')
    keys = {v.key: v.value for v in _status(diagnostics).values}
    assert keys['adapt_mode'] == 'off' and 'stiffness_estimate' not in keys

    (result,) = ros.set_parameters('force_controller', {'adapt.mode': 'monitor'})
    assert result.successful, result.reason
    adaptation = node.supervisor.adaptation
    assert adaptation is not None and adaptation.mode == 'monitor'
    (result,) = ros.set_parameters('force_controller', {'adapt.mode': 'schedule'})
    assert result.successful and node.supervisor.adaptation is adaptation   # estimate kept
    adaptation._estimator.value = 15000.0     # as if the estimate had seen the harder part
    msg = WrenchStamped()
    for k in range(300):
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1, k * 1_000_000
        msg.wrench.force.x = 50.0
        pub.publish(msg)
        ros.spin_for(0.001)
    ros.spin_until(lambda: node.law.gains[0] < 0.004211 * 0.25, 10.0, 'scaled gains')
    ros.spin_until(lambda: any(v.key == 'gain_scale' for v in _status(diagnostics).values),
                   10.0, 'adaptation keys')
    ros.spin_for(0.2)
    status = _status(diagnostics)
    keys = {v.key: v.value for v in status.values}
    assert keys['adapt_mode'] == 'schedule'
    assert float(keys['stiffness_estimate']) == pytest.approx(15000.0)
    assert float(keys['gain_scale']) == pytest.approx(0.2, rel=1e-6)
    assert float(keys['gain_margin_live']) == pytest.approx(3.376, rel=1e-3)   # kept
    for key in ('phase_margin_live', 'stiffness_uncertainty', 'observer_amplitude',
                'dither_amplitude', 'adaptation_warning', 'stiffness_trusted'):
        assert key in keys
    # Leaving schedule on this estimate would run the configured gains 5 times below their
    # margin: refused (the margin gate's rule at the stiffness the controller knows) ...
    for mode in ('monitor', 'off'):
        (result,) = ros.set_parameters('force_controller', {'adapt.mode': mode})
        assert not result.successful
        assert result.reason.startswith(
            'adapt.mode: the running gains would have a live gain margin 0.675 at the stiffness '
            'estimate 15000 N/m (gain scale 1), below design.min_gain_margin 2'), result.reason
        assert node.supervisor.adaptation.mode == 'schedule'
    # ... and so is a schedule whose gains could exceed the gate's (x2: margin 1.79 < 2)
    (result,) = ros.set_parameters('force_controller', {'adapt.max_scale': 2.0})
    assert not result.successful and result.reason.startswith(
        'adapt.max_scale: the schedule would run the gains x2'), result.reason
    # monitor with the explicit override: the configured gains, the live margin 5 times
    # lower: WARN
    (result,) = ros.set_parameters('force_controller', {'adapt.mode': 'monitor',
                                                        'safety.allow_low_margin': True},
                                   atomically=True)
    assert result.successful and node.law.gains == (0.004211, 0.001111, 0.0)
    for k in range(300, 320):
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1, k * 1_000_000
        pub.publish(msg)
        ros.spin_for(0.001)
    ros.spin_until(lambda: _status(diagnostics).level == DiagnosticStatus.WARN, 10.0,
                   'the WARN level')
    status = _status(diagnostics)
    assert 'live gain margin below design.min_gain_margin 2' in status.message
    live = {v.key: v.value for v in status.values}['gain_margin_live']
    assert float(live) == pytest.approx(3.376 / 5, rel=1e-3)
    (result,) = ros.set_parameters('force_controller', {'adapt.mode': 'off'})
    assert result.successful and node.supervisor.adaptation is None
