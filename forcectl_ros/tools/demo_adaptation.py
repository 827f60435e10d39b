"""
The stiffness adaptation phase of ``forcectl demo``: Table 1's PD over a hard part.

After the demo's ramp phases the controller gets Table 1's PD back and crosses, three
times, a part whose stiffness goes ``plant.stiffness`` -> 15 000 N/m -> ``plant.stiffness``
(set on ``sim_plant`` at run time ahead of the tool, continuous in force) at
``task.tangential_velocity``, once per ``adapt.mode``:

- ``off``: the loop loses its margin on the hard section and the supervisor trips (or the
  growing oscillation lifts the tool off first: a lost contact counts as the failure too);
- ``monitor``: the live gain margin falls below ``design.min_gain_margin``: WARN on
  ``/diagnostics`` before the trip (the gains are not touched, so it fails too);
- ``schedule`` (with the dither): the gains follow the estimate down and back up, no fault.

After a trip the part is removed under the tool (continuous), the fault reset and the
controller enabled again.  The rows compare with the same crossings simulated offline
(:func:`forcectl_ros.runtime.simulation.simulate`, the same parameters) and with the part's
true stiffness; ``adaptation.png`` shows force, true and estimated stiffness and gain
scale of the three runs over DDS.

Shell code: it drives the nodes through the demo's recorder (rclpy).
"""

import math

import numpy as np

from ..design.identified import IDENTIFIED_KEYS
from .demo_identify import plant_of_sim
from .demo_phase import DemoError, Phase, Row, relative_tolerance

__all__ = ['RETRACT_OVERRIDES', 'HARD_STIFFNESS', 'ADAPTATION', 'MODES', 'ESTIMATE_TOLERANCE']

HARD_STIFFNESS = 15000.0
"""Stiffness of the hard section of the part [N/m]."""

MODES = ('off', 'monitor', 'schedule')
"""The crossings, in order."""

_LEAD = 0.5          # the part starts this long ahead of the tool [s of travel]
_HARD = 3.0          # length of the hard section [s of travel]
_AFTER = 1.2         # run on this long after the part [s of travel]
_DITHER = 0.02       # adapt.dither_amplitude in the schedule crossing [m/s]
_RECOVERY_ROUNDS = 4  # reset + enable rounds after a trip of the crossing
_RESET_TRIES = 20     # ~/reset tries 0.5 s (simulated) apart after a trip: 10 s

_RETRACT_TIME = 2.0   # safety.retract_time of the demo's controller [s]

RETRACT_OVERRIDES = ('safety.retract_velocity:=0.01', f'safety.retract_time:={_RETRACT_TIME}')
"""``-p`` rules the demo starts ``force_controller`` with: after an over-force trip (the
unstable crossings of this phase can overshoot the limit on the 15 000 N/m part) the robot
backs off 20 mm at 10 mm/s instead of holding the force where it stopped (the default
``safety.retract_velocity`` 0), so the fault can be reset."""
_DIAGNOSTICS = 50.0  # diagnostics.rate during the phase [Hz]: the estimate's trace


def _controller_status(recording_or_recorder, start_receive=None, start_sim=None, end=None):
    """Return the force_controller statuses (demo.diagnostic_records dicts) in a window."""
    out = []
    for status in recording_or_recorder.diagnostics:
        if not status['name'].endswith('force control'):
            continue
        if start_receive is not None and status['receive'] < start_receive:
            continue
        if start_sim is not None and status['sim_time'] < start_sim:
            continue
        if end is not None and status['sim_time'] > end:
            continue
        out.append(status)
    return out


def _estimate_below(recorder, stiffness, since):
    """Tell whether the newest force_controller status has an estimate below ``stiffness``."""
    statuses = _controller_status(recorder, start_receive=since)
    value = statuses[-1]['values'].get('stiffness_estimate') if statuses else None
    return value is not None and float(value) < stiffness


