"""
The ``forcectl`` command line: analyze, design, tune, simulate, report, demo, and the plugins.

The plugins (:data:`_PLUGINS`: ``sim``, ``faults``, ``bench``, ``identify``, ``record``)
are modules with ``add_arguments(parser)`` and ``run(args) -> exit status``, imported only
when their command is asked for; a new sub-command is one more entry there.

Every sub-command that computes reads the one parameter schema
(:mod:`forcectl_ros.base.params`): ``--params FILE`` (default ``config/paper.yaml``)
and then the repeated ``--set KEY=VALUE`` on top of it.  ``--json`` prints one
JSON document on stdout and nothing else; without it a compact table is printed.

Exit status: 0 success; 1 no solution (infeasible design), a failed check or demo
step, or an internal error (one line; ``--debug`` shows the traceback); 2 bad input
(one line ``forcectl: error: <key>: <rule>`` on stderr); 130 interrupted.
"""

import argparse
import importlib
import os
import sys
import textwrap

from .. import __version__
from ..base.errors import ForceCtlError, InfeasibleDesignError, ParameterError
from ..base.params import load_parameters
from ..base.textfmt import format_value
from ..design.documents import (
    TABLE1,
    analysis_summary,
    design_summary,
    simulation_summary,
    tuning_summary,
)
from ..design.tuning import MAX_SETTLING_TIME, MIN_SETTLING_TIME
from .arguments import finite_number

__all__ = [
    'EXIT_OK',
    'EXIT_FAILURE',
    'EXIT_USAGE',
    'main',
    'build_parser',
    'format_table',
    'write_csv',
]

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2

_PLUGINS = {
    'sim': ('forcectl_ros.tools.sim_up',
            'the three nodes running in simulation until Ctrl-C, for you to talk to'),
    'faults': ('forcectl_ros.tools.faults',
               'fault-injection scenarios against the supervised controller'),
    'bench': ('forcectl_ros.tools.bench',
              '1 kHz latency vs a bare relay, loop fidelity, core speed'),
    'identify': ('forcectl_ros.tools.identify',
                 "the loop's stiffness, delay and robot lag from a rosbag2 bag or a CSV"),
    'record': ('forcectl_ros.tools.record',
               "record the controller's topics as a rosbag2 bag (MCAP)"),
}

_EPILOG = """\
exit status: 0 success; 1 no solution (infeasible design: no gains meet
design.min_gain_margin / design.min_phase_margin_deg), a failed check or demo
step, or an internal error; 2 bad input (unknown key, bad value, missing file,
bad flag), reported as one line "forcectl: error: <key>: <rule>" on stderr;
130 interrupted.
"""


def _wrap(text):
    return textwrap.fill(' '.join(text.split()), 79)


class _UsageError(Exception):
    """A command-line usage error found by argparse (reported as one line, exit 2)."""


class _Parser(argparse.ArgumentParser):
    """Argument parser whose errors are one line and exit status 2 (raised, not printed)."""

    def error(self, message):
        raise _UsageError(' '.join(message.split()))


# --------------------------------------------------------------------------------------------
# Parameters and output helpers
# --------------------------------------------------------------------------------------------

def _json_text(document):
    from ..base.jsonio import to_json

    return to_json(document, indent=2)


def _fmt(value):
    return format_value(value, true='true', false='false')


def format_table(rows, title=None):
    """
    Format ``(name, value, unit)`` rows as a compact aligned text table.

    Parameters
    ----------
    rows : iterable of tuple
        ``(name, value, unit)``; floats are shown with 4 significant digits, ``inf`` as
        ``inf``; a row ``(name, None, '')`` is a section heading.
    title : str, optional
        First line.

    Returns
    -------
    str
        The table, lines separated by newlines.
    """
    rows = list(rows)
    width = max([len(row[0]) for row in rows if row[1] is not None or row[2]] + [8])
    lines = [title] if title else []
    for name, value, unit in rows:
        if value is None and not unit:
            lines.append(name)
            continue
        text = _fmt(value)
        lines.append(f'  {name:<{width}}  {text:>11} {unit}'.rstrip())
    return '\n'.join(lines)


def _emit(args, document, rows, title):
    if args.json:
        sys.stdout.write(_json_text(document) + '\n')
    else:
        sys.stdout.write(format_table(rows, title) + '\n')


