"""
Stability margins of the force loop with the exact transport delay.

The delay's phase ``-w T`` wraps fast, so ``L(j w)`` crosses the negative real
axis many times.  Every crossing is found as a sign change of ``Im L`` on a dense
grid (logarithmic at low frequency, linear with a step of ``0.2/T`` rad/s at high
frequency, so no wrap is missed); the crossings that can set the margin (and any
whose side of ``|L| = 1`` is unclear on the grid) are refined with
:func:`scipy.optimize.brentq`, the others only enter the encirclement count.

Stability is decided with the Nyquist criterion by counting those crossings
(the open loop has no pole in the right half plane; the poles at ``s = 0`` are
indented around).  With an integral term the loop is of type 2: ``L ~ K Ki/s^2``
starts on the negative real axis at ``w -> 0`` (phase -180 deg).  That limit is
not a crossing with a finite gain: when the phase just above ``w = 0`` is above
-180 deg (``Kp/Ki > tau + tau_LP + T``, the usual case) the indentation does not
encircle ``-1`` and adds nothing; when it is below -180 deg it adds two clockwise
encirclements at every gain (unstable for any small gain), which is counted as a
crossing at ``|L| = inf``.  The gain margin is the smallest ``1/|L|`` over the
finite crossings above 1 where the nominal loop is stable (``inf`` if none).
"""

import cmath
import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from ..base.errors import ParameterError
from .model import PidGains, Plant, loop_response

__all__ = [
    'Margins',
    'stability_margins',
    'MarginCache',
    'discrete_margins',
    'discrete_loop_response',
    'hold_approximation_margins',
    'ROBOT_MODELS',
    'frequency_grid',
    'is_stable',
]


@dataclass(frozen=True)
class Margins:
    """
    Gain and phase margins of one loop.

    Attributes
    ----------
    gain_margin : float
        Factor on the whole loop gain (controller or stiffness) at which the closed
        loop becomes unstable [-]; ``inf`` if never.  Below 1 if the loop is unstable
        (the python-control convention: the smallest ``1/|L|`` over the crossings), 0
        if no gain reduction stabilises it.
    gain_margin_db : float
        ``20 log10(gain_margin)`` [dB].
    phase_crossover_frequency : float
        Frequency of the crossing that sets the gain margin [rad/s]; ``nan`` if none.
    phase_margin_deg : float
        ``180 + angle L`` at the gain crossover with the smallest margin [deg]; ``inf``
        if ``|L|`` never crosses 1.
    gain_crossover_frequency : float
        Where ``|L| = 1`` [rad/s]; ``nan`` if none.
    stiffness_max : float
        ``K * gain_margin``: the largest stiffness keeping stability [N/m].
    kp_only_gain_margin : float
        Largest factor on ``Kp`` alone (``Kd``, ``Ki`` fixed) keeping stability [-];
        ``inf`` if none.
    stable : bool
        The nominal closed loop is stable.
    """

    gain_margin: float
    gain_margin_db: float
    phase_crossover_frequency: float
    phase_margin_deg: float
    gain_crossover_frequency: float
    stiffness_max: float
    kp_only_gain_margin: float
    stable: bool

    def to_dict(self):
        """Return the margins as the JSON documents carry them (every field but ``stable``)."""
        return {name: getattr(self, name) for name in _MARGIN_FIELDS}


_MARGIN_FIELDS = ('gain_margin', 'gain_margin_db', 'phase_crossover_frequency',
                  'phase_margin_deg', 'gain_crossover_frequency', 'stiffness_max',
                  'kp_only_gain_margin')


GRID_CEILING = 1e9
"""Highest frequency of the scan grid's linear part [rad/s] (:func:`frequency_grid`)."""


