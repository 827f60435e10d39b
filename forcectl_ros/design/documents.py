"""
The documents that several programs serve: analysis, design, tuning and simulation summaries.

``forcectl analyze|design|tune|simulate --json`` print them, the HTML report renders them
and the design service answers with them, so each is built in one place.  Every document
is a plain dict of numbers, strings, booleans and nested dicts (``inf``/``nan`` stay
floats; :func:`forcectl_ros.base.jsonio.to_json` writes them as strings).

:data:`TABLE1` holds the paper's Table 1 (gains and the step metrics of the measured
force), the reference the report and ``forcectl tune`` compare against.
"""

import math

from ..analysis.disturbance import (
    ramp_peak_error,
    ramp_steady_state_error,
    sine_force_error_amplitude,
    sine_force_error_amplitude_paper,
)
from ..analysis.margins import discrete_margins, stability_margins
from ..analysis.model import gains_from_params, plant_from_params
from ..analysis.rootlocus import damping_gain
from ..analysis.speed import ramp_v_max, sine_omega_max, sine_v_max
from ..analysis.stepmetrics import loop_simulation, step_metrics
from ..runtime.simulation import problems, scenario_metrics
from .identified import IDENTIFIED_KEYS, _asdict, identification_summary, refusal_document
from .speed_design import design
from .tuning import tune

__all__ = ['TABLE1', 'analysis_summary', 'design_summary', 'tuning_summary',
           'simulation_summary', 'identification_summary', 'refusal_document',
           'IDENTIFIED_KEYS']

TABLE1 = {
    'P': {'kp': 0.002229, 'kd': 0.0, 'ki': 0.0, 'settling_time': 0.88, 'overshoot': 14.8},
    'PD': {'kp': 0.004211, 'kd': 0.001111, 'ki': 0.0, 'settling_time': 0.71, 'overshoot': 14.4},
    'PID': {'kp': 0.0053947, 'kd': 0.0005154, 'ki': 0.01411, 'settling_time': 0.88,
            'overshoot': 15.4},
}
"""The paper's Table 1: gains and the step metrics of the measured force."""

_STEP_DURATION = 3.0  # [s] the Table 1 loops settle within 1 s; retried 4x longer if not


def _step_metrics(plant, gains, setpoint, stable=True):
    """Measured- and true-force step metrics of the continuous loop (longer if unsettled)."""
    if not setpoint > 0.0 or not stable:  # no step, or a diverging one: no metrics
        nan = float('nan')
        settling = nan if not setpoint > 0.0 else math.inf
        return (dict(overshoot_percent=nan, settling_time=settling, peak=nan),) * 2
    for duration in (_STEP_DURATION, 4.0 * _STEP_DURATION):
        trace = loop_simulation(plant, gains, duration, setpoint=setpoint)
        measured = step_metrics(trace.t, trace.measured_force, final=setpoint)
        true = step_metrics(trace.t, trace.true_force, final=setpoint)
        if math.isfinite(measured.settling_time):
            break
    return _asdict(measured), _asdict(true)


def _signed_ramp_error(gains, rate):
    """Steady ramp error ``e = f_d - f`` [N]: < 0 for a surface rising toward the tool."""
    magnitude = ramp_steady_state_error(gains, rate)
    return -magnitude if rate > 0.0 else magnitude


def analysis_summary(params):
    """
    Analyse the configured loop: margins, step, ramp and sine disturbance, task speed.

    Parameters
    ----------
    params : Mapping
        A resolved parameter set.

    Returns
    -------
    dict
        The ``forcectl analyze --json`` document.  Signed errors are ``e = f_d - f``
        (``ramp.steady_state_error`` = ``-M/Kp`` for a surface rising toward the tool);
        ``peak_error`` and ``force_error_amplitude`` are magnitudes.
    """
    plant = plant_from_params(params)
    gains = gains_from_params(params)
    margins = stability_margins(plant, gains)
    discrete = discrete_margins(plant, gains, params['control.rate'],
                                derivative_on=params['pid.derivative_on'])
    setpoint = params['force_setpoint']
    step, step_true = _step_metrics(plant, gains, setpoint, margins.stable)

    e_max = params['task.max_force_error']
    speed = params['task.tangential_velocity']
    slope = params['surface.slope']
    rate = slope * speed
    amplitude = params['surface.amplitude']
    wavelength = params['surface.wavelength']
    omega = 2.0 * math.pi * speed / wavelength
    omega_max = sine_omega_max(plant, gains, amplitude, e_max)
    if omega > 0.0:
        sine_error = sine_force_error_amplitude(plant, gains, omega, amplitude)
        sine_error_paper = sine_force_error_amplitude_paper(plant, gains, omega, amplitude)
    else:  # no tangential motion: the surface is a constant offset, rejected by the loop
        sine_error = sine_error_paper = 0.0
    document = {
        **margins.to_dict(),
        'stable': margins.stable,
        'discrete': {
            'rate': params['control.rate'],
            'gain_margin': discrete.gain_margin,
            'gain_margin_db': discrete.gain_margin_db,
            'phase_margin_deg': discrete.phase_margin_deg,
            'phase_crossover_frequency': discrete.phase_crossover_frequency,
            'gain_crossover_frequency': discrete.gain_crossover_frequency,
        },
        'step': {
            'setpoint': setpoint,
            'overshoot_percent': step['overshoot_percent'],
            'settling_time': step['settling_time'],
            'peak': step['peak'],
            'true_force_overshoot_percent': step_true['overshoot_percent'],
            'true_force_settling_time': step_true['settling_time'],
        },
        'ramp': {
            'slope': slope,
            'tangential_velocity': speed,
            'rate': rate,
            'steady_state_error': _signed_ramp_error(gains, rate),
            'peak_error': ramp_peak_error(plant, gains, rate),
            'max_force_error': e_max,
            'v_max': ramp_v_max(gains, slope, e_max),
        },
        'sine': {
            'amplitude': amplitude,
            'wavelength': wavelength,
            'omega': omega,
            'force_error_amplitude': sine_error,
            'force_error_amplitude_paper': sine_error_paper,
            'max_force_error': e_max,
            'omega_max': omega_max,
            'v_max': sine_v_max(plant, gains, amplitude, e_max, wavelength),
        },
        'gains': {'kp': gains.kp, 'kd': gains.kd, 'ki': gains.ki},
        'plant': _asdict(plant),
    }
    locus = damping_gain(plant, gains, zeta=0.7, pade_order=2)
    document['root_locus'] = {'zeta': 0.7, 'pade_order': 2, 'damping_gain': locus.gain,
                              'critical_gain': locus.critical_gain}
    return document


