"""
The demo's summary parts: rows and verdicts, phase selection, faults from ``/diagnostics``.

The last test runs a real force_controller node: a sensor timeout that trips and clears
between two ``/diagnostics`` statuses (the issue's case, once seen only in the node's log)
is reported by :func:`node_faults` from the statuses alone.
"""

import math
import re
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import WrenchStamped
from node_harness import RosHarness, parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.tools.cli import main
from forcectl_ros.tools.demo import PHASES, diagnostic_records, node_faults, select_phases
from forcectl_ros.tools.demo_phase import Row, format_rows, relative_tolerance, rows_html


@pytest.mark.parametrize(('measured', 'reference', 'tolerance', 'rule', 'verdict'), [
    (1.0, 1.05, 0.1, 'within', 'pass'),
    (1.0, 1.15, 0.1, 'within', 'FAIL'),
    (1.2, 1.05, 0.1, 'within', 'FAIL'),
    (0.0, 0.0, 0.0, 'at_most', 'pass'),
    (1.0, 0.0, 0.0, 'at_most', 'FAIL'),
    (-5.0, 0.0, 0.0, 'at_most', 'pass'),
    (None, 1.0, 0.1, 'within', 'FAIL (not measured)'),
    (1.0, None, 0.1, 'within', 'FAIL (no reference)'),
    (math.nan, 1.0, 0.1, 'within', 'FAIL'),
    (math.inf, 1.0, 0.1, 'within', 'FAIL'),
    (math.inf, math.inf, 0.1, 'within', 'pass'),     # both never settled: they agree
])
def test_row_verdicts(measured, reference, tolerance, rule, verdict):
    row = Row('p', 'q', 'N', measured, reference, tolerance, rule=rule)
    assert row.verdict == verdict
    assert row.passed is (verdict == 'pass')
    document = row.to_dict()
    assert document['verdict'] == verdict and document['tolerance'] == tolerance


def test_row_refuses_a_bad_rule_or_tolerance():
    with pytest.raises(ValueError, match='rule must be'):
        Row('p', 'q', 'N', 1.0, 1.0, 0.1, rule='about')
    with pytest.raises(ValueError, match='tolerance must be a number >= 0'):
        Row('p', 'q', 'N', 1.0, 1.0, -0.1)


def test_relative_tolerance():
    assert relative_tolerance(4.7, 0.05, 0.05) == pytest.approx(0.235)
    assert relative_tolerance(0.1, 0.05, 0.05) == 0.05
    assert relative_tolerance(None, 0.05, 0.02) == 0.02


def test_table_and_html_show_every_row_with_its_notes():
    rows = [Row('sine', 'amplitude', 'N', 4.737, 4.744, 0.237,
                others=(("the paper's Eq. (6)", 5.013),), note='last period'),
            Row('all', 'faults', '', 1.0, 0.0, 0.0, rule='at_most')]
    text = format_rows(rows)
    assert 'amplitude [N]' in text and 'FAIL' in text and 'pass' in text
    assert "[1] Reference: offline simulation of the same phase. Also: the paper's Eq. (6) " \
           '5.013. Last period.' in text
    page = rows_html(rows)
    assert page.count('<tr>') == 3 and 'Eq. (6)' in page


def test_phase_selection():
    names = [phase.name for phase in PHASES]
    assert names[:5] == ['approach', 'step', 'sine', 'ramp', 'design']
    assert [p.name for p in select_phases(['ramp', 'step'])] == ['approach', 'step', 'ramp']
    assert select_phases(None) == list(PHASES)
    with pytest.raises(ParameterError, match=r"--phases: unknown phase 'stiff' \(one of"):
        select_phases(['stiff'])


@pytest.mark.parametrize(('argv', 'pattern'), [
    (['demo', '--phases', 'nope'], r"--phases: unknown phase 'nope'"),
    (['demo', '--plant-set', 'pid.kp=1'], r'pid\.kp: not a sim_plant parameter'),
    (['demo', '--plant-set', 'plant.stiffness=-3'], r'plant\.stiffness: must be >= 1 and'),
    (['demo', '--plant-set', 'plant.stiffnes=3'], r'plant\.stiffnes: unknown parameter'),
])
def test_bad_demo_options_are_one_line_before_any_node_starts(capsys, tmp_path, argv, pattern):
    status = main(argv + ['--out', str(tmp_path)])
    captured = capsys.readouterr()
    assert status == 2
    assert captured.out == ''
    assert len(captured.err.splitlines()) == 1
    assert captured.err.startswith('forcectl: error: ')
    assert re.search(pattern, captured.err), captured.err


