"""
Reproduction of the paper's simulations (Section 4) with forcectl_ros.runtime.simulation.

The simulator is the discrete loop the ROS node runs (1 ms, forward-Euler robot,
8-sample delay, filter and PID as in control_law.py).  Where the 1 ms loop and the
paper's continuous numbers differ, the tests pin the simulated value and show that
a finer step converges to the paper.
"""

import numpy as np
import pytest

from forcectl_ros.analysis.disturbance import ramp_peak_error
from forcectl_ros.analysis.margins import discrete_margins, stability_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.simulation import closed_loop_poles, simulate, simulate_linear

PAPER = Plant(robot_time_constant=0.05, delay=0.008, stiffness=3000.0, filter_time_constant=0.05)
TABLE1 = {  # gains, settling time [s], overshoot [%] of the paper's Table 1
    'P': (PidGains(0.002229), 0.88, 14.8),
    'PD': (PidGains(0.004211, 0.001111), 0.71, 14.4),
    'PID': (PidGains(0.0053947, 0.0005154, 0.01411), 0.88, 15.4),
}
PD = TABLE1['PD'][0]
PID = TABLE1['PID'][0]
UNLIMITED = {'command.max_velocity': 1e6, 'command.max_acceleration': 1e12,
             'pid.i_clamp_min': -10.0, 'pid.i_clamp_max': 10.0}
M = 0.00314   # ramp rate of Fig. 9 [m/s]: surface.slope 0.314 * v_y 0.01


@pytest.fixture(scope='module')
def params():
    return resolve(load_params_file(default_params_path()))


def _critical(make_gains, rate, plant=PAPER, lo=1.0, hi=8.0):
    """K_GM where the largest closed-loop pole leaves the unit circle (bisection)."""
    for _ in range(45):
        mid = 0.5 * (lo + hi)
        plant_mid, gains = make_gains(mid, plant)
        if np.max(np.abs(closed_loop_poles(plant_mid, gains, rate))) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def _scale_gains(factor, plant):
    return plant, PD.scaled(factor)


def _scale_stiffness(factor, plant):
    return plant.with_stiffness(plant.stiffness * factor), PD


# ------------------------------------------------------------------ Fig. 8 / Table 1
@pytest.mark.parametrize('name, rate, overshoot, settling', [
    ('P', 1000.0, 14.79, 0.886), ('PD', 1000.0, 16.42, 0.711), ('PID', 1000.0, 16.04, 0.879),
])
def test_step_at_1khz(params, name, rate, overshoot, settling):
    gains, _, _ = TABLE1[name]
    summary = simulate(params.replace(**UNLIMITED), 'step', gains=gains).summary
    assert summary.overshoot_percent == pytest.approx(overshoot, abs=0.01)
    assert summary.settling_time == pytest.approx(settling, abs=0.001)
    assert summary.stable


@pytest.mark.parametrize('name', ['P', 'PD', 'PID'])
def test_step_converges_to_table1_with_a_finer_step(name):
    gains, settling, overshoot = TABLE1[name]
    rate = 10000.0
    linear = simulate_linear(PAPER, gains, 3.0, rate=rate, setpoint=50.0)
    from forcectl_ros.analysis.stepmetrics import step_metrics

    metrics = step_metrics(linear.t, linear.filtered_force, 50.0)
    assert metrics.overshoot_percent == pytest.approx(overshoot, abs=0.25)
    assert metrics.settling_time == pytest.approx(settling, abs=0.01)


def test_paper_yaml_saturation_slows_the_pd_step(params):
    # the PD's derivative kick kd f_d / dt = 55.5 m/s meets the 0.25 m/s saturation:
    # no overshoot, settling 1.27 s instead of 0.71 s
    summary = simulate(params, 'step').summary
    assert summary.overshoot_percent == pytest.approx(0.0, abs=1e-9)
    assert summary.settling_time == pytest.approx(1.272, abs=0.002)


# -------------------------------------------------------------------------- Fig. 9
@pytest.mark.parametrize('kp_extra, expected', [(0.0, 0.7457), (0.002, 0.5056), (0.004, 0.3824)])
def test_ramp_steady_state_error(params, kp_extra, expected):
    gains = PidGains(PD.kp + kp_extra, PD.kd)
    summary = simulate(params, 'ramp', gains=gains).summary
    assert -summary.steady_state_error == pytest.approx(M / gains.kp, rel=1e-4)
    assert -summary.steady_state_error == pytest.approx(expected, abs=1e-4)
    assert summary.stable and summary.error_amplitude < 1e-4


