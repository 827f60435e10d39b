"""Root locus (Fig. 15) and step responses (Table 1) against the paper and python-control."""

import math

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

from forcectl_ros.analysis.margins import stability_margins
from forcectl_ros.analysis.model import PidGains, Plant, loop_transfer_function
from forcectl_ros.analysis.rootlocus import (
    closed_loop_poles,
    damping_gain,
    dominant_damping,
    pade_loop_polynomials,
    root_locus,
)
from forcectl_ros.analysis.stepmetrics import (
    closed_loop_step,
    loop_simulation,
    step_metrics,
    step_response_metrics,
)
from forcectl_ros.base.errors import ParameterError

PAPER = Plant(0.05, 0.008, 3000.0, 0.05)
TABLE1 = {
    'P': PidGains(0.002229),
    'PD': PidGains(0.004211, 0.001111),
    'PID': PidGains(0.0053947, 0.0005154, 0.01411),
}
# Table 1 of the paper: overshoot [%] and 2 % settling time [s] of the measured force.
TABLE1_STEP = {'P': (14.8, 0.88), 'PD': (14.4, 0.71), 'PID': (15.4, 0.88)}


# --- step_metrics (pure) --------------------------------------------------------------------

def test_step_metrics_of_a_known_signal():
    t = np.linspace(0.0, 10.0, 10001)
    y = 1.0 - np.exp(-t) * np.cos(3.0 * t)       # damped oscillation around 1
    m = step_metrics(t, y, final=1.0)
    i = np.argmax(y)
    assert m.overshoot_percent == pytest.approx(100.0 * (y[i] - 1.0))
    assert m.peak_time == pytest.approx(t[i])
    outside = np.nonzero(np.abs(y - 1.0) > 0.02)[0][-1]
    assert t[outside] <= m.settling_time <= t[outside + 1]
    assert m.final_value == 1.0 and m.band == 0.02


def test_step_metrics_edge_cases():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    assert step_metrics(t, [1.0, 1.0, 1.0, 1.0], final=1.0).settling_time == 0.0
    assert step_metrics(t, [0.0, 0.5, 0.8, 0.9], final=1.0).settling_time == math.inf
    never_over = step_metrics(t, [0.0, 0.5, 0.99, 1.0])
    assert never_over.overshoot_percent == 0.0 and never_over.final_value == 1.0
    # the band crossing is interpolated between samples
    assert step_metrics(t, [0.0, 1.2, 0.99, 1.0], final=1.0).settling_time == \
        pytest.approx(1.0 + (0.2 - 0.02) / (0.2 - 0.01))
    assert step_metrics(t, [0.0, -1.2, -0.99, -1.0], final=-1.0).settling_time == \
        pytest.approx(1.947368421)


@pytest.mark.parametrize('t, y, kwargs, key', [
    ([0.0, 1.0], [0.0, 1.0, 2.0], {}, 'y'),
    ([0.0, 1.0], [0.0, 1.0], {'final': 0.0}, 'final'),
    ([0.0, 1.0], [0.0, 1.0], {'final': math.nan}, 'final'),
    ([0.0, 1.0], [0.0, 1.0], {'band': 0.0}, 'band'),
])
def test_step_metrics_rejects_bad_input(t, y, kwargs, key):
    with pytest.raises(ParameterError, match=f'^{key}: '):
        step_metrics(t, y, **kwargs)


# --- Table 1 --------------------------------------------------------------------------------

@pytest.mark.parametrize('name', list(TABLE1))
def test_table1_overshoot_and_settling_of_the_measured_force(name):
    overshoot, settling = TABLE1_STEP[name]
    m = step_response_metrics(PAPER, TABLE1[name], setpoint=50.0, duration=3.0)
    assert m.overshoot_percent == pytest.approx(overshoot, abs=0.5)
    assert m.settling_time == pytest.approx(settling, rel=0.03)
    # Table 1 quotes the overshoot in newtons too (7.4, 7.2, 7.7 N)
    assert m.peak - 50.0 == pytest.approx(overshoot / 100.0 * 50.0, abs=0.25)


