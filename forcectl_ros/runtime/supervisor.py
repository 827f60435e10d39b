"""
Safety supervisor around the force control law: a pure state machine, no clock.

States ``'disabled' | 'approach' | 'contact' | 'fault'``; faults
``'sensor_timeout' | 'bad_samples' | 'over_force' | 'oscillation' |
'frame_mismatch' | 'no_contact' | 'pulling_force'``.  Every time is passed in as
float seconds: the header stamp of a sample (``dt`` is the difference of stamps)
and the receive time (the node's steady clock, for the stale-sensor watchdog and
the retract).  Given the same samples, stamps, receive times and calls, it does
the same thing, in the node and in the offline simulator.

Behaviour
---------
- Disabled (the start) or before the first sample: only zero commands.  The law's
  filter starts at the first accepted sample (and again at the first fresh sample
  after a ``sensor_timeout`` clears), not at 0 N: a controller started with the tool
  already pressing reads the force it has, not a step from 0 N it would push against.
- Stale sensor: no sample *fed the watchdog* for ``safety.wrench_timeout``
  (receive time; checked by :meth:`Supervisor.on_tick` and by every sample that
  does not feed it) -> fault ``sensor_timeout``, zero command; cleared by the next
  sample that feeds it, or only by :meth:`reset` when
  ``safety.latch_sensor_timeout``.  Only accepted samples whose stamp continues the
  timeline feed it (:attr:`Supervisor.watchdog_time`): a stream of dropped, bad or
  lone far-jumping samples never keeps a stale command alive.
- Non-finite samples or ``|f| > safety.sensor_range``: dropped and counted;
  ``safety.max_bad_samples`` in a row -> fault ``bad_samples`` (latched).
- Stamps (a sensor clock can lie: zero, far future, stepped back, frozen,
  creeping, NaN, switched to another clock).  An unstamped sample (``stamp=None``)
  is timed by its receive time, a time base of its own that is never compared
  with header stamps.  A sample is accepted when its stamp is after the last
  accepted one by at least 1 % of ``1/control.rate`` on the same base (anything
  less, duplicates and frozen or creeping clocks included, is no step); otherwise
  it is dropped and counted, so ``dt > 0`` always reaches the law.  When
  ``max(2, safety.max_bad_samples)`` dropped samples in a row advance regularly
  among themselves (steps between that minimum and ``wrench_timeout``) on a clock
  of their own -- a clock stepped back, a stream behind one far-future stamp,
  stamps that turned zero, another clock -- the timeline re-anchors on them (a
  discontinuity, ``status().reanchors``).  A stream that advances on no clock
  (frozen, NaN, random) re-anchors never and trips ``sensor_timeout``.
- Stamp discontinuity: a forward stamp step larger than ``wrench_timeout`` (a
  sensor clock step, a driver restart, the first sample after a silence) or a
  re-anchor is not elapsed time.  The law gets ``dt = min(1/control.rate,
  wrench_timeout)`` for its filter, integral and rate limit, its derivative
  restarts (no kick), the tangential rate limit uses the same ``dt``, and the
  supervisor's own timers (contact timeout, oscillation windows) run on the
  stamps minus the skipped time.  A forward jump feeds the watchdog only once the
  next sample continues from it (a lone far-future stamp is an outlier until
  then).  Counted in ``status().discontinuities``.
- Over-force: the filtered force plus a positive tare bias
  (:attr:`Supervisor.judged_force`) above the limit (``safety.force_limit``, 0 =
  2 * f_d, never above ``safety.max_force``), or the raw force (plus that bias)
  above it for one filter time constant's worth of samples in a row (counted in
  samples, so a stamp clock that crawls and slows the filter cannot slow this
  backstop) -> fault ``over_force`` (latched),
  zero command, optionally a bounded retract at ``-safety.retract_velocity`` for
  ``safety.retract_time`` (reached at ``command.max_acceleration`` on the receive
  clock).  :meth:`reset` refuses while that force is still above the limit.
- Pulling force: enabled and the filtered force below ``-safety.pull_force_limit``
  -> fault ``pulling_force`` (latched): pressing was expected, the sensor sign
  (``force_sign``) or axis (``axis.normal``) is wrong.
- No contact: the approach travel (:attr:`Supervisor.approach_travel`) since contact
  was last confirmed by the force (in ``contact`` with the raw force at or above
  ``contact_threshold``): the commanded normal velocity integrated over the stamps and,
  separately, over the receive clock (each command for as long as it stood, until the
  next one: through a stall, dropped samples, a stamp jump or a crawling stamp clock, up
  to the watchdog's stop), whichever is larger, starting at the travel the robot had
  not executed yet when the force confirmed contact (a model robot: ``plant.delay``,
  then the lag ``plant.robot_time_constant``); signed (a retract counts back), kept
  across disable/enable and resets; above ``safety.max_approach_distance`` (at most
  ``safety.max_force / plant.stiffness``) -> fault ``no_contact`` (latched; judged on
  each sample without confirmed contact and on each :meth:`Supervisor.on_tick`;
  :meth:`reset` and :meth:`enable` refuse until the limit is raised).  A sensor on the
  wrong axis reads nothing: the approach would push without bound.
- Tare: refused in a fault, in contact and while the raw force is above
  ``contact_threshold``; abandoned when force comes while averaging.
- Contact: after enable (and after a reset) the state is ``approach``
  (tangential 0, integral frozen, ``|v| <= safety.approach_velocity``) until
  both the filtered and the raw (accepted, tared) force exceed
  ``contact_threshold + contact_hysteresis``; in ``contact`` the tangential
  velocity is ``task.tangential_velocity``; the raw force (or the filtered
  force) below ``contact_threshold`` for ``contact_timeout`` (stamps) ->
  ``approach``.  The raw criterion reacts to a surface that drops away
  without the filter's lag (tau_LP = 50 ms needs ~160 ms to fall from 50 N to
  2 N); while the raw force is below the threshold in contact the approach
  bound and the integral freeze apply at once (the state is still
  ``contact`` until the timeout), so the tool never runs into free space at
  the PID's speed.
- Oscillation: in contact, the peak ``|e|`` of consecutive windows of
  ``safety.oscillation_window`` (stamps) is tracked with the number of sign
  changes of ``e`` (hysteresis ``0.2 * oscillation_threshold``).  The fault
  ``oscillation`` (latched) trips when both windows oscillate (>= 2 and >= 1
  crossings of the previous window's mean error) and either the window's peak exceeds
  ``safety.oscillation_threshold`` and is at least 0.9 times the previous
  window's (rising or sustained), or the command swings between the two
  saturations (a saturated limit cycle; see :class:`OscillationDetector`).
  A decaying step response or a steady offset never trips.
- :meth:`reset` refuses while the cause of the fault is still there (over-force,
  stale or bad samples, a pulling force, an exhausted approach); the reason says
  so.

Command bounds (what the property tests check)
----------------------------------------------
Every command is finite with ``|normal|, |tangential| <= command.max_velocity``
(``<= safety.approach_velocity`` in approach, 0 when disabled, before the
first sample and in fault except the optional retract, ``-retract_velocity <=
normal <= 0``).  Between two consecutive commands of :meth:`on_sample` a
change is either within ``command.max_acceleration * dt`` (``dt`` the stamp
difference, ``min(1/control.rate, wrench_timeout)`` after a stamp
discontinuity) or a slow-down: the same sign (or zero) and a smaller magnitude.
A stop or a tightened bound is immediate because standing still is always safe
(a stale sensor cannot wait for samples to ramp down).  A non-zero command is
never given more than ``wrench_timeout`` after the newest sample that fed the
watchdog.

The per-sample path
-------------------
:meth:`Supervisor.on_sample` is, in order: value check, stamp judgement
(:meth:`Supervisor._judge_stamp`), watchdog feed, tare, travel, the law's update under the
state's bound, the protections (``_supervise``: over-force, pulling force, contact entry or
loss, oscillation, approach travel), then the command under the state's bounds.  A hook
that changes the command in contact (an identification excitation, a gain schedule) belongs
in the law's update or right after it, before ``_supervise``, so every protection judges it.
"""

