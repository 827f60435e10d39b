"""
Speed-maximising design: constraints, optimality against known feasible points, the check.

The constraints are the margins of the loop sampled at ``control.rate`` (the law as it
runs); the continuous exact-delay margins are reported beside them.
"""

import itertools
import json
import math
import re

import pytest

from forcectl_ros.analysis.disturbance import ramp_peak_error
from forcectl_ros.analysis.margins import (
    discrete_margins,
    hold_approximation_margins,
    stability_margins,
)
from forcectl_ros.analysis.model import PidGains, plant_from_params
from forcectl_ros.analysis.speed import sine_omega_max
from forcectl_ros.base.errors import InfeasibleDesignError, ParameterError
from forcectl_ros.base.jsonio import to_json
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.design.speed_design import CHECK_TOLERANCE, design

PAPER_VALUES = load_params_file(default_params_path())
TABLE1_PD = PidGains(0.004211, 0.001111)


def _params(**changes):
    values = dict(PAPER_VALUES)
    values.update(changes)
    return resolve(values)


def _ramp_v_max(params, gains):
    """Independent ramp speed limit: e_max / (slope * peak error per unit ramp rate)."""
    plant = plant_from_params(params)
    unit = ramp_peak_error(plant, gains, 1.0)
    return params['task.max_force_error'] / (params['surface.slope'] * unit)


def _sampled(params, gains):
    return discrete_margins(plant_from_params(params), gains, params['control.rate'],
                            params['pid.derivative_on'])


def _meets(params, margins):
    return (margins.stable and margins.gain_margin >= params['design.min_gain_margin']
            and margins.phase_margin_deg >= params['design.min_phase_margin_deg'])


def _feasible(params, gains):
    """Return whether the sampled loop meets both minima (the design's constraints)."""
    return _meets(params, _sampled(params, gains))


@pytest.fixture(scope='module')
def paper():
    # designed from the 'analysis' scope as the CLI may pass it: the check fills the rest
    params = _params()
    return params, design(resolve(PAPER_VALUES, scope='analysis'))


def test_paper_pd_meets_the_sampled_margins_and_one_binds(paper):
    params, result = paper
    sampled = _sampled(params, result.gains)
    # met exactly (no tolerance) on the loop that runs, sampled at 1 kHz
    assert sampled.stable
    assert sampled.gain_margin >= 2.0 and sampled.phase_margin_deg >= 45.0
    assert result.discrete == sampled and result.discrete_meets_constraints is True
    # for the paper's plant the phase margin limits the PD (its sampled GM is about 3.9)
    assert result.binding_constraint == 'phase_margin'
    assert sampled.phase_margin_deg <= 45.0 * 1.0001
    assert sampled.gain_margin > 2.0 * 1.5
    # second method: the textbook hold approximation e^(-jwTs/2) gives the same phase margin
    approximate = hold_approximation_margins(plant_from_params(params), result.gains, 1000.0)
    assert approximate.phase_margin_deg == pytest.approx(45.0, abs=0.1)
    # the continuous margins are reported (higher: sampling costs phase)
    continuous = stability_margins(plant_from_params(params), result.gains)
    assert result.margins == continuous
    assert continuous.phase_margin_deg > sampled.phase_margin_deg + 0.5
    assert result.continuous_meets_constraints is True


def test_paper_pd_beats_table1_which_misses_45_deg_sampled(paper):
    params, result = paper
    # Table 1's PD meets the paper's 45 deg only on the continuous model: 45.03 deg, and
    # 44.08 deg on the loop sampled at 1 kHz
    assert _meets(params, stability_margins(plant_from_params(params), TABLE1_PD))
    assert not _feasible(params, TABLE1_PD)
    assert _sampled(params, TABLE1_PD).phase_margin_deg == pytest.approx(44.08, abs=0.01)
    table_v_max = _ramp_v_max(params, TABLE1_PD)
    assert table_v_max == pytest.approx(3.0 * 0.004211 / 0.314, rel=0.01)  # e_ss = M/Kp
    assert result.v_max > 1.5 * table_v_max
    # reference numbers of this design (measured): Kp 0.00708, Kd 0.000841, 0.0676 m/s;
    # with the continuous margins as constraints it was Kp 0.00719, Kd 0.000866, 0.0686 m/s
    assert result.v_max == pytest.approx(0.0676, rel=0.01)
    assert result.gains.kp == pytest.approx(0.00708, rel=0.02)
    assert result.gains.kd == pytest.approx(0.000841, rel=0.03)


def test_reported_v_max_is_the_disturbance_model(paper):
    params, result = paper
    assert result.v_max == pytest.approx(_ramp_v_max(params, result.gains), rel=1e-9)
    # the worst error is both the steady state M/Kp and the onset peak: they balance
    plant = plant_from_params(params)
    assert ramp_peak_error(plant, result.gains, 1.0) == pytest.approx(
        1.0 / result.gains.kp, rel=0.01)


