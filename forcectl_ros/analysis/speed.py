"""
Task speed along the surface and its maximum for a tolerated force error.

The tangential speed ``v_y`` sets the disturbance (the paper's Sec. 3.1 and 3.4):
a ramp surface of slope ``dx_e/dy`` gives the rate ``M = slope v_y``; a sinusoid
of wavelength ``lambda`` gives ``w = 2 pi v_y / lambda``.  The maxima are
computed continuously, not read off sampled design curves:

- ramp, paper: ``e_ss = M/Kp <= e_max`` gives ``M_max = e_max Kp``;
- ramp, transient: the peak true-force error after the ramp starts (for a PID
  ``e_ss = 0``, so the peak is what limits the speed) is linear in ``M``;
- sinusoid: the lowest ``w`` at which the exact error amplitude
  ``|K/(1 + L(j w))| A`` reaches ``e_max`` (scan plus brentq).
"""

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from ..base.errors import checked_number
from .disturbance import (
    ramp_peak_error,
    ramp_steady_state_error,
    sine_force_error_amplitude,
    sine_force_error_amplitude_paper,
)

__all__ = [
    'RampTask',
    'SineTask',
    'TaskSpeed',
    'ramp_rate',
    'sine_frequency',
    'ramp_rate_max',
    'ramp_v_max',
    'ramp_v_max_peak',
    'sine_omega_max',
    'sine_v_max',
    'analyze_task',
]


@dataclass(frozen=True)
class RampTask:
    """
    Ramp surface at the task speed.

    Attributes
    ----------
    slope : float
        ``dx_e/dy`` of the surface [m/m].
    rate : float
        ``M = slope v_y`` [m/s].
    steady_state_error : float
        ``M/Kp`` (0 with integral action) [N].
    peak_error : float
        Peak true-force error after the ramp starts [N].
    v_max_steady_state : float
        Largest ``v_y`` keeping ``e_ss <= e_max`` (the paper's method) [m/s].
    v_max_peak : float
        Largest ``v_y`` keeping the peak error ``<= e_max`` [m/s].
    v_max : float
        ``min(v_max_steady_state, v_max_peak)``: what limits the task [m/s].
    """

    slope: float
    rate: float
    steady_state_error: float
    peak_error: float
    v_max_steady_state: float
    v_max_peak: float
    v_max: float


@dataclass(frozen=True)
class SineTask:
    """
    Sinusoidal surface at the task speed.

    Attributes
    ----------
    amplitude : float
        ``A`` [m].
    wavelength : float
        ``lambda`` [m].
    omega : float
        ``w = 2 pi v_y / lambda`` [rad/s].
    force_error_amplitude : float
        Exact ``|K/(1 + L(j w))| A`` [N].
    force_error_amplitude_paper : float
        The paper's Eq. (6) ``A/(|Gc| |G|)`` [N].
    omega_max : float
        Lowest frequency at which the exact error amplitude reaches ``e_max`` [rad/s];
        ``inf`` if never.
    v_max : float
        ``lambda omega_max / (2 pi)`` [m/s].
    """

    amplitude: float
    wavelength: float
    omega: float
    force_error_amplitude: float
    force_error_amplitude_paper: float
    omega_max: float
    v_max: float


@dataclass(frozen=True)
class TaskSpeed:
    """
    Force error at the task speed and the maximum speed, for both surface models.

    Attributes
    ----------
    tangential_velocity : float
        ``v_y`` [m/s].
    max_force_error : float
        ``e_max`` [N].
    ramp : RampTask
    sine : SineTask
    """

    tangential_velocity: float
    max_force_error: float
    ramp: RampTask
    sine: SineTask


def ramp_rate(slope, tangential_velocity):
    """Return the ramp rate ``M = slope v_y`` [m/s]."""
    return checked_number('surface.slope', slope) * checked_number('task.tangential_velocity',
                                                     tangential_velocity)


def sine_frequency(tangential_velocity, wavelength):
    """Return ``w = 2 pi v_y / lambda`` [rad/s]."""
    return (2.0 * math.pi * checked_number('task.tangential_velocity', tangential_velocity)
            / checked_number('surface.wavelength', wavelength, positive=True))


def ramp_rate_max(gains, e_max):
    """
    Return the largest ramp rate with ``e_ss <= e_max``: ``M_max = e_max Kp`` [m/s].

    ``inf`` with integral action (``e_ss = 0``); 0 if ``Kp = Ki = 0``.
    """
    e_max = checked_number('task.max_force_error', e_max, positive=True)
    if gains.ki > 0.0:
        return math.inf
    return e_max * gains.kp


