"""Spec-based tuning against the paper's Table 1 (pidTuner) and independent step responses."""

import json
import math
import re

import numpy as np
import pytest
from scipy.signal import lfilter

from forcectl_ros.analysis.disturbance import ramp_error_trace
from forcectl_ros.analysis.margins import stability_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.analysis.stepmetrics import closed_loop_step, step_metrics
from forcectl_ros.base.errors import ParameterError, ParameterTypeError
from forcectl_ros.base.jsonio import to_json
from forcectl_ros.design.tuning import loop_filter, measured_step, tune

PAPER = Plant(robot_time_constant=0.05, delay=0.008, stiffness=3000.0,
              filter_time_constant=0.05)

# Table 1: structure, settling time [s], overshoot [%], gains (kp, kd, ki)
TABLE1 = {
    'P': (0.88, 14.8, (0.002229, 0.0, 0.0)),
    'PD': (0.71, 14.4, (0.004211, 0.001111, 0.0)),
    'PID': (0.88, 15.4, (0.0053947, 0.0005154, 0.01411)),
}


def _reference_metrics(gains, settling_time):
    """Metrics of the measured-force step from stepmetrics (not from the tuner)."""
    t, y = closed_loop_step(PAPER, gains, 50.0, 4.0 * settling_time + 1.0, signal='measured')
    return step_metrics(t, y, final=50.0)


@pytest.fixture(scope='module')
def tuned():
    return {name: tune(PAPER, name, ts, os_) for name, (ts, os_, _) in TABLE1.items()}


@pytest.mark.parametrize('gains', [PidGains(0.002229), PidGains(0.004211, 0.001111),
                                   PidGains(0.0053947, 0.0005154, 0.01411),
                                   PidGains(0.002, 0.0, 0.004)])
def test_measured_step_is_the_stepmetrics_loop(gains):
    t_ref, y_ref = closed_loop_step(PAPER, gains, 1.0, 2.0, signal='measured')
    t, y = measured_step(PAPER, gains, 2.0)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-12)
    # the transfer-function form loses a few digits where Gc G has a double pole at 0
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=5e-4 if gains.ki else 1e-6)


@pytest.mark.parametrize('gains', [PidGains(0.004211, 0.001111), PidGains(0.00719, 0.000866),
                                   PidGains(0.0053947, 0.0005154, 0.01411)])
def test_loop_filter_sensitivity_is_the_ramp_error(gains):
    # a/(a+b) is the sensitivity: K S x_d is the true-force error of a unit ramp x_d = t
    t_ref, e_ref = ramp_error_trace(PAPER, gains, 1.0)
    h, b, a = loop_filter(PAPER, gains)
    t = np.arange(t_ref.size) * h
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-9)
    error = PAPER.stiffness * lfilter(a, a + b, t)
    peak = np.max(np.abs(e_ref))
    # the reference also holds x_d over each fine step: the peaks are 0.15 N apart
    assert abs(np.max(np.abs(error)) - peak) < 2e-3 * peak
    # with I, four poles within 0.2 % of z = 1 cost the direct form a few digits: the
    # ramp-driven tail drifts (0.8 % of the peak after 3.8 s), the peak does not
    assert np.max(np.abs(error - e_ref)) < (1e-2 if gains.ki else 2e-3) * peak


@pytest.mark.parametrize('structure', ['P', 'PD', 'PID'])
def test_table1_targets_are_met(tuned, structure):
    settling, overshoot, _ = TABLE1[structure]
    result = tuned[structure]
    metrics = _reference_metrics(result.gains, settling)
    assert abs(metrics.overshoot_percent - overshoot) <= 0.5
    assert abs(metrics.settling_time - settling) <= 0.03 * settling
    # the result reports what the reference model gives
    assert result.step.overshoot_percent == pytest.approx(metrics.overshoot_percent, abs=1e-6)
    assert result.step.settling_time == pytest.approx(metrics.settling_time, abs=1e-6)
    assert result.converged


