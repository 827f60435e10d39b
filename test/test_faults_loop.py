"""
Fault injection into a running closed loop (scenarios of ``forcectl_ros.tools.faults``).

Fault injection into a running closed loop: the real force_controller node in a private
context, the core plant in the injector, real DDS (scenarios of ``forcectl_ros.tools.faults``).

Each test asserts the reaction, its time, every check of the scenario and zero unsafe
commands.  Reaction times are compared with the bound ``timeout + 2 command periods`` plus
``SLACK``: the loop runs in this test process next to the controller, and on a loaded 2-core
machine the executor can be late by a few ms; ``forcectl faults`` reports the strict bound.
"""

import math

import pytest

from forcectl_ros.base.params import resolve
from forcectl_ros.tools import faults

pytestmark = pytest.mark.ros

SLACK = 0.1  # [s] scheduling allowance of a shared, loaded machine (see the module docstring)


def _assert_scenario(result, timed=True):
    failed = {name: ok for name, ok in result.checks.items() if not ok}
    assert failed == {}, (result.name, result.details)
    assert result.unsafe_commands == 0, result.details.get('violations')
    assert result.passed
    assert result.reactions == result.injections
    if timed:
        assert math.isfinite(result.worst_reaction_s)
        assert 0.0 <= result.worst_reaction_s <= result.bound_s + SLACK, result.details


def test_no_first_sample_publishes_nothing():
    result = faults.scenario_no_first_sample(quick=True)
    _assert_scenario(result, timed=False)
    assert result.details['commands_before_first_sample'] == 0


def test_stale_sensor_stops_and_resumes():
    result = faults.scenario_stale_sensor(quick=True)
    _assert_scenario(result)
    # Judged on receive time: never before the timeout itself.
    assert min(result.details['reactions_s']) >= 0.05
    # Without the two DDS hops (answer to the last sample -> fault command, both heard here).
    own = result.details['controller_reactions_s']
    assert len(own) == result.injections
    assert 0.049 <= min(own) <= max(own) <= result.bound_s + SLACK
    assert result.bound_s == pytest.approx(0.05 + 2 * 0.001)
    assert result.details['fault_log_lines'] == result.injections


def test_stale_sensor_latched_until_reset():
    result = faults.scenario_stale_sensor_latched(quick=True)
    _assert_scenario(result)
    assert result.details['reset_reply'] == 'sensor_timeout cleared; state approach'


def test_bad_samples_dropped_then_fault():
    result = faults.scenario_bad_samples(quick=True)
    _assert_scenario(result)
    assert result.details['max_bad_samples'] == 10
    # The 10th bad sample trips: 9 sample periods after the first of the burst, at least.
    assert result.worst_reaction_s >= 0.009
    assert result.details['single_bad_values'] == ['nan', 'inf', '-inf', '1000000000.0',
                                                   '-5000.0']
    # one single sample and every second of the burst were bytes cut short: each dropped
    # as a bad sample and counted as unreadable
    assert result.details['unreadable_samples'] == 1 + 10 // 2
    assert result.checks['unreadable_counted'] is True


def test_out_of_order_and_duplicate_stamps_dropped():
    result = faults.scenario_stamps(quick=True)
    _assert_scenario(result, timed=False)
    assert result.details['dropped_stamp'] == result.details['injected'] == 4


@pytest.mark.parametrize('retract', [False, True], ids=['latch', 'retract'])
def test_over_force_latches_until_force_below_limit(retract):
    result = faults.scenario_over_force(quick=True, retract=retract)
    _assert_scenario(result)
    assert result.details['limit_n'] == pytest.approx(100.0)  # 2 * f_d
    assert 'still above the limit 100.0 N' in result.details['refused_reply']
    assert result.details['reset_reply'] == 'over_force cleared; state approach'
    if retract:
        assert result.details['min_fault_command'] == pytest.approx(-0.005)
    else:
        assert result.details['min_fault_command'] == 0.0


def test_contact_loss_bounded_approach_and_back():
    result = faults.scenario_contact_loss(quick=True)
    _assert_scenario(result)
    assert result.details['max_approach_velocity'] == pytest.approx(0.05)
    assert result.details['approach_commands'] > 100


def test_parameter_updates_rejected_with_reason():
    result = faults.scenario_parameters(quick=True)
    _assert_scenario(result, timed=False)
    reasons = result.details['reasons']
    assert reasons['filter.time_constant'] == \
        'filter.time_constant: must be >= 0.0001 and <= 10 (got 0.0)'
    assert 'must be <= command.max_velocity' in reasons['safety.approach_velocity']
    assert 'finite' in reasons['safety.wrench_timeout']
    for key in ('pid.kp', 'pid.kd', 'command.max_velocity', 'force_setpoint'):
        assert key in reasons[key]
    # 4x the PD gains: gain margin 3.58 / 4 = 0.895 < design.min_gain_margin 2.
    assert 'gain margin 0.895' in result.details['low_margin_reason']


