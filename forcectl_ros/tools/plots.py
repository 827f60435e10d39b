"""
Figures of the paper's analysis and design method (matplotlib, Agg, no pyplot).

Each function takes result objects or arrays from the core (and calls the core
for the curves it draws) and returns a :class:`matplotlib.figure.Figure`;
:func:`save_figure` writes it.  No control quantity is computed here beyond
calling :mod:`forcectl_ros.analysis.disturbance`, :mod:`forcectl_ros.analysis.model` and the other
core modules: this module only draws.
"""

import math
import os

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = [
    'adaptation_figure',
    'adaptation_runs',
    'new_figure',
    'save_figure',
    'ramp_design_figure',
    'sine_design_figure',
    'bode_figure',
    'root_locus_zoom',
    'root_locus_figure',
    'step_responses_figure',
    'simulation_figure',
    'force_trace_figure',
    'identification_figure',
]

_ALLOWED = 'tab:green'   # colour of the allowed part of a design curve

_COLORS = ('tab:blue', 'tab:orange', 'tab:green', 'tab:red', 'tab:purple', 'tab:brown',
           'tab:pink', 'tab:olive', 'tab:cyan', 'tab:gray')


def new_figure(rows=1, cols=1, *, size=(7.0, 4.5), sharex=False, height_ratios=None,
               margins=None):
    """
    Return ``(figure, axes)`` on an Agg canvas (no pyplot, no global state).

    Parameters
    ----------
    rows, cols : int
        Subplot grid.
    size : tuple of float
        Figure size [inch].
    sharex : bool
        Share the x axis between the subplots.
    height_ratios : sequence of float, optional
        Relative heights of the rows.
    margins : dict, optional
        ``subplots_adjust`` fractions (``left``, ``right``, ``bottom``, ``top``, ``hspace``)
        over the defaults; fixed margins draw several times faster than a layout engine.
    """
    figure = Figure(figsize=size)
    FigureCanvasAgg(figure)
    kwargs = {'gridspec_kw': {'height_ratios': height_ratios}} if height_ratios else {}
    axes = figure.subplots(rows, cols, sharex=sharex, squeeze=False, **kwargs)
    layout = {'left': 0.75 / size[0], 'right': 1.0 - 0.2 / size[0], 'bottom': 0.55 / size[1],
              'top': 1.0 - 0.4 / size[1], 'hspace': 0.3}
    layout.update(margins or {})
    figure.subplots_adjust(**layout)
    return figure, axes


def save_figure(figure, path, *, dpi=110):
    """
    Save ``figure`` as PNG at ``path`` and return the path.

    Parent folders are created.
    """
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    figure.savefig(path, dpi=dpi)
    return path


def _label_multiple(factor, symbol):
    if factor == 1:
        return symbol
    text = f'{factor:g}'
    return f'{text}{symbol}'


def _allowed_underlay(ax, x, curves, limit, x_limit, label):
    """
    Underlay in green the part of each curve that is allowed: ``y <= limit``, ``x < x_limit``.

    Only points of the curves are marked (a band along each curve), never the area
    around them, so nothing is shown allowed where the error is above the limit.
    """
    x = np.asarray(x, dtype=float)
    first = True
    for values in curves:
        values = np.asarray(values, dtype=float)
        allowed = np.isfinite(values) & (values <= limit) & (x < x_limit)
        if np.any(allowed):
            ax.plot(x, np.where(allowed, values, np.nan), color=_ALLOWED, linewidth=7.0,
                    alpha=0.3, solid_capstyle='butt', zorder=1,
                    label=label if first else '_allowed')
            first = False


