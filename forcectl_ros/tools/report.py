"""
The HTML report: the paper's figures and the numbers behind them, in one folder.

:func:`build_report` writes PNG figures (via :mod:`forcectl_ros.tools.plots`) and an
``index.html`` that shows them beside the analysis of the configured loop, the
design, the tuning of Table 1, the simulation checks and the reproduction table
(read from ``docs/reproduction.md`` when present and rendered with Python-Markdown, else
computed here from the core).
"""

import html
import math
import os
import time

import markdown
import numpy as np

from ..base.errors import ForceCtlError
from ..base.textfmt import format_value

__all__ = ['FIGURES', 'FigureContext', 'build_report', 'html_table', 'markdown_to_html',
           'report_figure', 'reproduction_rows']

FIGURES = (
    ('fig05_ramp_curves.png', 'Figs. 5, 6: ramp steady-state error e_ss = M/Kp against Kp for '
                              'multiples of M, with the gain-margin bound on Kp.'),
    ('fig13_ramp_design.png', 'Figs. 7, 13, 20: design region e_ss <= e_max below the gain-margin '
                              'bound, and the selected Kp giving the largest ramp rate M_max.'),
    ('fig08_steps.png', 'Fig. 8: measured-force step of the P, PD and PID controllers of Table 1 '
                        '(continuous loop, exact delay).'),
    ('fig11_bode.png', 'Fig. 11: Bode diagram of L(jw) with the exact delay, margins marked.'),
    ('fig15_root_locus.png', 'Fig. 15: root locus (2nd-order Pade) with the critical gain, its '
                             'imaginary-axis crossing and the gain for damping 0.7.'),
    ('fig16_sine_amplitudes.png', 'Fig. 16: sinusoidal force error against the control '
                                  'magnitude K_GM for several amplitudes (PID of Table 1).'),
    ('fig18_sine_frequencies.png', 'Figs. 18, 21: sinusoidal force error against K_GM for '
                                   'several frequencies, with e_max and the selected K_GM; '
                                   'green: where each curve is within e_max and stable.'),
    ('sim_step.png', 'Simulation (1 ms Euler, the ROS control law): step of the set-point.'),
    ('sim_ramp.png', 'Simulation: ramp surface at the configured tangential speed.'),
    ('sim_sine.png', 'Simulation: sinusoidal surface at the configured tangential speed.'),
    ('adaptation_part.png', "Stiffness adaptation (docs/adaptation.md): the paper's PD on the "
                            'ramp at the task speed crosses a 3 000 -> 15 000 -> 3 000 N/m part '
                            '(noise 0.2 N, dither on). adapt.mode off oscillates and trips, '
                            'monitor warns before the trip, schedule rides through (its PD ramp '
                            'error grows with the stiffness, docs/adaptation.md); true force, '
                            'true and estimated stiffness, gain scale.'),
    ('adaptation_speed.png', 'adapt.scale_speed (docs/adaptation.md): the same part and PD, '
                             'schedule with the dither, at the task speed (the ramp error grows '
                             'fivefold on the hard section) and with the tool slowing down with '
                             'the gain scale (the designed 0.75 N error on the hard section '
                             'too, at a fifth of the speed until the estimate comes back).'),
    ('identification_fit.png', 'Identification: the force measured during the ~/identify '
                               'experiment on the simulated loop (sensor noise 0.2 N, 5 s '
                               'PRBS) against the fitted model, and the residual.'),
)
"""File name and caption of every figure :func:`build_report` writes, in page order.

A new figure is one entry here and one builder ``function(context, name) -> Figure``
registered for its name with ``@_builds(name)`` (see :class:`FigureContext`)."""

