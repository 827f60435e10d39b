"""
Parameters of the three nodes: declared from the schema, checked at start and at run time.

In-process nodes in a private context; changes go through the nodes' standard
parameter services (rcl_interfaces/srv/SetParameters), as ``ros2 param set`` would.
"""

import math
import os
import subprocess

import pytest
from node_harness import REPO, VENV_BIN, parameter, run_to_exit
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import DescribeParameters

from forcectl_ros.analysis.margins import stability_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.params import CONTROLLER, DESIGN, PLANT, specs_for
from forcectl_ros.nodes import force_controller, sim_plant
from forcectl_ros.nodes.design_service import DesignServiceNode
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.sim_plant import SimPlantNode

pytestmark = pytest.mark.ros

_TYPES = {float: ParameterType.PARAMETER_DOUBLE, int: ParameterType.PARAMETER_INTEGER,
          bool: ParameterType.PARAMETER_BOOL, str: ParameterType.PARAMETER_STRING,
          tuple: ParameterType.PARAMETER_DOUBLE_ARRAY}


@pytest.mark.parametrize('factory, scope, read_only', [
    (ForceControllerNode, CONTROLLER, force_controller.READ_ONLY),
    (SimPlantNode, PLANT, sim_plant.READ_ONLY),
    (DesignServiceNode, DESIGN, ()),
])
def test_every_schema_key_is_declared_and_described(ros, factory, scope, read_only):
    node = ros.add(factory(context=ros.context))
    specs = specs_for(scope)
    request = DescribeParameters.Request(names=list(specs))
    reply = ros.call(DescribeParameters, f'/{node.get_name()}/describe_parameters', request)
    assert [d.name for d in reply.descriptors] == list(specs)
    for descriptor in reply.descriptors:
        spec = specs[descriptor.name]
        assert descriptor.description == spec.description
        assert descriptor.type == _TYPES[spec.type]
        assert descriptor.read_only == (spec.name in read_only)
        assert spec.rule_text() in descriptor.additional_constraints
        if spec.type is float and (spec.minimum is not None or spec.maximum is not None):
            (rng,) = descriptor.floating_point_range
            low = -math.inf if spec.minimum is None else spec.minimum
            high = math.inf if spec.maximum is None else spec.maximum
            assert (rng.from_value, rng.to_value) == (low, high)
        elif spec.type is int and spec.minimum is not None:
            (rng,) = descriptor.integer_range
            assert rng.from_value == spec.minimum
        else:
            assert not descriptor.floating_point_range and not descriptor.integer_range
        value = node.get_parameter(spec.name).value
        assert (tuple(value) if spec.type is tuple else value) == spec.default


@pytest.mark.parametrize('key, value, needle', [
    ('pid.kp', -0.001, 'pid.kp'),
    ('pid.kd', math.nan, 'pid.kd'),
    ('pid.ki', math.inf, 'pid.ki'),
    ('filter.time_constant', 0.0, 'filter.time_constant: must be >= 0.0001 and <= 10'),
    ('filter.time_constant', -0.05, 'filter.time_constant'),
    ('safety.approach_velocity', 0.5, 'safety.approach_velocity: must be <= command.max_velocity'),
    ('command.max_velocity', 0.005, 'safety.approach_velocity: must be <= command.max_velocity'),
    ('pid.kp', 9 * 0.004211, 'pid.kp: gain margin'),
    ('plant.stiffness', 4 * 3000.0, 'plant.stiffness: gain margin'),
    ('pid.derivative_on', 'setpoint', 'pid.derivative_on: must be one of error, measurement'),
    ('pid.i_clamp_min', 1.0, 'pid.i_clamp_min: must be <= pid.i_clamp_max'),
    ('force_setpoint', -1.0, 'force_setpoint'),
    ('control.mode', 'timer', 'read-only'),
    # The schema's words, not rclpy's (issue 10 item 6): its range and name checks come first.
    ('plant.stiffness', -3.0, 'plant.stiffness: must be >= 1 and <= 1e+09 (got -3.0)'),
    ('safety.wrench_timeout', 1e-12, 'safety.wrench_timeout: must be >= 2 / control.rate'),
    ('safety.max_bad_samples', 10**18, 'safety.max_bad_samples: must be >= 1 and <= 1000'),
    ('force_setpoint', 1e6, 'force_setpoint: must be < safety.max_force 200 N'),
    ('force_setpoint', 1e308, 'force_setpoint: must be < safety.max_force 200 N'),
    ('safety.force_limit', 500.0, 'safety.force_limit: must be <= safety.max_force 200 N'),
    ('pid.kp', 'fast', "pid.kp: must be a number (got 'fast')"),
    ('pid.kq', 0.1, "pid.kq: unknown parameter (did you mean 'pid.kp'?)"),
    ('surface.profile', 'sine', 'surface.profile: not a parameter of force_controller'),
    ('safety.max_force', 150.0, 'safety.max_force: read-only: set it at start'),
    # Protective bounds may tighten at run time, never loosen beyond their start values.
    ('command.max_velocity', 0.3, 'command.max_velocity: must be <= 0.25 at run time'),
    ('command.max_acceleration', 6.0, 'command.max_acceleration: must be <= 5 at run time'),
    ('safety.wrench_timeout', 0.06, 'safety.wrench_timeout: must be <= 0.05 at run time'),
    ('safety.max_bad_samples', 11, 'safety.max_bad_samples: must be <= 10 at run time'),
])
def test_controller_rejects_invalid_updates_with_the_key(ros, key, value, needle):
    node = ros.add(ForceControllerNode(context=ros.context))
    declared = node.has_parameter(key)
    before = node.get_parameter(key).value if declared else None
    law = node.law
    (result,) = ros.set_parameters('force_controller', {key: value})
    assert not result.successful
    assert needle in result.reason, result.reason
    assert node.has_parameter(key) == declared
    if declared:
        assert node.get_parameter(key).value == before
    assert node.law is law and node.law.gains == (0.004211, 0.001111, 0.0)


