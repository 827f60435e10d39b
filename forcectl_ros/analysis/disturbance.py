"""
Force error caused by an uneven surface (ramp and sinusoidal disturbances).

The surface position ``x_e`` (the paper's disturbance ``x_d``) reaches the
error of the true contact force through ``E/X_d = K/(1 + L)``.

- Ramp ``x_d = M t``: the steady-state error is ``M/Kp`` without integral action
  (P, PD; the paper's Sec. 3.1) and 0 with it; the transient peak right after the
  ramp starts is computed by simulating the exact-delay loop once per unit rate
  (the response is linear in ``M``).
- Sinusoid ``x_d = A sin(w t)``: the exact error amplitude ``|K/(1 + L(j w))| A``
  beside the paper's Eq. (6) approximation ``A/(|Gc(j w)| |G(j w)|)``.

The grid helpers give the paper's design curves (Figs. 5, 13, 16, 18) in one
vectorised evaluation.
"""

import functools
import math

import numpy as np

from ..base.errors import ParameterError
from .model import controller_response, loop_response, robot_response
from .stepmetrics import loop_simulation

__all__ = [
    'ramp_steady_state_error',
    'ramp_peak_error',
    'ramp_error_trace',
    'sine_force_error_amplitude',
    'sine_force_error_amplitude_paper',
    'ramp_error_grid',
    'sine_error_grid_amplitude',
    'sine_error_grid_frequency',
]


def _finite(key, value, *, positive=False, nonnegative=False):
    array = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(array)):
        raise ParameterError(key, f'must be finite (got {value!r})')
    if positive and not np.all(array > 0.0):
        raise ParameterError(key, f'must be > 0 (got {value!r})')
    if nonnegative and not np.all(array >= 0.0):
        raise ParameterError(key, f'must be >= 0 (got {value!r})')
    return array


def ramp_steady_state_error(gains, rate):
    """
    Return the steady-state force error under a ramp ``x_d = M t`` [N].

    Parameters
    ----------
    gains : PidGains
    rate : float or array_like
        Ramp rate ``M`` [m/s] (``slope * v_y``).

    Returns
    -------
    float or ndarray
        ``M/Kp`` for P and PD, 0 with an integral term (``Ki > 0``), ``inf`` for
        ``M != 0`` if ``Kp = Ki = 0``.
    """
    rate = _finite('rate', rate)
    if gains.ki > 0.0:
        result = np.zeros_like(rate)
    elif gains.kp > 0.0:
        result = np.abs(rate) / gains.kp
    else:
        result = np.where(rate == 0.0, 0.0, math.inf)
    return float(result) if result.ndim == 0 else result


def _settle_duration(plant, gains):
    """Return a run length long enough to see the transient of a ramp onset [s]."""
    from .margins import stability_margins

    margins = stability_margins(plant, gains)
    if not margins.stable:
        return None
    w_c = margins.gain_crossover_frequency
    base = 20.0 / w_c if math.isfinite(w_c) and w_c > 0.0 else 2.0
    if gains.ki > 0.0 and gains.kp > 0.0:
        base = max(base, 10.0 * gains.kp / gains.ki)
    return min(max(base, 1.0), 60.0)


@functools.lru_cache(maxsize=256)
def _unit_ramp(plant, gains, step):
    """Return ``(t, e)``: true-force error for ``x_d = t`` (1 m/s), run until the peak is seen."""
    duration = _settle_duration(plant, gains)
    if duration is None:
        return None
    for _ in range(4):
        trace = loop_simulation(plant, gains, duration, disturbance=lambda t: t, step=step)
        error = trace.true_error
        index = int(np.argmax(np.abs(error)))
        if index < 0.8 * error.size:
            break
        duration *= 2.0
    return trace.t, error


def ramp_error_trace(plant, gains, rate, *, step=1e-4):
    """
    Return ``(t, e)``: the true-force error after a ramp of rate ``M`` starts at ``t = 0``.

    Parameters
    ----------
    rate : float
        ``M`` [m/s].
    step : float
        Fine integration step [s].

    Raises
    ------
    ParameterError
        If the closed loop is unstable (the error diverges).
    """
    rate = float(_finite('rate', rate))
    run = _unit_ramp(plant, gains, float(step))
    if run is None:
        raise ParameterError('pid.kp', 'the closed loop is unstable: the ramp error diverges')
    t, error = run
    return t.copy(), rate * error


