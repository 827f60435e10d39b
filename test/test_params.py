"""The one parameter schema: file loading, typing, rules and cross rules."""

import math
import os

import pytest

from forcectl_ros.base.errors import (
    ParameterError,
    ParameterTypeError,
    ParamsFileError,
    UnknownParameterError,
)
from forcectl_ros.base.params import (
    SCHEMA,
    default_params_path,
    load_params_file,
    parse_assignments,
    resolve,
    specs_for,
)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper.yaml')


def test_paper_file_holds_the_papers_values():
    params = resolve(load_params_file(PAPER))
    assert params['plant.robot_time_constant'] == 0.05
    assert params['plant.delay'] == 0.008
    assert params['plant.stiffness'] == 3000.0
    assert params['filter.time_constant'] == 0.05
    assert (params['pid.kp'], params['pid.kd'], params['pid.ki']) == (0.004211, 0.001111, 0.0)
    assert params['force_setpoint'] == 50.0
    assert params.force_limit == 100.0
    # Ramp rate and sine frequency of the paper's Figs. 9 and 10 follow from the task speed.
    assert math.isclose(params['surface.slope'] * params['task.tangential_velocity'], 0.00314)
    omega = 2 * math.pi * params['task.tangential_velocity'] / params['surface.wavelength']
    assert math.isclose(omega, 0.628, rel_tol=1e-3)


def test_default_path_is_the_paper_file():
    assert os.path.samefile(default_params_path(), PAPER)


def test_every_spec_default_obeys_its_own_rule():
    params = resolve({})
    assert set(params) == set(SCHEMA)
    for name, spec in SCHEMA.items():
        assert isinstance(params[name], spec.type), name
        assert spec.description.endswith(('.', ']', ')')), name


def test_node_section_overrides_the_wildcard(tmp_path):
    path = tmp_path / 'p.yaml'
    path.write_text('/**:\n  ros__parameters:\n    plant: {stiffness: 1000.0}\n'
                    'sim_plant:\n  ros__parameters:\n    plant: {stiffness: 2000.0}\n')
    assert load_params_file(path)['plant.stiffness'] == 1000.0
    assert load_params_file(path, 'sim_plant')['plant.stiffness'] == 2000.0


def test_scope_keeps_only_what_a_program_reads():
    controller = specs_for('force_controller')
    assert 'safety.wrench_timeout' in controller and 'surface.profile' not in controller
    assert 'lockstep' in specs_for('sim_plant') and 'pid.kp' not in specs_for('sim_plant')
    assert set(resolve({}, scope='analysis')) == set(specs_for('analysis'))


@pytest.mark.parametrize('values, error, match', [
    ({'plant.stifness': 1.0}, UnknownParameterError, r'stifness: unknown.*plant\.stiffness'),
    ({'plant.stiffness': 'abc'}, ParameterTypeError, r'plant\.stiffness: must be a number'),
    ({'plant.stiffness': float('nan')}, ParameterError, r'plant\.stiffness: must be a finite'),
    ({'plant.stiffness': '-1'}, ParameterError, r'plant\.stiffness: must be >= 1 and'),
    ({'plant.robot_time_constant': 0.0}, ParameterError,
     r'robot_time_constant: must be >= 0\.0001 and <= 10'),
    ({'filter.time_constant': -0.1}, ParameterError, r'filter\.time_constant: must be >= 0\.0001'),
    ({'pid.kp': -0.001}, ParameterError, r'pid\.kp: must be >= 0'),
    ({'surface.profile': 'wavy'}, ParameterError, r'surface\.profile: must be one of flat'),
    ({'design.structure': 'PDD'}, ParameterError, r'design\.structure: must be one of P, PI'),
    ({'force_sign': 2.0}, ParameterError, r'force_sign: must be \+1 or -1'),
    ({'autostart': 'maybe'}, ParameterTypeError, r'autostart: must be true or false'),
    ({'sensor.tare_samples': 2.5}, ParameterTypeError, r'tare_samples: must be an integer'),
    ({'safety.approach_velocity': 0.5}, ParameterError,
     r'safety\.approach_velocity: must be <= command\.max_velocity'),
    ({'pid.i_clamp_min': 0.1, 'pid.i_clamp_max': 0.0}, ParameterError,
     r'pid\.i_clamp_min: must be <= pid\.i_clamp_max'),
    ({'axis.tangential': 'x'}, ParameterError, r'axis\.tangential: must differ'),
    ({'pid.kp': 0.0, 'pid.kd': 0.0, 'pid.ki': 0.0}, ParameterError, r'must not all be 0'),
    ({'safety.force_limit': 10.0}, ParameterError, r'force_limit: must be > force_setpoint'),
])
def test_bad_values_name_the_key_and_the_rule(values, error, match):
    with pytest.raises(error, match=match):
        resolve(values)


def test_errors_subclass_builtins():
    assert issubclass(ParameterError, ValueError)
    assert issubclass(ParameterTypeError, TypeError)
    assert issubclass(ParamsFileError, ValueError)


@pytest.mark.parametrize('text, match', [
    (None, r'file not found'),
    (': : :\n  - [', r'not valid YAML'),
    ('- 1\n- 2\n', r'not a ROS 2 parameters file'),
    ('node:\n  ros__parameters: {}\n', r'has no "/\*\*" section'),
    ('/**:\n  params: {}\n', r'no "ros__parameters"'),
])
def test_bad_files_give_one_clear_line(tmp_path, text, match):
    path = tmp_path / 'p.yaml'
    if text is not None:
        path.write_text(text)
    with pytest.raises(ParamsFileError, match=match):
        load_params_file(path)


def test_assignments_parse_and_override():
    values = load_params_file(PAPER)
    values.update(parse_assignments(['plant.stiffness=6000', 'pid.kp = 0.005']))
    params = resolve(values)
    assert params['plant.stiffness'] == 6000.0 and params['pid.kp'] == 0.005
    with pytest.raises(ParameterError, match='expected KEY=VALUE'):
        parse_assignments(['plant.stiffness'])


def test_parameter_set_is_read_only_and_replace_validates():
    params = resolve({})
    with pytest.raises(TypeError, match='read-only'):
        params['pid.kp'] = 1.0
    with pytest.raises(TypeError, match='read-only'):
        params.update({'pid.kp': 1.0})
    assert params.replace(**{'pid.kp': 0.01})['pid.kp'] == 0.01
    with pytest.raises(ParameterError, match='pid.kp'):
        params.replace(**{'pid.kp': -1.0})