def test_low_margin_gains_rejected_unless_allowed(ros):
    node = ros.add(ForceControllerNode(context=ros.context))
    plant = Plant(0.05, 0.008, 3000.0, 0.05)
    gains = PidGains(0.004211, 0.001111).scaled(1.5)  # margin 3.58 / 1.5 = 2.39 >= 2: accepted
    assert stability_margins(plant, gains).gain_margin > 2.0
    results = ros.set_parameters('force_controller', {'pid.kp': gains.kp, 'pid.kd': gains.kd},
                                 atomically=True)
    assert results[0].successful, results[0].reason
    assert node.law.gains == (gains.kp, gains.kd, 0.0)
    strong = PidGains(0.004211, 0.001111).scaled(2.5)  # margin 1.43 < 2: refused
    results = ros.set_parameters('force_controller', {'pid.kp': strong.kp, 'pid.kd': strong.kd},
                                 atomically=True)
    assert not results[0].successful
    assert 'gain margin 1.43' in results[0].reason and 'pid.kp' in results[0].reason
    results = ros.set_parameters('force_controller', {'safety.allow_low_margin': True})
    assert results[0].successful, results[0].reason
    results = ros.set_parameters('force_controller', {'pid.kp': strong.kp, 'pid.kd': strong.kd},
                                 atomically=True)
    assert results[0].successful, results[0].reason
    assert node.law.gains == (strong.kp, strong.kd, 0.0)


def test_gain_change_is_applied_to_the_running_law_and_int_is_accepted_for_float(ros):
    node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=[
        parameter('autostart', True)]))
    law = node.law
    results = ros.set_parameters('force_controller', {'pid.kp': 0.003, 'force_setpoint': 40})
    assert [r.successful for r in results] == [True, True], [r.reason for r in results]
    assert node.law is law  # bumpless set_gains on the same object, not a rebuild
    assert law.gains == (0.003, 0.001111, 0.0)
    assert law.setpoint == 40.0
    assert node.get_parameter('force_setpoint').value == 40.0
    assert node.params['force_setpoint'] == 40.0
    # Filter, limit, PID-option and safety keys also change while enabled (configure).
    change = {'filter.time_constant': 0.02, 'pid.derivative_on': 'measurement',
              'pid.i_clamp_max': 0.02, 'command.max_velocity': 0.2,
              'safety.approach_velocity': 0.005, 'diagnostics.rate': 5.0}
    (result,) = ros.set_parameters('force_controller', change, atomically=True)
    assert result.successful, result.reason
    assert node.law is law and node.supervisor.enabled
    settings = node.law.settings
    assert (settings.filter_time_constant, settings.derivative_on, settings.i_clamp_max,
            settings.max_velocity) == (0.02, 'measurement', 0.02, 0.2)
    assert node.supervisor.settings.approach_velocity == 0.005
    assert node.law.gains == (0.003, 0.001111, 0.0) and law.setpoint == 40.0
    assert node._diag_timer.timer_period_ns == 200_000_000


def test_live_change_in_a_fault_keeps_the_fault(ros):
    node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=[
        parameter('autostart', True)]))
    node.supervisor.fault('frame_mismatch', 'injected by the test', 0.0)
    (result,) = ros.set_parameters('force_controller', {'safety.force_limit': 120.0,
                                                        'safety.retract_velocity': 0.01},
                                 atomically=True)
    assert result.successful, result.reason
    assert node.supervisor.fault_name == 'frame_mismatch' and node.state == 'fault'
    assert node.supervisor.force_limit == 120.0
    assert node.supervisor.current_command().normal == 0.0


