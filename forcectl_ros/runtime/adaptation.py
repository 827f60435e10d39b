"""
Stiffness adaptation: live margins, gain schedule, stability observer and dither.

Only ``K Gc`` enters the loop ``L = K Gc G G_LP e^(-sT)``: a stiffness ``r`` times
higher is the same loop as gains ``r`` times higher.  With the online estimate
``K_hat`` (:class:`~forcectl_ros.runtime.stiffness.StiffnessEstimator`) the
controller therefore knows its live margins, and it can keep them by scaling all
gains by ``s = K_ref / K_hat``.  :class:`Adaptation` is the object the supervisor
calls once per sample (the ``force_controller`` node and
``simulate(..., supervised=True)`` alike); ``adapt.mode`` chooses what it does:

``off``
    Nothing is built: the supervisor runs exactly as without adaptation.
``monitor``
    Estimate, live margins and stability observer; a warning when the live gain
    margin falls below ``design.min_gain_margin`` or the observer sees incipient
    oscillation.  The gains are never changed.
``schedule``
    As ``monitor``, and the gains are scaled.

Live margins (precomputed in :class:`LoopTables`, nothing heavy per sample).  The
running loop is the configured one (``plant.stiffness = K_0``, the configured gains,
the sampled control law at ``control.rate``) times ``lambda = K_hat s / K_0``::

    gain_margin_live  = GM_0 / lambda                  # GM_0: discrete_margins at K_0
    phase_margin_live = PM_table(lambda)               # table over lambda at configure

Gain schedule: the target ``clamp((K_ref / K_hat) b, adapt.min_scale, adapt.max_scale)``
(``b`` the observer's back-off, 1 normally), reached with ``|d ln s/dt|`` at most
``adapt.scale_rate_down`` (decreasing) and ``adapt.scale_rate_up`` (increasing).
The scale is applied with :meth:`ForceControlLaw.set_gains` (bumpless: the output
does not jump, the integral keeps its velocity and integrates with the scaled
``ki`` from then on).  It holds while the estimate is not trusted, because the
estimate holds.

Stability observer: the loop rings at its phase-crossover frequency ``w_pc`` when
its margin is gone (only ``|L|`` scales with the gains and the stiffness, not the
phase).  The estimator's band-passed force increments are demodulated at ``w_pc``
(two first-order low-passes at ``0.3 w_pc``) into the force amplitude at that
frequency.  Above ``adapt.observer_threshold`` it fires: in ``schedule`` the back-off
``b`` is multiplied by ``adapt.backoff_factor`` (0.5: -6 dB on the whole loop),
again every :data:`OBSERVER_REFIRE` seconds while it stays above, and ``b`` relaxes
toward 1 once the amplitude is below a quarter of the threshold, at
``adapt.scale_rate_up`` when the estimate has moved since the firing (the schedule
took over) and four times slower otherwise (a cause the estimate does not see, such
as a longer delay); in ``monitor`` it warns.  The supervisor's oscillation trip needs two
windows of ``safety.oscillation_window`` and 5 N of filtered error: the observer is
earlier and gentler.

Dither (``adapt.dither_amplitude > 0``): in contact a sine velocity at
``adapt.dither_frequency`` (default ``w_pc / 2``) is added to the command (before
the rate limit and saturation) so that a calm loop still excites the estimate.  Its
amplitude is regulated so that the force ripple it causes, measured by demodulating
the force at the dither frequency, equals ``adapt.dither_ripple * force_setpoint``
(at most 1 %), and never exceeds ``adapt.dither_amplitude``.  While the lock-in restarts
on a softer surface (:attr:`StiffnessEstimator.restarting`) the amplitude is at least the
model's on the lock-in's new estimate as long as the measured ripple is below the target.
"""

import cmath
import functools
import math
from dataclasses import dataclass

import numpy as np

from ..analysis.margins import discrete_loop_response, discrete_margins
from ..analysis.model import PidGains, Plant
from ..base.errors import ParameterError
from .control_law import _finite
from .stiffness import StiffnessEstimator

__all__ = [
    'SPEED_TIME_CONSTANT',
    'MODES',
    'AdaptSettings',
    'LoopTables',
    'loop_tables',
    'AdaptationStatus',
    'AdaptationEvent',
    'OscillationObserver',
    'Adaptation',
    'OBSERVER_REFIRE',
    'attach',
]

MODES = ('off', 'monitor', 'schedule')
"""Values of ``adapt.mode``."""

OBSERVER_REFIRE = 0.25
"""Seconds after which a stability observer still above its threshold fires again [s]."""

_BAND_Q = 0.7
_OBSERVER_BANDWIDTH = 0.3        # demodulation low-pass corner / w_pc
_DITHER_BANDWIDTH = 0.3          # ripple measurement low-pass corner / w_dither
_DITHER_GAIN = 2.0               # ripple regulator: d ln(amplitude)/dt per unit log error [1/s]
_DITHER_SETTLE = 4.0             # the model sets the amplitude for this many low-pass times
_REGULATE_EVERY = 8              # samples between two corrections of the dither amplitude
_CAP = 1.25                      # dither at most this times the model's amplitude
_RELAX = 0.25                    # back-off relaxes at this times adapt.scale_rate_up
_TABLE_POINTS = 161

SPEED_TIME_CONSTANT = 0.15
"""Time constant of each of the two first-order stages through which the speed factor follows
the gain scale (``adapt.scale_speed``) [s]: critically damped, so the tool's acceleration
starts from zero.  A step of the tool's speed on a ramp or a wave is a step of the surface's
normal velocity, which the band-passed estimate would see as motion of its own."""


