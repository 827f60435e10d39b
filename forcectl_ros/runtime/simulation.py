"""
Closed-loop simulation of the force loop: nonlinear sample loop and linear fast path.

:func:`simulate` runs the very objects the ROS nodes run
(:class:`~forcectl_ros.runtime.control_law.ForceControlLaw`, optionally inside the
:class:`~forcectl_ros.runtime.supervisor.Supervisor`, and
:class:`~forcectl_ros.runtime.plant.PlantSimulator`) at the fixed step
``1/control.rate``, in the order of the lockstep run over DDS: the plant's
sample ``k`` (stamp ``k dt``) goes to the controller, its command drives
``plant.step`` to sample ``k + 1``.  The robot is Euler-integrated like the
paper's Simulink ``ode1``; the delay is an exact sample buffer.

:func:`simulate_linear` is the same discrete loop (in contact, no saturation,
no rate limit) as closed-loop transfer functions in ``z^-1`` run as
second-order sections (``scipy.signal.sosfilt``; ``lfilter`` for the filter and
controller outputs): a fast path for sweeps (60 s at 1 kHz in about 5 ms, the
sample loop about 0.2 s).  The two agree to 1e-9 N.  :func:`closed_loop_poles`
gives the loop's poles: with the Euler robot at 1 kHz the PD of Table 1 is
stable up to ``K_GM = 3.183`` (3.371 at 2 kHz, 3.537 at 10 kHz, 3.581 continuous).

Scenarios
---------
``step``
    Set-point step from 0 to ``force_setpoint`` at ``t = 0``; the tool touches
    a flat surface at zero force (``plant.initial_penetration``), the law is
    at rest (the paper's Fig. 8, Table 1).  Overshoot and settling time are
    those of the filtered force (after delay and filter, the signal the
    paper's loop feeds back), 2 % band.
``ramp`` / ``sine``
    Steady contact at ``f_d`` (tool pressed ``f_d/K`` in, filter at ``f_d``),
    tangential motion at ``task.tangential_velocity`` from the start, the
    ``surface.slope`` ramp (Fig. 9) or the ``surface.amplitude`` /
    ``surface.wavelength`` sine (Figs. 10, 17) beginning ``onset = 1 s`` in.
``surface``
    As ``ramp`` but over the configured ``surface.profile`` (e.g. trapezoid).

Errors are ``e = f_d - f`` of the true contact force ``f`` (negative when the
surface pushes the force above ``f_d``).

What the run did
----------------
:class:`SimulationSummary` says it with the metrics that mean something for the
scenario (:func:`scenario_metrics`: no overshoot for a sine), the oscillation the
error ends with (:func:`forcectl_ros.analysis.oscillation.find_oscillation`: a
sustained, growing or ringing oscillation of the loop, told apart from the surface's
own periodic response), the loss of contact and divergence.  Supervised runs also
record every supervisor transition (:attr:`SimulationResult.transitions`) and so every
fault with its time and reason (:attr:`SimulationResult.faults`).  :func:`problems`
turns all that into the lines the CLI prints when it exits with status 1.
"""

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from ..analysis.oscillation import Oscillation, find_oscillation
from ..analysis.stepmetrics import step_metrics
from ..base.errors import ParameterError
from .control_law import ControlLawSettings, ForceControlLaw
from .plant import PlantSimulator, Surface

__all__ = [
    'MAX_SAMPLES',
    'SCENARIOS',
    'SCENARIO_METRICS',
    'Scenario',
    'ParameterChange',
    'FaultEvent',
    'SimulationSummary',
    'SimulationResult',
    'problems',
    'scenario_metrics',
    'LinearSimulation',
    'simulate',
    'simulate_linear',
    'summarize',
    'loop_polynomials',
    'closed_loop_poles',
]

SCENARIOS = ('step', 'ramp', 'sine', 'surface')
"""Names accepted by :func:`simulate`."""

SCENARIO_METRICS = {
    'step': ('overshoot_percent', 'settling_time', 'steady_state_error', 'peak_error',
             'max_abs_force_error'),
    'ramp': ('steady_state_error', 'peak_error', 'max_abs_force_error'),
    'periodic': ('error_amplitude', 'peak_error', 'max_abs_force_error'),
}
"""The :class:`SimulationSummary` metrics that mean something per kind of scenario
(``'periodic'``: the ``sine`` scenario and a periodic ``surface``, sine or trapezoid;
``'ramp'``: the ``ramp`` scenario and an aperiodic ``surface``)."""

_ONSET = 1.0
_STEP_DURATION = 3.0
_RAMP_AFTER = 5.0
_PERIODS = 3
_REACHED = 0.9   # step: contact is established once the force reached 90 % of f_d


def _step_metrics(t, y, final):
    if not (final != 0.0 and math.isfinite(final) and np.all(np.isfinite(y))):
        return math.nan, math.nan
    metrics = step_metrics(t, y, final)
    return metrics.overshoot_percent, metrics.settling_time


