"""
Process death of the plant or the controller in a running loop.

Process death: the venv's ``sim_plant`` and ``force_controller`` console scripts are killed
in a running loop (scenarios of ``forcectl_ros.tools.faults``; real DDS, no mocks).
"""

import pytest

from forcectl_ros.tools import faults

pytestmark = [pytest.mark.ros, pytest.mark.slow]

SLACK = 0.1  # [s] scheduling allowance, as in test_faults_loop


def test_plant_death_gives_sensor_timeout():
    result = faults.scenario_plant_death(quick=True)
    assert result.checks == {'loop_ran': True, 'sensor_timeout': True,
                             'every_injection_answered': True}, result.details
    assert result.unsafe_commands == 0
    assert 0.05 <= result.worst_reaction_s <= result.bound_s + SLACK


def test_controller_death_leaves_plant_holding_still():
    result = faults.scenario_controller_death(quick=True)
    assert result.checks == {'loop_ran': True, 'holding_still_reported': True,
                             'position_still': True, 'every_injection_answered': True}, \
        result.details
    # The controller was commanding a motion when it died.
    assert abs(result.details['command_at_kill']) > 1e-3
    assert result.details['x_span_after_hold_m'] < 1e-5
    # command.timeout 0.1 s + 2 periods + one diagnostics period of the plant.
    assert result.bound_s == pytest.approx(0.1 + 0.002 + 0.01)
    # Never before command.timeout (the recorder may hear the last command up to a few ms
    # after the plant did).
    assert 0.095 <= result.worst_reaction_s <= result.bound_s + SLACK, result.details