def ramp_design_figure(gains, rates, *, e_max=None, kp_bounds=(), kp_selected=None,
                       kp_range=None, rate_labels=None, title=None, y_max=None):
    """
    Draw ramp steady-state error ``e_ss`` against ``Kp`` for several ramp rates ``M``.

    The paper's Figs. 5, 6, 7, 13 and 20: ``e_ss = M/Kp`` curves (computed by
    :func:`forcectl_ros.analysis.disturbance.ramp_steady_state_error`), the gain-margin bound(s)
    on ``Kp`` and, with ``e_max``, the acceptable region ``e_ss <= e_max``,
    ``Kp <= bound``.

    Parameters
    ----------
    gains : PidGains
        The controller whose ``Kp`` is swept (``Kd``, ``Ki`` kept).
    rates : sequence of float
        Ramp rates ``M`` [m/s].
    e_max : float, optional
        Tolerated error [N]: a horizontal line, and the allowed part of every curve
        (``e_ss <= e_max`` and ``Kp`` below the first bound) underlaid in green.
    kp_bounds : sequence of (str, float)
        Labelled vertical lines, e.g. ``('K_GM,max Kp', 0.0152)`` [(m/s)/N]; the first
        closes the shaded region.
    kp_selected : float, optional
        A chosen ``Kp`` (Fig. 20's 0.005) drawn as a dotted line.
    kp_range : tuple of float, optional
        ``(kp_min, kp_max)`` [(m/s)/N]; default up to 1.15 times the largest bound.
    rate_labels : sequence of str, optional
        Legend labels of the curves (default ``M = ...``).
    title : str, optional
    y_max : float, optional
        Upper limit of the error axis [N].

    Returns
    -------
    matplotlib.figure.Figure
    """
    from ..analysis.disturbance import ramp_steady_state_error

    bounds = [(label, float(kp)) for label, kp in kp_bounds if math.isfinite(kp)]
    if kp_range is None:
        top = max([kp for _, kp in bounds] + [gains.kp * 4.0, kp_selected or 0.0]) * 1.15
        kp_range = (top / 60.0, top)
    kp_grid = np.linspace(kp_range[0], kp_range[1], 300)
    figure, axes = new_figure()
    ax = axes[0, 0]
    errors_all = []
    for index, rate in enumerate(rates):
        errors = np.array([ramp_steady_state_error(gains.with_kp(kp), rate) for kp in kp_grid])
        errors_all.append(errors)
        label = rate_labels[index] if rate_labels else f'M = {rate:.3g} m/s'
        ax.plot(kp_grid, errors, color=_COLORS[index % len(_COLORS)], label=label)
    if y_max is None:
        finite = np.concatenate([e[np.isfinite(e)] for e in errors_all]) if errors_all else []
        y_max = 2.5 * e_max if e_max else (np.percentile(finite, 80) if len(finite) else 1.0)
    for index, (label, kp) in enumerate(bounds):
        ax.axvline(kp, color='black', linestyle='-' if index == 0 else '-.', linewidth=1.4,
                   label=f'{label} = {kp:.4g}')
    if kp_selected is not None:
        ax.axvline(kp_selected, color='tab:gray', linestyle=':', linewidth=1.4,
                   label=f'selected Kp = {kp_selected:.4g}')
    if e_max is not None:
        ax.axhline(e_max, color='tab:red', linestyle='--', linewidth=1.2,
                   label=f'e_max = {e_max:g} N')
        _allowed_underlay(ax, kp_grid, errors_all, e_max,
                          bounds[0][1] if bounds else math.inf,
                          'allowed: e_ss <= e_max, Kp below the bound')
    ax.set_xlim(kp_range)
    ax.set_ylim(0.0, y_max)
    ax.set_xlabel('proportional gain Kp [(m/s)/N]')
    ax.set_ylabel('ramp steady-state force error e_ss [N]')
    ax.set_title(title or 'Steady-state error vs Kp for ramp surfaces (e_ss = M/Kp)')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize='small', loc='upper right')
    return figure


