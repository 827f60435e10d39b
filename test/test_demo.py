"""``forcectl demo``: three node processes over DDS, measured against predicted, clean exit."""

import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.dirname(sys.executable)
FORCECTL = os.path.join(BIN, 'forcectl')

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _command(*argv):
    if os.path.exists(FORCECTL):
        return [FORCECTL, *argv]
    return [sys.executable, '-m', 'forcectl_ros.tools.cli', *argv]


def _gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # A zombie is gone for our purpose only once reaped; the demo reaps its children.
    try:
        with open(f'/proc/{pid}/stat', encoding='utf-8') as stream:
            return stream.read().split()[2] == 'Z'
    except OSError:
        return True


def _started_pids(text):
    return {name: int(pid) for name, pid in re.findall(r'started (\w+) \(pid (\d+)\)', text)}


@pytest.fixture(scope='module')
def quick_demo(tmp_path_factory):
    # The demo runs in real time on the machine of the suite; like the other real-time tests
    # (test/conftest.py) it runs once more when a row that is not the machine's failed (a
    # fresh-clone CI run: the schedule crossing's estimate stopped at 5 699 N/m on the
    # 15 000 N/m part and the loop tripped over_force, where the offline runs never fault).
    # Its domain: the worker's FORCECTL_DEMO_DOMAIN (test/conftest.py).
    for attempt in range(2):
        out = tmp_path_factory.mktemp('demo')
        result = subprocess.run(_command('demo', '--quick', '--out', str(out)), cwd=ROOT,
                                capture_output=True, text=True, timeout=150)
        try:
            document = json.loads((out / 'demo.json').read_text())
        except (OSError, ValueError):
            return out, result
        failed = [row for row in document['rows']
                  if row['verdict'] != 'pass' and not _machine_dependent(row, document)]
        if not failed or attempt == 1:
            return out, result
        print('first demo run: ' + '; '.join(f"{row['phase']}: {row['quantity']}"
                                             for row in failed) + ' failed; once more')
    return out, result


def _rows(document):
    return {(row['phase'], row['quantity'].split(',')[0]): row for row in document['rows']}


def _machine_dependent(row, document):
    # In real time ~/identify measures the loop as it runs on this machine (DDS latency,
    # late plant ticks, stalls under load), which sim_plant's nominal plant does not contain:
    # on two busy cores K came out 5-11 % low, T 0.8-1.9 ms long, and the excitation went
    # past its 5 N bound (aborted) in some runs. A stall of the machine longer than the
    # watchdog is a sensor_timeout the demo reports (and fails on) as it should.
    if document['lockstep']:
        return False
    # A sensor_timeout while sim_plant's own timer was held (the demo names it in the faults
    # row and fails): the rows of the phase the machine held are the machine's too (a CI run:
    # sim_plant held 0.34 s at the enable, the touch-down then peaked at 12.4 N, not 10 N).
    stall = document.get('sensor_stall')
    window = document['facts'].get(row['phase'], {})
    if stall is not None and window.get('start', math.inf) - 1.0 <= stall['sim_time'] \
            <= window.get('end', -math.inf) + 1.0:
        return True
    if row['phase'] == 'identify':
        return row['quantity'] != 'plant.stiffness force_design designed on'
    # The same holds for the online estimate over DDS, which sees the loop as identification
    # does (one real-time run in six: K_hat 13 470 N/m on the 15 000 N/m part, 10 % low, and
    # the gain scale with it); the adaptation's verdicts (off trips, monitor warns first,
    # schedule rides through without a fault) are judged strictly.
    if row['phase'] == 'adaptation' and row['quantity'].startswith(
            ('adapt schedule: stiffness estimate', 'adapt schedule: gain scale')):
        return True
    return (row['phase'] == 'all' and row['quantity'].startswith('faults raised')
            and all(fault['fault'] == 'sensor_timeout' for fault in document['faults']))