def _check(key, value, rule, ok):
    if not ok(value):
        raise ParameterError(key, f'{rule} (got {value!r})')


@dataclass(frozen=True)
class AdaptSettings:
    """
    Settings of the :class:`Adaptation` (``adapt.*`` and the loop they act on).

    Attributes
    ----------
    mode : str
        ``'off'``, ``'monitor'`` or ``'schedule'``.
    reference_stiffness : float
        ``K_ref`` of the schedule, resolved (``adapt.reference_stiffness`` or
        ``plant.stiffness``) [N/m].
    min_stiffness, max_stiffness : float
        Bounds of the estimate [N/m].
    min_scale, max_scale : float
        Bounds of the gain scale [-].
    scale_rate_down, scale_rate_up : float
        Slew limits of ``ln(scale)`` [1/s].
    forgetting_time : float
        Estimator forgetting time constant [s].
    max_uncertainty : float
        Trust threshold on the relative standard error [-].
    dither_amplitude, dither_frequency, dither_ripple : float
        Dither velocity cap [m/s] (0 = off), frequency [Hz] (0 = ``w_pc / 2``), ripple
        target as a fraction of ``force_setpoint`` [-].
    observer_threshold : float
        Stability observer threshold [N].
    backoff_factor : float
        Observer back-off factor [-].
    scale_speed : bool
        In ``schedule``, the tangential velocity follows the gain scale (at most 1).
    robot_time_constant, delay, stiffness, filter_time_constant : float
        The configured plant (``plant.*``, ``filter.time_constant``) [s], [s], [N/m], [s].
    kp, kd, ki : float
        The configured gains (what scale 1 means).
    derivative_filter_time_constant : float
        ``pid.derivative_filter_time_constant`` [s].
    rate : float
        ``control.rate`` [Hz].
    force_setpoint : float
        f_d [N] (the dither ripple is relative to it).
    min_gain_margin : float
        ``design.min_gain_margin``: below it the live margin warns [-].
    max_velocity, max_acceleration : float
        Command limits [m/s], [m/s^2] (bound the dither).
    """

    mode: str = 'off'
    reference_stiffness: float = 3000.0
    min_stiffness: float = 100.0
    max_stiffness: float = 1.0e6
    min_scale: float = 0.05
    max_scale: float = 1.0
    scale_rate_down: float = 20.0
    scale_rate_up: float = 5.0
    forgetting_time: float = 0.15
    max_uncertainty: float = 0.03
    dither_amplitude: float = 0.0
    dither_frequency: float = 0.0
    dither_ripple: float = 0.007
    observer_threshold: float = 1.5
    backoff_factor: float = 0.5
    scale_speed: bool = False
    robot_time_constant: float = 0.05
    delay: float = 0.008
    stiffness: float = 3000.0
    filter_time_constant: float = 0.05
    kp: float = 0.004211
    kd: float = 0.001111
    ki: float = 0.0
    derivative_filter_time_constant: float = 0.0
    rate: float = 1000.0
    force_setpoint: float = 50.0
    min_gain_margin: float = 2.0
    max_velocity: float = 0.25
    max_acceleration: float = 5.0

    def __post_init__(self):
        """Check every field (NaN-safe); one line naming the key."""
        if self.mode not in MODES:
            raise ParameterError('adapt.mode', f'must be one of {", ".join(MODES)} '
                                 f'(got {self.mode!r})')
        positive = [('reference_stiffness', 'adapt.reference_stiffness'),
                    ('min_stiffness', 'adapt.min_stiffness'),
                    ('max_stiffness', 'adapt.max_stiffness'),
                    ('min_scale', 'adapt.min_scale'), ('max_scale', 'adapt.max_scale'),
                    ('scale_rate_down', 'adapt.scale_rate_down'),
                    ('scale_rate_up', 'adapt.scale_rate_up'),
                    ('forgetting_time', 'adapt.forgetting_time'),
                    ('max_uncertainty', 'adapt.max_uncertainty'),
                    ('dither_ripple', 'adapt.dither_ripple'),
                    ('observer_threshold', 'adapt.observer_threshold'),
                    ('backoff_factor', 'adapt.backoff_factor'),
                    ('robot_time_constant', 'plant.robot_time_constant'),
                    ('stiffness', 'plant.stiffness'),
                    ('filter_time_constant', 'filter.time_constant'),
                    ('rate', 'control.rate'), ('min_gain_margin', 'design.min_gain_margin'),
                    ('max_velocity', 'command.max_velocity'),
                    ('max_acceleration', 'command.max_acceleration')]
        for name, key in positive:
            _check(key, getattr(self, name), 'must be > 0',
                   lambda v: _finite(v) and v > 0.0)
        nonnegative = [('dither_amplitude', 'adapt.dither_amplitude'),
                       ('dither_frequency', 'adapt.dither_frequency'),
                       ('delay', 'plant.delay'), ('kp', 'pid.kp'), ('kd', 'pid.kd'),
                       ('ki', 'pid.ki'), ('force_setpoint', 'force_setpoint'),
                       ('derivative_filter_time_constant',
                        'pid.derivative_filter_time_constant')]
        for name, key in nonnegative:
            _check(key, getattr(self, name), 'must be >= 0',
                   lambda v: _finite(v) and v >= 0.0)
        if not self.min_stiffness < self.max_stiffness:
            raise ParameterError('adapt.min_stiffness', 'must be < adapt.max_stiffness '
                                 f'(got {self.min_stiffness!r} >= {self.max_stiffness!r})')
        if not self.min_scale <= self.max_scale:
            raise ParameterError('adapt.min_scale', 'must be <= adapt.max_scale '
                                 f'(got {self.min_scale!r} > {self.max_scale!r})')
        if not self.backoff_factor < 1.0:
            raise ParameterError('adapt.backoff_factor',
                                 f'must be < 1 (got {self.backoff_factor!r})')
        if not self.max_uncertainty < 1.0:
            raise ParameterError('adapt.max_uncertainty',
                                 f'must be < 1 (got {self.max_uncertainty!r})')
        if not self.dither_ripple <= 0.01:
            raise ParameterError('adapt.dither_ripple',
                                 f'must be <= 0.01 (1 % of force_setpoint) '
                                 f'(got {self.dither_ripple!r})')
        nyquist = 0.5 * self.rate
        if not self.dither_frequency < 0.5 * nyquist:
            raise ParameterError('adapt.dither_frequency',
                                 f'must be < control.rate / 4 = {0.5 * nyquist:g} Hz '
                                 f'(got {self.dither_frequency!r})')
        if self.dither_amplitude > 0.5 * self.max_velocity:
            raise ParameterError('adapt.dither_amplitude',
                                 f'must be <= command.max_velocity / 2 = '
                                 f'{0.5 * self.max_velocity:g} m/s '
                                 f'(got {self.dither_amplitude!r})')
        if self.kp == 0.0 and self.kd == 0.0 and self.ki == 0.0:
            raise ParameterError('pid.kp', 'pid.kp, pid.kd and pid.ki must not all be 0')
        if not isinstance(self.scale_speed, bool):
            raise ParameterError('adapt.scale_speed',
                                 f'must be true or false (got {self.scale_speed!r})')

    @classmethod
    def from_params(cls, params, **overrides):
        """
        Build from a parameter mapping (``adapt.*``, ``plant.*``, ``pid.*``, ...).

        ``adapt.reference_stiffness`` 0 resolves to ``plant.stiffness``; ``overrides``
        replace fields.
        """
        reference = float(params.get('adapt.reference_stiffness', 0.0))
        values = dict(
            mode=str(params.get('adapt.mode', 'off')),
            reference_stiffness=reference if reference > 0.0
            else float(params['plant.stiffness']),
            robot_time_constant=float(params['plant.robot_time_constant']),
            delay=float(params['plant.delay']),
            stiffness=float(params['plant.stiffness']),
            filter_time_constant=float(params['filter.time_constant']),
            kp=float(params['pid.kp']), kd=float(params['pid.kd']), ki=float(params['pid.ki']),
            derivative_filter_time_constant=float(
                params['pid.derivative_filter_time_constant']),
            rate=float(params['control.rate']),
            force_setpoint=float(params['force_setpoint']),
            min_gain_margin=float(params['design.min_gain_margin']),
            max_velocity=float(params['command.max_velocity']),
            max_acceleration=float(params['command.max_acceleration']),
        )
        for name in ('min_stiffness', 'max_stiffness', 'min_scale', 'max_scale',
                     'scale_rate_down', 'scale_rate_up', 'forgetting_time', 'max_uncertainty',
                     'dither_amplitude', 'dither_frequency', 'dither_ripple',
                     'observer_threshold', 'backoff_factor'):
            key = f'adapt.{name}'
            if key in params:
                values[name] = float(params[key])
        if 'adapt.scale_speed' in params:
            values['scale_speed'] = params['adapt.scale_speed']
        values.update(overrides)
        return cls(**values)

    @property
    def loop_key(self):
        """The fields the precomputed :class:`LoopTables` depend on."""
        return (self.robot_time_constant, self.delay, self.stiffness, self.filter_time_constant,
                self.kp, self.kd, self.ki, self.derivative_filter_time_constant, self.rate,
                self.dither_frequency)


