"""
Spec-based tuning: PID gains from a settling time and an overshoot (the paper's Table 1).

The paper tuned its three controllers with MATLAB's ``pidTuner`` to a 2 % settling time
of about 0.8 s and an overshoot of about 15 % of the *measured* force step response
(after the filter and the delay).  :func:`tune` does the same job on the continuous
exact-delay model of :mod:`forcectl_ros.analysis.stepmetrics` (ideal derivative on the error,
zero-order hold on the error over a 0.1 ms fine step, delay as a sample buffer).

Algorithm
---------
Both targets are measured in tolerance units, ``r_os = (OS - OS*)/overshoot_tolerance``
and ``r_ts = (ts - ts*)/(settling_tolerance ts*)``; ``max |r| <= 1`` means met.

``P`` (one gain, two targets)
    Least squares: ``r_os^2 + r_ts^2`` over ``log Kp`` on a grid around the rule
    ``Kp0 = 4/(K ts*)`` (the 2 % settling time of the integrating loop ``K Kp/s``), then
    :func:`scipy.optimize.minimize_scalar` (bounded) in the best grid cell.
``PD``, ``PI`` (two gains, two targets)
    The 2 % settling time is only *piecewise* continuous in the gains: it jumps by about
    half an oscillation period when another peak leaves the band, so a gradient solver
    in the gain plane stalls on the jumps.  The overshoot, in contrast, is continuous and
    grows with the loop gain.  The problem is therefore reduced to one dimension: for a
    controller *shape* (``Kd/Kp`` [s] or ``Ki/Kp`` [1/s]) the ``Kp`` that gives the target
    overshoot is found with :func:`scipy.optimize.brentq`; the settling time along that
    curve is scanned over a geometric grid of shapes and each sign change of
    ``ts - ts*`` is refined with ``brentq`` (a jump is recognised because the refined
    point misses the target).  There are usually two solutions (for the paper's
    plant: a small and a large ``Kd``); the secondary objective takes the one with the
    **largest Kp**, i.e. the smallest ramp error ``M/Kp`` (the paper's Sec. 3.1) -
    this is the branch of Table 1.
``PID`` (three gains, two targets)
    A one-parameter family of solutions; a third condition makes the answer unique.  The
    default (``pid_objective='max_kp'``) first places the two zeros of ``Gc`` together,
    ``Gc = Kd (s + z)^2/s`` (``Kp = 2 Kd z``, ``Ki = Kd z^2``), the shape of the paper's
    Table 1 PID (its zeros are ``5.2 +- 0.05j`` rad/s), and runs the same shape search over
    ``z``; among the solutions it takes the **largest Kp** like ``PD``.
    ``pid_objective='max_gain_margin'`` then frees the three gains and maximises the gain
    margin (the paper's robustness measure, ``K_max = K GM``) with SLSQP subject to
    ``|r_os|, |r_ts| <= 0.5``, starting from that solution (a local maximum; every
    candidate visited inside the band is kept and the best returned).

Every stable gain (when the shape families above miss)
    A shape family covers one line of shapes only; a target it misses may still be met
    elsewhere (e.g. no double-zero PID settles in 1.2 s with 2 %
    overshoot, a PID with a slow integral does).  The whole stable gain space of the
    structure is then searched as families of shapes that span it - PD: ``Td = Kd/Kp`` in
    ``tau [0.005, 40]``; PI: ``Ti = Kp/Ki`` in ``ts* [0.01, 300]``; PID: rows of ``Ti`` at
    three fixed ``Td`` and rows of ``Td`` at three fixed ``Ti`` - with ``Kp`` along each
    shape's whole stable ray (up to its gain margin).  On each ray *every* root of
    ``overshoot = target`` is found (an extremum of the overshoot close to the target is
    located first, so a dip or a hump does not hide two roots), on a 0.8 ms map step;
    settling-time crossings between neighbouring shapes of a branch are refined with
    brentq, and the matches are confirmed on the fine step, largest ``Kp`` first.  If no
    match holds, the overshoot is aimed 0.4 tolerances above and below the target (a
    target at the 2 % band puts the first peak on the band's edge, where the settling time
    jumps), then a Nelder-Mead search on the fine step starts from the nearest points.

Not reachable
    When no stable gains of the structure are found to meet both targets, :func:`tune`
    returns the **nearest** gains found (least ``r_os^2 + r_ts^2``) with
    ``converged=False``, the deviations and a one-line ``reason`` saying how far they are.
    A target that sits exactly on a fold of the overshoot (the top of its hump over
    ``Kp``) can be missed by the search; the nearest found is then within a few
    tolerances.

Unstable candidates (growing or unsettled responses) never match; the result is
checked with :func:`forcectl_ros.analysis.margins.stability_margins` and its metrics are
recomputed with :func:`forcectl_ros.analysis.stepmetrics.closed_loop_step`.  The search runs on
:func:`measured_step` - the same discrete recursion as
:func:`~forcectl_ros.analysis.stepmetrics.loop_simulation`, written as a closed-loop transfer
function in ``z^-1`` through :func:`scipy.signal.lfilter` (about ten times faster; a test
locks the agreement).  Fixed grids and starts make every result repeatable.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy import optimize, signal
from scipy.linalg import expm

from ..analysis.margins import MarginCache, Margins
from ..analysis.model import PidGains, Plant, delay_free_polynomials
from ..analysis.stepmetrics import StepMetrics, closed_loop_step, fine_step, step_metrics
from ..base.errors import InfeasibleDesignError, ParameterError, ParameterTypeError

__all__ = ['STRUCTURES', 'MIN_SETTLING_TIME', 'MAX_SETTLING_TIME', 'TuningResult', 'tune',
           'measured_step', 'loop_filter']

STRUCTURES = ('P', 'PI', 'PD', 'PID')
"""Controller structures :func:`tune` accepts."""

_STEP = 1e-4              # fine step of the model [s], as stepmetrics' default
_PENALTY = 1.0e3          # residual of an unsettled candidate [tolerance units]
_PID_BAND = 0.5           # PID: targets held to half the tolerance while maximising GM
_PID_ZETAS = (1.0,)       # damping of the PID zero pair (Table 1's shape), tried first
_MAP_STEP = 8e-4          # fine step of the search of the whole gain space [s]
_SHAPES = 40              # shapes per family (PD: Td, PI: Ti; PID rows: every third one)
_RAY_POINTS = 14          # Kp samples along a shape's stable ray
_PID_TD_ROWS = (0.01, 0.3, 3.0)   # PID: fixed Td/tau of the PI-like rows
_PID_TI_ROWS = (0.3, 3.0, 30.0)   # PID: fixed Ti/ts of the PD-like rows
_CONFIRM = 6              # matches (largest Kp first) confirmed on the fine step
_POLISH_STARTS = 2        # without a match: local searches from the nearest points
_POLISH_EVALUATIONS = 80  # fine-step responses per local search, at most


@dataclass(frozen=True)
class TuningResult:
    """
    Gains tuned to a settling time and an overshoot, with what they achieve.

    Attributes
    ----------
    structure : str
        ``'P'``, ``'PI'``, ``'PD'`` or ``'PID'``.
    gains : PidGains
        The tuned gains (``kd = 0`` without D, ``ki = 0`` without I).
    step : StepMetrics
        Achieved metrics of the measured-force step response (``overshoot_percent`` [%],
        ``settling_time`` [s], 2 % band), from
        :func:`~forcectl_ros.analysis.stepmetrics.closed_loop_step`.
    target_settling_time : float
        Requested 2 % settling time [s].
    target_overshoot_percent : float
        Requested overshoot [%].
    margins : Margins
        Continuous exact-delay margins of the tuned loop.
    gain_margin, gain_margin_db, phase_margin_deg : float
        Copies of the ``margins`` fields [-], [dB], [deg].
    converged : bool
        Both targets met within the tolerances.  ``False``: no stable gains of the
        structure meet them and the result is the nearest found (least ``cost``).
    cost : float
        ``r_os^2 + r_ts^2`` in tolerance units at the result [-].
    secondary_objective : str
        How the solution was chosen among several: ``'least_squares'`` (P),
        ``'max_kp'`` (PD, PI, PID zero pair), ``'max_gain_margin'`` (PID on request).
    evaluations : int
        Step responses computed by the search.
    overshoot_deviation : float
        Achieved minus target overshoot [percentage points].
    settling_deviation : float
        Achieved minus target settling time [s] (``inf`` if it never settles).
    overshoot_tolerance : float
        Accepted ``|overshoot_deviation|`` [percentage points].
    settling_tolerance : float
        Accepted ``|settling_deviation|`` [s].
    reason : str
        ``''`` when converged, else one line naming the target missed and how far the
        nearest gains are.
    """

    structure: str
    gains: PidGains
    step: StepMetrics
    target_settling_time: float
    target_overshoot_percent: float
    margins: Margins
    gain_margin: float
    gain_margin_db: float
    phase_margin_deg: float
    converged: bool
    cost: float
    secondary_objective: str
    evaluations: int
    overshoot_deviation: float = math.nan
    settling_deviation: float = math.nan
    overshoot_tolerance: float = math.nan
    settling_tolerance: float = math.nan
    reason: str = ''

    def to_dict(self):
        """
        Return the JSON-ready summary (``inf`` stays a float; the CLI encoder writes "inf").

        Returns
        -------
        dict
            ``structure``, ``gains {kp, kd, ki}``, ``step {overshoot_percent,
            settling_time}``, ``target {settling_time, overshoot_percent}``, the margin
            fields, ``converged``, ``cost``, ``secondary_objective``, ``evaluations``,
            ``deviation {overshoot_percent, settling_time}``, ``tolerance
            {overshoot_percent, settling_time}`` and ``reason``.
        """
        m = self.margins
        return {
            'structure': self.structure,
            'gains': {'kp': self.gains.kp, 'kd': self.gains.kd, 'ki': self.gains.ki},
            'step': {'overshoot_percent': float(self.step.overshoot_percent),
                     'settling_time': float(self.step.settling_time)},
            'target': {'settling_time': self.target_settling_time,
                       'overshoot_percent': self.target_overshoot_percent},
            **m.to_dict(),
            'converged': self.converged,
            'cost': self.cost,
            'secondary_objective': self.secondary_objective,
            'evaluations': self.evaluations,
            'deviation': {'overshoot_percent': self.overshoot_deviation,
                          'settling_time': self.settling_deviation},
            'tolerance': {'overshoot_percent': self.overshoot_tolerance,
                          'settling_time': self.settling_tolerance},
            'reason': self.reason,
        }


def loop_filter(plant, gains, *, step=_STEP):
    """
    Return the fine-step loop as ``z^-1`` polynomials: ``(h, b, a)``.

    The loop of :func:`forcectl_ros.analysis.stepmetrics.loop_simulation` (zero-order hold on the
    error over the fine step ``h``, the delay ``T`` a buffer of ``T/h`` samples) is
    linear and time invariant: with ``P(z)`` the ZOH discretisation of ``K Gc G G_LP``
    and ``n = T/h``, ``b/a = z^-n P(z)`` is the open loop, so ``b/(a + b)`` is the
    set-point to measured-force response and ``a/(a + b)`` the sensitivity, ready for
    :func:`scipy.signal.lfilter`.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    step : float
        Target fine step [s]; shortened so that ``T`` is a whole number of steps.

    Returns
    -------
    tuple
        ``h`` [s] and the coefficient arrays ``b``, ``a`` (same length).

    Notes
    -----
    Accuracy against :func:`~forcectl_ros.analysis.stepmetrics.loop_simulation`: 1e-7 of a unit
    step without integral action.  With it, four poles lie within 0.2 % of ``z = 1`` and
    the direct form loses digits: 1.5e-4 of a unit step, and a ramp-driven error drifts
    by about 1 % of its peak after seconds.  Good for a search; report with the
    reference functions.
    """
    h, lag = fine_step(plant.delay, step)
    num, den = delay_free_polynomials(plant, gains)
    phi, gamma = _zoh_core(tuple(float(c) for c in den), h)
    order = len(den) - 1
    out = np.zeros(order)
    out[order - len(num):] = np.asarray(num, dtype=float) / den[0]
    b_open, a_open = signal.ss2tf(phi, gamma, out[np.newaxis, :], np.zeros((1, 1)))
    b_open = np.atleast_1d(np.squeeze(b_open))
    a_open = np.atleast_1d(np.asarray(a_open, dtype=float))
    size = max(len(a_open), lag + len(b_open))
    b = np.zeros(size)
    b[lag:lag + len(b_open)] = b_open
    a = np.zeros(size)
    a[:len(a_open)] = a_open
    return h, b, a


def measured_step(plant, gains, duration, *, step=_STEP):
    """
    Return the unit step response of the measured force, vectorised.

    The same loop as :func:`forcectl_ros.analysis.stepmetrics.closed_loop_step` (see
    :func:`loop_filter`), run through :func:`scipy.signal.lfilter`.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    duration : float
        Simulated time [s], > 0.
    step : float
        Target fine step [s]; shortened so that ``T`` is a whole number of steps.

    Returns
    -------
    tuple of ndarray
        ``(t, y)``: time [s] and measured force per newton of set-point step [-].
    """
    if not (math.isfinite(duration) and duration > 0.0):
        raise ParameterError('duration', f'must be > 0 (got {duration!r})')
    h, b, a = loop_filter(plant, gains, step=step)
    count = int(math.ceil(duration / h - 1e-9)) + 1
    with np.errstate(over='ignore', invalid='ignore'):
        y = signal.lfilter(b, a + b, np.ones(count))
    return np.arange(count) * h, y


@functools.lru_cache(maxsize=64)
def _zoh_core(den, h):
    """
    Return ``(Phi, Gamma)``: the ZOH discretisation over ``h`` of ``1/den(s)``'s realisation.

    In the controllable canonical form the state matrix and the input vector depend on the
    denominator only (the plant and the structure), the numerator (the gains) only sets
    the output row; one matrix exponential per plant and step serves every candidate.
    """
    a, b, _, _ = signal.tf2ss([1.0], list(den))
    n = a.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n] = a * h
    block[:n, n:] = b * h
    exponential = expm(block)
    return exponential[:n, :n], exponential[:n, n:]


@dataclass(frozen=True)
class _Point:
    """One evaluated candidate (metrics from the vectorised model)."""

    gains: PidGains
    overshoot: float
    settling: float
    residuals: tuple

    @property
    def cost(self):
        return float(self.residuals[0] ** 2 + self.residuals[1] ** 2)

    @property
    def worst(self):
        return float(max(abs(self.residuals[0]), abs(self.residuals[1])))


class _Problem:
    """Targets, tolerances and a cache of evaluated gains."""

    def __init__(self, plant, settling_time, overshoot, overshoot_tolerance,
                 settling_tolerance):
        self.plant = plant
        self.settling_time = settling_time
        self.overshoot = overshoot
        self.overshoot_tolerance = overshoot_tolerance
        self.settling_tolerance = settling_tolerance
        self.duration = 2.5 * settling_time + 0.5
        self.cache = {}
        self.margins = MarginCache(plant)

    def evaluate(self, gains, step=_STEP):
        key = (gains.kp, gains.kd, gains.ki, step)
        point = self.cache.get(key)
        if point is None:
            point = self._evaluate(gains, step)
            self.cache[key] = point
        return point

    def _evaluate(self, gains, step):
        t, y = measured_step(self.plant, gains, self.duration, step=step)
        if not (np.all(np.isfinite(y)) and np.max(np.abs(y)) < 10.0):
            return _Point(gains, math.inf, math.inf, (_PENALTY, _PENALTY))
        metrics = step_metrics(t, y, final=1.0)
        overshoot = float(metrics.overshoot_percent)
        settling = float(metrics.settling_time)
        if not settling < 0.9 * self.duration:
            return _Point(gains, overshoot, math.inf,
                          ((overshoot - self.overshoot) / self.overshoot_tolerance, _PENALTY))
        return _Point(gains, overshoot, settling, self.residuals(overshoot, settling))

    def residuals(self, overshoot, settling):
        return ((overshoot - self.overshoot) / self.overshoot_tolerance,
                (settling - self.settling_time) / (self.settling_tolerance
                                                   * self.settling_time))


MIN_SETTLING_TIME = 1e-3
"""Shortest settling-time target [s] :func:`tune` takes."""
MAX_SETTLING_TIME = 60.0
"""Longest settling-time target [s] :func:`tune` takes (its search simulates about three)."""


def _check_inputs(plant, structure, settling_time, overshoot_percent, overshoot_tolerance,
                  settling_tolerance):
    if not isinstance(plant, Plant):
        raise ParameterTypeError('plant', 'must be a forcectl_ros.analysis.model.Plant '
                                 f'(got {type(plant).__name__})')
    if not isinstance(structure, str) or structure.strip().upper() not in STRUCTURES:
        raise ParameterError('design.structure',
                             f'must be one of {", ".join(STRUCTURES)} (got {structure!r})')
    values = {}
    for key, value, rule in (
            ('tune.settling_time', settling_time, 'positive'),
            ('tune.overshoot', overshoot_percent, 'percent'),
            ('overshoot_tolerance', overshoot_tolerance, 'positive'),
            ('settling_tolerance', settling_tolerance, 'fraction')):
        if isinstance(value, bool):
            raise ParameterTypeError(key, f'must be a number (got {value!r})')
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ParameterTypeError(key, f'must be a number (got {value!r})') from None
        if rule == 'positive' and not (number > 0.0 and math.isfinite(number)):
            raise ParameterError(key, f'must be a finite number > 0 (got {value!r})')
        if key == 'tune.settling_time' and not (MIN_SETTLING_TIME <= number
                                                <= MAX_SETTLING_TIME):
            # the search simulates a few settling times at the fine step: 1e300 s asked
            # numpy for an array beyond its dimensions, 1e-300 s overflowed a logarithm
            raise ParameterError(key, f'must be >= {MIN_SETTLING_TIME:g} and <= '
                                      f'{MAX_SETTLING_TIME:g} s (got {value!r})')
        if rule == 'percent' and not 0.0 <= number < 100.0:
            raise ParameterError(key, f'must be >= 0 and < 100 [%] (got {value!r})')
        if rule == 'fraction' and not 0.0 < number < 1.0:
            raise ParameterError(key, f'must be > 0 and < 1 (got {value!r})')
        values[key] = number
    return (structure.strip().upper(), values['tune.settling_time'],
            values['tune.overshoot'], values['overshoot_tolerance'],
            values['settling_tolerance'])


# --- P: least squares over one gain ------------------------------------------------------

def _solve_p(problem, kp0):
    def cost(u):
        return problem.evaluate(PidGains(kp0 * math.exp(u))).cost

    grid = np.linspace(-2.5, 2.5, 26)
    costs = [cost(u) for u in grid]
    best = int(np.argmin(costs))
    low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    found = optimize.minimize_scalar(cost, bounds=(low, high), method='bounded',
                                     options={'xatol': 1e-5})
    candidates = [problem.evaluate(PidGains(kp0 * math.exp(u))) for u in (found.x, grid[best])]
    return min(candidates, key=lambda p: p.cost)


# --- PD, PI: overshoot curve, then settling-time roots along it ---------------------------

class _ShapeSearch:
    """``Kp`` for the target overshoot at a given shape, and the settling time there."""

    def __init__(self, problem, structure, kp0, zeta=1.0):
        self.problem = problem
        self.structure = structure
        self.kp_guess = kp0
        self.zeta = zeta
        target = problem.overshoot
        # a 0 % target has no sign change: aim at a quarter of the tolerance instead
        self.overshoot_goal = max(target, 0.25 * problem.overshoot_tolerance)

    def gains(self, shape, kp):
        if self.structure == 'PD':
            return PidGains(kp, shape * kp)
        if self.structure == 'PI':
            return PidGains(kp, 0.0, shape * kp)
        # PID with its zeros at |s| = z = shape, damping zeta: Kd (s^2 + 2 zeta z s + z^2)/s
        return PidGains(kp, kp / (2.0 * self.zeta * shape), kp * shape / (2.0 * self.zeta))

    def _excess(self, shape, log_kp):
        point = self.problem.evaluate(self.gains(shape, math.exp(log_kp)))
        if not math.isfinite(point.overshoot):
            return 1.0e3
        return point.overshoot - self.overshoot_goal

    def first_crossing(self, shape):
        """
        Scan ``Kp`` upward from ``Kp0/30`` to the first rise of the overshoot through the goal.

        With an integral term the overshoot is large at a very small gain (a sluggish,
        integral-dominated response), falls, then grows again towards instability; the
        rising crossing is the usual solution.
        """
        step = math.log(1.6)
        low = math.log(self.kp_guess / 30.0)
        f_low = self._excess(shape, low)
        for _ in range(30):
            high = low + step
            f_high = self._excess(shape, high)
            if f_low < 0.0 < f_high:
                return self._root(shape, low, high)
            low, f_low = high, f_high
        return None

    def solve(self, shape):
        """Return the point on the overshoot curve at ``shape`` (None if none is found)."""
        step = math.log(1.6)
        low = math.log(self.kp_guess)
        f_low = self._excess(shape, low)
        high, f_high = low, f_low
        for _ in range(10):
            if f_low < 0.0 < f_high:
                break
            if f_low >= 0.0:
                high, f_high = low, f_low
                low -= step
                f_low = self._excess(shape, low)
            else:
                low, f_low = high, f_high
                high += step
                f_high = self._excess(shape, high)
        else:
            return None
        return self._root(shape, low, high)

    def _root(self, shape, low, high):
        log_kp = optimize.brentq(lambda u: self._excess(shape, u), low, high, xtol=2e-5)
        point = self.problem.evaluate(self.gains(shape, math.exp(log_kp)))
        if not math.isfinite(point.settling):
            return None  # a sluggish or unsettled response: not a solution
        self.kp_guess = point.gains.kp
        return point


def _solve_shape(problem, structure, kp0, shapes, zeta=1.0):
    """
    Scan shapes, refine the settling-time roots, return ``(best, fallback)``.

    ``best`` is the matching point with the largest ``Kp`` (``None`` if none matches),
    polished towards the exact settling time when it sits next to a jump; ``fallback``
    is the scanned point of least cost (for the infeasibility message).
    """
    search = _ShapeSearch(problem, structure, kp0, zeta)
    scanned = []
    for shape in shapes:
        point = search.solve(shape) if scanned else search.first_crossing(shape)
        if point is not None:
            scanned.append((math.log(shape), point))
    matched = [(ls, p) for ls, p in scanned if p.worst <= 1.0]
    for (ls0, p0), (ls1, p1) in zip(scanned[:-1], scanned[1:]):
        g0 = p0.settling - problem.settling_time
        g1 = p1.settling - problem.settling_time
        if g0 * g1 > 0.0:
            continue
        search.kp_guess = p0.gains.kp
        sign = math.copysign(1.0, g1)

        def gap(log_shape, sign=sign):
            point = search.solve(math.exp(log_shape))
            if point is None:
                return sign * 1.0e3
            return point.settling - problem.settling_time

        try:
            root = optimize.brentq(gap, ls0, ls1, xtol=1e-4)
        except ValueError:  # the overshoot curve has another branch at an end: skip
            continue
        point = search.solve(math.exp(root))
        if point is not None and point.worst <= 1.0:
            matched.append((root, point))
    fallback = min((p for _, p in scanned), key=lambda p: p.cost, default=None)
    if not matched:
        return None, fallback
    log_shape, best = max(matched, key=lambda item: item[1].gains.kp)
    if best.worst > 0.2:
        best = _polish(search, log_shape, best, np.diff(np.log(shapes)).mean())
    return best, fallback


def _polish(search, log_shape, point, spacing):
    """Minimise the cost over the shape within half a grid cell (next to a jump or an end)."""
    search.kp_guess = point.gains.kp
    found = {}

    def cost(u):
        candidate = search.solve(math.exp(u))
        if candidate is None:
            return 2.0 * _PENALTY ** 2
        found[u] = candidate
        return candidate.cost

    optimize.minimize_scalar(cost, bounds=(log_shape - 0.5 * spacing,
                                           log_shape + 0.5 * spacing),
                             method='bounded', options={'xatol': 1e-4, 'maxiter': 20})
    return min([point, *found.values()], key=lambda p: p.cost)


# --- PID: restore the targets, then maximise the gain margin -----------------------------

def _solve_pid(problem, start):
    reference = np.array([start.kp, max(start.kd, 1e-3 * start.kp),
                          max(start.ki, 0.2 * start.kp / problem.settling_time)])

    def gains(u):
        u = np.clip(np.asarray(u, dtype=float), -6.0, 6.0)
        kp, kd, ki = reference * np.exp(u)
        return PidGains(float(kp), float(kd), float(ki))

    def residuals(u):
        return np.array(problem.evaluate(gains(u)).residuals)

    x0 = np.zeros(3)
    if problem.evaluate(gains(x0)).worst > _PID_BAND:  # restore the targets first
        x0 = optimize.least_squares(residuals, x0, method='trf', diff_step=2e-3, xtol=1e-8,
                                    ftol=1e-10, max_nfev=60).x
    kept = {}

    def keep(u):
        point = problem.evaluate(gains(u))
        if point.worst <= _PID_BAND:
            kept[(point.gains.kp, point.gains.kd, point.gains.ki)] = point
        return point

    def objective(u):
        point = keep(u)
        margin = problem.margins(point.gains).gain_margin if point.worst < _PENALTY else 0.0
        return -math.log(min(max(margin, 1e-6), 1e6))

    def band(u):
        r_os, r_ts = keep(u).residuals
        return np.array([_PID_BAND - r_os, _PID_BAND + r_os, _PID_BAND - r_ts,
                         _PID_BAND + r_ts])

    keep(x0)
    optimize.minimize(objective, x0, method='SLSQP',
                      constraints=[{'type': 'ineq', 'fun': band}],
                      bounds=[(-6.0, 6.0)] * 3,
                      options={'maxiter': 25, 'ftol': 1e-6, 'eps': 2e-3})
    stable = [p for p in kept.values() if problem.margins(p.gains).stable]
    if stable:
        return max(stable, key=lambda p: (problem.margins(p.gains).gain_margin, -p.cost))
    return problem.evaluate(gains(x0))


# --- every stable gain: families of shapes, every overshoot root along each ray ----------

class _Family:
    """
    A one-parameter family of controller shapes with ``Kp`` free along each shape.

    ``make(shape, kp)`` is linear in ``kp`` (the shape fixes ``Kd/Kp`` and ``Ki/Kp``), so
    along a shape the loop is stable for ``Kp`` below ``Kp_crit = GM(make(shape, 1))``: the
    ray of a shape is ``Kp`` in ``Kp_crit [1e-3, 0.98]`` and covers every stable gain of that
    shape.  Every root of ``overshoot(Kp) = target`` on the ray is found (the overshoot of an
    integral-dominated loop falls, then rises again), on the coarse map step.
    """

    def __init__(self, problem, make, shapes, goal=None, step=_MAP_STEP):
        self.problem = problem
        self.make = make
        self.shapes = np.asarray(shapes, dtype=float)
        self.goal = (max(problem.overshoot, 0.25 * problem.overshoot_tolerance)
                     if goal is None else goal)
        self.step = step

    def like(self, goal=None, step=None):
        """Return the same family aiming at another overshoot or on another step."""
        return _Family(self.problem, self.make, self.shapes,
                       self.goal if goal is None else goal, self.step if step is None else step)

    def _excess(self, shape, log_kp):
        point = self.problem.evaluate(self.make(shape, math.exp(log_kp)), self.step)
        if not math.isfinite(point.overshoot):
            return 1.0e3, point
        return point.overshoot - self.goal, point

    def roots(self, shape):
        """Return the points (map step) on the ray of ``shape`` with the target overshoot."""
        margin = self.problem.margins(self.make(shape, 1.0))
        if not margin.gain_margin > 0.0:
            return []
        top = math.log(0.98 * min(margin.gain_margin, 1e6))
        grid = list(np.linspace(top - math.log(1e3), top, _RAY_POINTS))
        values = [self._excess(shape, u)[0] for u in grid]
        # an extremum of the overshoot near the goal may hide two roots in one interval
        reach = 2.0 * self.problem.overshoot_tolerance
        for i in range(1, len(grid) - 1):
            a, b, c = values[i - 1], values[i], values[i + 1]
            low, high = grid[i - 1], grid[i + 1]
            if a * b < 0.0 or b * c < 0.0 or abs(b) > reach:
                continue
            if b < a and b < c:        # a dip staying above the goal
                sign = 1.0
            elif b > a and b > c:      # a hump staying below it
                sign = -1.0
            else:
                continue
            found = optimize.minimize_scalar(lambda u, sign=sign: sign * self._excess(shape, u)[0],
                                             bounds=(low, high), method='bounded',
                                             options={'xatol': 1e-3, 'maxiter': 12})
            grid.append(float(found.x))
            values.append(self._excess(shape, float(found.x))[0])
        order = np.argsort(grid)
        grid, values = [grid[i] for i in order], [values[i] for i in order]
        roots = []
        for i in range(len(grid) - 1):
            if values[i] * values[i + 1] < 0.0:
                roots.append(self._root(shape, grid[i], grid[i + 1]))
        return roots

    def near(self, shape, log_kp, *, whole_ray=True, span=1.4):
        """
        Return the root nearest ``log_kp``: a local bracket first, then the whole ray.

        Without ``whole_ray`` the point of least ``|overshoot - goal|`` near ``log_kp`` is
        returned when there is no root close by (the goal just out of reach of a dip).
        """
        step = math.log(span)
        low, high = log_kp - step, log_kp + step
        (f_low, p_low), (f_mid, p_mid), (f_high, p_high) = (
            self._excess(shape, u) for u in (low, log_kp, high))
        if f_low * f_mid <= 0.0:
            return self._root(shape, low, log_kp) if f_low * f_mid < 0.0 else p_mid
        if f_mid * f_high < 0.0:
            return self._root(shape, log_kp, high)
        if not whole_ray:
            return min((p_low, p_mid, p_high), key=lambda p: abs(p.overshoot - self.goal))
        roots = self.roots(shape)
        return min(roots, key=lambda p: abs(math.log(p.gains.kp) - log_kp), default=None)

    def _root(self, shape, low, high):
        log_kp = optimize.brentq(lambda u: self._excess(shape, u)[0], low, high, xtol=1e-4)
        return self._excess(shape, log_kp)[1]

    def solutions(self):
        """
        Return ``(matches, scanned)``: ``(shape, point)`` meeting both targets, all points.

        Between neighbouring shapes, roots of one branch (nearest ``Kp``) whose settling
        times straddle the target are refined with brentq over the shape; a settling-time
        jump across the target (a peak leaving the band) is recognised because the refined
        point misses.
        """
        problem = self.problem
        target = problem.settling_time
        rows = [self.roots(shape) for shape in self.shapes]
        scanned = [p for row in rows for p in row]
        matches = [(shape, p) for shape, row in zip(self.shapes, rows) for p in row
                   if p.worst <= 1.0]
        for i in range(len(self.shapes) - 1):
            for a in rows[i]:
                if not math.isfinite(a.settling) or not rows[i + 1]:
                    continue
                b = min(rows[i + 1], key=lambda p: abs(math.log(p.gains.kp / a.gains.kp)))
                if not math.isfinite(b.settling) or abs(math.log(b.gains.kp / a.gains.kp)) > 1.0:
                    continue
                if (a.settling - target) * (b.settling - target) > 0.0:
                    continue
                s0, s1 = self.shapes[i], self.shapes[i + 1]
                k0, k1 = math.log(a.gains.kp), math.log(b.gains.kp)
                sign = math.copysign(1.0, b.settling - target)
                seen = []

                def gap(shape, s0=s0, s1=s1, k0=k0, k1=k1, sign=sign, seen=seen):
                    guess = k0 + (k1 - k0) * (shape - s0) / (s1 - s0)
                    point = self.near(shape, guess)
                    if point is None or not math.isfinite(point.settling):
                        return sign * 1.0e3
                    seen.append((shape, point))
                    return point.settling - target

                try:
                    optimize.brentq(gap, s0, s1, xtol=1e-4, maxiter=30)
                except (ValueError, RuntimeError):
                    pass
                matches += [(shape, p) for shape, p in seen if p.worst <= 1.0]
                scanned += [p for _, p in seen]
        return matches, scanned

    def confirm(self, shape, point):
        """
        Return the match on the fine step near a map-step match (None if it does not hold).

        The overshoot root is solved again on the fine step at the same shape; if the
        settling time then misses, it is solved for over the shape within one grid cell.
        """
        same = self.problem.evaluate(point.gains)   # the same gains on the fine step
        if same.worst <= 0.3:
            return same
        fine = self.like(step=_STEP)
        found = fine.near(shape, math.log(point.gains.kp), whole_ray=False, span=1.05)
        if found is None or min(found.worst, same.worst) <= 1.0:
            return min([p for p in (same, found) if p is not None], key=lambda p: p.cost)
        spacing = float(np.mean(np.diff(self.shapes))) if len(self.shapes) > 1 else 0.5
        target = self.problem.settling_time
        seen = []

        def gap(value):
            candidate = fine.near(value, math.log(found.gains.kp), whole_ray=False, span=1.05)
            if candidate is None or not math.isfinite(candidate.settling):
                return math.nan
            seen.append(candidate)
            return candidate.settling - target

        here = found.settling - target
        for side in (-spacing, spacing):
            there = gap(shape + side)
            if math.isfinite(here) and math.isfinite(there) and here * there < 0.0:
                try:
                    optimize.brentq(lambda v: np.nan_to_num(gap(v), nan=1e3),
                                    min(shape, shape + side), max(shape, shape + side),
                                    xtol=1e-4, maxiter=20)
                except (ValueError, RuntimeError):
                    pass
                break
        return min(seen + [found], key=lambda p: p.cost)


def _families(problem, structure, kp0):
    """Return the shape families that together span the structure's stable gains."""
    tau, ts = problem.plant.robot_time_constant, problem.settling_time
    td = np.log(tau * np.geomspace(0.005, 40.0, _SHAPES))
    ti = np.log(ts * np.geomspace(0.01, 300.0, _SHAPES))

    def pd(shape, kp):
        return PidGains(kp, kp * math.exp(shape))

    def pi(shape, kp):
        return PidGains(kp, 0.0, kp / math.exp(shape))

    if structure == 'PD':
        return [_Family(problem, pd, td)]
    if structure == 'PI':
        return [_Family(problem, pi, ti)]
    families = []
    for fixed in tau * np.array(_PID_TD_ROWS):   # PI-like rows: Ti free at a fixed Td
        families.append(_Family(
            problem, lambda shape, kp, td=fixed: PidGains(kp, kp * td, kp / math.exp(shape)),
            ti[::3]))
    for fixed in ts * np.array(_PID_TI_ROWS):    # PD-like rows: Td free at a fixed Ti
        families.append(_Family(
            problem, lambda shape, kp, ti=fixed: PidGains(kp, kp * math.exp(shape), kp / ti),
            td[::3]))
    return families


