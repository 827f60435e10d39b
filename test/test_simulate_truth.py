"""
``forcectl simulate`` says what the run did: oscillation, divergence, loss of contact, faults.

References independent of the detector: the poles of the sampled loop
(:func:`closed_loop_poles`, the linear analysis), the phase-crossover frequency of the
sampled loop (:func:`discrete_margins`), the raw swing and zero crossings of the force,
and the paper's Fig. 12 (the PD with its gains 3x: stable, ringing; 3.6x: unstable).
"""

import csv
import json
import math
import re

import numpy as np
import pytest

from forcectl_ros.analysis.margins import discrete_margins
from forcectl_ros.analysis.model import PidGains, plant_from_params
from forcectl_ros.analysis.oscillation import find_oscillation
from forcectl_ros.base.params import load_parameters
from forcectl_ros.runtime.simulation import closed_loop_poles, problems, simulate
from forcectl_ros.tools.cli import main

PD = PidGains(0.004211, 0.001111)
EULER_MARGIN = 3.183   # the PD's gain margin in the 1 kHz simulator (forward-Euler robot)


@pytest.fixture(scope='module')
def params():
    return load_parameters(None, [])


def _run(capsys, *argv):
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.mark.parametrize('scenario', ['step', 'ramp', 'sine'])
@pytest.mark.parametrize('factor', [0.5, 1.0, 2.0, 3.0, 3.3, 3.6, 5.0])
def test_oscillation_verdict_agrees_with_the_poles_of_the_sampled_loop(params, scenario,
                                                                       factor):
    gains = PD.scaled(factor)
    poles = closed_loop_poles(plant_from_params(params), gains, 1000.0)
    unstable = bool(np.max(np.abs(poles)) > 1.0)
    assert unstable is (factor > EULER_MARGIN)
    summary = simulate(params, scenario, gains=gains).summary
    assert summary.oscillating is unstable
    assert summary.stable is (not unstable)
    if unstable:
        # The command limit (0.25 m/s) turns the growth into a limit cycle of about 4 N
        # (near the margin the ramp's small onset transient is still growing at the end).
        osc = summary.oscillation
        assert osc.amplitude < 6.0 and (osc.amplitude > 3.0 or osc.growing)


@pytest.mark.parametrize('factor', [3.3, 3.6, 5.0])
def test_limit_cycle_frequency_is_the_phase_crossover_of_the_sampled_loop(params, factor):
    gains = PD.scaled(factor)
    crossover = discrete_margins(plant_from_params(params), gains, 1000.0,
                                 robot='euler').phase_crossover_frequency / (2 * math.pi)
    osc = simulate(params, 'ramp', gains=gains).summary.oscillation
    assert osc.frequency == pytest.approx(crossover, rel=0.03)   # 9.94 Hz


def test_fig12_three_times_the_gains_rings_and_is_stable(params, capsys):
    summary = simulate(params, 'step', gains=PD.scaled(3.0)).summary
    assert summary.stable and not summary.oscillating
    assert summary.oscillation.ringing
    assert summary.oscillation.frequency == pytest.approx(9.7, abs=0.3)
    status, out, err = _run(capsys, 'simulate', '--json', '--set', f'pid.kp={3 * PD.kp}',
                            '--set', f'pid.kd={3 * PD.kd}')
    assert status == 0, err
    doc = json.loads(out)
    assert doc['stable'] is True and doc['oscillation']['ringing'] is True


def test_fig12_three_point_six_times_the_gains_is_reported_and_exits_1(capsys):
    status, out, err = _run(capsys, 'simulate', '--json', '--set', f'pid.kp={3.6 * PD.kp}',
                            '--set', f'pid.kd={3.6 * PD.kd}')
    assert status == 1
    doc = json.loads(out)   # the document is printed all the same
    assert doc['stable'] is False and doc['oscillating'] is True
    assert doc['oscillation']['frequency'] == pytest.approx(9.9, abs=0.2)
    assert err.count('\n') == 1
    assert err.startswith('forcectl: error: simulate: sustained oscillation 4.')


def test_kp_1_limit_cycle_is_not_called_stable(params, capsys):
    result = simulate(params.replace(**{'pid.kp': 1.0}), 'step')
    osc = result.summary.oscillation
    assert osc.sustained and not result.summary.stable
    # Independent of the detector: the swing of the raw force and its zero crossings.
    last = result.t >= 1.0
    swing = np.ptp(result.true_force[last]) / 2.0
    assert swing > 45.0                                   # 0-100 N, the case
    assert osc.amplitude == pytest.approx(swing, rel=0.05)
    centred = result.error[last] - np.mean(result.error[last])
    crossings = np.count_nonzero(np.diff(np.signbit(centred)))
    assert osc.frequency == pytest.approx(crossings / 2.0 / (result.t[-1] - 1.0), rel=0.1)
    status, out, err = _run(capsys, 'simulate', '--set', 'pid.kp=1')
    assert status == 1
    assert 'sustained' in out and 'stable' in out
    assert re.search(r'^  stable\s+false$', out, re.MULTILINE)
    assert err.startswith('forcectl: error: simulate: sustained oscillation 4')


