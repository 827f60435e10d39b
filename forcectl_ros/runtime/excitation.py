"""
The identification experiment that runs inside the controller: bounded excitation, abort, record.

An :class:`Excitation` is started by the supervisor
(:meth:`forcectl_ros.runtime.supervisor.Supervisor.start_excitation`) while it is
enabled and in contact, and driven by it sample by sample, in the ``force_controller``
node and in the offline simulator alike (:func:`run_experiment`).  Each sample it

- turns the unsaturated PID command into the command to send
  (:meth:`Excitation.shape`, called by
  :meth:`forcectl_ros.runtime.control_law.ForceControlLaw.update` before its rate limit
  and saturation, so every command stays within ``command.*`` and the supervisor's
  bounds):

  ``prbs``
      the PID command plus a pseudo-random binary sequence in *displacement*: bits
      ``b = +-1`` of ``identify.bit_time``, the velocity ``A (b[k] - b[k-1]) / 2``
      (``-A``, 0 or ``+A`` for one bit), so the robot steps back and forth by
      ``A T_b`` instead of drifting (the plant integrates the velocity: a PRBS in
      velocity spends the force bound on slow drift the PID fights, this one on the
      fast motion that carries the delay and the lag, 3 to 5 times less
      uncertainty of ``T`` for the same force deviation); a bit that would push the
      force further from ``f_d`` while the filtered force is already more than half of
      ``identify.max_force_deviation`` away is chosen the other way (the command is
      recorded as sent, so the fit is unchanged);
  ``chirp``
      the PID command plus ``A sin(phi(t))``, a logarithmic sweep from
      ``identify.chirp_start_frequency`` to ``identify.chirp_end_frequency``;
  ``relay``
      the PID replaced by ``u0 +- d`` on the sign of the filtered force error
      (hysteresis ``identify.relay_hysteresis``), ``u0`` the command when it started,
      the integral held (Astrom-Hagglund);

- checks the bound: the moment ``|F - f_d|`` (the tared raw force) exceeds
  ``identify.max_force_deviation`` it aborts, and the PID, which kept running under the
  excitation, takes over through the control law's rate limit (bumpless);
- records ``(t, command sent, force, filtered force)``.

The amplitude ``A`` (or ``d``) is ``identify.amplitude``, or with 0 chosen from the
configured loop (:func:`auto_amplitude`) so that the force deviates by about a fifth of
the bound (RMS), and then adapted to the measured deviation every quarter second (the
relay: its amplitude over the first two cycles, then held for the analysis).  The
experiment ends after ``identify.duration`` seconds.
"""

import math
import random
from dataclasses import dataclass, field

import numpy as np

from ..analysis.identification import critical_point
from ..analysis.model import PidGains, Plant, loop_response, robot_response
from ..base.errors import ParameterError
from .control_law import _finite

__all__ = [
    'METHODS',
    'ExcitationSettings',
    'ExcitationRecord',
    'Excitation',
    'auto_amplitude',
    'run_experiment',
]

METHODS = ('prbs', 'chirp', 'relay')
"""Values of ``identify.method``."""

_TARGET_RMS = 0.2         # PRBS/chirp: RMS force deviation as a fraction of the bound
_GUARD = 0.4              # PRBS: a bit pushes back beyond this fraction of the bound
_RELAY_TARGET = 0.3       # relay: true-force amplitude as a fraction of the bound
_ADAPT_WINDOW = 0.25      # [s]
_RELAY_ADAPT_CYCLES = 2
_START_FRACTION = 0.7     # PRBS/chirp start at this fraction of the model's amplitude
_BIT_TIMES = (0.01, 0.02, 0.04, 0.08)   # automatic PRBS bits [s]