@dataclass(frozen=True)
class LoopTables:
    """
    What :class:`Adaptation` precomputes for the configured loop (at configure time).

    Attributes
    ----------
    gain_margin : float
        Gain margin of the configured loop, sampled control law at ``control.rate``
        with the physical (zero-order-hold) robot [-] (``discrete_margins``).
    phase_crossover_frequency : float
        Its ``w_pc`` [rad/s] (``nan`` if the phase never crosses -180 deg).
    gain_crossover_frequency : float
        [rad/s] of the configured loop.
    lambdas : tuple of float
        Loop-gain factors ``lambda = K_hat s / K_0`` of the phase-margin table [-].
    phase_margins : tuple of float
        Phase margin of the loop times ``lambda`` [deg] (``inf``: no gain crossover).
    observer_frequency : float
        Frequency the stability observer demodulates at [rad/s] (``w_pc``).
    dither_frequency : float
        Dither frequency [rad/s] (``adapt.dither_frequency`` or ``w_pc / 2``).
    band_frequency : float
        Centre of the estimator's band-pass [Hz] (geometric mean of the dither
        frequency and ``1.2 w_pc``).
    dither_ripple_per_velocity : float
        Force ripple amplitude per m/s of dither in the configured loop [N/(m/s)]
        (``|K_0 G / (1 + L)|`` at the dither frequency).
    robot_gain : float
        ``|G(j w_d)| = 1 / |j w_d (tau j w_d + 1)|`` [m/(m/s)].
    loop_at_dither : complex
        The configured loop ``L_0`` at the dither frequency [-].
    """

    gain_margin: float
    phase_crossover_frequency: float
    gain_crossover_frequency: float
    lambdas: tuple
    phase_margins: tuple
    observer_frequency: float
    dither_frequency: float
    band_frequency: float
    dither_ripple_per_velocity: float
    robot_gain: float = 0.0
    loop_at_dither: complex = 0j

    def ripple_per_velocity(self, stiffness, scale, reference):
        """
        Force ripple per m/s of dither on ``stiffness`` with the gains times ``scale`` [N/(m/s)].

        ``K |G| / |1 + (K scale / K_0) L_0|`` at the dither frequency (``reference`` = K_0).
        """
        factor = stiffness * scale / reference
        return stiffness * self.robot_gain / abs(1.0 + factor * self.loop_at_dither)

    def phase_margin(self, factor):
        """
        Return the phase margin of the configured loop times ``factor`` [deg].

        Linear interpolation in ``log(factor)`` of the table; outside it, the end value.
        """
        lambdas = self.lambdas
        if not (factor > 0.0 and math.isfinite(factor)):
            return math.nan
        if factor <= lambdas[0]:
            return self.phase_margins[0]
        if factor >= lambdas[-1]:
            return self.phase_margins[-1]
        position = (math.log(factor) - math.log(lambdas[0])) / (
            math.log(lambdas[-1]) - math.log(lambdas[0])) * (len(lambdas) - 1)
        i = min(int(position), len(lambdas) - 2)
        a, b = self.phase_margins[i], self.phase_margins[i + 1]
        if not (math.isfinite(a) and math.isfinite(b)):
            return a if position - i < 0.5 else b
        return a + (b - a) * (position - i)