def _recover(recorder):
    """
    Clear a trip of the crossing and press on the soft part again.

    The part under the tool is removed (continuous), then: reset, enable, wait for contact.
    A robot that stopped at a force above the limit trips over_force again when it is
    enabled; that trip retracts (``RETRACT_OVERRIDES``), so the next round starts lower.
    """
    import time

    from std_srvs.srv import SetBool, Trigger

    recorder.set_parameters(recorder.plant_params, {
        'surface.stiffness_positions': [], 'surface.stiffness_values': []})
    message = ''
    for _ in range(_RECOVERY_ROUNDS):
        for _ in range(_RESET_TRIES):   # an over-force reset waits for the force to fall
            reply = recorder.call(recorder.reset, Trigger.Request(), 5.0,
                                  '/force_controller/reset')
            if reply.success:
                break
            recorder.wait_sim(0.5, 'the cause of the fault to go')
        else:
            raise DemoError(f'/force_controller/reset refused: {reply.message}')
        since = time.monotonic()
        reply = recorder.call(recorder.enable, SetBool.Request(data=True), 5.0,
                              '/force_controller/enable')
        message = reply.message

        def settled(since=since):
            statuses = _controller_status(recorder, start_receive=since)
            return any(status['level'] >= 2 and status['values'].get('fault')
                       for status in statuses) or any(
                status['values'].get('state') == 'contact' for status in statuses)

        if reply.success:
            recorder.wait_until(settled, 30.0, 'contact or a fault after the reset')
            recorder.wait_sim(0.5, 'a trip right after the contact')
            statuses = _controller_status(recorder, start_receive=since)
            if not any(status['level'] >= 2 and status['values'].get('fault')
                       for status in statuses):
                return
            message = statuses[-1]['message']
        recorder.wait_sim(_RETRACT_TIME + 0.5, 'the retract after the new trip')
    raise DemoError(f'no contact again after {_RECOVERY_ROUNDS} resets: {message}')


def _run(ctx):
    import time

    recorder, params = ctx.recorder, ctx.params
    v_y = params['task.tangential_velocity']
    k0 = float(params['plant.stiffness'])
    hard = _HARD * v_y
    ctx.say("demo: stiffness adaptation: Table 1's PD over a "
            f'{k0:g} -> {HARD_STIFFNESS:g} -> {k0:g} N/m part, adapt.mode off, monitor, '
            'schedule')
    statuses = _controller_status(recorder)
    if statuses and statuses[-1]['values'].get('state') == 'fault':
        # A fault an earlier phase left (it is in the faults row): the crossing needs the
        # tool pressing, so clear it first instead of waiting for a tool that cannot move.
        ctx.say(f"demo: the controller is in fault {statuses[-1]['values'].get('fault')} from "
                'an earlier phase: reset, enable and press again first')
        _recover(recorder)
    recorder.set_parameters(recorder.controller_params, {
        'pid.kp': float(params['pid.kp']), 'pid.kd': float(params['pid.kd']),
        'pid.ki': float(params['pid.ki']), 'adapt.mode': 'off',
        'force_setpoint': float(params['force_setpoint']), 'diagnostics.rate': _DIAGNOSTICS,
        # the configured plant, as offline: an earlier identify phase may have applied the
        # measured one (a delay 0.3 ms off biases the estimate by several per cent)
        **{key: float(params[key]) for key in IDENTIFIED_KEYS}})
    if 'ramp' not in ctx.all_facts:   # run on its own: the ramp under the tool, as offline
        recorder.set_parameters(recorder.plant_params, {
            'surface.slope': float(params['surface.slope']),
            'surface.start': float(recorder.latest()[4]), 'surface.profile': 'ramp'})
    recorder.wait_sim(1.0, 'the configured gains to settle')
    _, ctx.facts['lockstep'] = plant_of_sim(recorder)
    runs = {}
    for mode in MODES:
        y = recorder.latest()[4]
        start, end = y + _LEAD * v_y, y + _LEAD * v_y + hard
        recorder.set_parameters(recorder.plant_params, {
            'surface.stiffness_positions': [float(start), float(end)],
            'surface.stiffness_values': [HARD_STIFFNESS, k0]})
        recorder.set_parameters(recorder.controller_params, {
            'adapt.mode': mode, 'adapt.dither_amplitude': _DITHER if mode == 'schedule' else 0.0})
        ctx.say(f'demo: adapt.mode {mode}: the hard section from y = {1000 * start:.1f} mm to '
                f'{1000 * end:.1f} mm')
        run = {'mode': mode, 'begin': recorder.sim_time(), 'start_y': start, 'end_y': end,
               'fault': None, 'fault_time': math.nan, 'warning': None,
               'warning_time': math.nan, 'lost_time': math.nan}
        receive = time.monotonic()
        ctx.mark(f'adapt {mode}')
        recorder.wait_until(lambda s=start: recorder.latest()[4] >= s, 20.0,
                            f'the tool reaching the part ({mode})')
        run['part_start'] = recorder.sim_time()

        def fault(since=receive):
            for status in _controller_status(recorder, start_receive=since):
                if status['level'] >= 2 and status['values'].get('fault'):
                    return status
            return None

        recorder.wait_until(
            lambda e=end: fault() is not None or recorder.latest()[4] >= e + _AFTER * v_y,
            60.0, f'the end of the part or a fault ({mode})')
        for status in _controller_status(recorder, start_receive=receive):
            if status['level'] == 1 and run['warning'] is None:
                run['warning'] = status['message']
                run['warning_time'] = status['sim_time']
            if (status['sim_time'] >= run['part_start'] and status['values'].get('state')
                    not in ('contact', 'fault') and not math.isfinite(run['lost_time'])):
                run['lost_time'] = status['sim_time']   # bounced off the part
        tripped = fault()
        if tripped is not None:
            run['fault'] = f"{tripped['values']['fault']}: {tripped['values'].get('reason', '')}"
            run['fault_time'] = tripped['sim_time']
            ctx.say(f"demo: adapt.mode {mode}: fault {run['fault']}")
            _recover(recorder)
            recorder.wait_sim(1.0, 'the force to settle after the reset')
        else:
            ctx.say(f'demo: adapt.mode {mode}: crossed the part without a fault')
        run['end'] = recorder.sim_time()
        runs[mode] = run
        if mode == 'schedule':
            # Leaving schedule while the estimate still holds the hard part's stiffness would
            # run the configured gains below their margin there: the controller refuses it
            # (docs/adaptation.md, "Gain schedule"). The dither brings the estimate back.
            recorder.wait_until(lambda since=receive: _estimate_below(
                recorder, 1.5 * k0, since), 10.0, 'the stiffness estimate back on the soft part')
        # off between the runs: the next one starts from a fresh estimate (plant.stiffness)
        recorder.set_parameters(recorder.controller_params, {'adapt.mode': 'off',
                                                             'adapt.dither_amplitude': 0.0})
    recorder.set_parameters(recorder.controller_params, {
        'diagnostics.rate': float(params['diagnostics.rate'])})
    recorder.set_parameters(recorder.plant_params, {
        'surface.stiffness_positions': [], 'surface.stiffness_values': []})
    ctx.facts['runs'] = runs
    ctx.facts['hard'] = hard