@dataclass(frozen=True)
class ExcitationSettings:
    """
    Settings of one identification experiment (``identify.*``).

    Attributes
    ----------
    method : str
        ``'prbs'``, ``'chirp'`` or ``'relay'``.
    duration : float
        Length of the excitation [s], > 0.
    amplitude : float
        PRBS/chirp amplitude ``A`` or relay amplitude ``d`` [m/s], > 0 (resolved:
        :meth:`from_params` computes it when ``identify.amplitude`` is 0).
    adapt : bool
        Adapt the amplitude to the measured force deviation (the automatic amplitude).
    max_force_deviation : float
        Abort when ``|F - f_d|`` exceeds it [N], > 0.
    bit_time : float
        PRBS bit length [s], > 0.
    chirp_start_frequency, chirp_end_frequency : float
        Chirp sweep [Hz], ``0 < start < end``.
    relay_hysteresis : float
        Relay hysteresis on the filtered error [N], >= 0.
    seed : int
        Seed of the PRBS.
    hold_tangential : bool
        Stop the tangential motion during the experiment (the surface under the tool
        stays still).
    max_velocity : float
        Bound of the amplitude [m/s] (``command.max_velocity``).
    """

    method: str = 'prbs'
    duration: float = 5.0
    amplitude: float = 0.01
    adapt: bool = True
    max_force_deviation: float = 5.0
    bit_time: float = 0.01
    chirp_start_frequency: float = 0.5
    chirp_end_frequency: float = 30.0
    relay_hysteresis: float = 0.05
    seed: int = 1
    hold_tangential: bool = True
    max_velocity: float = 0.25

    def __post_init__(self):
        """Check every field (NaN-safe), naming the parameter key."""
        if self.method not in METHODS:
            raise ParameterError('identify.method', f"must be one of {', '.join(METHODS)} "
                                 f'(got {self.method!r})')
        for name in ('duration', 'amplitude', 'max_force_deviation', 'bit_time',
                     'chirp_start_frequency', 'chirp_end_frequency', 'max_velocity'):
            value = getattr(self, name)
            if not (_finite(value) and value > 0.0):
                key = 'command.max_velocity' if name == 'max_velocity' else f'identify.{name}'
                raise ParameterError(key, f'must be > 0 (got {value!r})')
        if not self.chirp_end_frequency > self.chirp_start_frequency:
            raise ParameterError('identify.chirp_end_frequency',
                                 'must be > identify.chirp_start_frequency '
                                 f'(got {self.chirp_end_frequency!r})')
        if not (_finite(self.relay_hysteresis) and self.relay_hysteresis >= 0.0):
            raise ParameterError('identify.relay_hysteresis',
                                 f'must be >= 0 (got {self.relay_hysteresis!r})')

    @classmethod
    def from_params(cls, params, **overrides):
        """
        Build from the parameters, resolving the automatic values.

        ``identify.max_force_deviation`` 0 is 10 % of ``force_setpoint``;
        ``identify.relay_hysteresis`` 0 is 1 % of the deviation bound;
        ``identify.amplitude`` 0 is :func:`auto_amplitude` on the configured loop
        (``plant.*``, ``filter.time_constant``, ``pid.*``, ``control.rate``), adapted online;
        ``identify.bit_time`` 0 is the shortest of 10, 20, 40, 80 ms whose amplitude the
        rate limit ``command.max_acceleration`` reaches within half a bit (the longest
        if none).
        """
        deviation = float(params['identify.max_force_deviation'])
        if deviation == 0.0:
            deviation = 0.1 * float(params['force_setpoint'])
        if not deviation > 0.0:
            raise ParameterError('identify.max_force_deviation',
                                 'must be > 0 (0 = 10 % of force_setpoint, which is 0)')
        method = str(overrides.get('method', params['identify.method']))
        amplitude = float(params['identify.amplitude'])
        adapt = amplitude == 0.0
        max_velocity = float(params['command.max_velocity'])
        max_acceleration = float(params['command.max_acceleration'])
        bit_time = float(params['identify.bit_time'])
        plant = Plant(float(params['plant.robot_time_constant']), float(params['plant.delay']),
                      float(params['plant.stiffness']), float(params['filter.time_constant']))
        gains = PidGains(float(params['pid.kp']), float(params['pid.kd']),
                         float(params['pid.ki']))
        chirp = (float(params['identify.chirp_start_frequency']),
                 float(params['identify.chirp_end_frequency']))
        rate = float(params['control.rate'])

        def model_amplitude(bits):
            return auto_amplitude(plant, gains, method, deviation, bit_time=bits, rate_hz=rate,
                                  chirp=chirp)

        if bit_time == 0.0:
            # the shortest bit whose amplitude the rate limit reaches within half a bit
            for bit_time in _BIT_TIMES:
                a = min(amplitude if not adapt else model_amplitude(bit_time), max_velocity)
                if 2.0 * a / max_acceleration <= bit_time:
                    break
        if adapt:
            amplitude = min(model_amplitude(bit_time), max_velocity)
        hysteresis = float(params['identify.relay_hysteresis'])
        if hysteresis == 0.0:
            hysteresis = 0.01 * deviation
        values = dict(method=method, duration=float(params['identify.duration']),
                      amplitude=amplitude, adapt=adapt, max_force_deviation=deviation,
                      bit_time=bit_time,
                      chirp_start_frequency=float(params['identify.chirp_start_frequency']),
                      chirp_end_frequency=float(params['identify.chirp_end_frequency']),
                      relay_hysteresis=hysteresis, seed=int(params['identify.seed']),
                      hold_tangential=bool(params['identify.hold_tangential']),
                      max_velocity=max_velocity)
        values.update(overrides)
        return cls(**values)