@dataclass(frozen=True)
class Scenario:
    """
    A named simulation scenario built from the parameters.

    Attributes
    ----------
    name : str
        ``'step'``, ``'ramp'``, ``'sine'`` or ``'surface'``.
    duration : float
        Simulated time [s].
    setpoint : float
        Desired force f_d from ``t = 0`` [N].
    initial_force : float
        Steady contact force at start [N] (0 for the step: touching, no force).
    surface : Surface
        Unevenness along ``y``.
    tangential_velocity : float
        Tangential speed [m/s] (the robot moves already at ``t = 0``; 0 for the step).
    y0 : float
        Initial tangential position [m] (``surface.start - v_y * onset``).
    onset : float
        Time the unevenness begins [s] (0 for the step: the set-point step).
    period : float
        Period of the disturbance [s] (``wavelength / v_y``; ``nan`` if none).
    """

    name: str
    duration: float
    setpoint: float
    initial_force: float
    surface: Surface
    tangential_velocity: float
    y0: float
    onset: float
    period: float

    @classmethod
    def from_params(cls, params, name='step', duration=None):
        """
        Build a scenario.

        Raises
        ------
        ParameterError
            For an unknown name or a non-positive duration, or a disturbance
            scenario with ``task.tangential_velocity = 0``.
        """
        if name not in SCENARIOS:
            raise ParameterError('scenario', f'must be one of {", ".join(SCENARIOS)} '
                                 f'(got {name!r})')
        if duration is not None and not (math.isfinite(duration) and duration > 0.0):
            raise ParameterError('duration', f'must be > 0 (got {duration!r})')
        f_d = float(params['force_setpoint'])
        if name == 'step':
            pen = float(params.get('plant.initial_penetration', 0.0))
            force0 = float(params['plant.stiffness']) * max(0.0, pen)
            return cls(name='step', duration=duration or _STEP_DURATION, setpoint=f_d,
                       initial_force=force0, surface=Surface('flat'),
                       tangential_velocity=0.0, y0=0.0, onset=0.0, period=math.nan)
        v_y = float(params['task.tangential_velocity'])
        if not v_y > 0.0:
            raise ParameterError('task.tangential_velocity',
                                 f'must be > 0 for the {name} scenario (got {v_y!r})')
        profile = {'ramp': 'ramp', 'sine': 'sine'}.get(name, params['surface.profile'])
        surface = Surface(profile=profile, slope=float(params['surface.slope']),
                          amplitude=float(params['surface.amplitude']),
                          wavelength=float(params['surface.wavelength']),
                          start=float(params['surface.start']))
        period = surface.wavelength / v_y if profile in ('sine', 'trapezoid') else math.nan
        if duration is None:
            duration = _ONSET + (_PERIODS * period if math.isfinite(period) else _RAMP_AFTER)
        return cls(name=name, duration=float(duration), setpoint=f_d, initial_force=f_d,
                   surface=surface, tangential_velocity=v_y,
                   y0=surface.start - v_y * _ONSET, onset=_ONSET, period=period)


@dataclass(frozen=True)
class ParameterChange:
    """
    A parameter change during a run, applied as the node it is meant for applies it.

    Attributes
    ----------
    time : float
        When [s]: applied before the first sample at or after it.
    node : str
        ``'force_controller'`` (the law's and the supervisor's ``configure``, bumpless,
        as the node's parameter callback) or ``'sim_plant'``
        (:meth:`~forcectl_ros.runtime.plant.PlantSimulator.configure`: a surface change is
        continuous under the tool).
    values : dict
        Dotted key -> new value.
    """

    time: float
    node: str
    values: dict

    def __post_init__(self):
        if self.node not in ('force_controller', 'sim_plant'):
            raise ParameterError('node', f'must be force_controller or sim_plant '
                                 f'(got {self.node!r})')
        if not math.isfinite(self.time):
            raise ParameterError('time', f'must be finite (got {self.time!r})')


@dataclass(frozen=True)
class SimulationSummary:
    """
    Summary metrics of one simulation (errors of the true contact force).

    Attributes
    ----------
    overshoot_percent : float
        Step: overshoot of the filtered force over f_d [%] (``nan`` otherwise).
    settling_time : float
        Step: last exit from the 2 % band of the filtered force [s]
        (``inf`` if never settled, ``nan`` otherwise).
    steady_state_error : float
        Mean of ``f_d - f`` over the last 10 % of the run [N] (signed).
    peak_error : float
        Largest ``|f_d - f|`` after the disturbance onset [N]; for the step the
        true-force overshoot ``max(f) - f_d`` [N].
    error_amplitude : float
        Half peak-to-peak of ``f_d - f`` over the last disturbance period
        (the last 10 % of the run if there is none) [N].
    max_abs_force_error : float
        Largest ``|f_d - f|`` over the whole run [N].
    stable : bool
        Every value finite, no sustained or growing oscillation at the end
        (:attr:`oscillation`), contact kept after the onset and no supervisor fault
        that stopped the loop.
    diverged : bool
        A value became non-finite or the error ends in a growing oscillation.
    lost_contact : bool
        The true force dropped to 0 after the onset (step: after first reaching f_d).
    oscillation : Oscillation
        The loop's oscillation in the last half of the run after the onset (the
        surface's periodic response removed): amplitude [N], frequency [Hz],
        ``sustained``, ``growing``, ``ringing``.
    lost_contact_time : float
        First time the true force was 0 after the onset [s] (``nan`` if never).
    out_of_contact : float
        Time spent at zero force after the onset [s].
    stopped_at : float
        Time a supervisor fault stopped the loop [s] (``nan`` if none); the
        oscillation is looked for in the record before it.
    """

    overshoot_percent: float
    settling_time: float
    steady_state_error: float
    peak_error: float
    error_amplitude: float
    max_abs_force_error: float
    stable: bool
    diverged: bool
    lost_contact: bool
    oscillation: Oscillation = None
    lost_contact_time: float = math.nan
    out_of_contact: float = 0.0
    stopped_at: float = math.nan

    @property
    def oscillating(self):
        """True when the run ends in a sustained (or growing) oscillation."""
        return bool(self.oscillation is not None and self.oscillation.sustained)


