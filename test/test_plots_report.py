"""Figures draw the core's numbers (checked on the plotted data); the report links them."""

import contextlib
import html
import io
import json
import os
import re

import numpy as np
import pytest
from browser import dump_dom, element_texts

from forcectl_ros.analysis.disturbance import (
    sine_force_error_amplitude,
    sine_force_error_amplitude_paper,
)
from forcectl_ros.analysis.margins import stability_margins
from forcectl_ros.analysis.model import PidGains, Plant, loop_response
from forcectl_ros.analysis.rootlocus import damping_gain, root_locus
from forcectl_ros.base.params import resolve
from forcectl_ros.tools import plots
from forcectl_ros.tools.cli import main
from forcectl_ros.tools.report import FIGURES, FigureContext, markdown_to_html, report_figure

PLANT = Plant(0.05, 0.008, 3000.0, 0.05)
PD = PidGains(0.004211, 0.001111)
PID = PidGains(0.0053947, 0.0005154, 0.01411)
PNG = b'\x89PNG\r\n\x1a\n'


def _line(ax, label):
    for line in ax.lines:
        if line.get_label() == label:
            return line
    raise AssertionError(f'no line {label!r} in {[line.get_label() for line in ax.lines]}')


def test_ramp_curves_are_m_over_kp_with_the_bound_and_region(tmp_path):
    rates = [0.00314, 4 * 0.00314]
    bound = 3.581 * PD.kp
    figure = plots.ramp_design_figure(PD, rates, e_max=3.0, kp_bounds=[('GM bound', bound)],
                                      kp_selected=0.005, rate_labels=['M', '4M'])
    ax = figure.axes[0]
    for label, rate in zip(['M', '4M'], rates):
        line = _line(ax, label)
        kp = np.asarray(line.get_xdata())
        np.testing.assert_allclose(line.get_ydata(), rate / kp, rtol=1e-12)
    bound_line = _line(ax, f'GM bound = {bound:.4g}')
    assert bound_line.get_xdata()[0] == pytest.approx(bound)
    assert _line(ax, 'e_max = 3 N').get_ydata()[0] == pytest.approx(3.0)
    assert 'Kp' in ax.get_xlabel() and '[N]' in ax.get_ylabel()
    path = plots.save_figure(figure, str(tmp_path / 'sub' / 'ramp.png'))
    assert open(path, 'rb').read(8) == PNG


def test_sine_curves_are_the_exact_and_eq6_errors():
    figure = plots.sine_design_figure(PLANT, PID, [('w = 0.628', 0.628, 0.01)],
                                      k_gm=np.array([0.5, 1.0, 2.0]), k_gm_max=6.285,
                                      e_max=3.0, k_gm_selected=1.5)
    ax = figure.axes[0]
    assert ax.get_yscale() == 'log'
    exact = _line(ax, 'w = 0.628')
    np.testing.assert_allclose(exact.get_xdata(), [0.5, 1.0, 2.0])
    expected = [sine_force_error_amplitude(PLANT, PID.scaled(k), 0.628, 0.01)
                for k in (0.5, 1.0, 2.0)]
    np.testing.assert_allclose(exact.get_ydata(), expected, rtol=1e-12)
    # Fig. 17: about 0.25 N at K_GM = 1 for A = 0.01 m (PID of Table 1).
    assert exact.get_ydata()[1] == pytest.approx(0.28, abs=0.05)
    dashed = [line for line in ax.lines if line.get_linestyle() == '--'
              and len(line.get_xdata()) == 3][0]
    paper = [sine_force_error_amplitude_paper(PLANT, PID.scaled(k), 0.628, 0.01)
             for k in (0.5, 1.0, 2.0)]
    np.testing.assert_allclose(dashed.get_ydata(), paper, rtol=1e-12)


