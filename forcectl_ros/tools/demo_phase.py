"""
The parts of ``forcectl demo`` a new demo phase is made of: :class:`Phase` and :class:`Row`.

A phase drives the running nodes (``run(context)``: set parameters, call services, wait
in simulated time) and, once the nodes have stopped, compares what it measured over DDS
with a like-for-like reference (``rows(recording)``: usually the offline simulation of
the same phase with the same law and limits), one :class:`Row` per quantity, each with
its tolerance and verdict.  ``forcectl demo`` runs the phases of
:data:`forcectl_ros.tools.demo.PHASES` in order, prints every row and exits 1 when
one fails.  To add a phase, write its two functions in a module of your own, build a
``Phase(name, title, run, rows)`` there and append it to ``PHASES``::

    def _run(context):
        context.mark('stiff part')                       # shaded in force.png
        context.recorder.set_parameters(context.recorder.plant_params,
                                        {'plant.stiffness': 15000.0})
        context.recorder.wait_sim(2.0, 'the stiff part')
        context.facts['end'] = context.recorder.sim_time()

    def _rows(recording):
        facts = recording.facts['stiff']
        error = recording.truth_error(facts['end'] - 1.0, facts['end'])
        return [Row('stiff', 'peak |e| on the stiff part', 'N', float(np.max(np.abs(error))),
                    reference=offline_peak, tolerance=0.1 * offline_peak)]

    STIFF = Phase('stiff', 'a stiffer part under the tool', _run, _rows)
"""

import math
from dataclasses import dataclass, field

import numpy as np

from ..base.errors import ForceCtlError

__all__ = ['DemoError', 'Row', 'Phase', 'PhaseContext', 'Recording', 'format_rows',
           'rows_html', 'relative_tolerance']


class DemoError(ForceCtlError):
    """The demo could not complete; the message says which step or process failed."""


def relative_tolerance(reference, fraction, floor=0.0):
    """Return ``max(fraction * |reference|, floor)``: a tolerance relative to the reference."""
    if reference is None or not math.isfinite(reference):
        return floor
    return max(fraction * abs(reference), floor)


@dataclass(frozen=True)
class Row:
    """
    One quantity measured over DDS beside its like-for-like reference, with the verdict.

    Attributes
    ----------
    phase : str
        The phase that measured it.
    quantity : str
        What is compared (the same quantity on both sides).
    unit : str
        Its unit (``'N'``, ``'%'``, ``'s'``, ``''``).
    measured : float or None
        Value over DDS (``None``: the phase could not measure it, a failure).
    reference : float or None
        The like-for-like reference (``None``: none could be computed, a failure).
    tolerance : float
        Accepted difference, in ``unit``.
    rule : str
        ``'within'``: ``|measured - reference| <= tolerance``; ``'at_most'``:
        ``measured <= reference + tolerance`` (a bound, e.g. faults raised, a force step).
    reference_kind : str
        What the reference is (``'offline simulation of the same phase'``...).
    others : tuple of (str, float)
        Further references shown beside it, without a verdict (the linear model, the
        paper's Eq. (6)...).
    note : str
        Why the numbers are what they are (printed as a footnote).
    """

    phase: str
    quantity: str
    unit: str
    measured: float
    reference: float
    tolerance: float
    rule: str = 'within'
    reference_kind: str = 'offline simulation of the same phase'
    others: tuple = ()
    note: str = ''

    def __post_init__(self):
        if self.rule not in ('within', 'at_most'):
            raise ValueError(f"rule must be 'within' or 'at_most' (got {self.rule!r})")
        if not (isinstance(self.tolerance, (int, float)) and self.tolerance >= 0.0):
            raise ValueError(f'tolerance must be a number >= 0 (got {self.tolerance!r})')

    @staticmethod
    def _finite(value):
        return value is not None and isinstance(value, (int, float, np.floating)) \
            and math.isfinite(value)

    @property
    def difference(self):
        """``measured - reference`` (``nan`` when either is missing)."""
        if self._finite(self.measured) and self._finite(self.reference):
            return float(self.measured) - float(self.reference)
        if self.measured is not None and self.reference is not None \
                and self.measured == self.reference:   # inf == inf: both never settled
            return 0.0
        return math.nan

    @property
    def passed(self):
        """The verdict as a bool (a missing value fails)."""
        difference = self.difference
        if math.isnan(difference):
            return False
        if self.rule == 'within':
            return abs(difference) <= self.tolerance
        return difference <= self.tolerance

    @property
    def verdict(self):
        """``'pass'``, ``'FAIL'``, ``'FAIL (not measured)'`` or ``'FAIL (no reference)'``."""
        if self.measured is None:
            return 'FAIL (not measured)'
        if self.reference is None:
            return 'FAIL (no reference)'
        return 'pass' if self.passed else 'FAIL'

    def tolerance_text(self):
        """``'+-0.1 N'`` or ``'<= ref +0'`` (the rule and the tolerance)."""
        sign = '+-' if self.rule == 'within' else '<= ref +'
        return f'{sign}{self.tolerance:.3g} {self.unit}'.rstrip()

    def to_dict(self):
        """JSON-ready dict with ``difference``, ``passed`` and ``verdict``."""
        return {'phase': self.phase, 'quantity': self.quantity, 'unit': self.unit,
                'measured': self.measured, 'reference': self.reference,
                'tolerance': self.tolerance, 'rule': self.rule,
                'reference_kind': self.reference_kind,
                'others': [{'label': label, 'value': value} for label, value in self.others],
                'note': self.note, 'difference': self.difference, 'passed': self.passed,
                'verdict': self.verdict}


