"""
The measured cases of the stiffness adaptation (docs/adaptation.md): offline, seeded.

The paper's PD or PID, sensor noise 0.2 N, the ramp or the sine surface at
``task.tangential_velocity``, a part whose stiffness goes 3 000 -> 15 000 -> 3 000 N/m
(:data:`PART`: the hard section from 3 s to 6 s of the run), ``adapt.mode`` off, monitor or
schedule, with or without the dither.  :func:`measure` runs one case and returns its
figures (fault, peak deviation at each change, time into 5 % of ``f_d``, estimate errors);
:func:`campaign` runs a grid over seeds; ``python -m forcectl_ros.tools.adaptcases``
prints the tables of docs/adaptation.md.  :func:`part_runs` gives the three runs of the
report's and the demo's figure.

Shell code only in the sense that it is a tool: everything it runs is the pure core.
"""

import math
import sys
from dataclasses import dataclass

import numpy as np

__all__ = ['PART', 'SLOW_PART', 'CHANGES', 'CONTROLLERS', 'CaseResult', 'case_parameters',
           'run_case', 'change_times', 'measure', 'campaign', 'tolerance', 'part_runs',
           'speed_runs',
           'stiffness_information_bound', 'information_bound', 'format_table',
           'format_bound_table', 'main']

PART = ('surface.stiffness_positions=[0.02, 0.05]', 'surface.stiffness_values=[15000, 3000]')
"""The part: 15 000 N/m from y = 20 mm to 50 mm (3 s to 6 s of a ramp or sine run)."""

SLOW_PART = ('surface.stiffness_positions=[0.02, 0.026]',)
"""With ``adapt.scale_speed`` the tool crosses the hard part about 5 times slower: 6 mm of it
(about 3 s, as :data:`PART` at full speed)."""

CHANGES = (3.0, 6.0)
"""Times of the two stiffness changes in the runs [s] (increase, decrease)."""

CONTROLLERS = {
    'PD': (),
    'PID': ('pid.kp=0.0053947', 'pid.kd=0.0005154', 'pid.ki=0.01411'),
}
"""Table 1's PD (config/paper.yaml) and PID."""

_BAND = 0.05            # |F_true - f_d| within 5 % of f_d
_DURATION = 9.0
_SLOW_DURATION = 12.0


@dataclass(frozen=True)
class CaseResult:
    """
    Figures of one run (errors of the true force, ``e = f_d - F``).

    Attributes
    ----------
    controller, surface, mode : str
    dither : bool
    scale_speed : bool
        ``adapt.scale_speed``: the tool slows down with the gain scale.
    reference_stiffness : float
        ``adapt.reference_stiffness`` resolved [N/m].
    seed : int
    fault : str
        The first supervisor fault and its time, ``''`` if none.
    warning_time : float
        First ``low_margin`` warning after the increase [s after it] (``nan`` if none).
    peak_increase, peak_decrease : float
        Largest ``|e|`` within 1 s after each change [N].
    late_increase, late_decrease : float
        Largest ``|e|`` from 0.5 s after each change to the next (or the end) [N].
    settle_increase, settle_decrease : float
        Time after each change of the last sample outside 5 % of ``f_d`` [s] (0 if none).
    estimate_error_increase : float
        ``K_hat / K - 1`` 0.3 s after the increase [-] (``nan`` with adapt off).
    estimate_error_decrease : float
        ``K_hat / K - 1`` 1 s after the decrease [-].
    final_scale : float
        Gain scale at the end [-].
    increase_time, decrease_time : float
        When the tool met the two changes [s].
    slowest_speed : float
        Lowest tangential velocity command from the increase to the end [m/s].
    estimate_bound_increase : float
        :func:`information_bound` of the 0.3 s after the increase: the relative standard
        error no estimator can beat with those samples [-].
    """

    controller: str
    surface: str
    mode: str
    dither: bool
    scale_speed: bool
    reference_stiffness: float
    seed: int
    fault: str
    warning_time: float
    peak_increase: float
    peak_decrease: float
    late_increase: float
    late_decrease: float
    settle_increase: float
    settle_decrease: float
    estimate_error_increase: float
    estimate_error_decrease: float
    final_scale: float
    increase_time: float
    decrease_time: float
    slowest_speed: float
    estimate_bound_increase: float