def _search_space(problem, structure, kp0):
    """
    Search every stable gain of the structure for the targets.

    Each family is scanned on the map step for the target overshoot; when that finds no
    match the overshoot is aimed 0.4 tolerances above and below it (a target at the 2 %
    band puts the first peak on the band's edge, where the settling time jumps).  Map-step
    matches are confirmed on the fine step (largest ``Kp`` first).

    Returns
    -------
    tuple
        ``(matches, scanned)``: points meeting both targets on the fine step, and the
        best points examined (fine step, for the nearest).
    """
    families = _families(problem, structure, kp0)
    offset = 0.4 * problem.overshoot_tolerance
    goals = [problem.overshoot, problem.overshoot + offset, problem.overshoot - offset]
    scanned, confirmed = [], []
    for goal in goals:
        if goal < 0.25 * problem.overshoot_tolerance and goal != problem.overshoot:
            continue
        matches = []
        for family in families:
            family = family.like(goal=max(goal, 0.25 * problem.overshoot_tolerance))
            found, seen = family.solutions()
            matches += [(family, shape, point) for shape, point in found]
            scanned += seen
        for family, shape, point in sorted(matches, key=lambda m: -m[2].gains.kp)[:_CONFIRM]:
            fine = family.confirm(shape, point)
            if fine is not None and fine.worst <= 1.0:
                confirmed.append(fine)   # the largest Kp that holds on the fine step
                break
        if confirmed:
            break
    nearest = sorted({(p.gains.kp, p.gains.kd, p.gains.ki): problem.evaluate(p.gains)
                      for p in sorted(scanned, key=lambda p: p.cost)[:12]}.values(),
                     key=lambda p: p.cost)[:_POLISH_STARTS]
    if not confirmed:  # between the families' lines: a local search from the nearest
        for start in list(nearest):
            polished = _polish_gains(problem, structure, start)
            nearest.append(polished)
            if polished.worst <= 1.0:
                confirmed.append(polished)
                break
    return confirmed, nearest