@pytest.mark.parametrize('structure, tolerance', [('P', 0.02), ('PD', 0.02), ('PID', 0.10)])
def test_table1_gains_are_recovered(tuned, structure, tolerance):
    # P and PD: the solution is (nearly) unique and pidTuner's; measured 0.01 % and 0.3 %.
    # PID: the double-zero family (tried first) comes within 2 %, 4.4 %, 0.1 % of pidTuner's
    # (its zeros are a nearly double pair), so 10 % is a loose, stated bound.
    _, _, (kp, kd, ki) = TABLE1[structure]
    gains = tuned[structure].gains
    assert gains.kp == pytest.approx(kp, rel=tolerance)
    assert gains.kd == pytest.approx(kd, rel=tolerance, abs=0.0)
    assert gains.ki == pytest.approx(ki, rel=tolerance, abs=0.0)


def test_result_margins_are_those_of_the_gains(tuned):
    result = tuned['PD']
    margins = stability_margins(PAPER, result.gains)
    assert margins.stable
    assert result.gain_margin == pytest.approx(margins.gain_margin, rel=1e-12)
    assert result.phase_margin_deg == pytest.approx(margins.phase_margin_deg, rel=1e-12)
    # near Table 1's PD: GM 3.58 (11.1 dB in the paper)
    assert result.gain_margin == pytest.approx(3.58, rel=0.02)


def test_pd_secondary_picks_the_large_kd_branch(tuned):
    # a second PD solution exists with a small Kd (Kd/Kp ~ 0.02 s, Kp ~ 0.0029): the
    # secondary objective (largest Kp, smallest ramp error M/Kp) must pick Table 1's branch
    gains = tuned['PD'].gains
    assert tuned['PD'].secondary_objective == 'max_kp'
    assert gains.kd / gains.kp > 0.2
    low_branch = PidGains(0.00289, 0.0000594)
    metrics = _reference_metrics(low_branch, 0.71)
    assert abs(metrics.overshoot_percent - 14.4) < 0.5
    assert abs(metrics.settling_time - 0.71) < 0.03 * 0.71
    assert gains.kp > low_branch.kp


def test_pi_meets_its_targets():
    result = tune(PAPER, 'PI', 0.88, 15.4)
    assert result.gains.ki > 0.0 and result.gains.kd == 0.0
    metrics = _reference_metrics(result.gains, 0.88)
    assert abs(metrics.overshoot_percent - 15.4) <= 0.5
    assert abs(metrics.settling_time - 0.88) <= 0.03 * 0.88


def test_pid_max_gain_margin_objective(tuned):
    result = tune(PAPER, 'PID', 0.88, 15.4, pid_objective='max_gain_margin')
    assert result.secondary_objective == 'max_gain_margin'
    metrics = _reference_metrics(result.gains, 0.88)
    assert abs(metrics.overshoot_percent - 15.4) <= 0.5
    assert abs(metrics.settling_time - 0.88) <= 0.03 * 0.88
    # measured: GM 8.85 against 6.07 of the zero-pair solution it starts from
    assert result.gain_margin > 1.2 * tuned['PID'].gain_margin


def test_zero_overshoot_target():
    result = tune(PAPER, 'P', 0.88, 0.0)
    metrics = _reference_metrics(result.gains, 0.88)
    assert metrics.overshoot_percent <= 0.5
    assert abs(metrics.settling_time - 0.88) <= 0.03 * 0.88
    # slower than Table 1's P for the same settling time: less gain
    assert result.gains.kp < 0.002229


def test_tuning_is_repeatable():
    first = tune(PAPER, 'P', 0.88, 14.8)
    second = tune(PAPER, 'P', 0.88, 14.8)
    assert first.gains == second.gains


def _pade_metrics(gains, settling_time, order=6):
    """
    Overshoot [%] and 2 % settling time [s] of the measured-force step, independently.

    python-control: L = K Gc G G_LP with an order-6 Pade delay, the closed loop L/(1 + L), its
    step response on a 0.2 ms grid; metrics computed here.  The loop is a product of state-space
    factors: as one transfer function the Pade polynomial times the loop's is ill-conditioned
    (its settling time moved by 5 ms between machines; in state space orders 4, 6 and 8 agree).
    """
    import control

    s = control.tf('s')
    num, den = control.pade(PAPER.delay, order)
    loop = control.ss(PAPER.stiffness * (gains.kd * s ** 2 + gains.kp * s + gains.ki)
                      / (s ** 2 * (PAPER.robot_time_constant * s + 1.0)
                         * (PAPER.filter_time_constant * s + 1.0))) * control.ss(
        control.tf(num, den))
    t = np.arange(0.0, 3.0 * settling_time + 1.0, 2e-4)
    _, y = control.step_response(control.feedback(loop, 1), t)
    outside = np.nonzero(np.abs(y - 1.0) > 0.02)[0]
    return 100.0 * (np.max(y) - 1.0), float(t[outside[-1] + 1])