def auto_amplitude(plant, gains, method, max_force_deviation, *, bit_time=0.01,
                   rate_hz=1000.0, chirp=(0.5, 30.0)):
    """
    Return the excitation amplitude that uses the deviation bound on the configured loop.

    PRBS: the RMS deviation of the true force is a fifth of the bound, with the
    closed-loop response to a velocity added to the command, ``K G/(1 + L)``, and the
    spectrum of the displacement PRBS, ``A^2 T_b sinc^2(w T_b/2) sin^2(w T_b/2)``.
    Chirp: the largest steady sine force amplitude over the sweep is half the bound.
    Relay: the limit cycle of the true force has an amplitude of 0.3 times the bound,
    ``d = pi a K_u/4`` with the filtered amplitude ``a`` (describing function on the
    loop's critical point).

    Parameters
    ----------
    plant : Plant
        The configured loop (its stiffness need not be right: the PRBS answer hardly
        depends on it below the loop's bandwidth, where ``K G/(1 + L) ~ 1/Gc``).
    gains : PidGains
    method : str
        ``'prbs'``, ``'chirp'`` or ``'relay'``.
    max_force_deviation : float
        [N].

    Returns
    -------
    float
        [m/s].
    """
    if method == 'relay':
        point = critical_point(plant, rate_hz)
        w_u, k_u = point.ultimate_frequency, point.ultimate_gain
        if not (math.isfinite(w_u) and math.isfinite(k_u) and k_u > 0.0):
            return 0.01
        filtered = _RELAY_TARGET * max_force_deviation / abs(
            1.0 + 1j * w_u * plant.filter_time_constant)
        return math.pi * filtered * k_u / 4.0
    nyquist = math.pi * rate_hz
    omega = np.geomspace(1e-2, nyquist, 4000)
    response = np.abs(plant.stiffness * robot_response(plant, omega)
                      / (1.0 + loop_response(plant, gains, omega)))
    if method == 'chirp':
        low, high = (2.0 * math.pi * f for f in chirp)
        band = (omega >= low) & (omega <= high)
        peak = float(np.max(response[band])) if np.any(band) else float(np.max(response))
        return 0.5 * max_force_deviation / peak
    x = omega * bit_time / 2.0
    # held bits b (+-1, PSD T_b sinc^2), velocity A (b[k] - b[k-1])/2: |1 - e^(-jwT_b)|^2/4
    spectrum = bit_time * np.sinc(x / math.pi) ** 2 * np.sin(x) ** 2
    variance = np.trapezoid(response ** 2 * spectrum, omega) / math.pi
    return _TARGET_RMS * max_force_deviation / math.sqrt(variance)


@dataclass(frozen=True)
class ExcitationRecord:
    """
    What an experiment recorded (one row per sample) and how it ended.

    Attributes
    ----------
    method : str
    status : str
        ``'done'`` (ran its duration), ``'aborted'`` or ``'running'``.
    reason : str
        Why it ended.
    t : ndarray
        Sample time (the supervisor's stamp time) [s].
    command : ndarray
        Normal velocity command sent [m/s].
    force : ndarray
        Tared raw force the controller received [N].
    filtered_force : ndarray
        The control law's filtered force [N].
    setpoint : float
        ``f_d`` [N].
    amplitude : float
        Final amplitude ``A`` or ``d`` [m/s].
    max_deviation : float
        Largest ``|F - f_d|`` seen [N].
    start, end : float
        Times of the first and the last sample [s].
    """

    method: str
    status: str
    reason: str
    t: np.ndarray = field(repr=False)
    command: np.ndarray = field(repr=False)
    force: np.ndarray = field(repr=False)
    filtered_force: np.ndarray = field(repr=False)
    setpoint: float = math.nan
    amplitude: float = math.nan
    max_deviation: float = 0.0
    start: float = math.nan
    end: float = math.nan

    @property
    def samples(self):
        """Number of recorded samples."""
        return len(self.t)