def _positive(option, value):
    if not value > 0:
        raise ParameterError(option, f'must be > 0 (got {value!r})')
    return value


def _margin_rows(doc):
    return [
        ('gain margin', doc['gain_margin'], ''),
        ('gain margin', doc['gain_margin_db'], 'dB'),
        ('phase crossover', doc['phase_crossover_frequency'], 'rad/s'),
        ('phase margin', doc['phase_margin_deg'], 'deg'),
        ('gain crossover', doc['gain_crossover_frequency'], 'rad/s'),
        ('stiffness max', doc['stiffness_max'], 'N/m'),
    ]


def _analysis_rows(doc):
    gains = doc['gains']
    rows = [] if doc['stable'] else [('UNSTABLE closed loop (Nyquist, exact delay)', None, '')]
    rows += [
        ('gains', None, ''),
        ('kp', gains['kp'], '(m/s)/N'),
        ('kd', gains['kd'], 'm/N'),
        ('ki', gains['ki'], '(m/s^2)/N'),
        ('stability (continuous, exact delay)', None, ''),
        *_margin_rows(doc),
        ('kp-only gain margin', doc['kp_only_gain_margin'], ''),
        (f"discrete at {_fmt(doc['discrete']['rate'])} Hz", None, ''),
        ('gain margin', doc['discrete']['gain_margin'], ''),
        ('phase margin', doc['discrete']['phase_margin_deg'], 'deg'),
        (f"step to {_fmt(doc['step']['setpoint'])} N (measured force)", None, ''),
        ('overshoot', doc['step']['overshoot_percent'], '%'),
        ('settling time (2 %)', doc['step']['settling_time'], 's'),
        (f"ramp surface M = {_fmt(doc['ramp']['rate'])} m/s", None, ''),
        ('steady-state error e = f_d - f', doc['ramp']['steady_state_error'], 'N'),
        ('peak |e|', doc['ramp']['peak_error'], 'N'),
        (f"v_max (e_max {_fmt(doc['ramp']['max_force_error'])} N)", doc['ramp']['v_max'], 'm/s'),
        (f"sine surface omega = {_fmt(doc['sine']['omega'])} rad/s", None, ''),
        ('force error amplitude', doc['sine']['force_error_amplitude'], 'N'),
        ('  Eq. (6) approximation', doc['sine']['force_error_amplitude_paper'], 'N'),
        ('omega_max', doc['sine']['omega_max'], 'rad/s'),
        ('v_max', doc['sine']['v_max'], 'm/s'),
        ('root locus (Pade 2)', None, ''),
        ('gain for damping 0.7', doc['root_locus']['damping_gain'], 'x gains'),
        ('critical gain', doc['root_locus']['critical_gain'], 'x gains'),
    ]
    return rows


def _design_rows(doc):
    gains, sampled = doc['gains'], doc['discrete']
    minimum_gm, minimum_pm = _fmt(doc['min_gain_margin']), _fmt(doc['min_phase_margin_deg'])

    def verdict(ok):
        return 'yes' if ok else 'NO'

    rows = [
        (f"{doc['structure']} gains", None, ''),
        ('kp', gains['kp'], '(m/s)/N'),
        ('kd', gains['kd'], 'm/N'),
        ('ki', gains['ki'], '(m/s^2)/N'),
        (f"sampled loop at {_fmt(sampled['rate'])} Hz (control.rate): the constraints",
         None, ''),
        ('gain margin', sampled['gain_margin'], f'(min {minimum_gm})'),
        ('phase margin', sampled['phase_margin_deg'], f'deg (min {minimum_pm})'),
        ('gain margin', sampled['gain_margin_db'], 'dB'),
        ('phase crossover', sampled['phase_crossover_frequency'], 'rad/s'),
        ('gain crossover', sampled['gain_crossover_frequency'], 'rad/s'),
        ('meets the constraints', verdict(doc['discrete_meets_constraints']), ''),
        ("continuous loop, exact delay (the paper's model): reported", None, ''),
        ('gain margin', doc['gain_margin'], f'(min {minimum_gm})'),
        ('phase margin', doc['phase_margin_deg'], f'deg (min {minimum_pm})'),
        *[row for row in _margin_rows(doc)
          if row[0] not in ('gain margin', 'phase margin') or row[2] == 'dB'],
        ('meets the constraints', verdict(doc.get('continuous_meets_constraints')), ''),
        ('task', None, ''),
        ('surface profile', doc.get('profile', '-'), ''),
        ('objective', doc.get('objective', '-'), ''),
        ('v_max', doc['v_max'], 'm/s'),
        ('binding constraint', doc['binding_constraint'], '(sampled loop)'),
        ('simulated check', None, ''),
    ]
    check = doc['check']
    # Only the metrics of the check's scenario: a sine has no steady state, a ramp no
    # amplitude; the error's sign is the convention e = f_d - f.
    skip = {'error_amplitude'} if check.get('scenario') != 'sine' else {'steady_state_error'}
    units = {'tangential_velocity': 'm/s', 'simulated_error': 'N', 'predicted_error': 'N',
             'peak_error': 'N |e|', 'error_amplitude': 'N', 'steady_state_error': 'N, e = f_d - f',
             'max_force_error': 'N'}
    for key, value in check.items():
        if key not in skip and isinstance(value, (int, float, str, bool)):
            rows.append((key.replace('_', ' '), value, units.get(key, '')))
    return rows


