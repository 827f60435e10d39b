"""
Accuracy and speed of identification: the ``identification`` section of ``forcectl bench``.

For each plant of :data:`PLANTS` (the paper's and six others across K 1 000-30 000 N/m,
T 2-20 ms, tau 0.02-0.1 s) the controller is configured with a wrong guess of the plant
(stiffness 30 % low, delay 50 % long, tau 20 % short) and gains tuned on that guess (the
paper's PD scaled to a gain margin of 3.5 on it); the plant simulator holds the true
plant with ``sensor.noise_std`` 0.2 N.  Then, as the node's ``~/identify`` does it offline
(:func:`forcectl_ros.runtime.excitation.run_experiment`):

- a 5 s PRBS experiment, fitted (robot model ``euler``, the simulator's): the errors of
  ``K``, ``T``, ``tau`` against the truth, their reported standard uncertainties, the
  largest ``|F - f_d|`` of the true force, the sampled gain margin of the gains predicted
  from the identified plant against the exact one, the identified loop's own ``w_u``,
  ``K_u`` against the exact sampled loop's;
- the same record through a CSV file and ``forcectl identify --csv --json`` (must give
  the same numbers);
- a 5 s relay experiment: ``w_u``, ``K_u`` of the relay analysis against the exact values.

``dds`` runs ``sim_plant`` and ``force_controller`` as processes in real time over DDS,
records ``wrench``, ``cmd_vel``, ``~/state`` and ``/diagnostics`` into an MCAP bag while it
calls ``~/identify``, and identifies the bag offline (``forcectl identify --bag``).
``timing`` is the fit of a 5 s, 1 kHz record.
"""

import contextlib
import io
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

__all__ = ['PLANTS', 'TOLERANCES', 'plant_case', 'fit_timing', 'dds_case',
           'identification_bench', 'format_identification']

PLANTS = (
    ('paper', 3000.0, 0.008, 0.05),
    ('soft-fast', 1000.0, 0.002, 0.02),
    ('stiff-slow', 30000.0, 0.020, 0.10),
    ('stiff-quick-delay', 10000.0, 0.005, 0.10),
    ('soft-long-delay', 1000.0, 0.020, 0.02),
    ('medium', 5000.0, 0.012, 0.07),
    ('soft-mid', 2000.0, 0.015, 0.03),
)
"""``(name, K [N/m], T [s], tau [s])`` of the benchmarked plants."""

TOLERANCES = {'stiffness_percent': 3.0, 'delay_ms': 0.5, 'robot_time_constant_percent': 10.0,
              'gain_margin_percent': 3.0, 'relay_percent': 5.0, 'relay_gain_percent': 10.0,
              'deviation_percent': 10.0}
"""The accuracy the identification must meet (its pass/fail verdicts).

``relay_percent`` bounds the relay's w_u,
``relay_gain_percent`` its K_u: over 8 noise seeds on the seven plants the 5 s relay's K_u
error had a standard deviation of 2.75 % (mean -0.5 %, largest 7.6 %, 5 of 56 beyond 5 %), so
10 % is about 3.6 standard deviations; its w_u error: standard deviation 0.59 %, largest
1.67 %."""

_GUESS = (0.7, 1.5, 0.8)


def _parameters(stiffness, delay, tau, *, noise=0.2, **values):
    """Return ``(truth Plant, configured params, sim params)`` of one case."""
    from ..analysis.margins import stability_margins
    from ..analysis.model import PidGains, Plant
    from ..base.params import load_parameters

    guess = Plant(_GUESS[2] * tau, _GUESS[1] * delay, _GUESS[0] * stiffness, 0.05)
    pd = PidGains(0.004211, 0.001111)
    gains = pd.scaled(stability_margins(guess, pd).gain_margin / 3.5)
    settings = [f'sensor.noise_std={noise}', 'surface.profile=flat',
                'identify.robot_model=euler', f'pid.kp={gains.kp!r}', f'pid.kd={gains.kd!r}',
                f'plant.stiffness={guess.stiffness!r}', f'plant.delay={guess.delay!r}',
                f'plant.robot_time_constant={guess.robot_time_constant!r}']
    settings += [f'{key}={value}' for key, value in values.items()]
    configured = load_parameters(None, settings)
    sim = configured.replace(**{'plant.stiffness': stiffness, 'plant.delay': delay,
                                'plant.robot_time_constant': tau})
    return Plant(tau, delay, stiffness, 0.05), configured, sim