def frequency_grid(plant, gains=None, *, points_per_decade=120):
    """
    Return the scan grid: log-spaced from 1e-5 to 1e5 rad/s plus a linear part.

    The linear part has a step of ``0.2/T`` up to ``400/T`` rad/s so that the delay
    phase moves less than 0.2 rad between points (``T`` = ``plant.delay``), and not beyond
    :data:`GRID_CEILING` (where ``|L|`` of any loop within the parameter ranges is below
    1e-16; a delay of 1e-300 s would otherwise put it at 1e302 rad/s, beyond floats).

    Returns
    -------
    ndarray
        Sorted unique angular frequencies [rad/s].
    """
    del gains  # the grid depends on the plant only
    grid = np.logspace(-5.0, 5.0, 10 * points_per_decade + 1)
    if plant.delay > 0.0:
        step = 0.2 / plant.delay
        if step < GRID_CEILING:
            linear = np.arange(step, min(400.0 / plant.delay, GRID_CEILING), step)
            grid = np.union1d(grid, linear)
    return grid


def _scalar_loop(plant, gains):
    """Return a fast scalar ``w -> L(j w)`` (pure Python complex arithmetic)."""
    k, kp, kd, ki = plant.stiffness, gains.kp, gains.kd, gains.ki
    tau, tau_lp, delay = plant.robot_time_constant, plant.filter_time_constant, plant.delay

    def loop(w):
        s = 1j * w
        return (k * (kp + kd * s + ki / s) / (s * (tau * s + 1.0) * (tau_lp * s + 1.0))
                * cmath.exp(-s * delay))
    return loop


def _sign_changes(values):
    """Return the indices ``i`` where ``values`` changes sign between ``i`` and ``i + 1``."""
    sign = np.sign(values)
    return np.nonzero(sign[:-1] * sign[1:] < 0.0)[0]


def _root(func, low, high, tol):
    """
    Return the root of ``func`` in ``[low, high]``, where the vectorised grid saw a change.

    The scalar ``func`` can round the other way at an end where the value is near 0 (gains
    or time constants at the ends of their ranges, e.g. ``pid.ki`` 1e-12): then that end,
    the nearer of the two to the root within the grid's resolution, is the root.
    """
    try:
        return brentq(func, low, high, xtol=tol, rtol=tol)
    except (ValueError, RuntimeError):    # no sign change at the ends, or no convergence
        return low if abs(func(low)) < abs(func(high)) else high


def _crossings(func, grid, values):
    """Refine the sign changes of ``values = func(grid)``; return the roots."""
    return [_root(func, grid[i], grid[i + 1], 1e-12) for i in _sign_changes(values)]


def _negative_real_crossings(loop, grid, values, *, endpoint=False):
    """
    Return ``(omega, |L|, direction, weight, refined)`` of the negative-real-axis crossings.

    ``direction`` is +1 when ``Im L`` goes from negative to positive with rising ``w``
    (a clockwise pass to the left of the origin), -1 otherwise.  ``weight`` is 2 for a
    crossing at ``w > 0`` (its mirror at ``-w`` counts too) and 1 for a crossing at the
    grid's last point when ``endpoint`` is set (``z = -1`` of a sampled loop, passed once).
    ``refined`` is False for a crossing far from setting the margin, whose frequency and
    magnitude are left at the grid estimate (good for counting encirclements only).
    """
    imag = values.imag / np.abs(values)  # sin(phase): scale-free

    def func(w):
        value = loop(w)
        return value.imag / abs(value)

    found = []
    index = np.array([i for i in _sign_changes(imag)
                      if values[i].real < 0.0 or values[i + 1].real < 0.0], dtype=int)
    if index.size:
        low = np.minimum(np.abs(values[index]), np.abs(values[index + 1]))
        high = np.maximum(np.abs(values[index]), np.abs(values[index + 1]))
        small = high[low < 1.25]
        best = small.max() if small.size else 0.0
        for i, lo, hi in zip(index, low, high):
            both_left = values[i].real < 0.0 and values[i + 1].real < 0.0
            direction = 1 if imag[i + 1] > imag[i] else -1
            # Only crossings that can set the margin (near the largest |L| below 1) or
            # whose side of 1 is unclear are refined; the others only count encirclements.
            if both_left and hi < 0.5 * best and not (lo <= 1.25 and hi >= 0.8):
                found.append((0.5 * (grid[i] + grid[i + 1]), math.sqrt(lo * hi), direction, 2,
                              False))
                continue
            w = _root(func, grid[i], grid[i + 1], 1e-13)
            value = loop(w)
            if value.real < 0.0:
                found.append((w, abs(value), direction, 2, True))
    if endpoint and values[-1].real < 0.0:
        # L(z = -1) is real; the curve passes it once going from Im(L(w-)) to -Im(L(w-)).
        below = imag[-2]
        if below != 0.0:
            found.append((grid[-1], abs(values[-1].real), 1 if below < 0.0 else -1, 1, True))
    return found


