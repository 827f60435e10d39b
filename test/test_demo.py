"""``forcectl demo``: three node processes over DDS, measured against predicted, clean exit."""

import json
import os
import re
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
    out = tmp_path_factory.mktemp('demo')
    env = dict(os.environ)
    env.pop('FORCECTL_DEMO_DOMAIN', None)
    result = subprocess.run(_command('demo', '--quick', '--out', str(out)), cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=150)
    return out, result


def test_demo_runs_the_scenario_and_matches_the_predictions(quick_demo):
    out, result = quick_demo
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'Traceback' not in result.stderr
    for phase in ('enable the controller', 'step the set-point', 'sinusoidal surface',
                  'ramp surface', 'designed gains'):
        assert phase in result.stdout, phase
    assert re.search(r'^ramp e_ss \[N\], configured gains', result.stdout, re.MULTILINE)
    document = json.loads((out / 'demo.json').read_text())
    measured, predicted = document['measured'], document['predicted']
    # Fig. 9 over DDS: e_ss = M/Kp = 0.00314/0.004211 = 0.746 N (real-time jitter: 10 %).
    assert predicted['ramp_steady_state_error'] == pytest.approx(0.7457, abs=1e-3)
    assert measured['ramp_steady_state_error'] == pytest.approx(
        predicted['ramp_steady_state_error'], rel=0.1)
    # The designed gains were pushed to the controller and lower the ramp error as predicted.
    applied = document['design']['applied']
    assert applied['successful'] is True and applied['node'].endswith('force_controller')
    assert measured['ramp_steady_state_error_designed'] == pytest.approx(
        predicted['ramp_steady_state_error_designed'], rel=0.15)
    # Sine at 2.5 rad/s (second period): the exact amplitude |K/(1+L)| A within 15 %.
    assert predicted['sine_amplitude'] == pytest.approx(4.747, abs=0.01)
    assert measured['sine_amplitude'] == pytest.approx(predicted['sine_amplitude'], rel=0.15)
    # Step of the filtered force: the offline twin runs the very same law at 1 ms.
    assert measured['step_overshoot_percent'] == pytest.approx(
        predicted['step_overshoot_percent_offline'], abs=3.0)
    assert document['samples']['truth'] > 5000
    assert (out / 'force.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert (out / 'logs' / 'sim_plant.log').exists()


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


def test_a_dead_node_is_named_with_its_last_lines(tmp_path):
    process = subprocess.Popen(_command('demo', '--quick', '--out', str(tmp_path)), cwd=ROOT,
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
    assert process.returncode == 1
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