def test_paper_pd_is_locally_optimal(paper):
    params, result = paper
    gains = result.gains
    better = []
    for fp, fd in itertools.product((0.98, 1.0, 1.02), repeat=2):
        if (fp, fd) == (1.0, 1.0):
            continue
        candidate = PidGains(gains.kp * fp, gains.kd * fd)
        if _feasible(params, candidate):
            v_max = _ramp_v_max(params, candidate)
            if v_max > result.v_max * 1.002:
                better.append((fp, fd, v_max))
    assert better == []


def test_paper_pd_check_simulates_e_max_at_v_max(paper):
    params, result = paper
    check = result.check
    assert check.scenario == 'surface' and check.metric == 'peak_error'
    assert check.tangential_velocity == pytest.approx(result.v_max)
    assert check.stable and check.passed
    assert check.max_force_error == 3.0
    # the sampled nonlinear loop at v_max errs by e_max to within the stated tolerance
    assert abs(check.simulated_error - 3.0) <= CHECK_TOLERANCE * 3.0
    assert check.predicted_error == pytest.approx(3.0, rel=1e-6)


def test_the_constraints_follow_the_law_as_it_runs():
    # a derivative filter and a slower rate change the sampled loop, and so the design
    params = _params(**{'control.rate': 250.0, 'pid.derivative_filter_time_constant': 0.002})
    result = design(params)
    plant = plant_from_params(params)
    expected = discrete_margins(plant, result.gains, 250.0, 'error',
                                derivative_filter_time_constant=0.002)
    assert result.discrete == expected and result.rate == 250.0
    assert expected.stable and expected.gain_margin >= 2.0
    assert expected.phase_margin_deg >= 45.0
    assert expected.phase_margin_deg == pytest.approx(45.0, abs=0.05)
    # the same gains sampled at 1 kHz without the filter would have more phase
    assert discrete_margins(plant, result.gains, 1000.0).phase_margin_deg > 46.0


def test_design_is_json(paper):
    _, result = paper
    document = json.loads(to_json(result.to_dict()))
    for key in ('gain_margin', 'gain_margin_db', 'phase_crossover_frequency',
                'phase_margin_deg', 'gain_crossover_frequency', 'stiffness_max', 'v_max',
                'binding_constraint', 'check'):
        assert key in document
    assert set(document['gains']) == {'kp', 'kd', 'ki'}
    assert {'gain_margin', 'phase_margin_deg', 'rate', 'stable', 'gain_margin_db',
            'phase_crossover_frequency', 'gain_crossover_frequency'} <= set(document['discrete'])
    assert document['discrete']['rate'] == 1000.0
    assert document['discrete_meets_constraints'] is True
    assert document['continuous_meets_constraints'] is True
    assert document['check']['passed'] is True
    assert document['v_max'] == pytest.approx(result.v_max)


def test_p_design_binds_the_phase_margin_below_pd():
    params = _params(**{'design.structure': 'P'})
    result = design(params)
    assert result.gains.kd == 0.0 and result.gains.ki == 0.0
    assert result.binding_constraint == 'phase_margin'
    assert result.discrete.phase_margin_deg == pytest.approx(45.0, rel=0.01)
    assert result.discrete.phase_margin_deg >= 45.0
    # Table 1's P (PM 53 deg) is feasible and slower
    table_p = PidGains(0.002229)
    assert _feasible(params, table_p)
    assert result.v_max > _ramp_v_max(params, table_p)
    assert result.check.passed


def test_gain_margin_binds_when_it_is_strict(paper):
    # the PD optimum has a sampled GM of 3.9: asking for 8 makes the gain margin the limit
    params = _params(**{'design.min_gain_margin': 8.0})
    result = design(params)
    assert result.binding_constraint in ('gain_margin', 'both')
    assert result.discrete.gain_margin == pytest.approx(8.0, rel=0.01)
    assert result.discrete.gain_margin >= 8.0
    assert result.discrete.phase_margin_deg >= 45.0
    assert result.margins.gain_margin > result.discrete.gain_margin  # continuous: reported
    assert 0.01 < result.v_max < paper[1].v_max
    assert result.check.passed


def test_sine_design_uses_the_exact_amplitude():
    params = _params(**{'surface.profile': 'sine'})
    result = design(params)
    plant = plant_from_params(params)
    omega = sine_omega_max(plant, result.gains, 0.01, 3.0)
    assert result.v_max == pytest.approx(0.1 * omega / (2.0 * math.pi), rel=1e-9)
    assert result.objective == 'max_sine_frequency'
    assert _feasible(params, result.gains)
    # better than Table 1's PD on the same sine (paper Sec. 4.4 reads ~0.02 m/s for PID)
    table_omega = sine_omega_max(plant, TABLE1_PD, 0.01, 3.0)
    assert omega > table_omega
    check = result.check
    assert check.metric == 'error_amplitude' and check.passed
    assert abs(check.simulated_error - 3.0) <= CHECK_TOLERANCE * 3.0