def sine_design_figure(plant, gains, cases, *, k_gm=None, e_max=None, k_gm_max=None,
                       k_gm_selected=None, title=None, log_y=True):
    """
    Draw the sinusoidal force-error amplitude against the control magnitude ``K_GM``.

    The paper's Figs. 16, 18 and 21: for each ``(omega, amplitude)`` case, the exact
    true-force error ``|K/(1+L(j w))| A`` (solid, with all gains scaled by ``K_GM``)
    and the paper's Eq. (6) approximation ``A/(|Gc||G|)`` (dashed), computed by
    :mod:`forcectl_ros.analysis.disturbance`.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
        The gains at ``K_GM = 1``.
    cases : sequence of (str, float, float)
        ``(label, omega [rad/s], amplitude [m])``.
    k_gm : array_like, optional
        Control magnitudes to sweep (default 0.1 .. 1.1 k_gm_max or 0.1 .. 7).
    e_max : float, optional
        Tolerated error [N]: a horizontal line, and the allowed part of every exact
        curve (``e <= e_max`` and ``K_GM`` below ``k_gm_max``) underlaid in green, so
        that nothing is marked allowed where the error is above ``e_max``.
    k_gm_max : float, optional
        Gain margin: the stability bound on ``K_GM`` (vertical line; beyond it the
        curves are shaded unstable).
    k_gm_selected : float, optional
        A chosen magnitude (Fig. 21's 1.5; dotted vertical line): the curve through
        its crossing with ``e_max`` is the fastest frequency the paper reads off.
    title : str, optional
    log_y : bool
        Logarithmic error axis.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from ..analysis.disturbance import sine_force_error_amplitude, sine_force_error_amplitude_paper

    if k_gm is None:
        top = 1.1 * k_gm_max if k_gm_max and math.isfinite(k_gm_max) else 7.0
        k_gm = np.linspace(0.1, top, 200)
    k_gm = np.asarray(k_gm, dtype=float)
    figure, axes = new_figure(size=(9.0, 4.5), margins={'right': 0.69})
    ax = axes[0, 0]
    lowest = math.inf
    allowed_curves = []
    for index, (label, omega, amplitude) in enumerate(cases):
        color = _COLORS[index % len(_COLORS)]
        exact = [sine_force_error_amplitude(plant, gains.scaled(k), omega, amplitude)
                 for k in k_gm]
        paper = [sine_force_error_amplitude_paper(plant, gains.scaled(k), omega, amplitude)
                 for k in k_gm]
        lowest = min(lowest, min(exact), min(paper))
        allowed_curves.append(np.asarray(exact))
        ax.plot(k_gm, exact, color=color, label=label)
        ax.plot(k_gm, paper, color=color, linestyle='--', linewidth=1.0)
    ax.plot([], [], color='tab:gray', label='exact |K/(1+K_GM L)| A')
    ax.plot([], [], color='tab:gray', linestyle='--', linewidth=1.0,
            label='Eq. (6): A/(K_GM |Gc||G|)')
    if e_max is not None:
        ax.axhline(e_max, color='tab:red', linestyle='-.', linewidth=1.2,
                   label=f'e_max = {e_max:g} N')
    if k_gm_max is not None and math.isfinite(k_gm_max):
        ax.axvline(k_gm_max, color='black', linewidth=1.4,
                   label=f'gain margin K_GM,max = {k_gm_max:.3g}')
    if k_gm_selected is not None:
        ax.axvline(k_gm_selected, color='tab:gray', linestyle=':', linewidth=1.4,
                   label=f'selected K_GM = {k_gm_selected:g}')
    if log_y:
        ax.set_yscale('log')
    bottom = 0.5 * lowest if log_y and lowest > 0.0 else 0.0
    ax.set_ylim(bottom=bottom)
    if k_gm_max is not None and math.isfinite(k_gm_max) and k_gm_max < k_gm[-1]:
        ax.axvspan(k_gm_max, k_gm[-1], color='tab:red', alpha=0.08,
                   label='unstable: K_GM > gain margin')
    if e_max is not None:
        limit = k_gm_max if k_gm_max is not None and math.isfinite(k_gm_max) else math.inf
        _allowed_underlay(ax, k_gm, allowed_curves, e_max, limit,
                          'allowed: e <= e_max, stable')
    ax.set_xlim(k_gm[0], k_gm[-1])
    ax.set_xlabel('control magnitude K_GM (all gains scaled) [-]')
    ax.set_ylabel('force error amplitude [N]')
    ax.set_title(title or 'Sinusoidal surface: force error vs control magnitude')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize='small', loc='upper left', bbox_to_anchor=(1.01, 1.0))
    return figure


def bode_figure(loops, *, omega=None, title=None):
    """
    Draw the Bode diagram of ``L(j w)`` (exact delay) with the margins marked (Fig. 11).

    Parameters
    ----------
    loops : sequence of (str, Plant, PidGains, Margins)
        Each loop's label, model and its :func:`forcectl_ros.analysis.margins.stability_margins`.
    omega : array_like, optional
        Frequencies [rad/s] (default 0.1 .. 1000 rad/s, log-spaced).
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    from ..analysis.model import loop_response

    omega = np.logspace(-1, 2.7, 2000) if omega is None else np.asarray(omega, dtype=float)
    figure, axes = new_figure(2, 1, size=(7.0, 6.0), sharex=True, margins={'hspace': 0.08})
    ax_mag, ax_phase = axes[0, 0], axes[1, 0]
    for index, (label, plant, gains, margins) in enumerate(loops):
        color = _COLORS[index % len(_COLORS)]
        response = loop_response(plant, gains, omega)
        magnitude_db = 20.0 * np.log10(np.abs(response))
        phase_deg = np.degrees(np.unwrap(np.angle(response)))
        # Put the low-frequency phase on the branch near -90 .. -180 deg.
        phase_deg -= 360.0 * np.round((phase_deg[0] + 135.0) / 360.0)
        summary = (f'{label}: GM {margins.gain_margin_db:.1f} dB ({margins.gain_margin:.2f}), '
                   f'PM {margins.phase_margin_deg:.1f} deg')
        ax_mag.semilogx(omega, magnitude_db, color=color, label=summary)
        ax_phase.semilogx(omega, phase_deg, color=color, label=label)
        w_pc = margins.phase_crossover_frequency
        if math.isfinite(margins.gain_margin) and math.isfinite(w_pc):
            at_pc = 20.0 * np.log10(abs(loop_response(plant, gains, w_pc)))
            ax_mag.annotate('', xy=(w_pc, 0.0), xytext=(w_pc, at_pc),
                            arrowprops={'arrowstyle': '->', 'color': color, 'linewidth': 1.5})
            ax_mag.plot([w_pc], [at_pc], 'o', color=color, markersize=4)
            ax_phase.plot([w_pc], [np.interp(w_pc, omega, phase_deg)], 'o', color=color,
                          markersize=4)
        w_gc = margins.gain_crossover_frequency
        if math.isfinite(margins.phase_margin_deg) and math.isfinite(w_gc):
            phase_gc = np.interp(w_gc, omega, phase_deg)
            base = phase_gc - margins.phase_margin_deg
            ax_phase.annotate('', xy=(w_gc, phase_gc), xytext=(w_gc, base),
                              arrowprops={'arrowstyle': '<-', 'color': color,
                                          'linewidth': 1.5})
            ax_mag.plot([w_gc], [0.0], 's', color=color, markersize=4)
    ax_mag.axhline(0.0, color='black', linewidth=0.8)
    ax_phase.axhline(-180.0, color='black', linewidth=0.8, linestyle='--')
    ax_mag.set_ylabel('|L(jw)| [dB]')
    ax_phase.set_ylabel('phase of L(jw) [deg]')
    ax_phase.set_xlabel('angular frequency w [rad/s]')
    ax_mag.set_title(title or 'Open loop L(jw) with the exact delay: margins')
    ax_phase.set_ylim(-360.0, 0.0)
    ax_phase.set_yticks(np.arange(-360.0, 1.0, 45.0))
    ax_mag.set_ylim(-60.0, max(ax_mag.get_ylim()[1], 10.0))
    ax_phase.set_xlim(omega[0], omega[-1])
    ax_phase.text(0.99, 0.97, 'arrows: gain margin (top) at the phase crossover, phase '
                  'margin (bottom) at the gain crossover', transform=ax_phase.transAxes,
                  ha='right', va='top', fontsize='x-small')
    for ax in (ax_mag, ax_phase):
        ax.grid(True, which='both', alpha=0.3)
        ax.legend(fontsize='small', loc='lower left')
    return figure


