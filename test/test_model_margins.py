"""Loop model and stability margins: the paper's Table 1 loops against independent checks."""

import math

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.signal import cont2discrete

from forcectl_ros.analysis.margins import (
    discrete_loop_response,
    discrete_margins,
    hold_approximation_margins,
    is_stable,
    stability_margins,
)
from forcectl_ros.analysis.model import (
    PidGains,
    Plant,
    gains_from_params,
    loop_response,
    loop_transfer_function,
    measured_force_response,
    plant_from_params,
    sensitivity_force_response,
)
from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import resolve

PAPER = Plant(robot_time_constant=0.05, delay=0.008, stiffness=3000.0, filter_time_constant=0.05)
TABLE1 = {
    'P': PidGains(0.002229),
    'PD': PidGains(0.004211, 0.001111),
    'PID': PidGains(0.0053947, 0.0005154, 0.01411),
}
# Exact-delay gain margins (abs, dB) of the three Table 1 loops.
GM_REFERENCE = {'P': (4.5687, 13.196), 'PD': (3.5813, 11.081), 'PID': (6.2850, 15.966)}


def pade_poles(plant, gains, factor, order=10):
    loop = loop_transfer_function(plant, gains.scaled(factor), pade_order=order)
    return control.poles(control.feedback(loop, 1))


# --- model ----------------------------------------------------------------------------------

@pytest.mark.parametrize('field, key, value, rule', [
    ('robot_time_constant', 'plant.robot_time_constant', 0.0, 'must be > 0'),
    ('robot_time_constant', 'plant.robot_time_constant', math.nan, 'finite'),
    ('delay', 'plant.delay', -0.001, 'must be >= 0'),
    ('stiffness', 'plant.stiffness', -1.0, r'must be > 0 \(got -1.0\)'),
    ('stiffness', 'plant.stiffness', math.inf, 'finite'),
    ('filter_time_constant', 'filter.time_constant', 0.0, 'must be > 0'),
    ('stiffness', 'plant.stiffness', 'stiff', 'must be a number'),
])
def test_plant_rejects_bad_values_naming_the_key(field, key, value, rule):
    values = dict(robot_time_constant=0.05, delay=0.008, stiffness=3000.0,
                  filter_time_constant=0.05)
    values[field] = value
    with pytest.raises(ParameterError, match=f'^{key}: .*{rule}') as info:
        Plant(**values)
    assert info.value.key == key


@pytest.mark.parametrize('kwargs, key', [
    (dict(kp=-0.1), 'pid.kp'),
    (dict(kp=0.1, kd=math.nan), 'pid.kd'),
    (dict(kp=0.1, ki=-1e-9), 'pid.ki'),
    (dict(kp=0.0), 'pid.kp'),
])
def test_gains_reject_bad_values(kwargs, key):
    with pytest.raises(ParameterError, match=f'^{key}: '):
        PidGains(**kwargs)


def test_scaled_multiplies_every_gain_and_rejects_non_positive_factors():
    pid = TABLE1['PID'].scaled(1.5)
    assert (pid.kp, pid.kd, pid.ki) == pytest.approx((0.0053947 * 1.5, 0.0005154 * 1.5,
                                                      0.01411 * 1.5))
    for factor in (0.0, -1.0, math.nan):
        with pytest.raises(ParameterError, match='K_GM'):
            TABLE1['PD'].scaled(factor)
    assert [g.structure for g in TABLE1.values()] == ['P', 'PD', 'PID']


def test_from_params_reads_the_schema_keys():
    params = resolve({'plant.stiffness': 4500.0, 'pid.ki': 0.01, 'filter.time_constant': 0.02})
    plant = plant_from_params(params)
    gains = gains_from_params(params)
    assert plant == Plant(0.05, 0.008, 4500.0, 0.02)
    assert gains == PidGains(0.004211, 0.001111, 0.01)