# ------------------------------------------------------------------------- offline reference
def _offline(params, mode, hard):
    """Simulate the same crossing offline: steady contact on the ramp, the part ahead."""
    from ..runtime.simulation import Scenario, simulate

    v_y = params['task.tangential_velocity']
    scenario = Scenario.from_params(params, 'ramp', 1.0 + _LEAD + hard / v_y + _AFTER)
    start = scenario.y0 + v_y * (1.0 + _LEAD)
    case = params.replace(**{
        'adapt.mode': mode, 'adapt.dither_amplitude': _DITHER if mode == 'schedule' else 0.0,
        'surface.stiffness_positions': [start, start + hard],
        'surface.stiffness_values': [HARD_STIFFNESS, float(params['plant.stiffness'])]})
    result = simulate(case, scenario, supervised=True)
    part = 1.0 + _LEAD
    fault = next((float(t) - part for t, name in zip(result.t, result.fault) if name),
                 math.nan)
    warn = next((event.time - part for event in result.adaptation_events
                 if event.kind in ('low_margin', 'observer')), math.nan)
    lost = next((float(t) - part for t, state in zip(result.t, result.state)
                 if t >= part and state not in ('contact', 'fault')), math.nan)
    end = part + hard / v_y
    k = int(round((end - 0.2) * result.rate))
    return {'result': result, 'part': part, 'fault_after': fault, 'warning_after': warn,
            'failure_after': min([t for t in (fault, lost) if math.isfinite(t)],
                                 default=math.nan),
            'scale_end': float(result.gain_scale[k]),
            'estimate_end': float(result.stiffness_estimate[k])}


def _status_value(statuses, key, time):
    """Return the last status value of ``key`` heard at or before plant ``time``."""
    value = math.nan
    for status in statuses:
        if status['sim_time'] > time:
            break
        if key in status['values']:
            try:
                value = float(status['values'][key])
            except ValueError:
                pass
    return value