def _status(level, sim_time, timeouts, fault='', reason=''):
    return {'node': '/force_controller', 'name': 'force_controller: force control',
            'level': level, 'message': reason or 'contact', 'sim_time': sim_time,
            'values': {'fault': fault, 'reason': reason, 'sensor_timeouts': str(timeouts)}}


def test_faults_from_statuses_count_what_cleared_between_two_of_them():
    statuses = [
        _status(0, 1.0, 0),
        _status(0, 2.0, 1),                      # tripped and cleared in between
        _status(2, 3.0, 2, 'sensor_timeout', 'no force sample for 0.050 s'),
        _status(2, 4.0, 2, 'sensor_timeout', 'no force sample for 0.050 s'),   # same one
        _status(0, 5.0, 2),
        _status(2, 6.0, 2, 'over_force', 'filtered force 120 N above 100 N'),
        {'node': '/sim_plant', 'name': 'sim_plant: simulation', 'level': 1,
         'message': 'real time: no command, holding still', 'sim_time': 6.5, 'values': {}},
    ]
    faults, warnings = node_faults(statuses)
    assert [(f['fault'], f['count'], f['sim_time'], f['last_time']) for f in faults] == [
        ('sensor_timeout', 2, 2.0, 3.0), ('over_force', 1, 6.0, 6.0)]
    assert faults[0]['reason'] == 'no force sample for 0.050 s'
    assert warnings == [{'node': '/sim_plant', 'sim_time': 6.5,
                         'message': 'real time: no command, holding still'}]


@pytest.mark.parametrize(('late', 'at', 'attributed'), [
    (0.337, 3.861, True),     # the plant's own timer held longer than the watchdog, then
    (0.120, 3.861, False),    # shorter than the watchdog: not the cause
    (0.337, 9.0, False),      # elsewhere in the run
])
def test_a_sensor_timeout_while_sim_plant_was_held_says_so(late, at, attributed):
    from types import SimpleNamespace

    from forcectl_ros.base.params import resolve
    from forcectl_ros.tools.demo import _fault_rows, _sensor_stall

    plant = {'node': '/sim_plant', 'name': 'sim_plant: simulation', 'level': 0,
             'message': 'real time', 'sim_time': 5.0,
             'values': {'largest_catch_up': f'{late:.6f}', 'largest_catch_up_at': f'{at:.6f}'}}
    statuses = [_status(0, 1.0, 0), _status(2, 3.6, 1, 'sensor_timeout',
                                            'no fresh force sample for 0.250 s'), plant]
    recording = SimpleNamespace(diagnostics=statuses, params=resolve({}))
    (row,) = _fault_rows(recording)
    assert row.measured == 1.0 and row.verdict == 'FAIL'    # still a fault of the scenario
    assert ("sim_plant's own timer ran 0.337 s late" in row.note) is attributed
    assert 'sensor_timeout on /force_controller' in row.note
    # the same attribution, as demo.json's sensor_stall (test_demo reads it)
    faults = [{'fault': 'sensor_timeout', 'sim_time': 3.6}]
    assert _sensor_stall(recording, faults) == (
        {'late_s': late, 'sim_time': at} if attributed else None)


@pytest.mark.ros
def test_a_sensor_timeout_that_cleared_is_reported_from_diagnostics():
    from forcectl_ros.nodes.force_controller import ForceControllerNode

    ros = RosHarness()
    try:
        node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=[
            parameter('autostart', True), parameter('diagnostics.rate', 2.0)]))
        client = ros.client_node
        publisher = client.create_publisher(
            WrenchStamped, 'wrench', QoSProfile(depth=10,
                                                reliability=ReliabilityPolicy.BEST_EFFORT))
        records = []
        client.create_subscription(DiagnosticArray, '/diagnostics',
                                   lambda msg: records.extend(diagnostic_records(msg, 0.0, 0.0)),
                                   10)
        ros.spin_until(lambda: node._wrench_sub.get_publisher_count() > 0, 10.0, 'matching')
        k = 0

        def send():
            nonlocal k
            msg = WrenchStamped()
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1 + k // 1000, (k % 1000) * 10**6
            msg.wrench.force.x = 5.0
            publisher.publish(msg)
            k += 1
            ros.spin_for(0.001)

        for _ in range(100):
            send()
        assert node.supervisor.state == 'contact'
        ros.spin_for(0.12)          # the sensor goes silent for 120 ms: a timeout
        assert node.supervisor.state == 'fault'
        seen = len(records)
        deadline = time.monotonic() + 10.0
        while len(records) < seen + 2:   # samples again: the fault clears by itself
            assert time.monotonic() < deadline, 'no /diagnostics status'
            send()
        assert node.supervisor.state == 'contact'
        assert node.supervisor.status().timeouts == 1
        faults, _ = node_faults(records)
        assert [(f['fault'], f['count']) for f in faults] == [('sensor_timeout', 1)]
    finally:
        ros.close()