def _phase_margins(plant, gains, rate, derivative_filter, lambdas):
    """Phase margin of ``lambda L`` for every lambda, from one sampled frequency response."""
    nyquist = math.pi * rate
    omega = np.geomspace(1e-3, nyquist * 0.999, 6000)
    response = discrete_loop_response(plant, gains, rate, omega,
                                      derivative_filter_time_constant=derivative_filter)
    log_mag = np.log(np.abs(response))
    phase = np.angle(response)
    margins = []
    for factor in lambdas:
        level = log_mag + math.log(factor)
        index = np.nonzero(np.signbit(level[:-1]) != np.signbit(level[1:]))[0]
        best = math.inf
        for i in index:
            fraction = level[i] / (level[i] - level[i + 1])
            # interpolate the phase on the unit circle (no wrap problem)
            z = (1.0 - fraction) * cmath.exp(1j * phase[i]) + fraction * cmath.exp(
                1j * phase[i + 1])
            margin = (math.degrees(cmath.phase(z)) + 180.0) % 360.0
            if margin > 180.0:
                margin -= 360.0
            if abs(margin) < abs(best):
                best = margin
        margins.append(float(best))
    return tuple(margins)


@functools.lru_cache(maxsize=16)
def _tables(loop_key, lambda_low, lambda_high):
    (tau, delay, stiffness, tau_lp, kp, kd, ki, tf, rate, dither_hz) = loop_key
    plant = Plant(tau, delay, stiffness, tau_lp)
    gains = PidGains(kp, kd, ki)
    margins = discrete_margins(plant, gains, rate, derivative_filter_time_constant=tf)
    w_pc = margins.phase_crossover_frequency
    if not math.isfinite(w_pc):
        # No phase crossover (no margin to lose): observe and dither around the gain crossover.
        w_gc = margins.gain_crossover_frequency
        w_pc = 2.0 * w_gc if math.isfinite(w_gc) else 2.0 * math.pi * 10.0
    w_pc = min(w_pc, 0.4 * math.pi * rate)
    w_dither = 2.0 * math.pi * dither_hz if dither_hz > 0.0 else 0.5 * w_pc
    band_hz = math.sqrt(w_dither * 1.2 * w_pc) / (2.0 * math.pi)
    lambdas = tuple(float(v) for v in np.geomspace(lambda_low, lambda_high, _TABLE_POINTS))
    loop_d = complex(discrete_loop_response(plant, gains, rate, w_dither,
                                            derivative_filter_time_constant=tf))
    s = 1j * w_dither
    robot = stiffness / (s * (tau * s + 1.0))
    ripple = abs(robot / (1.0 + loop_d))
    return LoopTables(
        gain_margin=float(margins.gain_margin),
        phase_crossover_frequency=float(margins.phase_crossover_frequency),
        gain_crossover_frequency=float(margins.gain_crossover_frequency),
        lambdas=lambdas,
        phase_margins=_phase_margins(plant, gains, rate, tf, lambdas),
        observer_frequency=float(w_pc),
        dither_frequency=float(w_dither),
        band_frequency=float(band_hz),
        dither_ripple_per_velocity=float(ripple),
        robot_gain=float(abs(1.0 / (s * (tau * s + 1.0)))),
        loop_at_dither=loop_d,
    )


def loop_tables(settings):
    """
    Return the :class:`LoopTables` of ``settings`` (cached per loop: a mode change is free).

    The phase-margin table spans ``lambda`` from ``min_stiffness min_scale / K_0`` to
    ``max_stiffness max_scale / K_0`` (161 points, logarithmic).
    """
    low = settings.min_stiffness * settings.min_scale / settings.stiffness
    high = settings.max_stiffness * settings.max_scale / settings.stiffness
    if high <= low * 1.0001:
        high = low * 1.0001
    return _tables(settings.loop_key, float(low), float(high))


