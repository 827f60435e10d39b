"""
Online estimate of the contact stiffness from the loop's own signals.

The loop knows the commands it sent and the robot model behind them
(``G = 1/(s (tau s + 1))``, the transport delay ``T``), so it can predict the
robot displacement that produced each force sample.  The surface position is
unknown and drifts (ramps, waves), but it drifts slowly; what the estimator uses
is the part of the motion faster than the surface.

Model (per sample ``k`` at the period ``h``, the plant simulator's forward Euler)::

    v[k+1] = v[k] + h/tau (u[k] - v[k])          # robot velocity from the commands u
    dx[k+1] = h v[k]                              # its displacement increment
    dm[k] = m[k] - m[k-1] = K dx[k-n] + K dx_d[k-n] + de[k]      (n = round(T/h))

``m`` is the raw (tared) force sample, ``x_d`` the surface, ``e`` the sensor noise.
A stiffness change is continuous in force and not in slope, so the increments obey
``dm = K_new dx`` right after it: no offset jumps in this form.

Closed loop makes this harder than it looks: the sensor noise feeds back through
the controller into the robot motion, so least squares on band-passed data (the
efficient choice) is biased by +50 to +100 % in a calm loop, where the
noise-driven motion is all there is.  Three estimates, each recursive with
exponential forgetting (weights ``lambda^j``, time constant ``adapt.forgetting_time``):

1. *Ringing* (instrumental variables, consistent in closed loop).  Lag differences
   over ``L = min(n + 1, 16)`` samples, ``y = m[k] - m[k-L]``,
   ``p = x[k-n] - x[k-n-L]``, and the instrument ``z = H dx[k-n]`` with ``H`` a
   fourth-order band-pass (two biquads around :attr:`StiffnessEstimator.band_frequency`,
   zero phase at the centre, two zeros at DC, so ``z`` ignores what the robot does to
   follow a ramp or a slow wave).  ``z[k]`` depends on the noise up to ``k - n - 2``
   only and ``y`` is not filtered beyond ``L <= n + 1`` samples, so ``E[z de] = 0``.
   Centred (an offset absorbs the surface drift)::

       K_iv = cov(z, y) / cov(z, p),
       u_iv = sqrt(sigma^2 S_dz / (1 + lambda)) / cov(z, p) / K_iv

   with ``sigma^2`` from the residual of ``y - K p`` and ``S_dz`` the weighted sum of
   ``(z[k] - z[k-L])^2``.  This is what catches an increase: a loop that lost its
   margin rings at its phase crossover, well inside the band.
2. *Band* (least squares on the biquad-filtered ``dm`` and ``dx[k-n]``):
   ``K_b = S_wy / S_ww``.  Efficient but biased in a calm loop; only a cross-check:
   the ringing estimate is trusted when ``u_iv <= adapt.max_uncertainty`` and
   ``|K_b - K_iv| <= 0.15 K_iv`` (a surface corner, for instance, moves both away
   from each other).
3. *Dither* (lock-in, when the dither is on).  The biquad-filtered ``dm`` and
   ``dx[k-n]`` are demodulated at the dither frequency (a rotating phasor, then two
   first-order low-passes with the time constant ``2 adapt.forgetting_time``); with ``M``
   and ``X`` the two complex amplitudes::

       K_d = Re(M conj(X)) / |X|^2,   u_d = sqrt(sigma^2 |H|^2 (w h)^2 G / 2) / |X| / K_d

   (``G`` the low-passes' noise gain, ``sigma^2`` the sensor noise variance from the
   variance of ``dm``).  The dither dominates the motion at its own frequency by far,
   so the noise-driven part there (the closed-loop bias) is negligible, and the band-pass
   keeps the surface's drift out.  The
   phase of ``M / X`` must be near 0 (within 30 degrees) for the model to be believed.
   Trusted when ``u_d <= adapt.max_uncertainty``: this refreshes the estimate after a
   decrease.  A fast lock-in (one first-order low-pass of half the forgetting time) watches
   for a change, 20 ms away from the slow one by at least 20 %: stiffer at 2 standard
   errors (the slow one continues from the fast one, which the larger ripple makes
   precise), softer at :data:`CHANGE_SIGMAS` (a restart, :attr:`StiffnessEstimator.restarting`:
   the lock-in waits :data:`SETTLE` time constants of the band-pass, whose memory still
   holds the old stiffness, then takes the running mean of the samples that follow, the
   efficient estimate of one stiffness from them, with its variance ``1/n``, until that has
   the weight of the low-passes, ``2 / g`` samples, and their forgetting takes over).

The statistics only take samples in contact, and none is trusted before about
half a forgetting time of data.  The *published* estimate
:attr:`StiffnessEstimator.value` follows the better estimate that passes its checks
(within ``adapt.min_stiffness/max_stiffness``) as it is while its uncertainty is at
most ``adapt.max_uncertainty`` (:attr:`StiffnessEstimator.trusted`); a lock-in estimate
with ``u`` up to :data:`PUBLISH_FACTOR` times that moves it only as far as the evidence
allows: a lower one on its stiff side ``K (1 + 2 (u - max_uncertainty))`` if that is below
the value from before the decrease the lock-in saw (the gains rise no further than the
evidence allows), a higher one after an increase the lock-in saw by its lower two-sigma
bound ``K (1 - 2 u)`` if that is above the published value; with more uncertainty the
estimate holds.  An increase that eats
the margin makes the loop ring, which excites the estimate at once; a decrease
leaves a calm loop with nothing to see, so the estimate holds (and says it is not
trusted) until the dither or a disturbance refreshes it.

Pure Python, one call per sample, a few microseconds (``forcectl bench``).
"""