def _unstable_above(params):
    """Stiffness at which the configured gains lose their margin (GM x plant.stiffness) [N/m]."""
    from ..runtime.adaptation import AdaptSettings, loop_tables

    tables = loop_tables(AdaptSettings.from_params(params.replace(**{'adapt.mode': 'monitor'})))
    return tables.gain_margin * float(params['plant.stiffness'])


def _failure(run):
    """Time from the part to the trip or the lost contact, whichever first [s] (nan: none)."""
    times = [t for t in (run['fault_time'], run['lost_time']) if math.isfinite(t)]
    return min(times) - run['part_start'] if times else math.nan


def _failure_text(run):
    if math.isfinite(run['lost_time']) and not run['lost_time'] >= run['fault_time']:
        return (f"lost contact {run['lost_time'] - run['part_start']:.2f} s after the increase"
                + (f", then {run['fault']}" if run['fault'] else ' (no trip)'))
    return run['fault'] or 'no fault'


ESTIMATE_TOLERANCE = {'lockstep': 0.05, 'real time': 0.15}
"""Tolerance of the stiffness-estimate rows, relative.  Lockstep: the issue's 5 % (the offline
runs of docs/adaptation.md meet it).  Real time: the estimator predicts the robot's motion from
the commands through the configured ``plant.delay``; over DDS on a shared machine a command that
misses the plant's next 1 ms step is applied a step late, the loop the estimate sees is slower
than the model (``~/identify`` finds T 0-2 ms long in such runs), and the estimate on the
15 000 N/m part came out 7-13 % low (13 090, 13 470, 13 950 N/m in three runs): the identify
rows' 15 %."""

_REAL_TIME_NOTE = ('real time: the estimate sees the loop as this machine runs it (DDS latency, '
                   "late plant steps), not only sim_plant's plant")


def _rows(recording):
    facts = recording.facts.get('adaptation', {})
    runs = facts.get('runs')
    if not runs:
        return [Row('adaptation', 'the adaptation phase ran', '', None, 1.0, 0.0)]
    params = recording.params
    v_y = params['task.tangential_velocity']
    hard = facts['hard']
    offline = {mode: _offline(params, mode, hard) for mode in MODES}
    statuses = _controller_status(recording)
    rows = []
    off = runs['off']
    failed = _failure(off)
    rows.append(Row(
        'adaptation', 'adapt off: the loop fails on the hard section (trip or lost contact)',
        '', 1.0 if math.isfinite(failed) else 0.0,
        1.0 if math.isfinite(offline['off']['failure_after']) else 0.0, 0.0,
        reference_kind='the same crossing simulated offline',
        others=(('failure after the increase over DDS [s]', failed),
                ('offline [s]', offline['off']['failure_after'])),
        note=f'over DDS: {_failure_text(off)}; the PD is unstable above '
             f'{_unstable_above(params):.0f} N/m'))
    monitor = runs['monitor']
    warned = monitor['warning_time'] - monitor['part_start']
    failed = _failure(monitor)
    rows.append(Row(
        'adaptation', 'adapt monitor: WARN from the increase, before the trip or lost contact',
        's', warned if math.isfinite(warned) else None,
        failed if math.isfinite(failed) else None, 0.0, rule='at_most',
        reference_kind='the failure of the same crossing over DDS',
        others=(('offline WARN [s]', offline['monitor']['warning_after']),
                ('offline failure [s]', offline['monitor']['failure_after'])),
        note=f"over DDS: {_failure_text(monitor)}; the WARN: {monitor['warning'] or 'none'}"))
    schedule = runs['schedule']
    rows.append(Row('adaptation', 'adapt schedule: faults on the part', '',
                    1.0 if schedule['fault'] else 0.0, 0.0, 0.0, rule='at_most',
                    reference_kind='none: the schedule keeps the margin',
                    note=schedule['fault'] or ''))
    end = schedule['part_start'] + hard / v_y - 0.2
    real_time = not facts.get('lockstep', False)
    tolerance = ESTIMATE_TOLERANCE['real time' if real_time else 'lockstep']
    scale = _status_value(statuses, 'gain_scale', end)
    reference = offline['schedule']['scale_end']
    rows.append(Row('adaptation', 'adapt schedule: gain scale at the end of the hard section',
                    '', scale, reference,
                    relative_tolerance(reference, max(0.1, tolerance), 0.02),
                    reference_kind='the same crossing simulated offline',
                    others=(('K_ref / K', float(params['plant.stiffness']) / HARD_STIFFNESS),),
                    note=_REAL_TIME_NOTE if real_time else ''))
    estimate = _status_value(statuses, 'stiffness_estimate', end)
    rows.append(Row('adaptation', 'adapt schedule: stiffness estimate at the end of the hard '
                    'section', 'N/m', estimate, HARD_STIFFNESS,
                    relative_tolerance(HARD_STIFFNESS, tolerance),
                    reference_kind="the part's true stiffness",
                    others=(('offline', offline['schedule']['estimate_end']),),
                    note=_REAL_TIME_NOTE if real_time else ''))
    after = schedule['part_start'] + hard / v_y + 1.0
    k0 = float(params['plant.stiffness'])
    rows.append(Row('adaptation', 'adapt schedule: stiffness estimate 1 s after the part '
                    '(dither)', 'N/m', _status_value(statuses, 'stiffness_estimate', after),
                    k0, relative_tolerance(k0, max(0.1, tolerance)),
                    reference_kind="the part's true stiffness",
                    note='the lock-in on the dither refreshes a decrease the calm loop cannot '
                         'show' + (f'; {_REAL_TIME_NOTE}' if real_time else '')))
    return rows


