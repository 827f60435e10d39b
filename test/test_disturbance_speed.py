"""Disturbance errors (Figs. 9, 13, 16-19) and task speed (Figs. 20, 21) against the paper."""

import math

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

from forcectl_ros.analysis.disturbance import (
    ramp_error_grid,
    ramp_error_trace,
    ramp_peak_error,
    ramp_steady_state_error,
    sine_error_grid_amplitude,
    sine_error_grid_frequency,
    sine_force_error_amplitude,
    sine_force_error_amplitude_paper,
)
from forcectl_ros.analysis.model import (
    PidGains,
    Plant,
    gains_from_params,
    loop_transfer_function,
    plant_from_params,
)
from forcectl_ros.analysis.speed import (
    TaskSpeed,
    analyze_task,
    ramp_rate,
    ramp_rate_max,
    ramp_v_max,
    ramp_v_max_peak,
    sine_frequency,
    sine_omega_max,
    sine_v_max,
)
from forcectl_ros.analysis.stepmetrics import loop_simulation
from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import resolve

PAPER = Plant(0.05, 0.008, 3000.0, 0.05)
P = PidGains(0.002229)
PD = PidGains(0.004211, 0.001111)
PID = PidGains(0.0053947, 0.0005154, 0.01411)
M = 0.00314                                                # Fig. 9 ramp rate [m/s]


# --- ramp -----------------------------------------------------------------------------------

def test_fig9_steady_state_error_of_the_pd():
    assert ramp_steady_state_error(PD, M) == pytest.approx(0.00314 / 0.004211)
    assert ramp_steady_state_error(PD, M) == pytest.approx(0.74, abs=0.01)


def test_fig13_steady_state_error_for_4m_with_kp_0_013():
    assert ramp_steady_state_error(PidGains(0.013, 0.001111), 4 * M) == pytest.approx(0.96,
                                                                                      abs=0.01)


def test_integral_action_removes_the_ramp_error_and_no_kp_never_settles():
    assert ramp_steady_state_error(PID, M) == 0.0
    assert ramp_steady_state_error(PidGains(0.0, 0.001), M) == math.inf
    assert ramp_steady_state_error(PidGains(0.0, 0.001), 0.0) == 0.0
    assert_allclose(ramp_steady_state_error(PD, [0.0, M, -M]), [0.0, 0.745666, 0.745666],
                    rtol=1e-5)


@pytest.mark.parametrize('gains, final', [(P, M / 0.002229), (PD, M / 0.004211), (PID, 0.0)])
def test_simulated_ramp_error_settles_at_the_steady_state_value(gains, final):
    t, error = ramp_error_trace(PAPER, gains, M)
    assert error[-1] == pytest.approx(final, abs=0.005 * M / 0.002229)


@pytest.mark.parametrize('gains, reference', [(P, 1.6837), (PD, 0.7461), (PID, 0.5757)])
def test_ramp_peak_error_is_linear_in_the_rate(gains, reference):
    assert ramp_peak_error(PAPER, gains, M) == pytest.approx(reference, abs=2e-4)
    assert ramp_peak_error(PAPER, gains, 4 * M) == pytest.approx(4 * reference, abs=1e-3)
    assert ramp_peak_error(PAPER, gains, 0.0) == 0.0
    assert ramp_peak_error(PAPER, gains, M) >= ramp_steady_state_error(gains, M)


@pytest.mark.parametrize('gains', [P, PD, PID])
def test_ramp_peak_error_matches_python_control_on_a_pade_model(gains):
    t, error = ramp_error_trace(PAPER, gains, M)
    # order 6 in state space: the type-2 loop's s^2 zero is ill-conditioned at order 8
    loop = control.ss(loop_transfer_function(PAPER, gains, pade_order=6))
    sensitivity = 3000.0 * control.feedback(control.ss([], [], [], [[1.0]]), loop)  # K/(1+L)
    t_ref = t[t <= 4.0][::20]
    ref = control.forced_response(sensitivity, t_ref, M * t_ref).outputs
    assert np.abs(error[t <= 4.0][::20] - ref).max() < 0.01 * np.abs(ref).max()


def test_unstable_loop_has_an_infinite_ramp_peak():
    assert ramp_peak_error(PAPER, PD.scaled(4.0), M) == math.inf
    with pytest.raises(ParameterError, match='unstable'):
        ramp_error_trace(PAPER, PD.scaled(4.0), M)