def case_parameters(controller='PD', surface='ramp', mode='schedule', *, dither=False,
                    reference_stiffness=0.0, seed=1, noise=0.2, values=None,
                    scale_speed=False, extra=()):
    """
    Return the parameter set of one case (config/paper.yaml plus the case's ``--set``).

    Parameters
    ----------
    controller : str
        A key of :data:`CONTROLLERS`.
    surface : str
        ``'ramp'`` or ``'sine'`` (the scenario).
    mode : str
        ``adapt.mode``.
    dither : bool
        ``adapt.dither_amplitude`` 0.02 m/s (else 0).
    reference_stiffness : float
        ``adapt.reference_stiffness`` [N/m] (0: ``plant.stiffness``).
    seed : int
        ``sensor.seed``.
    noise : float
        ``sensor.noise_std`` [N].
    values : sequence of float, optional
        Stiffness values of the part instead of 15 000 and 3 000 [N/m].
    scale_speed : bool
        ``adapt.scale_speed`` (the tool slows down with the gain scale) on the shorter
        hard section :data:`SLOW_PART`.
    extra : sequence of str
        More ``KEY=VALUE`` items.
    """
    from ..base.params import load_parameters

    del surface  # the scenario, not a parameter
    part = list(PART)
    if scale_speed:
        part[0] = SLOW_PART[0]
    if values is not None:
        part[1] = 'surface.stiffness_values=[' + ', '.join(f'{v:g}' for v in values) + ']'
    assignments = [*part, *CONTROLLERS[controller], f'adapt.mode={mode}',
                   f'sensor.noise_std={noise:g}', f'sensor.seed={seed}',
                   f'adapt.dither_amplitude={0.02 if dither else 0.0:g}',
                   f'adapt.reference_stiffness={reference_stiffness:g}',
                   f'adapt.scale_speed={"true" if scale_speed else "false"}', *extra]
    return load_parameters(None, assignments)


def run_case(controller='PD', surface='ramp', mode='schedule', *, duration=_DURATION, **kwargs):
    """Run one case (``simulate(..., supervised=True)``); return the SimulationResult."""
    from ..runtime.simulation import simulate

    params = case_parameters(controller, surface, mode, **kwargs)
    return simulate(params, surface, duration, supervised=True)


def _settle(t, error, start, end, band):
    inside = (t >= start) & (t < end)
    outside = np.nonzero(np.abs(error[inside]) > band)[0]
    return float(t[inside][outside[-1]] - start) if outside.size else 0.0


def change_times(result):
    """Return the times of the stiffness changes under the tool in ``result`` [s]."""
    stiffness = np.asarray(result.true_stiffness)
    return tuple(float(result.t[i + 1]) for i in np.nonzero(np.diff(stiffness) != 0.0)[0])


def measure(controller='PD', surface='ramp', mode='schedule', *, dither=False,
            reference_stiffness=0.0, seed=1, values=None, scale_speed=False):
    """
    Run one case and return its :class:`CaseResult`.

    The changes are where the tool meets them (:func:`change_times`: at :data:`CHANGES`
    unless the tool slows down); the figures are those of the issue's measurement (peak
    deviation at each change, 5 % settling, estimate 0.3 s after the increase and 1 s
    after the decrease).
    """
    params = case_parameters(controller, surface, mode, dither=dither,
                             reference_stiffness=reference_stiffness, seed=seed, values=values,
                             scale_speed=scale_speed)
    from ..runtime.simulation import simulate

    result = simulate(params, surface, _SLOW_DURATION if scale_speed else _DURATION,
                      supervised=True)
    t = result.t
    error = result.error
    f_d = float(result.setpoint[-1])
    fault = next((f'{name} at {time:.3f} s' for time, name in zip(t, result.fault) if name), '')
    # A change the tool never met (a fault stopped it): the time it was planned for.
    met = change_times(result)
    increase = met[0] if met else CHANGES[0]
    decrease = met[1] if len(met) > 1 else CHANGES[1]
    rate = result.rate

    def window(start, end):
        return (t >= start) & (t < end)

    def estimate_error(time):
        k = int(round(time * rate))
        estimate = result.stiffness_estimate[k]
        return float(estimate / result.true_stiffness[k] - 1.0)

    warnings = [event.time for event in result.adaptation_events
                if event.kind == 'low_margin' and event.time >= increase]
    end = float(t[-1])
    resolved = reference_stiffness or params['plant.stiffness']
    return CaseResult(
        controller=controller, surface=surface, mode=mode, dither=bool(dither),
        scale_speed=bool(scale_speed), reference_stiffness=float(resolved), seed=int(seed),
        fault=fault,
        warning_time=float(warnings[0] - increase) if warnings else math.nan,
        peak_increase=float(np.max(np.abs(error[window(increase, increase + 1.0)]))),
        peak_decrease=float(np.max(np.abs(error[window(decrease, decrease + 1.0)]))),
        late_increase=float(np.max(np.abs(error[window(increase + 0.5, decrease)]))),
        late_decrease=float(np.max(np.abs(error[window(decrease + 0.5, end + 1.0)]))),
        settle_increase=_settle(t, error, increase, decrease, _BAND * f_d),
        settle_decrease=_settle(t, error, decrease, end + 1.0, _BAND * f_d),
        estimate_error_increase=estimate_error(increase + 0.3),
        estimate_error_decrease=estimate_error(decrease + 1.0),
        final_scale=float(result.gain_scale[-1]), increase_time=increase,
        decrease_time=decrease,
        slowest_speed=float(np.min(result.tangential_command[t >= increase])),
        estimate_bound_increase=information_bound(result, increase, 0.3,
                                                  float(params['sensor.noise_std'])))