def root_locus_zoom(crossing_frequency, open_loop_poles=(), *, margin=1.3):
    """
    Return ``(real_min, real_max, imag_max)`` of a zoom that shows the axis crossing.

    The zoom spans ``margin`` times the imaginary-axis crossing frequency (40 rad/s
    if there is none), the slow open-loop poles inside that span, and a strip right
    of the imaginary axis so the branches are seen leaving the left half plane.

    Parameters
    ----------
    crossing_frequency : float
        Imaginary part of the pole on the imaginary axis at the critical gain
        (:attr:`forcectl_ros.analysis.rootlocus.RootLocusResult.critical_frequency`)
        [rad/s]; ``nan``/``inf`` if none.
    open_loop_poles : array_like of complex
        Poles at ``k = 0`` [rad/s]; those within the span are kept in view.
    margin : float
        Head room above the crossing [-], > 1.

    Returns
    -------
    tuple of float
        Axis limits [1/s], [1/s], [rad/s].
    """
    w_c = abs(float(crossing_frequency)) if crossing_frequency is not None else math.nan
    imag_max = margin * w_c if math.isfinite(w_c) and w_c > 0.0 else 40.0
    poles = np.asarray(open_loop_poles, dtype=complex).ravel()
    near = poles[np.abs(poles) <= imag_max]
    slowest = float(np.min(near.real)) if near.size else 0.0
    real_min = min(-0.6 * imag_max, 1.25 * slowest)
    return real_min, 0.25 * imag_max, imag_max


