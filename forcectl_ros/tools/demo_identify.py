"""
The ``identify`` phase of ``forcectl demo``: touch -> ``~/identify`` -> ``~/design`` -> gains.

As service calls alone, on the running nodes (no file edited):

0. ``sim_plant``'s sensor gets 0.2 N of noise (:data:`SENSOR_NOISE`);
1. ``/force_controller/identify``: the controller excites the loop in contact for
   ``identify.duration`` (the demo starts it with ``identify.apply: true`` and the
   simulator's robot model, ``identify.robot_model: euler``) and takes the identified
   ``plant.*`` as its parameters;
2. ``/force_design/design``: the design service (``design.plant_from: force_controller``)
   reads them and designs on them, ``design.apply_to`` pushes the gains back;
3. the loop runs on with the gains designed on the measured plant.

Rows: the identified K, T, tau against what ``sim_plant`` really runs (its parameters, read
from it), the gain margin of the running gains predicted from the identified plant against
the exact one (the simulator's sampled loop), the largest force deviation during the
experiment against its bound, the same identification from the demo's MCAP bag offline
(``forcectl identify --bag``: the ``~/state`` topic, stamped with its samples), and the
design on the identified plant against the same design offline.
"""

import json
import math
import time

import numpy as np

from ..design.identified import IDENTIFIED_KEYS
from .demo_phase import Phase, Row, relative_tolerance

__all__ = ['IDENTIFY', 'CONTROLLER_OVERRIDES', 'DESIGN_OVERRIDES', 'SENSOR_NOISE', 'TOLERANCES',
           'plant_of_sim']

CONTROLLER_OVERRIDES = ('identify.apply:=true', 'identify.robot_model:=euler',
                        'identify.bit_time:=0.04')
"""``-p`` rules the demo starts ``force_controller`` with for this phase: apply the result,
model the simulator's robot, and 40 ms PRBS bits (a quarter of the velocity steps of the
default 10 ms: in real time a step whose command misses the plant's next 1 ms tick is applied
one tick late, and fewer steps leave the record less of that)."""

DESIGN_OVERRIDES = ('design.plant_from:=force_controller',)
"""``-p`` rules the demo starts ``design_service`` with (it designs on the controller's plant)."""

_RETRIES = 1
"""How often the phase repeats an aborted experiment."""

SENSOR_NOISE = 0.2
"""``sensor.noise_std`` the phase gives ``sim_plant`` first [N]: the condition the accuracy of
identification is specified for; the fit compares its residual with the sensor noise."""

_TRUTH = "sim_plant's own plant.* (read from it)"

TOLERANCES = {'lockstep': {'stiffness': 0.03, 'delay_ms': 0.5, 'tau': 0.10, 'margin': 0.03},
              'real time': {'stiffness': 0.15, 'delay_ms': 2.5, 'tau': 0.20, 'margin': 0.15}}
"""Row tolerances.  Lockstep: the specification (K 3 %, T 0.5 ms, tau 10 %, GM 3 %).  Real
time: the loop the controller identifies is sim_plant's plus the DDS latency and the
scheduling of a shared machine (a command that misses the plant's next 1 ms step is applied
one step late).  The T and margin rows take its mean lag, measured at the plant
(:func:`forcectl_ros.analysis.command_lag.command_lag`), into their reference; the fit of a
jittering loop still reads more delay than the mean and a few per cent less stiffness (on
the two-core machine T came out 0-2.05 ms long before the lag was measured, up to 2.04 ms
longer than plant.delay plus the lag after (28 runs), K up to 11 % low), so T takes the
specification's 0.5 ms plus two ticks, K and GM 15 %; the specified accuracy is met in
lockstep, offline and from bags (docs/identification.md)."""

_REAL_TIME_NOTE = ('real time: the identified loop includes the DDS latency and the '
                   "scheduling of this machine, not only sim_plant's plant")

_LOOP = ("sim_plant's plant.delay plus the mean lag of its commands (measured at the plant: "
         '~/truth against ~/state)')


def _lag_note(lag):
    if not lag:
        return _REAL_TIME_NOTE + ' (the command lag was not measured)'
    return (f"{_REAL_TIME_NOTE}: the commands took effect {lag['mean_samples']:.2f} samples "
            f"later on average than in the sampled loop, 90 % within {lag['p90_samples']:g}, "
            f"at most {lag['largest_samples']:g} ({lag['matched']} of {lag['steps']} steps "
            'recognised)')