@dataclass
class PhaseContext:
    """
    What a phase's ``run`` gets while the nodes run.

    Attributes
    ----------
    recorder : object
        The demo's rclpy client (``forcectl_ros.tools.demo._Recorder``): ``set_parameters``,
        ``call``, ``wait_sim``, ``wait_settled``, ``wait_until``, ``sim_time``, ``latest``,
        the service clients (``enable``, ``controller_params``, ``plant_params``,
        ``design``) and the recorded streams.
    params : ParameterSet
        The demo's parameters (the file every node was started with).
    timing : DemoTiming
        Phase durations (``--quick`` shortens them).
    facts : dict
        This phase's own facts (times, replies) for its ``rows``; stored under its name.
    marks : list of (str, float)
        Labelled phase starts in simulated time (the plot shades them).
    say : callable
        Print one progress line (``'demo: ...'``).
    all_facts : dict
        Every phase's facts so far, by phase name (what ran before this one).
    """

    recorder: object
    params: object
    timing: object
    facts: dict
    marks: list
    say: object
    all_facts: dict = field(default_factory=dict)

    def mark(self, label):
        """Start a labelled stretch of the plot at the current simulated time."""
        self.marks.append((label, self.recorder.sim_time()))


@dataclass
class Recording:
    """
    What a phase's ``rows`` gets after the nodes stopped.

    Attributes
    ----------
    truth : ndarray (n, 7)
        ``sim_plant ~/truth``: time, true force, measured force, x, y, surface_x,
        receive time.
    state : ndarray (m, 5)
        ``force_controller ~/state``: stamp, filtered force, error ``f_d - f_filtered``,
        command, receive time.
    state_time : ndarray (m,)
        The state stamps on the plant's simulated time axis.
    facts : dict
        ``facts[phase name]``: what each phase stored while it ran.
    params : ParameterSet
    timing : DemoTiming
    diagnostics : list of dict
        Every ``/diagnostics`` status heard (``node``, ``level``, ``message``,
        ``values``, ``receive``, ``sim_time``).
    parameter_events : list of (float, str, dict)
        Every parameter change the nodes announced on ``/parameter_events``: plant time
        heard [s], node name, ``{key: value}``.
    offline : SimulationResult or None
        The whole demo replayed offline (:func:`forcectl_ros.tools.demo.offline_twin`):
        the same law, supervisor and plant from the same start, every parameter change
        above at the same time; its sample ``k`` is at plant time ``offline_t0 + k dt``.
    offline_t0 : float
        Plant time of the replay's first sample (the controller's first command) [s].
    """

    truth: np.ndarray
    state: np.ndarray
    state_time: np.ndarray
    facts: dict
    params: object
    timing: object
    diagnostics: list = field(default_factory=list)
    parameter_events: list = field(default_factory=list)
    offline: object = None
    offline_t0: float = math.nan

    def truth_between(self, start, end):
        """Return the ``~/truth`` rows with ``start < time <= end``."""
        t = self.truth[:, 0]
        return self.truth[(t > start) & (t <= end)]

    def truth_error(self, start, end, setpoint=None):
        """Return ``f_d - f`` of the true force for ``start < time <= end`` [N]."""
        rows = self.truth_between(start, end)
        f_d = self.params['force_setpoint'] if setpoint is None else setpoint
        return f_d - rows[:, 1]


