"""
``forcectl identify``: the loop's K, T and tau from a recorded bag or CSV, and a design on them.

``--bag DIR`` reads a rosbag2 bag (MCAP or sqlite3) through :mod:`forcectl_ros.tools.bags`;
``--csv FILE`` reads the columns ``t,cmd_velocity,force`` (seconds, m/s positive into the
surface, N pressing).  The fit is :func:`forcectl_ros.analysis.identification.identify_loop`
with the ``identify.*`` parameters; the document is
:func:`forcectl_ros.design.documents.identification_summary`, the same the controller's
``~/identify`` answers with.

Exit status: 0 identified; 1 the data do not determine the loop (not excited, no contact)
or the design on it is infeasible; 2 bad input (a missing or unreadable file, a missing
topic, a bad header).  Errors are one line ``forcectl: error: ...``.
"""

import csv
import datetime
import math
import os
import sys

import numpy as np

from ..base.errors import InfeasibleDesignError, ParameterError, RecordingError
from .arguments import finite_number

__all__ = ['add_arguments', 'run', 'read_csv', 'select_window', 'write_params_file',
           'identify_record']

CSV_COLUMNS = ('t', 'cmd_velocity', 'force')


def add_arguments(parser):
    """Add the options of ``forcectl identify`` to its sub-parser."""
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument('--bag', metavar='DIR', help='rosbag2 bag directory (MCAP or sqlite3)')
    source.add_argument('--csv', metavar='FILE',
                        help='CSV with the header t,cmd_velocity,force (s, m/s into the '
                             'surface, N pressing)')
    parser.add_argument('--wrench-topic', default='wrench', metavar='TOPIC',
                        help='WrenchStamped topic of the bag (default: wrench)')
    parser.add_argument('--cmd-topic', default='cmd_vel', metavar='TOPIC',
                        help='command topic of the bag: Twist, TwistStamped, or the '
                             "controller's ~/state (default: cmd_vel)")
    parser.add_argument('--params', metavar='FILE', default=None,
                        help='ROS 2 parameters file (default: config/paper.yaml): axis.normal, '
                             'force_sign, identify.*, the gains judged on the identified plant')
    parser.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                        help='override one parameter (repeatable; wins over --params)')
    parser.add_argument('--start', metavar='SECONDS', type=finite_number, default=None,
                        help='fit only from this time of the record on [s] (the time axis of '
                             'the record: the CSV t column, the bag from its first wrench '
                             'sample; a bag of a whole session holds more than the experiment)')
    parser.add_argument('--end', metavar='SECONDS', type=finite_number, default=None,
                        help='fit only up to this time of the record [s]')
    parser.add_argument('--relay', action='store_true',
                        help='also analyse the record as a relay experiment (default: when '
                             'identify.method is relay)')
    parser.add_argument('--write-params', metavar='FILE', default=None,
                        help='write a ROS 2 parameters file: the --params values with the '
                             'identified plant.* (only when identified)')
    parser.add_argument('--design', action='store_true',
                        help='design gains and v_max on the identified plant')
    parser.add_argument('--plot', metavar='FILE.png', default=None,
                        help='save measured vs fitted force')
    parser.add_argument('--json', action='store_true', help='print one JSON document on stdout')


def select_window(t, command, force, start=None, end=None):
    """
    Keep the rows with ``start <= t <= end`` (``None``: no bound); return ``(t, command, force)``.

    Raises
    ------
    ParameterError
        For a non-finite bound, ``end <= start``, or a window that holds fewer than 10
        samples of the record (naming ``--start`` / ``--end`` and the record's span).
    """
    for key, value in (('--start', start), ('--end', end)):
        if value is not None and not math.isfinite(value):
            raise ParameterError(key, f'must be a finite number of seconds (got {value!r})')
    if start is not None and end is not None and not end > start:
        raise ParameterError('--end', f'must be after --start {start:g} s (got {end:g} s)')
    t = np.asarray(t, dtype=float)
    keep = np.ones(t.shape, dtype=bool)
    if start is not None:
        keep &= t >= start
    if end is not None:
        keep &= t <= end
    if np.count_nonzero(keep) < 10:
        span = f'{t[0]:g} to {t[-1]:g} s' if t.size else 'empty'
        key = '--start' if start is not None else '--end'
        raise ParameterError(key, f'the window holds {np.count_nonzero(keep)} samples of the '
                                  f'record (it spans {span})')
    return t[keep], np.asarray(command)[keep], np.asarray(force)[keep]