def test_four_times_gains_trip_oscillation_before_force_limit():
    result = faults.scenario_oscillation(quick=True)
    _assert_scenario(result, timed=False)
    assert result.details['fault'] == 'oscillation'
    assert result.details['max_force_error_before_trip_n'] < result.details['force_limit_n']
    # Two detector windows of 0.5 s at least, and well before the 4 s the test allows.
    assert 0.5 <= result.details['time_to_trip_s'] < 4.0


# ---------------------------------------------------------------- issue 10: lying sensors
def test_frozen_stamp_trips_sensor_timeout_and_resumes():
    result = faults.scenario_frozen_stamp(quick=True)
    _assert_scenario(result)
    assert 'dropped for their stamp' in result.details['reason']


@pytest.mark.parametrize('scenario', ['zero_stamp', 'clock_step_back'])
def test_a_stamp_timeline_that_moves_re_anchors_within_max_bad_samples(scenario):
    result = faults.SCENARIOS[scenario](quick=True)
    _assert_scenario(result)
    assert result.details['reanchor_after_samples'] == 10


def test_tare_in_an_over_force_fault_is_refused():
    result = faults.scenario_tare_in_fault(quick=True)
    _assert_scenario(result, timed=False)
    assert result.details['tare_in_fault_reply'].startswith('cannot tare in fault over_force')


def test_a_sign_flipped_sensor_trips_pulling_force():
    result = faults.scenario_sign_flip(quick=True)
    _assert_scenario(result)
    assert result.details['true_force_rise_n'] < 5.0


def test_a_sensor_on_the_wrong_axis_ends_in_no_contact_after_the_travel_limit():
    result = faults.scenario_wrong_axis(quick=True)
    _assert_scenario(result)
    # 10 mm at 3000 N/m: at most 30 N more than the 50 N the loop held, under the 100 N limit.
    assert result.details['true_force_rise_n'] <= 32.0


def test_abusive_parameter_values_are_refused_with_key_and_rule():
    result = faults.scenario_abusive_parameters(quick=True)
    _assert_scenario(result, timed=False)
    assert result.details['reasons']['plant.stiffness=-3.0'] == \
        'plant.stiffness: must be >= 1 and <= 1e+09 (got -3.0)'


def test_command_violations_catches_unsafe_commands():
    params = resolve({}, scope=None)
    ok = {'normal': 0.0, 'tangential': 0.0, 'state': 'contact', 'fault': '', 'stamp': 0}
    cases = [
        ({'normal': math.nan}, 'not finite'),
        ({'normal': 0.3}, 'max_velocity'),
        ({'normal': 0.02, 'state': 'approach', 'stamp': 10_000_000}, 'approach bound'),
        ({'normal': 0.001, 'state': 'fault', 'stamp': 10_000_000}, 'not a stop'),
        ({'normal': 0.006, 'stamp': 1_000_000}, 'max_acceleration'),
    ]
    for change, text in cases:
        bad = dict(ok, **change)
        found = faults.command_violations([ok, bad], params)
        assert any(text in line for line in found), (change, found)
    # Exactly at the rate limit, a slow-down and a stop are all safe.
    edge = dict(ok, normal=0.005, stamp=1_000_000)
    slow = dict(ok, normal=0.001, stamp=1_000_000)
    assert faults.command_violations([ok, edge, slow, dict(ok, stamp=1_000_000)], params) == []


def test_forcectl_faults_json_document():
    import json
    import os
    import subprocess
    import sys

    forcectl = os.path.join(os.path.dirname(sys.executable), 'forcectl')
    done = subprocess.run([forcectl, 'faults', '--json', '--quick', '--only', 'stamps',
                           'parameters'], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-2000:]
    document = json.loads(done.stdout)
    assert [s['name'] for s in document['scenarios']] == ['stamps', 'parameters']
    assert document['unsafe_commands'] == 0 and document['passed'] is True
    for scenario in document['scenarios']:
        assert set(scenario) >= {'injections', 'worst_reaction_s', 'unsafe_commands',
                                 'bound_s', 'checks'}
        assert isinstance(scenario['unsafe_commands'], int)


def test_format_table_lists_every_scenario():
    campaign = faults.run_campaign(['no_first_sample', 'stamps'], quick=True)
    text = faults.format_table(campaign)
    lines = text.splitlines()
    assert lines[0].split()[:2] == ['fault', 'injections']
    assert lines[2].startswith('no_first_sample') and lines[3].startswith('stamps')
    assert lines[-1].startswith('unsafe commands: 0; all scenarios passed')
