"""The ``forcectl`` command line: JSON contract against the paper, bad input, precedence."""

import csv
import json
import math
import os
import re
import subprocess
import sys

import pytest

from forcectl_ros.tools.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, 'config', 'paper.yaml')
FORCECTL = os.path.join(os.path.dirname(sys.executable), 'forcectl')

# Table 1 of the paper and the loop's verified exact-delay margins.
PD_GAIN_MARGIN = 3.581
PD_GAIN_MARGIN_DB = 11.08
PID_SET = ['--set', 'pid.kp=0.0053947', '--set', 'pid.kd=0.0005154', '--set', 'pid.ki=0.01411']


def _forcectl(*argv):
    command = [FORCECTL] if os.path.exists(FORCECTL) else [sys.executable, '-m',
                                                          'forcectl_ros.tools.cli']
    return subprocess.run(command + list(argv), cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def _run(capsys, *argv):
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.fixture(scope='module')
def analyze_pd():
    """``forcectl analyze --json`` of config/paper.yaml, run as the installed program."""
    result = _forcectl('analyze', '--json')
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_analyze_json_is_one_document_with_the_contract_keys(analyze_pd):
    for key in ('gain_margin', 'gain_margin_db', 'phase_crossover_frequency',
                'phase_margin_deg', 'gain_crossover_frequency', 'stiffness_max',
                'kp_only_gain_margin'):
        assert isinstance(analyze_pd[key], float), key
    assert set(analyze_pd['discrete']) >= {'gain_margin', 'phase_margin_deg'}
    assert set(analyze_pd['step']) >= {'overshoot_percent', 'settling_time'}
    assert set(analyze_pd['ramp']) >= {'rate', 'steady_state_error', 'peak_error', 'v_max'}
    assert set(analyze_pd['sine']) >= {'omega', 'force_error_amplitude',
                                       'force_error_amplitude_paper', 'omega_max', 'v_max'}


def test_analyze_reproduces_the_paper_pd(analyze_pd):
    doc = analyze_pd
    assert doc['gain_margin'] == pytest.approx(PD_GAIN_MARGIN, abs=1e-3)
    assert doc['gain_margin_db'] == pytest.approx(PD_GAIN_MARGIN_DB, abs=0.01)
    assert doc['stiffness_max'] == pytest.approx(3000.0 * doc['gain_margin'], rel=1e-12)
    # Sampling at 1 kHz costs phase: the paper's PD drops to about 3.38.
    assert doc['discrete']['gain_margin'] == pytest.approx(3.38, abs=0.05)
    assert doc['discrete']['gain_margin'] < doc['gain_margin']
    # Table 1, PD row: 14.4 % and 0.71 s of the measured force.
    assert doc['step']['overshoot_percent'] == pytest.approx(14.4, abs=0.5)
    assert doc['step']['settling_time'] == pytest.approx(0.71, rel=0.03)
    # Fig. 9: M = 0.314 * 0.01 = 0.00314 m/s, |e_ss| = M/Kp = 0.74 N; e = f_d - f < 0 (the
    # rising surface pushes the force above f_d), the sign simulate and design report too.
    assert doc['ramp']['rate'] == pytest.approx(0.00314, rel=1e-12)
    assert doc['ramp']['steady_state_error'] == pytest.approx(-0.00314 / 0.004211, rel=1e-9)
    assert doc['ramp']['steady_state_error'] == pytest.approx(-0.74, abs=0.01)
    assert doc['ramp']['peak_error'] >= abs(doc['ramp']['steady_state_error']) - 1e-9
    # e_ss = slope v / Kp = e_max  ->  v_max = e_max Kp / slope.
    assert doc['ramp']['v_max'] == pytest.approx(3.0 * 0.004211 / 0.314, rel=1e-6)
    # Sine of Fig. 10: omega = 2 pi v / lambda = 0.628 rad/s.
    assert doc['sine']['omega'] == pytest.approx(2 * math.pi * 0.01 / 0.1, rel=1e-12)
    assert doc['sine']['force_error_amplitude'] > 0.0
    assert doc['sine']['v_max'] == pytest.approx(
        doc['sine']['omega_max'] * 0.1 / (2 * math.pi), rel=1e-6)
    # Fig. 15: about 0.231 for damping 0.7; the Pade-2 critical gain sits at the exact GM.
    assert doc['root_locus']['damping_gain'] == pytest.approx(0.231, abs=0.01)
    assert doc['root_locus']['critical_gain'] == pytest.approx(doc['gain_margin'], rel=0.01)


def test_analyze_pid_gain_margin_and_inf_as_string(capsys):
    status, out, err = _run(capsys, 'analyze', '--json', *PID_SET)
    assert status == 0, err
    doc = json.loads(out)
    assert doc['gain_margin'] == pytest.approx(6.285, abs=2e-3)
    assert doc['gain_margin_db'] == pytest.approx(15.97, abs=0.01)
    # Integral action: no ramp steady-state error, so no ramp speed limit (inf -> "inf").
    assert doc['ramp']['steady_state_error'] == 0.0
    assert doc['ramp']['v_max'] == 'inf'
    assert doc['step']['overshoot_percent'] == pytest.approx(15.4, abs=0.5)


def test_set_wins_over_the_file(tmp_path, capsys):
    stiff = tmp_path / 'stiff.yaml'
    stiff.write_text('/**:\n  ros__parameters:\n    plant:\n      stiffness: 6000.0\n'
                     '    pid: {kp: 0.004211, kd: 0.001111, ki: 0.0}\n')
    status, out, err = _run(capsys, 'analyze', '--json', '--params', str(stiff))
    assert status == 0, err
    doubled = json.loads(out)
    # K multiplies the whole loop: twice the stiffness halves the gain margin.
    assert doubled['gain_margin'] == pytest.approx(PD_GAIN_MARGIN / 2.0, abs=1e-3)
    status, out, err = _run(capsys, 'analyze', '--json', '--params', str(stiff),
                            '--set', 'plant.stiffness=3000')
    assert status == 0, err
    assert json.loads(out)['gain_margin'] == pytest.approx(PD_GAIN_MARGIN, abs=1e-3)
    # The last --set of a key wins.
    status, out, err = _run(capsys, 'analyze', '--json', '--set', 'plant.stiffness=6000',
                            '--set', 'plant.stiffness=3000')
    assert json.loads(out)['gain_margin'] == pytest.approx(PD_GAIN_MARGIN, abs=1e-3)


def test_human_output_is_a_table(capsys):
    status, out, err = _run(capsys, 'analyze')
    assert status == 0, err
    assert 'gain margin' in out and '11.08 dB' in out
    assert '{' not in out


BAD_INPUT = [
    (['analyze', '--set', 'plant.stiffness=-1'], r'plant\.stiffness: must be >= 1 and <= 1e\+09 '
                                                r'\(got -1\.0\)'),
    (['analyze', '--set', 'plant.stiffness=0'], r'plant\.stiffness: must be >= 1 and'),
    (['analyze', '--set', 'plant.stiffness=2e9'], r'plant\.stiffness: must be >= 1 and <= '
                                                 r'1e\+09 \(got 2000000000\.0\)'),
    (['analyze', '--set', 'plant.robot_time_constant=0'],
     r'plant\.robot_time_constant: must be >= 0\.0001 and <= 10'),
    (['analyze', '--set', 'plant.robot_time_constant=-0.05'], r'plant\.robot_time_constant'),
    (['analyze', '--set', 'filter.time_constant=nan'], r'filter\.time_constant: .*finite'),
    (['analyze', '--set', 'pid.kp=abc'], r'pid\.kp: must be a number'),
    (['analyze', '--set', 'pid.kp=-0.1'], r'pid\.kp: must be >= 0'),
    (['analyze', '--set', 'plant.stiffnes=3000'], r'plant\.stiffnes: unknown parameter'),
    (['analyze', '--set', 'surface.profile=wavy'], r'surface\.profile: must be one of'),
    (['design', '--set', 'design.structure=PIDF'], r'design\.structure: must be one of'),
    (['analyze', '--set', 'control.rate=inf'], r'control\.rate: .*finite'),
    (['analyze', '--set', 'novalue'], r'novalue: expected KEY=VALUE'),
    (['analyze', '--params', '/nonexistent/forcectl.yaml'], r'--params: file not found'),
    (['analyze', '--bogus'], r'unrecognized arguments: --bogus'),
    (['frobnicate'], r'invalid choice'),
    (['simulate', '--scenario', 'zigzag'], r'--scenario: invalid choice'),
    (['simulate', '--duration', 'abc'], r'--duration: must be a number'),
    (['simulate', '--duration', '-1'], r'--duration: must be > 0'),
    (['simulate', '--plot', 'x.jpgg'], r"--plot: must end in an image format, one of .*\.png.* "
                                       r"\(got 'x\.jpgg'\)"),
    (['simulate', '--plot', 'no-extension'], r'--plot: must end in an image format'),
    (['simulate', '--plot', '/nonexistent-dir/x.png'], r'--plot: folder /nonexistent-dir does '
                                                       r'not exist'),
    (['tune', '--settling-time', '0'], r'--settling-time: must be > 0'),
    # the search simulates a few settling times: 1e300 s was an array beyond numpy's
    # dimensions, 1e-300 s an overflowing logarithm (internal errors)
    (['tune', '--settling-time', '1e300'],
     r'^forcectl: error: --settling-time: must be >= 0\.001 and <= 60 s \(got 1e\+300\)$'),
    (['tune', '--settling-time', '1e-300'],
     r'^forcectl: error: --settling-time: must be >= 0\.001 and <= 60 s \(got 1e-300\)$'),
    (['tune', '--overshoot', 'nan'], r'--overshoot: must be a finite number'),
    # every command's numbers are finite (tools/arguments.py): inf waited or ran for ever
    (['bench', '--window', 'inf'], r"^forcectl: error: argument --window: must be a finite "
                                   r"number \(got 'inf'\)$"),
    (['record', '--out', '/nonexistent-dir/bag', '--wait', 'inf'],
     r"^forcectl: error: argument --wait: must be a finite number \(got 'inf'\)$"),
    (['record', '--out', '/nonexistent-dir/bag', '--duration', 'nan'],
     r"^forcectl: error: argument --duration: must be a finite number \(got 'nan'\)$"),
    (['identify', '--csv', 'x.csv', '--start=-inf'],
     r"^forcectl: error: argument --start: must be a finite number \(got '-inf'\)$"),
    (['simulate', '--duration', '1e999'],
     r"^forcectl: error: argument --duration: must be a finite number \(got '1e999'\)$"),
    (['bench', '--window', 'fast'], r"^forcectl: error: argument --window: must be a number "
                                    r"\(got 'fast'\)$"),
    ([], r'required: COMMAND'),
]


@pytest.mark.parametrize(('argv', 'pattern'), BAD_INPUT,
                         ids=[' '.join(argv) or 'none' for argv, _ in BAD_INPUT])
def test_bad_input_is_one_line_and_status_2(capsys, argv, pattern):
    status, out, err = _run(capsys, *argv)
    assert status == 2
    assert out == ''
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith('forcectl: error: ')
    assert 'Traceback' not in err
    assert re.search(pattern, lines[0]), lines[0]


def test_bad_params_file_content(tmp_path, capsys):
    path = tmp_path / 'bad.yaml'
    path.write_text('/**:\n  ros__parameters:\n    plant: {stiffness: -5.0}\n')
    status, _, err = _run(capsys, 'analyze', '--params', str(path))
    assert status == 2
    assert err.strip() == 'forcectl: error: plant.stiffness: must be >= 1 and <= 1e+09 (got -5.0)'
    path.write_text('not: [valid')
    status, _, err = _run(capsys, 'analyze', '--params', str(path))
    assert status == 2 and 'is not valid YAML' in err and len(err.splitlines()) == 1


def test_bad_input_from_the_installed_program():
    result = _forcectl('analyze', '--json', '--set', 'plant.stiffness=-1')
    assert result.returncode == 2
    assert result.stdout == ''
    assert result.stderr == ('forcectl: error: plant.stiffness: must be >= 1 and <= 1e+09 '
                             '(got -1.0)\n')


def test_help_documents_exit_status(capsys):
    status, out, _ = _run(capsys, 'design', '--help')
    assert status == 0
    assert 'exit status' in out and 'infeasible' in out


def test_tune_reaches_the_table1_pd_specs(capsys):
    status, out, err = _run(capsys, 'tune', '--structure', 'PD', '--settling-time', '0.71',
                            '--overshoot', '14.4', '--json')
    assert status == 0, err
    doc = json.loads(out)
    assert set(doc['gains']) == {'kp', 'kd', 'ki'}
    assert doc['gains']['ki'] == 0.0
    assert doc['step']['overshoot_percent'] == pytest.approx(14.4, abs=0.5)
    assert doc['step']['settling_time'] == pytest.approx(0.71, rel=0.03)
    # Two gains for two specs: an isolated solution near the paper's pidTuner gains.
    assert doc['gains']['kp'] == pytest.approx(0.004211, rel=0.1)
    assert doc['gains']['kd'] == pytest.approx(0.001111, rel=0.2)


def test_design_meets_its_constraints(capsys):
    status, out, err = _run(capsys, 'design', '--json')
    assert status == 0, err
    doc = json.loads(out)
    gains = doc['gains']
    assert set(gains) == {'kp', 'kd', 'ki'}
    assert doc['gain_margin'] >= 2.0 - 1e-6
    assert doc['phase_margin_deg'] >= 45.0 - 1e-3  # the optimiser's constraint tolerance
    assert isinstance(doc['binding_constraint'], str) and doc['binding_constraint']
    assert doc['check']
    # Ramp surface, PD: e_ss = M/Kp = e_max bounds v_max = e_max Kp / slope (the onset
    # transient may bind a little earlier); the design beats the paper's PD.
    assert doc['v_max'] <= 3.0 * gains['kp'] / 0.314 * (1 + 1e-9)
    assert doc['v_max'] == pytest.approx(3.0 * gains['kp'] / 0.314, rel=0.01)
    assert doc['v_max'] > 3.0 * 0.004211 / 0.314


@pytest.mark.parametrize('profile, shown, hidden', [
    ('ramp', 'steady state error', 'error amplitude'),
    ('sine', 'error amplitude', 'steady state error'),
])
def test_design_text_shows_the_check_metrics_of_its_scenario(capsys, profile, shown, hidden):
    status, out, err = _run(capsys, 'design', '--set', f'surface.profile={profile}')
    assert status == 0, err
    check = out[out.index('simulated check'):]
    assert re.search(rf'^  {shown} +-?[0-9.e+-]+ N', check, re.MULTILINE), check
    assert hidden not in check
    if profile == 'ramp':   # the ramp presses harder than f_d: e = f_d - f is negative
        assert re.search(r'^  steady state error +-[0-9.]+ N, e = f_d - f$', check,
                         re.MULTILINE), check


def test_infeasible_design_is_one_line_status_1(capsys):
    status, out, err = _run(capsys, 'design', '--json', '--set',
                            'design.min_phase_margin_deg=179')
    assert status == 1
    assert out == ''
    assert len(err.splitlines()) == 1
    assert err.startswith('forcectl: error: infeasible design: design.min_phase_margin_deg')


def test_simulate_ramp_json_csv_and_plot(tmp_path, capsys):
    csv_path = tmp_path / 'ramp.csv'
    png_path = tmp_path / 'ramp.png'
    status, out, err = _run(capsys, 'simulate', '--scenario', 'ramp', '--duration', '4',
                            '--csv', str(csv_path), '--plot', str(png_path), '--json')
    assert status == 0, err
    doc = json.loads(out)
    # The ramp pushes the force above f_d: e = f_d - f = -M/Kp (Fig. 9).
    assert doc['steady_state_error'] == pytest.approx(-0.00314 / 0.004211, rel=0.01)
    assert doc['stable'] is True
    assert doc['samples'] == 4001
    with open(csv_path, newline='') as stream:
        rows = list(csv.DictReader(stream))
    assert list(rows[0])[:4] == ['t', 'setpoint', 'true_force', 'measured_force']
    assert list(rows[0])[-5:] == ['state', 'fault', 'true_stiffness', 'stiffness_estimate',
                                  'gain_scale']
    assert rows[-1]['true_stiffness'] == '3000' and rows[-1]['gain_scale'] == '1'
    assert rows[-1]['stiffness_estimate'] == 'nan'          # adapt.mode: off
    assert doc['stiffness_estimate'] is None and doc['gain_scale'] == 1.0
    assert len(rows) == doc['samples']
    last = rows[-1]
    assert float(last['t']) == pytest.approx(4.0)
    assert float(last['setpoint']) - float(last['true_force']) == pytest.approx(
        doc['steady_state_error'], abs=0.05)
    assert (last['state'], last['fault']) == ('contact', '')
    assert png_path.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert doc['outputs']['csv']['path'] == str(csv_path)
    assert doc['outputs']['plot']['path'] == str(png_path)


def test_simulate_step_human_output(capsys):
    status, out, err = _run(capsys, 'simulate', '--scenario', 'step', '--duration', '2')
    assert status == 0, err
    assert 'settling time' in out


def test_output_path_that_cannot_be_written_is_bad_input(capsys):
    status, _, err = _run(capsys, 'simulate', '--duration', '0.5', '--csv',
                          '/nonexistent-dir/x.csv')
    assert status == 2
    assert len(err.splitlines()) == 1 and '/nonexistent-dir/x.csv' in err


def test_debug_shows_the_exception_instead_of_one_line():
    from forcectl_ros.base.errors import ParameterError

    with pytest.raises(ParameterError, match=r'plant\.stiffness: must be >= 1 and <= 1e\+09'):
        main(['--debug', 'analyze', '--set', 'plant.stiffness=-1'])


@pytest.mark.parametrize('command', ['faults', 'bench'])
def test_plugin_subcommands_are_wired_lazily(capsys, command):
    status, out, _ = _run(capsys, command, '--help')
    assert status == 0
    assert out.startswith(f'usage: forcectl {command}') and '--quick' in out
    status, out, err = _run(capsys, command, '--no-such-flag')
    assert status == 2 and out == ''
    assert err == 'forcectl: error: unrecognized arguments: --no-such-flag\n'


def test_analysis_commands_do_not_import_the_plugins():
    code = ('import sys; from forcectl_ros.tools.cli import build_parser; '
            "build_parser(['analyze']); "
            "print(sorted(m for m in ('forcectl_ros.tools.faults', 'forcectl_ros.tools.bench', "
            "'rclpy', 'matplotlib') if m in sys.modules))")
    result = subprocess.run([sys.executable, '-c', code], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == '[]'


def test_unstable_loop_is_flagged_without_step_metrics(capsys):
    # Kp 12x the paper's PD: far beyond the Kp-only margin of 8.2.
    status, out, err = _run(capsys, 'analyze', '--json', '--set', 'pid.kp=0.05')
    assert status == 0, err
    doc = json.loads(out)
    assert doc['stable'] is False
    assert doc['gain_margin'] < 1.0
    assert doc['step']['overshoot_percent'] == 'nan'
    assert doc['step']['settling_time'] == 'inf'
    status, out, _ = _run(capsys, 'analyze', '--set', 'pid.kp=0.05')
    assert out.splitlines()[1] == 'UNSTABLE closed loop (Nyquist, exact delay)'


def test_no_tangential_motion_means_no_surface_error(capsys):
    status, out, err = _run(capsys, 'analyze', '--json', '--set', 'task.tangential_velocity=0')
    assert status == 0, err
    doc = json.loads(out)
    assert doc['ramp']['rate'] == 0.0 and doc['ramp']['steady_state_error'] == 0.0
    assert doc['sine']['omega'] == 0.0 and doc['sine']['force_error_amplitude'] == 0.0