def test_true_force_overshoots_more_than_the_measured_one():
    # the ideal derivative kicks the robot: the contact force peaks before the filter smooths it
    for name in TABLE1:
        true = step_response_metrics(PAPER, TABLE1[name], signal='true')
        measured = step_response_metrics(PAPER, TABLE1[name], signal='measured')
        assert true.overshoot_percent > measured.overshoot_percent
    true_overshoot = [step_response_metrics(PAPER, TABLE1[name], signal='true')
                      .overshoot_percent for name in ('P', 'PD', 'PID')]
    assert_allclose(true_overshoot, [17.0, 72.3, 35.1], atol=0.1)


def test_fine_step_is_converged():
    coarse = step_response_metrics(PAPER, TABLE1['PD'], step=1e-4)
    fine = step_response_metrics(PAPER, TABLE1['PD'], step=2.5e-5)
    assert coarse.overshoot_percent == pytest.approx(fine.overshoot_percent, abs=0.1)
    assert coarse.settling_time == pytest.approx(fine.settling_time, abs=2e-3)


@pytest.mark.parametrize('name', list(TABLE1))
def test_step_matches_python_control_on_a_high_order_pade_model(name):
    gains = TABLE1[name]
    t, measured = closed_loop_step(PAPER, gains, 50.0, 2.0, signal='measured')
    _, true = closed_loop_step(PAPER, gains, 50.0, 2.0, signal='true')
    # The reference is built in state space, factor by factor: the product of the order-8
    # Pade polynomial with the loop's as one transfer function is ill-conditioned (its step
    # response depends on the machine's floating point to 0.1 N for the PID).
    num, den = control.pade(0.008, 8)
    feedback_path = control.ss(control.tf([1.0], [0.05, 1.0])) * control.ss(
        control.tf(num, den))
    forward = control.ss(control.tf(3000.0 * np.array([gains.kd, gains.kp, gains.ki]),
                                    [0.05, 1.0, 0.0, 0.0]))   # K Gc G
    loop = forward * feedback_path
    # the package's transfer function is that loop (its frequency response is well posed)
    omega = np.array([1.0, 10.0, 30.0, 66.0])
    package = loop_transfer_function(PAPER, gains, pade_order=8)
    assert_allclose(package(1j * omega), loop(1j * omega).ravel(), rtol=1e-8)
    t_ref = t[::10]
    ref_measured = control.forced_response(control.feedback(loop, 1), t_ref,
                                           50.0 * np.ones_like(t_ref)).outputs
    ref_true = control.forced_response(control.feedback(forward, feedback_path), t_ref,
                                       50.0 * np.ones_like(t_ref)).outputs
    assert np.abs(measured[::10] - ref_measured).max() < 0.1
    assert np.abs(true[::10] - ref_true).max() < 0.6        # the derivative kick is steep


def test_loop_simulation_signals_are_consistent():
    trace = loop_simulation(PAPER, TABLE1['P'], 0.5, setpoint=50.0)
    lag = 80                                                # 8 ms at the 0.1 ms step
    assert_allclose(trace.sensor_force[lag:], trace.true_force[:-lag])
    assert np.all(trace.sensor_force[:lag] == 0.0) and np.all(trace.measured_force[:lag] == 0.0)
    assert_allclose(trace.true_error, 50.0 - trace.true_force)
    with pytest.raises(ParameterError, match='^signal: '):
        closed_loop_step(PAPER, TABLE1['P'], signal='filtered')
    with pytest.raises(ParameterError, match='^duration: '):
        loop_simulation(PAPER, TABLE1['P'], -1.0)


def test_no_delay_uses_the_per_sample_path():
    plant = Plant(0.05, 0.0, 3000.0, 0.05)
    t, y = closed_loop_step(plant, TABLE1['P'], 50.0, 3.0)
    ref = control.forced_response(control.feedback(loop_transfer_function(plant, TABLE1['P']),
                                                   1), t[::10], 50.0 * np.ones(t[::10].size))
    assert np.abs(y[::10] - ref.outputs).max() < 0.05