@dataclass(frozen=True)
class FaultEvent:
    """
    One fault the supervisor raised during a run.

    Attributes
    ----------
    time : float
        Stamp of the sample that raised it [s].
    fault : str
        Fault name (``oscillation``, ``over_force``, ...).
    reason : str
        The supervisor's reason text.
    """

    time: float
    fault: str
    reason: str


@dataclass(frozen=True)
class SimulationResult:
    """
    Time series of one simulation (numpy arrays, one value per sample).

    Attributes
    ----------
    t : ndarray
        Sample times ``k dt`` [s].
    setpoint, true_force, measured_force, filtered_force : ndarray
        f_d, contact force, sensor output (delayed, noisy), filter output [N].
    command, tangential_command : ndarray
        Commanded normal and tangential velocity [m/s].
    x, y : ndarray
        Tool normal and tangential position [m].
    surface_x : ndarray
        Surface unevenness ``x_d(y)`` at the tool [m], positive toward the robot.
    state : tuple of str
        Supervisor state per sample (``'contact'`` everywhere without supervisor).
    fault : tuple of str
        Supervisor fault per sample (``''`` = none).
    summary : SimulationSummary
    scenario : str
    gains : tuple
        ``(kp, kd, ki)`` used.
    rate : float
        Control rate [Hz].
    transitions : tuple of Transition
        Every supervisor state change, oldest first (empty without supervisor).
    period : float
        Period of the surface at the tool [s] (``nan`` if not periodic).
    true_stiffness : ndarray
        Contact stiffness under the tool [N/m] (``surface.stiffness_*``).
    stiffness_estimate : ndarray
        The adaptation's published estimate [N/m] (``nan`` with ``adapt.mode: off``).
    gain_scale : ndarray
        Scale on all gains [-] (1 unless ``adapt.mode: schedule``).
    adaptation : AdaptationStatus or None
        Final snapshot of the adaptation (``None`` when off or unsupervised).
    adaptation_events : tuple of AdaptationEvent
        Its warnings and actions in order (low live margin, observer, back-off).
    """

    t: np.ndarray
    setpoint: np.ndarray
    true_force: np.ndarray
    measured_force: np.ndarray
    filtered_force: np.ndarray
    command: np.ndarray
    tangential_command: np.ndarray
    x: np.ndarray
    y: np.ndarray
    surface_x: np.ndarray
    state: tuple
    fault: tuple
    summary: SimulationSummary
    scenario: str
    gains: tuple
    rate: float
    transitions: tuple = ()
    period: float = math.nan
    true_stiffness: np.ndarray = None
    stiffness_estimate: np.ndarray = None
    gain_scale: np.ndarray = None
    adaptation: object = None
    adaptation_events: tuple = ()

    @property
    def error(self):
        """``f_d - f`` of the true force [N]."""
        return self.setpoint - self.true_force

    @property
    def faults(self):
        """Every fault raised, oldest first: a tuple of :class:`FaultEvent`."""
        return tuple(FaultEvent(record.time, record.fault, record.reason)
                     for record in self.transitions if record.to_state == 'fault')

    @property
    def final_state(self):
        """Supervisor state after the last sample (``'contact'`` without supervisor)."""
        return self.state[-1] if self.state else 'contact'


def _gains_tuple(gains, params):
    if gains is None:
        return (float(params['pid.kp']), float(params['pid.kd']), float(params['pid.ki']))
    if hasattr(gains, 'kp'):
        return (float(gains.kp), float(getattr(gains, 'kd', 0.0)),
                float(getattr(gains, 'ki', 0.0)))
    if isinstance(gains, dict):
        return (float(gains.get('kp', 0.0)), float(gains.get('kd', 0.0)),
                float(gains.get('ki', 0.0)))
    kp, kd, ki = (tuple(gains) + (0.0, 0.0))[:3]
    return (float(kp), float(kd), float(ki))


MAX_SAMPLES = 1_000_000
"""Most samples one simulation takes (16.7 min at 1 kHz): a supervised run keeps about 1 kB
per sample (600 s at 1 kHz: 0.59 GB, 16 s), so a duration or a rate typed a few zeros too
long would fill the memory of the machine before it said anything."""


def _sample_count(duration, rate):
    """``round(duration * rate) + 1``, refused above :data:`MAX_SAMPLES` (naming both)."""
    count = int(round(duration * rate)) + 1
    if count > MAX_SAMPLES:
        raise ParameterError('duration', f'{duration:g} s at control.rate {rate:g} Hz is '
                             f'{count} samples; at most {MAX_SAMPLES} (a shorter run or a '
                             'lower control.rate)')
    return count