_PAPER_M = 0.00314          # ramp rate of the paper's Fig. 9 [m/s]
_PAPER_OMEGA = 0.628        # sine frequency of Figs. 10, 16 [rad/s]
_PAPER_AMPLITUDES = (0.005, 0.01, 0.02, 0.04, 0.08)   # Fig. 16 [m]
_PAPER_FREQUENCIES = (0.628, 1.25, 2.5, 5.0)          # Fig. 18 [rad/s]
_PAPER_KP_SELECTED = 0.005  # Fig. 20 [(m/s)/N]
_PAPER_KGM_SELECTED = 1.5   # Fig. 21 [-]

_CSS = """
body { font-family: sans-serif; max-width: 1100px; margin: 1.5em auto; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0 1em 0; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
td.num { text-align: right; font-family: monospace; }
th { background: #f2f2f2; }
figure { display: inline-block; margin: 0.5em; max-width: 520px; vertical-align: top; }
figure img { width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #444; }
.error { color: #a00; } .note { color: #555; font-size: 0.9em; }
code { background: #f4f4f4; padding: 0 3px; }
"""


def html_table(header, rows):
    """
    Return an HTML table of ``rows`` (numbers right-aligned, 4 significant digits).

    Parameters
    ----------
    header : sequence of str
    rows : sequence of sequence
    """
    out = ['<table>', '<tr>' + ''.join(f'<th>{html.escape(str(h))}</th>' for h in header)
           + '</tr>']
    for row in rows:
        cells = []
        for cell in row:
            text = html.escape(format_value(cell))
            numeric = isinstance(cell, (int, float, np.floating)) and not isinstance(cell, bool)
            cells.append(f'<td class="num">{text}</td>' if numeric else f'<td>{text}</td>')
        out.append('<tr>' + ''.join(cells) + '</tr>')
    out.append('</table>')
    return '\n'.join(out)


class _EscapeRawHtml(markdown.extensions.Extension):
    """Python-Markdown extension: raw HTML in the source is escaped, never passed through."""

    def extendMarkdown(self, md):  # noqa: N802 - Python-Markdown's hook name
        md.preprocessors.deregister('html_block')
        md.inlinePatterns.deregister('html')


def markdown_to_html(text, *, heading_level=3):
    """
    Convert Markdown (``docs/*.md``) to an HTML fragment with Python-Markdown.

    The ``tables`` and ``sane_lists`` extensions are on (the GitHub-style tables of the
    docs), headings start at ``<h{heading_level}>`` so they nest below the report's
    ``<h2>`` sections, and raw HTML in the source is escaped.  Wrapped lines stay one
    paragraph or one list item, as on GitHub.

    Parameters
    ----------
    text : str
        Markdown source.
    heading_level : int
        HTML level of a ``#`` heading, 1 to 6.

    Returns
    -------
    str
        HTML fragment.
    """
    if heading_level not in range(1, 7):
        raise ValueError(f'heading_level must be 1 to 6 (got {heading_level!r})')
    converter = markdown.Markdown(
        extensions=['tables', 'sane_lists', 'toc', _EscapeRawHtml()],
        extension_configs={'toc': {'baselevel': heading_level, 'permalink': False}},
        output_format='html')
    return converter.convert(text)


def _paper_loops(plant):
    from ..analysis.model import PidGains
    from ..design.documents import TABLE1

    return {name: PidGains(row['kp'], row['kd'], row['ki']) for name, row in TABLE1.items()}