class Excitation:
    """
    One identification experiment, driven sample by sample by the supervisor.

    Parameters
    ----------
    settings : ExcitationSettings

    Notes
    -----
    Call order per sample (the supervisor does it): :meth:`check` (abort on the
    bound), then the law's ``update(..., excitation=self)`` which calls
    :meth:`shape`, then :meth:`record` with the command actually sent.
    :attr:`active` is False once it is done or aborted.
    """

    def __init__(self, settings):
        if not isinstance(settings, ExcitationSettings):
            raise TypeError('settings must be an ExcitationSettings')
        self.settings = settings
        self.status = 'ready'
        self.reason = ''
        self._rng = random.Random(settings.seed)
        self._amplitude = settings.amplitude * (_START_FRACTION if settings.adapt else 1.0)
        self._start = None
        self._now = None
        self._setpoint = math.nan
        self._bias = 0.0
        self._bit = 1.0
        self._velocity = 0.0
        self._next_bit = -math.inf
        self._relay_sign = 1.0
        self._filtered_dev = 0.0
        self._window_start = None
        self._window_sq = 0.0
        self._window_n = 0
        self._cycle_start = None
        self._filter_time_constant = 0.05
        self._cycle_low = math.inf
        self._cycle_high = -math.inf
        self._cycles = 0
        self._max_deviation = 0.0
        self._t, self._u, self._f, self._y = [], [], [], []

    # ----------------------------------------------------------------- state
    @property
    def active(self):
        """True while running."""
        return self.status == 'running'

    @property
    def method(self):
        """``'prbs'``, ``'chirp'`` or ``'relay'``."""
        return self.settings.method

    @property
    def holds_integral(self):
        """The relay replaces the PID: its integral is held."""
        return self.settings.method == 'relay'

    @property
    def amplitude(self):
        """Current amplitude ``A`` or ``d`` [m/s]."""
        return self._amplitude

    def start(self, time, setpoint, command, filter_time_constant=0.05):
        """
        Start at ``time`` [s] around the set-point ``f_d`` [N] and ``command`` [m/s].

        ``command`` is the relay's centre: the PID's steady part (``Kp e + I``: the
        derivative of a noisy force is no level to switch around).
        ``filter_time_constant`` is the law's ``tau_LP`` [s] (the relay's amplitude
        adaptation estimates the true force's swing from the filtered one).

        Raises
        ------
        RuntimeError
            If it already ran (an experiment is used once).
        """
        if self.status != 'ready':
            raise RuntimeError(f'the excitation is {self.status}: start a new one')
        self.status = 'running'
        self._start = float(time)
        self._setpoint = float(setpoint)
        self._bias = float(command) if _finite(command) else 0.0
        self._filter_time_constant = float(filter_time_constant)
        self._window_start = self._start
        self._cycle_start = None

    def abort(self, reason):
        """End now (the PID takes over at the next sample); no effect unless running."""
        if self.status == 'running':
            self.status = 'aborted'
            self.reason = reason

    def check(self, time, force):
        """
        Before the law's update: end at the duration, abort beyond the deviation bound.

        Parameters
        ----------
        time : float
            Sample time [s].
        force : float
            Tared raw force [N].

        Returns
        -------
        bool
            Still active (shape this sample).
        """
        if self.status != 'running':
            return False
        s = self.settings
        self._now = time
        if time - self._start >= s.duration - 1e-9:
            self.status = 'done'
            self.reason = f'{s.method} excitation ran {s.duration:g} s'
            return False
        deviation = abs(force - self._setpoint)
        if deviation > self._max_deviation:
            self._max_deviation = deviation
        if not deviation <= s.max_force_deviation:
            self.abort(f'force {force:.2f} N is {deviation:.2f} N from the set-point '
                       f'{self._setpoint:g} N, beyond identify.max_force_deviation '
                       f'{s.max_force_deviation:g} N')
            return False
        if s.adapt and s.method != 'relay':
            self._window_sq += (force - self._setpoint) ** 2
            self._window_n += 1
            if time - self._window_start >= _ADAPT_WINDOW and self._window_n:
                rms = math.sqrt(self._window_sq / self._window_n)
                target = _TARGET_RMS * s.max_force_deviation
                factor = min(1.3, max(0.6, target / rms)) if rms > 0.0 else 1.3
                self._amplitude = min(s.max_velocity, self._amplitude * factor)
                self._window_start = time
                self._window_sq = 0.0
                self._window_n = 0
        return True

    def shape(self, raw, error):
        """
        Return the command to send in place of the unsaturated PID command ``raw``.

        Parameters
        ----------
        raw : float
            PID command [m/s].
        error : float
            ``f_d - f_filtered`` of this sample [N].
        """
        s = self.settings
        now = self._now
        self._filtered_dev = -error
        if s.method == 'relay':
            h = s.relay_hysteresis
            if error > h:
                sign = 1.0
            elif error < -h:
                sign = -1.0
            else:
                sign = self._relay_sign
            if sign > 0.0 > self._relay_sign:
                self._relay_cycle(now)
            self._relay_sign = sign
            return self._bias + sign * self._amplitude
        if s.method == 'chirp':
            elapsed = now - self._start
            f0, f1 = s.chirp_start_frequency, s.chirp_end_frequency
            rate = math.log(f1 / f0) / s.duration
            phase = 2.0 * math.pi * f0 * math.expm1(rate * elapsed) / rate
            return raw + self._amplitude * math.sin(phase)
        if now >= self._next_bit:
            self._next_bit = now + s.bit_time - 1e-9
            bit = 1.0 if self._rng.random() < 0.5 else -1.0
            guard = _GUARD * s.max_force_deviation
            if self._filtered_dev > guard:
                bit = -1.0          # no step into the surface (pressing more)
            elif self._filtered_dev < -guard:
                bit = 1.0
            self._velocity = 0.5 * (bit - self._bit)
            self._bit = bit
        return raw + self._velocity * self._amplitude

    def _relay_cycle(self, now):
        # A rising switch ends a cycle: adapt d over the first cycles, then hold it.
        s = self.settings
        if self._cycle_start is not None and s.adapt and self._cycles < _RELAY_ADAPT_CYCLES:
            half = 0.5 * (self._cycle_high - self._cycle_low)
            period = now - self._cycle_start
            if half > 0.0 and period > 0.0:
                # the true force swings |1 + j w tau_LP| times the filtered force
                swing = half * abs(1.0 + 2j * math.pi / period * self._filter_time_constant)
                target = _RELAY_TARGET * s.max_force_deviation
                factor = min(2.0, max(0.5, target / swing))
                self._amplitude = min(s.max_velocity, self._amplitude * factor)
        if self._cycle_start is not None:
            self._cycles += 1
        self._cycle_start = now
        self._cycle_low = math.inf
        self._cycle_high = -math.inf

    def record(self, time, command, force, filtered):
        """Record one sample (after the supervisor bounded the command)."""
        self._t.append(time)
        self._u.append(command)
        self._f.append(force)
        self._y.append(filtered)
        if self.settings.method == 'relay':
            if filtered < self._cycle_low:
                self._cycle_low = filtered
            if filtered > self._cycle_high:
                self._cycle_high = filtered

    def result(self):
        """Return the :class:`ExcitationRecord` so far."""
        t = np.array(self._t, dtype=float)
        status = 'running' if self.status == 'running' else self.status
        return ExcitationRecord(
            method=self.settings.method, status=status, reason=self.reason, t=t,
            command=np.array(self._u, dtype=float), force=np.array(self._f, dtype=float),
            filtered_force=np.array(self._y, dtype=float), setpoint=self._setpoint,
            amplitude=self._amplitude, max_deviation=self._max_deviation,
            start=float(t[0]) if len(t) else math.nan,
            end=float(t[-1]) if len(t) else math.nan)