def simulate(params, scenario='step', duration=None, *, supervised=False, gains=None,
             excitation=None, excitation_start=0.0, changes=()):
    """
    Run the nonlinear closed loop sample by sample.

    Parameters
    ----------
    params : ParameterSet
        All parameters (``resolve(values)`` without scope): plant, filter,
        PID, command limits, surface, sensor (noise, bias, seed), control
        rate, and the safety settings when ``supervised``.
    scenario : str or Scenario
        ``'step'``, ``'ramp'``, ``'sine'``, ``'surface'`` or a built :class:`Scenario`.
    duration : float, optional
        Simulated time [s]; default the scenario's own.
    supervised : bool
        Put the :class:`~forcectl_ros.runtime.supervisor.Supervisor` in the loop
        (enabled at ``t = 0``; approach first).  A dropped sample holds the
        previous command.  With ``adapt.mode`` monitor or schedule the
        supervisor runs the stiffness adaptation (:mod:`~forcectl_ros.runtime.adaptation`)
        as the node does.
    gains : PidGains or (kp, kd, ki), optional
        Override of ``pid.kp/kd/ki``.
    excitation : forcectl_ros.runtime.excitation.Excitation, optional
        With ``supervised``: an identification experiment the supervisor starts at
        the first sample in contact at or after ``excitation_start`` [s]
        (:func:`forcectl_ros.runtime.excitation.run_experiment`).
    changes : sequence of ParameterChange
        Parameter changes during the run (a set-point step, new gains, a new surface),
        each applied before the first sample at or after its time, the way the node it
        names applies it.  The summary is that of the scenario (the changes are the
        caller's: ``forcectl demo`` replays its phases this way).

    Returns
    -------
    SimulationResult
    """
    if not isinstance(scenario, Scenario):
        scenario = Scenario.from_params(params, scenario, duration)
    elif duration is not None:
        scenario = replace(scenario, duration=float(duration))
    rate = float(params['control.rate'])
    if not (math.isfinite(rate) and rate > 0.0):
        raise ParameterError('control.rate', f'must be > 0 (got {rate!r})')
    dt = 1.0 / rate
    kp, kd, ki = _gains_tuple(gains, params)
    settings = ControlLawSettings.from_params(params, kp=kp, kd=kd, ki=ki,
                                              force_setpoint=scenario.setpoint)
    pending = sorted(changes, key=lambda change: change.time)
    if pending:
        controller_params = params.replace(**{'pid.kp': kp, 'pid.kd': kd, 'pid.ki': ki,
                                              'force_setpoint': scenario.setpoint})
        plant_params = params
    law = ForceControlLaw(settings)
    law.reset(filtered_force=scenario.initial_force)
    stiffness = float(params['plant.stiffness'])
    plant = PlantSimulator.from_params(
        params, dt=dt, surface=scenario.surface, y0=scenario.y0,
        tangential_velocity=scenario.tangential_velocity,
        initial_penetration=(scenario.initial_force / stiffness if scenario.name != 'step'
                             else float(params.get('plant.initial_penetration', 0.0))))
    n = _sample_count(scenario.duration, rate)
    supervisor = None
    adaptation = None
    if supervised:
        from .adaptation import AdaptSettings, attach
        from .supervisor import SafetySettings, Supervisor

        supervisor = Supervisor(law, SafetySettings.from_params(params))
        if params.get('adapt.mode', 'off') != 'off':
            adaptation = attach(supervisor, AdaptSettings.from_params(params))
        supervisor.enable(True)
    meas = [0.0] * n
    true = [0.0] * n
    filt = [0.0] * n
    cmd = [0.0] * n
    tan = [0.0] * n
    xs = [0.0] * n
    ys = [0.0] * n
    xd = [0.0] * n
    step = plant.step
    v_t = scenario.tangential_velocity
    apply_at = [int(math.ceil(change.time * rate - 1e-9)) for change in pending]

    def apply(index):
        nonlocal controller_params, plant_params
        change = pending[index]
        if change.node == 'sim_plant':
            plant_params = plant_params.replace(**change.values)
            plant.configure(plant_params, change.values)
            return
        controller_params = controller_params.replace(**change.values)
        law.configure(ControlLawSettings.from_params(controller_params))
        if supervisor is not None:
            from .adaptation import AdaptSettings, attach
            from .supervisor import SafetySettings

            supervisor.configure(SafetySettings.from_params(controller_params))
            attach(supervisor, AdaptSettings.from_params(controller_params))  # as the node

    next_change = 0
    next_k = apply_at[0] if apply_at else n
    profile = bool(plant.stiffness_profile[0]) or bool(pending)
    stiff = [plant.active_stiffness] * n if profile else None
    adaptive = supervisor is not None and (adaptation is not None or bool(pending))
    estimate = [math.nan] * n if adaptive else None
    scale = [1.0] * n if adaptive else None
    if supervisor is None:
        update = law.update
        snapshot = plant.snapshot
        for k in range(n):
            while k >= next_k:
                apply(next_change)
                next_change += 1
                next_k = apply_at[next_change] if next_change < len(apply_at) else n
            m, true[k], xs[k], ys[k], xd[k] = snapshot()
            meas[k] = m
            u = update(m, dt)
            filt[k] = law.filtered_force
            cmd[k] = u
            tan[k] = v_t
            if profile:
                stiff[k] = plant.active_stiffness
            step(u, v_t)  # the plant's own dt = 1/control.rate (no per-step check)
        states = ('contact',) * n
        faults = ('',) * n
        transitions = ()
    else:
        states = [''] * n
        faults = [''] * n
        transitions = []
        drain = supervisor.drain_transitions
        on_sample = supervisor.on_sample
        u = 0.0
        w = 0.0
        snapshot = plant.snapshot
        for k in range(n):
            while k >= next_k:
                apply(next_change)
                next_change += 1
                next_k = apply_at[next_change] if next_change < len(apply_at) else n
            stamp = k * dt
            m, true[k], xs[k], ys[k], xd[k] = snapshot()
            meas[k] = m
            command = on_sample(m, stamp, stamp)
            if (excitation is not None and excitation.status == 'ready'
                    and stamp >= excitation_start - 1e-9 and supervisor.state == 'contact'):
                supervisor.start_excitation(excitation, stamp)
            if command is not None:
                u = command.normal
                w = command.tangential
                states[k] = command.state
                faults[k] = command.fault
            else:
                states[k] = supervisor.state
                faults[k] = supervisor.fault_name
            filt[k] = law.filtered_force
            cmd[k] = u
            tan[k] = w
            if profile:
                stiff[k] = plant.active_stiffness
            if adaptive:
                adapt = supervisor.adaptation
                if adapt is not None:
                    estimate[k] = adapt.stiffness_estimate
                    scale[k] = adapt.gain_scale
            step(u, w, dt)
            if k % 50 == 0:  # the supervisor keeps its last 100 transitions
                transitions += drain()
        transitions += drain()
        states = tuple(states)
        faults = tuple(faults)
    t = np.arange(n) * dt
    setpoint = np.full(n, scenario.setpoint)
    for at, change in zip(apply_at, pending):
        if change.node == 'force_controller' and 'force_setpoint' in change.values:
            setpoint[at:] = float(change.values['force_setpoint'])
    arrays = dict(t=t, setpoint=setpoint, true_force=np.array(true),
                  measured_force=np.array(meas), filtered_force=np.array(filt),
                  command=np.array(cmd), tangential_command=np.array(tan), x=np.array(xs),
                  y=np.array(ys), surface_x=np.array(xd))
    stops = [record.time for record in transitions if record.to_state == 'fault']
    arrays['true_stiffness'] = (np.array(stiff) if profile
                                else np.full(n, plant.active_stiffness))
    arrays['stiffness_estimate'] = (np.array(estimate) if estimate is not None
                                    else np.full(n, math.nan))
    arrays['gain_scale'] = np.array(scale) if scale is not None else np.ones(n)
    final = supervisor.adaptation if supervisor is not None else None
    summary = summarize(scenario, arrays['t'], arrays['setpoint'], arrays['true_force'],
                        arrays['filtered_force'], stop=stops[0] if stops else None)
    return SimulationResult(**arrays, state=states, fault=faults, summary=summary,
                            scenario=scenario.name, gains=(kp, kd, ki), rate=rate,
                            transitions=tuple(transitions), period=scenario.period,
                            adaptation=final.status() if final is not None else None,
                            adaptation_events=tuple(final.drain_events())
                            if final is not None else ())