def test_supervised_faults_are_listed_with_time_and_reason(tmp_path, capsys):
    csv_path = tmp_path / 'kp1.csv'
    status, out, err = _run(capsys, 'simulate', '--supervised', '--json', '--set', 'pid.kp=1',
                            '--csv', str(csv_path))
    assert status == 1
    doc = json.loads(out)
    assert doc['state'] == 'fault'
    assert len(doc['faults']) == 1
    fault = doc['faults'][0]
    assert fault['fault'] == 'oscillation'
    assert 1.0 < fault['time'] < 1.5
    assert 'limit cycle' in fault['reason']
    assert [t['to'] for t in doc['transitions']] == ['approach', 'contact', 'fault']
    assert doc['stable'] is False
    assert f"fault oscillation at {fault['time']:.4g} s" in err
    with open(csv_path, newline='') as stream:
        rows = list(csv.DictReader(stream))
    assert rows[0]['state'] == 'approach' and rows[-1]['state'] == 'fault'
    assert rows[-1]['fault'] == 'oscillation'
    first_fault = next(i for i, row in enumerate(rows) if row['state'] == 'fault')
    assert float(rows[first_fault]['t']) == pytest.approx(fault['time'], abs=1e-9)


def test_loss_of_contact_is_reported(params):
    fast = params.replace(**{'surface.amplitude': 0.02, 'task.tangential_velocity': 0.25})
    result = simulate(fast, 'sine')
    assert result.summary.lost_contact and not result.summary.stable
    first = result.t[np.nonzero((result.t >= 1.0) & (result.true_force <= 0.0))[0][0]]
    assert result.summary.lost_contact_time == pytest.approx(first)
    assert any(line.startswith(f'lost contact at {first:.4g} s') for line in problems(result))


def test_growth_without_command_limits_is_divergence(params):
    free = params.replace(**{'command.max_velocity': 100.0, 'command.max_acceleration': 1e6})
    summary = simulate(free, 'ramp', 8.0, gains=PD.scaled(3.3)).summary
    assert summary.diverged and summary.oscillation.growing and not summary.stable
    assert summary.oscillation.growth_rate > 0.0


@pytest.mark.parametrize(('amplitude', 'velocity'), [(0.01, 0.01), (0.03, 0.01), (0.01, 0.04)])
def test_the_sine_surface_response_is_no_oscillation(params, amplitude, velocity):
    # Up to 90 N of surface swing and a 4x faster sine: the loop's forced response.
    q = params.replace(**{'surface.amplitude': amplitude, 'task.tangential_velocity': velocity})
    summary = simulate(q, 'sine').summary
    assert summary.error_amplitude > 1.0
    assert summary.stable and not summary.oscillating and not summary.oscillation.ringing


def test_a_limit_cycle_on_a_sine_surface_is_found_at_its_own_frequency(params):
    summary = simulate(params, 'sine', gains=PD.scaled(3.6)).summary
    assert summary.oscillating
    assert summary.oscillation.frequency == pytest.approx(9.9, abs=0.2)   # not 0.1 Hz


def test_finder_growth_rate_against_a_known_envelope():
    t = np.arange(0.0, 20.0, 1e-3)
    for rate in (-0.3, 0.0, 0.2):
        signal = 3.0 * np.exp(rate * t) * np.sin(2 * np.pi * 7.0 * t)
        osc = find_oscillation(t, signal)
        assert osc.growth_rate == pytest.approx(rate, abs=0.01)
        assert osc.frequency == pytest.approx(7.0, abs=0.01)
        assert osc.sustained is (rate > -0.02) and osc.growing is (rate > 0.0)


def test_scenario_metrics_only(capsys):
    status, out, err = _run(capsys, 'simulate', '--scenario', 'sine')
    assert status == 0, err
    assert 'nan' not in out
    assert 'overshoot' not in out and 'settling' not in out and 'steady-state' not in out
    assert 'error amplitude' in out
    status, out, err = _run(capsys, 'simulate', '--scenario', 'sine', '--json')
    doc = json.loads(out)
    assert 'overshoot_percent' not in doc and 'steady_state_error' not in doc
    assert doc['error_amplitude'] == pytest.approx(1.465, abs=0.01)
    status, out, _ = _run(capsys, 'simulate', '--scenario', 'step')
    assert 'overshoot (filtered force)' in out and 'error amplitude' not in out


@pytest.mark.parametrize('slope', [0.314, -0.314])
def test_force_error_sign_is_f_d_minus_f_everywhere(capsys, slope):
    # A surface rising toward the tool (slope > 0) pushes the force above f_d: e < 0.
    sign = -1.0 if slope > 0 else 1.0
    status, out, _ = _run(capsys, 'analyze', '--json', '--set', f'surface.slope={slope}')
    analyzed = json.loads(out)['ramp']['steady_state_error']
    assert analyzed == pytest.approx(sign * 0.00314 / 0.004211, rel=1e-9)
    status, out, _ = _run(capsys, 'simulate', '--scenario', 'ramp', '--json', '--set',
                          f'surface.slope={slope}')
    assert status == 0
    assert json.loads(out)['steady_state_error'] == pytest.approx(analyzed, rel=0.01)
    status, out, _ = _run(capsys, 'design', '--json', '--set', f'surface.slope={slope}')
    check = json.loads(out)['check']
    assert check['steady_state_error'] * sign > 0.9 * check['max_force_error']


def test_simulate_says_where_the_csv_and_the_plot_went(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    status, out, err = _run(capsys, 'simulate', '--duration', '0.5', '--csv', 'run.csv',
                            '--plot', 'run.svg')
    assert status == 0, err
    lines = out.splitlines()
    assert f'CSV written to {tmp_path / "run.csv"} (501 rows: t,setpoint,' in out
    assert lines[-1] == f'plot written to {tmp_path / "run.svg"}'
    assert (tmp_path / 'run.svg').read_text().lstrip().startswith('<?xml')