def test_bode_draws_the_loop_and_the_gain_margin_arrow():
    margins = stability_margins(PLANT, PD)
    figure = plots.bode_figure([('PD', PLANT, PD, margins)])
    ax_mag, ax_phase = figure.axes[:2]
    line = ax_mag.lines[0]
    omega = np.asarray(line.get_xdata())
    np.testing.assert_allclose(line.get_ydata(),
                               20 * np.log10(np.abs(loop_response(PLANT, PD, omega))))
    assert ax_mag.get_xscale() == 'log'
    assert 'GM 11.1 dB (3.58)' in line.get_label()
    arrows = [child for child in ax_mag.texts if hasattr(child, 'xy')]
    assert arrows and arrows[0].xy[0] == pytest.approx(margins.phase_crossover_frequency)
    assert arrows[0].xyann[1] == pytest.approx(-margins.gain_margin_db, abs=1e-6)
    # Phase plotted continuously, -180 deg crossed at the phase crossover.
    phase = np.interp(margins.phase_crossover_frequency, omega, ax_phase.lines[0].get_ydata())
    assert phase == pytest.approx(-180.0, abs=0.5)


def test_root_locus_marks_the_damping_gain():
    target = damping_gain(PLANT, PD, zeta=0.7, pade_order=2)
    locus = root_locus(PLANT, PD, 2, np.concatenate([[0.0], np.geomspace(1e-3, 5.0, 50)]))
    figure = plots.root_locus_figure(locus.poles, locus.gains,
                                     marks=[('zeta 0.7', target.poles)],
                                     zoom=(-40.0, 5.0, 40.0))
    assert len(figure.axes) == 2
    marked = _line(figure.axes[0], 'zeta 0.7')
    np.testing.assert_allclose(marked.get_xdata(), np.asarray(target.poles).real)
    # The paper reads about 0.23 for damping 0.7 with its PD.
    assert target.gain == pytest.approx(0.231, abs=0.02)


@pytest.fixture(scope='module')
def paper_context():
    return FigureContext(resolve({}))


def test_root_locus_zoom_shows_the_imaginary_axis_crossing(paper_context):
    # independent reference: the exact-delay phase crossover of the PD (66.20 rad/s), where
    # the Pade-2 locus crosses the imaginary axis at the critical gain (3.58)
    w_c = stability_margins(PLANT, PD).phase_crossover_frequency
    assert w_c == pytest.approx(66.2, abs=0.1)
    figure = report_figure('fig15_root_locus.png', paper_context)
    zoom = figure.axes[1]
    low, high = zoom.get_ylim()
    left, right = zoom.get_xlim()
    assert low < -1.1 * w_c and high > 1.1 * w_c
    assert left < -20.0 and right > 0.1 * w_c   # the slow poles and both sides of the axis
    # a branch passes through the view at the crossing, and the crossing is marked there
    branches = np.concatenate([line.get_xydata() for line in zoom.lines
                               if line.get_color() == 'tab:blue'])
    near = branches[(np.abs(branches[:, 0]) < 2.0)
                    & (np.abs(np.abs(branches[:, 1]) - w_c) < 3.0)]
    assert len(near) >= 2
    star = [line for line in zoom.lines if line.get_label().startswith('imaginary-axis')][0]
    np.testing.assert_allclose(np.abs(star.get_ydata()), w_c, rtol=2e-3)
    assert '66.2 rad/s' in star.get_label()


def _allowed_lines(ax):
    return [line for line in ax.lines if line.get_color() == 'tab:green'
            and line.get_linewidth() > 3.0]


