"""``forcectl identify`` from a CSV and from rosbag2 bags (MCAP, sqlite3): contract and errors."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from forcectl_ros.base.params import default_params_path, load_parameters, load_params_file
from forcectl_ros.runtime.excitation import run_experiment
from forcectl_ros.tools.bags import find_topic, read_series, write_series
from forcectl_ros.tools.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FORCECTL = os.path.join(os.path.dirname(sys.executable), 'forcectl')
SIM = ['--set', 'identify.robot_model=euler']
TOP_KEYS = {'plant.stiffness', 'plant.delay', 'plant.robot_time_constant', 'uncertainty',
            'fit.rms_percent', 'fit.samples', 'fit.excited', 'margins'}


@pytest.fixture(scope='module')
def record():
    """Return the node's experiment offline on the paper's plant (noise 0.2 N, 5 s PRBS)."""
    params = load_parameters(None, ['sensor.noise_std=0.2', 'surface.profile=flat'])
    _, rec = run_experiment(params)
    return rec


@pytest.fixture(scope='module')
def csv_file(record, tmp_path_factory):
    path = tmp_path_factory.mktemp('csv') / 'record.csv'
    np.savetxt(path, np.column_stack([record.t, record.command, record.force]), delimiter=',',
               header='t,cmd_velocity,force', comments='', fmt='%.17g')
    return str(path)


def _run(capsys, *argv):
    status = main(list(argv))
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def _doc(capsys, *argv):
    status, out, err = _run(capsys, 'identify', '--json', *SIM, *argv)
    assert status == 0, err
    return json.loads(out)


def test_csv_document_has_the_keys_and_the_plant(capsys, csv_file):
    doc = _doc(capsys, '--csv', csv_file)
    assert TOP_KEYS <= set(doc)
    assert set(doc['uncertainty']) >= {'plant.stiffness', 'plant.delay',
                                       'plant.robot_time_constant'}
    assert doc['fit.excited'] is True and doc['fit.samples'] > 4500
    assert doc['plant.stiffness'] == pytest.approx(3000.0, rel=0.03)
    assert doc['plant.delay'] == pytest.approx(0.008, abs=0.0005)
    assert doc['plant.robot_time_constant'] == pytest.approx(0.05, rel=0.1)
    # the configured PD of Table 1 on the identified plant: GM 3.58 continuous, 3.18 sampled
    assert doc['margins']['gain_margin'] == pytest.approx(3.581, rel=0.03)
    assert doc['margins']['discrete']['gain_margin'] == pytest.approx(3.183, rel=0.03)
    assert doc['margins']['configured']['gain_margin'] == pytest.approx(3.581, rel=1e-3)


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
@pytest.mark.parametrize('command_type', ['Twist', 'TwistStamped', 'Vector3Stamped'])
def test_bag_reads_like_the_csv(record, tmp_path, storage, command_type):
    """A bag as the nodes publish it (z axis, force_sign -1) gives the CSV's rows."""
    bag = str(tmp_path / 'bag')
    topic = '/force_controller/state' if command_type == 'Vector3Stamped' else '/cmd_vel'
    rows = slice(0, 1500)
    t, u, f = record.t[rows], record.command[rows], record.force[rows]
    write_series(bag, t, u, f, storage=storage, command_type=command_type, axis='z',
                 force_sign=-1.0, cmd_topic=topic)
    series = read_series(bag, cmd_topic='state' if command_type == 'Vector3Stamped'
                         else 'cmd_vel', axis='z', force_sign=-1.0)
    np.testing.assert_allclose(series.t, t - t[0], atol=2e-9)
    np.testing.assert_allclose(series.force, f, rtol=1e-12)
    np.testing.assert_allclose(series.command, u, rtol=1e-12)
    assert series.info['pairing'] == ('stamp' if command_type == 'Vector3Stamped'
                                      else 'receive order')


def test_twist_pairing_survives_late_commands_and_losses(record, tmp_path):
    """A command received after the next sample still answers its own; a lost one holds."""
    rows = slice(0, 1500)
    t, u, f = record.t[rows], record.command[rows], record.force[rows]
    rng = np.random.default_rng(4)
    late = np.where(rng.random(len(t)) < 0.05, 1.4e-3, 2e-4)    # 5 % after the next sample
    received = np.maximum.accumulate(t + late + 1e-9 * np.arange(len(t)))    # in order
    bag = str(tmp_path / 'bag')
    write_series(bag, t, u, f, command_delay=received - t)
    series = read_series(bag)
    np.testing.assert_array_equal(series.command, u)