def _encirclements(crossings, low_frequency_crossing, gain):
    """Clockwise encirclements of ``-1`` by ``gain * L`` (full Nyquist contour)."""
    count = 2 * low_frequency_crossing
    for _, magnitude, direction, weight, _ in crossings:
        if gain * magnitude > 1.0:
            count += weight * direction
    return count


def _gain_margin(crossings, low_frequency_crossing):
    """Return ``(gain_margin, frequency, stable)`` from the negative-real crossings."""
    stable = _encirclements(crossings, low_frequency_crossing, 1.0) == 0
    factors = [(1.0 / magnitude, w) for w, magnitude, _, _, refined in crossings if refined]
    if stable:
        above = [item for item in factors if item[0] > 1.0]
        if not above:
            return math.inf, math.nan, True
        factor, w = min(above)
        return factor, w, True
    if not factors:
        return 0.0, math.nan, False
    factor, w = min(factors)
    return factor, w, False


def _low_frequency_crossing(loop, gains, w_low):
    """1 if a type-2 loop starts below -180 deg (Im L > 0 just above w = 0), else 0."""
    if not gains.ki > 0.0:
        return 0
    return 1 if loop(w_low).imag > 0.0 else 0


def _phase_margin(loop, grid, values):
    """Return ``(phase_margin_deg, gain_crossover_frequency)``."""
    log_mag = np.log(np.abs(values))

    def func(w):
        return math.log(abs(loop(w)))

    best = (math.inf, math.nan)
    for w in _crossings(func, grid, log_mag):
        angle = math.degrees(cmath.phase(loop(w)))
        margin = (angle + 180.0) % 360.0
        if margin > 180.0:
            margin -= 360.0
        if abs(margin) < abs(best[0]):
            best = (margin, w)
    return best


def _kp_only_margin(gains, make_loop, grid, stable, *, endpoint=False):
    """
    Largest factor ``c`` on ``Kp`` alone keeping stability (``inf`` if none).

    The boundary ``1 + L_rest + c L_p = 0`` needs ``-(1 + L_rest)/L_p`` real and
    positive; the candidates are found like the gain margin's crossings.
    """
    if gains.kp == 0.0:
        return math.inf
    loop_p, vec_p = make_loop(PidGains(gains.kp))
    if gains.kd or gains.ki:
        loop_rest, vec_rest = make_loop(PidGains(0.0, gains.kd, gains.ki))
        values_rest = vec_rest(grid)
    else:
        def loop_rest(w):
            return 0.0
        values_rest = 0.0
    with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
        # a Kp near 0 (1e-300) overflows the ratio: those points are no candidates (NaN)
        ratio = (1.0 + values_rest) / vec_p(grid)
        imag = ratio.imag / np.abs(ratio)

    def func(w):
        value = (1.0 + loop_rest(w)) / loop_p(w)
        return value.imag / abs(value)

    candidates = []
    index = np.array([i for i in _sign_changes(imag)
                      if ratio[i].real < 0.0 or ratio[i + 1].real < 0.0], dtype=int)
    if index.size:
        c_low = np.minimum(-ratio[index].real, -ratio[index + 1].real)
        c_high = np.maximum(-ratio[index].real, -ratio[index + 1].real)
        floor = 1.0 if stable else 0.0
        sure = c_high[c_low > floor]
        bound = sure.min() if sure.size else math.inf
        for i, lo in zip(index, c_low):
            if lo > 1.25 * bound:
                continue  # cannot be the smallest boundary factor
            w = _root(func, grid[i], grid[i + 1], 1e-13)
            factor = -((1.0 + loop_rest(w)) / loop_p(w)).real
            if factor > 0.0:
                candidates.append(factor)
    if endpoint and -ratio[-1].real > 0.0:
        candidates.append(-ratio[-1].real)
    if stable:
        above = [c for c in candidates if c > 1.0]
        return min(above) if above else math.inf
    return min(candidates) if candidates else 0.0