def _experiment(configured, sim, method):
    from ..runtime.excitation import Excitation, ExcitationSettings, run_experiment

    excitation = Excitation(ExcitationSettings.from_params(configured, method=method))
    return run_experiment(sim, excitation=excitation)


def _errors(fit, truth):
    return {
        'stiffness': fit.stiffness, 'delay': fit.delay,
        'robot_time_constant': fit.robot_time_constant,
        'stiffness_error_percent': 100.0 * (fit.stiffness / truth.stiffness - 1.0),
        'delay_error_ms': 1e3 * (fit.delay - truth.delay),
        'robot_time_constant_error_percent': 100.0 * (fit.robot_time_constant
                                                      / truth.robot_time_constant - 1.0),
        'stiffness_std_percent': 100.0 * fit.stiffness_std / truth.stiffness,
        'delay_std_ms': 1e3 * fit.delay_std,
        'robot_time_constant_std_percent': 100.0 * fit.robot_time_constant_std
        / truth.robot_time_constant,
        'excited': bool(fit.excited), 'reason': fit.reason,
    }


def _within(case):
    t = TOLERANCES
    checks = [abs(case['stiffness_error_percent']) <= t['stiffness_percent'],
              abs(case['delay_error_ms']) <= t['delay_ms'],
              abs(case['robot_time_constant_error_percent']) <= t['robot_time_constant_percent'],
              abs(case['gain_margin_error_percent']) <= t['gain_margin_percent'],
              case['max_deviation_percent'] <= t['deviation_percent'], case['excited']]
    return all(bool(c) for c in checks)


def _csv_round_trip(record, configured_settings):
    """Identify the record through a CSV file and ``forcectl identify --csv --json``."""
    from .cli import main

    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, 'record.csv')
        np.savetxt(path, np.column_stack([record.t, record.command, record.force]),
                   delimiter=',', header='t,cmd_velocity,force', comments='', fmt='%.17g')
        out = io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
            status = main(['identify', '--csv', path, '--json',
                           *sum((['--set', s] for s in configured_settings), [])])
    return status, json.loads(out.getvalue())