def reproduction_rows(plant):
    """
    Compute the reproduction table of the paper's Section 4 from the core.

    Parameters
    ----------
    plant : Plant
        The loop (the paper's: tau = 0.05 s, T = 0.008 s, K = 3000 N/m, tau_LP = 0.05 s).

    Returns
    -------
    list of tuple
        ``(quantity, paper, ours, note)``.
    """
    from ..analysis.disturbance import ramp_steady_state_error, sine_force_error_amplitude
    from ..analysis.margins import stability_margins
    from ..analysis.rootlocus import damping_gain
    from ..analysis.speed import ramp_v_max, sine_omega_max
    from ..design.documents import TABLE1

    loops = _paper_loops(plant)
    rows = []
    for name, gains in loops.items():
        step = _step(plant, gains)
        rows.append((f'{name} overshoot (Table 1) [%]', TABLE1[name]['overshoot'],
                     step.overshoot_percent, 'measured force'))
        rows.append((f'{name} settling time (Table 1) [s]', TABLE1[name]['settling_time'],
                     step.settling_time, '2 % band'))
    pd, pid = loops['PD'], loops['PID']
    m_pd, m_pid = stability_margins(plant, pd), stability_margins(plant, pid)
    rows.append(('PD gain margin [dB]', 11.1, m_pd.gain_margin_db, 'exact delay'))
    rows.append(('PID gain margin [dB]', 16.0, m_pid.gain_margin_db, 'exact delay'))
    rows.append(('PD stiffness bound K_max [N/m]', 3.6 * plant.stiffness, m_pd.stiffness_max,
                 'K GM'))
    rows.append(('e_ss for M = 0.00314 (Fig. 9) [N]', 0.74,
                 ramp_steady_state_error(pd, _PAPER_M), 'M/Kp'))
    rows.append(('e_ss for 4M, Kp = 0.013 (Fig. 14) [N]', 0.96,
                 ramp_steady_state_error(pd.with_kp(0.013), 4 * _PAPER_M), 'M/Kp'))
    locus = damping_gain(plant, pd, zeta=0.7, pade_order=2)
    rows.append(('root locus gain for zeta = 0.7 (Fig. 15)', 0.231, locus.gain, 'Pade 2'))
    rows.append(('root locus critical gain (Fig. 15)', 6.3, locus.critical_gain,
                 'Pade 2 (the paper marks 6.3; the PD gain margin is 3.58)'))
    for amplitude, paper in zip((0.01, 0.02, 0.04, 0.08), (0.25, 0.5, 1.0, 2.0)):
        rows.append((f'sine error A = {amplitude:g} m, w = 0.628 (Fig. 17) [N]', paper,
                     sine_force_error_amplitude(plant, pid, _PAPER_OMEGA, amplitude),
                     'PID, exact |K/(1+L)| A'))
    for omega, paper in zip(_PAPER_FREQUENCIES, (0.5, 1.0, 3.5, 10.0)):
        rows.append((f'sine error A = 0.01 m, w = {omega:g} (Fig. 19) [N]', paper,
                     sine_force_error_amplitude(plant, pid, omega, 0.01), 'PID, exact'))
    rows.append(('v_max ramp, Kp = 0.005, e_max = 3 N (Fig. 20) [m/s]', 0.0126,
                 ramp_v_max(pd.with_kp(_PAPER_KP_SELECTED), 0.314, 3.0),
                 'slope 0.314: continuous, not read off the 4M curve'))
    omega_max = sine_omega_max(plant, pid.scaled(_PAPER_KGM_SELECTED), 0.01, 3.0)
    rows.append(('omega_max, K_GM = 1.5, e_max = 3 N (Fig. 21) [rad/s]', 2.5, omega_max,
                 'PID, exact; the paper picks the nearest curve'))
    rows.append(('v_max sine, lambda = 0.1 m (Fig. 21) [m/s]', 0.0199,
                 0.1 * omega_max / (2.0 * math.pi), 'lambda w / (2 pi)'))
    return rows


def _step(plant, gains, setpoint=50.0):
    from ..analysis.stepmetrics import step_response_metrics

    return step_response_metrics(plant, gains, setpoint=setpoint, duration=3.0)


def _section(title, body):
    return f'<h2>{html.escape(title)}</h2>\n{body}'


def _error_block(error):
    return f'<p class="error">{html.escape(str(error))}</p>'


