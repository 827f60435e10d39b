"""
The node executables as a user runs them: ``--help``, and Ctrl-C with samples flowing.

Ctrl-C (SIGINT) with the loop running at 1 kHz used to exit 1 in a few runs of ten with
``Exception in 'timers' callback: Failed to publish: publisher's context is invalid`` or
``RuntimeError: Unable to convert call argument '0'`` from ``spin_once``, and printed FATAL
lines even when the status was 0 (issue 10 item 5).  Several loops run at once and are
interrupted in different orders, several times, so the race has many chances.
"""

import os
import re
import signal
import subprocess

import pytest
from geometry_msgs.msg import Twist
from node_harness import VENV_BIN, Processes, RosHarness
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros

_NOISE = ('Traceback', 'FATAL', 'Exception', '[ERROR]', 'Error:', 'invalid')


@pytest.mark.parametrize('executable, needles', [
    ('force_controller', ('~/tare', 'cmd_vel', 'safety.max_force', 'docs/parameters.md')),
    ('sim_plant', ('wrench', 'lockstep', 'plant.stiffness', 'docs/nodes.md')),
    ('design_service', ('~/design', 'design.apply_to', 'docs/nodes.md')),
])
@pytest.mark.parametrize('flag', ['--help', '-h'])
def test_node_executables_print_a_usage_on_help_and_exit_0(executable, needles, flag):
    # Issue 13 item 6: `force_controller --help` started the node.
    done = subprocess.run([os.path.join(VENV_BIN, executable), flag], capture_output=True,
                          text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f'usage: {executable} [-h] [--ros-args')
    for needle in needles:
        assert needle in done.stdout, needle
    assert done.stderr == ''


def _quiet(output):
    # A controller reports the silences it sees (its plant stopped first, a DDS start-up
    # hold on a loaded machine): a fault transition line is the watchdog doing its job, not
    # a shutdown error.
    return [line for line in output.splitlines() if any(word in line for word in _NOISE)
            and not re.search(r'\]: fault sensor_timeout: \w+ -> fault: no fresh force', line)]


@pytest.mark.parametrize('attempt', range(2))
def test_ctrl_c_with_samples_flowing_exits_0_without_an_error_line(attempt):
    ros = RosHarness()
    procs = Processes()
    try:
        counts = {}
        pairs = []
        for i in range(3):
            ns = f'/stop_{os.getpid()}_{attempt}_{i}'
            counts[ns] = [0]
            ros.client_node.create_subscription(
                Twist, f'{ns}/cmd_vel', lambda m, c=counts[ns]: c.__setitem__(0, c[0] + 1),
                100)
            # The plant starts in contact at f_d: six processes starting on a loaded machine
            # may discover each other a second apart, and an approach whose commands have not
            # reached the plant yet ends in no_contact after 10 mm (the protection working,
            # not a shutdown error; seen once in CI).
            plant = procs.start('sim_plant', '-r', f'__ns:={ns}', '-p',
                                'surface.profile:=flat', '-p',
                                f'plant.initial_penetration:={50.0 / 3000.0!r}')
            controller = procs.start('force_controller', '-r', f'__ns:={ns}', '-p',
                                     'autostart:=true')
            pairs.append((ns, plant, controller))
        ros.spin_until(lambda: all(c[0] > 300 for c in counts.values()), 60.0,
                       '300 commands in every loop')
        # Interrupt in three orders: controller first, plant first, both at once; with the
        # samples still flowing into whichever is left.
        orders = [(1, 0), (0, 1), (None, None)]
        for (_ns, plant, controller), order in zip(pairs, orders):
            first, second = (controller, plant) if order == (1, 0) else (plant, controller)
            first.send_signal(signal.SIGINT)
            if order != (None, None):
                ros.spin_for(0.05 + 0.02 * attempt)
            second.send_signal(signal.SIGINT)
        for ns, plant, controller in pairs:
            for proc in (plant, controller):
                status = proc.wait(timeout=20)
                output = procs.output(proc)
                assert status == 0, (ns, output[-2000:])
                assert _quiet(output) == [], (ns, _quiet(output))
    finally:
        procs.close()
        ros.close()


def test_ctrl_c_stops_the_design_service_cleanly():
    ros = RosHarness()
    procs = Processes()
    try:
        ns = f'/stop_design_{os.getpid()}'
        proc = procs.start('design_service', '-r', f'__ns:={ns}')
        client = ros.client_node.create_client(Trigger, f'{ns}/force_design/design')
        ros.spin_until(client.service_is_ready, 30.0, 'the design service')
        assert procs.interrupt(proc) == 0
        assert _quiet(procs.output(proc)) == []
    finally:
        procs.close()
        ros.close()
