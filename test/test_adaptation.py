"""
The stiffness adaptation in the supervised loop (runtime.adaptation): off, monitor, schedule.

The closed-loop runs are those of the measured figures in docs/adaptation.md (the paper's
PD and PID, sensor noise 0.2 N, a 3 000 -> 15 000 -> 3 000 N/m part at 0.01 m/s), with
bounds loose enough to hold for every seed; `forcectl_ros.tools.adaptcases` measures them.
"""

import math
import os
import sys

import numpy as np
import pytest

from forcectl_ros.analysis.margins import discrete_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import load_parameters, resolve
from forcectl_ros.runtime.adaptation import AdaptSettings, attach, loop_tables
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.simulation import simulate
from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

HERE = os.path.dirname(os.path.abspath(__file__))
PID = ['pid.kp=0.0053947', 'pid.kd=0.0005154', 'pid.ki=0.01411']
PART = ['surface.stiffness_positions=[0.02, 0.05]', 'surface.stiffness_values=[15000, 3000]']
NOISY = ['sensor.noise_std=0.2']


def _run(mode, *extra, scenario='ramp', duration=8.0, seed=1, part=PART):
    params = load_parameters(None, [f'adapt.mode={mode}', f'sensor.seed={seed}', *NOISY,
                                    *part, *extra])
    return simulate(params, scenario, duration, supervised=True)


def _first_fault(result):
    for t, fault in zip(result.t, result.fault):
        if fault:
            return float(t), fault
    return None


# ------------------------------------------------------------------------- off
def test_off_is_bit_for_bit_the_recorded_commands():
    """
    adapt.mode off: the commands recorded before the adaptation existed, to the last bit.

    Regenerate test/data/commands_adapt_off.npz with scripts/record_adapt_off_commands.py
    only when the control law or supervisor changes on purpose.
    """
    sys.path.insert(0, os.path.join(os.path.dirname(HERE), 'scripts'))
    from record_adapt_off_commands import CASES, run_case

    recorded = np.load(os.path.join(HERE, 'data', 'commands_adapt_off.npz'))
    assert set(recorded.files) == set(CASES)
    for name in CASES:
        commands = run_case(name)
        assert commands.shape == recorded[name].shape, name
        assert np.array_equal(commands, recorded[name]), name


# ----------------------------------------------------------------------- tables
@pytest.mark.parametrize('gains', [PidGains(0.004211, 0.001111), PidGains(0.0053947,
                                                                          0.0005154, 0.01411)],
                         ids=['PD', 'PID'])
@pytest.mark.parametrize('factor', [0.3, 1.0, 2.0, 3.0])
def test_live_margins_equal_the_sampled_margins_at_the_estimate(gains, factor):
    settings = AdaptSettings(mode='monitor', kp=gains.kp, kd=gains.kd, ki=gains.ki)
    tables = loop_tables(settings)
    reference = discrete_margins(Plant(0.05, 0.008, 3000.0 * factor, 0.05), gains, 1000.0)
    assert tables.gain_margin / factor == pytest.approx(reference.gain_margin, rel=1e-6)
    assert tables.phase_margin(factor) == pytest.approx(reference.phase_margin_deg, abs=0.2)
    assert tables.phase_crossover_frequency == pytest.approx(
        reference.phase_crossover_frequency, rel=1e-6)   # the phase does not scale