class _Met(Exception):
    """Raised inside a local search by a point that meets the targets."""

    def __init__(self, point):
        super().__init__()
        self.point = point


def _polish_gains(problem, structure, start):
    """Nelder-Mead on ``r_os^2 + r_ts^2`` (fine step) over the log gains, from ``start``."""
    names = ['kp'] + [n for n, c in (('kd', 'D'), ('ki', 'I')) if c in structure]
    base = np.array([getattr(start.gains, name) for name in names])

    def gains(u):
        values = dict(zip(names, base * np.exp(np.clip(u, -4.0, 4.0))))
        return PidGains(values['kp'], values.get('kd', 0.0), values.get('ki', 0.0))

    def cost(u):
        point = problem.evaluate(gains(u))
        if point.worst <= 0.5 and problem.margins(point.gains).stable:
            raise _Met(point)
        return min(point.cost, 2.0 * _PENALTY ** 2)

    simplex = np.vstack([np.zeros(len(names)), 0.05 * np.eye(len(names))])
    try:
        found = optimize.minimize(cost, np.zeros(len(names)), method='Nelder-Mead',
                                  options={'initial_simplex': simplex, 'xatol': 1e-4,
                                           'fatol': 1e-4, 'maxfev': _POLISH_EVALUATIONS})
    except _Met as met:
        return met.point
    return problem.evaluate(gains(found.x))


