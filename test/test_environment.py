"""
The ROS environment is checked at the boundary: one line naming the variable, exit status 2.

rcl alone takes ``ROS_DOMAIN_ID=500`` (the node starts and Fast DDS gives it no port),
``ROS_AUTOMATIC_DISCOVERY_RANGE=subnet`` (a warning, then localhost only) and
``ROS_DOMAIN_ID=abc`` (an error inside ``rclpy.init``) each its own way; the nodes and the
``forcectl`` commands that join a graph refuse all of them before ``rclpy.init``.
"""

import os
import subprocess
import sys

import pytest

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.nodes.environment import (
    MAX_DOMAIN_ID,
    check_ros_environment,
    domain_id,
    environment_domain,
    executor_choice,
)
from forcectl_ros.tools.cli import main

BIN = os.path.dirname(sys.executable)


@pytest.mark.parametrize(('value', 'expected'), [
    (0, 0), ('7', 7), (' 42 ', 42), ('232', 232), (MAX_DOMAIN_ID, 232)])
def test_a_domain_id_within_0_to_232_is_taken(value, expected):
    assert domain_id(value) == expected


@pytest.mark.parametrize(('value', 'message'), [
    ('abc', r"^ROS_DOMAIN_ID: must be an integer \(got 'abc'\)$"),
    ('7.5', r"^ROS_DOMAIN_ID: must be an integer \(got '7\.5'\)$"),
    ('233', r'^ROS_DOMAIN_ID: must be within 0\.\.232 \(got 233\)$'),
    ('-1', r'^ROS_DOMAIN_ID: must be within 0\.\.232 \(got -1\)$'),
    (True, r'^ROS_DOMAIN_ID: must be an integer \(got True\)$')])
def test_any_other_domain_id_is_refused_naming_the_variable(value, message):
    with pytest.raises(ParameterError, match=message):
        domain_id(value)


@pytest.mark.parametrize(('environ', 'expected'), [
    ({}, 5), ({'ROS_DOMAIN_ID': ''}, 5), ({'ROS_DOMAIN_ID': '  '}, 5),
    ({'ROS_DOMAIN_ID': '17'}, 17)])
def test_an_unset_or_empty_domain_is_the_default(environ, expected):
    assert environment_domain(environ, default=5) == expected


@pytest.mark.parametrize(('environ', 'message'), [
    ({'ROS_DOMAIN_ID': '500'}, r'^ROS_DOMAIN_ID: must be within 0\.\.232 \(got 500\)$'),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'subnet'},
     r"^ROS_AUTOMATIC_DISCOVERY_RANGE: must be one of SYSTEM_DEFAULT, LOCALHOST, SUBNET, OFF "
     r"\(got 'subnet'\)$"),
    ({'FORCECTL_EXECUTOR': 'Events'},
     r"^FORCECTL_EXECUTOR: must be one of events, single \(got 'Events'\)$")])
def test_check_ros_environment_refuses_what_rcl_would_misread(environ, message):
    with pytest.raises(ParameterError, match=message):
        check_ros_environment(environ)


@pytest.mark.parametrize('environ', [
    {}, {'ROS_DOMAIN_ID': '0', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'},
    {'ROS_AUTOMATIC_DISCOVERY_RANGE': ''}, {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SYSTEM_DEFAULT'},
    {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'OFF', 'FORCECTL_EXECUTOR': 'single'}])
def test_check_ros_environment_takes_every_valid_setting(environ):
    assert check_ros_environment(environ) is None


def test_executor_choice_is_the_default_when_unset():
    assert executor_choice('single', {}) == 'single'
    assert executor_choice('single', {'FORCECTL_EXECUTOR': 'events'}) == 'events'


def _run(argv, **variables):
    env = dict(os.environ, **variables)
    return subprocess.run(argv, capture_output=True, text=True, timeout=60, env=env)


@pytest.mark.parametrize(('program', 'variables', 'line'), [
    ('force_controller', {'ROS_DOMAIN_ID': '500'},
     'force_controller: error: ROS_DOMAIN_ID: must be within 0..232 (got 500)'),
    ('sim_plant', {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'subnet'},
     'sim_plant: error: ROS_AUTOMATIC_DISCOVERY_RANGE: must be one of SYSTEM_DEFAULT, '
     "LOCALHOST, SUBNET, OFF (got 'subnet')"),
    ('design_service', {'FORCECTL_EXECUTOR': 'x'},
     "design_service: error: FORCECTL_EXECUTOR: must be one of events, single (got 'x')")])
def test_a_node_refuses_a_bad_environment_before_it_starts(program, variables, line):
    result = _run([os.path.join(BIN, program), '--ros-args', '-p', 'autostart:=false'],
                  **variables)
    assert result.returncode == 2, result.stderr
    assert result.stdout == ''
    assert result.stderr.splitlines() == [line]


@pytest.mark.parametrize(('argv', 'variables', 'line'), [
    (['record', '--out', '{tmp}/bag', '--duration', '1'], {'ROS_DOMAIN_ID': '500'},
     'forcectl: error: ROS_DOMAIN_ID: must be within 0..232 (got 500)'),
    (['sim', '--logs', '{tmp}'], {'ROS_DOMAIN_ID': 'abc'},
     "forcectl: error: ROS_DOMAIN_ID: must be an integer (got 'abc')"),
    (['faults', '--quick', '--only', 'stale_sensor'], {'ROS_DOMAIN_ID': '233'},
     'forcectl: error: ROS_DOMAIN_ID: must be within 0..232 (got 233)'),
    (['faults', '--quick', '--only', 'stale_sensor'], {'FORCECTL_EXECUTOR': 'bad'},
     "forcectl: error: FORCECTL_EXECUTOR: must be one of events, single (got 'bad')"),
    (['bench', '--quick'], {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'localhost'},
     'forcectl: error: ROS_AUTOMATIC_DISCOVERY_RANGE: must be one of SYSTEM_DEFAULT, '
     "LOCALHOST, SUBNET, OFF (got 'localhost')"),
    (['demo', '--quick', '--no-report', '--out', '{tmp}/demo'], {'FORCECTL_DEMO_DOMAIN': '300'},
     'forcectl: error: FORCECTL_DEMO_DOMAIN: must be within 0..232 (got 300)')])
def test_a_forcectl_command_refuses_a_bad_environment_before_it_starts(
        tmp_path, monkeypatch, capsys, argv, variables, line):
    for name, value in variables.items():
        monkeypatch.setenv(name, value)
    status = main([item.replace('{tmp}', str(tmp_path)) for item in argv])
    captured = capsys.readouterr()
    assert status == 2, captured.err
    assert captured.err.splitlines() == [line]
    assert 'started' not in captured.out     # no node process, no measurement
    assert list(tmp_path.iterdir()) == []    # no bag, no log, no demo folder