def test_ramp_error_with_integral_goes_to_zero(params):
    summary = simulate(params, 'ramp', 20.0, gains=PID).summary
    assert abs(summary.steady_state_error) < 1e-9
    assert summary.peak_error == pytest.approx(0.5777, abs=1e-3)
    # independent check: the continuous exact-delay loop of disturbance.py
    assert summary.peak_error == pytest.approx(ramp_peak_error(PAPER, PID, M), rel=0.01)


# --------------------------------------------------------------------- Figs. 10, 17
def _exact_sine_error(gains, omega, amplitude):
    s = 1j * omega
    robot = 1.0 / (s * (PAPER.robot_time_constant * s + 1.0))
    loop = (PAPER.stiffness * (gains.kp + gains.kd * s + gains.ki / s) * robot
            / (PAPER.filter_time_constant * s + 1.0) * np.exp(-PAPER.delay * s))
    return abs(PAPER.stiffness / (1.0 + loop)) * amplitude


@pytest.mark.parametrize('gains, amplitude', [(PID, 0.01), (PD, 0.01), (PID, 0.04)])
def test_sine_error_amplitude_matches_exact_sensitivity(params, gains, amplitude):
    q = params.replace(**{'surface.amplitude': amplitude})
    summary = simulate(q, 'sine', gains=gains).summary
    omega = 2 * np.pi * 0.01 / 0.1
    assert summary.error_amplitude == pytest.approx(_exact_sine_error(gains, omega, amplitude),
                                                    rel=2e-3)
    assert summary.stable


def test_sine_error_scales_with_amplitude_like_fig17():
    omega, t = 0.628, np.arange(0, 41001) / 1000.0
    amplitudes = [0.01, 0.02, 0.04, 0.08]
    errors = []
    for amplitude in amplitudes:
        xd = np.where(t > 1.0, amplitude * np.sin(omega * (t - 1.0)), 0.0)
        e = simulate_linear(PAPER, PID, rate=1000.0, setpoint=50.0, disturbance=xd,
                            initial_force=50.0).error
        errors.append(np.ptp(e[-10000:]) / 2)
    np.testing.assert_allclose(np.array(errors) / errors[0], [1, 2, 4, 8], rtol=1e-9)
    assert errors[0] == pytest.approx(0.2786, abs=5e-4)       # the paper reads about 0.25


# ------------------------------------------------------------------------- Fig. 12
def test_simulated_stability_boundary_at_1khz():
    boundary = _critical(_scale_gains, 1000.0)
    assert boundary == pytest.approx(3.1834, abs=1e-3)
    # independent frequency-domain check (margins.py with the simulator's Euler robot)
    euler = discrete_margins(PAPER, PD, 1000.0, robot='euler').gain_margin
    assert boundary == pytest.approx(euler, rel=2e-3)
    # stiffness scales the loop gain the same way
    assert _critical(_scale_stiffness, 1000.0) == pytest.approx(boundary, rel=1e-9)


def test_boundary_approaches_the_continuous_gain_margin_with_the_step():
    continuous = stability_margins(PAPER, PD).gain_margin
    assert continuous == pytest.approx(3.5813, abs=1e-3)
    b2, b10 = _critical(_scale_gains, 2000.0), _critical(_scale_gains, 10000.0)
    assert b2 == pytest.approx(3.371, abs=2e-3)
    assert b10 == pytest.approx(3.537, abs=2e-3)
    assert 3.1834 < b2 < b10 < continuous


@pytest.mark.parametrize('factor, stable_1k, stable_10k', [
    (3.0, True, True), (3.2, False, True), (3.45, False, True), (3.6, False, False),
])
def test_fig12_gains_and_stiffness(factor, stable_1k, stable_10k):
    for make in (_scale_gains, _scale_stiffness):
        for rate, expected in ((1000.0, stable_1k), (10000.0, stable_10k)):
            plant, gains = make(factor, PAPER)
            radius = np.max(np.abs(closed_loop_poles(plant, gains, rate)))
            assert bool(radius < 1.0) is expected, (make.__name__, rate)


@pytest.mark.parametrize('factor, stable', [(3.0, True), (3.1, True), (3.3, False),
                                            (3.45, False)])
def test_fig12_nonlinear_simulation_at_1khz(params, factor, stable):
    # ramp onset perturbs the steady contact; without saturation the error decays or grows
    summary = simulate(params.replace(**UNLIMITED), 'ramp', 8.0, gains=PD.scaled(factor)).summary
    assert summary.stable is stable
    if stable:
        assert summary.error_amplitude < 0.1
    else:
        assert summary.error_amplitude > 5.0      # grown from the 0.75 N ramp transient


def test_fig12_stiffness_nonlinear_at_1khz(params):
    for factor, stable in ((3.0, True), (3.45, False)):
        q = params.replace(**UNLIMITED, **{'plant.stiffness': 3000.0 * factor})
        assert simulate(q, 'ramp', 8.0).summary.stable is stable