def design_summary(params):
    """
    Design gains for the configured surface and tolerance, with the simulated check.

    Returns
    -------
    dict
        The ``forcectl design --json`` document.

    Raises
    ------
    InfeasibleDesignError
        When no gains meet the constraints.
    """
    return design(params).to_dict()


def tuning_summary(params, structure, settling_time, overshoot):
    """
    Tune gains of ``structure`` for a settling time and overshoot of the measured force.

    Returns
    -------
    dict
        The ``forcectl tune --json`` document.
    """
    result = tune(plant_from_params(params), structure, settling_time, overshoot)
    document = result.to_dict()
    document['kp_only_gain_margin'] = result.margins.kp_only_gain_margin
    return document


def simulation_summary(params, result):
    """
    Summarise a :class:`~forcectl_ros.runtime.simulation.SimulationResult` as a JSON-ready dict.

    The metrics are those that mean something for the scenario
    (:func:`~forcectl_ros.runtime.simulation.scenario_metrics`); then what the run did:
    ``stable``, ``oscillating``, ``diverged``, ``lost_contact`` (and its time),
    ``oscillation`` (amplitude [N], frequency [Hz], ...), ``state`` (the final
    supervisor state), ``faults`` (``{"time", "fault", "reason"}`` per fault raised),
    ``transitions`` and ``problems`` (one line each; empty when the run did its task);
    the stiffness adaptation's final ``stiffness_estimate`` [N/m] (``None`` with
    ``adapt.mode: off``) and ``gain_scale``, and ``adaptation`` (its final status and
    events, ``None`` when off).  Errors are ``e = f_d - f`` of the true force.

    Returns
    -------
    dict
        The ``forcectl simulate --json`` document.
    """
    summary = result.summary
    t = result.t
    document = {
        'scenario': getattr(result, 'scenario', None),
        'duration': float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        'step_size': float(t[1] - t[0]) if len(t) > 1 else 0.0,
        'samples': int(len(t)),
        'gains': dict(zip(('kp', 'kd', 'ki'), (float(g) for g in result.gains))),
        'error_convention': 'e = f_d - f (true contact force)',
    }
    for name in scenario_metrics(result.scenario, result.period):
        document[name] = getattr(summary, name)
    found = problems(result)
    document.update({
        'stable': summary.stable,
        'oscillating': summary.oscillating,
        'diverged': summary.diverged,
        'lost_contact': summary.lost_contact,
        'lost_contact_time': summary.lost_contact_time,
        'oscillation': summary.oscillation.to_dict(),
        'state': result.final_state,
        'faults': [{'time': event.time, 'fault': event.fault, 'reason': event.reason}
                   for event in result.faults],
        'transitions': [{'time': record.time, 'from': record.from_state,
                         'to': record.to_state, 'fault': record.fault,
                         'reason': record.reason} for record in result.transitions],
        'problems': list(found),
        'ok': not found,
    })
    document.update(_adaptation_document(result))
    return document


def _adaptation_document(result):
    status = getattr(result, 'adaptation', None)
    if status is None:
        scale = getattr(result, 'gain_scale', None)
        return {'stiffness_estimate': None,
                'gain_scale': float(scale[-1]) if scale is not None and len(scale) else 1.0,
                'adaptation': None}
    events = getattr(result, 'adaptation_events', ())
    return {
        'stiffness_estimate': status.stiffness_estimate,
        'gain_scale': status.gain_scale,
        'adaptation': {
            'mode': status.mode,
            'trusted': status.trusted,
            'uncertainty': status.uncertainty,
            'gain_margin_live': status.gain_margin_live,
            'phase_margin_live': status.phase_margin_live,
            'speed_factor': status.speed_factor,
            'observer_firings': status.observer_firings,
            'updates': status.updates,
            'warning': status.warning,
            'events': [{'time': event.time, 'kind': event.kind, 'message': event.message}
                       for event in events],
        },
    }