def test_fig18_marks_allowed_only_where_the_error_is_within_e_max(paper_context):
    figure = report_figure('fig18_sine_frequencies.png', paper_context)
    ax = figure.axes[0]
    # nothing shaded as an area: an allowed region is a band along the curves only
    assert not [c for c in ax.collections
                if np.allclose(c.get_facecolor()[0][:3], (0.1725, 0.6275, 0.1725), atol=0.01)]
    gm = stability_margins(PLANT, PID).gain_margin
    lines = _allowed_lines(ax)
    bands = {}
    for line in lines:
        k = np.asarray(line.get_xdata())
        error = np.asarray(line.get_ydata(), dtype=float)
        marked = np.isfinite(error)
        assert np.all(error[marked] <= 3.0) and np.all(k[marked] < gm)
        bands[round(float(error[marked][0]), 9)] = (k, marked, error)
    # each band lies on its frequency's exact curve, and covers all of its allowed part
    covered = 0
    for omega in (0.628, 1.25, 2.5, 5.0):
        exact_line = _line(ax, f'w = {omega:g} rad/s')
        k = np.asarray(exact_line.get_xdata())
        exact = np.array([sine_force_error_amplitude(PLANT, PID.scaled(x), omega, 0.01)
                          for x in k])
        allowed = (exact <= 3.0) & (k < gm)
        match = [band for band in bands.values()
                 if np.array_equal(band[1], allowed)
                 and np.allclose(band[2][allowed], exact[allowed], rtol=1e-12)]
        assert len(match) == int(np.any(allowed)), omega
        covered += bool(match)
    assert covered == len(lines) == 4
    # w = 5 rad/s needs K_GM above about 3.4 to stay within 3 N
    k5 = [band for band in bands.values() if band[0][band[1]][0] > 3.0]
    assert len(k5) == 1 and 3.2 < k5[0][0][k5[0][1]][0] < 3.7


def test_fig13_marks_allowed_only_where_e_ss_is_within_e_max(paper_context):
    figure = report_figure('fig13_ramp_design.png', paper_context)
    ax = figure.axes[0]
    bound = stability_margins(PLANT, PD).gain_margin * PD.kp
    lines = _allowed_lines(ax)
    assert len(lines) == 4
    for line in lines:
        kp = np.asarray(line.get_xdata())
        error = np.asarray(line.get_ydata(), dtype=float)
        marked = np.isfinite(error)
        assert np.all(error[marked] <= 3.0) and np.all(kp[marked] < bound)
        # on an e_ss = M/Kp curve: M = e Kp is one of the plotted multiples of 0.00314
        rate = error[marked] * kp[marked]
        assert np.ptp(rate) < 1e-12
        assert rate[0] / 0.00314 == pytest.approx(round(rate[0] / 0.00314), rel=1e-9)


def test_step_and_trace_figures_draw_their_inputs():
    t = np.linspace(0.0, 1.0, 11)
    figure = plots.step_responses_figure([('PD', t, 50 * (1 - np.exp(-5 * t)))],
                                         setpoint=50.0, table=['PD OS 0 %'])
    np.testing.assert_allclose(_line(figure.axes[0], 'PD').get_ydata(),
                               50 * (1 - np.exp(-5 * t)))
    figure = plots.force_trace_figure(t, [('force', t * 2)], phases=[('a', 0.0, 0.5)])
    np.testing.assert_allclose(_line(figure.axes[0], 'force').get_ydata(), t * 2)


def test_markdown_tables_and_escaping():
    text = ('# Title\n\n| a | b |\n|---|:-:|\n| `x<y` | **1** |\n\n- item\n  wrapped\n'
            '- two\n\ntext <script>alert(1)</script>\nsame paragraph\n')
    out = markdown_to_html(text)
    assert re.search(r'<h3[^>]*>Title</h3>', out)
    assert '<th>a</th>' in out and '<td><code>x&lt;y</code></td>' in out
    assert '<strong>1</strong>' in out
    assert re.search(r'<li>item\s+wrapped</li>\s*<li>two</li>', out)
    # raw HTML is escaped, and a wrapped line stays in its paragraph
    assert '<script>' not in out and '&lt;script&gt;' in out
    assert re.search(r'<p>text &lt;script&gt;alert\(1\)&lt;/script&gt;\s+same paragraph</p>', out)
    assert '---' not in out


def _source_list_items(text):
    """List items of a Markdown file, continuation lines joined, markup stripped."""
    items, current = [], None
    for line in text.splitlines():
        if line.startswith('- '):
            current = [line[2:]]
            items.append(current)
        elif current is not None and line.startswith('  ') and line.strip():
            current.append(line.strip())
        else:
            current = None
    return [' '.join(' '.join(parts).replace('**', '').replace('`', '').split())
            for parts in items]