def ramp_v_max(gains, slope, e_max):
    """
    Return the largest ``v_y`` keeping ``e_ss = slope v_y / Kp <= e_max`` [m/s].

    ``inf`` with integral action or on a flat surface (``slope = 0``).
    """
    slope = abs(checked_number('surface.slope', slope))
    rate_max = ramp_rate_max(gains, e_max)
    if slope == 0.0 or rate_max == math.inf:
        return math.inf
    return rate_max / slope


def ramp_v_max_peak(plant, gains, slope, e_max):
    """
    Return the largest ``v_y`` keeping the peak true-force error after a ramp onset <= e_max.

    Returns
    -------
    float
        [m/s]; ``inf`` on a flat surface, 0 if the loop is unstable.
    """
    slope = abs(checked_number('surface.slope', slope))
    e_max = checked_number('task.max_force_error', e_max, positive=True)
    if slope == 0.0:
        return math.inf
    unit = ramp_peak_error(plant, gains, 1.0)
    if unit == math.inf:
        return 0.0
    return e_max / (unit * slope)


def sine_omega_max(plant, gains, amplitude, e_max, *, omega_min=1e-3, omega_max=None):
    """
    Return the lowest frequency at which ``|K/(1 + L(j w))| A`` reaches ``e_max`` [rad/s].

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    amplitude : float
        Surface amplitude ``A`` [m].
    e_max : float
        Tolerated force error [N].
    omega_min, omega_max : float
        Scan range [rad/s]; the default upper end is ``400/T`` (or 1e5).

    Returns
    -------
    float
        ``inf`` if the error stays below ``e_max`` over the range, ``omega_min`` if it
        is already above there.
    """
    from .margins import frequency_grid

    amplitude = checked_number('surface.amplitude', amplitude)
    e_max = checked_number('task.max_force_error', e_max, positive=True)
    if amplitude == 0.0:
        return math.inf
    grid = frequency_grid(plant)
    upper = grid[-1] if omega_max is None else float(omega_max)
    grid = np.union1d(grid[(grid > omega_min) & (grid < upper)], [omega_min, upper])
    excess = sine_force_error_amplitude(plant, gains, grid, abs(amplitude)) - e_max
    above = np.nonzero(excess >= 0.0)[0]
    if above.size == 0:
        return math.inf
    i = above[0]
    if i == 0:
        return float(grid[0])
    return brentq(lambda w: sine_force_error_amplitude(plant, gains, w, abs(amplitude)) - e_max,
                  grid[i - 1], grid[i], xtol=1e-12, rtol=1e-12)


def sine_v_max(plant, gains, amplitude, e_max, wavelength):
    """Return ``lambda omega_max / (2 pi)`` [m/s] (see :func:`sine_omega_max`)."""
    wavelength = checked_number('surface.wavelength', wavelength, positive=True)
    return wavelength * sine_omega_max(plant, gains, amplitude, e_max) / (2.0 * math.pi)


def analyze_task(plant, gains, params):
    """
    Return the force errors at the task speed and the maximum speeds.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    params : Mapping
        Resolved parameters; reads ``task.tangential_velocity``, ``task.max_force_error``,
        ``surface.slope``, ``surface.amplitude``, ``surface.wavelength``.

    Returns
    -------
    TaskSpeed
    """
    v_y = params['task.tangential_velocity']
    e_max = params['task.max_force_error']
    slope = params['surface.slope']
    amplitude = params['surface.amplitude']
    wavelength = params['surface.wavelength']
    rate = ramp_rate(slope, v_y)
    v_ss = ramp_v_max(gains, slope, e_max)
    v_peak = ramp_v_max_peak(plant, gains, slope, e_max)
    ramp = RampTask(slope=float(slope), rate=rate,
                    steady_state_error=ramp_steady_state_error(gains, rate),
                    peak_error=ramp_peak_error(plant, gains, rate),
                    v_max_steady_state=v_ss, v_max_peak=v_peak, v_max=min(v_ss, v_peak))
    omega = sine_frequency(v_y, wavelength)
    if omega > 0.0:
        error = sine_force_error_amplitude(plant, gains, omega, amplitude)
        error_paper = sine_force_error_amplitude_paper(plant, gains, omega, amplitude)
    else:
        error = error_paper = 0.0
    omega_max = sine_omega_max(plant, gains, amplitude, e_max)
    sine = SineTask(amplitude=float(amplitude), wavelength=float(wavelength), omega=omega,
                    force_error_amplitude=error, force_error_amplitude_paper=error_paper,
                    omega_max=omega_max,
                    v_max=float(wavelength) * omega_max / (2.0 * math.pi))
    return TaskSpeed(tangential_velocity=float(v_y), max_force_error=float(e_max),
                     ramp=ramp, sine=sine)