# --- sinusoid -------------------------------------------------------------------------------

def test_fig16_17_sine_error_is_about_0_25_n_per_centimetre_and_linear_in_amplitude():
    amplitudes = np.array([0.01, 0.02, 0.04, 0.08])
    exact = sine_force_error_amplitude(PAPER, PID, 0.628, amplitudes)
    paper = sine_force_error_amplitude_paper(PAPER, PID, 0.628, amplitudes)
    assert exact[0] == pytest.approx(0.2783, abs=1e-4)
    assert paper[0] == pytest.approx(0.2757, abs=1e-4)
    assert_allclose(exact / exact[0], [1, 2, 4, 8])
    # the paper reads 0.25, 0.5, 1, 2 off its curves
    assert_allclose(paper, [0.25, 0.5, 1.0, 2.0], rtol=0.12)


def test_fig19_sine_errors_exact_and_eq6():
    omegas = np.array([0.628, 1.25, 2.5, 5.0])
    exact = sine_force_error_amplitude(PAPER, PID, omegas, 0.01)
    paper = sine_force_error_amplitude_paper(PAPER, PID, omegas, 0.01)
    assert_allclose(paper, [0.28, 1.05, 3.6, 9.5], rtol=0.02)
    assert_allclose(exact, [0.2783, 1.0876, 4.0524, 11.3542], rtol=1e-4)
    # Fig. 19 prints 0.5 at 0.628 rad/s: both models give 0.28 (a slip)
    assert exact[0] < 0.3 and paper[0] < 0.3


def test_exact_sine_error_matches_a_simulation_of_the_loop():
    omega, amplitude = 2.5, 0.01
    trace = loop_simulation(PAPER, PID, 16.0, disturbance=lambda t: amplitude * np.sin(omega * t))
    late = np.abs(trace.true_error[trace.t > 16.0 - 2 * 2 * math.pi / omega])
    assert late.max() == pytest.approx(sine_force_error_amplitude(PAPER, PID, omega, amplitude),
                                       rel=5e-3)


def test_design_curve_grids_match_the_scalar_functions():
    kp = np.linspace(0.001, 0.015, 7)
    rates = np.array([1, 2, 4]) * M
    assert_allclose(ramp_error_grid(kp, rates), rates[None, :] / kp[:, None])
    factors = np.linspace(0.2, 6.0, 200)
    amplitudes = np.linspace(0.005, 0.08, 200)
    grid = sine_error_grid_amplitude(PAPER, PID, factors, amplitudes, 0.628)
    assert grid.shape == (200, 200)
    assert grid[10, 20] == pytest.approx(sine_force_error_amplitude(
        PAPER, PID.scaled(factors[10]), 0.628, amplitudes[20]))
    omegas = np.logspace(-1, 1.5, 200)
    grid = sine_error_grid_frequency(PAPER, PID, factors, omegas, 0.01)
    assert grid[150, 7] == pytest.approx(sine_force_error_amplitude(
        PAPER, PID.scaled(factors[150]), omegas[7], 0.01))
    paper = sine_error_grid_frequency(PAPER, PID, factors, omegas, 0.01, paper=True)
    assert paper[3, 9] == pytest.approx(sine_force_error_amplitude_paper(
        PAPER, PID.scaled(factors[3]), omegas[9], 0.01))
    with pytest.raises(ParameterError, match='^pid.kp: '):
        ramp_error_grid([0.0, 0.01], rates)


# --- task speed -----------------------------------------------------------------------------

def test_speed_to_disturbance_relations():
    assert ramp_rate(0.314, 0.01) == pytest.approx(M)
    assert sine_frequency(0.01, 0.1) == pytest.approx(0.6283185)
    with pytest.raises(ParameterError, match='^surface.wavelength: '):
        sine_frequency(0.01, 0.0)


def test_fig20_maximum_ramp_rate_is_e_max_times_kp():
    # continuous: 3 N * 0.005 = 0.015 m/s (the paper reads 4M = 0.0126 m/s off its curves)
    assert ramp_rate_max(PidGains(0.005), 3.0) == pytest.approx(0.015)
    assert ramp_rate_max(PidGains(0.005), 3.0) / M == pytest.approx(4.777, abs=1e-3)
    assert ramp_v_max(PidGains(0.005), 0.314, 3.0) == pytest.approx(0.015 / 0.314)
    assert ramp_v_max(PID, 0.314, 3.0) == math.inf
    assert ramp_v_max(PD, 0.0, 3.0) == math.inf