import cmath
import math

from ..base.errors import ParameterError

__all__ = ['StiffnessEstimator', 'bandpass_coefficients', 'AGREEMENT', 'PUBLISH_FACTOR',
           'EVALUATE_EVERY', 'STEP_UP', 'STEP_UP_UNCERTAINTY', 'SHRINK', 'CHANGE_SIGMAS',
           'SETTLE']

PUBLISH_FACTOR = 2.5
"""A lower dither (lock-in) estimate with ``u`` up to this times ``adapt.max_uncertainty``
is published on its stiff side (``K (1 + 2 (u - max_uncertainty))``) if that is still a
decrease; any estimate at or below ``max_uncertainty`` as it is."""

EVALUATE_EVERY = 4
"""The estimates are evaluated every this many samples in contact (the sums take every one)."""

AGREEMENT = 0.15
"""Largest relative difference between the instrumental-variable and the band-pass
least-squares value at which the estimate is trusted (a cross-check, see the module)."""

STEP_UP = 1.3
"""A ringing estimate this many times the published one (with a relative standard error of
at most :data:`STEP_UP_UNCERTAINTY` times ``adapt.max_uncertainty``) is a stiffness increase:
the statistics from before it are weighed down by :data:`SHRINK` (at most once per forgetting
time), so that the estimate follows the new surface within a fraction of a forgetting time."""

STEP_UP_UNCERTAINTY = 3.0
"""See :data:`STEP_UP`."""

SHRINK = 0.3
"""Weight left to the statistics from before a detected increase (:data:`STEP_UP`)."""

_MAX_LAG = 16
"""Longest lag ``L`` of the differences [samples]: ``min(n + 1, 16)``; ``L <= n + 1``
keeps the differenced noise uncorrelated with the instrument."""


CHANGE_SIGMAS = 3.0
"""A fast lock-in this many combined standard errors (and at least 20 %) below the slow one
for 20 ms is a softer surface: the lock-in restarts (a stiffer one: 2 standard errors)."""

_RESTART_TRUST = 0.3
"""Relative standard error below which a restarted lock-in's own value sets the dither."""

SETTLE = 4.0
"""A restarted lock-in waits this many time constants of the band-pass's impulse response
(the filters' memory of the stiffness before the change) before it takes samples."""


def _settle_samples(a1, a2):
    """Return :data:`SETTLE` time constants of the biquad ``1 + a1 z^-1 + a2 z^-2`` [samples]."""
    root = cmath.sqrt(a1 * a1 - 4.0 * a2)
    radius = max(abs(0.5 * (-a1 + root)), abs(0.5 * (-a1 - root)))
    if not 0.0 < radius < 1.0:      # no memory (radius 0); an unstable filter cannot occur
        return 1
    return max(1, int(math.ceil(-SETTLE / math.log(radius))))