import math
from collections import deque
from dataclasses import dataclass, field

from ..base.errors import ParameterError
from .control_law import _finite

__all__ = [
    'STATES',
    'FAULTS',
    'SafetySettings',
    'Command',
    'Transition',
    'SupervisorStatus',
    'OscillationDetector',
    'Supervisor',
]

STATES = ('disabled', 'approach', 'contact', 'fault')
"""Supervisor states."""

FAULTS = ('sensor_timeout', 'bad_samples', 'over_force', 'oscillation', 'frame_mismatch',
          'no_contact', 'pulling_force')
"""Fault names."""

_SUSTAIN = 0.9
_HYSTERESIS = 0.1
_TIME_TOLERANCE = 1e-9
"""Slack [s] on the contact timeout: stamps like ``(ns - ns0) / 1e9`` differ in the last bits."""
_MIN_STEP_FRACTION = 0.01
"""A stamp step below this fraction of ``1/control.rate`` is no step (a frozen clock)."""
_HEADER = 'header'
_RECEIVE = 'receive'
"""Time bases of a stamp: the sample's header, or the receive time of an unstamped sample."""


@dataclass(frozen=True)
class SafetySettings:
    """
    Settings of the :class:`Supervisor` (from the ``safety.*`` parameters and a few others).

    Attributes
    ----------
    wrench_timeout : float
        Stale-sensor time [s], > 0.
    latch_sensor_timeout : bool
        Keep ``sensor_timeout`` until :meth:`Supervisor.reset`.
    sensor_range : float
        Samples with ``|f|`` above it are dropped [N], > 0.
    max_bad_samples : int
        Consecutive dropped samples that raise ``bad_samples``, >= 1.
    force_limit : float
        Over-force limit [N]; 0 = 2 * the law's current set-point.
    retract_velocity, retract_time : float
        Bounded retract after over-force [m/s], [s]; 0 = off.
    contact_threshold, contact_timeout, contact_hysteresis : float
        Contact-loss detection [N], [s], [N].
    approach_velocity : float
        Normal speed bound in approach [m/s], > 0.
    oscillation_window, oscillation_threshold : float
        Oscillation detector window [s] and envelope threshold [N], > 0.
    tangential_velocity : float
        Tangential speed in contact [m/s], >= 0.
    max_velocity, max_acceleration : float
        Command saturation [m/s] and rate limit [m/s^2], > 0.
    sample_period : float
        Nominal sample period ``1/control.rate`` (``dt`` of the first sample) [s].
    tare_samples : int
        Samples averaged by a tare, >= 1.
    max_force : float
        Absolute force ceiling [N] (``safety.max_force``): the over-force limit never
        exceeds it; ``force_setpoint`` must stay below it (:meth:`from_params`).
    pull_force_limit : float
        Filtered pulling force [N] beyond which ``pulling_force`` latches, > 0.
    max_approach_distance : float
        Commanded travel toward the surface without contact [m] after which
        ``no_contact`` latches, > 0.
    stiffness : float
        Modelled surface stiffness [N/m] (``plant.stiffness``; 0 = unknown): the travel
        limit is at most ``max_force / stiffness``, so an approach the sensor does not see
        pushes at most the force ceiling into the surface.
    robot_time_constant, delay : float
        Modelled robot velocity lag tau [s] and transport delay T [s]
        (``plant.robot_time_constant``, ``plant.delay``), >= 0: the travel since the last
        confirmed contact starts at the commanded travel the robot has not executed yet
        (the commands of the last T plus ``tau`` times the modelled robot velocity).
    """

    wrench_timeout: float = 0.05
    latch_sensor_timeout: bool = False
    sensor_range: float = 2000.0
    max_bad_samples: int = 10
    force_limit: float = 0.0
    retract_velocity: float = 0.0
    retract_time: float = 0.0
    contact_threshold: float = 2.0
    contact_timeout: float = 0.05
    contact_hysteresis: float = 2.0
    approach_velocity: float = 0.01
    oscillation_window: float = 0.5
    oscillation_threshold: float = 5.0
    tangential_velocity: float = 0.01
    max_velocity: float = 0.25
    max_acceleration: float = 5.0
    sample_period: float = 0.001
    tare_samples: int = 100
    max_force: float = 200.0
    pull_force_limit: float = 5.0
    max_approach_distance: float = 0.01
    stiffness: float = 0.0
    robot_time_constant: float = 0.05
    delay: float = 0.008

    def __post_init__(self):
        """Check every field (NaN-safe), including the physical bounds of the protections."""
        positive = ('wrench_timeout', 'sensor_range', 'contact_timeout', 'approach_velocity',
                    'oscillation_window', 'oscillation_threshold', 'max_velocity',
                    'max_acceleration', 'sample_period', 'max_force', 'pull_force_limit',
                    'max_approach_distance')
        nonnegative = ('force_limit', 'retract_velocity', 'retract_time', 'contact_threshold',
                       'contact_hysteresis', 'tangential_velocity', 'stiffness',
                       'robot_time_constant', 'delay')
        for name in positive:
            value = getattr(self, name)
            if not (_finite(value) and value > 0.0):
                raise ParameterError(self._key(name), f'must be > 0 (got {value!r})')
        for name in nonnegative:
            value = getattr(self, name)
            if not (_finite(value) and value >= 0.0):
                raise ParameterError(self._key(name), f'must be >= 0 (got {value!r})')
        for name in ('max_bad_samples', 'tare_samples'):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ParameterError(self._key(name), f'must be an integer >= 1 (got {value!r})')
        for name in ('approach_velocity', 'retract_velocity', 'tangential_velocity'):
            if getattr(self, name) > self.max_velocity:
                raise ParameterError(self._key(name), 'must be <= command.max_velocity '
                                     f'(got {getattr(self, name)!r})')
        # A watchdog faster than two control periods trips between two healthy samples.
        if not self.wrench_timeout >= 2.0 * self.sample_period * (1.0 - 1e-12):
            raise ParameterError('safety.wrench_timeout', 'must be >= 2 / control.rate = '
                                 f'{2.0 * self.sample_period:g} s (got {self.wrench_timeout!r})')
        if self.force_limit > self.max_force:
            raise ParameterError('safety.force_limit', f'must be <= safety.max_force '
                                 f'{self.max_force:g} N (got {self.force_limit!r})')
        if self.max_force > self.sensor_range:
            raise ParameterError('safety.max_force', f'must be <= safety.sensor_range '
                                 f'{self.sensor_range:g} N (got {self.max_force!r})')

    @property
    def approach_limit(self):
        """Travel without contact that trips ``no_contact`` [m]: the distance, capped by K."""
        if self.stiffness > 0.0:
            return min(self.max_approach_distance, self.max_force / self.stiffness)
        return self.max_approach_distance

    @staticmethod
    def _key(name):
        if name in ('stiffness', 'robot_time_constant', 'delay'):
            return f'plant.{name}'
        if name == 'tangential_velocity':
            return 'task.tangential_velocity'
        if name in ('max_velocity', 'max_acceleration'):
            return f'command.{name}'
        if name == 'sample_period':
            return 'control.rate'
        if name == 'tare_samples':
            return 'sensor.tare_samples'
        return f'safety.{name}'

    @classmethod
    def from_params(cls, params, **overrides):
        """
        Build from a parameter mapping.

        Reads ``safety.*``, ``task.tangential_velocity``,
        ``command.max_velocity/max_acceleration``, ``control.rate`` and
        ``sensor.tare_samples``; ``overrides`` replace fields.

        Raises
        ------
        ParameterError
            For a bad field, and for ``force_setpoint >= safety.max_force`` (no set-point
            may reach the ceiling).
        """
        values = {name: params[f'safety.{name}'] for name in (
            'wrench_timeout', 'latch_sensor_timeout', 'sensor_range', 'max_bad_samples',
            'force_limit', 'retract_velocity', 'retract_time', 'contact_threshold',
            'contact_timeout', 'contact_hysteresis', 'approach_velocity',
            'oscillation_window', 'oscillation_threshold', 'max_force', 'pull_force_limit',
            'max_approach_distance') if f'safety.{name}' in params}
        values['latch_sensor_timeout'] = bool(values['latch_sensor_timeout'])
        values['max_bad_samples'] = int(values['max_bad_samples'])
        values['tangential_velocity'] = float(params['task.tangential_velocity'])
        values['max_velocity'] = float(params['command.max_velocity'])
        values['max_acceleration'] = float(params['command.max_acceleration'])
        values['sample_period'] = 1.0 / float(params['control.rate'])
        values['tare_samples'] = int(params.get('sensor.tare_samples', 100))
        values['stiffness'] = float(params.get('plant.stiffness', 0.0))
        for name in ('robot_time_constant', 'delay'):
            if f'plant.{name}' in params:
                values[name] = float(params[f'plant.{name}'])
        values.update(overrides)
        settings = cls(**values)
        setpoint = params.get('force_setpoint', 0.0)
        if not setpoint < settings.max_force:
            raise ParameterError('force_setpoint', f'must be < safety.max_force '
                                 f'{settings.max_force:g} N (got {setpoint!r})')
        return settings