def tune(plant, structure, settling_time, overshoot_percent, *, overshoot_tolerance=0.5,
         settling_tolerance=0.03, pid_objective='max_kp'):
    """
    Tune gains so the measured-force step meets a settling time and an overshoot.

    Parameters
    ----------
    plant : Plant
        Robot, contact and sensor chain.
    structure : str
        ``'P'``, ``'PI'``, ``'PD'`` or ``'PID'`` (key ``design.structure``).
    settling_time : float
        Target 2 % settling time of the measured force [s], > 0 (key
        ``tune.settling_time``).
    overshoot_percent : float
        Target overshoot of the measured force [%], in ``[0, 100)`` (key
        ``tune.overshoot``).
    overshoot_tolerance : float, optional
        Accepted deviation of the overshoot [percentage points] (default 0.5).
    settling_tolerance : float, optional
        Accepted relative deviation of the settling time [-] (default 0.03).
    pid_objective : {'max_kp', 'max_gain_margin'}
        ``PID`` only: the zero-pair solution with the largest ``Kp`` (default), or that
        solution refined to a larger gain margin with three free gains.

    Returns
    -------
    TuningResult
        Gains, achieved step metrics and margins; ``converged`` tells whether both targets
        are met, otherwise the gains are the nearest found and ``reason`` says how far.

    Raises
    ------
    ParameterError, ParameterTypeError
        For a bad input, naming its key.
    InfeasibleDesignError
        If the search finds no stable gains of the structure at all.

    Notes
    -----
    The step is that of the set-point ``f_d`` with the measured force as output,
    ``L/(1 + L)`` with ``L = K Gc G G_LP e^(-Ts)``; its height does not matter (linear
    model).  See the module docstring for the algorithm and the secondary objectives.

    Examples
    --------
    >>> from forcectl_ros.analysis.model import Plant
    >>> result = tune(Plant(0.05, 0.008, 3000.0, 0.05), 'PD', 0.71, 14.4)
    >>> round(result.gains.kp, 4), round(result.gains.kd, 4)
    (0.0042, 0.0011)
    """
    structure, settling_time, overshoot, overshoot_tolerance, settling_tolerance = (
        _check_inputs(plant, structure, settling_time, overshoot_percent,
                      overshoot_tolerance, settling_tolerance))
    if pid_objective not in ('max_kp', 'max_gain_margin'):
        raise ParameterError('pid_objective', "must be 'max_kp' or 'max_gain_margin' "
                             f'(got {pid_objective!r})')
    problem = _Problem(plant, settling_time, overshoot, overshoot_tolerance,
                       settling_tolerance)
    kp0 = 4.0 / (plant.stiffness * settling_time)
    tau = plant.robot_time_constant
    tried = []   # every solution candidate, for the nearest when none matches
    if structure == 'P':
        point, secondary = _solve_p(problem, kp0), 'least_squares'
        tried.append(point)
    else:
        secondary = 'max_kp'
        if structure == 'PI':
            best, fallback = _solve_shape(problem, 'PI', kp0,
                                          np.geomspace(0.002, 20.0, 13) / settling_time)
        elif structure == 'PID':
            for zeta in _PID_ZETAS:
                best, fallback = _solve_shape(problem, 'PID', kp0,
                                              np.geomspace(0.3, 30.0, 13) / settling_time,
                                              zeta)
                tried.append(fallback)
                if best is not None:
                    break
        else:
            best, fallback = _solve_shape(problem, 'PD', kp0,
                                          tau * np.geomspace(0.05, 20.0, 13))
        tried += [best, fallback]
        if best is None:  # the shape families miss the targets: search every stable gain
            matches, scanned = _search_space(problem, structure, kp0)
            tried += matches + scanned
            matches = [p for p in matches if problem.margins(p.gains).stable]
            best = max(matches, key=lambda p: p.gains.kp, default=None)
        point = best
        if (structure == 'PID' and pid_objective == 'max_gain_margin'
                and point is not None and point.worst <= 1.0):
            point, secondary = _solve_pid(problem, point.gains), 'max_gain_margin'
    candidates = [p for p in tried + [point]
                  if p is not None and math.isfinite(p.overshoot)
                  and problem.margins(p.gains).stable]
    if point is None or point.worst > 1.0:
        if not candidates:
            raise InfeasibleDesignError(
                f'tune.settling_time: no stable {structure} gains found for a settling time '
                f'of {settling_time:g} s with {overshoot:g} % overshoot')
        point = min(candidates, key=lambda p: p.cost)   # the nearest, in tolerance units
    return _result(problem, structure, point, secondary, candidates)