def _db(gain):
    if gain == math.inf:
        return math.inf
    if gain <= 0.0:
        return -math.inf
    return 20.0 * math.log10(gain)


def _analyse(plant, gains, make_loop, grid, *, endpoint=False):
    loop, vector = make_loop(gains)
    values = vector(grid)
    low = _low_frequency_crossing(loop, gains, grid[0])
    crossings = _negative_real_crossings(loop, grid, values, endpoint=endpoint)
    gain_margin, w_pc, stable = _gain_margin(crossings, low)
    phase_margin, w_gc = _phase_margin(loop, grid, values)
    kp_only = _kp_only_margin(gains, make_loop, grid, stable, endpoint=endpoint)
    return Margins(
        gain_margin=gain_margin,
        gain_margin_db=_db(gain_margin),
        phase_crossover_frequency=w_pc,
        phase_margin_deg=phase_margin,
        gain_crossover_frequency=w_gc,
        stiffness_max=plant.stiffness * gain_margin,
        kp_only_gain_margin=kp_only,
        stable=stable,
    )


def stability_margins(plant, gains):
    """
    Return the continuous-time margins of ``L(j w)`` with the exact delay.

    Parameters
    ----------
    plant : Plant
    gains : PidGains

    Returns
    -------
    Margins
        ``gain_margin`` also bounds the stiffness (``stiffness_max = K * gain_margin``)
        because ``K`` multiplies the whole loop.

    Examples
    --------
    >>> from forcectl_ros.analysis.model import Plant, PidGains
    >>> m = stability_margins(Plant(0.05, 0.008, 3000.0, 0.05), PidGains(0.004211, 0.001111))
    >>> round(m.gain_margin, 3), round(m.gain_margin_db, 2)
    (3.581, 11.08)
    """
    def make_loop(g):
        return _scalar_loop(plant, g), (lambda w: loop_response(plant, g, w))

    return _analyse(plant, gains, make_loop, frequency_grid(plant))


def is_stable(plant, gains):
    """Return True if the continuous closed loop (exact delay) is stable."""
    return stability_margins(plant, gains).stable


# --- sampled loop ----------------------------------------------------------------------------

def _check_rate(rate_hz):
    try:
        rate = float(rate_hz)
    except (TypeError, ValueError):
        raise ParameterError('control.rate', f'must be a number (got {rate_hz!r})') from None
    if not (math.isfinite(rate) and rate > 0.0):
        raise ParameterError('control.rate', f'must be > 0 (got {rate_hz!r})')
    return rate


ROBOT_MODELS = ('zoh', 'euler')
"""Robot discretisations of :func:`discrete_margins`: ``'zoh'`` the physical continuous
robot behind the command's zero-order hold (exact), ``'euler'`` the forward-Euler robot of
:class:`forcectl_ros.runtime.plant.PlantSimulator` (``x[k+1] = x[k] + dt v[k]``)."""