# ------------------------------------------------------------- the three modes
@pytest.mark.parametrize('scenario', ['ramp', 'sine'])
def test_off_trips_monitor_warns_first_schedule_rides_through(scenario):
    off = _run('off', scenario=scenario)
    trip = _first_fault(off)
    assert trip is not None and trip[1] == 'oscillation'
    assert 3.0 < trip[0] < 5.0                         # the 15 000 N/m region starts at 3 s
    monitor = _run('monitor', scenario=scenario)
    warnings = [e for e in monitor.adaptation_events if e.kind == 'low_margin']
    assert warnings and 3.0 < warnings[0].time < trip[0] - 0.2
    assert 'below design.min_gain_margin 2' in warnings[0].message
    assert np.all(monitor.gain_scale == 1.0)           # monitor never touches the gains
    schedule = _run('schedule', scenario=scenario)
    assert _first_fault(schedule) is None and schedule.final_state == 'contact'
    k = schedule.stiffness_estimate
    assert k[5900] == pytest.approx(15000.0, rel=0.05)     # K_hat before the decrease
    assert schedule.gain_scale[5900] == pytest.approx(3000.0 / k[5900], rel=0.02)
    assert np.max(np.abs(schedule.error[3500:])) < 10.0


@pytest.mark.parametrize('extra', [[], PID], ids=['PD', 'PID'])
def test_schedule_tolerates_ten_times_the_design_stiffness(extra):
    result = _run('schedule', *extra, part=['surface.stiffness_positions=[0.02]',
                                            'surface.stiffness_values=[30000]'],
                  duration=6.0)
    assert _first_fault(result) is None and result.final_state == 'contact'
    assert result.stiffness_estimate[-1] == pytest.approx(30000.0, rel=0.05)
    assert result.gain_scale[-1] == pytest.approx(0.1, rel=0.06)
    assert np.max(np.abs(result.error[-1000:])) < 10.0


def test_pid_schedule_keeps_the_force_within_five_percent():
    result = _run('schedule', *PID, 'adapt.dither_amplitude=0.02')
    t, e = result.t, np.abs(result.error)
    assert _first_fault(result) is None
    for change in (3.0, 6.0):
        after = (t >= change + 0.8) & (t < change + 3.0)
        assert np.max(e[after]) <= 2.5


def test_the_dither_refreshes_a_decrease_within_a_second_and_keeps_its_ripple():
    result = _run('schedule', 'adapt.dither_amplitude=0.02')
    k = result.stiffness_estimate
    assert k[5900] == pytest.approx(15000.0, rel=0.05)
    assert k[7000] == pytest.approx(3000.0, rel=0.05)     # 1 s after the decrease
    assert result.gain_scale[-1] == pytest.approx(1.0, abs=0.05)
    # calm contact at 3 000 N/m (before the part): the dither's force ripple under 1 % of f_d
    calm = _run('schedule', 'adapt.dither_amplitude=0.02', part=[], duration=3.0)
    f = calm.true_force[1500:]
    trend = np.polyval(np.polyfit(np.arange(f.size), f, 2), np.arange(f.size))
    from scipy.signal import butter, sosfiltfilt
    ripple = sosfiltfilt(butter(2, [3.0, 8.0], 'band', fs=1000.0, output='sos'), f - trend)
    assert 0.2 < np.max(np.abs(ripple)) < 0.55


@pytest.mark.parametrize('seed', [1, 2, 3, 4, 5])
def test_after_a_decrease_the_dither_estimate_is_within_five_percent_in_a_second(seed):
    # The case (adaptcases: the PD on the sine surface, 15 000 -> 3 000 N/m at the
    # task speed, noise 0.2 N): the lock-in restarts on the decrease and the dither grows to
    # the model's amplitude on the softer part at once (the ripple regulator alone took a
    # second: -19.6 .. +19.1 % over these seeds).
    from forcectl_ros.tools.adaptcases import measure

    result = measure('PD', 'sine', 'schedule', dither=True, seed=seed)
    assert not result.fault
    assert abs(result.estimate_error_decrease) <= 0.05


def test_without_dither_a_decrease_holds_the_estimate_untrusted():
    result = _run('schedule')
    k = result.stiffness_estimate
    assert k[-1] == pytest.approx(k[5900], rel=0.02)       # held at ~15 000
    assert result.adaptation.trusted is False
    assert result.gain_scale[-1] == pytest.approx(3000.0 / k[-1], rel=0.02)