def test_ramp_speed_from_the_peak_error_limits_the_pid():
    v_peak = ramp_v_max_peak(PAPER, PID, 0.314, 3.0)
    assert v_peak == pytest.approx(3.0 / (0.5757 / M * 0.314), rel=1e-3)
    assert ramp_peak_error(PAPER, PID, ramp_rate(0.314, v_peak)) == pytest.approx(3.0)
    assert ramp_v_max_peak(PAPER, PD.scaled(4.0), 0.314, 3.0) == 0.0


def test_fig21_maximum_frequency_and_speed_of_the_pid_at_k_gm_1_5():
    gains = PID.scaled(1.5)
    omega_max = sine_omega_max(PAPER, gains, 0.01, 3.0)
    assert omega_max == pytest.approx(2.7102, abs=1e-3)          # the paper reads 2.5 rad/s
    assert sine_force_error_amplitude(PAPER, gains, omega_max, 0.01) == pytest.approx(3.0)
    below = np.linspace(0.01, omega_max * 0.999, 500)
    assert np.all(sine_force_error_amplitude(PAPER, gains, below, 0.01) < 3.0)
    v_max = sine_v_max(PAPER, gains, 0.01, 3.0, 0.1)
    assert v_max == pytest.approx(0.1 * omega_max / (2 * math.pi))
    assert v_max == pytest.approx(0.0431, abs=1e-4)
    # the paper's arithmetic: 0.1 * 2.5 / (2 pi) is 0.0398 m/s, not the printed 0.0199
    assert 0.1 * 2.5 / (2 * math.pi) == pytest.approx(0.0398, abs=1e-4)


def test_sine_omega_max_is_inf_when_the_error_never_reaches_e_max():
    # K A = 0.3 N at high frequency and the resonance stays below 3 N
    assert sine_omega_max(PAPER, PID, 1e-4, 3.0) == math.inf
    assert sine_omega_max(PAPER, PID, 0.0, 3.0) == math.inf
    with pytest.raises(ParameterError, match='^task.max_force_error: '):
        sine_omega_max(PAPER, PID, 0.01, 0.0)


def test_analyze_task_with_the_paper_parameters():
    params = resolve({'pid.kp': 0.0053947, 'pid.kd': 0.0005154, 'pid.ki': 0.01411})
    result = analyze_task(plant_from_params(params), gains_from_params(params), params)
    assert isinstance(result, TaskSpeed)
    assert result.tangential_velocity == 0.01 and result.max_force_error == 3.0
    assert result.ramp.rate == pytest.approx(M)
    assert result.ramp.steady_state_error == 0.0
    assert result.ramp.peak_error == pytest.approx(0.5757, abs=2e-4)
    assert result.ramp.v_max_steady_state == math.inf
    assert result.ramp.v_max == result.ramp.v_max_peak == pytest.approx(0.05211, abs=1e-4)
    assert result.sine.omega == pytest.approx(0.6283185)
    assert result.sine.force_error_amplitude == pytest.approx(0.2786, abs=1e-4)
    assert result.sine.force_error_amplitude_paper == pytest.approx(0.2759, abs=1e-4)
    assert result.sine.omega_max == pytest.approx(2.1201, abs=1e-3)
    assert result.sine.v_max == pytest.approx(0.1 * result.sine.omega_max / (2 * math.pi))


def test_analyze_task_for_the_pd_is_limited_by_its_steady_state_error():
    params = resolve({})
    result = analyze_task(plant_from_params(params), gains_from_params(params), params)
    assert result.ramp.steady_state_error == pytest.approx(0.7457, abs=1e-4)
    assert result.ramp.v_max_steady_state == pytest.approx(3.0 * 0.004211 / 0.314)
    assert result.ramp.v_max == pytest.approx(min(result.ramp.v_max_steady_state,
                                                  result.ramp.v_max_peak))
    assert result.ramp.v_max == pytest.approx(0.04021, abs=1e-4)
    assert result.sine.omega_max == pytest.approx(1.3708, abs=1e-3)
    assert result.sine.v_max == pytest.approx(0.02182, abs=1e-4)