def test_report_page_in_a_browser_keeps_wrapped_items_whole(report_dir):
    out, index = report_dir
    dom = dump_dom(index)
    texts = element_texts(dom)
    items = [text for tag, text in texts if tag == 'li']
    paragraphs = [text for tag, text in texts if tag == 'p']
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, 'docs', 'reproduction.md'), encoding='utf-8') as stream:
        source = stream.read()
    expected = _source_list_items(source)
    wrapped = [item for item in expected if len(item) > 100]
    assert len(expected) >= 10 and len(wrapped) >= 5
    for item in expected:
        # the text of each list item, wrapped over several source lines, is one element
        assert items.count(item) == 1, item[:80]
        assert not any(p and p != item and p in item for p in paragraphs), item[:80]
    # the sections that used to fall apart are whole, and every table row is a row
    headings = [text for tag, text in texts if tag in ('h3', 'h4')]
    assert 'Slips in the paper' in headings and 'How the numbers are computed' in headings
    rows = [line for line in source.splitlines() if line.startswith('| ')]
    assert dom.count('<tr>') >= len(rows)
    # e.g. the first slip, two source lines: one <li> from its first word to its last
    slip = [text for text in items if text.startswith('Fig. 15: the marker')]
    assert len(slip) == 1 and slip[0].endswith('like its exact margin 3.58.')


@pytest.fixture(scope='module')
def report_dir(tmp_path_factory):
    """``forcectl report --out DIR --no-tuning --json`` run in-process."""
    out = tmp_path_factory.mktemp('report')
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        status = main(['report', '--out', str(out), '--no-tuning', '--json'])
    assert status == 0
    document = json.loads(stdout.getvalue())
    assert os.path.samefile(document['out'], out)
    return out, document['index']


def test_report_writes_every_figure_and_links_it(report_dir):
    out, index = report_dir
    page = open(index, encoding='utf-8').read()
    linked = set(re.findall(r'<img src="([^"]+\.png)"', page))
    assert linked == {name for name, _ in FIGURES}
    for name in linked:
        with open(os.path.join(out, name), 'rb') as stream:
            assert stream.read(8) == PNG, name
        assert os.path.getsize(os.path.join(out, name)) > 10_000, name


def test_report_shows_the_numbers(report_dir):
    _, index = report_dir
    page = html.unescape(open(index, encoding='utf-8').read())
    for text in ('Analysis of the configured loop', 'Design', 'Simulation checks',
                 'Reproduction of the paper', 'Tuning of Table 1'):
        assert text in page, text
    # GM of the PD (3.581, 11.08 dB) and e_ss = 0.00314/0.004211 = 0.7457 N.
    assert '3.581' in page and '11.08' in page and '0.7457' in page


def test_computed_reproduction_rows_hold_the_papers_numbers():
    from forcectl_ros.tools.report import reproduction_rows

    rows = {quantity: (paper, ours) for quantity, paper, ours, _ in reproduction_rows(PLANT)}
    paper, ours = rows['PD gain margin [dB]']
    assert (paper, ours) == (11.1, pytest.approx(11.08, abs=0.01))
    assert rows['PID gain margin [dB]'][1] == pytest.approx(15.97, abs=0.01)
    assert rows['e_ss for M = 0.00314 (Fig. 9) [N]'][1] == pytest.approx(0.7457, abs=1e-4)
    assert rows['e_ss for 4M, Kp = 0.013 (Fig. 14) [N]'][1] == pytest.approx(0.9662, abs=1e-3)
    assert rows['PD overshoot (Table 1) [%]'][1] == pytest.approx(14.4, abs=0.5)
    assert rows['root locus gain for zeta = 0.7 (Fig. 15)'][1] == pytest.approx(0.231, abs=0.01)
    v_max = rows['v_max ramp, Kp = 0.005, e_max = 3 N (Fig. 20) [m/s]'][1]
    assert v_max == pytest.approx(3.0 * 0.005 / 0.314, rel=1e-6)