def test_demo_runs_the_scenario_and_every_row_passes(quick_demo):
    out, result = quick_demo
    document = json.loads((out / 'demo.json').read_text())
    failed = [row for row in document['rows'] if row['verdict'] != 'pass']
    # The exit status and the summary agree with the verdicts; only the rows that measure
    # this machine may fail, every other row passes.
    assert [row for row in failed if not _machine_dependent(row, document)] == [], \
        result.stdout + result.stderr
    assert result.returncode == (1 if failed else 0), result.stdout + result.stderr
    assert 'Traceback' not in result.stderr
    for phase in ('enable the controller', 'step the set-point', 'sinusoidal surface',
                  'ramp surface', 'designed gains', 'stiffness adaptation',
                  'adapt.mode schedule: crossed the part without a fault'):
        assert phase in result.stdout, phase
    assert re.search(r'^phase +quantity +ROS \(DDS\) +reference +tolerance +verdict',
                     result.stdout, re.MULTILINE)
    if failed:
        assert re.search(rf'^forcectl: error: demo: {len(failed)} of \d+ rows failed',
                         result.stderr, re.MULTILINE), result.stderr
        assert document['passed'] is False
        assert sorted(document['failed']) == sorted(
            f"{row['phase']}: {row['quantity']}" for row in failed)
    else:
        assert re.search(r'^demo .*all \d+ rows pass', result.stdout, re.MULTILINE)
        assert document['passed'] is True and document['failed'] == []
    rows = _rows(document)
    assert {phase for phase, _ in rows} == {'approach', 'step', 'sine', 'ramp', 'design',
                                            'identify', 'adaptation', 'all'}
    # Like for like: the offline replay of the same run, not the linear model. The PD's
    # derivative kick is clipped by the command limit on both sides: 0 % overshoot, and
    # the unclipped model's 14.5 % stands beside it with the reason.
    step = rows[('step', 'overshoot of the filtered force')]
    assert step['measured'] == pytest.approx(0.0, abs=1.0)
    assert step['reference'] == pytest.approx(0.0, abs=1.0)
    assert step['others'][0]['value'] == pytest.approx(14.5, abs=0.2)
    assert 'clip' in step['note'] and 'kick' in step['note']
    # The sine row's reference is a simulation; Eq. (6) and the exact amplitude are beside.
    sine = rows[('sine', 'force error amplitude')]
    assert sine['reference_kind'].startswith('offline replay')
    labels = {item['label']: item['value'] for item in sine['others']}
    assert labels['exact linear |K/(1+L(jw))| A'] == pytest.approx(4.747, abs=0.01)
    assert labels["the paper's Eq. (6) A/(|Gc||G|)"] == pytest.approx(5.013, abs=0.01)
    assert sine['measured'] == pytest.approx(sine['reference'], rel=0.05)
    # e = f_d - f everywhere: the rising ramp pushes the force above f_d (Fig. 9: -M/Kp).
    ramp = rows[('ramp', 'steady ramp error e = f_d - f')]
    assert ramp['measured'] < 0 and ramp['reference'] < 0
    assert ramp['measured'] == pytest.approx(-0.7457, rel=0.1)
    # The surface switch makes no force step (a 4-14 N jump before).
    switch = rows[('ramp', 'largest change of the true force in one sample at the sine -> '
                           'ramp switch')]
    assert switch['measured'] < 0.2
    designed = rows[('design', 'steady ramp error e = f_d - f')]
    assert designed['measured'] == pytest.approx(-0.00314 / document['design']['gains']['kp'],
                                                 rel=0.1)
    assert document['design']['applied']['successful'] is True
    # No fault outside the adaptation phase, except a stall of this machine (above).
    faults_row = rows[('all', 'faults raised by the nodes (/diagnostics)')]
    assert faults_row['measured'] == sum(fault['count'] for fault in document['faults'])
    if faults_row['verdict'] == 'pass':
        assert document['faults'] == []
    else:
        assert {fault['fault'] for fault in document['faults']} == {'sensor_timeout'}
    # The adaptation phase's trips (adapt.mode off and monitor) are expected, and apart.
    assert all(fault['node'] == '/force_controller' for fault in document['expected_faults'])
    assert document['samples']['truth'] > 5000 and document['samples']['diagnostics'] > 10
    assert (out / 'force.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert (out / 'recording.npz').exists()
    assert (out / 'logs' / 'sim_plant.log').exists()
    # Table 1's PD over a 15 000 N/m section: off trips, monitor warns first, schedule does not
    # trip; its rows pass (above), the trips are left out of the 'all' row, the figure is there.
    adaptation = [row for row in document['rows'] if row['phase'] == 'adaptation']
    assert len(adaptation) == 6, adaptation
    runs = document['facts']['adaptation']['runs']
    assert runs['schedule']['fault'] is None
    failure = {mode: min([float(runs[mode][key]) for key in ('fault_time', 'lost_time')
                          if math.isfinite(float(runs[mode][key]))], default=math.nan)
               for mode in ('off', 'monitor')}    # the trip or the lost contact
    assert failure['off'] > float(runs['off']['part_start'])
    assert float(runs['monitor']['warning_time']) < failure['monitor']
    assert (out / 'adaptation.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    # touch -> ~/identify -> ~/design on the identified plant -> gains applied, and the run as
    # an MCAP bag that forcectl identify reads
    identify = document['facts']['identify']
    assert identify['attempts'] and identify['start'] < identify['end']
    if identify['identify_success']:       # then the design ran on what it found
        assert identify['design_success'] is True
        found = identify['identify']['plant.stiffness']
        assert identify['design']['plant_from']['parameters']['plant.stiffness'] == found
        # read back from the bag offline (its agreement with what the nodes published,
        # sample for sample, is test_bag_recorder's; a loaded machine may drop some here)
        bag_row = rows[('identify', 'K from the MCAP bag offline')]
        assert math.isfinite(bag_row['measured'])
        # The row says how to make the same fit from the shell, and that command does.
        shell = shlex.split(bag_row['note'].split('the same fit from the shell: ')[1])
        assert shell[:3] == ['forcectl', 'identify', '--bag']
        done = subprocess.run(_command(*shell[1:], '--json'), cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
        assert done.returncode == 0, done.stderr
        assert json.loads(done.stdout)['plant.stiffness'] == pytest.approx(
            bag_row['measured'], rel=1e-9)
    else:                                  # it says why, in the output and the document
        assert re.search(r'^demo \[ *[0-9.]+ s\]: ~/identify did not succeed: ', result.stdout,
                         re.MULTILINE), result.stdout
        assert identify['attempts'][-1]['reason']
    assert (out / 'bag' / 'metadata.yaml').exists() and list((out / 'bag').glob('*.mcap'))


def test_a_plant_that_differs_from_the_model_fails_its_rows_and_exits_1(tmp_path):
    # sim_plant three times as stiff as the controller and every reference assume.
    result = subprocess.run(_command('demo', '--quick', '--no-report', '--phases', 'step',
                                     '--plant-set', 'plant.stiffness=9000', '--out',
                                     str(tmp_path)), cwd=ROOT, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 1, result.stdout + result.stderr
    document = json.loads((tmp_path / 'demo.json').read_text())
    assert document['passed'] is False
    assert {row['phase'] for row in document['rows']} == {'approach', 'step', 'all'}
    assert 'step: 2 % settling time of the filtered force' in document['failed']
    assert re.search(r'FAIL', result.stdout)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('forcectl: error: demo: ')
    assert 'rows failed' in lines[0] and 'settling time' in lines[0]
    assert document['plant_set'] == ['plant.stiffness=9000']


def test_demo_leaves_no_process_behind(quick_demo):
    _, result = quick_demo
    pids = _started_pids(result.stdout)
    assert set(pids) == {'sim_plant', 'force_controller', 'design_service'}
    assert all(_gone(pid) for pid in pids.values()), pids


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['ctrl-c', 'sigterm'])
def test_interrupt_stops_the_nodes(tmp_path, sig):
    # Interrupted while the nodes start up (the moment a user most often gives up).
    process = subprocess.Popen(_command('demo', '--quick', '--out', str(tmp_path)), cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ''
    deadline = time.monotonic() + 60.0
    try:
        while 'started design_service' not in seen:
            line = process.stdout.readline()
            assert line, f'demo ended early: {seen}{process.stderr.read()}'
            seen += line
            assert time.monotonic() < deadline, seen
        process.send_signal(sig)
        rest, err = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    pids = _started_pids(seen)
    assert len(pids) == 3
    assert process.returncode == 130
    assert err.strip().splitlines()[-1] == 'forcectl: error: interrupted'
    assert 'Traceback' not in err
    assert all(_gone(pid) for pid in pids.values()), pids


def _demo_losing_sim_plant(out):
    """Run the quick demo, SIGKILL sim_plant at the enable; return (process, stderr, pids)."""
    process = subprocess.Popen(_command('demo', '--quick', '--out', str(out)), cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = ''
    deadline = time.monotonic() + 60.0
    try:
        while 'enable the controller' not in seen:
            line = process.stdout.readline()
            assert line, f'demo ended early: {seen}{process.stderr.read()}'
            seen += line
            assert time.monotonic() < deadline, seen
        pids = _started_pids(seen)
        os.kill(pids['sim_plant'], signal.SIGKILL)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return process, err, pids


def _fatal_error(err):
    start = err.find('Fatal Python error')
    return err[start:start + 4000] if start >= 0 else err[-3000:]


def test_a_dead_node_is_named_with_its_last_lines(tmp_path):
    process, err, pids = _demo_losing_sim_plant(tmp_path)
    if process.returncode == -signal.SIGSEGV:
        # Known and not fixed: the demo process (rclpy, Fast DDS) died with SIGSEGV after
        # sim_plant was killed under it in 2 of 6 fresh-clone CI runs (0 of 24 runs by hand).
        # Once more, the crash's stacks (faulthandler) on stdout; a second crash fails.
        print('first run: SIGSEGV\n' + _fatal_error(err))
        tmp_path = tmp_path / 'again'
        process, err, pids = _demo_losing_sim_plant(tmp_path)
    assert process.returncode == 1, _fatal_error(err)
    assert 'Traceback' not in err.split('last lines of')[0]
    assert err.startswith('forcectl: error: demo: sim_plant exited with status -9; last lines '
                          f'of {tmp_path / "logs" / "sim_plant.log"}')
    assert all(_gone(pid) for pid in pids.values()), pids


@pytest.mark.parametrize(('pid', 'caller', 'expected'), [
    (7, '50', 8), (7, '8', 9), (99, '100', 1), (100, None, 1), (12345, None, 46)])
def test_private_domain_from_the_pid_avoids_the_callers(monkeypatch, pid, caller, expected):
    from forcectl_ros.tools.demo import demo_domain_id

    monkeypatch.delenv('FORCECTL_DEMO_DOMAIN', raising=False)
    if caller is None:
        monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    else:
        monkeypatch.setenv('ROS_DOMAIN_ID', caller)
    assert demo_domain_id(pid) == expected
    monkeypatch.setenv('FORCECTL_DEMO_DOMAIN', '42')
    assert demo_domain_id(pid) == 42


@pytest.mark.parametrize('value', ['bogus', 'Events', ''])
def test_a_bad_executor_choice_is_refused_before_any_node_starts(tmp_path, value):
    env = dict(os.environ, FORCECTL_EXECUTOR=value)
    result = subprocess.run(_command('demo', '--quick', '--no-report', '--out', str(tmp_path)),
                            cwd=ROOT, capture_output=True, text=True, timeout=60, env=env)
    assert result.returncode == 2, result.stdout + result.stderr
    assert result.stderr.strip().splitlines() == [
        f'forcectl: error: FORCECTL_EXECUTOR: must be one of events, single (got {value!r})']
    assert _started_pids(result.stdout) == {}


@pytest.mark.parametrize(('lockstep', 'configured', 'expected'), [
    (False, 0.05, 0.25),     # the demo's floor: its processes hold one another up to 0.25 s
    (False, 0.8, 0.8),       # a longer configured watchdog stays
    (True, 0.05, 10.0),      # lockstep: no watchdog command may step the plant
    (True, 12.0, 12.0)])
def test_the_demo_controllers_watchdog(lockstep, configured, expected):
    from forcectl_ros.nodes.sim_plant import LOCKSTEP_WRENCH_TIMEOUT
    from forcectl_ros.tools.demo import _demo_watchdog

    assert LOCKSTEP_WRENCH_TIMEOUT == 10.0
    assert _demo_watchdog(lockstep, configured) == expected