def test_the_issue_13_target_is_met():
    # the issue: "no stable PID reaches 1.2 s with 2 % (closest 2.47 s)", while
    # kp 0.004, kd 0.0005, ki 0.001 gives 1.75 % and 0.358 s on the same loop
    counter = _reference_metrics(PidGains(0.004, 0.0005, 0.001), 1.2)
    assert counter.overshoot_percent == pytest.approx(1.75, abs=0.01)
    assert counter.settling_time == pytest.approx(0.358, abs=0.001)
    result = tune(PAPER, 'PID', 1.2, 2.0)
    assert result.converged and result.reason == ''
    assert result.gains.kp > 0.0 and result.gains.kd > 0.0 and result.gains.ki > 0.0
    metrics = _reference_metrics(result.gains, 1.2)
    assert abs(metrics.overshoot_percent - 2.0) <= 0.5
    assert abs(metrics.settling_time - 1.2) <= 0.03 * 1.2
    assert result.margins.stable and result.gain_margin > 2.0
    # second method: python-control with a Pade delay agrees on both metrics
    overshoot, settling = _pade_metrics(result.gains, 1.2)
    assert overshoot == pytest.approx(metrics.overshoot_percent, abs=0.1)
    assert settling == pytest.approx(metrics.settling_time, abs=0.005)


@pytest.mark.parametrize('structure', ['P', 'PD', 'PID'])
def test_table1_results_hold_in_python_control(tuned, structure):
    settling, overshoot, _ = TABLE1[structure]
    measured, settled = _pade_metrics(tuned[structure].gains, settling)
    assert abs(measured - overshoot) <= 0.5 + 0.1
    assert abs(settled - settling) <= 0.03 * settling + 0.005


@pytest.mark.parametrize('structure, gains', [
    ('PID', PidGains(0.004, 0.0005, 0.001)),      # the issue's gains: 1.75 %, 0.358 s
    ('PI', PidGains(0.002, 0.0, 0.004)),          # a PI with a fast integral
    ('PD', PidGains(0.008, 0.0003)),              # a PD with little derivative action
])
def test_a_target_that_gains_reach_is_met(structure, gains):
    # the target is what real gains of the structure give, so it exists
    reference = _reference_metrics(gains, 1.0)
    settling = round(reference.settling_time, 3)
    overshoot = round(reference.overshoot_percent, 2)
    result = tune(PAPER, structure, settling, overshoot)
    assert result.converged, result.reason
    metrics = _reference_metrics(result.gains, settling)
    assert abs(metrics.overshoot_percent - overshoot) <= 0.5
    assert abs(metrics.settling_time - settling) <= 0.03 * settling


def test_unreachable_pd_target_returns_the_nearest_and_says_how_far():
    # faster than any stable PD: the nearest settles in about a quarter second
    result = tune(PAPER, 'PD', 0.01, 14.4)
    assert not result.converged
    metrics = _reference_metrics(result.gains, 0.01)
    assert result.margins.stable
    assert result.settling_deviation == pytest.approx(metrics.settling_time - 0.01, abs=1e-9)
    assert result.overshoot_deviation == pytest.approx(metrics.overshoot_percent - 14.4,
                                                       abs=1e-9)
    assert 0.15 < metrics.settling_time < 0.3
    assert re.fullmatch(r'tune\.settling_time: no stable PD gains reach a settling time of '
                        r'0\.01 s with 14\.4 % overshoot \(nearest: 0\.\d+ s \(\+0\.\d+ s\), '
                        r'[\d.]+ % \([+-][\d.e-]+ points\), \d+ tolerances away\)', result.reason)
    document = json.loads(to_json(result.to_dict()))
    assert document['converged'] is False and document['reason'] == result.reason
    assert document['deviation']['settling_time'] == pytest.approx(result.settling_deviation)
    assert document['tolerance'] == {'overshoot_percent': 0.5,
                                     'settling_time': pytest.approx(0.03 * 0.01)}