@dataclass(frozen=True)
class Command:
    """
    One velocity command to publish.

    Attributes
    ----------
    normal : float
        Normal velocity [m/s], positive into the surface.
    tangential : float
        Tangential velocity [m/s].
    state : str
        Supervisor state after this sample.
    fault : str
        Active fault, ``''`` if none.
    """

    normal: float
    tangential: float
    state: str
    fault: str


@dataclass(frozen=True)
class Transition:
    """
    One state change (log it once, by ``index``).

    Attributes
    ----------
    index : int
        1, 2, ... in order.
    time : float
        Time of the call that caused it [s] (receive time or ``now``).
    from_state, to_state : str
        States before and after.
    fault : str
        Fault after the change (``''`` if none).
    reason : str
        Human-readable cause.
    """

    index: int
    time: float
    from_state: str
    to_state: str
    fault: str
    reason: str


@dataclass(frozen=True)
class SupervisorStatus:
    """
    Snapshot for diagnostics.

    Attributes
    ----------
    state, fault, reason : str
        Current state, fault (``''`` if none) and the reason text.
    enabled : bool
    samples, dropped_bad, dropped_stamp, timeouts : int
        Samples received, dropped as non-finite/absurd, dropped for their stamp,
        sensor timeouts raised.
    consecutive_bad : int
        Dropped samples in a row now.
    error_rms, error_peak : float
        RMS and peak of ``e`` over the last completed oscillation window in
        contact [N] (``nan`` before one completes).
    filtered_force, force_limit : float
        Law's filtered force and the effective over-force limit [N].
    normal, tangential : float
        Last command [m/s].
    bias : float
        Tare bias subtracted from samples [N].
    tare_pending : int
        Samples still to average for a tare in progress.
    transitions : int
        Number of transitions so far.
    last_transition : Transition or None
    discontinuities : int
        Accepted samples whose stamp step exceeded ``safety.wrench_timeout``
        (handled as one nominal sample period, derivative restarted).
    last_discontinuity : float
        The last such stamp step [s] (``nan`` if none, or across time bases).
    reanchors : int
        Re-anchors of the stamp timeline: ``max(2, safety.max_bad_samples)`` rejected
        samples in a row that advance on a clock of their own (a clock stepped back, a
        stream behind one far-future stamp, stamps that turned zero); counted in
        ``discontinuities`` too.
    approach_travel : float
        Travel toward the surface since contact was last confirmed [m]: the larger of the
        commands integrated over the stamps and over the receive clock, starting at the
        travel the robot still had to execute then (see :class:`Supervisor`).
    tare_result : str
        Outcome of the last tare (``''`` before one).
    adaptation : AdaptationStatus or None
        The stiffness adaptation's snapshot (``None`` with ``adapt.mode: off``).
    """

    state: str
    fault: str
    reason: str
    enabled: bool
    samples: int
    dropped_bad: int
    dropped_stamp: int
    timeouts: int
    consecutive_bad: int
    error_rms: float
    error_peak: float
    filtered_force: float
    force_limit: float
    normal: float
    tangential: float
    bias: float
    tare_pending: int
    transitions: int
    last_transition: Transition = field(default=None)
    discontinuities: int = 0
    last_discontinuity: float = math.nan
    reanchors: int = 0
    approach_travel: float = 0.0
    tare_result: str = ''
    adaptation: object = field(default=None)