def _robot_sampled(plant, period, robot):
    """
    Return ``(num, pole, lag)``: the sampled ``K G`` seen through the delay, in ``z``.

    The transfer function from the command ``u[k]`` to the sensor sample is
    ``num(z) z^(-lag) / ((z - 1)(z - pole))``.

    ``'zoh'``: the robot ``K/(s (tau s + 1))`` driven by a zero-order hold; the sensor
    reads the contact force ``T = (d + f) Ts`` late (``d`` whole samples, fraction ``f``),
    so the sample is the state ``theta = (1 - f) Ts`` after the previous sample (the
    modified z-transform).  ``'euler'``: the simulator's forward-Euler robot with the
    delay rounded to ``round(T/Ts)`` samples, as its sample buffer does.
    """
    tau = plant.robot_time_constant
    if robot == 'euler':
        a_step = period / tau
        num = np.array([0.0, 0.0, plant.stiffness * period * a_step])
        return num, 1.0 - a_step, int(round(plant.delay / period))
    c = np.array([[plant.stiffness, 0.0]])

    def step(theta):
        # exact: states (x, v), v' = (u - v)/tau, x' = v, u held over theta
        decay = math.exp(-theta / tau)
        phi = np.array([[1.0, tau * (1.0 - decay)], [0.0, decay]])
        gamma = np.array([[theta - tau * (1.0 - decay)], [1.0 - decay]])
        return phi, gamma

    ad, bd = step(period)
    samples = plant.delay / period
    whole = math.floor(samples + 1e-9)
    fraction = samples - whole
    if fraction < 1e-9:
        c_out, d_out, lag = c, np.zeros((1, 1)), whole
    else:
        phi_theta, gamma_theta = step((1.0 - fraction) * period)
        c_out, d_out, lag = c @ phi_theta, c @ gamma_theta, whole + 1
    # num(z) = C adj(zI - Ad) Bd + D det(zI - Ad), with det = z^2 - tr z + det(Ad)
    trace, det = np.trace(ad), np.linalg.det(ad)
    adj_const = np.array([[ad[1, 1], -ad[0, 1]], [-ad[1, 0], ad[0, 0]]])
    # adj(zI - Ad) = z I - adj_const
    num = (np.array([0.0, (c_out @ bd).item(), -(c_out @ adj_const @ bd).item()])
           + d_out.item() * np.array([1.0, -trace, det]))
    return num, math.exp(-period / tau), lag


def _sampled_controller(plant, gains, period, derivative_filter):
    """
    Return ``(num, den, integrators)`` in ``z`` of the control law: filter then PID.

    As :mod:`forcectl_ros.runtime.control_law` runs it: filter on the newest sample
    ``y[k] = y[k-1] + alpha (f[k] - y[k-1])`` (``alpha = 1 - e^(-Ts/tau_LP)``),
    ``u[k] = Kp e[k] + I[k-1] + Kd rate[k]`` with
    ``rate[k] = (T_f rate[k-1] + e[k] - e[k-1])/(T_f + Ts)`` (backward difference for
    ``T_f = 0``) and ``I[k] = I[k-1] + Ki Ts e[k]`` (forward Euler).  The transfer
    function is ``num(z)/(den(z) (z - 1)^integrators)``.
    """
    beta = math.exp(-period / plant.filter_time_constant)
    f_num, f_den = np.array([1.0 - beta, 0.0]), np.array([1.0, -beta])
    t_f = derivative_filter
    # Kd (z - 1)/((T_f + Ts) z - T_f)
    d_den = np.array([t_f + period, -t_f])
    if gains.ki > 0.0:
        # Kp + Kd (z-1)/d_den(z) + Ki Ts/(z - 1)  over  d_den(z) (z - 1)
        c_num = np.polyadd(gains.kp * np.polymul(d_den, [1.0, -1.0])
                           + gains.kd * np.array([1.0, -2.0, 1.0]),
                           gains.ki * period * d_den)
        integrators = 1
    else:
        c_num = np.polyadd(gains.kp * d_den, gains.kd * np.array([1.0, -1.0]))
        integrators = 0
    return np.polymul(f_num, c_num), np.polymul(f_den, d_den), integrators


