"""
Identification of the contact loop from a recorded time series.

Fits the model the paper's loop uses, from the normal velocity command to the raw
measured force::

    F(s) = F0 + K e^(-T s) / (s (tau s + 1)) V_cmd(s)

to samples ``(t, cmd_velocity, force)`` recorded in contact, in open or closed loop
(the controller's filter ``filter.time_constant`` is not part of the plant).

Estimator
---------
A continuous-time output-error fit with the exact delay.  The command is held
between samples (zero-order hold, as a robot's velocity interface holds it); the
robot ``1/(s (tau s + 1))`` is integrated exactly over each interval (irregular
intervals are exact too) and the force is read ``T`` late, anywhere inside an
interval (a fractional delay needs no rounding).  ``K``, the robot's unknown
initial velocity and a slow offset (the unknown surface position, a sensor bias,
drift) enter linearly; ``T`` and ``tau`` do not.  They are found by variable
projection: for each ``(T, tau)`` the linear part is solved by least squares, a grid
over ``T`` and ``log tau`` finds the basin and :func:`scipy.optimize.least_squares`
refines it.  Standard uncertainties come from the Jacobian of the full model at the
optimum (``s^2 (J^T J)^-1``, ``s^2`` the residual variance).

Why output error: in closed loop the command is correlated with the sensor noise,
which biases equation-error (ARX) fits; the output-error predictor uses the
commands only, and with white sensor noise its prediction error at the true
parameters is the noise itself, uncorrelated with the delayed, strictly causal
response to the commands, so the fit stays consistent in closed loop.  A
disturbance that is not white (the surface under a moving tool) is absorbed by the
offset model: a cubic spline with knots every ``drift_time`` seconds.

What is excluded and why: samples below ``contact_threshold`` (out of contact the
force is not ``K x``; the robot state still integrates their commands); the first
``max_delay`` of each segment (its force depends on commands before the record);
rows with a non-finite force.  A gap longer than ``max_gap`` (or a non-finite
command) splits the record into segments, each with its own initial velocity and
offset: the command during a gap is unknown.

``robot='euler'`` replaces the exact robot by the forward-Euler robot of
:class:`forcectl_ros.runtime.plant.PlantSimulator` (``x[k+1] = x[k] + dt v[k]``,
``v[k+1] = v[k] + dt/tau (u[k] - v[k])``), so that the simulator's own parameters
are recovered exactly; a physical robot is ``'zoh'`` (the default).  On the
simulator the exact model reads about one sample more delay and one sample less
``tau`` (``docs/identification.md``).

The relay analysis (:func:`relay_analysis`) is the model-free cross-check
(Astrom-Hagglund): a relay of amplitude ``d`` on the filtered force error drives the
loop into a limit cycle at its phase crossover ``w_u``; ``K_u = 4 d / (pi a)`` from
the limit cycle's amplitude ``a`` is the loop's critical proportional gain.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from ..base.errors import ParameterError, RecordingError, checked_number
from .margins import ROBOT_MODELS, discrete_margins, stability_margins
from .model import PidGains, Plant

__all__ = [
    'IdentificationSettings',
    'Identification',
    'RelayAnalysis',
    'CriticalPoint',
    'LoopIdentification',
    'EXCITATION_LIMITS',
    'identify',
    'relay_analysis',
    'critical_point',
    'identify_loop',
    'filter_force',
    'robot_displacement',
]

EXCITATION_LIMITS = {'stiffness': 0.015, 'delay': 0.00025, 'robot_time_constant': 0.05}
"""Largest standard uncertainties of an excited fit: ``K`` and ``tau`` relative (1.5 %, 5 %),
``T`` absolute [s] (0.25 ms): two standard uncertainties within the accuracy a design needs
(K 3 %, T 0.5 ms, tau 10 %)."""

_MIN_SAMPLES = 200
_EXP_SPAN = 500.0       # largest exponent span of one chunk of the recursion




@dataclass(frozen=True)
class IdentificationSettings:
    """
    Options of :func:`identify` (the ``identify.*`` parameters and the contact threshold).

    Attributes
    ----------
    contact_threshold : float
        Samples with a force below it are out of contact and excluded [N], >= 0.
    robot : str
        ``'zoh'`` (a physical robot: exact response to the held command) or
        ``'euler'`` (the forward-Euler robot of the plant simulator).
    max_delay : float
        Largest delay searched [s], > 0; also the warm-up excluded at the start of
        each segment.
    drift_time : float
        Knot spacing of the offset spline [s]: slower drift of the surface or the
        sensor is absorbed; 0 = a constant offset only.
    max_gap : float
        A time step longer than this splits the record [s], > 0.
    max_residual_ratio : float
        Largest RMS of the residual as a multiple of the sensor noise estimated from the
        force's second differences (a model that fits leaves the noise, 1.0); above it the
        fit is not used: the commands were not applied as recorded, or the loop is not
        this model.  0 = no check (a sensor whose own filter colours its noise).
    tau_range : tuple of float
        Search interval of ``tau`` [s].
    """

    contact_threshold: float = 2.0
    robot: str = 'zoh'
    max_delay: float = 0.05
    drift_time: float = 1.0
    max_gap: float = 0.05
    max_residual_ratio: float = 1.5
    tau_range: tuple = (0.001, 1.0)

    def __post_init__(self):
        """Check every field (NaN-safe), naming the parameter key."""
        checked_number('safety.contact_threshold', self.contact_threshold, nonnegative=True)
        if self.robot not in ROBOT_MODELS:
            raise ParameterError('identify.robot_model', f"must be one of "
                                 f"{', '.join(ROBOT_MODELS)} (got {self.robot!r})")
        checked_number('identify.max_delay', self.max_delay, positive=True)
        checked_number('identify.drift_time', self.drift_time, nonnegative=True)
        checked_number('identify.max_gap', self.max_gap, positive=True)
        checked_number('identify.max_residual_ratio', self.max_residual_ratio, nonnegative=True)
        low, high = (checked_number('tau_range', value, positive=True) for value in self.tau_range)
        if not low < high:
            raise ParameterError('tau_range', f'must be increasing (got {self.tau_range!r})')

    @classmethod
    def from_params(cls, params, **overrides):
        """
        Build from a parameter mapping.

        Reads ``safety.contact_threshold``, ``identify.robot_model``,
        ``identify.max_delay``, ``identify.drift_time``, ``identify.max_gap`` and
        ``identify.max_residual_ratio``.
        """
        values = dict(contact_threshold=float(params['safety.contact_threshold']),
                      robot=str(params['identify.robot_model']),
                      max_delay=float(params['identify.max_delay']),
                      drift_time=float(params['identify.drift_time']),
                      max_gap=float(params['identify.max_gap']),
                      max_residual_ratio=float(params['identify.max_residual_ratio']))
        values.update(overrides)
        return cls(**values)


@dataclass(frozen=True)
class Identification:
    """
    The fitted contact model ``F = F0 + K e^(-Ts)/(s (tau s + 1)) V_cmd``.

    Attributes
    ----------
    stiffness, delay, robot_time_constant, offset : float
        ``K`` [N/m], ``T`` [s], ``tau`` [s], ``F0`` [N] (the mean offset over the
        fitted samples); ``nan`` when nothing could be fitted.
    stiffness_std, delay_std, robot_time_constant_std, offset_std : float
        Standard uncertainties (one sigma), same units.
    rms : float
        RMS of the residual [N].
    rms_percent : float
        ``rms`` as a percentage of the measured force range (max - min) of the fitted
        samples [%].
    noise_std : float
        Sensor noise estimated from the second differences of the fitted force samples
        (robust: median absolute deviation; the smooth signal hardly enters) [N].
    residual_ratio : float
        ``rms / noise_std``: about 1 when the model explains all but the noise.
    samples : int
        Samples in the fit (in contact, after each segment's warm-up).
    segments : int
        Pieces the record was split into at gaps.
    excited : bool
        The data determine ``K``, ``T`` and ``tau`` within :data:`EXCITATION_LIMITS`
        and inside the search bounds.
    reason : str
        Why not (empty when excited), or a note.
    robot : str
        Robot model of the fit (``'zoh'`` or ``'euler'``).
    correlation : tuple of tuple
        Correlation matrix of ``(K, T, tau)``.
    t, measured, fitted : ndarray
        The fitted samples: time [s], measured and model force [N] (``nan`` where a
        sample was excluded).
    """

    stiffness: float
    delay: float
    robot_time_constant: float
    offset: float
    stiffness_std: float
    delay_std: float
    robot_time_constant_std: float
    offset_std: float
    rms: float
    rms_percent: float
    noise_std: float
    residual_ratio: float
    samples: int
    segments: int
    excited: bool
    reason: str
    robot: str
    correlation: tuple = ()
    t: np.ndarray = field(default=None, repr=False, compare=False)
    measured: np.ndarray = field(default=None, repr=False, compare=False)
    fitted: np.ndarray = field(default=None, repr=False, compare=False)

    def plant(self, filter_time_constant):
        """
        Return the identified :class:`~forcectl_ros.analysis.model.Plant`.

        Parameters
        ----------
        filter_time_constant : float
            The controller's ``filter.time_constant`` [s] (not identified: it is the
            controller's own).
        """
        return Plant(self.robot_time_constant, self.delay, self.stiffness,
                     filter_time_constant)


# --------------------------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------------------------

def _columns(t, command, force):
    arrays = []
    for name, values in (('t', t), ('cmd_velocity', command), ('force', force)):
        try:
            array = np.asarray(values, dtype=float)
        except (TypeError, ValueError):
            raise RecordingError(f'{name}: must be numbers') from None
        if array.ndim != 1:
            raise RecordingError(f'{name}: must be one column (got shape {array.shape})')
        arrays.append(array)
    t, u, f = arrays
    if not len(t) == len(u) == len(f):
        raise RecordingError(f't, cmd_velocity and force must have the same length '
                             f'(got {len(t)}, {len(u)}, {len(f)})')
    finite = np.isfinite(t)
    t, u, f = t[finite], u[finite], f[finite]
    if len(t) < 2:
        raise RecordingError(f'need at least 2 samples with a finite time (got {len(t)})')
    if np.any(np.diff(t) <= 0.0):
        order = np.argsort(t, kind='stable')
        t, u, f = t[order], u[order], f[order]
        keep = np.concatenate([[True], np.diff(t) > 0.0])  # first of equal stamps
        t, u, f = t[keep], u[keep], f[keep]
    return t, u, f


def _segments(t, u, max_gap):
    """Return ``[(start, stop)]`` index ranges without a gap or a non-finite command."""
    breaks = np.nonzero(np.diff(t) > max_gap)[0] + 1
    bounds = [0, *breaks.tolist(), len(t)]
    out = []
    for start, stop in zip(bounds[:-1], bounds[1:]):
        finite = np.isfinite(u[start:stop])
        # a non-finite command also splits: its interval's motion is unknown
        index = start
        for ok, run in _runs(finite):
            if ok and run >= 2:
                out.append((index, index + run))
            index += run
    return out


def _runs(mask):
    """Yield ``(value, length)`` of the runs of a boolean array."""
    if len(mask) == 0:
        return
    change = np.nonzero(np.diff(mask.astype(np.int8)))[0] + 1
    bounds = [0, *change.tolist(), len(mask)]
    for start, stop in zip(bounds[:-1], bounds[1:]):
        yield bool(mask[start]), stop - start


# --------------------------------------------------------------------------------------------
# Robot response
# --------------------------------------------------------------------------------------------

def _recursion(alpha, b, v0):
    """
    Return ``v`` with ``v[0] = v0`` and ``v[j+1] = alpha[j] v[j] + b[j]`` (vectorised).

    ``v[j] = P[j] (v0 + sum_{i<j} b[i] / P[i+1])`` with ``P`` the running product of
    ``alpha``, evaluated in chunks whose exponent span stays below ``_EXP_SPAN``.
    """
    n = len(alpha) + 1
    v = np.empty(n)
    v[0] = v0
    log_alpha = np.log(alpha)
    start = 0
    while start < n - 1:
        cumulative = np.cumsum(log_alpha[start:])
        stop = start + int(np.searchsorted(-cumulative, _EXP_SPAN, side='right'))
        stop = min(max(stop, start + 1), n - 1)
        log_p = np.concatenate([[0.0], cumulative[:stop - start]])  # P relative to start
        p = np.exp(log_p)
        terms = b[start:stop] * np.exp(-log_p[1:])
        v[start + 1:stop + 1] = p[1:] * (v[start] + np.cumsum(terms))
        start = stop
    return v


def _knots(dt, u, tau, robot, v0):
    """Robot position and velocity at the samples for the held commands ``u`` [m, m/s]."""
    if robot == 'euler':
        a = dt / tau
        v = _recursion(1.0 - a, a * u[:-1], v0)
        x = np.concatenate([[0.0], np.cumsum(dt * v[:-1])])
    else:
        alpha = np.exp(-dt / tau)
        v = _recursion(alpha, (1.0 - alpha) * u[:-1], v0)
        x = np.concatenate([[0.0], np.cumsum(u[:-1] * dt + (v[:-1] - u[:-1]) * tau
                                             * (1.0 - alpha))])
    return x, v


def _at(t, x, v, u, tau, robot, times):
    """Robot position at ``times`` (inside the segment; clamped at its start)."""
    times = np.maximum(times, t[0])
    j = np.clip(np.searchsorted(t, times, side='right') - 1, 0, len(t) - 1)
    s = times - t[j]
    if robot == 'euler':
        return x[j] + v[j] * s
    return x[j] + u[j] * s + (v[j] - u[j]) * tau * -np.expm1(-s / tau)


def robot_displacement(t, command, delay, robot_time_constant, *, robot='zoh',
                       initial_velocity=0.0):
    """
    Return the robot's displacement ``x(t - T)`` driven by the held commands [m].

    The response of ``e^(-Ts)/(s (tau s + 1))`` to ``command`` (held from each
    sample to the next) from rest at ``t[0]`` (velocity ``initial_velocity``), read
    ``delay`` late (0 before ``t[0] + delay``).  ``K`` times it plus ``F0`` is the
    model force of :func:`identify`.

    Parameters
    ----------
    t, command : array_like
        Sample times [s] (increasing) and normal velocity commands [m/s].
    delay, robot_time_constant : float
        ``T`` and ``tau`` [s].
    robot : {'zoh', 'euler'}
    initial_velocity : float
        Robot velocity at ``t[0]`` [m/s].

    Returns
    -------
    ndarray
        [m], one per sample.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(command, dtype=float)
    dt = np.diff(t)
    x, v = _knots(dt, u, float(robot_time_constant), robot, float(initial_velocity))
    return _at(t, x, v, u, float(robot_time_constant), robot, t - float(delay))


# --------------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------------

def _drift_basis(t, drift_time):
    """Offset basis of one segment: constant, or a cubic B-spline (knots every drift_time)."""
    span = t[-1] - t[0]
    if drift_time <= 0.0 or span <= 0.0:
        return np.ones((len(t), 1))
    pieces = max(1, int(math.floor(span / drift_time)))
    if pieces == 1:
        centred = (t - t[0]) / span - 0.5
        return np.column_stack([np.ones(len(t)), centred])
    from scipy.interpolate import BSpline

    inner = np.linspace(t[0], t[-1], pieces + 1)
    knots = np.concatenate([[t[0]] * 3, inner, [t[-1]] * 3])
    return BSpline.design_matrix(np.clip(t, t[0], t[-1]), knots, 3).toarray()


class _Problem:
    """The rows, segments and offset basis of one record; evaluates the model columns."""

    def __init__(self, t, u, f, settings):
        self.settings = settings
        self.t, self.u, self.f = t, u, f
        self.segments = _segments(t, u, settings.max_gap)
        contact = np.isfinite(f) & (f >= settings.contact_threshold)
        use = np.zeros(len(t), dtype=bool)
        for start, stop in self.segments:
            seg = slice(start, stop)
            warm = t[seg] >= t[start] + settings.max_delay
            use[seg] = contact[seg] & warm
        self.contact_samples = int(np.count_nonzero(contact))
        self.use = use
        self.rows = np.nonzero(use)[0]
        self.active = []
        blocks = []
        for start, stop in self.segments:
            mask = (self.rows >= start) & (self.rows < stop)
            if np.any(mask):
                self.active.append((start, stop))
                blocks.append((mask, _drift_basis(t[self.rows[mask]], settings.drift_time)))
        width = sum(basis.shape[1] for _, basis in blocks)
        self.offset_basis = np.zeros((len(self.rows), width))
        col = 0
        for mask, basis in blocks:
            self.offset_basis[mask, col:col + basis.shape[1]] = basis
            col += basis.shape[1]
        self.y = f[self.rows]
        self._segment_rows = []
        for start, stop in self.active:
            index = np.nonzero((self.rows >= start) & (self.rows < stop))[0]
            self._segment_rows.append((index, t[self.rows[index]]))
        if len(self.rows):
            q, _ = np.linalg.qr(self.offset_basis)
            self.q = q
            self.y_perp = self.y - q @ (q.T @ self.y)
        dt_all = np.concatenate([np.diff(t[a:b]) for a, b in self.active]) \
            if self.active else np.zeros(0)
        self.max_dt = float(dt_all.max()) if dt_all.size else 0.0
        self.median_dt = float(np.median(dt_all)) if dt_all.size else 0.0
        self._cache = {}

    def tau_bounds(self):
        low, high = self.settings.tau_range
        if self.settings.robot == 'euler':
            low = max(low, 1.01 * self.max_dt)
        else:
            low = max(low, 0.5 * self.median_dt)
        return low, max(high, 2.0 * low)

    def knots(self, tau):
        key = float(tau)
        cached = self._cache.get(key)
        if cached is None:
            cached = []
            robot = self.settings.robot
            for start, stop in self.active:
                t = self.t[start:stop]
                u = self.u[start:stop]
                dt = np.diff(t)
                forced = _knots(dt, u, tau, robot, 0.0)
                free = _knots(dt, np.zeros_like(u), tau, robot, 1.0)
                cached.append((t, u, forced, free))
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = cached
        return cached

    def columns(self, delay, tau):
        """Model columns at the fitted rows: ``[X_u, X_free per segment]``."""
        robot = self.settings.robot
        a = np.zeros((len(self.rows), 1 + len(self.active)))
        for i, ((t, u, forced, free), (index, times)) in enumerate(
                zip(self.knots(tau), self._segment_rows)):
            at = np.maximum(times - delay, t[0])
            j = np.searchsorted(t, at, side='right') - 1
            np.clip(j, 0, len(t) - 1, out=j)
            step = at - t[j]
            if robot == 'euler':
                a[index, 0] = forced[0][j] + forced[1][j] * step
                a[index, 1 + i] = free[0][j] + free[1][j] * step
            else:
                rise = tau * -np.expm1(-step / tau)
                uj = u[j]
                a[index, 0] = forced[0][j] + uj * step + (forced[1][j] - uj) * rise
                a[index, 1 + i] = free[0][j] + free[1][j] * rise
        return a

    def project(self, a):
        return a - self.q @ (self.q.T @ a)

    def residual(self, delay, tau):
        a = self.project(self.columns(delay, tau))
        gram = a.T @ a
        try:
            beta = np.linalg.solve(gram, a.T @ self.y_perp)
        except np.linalg.LinAlgError:
            beta, *_ = np.linalg.lstsq(a, self.y_perp, rcond=None)
        return self.y_perp - a @ beta, beta

    def cost(self, delay, tau):
        r, _ = self.residual(delay, tau)
        return float(r @ r)


def _search(problem):
    """Grid over (T, log tau), then least-squares refinement; return (T, tau)."""
    from scipy.optimize import least_squares

    max_delay = problem.settings.max_delay
    low, high = problem.tau_bounds()
    taus = np.geomspace(low, high, 15)
    delays = np.linspace(0.0, max_delay, 26)
    best = (math.inf, 0.0, taus[0])
    for tau in taus:
        for delay in delays:
            cost = problem.cost(delay, tau)
            if cost < best[0]:
                best = (cost, delay, tau)
    # finer local grid around the best node before the gradient refinement
    _, d0, t0 = best
    step_d = delays[1] - delays[0]
    ratio = taus[1] / taus[0]
    for tau in t0 * ratio ** np.linspace(-1.0, 1.0, 7):
        if not low <= tau <= high:
            continue
        for delay in np.linspace(d0 - step_d, d0 + step_d, 9):
            if 0.0 <= delay <= max_delay:
                cost = problem.cost(delay, tau)
                if cost < best[0]:
                    best = (cost, delay, tau)
    _, d0, t0 = best
    scale = math.sqrt(max(best[0], 1e-300))

    def fun(p):
        r, _ = problem.residual(p[0], math.exp(p[1]))
        return r / scale

    start = np.array([min(max(d0, 0.0), max_delay), math.log(t0)])
    result = least_squares(fun, start, bounds=([0.0, math.log(low)],
                                               [max_delay, math.log(high)]),
                           x_scale=[1e-3, 0.05], diff_step=[1e-6, 1e-6], xtol=1e-12,
                           ftol=1e-12, gtol=1e-12, max_nfev=200)
    delay, tau = float(result.x[0]), float(math.exp(result.x[1]))
    if problem.cost(delay, tau) > best[0]:
        delay, tau = d0, t0
    return delay, tau


def _covariance(problem, delay, tau):
    """Full-model Jacobian at the optimum; return (beta, covariance, residual, fitted)."""
    a = problem.columns(delay, tau)
    b = problem.offset_basis
    design = np.column_stack([a, b])
    coef, *_ = np.linalg.lstsq(design, problem.y, rcond=None)
    fitted = design @ coef
    residual = problem.y - fitted
    n_lin = design.shape[1]
    linear_a = coef[:a.shape[1]]
    h_d = max(1e-6, 1e-3 * problem.median_dt)
    h_t = 1e-4 * tau
    d_plus = problem.columns(delay + h_d, tau) @ linear_a
    d_minus = problem.columns(max(delay - h_d, 0.0), tau) @ linear_a
    j_delay = (d_plus - d_minus) / (delay + h_d - max(delay - h_d, 0.0))
    j_tau = (problem.columns(delay, tau + h_t) @ linear_a
             - problem.columns(delay, tau - h_t) @ linear_a) / (2.0 * h_t)
    jac = np.column_stack([j_delay, j_tau, design])
    dof = max(1, len(residual) - (n_lin + 2))
    variance = float(residual @ residual) / dof
    # scale columns for a well-conditioned inverse
    norms = np.linalg.norm(jac, axis=0)
    norms[norms == 0.0] = 1.0
    scaled = jac / norms
    try:
        inverse = np.linalg.pinv(scaled.T @ scaled, rcond=1e-13, hermitian=True)
    except np.linalg.LinAlgError:
        inverse = np.full((jac.shape[1],) * 2, np.inf)
    cov = variance * inverse / np.outer(norms, norms)
    return coef, cov, residual, fitted


def identify(t, command, force, settings=None, **options):
    """
    Fit ``K``, ``T``, ``tau`` and ``F0`` to a record of command and force in contact.

    Parameters
    ----------
    t : array_like
        Sample times [s] (any order, irregular intervals and gaps allowed).
    command : array_like
        Normal velocity command sent at each sample [m/s], positive into the surface,
        held until the next sample.
    force : array_like
        Measured pressing force at each sample [N] (raw: not the controller's filter).
    settings : IdentificationSettings, optional
        Default :class:`IdentificationSettings()`; ``options`` replace its fields.

    Returns
    -------
    Identification
        ``excited=False`` with the reason when the data do not determine the loop
        (then the values are the best fit, or ``nan`` with no fit at all).

    Raises
    ------
    RecordingError
        For data that are not a record (lengths differ, not numbers, < 2 samples).
    ParameterError
        For a bad option.
    """
    import dataclasses

    if settings is None:
        settings = IdentificationSettings(**options)
    elif options:
        settings = dataclasses.replace(settings, **options)
    t, u, f = _columns(t, command, force)
    problem = _Problem(t, u, f, settings)
    n = len(problem.rows)
    if problem.contact_samples == 0:
        return _empty(settings, t, f, f'no contact: no sample at or above the contact '
                      f'threshold {settings.contact_threshold:g} N')
    if n < _MIN_SAMPLES:
        return _empty(settings, t, f, f'too few samples in contact: {n} usable (need '
                      f'{_MIN_SAMPLES}; {problem.contact_samples} in contact, the first '
                      f'{settings.max_delay:g} s of each segment are warm-up)', samples=n)
    used_u = np.concatenate([u[a:b] for a, b in problem.active])
    if not np.ptp(used_u) > 0.0:
        return _empty(settings, t, f, 'not excited: the command is constant', samples=n)
    delay, tau = _search(problem)
    coef, cov, residual, fitted_rows = _covariance(problem, delay, tau)
    n_seg = len(problem.active)
    stiffness = float(coef[0])
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    # parameter order: delay, tau, K, K v0 per segment, offset basis
    offset_start = 2 + 1 + n_seg
    basis = problem.offset_basis
    offset_values = basis @ coef[1 + n_seg:]
    mean_row = basis.mean(axis=0)
    offset = float(mean_row @ coef[1 + n_seg:])
    offset_cov = cov[offset_start:, offset_start:]
    offset_std = float(math.sqrt(max(mean_row @ offset_cov @ mean_row, 0.0)))
    del offset_values
    sub = cov[np.ix_([2, 0, 1], [2, 0, 1])]
    with np.errstate(invalid='ignore', divide='ignore'):
        scale = np.sqrt(np.diag(sub))
        corr = sub / np.outer(scale, scale)
    rms = float(math.sqrt(residual @ residual / len(residual)))
    noise = _noise_std(problem)
    ratio = rms / noise if noise > 0.0 else math.inf
    span = float(np.ptp(problem.y))
    rms_percent = 100.0 * rms / span if span > 0.0 else math.inf
    sd_k, sd_t, sd_tau = float(std[2]), float(std[0]), float(std[1])
    reasons = []
    if not stiffness > 0.0:
        reasons.append(f'the fitted stiffness {stiffness:.4g} N/m is not positive')
    else:
        if not sd_k <= EXCITATION_LIMITS['stiffness'] * stiffness:
            reasons.append(f'stiffness uncertainty {100 * sd_k / stiffness:.2g} % above '
                           f'{100 * EXCITATION_LIMITS["stiffness"]:g} %')
    if not sd_t <= EXCITATION_LIMITS['delay']:
        reasons.append(f'delay uncertainty {1e3 * sd_t:.2g} ms above '
                       f'{1e3 * EXCITATION_LIMITS["delay"]:g} ms')
    if not sd_tau <= EXCITATION_LIMITS['robot_time_constant'] * tau:
        reasons.append(f'robot time constant uncertainty {100 * sd_tau / tau:.2g} % above '
                       f'{100 * EXCITATION_LIMITS["robot_time_constant"]:g} %')
    low, high = problem.tau_bounds()
    if delay >= 0.999 * settings.max_delay:
        reasons.append(f'delay at the search bound identify.max_delay '
                       f'{settings.max_delay:g} s')
    if tau <= 1.001 * low or tau >= 0.999 * high:
        reasons.append(f'robot time constant at the search bound {tau:.3g} s')
    limit = settings.max_residual_ratio
    mismatch = limit > 0.0 and not ratio <= limit
    excited = not reasons and not mismatch
    if mismatch:
        reason = (f'model mismatch: the residual RMS {rms:.3g} N is {ratio:.2g} times the '
                  f'sensor noise {noise:.3g} N (above identify.max_residual_ratio {limit:g}): '
                  'the commands were not applied as recorded (latency jitter, a late robot), '
                  'the contact is not linear, or the loop has other dynamics')
        if reasons:
            reason += '; also ' + '; '.join(reasons)
    else:
        reason = '' if excited else 'not excited: ' + '; '.join(reasons)
    fitted = np.full(len(t), np.nan)
    fitted[problem.rows] = fitted_rows
    measured = np.where(problem.use, f, np.nan)
    return Identification(
        stiffness=stiffness, delay=delay, robot_time_constant=tau, offset=offset,
        stiffness_std=sd_k, delay_std=sd_t, robot_time_constant_std=sd_tau,
        offset_std=offset_std, rms=rms, rms_percent=rms_percent, noise_std=noise,
        residual_ratio=ratio, samples=n,
        segments=n_seg, excited=excited, reason=reason, robot=settings.robot,
        correlation=tuple(tuple(float(c) for c in row) for row in corr),
        t=t, measured=measured, fitted=fitted)


def _noise_std(problem):
    """Sensor noise from the second differences of consecutive fitted samples (robust)."""
    pieces = []
    for index, _ in problem._segment_rows:
        rows = problem.rows[index]
        consecutive = np.diff(rows) == 1
        f = problem.f[rows]
        d2 = np.diff(f, 2)
        keep = consecutive[:-1] & consecutive[1:]
        pieces.append(d2[keep])
    d2 = np.concatenate(pieces) if pieces else np.zeros(0)
    if d2.size < 10:
        return math.nan
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return mad / 0.6744897501960817 / math.sqrt(6.0)


def _empty(settings, t, f, reason, samples=0):
    nan = math.nan
    return Identification(
        stiffness=nan, delay=nan, robot_time_constant=nan, offset=nan, stiffness_std=nan,
        delay_std=nan, robot_time_constant_std=nan, offset_std=nan, rms=nan,
        rms_percent=nan, noise_std=nan, residual_ratio=nan, samples=int(samples), segments=0,
        excited=False, reason=reason,
        robot=settings.robot, t=t, measured=f, fitted=np.full(len(t), np.nan))


# --------------------------------------------------------------------------------------------
# Relay experiment and the critical point
# --------------------------------------------------------------------------------------------

def filter_force(t, force, filter_time_constant, initial=None, first_interval=None):
    """
    Return the force filtered as the control law filters it [N].

    ``y[k] = y[k-1] + (1 - exp(-dt/tau_LP)) (f[k] - y[k-1])`` with the actual
    intervals (:mod:`forcectl_ros.runtime.control_law`), from ``y[-1] = initial``
    (default the first finite sample); a non-finite sample is skipped.

    Parameters
    ----------
    t, force : array_like
        Times [s] (increasing) and raw forces [N].
    filter_time_constant : float
        ``tau_LP`` [s], > 0.
    initial : float, optional
        Filter state before the first sample [N].
    first_interval : float, optional
        Interval before the first sample [s] (default the median interval).
    """
    tau_lp = checked_number('filter.time_constant', filter_time_constant, positive=True)
    t = np.asarray(t, dtype=float)
    f = np.asarray(force, dtype=float)
    finite = np.isfinite(f)
    y = np.full(len(f), np.nan)
    if not np.any(finite):
        return y
    tf, ff = t[finite], f[finite]
    start = float(ff[0]) if initial is None else float(initial)
    if first_interval is None:
        first_interval = float(np.median(np.diff(tf))) if len(tf) > 1 else 1e-3
    dt = np.diff(tf, prepend=tf[0] - first_interval)
    alpha = -np.expm1(-np.maximum(dt, 0.0) / tau_lp)
    # y[k] = (1 - alpha) y[k-1] + alpha f[k]
    values = _recursion(1.0 - alpha, alpha * ff, start)[1:]
    y[finite] = values
    return y


@dataclass(frozen=True)
class CriticalPoint:
    """
    Phase crossover of the loop under proportional control (what a relay finds).

    Attributes
    ----------
    ultimate_frequency : float
        ``w_u`` where the loop ``K G G_LP e^(-Ts)`` has -180 deg [rad/s].
    ultimate_gain : float
        ``K_u = 1/|K G G_LP e^(-Ts)(j w_u)|``: the critical proportional gain
        [(m/s)/N].
    ultimate_period : float
        ``2 pi / w_u`` [s].
    """

    ultimate_frequency: float
    ultimate_gain: float
    ultimate_period: float


def critical_point(plant, rate_hz=None, *, robot='zoh'):
    """
    Return the critical point of ``plant`` with its filter under proportional control.

    Parameters
    ----------
    plant : Plant
    rate_hz : float, optional
        Sample rate of the relay [Hz]: the sampled loop of
        :func:`~forcectl_ros.analysis.margins.discrete_margins`; ``None`` for the
        continuous loop with the exact delay.
    robot : {'zoh', 'euler'}
        Robot of the sampled loop.

    Returns
    -------
    CriticalPoint
    """
    unit = PidGains(1.0)
    if rate_hz is None:
        margins = stability_margins(plant, unit)
    else:
        margins = discrete_margins(plant, unit, rate_hz, robot=robot)
    w = margins.phase_crossover_frequency
    return CriticalPoint(ultimate_frequency=w, ultimate_gain=margins.gain_margin,
                         ultimate_period=2.0 * math.pi / w if w > 0.0 else math.nan)


@dataclass(frozen=True)
class RelayAnalysis:
    """
    The limit cycle of a relay experiment (Astrom-Hagglund), model-free.

    Attributes
    ----------
    ultimate_frequency : float
        ``w_u`` where the loop's phase is -180 deg [rad/s], interpolated between the
        measured loop response at the cycle's fundamental and third harmonic.
    ultimate_gain : float
        ``K_u = 1/|L(j w_u)|``, the critical proportional gain [(m/s)/N], from the
        measured response at the first, third and fifth harmonic.
    describing_frequency : float
        The classical estimate ``2 pi / P`` from the mean period ``P`` [rad/s].
    describing_gain : float
        The classical ``4 d / (pi a)``, ``a`` the amplitude of the filtered force's
        fundamental (as the ratio of the two measured fundamentals, so a rate-limited
        square wave counts as sent) [(m/s)/N].  The describing function neglects the
        harmonics: on this loop it reads ``w_u`` 2-4 % and ``K_u`` 3-8 % low.
    period, period_std : float
        Mean and standard deviation of the analysed periods [s].
    relay_amplitude : float
        ``d``, half the distance between the two command levels [m/s].
    bias : float
        The command the relay switched around [m/s].
    amplitude : float
        ``a``, the fundamental amplitude of the filtered force [N].
    peak_amplitude : float
        Half peak-to-peak of the filtered force over the analysed cycles [N].
    phase_deg : float
        Phase of the loop at the fundamental [deg] (-180 for the describing function).
    cycles : int
        Full periods analysed (after the first ones, the transient, are dropped).
    valid : bool
        A steady limit cycle was found.
    reason : str
        Why not (empty when valid).
    """

    ultimate_frequency: float
    ultimate_gain: float
    describing_frequency: float
    describing_gain: float
    period: float
    period_std: float
    relay_amplitude: float
    bias: float
    amplitude: float
    peak_amplitude: float
    phase_deg: float
    cycles: int
    valid: bool
    reason: str


_RELAY_SKIP = 1          # cycles dropped at the start (transient, amplitude adaptation)
_RELAY_MIN_CYCLES = 2
_HARMONICS = (1, 3, 5)


def _invalid_relay(reason, d=math.nan, bias=math.nan, cycles=0):
    nan = math.nan
    return RelayAnalysis(ultimate_frequency=nan, ultimate_gain=nan, describing_frequency=nan,
                         describing_gain=nan, period=nan, period_std=nan, relay_amplitude=d,
                         bias=bias, amplitude=nan, peak_amplitude=nan, phase_deg=nan,
                         cycles=cycles, valid=False, reason=reason)


def _harmonics(t, y, w, orders=_HARMONICS):
    """Complex amplitudes ``c_k`` of ``y ~ mean + sum Re(c_k e^(j k w t))`` (least squares)."""
    columns = []
    for k in orders:
        columns += [np.cos(k * w * t), np.sin(k * w * t)]
    design = np.column_stack(columns + [np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    return np.array([complex(coef[2 * i], -coef[2 * i + 1]) for i in range(len(orders))])


def relay_analysis(t, command, force, filter_time_constant, *, skip_cycles=_RELAY_SKIP):
    """
    Analyse the limit cycle of a relay experiment from its record.

    The relay switched the command between ``bias - d`` and ``bias + d`` on the sign of
    the filtered force error.  The levels, the switching instants and the cycles are
    read from the command; the filtered force is recomputed from the raw force with the
    control law's filter (its first ``5 tau_LP`` and the first ``skip_cycles`` cycles are
    the transient).  Over the remaining whole cycles the loop's response
    ``L(j k w) = Y_k / U_k`` (filtered force over command) is measured at the
    fundamental ``w = 2 pi / P`` and the harmonics ``3 w`` and ``5 w`` of the square wave;
    ``w_u`` is where the phase, interpolated linearly in ``log w`` between ``w`` and
    ``3 w``, is -180 deg, and ``K_u = 1/|L(j w_u)|`` with ``log |L|`` quadratic in ``log w``
    through the three.  A relay without hysteresis oscillates a little below ``w_u``
    (-178 deg): the harmonics move the switching instants, which the describing function
    (``describing_gain``) ignores.

    Parameters
    ----------
    t, command, force : array_like
        Times [s], commands [m/s], raw forces [N] (one row per sample).
    filter_time_constant : float
        The controller's ``tau_LP`` [s].
    skip_cycles : int
        Cycles dropped at the start.

    Returns
    -------
    RelayAnalysis
        ``valid=False`` with the reason when no steady limit cycle is in the record.
    """
    t, u, f = _columns(t, command, force)
    keep = np.isfinite(u) & np.isfinite(f)
    t, u, f = t[keep], u[keep], f[keep]
    if len(t) < 20:
        return _invalid_relay(f'too few samples ({len(t)})')
    y = filter_force(t, f, filter_time_constant)
    # the levels of the second half (an amplitude adapted at the start has settled)
    late = u[len(u) // 2:]
    u_low, u_high = (float(v) for v in np.percentile(late, [5.0, 95.0]))
    bias = 0.5 * (u_high + u_low)
    if not u_high > u_low:
        return _invalid_relay('the command has one level: no relay switching')
    u_high = float(np.median(late[late > bias]))
    u_low = float(np.median(late[late <= bias]))
    d = 0.5 * (u_high - u_low)
    bias = 0.5 * (u_high + u_low)
    sign = u > bias
    rising = np.nonzero(~sign[:-1] & sign[1:])[0] + 1
    rising = rising[t[rising] >= t[0] + 5.0 * filter_time_constant]
    # cycles before the levels settled are transient too
    tolerance = 0.02 * d
    first = 0
    for i, (a, b) in enumerate(zip(rising[:-1], rising[1:])):
        if not (abs(np.max(u[a:b]) - u_high) <= tolerance
                and abs(np.min(u[a:b]) - u_low) <= tolerance):
            first = i + 1
    rising = rising[first:]
    edges = t[rising]
    cycles = len(edges) - 1 - skip_cycles
    if cycles < _RELAY_MIN_CYCLES:
        return _invalid_relay(f'{max(cycles, 0)} steady relay cycles in the record (need '
                              f'{_RELAY_MIN_CYCLES} after {skip_cycles} transient)', d, bias,
                              max(cycles, 0))
    edges = edges[skip_cycles:]
    periods = np.diff(edges)
    period = float(np.mean(periods))
    spread = float(np.std(periods))
    w = 2.0 * math.pi / period
    window = (t >= edges[0]) & (t < edges[-1])
    tw = t[window] - edges[0]
    y_k = _harmonics(tw, y[window], w)
    u_k = _harmonics(tw, u[window], w)
    amplitude = float(abs(y_k[0]))
    peaks = [0.5 * np.ptp(y[(t >= a) & (t < b)]) for a, b in zip(edges[:-1], edges[1:])]
    peak = float(np.mean(peaks))
    if not (amplitude > 0.0 and np.all(np.abs(u_k) > 0.0)):
        return _invalid_relay('the filtered force does not oscillate', d, bias, int(cycles))
    loop = y_k / u_k
    phase = np.unwrap(np.angle(loop))
    phase -= 2.0 * math.pi * round((phase[0] + math.pi) / (2.0 * math.pi))
    log_w = np.log(w * np.asarray(_HARMONICS, dtype=float))
    log_mag = np.log(np.abs(loop))
    reason = ''
    if not phase[1] < -math.pi < phase[0] + 0.5:
        reason = (f'the loop phase {math.degrees(phase[0]):.0f} deg at the cycle frequency '
                  'is not near -180 deg')
        w_u = k_u = math.nan
    else:
        x = (-math.pi - phase[0]) / (phase[1] - phase[0])
        log_wu = log_w[0] + x * (log_w[1] - log_w[0])
        w_u = float(math.exp(log_wu))
        k_u = float(math.exp(-np.polyval(np.polyfit(log_w, log_mag, 2), log_wu)))
    if spread > 0.1 * period:
        reason = f'the period varies by {100 * spread / period:.0f} % (not a steady cycle)'
    return RelayAnalysis(
        ultimate_frequency=w_u, ultimate_gain=k_u, describing_frequency=w,
        describing_gain=float(abs(u_k[0]) / amplitude), period=period, period_std=spread,
        relay_amplitude=d, bias=bias, amplitude=amplitude, peak_amplitude=peak,
        phase_deg=float(math.degrees(phase[0])), cycles=int(cycles), valid=not reason,
        reason=reason)


# --------------------------------------------------------------------------------------------
# The loop on the identified plant
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class LoopIdentification:
    """
    The identified plant and what it means for the configured controller.

    Attributes
    ----------
    fit : Identification
    plant : Plant or None
        The identified plant with the controller's filter; ``None`` unless excited.
    configured : Plant
        The plant the parameters assumed (``plant.*``).
    gains : PidGains
        The configured gains.
    rate : float
        ``control.rate`` [Hz].
    margins, discrete : Margins or None
        Margins of the gains on the identified plant: continuous with the exact delay,
        and sampled at ``rate`` as the control law runs (robot model of the fit).
    gain_margin_std : float
        Standard uncertainty of ``margins.gain_margin`` from those of ``K``, ``T``,
        ``tau`` and their correlation [-].
    configured_margins, configured_discrete : Margins
        The same on the configured plant.
    critical : CriticalPoint or None
        The identified loop's own ``w_u``, ``K_u`` (sampled, what a relay measures).
    critical_continuous : CriticalPoint or None
        The same with the exact delay, continuous.
    relay : RelayAnalysis or None
        The relay analysis of the record, when it is a relay experiment.
    """

    fit: Identification
    plant: Plant
    configured: Plant
    gains: PidGains
    rate: float
    margins: object
    discrete: object
    gain_margin_std: float
    configured_margins: object
    configured_discrete: object
    critical: object
    critical_continuous: object
    relay: object = None

    @property
    def excited(self):
        """The fit is usable (:attr:`Identification.excited`)."""
        return self.fit.excited


def _gain_margin_std(fit, plant, gains, gain_margin):
    """Linear propagation of the (K, T, tau) covariance to the continuous gain margin."""
    if not (math.isfinite(gain_margin) and fit.correlation):
        return math.nan
    std = np.array([fit.stiffness_std, fit.delay_std, fit.robot_time_constant_std])
    cov = np.asarray(fit.correlation) * np.outer(std, std)
    grad = np.zeros(3)
    grad[0] = -gain_margin / plant.stiffness           # K scales the whole loop
    for i, (name, step) in enumerate((('delay', max(1e-5, 0.01 * plant.delay)),
                                      ('robot_time_constant', 0.01 * plant.robot_time_constant)),
                                     start=1):
        value = getattr(plant, name)
        changed = {**{f: getattr(plant, f) for f in ('robot_time_constant', 'delay',
                                                     'stiffness', 'filter_time_constant')},
                   name: value + step}
        other = stability_margins(Plant(**changed), gains).gain_margin
        grad[i] = (other - gain_margin) / step if math.isfinite(other) else 0.0
    variance = float(grad @ np.nan_to_num(cov) @ grad)
    return math.sqrt(max(variance, 0.0))


def identify_loop(t, command, force, params, *, relay=None, settings=None):
    """
    Identify the loop from a record and judge the configured gains on it.

    Parameters
    ----------
    t, command, force : array_like
        The record (see :func:`identify`).
    params : Mapping
        Resolved parameters: ``identify.*``, ``safety.contact_threshold``, ``plant.*``,
        ``filter.time_constant``, ``pid.*``, ``control.rate``.
    relay : bool, optional
        Also analyse the record as a relay experiment (default: when
        ``identify.method`` is ``relay``).
    settings : IdentificationSettings, optional
        Default from ``params``.

    Returns
    -------
    LoopIdentification
    """
    settings = settings or IdentificationSettings.from_params(params)
    fit = identify(t, command, force, settings)
    tau_lp = float(params['filter.time_constant'])
    gains = PidGains(float(params['pid.kp']), float(params['pid.kd']), float(params['pid.ki']))
    rate = float(params['control.rate'])
    configured = Plant(float(params['plant.robot_time_constant']), float(params['plant.delay']),
                       float(params['plant.stiffness']), tau_lp)
    options = dict(derivative_on=str(params['pid.derivative_on']), robot=settings.robot,
                   derivative_filter_time_constant=float(
                       params['pid.derivative_filter_time_constant']))
    plant = margins = discrete = critical = critical_c = None
    gm_std = math.nan
    if fit.excited:
        plant = fit.plant(tau_lp)
        margins = stability_margins(plant, gains)
        discrete = discrete_margins(plant, gains, rate, **options)
        gm_std = _gain_margin_std(fit, plant, gains, margins.gain_margin)
        critical = critical_point(plant, rate, robot=settings.robot)
        critical_c = critical_point(plant)
    if relay is None:
        relay = str(params.get('identify.method', 'prbs')) == 'relay'
    relay_result = relay_analysis(t, command, force, tau_lp) if relay else None
    return LoopIdentification(
        fit=fit, plant=plant, configured=configured, gains=gains, rate=rate, margins=margins,
        discrete=discrete, gain_margin_std=gm_std,
        configured_margins=stability_margins(configured, gains),
        configured_discrete=discrete_margins(configured, gains, rate, **options),
        critical=critical, critical_continuous=critical_c, relay=relay_result)