def test_a_calm_loop_never_moves_the_estimate():
    for scenario in ('ramp', 'sine'):
        for extra in ([], PID):
            result = _run('schedule', *extra, scenario=scenario, part=[], duration=8.0)
            assert np.all(result.stiffness_estimate == 3000.0)
            assert np.all(result.gain_scale == 1.0)


def test_the_observer_backs_off_what_the_estimate_cannot_see():
    # The estimate is capped at 4 000 N/m on a 15 000 N/m part: the schedule's scale 0.75
    # leaves the loop at 3.75 x its design stiffness (unstable); the stability observer
    # hears it ring at the phase crossover and halves the gains before the trip.
    capped = ['adapt.max_stiffness=4000', 'surface.stiffness_positions=[0.02]',
              'surface.stiffness_values=[15000]']
    off = _run('off', part=capped[1:], duration=6.0)
    assert _first_fault(off) is not None
    schedule = _run('schedule', *capped, part=[], duration=6.0)
    assert _first_fault(schedule) is None
    backoffs = [e for e in schedule.adaptation_events if e.kind == 'backoff']
    assert backoffs and 'backed off to x0.5' in backoffs[0].message
    assert schedule.adaptation.backoff < 1.0 or schedule.gain_scale[-1] < 0.3
    monitor = _run('monitor', *capped, part=[], duration=6.0)
    assert any(e.kind == 'observer' for e in monitor.adaptation_events)


def test_scale_changes_are_bumpless_and_slew_limited():
    result = _run('schedule', part=['surface.stiffness_positions=[0.02]',
                                    'surface.stiffness_values=[15000]'], duration=5.0)
    s = result.gain_scale
    steps = np.diff(np.log(s))
    assert steps.min() >= -20.0 * 0.001 - 1e-12 and steps.max() <= 5.0 * 0.001 + 1e-12
    assert s.min() < 0.25
    # the command obeys the rate limit (paper.yaml: 50 m/s^2) while the gains are scaled
    assert np.max(np.abs(np.diff(result.command))) <= 50.0 * 0.001 + 1e-12


# ------------------------------------------------------------------ scale_speed
@pytest.mark.parametrize('stiffness, dither', [(9000.0, 0.02), (15000.0, 0.0), (30000.0, 0.0)])
def test_scale_speed_keeps_the_designed_ramp_error_on_a_harder_part(stiffness, dither):
    # Keeping K_hat s constant keeps the margins, not the error: the PD's ramp error
    # slope v / (kp s) grows with K.  With adapt.scale_speed the tool slows down with the
    # scale and the error is the designed M / Kp again (analysis.speed, the paper's Eq.).
    # 9 000 N/m leaves the loop stable (no ringing to see): the dither measures it.
    from forcectl_ros.analysis.disturbance import ramp_steady_state_error
    from forcectl_ros.analysis.speed import ramp_rate

    part = ['surface.stiffness_positions=[0.02]', f'surface.stiffness_values=[{stiffness:g}]']
    # M / Kp; the ramp rises toward the robot, so f_d - F is negative (forcectl analyze)
    designed = -ramp_steady_state_error(PidGains(0.004211, 0.001111), ramp_rate(0.314, 0.01))
    assert designed == pytest.approx(-0.7457, abs=1e-4)
    fixed = _run('schedule', f'adapt.dither_amplitude={dither:g}', part=part, duration=8.0)
    slowed = _run('schedule', f'adapt.dither_amplitude={dither:g}', 'adapt.scale_speed=true',
                  part=part, duration=8.0)
    for result in (fixed, slowed):
        assert _first_fault(result) is None
        assert result.true_stiffness[-1] == stiffness      # the tool is on the hard part
        assert result.gain_scale[-1] == pytest.approx(3000.0 / stiffness, rel=0.06)
    ratio = stiffness / 3000.0
    last = slice(-1000, None)
    assert np.mean(fixed.error[last]) == pytest.approx(designed * ratio, rel=0.1)
    assert np.mean(slowed.error[last]) == pytest.approx(designed, rel=0.1)
    assert np.all(fixed.tangential_command[last] == 0.01)
    assert slowed.tangential_command[-1] == pytest.approx(0.01 * slowed.gain_scale[-1],
                                                          rel=0.01)


