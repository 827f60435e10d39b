"""
The command lag (analysis.command_lag): how late each command took effect.

From the plant's record against the controller's, in samples later than in the sampled loop.

The reference is built independently: a plant stepped by hand with a known schedule of which
command each step used.
"""

import math

import numpy as np
import pytest

from forcectl_ros.analysis.command_lag import command_lag

PERIOD = 1e-3
EPOCH = 1_766_000_000.0   # a ROS time of today [s]: stamps as large as the nodes'


def _records(answered_by_step, commands):
    """
    Plant and controller records of a known schedule.

    Plant step j (1..n) applied the command that answered sample ``answered_by_step[j - 1]``;
    the controller answered every sample k with ``commands[k]``.
    """
    steps = np.arange(1, len(answered_by_step) + 1)
    plant_stamps = EPOCH + steps * PERIOD
    plant_commands = commands[np.asarray(answered_by_step)]
    controller_stamps = EPOCH + np.arange(len(commands)) * PERIOD
    return plant_stamps, plant_commands, controller_stamps, commands


def _distinct(n, seed=0):
    return np.random.default_rng(seed).normal(0.0, 0.01, n)


@pytest.mark.parametrize('lags, mean, p90, largest', [
    ([0] * 100, 0.0, 0.0, 0.0),                        # the sampled loop
    ([1] * 100, 1.0, 1.0, 1.0),                        # one sample late, always
    ([0] * 90 + [3] * 10, 0.3, 0.3, 3.0),              # a late tenth
    ([0, 1, 2, 3, 4] * 20, 2.0, 4.0, 4.0),             # a tick taking 5 steps at once
])
def test_the_lag_of_a_known_schedule(lags, mean, p90, largest):
    n = len(lags)
    commands = _distinct(n + 10)
    # step j (1-based) should use the answer to sample j - 1; it used one `lag` samples older
    answered = [j - 1 - lag + 5 for j, lag in enumerate(lags, start=1)]
    plant_stamps, plant_commands, stamps, values = _records(answered, commands)
    lag = command_lag(plant_stamps + 5 * PERIOD, plant_commands, stamps, values, PERIOD)
    assert (lag.mean, lag.largest, lag.matched, lag.steps) == (
        pytest.approx(mean), largest, n, n)
    assert lag.p90 == pytest.approx(np.percentile(lags, 90) if p90 else 0.0)
    assert lag.mean_seconds == pytest.approx(mean * PERIOD)


def test_repeated_and_zero_commands_are_not_recognised():
    commands = _distinct(60)
    commands[10:20] = 0.0          # held still
    commands[30:40] = 0.25         # clipped at the limit
    answered = list(range(60))     # no lag
    plant_stamps, plant_commands, stamps, values = _records(answered, commands)
    lag = command_lag(plant_stamps, plant_commands, stamps, values, PERIOD)
    assert (lag.mean, lag.matched, lag.steps) == (0.0, 40, 60)


def test_the_window_selects_plant_steps():
    commands = _distinct(200)
    answered = [j - 1 if j < 100 else j - 3 for j in range(1, 201)]
    plant_stamps, plant_commands, stamps, values = _records(answered, commands)
    early = command_lag(plant_stamps, plant_commands, stamps, values, PERIOD,
                        end=EPOCH + 0.0995)
    late = command_lag(plant_stamps, plant_commands, stamps, values, PERIOD,
                       start=EPOCH + 0.1005)
    assert (early.mean, early.steps, late.mean, late.steps) == (0.0, 99, 2.0, 100)


def test_nothing_recognised_is_nan_not_zero():
    lag = command_lag([EPOCH], [0.1], [EPOCH], [0.2], PERIOD)
    assert math.isnan(lag.mean) and lag.matched == 0 and lag.steps == 1
    assert lag.as_dict()['matched'] == 0


@pytest.mark.parametrize('period', [0.0, -1e-3, math.nan])
def test_a_bad_period_is_refused(period):
    with pytest.raises(ValueError, match='period must be > 0 s'):
        command_lag([EPOCH], [0.1], [EPOCH], [0.1], period)