def _make_discrete_loop(plant, period, robot='zoh', derivative_filter=0.0):
    r_num, pole, lag = _robot_sampled(plant, period, robot)

    def make_loop(gains):
        c_num, c_den, integrators = _sampled_controller(plant, gains, period,
                                                        derivative_filter)
        num = np.polymul(r_num, c_num)
        den = np.polymul([1.0, -pole], c_den)
        power = 1 + integrators  # factors (z - 1): the robot's integrator and the PID's
        num_list, den_list = [complex(v) for v in num], [complex(v) for v in den]

        def scalar(w):
            half = 0.5 * w * period
            z = cmath.exp(2j * half)
            z_minus_1 = 2j * math.sin(half) * cmath.exp(1j * half)  # accurate near z = 1
            n = 0j
            for coefficient in num_list:
                n = n * z + coefficient
            d = 0j
            for coefficient in den_list:
                d = d * z + coefficient
            return n / (d * z_minus_1 ** power) * z ** (-lag)

        def vector(w):
            half = 0.5 * np.asarray(w, dtype=float) * period
            z = np.exp(2j * half)
            z_minus_1 = 2j * np.sin(half) * np.exp(1j * half)
            return (np.polyval(num, z) / (np.polyval(den, z) * z_minus_1 ** power)
                    * z ** (-lag))

        return scalar, vector
    return make_loop


def _discrete_options(rate_hz, derivative_on, robot, derivative_filter):
    if derivative_on not in ('error', 'measurement'):
        raise ParameterError('pid.derivative_on',
                             f'must be one of error, measurement (got {derivative_on!r})')
    if robot not in ROBOT_MODELS:
        raise ParameterError('robot', f"must be one of {', '.join(ROBOT_MODELS)} "
                             f'(got {robot!r})')
    if not (math.isfinite(derivative_filter) and derivative_filter >= 0.0):
        raise ParameterError('pid.derivative_filter_time_constant',
                             f'must be >= 0 (got {derivative_filter!r})')
    return 1.0 / _check_rate(rate_hz)


def discrete_loop_response(plant, gains, rate_hz, omega, *, robot='zoh',
                           derivative_filter_time_constant=0.0):
    """
    Return the sampled loop gain ``L(e^(j w Ts))`` of the control law at ``rate_hz``.

    See :func:`discrete_margins` for the model.

    Parameters
    ----------
    omega : float or array_like
        Angular frequency [rad/s], in ``(0, pi rate_hz]``.
    """
    period = _discrete_options(rate_hz, 'error', robot, derivative_filter_time_constant)
    make_loop = _make_discrete_loop(plant, period, robot, derivative_filter_time_constant)
    return make_loop(gains)[1](omega)


