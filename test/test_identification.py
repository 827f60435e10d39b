"""
Identification of K, T, tau (analysis/identification.py) and the experiment that feeds it.

References: scipy's exact zero-order-hold simulation of the continuous plant (noise-free
records must be fitted exactly), the plant simulator run through the supervisor with the
excitation (the node's ``~/identify`` offline) on plants the code was not tuned on, and the
sampled loop's critical point (``discrete_margins``) for the relay.
"""

import math

import numpy as np
import pytest
from scipy import signal

from forcectl_ros.analysis.identification import (
    EXCITATION_LIMITS,
    IdentificationSettings,
    critical_point,
    filter_force,
    identify,
    identify_loop,
    relay_analysis,
    robot_displacement,
)
from forcectl_ros.analysis.margins import discrete_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.errors import ParameterError, RecordingError
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.excitation import (
    Excitation,
    ExcitationSettings,
    auto_amplitude,
    run_experiment,
)
from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

PAPER_PD = PidGains(0.004211, 0.001111)


def _params(**values):
    base = load_params_file(default_params_path())
    base.update({'surface.profile': 'flat', 'sensor.noise_std': 0.2})
    base.update(values)
    return resolve(base)


def _sim_params(stiffness, delay, tau, *, guess=(0.7, 1.5, 0.8), **values):
    """Return the sim plant (truth), the gains at GM 3.5 and the configured guess."""
    truth = Plant(tau, delay, stiffness, 0.05)
    from forcectl_ros.analysis.margins import stability_margins

    gains = PAPER_PD.scaled(stability_margins(truth, PAPER_PD).gain_margin / 3.5)
    configured = _params(**{'plant.stiffness': guess[0] * stiffness,
                            'plant.delay': guess[1] * delay,
                            'plant.robot_time_constant': guess[2] * tau,
                            'pid.kp': gains.kp, 'pid.kd': gains.kd,
                            'identify.robot_model': 'euler', **values})
    sim = configured.replace(**{'plant.stiffness': stiffness, 'plant.delay': delay,
                                'plant.robot_time_constant': tau})
    return truth, gains, configured, sim


def _experiment(stiffness, delay, tau, method='prbs', **values):
    truth, gains, configured, sim = _sim_params(stiffness, delay, tau,
                                                **{'identify.method': method, **values})
    excitation = Excitation(ExcitationSettings.from_params(configured))
    result, record = run_experiment(sim, excitation=excitation)
    return truth, gains, configured, result, record


# ------------------------------------------------------------------ exact on exact data

@pytest.mark.parametrize('stiffness, delay, tau', [
    (3000.0, 0.0083, 0.05), (20000.0, 0.0027, 0.02), (1500.0, 0.0164, 0.09)])