def ramp_peak_error(plant, gains, rate, *, step=1e-4):
    """
    Return the peak of ``|f_d - f|`` of the true contact force after a ramp onset [N].

    The linear loop is simulated once for ``M = 1`` m/s (exact delay, fine step) and
    cached; the peak scales with ``|M|``.  Without integral action the error tends to
    ``M/Kp``, so the peak is at least that (the supremum over all time).

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    rate : float or array_like
        Ramp rate ``M`` [m/s].
    step : float
        Fine integration step [s].

    Returns
    -------
    float or ndarray
        [N]; ``inf`` (for ``M != 0``) if the closed loop is unstable.
    """
    rate = _finite('rate', rate)
    run = _unit_ramp(plant, gains, float(step))
    if run is None:
        unit = math.inf
    else:
        unit = float(np.max(np.abs(run[1])))
        if gains.ki == 0.0:
            unit = max(unit, 1.0 / gains.kp) if gains.kp > 0.0 else math.inf
    result = np.where(rate == 0.0, 0.0, np.abs(rate) * unit)
    return float(result) if result.ndim == 0 else result


def sine_force_error_amplitude(plant, gains, omega, amplitude):
    """
    Return the exact true-force error amplitude ``|K/(1 + L(j w))| A`` [N].

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    omega : float or array_like
        Disturbance frequency ``w`` [rad/s], > 0 (``2 pi v_y / lambda``).
    amplitude : float or array_like
        Surface amplitude ``A`` [m] (broadcast with ``omega``).

    Returns
    -------
    float or ndarray
        Steady-state amplitude of ``f_d - f`` [N].
    """
    omega = _finite('omega', omega, positive=True)
    amplitude = _finite('surface.amplitude', amplitude, nonnegative=True)
    result = plant.stiffness / np.abs(1.0 + loop_response(plant, gains, omega)) * amplitude
    return float(result) if np.ndim(result) == 0 else result


def sine_force_error_amplitude_paper(plant, gains, omega, amplitude):
    """
    Return the paper's Eq. (6) approximation ``A/(|Gc(j w)| |G(j w)|)`` [N].

    Valid where ``|L| >> 1`` (low frequency); it ignores ``K``, the filter and the delay.
    """
    omega = _finite('omega', omega, positive=True)
    amplitude = _finite('surface.amplitude', amplitude, nonnegative=True)
    result = amplitude / (np.abs(controller_response(gains, omega))
                          * np.abs(robot_response(plant, omega)))
    return float(result) if np.ndim(result) == 0 else result


def ramp_error_grid(kp, rate):
    """
    Return ``e_ss = M/Kp`` over a grid (Figs. 5, 13, 20): shape ``(len(kp), len(rate))`` [N].

    Parameters
    ----------
    kp : array_like
        Proportional gains [(m/s)/N], > 0.
    rate : array_like
        Ramp rates ``M`` [m/s].
    """
    kp = _finite('pid.kp', kp, positive=True).reshape(-1)
    rate = _finite('rate', rate).reshape(-1)
    return np.abs(rate)[None, :] / kp[:, None]


def sine_error_grid_amplitude(plant, gains, gain_factors, amplitudes, omega, *, paper=False):
    """
    Return the error amplitude over ``(K_GM, A)`` at one frequency (Fig. 16) [N].

    Parameters
    ----------
    gain_factors : array_like
        Control magnitudes ``K_GM`` (multiply all gains), > 0.
    amplitudes : array_like
        Surface amplitudes ``A`` [m].
    omega : float
        Frequency [rad/s].
    paper : bool
        Use Eq. (6) instead of the exact ``|K/(1 + K_GM L)|``.

    Returns
    -------
    ndarray
        Shape ``(len(gain_factors), len(amplitudes))``.
    """
    factors = _finite('K_GM', gain_factors, positive=True).reshape(-1)
    amplitudes = _finite('surface.amplitude', amplitudes, nonnegative=True).reshape(-1)
    per_metre = _per_metre(plant, gains, factors, np.array([float(omega)]), paper)[:, 0]
    return per_metre[:, None] * amplitudes[None, :]


def sine_error_grid_frequency(plant, gains, gain_factors, omegas, amplitude, *, paper=False):
    """
    Return the error amplitude over ``(K_GM, w)`` at one amplitude (Figs. 18, 21) [N].

    Returns
    -------
    ndarray
        Shape ``(len(gain_factors), len(omegas))``.
    """
    factors = _finite('K_GM', gain_factors, positive=True).reshape(-1)
    omegas = _finite('omega', omegas, positive=True).reshape(-1)
    amplitude = float(_finite('surface.amplitude', amplitude, nonnegative=True))
    return _per_metre(plant, gains, factors, omegas, paper) * amplitude


def _per_metre(plant, gains, factors, omegas, paper):
    if paper:
        base = 1.0 / (np.abs(controller_response(gains, omegas))
                      * np.abs(robot_response(plant, omegas)))
        return base[None, :] / factors[:, None]
    loop = loop_response(plant, gains, omegas)
    return plant.stiffness / np.abs(1.0 + factors[:, None] * loop[None, :])