def _analysis_section(doc):
    rows = [
        ('gain margin', doc['gain_margin'], '-'),
        ('gain margin', doc['gain_margin_db'], 'dB'),
        ('phase crossover frequency', doc['phase_crossover_frequency'], 'rad/s'),
        ('phase margin', doc['phase_margin_deg'], 'deg'),
        ('gain crossover frequency', doc['gain_crossover_frequency'], 'rad/s'),
        ('stiffness max (K GM)', doc['stiffness_max'], 'N/m'),
        ('Kp-only gain margin', doc['kp_only_gain_margin'], '-'),
        (f"discrete gain margin at {format_value(doc['discrete']['rate'])} Hz",
         doc['discrete']['gain_margin'], '-'),
        ('discrete phase margin', doc['discrete']['phase_margin_deg'], 'deg'),
        ('step overshoot (measured force)', doc['step']['overshoot_percent'], '%'),
        ('step settling time (2 %)', doc['step']['settling_time'], 's'),
        ('step overshoot (true force)', doc['step']['true_force_overshoot_percent'], '%'),
        ('ramp rate M = slope v_y', doc['ramp']['rate'], 'm/s'),
        ('ramp steady-state error', doc['ramp']['steady_state_error'], 'N'),
        ('ramp peak error', doc['ramp']['peak_error'], 'N'),
        ('ramp v_max', doc['ramp']['v_max'], 'm/s'),
        ('sine frequency', doc['sine']['omega'], 'rad/s'),
        ('sine force error amplitude (exact)', doc['sine']['force_error_amplitude'], 'N'),
        ('sine force error amplitude (Eq. 6)', doc['sine']['force_error_amplitude_paper'], 'N'),
        ('sine omega_max', doc['sine']['omega_max'], 'rad/s'),
        ('sine v_max', doc['sine']['v_max'], 'm/s'),
    ]
    gains = doc['gains']
    intro = (f"<p>Gains kp = {format_value(gains['kp'])} (m/s)/N, "
             f"kd = {format_value(gains['kd'])} m/N, "
             f"ki = {format_value(gains['ki'])} (m/s^2)/N; e_max = "
             f"{format_value(doc['ramp']['max_force_error'])} N.</p>")
    return intro + html_table(('quantity', 'value', 'unit'), rows)


def _design_section(doc):
    gains, sampled = doc['gains'], doc['discrete']
    minimum_pm = doc['min_phase_margin_deg']
    rows = [('structure', doc.get('structure'), ''), ('kp', gains['kp'], '(m/s)/N'),
            ('kd', gains['kd'], 'm/N'), ('ki', gains['ki'], '(m/s^2)/N'),
            (f"sampled gain margin at {format_value(sampled.get('rate'))} Hz (constraint "
             f">= {format_value(doc['min_gain_margin'])})", sampled['gain_margin'], '-'),
            (f'sampled phase margin (constraint >= {format_value(minimum_pm)} deg)',
             sampled['phase_margin_deg'], 'deg'),
            ('sampled loop meets the constraints', doc['discrete_meets_constraints'], ''),
            ('continuous gain margin (reported)', doc['gain_margin'], '-'),
            ('continuous gain margin (reported)', doc['gain_margin_db'], 'dB'),
            ('continuous phase margin (reported)', doc['phase_margin_deg'], 'deg'),
            ('continuous loop meets them too', doc.get('continuous_meets_constraints'), ''),
            ('v_max', doc['v_max'], 'm/s'),
            ('binding constraint', doc['binding_constraint'], '')]
    for key, value in doc.get('check', {}).items():
        if isinstance(value, (int, float, str, bool)):
            rows.append((f'check: {key}', value, ''))
    return html_table(('quantity', 'value', 'unit'), rows)