def test_loop_response_has_the_exact_delay_phase_and_pade_agrees_below_its_bandwidth():
    w = np.logspace(-1, 2.5, 50)
    exact = loop_response(PAPER, TABLE1['PD'], w)
    no_delay = loop_response(Plant(0.05, 0.0, 3000.0, 0.05), TABLE1['PD'], w)
    assert_allclose(np.abs(exact), np.abs(no_delay), rtol=1e-12)
    assert_allclose(exact / no_delay, np.exp(-1j * w * 0.008), rtol=1e-12)
    pade = loop_transfer_function(PAPER, TABLE1['PD'], pade_order=8)(1j * w)
    assert_allclose(pade, exact, rtol=1e-6)
    # disturbance paths: true force K/(1+L), measured adds G_LP e^{-Ts}
    s = 1j * w
    assert_allclose(sensitivity_force_response(PAPER, TABLE1['PD'], w), 3000.0 / (1 + exact))
    assert_allclose(measured_force_response(PAPER, TABLE1['PD'], w),
                    3000.0 / (1 + exact) * np.exp(-s * 0.008) / (0.05 * s + 1))


# --- continuous margins ---------------------------------------------------------------------

@pytest.mark.parametrize('name', list(TABLE1))
def test_gain_margins_of_table1(name):
    margins = stability_margins(PAPER, TABLE1[name])
    gm, gm_db = GM_REFERENCE[name]
    assert margins.stable
    assert margins.gain_margin == pytest.approx(gm, abs=1e-4)
    assert margins.gain_margin_db == pytest.approx(gm_db, abs=1e-3)
    assert margins.stiffness_max == pytest.approx(3000.0 * margins.gain_margin)


@pytest.mark.parametrize('name, paper_db', [('PD', 11.1), ('PID', 16.0)])
def test_gain_margins_match_the_paper_fig11(name, paper_db):
    assert stability_margins(PAPER, TABLE1[name]).gain_margin_db == pytest.approx(paper_db,
                                                                                 abs=0.05)


@pytest.mark.parametrize('name', list(TABLE1))
def test_margins_agree_with_python_control_on_a_high_order_pade(name):
    ours = stability_margins(PAPER, TABLE1[name])
    gm, pm, _, wpc, wgc, _ = control.stability_margins(
        loop_transfer_function(PAPER, TABLE1[name], pade_order=10))
    assert ours.gain_margin == pytest.approx(gm, rel=1e-6)
    assert ours.phase_margin_deg == pytest.approx(pm, rel=1e-6)
    assert ours.phase_crossover_frequency == pytest.approx(wpc, rel=1e-6)
    assert ours.gain_crossover_frequency == pytest.approx(wgc, rel=1e-6)


@pytest.mark.parametrize('name', list(TABLE1))
def test_pade_closed_loop_is_stable_just_below_the_margin_and_unstable_just_above(name):
    gm = stability_margins(PAPER, TABLE1[name]).gain_margin
    assert pade_poles(PAPER, TABLE1[name], 0.99 * gm).real.max() < 0.0
    assert pade_poles(PAPER, TABLE1[name], 1.01 * gm).real.max() > 0.0


def test_stiffness_max_bounds_the_stiffness():
    margins = stability_margins(PAPER, TABLE1['PD'])
    assert is_stable(PAPER.with_stiffness(0.99 * margins.stiffness_max), TABLE1['PD'])
    assert not is_stable(PAPER.with_stiffness(1.01 * margins.stiffness_max), TABLE1['PD'])


@pytest.mark.parametrize('name, reference', [('P', 4.5687), ('PD', 8.2212), ('PID', 4.2601)])
def test_kp_only_limit_is_the_stability_boundary_of_kp_alone(name, reference):
    gains = TABLE1[name]
    limit = stability_margins(PAPER, gains).kp_only_gain_margin
    assert limit == pytest.approx(reference, abs=1e-3)
    for factor, stable in ((0.99, True), (1.01, False)):
        changed = gains.with_kp(gains.kp * limit * factor)
        poles = control.poles(control.feedback(loop_transfer_function(PAPER, changed, 10), 1))
        assert bool(poles.real.max() < 0.0) is stable
        assert is_stable(PAPER, changed) is stable


def test_kp_only_limit_of_the_pd_is_much_larger_than_its_gain_margin():
    margins = stability_margins(PAPER, TABLE1['PD'])
    assert margins.kp_only_gain_margin > 2.0 * margins.gain_margin