def summarize(scenario, t, setpoint, true_force, filtered_force, *, stop=None):
    """
    Compute the :class:`SimulationSummary` of a run.

    Parameters
    ----------
    scenario : Scenario
        Gives the onset, the period and whether it is a step.
    t, setpoint, true_force, filtered_force : array_like
        Time series [s], [N].
    stop : float, optional
        Time a supervisor fault stopped the loop [s].
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(setpoint, dtype=float)
    f = np.asarray(true_force, dtype=float)
    yf = np.asarray(filtered_force, dtype=float)
    e = r - f
    n = len(t)
    finite = bool(np.all(np.isfinite(e)) and np.all(np.isfinite(yf)))
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    tail = max(1, n // 10)
    if scenario.name == 'step':
        overshoot, settling = _step_metrics(t, yf, float(r[-1]))
        peak = float(np.max(f) - r[-1])
        reached = np.nonzero(f >= _REACHED * r)[0]
        after = reached[0] if reached.size else n
    else:
        overshoot, settling = math.nan, math.nan
        after = min(n - 1, int(math.ceil(scenario.onset / dt - 1e-9)))
        peak = float(np.max(np.abs(e[after:])))
    if math.isfinite(scenario.period):
        last = max(1, min(n, int(round(scenario.period / dt))))
    else:
        last = tail
    window = e[n - last:]
    amplitude = float(np.max(window) - np.min(window)) / 2.0
    off = np.nonzero(f[after:] <= 0.0)[0] if after < n else np.zeros(0, dtype=int)
    lost = bool(off.size)
    end = n if stop is None else max(after, min(n, int(np.searchsorted(t, stop))))
    if finite and after < end:
        oscillation = find_oscillation(t[:end], e[:end], start=float(t[after]),
                                       period=scenario.period)
    else:
        oscillation = Oscillation(amplitude=math.nan, frequency=math.nan,
                                  envelope_ratio=math.nan, growth_rate=math.nan,
                                  periodicity=math.nan, window=0.0, sustained=False,
                                  growing=False, ringing=False)
    diverged = not finite or oscillation.growing
    stable = finite and not lost and not oscillation.sustained and stop is None
    return SimulationSummary(
        overshoot_percent=float(overshoot), settling_time=float(settling),
        steady_state_error=float(np.mean(e[n - tail:])), peak_error=peak,
        error_amplitude=amplitude, max_abs_force_error=float(np.max(np.abs(e))),
        stable=bool(stable), diverged=bool(diverged), lost_contact=lost,
        oscillation=oscillation,
        lost_contact_time=float(t[after + off[0]]) if lost else math.nan,
        out_of_contact=float(off.size * dt),
        stopped_at=math.nan if stop is None else float(stop))


def scenario_metrics(scenario, period=math.nan):
    """
    Return the names of the :class:`SimulationSummary` metrics that mean something here.

    Parameters
    ----------
    scenario : str
        ``'step'``, ``'ramp'``, ``'sine'`` or ``'surface'``.
    period : float
        Period of the surface [s] (``nan``: aperiodic), for ``'surface'``.

    Returns
    -------
    tuple of str
    """
    if scenario == 'step':
        return SCENARIO_METRICS['step']
    if scenario == 'sine' or (scenario == 'surface' and math.isfinite(period)):
        return SCENARIO_METRICS['periodic']
    return SCENARIO_METRICS['ramp']


def problems(result):
    """
    Say what went wrong in a run, one line per problem (empty: the run did its task).

    A problem is a value that became non-finite, a sustained or growing oscillation
    at the end, a loss of contact after the onset, every fault the supervisor raised
    (time, name, reason) and a supervised run that ends in neither ``contact`` nor a
    fault (it never reached the surface).

    Parameters
    ----------
    result : SimulationResult

    Returns
    -------
    tuple of str
    """
    summary = result.summary
    osc = summary.oscillation
    out = []
    if summary.diverged and not osc.growing:
        out.append('diverged: the force became non-finite')
    if osc.sustained:
        out.append(f'{"diverged: " if osc.growing else ""}{osc.describe()} '
                   f'(envelope x{osc.envelope_ratio:.3g} over the last {osc.window:.3g} s)')
    if summary.lost_contact:
        out.append(f'lost contact at {summary.lost_contact_time:.4g} s '
                   f'({summary.out_of_contact:.4g} s at zero force)')
    for event in result.faults:
        out.append(f'fault {event.fault} at {event.time:.4g} s: {event.reason}')
    final = result.final_state
    if not result.faults and final != 'contact':
        out.append(f'ended in state {final} (no contact)')
    return tuple(out)


@dataclass(frozen=True)
class LinearSimulation:
    """
    Output of :func:`simulate_linear` (arrays per sample).

    Attributes
    ----------
    t : ndarray
        ``k dt`` [s].
    setpoint, disturbance : ndarray
        Inputs: f_d [N] and ``x_d`` [m].
    true_force, measured_force, filtered_force : ndarray
        Contact force, delayed sensor force, filter output [N].
    command : ndarray
        Normal velocity command [m/s].
    error : ndarray
        ``f_d - f`` of the true force [N].
    """

    t: np.ndarray
    setpoint: np.ndarray
    disturbance: np.ndarray
    true_force: np.ndarray
    measured_force: np.ndarray
    filtered_force: np.ndarray
    command: np.ndarray
    error: np.ndarray


def _poly_add(a, b):
    out = np.zeros(max(len(a), len(b)))
    out[:len(a)] += a
    out[:len(b)] += b
    return out


def _loop_constants(plant, gains, rate, derivative_filter_time_constant):
    tau = float(plant.robot_time_constant)
    tau_lp = float(plant.filter_time_constant)
    dt = 1.0 / float(rate)
    kp, kd, ki = (float(g) for g in gains)
    return dict(dt=dt, a=dt / tau, beta=math.exp(-dt / tau_lp), alpha=-math.expm1(-dt / tau_lp),
                stiffness=float(plant.stiffness), delay=int(round(float(plant.delay) / dt)),
                kp=kp, kd=kd, ki=ki, tf=float(derivative_filter_time_constant))


def loop_polynomials(plant, gains, rate, derivative_on='error',
                     derivative_filter_time_constant=0.0):
    """
    Polynomials in ``z^-1`` (ascending powers) of the discrete loop of :func:`simulate`.

    Parameters
    ----------
    plant : Plant
        ``robot_time_constant``, ``delay``, ``stiffness``, ``filter_time_constant``.
    gains : (kp, kd, ki)
    rate : float
        Sample rate [Hz].
    derivative_on : str
        ``'error'`` or ``'measurement'``.
    derivative_filter_time_constant : float
        [s], 0 = backward difference.

    Returns
    -------
    dict
        ``robot`` (num, den) of ``X/U``; ``filter`` (num, den) of
        ``F_filt/F_meas``; ``controller_reference`` and ``controller_feedback``
        (num, common den) with ``U = C1 F_d - C2 F_filt``; ``delay`` [samples];
        ``characteristic`` ``dP dC dF + K nP nC2 nF z^-n`` (its expanded
        coefficients are ill-conditioned near ``z = 1``: use
        :func:`closed_loop_poles` for the poles).
    """
    c = _loop_constants(plant, gains, rate, derivative_filter_time_constant)
    dt, a, beta, tf = c['dt'], c['a'], c['beta'], c['tf']
    kp, kd, ki = c['kp'], c['kd'], c['ki']
    n_p = np.array([0.0, 0.0, a * dt])
    d_p = np.convolve([1.0, -1.0], [1.0, -(1.0 - a)])
    n_f = np.array([1.0 - beta])
    d_f = np.array([1.0, -beta])
    dd = np.array([tf + dt, -tf]) if tf > 0.0 else np.array([dt])
    if ki > 0.0:
        d_c = np.convolve([1.0, -1.0], dd)
        c_p = kp * d_c
        c_i = ki * dt * np.convolve([0.0, 1.0], dd)
        c_d = kd * np.convolve([1.0, -1.0], [1.0, -1.0])
    else:
        d_c = dd
        c_p = kp * dd
        c_i = np.zeros(1)
        c_d = kd * np.array([1.0, -1.0])
    c_pi = _poly_add(c_p, c_i)
    c2 = _poly_add(c_pi, c_d)
    c1 = c2 if derivative_on == 'error' else c_pi
    open_num = c['stiffness'] * np.convolve(np.convolve(n_p, c2), n_f)
    open_num = np.concatenate([np.zeros(c['delay']), open_num])
    char = _poly_add(np.convolve(np.convolve(d_p, d_c), d_f), open_num)
    return {'robot': (n_p, d_p), 'filter': (n_f, d_f), 'controller_reference': (c1, d_c),
            'controller_feedback': (c2, d_c), 'delay': c['delay'], 'characteristic': char,
            'stiffness': c['stiffness'], 'derivative_denominator': dd}


def _state_matrix(c):
    """Closed-loop state transition matrix of the sample loop (inputs zero)."""
    n = c['delay']
    has_rate = c['tf'] > 0.0
    has_i = c['ki'] > 0.0
    size = 3 + n + int(has_rate) + int(has_i)
    i_rate = 3 + n
    i_int = 3 + n + int(has_rate)
    dt, a, alpha, tf = c['dt'], c['a'], c['alpha'], c['tf']

    def advance(state):
        x, v = state[0], state[1]
        f = c['stiffness'] * x
        m = state[1 + n] if n else f
        yf_prev = state[2 + n]
        yf = yf_prev + alpha * (m - yf_prev)
        e = -yf
        rate_prev = state[i_rate] if has_rate else 0.0
        rate = (tf * rate_prev + (e + yf_prev)) / (tf + dt)
        integral = state[i_int] if has_i else 0.0
        u = c['kp'] * e + c['kd'] * rate + integral
        out = np.zeros(size)
        out[0] = x + dt * v
        out[1] = v + a * (u - v)
        if n:
            out[2] = f
            out[3:2 + n] = state[2:1 + n]
        out[2 + n] = yf
        if has_rate:
            out[i_rate] = rate
        if has_i:
            out[i_int] = integral + c['ki'] * dt * e
        return out

    return np.column_stack([advance(column) for column in np.eye(size)])


def closed_loop_poles(plant, gains, rate, derivative_filter_time_constant=0.0):
    """
    Poles (in ``z``) of the discrete closed loop of :func:`simulate`, in contact.

    Eigenvalues of the loop's state transition matrix (well conditioned,
    unlike the roots of the expanded characteristic polynomial).  The loop is
    stable when every ``|pole| < 1``; the derivative placement does not move
    the poles.

    Parameters
    ----------
    plant : Plant
    gains : PidGains or (kp, kd, ki)
    rate : float
        Sample rate [Hz].
    derivative_filter_time_constant : float
        [s].

    Returns
    -------
    ndarray of complex
    """
    kp, kd, ki = _gains_tuple(gains, None)
    c = _loop_constants(plant, (kp, kd, ki), rate, derivative_filter_time_constant)
    return np.linalg.eigvals(_state_matrix(c))


def _lead_and_roots(poly):
    """Split ``poly(w) = lead w^d prod(1 - r w)`` -> (lead, d, roots)."""
    poly = np.trim_zeros(np.asarray(poly, dtype=float), 'b')
    nonzero = np.nonzero(poly)[0]
    if nonzero.size == 0:
        return 0.0, 0, np.zeros(0)
    d = int(nonzero[0])
    rest = poly[d:]
    roots = np.roots(rest) if len(rest) > 1 else np.zeros(0)
    return float(rest[0]), d, roots


def _factored_sos(factors, poles, den_lead):
    """
    Return ``(sos, d)`` of ``prod(factors)(w) / (den_lead prod(1 - p w))``, ``w = z^-1``.

    The filter is ``w^d`` times the biproper sections ``sos``.
    """
    from scipy.signal import zpk2sos

    gain = 1.0 / den_lead
    zeros = []
    delay = 0
    for factor in factors:
        lead, d, roots = _lead_and_roots(factor)
        gain *= lead
        delay += d
        zeros.extend(roots)
    if len(zeros) + delay > len(poles):
        raise ValueError('improper closed-loop transfer function')
    zeros = np.concatenate([np.asarray(zeros, dtype=complex),
                            np.zeros(len(poles) - len(zeros))])
    return zpk2sos(zeros, poles, gain, pairing='nearest'), delay


def _run_sos(sos_delay, x):
    from scipy.signal import sosfilt

    sos, delay = sos_delay
    y = sosfilt(sos, x)
    if delay:
        y = np.concatenate([np.zeros(delay), y[:len(y) - delay]])
    return y


@functools.lru_cache(maxsize=64)
def _linear_loop(plant, kp, kd, ki, rate, derivative_on, derivative_filter_time_constant):
    """
    Build (once per loop) the sections and filters :func:`simulate_linear` runs.

    Cached: a sweep of set-points or surfaces over one loop builds it once.
    """
    poly = loop_polynomials(plant, (kp, kd, ki), rate, derivative_on,
                            derivative_filter_time_constant)
    n_p, d_p = poly['robot']
    n_f, d_f = poly['filter']
    c1, d_c = poly['controller_reference']
    c2, _ = poly['controller_feedback']
    dd = poly['derivative_denominator']
    stiffness = poly['stiffness']
    poles = closed_loop_poles(plant, (kp, kd, ki), rate, derivative_filter_time_constant)
    den_lead = float(poly['characteristic'][0])
    integrator = [np.array([1.0, -1.0])] if ki > 0.0 else []
    robot_den = [np.array([1.0, -1.0]), np.array([1.0, d_p[1] + 1.0])]
    return {
        'sos_setpoint': _factored_sos([stiffness * n_p, c1, d_f], poles, den_lead),
        'sos_disturbance': _factored_sos([stiffness * robot_den[0], robot_den[1], *integrator,
                                          dd, d_f], poles, den_lead),
        'delay': poly['delay'],
        'filter': (n_f, d_f),
        'controller': (c1, c2, d_c),
    }


def simulate_linear(plant, gains, duration=None, *, rate=1000.0, setpoint=50.0,
                    disturbance=None, initial_force=0.0, derivative_on='error',
                    derivative_filter_time_constant=0.0):
    """
    Run the discrete loop of :func:`simulate` as a linear filter (in contact, unsaturated).

    The closed-loop transfer functions ``F/F_d = K nP nC1 dF / D`` and
    ``F/X_d = K dP dC dF / D`` (:func:`loop_polynomials`) run from the
    equilibrium at ``initial_force`` (law at rest, tool pressed
    ``initial_force/K`` in).  ``D`` is formed from the poles of
    :func:`closed_loop_poles` and the numerators from their known factors, as
    second-order sections through ``scipy.signal.sosfilt`` (a cascade of
    ``lfilter`` sections); the expanded polynomial would lose about 1e-7 of
    relative accuracy near ``z = 1`` with an integral term.

    Parameters
    ----------
    plant : Plant
        ``robot_time_constant``, ``delay``, ``stiffness``, ``filter_time_constant``.
    gains : PidGains or (kp, kd, ki)
    duration : float, optional
        Simulated time [s]; default from the length of an array input, else 3 s.
    rate : float
        Sample rate [Hz].
    setpoint : float or array_like
        f_d per sample [N] (a scalar: from ``t = 0``, a step from
        ``initial_force``).
    disturbance : array_like, optional
        ``x_d`` per sample [m] (positive toward the robot), default 0.
    initial_force : float
        Steady force (and filter state) before ``t = 0`` [N].
    derivative_on : str
        ``'error'`` or ``'measurement'``.
    derivative_filter_time_constant : float
        As ``pid.derivative_filter_time_constant`` [s].

    Returns
    -------
    LinearSimulation
    """
    from scipy.signal import lfilter

    if not (math.isfinite(rate) and rate > 0.0):
        raise ParameterError('control.rate', f'must be > 0 (got {rate!r})')
    if derivative_on not in ('error', 'measurement'):
        raise ParameterError('pid.derivative_on', f'must be error or measurement '
                             f'(got {derivative_on!r})')
    if gains is None:
        raise ParameterError('pid.kp', 'gains are required')
    kp, kd, ki = _gains_tuple(gains, None)
    lengths = [len(v) for v in (np.atleast_1d(setpoint),
                                np.atleast_1d(disturbance if disturbance is not None else 0.0))
               if len(v) > 1]
    if duration is not None:
        n = _sample_count(duration, rate)
    elif lengths:
        n = max(lengths)
    else:
        n = _sample_count(_STEP_DURATION, rate)
    if np.ndim(setpoint) == 0:
        r = np.full(n, float(setpoint))
    else:
        r = np.asarray(setpoint, dtype=float)[:n]
    h = np.zeros(n) if disturbance is None else np.asarray(disturbance, dtype=float)[:n]
    if len(r) < n or len(h) < n:
        raise ValueError('setpoint and disturbance arrays must cover the duration')
    loop = _linear_loop(plant, kp, kd, ki, float(rate), derivative_on,
                        float(derivative_filter_time_constant))
    dr = r - initial_force
    df = np.zeros(n)
    # A path with an all-zero input contributes nothing: skip running it.
    if np.any(dr):
        df += _run_sos(loop['sos_setpoint'], dr)
    if np.any(h):
        df += _run_sos(loop['sos_disturbance'], h)
    f = initial_force + df
    delay = loop['delay']
    dm = np.concatenate([np.zeros(delay), df[:n - delay]]) if delay else df
    n_f, d_f = loop['filter']
    c1, c2, d_c = loop['controller']
    dyf = lfilter(n_f, d_f, dm)
    du = lfilter(c1, d_c, dr) - lfilter(c2, d_c, dyf)
    t = np.arange(n) / rate
    return LinearSimulation(t=t, setpoint=np.array(r), disturbance=np.array(h), true_force=f,
                            measured_force=initial_force + dm,
                            filtered_force=initial_force + dyf, command=du,
                            error=r - f)