class OscillationDetector:
    """
    Growing-oscillation detector on the force error (windows of fixed length).

    Parameters
    ----------
    window : float
        Window length [s] (``safety.oscillation_window``).
    threshold : float
        Envelope amplitude [N] (``safety.oscillation_threshold``).

    Notes
    -----
    A window *oscillates* when ``e`` crosses the previous window's mean error
    (hysteresis ``0.1 threshold``) at least twice in it and at least once in
    the window before.  It trips at the end of an oscillating window when either

    - its peak ``|e|`` exceeds ``threshold`` and is at least 0.9 times the
      previous window's peak (rising or sustained), or
    - the command hit the saturation with alternating signs at least twice in
      it and once in the window before: a saturated limit cycle, which is what
      an unstable loop becomes when the velocity limit caps its growth (the
      filter shrinks the 10 Hz swing of the error it sees below the threshold).

    A decaying response never trips.
    """

    def __init__(self, window, threshold):
        self.window = float(window)
        self.threshold = float(threshold)
        self.hysteresis = _HYSTERESIS * self.threshold
        self.reset()

    def reset(self):
        """Forget every window."""
        self._start = None
        self._peak = 0.0
        self._sumsq = 0.0
        self._count = 0
        self._crossings = 0
        self._sign = 0
        self._reversals = 0
        self._sat_sign = 0
        self._mean = 0.0
        self._sum = 0.0
        self._previous = None
        self.rms = math.nan
        self.peak = math.nan
        self.cause = ''

    def feed(self, error, time, saturated=0):
        """
        Add one sample; return True when it trips.

        Parameters
        ----------
        error : float
            Force error [N].
        time : float
            Sample time [s].
        saturated : int
            +1 / -1 when the command sits at the upper / lower saturation, else 0.
        """
        tripped = False
        if self._start is None:
            self._start = time
        elif time - self._start >= self.window:
            tripped = self._close()
            self._start = time
        magnitude = abs(error)
        if magnitude > self._peak:
            self._peak = magnitude
        self._sumsq += error * error
        self._sum += error
        self._count += 1
        h = self.hysteresis
        deviation = error - self._mean
        if deviation > h and self._sign <= 0:
            if self._sign < 0:
                self._crossings += 1
            self._sign = 1
        elif deviation < -h and self._sign >= 0:
            if self._sign > 0:
                self._crossings += 1
            self._sign = -1
        if saturated and saturated != self._sat_sign:
            if self._sat_sign:
                self._reversals += 1
            self._sat_sign = saturated
        return tripped

    def _close(self):
        peak, crossings, reversals = self._peak, self._crossings, self._reversals
        self.peak = peak
        self.rms = math.sqrt(self._sumsq / self._count) if self._count else math.nan
        if self._count:
            self._mean = self._sum / self._count
        self._sum = 0.0
        previous = self._previous
        self._previous = (peak, crossings, reversals)
        self._peak = 0.0
        self._sumsq = 0.0
        self._count = 0
        self._crossings = 0
        self._reversals = 0
        if previous is None or crossings < 2 or previous[1] < 1:
            return False
        if peak > self.threshold and peak >= _SUSTAIN * previous[0]:
            self.cause = (f'growing force oscillation: error peak {peak:.1f} N '
                          f'(previous window {previous[0]:.1f} N)')
            return True
        if reversals >= 2 and previous[2] >= 1:
            self.cause = (f'saturated limit cycle: {reversals} command saturation reversals, '
                          f'error peak {peak:.1f} N')
            return True
        return False