def run_experiment(params, *, settle=0.3, after=0.2, excitation=None, **overrides):
    """
    Run the experiment offline: the supervised simulation the node's ``~/identify`` runs.

    Steady contact at ``force_setpoint`` on the configured surface (the plant simulator
    with ``plant.*``, ``sensor.*``), the supervisor enabled; the excitation starts
    ``settle`` seconds after contact and the run goes on ``after`` seconds past its
    duration (the PID taking over).

    Parameters
    ----------
    params : ParameterSet
        All parameters (the sim plant's and the controller's).
    settle, after : float
        [s].
    excitation : Excitation, optional
        Default ``Excitation(ExcitationSettings.from_params(params, **overrides))``.

    Returns
    -------
    (SimulationResult, ExcitationRecord)
    """
    from .plant import Surface
    from .simulation import Scenario, simulate

    if excitation is None:
        excitation = Excitation(ExcitationSettings.from_params(params, **overrides))
    f_d = float(params['force_setpoint'])
    v_y = float(params['task.tangential_velocity'])
    duration = settle + excitation.settings.duration + after
    scenario = Scenario(name='identify', duration=duration, setpoint=f_d, initial_force=f_d,
                        surface=Surface.from_params(params), tangential_velocity=v_y,
                        y0=0.0, onset=0.0, period=math.nan)
    result = simulate(params, scenario, supervised=True, excitation=excitation,
                      excitation_start=settle)
    return result, excitation.result()