def test_flat_surface_has_no_speed_limit():
    params = _params(**{'surface.profile': 'flat'})
    result = design(params)
    assert result.v_max == math.inf
    assert result.check.scenario == 'step' and result.check.passed
    assert abs(result.check.steady_state_error) <= 3.0
    assert json.loads(to_json(result.to_dict()))['v_max'] == 'inf'
    # the gains are those of the ramp design: the steepest unevenness it tolerates
    assert result.objective == 'min_ramp_error'


def test_pid_design_is_faster_than_pd(paper):
    _, pd = paper
    params = _params(**{'design.structure': 'PID'})
    result = design(params)
    assert result.gains.ki > 0.0 and result.gains.kd > 0.0
    assert _feasible(params, result.gains)
    assert result.v_max > pd.v_max
    assert result.check.passed


@pytest.mark.parametrize('changes, pattern', [
    ({'design.min_gain_margin': 50.0},
     r'^task\.tangential_velocity: 0\.01 m/s exceeds v_max = 0\.00\d+ m/s, the fastest PD '
     r'design with design\.min_gain_margin 50 and design\.min_phase_margin_deg 45 on the '
     r'loop sampled at 1000 Hz '),
    ({'design.min_phase_margin_deg': 150.0},
     r'^design\.min_phase_margin_deg: no PD gains reach a phase margin of 150 deg on the '
     r'loop sampled at 1000 Hz \(control\.rate\) \(best searched: \d+\.?\d* deg\)$'),
    # faster than the sampled constraints allow (0.0676 m/s), slower than the continuous
    # ones would (0.0686 m/s): no solution
    ({'task.tangential_velocity': 0.068},
     r'^task\.tangential_velocity: 0\.068 m/s exceeds v_max = 0\.067\d+ m/s, .* on the '
     r'loop sampled at 1000 Hz keeping the force error within 3 N \(phase_margin binding\)$'),
])
def test_infeasible_designs_name_the_constraint(changes, pattern):
    with pytest.raises(InfeasibleDesignError, match=pattern):
        design(_params(**changes))


@pytest.mark.parametrize('key, value', [
    ('design.structure', 'PIDD'),
    ('task.max_force_error', math.nan),
    ('design.min_gain_margin', 0.5),
    ('design.min_phase_margin_deg', 180.0),
])
def test_bad_values_name_the_key(key, value):
    params = dict(_params())
    params[key] = value
    with pytest.raises(ParameterError, match=rf'^{key}: '):
        design(params)


def _cli(capsys, *argv):
    from forcectl_ros.tools.cli import main

    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _row(text, section, name, unit=''):
    """Return the value and unit of row ``name`` under the heading ``section``."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(section))
    for line in lines[start + 1:]:
        if not line.startswith('  '):
            break
        match = re.match(rf'^  {re.escape(name)}\s+(\S+)\s*(.*)$', line)
        if match and match.group(2).startswith(unit):
            return match.group(1), match.group(2)
    raise AssertionError(f'no row {name!r} [{unit}] under {section!r} in\n{text}')


def test_cli_text_shows_both_margins_of_both_loops(paper, capsys):
    params, result = paper
    status, out, err = _cli(capsys, 'design')
    assert status == 0, err
    sampled = 'sampled loop at 1000 Hz (control.rate): the constraints'
    continuous = "continuous loop, exact delay (the paper's model): reported"
    expected = {sampled: result.discrete, continuous: result.margins}
    for section, margins in expected.items():
        gm, gm_unit = _row(out, section, 'gain margin', '(min 2)')
        pm, pm_unit = _row(out, section, 'phase margin', 'deg')
        assert float(gm) == pytest.approx(margins.gain_margin, rel=1e-3)
        assert float(pm) == pytest.approx(margins.phase_margin_deg, rel=1e-3)
        assert pm_unit == 'deg (min 45)'
        assert _row(out, section, 'meets the constraints')[0] == 'yes'
    assert float(_row(out, sampled, 'phase margin', 'deg')[0]) >= 45.0


def test_cli_exits_1_when_the_sampled_constraints_cannot_be_met(capsys):
    # the continuous constraints would allow 0.0686 m/s: today's loop does not
    status, out, err = _cli(capsys, 'design', '--json', '--set',
                            'task.tangential_velocity=0.068')
    assert status == 1 and out == ''
    assert len(err.splitlines()) == 1
    assert err.startswith('forcectl: error: infeasible design: task.tangential_velocity: '
                          '0.068 m/s exceeds v_max = 0.067')
    assert 'on the loop sampled at 1000 Hz' in err


def test_cli_exits_1_when_the_check_fails(capsys):
    # a robot that accelerates at 0.05 m/s^2 cannot follow the linear design's command
    status, out, err = _cli(capsys, 'design', '--json', '--set',
                            'command.max_acceleration=0.05')
    assert status == 1
    document = json.loads(out)  # the document still says what happened
    assert document['check']['passed'] is False
    assert document['check']['simulated_error'] > 1.05 * 3.0
    assert re.fullmatch(r'forcectl: error: design check failed: the simulated peak error '
                        r'\d+(\.\d+)? N at 0\.067\d* m/s exceeds e_max 3 N by more than 5 %\n',
                        err)
