"""
Time responses of the continuous loop (exact delay) and step-response metrics.

:func:`loop_simulation` integrates the linear loop of the paper with a fine
fixed step ``h`` (default 1e-4 s, adjusted so that the delay ``T`` is a whole
number of steps): the delay-free part ``[Gc G, G_LP]`` is discretised exactly
(zero-order hold on the error, the derivative ideal because ``Gc G`` is proper)
and the delay is a buffer of ``T/h`` samples.  The only approximation is the
hold on the error over one fine step (an extra lag of ``h/2`` = 50 us beside
``T`` = 8 ms).  This is the reference the tuner and Table 1 use; the plant
simulator of :mod:`forcectl_ros.runtime.simulation` is the sampled, nonlinear twin.
"""

import math
from dataclasses import dataclass

import numpy as np

from ..base.errors import ParameterError

__all__ = [
    'StepMetrics',
    'LoopTrace',
    'SIGNALS',
    'step_metrics',
    'loop_simulation',
    'fine_step',
    'MIN_RESOLVED_DELAY',
    'closed_loop_step',
    'step_response_metrics',
]

SIGNALS = ('measured', 'true', 'sensor')
"""Signals of :func:`closed_loop_step`: ``'measured'`` is the force the controller sees
(after the filter and the delay, ``G_LP e^(-Ts) f``: Table 1), ``'true'`` the contact force
``f = K (x - x_e)``, ``'sensor'`` the delayed, unfiltered sensor force."""


@dataclass(frozen=True)
class StepMetrics:
    """
    Overshoot and settling of a step response.

    Attributes
    ----------
    overshoot_percent : float
        ``100 (max y - final)/|final|`` [%], 0 if ``y`` never exceeds ``final``.
    settling_time : float
        Last time ``|y - final| > band |final|`` (interpolated to the band crossing) [s];
        0 if always inside, ``inf`` if still outside at the end.
    peak : float
        Largest value of ``y`` [unit of y].
    peak_time : float
        Time of the peak [s].
    final_value : float
        The value the metrics refer to [unit of y].
    band : float
        Settling band as a fraction of ``|final|`` [-] (0.02 = 2 %).
    """

    overshoot_percent: float
    settling_time: float
    peak: float
    peak_time: float
    final_value: float
    band: float = 0.02


@dataclass(frozen=True)
class LoopTrace:
    """
    Samples of one run of the linear loop.

    Attributes
    ----------
    t : ndarray
        Time [s].
    setpoint : ndarray
        Desired force ``f_d`` [N].
    disturbance : ndarray
        Surface position ``x_e`` (the paper's ``x_d``) [m].
    true_force : ndarray
        Contact force ``K (x - x_e)`` [N].
    sensor_force : ndarray
        True force delayed by ``T`` [N].
    measured_force : ndarray
        Sensor force after the filter ``G_LP``: what the PID acts on [N].
    """

    t: np.ndarray
    setpoint: np.ndarray
    disturbance: np.ndarray
    true_force: np.ndarray
    sensor_force: np.ndarray
    measured_force: np.ndarray

    @property
    def true_error(self):
        """``f_d - f`` of the true contact force [N]."""
        return self.setpoint - self.true_force

    @property
    def measured_error(self):
        """``f_d - f_measured``: the error the controller acts on [N]."""
        return self.setpoint - self.measured_force