# --- root locus -----------------------------------------------------------------------------

def test_pade_polynomials_are_the_paper_formula_and_python_controls():
    num, den = pade_loop_polynomials(PAPER, TABLE1['PD'], 2)
    reference = loop_transfer_function(PAPER, TABLE1['PD'], pade_order=2)
    s = 1j * np.array([0.3, 3.0, 30.0, 300.0])
    assert_allclose(np.polyval(num, s) / np.polyval(den, s), reference(s), rtol=1e-12)


def test_pd_damping_gain_for_zeta_0_7():
    result = damping_gain(PAPER, TABLE1['PD'], zeta=0.7, pade_order=2)
    assert result.gain == pytest.approx(0.2377, abs=2e-4)
    # independent: python-control's closed-loop poles at that gain
    loop = loop_transfer_function(PAPER, TABLE1['PD'].scaled(result.gain), pade_order=2)
    poles = control.poles(control.feedback(loop, 1))
    assert dominant_damping(poles) == pytest.approx(0.7, abs=1e-6)
    assert_allclose(np.sort_complex(poles), np.sort_complex(result.poles), rtol=1e-6)
    assert result.dominant_poles[0].real == pytest.approx(-17.62, abs=0.01)
    # the paper's marker 0.231 is a sampled locus point: damping 0.706 there ("0.7")
    num, den = pade_loop_polynomials(PAPER, TABLE1['PD'], 2)
    assert dominant_damping(closed_loop_poles(num, den, 0.231)) == pytest.approx(0.706,
                                                                                 abs=1e-3)


@pytest.mark.parametrize('name', list(TABLE1))
def test_critical_gain_of_the_pade_locus_is_close_to_the_exact_gain_margin(name):
    result = damping_gain(PAPER, TABLE1[name])
    exact = stability_margins(PAPER, TABLE1[name])
    assert result.critical_gain == pytest.approx(exact.gain_margin, rel=2e-3)
    assert result.critical_frequency == pytest.approx(exact.phase_crossover_frequency,
                                                      rel=2e-3)
    num, den = pade_loop_polynomials(PAPER, TABLE1[name], 2)
    assert closed_loop_poles(num, den, 0.999 * result.critical_gain).real.max() < 0.0
    assert closed_loop_poles(num, den, 1.001 * result.critical_gain).real.max() > 0.0


def test_pd_critical_gain_is_3_6_not_the_papers_marker_6_3():
    assert damping_gain(PAPER, TABLE1['PD']).critical_gain == pytest.approx(3.58, abs=0.01)
    assert damping_gain(PAPER, TABLE1['PID']).critical_gain == pytest.approx(6.29, abs=0.01)


def test_pid_damping_gain_is_where_the_slow_pair_reaches_zeta():
    result = damping_gain(PAPER, TABLE1['PID'], zeta=0.7)
    assert result.gain == pytest.approx(0.6241, abs=1e-3)
    assert dominant_damping(result.poles) == pytest.approx(0.7, abs=1e-6)


def test_root_locus_branches_are_continuous():
    locus = root_locus(PAPER, TABLE1['PD'])
    assert locus.gains[0] == 0.0 and np.all(np.diff(locus.gains) > 0.0)
    assert locus.poles.shape == (locus.gains.size, 5)
    # at k = 0 the open-loop poles: 0, -20, -20, and the Pade pair
    assert_allclose(np.sort(np.abs(locus.poles[0]))[:3], [0.0, 20.0, 20.0], atol=1e-3)
    jumps = np.abs(np.diff(locus.poles, axis=0)).max(axis=0)
    assert jumps.max() < 50.0
    assert_allclose(np.sort_complex(locus.poles_at(1.0)),
                    np.sort_complex(closed_loop_poles(locus.num, locus.den, 1.0)))


@pytest.mark.parametrize('zeta', [0.0, 1.0, math.nan])
def test_damping_gain_rejects_bad_zeta(zeta):
    with pytest.raises(ParameterError, match='^zeta: '):
        damping_gain(PAPER, TABLE1['PD'], zeta=zeta)