def root_locus_figure(branches, gain_values, *, marks=(), title=None, zoom=None,
                      crossing=None):
    """
    Draw the root locus of ``1 + k L(s)`` (Pade delay) with marked gains (Fig. 15).

    Parameters
    ----------
    branches : ndarray of complex, shape (n_gains, n_poles)
        Closed-loop poles for each gain of ``gain_values``, one continuous branch per
        column (:func:`forcectl_ros.analysis.rootlocus.root_locus`).
    gain_values : ndarray of float
        The multipliers ``k`` of the whole loop [-].
    marks : sequence of (str, ndarray of complex)
        Labelled pole sets, e.g. ``('k = 0.231 (zeta 0.7)', poles)``.
    title : str, optional
    zoom : tuple of float or 'auto', optional
        ``(real_min, real_max, imag_max)`` of a second, zoomed-in panel; ``'auto'``
        takes :func:`root_locus_zoom` of ``crossing`` (it shows the crossing).
    crossing : tuple of float, optional
        ``(critical gain k, crossing frequency [rad/s])``: the poles ``+-j w`` on the
        imaginary axis, marked and labelled in both panels.

    Returns
    -------
    matplotlib.figure.Figure
    """
    branches = np.asarray(branches)
    if isinstance(zoom, str):
        if zoom != 'auto':
            raise ValueError(f"zoom must be a tuple or 'auto' (got {zoom!r})")
        zoom = root_locus_zoom(crossing[1] if crossing else math.nan, branches[0])
    panels = 2 if zoom else 1
    figure, axes = new_figure(panels, 1, size=(7.0, 4.0 * panels),
                              margins={'hspace': 0.35} if zoom else None)
    markers = ('s', 'D', '^', 'v', 'P')
    for panel in range(panels):
        ax = axes[panel, 0]
        for column in range(branches.shape[1]):
            ax.plot(branches[:, column].real, branches[:, column].imag, '-',
                    color='tab:blue', linewidth=1.2,
                    label='closed-loop poles, k from 0 up' if column == 0 else None)
        ax.plot(branches[0].real, branches[0].imag, 'x', color='black', markersize=8,
                label=f'open-loop poles (k = {gain_values[0]:g})')
        for index, (label, poles) in enumerate(marks):
            poles = np.asarray(poles)
            ax.plot(poles.real, poles.imag, markers[index % len(markers)],
                    color=_COLORS[(index + 3) % len(_COLORS)], markersize=7,
                    markerfacecolor='none', markeredgewidth=1.6, label=label)
        if crossing is not None and math.isfinite(crossing[1]):
            k_c, w_c = crossing
            ax.plot([0.0, 0.0], [w_c, -w_c], '*', color='tab:red', markersize=11,
                    label=f'imaginary-axis crossing \u00b1{abs(w_c):.3g} rad/s at k = {k_c:.3g}')
            if panel == panels - 1:
                ax.annotate(f'\u00b1{abs(w_c):.3g} rad/s', xy=(0.0, abs(w_c)),
                            xytext=(8, 2), textcoords='offset points', color='tab:red',
                            fontsize='small')
        ax.axvline(0.0, color='black', linewidth=0.8)
        ax.axhline(0.0, color='black', linewidth=0.5)
        ax.set_xlabel('real part [1/s]')
        ax.set_ylabel('imaginary part [rad/s]')
        ax.grid(True, alpha=0.3)
        if panel == 1:
            real_min, real_max, imag_max = zoom
            ax.set_xlim(real_min, real_max)
            ax.set_ylim(-imag_max, imag_max)
            ax.set_title('zoom around the origin', fontsize='medium')
        else:
            ax.set_title(title or 'Root locus of 1 + k L(s) (2nd-order Pade delay)')
            ax.legend(fontsize='small', loc='center')
    return figure