def _tuning_section(plant):
    from ..design.documents import TABLE1
    from ..design.tuning import tune

    rows = []
    for name, row in TABLE1.items():
        try:
            result = tune(plant, name, row['settling_time'], row['overshoot'])
        except ForceCtlError as error:
            rows.append((name, row['kp'], row['kd'], row['ki'], '-', '-', '-',
                         row['overshoot'], '-', row['settling_time'], '-', str(error)))
            continue
        gains = result.gains
        rows.append((name, row['kp'], row['kd'], row['ki'], gains.kp, gains.kd, gains.ki,
                     row['overshoot'], result.step.overshoot_percent, row['settling_time'],
                     result.step.settling_time,
                     'yes' if result.converged else f'no: {result.reason}'))
    header = ('structure', 'paper kp', 'paper kd', 'paper ki', 'tuned kp', 'tuned kd',
              'tuned ki', 'target OS [%]', 'achieved OS [%]', 'target ts [s]',
              'achieved ts [s]', 'targets met')
    return ('<p>Gains tuned from the Table 1 specs (measured-force step, 2 % settling) '
            "beside the paper's pidTuner gains.</p>" + html_table(header, rows))


def _simulation_section(params, analysis, results):
    rows = []
    for scenario, result in results.items():
        summary = result.summary
        if scenario == 'step':
            rows.append((scenario, 'overshoot [%]', analysis['step']['overshoot_percent'],
                         summary.overshoot_percent,
                         'linear model (ideal derivative); the 1 ms law rate-limits the kick'))
            rows.append((scenario, 'settling time [s]', analysis['step']['settling_time'],
                         summary.settling_time, 'filtered force, 2 % band'))
        elif scenario == 'ramp':
            rows.append((scenario, 'e_ss = f_d - f [N]', analysis['ramp']['steady_state_error'],
                         summary.steady_state_error, '-M/Kp: the ramp pushes f above f_d'))
        elif scenario == 'sine':
            rows.append((scenario, 'error amplitude [N]',
                         analysis['sine']['force_error_amplitude'], summary.error_amplitude,
                         'exact |K/(1+L)| A, last period'))
        rows.append((scenario, 'stable', None, summary.stable, ''))
    return ('<p>The nonlinear 1 ms simulation (the ROS control law with saturation and rate '
            'limit, <code>forcectl simulate</code>) against the linear prediction.</p>'
            + html_table(('scenario', 'metric', 'predicted', 'simulated', 'note'), rows))


def _reproduction_section(plant, root):
    path = os.path.join(root, 'docs', 'reproduction.md')
    if os.path.isfile(path):
        with open(path, encoding='utf-8') as stream:
            text = stream.read()
        return ('<p class="note">From <code>docs/reproduction.md</code>.</p>'
                + markdown_to_html(text))
    rows = reproduction_rows(plant)
    return html_table(('quantity', 'paper', 'ours', 'note'), rows)


class FigureContext:
    """
    What the figure builders draw from: the configured loop and the paper's loops.

    Parameters
    ----------
    params : forcectl_ros.base.params.ParameterSet
        The resolved parameters.
    sim_results : dict, optional
        ``scenario -> SimulationResult`` already run (the ``sim_*`` figures draw them).

    Attributes
    ----------
    params, plant, gains, margins, e_max, sim_results
        The configured loop, its continuous margins and ``task.max_force_error`` [N].
    loops : dict
        Table 1's ``P``, ``PD``, ``PID`` gains; :meth:`margins_of` gives their margins.
    """

    def __init__(self, params, sim_results=None):
        from ..analysis.margins import MarginCache
        from ..analysis.model import gains_from_params, plant_from_params

        self.params = params
        self.plant = plant_from_params(params)
        self.gains = gains_from_params(params)
        self._margins = MarginCache(self.plant)
        self.margins = self._margins(self.gains)
        self.e_max = params['task.max_force_error']
        self.sim_results = dict(sim_results or {})
        self.loops = _paper_loops(self.plant)

    def margins_of(self, gains):
        """Return the continuous margins of ``gains`` on the configured plant (memoised)."""
        return self._margins(gains)


_BUILDERS = {}