def step_metrics(t, y, final=None, *, band=0.02):
    """
    Return overshoot and settling time of a step response (pure function).

    Parameters
    ----------
    t : array_like
        Time from the step [s], increasing.
    y : array_like
        Response samples.
    final : float, optional
        Reference of the metrics (the set-point); default the last sample.
    band : float
        Settling band as a fraction of ``|final|`` (default 0.02: 2 %).

    Returns
    -------
    StepMetrics
        Settling is the last time ``|y - final| > band |final|``, linearly interpolated
        to where the response enters the band for good.

    Raises
    ------
    ParameterError
        For empty or mismatched arrays, a zero final value or a bad band.

    Examples
    --------
    >>> m = step_metrics([0.0, 1.0, 2.0, 3.0], [0.0, 1.2, 0.99, 1.0], final=1.0)
    >>> round(m.overshoot_percent, 6), round(m.settling_time, 6)
    (20.0, 1.947368)
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.ndim != 1 or t.shape != y.shape or t.size < 2:
        raise ParameterError('y', f'must be 1-D and match t with >= 2 samples (got {y.shape} '
                             f'and {t.shape})')
    if not (math.isfinite(band) and 0.0 < band < 1.0):
        raise ParameterError('band', f'must be in (0, 1) (got {band!r})')
    final = float(y[-1]) if final is None else float(final)
    if not (math.isfinite(final) and final != 0.0):
        raise ParameterError('final', f'must be finite and non-zero (got {final!r})')
    scale = abs(final)
    index = int(np.argmax(y))
    overshoot = max(0.0, 100.0 * (y[index] - final) / scale)
    outside = np.nonzero(~(np.abs(y - final) <= band * scale))[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == y.size - 1:
        settling = math.inf
    else:
        i = outside[-1]
        # interpolate where |y - final| reaches the band between samples i and i + 1
        d0, d1 = abs(y[i] - final), abs(y[i + 1] - final)
        limit = band * scale
        fraction = (d0 - limit) / (d0 - d1) if d0 != d1 else 0.0
        settling = float(t[i] + min(max(fraction, 0.0), 1.0) * (t[i + 1] - t[i]))
    return StepMetrics(overshoot_percent=float(overshoot), settling_time=settling,
                       peak=float(y[index]), peak_time=float(t[index]), final_value=final,
                       band=band)


MAX_FINE_STEPS = 5_000_000
"""Most fine steps of one :func:`loop_simulation` (a few arrays of that length)."""


MIN_RESOLVED_DELAY = 0.01
"""A delay below this fraction of the target fine step is simulated as none (see
:func:`fine_step`)."""


def fine_step(delay, step):
    """
    Return ``(h, lag)``: the fine step [s] and the delay in whole steps (``T = lag h``).

    ``h`` is the target ``step`` shortened so that the delay ``T`` is a whole number of
    steps (exact).  A delay below :data:`MIN_RESOLVED_DELAY` of the step (0.1 us of the
    default 0.1 ms) is below what the fine step resolves anyway and is simulated as none
    (``lag`` 0, ``h = step``): exact, it would shorten the step to itself (1e-12 s: 3e12
    samples for 3 s).
    """
    if not (math.isfinite(step) and step > 0.0):
        raise ParameterError('step', f'must be > 0 (got {step!r})')
    if delay < MIN_RESOLVED_DELAY * step:
        return step, 0
    samples = max(1, math.ceil(delay / step - 1e-9))
    return delay / samples, samples


def _controllable_form(num, den):
    """
    Return ``(a, b, c)`` of a strictly proper ``num/den`` in controllable canonical form.

    The same realisation as :func:`scipy.signal.tf2ss`, without importing
    ``scipy.signal`` (about 1 s of import time on the CLI's path).
    """
    den = np.asarray(den, dtype=float)
    num = np.asarray(num, dtype=float) / den[0]
    den = den / den[0]
    n = len(den) - 1
    if not len(num) <= n:
        raise ValueError('transfer function must be strictly proper')
    a = np.zeros((n, n))
    a[0, :] = -den[1:]
    a[1:, :-1] = np.eye(n - 1)
    b = np.zeros((n, 1))
    b[0, 0] = 1.0
    c = np.zeros((1, n))
    c[0, n - len(num):] = num
    return a, b, c


def _discretise(plant, gains, h):
    """Return ``(ad, b_e, b_x, c_x)`` of ``[Gc G ; G_LP]`` held over ``h`` (exact ZOH)."""
    from scipy.linalg import expm

    num = np.array([gains.kd, gains.kp, gains.ki], dtype=float)
    den = np.array([1.0, 0.0, 0.0])
    while num[-1] == 0.0 and den[-1] == 0.0:
        num, den = num[:-1], den[:-1]
    den = np.polymul(den, [plant.robot_time_constant, 1.0])
    a1, b1, c1 = _controllable_form(np.trim_zeros(num, 'f'), den)
    n = a1.shape[0]
    k, tau_lp = plant.stiffness, plant.filter_time_constant
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = a1
    a[n, :n] = k * c1[0] / tau_lp
    a[n, n] = -1.0 / tau_lp
    b = np.zeros((n + 1, 2))
    b[:n, 0] = b1[:, 0]
    b[n, 1] = -k / tau_lp
    block = np.zeros((n + 3, n + 3))
    block[:n + 1, :n + 1] = a * h
    block[:n + 1, n + 1:] = b * h
    phi = expm(block)
    ad, bd = phi[:n + 1, :n + 1], phi[:n + 1, n + 1:]
    return ad, bd[:, 0].copy(), bd[:, 1].copy(), k * c1[0]


def loop_simulation(plant, gains, duration, *, setpoint=0.0, disturbance=None, step=1e-4):
    """
    Simulate the linear continuous loop with the exact delay.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    duration : float
        Simulated time [s], > 0.
    setpoint : float or callable
        ``f_d`` [N], a constant (applied as a step at ``t = 0``) or ``f(t)`` vectorised.
    disturbance : callable, optional
        Surface position ``x_e(t)`` [m] (vectorised); ``None`` for a flat surface.
    step : float
        Target fine step [s]; shortened so that ``T`` is a whole number of steps.

    Returns
    -------
    LoopTrace
        All forces start from 0 (the loop at rest at ``t = 0``).
    """
    if not (math.isfinite(duration) and duration > 0.0):
        raise ParameterError('duration', f'must be > 0 (got {duration!r})')
    h, lag = fine_step(plant.delay, step)
    count = int(math.ceil(duration / h - 1e-9)) + 1
    if count > MAX_FINE_STEPS:
        # The exact delay is a whole number of fine steps, which a long run (a long
        # settling target of the tuner) multiplies: refused before numpy is asked for it.
        raise ParameterError('duration', (
            f'{duration:g} s at the fine step {h:g} s (plant.delay {plant.delay:g} s in whole '
            f'steps) is {count:.3g} samples, at most {MAX_FINE_STEPS} (a shorter run)'))
    t = np.arange(count) * h
    f_d = np.asarray(setpoint(t), dtype=float) if callable(setpoint) else np.full(count,
                                                                               float(setpoint))
    x_e = np.asarray(disturbance(t), dtype=float) if disturbance is not None \
        else np.zeros(count)
    ad, b_e, b_x, c_x = _discretise(plant, gains, h)
    if lag == 0:
        filtered, true_force = _run_per_sample(ad, b_e, b_x, c_x, plant.stiffness, f_d, x_e)
    else:
        filtered, true_force = _run_blocks(ad, b_e, b_x, c_x, plant.stiffness, f_d, x_e, lag)
    measured = np.zeros(count)
    sensor = np.zeros(count)
    measured[lag:] = filtered[:count - lag]
    sensor[lag:] = true_force[:count - lag]
    return LoopTrace(t=t, setpoint=f_d, disturbance=x_e, true_force=true_force,
                     sensor_force=sensor, measured_force=measured)


def _run_per_sample(ad, b_e, b_x, c_x, stiffness, f_d, x_e):
    """Step the loop sample by sample (no delay: the error uses the current output)."""
    count = f_d.size
    n = ad.shape[0] - 1
    state = np.zeros(n + 1)
    filtered = np.zeros(count)
    true_force = np.zeros(count)
    for i in range(count):
        filtered[i] = state[n]
        true_force[i] = c_x @ state[:n] - stiffness * x_e[i]
        state = ad @ state + b_e * (f_d[i] - filtered[i]) + b_x * x_e[i]
    return filtered, true_force


def _run_blocks(ad, b_e, b_x, c_x, stiffness, f_d, x_e, lag):
    """
    Step the loop a block of ``lag`` samples at a time.

    Within a block the error only depends on outputs one delay earlier, so the block
    is one affine map: outputs ``= O s + T_e e + T_x x_e`` and the next state
    ``= Ad^lag s + R_e e + R_x x_e`` (exactly the per-sample recursion, vectorised).
    """
    from scipy.linalg import toeplitz

    count = f_d.size
    size = ad.shape[0]
    n = size - 1
    c_y = np.zeros(size)
    c_y[n] = 1.0
    c_f = np.zeros(size)
    c_f[:n] = c_x
    powers = [np.eye(size)]
    for _ in range(lag):
        powers.append(ad @ powers[-1])
    p_e = np.array([powers[m] @ b_e for m in range(lag)])  # (lag, size)
    p_x = np.array([powers[m] @ b_x for m in range(lag)])

    def impulse_matrix(row, p_in):
        h = np.concatenate(([0.0], p_in[:-1] @ row))
        return np.tril(toeplitz(h))

    obs_y = np.array([c_y @ powers[m] for m in range(lag)])
    obs_f = np.array([c_f @ powers[m] for m in range(lag)])
    t_ye, t_yx = impulse_matrix(c_y, p_e), impulse_matrix(c_y, p_x)
    t_fe, t_fx = impulse_matrix(c_f, p_e), impulse_matrix(c_f, p_x)
    r_e, r_x = p_e[::-1].T, p_x[::-1].T  # column l: Ad^(lag-1-l) b
    a_block = powers[lag]
    blocks = -(-count // lag)
    padded = blocks * lag
    f_d_b = np.zeros(padded)
    f_d_b[:count] = f_d
    x_e_b = np.zeros(padded)
    x_e_b[:count] = x_e
    f_d_b = f_d_b.reshape(blocks, lag)
    x_e_b = x_e_b.reshape(blocks, lag)
    filtered = np.zeros((blocks, lag))
    true_force = np.zeros((blocks, lag))
    state = np.zeros(size)
    seen = np.zeros(lag)
    for j in range(blocks):
        error = f_d_b[j] - seen
        x_blk = x_e_b[j]
        filtered[j] = obs_y @ state + t_ye @ error + t_yx @ x_blk
        true_force[j] = obs_f @ state + t_fe @ error + t_fx @ x_blk - stiffness * x_blk
        state = a_block @ state + r_e @ error + r_x @ x_blk
        seen = filtered[j]
    return filtered.reshape(-1)[:count], true_force.reshape(-1)[:count]


def closed_loop_step(plant, gains, setpoint=50.0, duration=3.0, signal='measured', *,
                     step=1e-4):
    """
    Return the response of one force signal to a step of ``f_d`` at ``t = 0``.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    setpoint : float
        Step height ``f_d`` [N].
    duration : float
        Simulated time [s].
    signal : {'measured', 'true', 'sensor'}
        See :data:`SIGNALS`; ``'measured'`` is what Table 1 of the paper reports.
    step : float
        Fine integration step [s].

    Returns
    -------
    tuple of ndarray
        ``(t, y)``: time [s] and force [N].
    """
    if signal not in SIGNALS:
        raise ParameterError('signal', f"must be one of {', '.join(SIGNALS)} (got {signal!r})")
    trace = loop_simulation(plant, gains, duration, setpoint=setpoint, step=step)
    y = {'measured': trace.measured_force, 'true': trace.true_force,
         'sensor': trace.sensor_force}[signal]
    return trace.t, y


def step_response_metrics(plant, gains, setpoint=50.0, duration=3.0, signal='measured', *,
                          band=0.02, step=1e-4):
    """
    Return :class:`StepMetrics` of :func:`closed_loop_step` relative to the set-point.

    The final value is ``setpoint`` (every structure here reaches it: the robot
    integrates the velocity command).
    """
    t, y = closed_loop_step(plant, gains, setpoint, duration, signal, step=step)
    return step_metrics(t, y, final=setpoint, band=band)