def _client(recorder, srv_type, name):
    clients = recorder.__dict__.setdefault('_identify_clients', {})
    client = clients.get(name)
    if client is None:
        client = clients[name] = recorder.node.create_client(srv_type, name)
    recorder.wait_until(client.service_is_ready, 10.0, f'service {name}')
    return client


def plant_of_sim(recorder):
    """Return sim_plant's ``plant.*`` and whether it runs in lockstep (its parameters)."""
    from rcl_interfaces.srv import GetParameters

    client = _client(recorder, GetParameters, '/sim_plant/get_parameters')
    request = GetParameters.Request(names=[*IDENTIFIED_KEYS, 'lockstep'])
    reply = recorder.call(client, request, 5.0, '/sim_plant/get_parameters')
    values = {key: float(value.double_value)
              for key, value in zip(IDENTIFIED_KEYS, reply.values)}
    return values, bool(reply.values[-1].bool_value)


def _run(ctx):
    from std_srvs.srv import Trigger

    recorder = ctx.recorder
    f_d = float(ctx.params['force_setpoint'])
    if 'step' not in ctx.all_facts:   # run on its own: press with f_d first
        recorder.set_parameters(recorder.controller_params, {'force_setpoint': f_d})
        recorder.wait_settled(ctx.timing.step, 3.0 * ctx.timing.step, 0.5, 0.2,
                              'the set-point', near=f_d)
    ctx.facts['truth'], ctx.facts['lockstep'] = plant_of_sim(recorder)
    # The sensor of the accuracy specification (and of any real cell) is noisy: the fit's
    # residual check compares the residual with the noise, which a noise-free sensor lacks.
    recorder.set_parameters(recorder.plant_params, {'sensor.noise_std': SENSOR_NOISE})
    recorder.wait_sim(0.2, 'the noisy sensor')
    ctx.say('demo: ~/identify (excite the loop in contact, fit K, T, tau, apply them)')
    ctx.mark('identify')
    ctx.facts['start'] = recorder.sim_time()
    identify = _client(recorder, Trigger, '/force_controller/identify')
    attempts = []
    for attempt in range(1 + _RETRIES):
        started = time.monotonic()
        reply = recorder.call(identify, Trigger.Request(), 60.0, '/force_controller/identify')
        ctx.facts['identify_latency'] = time.monotonic() - started
        try:
            document = json.loads(reply.message)
        except ValueError:   # the rows fail with it
            document = {'fit.reason': f'answered no JSON: {reply.message[:200]}'}
        status = (document.get('excitation') or {}).get('status')
        attempts.append({'success': bool(reply.success), 'status': status,
                         'reason': document.get('fit.reason')})
        if reply.success or status != 'aborted' or attempt == _RETRIES:
            break
        # An experiment the cell interrupted (a stall of the loaded machine tripped the
        # watchdog, a disturbance pushed the force past the bound): say so, settle, again,
        # as an operator would. The rows judge the last attempt; the facts keep them all.
        ctx.say(f'demo: ~/identify aborted ({document.get("fit.reason")}); once more')
        recorder.wait_settled(ctx.timing.step, 3.0 * ctx.timing.step, 0.5, 0.2,
                              'the set-point again', near=f_d)
    ctx.facts['attempts'] = attempts
    ctx.facts.update(identify=document, identify_success=bool(reply.success))
    if not ctx.facts['lockstep']:
        ctx.facts['command_lag'] = _command_lag(recorder, document, ctx.params)
    if not reply.success:
        ctx.say(f'demo: ~/identify did not succeed: {document.get("fit.reason")}')
        ctx.facts['end'] = recorder.sim_time()
        _restore_sensor(ctx)
        return
    ctx.say(f'demo: identified K={document["plant.stiffness"]:.5g} N/m, '
            f'T={1e3 * document["plant.delay"]:.4g} ms, '
            f'tau={1e3 * document["plant.robot_time_constant"]:.4g} ms (applied)')
    reply = recorder.call(recorder.design, Trigger.Request(), 60.0, '/force_design/design')
    try:
        design = json.loads(reply.message)
    except ValueError:
        design = {'error': reply.message}
    ctx.facts.update(design=design, design_success=bool(reply.success))
    if reply.success:
        ctx.mark('gains on the identified plant')
        ctx.say('demo: gains designed on the identified plant: kp={kp:.5g} kd={kd:.5g} '
                'ki={ki:.5g} applied'.format(**design['gains']))
        recorder.wait_settled(ctx.timing.ramp_designed, 3.0 * ctx.timing.ramp_designed,
                              ctx.timing.average, 0.05, 'the loop with those gains')
    ctx.facts['end'] = recorder.sim_time()
    _restore_sensor(ctx)