def plant_case(name, stiffness, delay, tau, *, relay=True, csv=True):
    """Benchmark one plant (see the module docstring); return its row as a dict."""
    from ..analysis.identification import critical_point, identify_loop, relay_analysis
    from ..analysis.margins import discrete_margins
    from ..analysis.model import gains_from_params

    truth, configured, sim = _parameters(stiffness, delay, tau)
    rate = configured['control.rate']
    gains = gains_from_params(configured)
    result, record = _experiment(configured, sim, 'prbs')
    start = time.perf_counter()
    loop = identify_loop(record.t, record.command, record.force, configured)
    fit_s = time.perf_counter() - start
    f_d = configured['force_setpoint']
    during = (result.t >= record.start) & (result.t <= record.end)
    case = {'name': name, 'true': {'stiffness': stiffness, 'delay': delay,
                                   'robot_time_constant': tau},
            'status': record.status, **_errors(loop.fit, truth),
            'max_deviation_percent': 100.0 * float(np.max(np.abs(
                result.true_force[during] - f_d))) / f_d,
            'amplitude': record.amplitude, 'fit_s': fit_s}
    exact = discrete_margins(truth, gains, rate, robot='euler')
    exact_point = critical_point(truth, rate, robot='euler')
    case['gain_margin_exact'] = exact.gain_margin
    if loop.excited:
        case['gain_margin_predicted'] = loop.discrete.gain_margin
        case['gain_margin_error_percent'] = 100.0 * (loop.discrete.gain_margin
                                                     / exact.gain_margin - 1.0)
        case['model_ultimate_frequency_error_percent'] = 100.0 * (
            loop.critical.ultimate_frequency / exact_point.ultimate_frequency - 1.0)
        case['model_ultimate_gain_error_percent'] = 100.0 * (
            loop.critical.ultimate_gain / exact_point.ultimate_gain - 1.0)
    else:
        case['gain_margin_predicted'] = case['gain_margin_error_percent'] = math.nan
    case['passed'] = _within(case)
    if csv:
        settings = [f'{key}={configured[key]!r}' for key in (
            'pid.kp', 'pid.kd', 'plant.stiffness', 'plant.delay', 'plant.robot_time_constant')]
        status, doc = _csv_round_trip(record, settings + ['identify.robot_model=euler'])
        case['csv'] = {'status': status, 'stiffness': doc['plant.stiffness'],
                       'delay': doc['plant.delay'],
                       'robot_time_constant': doc['plant.robot_time_constant'],
                       'same_as_in_memory': bool(status == 0 and doc['plant.stiffness']
                                                 == loop.fit.stiffness)}
    if relay:
        r_result, r_record = _experiment(configured, sim, 'relay')
        analysis = relay_analysis(r_record.t, r_record.command, r_record.force,
                                  configured['filter.time_constant'])
        during = (r_result.t >= r_record.start) & (r_result.t <= r_record.end)
        case['relay'] = {
            'status': r_record.status, 'valid': analysis.valid, 'cycles': analysis.cycles,
            'ultimate_frequency': analysis.ultimate_frequency,
            'ultimate_gain': analysis.ultimate_gain,
            'exact_ultimate_frequency': exact_point.ultimate_frequency,
            'exact_ultimate_gain': exact_point.ultimate_gain,
            'ultimate_frequency_error_percent': 100.0 * (
                analysis.ultimate_frequency / exact_point.ultimate_frequency - 1.0),
            'ultimate_gain_error_percent': 100.0 * (
                analysis.ultimate_gain / exact_point.ultimate_gain - 1.0),
            'describing_frequency_error_percent': 100.0 * (
                analysis.describing_frequency / exact_point.ultimate_frequency - 1.0),
            'describing_gain_error_percent': 100.0 * (
                analysis.describing_gain / exact_point.ultimate_gain - 1.0),
            'max_deviation_percent': 100.0 * float(np.max(np.abs(
                r_result.true_force[during] - f_d))) / f_d}
        case['relay']['passed'] = bool(
            analysis.valid and r_record.status == 'done'
            and abs(case['relay']['ultimate_frequency_error_percent'])
            <= TOLERANCES['relay_percent']
            and abs(case['relay']['ultimate_gain_error_percent'])
            <= TOLERANCES['relay_gain_percent']
            and case['relay']['max_deviation_percent'] <= TOLERANCES['deviation_percent'])
    return case


def fit_timing(repeat=5):
    """Time :func:`identify` and :func:`identify_loop` on a 5 s, 1 kHz record [s]."""
    from ..analysis.identification import identify, identify_loop

    truth, configured, sim = _parameters(3000.0, 0.008, 0.05)
    _, record = _experiment(configured, sim, 'prbs')
    times, loop_times = [], []
    for _ in range(repeat):
        start = time.perf_counter()
        identify(record.t, record.command, record.force, robot='euler')
        times.append(time.perf_counter() - start)
        start = time.perf_counter()
        identify_loop(record.t, record.command, record.force, configured)
        loop_times.append(time.perf_counter() - start)
    return {'samples': int(record.samples), 'identify_s_median': float(np.median(times)),
            'identify_s_max': float(np.max(times)),
            'identify_loop_s_median': float(np.median(loop_times)),
            'identify_loop_s_max': float(np.max(loop_times)), 'repeat': repeat,
            'limit_s': 1.0, 'passed': bool(np.max(times) < 1.0)}