def read_csv(path):
    """
    Read ``t,cmd_velocity,force`` columns from a CSV file (other columns are ignored).

    Returns
    -------
    (ndarray, ndarray, ndarray)

    Raises
    ------
    RecordingError
        For a missing file, a header without the three columns, or a value that is not
        a number (the message names the line).
    """
    try:
        stream = open(path, newline='', encoding='utf-8')  # noqa: SIM115 - closed below
    except FileNotFoundError:
        raise RecordingError(f'--csv: file not found: {path}') from None
    except OSError as error:
        raise RecordingError(f'--csv: cannot read {path}: {error.strerror}') from None
    with stream:
        reader = csv.reader(stream)
        try:
            header = [name.strip() for name in next(reader)]
        except StopIteration:
            raise RecordingError(f'--csv: {path} is empty') from None
        except (csv.Error, UnicodeDecodeError) as error:
            raise RecordingError(f'--csv: {path}: not a CSV file ({error})') from None
        missing = [name for name in CSV_COLUMNS if name not in header]
        if missing:
            raise RecordingError(f'--csv: {path}: the header must name '
                                 f'{",".join(CSV_COLUMNS)} (missing {", ".join(missing)}; got '
                                 f'{",".join(header)[:80]})')
        index = [header.index(name) for name in CSV_COLUMNS]
        rows = []
        try:
            for line, row in enumerate(reader, start=2):
                if not row or all(not cell.strip() for cell in row):
                    continue
                try:
                    rows.append([float(row[i]) for i in index])
                except (ValueError, IndexError):
                    raise RecordingError(f'--csv: {path} line {line}: expected numbers in '
                                         f'{",".join(CSV_COLUMNS)} (got {",".join(row)[:60]})'
                                         ) from None
        except (csv.Error, UnicodeDecodeError) as error:
            raise RecordingError(f'--csv: {path}: not a CSV file ({error})') from None
    if not rows:
        raise RecordingError(f'--csv: {path} has no data rows')
    data = np.asarray(rows, dtype=float)
    return data[:, 0], data[:, 1], data[:, 2]


def identify_record(t, command, force, params, *, relay=None, excitation=None, source=None):
    """
    Identify a record and build its document (what the CLI and the node both return).

    Returns
    -------
    (LoopIdentification, dict)
    """
    from ..analysis.identification import identify_loop
    from ..design.documents import identification_summary

    result = identify_loop(t, command, force, params, relay=relay)
    return result, identification_summary(result, excitation=excitation, source=source)


def _nest(flat):
    tree = {}
    for key, value in flat.items():
        node = tree
        parts = key.split('.')
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return tree


def write_params_file(path, values, document, *, source=''):
    """
    Write a ROS 2 parameters file: ``values`` with the identified ``plant.*`` of ``document``.

    Parameters
    ----------
    path : str
        Output file.
    values : mapping
        Flat dotted parameters to keep (those of the input file and ``--set``).
    document : dict
        An excited identification document.
    source : str
        What was identified (written as a comment).
    """
    import yaml

    from ..base.params import coerce_value
    from ..design.documents import IDENTIFIED_KEYS

    flat = {key: coerce_value(key, value) for key, value in values.items()}
    for key in IDENTIFIED_KEYS:
        flat[key] = float(document[key])
    uncertainty = document['uncertainty']
    margins = document['margins']
    when = datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')
    lines = [
        f'# Identified by forcectl identify ({when}) from {source or "a record"}.',
        f'#   K   = {document["plant.stiffness"]:.6g} N/m '
        f'(+- {uncertainty["plant.stiffness"]:.2g})',
        f'#   T   = {1e3 * document["plant.delay"]:.4g} ms '
        f'(+- {1e3 * uncertainty["plant.delay"]:.2g})',
        f'#   tau = {1e3 * document["plant.robot_time_constant"]:.4g} ms '
        f'(+- {1e3 * uncertainty["plant.robot_time_constant"]:.2g})',
        f'#   fit RMS {document["fit.rms_percent"]:.3g} % of the force range, '
        f'{document["fit.samples"]} samples, robot model {document["fit.robot_model"]}',
        f'#   gain margin of the gains here: {margins["gain_margin"]:.4g} (sampled '
        f'{margins["discrete"]["gain_margin"]:.4g})',
        '/**:',
        '  ros__parameters:',
    ]
    body = yaml.safe_dump(_nest(flat), sort_keys=False, default_flow_style=False)
    lines += ['    ' + line for line in body.splitlines()]
    with open(path, 'w', encoding='utf-8') as stream:
        stream.write('\n'.join(lines) + '\n')
    return path