def _builds(*names):
    """Register the decorated ``function(context, name) -> Figure or None`` for ``names``."""
    def register(function):
        for name in names:
            _BUILDERS[name] = function
        return function
    return register


@_builds('fig05_ramp_curves.png', 'fig13_ramp_design.png')
def _ramp_figures(ctx, name):
    from . import plots

    gains, margins, e_max = ctx.gains, ctx.margins, ctx.e_max
    rate = ctx.params['surface.slope'] * ctx.params['task.tangential_velocity'] or _PAPER_M
    multiples = (1, 2, 3, 4)
    rates = [k * rate for k in multiples]
    labels = [f'{k}M = {k * rate:.3g} m/s' if k > 1 else f'M = {rate:.3g} m/s'
              for k in multiples]
    bound = margins.gain_margin * gains.kp
    if name == 'fig05_ramp_curves.png':
        return plots.ramp_design_figure(
            gains, rates, rate_labels=labels, y_max=2.0 * max(rates) / gains.kp,
            kp_bounds=[('gain-margin bound K_GM,max Kp', bound),
                       ('Kp-only bound', margins.kp_only_gain_margin * gains.kp)],
            title='Ramp steady-state error vs Kp (Figs. 5, 6)')
    return plots.ramp_design_figure(
        gains, rates, rate_labels=labels, e_max=e_max,
        kp_bounds=[('gain-margin bound K_GM,max Kp', bound)],
        kp_selected=_PAPER_KP_SELECTED,
        title=f'Design region: e_ss <= {e_max:g} N below the gain-margin bound '
              '(Figs. 7, 13, 20)')


@_builds('fig08_steps.png')
def _steps_figure(ctx, name):
    from ..analysis.stepmetrics import closed_loop_step, step_metrics
    from . import plots

    responses, table = [], []
    for label, loop_gains in ctx.loops.items():
        t, y = closed_loop_step(ctx.plant, loop_gains, 50.0, 3.0, signal='measured')
        metrics = step_metrics(t, y, final=50.0)
        responses.append((label, t, y))
        table.append(f'{label:<4} OS {metrics.overshoot_percent:5.1f} %  '
                     f'ts {metrics.settling_time:4.2f} s')
    return plots.step_responses_figure(
        responses, setpoint=50.0, table=table,
        title='Step of 50 N: measured force, Table 1 gains (Fig. 8)')


@_builds('fig11_bode.png')
def _bode_figure(ctx, name):
    from . import plots

    pd, pid = ctx.loops['PD'], ctx.loops['PID']
    return plots.bode_figure(
        [('PD (Table 1)', ctx.plant, pd, ctx.margins_of(pd)),
         ('PID (Table 1)', ctx.plant, pid, ctx.margins_of(pid))],
        title='Open loop L(jw), exact delay (Fig. 11)')


@_builds('fig15_root_locus.png')
def _root_locus_figure(ctx, name):
    from ..analysis.rootlocus import damping_gain, root_locus
    from . import plots

    pd = ctx.loops['PD']
    target = damping_gain(ctx.plant, pd, zeta=0.7, pade_order=2)
    critical = target.critical_gain
    top = 1.5 * critical if math.isfinite(critical) else 20.0
    k_values = np.concatenate([[0.0], np.geomspace(1e-3, top, 600)])
    locus = root_locus(ctx.plant, pd, 2, k_values)
    marks = [(f'k = {target.gain:.3g} (damping 0.7)', target.poles)]
    crossing = None
    if math.isfinite(critical):
        marks.append((f'critical k = {critical:.3g}', locus.poles_at(critical)))
        crossing = (critical, target.critical_frequency)
    k_013 = 0.013 / pd.kp
    marks.append((f'k = {k_013:.3g} (Kp = 0.013)', locus.poles_at(k_013)))
    return plots.root_locus_figure(
        locus.poles, locus.gains, marks=marks, zoom='auto', crossing=crossing,
        title='Root locus of 1 + k L(s), PD of Table 1, Pade 2 (Fig. 15)')