def dds_case(stiffness=3000.0, delay=0.008, tau=0.05, *, lockstep=True, env=None,
             timeout=60.0):
    """
    Identify over DDS: sim_plant + force_controller processes, a bag recorded meanwhile.

    ``lockstep``: the plant steps once per command (every sample answered before the next,
    as on a robot whose loop keeps time); in real time a command that arrives after the
    plant's next step is applied one step late, which the record cannot show.

    Returns the node's reply (``~/identify``) and the offline identification of the bag
    (``forcectl identify --bag``, restricted to the experiment's window), with their errors.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import SetBool, Trigger

    from ..base.errors import ForceCtlError
    from ..base.params import default_params_path
    from .bags import read_series
    from .identify import identify_record
    from .processes import NodeProcess, stop_all

    if env is None:
        env = dict(os.environ)
        env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        env.setdefault('ROS_DOMAIN_ID', str(151 + os.getpid() % 80))
    truth, configured, sim = _parameters(stiffness, delay, tau)
    namespace = f'/bench_{os.getpid()}_ident'
    paper = default_params_path()
    venv = os.path.dirname(sys.executable)
    plant_args = ['-p', f'plant.stiffness:={stiffness}', '-p', f'plant.delay:={delay}',
                  '-p', f'plant.robot_time_constant:={tau}', '-p', 'sensor.noise_std:=0.2',
                  '-p', 'surface.profile:=flat', '-p',
                  f'plant.initial_penetration:={50.0 / stiffness}',
                  '-p', f'lockstep:={"true" if lockstep else "false"}']
    controller_args = ['-p', 'autostart:=true', '-p', 'identify.robot_model:=euler']
    if lockstep:   # no watchdog command into a plant that steps on every command
        from ..nodes.sim_plant import lockstep_wrench_timeout

        timeout = lockstep_wrench_timeout(configured['safety.wrench_timeout'])
        controller_args += ['-p', f'safety.wrench_timeout:={timeout!r}']
    for key in ('pid.kp', 'pid.kd', 'plant.stiffness', 'plant.delay',
                'plant.robot_time_constant'):
        controller_args += ['-p', f'{key}:={configured[key]!r}']
    procs = []
    folder = tempfile.mkdtemp(prefix='forcectl_identify_bag_')
    bag = os.path.join(folder, 'bag')
    context = Context()
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    rclpy.init(args=[], context=context)
    node = rclpy.create_node('bench_identify', namespace=namespace, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    recorder = None
    topics = [f'{namespace}/wrench', f'{namespace}/cmd_vel',
              f'{namespace}/force_controller/state', '/diagnostics']
    try:
        for executable, args in (('sim_plant', plant_args), ('force_controller',
                                                             controller_args)):
            proc = NodeProcess(executable, [os.path.join(venv, executable), '--ros-args',
                                            '--params-file', paper, '-r', f'__ns:={namespace}',
                                            *args], os.path.join(folder, f'{executable}.log'))
            proc.start(env)
            procs.append(proc)
        client = node.create_client(Trigger, f'{namespace}/force_controller/identify')
        enable = node.create_client(SetBool, f'{namespace}/force_controller/enable')
        deadline = time.monotonic() + 30.0
        while not (client.service_is_ready() and enable.service_is_ready()):
            if time.monotonic() > deadline:
                raise RuntimeError('force_controller did not start')
            executor.spin_once(timeout_sec=0.05)
        # the bag is written by `forcectl record` in a process of its own (a lockstep loop
        # outruns a recorder that shares a process and its interpreter lock); in real time
        # on rclpy's EventsExecutor (FORCECTL_EXECUTOR=events), which takes half the core
        # the SingleThreadedExecutor does: on two cores that one starved the loop, whose
        # late commands then failed the fit ("model mismatch")
        recorder = NodeProcess('record', [os.path.join(venv, 'forcectl'), 'record', '--out',
                                          bag, '--wait', '20',
                                          *sum((['--topic', t] for t in topics), [])],
                               os.path.join(folder, 'record.log'))
        recorder.start(env if lockstep else dict(env, FORCECTL_EXECUTOR='events'))
        deadline = time.monotonic() + 30.0
        while not any('recording' in line for line in recorder.tail(20)):
            if time.monotonic() > deadline or not recorder.alive():
                raise RuntimeError('forcectl record did not start: '
                                   + ' | '.join(recorder.tail(3)))
            executor.spin_once(timeout_sec=0.05)
        reply = None
        deadline = time.monotonic() + timeout
        while reply is None:
            future = client.call_async(Trigger.Request())
            while not future.done() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.01)
            if not future.done():
                raise RuntimeError('~/identify did not answer')
            answer = future.result()
            refused = json.loads(answer.message).get('refused') or ''
            if ('not in contact' in refused or 'not settled' in refused) and \
                    time.monotonic() < deadline:
                pause = time.monotonic() + 0.5     # the loop is still touching down
                while time.monotonic() < pause:
                    executor.spin_once(timeout_sec=0.01)
                continue
            reply = answer
        tail = time.monotonic() + 0.5
        while time.monotonic() < tail:
            executor.spin_once(timeout_sec=0.01)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        stop_all(([recorder] if recorder is not None else []) + procs)
    counts = {}
    for line in recorder.tail(20):
        parts = line.split()
        if len(parts) == 3 and parts[2] == 'messages' and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    document = json.loads(reply.message)
    # the controller's ~/state carries its sample's stamp: the exact pairing; cmd_vel's is
    # by receive order (its outliers are reported: many in lockstep, which outruns real time)
    try:
        series = read_series(bag, axis=configured['axis.normal'],
                             force_sign=configured['force_sign'], cmd_topic='state')
        by_order = read_series(bag, axis=configured['axis.normal'],
                               force_sign=configured['force_sign'], cmd_topic='cmd_vel')
    except ForceCtlError as error:   # the bench's own bag: its failure, not the caller's input
        raise RuntimeError(f'the recorded bag cannot be read: {error}') from None
    excitation = document.get('excitation') or {}
    cases = {'node': {'success': bool(reply.success), 'document': document}}
    if excitation.get('samples') and excitation.get('stamp_end') is not None:
        # the experiment's window in the bag, by the wrench header stamps
        stamps = series.t + series.info['time_origin']
        window = ((stamps >= excitation['stamp_start'] - 1e-4)
                  & (stamps <= excitation['stamp_end'] + 1e-4))
        _, offline = identify_record(series.t[window], series.command[window],
                                     series.force[window], configured)
        cases['bag'] = {'document': offline, 'samples': int(np.count_nonzero(window))}
    out = {'bag_path': bag, 'lockstep': bool(lockstep), 'messages': counts,
           'command_topic': series.command_topic, 'pairing': series.info['pairing'],
           'cmd_vel_pairing_outliers': by_order.info.get('pairing_outliers')}
    for key, case in cases.items():
        doc = case['document']
        row = {'success': doc.get('fit.excited', False)}
        if doc.get('plant.stiffness') is not None:
            row.update({
                'stiffness': doc['plant.stiffness'], 'delay': doc['plant.delay'],
                'robot_time_constant': doc['plant.robot_time_constant'],
                'stiffness_error_percent': 100.0 * (doc['plant.stiffness'] / stiffness - 1.0),
                'delay_error_ms': 1e3 * (doc['plant.delay'] - delay),
                'robot_time_constant_error_percent': 100.0 * (
                    doc['plant.robot_time_constant'] / tau - 1.0)})
        else:
            row['reason'] = doc.get('fit.reason')
        out[key] = row
    out['max_deviation'] = excitation.get('max_deviation')
    return out


def identification_bench(quick=False, dds=True, progress=None, env=None):
    """Run every case; return the ``identification`` section (a dict)."""
    say = progress or (lambda text: None)
    plants = PLANTS[:1] if quick else PLANTS
    cases = []
    for name, stiffness, delay, tau in plants:
        case = plant_case(name, stiffness, delay, tau, relay=not quick or name == 'paper',
                          csv=True)
        cases.append(case)
        say(f'identification {name}: K {case["stiffness_error_percent"]:+.2f} %, T '
            f'{case["delay_error_ms"]:+.3f} ms, tau '
            f'{case["robot_time_constant_error_percent"]:+.2f} %, GM '
            f'{case["gain_margin_error_percent"]:+.2f} %'
            + (f', relay w_u {case["relay"]["ultimate_frequency_error_percent"]:+.2f} %, K_u '
               f'{case["relay"]["ultimate_gain_error_percent"]:+.2f} %'
               if 'relay' in case else ''))
    section = {'tolerances': TOLERANCES, 'noise_std': 0.2, 'guess': {
        'stiffness': _GUESS[0], 'delay': _GUESS[1], 'robot_time_constant': _GUESS[2]},
        'cases': cases, 'timing': fit_timing(1 if quick else 5)}
    if dds:
        for key, lockstep in (('dds', True), ('dds_real_time', False)):
            try:
                section[key] = dds_case(lockstep=lockstep, env=env)
            except RuntimeError as error:
                section[key] = {'error': str(error)}
    section['passed'] = bool(all(c['passed'] and c.get('relay', {'passed': True})['passed']
                                 for c in cases) and section['timing']['passed'])
    return section


def _f(value, digits=2, sign=True):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:+.{digits}f}' if sign else f'{value:.{digits}f}'


def format_identification(section):
    """Return the section as text lines (the ``forcectl bench`` table)."""
    lines = ['', 'identification (sensor noise 0.2 N, 5 s, guess K x0.7, T x1.5, tau x0.8; '
             'errors against the truth)',
             'plant               K [N/m] T [ms] tau [s] | dK [%]  dT [ms] dtau [%] dGM [%] '
             'dev [%] | relay dw_u [%] dK_u [%] | ok']
    for case in section['cases']:
        true = case['true']
        relay = case.get('relay')
        lines.append(
            f'{case["name"]:<18} {true["stiffness"]:>8.0f} {1e3 * true["delay"]:>6.1f} '
            f'{true["robot_time_constant"]:>7.3f} | {_f(case["stiffness_error_percent"]):>6} '
            f'{_f(case["delay_error_ms"], 3):>8} '
            f'{_f(case["robot_time_constant_error_percent"]):>8} '
            f'{_f(case["gain_margin_error_percent"]):>7} '
            f'{_f(case["max_deviation_percent"], 1, False):>7} | '
            + (f'{_f(relay["ultimate_frequency_error_percent"]):>14} '
               f'{_f(relay["ultimate_gain_error_percent"]):>8}' if relay else f'{"-":>14} '
               f'{"-":>8}')
            + f' | {"yes" if case["passed"] and (relay or {"passed": True})["passed"] else "NO"}')
    timing = section['timing']
    lines.append(f'fit of a {timing["samples"]}-sample record: identify '
                 f'{timing["identify_s_median"]:.3f} s (max {timing["identify_s_max"]:.3f} s, '
                 f'limit 1 s), with margins and critical point '
                 f'{timing["identify_loop_s_median"]:.3f} s')
    for name, mode in (('dds', 'lockstep'), ('dds_real_time', 'real time')):
        dds = section.get(name)
        if not dds:
            continue
        if 'error' in dds:
            lines.append(f'DDS run ({mode}): {dds["error"]}')
            continue
        for key, label in (('node', f'~/identify over DDS ({mode})'),
                           ('bag', f'its MCAP bag offline ({mode})')):
            row = dds.get(key, {})
            if 'stiffness_error_percent' in row:
                lines.append(f'{label:<36} dK {_f(row["stiffness_error_percent"])} %, dT '
                             f'{_f(row["delay_error_ms"], 3)} ms, dtau '
                             f'{_f(row["robot_time_constant_error_percent"])} %'
                             + ('' if row['success'] else ' (not excited)'))
            else:
                lines.append(f'{label:<36} {row.get("reason", "no result")}')
    return lines