class Supervisor:
    """
    The safety state machine around a :class:`~forcectl_ros.runtime.control_law.ForceControlLaw`.

    Parameters
    ----------
    law : ForceControlLaw
        The law it drives (its set-point and gains stay the caller's business).
    settings : SafetySettings
    adaptation : forcectl_ros.runtime.adaptation.Adaptation, optional
        Stiffness estimate, live margins and gain schedule, called once per sample
        (:func:`forcectl_ros.runtime.adaptation.attach` sets it from ``adapt.*``);
        ``None`` (``adapt.mode: off``) runs exactly as without it.

    Notes
    -----
    Call :meth:`on_sample` for each force sample (it returns the command to
    publish, or ``None`` for a dropped sample: the previous command stands)
    and :meth:`on_tick` from a timer (watchdog).  Read :meth:`status` for
    diagnostics and :meth:`drain_transitions` to log each change once.
    """

    def __init__(self, law, settings, adaptation=None):
        self._law = law
        self._s = settings
        self._adapt = adaptation
        self._detector = OscillationDetector(settings.oscillation_window,
                                             settings.oscillation_threshold)
        self._enabled = False
        self._state = 'disabled'
        self._fault = ''
        self._reason = 'disabled'
        self._samples = 0
        self._dropped_bad = 0
        self._dropped_stamp = 0
        self._timeouts = 0
        self._consecutive_bad = 0
        self._last_stamp = None
        self._stamp_base = None
        self._candidate = None        # (base, stamp, count) of rejected samples in a run
        self._reanchors = 0
        self._last_receive = None     # receive time of the newest sample that fed the watchdog
        self._unfed = [0, 0, 0]       # since then: dropped for the stamp, bad, stamp jumps
        self._last_raw = None
        self._raw_over = 0            # accepted samples in a row with the raw force over the limit
        self._travel = 0.0            # commanded travel on the stamps (approach bound)
        self._travel_receive = 0.0    # the same on the receive clock
        self._mark = None             # receive time up to which _travel_receive is counted
        self._robot_v = 0.0           # modelled robot velocity [m/s] ...
        self._pending = deque()       # ... and the commands still in its delay [start, end, u]
        self._delayed = 0.0           # their travel [m]
        self._confirmed = False       # the last accepted sample confirmed contact
        self._skipped = 0.0
        self._discontinuities = 0
        self._last_discontinuity = math.nan
        self._below_since = None
        self._raw_below_since = None
        self._fault_time = None
        self._normal = 0.0
        self._tangential = 0.0
        self._bias = 0.0
        self._tare_target = 0
        self._tare_sum = 0.0
        self._tare_count = 0
        self._tare_result = ''
        self._notes = []
        self._transitions = []
        self._transition_count = 0
        self._last_transition = None
        self._excitation = None
        self._detector_hold_until = -math.inf   # stamp time until which the detector rests

    # ------------------------------------------------------------ read-only
    @property
    def law(self):
        """The driven :class:`ForceControlLaw`."""
        return self._law

    @property
    def settings(self):
        """The :class:`SafetySettings`."""
        return self._s

    @property
    def adaptation(self):
        """The stiffness :class:`~forcectl_ros.runtime.adaptation.Adaptation` (or ``None``)."""
        return self._adapt

    def set_adaptation(self, adaptation):
        """
        Attach (or with ``None`` detach) the stiffness adaptation.

        A new one starts its robot model at the current command; one that is
        detached gives the law its configured gains back (bumplessly).
        """
        old = self._adapt
        if old is adaptation:
            return
        if old is not None:
            old.release(self._law)
        if adaptation is not None:
            adaptation.start(self._normal)
        self._adapt = adaptation

    @property
    def state(self):
        """``'disabled'``, ``'approach'``, ``'contact'`` or ``'fault'``."""
        return self._state

    @property
    def fault_name(self):
        """Active fault, ``''`` if none."""
        return self._fault

    @property
    def enabled(self):
        """True between ``enable(True)`` and ``enable(False)``."""
        return self._enabled

    @property
    def bias(self):
        """Tare bias subtracted from every sample [N]."""
        return self._bias

    @property
    def tare_active(self):
        """True while a tare is averaging samples."""
        return self._tare_target > 0

    @property
    def excitation(self):
        """The identification experiment running or last run (``None`` if none)."""
        return self._excitation

    @property
    def force_limit(self):
        """Effective over-force limit [N]: ``force_limit`` (0: 2 f_d), at most ``max_force``."""
        s = self._s
        limit = s.force_limit if s.force_limit > 0.0 else 2.0 * self._law.setpoint
        return min(limit, s.max_force)

    @property
    def judged_force(self):
        """
        The force the over-force latch judges [N]: filtered force plus a positive bias.

        A tare bias lowers the force the PID sees; it never lowers this one, so a bias can
        hide no real force from the latch (and a tare is refused above
        ``safety.contact_threshold`` anyway).
        """
        bias = self._bias
        return self._law.filtered_force + (bias if bias > 0.0 else 0.0)

    @property
    def approach_travel(self):
        """
        Travel toward the surface since contact was last confirmed by the force [m].

        The larger of two integrals of the commanded normal velocity: over the sample
        stamps, and over the receive clock (each command for as long as it stood: until the
        next command, through a scheduling stall, dropped samples or a stamp jump, up to a
        watchdog stop).  Both start, when the force confirms contact, at the commanded
        travel the robot has not executed yet: the commands of the last ``plant.delay``
        plus ``plant.robot_time_constant`` times the velocity of the model robot (delay,
        then a first-order lag, driven by the commands on the receive clock).  This is
        what ``safety.max_approach_distance`` bounds.
        """
        return max(self._travel, self._travel_receive)

    def _account(self, now):
        # The command in force since the mark moved the robot until ``now`` (receive clock):
        # count it, and run the robot model: the commands wait ``delay`` in _pending, then
        # drive a first-order velocity lag (exact for commands held over their spans).
        if not _finite(now):
            return
        mark = self._mark
        if mark is None:
            self._mark = now
            return
        if not now > mark:            # a time already counted (a sample received earlier)
            return
        self._mark = now
        u = self._normal
        travel = u * (now - mark)
        self._travel_receive += travel
        pending = self._pending
        pending.append([mark, now, u])
        delayed = self._delayed + travel
        cutoff = now - self._s.delay
        if pending[0][0] < cutoff:
            tau = self._s.robot_time_constant
            v = self._robot_v
            while pending and pending[0][0] < cutoff:
                segment = pending[0]
                start, end, command = segment
                if end > cutoff:
                    end = cutoff
                    segment[0] = cutoff
                else:
                    pending.popleft()
                delayed -= command * (end - start)
                v = command + (v - command) * math.exp(-(end - start) / tau) if tau > 0.0 \
                    else command
            self._robot_v = v
            if not pending:
                delayed = 0.0
        self._delayed = delayed

    def _remaining_travel(self):
        # Commanded travel the modelled robot has not executed yet [m]: the commands still
        # in the delay plus tau times the velocity it moves at.
        return self._delayed + self._s.robot_time_constant * self._robot_v

    def _restart_travel(self):
        # Contact confirmed by the force: the approach travel restarts at what the robot
        # still has to execute of the commands so far (never credited below zero).
        remaining = max(0.0, self._remaining_travel())
        self._travel = remaining
        self._travel_receive = remaining

    @property
    def watchdog_time(self):
        """
        Receive time [s] of the newest sample that fed the watchdog (``None`` before one).

        Only accepted samples whose stamp continues the timeline (or re-anchors it) feed it:
        a dropped, bad or lone far-jumping sample does not, so a stream of them trips
        ``sensor_timeout`` one ``safety.wrench_timeout`` after the last fresh sample.
        """
        return self._last_receive

    def configure(self, settings):
        """
        Apply new :class:`SafetySettings` keeping the state (bumpless).

        State, fault, tare bias (and a tare in progress), counters, stamps
        and contact timers stay; the oscillation detector starts its windows
        again only if its window or threshold changed.  The new limits hold
        from the next sample on, and the current command is cut at once to
        the new bounds (``command.max_velocity``, the approach bound in
        ``approach``, ``task.tangential_velocity``; a slow-down), so a
        republished command never exceeds them.  Change the law's settings
        with :meth:`ForceControlLaw.configure` (the over-force limit 0 follows
        the law's set-point).

        Parameters
        ----------
        settings : SafetySettings
        """
        if not isinstance(settings, SafetySettings):
            raise TypeError('settings must be a SafetySettings')
        old = self._s
        self._s = settings
        self._abort_excitation('parameters changed')
        if (settings.oscillation_window, settings.oscillation_threshold) != (
                old.oscillation_window, old.oscillation_threshold):
            self._detector = OscillationDetector(settings.oscillation_window,
                                                 settings.oscillation_threshold)
        bound = settings.max_velocity
        if self._state == 'approach':
            bound = min(bound, settings.approach_velocity)
        elif self._state == 'fault':
            bound = min(bound, settings.retract_velocity)
        normal = min(bound, max(-bound, self._normal))
        if normal != self._normal:
            self._normal = normal
            self._law.track(normal)
        tangential = settings.tangential_velocity if self._state == 'contact' else 0.0
        self._tangential = min(tangential, max(-tangential, self._tangential))

    def current_command(self):
        """Return the last command as a :class:`Command` (zero after a stop)."""
        return Command(self._normal, self._tangential, self._state, self._fault)

    # ---------------------------------------------------------- transitions
    def _go(self, state, reason, time, fault=None):
        if fault is not None:
            self._fault = fault
        old = self._state
        self._state = state
        self._reason = reason
        self._transition_count += 1
        record = Transition(self._transition_count, float(time) if _finite(time) else math.nan,
                            old, state, self._fault, reason)
        self._last_transition = record
        self._transitions.append(record)
        if len(self._transitions) > 100:
            del self._transitions[:-100]

    def drain_transitions(self):
        """Return the transitions since the last call (oldest first) and forget them."""
        out = self._transitions
        self._transitions = []
        return out

    def drain_notes(self):
        """Return the events that change no state (tare done or aborted, re-anchors), once."""
        out = self._notes
        self._notes = []
        return out

    def _note(self, text):
        self._notes.append(text)
        if len(self._notes) > 100:
            del self._notes[:-100]

    def _clear_contact_timers(self):
        self._below_since = None
        self._raw_below_since = None

    def _stop(self):
        self._normal = 0.0
        self._tangential = 0.0
        self._law.track(0.0)

    def _trip(self, fault, reason, time):
        if fault not in FAULTS:
            raise ValueError(f'unknown fault {fault!r}; one of {", ".join(FAULTS)}')
        self._raw_over = 0
        self._confirmed = False
        self._account(time)
        self._fault_time = time if _finite(time) else None
        self._clear_contact_timers()
        self._detector.reset()
        self._stop()
        self._abort_excitation(f'fault {fault}: {reason}')
        self._go('fault', reason, time, fault=fault)

    def fault(self, name, reason='', time=None):
        """
        Raise a fault from outside (the node: ``'frame_mismatch'``); zero command.

        The first fault wins: while one is active another is not recorded.

        Parameters
        ----------
        name : str
            One of :data:`FAULTS`.
        reason : str
            Text for the logs and diagnostics.
        time : float, optional
            Node time [s] for the transition record.

        Returns
        -------
        Command
            The zero command to publish.
        """
        if name not in FAULTS:
            raise ValueError(f'unknown fault {name!r}; one of {", ".join(FAULTS)}')
        if not self._fault:
            self._trip(name, reason or name, time)
        return self.current_command()

    def _idle_state(self):
        return 'approach' if self._enabled else 'disabled'

    def enable(self, on, time=None):
        """
        Enable or disable the controller.

        Enabling starts in ``approach`` with the integral cleared (the filter
        keeps its state); it is refused in fault (reset first).  Disabling
        stops at once (zero command).

        Returns
        -------
        (bool, str)
            Success and a message.
        """
        if on:
            if self._fault:
                return False, f'in fault {self._fault}: call reset first'
            if self._enabled:
                return True, f'already enabled ({self._state})'
            if self.approach_travel >= self._s.approach_limit:
                return False, self._travel_text()
            self._account(time)
            self._enabled = True
            self._law.reset(filtered_force=self._law.filtered_force)
            self._detector.reset()
            self._clear_contact_timers()
            self._stop()
            self._go('approach', 'enabled: approach until the force exceeds '
                     f'{self._s.contact_threshold + self._s.contact_hysteresis:g} N', time)
            return True, 'enabled'
        if not self._enabled:
            return True, 'already disabled'
        self._account(time)
        self._enabled = False
        self._stop()
        self._abort_excitation('disabled')
        if not self._fault:
            self._go('disabled', 'disabled', time)
        return True, 'disabled'

    def reset(self, now=None):
        """
        Clear the fault if its cause is gone.

        Parameters
        ----------
        now : float, optional
            Node time [s]; with it a ``sensor_timeout`` reset is refused while
            the sensor is still stale.

        Returns
        -------
        (bool, str)
            Success and the reason.
        """
        fault = self._fault
        if not fault:
            return True, 'no fault'
        s = self._s
        if fault == 'over_force':
            force, limit = self.judged_force, self.force_limit
            if not force <= limit:
                return False, (f'filtered force {force:.1f} N still above the limit '
                               f'{limit:.1f} N')
        if fault == 'sensor_timeout' and now is not None:
            last = self._last_receive
            if last is None or not now - last <= s.wrench_timeout:
                return False, 'force samples are still stale'
        if fault == 'bad_samples' and self._consecutive_bad:
            return False, (f'the samples are still bad ({self._consecutive_bad} in a row); '
                           'reset when good ones come')
        if fault == 'pulling_force' and self._enabled:
            # Disabled, nothing presses: the reset is allowed, so that a sensor that reads
            # below zero at rest can be tared (a tare is refused in a fault).
            force = self._law.filtered_force
            if not force >= -s.pull_force_limit:
                return False, (f'filtered force {force:.1f} N still pulls beyond '
                               f'safety.pull_force_limit {s.pull_force_limit:g} N: check '
                               'force_sign and axis.normal (or disable, reset and tare a '
                               'sensor that reads below zero at rest)')
        if fault == 'no_contact' and self.approach_travel >= s.approach_limit:
            return False, self._travel_text()
        self._account(now)
        self._fault = ''
        self._consecutive_bad = 0
        self._fault_time = None
        self._law.reset(filtered_force=self._law.filtered_force)
        self._detector.reset()
        self._clear_contact_timers()
        self._stop()
        state = self._idle_state()
        self._go(state, f'reset from {fault}', now)
        return True, f'{fault} cleared; state {state}'

    # ------------------------------------------------------- identification
    def start_excitation(self, excitation, time=None):
        """
        Start an identification experiment (:class:`forcectl_ros.runtime.excitation.Excitation`).

        Only while enabled, in contact, without a fault, with the raw force above
        ``contact_threshold``, the filtered force within half the excitation's force bound
        of the set-point, and no other experiment running.  From the next sample on
        the excitation shapes the command; it ends by itself after its duration and
        aborts (the PID resumes through the rate limit) beyond its force bound, on a
        fault, on leaving contact, on disable, on a stamp discontinuity or a
        :meth:`configure`.

        Parameters
        ----------
        excitation : Excitation
        time : float, optional
            Start time on the sample clock [s]; default the last sample's.

        Returns
        -------
        (bool, str)
        """
        if not self._enabled:
            return False, 'not enabled'
        if self._fault:
            return False, f'in fault {self._fault}'
        if self._state != 'contact':
            return False, f'not in contact (state {self._state})'
        if self._raw_below_since is not None:
            return False, 'the force is below the contact threshold'
        if self._excitation is not None and self._excitation.active:
            return False, 'an identification is already running'
        law = self._law
        settled = 0.5 * excitation.settings.max_force_deviation
        if not abs(law.filtered_force - law.setpoint) <= settled:
            return False, (f'the filtered force {law.filtered_force:.2f} N is not settled at '
                           f'the set-point {law.setpoint:g} N (within {settled:g} N, half of '
                           'identify.max_force_deviation)')
        if time is None:
            time = self._last_stamp - self._skipped if self._last_stamp is not None else 0.0
        steady = law.gains[0] * law.error + law.integral   # the PID without its noisy D
        excitation.start(time, law.setpoint, steady, law.settings.filter_time_constant)
        self._excitation = excitation
        return True, f'{excitation.method} excitation started'

    def _abort_excitation(self, reason):
        if self._excitation is not None:
            self._excitation.abort(reason)

    # ----------------------------------------------------------------- tare
    def tare_start(self, count=None):
        """
        Average the next ``count`` accepted raw samples (default ``sensor.tare_samples``) as bias.

        A bias must never absorb real force, so the tare is refused in contact, in a fault
        (the force that tripped it may be real) and while the last raw force is above
        ``safety.contact_threshold``; a tare in progress is abandoned (the bias unchanged)
        when a raw sample exceeds the threshold or the state becomes ``contact`` or
        ``fault``.  The outcome is in :meth:`drain_notes` and ``status().tare_result``.

        Returns
        -------
        (bool, str)
        """
        if self._fault:
            return False, (f'cannot tare in fault {self._fault}: the force it sees may be real '
                           '(reset first)')
        if self._state == 'contact':
            return False, 'cannot tare in contact'
        threshold = self._s.contact_threshold
        raw = self._last_raw
        if raw is not None and raw > threshold:
            return False, (f'cannot tare: the raw force {raw:.1f} N is above '
                           f'safety.contact_threshold {threshold:g} N (a bias must not hide '
                           'contact force)')
        count = self._s.tare_samples if count is None else count
        if not (isinstance(count, int) and count >= 1):
            return False, f'tare needs a sample count >= 1 (got {count!r})'
        self._tare_target = count
        self._tare_sum = 0.0
        self._tare_count = 0
        return True, f'taring over the next {count} samples'

    def tare_clear(self):
        """Forget the bias (and any tare in progress)."""
        self._bias = 0.0
        self._tare_target = 0

    def _tare_feed(self, raw):
        threshold = self._s.contact_threshold
        if raw > threshold or self._state in ('contact', 'fault'):
            why = (f'raw force {raw:.1f} N above safety.contact_threshold {threshold:g} N'
                   if raw > threshold else f'state {self._state}')
            self._tare_target = 0
            self._tare_result = f'tare abandoned after {self._tare_count} samples: {why}; ' \
                                f'bias stays {self._bias:.3f} N'
            self._note(self._tare_result)
            return
        self._tare_sum += raw
        self._tare_count += 1
        if self._tare_count >= self._tare_target:
            self._bias = self._tare_sum / self._tare_count
            self._tare_target = 0
            self._tare_result = f'tare done: bias {self._bias:.3f} N from ' \
                                f'{self._tare_count} samples'
            self._note(self._tare_result)

    # -------------------------------------------------------------- samples
    def on_sample(self, force, stamp, receive_time):
        """
        Process one force sample.

        Parameters
        ----------
        force : float
            Pressing force from the sensor (sign already applied) [N].
        stamp : float or None
            Header stamp [s]; ``None``: an unstamped sample, timed by its receive time (a
            time base of its own: the two are never compared).
        receive_time : float
            Node time of reception [s] (steady clock).

        Returns
        -------
        Command or None
            The command to publish; ``None`` for a dropped sample (the previous command
            stands) unless the drop raised a fault.
        """
        self._samples += 1
        s = self._s
        self._account(receive_time)       # the standing command moved the robot until now
        if not _finite(force) or abs(force) > s.sensor_range:
            self._dropped_bad += 1
            self._consecutive_bad += 1
            self._unfed[1] += 1
            if self._consecutive_bad >= s.max_bad_samples and not self._fault:
                self._trip('bad_samples', f'{self._consecutive_bad} bad force samples in a '
                           f'row (last {force!r})', receive_time)
                return self.current_command()
            return self.current_command() if self._check_stale(receive_time) else None
        if stamp is None:
            judged = self._judge_stamp(receive_time, _RECEIVE)
        else:
            judged = self._judge_stamp(stamp, _HEADER)
        if judged is None:
            self._dropped_stamp += 1
            self._unfed[0] += 1
            return self.current_command() if self._check_stale(receive_time) else None
        dt, jump, feeds = judged
        self._consecutive_bad = 0
        law = self._law
        now = self._last_stamp - self._skipped      # continuous stamp time
        if feeds:
            if _finite(receive_time):
                self._last_receive = receive_time
                self._unfed = [0, 0, 0]
        else:
            self._unfed[2] += 1
            self._check_stale(receive_time)
        raw = float(force)
        first = self._last_raw is None
        self._last_raw = raw
        if self._tare_target:
            self._tare_feed(raw)
        force = raw - self._bias
        if first:
            # The filter starts at the first sample, not at 0 N: a controller that starts (or
            # is enabled) with the tool already pressing would otherwise see a step from 0 N
            # and answer it (50 N at start: a dip to 25.5 N offline, 106 N over DDS).
            law.reset(filtered_force=force)
        # Commanded travel of the previous command over dt (approach bound, retract: signed);
        # _account counted it on the receive clock.
        self._travel += self._normal * dt
        if self._fault == 'sensor_timeout' and not s.latch_sensor_timeout and feeds:
            self._fault = ''
            self._fault_time = None
            law.reset(filtered_force=force)   # from the fresh sample, not the stale filter
            self._detector.reset()
            self._clear_contact_timers()
            self._go(self._idle_state(), 'fresh force samples again', receive_time)
        state = self._state
        excitation = self._excitation
        if excitation is not None and excitation.active:
            if jump:
                excitation.abort(f'stamp discontinuity of {self._last_discontinuity:.3f} s')
            elif state != 'contact' or force < s.contact_threshold:
                excitation.abort(f'contact lost (force {force:.2f} N)')
            if not excitation.check(now, force):
                excitation = None
        else:
            excitation = None
        adapt = self._adapt
        if state == 'contact':
            if force < s.contact_threshold:   # raw force gone: the approach bound at once
                u = law.update(force, dt, max_velocity=s.approach_velocity, hold_integral=True,
                               restart=jump)
            elif excitation is not None:   # an identification experiment: no dither on top
                u = law.update(force, dt, restart=jump, excitation=excitation,
                               hold_integral=excitation.holds_integral)
            elif adapt is None:
                u = law.update(force, dt, restart=jump)
            else:
                u = law.update(force, dt, restart=jump, offset=adapt.dither)
        elif state == 'approach':
            u = law.update(force, dt, max_velocity=s.approach_velocity, hold_integral=True,
                           restart=jump)
        else:
            u = law.update(force, dt, max_velocity=0.0, hold_integral=True, restart=jump)
        filtered = law.filtered_force
        if self._enabled and not self._fault:
            self._supervise(u, force, filtered, now, receive_time, excitation)
        state = self._state
        if state == 'contact':
            normal = u
            target = s.tangential_velocity
            if adapt is not None:
                target *= adapt.speed_factor    # adapt.scale_speed: slower on a harder part
            if excitation is not None and excitation.active and \
                    excitation.settings.hold_tangential:
                target = 0.0
        elif state == 'approach':
            bound = s.approach_velocity
            normal = min(bound, max(-bound, u))
            target = 0.0
        elif state == 'fault':
            normal = self._retract(receive_time)
            target = 0.0
        else:
            normal = 0.0
            target = 0.0
        previous = self._tangential
        if abs(target) > abs(previous) or target * previous < 0.0:
            step = s.max_acceleration * dt
            target = min(previous + step, max(previous - step, target))
        if normal != u:
            law.track(normal)
        self._normal = normal
        self._tangential = target
        if excitation is not None and excitation.active:
            excitation.record(now, normal, force, filtered)
        if adapt is not None:
            if jump:
                adapt.start(normal)
            adapt.step(law, force, normal, dt, state == 'contact'
                       and force >= s.contact_threshold, now)
        return Command(normal, target, state, self._fault)

    def _supervise(self, u, force, filtered, now, receive_time, excitation=None):
        # The protections judged on each accepted sample while enabled and without a fault.
        s = self._s
        state = self._state
        limit = self.force_limit
        judged = self.judged_force
        if judged > limit:
            self._trip('over_force', f'filtered force {judged:.1f} N above the limit '
                       f'{limit:.1f} N', receive_time)
            return
        raw = force + (self._bias if self._bias > 0.0 else 0.0)
        if raw > limit:
            # Counted in samples, not stamp time: a stamp clock that crawls slows the filter,
            # never this backstop (one filter time constant of samples above the limit).
            self._raw_over += 1
            samples = max(2, math.ceil(self._law.settings.filter_time_constant
                                       / s.sample_period - 1e-9))
            if self._raw_over >= samples:
                self._trip('over_force', f'force {raw:.1f} N above the limit {limit:.1f} N '
                           f'for {self._raw_over} samples in a row (filtered {judged:.1f} N)',
                           receive_time)
                return
        else:
            self._raw_over = 0
        if filtered < -s.pull_force_limit:
            self._trip('pulling_force', f'filtered force {filtered:.1f} N pulls beyond '
                       f'safety.pull_force_limit {s.pull_force_limit:g} N while pressing: '
                       'is force_sign or axis.normal wrong?', receive_time)
            return
        self._confirmed = False
        if state == 'approach':
            enter = s.contact_threshold + s.contact_hysteresis
            if filtered > enter and force > enter:
                self._detector.reset()
                self._clear_contact_timers()
                self._restart_travel()
                self._confirmed = True
                self._go('contact', f'contact: filtered force {filtered:.1f} N, raw '
                         f'{force:.1f} N', receive_time)
                return
        elif state == 'contact':
            if force >= s.contact_threshold:
                self._restart_travel()        # contact confirmed by the force
                self._confirmed = True
            self._contact_loss(force, filtered, now, receive_time)
            if excitation is not None or now < self._detector_hold_until:
                # The excitation oscillates on purpose within its own, tighter force
                # bound; the detector starts afresh two windows after it ended, when the
                # PID has taken the deviation it left (up to identify.max_force_deviation)
                # back: a fresh detector read that recovery as a growing oscillation
                # (error peak 5.5 N after 2.7 N) and tripped. Over-force, contact loss and
                # every other protection judge those samples as usual.
                self._detector.reset()
                if excitation is not None:
                    self._detector_hold_until = now + 2.0 * self._detector.window
            elif self._state == 'contact':
                vmax = self._law.settings.max_velocity
                saturated = 1 if u >= vmax else (-1 if u <= -vmax else 0)
                if self._detector.feed(self._law.error, now, saturated):
                    self._trip('oscillation', self._detector.cause, receive_time)
                    return
        if not self._confirmed and self.approach_travel > s.approach_limit:
            self._trip('no_contact', self._travel_text(force), receive_time)

    def _travel_text(self, force=None):
        s = self._s
        seen = '' if force is None else f', force {force:.1f} N'
        limit = s.approach_limit
        cap = '' if limit == s.max_approach_distance else (
            f', capped at safety.max_force / plant.stiffness = {limit * 1e3:.3g} mm')
        return (f'no contact after {self.approach_travel * 1e3:.1f} mm of commanded approach '
                f'(safety.max_approach_distance {s.max_approach_distance * 1e3:g} mm{cap}'
                f'{seen}): is the sensor on axis.normal with the right force_sign? Raise the '
                'limit to approach further')

    def _judge_stamp(self, stamp, base):
        """
        Accept or reject a stamp; return ``(dt, jump, feeds)`` or ``None`` (rejected).

        Accepted: the first sample; a step of at least ``_MIN_STEP_FRACTION / control.rate``
        on the anchored time base (a step above ``safety.wrench_timeout`` is a jump: one
        nominal period, and it feeds the watchdog only once the next sample confirms it);
        or the ``max(2, safety.max_bad_samples)``-th rejected sample in a row that advances
        regularly (steps between the minimum and ``wrench_timeout``) on its own clock: the
        timeline re-anchors there, as a discontinuity.
        """
        if not _finite(stamp):
            self._candidate = None
            return None
        s = self._s
        stamp = float(stamp)
        last = self._last_stamp
        if last is None:
            self._stamp_base = base
            self._last_stamp = stamp
            return s.sample_period, False, True
        floor = _MIN_STEP_FRACTION * s.sample_period
        if base == self._stamp_base:
            step = stamp - last
            if step >= floor:
                self._candidate = None
                self._last_stamp = stamp
                if step > s.wrench_timeout:
                    return self._discontinuity(step, step), True, False
                return step, False, True
        candidate = self._candidate
        if candidate is not None and candidate[0] == base \
                and floor <= stamp - candidate[1] <= s.wrench_timeout:
            count = candidate[2] + 1
        else:
            count = 1
        if count < max(2, s.max_bad_samples):
            self._candidate = (base, stamp, count)
            return None
        # A consistent clock of its own: re-anchor the timeline on it.
        self._candidate = None
        self._reanchors += 1
        step = stamp - last if base == self._stamp_base else math.nan
        self._note(f'stamps re-anchored after {count} samples on another clock '
                   + (f'(step {step:+.6f} s)' if _finite(step) else f'({base} time)'))
        dt = self._discontinuity(step, stamp - last)
        self._stamp_base = base
        self._last_stamp = stamp
        return dt, True, True

    def _discontinuity(self, step, raw_step):
        # A stamp step that is no elapsed time: the law gets one nominal period (derivative
        # restarted) and the supervisor's timers skip the rest (continuous stamp time).
        s = self._s
        self._discontinuities += 1
        self._last_discontinuity = step
        capped = min(s.sample_period, s.wrench_timeout)
        self._skipped += raw_step - capped
        return capped

    def _check_stale(self, now):
        """Trip ``sensor_timeout`` if no sample fed the watchdog for ``wrench_timeout``."""
        if not self._enabled or self._fault or self._last_receive is None or not _finite(now):
            return False
        age = now - self._last_receive
        if not age > self._s.wrench_timeout:
            return False
        stamp, bad, jumps = self._unfed
        why = []
        if stamp:
            why.append(f'{stamp} dropped for their stamp (not after the last accepted one: '
                       'frozen, stepped back or on another clock)')
        if bad:
            why.append(f'{bad} bad')
        if jumps:
            why.append(f'{jumps} with unconfirmed stamp jumps')
        self._timeouts += 1
        self._trip('sensor_timeout', f'no fresh force sample for {age:.3f} s (timeout '
                   f'{self._s.wrench_timeout:g} s)' + (f'; samples since: {", ".join(why)}'
                                                      if why else ''), now)
        return True

    def _contact_loss(self, force, filtered, now, receive_time):
        # Raw (accepted, tared) or filtered force below the threshold for contact_timeout.
        s = self._s
        threshold = s.contact_threshold
        if force < threshold:
            if self._raw_below_since is None:
                self._raw_below_since = now
        else:
            self._raw_below_since = None
        if filtered < threshold:
            if self._below_since is None:
                self._below_since = now
        else:
            self._below_since = None
        for since, name, value in ((self._raw_below_since, 'force', force),
                                   (self._below_since, 'filtered force', filtered)):
            if since is not None and now - since >= s.contact_timeout - _TIME_TOLERANCE:
                self._clear_contact_timers()
                self._go('approach', f'contact lost: {name} {value:.1f} N below '
                         f'{threshold:g} N for {s.contact_timeout:g} s', receive_time)
                return

    def _retract(self, now):
        s = self._s
        if (self._fault != 'over_force' or not self._enabled or s.retract_velocity <= 0.0
                or s.retract_time <= 0.0 or self._fault_time is None or not _finite(now)):
            return 0.0
        elapsed = now - self._fault_time
        if not 0.0 <= elapsed < s.retract_time:
            return 0.0
        return -min(s.retract_velocity, s.max_acceleration * elapsed)

    def on_tick(self, now):
        """
        Watchdog: call from a timer with the node time ``now`` [s].

        Returns
        -------
        Command or None
            A command to publish when the watchdog owns the output: enabled and
            waiting for the first sample (zero), a fault (zero, or the retract),
            a stale sensor that it just detected (zero).  ``None`` when
            disabled or while fresh samples drive the output.
        """
        if not _finite(now) or not self._enabled:
            return None
        self._account(now)
        if not self._fault and not self._confirmed and \
                self.approach_travel > self._s.approach_limit:
            # The robot ran on the standing command (a silent sensor, a stall) past the limit.
            self._trip('no_contact', self._travel_text(), now)
        if self._fault:
            normal = self._retract(now)
            self._normal = normal
            self._tangential = 0.0
            if normal == 0.0:
                self._law.track(0.0)
            return self.current_command()
        if self._last_receive is None:
            return self.current_command()
        if self._check_stale(now):
            return self.current_command()
        return None

    # --------------------------------------------------------------- status
    def status(self):
        """Return a :class:`SupervisorStatus` snapshot."""
        return SupervisorStatus(
            state=self._state, fault=self._fault, reason=self._reason, enabled=self._enabled,
            samples=self._samples, dropped_bad=self._dropped_bad,
            dropped_stamp=self._dropped_stamp, timeouts=self._timeouts,
            consecutive_bad=self._consecutive_bad, error_rms=self._detector.rms,
            error_peak=self._detector.peak, filtered_force=self._law.filtered_force,
            force_limit=self.force_limit, normal=self._normal, tangential=self._tangential,
            bias=self._bias, tare_pending=max(0, self._tare_target - self._tare_count),
            transitions=self._transition_count, last_transition=self._last_transition,
            discontinuities=self._discontinuities,
            last_discontinuity=self._last_discontinuity, reanchors=self._reanchors,
            approach_travel=self.approach_travel, tare_result=self._tare_result,
            adaptation=self._adapt.status() if self._adapt is not None else None)