def step_responses_figure(responses, *, setpoint=None, title=None, table=None):
    """
    Draw force step responses (Fig. 8: P, PD and PID of the measured force).

    Parameters
    ----------
    responses : sequence of (str, ndarray, ndarray)
        ``(label, t [s], force [N])``.
    setpoint : float, optional
        The step's final value [N] with a +-2 % band.
    title : str, optional
    table : sequence of str, optional
        Lines of text shown in the plot's corner (e.g. the metrics).

    Returns
    -------
    matplotlib.figure.Figure
    """
    figure, axes = new_figure()
    ax = axes[0, 0]
    for index, (label, t, y) in enumerate(responses):
        ax.plot(t, y, color=_COLORS[index % len(_COLORS)], label=label)
    if setpoint is not None:
        ax.axhline(setpoint, color='black', linewidth=0.8, linestyle='--',
                   label=f'f_d = {setpoint:g} N')
        ax.axhspan(0.98 * setpoint, 1.02 * setpoint, color='tab:gray', alpha=0.15,
                   label='+-2 % band')
    if table:
        ax.text(0.98, 0.05, '\n'.join(table), transform=ax.transAxes, ha='right', va='bottom',
                family='monospace', fontsize='small',
                bbox={'facecolor': 'white', 'alpha': 0.8, 'edgecolor': 'tab:gray'})
    ax.set_xlabel('time since the set-point step [s]')
    ax.set_ylabel('measured force [N]')
    ax.set_title(title or 'Step of the force set-point: measured force')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize='small', loc='center right')
    return figure


def simulation_figure(result, *, title=None):
    """
    Draw a :class:`forcectl_ros.runtime.simulation.SimulationResult`: forces and surface vs time.

    Parameters
    ----------
    result : SimulationResult
        Arrays ``t``, ``setpoint``, ``true_force``, ``measured_force``,
        ``filtered_force``, ``surface_x``.
    title : str, optional

    Returns
    -------
    matplotlib.figure.Figure
    """
    t = np.asarray(result.t)
    figure, axes = new_figure(2, 1, size=(9.0, 5.5), sharex=True, height_ratios=(3, 1),
                              margins={'right': 0.76, 'hspace': 0.08})
    ax, ax_surface = axes[0, 0], axes[1, 0]
    ax.plot(t, result.setpoint, color='black', linestyle='--', linewidth=1.0,
            label='set-point f_d')
    ax.plot(t, result.true_force, color='tab:blue', label='true contact force')
    ax.plot(t, result.measured_force, color='tab:orange', linewidth=0.9,
            label='measured (delayed)')
    ax.plot(t, result.filtered_force, color='tab:green', linewidth=0.9, label='filtered')
    ax.set_ylabel('normal force [N]')
    ax.set_title(title or 'Closed-loop simulation')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize='small', loc='upper left', bbox_to_anchor=(1.01, 1.0))
    ax_surface.plot(t, 1000.0 * np.asarray(result.surface_x), color='tab:brown',
                    label='surface x_d(y)\n(+ = toward the tool)')
    ax_surface.legend(fontsize='small', loc='upper left', bbox_to_anchor=(1.01, 1.0))
    ax_surface.set_ylabel('surface x_d [mm]')
    ax_surface.set_xlabel('time [s]')
    ax_surface.grid(True, alpha=0.3)
    return figure


def force_trace_figure(t, series, *, phases=(), title=None, ylabel='normal force [N]',
                       error=None, error_limit=None):
    """
    Draw recorded force traces against time with labelled phases (the demo's plot).

    Parameters
    ----------
    t : array_like
        Time [s].
    series : sequence of (str, array_like)
        ``(label, values)`` on the same time base.
    phases : sequence of (str, float, float)
        ``(label, t_start, t_end)`` shaded in alternating colours.
    title : str, optional
    ylabel : str
    error : (str, array_like), optional
        A force error on the same time base, drawn in a lower panel [N].
    error_limit : float, optional
        Half range of the error axis [N].

    Returns
    -------
    matplotlib.figure.Figure
    """
    rows = 2 if error is not None else 1
    height = 6.5 if rows == 2 else 4.8
    figure, axes = new_figure(rows, 1, size=(10.0, height), sharex=True,
                              height_ratios=(3, 2) if rows == 2 else None,
                              margins={'top': 1.0 - 0.75 / height, 'hspace': 0.08})
    ax = axes[0, 0]
    panels = [axes[i, 0] for i in range(rows)]
    for index, (label, start, end) in enumerate(phases):
        for panel in panels:
            panel.axvspan(start, end, color=_COLORS[index % len(_COLORS)], alpha=0.08)
        ax.text((start + end) / 2.0, 1.005 + 0.045 * (index % 2), label,
                transform=ax.get_xaxis_transform(), ha='center', va='bottom',
                fontsize='small')
    styles = ('-', '-', '--', ':')
    for index, (label, values) in enumerate(series):
        ax.plot(t, values, linestyle=styles[index % len(styles)],
                linewidth=1.0 if index else 1.3, label=label)
    ax.set_ylabel(ylabel)
    ax.set_title(title or 'Force vs time', pad=26)
    ax.legend(fontsize='small', loc='lower right')
    if error is not None:
        label, values = error
        ax_error = panels[1]
        ax_error.plot(t, values, color='tab:red', linewidth=1.0, label=label)
        ax_error.axhline(0.0, color='black', linewidth=0.8)
        if error_limit is not None:
            ax_error.set_ylim(-error_limit, error_limit)
        ax_error.set_ylabel('force error [N]')
        ax_error.legend(fontsize='small', loc='lower right')
    panels[-1].set_xlabel('time [s]')
    for panel in panels:
        panel.grid(True, alpha=0.3)
    return figure