def _positive(key, value):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
        raise ParameterError(key, f'must be > 0 (got {value!r})')
    return float(value)


def bandpass_coefficients(frequency, q, period):
    """
    Return ``(b0, a1, a2)`` of the biquad band-pass ``b0 (1 - z^-2) / (1 + a1 z^-1 + a2 z^-2)``.

    The RBJ audio-cookbook band-pass with 0 dB gain at its centre.

    Parameters
    ----------
    frequency : float
        Centre frequency [Hz], below the Nyquist frequency.
    q : float
        Quality factor [-] (bandwidth = frequency / q).
    period : float
        Sample period [s].
    """
    w0 = 2.0 * math.pi * frequency * period
    if not 0.0 < w0 < math.pi:
        raise ParameterError('adapt.band_frequency',
                             f'must be between 0 and the Nyquist frequency {0.5 / period:g} Hz '
                             f'(got {frequency!r})')
    alpha = math.sin(w0) / (2.0 * q)
    a0 = 1.0 + alpha
    return alpha / a0, -2.0 * math.cos(w0) / a0, (1.0 - alpha) / a0


class StiffnessEstimator:
    """
    Recursive estimate of the contact stiffness (module docstring).

    Parameters
    ----------
    robot_time_constant : float
        ``tau`` of the robot model [s] (``plant.robot_time_constant``).
    delay : float
        Transport delay ``T`` [s] (``plant.delay``), as ``round(T / period)`` samples.
    period : float
        Nominal sample period [s] (``1 / control.rate``).
    initial : float
        Estimate before any data [N/m] (``plant.stiffness``).
    min_stiffness, max_stiffness : float
        Bounds of the published estimate [N/m].
    forgetting_time : float
        Time constant of the exponential forgetting [s] (twice it for the dither
        estimate).
    max_uncertainty : float
        Relative standard error at or below which an estimate is trusted [-].
    band_frequency : float
        Centre of the band-pass [Hz] (the adaptation puts it between the dither and
        the loop's phase-crossover frequency).
    band_q : float
        Quality factor of the band-pass [-].
    dither_frequency : float
        Angular frequency of the dither [rad/s] (0: no dither estimate).

    Notes
    -----
    Call :meth:`observe` once per accepted sample with the command that was sent
    after it.  :attr:`value` is the published estimate, :attr:`trusted` whether the
    current data support it, :attr:`uncertainty` the relative standard error of the
    best current estimate :attr:`raw`.
    """

    __slots__ = (
        'robot_time_constant', 'delay', 'period', 'delay_samples', 'lag', 'min_stiffness',
        'max_stiffness', 'forgetting_time', 'max_uncertainty', 'band_frequency', 'band_q',
        '_lam', '_var', '_min_weight', '_limit', '_b0', '_a1', '_a2',
        '_v', '_ring', '_pos', '_m_prev', '_in_contact',
        '_ym1', '_ym2', '_yy1', '_yy2', '_s1', '_s2', '_s3', '_s4', '_q1', '_q2', '_q3', '_q4',
        '_hist', '_hpos', '_filled', '_xsum',
        '_sw', '_sz', '_sy', '_sp', '_szy', '_szp', '_sdz', '_syy', '_syp', '_spp',
        '_sby', '_sbb', 'dither_frequency', '_rot', '_phasor', '_g', '_p', '_gf', '_pf',
        '_mz1', '_mz2', '_xz1', '_xz2', '_fm', '_fx', '_p11', '_p12', '_p22', '_pff',
        '_dvar', '_dw', '_noise_in', '_count', '_cos_limit', '_changes', 'dither_resets',
        'dither_step', '_tick', '_shrunk_at', '_window', '_limit_up', '_grow', '_grow_until',
        '_wait', '_settle', '_restart_value', '_ceiling', '_stiffer',
        'value', 'raw', 'uncertainty', 'trusted', 'updates', 'samples', 'band_output',
        'ringing_estimate', 'ringing_uncertainty', 'band_estimate', 'dither_estimate',
        'dither_uncertainty',
    )

    def __init__(self, robot_time_constant, delay, period, *, initial, min_stiffness=100.0,
                 max_stiffness=1.0e6, forgetting_time=0.15, max_uncertainty=0.03,
                 band_frequency=8.0, band_q=0.7, dither_frequency=0.0):
        self.robot_time_constant = _positive('plant.robot_time_constant', robot_time_constant)
        if not (isinstance(delay, (int, float)) and math.isfinite(delay) and delay >= 0.0):
            raise ParameterError('plant.delay', f'must be >= 0 (got {delay!r})')
        self.delay = float(delay)
        self.period = _positive('control.rate', period)
        self.min_stiffness = _positive('adapt.min_stiffness', min_stiffness)
        self.max_stiffness = _positive('adapt.max_stiffness', max_stiffness)
        if not self.min_stiffness < self.max_stiffness:
            raise ParameterError('adapt.min_stiffness', 'must be < adapt.max_stiffness '
                                 f'(got {min_stiffness!r} >= {max_stiffness!r})')
        self.forgetting_time = _positive('adapt.forgetting_time', forgetting_time)
        self.max_uncertainty = _positive('adapt.max_uncertainty', max_uncertainty)
        self._limit = PUBLISH_FACTOR * self.max_uncertainty
        self._limit_up = STEP_UP_UNCERTAINTY * self.max_uncertainty
        self.band_q = _positive('adapt.band_q', band_q)
        self.band_frequency = _positive('adapt.band_frequency', band_frequency)
        self._b0, self._a1, self._a2 = bandpass_coefficients(self.band_frequency, self.band_q,
                                                             self.period)
        self.delay_samples = int(round(self.delay / self.period))
        self.lag = max(1, min(self.delay_samples + 1, _MAX_LAG))
        self._lam = math.exp(-self.period / self.forgetting_time)
        # sum w^2 a / sum w a for a stationary a (the error formulas use w^2 weights)
        self._var = 1.0 / (1.0 + self._lam)
        if not (isinstance(dither_frequency, (int, float)) and math.isfinite(dither_frequency)
                and 0.0 <= dither_frequency < math.pi / self.period):
            raise ParameterError('adapt.dither_frequency', 'must be >= 0 and below the '
                                 f'Nyquist frequency (got {dither_frequency!r} rad/s)')
        self.dither_frequency = float(dither_frequency)
        self._rot = complex(math.cos(self.dither_frequency * self.period),
                            -math.sin(self.dither_frequency * self.period))
        # Lock-in: two first-order low-passes with 2 x the forgetting time, and a fast one
        # (half the forgetting time) that detects a change and restarts the slow one.
        self._p = math.exp(-0.5 * self.period / self.forgetting_time)
        self._g = 1.0 - self._p
        self._pf = math.exp(-2.0 * self.period / self.forgetting_time)
        self._gf = 1.0 - self._pf
        # After a restart the slow low-passes are a running mean of the samples since the
        # change until it has the weight of their cascade (variance g/4: 2/g samples).
        self._grow_until = int(round(2.0 / self._g))
        self._settle = _settle_samples(self._a1, self._a2)
        # Noise per sample of the demodulated band-passed force increment for a white sensor
        # noise of variance 1: |H|^2 (w h)^2 (times sigma^2 in observe).
        z = complex(math.cos(self.dither_frequency * self.period),
                    math.sin(self.dither_frequency * self.period))
        band = self._b0 * (1.0 - z ** -2) / (1.0 + self._a1 / z + self._a2 / z ** 2)
        self._noise_in = (abs(band) * self.dither_frequency * self.period) ** 2
        self.dither_resets = 0
        self.dither_step = 1.0
        self._shrunk_at = -(10 ** 9)
        self._window = int(round(self.forgetting_time / self.period))
        self._cos_limit = math.cos(math.radians(30.0))
        # Trust needs data over about a forgetting time: half the weight of a full window.
        self._min_weight = 0.5 / (1.0 - self._lam)
        initial = _positive('plant.stiffness', initial)
        self.value = min(self.max_stiffness, max(self.min_stiffness, initial))
        self.updates = 0
        self.samples = 0
        self._v = 0.0
        self._ring = [0.0] * (self.delay_samples + 1)
        self._pos = 0
        self._m_prev = None
        self._in_contact = False
        self.forget()
        self._reset_filters()

    def _reset_filters(self):
        self._ym1 = self._ym2 = self._yy1 = self._yy2 = 0.0
        self._s1 = self._s2 = self._s3 = self._s4 = 0.0
        self._q1 = self._q2 = self._q3 = self._q4 = 0.0
        self._hist = [(0.0, 0.0, 0.0)] * self.lag    # (m, dx, z) of the last `lag` samples
        self._hpos = 0
        self._filled = 0
        self._xsum = 0.0
        self._phasor = 1.0 + 0.0j
        self._count = 0
        self._tick = 0
        self.band_output = 0.0

    def start(self, velocity=0.0):
        """
        Restart the robot model at ``velocity`` [m/s] (e.g. the last command) and the filters.

        The statistics and the published value stay.  Used when the adaptation is
        switched on mid-run and after a stamp discontinuity.
        """
        v = float(velocity) if math.isfinite(velocity) else 0.0
        self._v = v
        self._ring = [self.period * v] * (self.delay_samples + 1)
        self._pos = 0
        self._m_prev = None
        self._in_contact = False
        self._reset_filters()

    def forget(self):
        """Drop the statistics (the published value stays, not trusted)."""
        self._sw = self._sz = self._sy = self._sp = self._szy = self._szp = 0.0
        self._sdz = self._syy = self._syp = self._spp = self._sby = self._sbb = 0.0
        self._forget_lock_in()
        self.raw = math.nan
        self.uncertainty = math.inf
        self.trusted = False
        self.ringing_estimate = self.band_estimate = math.nan
        self.ringing_uncertainty = math.inf

    def _shrink(self, factor):
        self._sw *= factor
        self._sz *= factor
        self._sy *= factor
        self._sp *= factor
        self._szy *= factor
        self._szp *= factor
        self._sdz *= factor
        self._syy *= factor
        self._syp *= factor
        self._spp *= factor
        self._sby *= factor
        self._sbb *= factor

    def _forget_lock_in(self):
        self._mz1 = self._mz2 = self._xz1 = self._xz2 = self._fm = self._fx = 0j
        self._p11 = self._p12 = self._p22 = self._pff = 0.0   # their noise variances / N0
        self._grow = 0          # samples of the running mean after a restart (0: none)
        self._wait = 0          # samples left before it starts (the band-pass settles)
        self._restart_value = math.nan
        self._ceiling = math.nan  # the published value when the lock-in restarted
        self._stiffer = False     # the lock-in saw a stiffer surface, not yet trusted
        self._dvar = self._dw = 0.0
        self._changes = 0
        self.dither_estimate = math.nan
        self.dither_uncertainty = math.inf

    def observe(self, force, command, dt, contact, dither=False):
        """
        Take one sample.

        Parameters
        ----------
        force : float
            Raw pressing force of this sample, tared [N].
        command : float
            Normal velocity command sent after this sample [m/s].
        dt : float
            Time since the previous sample [s] (the robot model's step).
        contact : bool
            The sample is in contact (the supervisor's ``contact`` state with the raw
            force above the contact threshold): only then the statistics update.
        dither : bool
            The dither is on in this sample and the loop is calm (the lock-in estimate
            accumulates).

        Notes
        -----
        :attr:`band_output` is the force increment through one biquad band-pass, for
        the stability observer and the dither's ripple measurement.
        """
        # Robot model: the displacement increment of this step enters the force n samples on.
        ring = self._ring
        pos = self._pos
        dx = ring[pos]                  # dx[k-n] for this sample's force
        v = self._v
        ring[pos] = dt * v              # dx[k+1]
        pos += 1
        self._pos = pos if pos < len(ring) else 0
        self._v = v + dt / self.robot_time_constant * (command - v)
        self.samples += 1
        if not contact:
            if self._in_contact:
                self._in_contact = False
                self._reset_filters()
            self._m_prev = None
            return
        m_prev = self._m_prev
        self._m_prev = force
        if m_prev is None:
            self._in_contact = True
            return
        dm = force - m_prev
        b0, a1, a2 = self._b0, self._a1, self._a2
        # Biquads b0 (1 - z^-2) / (1 + a1 z^-1 + a2 z^-2), direct form I.
        y = b0 * (dm - self._ym2) - a1 * self._yy1 - a2 * self._yy2
        self._ym2 = self._ym1
        self._ym1 = dm
        self._yy2 = self._yy1
        self._yy1 = y
        self.band_output = y
        w = b0 * (dx - self._s2) - a1 * self._s3 - a2 * self._s4      # first biquad on dx
        self._s2 = self._s1
        self._s1 = dx
        self._s4 = self._s3
        self._s3 = w
        z = b0 * (w - self._q2) - a1 * self._q3 - a2 * self._q4       # second: the instrument
        self._q2 = self._q1
        self._q1 = w
        self._q4 = self._q3
        self._q3 = z
        # Lag differences over L samples: yl = m[k] - m[k-L], pl = x[k-n] - x[k-n-L].
        hist = self._hist
        hpos = self._hpos
        m_old, dx_old, z_old = hist[hpos]
        hist[hpos] = (force, dx, z)
        hpos += 1
        self._hpos = hpos if hpos < len(hist) else 0
        xsum = self._xsum = self._xsum + dx - dx_old
        if self._filled < len(hist):
            self._filled += 1
            return
        lam = self._lam
        # 2. band least squares (cross-check)
        sby = self._sby = lam * self._sby + w * y
        sbb = self._sbb = lam * self._sbb + w * w
        # 1. ringing: centred instrumental variables on the lag differences
        yl = force - m_old
        pl = xsum
        dz = z - z_old
        sw = self._sw = lam * self._sw + 1.0
        sz = self._sz = lam * self._sz + z
        sy = self._sy = lam * self._sy + yl
        sp = self._sp = lam * self._sp + pl
        szy = self._szy = lam * self._szy + z * yl
        szp = self._szp = lam * self._szp + z * pl
        sdz = self._sdz = lam * self._sdz + dz * dz
        syy = self._syy = lam * self._syy + yl * yl
        syp = self._syp = lam * self._syp + yl * pl
        spp = self._spp = lam * self._spp + pl * pl
        if dither and self.dither_frequency > 0.0:
            self._lock_in(y, w, dm)
        self._tick += 1
        if self._tick < EVALUATE_EVERY:
            return
        self._tick = 0          # the estimates every EVALUATE_EVERY samples (the sums every one)
        band = self.band_estimate = sby / sbb if sbb > 0.0 else math.nan
        mz = sz / sw
        num = szy - mz * sy
        den = szp - mz * sp
        ringing_ok = False
        if den > 0.0 and num > 0.0 and sw >= self._min_weight:
            k = num / den
            offset = sy - k * sp
            residual = syy - 2.0 * k * syp + k * k * spp - offset * offset / sw
            if residual < 0.0:
                residual = 0.0
            u = math.sqrt(0.5 * residual / sw * sdz * self._var) / den / k
            ringing_ok = u <= self.max_uncertainty and abs(band - k) <= AGREEMENT * k
            if (k > STEP_UP * self.value and u <= self._limit_up
                    and self.samples - self._shrunk_at >= self._window):
                # The loop rings on a stiffer surface than the published one: the data from
                # before the change would hold the estimate back for a forgetting time; they
                # weigh SHRINK times less from here (at most once per forgetting time).
                self._shrunk_at = self.samples
                self._shrink(SHRINK)
        else:
            k = num / den if den != 0.0 else math.nan
            u = math.inf
        self.ringing_estimate = k
        self.ringing_uncertainty = u
        # 3. dither: the lock-in's estimate
        kd = math.nan
        ud = math.inf
        dither_ok = False
        if ringing_ok and not abs(self.dither_estimate - k) <= AGREEMENT * k:
            # The ringing sees another stiffness than the lock-in's filters hold (which the
            # ringing paused): they forget it, or a stale lock-in value would be published as
            # a decrease as soon as the ringing stops.
            self._forget_lock_in()
        if dither and self.dither_frequency > 0.0:
            kd, ud, dither_ok = self._dither_estimate()
        if dither_ok and not ringing_ok:      # a ringing loop: the ringing estimate wins
            best, best_u = kd, ud
        elif ringing_ok or u <= ud:
            best, best_u = k, u
        else:
            best, best_u = kd, ud
        self.raw = best
        self.uncertainty = best_u
        self.trusted = (ringing_ok or dither_ok) and best_u <= self.max_uncertainty
        if ringing_ok or dither_ok:
            excess = best_u - self.max_uncertainty
            if excess > 0.0:
                # Not yet precise: the estimate moves only as far as the evidence allows.
                # A softer surface: its stiff side best (1 + 2 (u - max_uncertainty)), if
                # that is below the value from before the decrease the lock-in saw (else the
                # current one), so the gains rise no further than the evidence allows.  A
                # stiffer one the lock-in saw change to: its lower two-sigma bound
                # best (1 - 2 u), if that is still above the current value (the gains come
                # down as far as that is certain).
                stiff_side = best * (1.0 + 2.0 * excess)
                soft_side = best * (1.0 - 2.0 * best_u)
                if stiff_side < (self._ceiling if self._ceiling > 0.0 else self.value):
                    best = stiff_side
                elif self._stiffer and soft_side > self.value:
                    best = soft_side
                else:
                    return
            else:
                self._ceiling = math.nan
                self._stiffer = False
            self.updates += 1
            self.value = self.min_stiffness if best < self.min_stiffness else (
                self.max_stiffness if best > self.max_stiffness else best)

    def _lock_in(self, y, w, dm):
        """Demodulate the band-passed force and motion increments at the dither frequency."""
        phasor = self._phasor * self._rot
        self._count += 1
        if self._count >= 1000:     # keep |phasor| = 1 against rounding
            self._count = 0
            phasor /= abs(phasor)
        self._phasor = phasor
        lam = self._lam
        self._dvar = lam * self._dvar + dm * dm
        self._dw = lam * self._dw + 1.0
        ym = y * phasor
        wx = w * phasor
        if self._wait:
            # Restarted: the band-passed signals still carry the old stiffness; the fast
            # lock-in alone runs (the slow one shows it, not trusted) until they settle.
            self._wait -= 1
            gf = self._gf
            self._mz1 = self._mz2 = self._fm = self._fm + gf * (ym - self._fm)
            self._xz1 = self._xz2 = self._fx = self._fx + gf * (wx - self._fx)
            self._p11 = self._p12 = self._p22 = self._pff = (
                self._pf * self._pf * self._pff + gf * gf)
            if not self._wait:
                self._grow = 1
                self._mz1 = self._mz2 = ym
                self._xz1 = self._xz2 = wx
                self._p11 = self._p12 = self._p22 = 1.0
            return
        grow = self._grow
        if grow:
            # Running mean of the samples since the restart (the optimal weights for one
            # stiffness; none from before the change), the fast lock-in with it until its
            # own memory is shorter.
            grow += 1
            self._grow = grow if grow < self._grow_until else 0
            c = 1.0 / grow
            mz = self._mz2 = self._mz1 = self._mz2 + c * (ym - self._mz2)
            xz = self._xz2 = self._xz1 = self._xz2 + c * (wx - self._xz2)
            self._p11 = self._p12 = self._p22 = c
            if c > self._gf:
                self._fm = mz
                self._fx = xz
                self._pff = c
                return
        else:
            g, p = self._g, self._p
            mz1 = self._mz1 = self._mz1 + g * (ym - self._mz1)
            self._mz2 += g * (mz1 - self._mz2)
            xz1 = self._xz1 = self._xz1 + g * (wx - self._xz1)
            self._xz2 += g * (xz1 - self._xz2)
            # Noise variance of the low-pass outputs (white input of variance 1):
            # z1' = p z1 + g x, z2' = p z2 + g p z1 + g^2 x.
            p11, p12 = self._p11, self._p12
            pp = p * p
            g2 = g * g
            self._p22 = g2 * pp * p11 + 2.0 * g * pp * p12 + pp * self._p22 + g2 * g2
            self._p12 = g * pp * p11 + pp * p12 + g2 * g
            self._p11 = pp * p11 + g2
        gf = self._gf
        self._fm += gf * (ym - self._fm)
        self._fx += gf * (wx - self._fx)
        self._pff = self._pf * self._pf * self._pff + gf * gf

    @property
    def restarting(self):
        """Whether the lock-in restarted on a change and is not at its full memory yet."""
        return bool(self._wait or self._grow)

    def _restart_lock_in(self, fast):
        """
        Restart the lock-in on a softer surface: wait for the band-pass, then a running mean.

        ``fast`` is the fast lock-in's estimate that saw the change [N/m].
        """
        self._changes = 0
        self._grow = 0
        self._wait = self._settle
        self._restart_value = fast
        if not self._ceiling > 0.0:
            self._ceiling = self.value

    def _dither_estimate(self):
        """Return ``(K_d, u_d, ok)`` of the lock-in; restart it on a detected change."""
        kd = math.nan
        ud = math.inf
        dither_ok = False
        mz2, xz2, fm, fx = self._mz2, self._xz2, self._fm, self._fx
        dw = self._dw
        noise = 0.5 * self._dvar / dw * self._noise_in if dw > 0.0 else 0.0
        xx = xz2.real * xz2.real + xz2.imag * xz2.imag
        fxx = fx.real * fx.real + fx.imag * fx.imag
        if xx > 0.0 and fxx > 0.0 and dw >= self._min_weight:
            cross = mz2 * xz2.conjugate()
            kd = cross.real / xx
            kf = (fm * fx.conjugate()).real / fxx
            uf = math.sqrt(0.5 * noise * self._pff / fxx) / abs(kf) if kf != 0.0 else math.inf
            if kd > 0.0 and not self._wait:
                ud = math.sqrt(0.5 * noise * self._p22 / xx) / kd
            # A change: the fast lock-in far from the slow one (no trust meanwhile) for
            # 20 ms; a stiffer surface at 2 standard errors (a false one only lowers the
            # gains), a softer one at CHANGE_SIGMAS (a false one would raise them).  While a
            # restarted lock-in waits, only a surface stiffer than the one it restarted on
            # counts (it has no slow estimate yet).
            if self._wait:
                reference, spread = self._restart_value, uf
            else:
                reference, spread = kd, math.hypot(uf, ud)
            stiffer = kf > reference
            if (kf > 0.0 and reference > 0.0 and uf < 0.5 and (stiffer or not self._wait)
                    and abs(math.log(kf / reference)) > max(
                        0.2, (2.0 if stiffer else CHANGE_SIGMAS) * spread)):
                self._changes += EVALUATE_EVERY
                if self._changes >= 20:
                    self.dither_resets += 1
                    self.dither_step = kf / reference
                    if stiffer:
                        # Stiffer: the ripple grows and the fast lock-in is already precise;
                        # the slow one continues from it.
                        self._mz1 = self._mz2 = fm
                        self._xz1 = self._xz2 = fx
                        self._p11 = self._p12 = self._p22 = self._pff
                        self._changes = 0
                        self._grow = self._wait = 0
                        self._ceiling = math.nan
                        self._stiffer = True
                        kd, ud = kf, uf
                    else:
                        # Softer: the same dither now gives a smaller ripple, and the fast
                        # lock-in still holds the old stiffness; a fresh start (module).
                        self._restart_lock_in(kf)
                        kd, ud = kf, math.inf
            else:
                self._changes = 0
                dither_ok = (kd > 0.0 and ud <= self._limit
                             and cross.real >= self._cos_limit * abs(cross))
        if self.restarting and not ud <= _RESTART_TRUST:
            # A restarted lock-in's first samples do not tell the stiffness yet: the fast
            # lock-in's value when it saw the change (for the dither's amplitude).
            kd = self._restart_value
        self.dither_estimate = kd
        self.dither_uncertainty = ud
        return kd, ud, dither_ok