def _tuning_rows(doc):
    gains = doc['gains']
    return [
        (f"{doc['structure']} gains", None, ''),
        ('kp', gains['kp'], '(m/s)/N'),
        ('kd', gains['kd'], 'm/N'),
        ('ki', gains['ki'], '(m/s^2)/N'),
        ('step of the measured force', None, ''),
        ('overshoot', doc['step']['overshoot_percent'], '%'),
        ('  target', doc['target']['overshoot_percent'], '%'),
        ('settling time (2 %)', doc['step']['settling_time'], 's'),
        ('  target', doc['target']['settling_time'], 's'),
        ('targets met', 'yes' if doc.get('converged') else 'NO (nearest gains found)', ''),
        ('  overshoot off by', doc['deviation']['overshoot_percent'],
         f"points (tolerance {_fmt(doc['tolerance']['overshoot_percent'])})"),
        ('  settling time off by', doc['deviation']['settling_time'],
         f"s (tolerance {_fmt(doc['tolerance']['settling_time'])})"),
        ('stability', None, ''),
        ('gain margin', doc['gain_margin'], ''),
        ('gain margin', doc['gain_margin_db'], 'dB'),
        ('phase margin', doc['phase_margin_deg'], 'deg'),
    ]


CSV_COLUMNS = ['t', 'setpoint', 'true_force', 'measured_force', 'filtered_force', 'command',
               'x', 'y', 'surface_x', 'tangential_command', 'state', 'fault',
               'true_stiffness', 'stiffness_estimate', 'gain_scale']
"""Columns of ``forcectl simulate --csv``, in order: attributes of the
:class:`~forcectl_ros.runtime.simulation.SimulationResult` (one value per sample; a
result without one of them leaves its column out).  A feature that records more per
sample appends its attribute name here."""


def write_csv(path, result):
    """
    Write the per-sample arrays of a simulation result as CSV with a header row.

    Parameters
    ----------
    path : str
        Output file.
    result : SimulationResult
        The attributes named in :data:`CSV_COLUMNS` that it has, in that order.
        Numbers are written at full precision (``%.17g``), texts (``state``,
        ``fault``: ``''`` = none) as they are.

    Returns
    -------
    list of str
        The columns written.
    """
    import csv

    import numpy as np

    columns, data = [], []
    for name in CSV_COLUMNS:
        values = getattr(result, name, None)
        if values is None:
            continue
        columns.append(name)
        if isinstance(values, np.ndarray) and values.dtype.kind in 'fiub':
            data.append(['%.17g' % value for value in values.astype(float).tolist()])
        else:
            data.append([str(value) for value in values])
    with open(path, 'w', newline='', encoding='utf-8') as stream:
        writer = csv.writer(stream, lineterminator='\n')
        writer.writerow(columns)
        writer.writerows(zip(*data))
    return columns