def _expected_faults(recording):
    runs = recording.facts.get('adaptation', {}).get('runs') or {}
    return [(run['part_start'], run['end']) for mode, run in runs.items()
            if mode in ('off', 'monitor')]


def _figure(recording):
    from . import plots

    facts = recording.facts.get('adaptation', {})
    runs = facts.get('runs')
    if not runs:
        return None
    truth = recording.truth
    statuses = _controller_status(recording)
    k0 = float(recording.params['plant.stiffness'])
    traces = []
    for mode in MODES:
        run = runs[mode]
        window = (truth[:, 0] >= run['begin']) & (truth[:, 0] <= run['end'])
        t, force, y = truth[window, 0], truth[window, 1], truth[window, 4]
        k_true = np.where((y >= run['start_y']) & (y < run['end_y']), HARD_STIFFNESS, k0)
        if run['fault']:
            k_true = np.where(t >= run['fault_time'], k0, k_true)   # the part was removed
        inside = [s for s in statuses if run['begin'] <= s['sim_time'] <= run['end']]
        times = np.array([s['sim_time'] for s in inside])
        estimate = np.array([float(s['values'].get('stiffness_estimate', 'nan'))
                             for s in inside])
        scale = np.array([float(s['values'].get('gain_scale', '1')) for s in inside])
        if len(times) > 1 and mode != 'off':
            estimate_t = np.interp(t, times, estimate)
            scale_t = np.interp(t, times, scale)
        else:
            estimate_t, scale_t = np.full_like(t, np.nan), np.ones_like(t)
        marks = []
        if math.isfinite(run['warning_time']):
            marks.append((run['warning_time'] - run['part_start'], 'WARN'))
        if math.isfinite(run['lost_time']) and not run['lost_time'] >= run['fault_time']:
            marks.append((run['lost_time'] - run['part_start'], 'contact lost'))
        if math.isfinite(run['fault_time']):
            marks.append((run['fault_time'] - run['part_start'], 'fault'))
        traces.append({'label': f'adapt.mode: {mode} (over DDS)', 't': t - run['part_start'],
                       'force': force, 'setpoint': float(recording.params['force_setpoint']),
                       'true_stiffness': k_true, 'estimate': estimate_t, 'scale': scale_t,
                       'marks': marks})
    figure = plots.adaptation_figure(
        traces, title="forcectl demo: Table 1's PD over a 15 000 N/m section, adapt.mode off / "
                      'monitor / schedule (over DDS)')
    for axis in figure.axes[-3:]:
        axis.set_xlabel('time from the start of the hard section [s]')
    return ('adaptation.png', figure,
            'Stiffness adaptation over DDS: true force, true and estimated stiffness (the '
            'estimate from /diagnostics at 50 Hz), gain scale; one column per adapt.mode.')


ADAPTATION = Phase('adaptation', "Table 1's PD over a 15 000 N/m part: adapt.mode off, "
                   'monitor, schedule', _run, _rows, figure=_figure,
                   expected_faults=_expected_faults)
"""The demo's stiffness adaptation phase (appended to ``forcectl_ros.tools.demo.PHASES``)."""