@_builds('fig16_sine_amplitudes.png', 'fig18_sine_frequencies.png')
def _sine_figures(ctx, name):
    from . import plots

    pid = ctx.loops['PID']
    k_gm_max = ctx.margins_of(pid).gain_margin
    if name == 'fig16_sine_amplitudes.png':
        return plots.sine_design_figure(
            ctx.plant, pid, [(f'A = {a:g} m', _PAPER_OMEGA, a) for a in _PAPER_AMPLITUDES],
            k_gm_max=k_gm_max,
            title='Sine surface, w = 0.628 rad/s: error vs K_GM, PID (Fig. 16)')
    return plots.sine_design_figure(
        ctx.plant, pid, [(f'w = {w:g} rad/s', w, 0.01) for w in _PAPER_FREQUENCIES],
        k_gm_max=k_gm_max, e_max=ctx.e_max, k_gm_selected=_PAPER_KGM_SELECTED,
        title='Sine surface, A = 0.01 m: error vs K_GM, PID (Figs. 18, 21)')


@_builds('sim_step.png', 'sim_ramp.png', 'sim_sine.png')
def _simulation_figure(ctx, name):
    from . import plots

    scenario = name[len('sim_'):-len('.png')]
    result = ctx.sim_results.get(scenario)
    if result is None:  # the run failed: its error is in the simulation section
        return None
    gains = ctx.gains
    return plots.simulation_figure(
        result, title=f'Simulation, {scenario} scenario (kp {gains.kp:.4g}, '
                      f'kd {gains.kd:.4g}, ki {gains.ki:.4g})')


@_builds('adaptation_part.png')
def _adaptation_figure(ctx, name):
    from . import plots
    from .adaptcases import part_runs

    runs = part_runs('PD', 'ramp', seed=1, dither=True)
    return plots.adaptation_figure(
        plots.adaptation_runs(runs), window=(2.0, 9.0),
        title="The paper's PD crossing a 3 000 -> 15 000 -> 3 000 N/m part (ramp, 0.01 m/s, "
              'noise 0.2 N, dither 0.7 % of f_d)')


@_builds('adaptation_speed.png')
def _adaptation_speed_figure(ctx, name):
    from . import plots
    from .adaptcases import speed_runs

    return plots.adaptation_figure(
        plots.adaptation_runs(speed_runs('PD', 'ramp', seed=1)), window=(2.0, 20.0),
        title="The paper's PD, schedule with the dither, on the 3 000 -> 15 000 -> 3 000 N/m "
              'part (ramp): task speed, and adapt.scale_speed')


@_builds('identification_fit.png')
def _identification_figure(ctx, name):
    from ..analysis.identification import identify
    from ..runtime.excitation import run_experiment
    from . import plots

    # The node's experiment offline on the configured loop, with the specification's sensor
    params = ctx.params.replace(**{'sensor.noise_std': max(ctx.params['sensor.noise_std'], 0.2),
                                   'surface.profile': 'flat'})
    _, record = run_experiment(params)
    fit = identify(record.t, record.command, record.force, robot='euler')
    ctx.identification = (fit, record)
    start = float(record.t[0]) + 1.0
    return plots.identification_figure(
        fit, window=(start, start + 1.0),
        title=f'Identification ({record.method}, {record.samples} samples): measured vs fitted '
              'force, 1 s shown')


def report_figure(name, context):
    """
    Build one figure of :data:`FIGURES` (not saved).

    Parameters
    ----------
    name : str
        File name from :data:`FIGURES`, e.g. ``'fig15_root_locus.png'``.
    context : FigureContext
        The loop to draw.

    Returns
    -------
    matplotlib.figure.Figure or None
        ``None`` when the figure has nothing to draw (a simulation that failed).

    Raises
    ------
    KeyError
        For a name without a builder.
    """
    return _BUILDERS[name](context, name)