def stiffness_information_bound(position, stiffness, noise, *, degree=3):
    """
    Return the Cramer-Rao bound on the relative standard error of a stiffness estimate [-].

    Model of the window: ``m[k] = K (x[k] - x_d[k]) + e[k]`` with the tool position ``x``
    known exactly, the surface ``x_d`` (and any force offset) unknown but a polynomial of
    ``degree`` in time over the window, and ``e`` white Gaussian noise of standard
    deviation ``noise``.  No unbiased estimator can do better than
    ``noise / (K |P x|)``, ``P`` the projection off the polynomials: what the motion the
    surface does not explain carries about ``K``.

    Parameters
    ----------
    position : array_like
        Tool position over the window [m] (one value per sample).
    stiffness : float
        The true ``K`` [N/m].
    noise : float
        Sensor noise standard deviation [N].
    degree : int
        Degree of the polynomial the surface may be [-].
    """
    x = np.asarray(position, dtype=float)
    basis = np.vander(np.linspace(-1.0, 1.0, x.size), degree + 1)
    q, _ = np.linalg.qr(basis)
    rest = x - q @ (q.T @ x)
    norm = float(np.linalg.norm(rest))
    return math.inf if norm == 0.0 else float(noise) / (float(stiffness) * norm)


def information_bound(result, start, duration=0.3, noise=0.2):
    """
    :func:`stiffness_information_bound` of a run's samples from ``start`` for ``duration`` [-].

    ``result`` is a SimulationResult (its true tool position and stiffness).
    """
    k0 = int(round(start * result.rate))
    k1 = k0 + int(round(duration * result.rate))
    return stiffness_information_bound(result.x[k0:k1], float(result.true_stiffness[k1 - 1]),
                                       noise)


def tolerance(seeds=(1, 2, 3)):
    """
    Measure the 10x case: 3 000 -> 30 000 -> 3 000 N/m, PD and PID.

    ``schedule`` for both; for the PID also ``off`` and ``monitor`` (its loop is unstable
    above 5.91 x 3 000 = 17 700 N/m, not on the 15 000 N/m part).  Returns ``{(controller,
    surface, mode, False, 0.0, False): [CaseResult, ...]}`` (the keys of :func:`campaign`).
    """
    cases = [(controller, surface, mode) for controller in ('PD', 'PID')
             for surface in ('ramp', 'sine')
             for mode in (('schedule',) if controller == 'PD' else ('off', 'monitor', 'schedule'))]
    return {(controller, surface, mode, False, 0.0, False): [
        measure(controller, surface, mode, seed=seed, values=(30000.0, 3000.0))
        for seed in seeds] for controller, surface, mode in cases}


def campaign(seeds=(1, 2, 3, 4, 5), cases=None):
    """
    Measure a grid of cases over ``seeds``; return ``{case: [CaseResult, ...]}``.

    ``cases`` is a sequence of ``(controller, surface, mode, dither, reference_stiffness,
    scale_speed)``; default: PD and PID on the ramp and the sine, ``schedule`` with and
    without the dither, and with ``adapt.scale_speed`` with and without it, the PD also with
    ``reference_stiffness`` 5 000 N/m, and ``off`` / ``monitor`` once each.
    """
    if cases is None:
        cases = []
        for controller in ('PD', 'PID'):
            for surface in ('ramp', 'sine'):
                cases += [(controller, surface, 'off', False, 0.0, False),
                          (controller, surface, 'monitor', False, 0.0, False),
                          (controller, surface, 'schedule', False, 0.0, False),
                          (controller, surface, 'schedule', True, 0.0, False),
                          (controller, surface, 'schedule', False, 0.0, True),
                          (controller, surface, 'schedule', True, 0.0, True)]
        cases += [('PD', 'ramp', 'schedule', True, 5000.0, False)]
    return {case: [measure(case[0], case[1], case[2], dither=case[3],
                           reference_stiffness=case[4], seed=seed, scale_speed=case[5])
                   for seed in seeds]
            for case in cases}


def part_runs(controller='PD', surface='ramp', seed=1, dither=False):
    """Return ``{'off': result, 'monitor': result, 'schedule': result}`` over the part."""
    return {mode: run_case(controller, surface, mode, seed=seed, dither=dither)
            for mode in ('off', 'monitor', 'schedule')}