@dataclass(frozen=True)
class Phase:
    """
    One phase of ``forcectl demo``.

    Attributes
    ----------
    name : str
        Short name (``--phases``, the rows' ``phase``, ``facts`` key).
    title : str
        One line for the console.
    run : callable
        ``run(context: PhaseContext)``: drive the nodes (raise ``DemoError`` to stop the
        demo with a reason).
    rows : callable
        ``rows(recording: Recording) -> list of Row``: compare after the run.
    figure : callable, optional
        ``figure(recording) -> (file name, matplotlib Figure, caption)`` or ``None``: a
        figure of its own, saved beside ``force.png`` and shown in the report.
    expected_faults : callable, optional
        ``expected_faults(recording) -> list of (start, end)``: plant-time windows in
        which the phase makes the nodes fault on purpose (the demo's "no fault" row
        leaves those out and lists them).
    """

    name: str
    title: str
    run: object
    rows: object
    figure: object = None
    expected_faults: object = None


def _cell(value):
    if value is None:
        return '-'
    if isinstance(value, float) and math.isnan(value):
        return 'nan'
    if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
        return f'{float(value):.4g}'
    return str(value)


def _note(row):
    """Return the reference kind, the other references and the note of a row as one text."""
    parts = [f'Reference: {row.reference_kind}.']
    if row.others:
        parts.append('Also: ' + '; '.join(f'{label} {_cell(value)}'
                                          for label, value in row.others) + '.')
    if row.note:
        parts.append(row.note[0].upper() + row.note[1:].rstrip('.') + '.')
    return ' '.join(parts)


def format_rows(rows):
    """
    Return the rows as a text table with numbered notes below it.

    Parameters
    ----------
    rows : sequence of Row

    Returns
    -------
    str
    """
    header = ('phase', 'quantity', 'ROS (DDS)', 'reference', 'tolerance', 'verdict', 'notes')
    notes = []
    table = []
    for row in rows:
        marks = []
        notes.append(_note(row))
        marks.append(f'[{len(notes)}]')
        quantity = f'{row.quantity} [{row.unit}]' if row.unit else row.quantity
        table.append((row.phase, quantity, _cell(row.measured), _cell(row.reference),
                      row.tolerance_text(), row.verdict, ' '.join(marks)))
    widths = [max(len(str(line[i])) for line in [header, *table]) for i in range(len(header))]
    lines = []
    for line in [header, *table]:
        cells = [f'{line[0]:<{widths[0]}}', f'{line[1]:<{widths[1]}}',
                 f'{line[2]:>{widths[2]}}', f'{line[3]:>{widths[3]}}',
                 f'{line[4]:<{widths[4]}}', f'{line[5]:<{widths[5]}}', line[6]]
        lines.append('  '.join(cells).rstrip())
    lines.append('')
    lines += [f'[{index}] {text}' for index, text in enumerate(notes, start=1)]
    return '\n'.join(lines)


def rows_html(rows):
    """Return the rows as an HTML table (the demo's section of the report)."""
    import html

    header = ('phase', 'quantity', 'ROS (DDS)', 'reference', 'tolerance', 'verdict',
              'reference is / other references / why')
    out = ['<table>', '<tr>' + ''.join(f'<th>{html.escape(h)}</th>' for h in header) + '</tr>']
    for row in rows:
        quantity = f'{row.quantity} [{row.unit}]' if row.unit else row.quantity
        text = _note(row)
        verdict = row.verdict
        style = ' style="color:#080"' if verdict == 'pass' else ' style="color:#b00"'
        cells = [f'<td>{html.escape(row.phase)}</td>', f'<td>{html.escape(quantity)}</td>',
                 f'<td class="num">{html.escape(_cell(row.measured))}</td>',
                 f'<td class="num">{html.escape(_cell(row.reference))}</td>',
                 f'<td>{html.escape(row.tolerance_text())}</td>',
                 f'<td{style}><b>{html.escape(verdict)}</b></td>',
                 f'<td>{html.escape(text)}</td>']
        out.append('<tr>' + ''.join(cells) + '</tr>')
    out.append('</table>')
    return '\n'.join(out)