def discrete_margins(plant, gains, rate_hz=1000.0, derivative_on='error', *, robot='zoh',
                     derivative_filter_time_constant=0.0):
    """
    Return the margins of the loop with the control law sampled at ``rate_hz``.

    The loop is the exact sampled system evaluated on ``z = e^(j w Ts)``,
    ``w`` in ``(0, pi/Ts]`` (``Ts = 1/rate_hz``): the robot behind the command's
    zero-order hold (exact discretisation; or the simulator's forward-Euler robot),
    the contact force sampled ``T`` late (modified z-transform for a fractional
    number of samples), then :mod:`forcectl_ros.runtime.control_law` exactly as it runs:
    the filter on the newest sample ``y[k] = y[k-1] + (1 - e^(-Ts/tau_LP)) (f[k] - y[k-1])``,
    ``Kp e[k]``, the backward-difference derivative and the forward-Euler integral.

    The hold and the backward difference each cost about half a sample of phase and
    the filter on the newest sample gives about half a sample back, so the PD of
    Table 1 goes from GM 3.58 (continuous) to 3.38 at 1 kHz, as the textbook
    hold approximation ``e^(-j w Ts/2)`` predicts (:func:`hold_approximation_margins`).
    The simulator's forward-Euler robot lags one more sample: 3.18.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    rate_hz : float
        Controller sample rate [Hz], > 0.
    derivative_on : {'error', 'measurement'}
        Where the derivative acts.  The loop gain is the same for both (the set-point
        is constant), so the margins are too; checked and accepted for symmetry with
        the control law.
    robot : {'zoh', 'euler'}
        ``'zoh'``: the physical robot (default); ``'euler'``: the forward-Euler robot
        of the plant simulator (its instability boundary).
    derivative_filter_time_constant : float
        ``T_f`` of the control law's derivative filter [s], 0 = backward difference.

    Returns
    -------
    Margins
        Frequencies in rad/s (continuous-time equivalent ``w``).
    """
    period = _discrete_options(rate_hz, derivative_on, robot, derivative_filter_time_constant)
    nyquist = math.pi / period
    grid = frequency_grid(plant)
    grid = grid[grid < nyquist]
    grid = np.union1d(grid, np.linspace(grid[-1], nyquist, 400))
    make_loop = _make_discrete_loop(plant, period, robot, derivative_filter_time_constant)
    return _analyse(plant, gains, make_loop, grid, endpoint=True)


def hold_approximation_margins(plant, gains, rate_hz=1000.0, extra_samples=0.5):
    """
    Return the continuous margins with the sampling approximated by a delay.

    ``L(j w) e^(-j w extra_samples Ts)``: the textbook zero-order-hold approximation
    (``extra_samples = 0.5``) keeps the controller continuous; add 1 for a filter on
    the previous sample or for the simulator's forward-Euler robot.  A cross-check of
    :func:`discrete_margins`.

    Parameters
    ----------
    rate_hz : float
        Sample rate [Hz].
    extra_samples : float
        Extra delay in samples, >= 0.
    """
    period = 1.0 / _check_rate(rate_hz)
    if not (math.isfinite(extra_samples) and extra_samples >= 0.0):
        raise ParameterError('extra_samples', f'must be >= 0 (got {extra_samples!r})')
    longer = Plant(plant.robot_time_constant, plant.delay + extra_samples * period,
                   plant.stiffness, plant.filter_time_constant)
    margins = stability_margins(longer, gains)
    return dataclasses.replace(margins, stiffness_max=plant.stiffness * margins.gain_margin)


class MarginCache:
    """
    Memoised :func:`stability_margins` of one plant, keyed by the gains.

    The design and tuning searches meet the same gains more than once (a bracket, a
    refinement, the final report); each distinct ``(kp, kd, ki)`` is analysed once.

    Parameters
    ----------
    plant : forcectl_ros.analysis.model.Plant
        The loop the margins belong to.

    Examples
    --------
    >>> from forcectl_ros.analysis.model import PidGains, plant_from_params
    >>> from forcectl_ros.base.params import resolve
    >>> margins = MarginCache(plant_from_params(resolve({})))
    >>> pd = PidGains(0.004211, 0.001111, 0.0)
    >>> margins(pd) is margins(PidGains(0.004211, 0.001111, 0.0)), len(margins)
    (True, 1)
    """

    def __init__(self, plant):
        self.plant = plant
        self._margins = {}

    def __call__(self, gains):
        """Return the :class:`Margins` of ``gains`` (a :class:`PidGains`)."""
        key = (gains.kp, gains.kd, gains.ki)
        margins = self._margins.get(key)
        if margins is None:
            margins = self._margins[key] = stability_margins(self.plant, gains)
        return margins

    def __len__(self):
        """Return the number of distinct gains analysed so far."""
        return len(self._margins)