@pytest.mark.parametrize('degree', [1, 3])
def test_the_information_bound_is_the_spread_of_the_efficient_estimate(degree):
    # Second method: for this linear Gaussian model, least squares with the surface
    # polynomial as a nuisance is efficient; its spread over 4000 noise draws is the bound.
    from forcectl_ros.tools.adaptcases import stiffness_information_bound

    rng = np.random.default_rng(5)
    t = np.arange(300) * 1e-3
    ringing = 2e-6 * np.exp(t / 0.08) * np.sin(2.0 * np.pi * 9.0 * t)
    x = ringing + 3e-3 * t                               # a loop ringing up on a ramp
    stiffness, noise = 15000.0, 0.2
    bound = stiffness_information_bound(x, stiffness, noise, degree=degree)
    basis = np.column_stack([x, np.vander(np.linspace(-1.0, 1.0, t.size), degree + 1)])
    surface = 40.0 + 2e3 * t + (5e3 * t ** 3 if degree == 3 else 0.0)
    forces = (stiffness * x + surface)[:, None] + noise * rng.standard_normal((t.size, 4000))
    estimates = np.linalg.lstsq(basis, forces, rcond=None)[0][0]
    assert np.mean(estimates) == pytest.approx(stiffness, rel=0.01)
    assert np.std(estimates) / stiffness == pytest.approx(bound, rel=0.05)
    assert 0.005 < bound < 0.5                           # a bound that says something
    assert stiffness_information_bound(np.zeros(10), stiffness, noise) == math.inf


def test_scale_speed_moves_the_tool_only_in_schedule():
    part = ['surface.stiffness_positions=[0.02]', 'surface.stiffness_values=[15000]']
    monitor = _run('monitor', 'adapt.scale_speed=true', part=part, duration=4.0)
    assert np.max(monitor.tangential_command) == 0.01
    assert monitor.adaptation.speed_factor == 1.0
    assert monitor.stiffness_estimate[-1] == pytest.approx(15000.0, rel=0.1)
    # leaving schedule on a running controller gives the task speed back (rate-limited)
    params = resolve({'adapt.mode': 'schedule', 'adapt.scale_speed': True})
    law = ForceControlLaw(ControlLawSettings.from_params(params))
    supervisor = Supervisor(law, SafetySettings.from_params(params))
    adaptation = attach(supervisor, AdaptSettings.from_params(params))
    adaptation._estimator.value = 12000.0            # as if it had seen a 4x stiffer part
    supervisor.enable(True)
    for k in range(5000):        # the speed follows the scale through two 0.15 s stages
        command = supervisor.on_sample(50.0, k * 0.001, k * 0.001)
    assert command.state == 'contact'
    assert adaptation.speed_factor == pytest.approx(0.25, rel=1e-3)
    assert command.tangential == pytest.approx(0.0025, rel=1e-3)
    # switched off: back to the task speed along the same two stages, not in one step:
    # 1 - (1 + t / tau) exp(-t / tau) of the way after t (critically damped)
    attach(supervisor, AdaptSettings.from_params(params.replace(**{'adapt.scale_speed': False})))
    for k in range(5000, 5010):
        command = supervisor.on_sample(50.0, k * 0.001, k * 0.001)
    assert command.tangential < 0.0025 + 0.0075 * 0.005       # 10 ms: under 0.5 % of the way
    for k in range(5010, 5300):
        command = supervisor.on_sample(50.0, k * 0.001, k * 0.001)
    assert command.tangential == pytest.approx(0.0025 + 0.0075 * (1.0 - 3.0 * math.exp(-2.0)),
                                               rel=0.01)
    # leaving schedule: the task speed (and the configured gains) at once
    attach(supervisor, AdaptSettings.from_params(params.replace(**{'adapt.mode': 'monitor'})))
    for k in range(5300, 5310):
        command = supervisor.on_sample(50.0, k * 0.001, k * 0.001)
    assert command.tangential == 0.01