def test_no_crossing_gives_inf_margin_and_nan_frequency():
    # D only, no delay: L = K Kd/((tau s+1)(tau_LP s+1)) never reaches -180 deg
    plant = Plant(0.05, 0.0, 3000.0, 0.05)
    margins = stability_margins(plant, PidGains(0.0, 0.001))
    assert margins.gain_margin == math.inf and math.isnan(margins.phase_crossover_frequency)
    assert margins.gain_margin_db == math.inf and margins.stiffness_max == math.inf
    assert margins.stable and margins.phase_margin_deg < 180.0
    weak = stability_margins(plant, PidGains(0.0, 0.0001))  # |L| < 1 everywhere
    assert weak.phase_margin_deg == math.inf and math.isnan(weak.gain_crossover_frequency)


def test_unstable_loop_reports_a_margin_below_one():
    margins = stability_margins(PAPER, TABLE1['PD'].scaled(5.0))
    assert not margins.stable
    assert margins.gain_margin == pytest.approx(3.5813 / 5.0, abs=1e-4)
    assert margins.gain_margin_db < 0.0


def test_pid_starting_below_minus_180_is_unstable_at_every_gain():
    # Kp/Ki = 0.01 s < tau + tau_LP + T: phase just above w = 0 is below -180 deg
    gains = PidGains(0.0001, 0.0, 0.01)
    assert not stability_margins(PAPER, gains).stable
    for factor in (0.01, 1.0):
        assert pade_poles(PAPER, gains, factor).real.max() > 0.0
    # with enough phase lead the same integral is fine
    assert stability_margins(PAPER, PidGains(0.005, 0.0, 0.01)).stable


def test_long_delay_with_many_phase_wraps_matches_a_brute_force_scan():
    plant = Plant(0.05, 0.5, 3000.0, 0.05)
    gains = PidGains(0.0002, 0.0001)
    margins = stability_margins(plant, gains)
    w = np.linspace(1e-3, 400.0, 2_000_001)
    loop = loop_response(plant, gains, w)
    cross = np.nonzero((np.sign(loop.imag[:-1]) != np.sign(loop.imag[1:]))
                       & (loop.real[:-1] < 0))[0]
    assert cross.size > 25  # the delay wraps the phase many times
    brute = 1.0 / np.abs(loop[cross]).max()
    assert margins.gain_margin == pytest.approx(brute, rel=1e-4)
    assert margins.stable


# --- sampled loop ---------------------------------------------------------------------------

def test_sampled_robot_matches_scipy_zoh_and_the_control_law_discretisation():
    ts = 0.001
    num, den, _ = cont2discrete(([3000.0], [0.05, 1.0, 0.0]), ts, method='zoh')
    w = np.array([0.5, 5.0, 50.0, 500.0, 2000.0])
    z = np.exp(1j * w * ts)
    robot = np.polyval(np.squeeze(num), z) / np.polyval(den, z)
    beta = math.exp(-ts / 0.05)
    lowpass = (1 - beta) * z / (z - beta)             # y[k] = y[k-1] + alpha (f[k] - y[k-1])
    gains = TABLE1['PID']
    pid = gains.kp + gains.kd * (1 - 1 / z) / ts + gains.ki * ts / (z - 1)
    expected = robot * z ** -8 * lowpass * pid
    assert_allclose(discrete_loop_response(PAPER, gains, 1000.0, w), expected, rtol=1e-9)


def test_fractional_delay_uses_the_modified_z_transform():
    ts, delay = 0.001, 0.0083
    plant = Plant(0.05, delay, 3000.0, 0.05)
    # independent: pulse response of the held robot sampled at k Ts - T, differenced
    k = np.arange(4000)
    t = k * ts - delay

    def step(t):
        t = np.maximum(t, 0.0)
        return 3000.0 * (t - 0.05 * (1.0 - np.exp(-t / 0.05)))

    pulse = step(t) - step(t - ts)
    diff = np.diff(pulse, prepend=0.0)
    w = np.array([1.0, 30.0, 300.0])
    z = np.exp(1j * w * ts)
    robot = np.array([np.sum(diff * zi ** -k) for zi in z]) / (1 - 1 / z)
    beta = math.exp(-ts / 0.05)
    gains = TABLE1['P']
    expected = robot * (1 - beta) * z / (z - beta) * gains.kp
    assert_allclose(discrete_loop_response(plant, gains, 1000.0, w), expected, rtol=1e-8)


