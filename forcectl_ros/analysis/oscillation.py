"""
What a force error did at the end of a run: a sustained oscillation, ringing, or nothing.

:func:`find_oscillation` looks at the last half of a record (after the transient the
task causes on purpose) for the loop's own oscillation and tells it apart from the
response the surface forces:

1. Remove what the task makes the error do: a straight line (a steady error, a ramp's
   drift) and, for a periodic surface of period ``P``, the sinusoids at ``k / P`` for
   ``k = 1..harmonics`` (least squares; a cubic trend instead when the window is shorter
   than ``P``).  A stable loop's response to a periodic surface is periodic with ``P``,
   so the paper's sine surface (Fig. 10) leaves no residual, whatever its amplitude.
2. The residual's dominant frequency ``f0`` is the peak of its Hann-windowed,
   zero-padded spectrum; ``periodicity`` is the correlation of the residual with itself
   one cycle ``1/f0`` later (1 for a limit cycle of any waveform, such as the command
   swinging between its saturations; near 1 for a ringing loop; about 0.5 or less for
   sensor noise through a well-damped loop).
3. The envelope: the half peak-to-peak of the residual over consecutive segments of at
   least two cycles; a straight line through their logarithms gives the growth rate and
   ``envelope_ratio`` (end over start of the window).  With fewer than four cycles in
   the last half the whole record after ``start`` is used.

It is an oscillation when the last segment's amplitude is at least ``floor`` and the
residual is periodic (``periodicity >=`` :data:`MIN_PERIODICITY`): ``sustained`` when the
envelope keeps at least :data:`SUSTAINED_RATIO` of its size over the window (a limit
cycle, a loop at or beyond its stability limit), ``growing`` when it rises by
:data:`GROWING_RATIO` or more, ``ringing`` when it decays (a stable loop with little
damping, e.g. the paper's PD with all gains three times higher, Fig. 12).
"""

import math
from dataclasses import dataclass

import numpy as np

__all__ = ['Oscillation', 'find_oscillation', 'OSCILLATION_FLOOR', 'SUSTAINED_RATIO',
           'GROWING_RATIO', 'MIN_PERIODICITY']

OSCILLATION_FLOOR = 0.1
"""Smallest amplitude reported as an oscillation or ringing [N]."""

SUSTAINED_RATIO = 0.8
"""An envelope that keeps at least this share of its size over the window is sustained."""

GROWING_RATIO = 1.25
"""An envelope that grows by at least this factor over the window is growing."""

MIN_PERIODICITY = 0.8
"""Correlation of the residual with itself one cycle later that makes it an oscillation."""

_MIN_CYCLES = 2.0       # cycles per envelope segment
_MAX_SEGMENTS = 8


@dataclass(frozen=True)
class Oscillation:
    """
    The oscillation found in the end of a force-error record.

    Attributes
    ----------
    amplitude : float
        Half peak-to-peak of the residual over the last envelope segment [N].
    frequency : float
        Dominant frequency of the residual [Hz] (``nan`` without a residual).
    envelope_ratio : float
        Envelope at the end of the window over the envelope at its start [-]
        (``nan`` when the window holds fewer than two segments of two cycles).
    growth_rate : float
        Slope of the log envelope [1/s] (negative: decaying).
    periodicity : float
        Correlation of the residual with itself one cycle later (best lag within 3 %) [-].
    window : float
        Length of the analysed window [s].
    sustained : bool
        An oscillation whose envelope does not decay (ratio >= :data:`SUSTAINED_RATIO`).
    growing : bool
        Sustained and growing (ratio >= :data:`GROWING_RATIO`).
    ringing : bool
        An oscillation that decays (still above the floor at the end).
    """

    amplitude: float
    frequency: float
    envelope_ratio: float
    growth_rate: float
    periodicity: float
    window: float
    sustained: bool
    growing: bool
    ringing: bool

    @property
    def oscillating(self):
        """True for a sustained (or growing) oscillation."""
        return self.sustained

    def describe(self):
        """Return one line: ``'sustained oscillation 4.2 N at 9.9 Hz'``, ``'none'``..."""
        if not (self.sustained or self.ringing):
            return 'none'
        kind = ('growing oscillation' if self.growing else
                'sustained oscillation' if self.sustained else 'ringing (decaying)')
        return f'{kind} {self.amplitude:.3g} N at {self.frequency:.3g} Hz'

    def to_dict(self):
        """Return the fields and ``oscillating`` as a JSON-ready dict."""
        return {'oscillating': self.sustained, 'sustained': self.sustained,
                'growing': self.growing, 'ringing': self.ringing,
                'amplitude': self.amplitude, 'frequency': self.frequency,
                'envelope_ratio': self.envelope_ratio, 'growth_rate': self.growth_rate,
                'periodicity': self.periodicity, 'window': self.window}


_NONE = dict(amplitude=0.0, frequency=math.nan, envelope_ratio=math.nan,
             growth_rate=math.nan, periodicity=0.0, sustained=False, growing=False,
             ringing=False)


