"""
``forcectl sim``: one command starts the three nodes; they answer; Ctrl-C stops all three.

Driven from outside as a user would: the command runs as a process, a test node on the same
ROS domain talks to the nodes it started (the loop's state, a parameter set with ``--set``,
the design service pushing gains), then SIGINT.
"""

import os
import re
import signal
import subprocess
import sys
import time

import pytest
from geometry_msgs.msg import Vector3Stamped
from node_harness import RosHarness
from rcl_interfaces.srv import GetParameters
from rclpy.parameter import parameter_value_to_python
from std_srvs.srv import Trigger

from forcectl_ros.nodes.msgs import STATE_QOS
from forcectl_ros.tools.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FORCECTL = os.path.join(os.path.dirname(sys.executable), 'forcectl')

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def _gone(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f'/proc/{pid}/stat', encoding='utf-8') as stream:   # a zombie is not running
        return stream.read().split()[2] == 'Z'


def test_sim_runs_the_three_nodes_until_ctrl_c(tmp_path):
    domain = os.environ['ROS_DOMAIN_ID']
    env = dict(os.environ)
    env['ROS_' + 'LOCALHOST_ONLY'] = '1'    # a user's leftover setting: not passed on
    process = subprocess.Popen(
        [FORCECTL, 'sim', '--domain', domain, '--logs', str(tmp_path), '--set',
         'force_setpoint=30'], cwd=ROOT, env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True, start_new_session=True)
    banner = ''
    ros = None
    try:
        deadline = time.monotonic() + 90.0
        while 'Ctrl-C stops all three.' not in banner:
            line = process.stdout.readline()
            assert line, f'forcectl sim ended early: {banner}{process.stderr.read()}'
            banner += line
            assert time.monotonic() < deadline, banner
        assert f'ROS_DOMAIN_ID={domain}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST' in banner
        pids = {name: int(pid) for name, pid in re.findall(r'^  /(\w+) +pid (\d+)', banner,
                                                         re.MULTILINE)}
        assert set(pids) == {'sim_plant', 'force_controller', 'force_design'}
        for topic in ('/wrench', '/cmd_vel', '/force_controller/state', '/sim_plant/truth'):
            assert topic in banner
        for service in ('/force_controller/enable', '/force_design/design'):
            assert service in banner
        assert f'export ROS_DOMAIN_ID={domain}' in banner

        ros = RosHarness()
        states = []
        ros.client_node.create_subscription(Vector3Stamped, '/force_controller/state',
                                            states.append, STATE_QOS)
        # The loop runs (autostart) and presses with the --set set-point.
        ros.spin_until(lambda: len(states) > 100 and abs(states[-1].vector.x - 30.0) < 1.0,
                       30.0, 'the filtered force at the 30 N set-point')
        reply = ros.call(GetParameters, '/force_controller/get_parameters',
                         GetParameters.Request(names=['force_setpoint', 'autostart']))
        assert [parameter_value_to_python(v) for v in reply.values] == [30.0, True]
        design = ros.call(Trigger, '/force_design/design', Trigger.Request(), timeout=30.0)
        assert design.success, design.message
        assert '"applied": {"node": "force_controller", "successful": true' in design.message
        for name in ('sim_plant', 'force_controller', 'design_service'):
            log = (tmp_path / f'{name}.log').read_text()
            assert 'LOCALHOST_ONLY' not in log, log     # no deprecation warning
    finally:
        if ros is not None:
            ros.close()
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            out, err = process.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            raise
    assert process.returncode == 0, out + err
    for name in ('sim_plant', 'force_controller', 'design_service'):
        assert f'{name} exited with status 0' in out, out
    assert 'Traceback' not in err
    assert all(_gone(pid) for pid in pids.values()), pids


@pytest.mark.parametrize(('argv', 'pattern'), [
    (['sim', '--set', 'pid.kp=-1'], r'^forcectl: error: pid\.kp: must be >= 0'),
    (['sim', '--domain', '300'], r'^forcectl: error: --domain: must be within 0\.\.232'),
    (['sim', '--params', '/nonexistent.yaml'], r'^forcectl: error: --params: file not found'),
])
def test_bad_input_starts_nothing(capsys, argv, pattern):
    status = main(argv)
    captured = capsys.readouterr()
    assert status == 2
    assert captured.out == ''
    assert len(captured.err.splitlines()) == 1
    assert re.search(pattern, captured.err), captured.err


@pytest.mark.parametrize('lockstep, assignments, expected', [
    (False, [], None),                                        # real time: the file's 0.05 s
    (True, [], 10.0),                                         # lockstep: at least 10 s
    (True, ['safety.wrench_timeout=30'], 30.0),               # a longer one stays
    (True, ['safety.wrench_timeout=0.05'], 10.0),             # a short one is raised
])
def test_a_lockstep_plant_gets_a_controller_whose_watchdog_cannot_step_it(lockstep, assignments,
                                                                          expected):
    # The lockstep plant steps on every command: a watchdog command sent while a sample is
    # late would step it once more and delay the loop by a sample for good.
    import argparse

    from forcectl_ros.base.params import default_params_path
    from forcectl_ros.tools.sim_up import _commands, _rules

    params = default_params_path()
    args = argparse.Namespace(lockstep=lockstep, disabled=False, set=assignments)
    command = _commands(params, _rules(params, assignments), args)['force_controller']
    rules = [command[i + 1] for i, word in enumerate(command) if word == '-p']
    timeouts = [float(r.split(':=')[1]) for r in rules if r.startswith('safety.wrench_timeout')]
    assert (timeouts[-1] if timeouts else None) == expected