def test_attach_and_detach_give_the_configured_gains_back():
    params = resolve({'adapt.mode': 'schedule'})
    law = ForceControlLaw(ControlLawSettings.from_params(params))
    supervisor = Supervisor(law, SafetySettings.from_params(params))
    adaptation = attach(supervisor, AdaptSettings.from_params(params))
    assert supervisor.adaptation is adaptation
    adaptation._estimator.value = 12000.0            # as if it had seen a 4x stiffer part
    supervisor.enable(True)
    for k in range(300):
        supervisor.on_sample(50.0, k * 0.001, k * 0.001)
    assert law.gains[0] == pytest.approx(0.004211 * 0.25, rel=1e-9)
    assert attach(supervisor, AdaptSettings.from_params(params.replace(
        **{'adapt.mode': 'monitor'}))) is adaptation
    assert law.gains == (0.004211, 0.001111, 0.0)    # monitor: the configured gains
    assert attach(supervisor, AdaptSettings.from_params(params.replace(
        **{'adapt.mode': 'off'}))) is None
    assert supervisor.adaptation is None and law.gains == (0.004211, 0.001111, 0.0)


# ------------------------------------------------------------------- bad values
@pytest.mark.parametrize('values, key, rule', [
    ({'adapt.min_scale': 2.0}, 'adapt.min_scale', 'must be <= adapt.max_scale'),
    ({'adapt.min_stiffness': 2e6}, 'adapt.min_stiffness', 'must be < adapt.max_stiffness'),
    ({'adapt.max_scale': math.inf}, 'adapt.max_scale', 'finite'),
    ({'adapt.reference_stiffness': math.nan}, 'adapt.reference_stiffness', 'finite'),
    ({'adapt.mode': 'on'}, 'adapt.mode', 'one of off, monitor, schedule'),
    ({'adapt.dither_ripple': 0.02}, 'adapt.dither_ripple', '<= 0.01'),
    ({'adapt.backoff_factor': 1.0}, 'adapt.backoff_factor', '< 1'),
    ({'adapt.forgetting_time': 0.0}, 'adapt.forgetting_time', '> 0'),
])
def test_bad_adapt_values_are_refused_with_one_line_naming_the_key(values, key, rule):
    with pytest.raises(ParameterError, match=rf'^{key}: .*{rule}'):
        resolve(values)


@pytest.mark.parametrize('value', [2, 'maybe', 1.0])
def test_scale_speed_takes_a_boolean_only(value):
    from forcectl_ros.base.errors import ParameterTypeError

    with pytest.raises(ParameterTypeError, match=r'^adapt.scale_speed: must be true or false'):
        resolve({'adapt.scale_speed': value})
    with pytest.raises(ParameterError, match=r'^adapt.scale_speed: must be true or false'):
        AdaptSettings(mode='schedule', scale_speed=value)


@pytest.mark.parametrize('fields, key', [
    (dict(dither_amplitude=0.2), 'adapt.dither_amplitude'),     # > command.max_velocity / 2
    (dict(dither_frequency=300.0), 'adapt.dither_frequency'),   # >= control.rate / 4
    (dict(min_scale=0.5, max_scale=0.4), 'adapt.min_scale'),
    (dict(scale_rate_down=-1.0), 'adapt.scale_rate_down'),
])
def test_adapt_settings_refuse_what_the_schema_cannot_see(fields, key):
    with pytest.raises(ParameterError, match=rf'^{key}: '):
        AdaptSettings(mode='schedule', **fields)