def test_noise_free_zoh_record_is_fitted_exactly(stiffness, delay, tau):
    """Fit the exact ZOH response (scipy) of K e^(-Ts)/(s(tau s+1)), a fractional delay."""
    rng = np.random.default_rng(3)
    fine = 10                               # 0.1 ms grid, command held for 1 ms
    n = 3000
    u = np.repeat(0.02 * rng.choice([-1.0, 1.0], size=n // 10).repeat(10), 1)
    u_fine = np.repeat(u, fine)
    t_fine = np.arange(len(u_fine)) * 1e-4
    system = signal.lti([stiffness], [tau, 1.0, 0.0])
    _, x_force, _ = signal.lsim(system, u_fine, t_fine, interp=False)
    lag = int(round(delay / 1e-4))
    delayed = np.concatenate([np.zeros(lag), x_force[:-lag]])
    t = t_fine[::fine]
    force = 40.0 + delayed[::fine]
    fit = identify(t, u, force, contact_threshold=0.0)
    assert fit.excited, fit.reason
    assert fit.stiffness == pytest.approx(stiffness, rel=1e-6)
    assert fit.delay == pytest.approx(delay, abs=1e-8)
    assert fit.robot_time_constant == pytest.approx(tau, rel=1e-6)
    assert fit.offset == pytest.approx(40.0, abs=1e-6)
    assert fit.rms < 1e-6


def test_model_response_matches_scipy_on_irregular_samples():
    """robot_displacement integrates exactly over uneven intervals (scipy on a fine grid)."""
    rng = np.random.default_rng(5)
    steps = rng.integers(5, 21, size=400)            # 0.5 .. 2 ms
    t = np.concatenate([[0.0], np.cumsum(steps) * 1e-4])
    u = 0.01 * rng.standard_normal(len(t))
    u_fine = np.repeat(u[:-1], steps)
    t_fine = np.arange(len(u_fine)) * 1e-4
    _, x, _ = signal.lsim(signal.lti([1.0], [0.03, 1.0, 0.0]), u_fine, t_fine, interp=False)
    index = np.concatenate([[0], np.cumsum(steps)])[:-1]
    ours = robot_displacement(t[:-1], u[:-1], 0.0, 0.03)
    np.testing.assert_allclose(ours, x[index], atol=1e-12)


@pytest.mark.parametrize('robot', ['euler', 'zoh'])
def test_noise_free_simulator_record_and_the_robot_model(robot):
    """Fit the simulator's Euler robot exactly with robot='euler'; zoh reads ~1 ms more."""
    _, _, _, _, record = _experiment(3000.0, 0.008, 0.05, **{'sensor.noise_std': 0.0})
    fit = identify(record.t, record.command, record.force, robot=robot)
    if robot == 'euler':
        assert fit.stiffness == pytest.approx(3000.0, rel=1e-7)
        assert fit.delay == pytest.approx(0.008, abs=1e-9)
        assert fit.robot_time_constant == pytest.approx(0.05, rel=1e-7)
    else:
        assert 0.0005 < fit.delay - 0.008 < 0.0015
        assert fit.robot_time_constant == pytest.approx(0.05 - 0.001, rel=0.02)


# ------------------------------------------------------------------ accuracy, closed loop

ACCURACY_PLANTS = [(3000.0, 0.008, 0.05), (30000.0, 0.02, 0.1), (1000.0, 0.002, 0.02)]


@pytest.fixture(scope='module', params=ACCURACY_PLANTS, ids=lambda p: f'K{p[0]:g}-T{p[1]:g}')
def prbs_run(request):
    stiffness, delay, tau = request.param
    truth, gains, configured, result, record = _experiment(stiffness, delay, tau)
    loop = identify_loop(record.t, record.command, record.force, configured)
    return truth, gains, configured, result, record, loop


def test_prbs_identifies_within_the_required_accuracy(prbs_run):
    """Noise 0.2 N, 5 s in closed loop, a wrong configured guess: K 3 %, T 0.5 ms, tau 10 %."""
    truth, _, _, _, record, loop = prbs_run
    fit = loop.fit
    assert record.status == 'done', record.reason
    assert fit.excited, fit.reason
    assert fit.stiffness == pytest.approx(truth.stiffness, rel=0.03)
    assert fit.delay == pytest.approx(truth.delay, abs=0.0005)
    assert fit.robot_time_constant == pytest.approx(truth.robot_time_constant, rel=0.10)
    # the reported uncertainty is honest: the errors are within 4 standard uncertainties
    assert abs(fit.stiffness - truth.stiffness) < 4.0 * fit.stiffness_std
    assert abs(fit.delay - truth.delay) < 4.0 * fit.delay_std
    assert fit.stiffness_std < EXCITATION_LIMITS['stiffness'] * fit.stiffness


def test_prbs_keeps_the_force_within_ten_percent(prbs_run):
    _, _, configured, result, record, _ = prbs_run
    f_d = configured['force_setpoint']
    during = (result.t >= record.start) & (result.t <= record.end + 0.2)
    assert np.max(np.abs(result.true_force[during] - f_d)) < 0.1 * f_d
    assert record.end - record.start == pytest.approx(5.0, abs=0.002)
    assert set(result.state) == {'contact'} and set(result.fault) == {''}


def test_gain_margin_predicted_from_the_identified_plant(prbs_run):
    """The sampled gain margin of the gains (Euler robot, as the simulator runs) within 3 %."""
    truth, gains, configured, _, _, loop = prbs_run
    exact = discrete_margins(truth, gains, configured['control.rate'], robot='euler')
    assert loop.discrete.gain_margin == pytest.approx(exact.gain_margin, rel=0.03)
    assert loop.gain_margin_std > 0.0


def test_record_robust_to_lost_samples_gaps_bias_and_lost_contact():
    _, _, configured, _, record = _experiment(5000.0, 0.012, 0.07)
    rng = np.random.default_rng(11)
    t, u = record.t, record.command
    f = np.where(rng.random(record.samples) > 0.2, record.force + 7.0, np.nan)  # lost, bias
    gap = (t > 2.0) & (t < 2.2)                        # a 0.2 s hole: two segments
    t, u, f = t[~gap], u[~gap], f[~gap]
    f = np.where((t > 3.5) & (t < 3.7), 0.5, f)        # out of contact (below 2 N)
    order = rng.permutation(len(t))                    # in any order
    fit = identify(t[order], u[order], f[order], robot='euler')
    assert fit.excited, fit.reason
    assert fit.segments == 2
    assert fit.stiffness == pytest.approx(5000.0, rel=0.03)
    assert fit.delay == pytest.approx(0.012, abs=0.0005)
    assert fit.robot_time_constant == pytest.approx(0.07, rel=0.1)
    assert fit.offset > 50.0                           # the bias sits in F0
    assert np.all(np.isnan(fit.fitted[(fit.t > 3.5) & (fit.t < 3.7)]))


def test_irregular_sample_times_with_noise():
    """Intervals of 0.5-1.5 ms (scipy's exact ZOH response on a 0.1 ms grid), noise 0.2 N."""
    rng = np.random.default_rng(8)
    steps = rng.integers(5, 16, size=5000)
    bits = rng.choice([-1.0, 1.0], size=1000).repeat(5)
    u = 0.2 * np.concatenate([[0.0], np.diff(bits)]) / 2.0   # a displacement PRBS
    u_fine = np.repeat(u, steps)
    t_fine = np.arange(len(u_fine)) * 1e-4
    _, x_force, _ = signal.lsim(signal.lti([8000.0], [0.04, 1.0, 0.0]), u_fine, t_fine,
                                interp=False)
    lag = 63                                             # 6.3 ms
    delayed = np.concatenate([np.zeros(lag), x_force[:-lag]])
    index = np.concatenate([[0], np.cumsum(steps)])[:-1]
    t = t_fine[index]
    force = 30.0 + delayed[index] + 0.2 * rng.standard_normal(len(t))
    fit = identify(t, u, force, contact_threshold=0.0)
    assert fit.excited, fit.reason
    assert fit.stiffness == pytest.approx(8000.0, rel=0.03)
    assert fit.delay == pytest.approx(0.0063, abs=0.0005)
    assert fit.robot_time_constant == pytest.approx(0.04, rel=0.1)


# ------------------------------------------------------------------ the verdict

def test_verdict_no_contact_and_constant_command():
    t = np.arange(2000) * 1e-3
    fit = identify(t, np.zeros_like(t), np.full_like(t, 1.0), contact_threshold=2.0)
    assert not fit.excited and fit.reason.startswith('no contact')
    assert math.isnan(fit.stiffness)
    fit = identify(t, np.full_like(t, 0.001), 50.0 + 0.1 * np.sin(t), contact_threshold=2.0)
    assert not fit.excited and 'constant' in fit.reason


def test_verdict_weak_excitation_is_not_a_number():
    """A command that barely moves the force leaves K, T, tau undetermined: said plainly."""
    _, _, configured, _, record = _experiment(3000.0, 0.008, 0.05,
                                              **{'identify.amplitude': 0.0003,
                                                 'identify.duration': 1.0})
    loop = identify_loop(record.t, record.command, record.force, configured)
    assert not loop.excited
    assert loop.fit.reason.startswith('not excited:') and 'uncertainty' in loop.fit.reason
    assert loop.plant is None and loop.margins is None


def test_bad_records_raise_one_line():
    with pytest.raises(RecordingError, match='same length'):
        identify([0.0, 1.0], [0.0], [1.0, 2.0])
    with pytest.raises(RecordingError, match='at least 2 samples'):
        identify([math.nan, 1.0], [0.0, 0.0], [1.0, 2.0])
    with pytest.raises(RecordingError, match='cmd_velocity: must be numbers'):
        identify([0.0, 1.0], ['a', 'b'], [1.0, 2.0])
    with pytest.raises(ParameterError, match='identify.robot_model'):
        IdentificationSettings(robot='rk4')
    with pytest.raises(ParameterError, match='identify.max_delay'):
        IdentificationSettings(max_delay=math.nan)


# ------------------------------------------------------------------ relay

@pytest.mark.parametrize('stiffness, delay, tau', [(3000.0, 0.008, 0.05),
                                                   (2000.0, 0.015, 0.03)])
def test_relay_finds_the_critical_point_model_free(stiffness, delay, tau):
    truth, _, configured, result, record = _experiment(stiffness, delay, tau, method='relay')
    assert record.status == 'done', record.reason
    f_d = configured['force_setpoint']
    assert np.max(np.abs(result.true_force[result.t >= record.start] - f_d)) < 0.1 * f_d
    relay = relay_analysis(record.t, record.command, record.force, 0.05)
    exact = critical_point(truth, configured['control.rate'], robot='euler')
    assert relay.valid, relay.reason
    assert relay.cycles >= 4
    assert relay.ultimate_frequency == pytest.approx(exact.ultimate_frequency, rel=0.05)
    assert relay.ultimate_gain == pytest.approx(exact.ultimate_gain, rel=0.05)
    # the classical describing-function values read low (the harmonics are neglected)
    assert relay.describing_frequency < relay.ultimate_frequency


def test_relay_cross_checks_the_prbs_model(prbs_run):
    """The identified model's own w_u, K_u agree with the exact sampled loop within 5 %."""
    truth, _, configured, _, _, loop = prbs_run
    exact = critical_point(truth, configured['control.rate'], robot='euler')
    assert loop.critical.ultimate_frequency == pytest.approx(exact.ultimate_frequency, rel=0.05)
    assert loop.critical.ultimate_gain == pytest.approx(exact.ultimate_gain, rel=0.05)


def test_relay_analysis_says_when_there_is_no_cycle():
    t = np.arange(3000) * 1e-3
    relay = relay_analysis(t, np.zeros_like(t), np.full_like(t, 50.0), 0.05)
    assert not relay.valid and 'one level' in relay.reason


def test_filter_force_is_the_control_law_filter():
    law = ForceControlLaw(ControlLawSettings(kp=0.004, kd=0.0))
    rng = np.random.default_rng(2)
    dt = rng.uniform(0.0005, 0.002, 500)
    t = np.cumsum(dt)
    f = 50.0 + rng.standard_normal(500)
    ours = filter_force(t, f, 0.05, initial=0.0, first_interval=0.001)
    for i in range(500):
        law.update(float(f[i]), float(dt[i]) if i else 0.001)
        assert ours[i] == pytest.approx(law.filtered_force, abs=1e-9)


# ------------------------------------------------------------------ the experiment

def _supervisor(params):
    law = ForceControlLaw(ControlLawSettings.from_params(params))
    law.reset(filtered_force=params['force_setpoint'])
    return Supervisor(law, SafetySettings.from_params(params))


def test_excitation_is_refused_unless_enabled_and_in_contact():
    params = _params()
    sup = _supervisor(params)
    ok, message = sup.start_excitation(Excitation(ExcitationSettings.from_params(params)))
    assert not ok and message == 'not enabled'
    sup.enable(True)
    ok, message = sup.start_excitation(Excitation(ExcitationSettings.from_params(params)))
    assert not ok and 'not in contact' in message


def test_abort_beyond_the_bound_is_bumpless_and_bounded():
    """A far too large PRBS aborts at the bound; every command obeys the rate limit."""
    params = _params(**{'identify.amplitude': 0.2, 'identify.bit_time': 0.05})
    result, record = run_experiment(params)
    assert record.status == 'aborted'
    assert 'identify.max_force_deviation 5 N' in record.reason
    dv = np.abs(np.diff(result.command))
    assert np.all(dv <= params['command.max_acceleration'] * 1e-3 + 1e-12)
    assert np.all(np.abs(result.command) <= params['command.max_velocity'])
    after = result.t > record.end + 1.0
    assert np.max(np.abs(result.true_force[after] - 50.0)) < 1.0     # the PID has it again


def _experiment_in_contact(params):
    # An enabled supervisor pressing at 50 N, five samples, then an experiment started.
    sup = _supervisor(params)
    sup.enable(True)
    t = 0.0
    for _ in range(5):
        t += 0.001
        sup.on_sample(50.0, t, t)
    excitation = Excitation(ExcitationSettings.from_params(params))
    assert sup.start_excitation(excitation) == (True, 'prbs excitation started')
    return sup, excitation, t


def test_a_fault_aborts_the_excitation():
    params = _params()
    sup, excitation, t = _experiment_in_contact(params)
    sup.on_sample(50.0, t + 0.001, t + 0.001)
    assert excitation.active
    sup.fault('frame_mismatch', 'wrong frame', t)
    assert excitation.status == 'aborted' and 'frame_mismatch' in excitation.reason
    assert sup.current_command().normal == 0.0


@pytest.mark.parametrize('ended', ['aborted', 'done'])
def test_the_oscillation_detector_rests_two_windows_after_an_experiment(ended):
    """The PID taking back an experiment's deviation is no growing oscillation; later is."""
    params = _params(**{'sensor.noise_std': 0.0})
    sup, excitation, t = _experiment_in_contact(params)
    for _ in range(100):
        t += 0.001
        sup.on_sample(50.0, t, t)
    if ended == 'aborted':
        excitation.abort('a test')
    else:
        excitation.check(t + excitation.settings.duration, 50.0)   # its duration is over
    assert not excitation.active
    window = params['safety.oscillation_window']
    end, first_trip = t, None
    while t < end + 5.0 * window and first_trip is None:
        t += 0.001
        age = t - end                  # a 4 Hz force error whose amplitude grows 10 N/s
        sup.on_sample(50.0 + (2.0 + 10.0 * age) * math.sin(2 * math.pi * 4.0 * age), t, t)
        if sup.fault_name:
            first_trip = age
    # Two windows of rest (a fresh detector tripped at the end of the second: 5.5 N after
    # 2.7 N in one real-time run; here it would at 1.0 s), then the growing oscillation
    # trips as always, two windows later.
    assert sup.fault_name == 'oscillation'
    assert 3.0 * window < first_trip <= 4.0 * window + 0.01   # two to rest, two to judge


def test_tangential_motion_is_held_during_the_experiment():
    params = _params(**{'task.tangential_velocity': 0.01})
    result, record = run_experiment(params)
    during = (result.t > record.start + 0.05) & (result.t < record.end)
    assert np.all(result.tangential_command[during] == 0.0)
    assert result.tangential_command[-1] == pytest.approx(0.01)


@pytest.mark.parametrize('method', ['prbs', 'chirp', 'relay'])
def test_auto_amplitude_uses_the_bound(method):
    """The amplitude from the configured loop moves the force by a fair share of the bound."""
    params = _params(**{'identify.method': method})
    settings = ExcitationSettings.from_params(params)
    assert settings.amplitude == pytest.approx(auto_amplitude(
        Plant(0.05, 0.008, 3000.0, 0.05), PAPER_PD, method, 5.0, bit_time=settings.bit_time),
        rel=1e-12)
    result, record = run_experiment(params)
    assert record.status == 'done', record.reason
    deviation = result.true_force[(result.t >= record.start) & (result.t <= record.end)] - 50.0
    assert 0.5 < np.max(np.abs(deviation)) < 5.0


def test_chirp_identifies_too():
    truth, _, configured, _, record = _experiment(3000.0, 0.008, 0.05, method='chirp')
    fit = identify(record.t, record.command, record.force, robot='euler')
    assert record.status == 'done'
    assert fit.stiffness == pytest.approx(truth.stiffness, rel=0.03)
    assert fit.delay == pytest.approx(truth.delay, abs=0.0005)


def test_excitation_settings_name_the_bad_key():
    with pytest.raises(ParameterError, match='identify.method'):
        ExcitationSettings(method='sweep')
    with pytest.raises(ParameterError, match='identify.chirp_end_frequency'):
        ExcitationSettings(chirp_start_frequency=10.0, chirp_end_frequency=5.0)
    with pytest.raises(ParameterError, match='identify.chirp_end_frequency'):
        resolve({'identify.chirp_start_frequency': 40.0})


# ------------------------------------------------------------------ the node's fit process

def test_fit_in_a_process_of_its_own_equals_the_fit_here():
    from forcectl_ros.runtime.fit_process import identify_loop_in_process

    truth, _, configured, _, record = _experiment(4500.0, 0.008, 0.05)
    here = identify_loop(record.t, record.command, record.force, configured)
    there = identify_loop_in_process(record.t, record.command, record.force, configured)
    assert there.fit.stiffness == here.fit.stiffness       # the same code on the same bytes
    assert there.fit.delay == here.fit.delay
    assert there.fit.stiffness == pytest.approx(truth.stiffness, rel=0.03)
    # an error of the fit keeps its type and message across the process boundary
    with pytest.raises(RecordingError, match='same length'):
        identify_loop_in_process([0.0, 1.0], [0.0], [1.0, 2.0], configured)
