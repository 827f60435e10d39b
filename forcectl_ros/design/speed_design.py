"""
Speed-maximising design: the gains that let the task run fastest within the force tolerance.

The paper (Secs. 3.3-3.4, 4.3-4.4) reads the maximum tangential speed off its design
curves for a *given* controller.  :func:`design` turns this around and chooses the
gains of ``design.structure`` that maximise ``v_max`` for the configured surface and
tolerance ``e_max = task.max_force_error``, subject to the margins
``design.min_gain_margin`` and ``design.min_phase_margin_deg``.

Objective per ``surface.profile``
--------------------------------
``ramp``, ``trapezoid`` (``M = slope v_y``)
    The loop is linear, so the worst true-force error after a ramp onset is
    ``M u(gains)`` with ``u`` the peak of ``|f_d - f|`` per unit ramp rate: the larger of
    the steady-state error ``1/Kp`` (P, PD; 0 with integral action) and the transient
    peak right after the onset (:func:`forcectl_ros.analysis.disturbance.ramp_peak_error`).
    ``v_max = e_max/(|slope| u)``; the design minimises ``u``.  The trapezoid uses the
    same bound (a flank of finite height never errs more than the endless ramp).
``sine`` (``w = 2 pi v_y/lambda``)
    The exact error amplitude ``|K/(1 + L(j w))| A``;
    ``v_max = lambda w_max/(2 pi)`` with ``w_max`` the lowest frequency where it reaches
    ``e_max`` (:func:`forcectl_ros.analysis.speed.sine_omega_max`); the design maximises ``w_max``.
``flat`` (or a zero slope / amplitude)
    The tangential speed causes no normal disturbance: ``v_max = inf``.  The gains are
    those of the ramp design (the smallest error per unit ramp rate, i.e. the steepest
    unmodelled unevenness the margins allow).  Maximising the gain crossover frequency
    instead was tried and rejected: it drives ``Kp`` to 0, a pure-D loop of type 0 that
    never reaches the set-point.

Constraints and search
----------------------
The controller runs sampled at ``control.rate``, so the constraints are the margins of the
sampled loop as it runs (:func:`forcectl_ros.analysis.margins.discrete_margins`: the robot
behind the command's hold, the delayed force sample, then the control law's filter,
backward-difference derivative with ``pid.derivative_filter_time_constant`` and
forward-Euler integral): ``GM >= design.min_gain_margin``, ``PM >= design.min_phase_margin_deg``
and a stable sampled loop, met exactly (no tolerance) by every returned design.  The
continuous exact-delay margins (:func:`forcectl_ros.analysis.margins.stability_margins`), the
model of the paper and of ``forcectl analyze``, are reported beside them with
``continuous_meets_constraints``.  At 1 kHz sampling costs the paper's PD about a degree of
phase (Table 1's PD: PM 45.03 deg continuous, 44.08 deg sampled), so Table 1's PD does not
meet the paper's own 45 deg on the loop that runs, and the design binds the sampled phase
margin at a slightly lower gain than a continuous design would.

The search is in log-gain space: a coarse grid (``Kp`` by the shape ratios ``Kd/Kp`` and
``Ki/Kp``) finds the feasible region, the best feasible points start
:func:`scipy.optimize.minimize` (SLSQP, margins as inequality constraints), and the best
feasible point visited is kept.  The ramp objective runs on the vectorised fine-step loop
(:func:`forcectl_ros.design.tuning.loop_filter`, 0.4 ms step); the reported ``v_max`` is
recomputed with :mod:`forcectl_ros.analysis.disturbance`.  ``binding_constraint`` names the sampled
margins within 1 % of their minimum at the optimum: ``'gain_margin'``, ``'phase_margin'``,
``'both'`` or ``'none'`` (an interior optimum).

Check and infeasibility
-----------------------
The design is checked with :func:`forcectl_ros.runtime.simulation.simulate` (the sampled
nonlinear loop the nodes run) on the configured surface at the designed speed
``v_check = min(v_max, command.max_velocity)``: the error there should just reach
``e_max``, the sharpest test of the prediction.  ``check.passed`` requires a stable run that
keeps contact with a peak error at most ``(1 + CHECK_TOLERANCE) e_max``.  On a flat surface
the set-point step is simulated and its steady error must be within ``e_max``.  ``v_max`` is
the paper's continuous disturbance model, so the sampled check errs a little above ``e_max``
at it (0.6 % at 1 kHz for the paper's PD, 7.8 % at 200 Hz); a failed check makes
``forcectl design`` exit 1 with the document printed.

:class:`~forcectl_ros.base.errors.InfeasibleDesignError` is raised (one line naming the
constraint, the sample rate and how close the search came) when no gains of the structure
meet the sampled margins, or when ``task.tangential_velocity`` exceeds the largest feasible
``v_max`` (the task as configured cannot be done within ``e_max``): a result that does not
meet the constraints is no solution, and ``forcectl design`` exits 1.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, signal

from ..analysis.disturbance import ramp_peak_error, sine_force_error_amplitude
from ..analysis.margins import MarginCache, Margins, discrete_margins
from ..analysis.model import PidGains, plant_from_params
from ..analysis.speed import sine_omega_max
from ..base.errors import InfeasibleDesignError, ParameterError
from ..base.params import resolve
from ..runtime.simulation import simulate
from .tuning import loop_filter

__all__ = ['CHECK_TOLERANCE', 'BINDING_TOLERANCE', 'DesignCheck', 'DesignResult', 'design']

CHECK_TOLERANCE = 0.05
"""Relative excess of the simulated peak error over ``e_max`` the check accepts [-]."""

BINDING_TOLERANCE = 0.01
"""A margin within this relative distance of its minimum counts as binding [-]."""

_SEARCH_STEP = 4e-4       # fine step of the ramp objective during the search [s]
_LOG_BOUND = 9.0          # Kp stays within e^9 of Kp_ref
_TD_RANGE = (0.002, 200.0)   # derivative time Kd/Kp in units of tau
_TI_RANGE = (0.005, 2.0)     # integral time Kp/Ki [s]
_INSIDE = 1e-7               # relative slack the optimiser aims at inside the constraints


@dataclass(frozen=True)
class DesignCheck:
    """
    Closed-loop simulation of the designed gains.

    Run by :func:`forcectl_ros.runtime.simulation.simulate`.

    Attributes
    ----------
    scenario : str
        ``'surface'`` (ramp, trapezoid), ``'sine'`` or ``'step'`` (flat).
    tangential_velocity : float
        Speed of the run [m/s].
    metric : str
        The simulated quantity held against ``e_max``: ``'peak_error'`` (ramp,
        trapezoid: the worst error after the onset, which the ramp ``v_max`` bounds),
        ``'error_amplitude'`` (sine: the steady amplitude over the last period, which
        the sine ``v_max`` bounds) or ``'steady_state_error'`` (flat: the settled step).
    simulated_error : float
        Value of ``metric`` in the run [N] (absolute).
    predicted_error : float
        What the linear model predicts for ``metric`` at that speed [N] (``nan`` for
        the step).
    peak_error : float
        Largest ``|f_d - f|`` after the onset (step: true-force overshoot) [N].
    error_amplitude : float
        Half peak-to-peak of the error over the last period [N].
    steady_state_error : float
        Mean error over the last 10 % of the run [N] (signed).
    max_force_error : float
        ``e_max`` [N].
    tolerance : float
        Accepted relative excess of ``simulated_error`` over ``e_max`` [-].
    stable : bool
        The simulated loop settles (no growing oscillation) and keeps contact.
    passed : bool
        ``stable`` and ``simulated_error <= (1 + tolerance) e_max``.
    """

    scenario: str
    tangential_velocity: float
    metric: str
    simulated_error: float
    predicted_error: float
    peak_error: float
    error_amplitude: float
    steady_state_error: float
    max_force_error: float
    tolerance: float
    stable: bool
    passed: bool


@dataclass(frozen=True)
class DesignResult:
    """
    Gains that maximise the task speed under the margin constraints.

    Attributes
    ----------
    structure : str
        ``'P'``, ``'PI'``, ``'PD'`` or ``'PID'``.
    profile : str
        Surface profile the design is for.
    gains : PidGains
        Designed gains.
    margins : Margins
        Continuous exact-delay margins (reported).
    discrete : Margins
        Margins of the law sampled at ``control.rate`` (the constraints).
    discrete_meets_constraints : bool
        The sampled margins meet both minima (true for every returned design).
    v_max : float
        Largest tangential speed keeping the true-force error within ``e_max`` [m/s];
        ``inf`` on a flat surface.
    binding_constraint : str
        ``'gain_margin'``, ``'phase_margin'``, ``'both'`` or ``'none'``.
    objective : str
        What was optimised: ``'min_ramp_error'`` (ramp, trapezoid, flat) or
        ``'max_sine_frequency'`` (sine).
    max_force_error : float
        ``e_max`` [N].
    tangential_velocity : float
        Configured ``task.tangential_velocity`` [m/s].
    predicted_error : float
        Model error at the configured speed [N] (ramp: peak; sine: amplitude; flat: 0).
    min_gain_margin : float
        Constraint [-].
    min_phase_margin_deg : float
        Constraint [deg].
    check : DesignCheck
        The simulation check.
    evaluations : int
        Objective evaluations of the search.
    rate : float
        ``control.rate``, the sample rate of the constrained loop [Hz].
    continuous_meets_constraints : bool
        The continuous margins meet both minima too (reported, not required).
    """

    structure: str
    profile: str
    gains: PidGains
    margins: Margins
    discrete: Margins
    discrete_meets_constraints: bool
    v_max: float
    binding_constraint: str
    objective: str
    max_force_error: float
    tangential_velocity: float
    predicted_error: float
    min_gain_margin: float
    min_phase_margin_deg: float
    check: DesignCheck
    evaluations: int = field(default=0)
    rate: float = field(default=math.nan)
    continuous_meets_constraints: bool = field(default=False)

    def to_dict(self):
        """
        Return the JSON-ready document of ``forcectl design`` and the design service.

        Non-finite numbers stay floats (``inf``); :mod:`forcectl_ros.base.jsonio` writes them as
        ``"inf"``.

        Returns
        -------
        dict
            ``gains {kp, kd, ki}``, ``gain_margin``, ``gain_margin_db``,
            ``phase_crossover_frequency``, ``phase_margin_deg``, ``gain_crossover_frequency``,
            ``stiffness_max``, ``kp_only_gain_margin`` (continuous loop), ``discrete
            {gain_margin, phase_margin_deg, rate, stable, gain_margin_db,
            phase_crossover_frequency, gain_crossover_frequency, stiffness_max,
            kp_only_gain_margin}`` (the sampled loop: the constraints), ``v_max``,
            ``binding_constraint``, ``check {...}``, the context fields,
            ``discrete_meets_constraints`` and ``continuous_meets_constraints``.
        """
        m, d = self.margins, self.discrete
        return {
            'structure': self.structure,
            'gains': {'kp': self.gains.kp, 'kd': self.gains.kd, 'ki': self.gains.ki},
            **m.to_dict(),
            'discrete': {'gain_margin': d.gain_margin, 'phase_margin_deg': d.phase_margin_deg,
                         'rate': self.rate, 'stable': d.stable,
                         **{k: v for k, v in d.to_dict().items()
                            if k not in ('gain_margin', 'phase_margin_deg')}},
            'v_max': self.v_max,
            'binding_constraint': self.binding_constraint,
            'check': {name: getattr(self.check, name)
                      for name in self.check.__dataclass_fields__},
            'profile': self.profile,
            'objective': self.objective,
            'max_force_error': self.max_force_error,
            'tangential_velocity': self.tangential_velocity,
            'predicted_error': self.predicted_error,
            'min_gain_margin': self.min_gain_margin,
            'min_phase_margin_deg': self.min_phase_margin_deg,
            'discrete_meets_constraints': self.discrete_meets_constraints,
            'continuous_meets_constraints': self.continuous_meets_constraints,
        }


class _Task:
    """What to optimise for the configured surface, and the margin constraints."""

    def __init__(self, params):
        self.plant = plant_from_params(params)
        self.structure = str(params['design.structure']).upper()
        if self.structure not in ('P', 'PI', 'PD', 'PID'):
            raise ParameterError('design.structure', 'must be one of P, PI, PD, PID '
                                 f"(got {params['design.structure']!r})")
        self.min_gm = _number(params, 'design.min_gain_margin', low=1.0)
        self.min_pm = _number(params, 'design.min_phase_margin_deg', low=0.0, inclusive=True)
        if not self.min_pm < 180.0:
            raise ParameterError('design.min_phase_margin_deg',
                                 f'must be < 180 (got {self.min_pm!r})')
        self.e_max = _number(params, 'task.max_force_error', low=0.0)
        self.v_task = _number(params, 'task.tangential_velocity', low=0.0, inclusive=True)
        self.profile = params['surface.profile']
        self.slope = abs(float(params['surface.slope']))
        self.amplitude = float(params['surface.amplitude'])
        self.wavelength = float(params['surface.wavelength'])
        flat = (self.profile == 'flat'
                or (self.profile in ('ramp', 'trapezoid') and self.slope == 0.0)
                or (self.profile == 'sine' and self.amplitude == 0.0))
        self.kind = 'flat' if flat else ('sine' if self.profile == 'sine' else 'ramp')
        self.objective = 'max_sine_frequency' if self.kind == 'sine' else 'min_ramp_error'
        self.rate = _number(params, 'control.rate', low=0.0)
        self.derivative_on = params.get('pid.derivative_on', 'error')
        self.derivative_filter = float(params.get('pid.derivative_filter_time_constant', 0.0))
        self.margins = MarginCache(self.plant)   # continuous: reported
        self._sampled = {}
        self.value_cache = {}

    def sampled(self, gains):
        """Margins of the law sampled at ``control.rate`` (the constraints), memoised."""
        key = (gains.kp, gains.kd, gains.ki)
        margins = self._sampled.get(key)
        if margins is None:
            margins = self._sampled[key] = discrete_margins(
                self.plant, gains, self.rate, self.derivative_on,
                derivative_filter_time_constant=self.derivative_filter)
        return margins

    def slack(self, gains):
        """Relative slacks ``(GM/GMmin - 1, PM/PMmin - 1)`` of the sampled loop; < 0 violated."""
        return self.slack_of(self.sampled(gains))

    def slack_of(self, m):
        """Return the slacks of given margins."""
        if not m.stable:
            return -1.0, -1.0
        gm = min(m.gain_margin, 1e6) / self.min_gm - 1.0
        pm = ((m.phase_margin_deg - self.min_pm) / max(self.min_pm, 1.0)
              if math.isfinite(m.phase_margin_deg) else 1.0)
        return gm, pm

    def meets(self, margins):
        """Both minima met exactly, by a stable loop."""
        return bool(margins.stable and margins.gain_margin >= self.min_gm
                    and margins.phase_margin_deg >= self.min_pm)

    def feasible(self, gains):
        return self.meets(self.sampled(gains))

    def cost(self, gains):
        """Objective to minimise (search model): log of the error per unit speed."""
        return max(self.pieces(gains))

    def pieces(self, gains):
        """
        Return the terms whose maximum is :meth:`cost` (each smooth on its own).

        Ramp (and flat): ``log`` of the transient peak and, without integral action, of
        the steady-state error ``1/Kp``, per unit ramp rate.  Sine: ``-log w_max``.
        """
        key = (gains.kp, gains.kd, gains.ki)
        if key not in self.value_cache:
            self.value_cache[key] = self._pieces(gains)
        return self.value_cache[key]

    def _pieces(self, gains):
        m = self.sampled(gains)
        if not m.stable:
            return (50.0,)
        if self.kind == 'sine':
            omega = sine_omega_max(self.plant, gains, self.amplitude, self.e_max)
            return (-math.log(min(omega, 1e9)),)
        transient = math.log(_fast_ramp_transient(self.plant, gains, m))
        if gains.ki > 0.0:
            return (transient,)
        return (transient, -math.log(gains.kp))

    def v_max(self, gains):
        """Largest tangential speed for these gains (reference models) [m/s]."""
        if self.kind == 'flat':
            return math.inf
        if self.kind == 'ramp':
            unit = ramp_peak_error(self.plant, gains, 1.0)
            return self.e_max / (self.slope * unit) if unit > 0.0 else math.inf
        omega = sine_omega_max(self.plant, gains, self.amplitude, self.e_max)
        return self.wavelength * omega / (2.0 * math.pi)

    def predicted_error(self, gains, speed):
        """Model error at a tangential speed [N]."""
        if self.kind == 'flat' or speed == 0.0:
            return 0.0
        if self.kind == 'ramp':
            return float(ramp_peak_error(self.plant, gains, self.slope * speed))
        omega = 2.0 * math.pi * speed / self.wavelength
        return float(sine_force_error_amplitude(self.plant, gains, omega, self.amplitude))


def _number(params, key, *, low, inclusive=False):
    value = params[key]
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(key, f'must be a number (got {value!r})') from None
    ok = number >= low if inclusive else number > low
    if not (math.isfinite(number) and ok):
        raise ParameterError(key, f"must be {'>=' if inclusive else '>'} {low:g} "
                             f'(got {value!r})')
    return number


def _fast_ramp_transient(plant, gains, margins):
    """
    Peak ``|f_d - f|`` per unit ramp rate over the transient (search model) [N s/m].

    Runs the vectorised fine-step loop (:func:`forcectl_ros.design.tuning.loop_filter`) for
    ``20/w_c`` (at least 1 s; ``10 Kp/Ki`` more with an integral term), the horizon of
    :func:`forcectl_ros.analysis.disturbance.ramp_peak_error`.
    """
    w_c = margins.gain_crossover_frequency
    duration = 20.0 / w_c if math.isfinite(w_c) and w_c > 0.0 else 2.0
    if gains.ki > 0.0 and gains.kp > 0.0:
        duration = max(duration, 10.0 * gains.kp / gains.ki)
    duration = min(max(duration, 1.0), 60.0)
    h, b, a = loop_filter(plant, gains, step=_SEARCH_STEP)
    t = np.arange(int(math.ceil(duration / h)) + 1) * h
    with np.errstate(over='ignore', invalid='ignore'):
        error = plant.stiffness * signal.lfilter(a, a + b, t)
    peak = float(np.max(np.abs(error)))
    return peak if math.isfinite(peak) else 1e12


class _Space:
    """
    Search coordinates of a structure: ``Kp`` and the shape of ``Gc``, all logarithmic.

    ``x[0] = log(Kp/Kp_ref)``; with D ``log(Td/tau)``, ``Td = Kd/Kp``; with I
    ``log(Ti/1 s)``, ``Ti = Kp/Ki``.  ``Kp_ref = 1/(K (tau + tau_LP + T))`` is the gain
    whose integrating loop ``K Kp/s`` crosses over at the inverse of the loop's lags.
    """

    def __init__(self, structure, plant):
        self.structure = structure
        self.size = len(structure)
        loop_time = plant.robot_time_constant + plant.filter_time_constant + plant.delay
        self.kp_ref = 1.0 / (plant.stiffness * loop_time)
        self.tau = plant.robot_time_constant
        kp_bounds = (-_LOG_BOUND, _LOG_BOUND)
        self.bounds = [kp_bounds]
        # PID: a coarser grid (7 x 4 x 4) keeps the margin evaluations near those of PD
        points = (13, 7) if self.size < 3 else (7, 4)
        self.axes = [np.log(np.geomspace(0.01, 10.0, points[0]))]
        if 'D' in structure:
            self.bounds.append((math.log(_TD_RANGE[0]), math.log(_TD_RANGE[1])))
            self.axes.append(np.log(np.geomspace(0.02, 20.0, points[1])))
        if 'I' in structure:
            self.bounds.append((math.log(_TI_RANGE[0]), math.log(_TI_RANGE[1])))
            self.axes.append(np.log(np.geomspace(0.02, _TI_RANGE[1], points[1])))

    def gains(self, x):
        x = np.clip(np.asarray(x, dtype=float), [b[0] for b in self.bounds],
                    [b[1] for b in self.bounds])
        kp = self.kp_ref * math.exp(x[0])
        kd = kp * self.tau * math.exp(x[1]) if 'D' in self.structure else 0.0
        ki = kp / math.exp(x[-1]) if 'I' in self.structure else 0.0
        return PidGains(kp, kd, ki)

    def grid(self):
        """Coarse grid over ``Kp`` and the shapes, in search coordinates."""
        mesh = np.meshgrid(*self.axes, indexing='ij')
        return np.stack([m.ravel() for m in mesh], axis=1)


def _search(task):
    space = _Space(task.structure, task.plant)
    grid = space.grid()
    slacks = np.array([task.slack(space.gains(x)) for x in grid])
    ok_gm, ok_pm = slacks[:, 0] >= 0.0, slacks[:, 1] >= 0.0
    feasible = np.array([task.feasible(space.gains(x)) for x in grid])
    if not np.any(feasible):
        raise InfeasibleDesignError(_no_margin_reason(task, space, grid, ok_gm, ok_pm))
    candidates = grid[feasible]
    costs = np.array([task.cost(space.gains(x)) for x in candidates])
    order = np.argsort(costs)
    best = None

    def consider(x):
        nonlocal best
        gains = space.gains(x)
        if task.feasible(gains):
            value = task.cost(gains)
            if best is None or value < best[0]:
                best = (value, gains)

    # epigraph form: minimise t subject to t >= every piece (smooth where the max is not)
    def objective(z):
        return z[-1]

    def gradient(z):
        unit = np.zeros_like(z)
        unit[-1] = 1.0
        return unit

    def constraints(z):
        gains = space.gains(z[:-1])
        consider(z[:-1])
        pieces = task.pieces(gains)
        # aim just inside the constraints: a converged point meets them exactly
        return np.array([*(value - _INSIDE for value in task.slack(gains)),
                         *(z[-1] - value for value in pieces)])

    bounds = space.bounds + [(None, None)]
    # two starts: the best grid point and the best one of another shape (another basin)
    first = candidates[order[0]]
    others = [candidates[i] for i in order[1:]
              if space.size == 1 or not np.allclose(candidates[i][1:], first[1:])]
    for x0 in [first] + others[:1]:
        consider(x0)
        z0 = np.append(x0, task.cost(space.gains(x0)) + 1e-3)
        optimize.minimize(objective, z0, jac=gradient, method='SLSQP', bounds=bounds,
                          constraints=[{'type': 'ineq', 'fun': constraints}],
                          options={'maxiter': 30, 'ftol': 1e-7, 'eps': 1e-3})
    return best[1]


def _no_margin_reason(task, space, grid, ok_gm, ok_pm):
    name = f'no {task.structure} gains'
    loop = f'on the loop sampled at {task.rate:g} Hz (control.rate)'
    margins = [task.sampled(space.gains(x)) for x in grid]
    stable = [m for m in margins if m.stable]
    if not stable:
        return (f'design.min_gain_margin: {name} searched give a stable loop {loop}')
    best_gm = max(m.gain_margin for m in stable)
    best_pm = max(m.phase_margin_deg for m in stable)
    if not np.any(ok_pm):
        return (f'design.min_phase_margin_deg: {name} reach a phase margin of '
                f'{task.min_pm:g} deg {loop} (best searched: {best_pm:.4g} deg)')
    if not np.any(ok_gm):
        return (f'design.min_gain_margin: {name} reach a gain margin of {task.min_gm:g} '
                f'{loop} (best searched: {best_gm:.4g})')
    return (f'design.min_gain_margin, design.min_phase_margin_deg: {name} reach a gain '
            f'margin of {task.min_gm:g} and a phase margin of {task.min_pm:g} deg together '
            f'{loop}')


def _binding(task, gains):
    gm, pm = task.slack(gains)
    gm_binds, pm_binds = gm <= BINDING_TOLERANCE, pm <= BINDING_TOLERANCE
    if gm_binds and pm_binds:
        return 'both'
    if gm_binds:
        return 'gain_margin'
    if pm_binds:
        return 'phase_margin'
    return 'none'


def _check(params, task, gains, v_max):
    params = resolve(dict(params))  # every key the simulator reads, also from a scoped set
    if task.kind == 'flat':
        speed, scenario, metric = 0.0, 'step', 'steady_state_error'
        result = simulate(params, 'step', gains=gains)
        predicted = math.nan
    else:
        speed = min(v_max, float(params['command.max_velocity']))
        scenario = 'sine' if task.kind == 'sine' else 'surface'
        metric = 'error_amplitude' if task.kind == 'sine' else 'peak_error'
        run_params = params.replace(**{'task.tangential_velocity': speed})
        result = simulate(run_params, scenario, gains=gains)
        predicted = task.predicted_error(gains, speed)
    summary = result.summary
    stable = bool(summary.stable and not summary.lost_contact)
    simulated = abs(float(getattr(summary, metric)))
    passed = stable and simulated <= (1.0 + CHECK_TOLERANCE) * task.e_max
    return DesignCheck(scenario=scenario, tangential_velocity=speed, metric=metric,
                       simulated_error=simulated, predicted_error=predicted,
                       peak_error=float(summary.peak_error),
                       error_amplitude=float(summary.error_amplitude),
                       steady_state_error=float(summary.steady_state_error),
                       max_force_error=task.e_max, tolerance=CHECK_TOLERANCE,
                       stable=stable, passed=bool(passed))


def design(params):
    """
    Design the gains that maximise the task speed within the force tolerance and margins.

    Parameters
    ----------
    params : Mapping
        Resolved parameters (:func:`forcectl_ros.base.params.resolve`, all keys): the plant,
        ``design.structure``, ``design.min_gain_margin``, ``design.min_phase_margin_deg``,
        ``task.max_force_error``, ``task.tangential_velocity``, ``surface.*``,
        ``control.rate``, ``pid.derivative_on``, ``command.max_velocity`` and what the
        check simulation reads.

    Returns
    -------
    DesignResult
        Gains, margins (sampled: the constraints, met; continuous: reported), ``v_max``,
        the binding constraint and the simulation check.

    Raises
    ------
    InfeasibleDesignError
        If no gains meet the margin constraints on the loop sampled at ``control.rate``,
        or if ``task.tangential_velocity`` exceeds the largest ``v_max`` they allow (the
        message names the constraint).
    ParameterError
        For a bad parameter value.

    Notes
    -----
    See the module docstring for the objective per surface, the constraints and the
    check.
    """
    task = _Task(params)
    gains = _search(task)
    margins = task.margins(gains)
    discrete = task.sampled(gains)
    if not task.meets(discrete):  # the search keeps feasible points only: a safety net
        key = ('design.min_gain_margin' if not discrete.gain_margin >= task.min_gm
               else 'design.min_phase_margin_deg')
        raise InfeasibleDesignError(
            f'{key}: the {task.structure} design misses the margins '
            f'on the loop sampled at {task.rate:g} Hz (GM {discrete.gain_margin:.4g}, '
            f'PM {discrete.phase_margin_deg:.4g} deg)')
    v_max = task.v_max(gains)
    binding = _binding(task, gains)
    if task.v_task > v_max:
        raise InfeasibleDesignError(
            f'task.tangential_velocity: {task.v_task:g} m/s exceeds v_max = {v_max:.4g} m/s, '
            f'the fastest {task.structure} design with design.min_gain_margin '
            f'{task.min_gm:g} and design.min_phase_margin_deg {task.min_pm:g} on the loop '
            f'sampled at {task.rate:g} Hz keeping the force error within {task.e_max:g} N '
            f'({binding} binding)')
    check = _check(params, task, gains, v_max)
    return DesignResult(
        structure=task.structure, profile=task.profile, gains=gains, margins=margins,
        discrete=discrete, discrete_meets_constraints=True, v_max=v_max,
        binding_constraint=binding, objective=task.objective, max_force_error=task.e_max,
        tangential_velocity=task.v_task,
        predicted_error=task.predicted_error(gains, task.v_task),
        min_gain_margin=task.min_gm, min_phase_margin_deg=task.min_pm, check=check,
        evaluations=len(task.value_cache), rate=task.rate,
        continuous_meets_constraints=task.meets(margins))
