"""Speed-maximising design: constraints, optimality against known feasible points, the check."""

import itertools
import json
import math

import pytest

from forcectl_ros.analysis.disturbance import ramp_peak_error
from forcectl_ros.analysis.margins import discrete_margins, stability_margins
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


def _feasible(params, gains):
    margins = stability_margins(plant_from_params(params), gains)
    return (margins.stable and margins.gain_margin >= params['design.min_gain_margin']
            and margins.phase_margin_deg >= params['design.min_phase_margin_deg'])


@pytest.fixture(scope='module')
def paper():
    # designed from the 'analysis' scope as the CLI may pass it: the check fills the rest
    params = _params()
    return params, design(resolve(PAPER_VALUES, scope='analysis'))


def test_paper_pd_meets_the_margins_and_one_binds(paper):
    params, result = paper
    margins = stability_margins(plant_from_params(params), result.gains)
    assert margins.stable
    assert margins.gain_margin >= 2.0 * (1.0 - 0.01)
    assert margins.phase_margin_deg >= 45.0 * (1.0 - 0.01)
    gm_binds = margins.gain_margin <= 2.0 * 1.01
    pm_binds = margins.phase_margin_deg <= 45.0 * 1.01
    assert gm_binds or pm_binds
    # for the paper's plant the phase margin limits the PD (its GM is about 4)
    assert result.binding_constraint == 'phase_margin'
    assert pm_binds and not gm_binds
    assert result.margins == margins


def test_paper_pd_beats_table1_at_the_same_constraints(paper):
    params, result = paper
    # Table 1's PD is a known feasible point: GM 3.58 >= 2, PM 45.03 >= 45 deg
    assert _feasible(params, TABLE1_PD)
    table_v_max = _ramp_v_max(params, TABLE1_PD)
    assert table_v_max == pytest.approx(3.0 * 0.004211 / 0.314, rel=0.01)  # e_ss = M/Kp
    assert result.v_max > 1.5 * table_v_max
    # reference numbers of this design (measured): Kp 0.00719, Kd 0.000866, 0.0686 m/s
    assert result.v_max == pytest.approx(0.0686, rel=0.01)
    assert result.gains.kp == pytest.approx(0.00719, rel=0.02)
    assert result.gains.kd == pytest.approx(0.000866, rel=0.03)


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


def test_discrete_margins_are_reported_not_required(paper):
    params, result = paper
    plant = plant_from_params(params)
    expected = discrete_margins(plant, result.gains, params['control.rate'],
                                params['pid.derivative_on'])
    assert result.discrete == expected
    # sampling at 1 kHz costs about 0.8 deg at the binding 45 deg
    assert 44.0 < result.discrete.phase_margin_deg < result.margins.phase_margin_deg
    assert result.discrete_meets_constraints is (expected.gain_margin >= 2.0
                                                 and expected.phase_margin_deg >= 45.0)


def test_design_is_json(paper):
    _, result = paper
    document = json.loads(to_json(result.to_dict()))
    for key in ('gain_margin', 'gain_margin_db', 'phase_crossover_frequency',
                'phase_margin_deg', 'gain_crossover_frequency', 'stiffness_max', 'v_max',
                'binding_constraint', 'check'):
        assert key in document
    assert set(document['gains']) == {'kp', 'kd', 'ki'}
    assert {'gain_margin', 'phase_margin_deg'} <= set(document['discrete'])
    assert document['check']['passed'] is True
    assert document['v_max'] == pytest.approx(result.v_max)


def test_p_design_binds_the_phase_margin_below_pd():
    params = _params(**{'design.structure': 'P'})
    result = design(params)
    assert result.gains.kd == 0.0 and result.gains.ki == 0.0
    assert result.binding_constraint == 'phase_margin'
    assert result.margins.phase_margin_deg == pytest.approx(45.0, rel=0.01)
    # Table 1's P (PM 53 deg) is feasible and slower
    table_p = PidGains(0.002229)
    assert _feasible(params, table_p)
    assert result.v_max > _ramp_v_max(params, table_p)
    assert result.check.passed


def test_gain_margin_binds_when_it_is_strict(paper):
    # the PD optimum has GM 4.0: asking for 8 makes the gain margin the limit
    params = _params(**{'design.min_gain_margin': 8.0})
    result = design(params)
    assert result.binding_constraint in ('gain_margin', 'both')
    assert result.margins.gain_margin == pytest.approx(8.0, rel=0.01)
    assert result.margins.gain_margin >= 8.0 * 0.999
    assert result.margins.phase_margin_deg >= 45.0 * 0.999
    assert 0.01 < result.v_max < paper[1].v_max
    assert result.check.passed


def test_sine_design_uses_the_exact_amplitude():
    params = _params(**{'surface.profile': 'sine'})
    result = design(params)
    plant = plant_from_params(params)
    omega = sine_omega_max(plant, result.gains, 0.01, 3.0)
    assert result.v_max == pytest.approx(0.1 * omega / (2.0 * math.pi), rel=1e-9)
    assert result.objective == 'max_sine_frequency'
    assert result.margins.phase_margin_deg >= 45.0 * 0.99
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
     r'design with design\.min_gain_margin 50 '),
    ({'design.min_phase_margin_deg': 150.0},
     r'^design\.min_phase_margin_deg: no PD gains reach a phase margin of 150 deg$'),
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