def _fmt(value, scale=1.0, digits=4):
    if value is None:
        return '-'
    if isinstance(value, float) and not math.isfinite(value):
        return 'inf' if value > 0 else ('nan' if math.isnan(value) else '-inf')
    return f'{value * scale:.{digits}g}'


def _rows(doc):
    u = doc['uncertainty']
    rows = [('identified plant (one standard uncertainty)', None, '')]
    if doc['fit.excited']:
        rows += [
            ('K stiffness', f'{_fmt(doc["plant.stiffness"])} +- '
                            f'{_fmt(u["plant.stiffness"], digits=2)}', 'N/m'),
            ('T delay', f'{_fmt(doc["plant.delay"], 1e3)} +- '
                        f'{_fmt(u["plant.delay"], 1e3, 2)}', 'ms'),
            ('tau robot', f'{_fmt(doc["plant.robot_time_constant"], 1e3)} +- '
                          f'{_fmt(u["plant.robot_time_constant"], 1e3, 2)}', 'ms'),
            ('F0 offset', _fmt(doc['offset']), 'N'),
        ]
    else:
        rows.append(('NOT IDENTIFIED', doc['fit.reason'], ''))
    rows += [
        ('fit', None, ''),
        ('RMS of the residual', _fmt(doc['fit.rms_percent'], digits=3), '% of range'),
        ('samples', str(doc['fit.samples']), ''),
        ('robot model', doc['fit.robot_model'], ''),
        ('excited', 'yes' if doc['fit.excited'] else 'no', ''),
    ]
    margins = doc['margins']
    if margins:
        configured = margins['configured']
        rows += [
            ('the configured gains on the identified plant', None, ''),
            ('gain margin', f'{_fmt(margins["gain_margin"])} +- '
                            f'{_fmt(margins["gain_margin_std"], digits=2)}', ''),
            (f'gain margin sampled at {_fmt(margins["discrete"]["rate"])} Hz',
             _fmt(margins['discrete']['gain_margin']), ''),
            ('phase margin', _fmt(margins['phase_margin_deg']), 'deg'),
            ('phase margin sampled', _fmt(margins['discrete']['phase_margin_deg']), 'deg'),
            ('stiffness max (K_max)', _fmt(margins['stiffness_max']), 'N/m'),
            ('on the configured plant', None, ''),
            ('gain margin', _fmt(configured['gain_margin']), ''),
            ('gain margin sampled', _fmt(configured['discrete']['gain_margin']), ''),
            ('stiffness max (K_max)', _fmt(configured['stiffness_max']), 'N/m'),
        ]
    if doc['critical']:
        rows += [
            ('critical point of the identified loop (P control)', None, ''),
            ('w_u', _fmt(doc['critical']['ultimate_frequency']), 'rad/s'),
            ('K_u', _fmt(doc['critical']['ultimate_gain']), '(m/s)/N'),
        ]
    relay = doc.get('relay')
    if relay:
        rows += [('relay experiment (model-free)', None, '')]
        if relay['valid']:
            rows += [
                ('w_u', _fmt(relay['ultimate_frequency']), 'rad/s'),
                ('K_u', _fmt(relay['ultimate_gain']), '(m/s)/N'),
                ('cycles', str(relay['cycles']), ''),
                ('relay amplitude d', _fmt(relay['relay_amplitude']), 'm/s'),
                ('limit cycle amplitude a', _fmt(relay['amplitude']), 'N'),
            ]
            if doc['critical']:
                for key, name in (('ultimate_frequency', 'w_u'), ('ultimate_gain', 'K_u')):
                    model = doc['critical'][key]
                    rows.append((f'{name}: relay vs model',
                                 f'{100.0 * (relay[key] / model - 1.0):+.2f}', '%'))
        else:
            rows.append(('no limit cycle', relay['reason'], ''))
    design = doc.get('design')
    if design:
        if design.get('feasible', True):
            gains = design['gains']
            rows += [
                (f'design on the identified plant ({design["structure"]})', None, ''),
                ('kp', _fmt(gains['kp']), '(m/s)/N'),
                ('kd', _fmt(gains['kd']), 'm/N'),
                ('ki', _fmt(gains['ki']), '(m/s^2)/N'),
                ('v_max', _fmt(design['v_max']), 'm/s'),
                ('binding constraint', design['binding_constraint'], ''),
            ]
        else:
            rows += [('design on the identified plant', None, ''),
                     ('infeasible', design['reason'], '')]
    return rows