def test_cli_bag_and_write_params_round_trip(capsys, record, tmp_path):
    bag = str(tmp_path / 'bag')
    write_series(bag, record.t, record.command, record.force)
    out_file = str(tmp_path / 'identified.yaml')
    doc = _doc(capsys, '--bag', bag, '--write-params', out_file, '--design')
    assert doc['source']['kind'] == 'bag' and doc['source']['wrench_messages'] == 4999
    assert doc['design']['gains']['kp'] > 0.0 and doc['design']['v_max'] > 0.0
    params = load_parameters(out_file)
    for key in ('plant.stiffness', 'plant.delay', 'plant.robot_time_constant'):
        assert params[key] == pytest.approx(doc[key], rel=1e-12)
    # the rest of the parameters file is kept (paper.yaml's command limits)
    paper = load_params_file(default_params_path())
    assert params['command.max_acceleration'] == paper['command.max_acceleration']
    status, out, _ = _run(capsys, 'analyze', '--json', '--params', out_file)
    assert status == 0 and json.loads(out)['plant']['stiffness'] == doc['plant.stiffness']


def test_text_output_and_relay_flag(capsys, csv_file):
    status, out, err = _run(capsys, 'identify', '--csv', csv_file, *SIM, '--relay')
    assert status == 0, err
    assert 'K stiffness' in out and 'gain margin' in out
    assert 'relay experiment (model-free)' in out and 'no limit cycle' in out


def test_not_excited_is_exit_1_with_one_line(capsys, tmp_path):
    path = tmp_path / 'flat.csv'
    t = np.arange(3000) * 1e-3
    np.savetxt(path, np.column_stack([t, np.zeros_like(t), 50.0 + 0.2 * np.sin(t)]),
               delimiter=',', header='t,cmd_velocity,force', comments='')
    out_file = tmp_path / 'never.yaml'
    status, out, err = _run(capsys, 'identify', '--json', '--csv', str(path),
                            '--write-params', str(out_file))
    assert status == 1
    assert err == 'forcectl: error: identify: not excited: the command is constant\n'
    doc = json.loads(out)
    assert doc['fit.excited'] is False and doc['plant.stiffness'] is None
    assert not out_file.exists()


def test_no_contact_is_exit_1(capsys, tmp_path):
    path = tmp_path / 'air.csv'
    t = np.arange(1000) * 1e-3
    np.savetxt(path, np.column_stack([t, 0.01 * np.sign(np.sin(50 * t)), np.zeros_like(t)]),
               delimiter=',', header='t,cmd_velocity,force', comments='')
    status, _, err = _run(capsys, 'identify', '--csv', str(path))
    assert status == 1 and err.startswith('forcectl: error: identify: no contact')


@pytest.fixture(scope='module')
def session_csv(record, tmp_path_factory):
    """Return a session: the same experiment on a 1 500 N/m part first, then the 3 000 one."""
    params = load_parameters(None, ['sensor.noise_std=0.2', 'surface.profile=flat',
                                    'plant.stiffness=1500'])
    _, before = run_experiment(params)
    shift = before.t[-1] + 0.001 - record.t[0]
    rows = np.vstack([np.column_stack([before.t, before.command, before.force]),
                      np.column_stack([record.t + shift, record.command, record.force])])
    path = tmp_path_factory.mktemp('session') / 'session.csv'
    np.savetxt(path, rows, delimiter=',', header='t,cmd_velocity,force', comments='',
               fmt='%.17g')
    return str(path), float(record.t[0] + shift), float(record.t[-1] + shift)


def test_a_window_fits_the_experiment_of_a_longer_record(capsys, session_csv):
    path, start, end = session_csv
    status, out, _ = _run(capsys, 'identify', '--json', *SIM, '--csv', path)
    whole = json.loads(out)      # two parts: refused, or a stiffness of neither
    assert status == 1 or not whole['plant.stiffness'] == pytest.approx(3000.0, rel=0.03)
    doc = _doc(capsys, '--csv', path, '--start', f'{start:.6f}', '--end', f'{end:.6f}')
    assert doc['plant.stiffness'] == pytest.approx(3000.0, rel=0.03)
    assert doc['plant.delay'] == pytest.approx(0.008, abs=0.0005)
    assert doc['source']['window'] == pytest.approx([start, end], abs=1.5e-3)   # a sample
    early = _doc(capsys, '--csv', path, '--end', f'{start - 0.01:.6f}')
    assert early['plant.stiffness'] == pytest.approx(1500.0, rel=0.03)


