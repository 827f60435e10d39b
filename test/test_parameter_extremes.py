"""
The loop's keys at the ends of their ranges: analysed or refused in one line, never a crash.

Every value the schema accepts is analysed and simulated, or refused in one line: no
internal error, no numpy warning, no memory blow-up.

Found by driving ``forcectl analyze|simulate|design --set KEY=VALUE`` with each float key
at the ends of its range (2026-12-24): ``plant.delay=1e-12`` asked numpy for 21.8 TiB
(the exact-delay fine step shortened to the delay), ``pid.ki=1e-12`` failed a root
bracket, ``plant.stiffness=1e300`` or ``pid.kp=1e300`` a linear-algebra call on
infinities, ``control.rate=1e-12`` an empty array, ``plant.delay=1e-300`` overflowed the
frequency grid, ``plant.robot_time_constant=1e-4`` at 1 kHz diverged the simulated robot.
"""

import warnings

import pytest

from forcectl_ros.base.params import SCHEMA
from forcectl_ros.tools.cli import main

_LOOP_KEYS = ('plant.robot_time_constant', 'plant.delay', 'plant.stiffness',
              'filter.time_constant', 'pid.kp', 'pid.kd', 'pid.ki', 'control.rate',
              'surface.wavelength', 'pid.derivative_filter_time_constant',
              'sensor.noise_std', 'sensor.bias')


def _ends(key):
    spec = SCHEMA[key]
    values = {spec.minimum, spec.maximum} - {None}
    if spec.minimum == 0.0:
        values |= {1e-300, 1e-12}
    return sorted(values)


CASES = [(key, value) for key in _LOOP_KEYS for value in _ends(key)]


def _run(capsys, *argv):
    with warnings.catch_warnings():
        warnings.simplefilter('error')   # a numpy RuntimeWarning fails the test
        status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.err


@pytest.mark.parametrize(('key', 'value'), CASES, ids=[f'{k}={v!r}' for k, v in CASES])
@pytest.mark.parametrize('command', [['analyze'], ['simulate', '--duration', '0.3'],
                                     ['simulate', '--duration', '0.3', '--supervised',
                                      '--scenario', 'ramp']],
                         ids=['analyze', 'simulate', 'supervised'])
def test_a_value_within_the_range_is_analysed_or_refused_in_one_line(capsys, key, value,
                                                                     command):
    status, err = _run(capsys, *command, '--set', f'{key}={value!r}')
    assert 'internal error' not in err and 'Traceback' not in err, err
    assert status in (0, 1, 2), err
    if status == 2:
        assert err.count('\n') == 1 and err.startswith('forcectl: error: '), err


@pytest.mark.parametrize(('key', 'value'), [
    ('plant.delay', 1e-12), ('plant.delay', 1e-300), ('pid.ki', 1e-12), ('pid.kp', 1e-300)])
def test_the_designs_that_crashed_design_now(capsys, key, value):
    status, err = _run(capsys, 'design', '--set', f'{key}={value!r}')
    assert status in (0, 1), err
    assert 'internal error' not in err, err


@pytest.mark.parametrize(('argv', 'message'), [
    (['--set', 'control.rate=1e-12'], 'control.rate: must be >= 1 and <= 10000 (got 1e-12)'),
    (['--set', 'plant.stiffness=1e300'],
     'plant.stiffness: must be >= 1 and <= 1e+09 (got 1e+300)'),
    (['--set', 'pid.kp=2'], 'pid.kp: must be >= 0 and <= 1 (got 2.0)'),
    (['--set', 'plant.delay=2'], 'plant.delay: must be >= 0 and <= 1 (got 2.0)'),
    (['--set', 'sensor.rate=1e6'], 'sensor.rate: must be >= 1 and <= 10000 (got 1000000.0)'),
    (['--set', 'sensor.noise_std=1e308'],      # simulated, and a 3e306 % overshoot, exit 0
     'sensor.noise_std: must be >= 0 and <= 100 (got 1e+308)'),
    (['--set', 'plant.robot_time_constant=0.0005', '--duration', '0.3'],
     'plant.robot_time_constant: 0.0005 s is shorter than the simulation step 0.001 s: the '
     'robot model (forward Euler) does not hold below it (a higher control.rate or '
     'sensor.rate)'),
    (['--duration', '1e7'], 'duration: 1e+07 s at control.rate 1000 Hz is 10000000001 '
                            'samples; at most 1000000 (a shorter run or a lower control.rate)'),
])
def test_out_of_range_and_runaway_runs_are_refused_before_they_start(capsys, argv, message):
    status, err = _run(capsys, 'simulate', *argv)
    assert status == 2
    assert err == f'forcectl: error: {message}\n'