def test_start_only_keys_are_read_only_at_run_time(ros):
    node = ros.add(ForceControllerNode(context=ros.context))
    values = {'control.mode': 'timer', 'control.rate': 500.0, 'command.stamped': True,
              'axis.normal': 'z', 'axis.tangential': 'z', 'force_sign': -1.0,
              'autostart': True, 'safety.max_force': 150.0}
    assert set(values) == set(force_controller.READ_ONLY)
    assert not set(force_controller.READ_ONLY) & set(force_controller.LIVE_KEYS)
    assert set(force_controller.READ_ONLY) | set(force_controller.LIVE_KEYS) == set(
        specs_for(CONTROLLER))
    for key, value in values.items():
        (result,) = ros.set_parameters('force_controller', {key: value})
        assert not result.successful, key
        assert 'read-only' in result.reason, (key, result.reason)
        assert node.params[key] == specs_for(CONTROLLER)[key].default


@pytest.mark.parametrize('key, value, needle', [
    ('plant.stiffness', -5.0, 'plant.stiffness'),
    ('plant.robot_time_constant', math.nan, 'plant.robot_time_constant'),
    ('surface.profile', 'bumpy', 'surface.profile: must be one of flat, ramp, trapezoid, sine'),
    ('sensor.noise_std', -1.0, 'sensor.noise_std'),
    ('lockstep', True, 'read-only'),
])
def test_sim_plant_rejects_invalid_updates(ros, key, value, needle):
    node = ros.add(SimPlantNode(context=ros.context))
    (result,) = ros.set_parameters('sim_plant', {key: value})
    assert not result.successful
    assert needle in result.reason
    assert node.plant.stiffness == 3000.0


def test_sim_plant_checks_the_surface_geometry_and_applies_valid_changes(ros):
    node = ros.add(SimPlantNode(context=ros.context))
    (result,) = ros.set_parameters('sim_plant', {
        'surface.profile': 'trapezoid', 'surface.amplitude': 0.01, 'surface.slope': 0.314,
        'surface.wavelength': 0.05}, atomically=True)
    assert not result.successful and 'surface.wavelength: must be >= 2 amplitude / slope' \
        in result.reason
    (result,) = ros.set_parameters('sim_plant', {
        'surface.profile': 'sine', 'surface.amplitude': 0.002, 'plant.stiffness': 6000},
        atomically=True)
    assert result.successful, result.reason
    assert node.plant.stiffness == 6000.0
    assert node.plant.surface.profile == 'sine' and node.plant.surface.amplitude == 0.002


@pytest.mark.parametrize('executable, args, message', [
    ('sim_plant', ['-p', 'plant.stiffness:=-1.0'],
     'sim_plant: error: plant.stiffness: must be >= 1 and <= 1e+09 (got -1.0)'),
    ('sim_plant', ['-p', 'plant.stifness:=3000.0'],
     "sim_plant: error: plant.stifness: unknown parameter (did you mean 'plant.stiffness'?)"),
    ('force_controller', ['-p', 'pid.kp:=0.0105275', '-p', 'pid.kd:=0.0027775'],
     'force_controller: error: pid.kp: gain margin 1.43 '),
    ('design_service', ['-p', 'design.structure:=PIDF'],
     'design_service: error: design.structure: must be one of P, PI, PD, PID'),
    ('sim_plant', ['--params-file', '/nonexistent/params.yaml'],
     "sim_plant: error: failed to initialize rcl: Couldn't parse params file: "
     "'--params-file /nonexistent/params.yaml'"),
])
def test_invalid_start_parameters_exit_with_one_clear_line(executable, args, message):
    status, output = run_to_exit(executable, *args)
    assert status == 2, output
    # rcl itself logs one '[ERROR] [...] [rcl]: ...' line for arguments it cannot parse.
    lines = [line for line in output.splitlines()
             if line.strip() and '] [rcl]: ' not in line]
    assert len(lines) == 1, output
    assert lines[0].startswith(message), output


def test_docs_parameter_tables_match_the_schema():
    script = os.path.join(REPO, 'scripts', 'gen_param_tables.py')
    check = subprocess.run([os.path.join(VENV_BIN, 'python'), script, '--check'],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr
    text = open(os.path.join(REPO, 'docs', 'parameters.md'), encoding='utf-8').read()
    for scope in (CONTROLLER, PLANT, DESIGN):
        for name in specs_for(scope):
            assert f'| `{name}` |' in text


@pytest.mark.parametrize('changes, expected', [
    ({'plant.robot_time_constant': 0.02, 'plant.delay': 0.002}, (0.05, 0.008)),  # kept
    ({'plant.robot_time_constant': 0.07, 'plant.delay': 0.012}, (0.07, 0.012)),  # taken
])
def test_a_faster_robot_set_at_run_time_never_shortens_the_approach_travel(ros, changes,
                                                                           expected):
    # Like the stiffness cap: the supervisor counts what the slowest robot the node was told
    # of still carries when the force confirms contact (docs/safety.md "Approach travel").
    node = ros.add(ForceControllerNode(context=ros.context))
    results = ros.set_parameters('force_controller', changes, atomically=True)
    assert results[0].successful, results[0].reason
    assert node.get_parameter('plant.delay').value == changes['plant.delay']
    s = node.supervisor.settings
    assert (s.robot_time_constant, s.delay) == expected