def test_discrete_margin_of_the_pd_at_1khz_agrees_with_the_textbook_hold():
    sampled = discrete_margins(PAPER, TABLE1['PD'], 1000.0)
    assert sampled.stable
    assert sampled.gain_margin == pytest.approx(3.376, abs=0.002)
    assert sampled.gain_margin == pytest.approx(3.38, abs=0.01)
    # cross-check: the textbook hold approximation e^{-jwTs/2} on the continuous loop
    approx = hold_approximation_margins(PAPER, TABLE1['PD'], 1000.0)
    assert approx.gain_margin == pytest.approx(3.382, abs=0.002)
    assert sampled.gain_margin == pytest.approx(approx.gain_margin, rel=0.005)
    assert sampled.phase_crossover_frequency == pytest.approx(
        approx.phase_crossover_frequency, rel=0.005)


@pytest.mark.parametrize('name, reference', [('P', 4.5684), ('PID', 5.9148)])
def test_discrete_margins_of_p_and_pid_at_1khz(name, reference):
    assert discrete_margins(PAPER, TABLE1[name], 1000.0).gain_margin == pytest.approx(
        reference, abs=2e-4)


def test_a_filter_on_the_previous_sample_would_cost_one_more_sample():
    # the ZOH-exact filter y[k] = beta y[k-1] + (1-beta) f[k-1] = the newest-sample filter
    # behind one more sample of delay
    later = Plant(0.05, 0.009, 3000.0, 0.05)
    assert discrete_margins(later, TABLE1['PD'], 1000.0).gain_margin == pytest.approx(
        3.0405, abs=2e-4)
    assert discrete_margins(later, TABLE1['PD'], 1000.0, robot='euler').gain_margin == \
        pytest.approx(2.8841, abs=2e-4)


@pytest.mark.parametrize('name', list(TABLE1))
def test_discrete_margins_tend_to_the_continuous_ones(name):
    continuous = stability_margins(PAPER, TABLE1[name]).gain_margin
    fast = discrete_margins(PAPER, TABLE1[name], 1e5).gain_margin
    slow = discrete_margins(PAPER, TABLE1[name], 1000.0).gain_margin
    assert fast == pytest.approx(continuous, rel=0.003)
    assert slow < fast


def test_discrete_margin_rejects_bad_options():
    with pytest.raises(ParameterError, match='^control.rate: '):
        discrete_margins(PAPER, TABLE1['PD'], 0.0)
    with pytest.raises(ParameterError, match='^pid.derivative_on: '):
        discrete_margins(PAPER, TABLE1['PD'], 1000.0, derivative_on='output')
    with pytest.raises(ParameterError, match='^robot: '):
        discrete_margins(PAPER, TABLE1['PD'], 1000.0, robot='rk4')


def _simulated_error(factor):
    from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
    from forcectl_ros.runtime.plant import PlantSimulator

    gains = TABLE1['PD'].scaled(factor)
    law = ForceControlLaw(ControlLawSettings(
        force_setpoint=50.0, kp=gains.kp, kd=gains.kd, ki=0.0, max_velocity=1e6,
        max_acceleration=1e9, antiwindup_strategy='none'))
    plant = PlantSimulator(0.05, 3000.0, 0.008, 0.001)
    force, errors = plant.measured_force, []
    for _ in range(12000):
        force = plant.step(law.update(force, 0.001), 0.0, 0.001)
        errors.append(plant.true_force - 50.0)
    errors = np.abs(np.array(errors))
    return errors[3000:5000].max(), errors[-2000:].max()


def test_euler_robot_margin_is_the_simulators_instability_boundary():
    pytest.importorskip('forcectl_ros.runtime.control_law')
    pytest.importorskip('forcectl_ros.runtime.plant')
    gm = discrete_margins(PAPER, TABLE1['PD'], 1000.0, robot='euler').gain_margin
    assert gm == pytest.approx(3.183, abs=0.002)
    middle, late = _simulated_error(0.97 * gm)
    assert late < 0.2 * middle            # oscillation decays
    middle, late = _simulated_error(1.03 * gm)
    assert late > 40.0                    # grows until the tool bounces off the surface