def _check_output_path(option, path):
    """Refuse an output path whose folder does not exist (before any work is done)."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ParameterError(option, f'folder {folder} does not exist (got {path!r})')
    if os.path.isdir(path):
        raise ParameterError(option, f'is a folder, not a file (got {path!r})')


def _check_plot_path(option, path):
    """Refuse a plot path whose extension matplotlib cannot write (one line naming ``option``)."""
    _check_output_path(option, path)
    from matplotlib.backend_bases import FigureCanvasBase

    formats = sorted(FigureCanvasBase.get_supported_filetypes())
    extension = os.path.splitext(path)[1].lstrip('.').lower()
    if extension not in formats:
        raise ParameterError(option, f'must end in an image format, one of '
                             f'{", ".join("." + name for name in formats)} (got {path!r})')


_SIM_UNITS = {'duration': 's', 'step_size': 's', 'overshoot_percent': '%', 'settling_time': 's',
              'steady_state_error': 'N', 'peak_error': 'N', 'error_amplitude': 'N',
              'max_abs_force_error': 'N'}
_SIM_LABELS = {'overshoot_percent': 'overshoot (filtered force)',
               'settling_time': 'settling time (2 %)',
               'steady_state_error': 'steady-state error e',
               'peak_error': 'peak |e|', 'error_amplitude': 'error amplitude',
               'max_abs_force_error': 'max |e|'}


def _simulation_rows(doc):
    from ..runtime.simulation import SCENARIO_METRICS

    metrics = {name for names in SCENARIO_METRICS.values() for name in names}
    gains = doc['gains']
    rows = [
        ('scenario', doc['scenario'], ''),
        ('supervised', doc.get('supervised', False), ''),
        ('duration', doc['duration'], 's'),
        ('samples', doc['samples'], ''),
        ('kp', gains['kp'], '(m/s)/N'),
        ('kd', gains['kd'], 'm/N'),
        ('ki', gains['ki'], '(m/s^2)/N'),
        ('force error e = f_d - f (true force)', None, ''),
    ]
    for name, value in doc.items():
        if name in metrics:
            if name == 'peak_error' and doc['scenario'] == 'step':
                rows.append(('overshoot of f over f_d', value, 'N'))
            else:
                rows.append((_SIM_LABELS.get(name, name), value, _SIM_UNITS.get(name, '')))
    osc = doc['oscillation']
    if osc['sustained'] or osc['ringing']:
        kind = ('growing' if osc['growing'] else 'sustained' if osc['sustained'] else
                'ringing (decays)')
        oscillation = [('oscillation', kind, ''), ('  amplitude', osc['amplitude'], 'N'),
                       ('  frequency', osc['frequency'], 'Hz'),
                       ('  envelope end/start', osc['envelope_ratio'],
                        f"over the last {_fmt(osc['window'])} s")]
    else:
        oscillation = [('oscillation', 'none', '')]
    rows += [('what the run did', None, ''), ('stable', doc['stable'], ''), *oscillation,
             ('diverged', doc['diverged'], ''), ('lost contact', doc['lost_contact'], '')]
    if doc['lost_contact']:
        rows.append(('  first at', doc['lost_contact_time'], 's'))
    rows.append(('final state', doc['state'], ''))
    if doc.get('supervised') or doc['faults']:
        rows.append(('faults', len(doc['faults']) or 'none', ''))
        rows += [(f"  {event['fault']} at {_fmt(event['time'])} s", event['reason'], '')
                 for event in doc['faults']]
    adaptation = doc.get('adaptation')
    if adaptation:
        rows += [(f"stiffness adaptation ({adaptation['mode']})", None, ''),
                 ('  stiffness estimate', doc['stiffness_estimate'], 'N/m'),
                 ('  trusted', adaptation['trusted'], ''),
                 ('  gain scale', doc['gain_scale'], ''),
                 ('  live gain margin', adaptation['gain_margin_live'], ''),
                 ('  live phase margin', adaptation['phase_margin_live'], 'deg'),
                 ('  speed factor', adaptation['speed_factor'], ''),
                 ('  warnings', len(adaptation['events']) or 'none', '')]
        rows += [(f"  {event['kind']} at {_fmt(event['time'])} s", event['message'], '')
                 for event in adaptation['events'][:20]]
    return rows


# --------------------------------------------------------------------------------------------
# Sub-commands
# --------------------------------------------------------------------------------------------

def _cmd_analyze(args):
    params = load_parameters(args.params, args.set)
    doc = analysis_summary(params)
    _emit(args, doc, _analysis_rows(doc), f'forcectl analyze ({args.params or "paper.yaml"})')
    return EXIT_OK


def _cmd_design(args):
    params = load_parameters(args.params, args.set)
    doc = design_summary(params)  # InfeasibleDesignError (constraints not met): exit 1
    _emit(args, doc, _design_rows(doc), 'forcectl design')
    check = doc['check']
    if not check['passed']:  # the simulation contradicts the design: say so, exit 1
        _error(f"design check failed: the simulated {check['metric'].replace('_', ' ')} "
               f"{_fmt(check['simulated_error'])} N at {_fmt(check['tangential_velocity'])} m/s "
               f"exceeds e_max {_fmt(check['max_force_error'])} N by more than "
               f"{_fmt(100.0 * check['tolerance'])} %" if check['stable'] else
               'design check failed: the simulated loop did not settle or lost contact')
        return EXIT_FAILURE
    return EXIT_OK


def _cmd_tune(args):
    params = load_parameters(args.params, args.set)
    structure = args.structure or params['design.structure']
    if structure not in TABLE1 and structure != 'PI':
        raise ParameterError('--structure', f'must be one of P, PI, PD, PID (got {structure!r})')
    reference = TABLE1.get(structure, TABLE1['PID'])
    settling = _positive('--settling-time', args.settling_time
                         if args.settling_time is not None else reference['settling_time'])
    if not MIN_SETTLING_TIME <= settling <= MAX_SETTLING_TIME:
        raise ParameterError('--settling-time', f'must be >= {MIN_SETTLING_TIME:g} and <= '
                                                f'{MAX_SETTLING_TIME:g} s (got {settling!r})')
    overshoot = args.overshoot if args.overshoot is not None else reference['overshoot']
    if not 0.0 <= overshoot < 100.0:
        raise ParameterError('--overshoot', f'must be >= 0 and < 100 (got {overshoot!r})')
    doc = tuning_summary(params, structure, settling, overshoot)
    _emit(args, doc, _tuning_rows(doc), 'forcectl tune')
    if not doc['converged']:  # the nearest gains are printed; the targets are not met
        _error(doc['reason'])
        return EXIT_FAILURE
    return EXIT_OK


def _cmd_simulate(args):
    """
    ``forcectl simulate``: exit 0 when the run did its task, 1 when it did not.

    It did not when :func:`~forcectl_ros.runtime.simulation.problems` finds anything:
    a sustained or growing oscillation at the end, divergence, a loss of contact after
    the onset, a supervisor fault, a supervised run that never reached contact.  The
    table or JSON document is printed either way, then the problems as one line on stderr.
    """
    from ..runtime.simulation import simulate

    params = load_parameters(args.params, args.set)
    if args.duration is not None:
        _positive('--duration', args.duration)
    if args.csv:
        _check_output_path('--csv', args.csv)
    if args.plot:
        _check_plot_path('--plot', args.plot)
    result = simulate(params, scenario=args.scenario, duration=args.duration,
                      supervised=args.supervised)
    outputs = {}
    if args.csv:
        columns = write_csv(args.csv, result)
        outputs['csv'] = {'path': os.path.abspath(args.csv), 'rows': int(len(result.t)),
                          'columns': columns}
    if args.plot:
        from .plots import save_figure, simulation_figure

        save_figure(simulation_figure(result, title=f'{args.scenario} scenario'), args.plot)
        outputs['plot'] = {'path': os.path.abspath(args.plot)}
    doc = simulation_summary(params, result)
    doc['scenario'] = args.scenario
    doc['supervised'] = bool(args.supervised)
    doc['outputs'] = outputs
    _emit(args, doc, _simulation_rows(doc), f'forcectl simulate --scenario {args.scenario}')
    if not args.json:
        if 'csv' in outputs:
            sys.stdout.write(f"CSV written to {outputs['csv']['path']} "
                             f"({outputs['csv']['rows']} rows: "
                             f"{','.join(outputs['csv']['columns'])})\n")
        if 'plot' in outputs:
            sys.stdout.write(f"plot written to {outputs['plot']['path']}\n")
    if doc['problems']:
        sys.stdout.flush()
        _error('simulate: ' + '; '.join(doc['problems']))
        return EXIT_FAILURE
    return EXIT_OK


def _cmd_report(args):
    from .report import build_report

    params = load_parameters(args.params, args.set)
    index = build_report(params, args.out, params_file=args.params, tuning=not args.no_tuning)
    if args.json:
        sys.stdout.write(_json_text({'index': index, 'out': os.path.abspath(args.out)}) + '\n')
    else:
        sys.stdout.write(f'report written to {index}\n')
    return EXIT_OK


def _cmd_demo(args):
    import faulthandler

    from .demo import run_demo

    # The demo hosts rclpy in this process next to node processes it may lose: should the
    # extension crash, the Python stacks of every thread go to stderr (when stderr is a
    # file: not when a caller captures it in memory).
    try:
        faulthandler.enable()
    except (OSError, ValueError):
        pass
    return run_demo(args)


# --------------------------------------------------------------------------------------------
# Parser
# --------------------------------------------------------------------------------------------

def _common(parser, json_flag=True):
    parser.add_argument('--params', metavar='FILE', default=None,
                        help='ROS 2 parameters file (default: config/paper.yaml)')
    parser.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                        help='override one parameter (repeatable; wins over --params)')
    if json_flag:
        parser.add_argument('--json', action='store_true',
                            help='print one JSON document on stdout')
    _debug(parser)


def _debug(parser):
    parser.add_argument('--debug', action='store_true', default=argparse.SUPPRESS,
                        help='show a traceback on internal errors')


def _command_of(argv):
    for item in argv:
        if not item.startswith('-'):
            return item
    return None


def build_parser(argv=()):
    """
    Build the ``forcectl`` argument parser.

    Parameters
    ----------
    argv : sequence of str
        The arguments about to be parsed: the ``faults`` and ``bench`` modules are
        imported (and their options added) only when that command is asked for.

    Returns
    -------
    argparse.ArgumentParser
        The parser; each sub-command sets ``func``.
    """
    parser = _Parser(prog='forcectl', epilog=_EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter,
                     description=_wrap('Analysis, design and simulation of direct force '
                                       'control (force in, velocity out) on uneven '
                                       'surfaces.'))
    parser.add_argument('--version', action='version', version=f'forcectl {__version__}')
    parser.add_argument('--debug', action='store_true', default=False,
                        help='show a traceback on internal errors')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND', parser_class=_Parser)
    sub.required = True

    p = sub.add_parser('analyze', help='margins, step, ramp and sine errors, task speed',
                       description=_wrap('Analyse the configured loop (exact delay).'),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.set_defaults(func=_cmd_analyze)

    p = sub.add_parser('design', help='gains that maximise v_max under the margin constraints',
                       description=_wrap('Design gains of design.structure that maximise '
                                         'v_max for the configured surface and '
                                         'task.max_force_error, subject to '
                                         'design.min_gain_margin and '
                                         'design.min_phase_margin_deg. An infeasible '
                                         'request exits with status 1.'),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.set_defaults(func=_cmd_design)

    p = sub.add_parser('tune', help='gains from settling-time and overshoot specs',
                       description=_wrap('Tune gains so the measured force of a set-point '
                                         'step meets a settling time (2 % band) and an '
                                         'overshoot.'),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument('--structure', choices=('P', 'PI', 'PD', 'PID'), default=None,
                   help='controller structure (default: design.structure)')
    p.add_argument('--settling-time', type=finite_number, default=None, metavar='S',
                   help='target 2 %% settling time [s] (default: Table 1 of the structure)')
    p.add_argument('--overshoot', type=finite_number, default=None, metavar='PERCENT',
                   help='target overshoot [%%] (default: Table 1 of the structure)')
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser('simulate', help='discrete closed-loop simulation (1 ms Euler)',
                       description=_wrap('Simulate a scenario of the nonlinear discrete loop.'),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument('--scenario', choices=('step', 'ramp', 'sine', 'surface'), default='step',
                   help='step of force_setpoint, ramp or sine surface, or the configured '
                        'surface.profile (default: step)')
    p.add_argument('--duration', type=finite_number, default=None, metavar='S',
                   help="simulated time [s] (default: the scenario's own)")
    p.add_argument('--supervised', action='store_true',
                   help='run the safety supervisor around the law (as the ROS node does)')
    p.add_argument('--csv', metavar='FILE', default=None, help='write the arrays as CSV')
    p.add_argument('--plot', metavar='FILE.png', default=None, help='save force vs time')
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser('report', help='figures and index.html with the numbers',
                       description=_wrap("Write the paper's figures and an index.html."),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _common(p)
    p.add_argument('--out', metavar='DIR', default='build/report',
                   help='output directory (default: build/report)')
    p.add_argument('--no-tuning', action='store_true',
                   help='skip tuning P, PD and PID to the Table 1 specs (saves seconds)')
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser('demo', help="the three ROS 2 nodes running the paper's scenario",
                       description=_wrap('Start sim_plant, force_controller and '
                                         'design_service as processes on a private ROS '
                                         "domain, run the paper's scenario phase by phase, "
                                         'compare each quantity measured over DDS with the '
                                         'offline simulation of the same phase (a verdict '
                                         'with its tolerance per row), report every fault '
                                         'the nodes raised, write the plot and the report. '
                                         'Exits 1 when a phase or a row fails.'),
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--params', metavar='FILE', default=None,
                   help='ROS 2 parameters file (default: config/paper.yaml)')
    p.add_argument('--out', metavar='DIR', default='build/demo',
                   help='output directory (default: build/demo)')
    p.add_argument('--quick', action='store_true',
                   help='shorter phases and no report (for tests)')
    p.add_argument('--no-report', action='store_true', help='skip the HTML report')
    p.add_argument('--no-adaptation', action='store_true',
                   help='skip the stiffness adaptation phase (adapt.mode off/monitor/schedule '
                        'over a hard part)')
    p.add_argument('--lockstep', action='store_true',
                   help='sim_plant steps once per command (deterministic) instead of real time')
    p.add_argument('--phases', nargs='+', metavar='PHASE', default=None,
                   help='run only these phases (approach always runs first): approach, '
                        'step, sine, ramp, design, ...')
    p.add_argument('--plant-set', metavar='KEY=VALUE', action='append', default=[],
                   help='run sim_plant with this parameter changed (repeatable): a plant '
                        'that differs from what the controller and the references assume')
    _debug(p)
    p.set_defaults(func=_cmd_demo)

    command = _command_of(argv)
    for name, (module_name, help_text) in _PLUGINS.items():
        p = sub.add_parser(name, help=help_text,
                           description=_wrap(help_text.capitalize() + '.'), epilog=_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        _debug(p)
        if name == command:
            module = _import_plugin(name, module_name)
            module.add_arguments(p)
            p.set_defaults(func=module.run)
    return parser


def _import_plugin(name, module_name):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise
        raise ForceCtlError(f'{name}: not available in this installation '
                            f'({module_name} is missing)') from None


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------

def _error(message):
    sys.stderr.write(f'forcectl: error: {" ".join(str(message).split())}\n')


def main(argv=None):
    """
    Run ``forcectl`` with ``argv`` (default ``sys.argv[1:]``) and return the exit status.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments without the program name.

    Returns
    -------
    int
        0 success, 1 infeasible or failed or internal error, 2 bad input.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = '--debug' in argv
    try:
        parser = build_parser(argv)
        args = parser.parse_args(argv)
        debug = getattr(args, 'debug', False)
        return int(args.func(args) or EXIT_OK)
    except _UsageError as error:
        _error(error)
        return EXIT_USAGE
    except InfeasibleDesignError as error:
        _error(f'infeasible design: {error}')
        return EXIT_FAILURE
    except ForceCtlError as error:
        if debug:
            raise
        _error(error)
        return EXIT_USAGE
    except KeyboardInterrupt:
        _error('interrupted')
        return 130
    except BrokenPipeError:
        return EXIT_FAILURE
    except OSError as error:  # an output or input path that cannot be used
        if debug:
            raise
        where = f'{error.filename}: ' if error.filename else ''
        _error(f'{where}{error.strerror or error}')
        return EXIT_USAGE
    except SystemExit as exit_request:  # --help and --version
        code = exit_request.code
        return code if isinstance(code, int) else (EXIT_OK if code is None else EXIT_FAILURE)
    except Exception as error:  # noqa: BLE001 - the one place that turns bugs into one line
        if debug:
            raise
        _error(f'internal error: {type(error).__name__}: {error} (run with --debug for the '
               'traceback)')
        return EXIT_FAILURE


if __name__ == '__main__':
    sys.exit(main())