def identification_figure(fit, *, title=None, window=None):
    """
    Draw an identification: measured against fitted force, and the residual.

    Parameters
    ----------
    fit : forcectl_ros.analysis.identification.Identification
        ``t``, ``measured`` and ``fitted`` (``nan`` where a sample was excluded) and the
        identified values for the legend.
    title : str, optional
    window : (float, float), optional
        Time span to show [s] (default: all).

    Returns
    -------
    matplotlib.figure.Figure
    """
    t = np.asarray(fit.t, dtype=float)
    measured = np.asarray(fit.measured, dtype=float)
    fitted = np.asarray(fit.fitted, dtype=float)
    if window is not None:
        keep = (t >= window[0]) & (t <= window[1])
        t, measured, fitted = t[keep], measured[keep], fitted[keep]
    figure, axes = new_figure(2, 1, size=(9.0, 5.5), sharex=True, height_ratios=(3, 1),
                              margins={'right': 0.74, 'hspace': 0.08})
    ax, ax_res = axes[0, 0], axes[1, 0]
    ax.plot(t, measured, color='tab:orange', linewidth=0.8, label='measured (raw sensor)')
    if fit.excited or np.any(np.isfinite(fitted)):
        label = (f'fitted: K = {fit.stiffness:.5g} N/m\nT = {1e3 * fit.delay:.3g} ms, '
                 f'tau = {1e3 * fit.robot_time_constant:.3g} ms')
        ax.plot(t, fitted, color='tab:blue', linewidth=1.1, label=label)
    ax.set_ylabel('normal force [N]')
    verdict = 'excited' if fit.excited else fit.reason
    ax.set_title(title or f'Identification: measured vs fitted force ({verdict})')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize='small', loc='upper left', bbox_to_anchor=(1.01, 1.0))
    ax_res.plot(t, measured - fitted, color='tab:gray', linewidth=0.7,
                label=f'residual\nRMS {fit.rms:.3g} N\n({fit.rms_percent:.2g} % of range)')
    ax_res.set_ylabel('residual [N]')
    ax_res.set_xlabel('time [s]')
    ax_res.grid(True, alpha=0.3)
    ax_res.legend(fontsize='small', loc='upper left', bbox_to_anchor=(1.01, 1.0))
    return figure