@dataclass(frozen=True)
class AdaptationEvent:
    """
    A warning or action of the adaptation (log it once).

    Attributes
    ----------
    time : float
        Stamp of the sample [s].
    kind : str
        ``'low_margin'``, ``'margin_ok'``, ``'observer'`` or ``'backoff'``.
    message : str
        One line for the log.
    """

    time: float
    kind: str
    message: str


@dataclass(frozen=True)
class AdaptationStatus:
    """
    Snapshot of the adaptation (diagnostics, ``~/adaptation``, simulation summary).

    Attributes
    ----------
    mode : str
    stiffness_estimate : float
        Published estimate ``K_hat`` [N/m].
    trusted : bool
        The current data support it (relative standard error <= ``adapt.max_uncertainty``).
    uncertainty : float
        Relative standard error of the least-squares value [-] (``inf`` without data).
    raw_estimate : float
        The least-squares value [N/m] (``nan`` without data).
    gain_scale : float
        Scale on all gains [-] (1 in ``monitor``).
    speed_factor : float
        Factor on ``task.tangential_velocity`` [-] (the gain scale, at most 1, with
        ``adapt.scale_speed`` in ``schedule``; else 1).
    backoff : float
        Observer back-off factor in the scale [-].
    gain_margin_live, phase_margin_live : float
        Margins of the running gains at ``K_hat`` [-], [deg].
    observer_amplitude : float
        Force amplitude at the phase-crossover frequency [N].
    dither_amplitude, dither_ripple : float
        Current dither velocity amplitude [m/s] and measured force ripple [N].
    warning : str
        ``''`` or why the level is WARN (low live margin, incipient oscillation).
    observer_firings, updates : int
        Times the observer fired; samples that moved the published estimate.
    """

    mode: str
    stiffness_estimate: float
    trusted: bool
    uncertainty: float
    raw_estimate: float
    gain_scale: float
    speed_factor: float
    backoff: float
    gain_margin_live: float
    phase_margin_live: float
    observer_amplitude: float
    dither_amplitude: float
    dither_ripple: float
    warning: str
    observer_firings: int
    updates: int


class OscillationObserver:
    """
    Force amplitude at one frequency: demodulation and two first-order low-passes.

    Parameters
    ----------
    frequency : float
        Demodulation frequency [rad/s].
    bandwidth : float
        Corner of each low-pass [rad/s].
    period : float
        Nominal sample period [s].
    gain : float
        Factor from the demodulated input amplitude to force [N per input unit].
    """

    __slots__ = ('frequency', 'bandwidth', 'period', 'gain', '_step', '_phasor', '_g',
                 '_z1', '_z2', '_count', 'amplitude')

    def __init__(self, frequency, bandwidth, period, gain):
        self.frequency = float(frequency)
        self.bandwidth = float(bandwidth)
        self.period = float(period)
        self.gain = float(gain)
        self._step = cmath.exp(-1j * self.frequency * self.period)
        self._g = -math.expm1(-self.bandwidth * self.period)
        self.reset()

    def reset(self):
        """Forget (amplitude 0)."""
        self._phasor = 1.0 + 0.0j
        self._z1 = 0j
        self._z2 = 0j
        self._count = 0
        self.amplitude = 0.0

    def feed(self, value):
        """Add one sample of the input; return the amplitude [N]."""
        phasor = self._phasor * self._step
        self._count += 1
        if self._count >= 1000:      # keep |phasor| = 1 against rounding
            self._count = 0
            phasor /= abs(phasor)
        self._phasor = phasor
        g = self._g
        z1 = self._z1 = self._z1 + g * (value * phasor - self._z1)
        z2 = self._z2 = self._z2 + g * (z1 - self._z2)
        amplitude = self.amplitude = 2.0 * abs(z2) * self.gain
        return amplitude


def _band_gain(b0, a1, a2, omega, period):
    """``|H(e^jwh)| |1 - e^-jwh|``: the estimator's band-pass after the differencing."""
    z = cmath.exp(1j * omega * period)
    h = b0 * (1.0 - z ** -2) / (1.0 + a1 / z + a2 / z ** 2)
    return abs(h) * abs(1.0 - 1.0 / z)