def test_unreachable_p_target_is_the_least_squares_nearest():
    # one gain cannot do both: the result is the compromise, checked against a dense scan
    result = tune(PAPER, 'P', 0.3, 14.8)
    assert not result.converged
    assert result.reason.startswith('tune.overshoot: no stable P gains reach a settling time '
                                    'of 0.3 s with 14.8 % overshoot (nearest: ')

    def cost(kp):
        metrics = _reference_metrics(PidGains(kp), 0.3)
        return (((metrics.overshoot_percent - 14.8) / 0.5) ** 2
                + ((metrics.settling_time - 0.3) / (0.03 * 0.3)) ** 2)

    scan = min(cost(kp) for kp in np.geomspace(2e-4, 5e-3, 60))
    assert result.cost <= scan * 1.001


def test_cli_tune_meets_the_issue_target_and_exits_1_when_it_cannot(capsys):
    from forcectl_ros.tools.cli import main

    status = main(['tune', '--structure', 'PID', '--settling-time', '1.2', '--overshoot', '2',
                   '--json'])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    document = json.loads(captured.out)
    assert document['converged'] is True
    assert abs(document['step']['settling_time'] - 1.2) <= 0.036
    status = main(['tune', '--structure', 'PD', '--settling-time', '0.01'])
    captured = capsys.readouterr()
    assert status == 1
    assert 'targets met' in captured.out and 'NO (nearest gains found)' in captured.out
    assert captured.err.startswith('forcectl: error: tune.settling_time: no stable PD gains '
                                   'reach a settling time of 0.01 s with 14.4 % overshoot '
                                   '(nearest: ')
    assert len(captured.err.splitlines()) == 1


@pytest.mark.parametrize('kwargs, error, key', [
    ({'structure': 'PIDD'}, ParameterError, 'design.structure'),
    ({'structure': 3}, ParameterError, 'design.structure'),
    ({'settling_time': math.nan}, ParameterError, 'tune.settling_time'),
    ({'settling_time': -0.7}, ParameterError, 'tune.settling_time'),
    ({'settling_time': math.inf}, ParameterError, 'tune.settling_time'),
    ({'settling_time': 'fast'}, ParameterTypeError, 'tune.settling_time'),
    ({'overshoot_percent': math.nan}, ParameterError, 'tune.overshoot'),
    ({'overshoot_percent': -1.0}, ParameterError, 'tune.overshoot'),
    ({'overshoot_percent': 100.0}, ParameterError, 'tune.overshoot'),
    ({'overshoot_percent': True}, ParameterTypeError, 'tune.overshoot'),
    ({'pid_objective': 'min_iae'}, ParameterError, 'pid_objective'),
    ({'plant': {'stiffness': 3000.0}}, ParameterTypeError, 'plant'),
])
def test_bad_inputs_name_the_key(kwargs, error, key):
    arguments = {'plant': PAPER, 'structure': 'PD', 'settling_time': 0.71,
                 'overshoot_percent': 14.4}
    arguments.update(kwargs)
    with pytest.raises(error, match=rf'^{key}: '):
        tune(**arguments)


def test_structure_is_case_insensitive():
    assert tune(PAPER, 'p', 0.88, 14.8).structure == 'P'


def test_to_dict_is_json(tuned):
    document = tuned['PD'].to_dict()
    assert set(document['gains']) == {'kp', 'kd', 'ki'}
    assert document['step']['overshoot_percent'] == pytest.approx(14.4, abs=0.5)
    assert document['target'] == {'settling_time': 0.71, 'overshoot_percent': 14.4}
    decoded = json.loads(to_json(document))
    assert decoded['gains']['kp'] == pytest.approx(tuned['PD'].gains.kp)
    assert decoded['gain_margin'] == pytest.approx(tuned['PD'].gain_margin)