def _figures(context, out_dir):
    from . import plots

    written = {}
    for name, _ in FIGURES:
        figure = report_figure(name, context)
        if figure is not None:
            written[name] = plots.save_figure(figure, os.path.join(out_dir, name))
    return written


def build_report(params, out_dir, *, params_file=None, tuning=True, extra_sections=(),
                 design=None):
    """
    Write the figures and ``index.html`` of the report into ``out_dir``.

    Parameters
    ----------
    params : forcectl_ros.base.params.ParameterSet
        The resolved parameters (the configured loop, surface and task).
    out_dir : str
        Output folder (created).
    params_file : str, optional
        Shown in the report's header.
    tuning : bool
        Tune P, PD and PID to the Table 1 specs (a few seconds); ``False`` leaves the
        section with a note.
    extra_sections : sequence of (str, str)
        ``(title, html)`` shown first (the demo's measured-vs-predicted table and plot).
    design : dict, optional
        A ``forcectl design --json`` document already computed (the demo's design service
        reply); default: computed here.

    Returns
    -------
    str
        Path of ``index.html``.
    """
    from ..design.documents import analysis_summary, design_summary
    from ..runtime.simulation import simulate

    start = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    analysis = analysis_summary(params)
    sim_results = {}
    sim_errors = []
    for scenario in ('step', 'ramp', 'sine'):
        try:
            sim_results[scenario] = simulate(params, scenario=scenario)
        except ForceCtlError as error:
            sim_errors.append(f'{scenario}: {error}')
    context = FigureContext(params, sim_results)
    plant = context.plant
    written = _figures(context, out_dir)

    sections = [_section(title, body) for title, body in extra_sections]
    sections.append(_section('Analysis of the configured loop', _analysis_section(analysis)))
    try:
        sections.append(_section('Design (maximum task speed under the margin constraints)',
                                 _design_section(design or design_summary(params))))
    except ForceCtlError as error:
        sections.append(_section('Design', _error_block(f'infeasible: {error}')))
    if tuning:
        sections.append(_section('Tuning of Table 1', _tuning_section(plant)))
    else:
        sections.append(_section('Tuning of Table 1', '<p class="note">Skipped '
                                 '(<code>--no-tuning</code>); run <code>forcectl tune '
                                 '--structure PD</code>.</p>'))
    body = _simulation_section(params, analysis, sim_results)
    body += ''.join(_error_block(text) for text in sim_errors)
    sections.append(_section('Simulation checks', body))
    sections.append(_section('Reproduction of the paper (Section 4)',
                             _reproduction_section(plant, root)))
    figures = []
    for name, caption in FIGURES:
        if name in written:
            figures.append(f'<figure><a href="{name}"><img src="{name}" alt="{name}"></a>'
                           f'<figcaption>{html.escape(caption)}</figcaption></figure>')
    sections.append(_section('Figures', '\n'.join(figures)))
    source = html.escape(params_file or 'config/paper.yaml')
    elapsed = time.perf_counter() - start
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<title>forcectl report</title>'
        f'<style>{_CSS}</style></head><body>\n'
        '<h1>forcectl report: direct force control on uneven surfaces</h1>\n'
        f'<p class="note">Parameters: <code>{source}</code>; plant tau = '
        f'{format_value(plant.robot_time_constant)} s, T = {format_value(plant.delay)} s, K = '
        f'{format_value(plant.stiffness)} N/m, '
        f'tau_LP = {format_value(plant.filter_time_constant)} s. '
        f'Built in {elapsed:.1f} s.</p>\n'
        + '\n'.join(sections) + '\n</body></html>\n')
    index = os.path.join(out_dir, 'index.html')
    with open(index, 'w', encoding='utf-8') as stream:
        stream.write(page)
    return index