class Adaptation:
    """
    Estimate, live margins, gain schedule, stability observer and dither (module docstring).

    Parameters
    ----------
    settings : AdaptSettings
        ``mode`` must not be ``'off'`` (the supervisor then has no adaptation).

    Notes
    -----
    The supervisor calls :attr:`dither` before the law (the velocity to add to this
    sample's command) and :meth:`step` after the command is known.  :meth:`status`
    is for diagnostics, :meth:`drain_events` for the logs.
    """

    def __init__(self, settings):
        if not isinstance(settings, AdaptSettings):
            raise TypeError('settings must be an AdaptSettings')
        if settings.mode == 'off':
            raise ValueError("adapt.mode 'off' builds no Adaptation")
        self._s = None
        self.dither = 0.0
        self._scale = 1.0
        self._speed = self._speed_mid = 1.0
        self._backoff = 1.0
        self._applied = None
        self._law_settings = None
        self._at_value = self._at_backoff = self._at_target = math.nan
        self._events = []
        self._low_margin = False
        self._observer_high = False
        self._last_fire = -math.inf
        self._value_at_fire = math.nan
        self.observer_firings = 0
        self._estimator = None
        self.configure(settings)

    # ------------------------------------------------------------ configure
    def configure(self, settings):
        """
        Apply new settings keeping the estimate and the scale where they still mean something.

        The tables are recomputed when the loop changed (cached per loop).  The
        estimator keeps its published value when its model (``tau``, ``T``, rate,
        forgetting, band) is unchanged, else it starts again from it.
        """
        if not isinstance(settings, AdaptSettings):
            raise TypeError('settings must be an AdaptSettings')
        if settings.mode == 'off':
            raise ValueError("adapt.mode 'off' builds no Adaptation")
        tables = loop_tables(settings)
        old = self._s
        period = 1.0 / settings.rate
        self._s = settings
        self.tables = tables
        self.period = period
        estimator = self._estimator
        key = (settings.robot_time_constant, settings.delay, settings.rate,
               settings.forgetting_time, settings.max_uncertainty, settings.min_stiffness,
               settings.max_stiffness, tables.band_frequency, tables.dither_frequency)
        if estimator is None or old is None or key != self._estimator_key:
            initial = estimator.value if estimator is not None else settings.stiffness
            new = StiffnessEstimator(
                settings.robot_time_constant, settings.delay, period, initial=initial,
                min_stiffness=settings.min_stiffness, max_stiffness=settings.max_stiffness,
                forgetting_time=settings.forgetting_time,
                max_uncertainty=settings.max_uncertainty,
                band_frequency=tables.band_frequency, band_q=_BAND_Q,
                dither_frequency=tables.dither_frequency)
            if estimator is not None:
                new.start(estimator._v)
            self._estimator = new
            self._estimator_key = key
        est = self._estimator
        self._observer = OscillationObserver(
            tables.observer_frequency, _OBSERVER_BANDWIDTH * tables.observer_frequency, period,
            1.0 / _band_gain(est._b0, est._a1, est._a2, tables.observer_frequency, period))
        self._ripple = OscillationObserver(
            tables.dither_frequency, _DITHER_BANDWIDTH * tables.dither_frequency, period,
            1.0 / _band_gain(est._b0, est._a1, est._a2, tables.dither_frequency, period))
        self._down = math.exp(-settings.scale_rate_down * period)
        self._up = math.exp(settings.scale_rate_up * period)
        self._relax = math.exp(_RELAX * settings.scale_rate_up * period)
        self._speed_gain = 1.0 - math.exp(-period / SPEED_TIME_CONSTANT)
        self._k_warn = settings.stiffness * tables.gain_margin / settings.min_gain_margin
        self._dither_on = settings.dither_amplitude > 0.0 and settings.force_setpoint > 0.0
        self._ripple_target = settings.dither_ripple * settings.force_setpoint
        cap = settings.dither_amplitude
        accel_cap = 0.5 * settings.max_acceleration / tables.dither_frequency
        self._dither_max = min(cap, accel_cap)
        self._dither_gain = _DITHER_GAIN * period * _REGULATE_EVERY
        self._rotate = cmath.exp(1j * tables.dither_frequency * period)
        self._dither_settle = _DITHER_SETTLE / (_DITHER_BANDWIDTH * tables.dither_frequency
                                                * period)
        if old is None:
            self._phase = 1.0 + 0.0j
            self._amp = 0.0
            self._in_contact = False
            self._settle = 0
        if settings.mode != 'schedule':
            self._backoff = 1.0
        self._law_settings = None   # re-read the law's configured gains at the next step

    @property
    def settings(self):
        """The :class:`AdaptSettings`."""
        return self._s

    @property
    def mode(self):
        """``'monitor'`` or ``'schedule'``."""
        return self._s.mode

    @property
    def estimator(self):
        """The :class:`~forcectl_ros.runtime.stiffness.StiffnessEstimator`."""
        return self._estimator

    @property
    def stiffness_estimate(self):
        """Published estimate ``K_hat`` [N/m]."""
        return self._estimator.value

    @property
    def gain_scale(self):
        """Scale applied to all gains [-] (1 unless scheduling)."""
        return self._scale if self._s.mode == 'schedule' else 1.0

    @property
    def speed_factor(self):
        """
        Factor on ``task.tangential_velocity`` [-].

        With ``adapt.scale_speed`` in ``schedule`` it follows the gain scale, at most 1
        (two first-order stages, :data:`SPEED_TIME_CONSTANT`): the ramp's error
        ``slope v / (kp s)`` and the slow sine's ``A w / (kp s)`` stay those of the designed
        loop on any stiffness the schedule follows.  With ``adapt.scale_speed`` switched off
        it returns to 1 the same way; outside ``schedule`` it is 1.
        """
        return self._speed if self._s.mode == 'schedule' else 1.0

    @property
    def warning(self):
        """
        ``''`` or why the adaptation warns (a low live gain margin, incipient oscillation).

        The text does not change while the cause lasts (the figures are separate keys).
        """
        if self._low_margin:
            return f'live gain margin below design.min_gain_margin {self._s.min_gain_margin:g}'
        if self._observer_high:
            return 'incipient oscillation at the phase-crossover frequency'
        return ''

    def gain_margin_live(self):
        """Gain margin of the running gains at ``K_hat`` [-]."""
        factor = self._estimator.value * self.gain_scale / self._s.stiffness
        return self.tables.gain_margin / factor

    def phase_margin_live(self):
        """Phase margin of the running gains at ``K_hat`` [deg] (table lookup)."""
        factor = self._estimator.value * self.gain_scale / self._s.stiffness
        return self.tables.phase_margin(factor)

    # ----------------------------------------------------------- per sample
    def start(self, command=0.0):
        """Restart the robot model at ``command`` [m/s] (switched on mid-run, stamp jump)."""
        self._estimator.start(command)
        self._observer.reset()
        self._ripple.reset()
        self._in_contact = False
        self.dither = 0.0

    def _event(self, time, kind, message):
        self._events.append(AdaptationEvent(float(time), kind, message))
        if len(self._events) > 100:
            del self._events[:-100]

    @property
    def has_events(self):
        """True while :meth:`drain_events` has something to return."""
        return bool(self._events)

    @property
    def observer_amplitude(self):
        """Force amplitude at the phase-crossover frequency [N] (the stability observer)."""
        return self._observer.amplitude

    @property
    def dither_amplitude(self):
        """Current dither velocity amplitude [m/s] (0 when off or out of contact)."""
        return self._amp if self._dither_on and self._in_contact else 0.0

    def drain_events(self):
        """Return the events since the last call (oldest first) and forget them."""
        out = self._events
        self._events = []
        return out

    def step(self, law, force, command, dt, contact, time):
        """
        Take one sample after the command is decided; set the next sample's gains and dither.

        Parameters
        ----------
        law : ForceControlLaw
            The supervised law (its configured gains are scale 1).
        force : float
            Raw accepted, tared pressing force of the sample [N].
        command : float
            Normal velocity command sent [m/s].
        dt : float
            The sample's ``dt`` [s].
        contact : bool
            In contact with the raw force above the contact threshold.
        time : float
            Stamp [s] (for the events).
        """
        s = self._s
        est = self._estimator
        calm = self._observer.amplitude < _RELAX * s.observer_threshold
        resets = est.dither_resets
        est.observe(force, command, dt, contact, contact and calm and self.dither != 0.0)
        if est.dither_resets != resets and est.dither_step < 1.0:
            # The lock-in saw the surface get softer: the same dither now makes a ripple
            # at least dither_step times smaller; the model's amplitude at the lock-in's new
            # estimate if that is more (the measured ripple would take a second to get there).
            self._amp = min(self._dither_max, max(self._amp / max(est.dither_step, 0.1),
                                                  self._dither_target()))
        if contact:
            if not self._in_contact:
                self._in_contact = True
                self._observer.reset()
                self._ripple.reset()
                self._settle = 0
                self._amp = self._dither_target()
            y = est.band_output
            amplitude = self._observer.feed(y)
            if self._dither_on:
                self._regulate_dither(y)
        else:
            if self._in_contact:
                self._in_contact = False
                self._observer.reset()
                self._ripple.reset()
            amplitude = 0.0
            self.dither = 0.0
        self._observe_oscillation(amplitude, time)
        schedule = s.mode == 'schedule'
        if schedule:
            self._schedule(law)
            # with adapt.scale_speed the speed follows the scale through two first-order
            # stages; switched off, it returns to the task speed the same way (no step of
            # the surface's rate)
            target = (self._scale if self._scale < 1.0 else 1.0) if s.scale_speed else 1.0
            if target != self._speed or self._speed_mid != target:
                g = self._speed_gain
                self._speed_mid += g * (target - self._speed_mid)
                self._speed += g * (self._speed_mid - self._speed)
                if abs(target - self._speed) < 1e-9 and abs(target - self._speed_mid) < 1e-9:
                    self._speed = self._speed_mid = target
        self._check_margin(time, schedule)

    def _dither_target(self):
        # The amplitude that makes the ripple target on the stiffness the lock-in measures
        # (the published estimate until it has measured one) with the running gains.
        est = self._estimator
        k = est.dither_estimate
        if not (k > 0.0 and math.isfinite(k)):
            k = est.value
        k = min(est.max_stiffness, max(est.min_stiffness, k))
        per = self.tables.ripple_per_velocity(k, self.gain_scale, self._s.stiffness)
        return min(self._dither_max, self._ripple_target / per) if per > 0.0 else 0.0

    def _dither_cap(self):
        # _CAP times the model's amplitude on the stiffer of the trusted estimate and the
        # lock-in's (a held, untrusted estimate after a decrease does not cap the dither
        # that is to refresh it).
        est = self._estimator
        k = est.dither_estimate
        if not (k > 0.0 and math.isfinite(k)):
            k = est.value
        if est.trusted and est.value > k:
            k = est.value
        k = min(est.max_stiffness, max(est.min_stiffness, k))
        per = self.tables.ripple_per_velocity(k, self.gain_scale, self._s.stiffness)
        return min(self._dither_max, _CAP * self._ripple_target / per) if per > 0.0 \
            else self._dither_max

    def _regulate_dither(self, y):
        # The model's amplitude first, then the measured ripple holds it at the target
        # (corrected every _REGULATE_EVERY samples).
        ripple = self._ripple.feed(y)
        amp = self._amp
        if amp <= 0.0:               # switched on in contact: start from the model
            amp = self._amp = self._dither_target()
        settle = self._settle = self._settle + 1
        if settle % _REGULATE_EVERY == 0:
            if settle > self._dither_settle:
                error = math.log(self._ripple_target / max(ripple, 0.05 * self._ripple_target))
                amp *= math.exp(self._dither_gain * max(-1.0, min(1.0, error)))
            if self._estimator.restarting and ripple < self._ripple_target:
                # The lock-in restarted on a softer surface: at least the model's amplitude at
                # its estimate while the ripple is below the target (the regulator alone
                # would take a second to raise it there).
                target = self._dither_target()
                if amp < target:
                    amp = target
            # A trusted increase of the estimate caps the amplitude at once (the measured
            # ripple would take about a second to bring it down on the stiffer part).
            cap = self._dither_cap()
            if amp > cap:
                amp = cap
            self._amp = amp
        phase = self._phase * self._rotate
        self._phase = phase
        self.dither = amp * phase.imag

    def _observe_oscillation(self, amplitude, time):
        threshold = self._s.observer_threshold
        if amplitude > threshold:
            if not self._observer_high or time - self._last_fire >= OBSERVER_REFIRE:
                self._observer_high = True
                self._last_fire = time
                self.observer_firings += 1
                self._value_at_fire = self._estimator.value
                if self._s.mode == 'schedule':
                    self._backoff = max(self._backoff * self._s.backoff_factor, 1e-6)
                    self._event(time, 'backoff', (
                        f'incipient oscillation: {amplitude:.2f} N at '
                        f'{self.tables.observer_frequency / (2 * math.pi):.1f} Hz above '
                        f'{threshold:g} N: gains backed off to x{self._backoff:.3g} of the '
                        f'schedule'))
                else:
                    self._event(time, 'observer', (
                        f'incipient oscillation: {amplitude:.2f} N at '
                        f'{self.tables.observer_frequency / (2 * math.pi):.1f} Hz above '
                        f'{threshold:g} N'))
        elif self._observer_high and amplitude < 0.5 * threshold:
            self._observer_high = False
        if self._backoff < 1.0 and amplitude < _RELAX * threshold:
            # Quiet again: relax at scale_rate_up once the estimate has moved since the
            # firing (the schedule has taken over), else four times slower.
            fast = abs(self._estimator.value - self._value_at_fire) > 0.05 * self._value_at_fire
            self._backoff = min(1.0, self._backoff * (self._up if fast else self._relax))

    def _schedule(self, law):
        value = self._estimator.value
        backoff = self._backoff
        settings = law.settings
        scale = self._scale
        if (scale == self._at_target and scale == self._applied and value == self._at_value
                and backoff == self._at_backoff and settings is self._law_settings):
            return     # applied, at the target, and nothing it depends on changed
        self._at_value = value
        self._at_backoff = backoff
        s = self._s
        target = s.reference_stiffness / value * backoff
        target = s.max_scale if target > s.max_scale else (
            s.min_scale if target < s.min_scale else target)
        self._at_target = target
        if target < scale:
            scale = max(target, scale * self._down)
        elif target > scale:
            scale = min(target, scale * self._up)
        self._scale = scale
        applied = self._applied
        # The law's gains follow in steps of at most 0.2 % (and exactly at the target): a
        # set_gains per sample while the scale slews would cost more than the rest.
        if settings is not self._law_settings or (scale != applied and (
                scale == target or abs(scale - applied) > 0.002 * applied)):
            self._law_settings = settings
            self._applied = scale
            law.set_gains(settings.kp * scale, settings.kd * scale, settings.ki * scale)

    def _check_margin(self, time, schedule):
        est = self._estimator
        product = est.value * (self._scale if schedule else 1.0)
        low = product > self._k_warn
        if low != self._low_margin:
            self._low_margin = low
            margin = self.gain_margin_live()
            if low:
                self._event(time, 'low_margin', (
                    f'live gain margin {margin:.2f} below design.min_gain_margin '
                    f'{self._s.min_gain_margin:g} at the stiffness estimate {est.value:.0f} N/m'))
            else:
                self._event(time, 'margin_ok', (
                    f'live gain margin {margin:.2f} back above design.min_gain_margin '
                    f'{self._s.min_gain_margin:g} (stiffness estimate {est.value:.0f} N/m)'))

    def release(self, law):
        """Give the law its configured gains back (leaving ``schedule``), bumplessly."""
        settings = law.settings
        if self._applied is not None and self._applied != 1.0:
            law.set_gains(settings.kp, settings.kd, settings.ki)
        self._applied = None
        self._law_settings = None
        self._scale = 1.0
        self._speed = self._speed_mid = 1.0
        self._backoff = 1.0

    # --------------------------------------------------------------- status
    def status(self):
        """Return an :class:`AdaptationStatus` snapshot."""
        est = self._estimator
        return AdaptationStatus(
            mode=self._s.mode, stiffness_estimate=est.value, trusted=est.trusted,
            uncertainty=est.uncertainty, raw_estimate=est.raw, gain_scale=self.gain_scale,
            speed_factor=self.speed_factor, backoff=self._backoff,
            gain_margin_live=self.gain_margin_live(),
            phase_margin_live=self.phase_margin_live(),
            observer_amplitude=self._observer.amplitude, dither_amplitude=self.dither_amplitude,
            dither_ripple=self._ripple.amplitude, warning=self.warning,
            observer_firings=self.observer_firings, updates=est.updates)


def attach(supervisor, settings):
    """
    Give ``supervisor`` the adaptation that ``settings`` ask for and return it.

    ``mode 'off'`` detaches any (the law gets its configured gains back) and returns
    ``None``; otherwise the supervisor's adaptation is configured (keeping its
    estimate) or a new one is attached.  Leaving ``schedule`` gives the configured
    gains back bumplessly.

    Parameters
    ----------
    supervisor : forcectl_ros.runtime.supervisor.Supervisor
    settings : AdaptSettings

    Returns
    -------
    Adaptation or None
    """
    adaptation = supervisor.adaptation
    if settings.mode == 'off':
        supervisor.set_adaptation(None)
        return None
    if adaptation is None:
        adaptation = Adaptation(settings)
        supervisor.set_adaptation(adaptation)
        return adaptation
    if adaptation.mode == 'schedule' and settings.mode != 'schedule':
        adaptation.release(supervisor.law)
    adaptation.configure(settings)
    return adaptation
