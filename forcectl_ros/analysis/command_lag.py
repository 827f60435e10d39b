"""
How many samples later a command takes effect in real time than in the sampled loop.

In the sampled loop (lockstep, the offline simulator) the command that answers sample ``k``
moves the robot in the step that makes sample ``k + 1``.  Over DDS in real time the command
can reach the robot later (transport, a process the scheduler held, a plant tick that took
several steps at once), so the loop the controller sees has a longer delay than
``plant.delay``.  :func:`command_lag` measures it from two records that name the same
commands: the controller's (the stamp of the sample each command answers, and the command)
and the plant's (the stamp of each sample, and the command the step that made it applied;
``sim_plant``'s ``~/truth``).  A command is recognised by its value, exactly (the float64
goes through DDS unchanged); values that the controller sent more than once in the window
(a held zero, a clipped command) are left out.
"""

from dataclasses import dataclass

import numpy as np

__all__ = ['CommandLag', 'command_lag']


@dataclass(frozen=True)
class CommandLag:
    """
    The lag of the applied commands over a window (:func:`command_lag`).

    Attributes
    ----------
    mean : float
        Mean lag [samples]: 0 in the sampled loop; ``mean * period`` [s] adds to ``plant.delay``
        in the loop the controller sees (``nan`` when nothing matched).
    p90, largest : float
        90th percentile and largest lag [samples].
    matched : int
        Plant steps whose command was recognised.
    steps : int
        Plant steps in the window.
    period : float
        Sample period [s].
    """

    mean: float
    p90: float
    largest: float
    matched: int
    steps: int
    period: float

    @property
    def mean_seconds(self):
        """Mean lag [s]."""
        return self.mean * self.period

    def as_dict(self):
        """JSON-ready dict (``mean_ms`` added)."""
        return {'mean_samples': self.mean, 'mean_ms': 1e3 * self.mean_seconds,
                'p90_samples': self.p90, 'largest_samples': self.largest,
                'matched': self.matched, 'steps': self.steps, 'period': self.period}


def command_lag(plant_stamps, plant_commands, controller_stamps, controller_commands, period,
                start=-np.inf, end=np.inf):
    """
    Measure how many samples later than in the sampled loop each command took effect.

    Parameters
    ----------
    plant_stamps : array_like
        Stamp of each plant sample [s] (``sim_plant ~/truth`` ``stamp``).
    plant_commands : array_like
        The command the step that made that sample applied [m/s] (``command_normal``).
    controller_stamps : array_like
        Stamp of the sample each command answers [s] (``force_controller ~/state``).
    controller_commands : array_like
        The command [m/s] (``~/state`` ``vector.z``).
    period : float
        Sample period [s] (``1 / sensor.rate``), > 0.
    start, end : float, optional
        Window of plant stamps [s]; the commands of the samples up to 1 s before ``start``
        are looked up too.

    Returns
    -------
    CommandLag
        Lag ``round((plant stamp - answered stamp) / period) - 1`` per recognised step.
    """
    if not period > 0:
        raise ValueError(f'period must be > 0 s, got {period!r}')
    plant_stamps = np.asarray(plant_stamps, dtype=float)
    plant_commands = np.asarray(plant_commands, dtype=float)
    controller_stamps = np.asarray(controller_stamps, dtype=float)
    controller_commands = np.asarray(controller_commands, dtype=float)
    in_window = (plant_stamps >= start) & (plant_stamps <= end)
    steps = int(in_window.sum())
    near = (controller_stamps >= start - 1.0) & (controller_stamps <= end)
    values, first, counts = np.unique(controller_commands[near], return_index=True,
                                      return_counts=True)
    unique = (counts == 1) & (values != 0.0)
    values, answered = values[unique], controller_stamps[near][first[unique]]
    commands = plant_commands[in_window]
    position = np.clip(np.searchsorted(values, commands), 0, max(len(values) - 1, 0))
    found = (np.zeros(len(commands), dtype=bool) if len(values) == 0
             else values[position] == commands)
    lags = np.rint((plant_stamps[in_window][found] - answered[position[found]])
                   / period) - 1.0
    lags = lags[lags >= 0.0]   # a value the controller also sent outside the window
    if len(lags) == 0:
        return CommandLag(float('nan'), float('nan'), float('nan'), 0, steps, float(period))
    return CommandLag(float(lags.mean()), float(np.percentile(lags, 90)), float(lags.max()),
                      int(len(lags)), steps, float(period))