def _identify_recording(command_lag, lockstep=False):
    from forcectl_ros.base.params import resolve
    from forcectl_ros.tools.demo import DemoTiming
    from forcectl_ros.tools.demo_phase import Recording

    params = resolve({})
    truth = {'plant.stiffness': 3000.0, 'plant.delay': 0.008,
             'plant.robot_time_constant': 0.05}
    document = {'plant.stiffness': 2900.0, 'plant.delay': 0.0091,
                'plant.robot_time_constant': 0.048, 'fit.excited': True,
                'gains': {'kp': params['pid.kp'], 'kd': params['pid.kd'],
                          'ki': params['pid.ki']},
                'margins': {'discrete': {'gain_margin': 3.0}},
                'excitation': {'max_deviation': 2.0, 'method': 'prbs', 'status': 'done'}}
    facts = {'truth': truth, 'lockstep': lockstep, 'identify': document}
    if command_lag is not None:
        facts['command_lag'] = {'mean_samples': command_lag, 'mean_ms': command_lag,
                                'p90_samples': 1.0, 'largest_samples': 7.0,
                                'matched': 4998, 'steps': 4998, 'period': 0.001}
    empty = np.zeros((0, 7))
    return Recording(empty, np.zeros((0, 5)), np.zeros(0), {'identify': facts}, params,
                     DemoTiming())


def _identify_rows(recording):
    from forcectl_ros.tools.demo_identify import IDENTIFY

    return {row.quantity: row for row in IDENTIFY.rows(recording)}


@pytest.mark.parametrize('lag, delay_ms', [(0.5, 8.5), (1.25, 9.25)])
def test_identify_rows_take_the_measured_command_lag_into_the_loop_delay(lag, delay_ms):
    from forcectl_ros.analysis.margins import discrete_margins
    from forcectl_ros.analysis.model import PidGains, Plant

    rows = _identify_rows(_identify_recording(lag))
    delay = rows['delay T found by ~/identify']
    assert delay.reference == pytest.approx(delay_ms)
    assert dict(delay.others)["sim_plant's plant.delay"] == pytest.approx(8.0)
    assert f'{lag:.2f} samples later on average' in delay.note
    # The margin between the sampled loops with whole-sample delays around it.
    gains = PidGains(kp=0.004211, kd=0.001111, ki=0.0)

    def margin(samples):
        return discrete_margins(Plant(0.05, samples * 1e-3, 3000.0, 0.05), gains, 1000.0,
                                robot='euler').gain_margin

    below = math.floor(delay_ms)
    expected = margin(below) + (delay_ms - below) * (margin(below + 1) - margin(below))
    margin_row = rows['gain margin of the running gains predicted from the identified plant '
                      '(sampled)']
    assert margin_row.reference == pytest.approx(expected, rel=1e-12)
    assert margin(8) > expected > margin(10)


@pytest.mark.parametrize('lag, lockstep, note', [
    (None, False, 'the command lag was not measured'),
    (None, True, ''),
])
def test_identify_rows_without_a_lag_compare_with_the_plant_delay(lag, lockstep, note):
    rows = _identify_rows(_identify_recording(lag, lockstep))
    delay = rows['delay T found by ~/identify']
    assert delay.reference == pytest.approx(8.0) and not delay.others
    assert (note in delay.note) if note else delay.note == ''


def test_a_refused_fit_names_its_reason_and_the_measured_lag():
    recording = _identify_recording(1.5)
    document = recording.facts['identify']['identify']
    document.update({'plant.stiffness': None, 'plant.delay': None,
                     'plant.robot_time_constant': None, 'fit.excited': False,
                     'fit.reason': 'model mismatch: the residual RMS 0.35 N is 1.8 times'})
    delay = _identify_rows(recording)['delay T found by ~/identify']
    assert delay.verdict == 'FAIL (not measured)'
    assert delay.note.startswith('model mismatch: the residual RMS 0.35 N is 1.8 times; ')
    assert '1.50 samples later on average' in delay.note