def _result(problem, structure, point, secondary, candidates):
    """Return the reported result: reference-model metrics; the nearest if not met."""
    margins = problem.margins(point.gains)
    metrics = _reference_metrics(problem, point.gains)
    residuals = problem.residuals(metrics.overshoot_percent, metrics.settling_time)
    converged = bool(margins.stable and max(abs(residuals[0]), abs(residuals[1])) <= 1.0)
    if not converged:  # a search point at the band's edge: the nearest candidate instead
        scored = []
        for candidate in sorted(candidates, key=lambda p: p.cost)[:3]:
            reference = _reference_metrics(problem, candidate.gains)
            r = problem.residuals(reference.overshoot_percent, reference.settling_time)
            scored.append((r[0] ** 2 + r[1] ** 2, candidate, reference, r))
        scored.append((residuals[0] ** 2 + residuals[1] ** 2, point, metrics, residuals))
        _, point, metrics, residuals = min(scored, key=lambda item: item[0])
        margins = problem.margins(point.gains)
        converged = bool(margins.stable and max(abs(residuals[0]), abs(residuals[1])) <= 1.0)
    settling = float(metrics.settling_time)
    reason = '' if converged else _nearest_reason(
        structure, problem.settling_time, problem.overshoot,
        _Point(point.gains, float(metrics.overshoot_percent), settling, residuals))
    return TuningResult(
        structure=structure, gains=point.gains, step=metrics,
        target_settling_time=problem.settling_time,
        target_overshoot_percent=problem.overshoot,
        margins=margins, gain_margin=margins.gain_margin,
        gain_margin_db=margins.gain_margin_db, phase_margin_deg=margins.phase_margin_deg,
        converged=converged, cost=float(residuals[0] ** 2 + residuals[1] ** 2),
        secondary_objective=secondary, evaluations=len(problem.cache),
        overshoot_deviation=float(metrics.overshoot_percent) - problem.overshoot,
        settling_deviation=settling - problem.settling_time,
        overshoot_tolerance=problem.overshoot_tolerance,
        settling_tolerance=problem.settling_tolerance * problem.settling_time,
        reason=reason)


def _reference_metrics(problem, gains):
    t, y = closed_loop_step(problem.plant, gains, 1.0, 3.0 * problem.settling_time + 0.5,
                            signal='measured')
    return step_metrics(t, y, final=1.0)


def _nearest_reason(structure, settling_time, overshoot, point):
    target = f'a settling time of {settling_time:g} s with {overshoot:g} % overshoot'
    if math.isfinite(point.settling):
        settling = f'{point.settling:.3g} s ({point.settling - settling_time:+.3g} s)'
    else:
        settling = 'no settling'
    nearest = (f'nearest: {settling}, {point.overshoot:.3g} % '
               f'({point.overshoot - overshoot:+.3g} points), '
               f'{max(abs(point.residuals[0]), abs(point.residuals[1])):.3g} tolerances away')
    key = ('tune.settling_time' if abs(point.residuals[1]) >= abs(point.residuals[0])
           else 'tune.overshoot')
    return f'{key}: no stable {structure} gains reach {target} ({nearest})'