def speed_runs(controller='PD', surface='ramp', seed=1, duration=20.0):
    """
    Return ``{'schedule, task speed': result, 'schedule, adapt.scale_speed': result}``.

    Both on :data:`PART` with the dither, long enough for the slowed tool to leave the
    hard section and the estimate to come back.
    """
    return {label: run_case(controller, surface, 'schedule', duration=duration, dither=True,
                            seed=seed, scale_speed=scale_speed, extra=(PART[0],))
            for label, scale_speed in (('schedule, task speed', False),
                                       ('schedule, adapt.scale_speed', True))}


def _span(values, digits=2, percent=False):
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return '-'
    scale = 100.0 if percent else 1.0
    low, high = min(values) * scale, max(values) * scale
    unit = ' %' if percent else ''
    if abs(high - low) < 10 ** -digits:
        return f'{low:.{digits}f}{unit}'
    return f'{low:.{digits}f} .. {high:.{digits}f}{unit}'


def _speed_text(runs):
    if not runs[0].scale_speed:
        return 'task'
    return 'scaled, ' + _span([r.slowest_speed * 1e3 for r in runs], 1) + ' mm/s'


def format_table(results):
    """Return the Markdown table of :func:`campaign` results (ranges over the seeds)."""
    lines = ['| controller | surface | mode | dither | speed | K_ref [N/m] | faults | warn after '
             'increase [s] | peak at increase [N] | peak at decrease [N] | max after +0.5 s '
             '(inc / dec) [N] | into 5 % (inc / dec) [s] | K_hat error 0.3 s after increase '
             '| K_hat error 1 s after decrease |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for (controller, surface, mode, dither, *_), runs in results.items():
        faulted = [run for run in runs if run.fault]
        fault_text = f'{len(faulted)}/{len(runs)}'
        if faulted:
            after = [float(run.fault.split()[-2]) - run.increase_time for run in faulted]
            fault_text += (f' ({faulted[0].fault.split()[0]}, {_span(after)} s after the '
                           f'increase)')
        lines.append(
            f'| {controller} | {surface} | {mode} | {"yes" if dither else "no"} | '
            f'{_speed_text(runs)} | {runs[0].reference_stiffness:g} | {fault_text} | '
            f'{_span([r.warning_time for r in runs])} | '
            f'{_span([r.peak_increase for r in runs], 1)} | '
            f'{_span([r.peak_decrease for r in runs], 1)} | '
            f'{_span([r.late_increase for r in runs], 1)} / '
            f'{_span([r.late_decrease for r in runs], 1)} | '
            f'{_span([r.settle_increase for r in runs])} / '
            f'{_span([r.settle_decrease for r in runs])} | '
            f'{_span([r.estimate_error_increase for r in runs], 1, True)} | '
            f'{_span([r.estimate_error_decrease for r in runs], 1, True)} |')
    return '\n'.join(lines)


def format_bound_table(results):
    """
    Return the Markdown table of the estimate 0.3 s after the increase against its bound.

    One row per case, one column per seed: the Cramer-Rao bound ``u_CR`` of the samples
    since the increase (:func:`information_bound`) and the published estimate's error.
    """
    seeds = [run.seed for run in next(iter(results.values()))]
    lines = ['| controller | surface | mode | dither | '
             + ' | '.join(f'seed {seed}: u_CR / K_hat error' for seed in seeds) + ' |',
             '|---|---|---|---|' + '---|' * len(seeds)]
    for (controller, surface, mode, dither, *_), runs in results.items():
        cells = [f'{100.0 * run.estimate_bound_increase:.1f} % / '
                 f'{100.0 * run.estimate_error_increase:+.1f} %' for run in runs]
        lines.append(f'| {controller} | {surface} | {mode} | {"yes" if dither else "no"} | '
                     + ' | '.join(cells) + ' |')
    return '\n'.join(lines)


def main(argv=None):
    """Print the tables of docs/adaptation.md (``--seeds N``, default 5); return 0."""
    import argparse

    parser = argparse.ArgumentParser(description='measure the stiffness adaptation cases')
    parser.add_argument('--seeds', type=int, default=5)
    options = parser.parse_args(argv)
    seeds = range(1, options.seeds + 1)
    results = campaign(seeds=seeds)
    sys.stdout.write(format_table(results) + '\n\n')
    sys.stdout.write('The estimate 0.3 s after the increase against the information in those '
                     'samples:\n\n')
    bounded = {case: runs for case, runs in results.items()
               if case[2] == 'schedule' and case[4] == 0.0 and not case[5]}
    sys.stdout.write(format_bound_table(bounded) + '\n\n')
    sys.stdout.write('3 000 -> 30 000 -> 3 000 N/m:\n\n')
    sys.stdout.write(format_table(tolerance(seeds)) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