def find_oscillation(t, error, *, start=0.0, period=math.nan, harmonics=10,
                     floor=OSCILLATION_FLOOR):
    """
    Look for an oscillation of the loop in the last half of ``error`` after ``start``.

    Parameters
    ----------
    t : array_like
        Sample times [s], uniformly spaced.
    error : array_like
        Force error ``f_d - f`` [N] (finite values).
    start : float
        End of the transient the task causes on purpose (the set-point step reaching
        ``f_d``, the surface onset) [s]; the window is the last half of the record after it.
    period : float
        Period of a periodic surface seen at the tool [s] (``nan``: none).  Its
        harmonics up to ``harmonics`` are removed (a cubic trend when the window is
        shorter than one period).
    harmonics : int
        Harmonics of ``1 / period`` removed [-].
    floor : float
        Smallest amplitude reported [N].

    Returns
    -------
    Oscillation

    Examples
    --------
    >>> import numpy as np
    >>> t = np.arange(0.0, 3.0, 1e-3)
    >>> limit_cycle = 4.0 * np.sin(2 * np.pi * 9.9 * t)
    >>> osc = find_oscillation(t, limit_cycle)
    >>> osc.sustained, round(osc.amplitude, 2), round(osc.frequency, 1)
    (True, 4.0, 9.9)
    >>> t = np.arange(0.0, 31.0, 1e-3)
    >>> forced = 1.5 * np.sin(2 * np.pi * t / 10.0)     # a surface of period 10 s
    >>> find_oscillation(t, forced, start=1.0, period=10.0).describe()
    'none'
    >>> both = forced + 2.0 * np.exp(-0.05 * t) * np.sin(2 * np.pi * 9.7 * t)
    >>> osc = find_oscillation(t, both, start=1.0, period=10.0)
    >>> osc.describe(), round(osc.growth_rate, 3)
    ('ringing (decaying) 0.465 N at 9.7 Hz', -0.05)
    """
    t = np.asarray(t, dtype=float)
    e = np.asarray(error, dtype=float)
    if t.shape != e.shape or t.ndim != 1:
        raise ValueError('t and error must be 1-D arrays of the same length')
    if len(t) < 16:
        return Oscillation(window=0.0, **_NONE)
    dt = float(t[1] - t[0])
    first = int(np.searchsorted(t, start - 0.5 * dt))
    available = len(t) - first
    if available // 2 < 16:
        return Oscillation(window=max(0, available) * dt, **_NONE)
    found = _analyse(e[-(available // 2):], dt, period, harmonics)
    if found is not None and found['segments'] < 2:
        # Fewer than four cycles in the last half: judge the whole record after ``start``.
        found = _analyse(e[first:], dt, period, harmonics)
    if found is None:
        return Oscillation(window=available * dt, **_NONE)
    oscillation = found['amplitude'] >= floor and found['periodicity'] >= MIN_PERIODICITY
    ratio = found['envelope_ratio']
    sustained = bool(oscillation and ratio >= SUSTAINED_RATIO)
    return Oscillation(amplitude=found['amplitude'], frequency=found['frequency'],
                       envelope_ratio=ratio, growth_rate=found['growth_rate'],
                       periodicity=found['periodicity'], window=found['window'],
                       sustained=sustained, growing=bool(sustained and ratio >= GROWING_RATIO),
                       ringing=bool(oscillation and ratio < SUSTAINED_RATIO))


def _analyse(segment, dt, period, harmonics):
    """Residual, frequency, periodicity and envelope of one window (None: nothing there)."""
    count = len(segment)
    if count < 16 or not np.all(np.isfinite(segment)):
        return None
    window = count * dt
    tau = np.arange(count) * dt
    x = 2.0 * tau / window - 1.0
    columns = [np.ones(count), x]
    periodic = math.isfinite(period) and period > 0.0
    if periodic and window < period:
        columns += [x * x, x * x * x]   # less than a period of the surface: a cubic trend
    elif periodic:
        for k in range(1, int(harmonics) + 1):
            if k / period >= 0.25 / dt:   # above half the Nyquist rate: nothing left to fit
                break
            phase = 2.0 * math.pi * k / period * tau
            columns += [np.sin(phase), np.cos(phase)]
    basis = np.column_stack(columns)
    coefficients, *_ = np.linalg.lstsq(basis, segment, rcond=None)
    residual = segment - basis @ coefficients
    if not np.any(residual):
        return None
    size = 1 << int(math.ceil(math.log2(8 * count)))
    power = np.abs(np.fft.rfft(residual * np.hanning(count), size)) ** 2
    freqs = np.fft.rfftfreq(size, dt)
    power[freqs < 2.0 / window] = 0.0   # below two cycles in the window: a trend, not a cycle
    if not np.max(power) > 0.0:
        return None
    frequency = float(freqs[int(np.argmax(power))])
    periodicity = _periodicity(residual, 1.0 / (frequency * dt))
    segments = int(min(_MAX_SEGMENTS, math.floor(window * frequency / _MIN_CYCLES)))
    if segments >= 2:
        length = count // segments
        amplitudes = np.array([np.ptp(residual[j * length:(j + 1) * length]) / 2.0
                               for j in range(segments)])
        amplitude = float(amplitudes[-1])
        centres = (np.arange(segments) + 0.5) * length * dt
        logs = np.log(np.maximum(amplitudes, 1e-12))
        growth_rate = float(np.polyfit(centres, logs, 1)[0])
        ratio = float(math.exp(growth_rate * (centres[-1] - centres[0])))
    else:
        amplitude = float(np.ptp(residual[-max(1, count // 2):]) / 2.0)
        growth_rate = ratio = math.nan
    return dict(amplitude=amplitude, frequency=frequency, periodicity=periodicity,
                envelope_ratio=ratio, growth_rate=growth_rate, window=window,
                segments=segments)


def _periodicity(residual, lag):
    """Largest correlation of the residual with itself one cycle (``lag`` samples +-3 %) later."""
    best = -1.0
    count = len(residual)
    for shift in sorted({int(round(lag * factor)) for factor in np.linspace(0.97, 1.03, 7)}):
        if shift < 1 or shift > count - 8:
            continue
        a, b = residual[:-shift], residual[shift:]
        norm = math.sqrt(float(np.dot(a, a)) * float(np.dot(b, b)))
        if norm > 0.0:
            best = max(best, float(np.dot(a, b)) / norm)
    return best