def _restore_sensor(ctx):
    # Leave the sensor as the phase found it: the next phase compares with an offline run
    # of the configured cell.
    ctx.recorder.set_parameters(ctx.recorder.plant_params, {
        'sensor.noise_std': float(ctx.params['sensor.noise_std'])})


def _command_lag(recorder, document, params):
    # The samples the transport and the scheduling added to plant.delay during the
    # experiment, measured at the plant (its ~/truth against the controller's ~/state).
    from ..analysis.command_lag import command_lag

    excitation = document.get('excitation') or {}
    if excitation.get('stamp_start') is None or not recorder.applied:
        return None
    applied = np.array(recorder.applied, dtype=float)
    state = np.array(recorder.state, dtype=float).reshape(-1, 5)
    lag = command_lag(applied[:, 0], applied[:, 1], state[:, 0], state[:, 3],
                      1.0 / float(params['sensor.rate']), excitation['stamp_start'],
                      excitation['stamp_end'])
    return lag.as_dict() if lag.matched else None


def _identified(document, key):
    value = document.get(key) if document else None
    return float(value) if isinstance(value, (int, float)) else None


def _bag_fit(recording, document):
    """Identify the experiment's window of the demo's bag (``~/state``: exact pairing)."""
    from ..analysis.identification import identify_loop
    from .bags import read_series
    from .identify import select_window

    bag = recording.facts.get('bag')
    excitation = (document or {}).get('excitation') or {}
    if not bag or excitation.get('stamp_start') is None:
        return None, 'no bag or no experiment window', ''
    params = recording.params.replace(**{'identify.robot_model': 'euler'})
    try:
        series = read_series(bag, cmd_topic='/force_controller/state',
                             axis=params['axis.normal'], force_sign=params['force_sign'])
    except Exception as error:  # noqa: BLE001 - a row, not a crash
        return None, f'{bag}: {error}', ''
    stamps = series.t + series.info['time_origin']
    window = ((stamps >= excitation['stamp_start'] - 1e-4)
              & (stamps <= excitation['stamp_end'] + 1e-4))
    if int(window.sum()) < 10:
        return None, 'the experiment window holds no samples of the bag', ''
    # The window on the bag's own time axis, widened to 0.1 ms, selected as forcectl identify
    # --start/--end selects it: the command in the row makes the same fit from the shell.
    start = math.floor(series.t[window][0] * 1e4) / 1e4
    end = math.ceil(series.t[window][-1] * 1e4) / 1e4
    loop = identify_loop(*select_window(series.t, series.command, series.force, start, end),
                         params)
    command = (f'forcectl identify --bag {bag} --cmd-topic /force_controller/state --set '
               f'identify.robot_model=euler --start {start:.4f} --end {end:.4f}')
    return loop.fit, '' if loop.excited else loop.fit.reason, command