@pytest.mark.parametrize('window, message', [
    (['--start', '30', '--end', '20'], '--end: must be after --start 30 s (got 20 s)'),
    (['--start', '1e9'], '--start: the window holds 0 samples of the record (it spans 0.3'),
    (['--end', 'nan'], "argument --end: must be a finite number (got 'nan')"),
])
def test_a_bad_window_is_exit_2_with_one_line(capsys, csv_file, window, message):
    status, out, err = _run(capsys, 'identify', '--csv', csv_file, *window)
    assert status == 2 and out == ''
    assert err.startswith(f'forcectl: error: {message}') and err.count('\n') == 1


@pytest.mark.parametrize('content, message', [
    (None, 'file not found'),
    ('time,v,f\n0,0,1\n', 'the header must name t,cmd_velocity,force (missing t, cmd_velocity'),
    ('t,cmd_velocity,force\n0,0,1\n0.001,x,1\n', 'line 3: expected numbers'),
    ('t,cmd_velocity,force\n', 'has no data rows'),
])
def test_bad_csv_is_exit_2_with_one_line(capsys, tmp_path, content, message):
    path = tmp_path / 'bad.csv'
    if content is not None:
        path.write_text(content)
    status, _, err = _run(capsys, 'identify', '--csv', str(path))
    assert status == 2
    assert err.startswith('forcectl: error: --csv: ') and message in err
    assert err.count('\n') == 1


def test_bad_bag_is_exit_2_with_one_line(capsys, record, tmp_path):
    status, _, err = _run(capsys, 'identify', '--bag', str(tmp_path / 'none'))
    assert status == 2 and 'no such directory' in err and err.count('\n') == 1
    (tmp_path / 'empty').mkdir()
    status, _, err = _run(capsys, 'identify', '--bag', str(tmp_path / 'empty'))
    assert status == 2 and 'no metadata.yaml: not a rosbag2 bag' in err
    broken = tmp_path / 'broken'
    broken.mkdir()
    (broken / 'metadata.yaml').write_text('rosbag2_bagfile_information: {version: 9}\n')
    status, _, err = _run(capsys, 'identify', '--bag', str(broken))
    assert status == 2 and err.startswith('forcectl: error: --bag: cannot read')
    bag = str(tmp_path / 'bag')
    write_series(bag, record.t[:100], record.command[:100], record.force[:100])
    status, _, err = _run(capsys, 'identify', '--bag', bag, '--cmd-topic', 'twist')
    assert status == 2
    assert err == ("forcectl: error: --bag: no topic 'twist' in the bag (topics: /cmd_vel, "
                   '/wrench)\n')
    status, _, err = _run(capsys, 'identify', '--bag', bag, '--wrench-topic', 'cmd_vel')
    assert status == 2 and 'is geometry_msgs/msg/Twist, not geometry_msgs/msg/WrenchStamped' \
        in err


def test_find_topic_rules():
    topics = ['/robot/wrench', '/cmd_vel', '/a/state', '/b/state']
    assert find_topic(topics, 'wrench') == '/robot/wrench'
    assert find_topic(topics, 'cmd_vel') == '/cmd_vel'
    assert find_topic(topics, '/a/state') == '/a/state'
    with pytest.raises(Exception, match="'state' is ambiguous: /a/state, /b/state"):
        find_topic(topics, 'state')


def test_installed_program_never_shows_a_traceback(tmp_path):
    command = [FORCECTL] if os.path.exists(FORCECTL) else [sys.executable, '-m',
                                                          'forcectl_ros.tools.cli']
    done = subprocess.run(command + ['identify', '--bag', str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert 'Traceback' not in done.stderr and done.stderr.count('\n') == 1
    done = subprocess.run(command + ['identify'], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2 and 'one of the arguments --bag --csv is required' in \
        done.stderr


def test_json_numbers_are_finite_or_named(capsys, csv_file):
    doc = _doc(capsys, '--csv', csv_file)
    text = json.dumps(doc)
    assert 'NaN' not in text and 'Infinity' not in text
    assert math.isfinite(doc['fit.rms_percent'])