def adaptation_figure(runs, *, title=None, window=None):
    """
    Draw runs of the stiffness adaptation side by side: force, stiffness, gain scale.

    Parameters
    ----------
    runs : sequence of dict
        One column each, keys ``label`` (e.g. ``'off'``), ``t`` [s], ``force`` (true
        contact force [N]), ``setpoint`` [N], ``true_stiffness`` [N/m] (or ``None``),
        ``estimate`` (``K_hat`` [N/m], ``None`` or all ``nan`` when off), ``scale`` (gain
        scale [-]) and ``marks`` (``(time, text)``: a fault, a warning), all on ``t``.
    title : str, optional
    window : (float, float), optional
        Time range shown [s].

    Returns
    -------
    matplotlib.figure.Figure
    """
    cols = max(1, len(runs))
    figure, axes = new_figure(3, cols, size=(4.2 * cols + 0.8, 7.2), sharex='col',
                              height_ratios=(3, 2, 1.4),
                              margins={'left': 0.9 / (4.2 * cols + 0.8), 'hspace': 0.1,
                                       'wspace': 0.25, 'top': 1.0 - 0.75 / 7.2})
    for col, run in enumerate(runs):
        t = np.asarray(run['t'], dtype=float)
        ax_force, ax_k, ax_s = axes[0, col], axes[1, col], axes[2, col]
        ax_force.plot(t, run['force'], color='tab:blue', linewidth=0.9, label='true force')
        ax_force.axhline(run['setpoint'], color='black', linestyle='--', linewidth=0.8,
                         label='f_d')
        band = 0.05 * run['setpoint']
        ax_force.axhspan(run['setpoint'] - band, run['setpoint'] + band, color='tab:green',
                         alpha=0.12, label='f_d +- 5 %')
        ax_force.set_title(run['label'], fontsize='medium')
        if run.get('true_stiffness') is not None:
            ax_k.plot(t, np.asarray(run['true_stiffness']) / 1000.0, color='black',
                      linewidth=1.0, label='true K')
        estimate = run.get('estimate')
        if estimate is not None and np.any(np.isfinite(estimate)):
            ax_k.plot(t, np.asarray(estimate) / 1000.0, color='tab:orange', linewidth=1.2,
                      label='estimate K_hat')
        scale = run.get('scale')
        if scale is not None:
            ax_s.plot(t, scale, color='tab:purple', linewidth=1.2, label='gain scale')
        speed = run.get('speed')
        if speed is not None:
            ax_s.plot(t, speed, color='tab:green', linewidth=1.0, linestyle='--',
                      label='speed / task speed')
            ax_s.legend(fontsize='x-small', loc='lower right')
        ax_s.set_ylim(0.0, 1.1 * max(1.0, float(np.nanmax(scale)) if scale is not None
                                     and len(scale) else 1.0))
        for time, text in run.get('marks', ()):
            for panel in (ax_force, ax_k, ax_s):
                panel.axvline(time, color='tab:red', linewidth=0.8, linestyle=':')
            ax_force.text(time, 0.02, ' ' + text, transform=ax_force.get_xaxis_transform(),
                          rotation=90, va='bottom', ha='left', fontsize='x-small',
                          color='tab:red')
        for panel in (ax_force, ax_k, ax_s):
            panel.grid(True, alpha=0.3)
            if window is not None:
                panel.set_xlim(*window)
        ax_s.set_xlabel('time [s]')
        if col == 0:
            ax_force.set_ylabel('normal force [N]')
            ax_k.set_ylabel('stiffness [kN/m]')
            ax_s.set_ylabel('gain scale [-]')
            ax_force.legend(fontsize='x-small', loc='upper left')
            ax_k.legend(fontsize='x-small', loc='upper left')
    forces = [np.asarray(run['force'], dtype=float) for run in runs]
    if forces:
        low = min(float(np.nanmin(f)) for f in forces)
        high = max(float(np.nanmax(f)) for f in forces)
        pad = 0.05 * max(high - low, 1.0)
        for col in range(cols):
            axes[0, col].set_ylim(low - pad, high + pad)
    figure.suptitle(title or 'Stiffness adaptation', fontsize='medium')
    return figure


def adaptation_runs(results):
    """
    Turn ``{mode: SimulationResult}`` into the ``runs`` of :func:`adaptation_figure`.

    The marks are the first supervisor fault and the first ``low_margin`` or observer
    warning of the adaptation.  A run whose tool slowed down (``adapt.scale_speed``) also
    gets its tangential speed over the task speed (the run's highest).
    """
    runs = []
    for mode, result in results.items():
        marks = []
        for time, fault in zip(result.t, result.fault):
            if fault:
                marks.append((float(time), f'fault {fault}'))
                break
        warnings = [e for e in result.adaptation_events if e.kind in ('low_margin', 'observer')]
        if warnings:
            marks.append((warnings[0].time, 'WARN ' + ('low margin' if warnings[0].kind ==
                                                       'low_margin' else 'ringing')))
        tangential = np.asarray(result.tangential_command, dtype=float)
        task = float(np.max(tangential)) if tangential.size else 0.0
        speed = None
        if task > 0.0 and result.adaptation is not None and \
                result.adaptation.speed_factor < 1.0 - 1e-9:
            speed = tangential / task
        runs.append({'label': f'adapt.mode: {mode}', 't': result.t,
                     'force': result.true_force, 'setpoint': float(result.setpoint[-1]),
                     'true_stiffness': result.true_stiffness,
                     'estimate': result.stiffness_estimate, 'scale': result.gain_scale,
                     'speed': speed, 'marks': marks})
    return runs