def _rows(recording):
    from ..analysis.margins import discrete_margins
    from ..analysis.model import PidGains, Plant

    facts = recording.facts.get('identify', {})
    if 'truth' not in facts:
        return []
    truth = facts['truth']
    document = facts.get('identify') or {}
    params = recording.params
    f_d = float(params['force_setpoint'])
    tol = TOLERANCES['lockstep' if facts.get('lockstep') else 'real time']
    real_time_note = '' if facts.get('lockstep') else _lag_note(facts.get('command_lag'))
    # A refused fit says why; in real time the measured lag often tells the rest.
    why = '; '.join(text for text in (document.get('fit.reason'), real_time_note) if text)
    # The loop the controller identifies: sim_plant's plant with the commands taking effect
    # as late as they did (measured at the plant; 0 in lockstep).
    loop = dict(truth)
    loop['plant.delay'] += 1e-3 * (facts.get('command_lag') or {}).get('mean_ms', 0.0)
    loop_kind = _TRUTH if loop['plant.delay'] == truth['plant.delay'] else _LOOP
    rows = []
    for key, label, unit, scale, tolerance in (
            ('plant.stiffness', 'stiffness K found by ~/identify', 'N/m', 1.0,
             relative_tolerance(truth['plant.stiffness'], tol['stiffness'])),
            ('plant.delay', 'delay T found by ~/identify', 'ms', 1e3, tol['delay_ms']),
            ('plant.robot_time_constant', 'robot time constant tau found by ~/identify', 'ms',
             1e3, relative_tolerance(1e3 * truth['plant.robot_time_constant'], tol['tau']))):
        found = _identified(document, key)
        rows.append(Row('identify', label, unit, None if found is None else scale * found,
                        scale * loop[key], tolerance,
                        reference_kind=loop_kind if key == 'plant.delay' else _TRUTH,
                        others=((("sim_plant's plant.delay", 1e3 * truth[key]),)
                                if key == 'plant.delay' and loop_kind == _LOOP else ()),
                        note=why))
    excitation = document.get('excitation') or {}
    rows.append(Row('identify', 'largest |F - f_d| during the excitation', 'N',
                    excitation.get('max_deviation'), 0.0, 0.1 * f_d, rule='at_most',
                    reference_kind='the bound: 10 % of force_setpoint',
                    note=f'{excitation.get("method", "-")}, {excitation.get("status", "-")}: '
                         f'{excitation.get("reason", "")}'))
    margins = document.get('margins') or {}
    gains = document.get('gains')
    if gains:
        rate = float(params['control.rate'])

        def margin(delay):
            plant = Plant(truth['plant.robot_time_constant'], delay, truth['plant.stiffness'],
                          float(params['filter.time_constant']))
            return discrete_margins(plant, PidGains(**gains), rate,
                                    derivative_on=str(params['pid.derivative_on']),
                                    robot='euler').gain_margin

        # The sampled loop delays by whole samples: between two of them, interpolated.
        samples = loop['plant.delay'] * rate
        below = math.floor(samples + 1e-9)
        exact = margin(below / rate)
        if samples - below > 1e-9:
            exact += (samples - below) * (margin((below + 1) / rate) - exact)
        predicted = (margins.get('discrete') or {}).get('gain_margin')
        rows.append(Row('identify', 'gain margin of the running gains predicted from the '
                        'identified plant (sampled)', '', predicted, exact,
                        relative_tolerance(exact, tol['margin']),
                        reference_kind=("the exact sampled loop on sim_plant's plant"
                                        + ('' if loop_kind == _TRUTH else
                                           ' with the measured command lag (interpolated '
                                           'between whole samples)')),
                        note=real_time_note))
    command = ''
    if not recording.facts.get('bag'):
        fit = None   # no bag (lockstep): no rows for it
    else:
        fit, reason, command = _bag_fit(recording, document)
    for key, attribute, label, unit, scale, tolerance in (
            ('plant.stiffness', 'stiffness', 'K from the MCAP bag offline', 'N/m', 1.0,
             relative_tolerance(truth['plant.stiffness'], tol['stiffness'])),
            ('plant.delay', 'delay', 'T from the MCAP bag offline', 'ms', 1e3, tol['delay_ms'])):
        if not recording.facts.get('bag'):
            break
        value = getattr(fit, attribute) if fit is not None and fit.excited else None
        live = _identified(document, key)
        note = '; '.join(text for text in (reason, real_time_note) if text)
        if command:
            note += ('; ' if note else '') + f'the same fit from the shell: {command}'
        rows.append(Row('identify', label, unit, None if value is None else scale * value,
                        scale * loop[key], tolerance,
                        reference_kind=loop_kind if key == 'plant.delay' else _TRUTH,
                        others=() if live is None else (('~/identify', scale * live),),
                        note=note))
    design = facts.get('design')
    if design is not None and 'v_max' in design:
        from ..design.documents import design_summary

        identified = {key: document[key] for key in IDENTIFIED_KEYS}
        reference = design_summary(params.replace(**identified))
        used = (design.get('plant_from') or {}).get('parameters', {})
        rows.append(Row('identify', 'plant.stiffness force_design designed on', 'N/m',
                        used.get('plant.stiffness'), document['plant.stiffness'], 0.0,
                        reference_kind='the identified stiffness'))
        rows.append(Row('identify', 'v_max designed on the identified plant', 'm/s',
                        float(design['v_max']), float(reference['v_max']),
                        relative_tolerance(float(reference['v_max']), 1e-6),
                        reference_kind='forcectl design on the identified plant, offline'))
    elif document.get('fit.excited'):
        rows.append(Row('identify', 'v_max designed on the identified plant', 'm/s', None,
                        math.nan, 0.0, note=str((design or {}).get('error', 'no design'))))
    return rows


IDENTIFY = Phase('identify', 'identify K, T, tau in contact, design on them, apply the gains',
                 _run, _rows)