def _table(rows, title):
    width = max(len(name) for name, _, _ in rows)
    lines = [title]
    for name, value, unit in rows:
        if value is None:
            lines.append(name)
        else:
            lines.append(f'  {name:<{width}}  {value:>14} {unit}'.rstrip())
    return '\n'.join(lines)


def _error(message):
    sys.stderr.write(f'forcectl: error: {" ".join(str(message).split())}\n')


def run(args):
    """Run ``forcectl identify``; return the exit status."""
    from ..base.jsonio import to_json
    from ..base.params import (
        default_params_path,
        load_params_file,
        parse_assignments,
        resolve,
    )
    from ..design.documents import IDENTIFIED_KEYS, design_summary

    params_file = args.params or default_params_path()
    values = load_params_file(params_file)
    values.update(parse_assignments(args.set))
    params = resolve(values)
    if args.bag:
        from .bags import read_series

        series = read_series(args.bag, wrench_topic=args.wrench_topic,
                             cmd_topic=args.cmd_topic, axis=params['axis.normal'],
                             force_sign=params['force_sign'])
        t, command, force = series.t, series.command, series.force
        source = dict(series.info, kind='bag')
    else:
        t, command, force = read_csv(args.csv)
        source = {'kind': 'csv', 'csv': os.path.abspath(args.csv), 'rows': int(len(t))}
    if args.start is not None or args.end is not None:
        t, command, force = select_window(t, command, force, args.start, args.end)
        source['window'] = [float(t[0]), float(t[-1])]
    result, document = identify_record(t, command, force, params,
                                       relay=True if args.relay else None, source=source)
    status = 0
    failure = None
    if not document['fit.excited']:
        status, failure = 1, f'identify: {document["fit.reason"]}'
    elif args.design:
        identified = params.replace(**{key: document[key] for key in IDENTIFIED_KEYS})
        try:
            document['design'] = design_summary(identified)
        except InfeasibleDesignError as error:
            document['design'] = {'feasible': False, 'reason': str(error)}
            status, failure = 1, f'infeasible design on the identified plant: {error}'
    if args.plot:
        from .plots import identification_figure, save_figure

        save_figure(identification_figure(result.fit), args.plot)
    if args.write_params and document['fit.excited']:
        label = args.bag or args.csv
        write_params_file(args.write_params, values, document, source=label)
        document['written'] = os.path.abspath(args.write_params)
    if args.json:
        sys.stdout.write(to_json(document, indent=2) + '\n')
    else:
        label = args.bag or args.csv
        sys.stdout.write(_table(_rows(document), f'forcectl identify ({label})') + '\n')
        if document.get('written'):
            sys.stdout.write(f'parameters written to {document["written"]}\n')
    warning = source.get('pairing_warning')
    if warning and not args.json:
        sys.stderr.write(f'forcectl: warning: --bag: {warning}\n')
    if failure:
        _error(failure)
    return status
