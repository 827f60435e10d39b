"""
The loop across two hosts: sim_plant and force_controller in two network namespaces.

A :class:`forcectl_ros.tools.netns.Cell` makes a robot host and a controller host (network
namespaces joined by a veth pair, 10.77.<n>.1 and .2); DDS runs over UDPv4 only (the shipped
profile ``config/fastdds_udpv4.xml`` or ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``), discovery as
between two computers.  The closed loop runs in lockstep, so it is compared with the offline
simulation sample for sample whatever the machine's load; the real-time figures (1 kHz, zero
loss, round trip) are the bench's (``forcectl bench``: ``two_hosts``).  The test skips only
where namespaces cannot be made (not root, no ``ip``).
"""

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
from node_harness import PAPER_YAML, VENV_BIN

from forcectl_ros.base.params import load_params_file, resolve
from forcectl_ros.nodes.sim_plant import TRUTH_FIELDS
from forcectl_ros.runtime.simulation import simulate
from forcectl_ros.tools import netns
from forcectl_ros.tools.netns import Cell, NetnsUnavailable, shared_memory_segments

pytestmark = [pytest.mark.ros, pytest.mark.slow]

DURATION = 1.5   # s of simulated time: approach from touching, contact, the rise toward f_d
RTOL = 1e-9


def _cell(**kwargs):
    try:
        return Cell(**kwargs)
    except NetnsUnavailable as error:
        pytest.skip(f'network namespaces cannot be made here: {error}')


def _namespaces():
    done = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True, check=True)
    return {line.split()[0] for line in done.stdout.splitlines() if line.strip()}


def _recorder(cell, env, *options):
    command = cell.robot.command([sys.executable, '-m', 'forcectl_ros.tools.bench_nodes',
                                  'recorder', *options])
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, start_new_session=True)


def _result(proc, timeout):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f'recorder did not finish in {timeout} s: {err[-1000:]}')
    line = next((text for text in reversed(out.splitlines()) if text.startswith('{')), None)
    assert line is not None, err[-2000:]
    return json.loads(line)


def _lockstep_values():
    values = load_params_file(PAPER_YAML)
    values.update({'surface.profile': 'flat', 'autostart': True, 'lockstep': True,
                   # Judged on the wall clock: generous, a loaded machine cannot trip it.
                   'safety.wrench_timeout': 10.0})
    return values


@pytest.mark.parametrize('discovery, multicast, transport', [
    ('subnet', True, 'profile'),
    ('static_peers', False, 'builtin'),
], ids=['SUBNET-multicast-xml_profile', 'static_peers-no_multicast-FASTDDS_BUILTIN_TRANSPORTS'])
def test_lockstep_loop_across_two_hosts_equals_simulate(discovery, multicast, transport):
    values = _lockstep_values()
    n = int(round(DURATION * 1000.0)) + 1
    ros_args = ['--ros-args', '--params-file', PAPER_YAML,
                '-p', 'surface.profile:=flat', '-p', 'autostart:=true', '-p', 'lockstep:=true',
                '-p', 'safety.wrench_timeout:=10.0']
    with _cell(multicast=multicast) as cell:
        env = {host.role: cell.env(host, discovery=discovery, transport=transport)
               for host in cell.hosts}
        # The recorder first: the lockstep loop starts as soon as plant and controller match.
        recorder = _recorder(cell, env['robot'], '--no-enable', '--samples', str(n),
                             '--duration', '60')
        controller = cell.start(cell.controller, [os.path.join(VENV_BIN, 'force_controller'),
                                                  *ros_args], env['controller'])
        before = cell.link_statistics(cell.controller)
        plant = cell.start(cell.robot, [os.path.join(VENV_BIN, 'sim_plant'), *ros_args],
                           env['robot'])
        recorded = _result(recorder, 90)
        after = cell.link_statistics(cell.controller)
        segments = {name: shared_memory_segments(proc.pid)
                    for name, proc in (('controller', controller), ('plant', plant))}
        outputs = {name: cell.output(proc) for name, proc in (('controller', controller),
                                                               ('plant', plant))}
    assert not recorded['error'], (recorded['error'], outputs)
    # UDPv4 only: neither process maps a Fast DDS shared-memory segment, and every sample and
    # command crossed the veth link (one packet each way per lockstep step at least).
    assert segments == {'controller': [], 'plant': []}
    assert after['rx_packets'] - before['rx_packets'] >= n - 1, (before, after)
    assert after['tx_packets'] - before['tx_packets'] >= n - 1, (before, after)
    truth = {int(k): data for k, data in recorded['truth'].items()}
    offline = simulate(resolve(values), 'step', DURATION, supervised=True)
    # The recorder may miss samples (it matched late; volatile QoS; or it fell more than the
    # plant's ~/truth history behind on a loaded machine).  Every sample it has must equal
    # the offline run's: the loop is deterministic, so an exact match at the end of the run
    # holds only if every sample before it was the same too.
    keys = sorted(k for k in truth if k < n)
    assert len(keys) >= 0.5 * n and keys[-1] >= n - 10, (len(keys), keys[:1], keys[-1:])
    rows = np.array([truth[k] for k in keys])
    columns = {name: rows[:, i] for i, name in enumerate(TRUTH_FIELDS)}
    np.testing.assert_allclose(columns['time'], offline.t[keys], rtol=0, atol=1e-12)
    for name, reference in [('true_force', offline.true_force),
                            ('measured_force', offline.measured_force),
                            ('x', offline.x), ('y', offline.y)]:
        reference = reference[keys]
        scale = np.maximum(np.abs(reference), 1e-12 + 1e-6 * np.max(np.abs(reference)))
        relative = np.max(np.abs(columns[name] - reference) / scale)
        assert relative <= RTOL, f'{name}: max relative difference {relative:.3g}'
    # A real run: the approach, then contact and the force rising toward f_d = 50 N.
    assert offline.state[0] == 'approach' and offline.state[-1] == 'contact'
    assert columns['true_force'][-1] > 30.0


def test_without_multicast_the_hosts_find_each_other_only_through_static_peers():
    # A network without multicast (igmp_max_memberships = 0 in both namespaces): with
    # SUBNET alone the controller on the other host is never discovered; the positive case
    # (ROS_STATIC_PEERS) is the static_peers loop above.
    with _cell(multicast=False) as cell:
        env = {host.role: cell.env(host, discovery='subnet', transport='profile')
               for host in cell.hosts}
        cell.start(cell.controller, [os.path.join(VENV_BIN, 'force_controller'),
                                     '--ros-args', '-p', 'autostart:=true'],
                   env['controller'])
        recorded = _result(_recorder(cell, env['robot'], '--timeout', '3', '--duration', '0'),
                           60)
    assert recorded['error'] == '/force_controller/enable not discovered within 3 s'
    assert recorded['truth'] == {}


def test_cell_is_private_and_removed_even_when_the_body_fails():
    with pytest.raises(RuntimeError, match='the body failed'):
        with _cell() as cell:
            names = {host.netns for host in cell.hosts}
            assert names <= _namespaces()
            assert cell.robot.address != cell.controller.address
            assert cell.robot.peer_address == cell.controller.address
            # Nothing of the cell is on the machine's own network namespace.
            for host in cell.hosts:
                shown = subprocess.run(['ip', 'link', 'show', host.interface],
                                       capture_output=True, text=True)
                assert shown.returncode != 0, shown.stdout
            cell.start(cell.robot, [sys.executable, '-c', 'import time; time.sleep(60)'],
                       os.environ.copy())
            raise RuntimeError('the body failed')
    assert not names & _namespaces()
    assert cell._procs == [] and cell._created == []


def test_namespaces_of_a_killed_run_are_removed_by_the_next_cell():
    child = subprocess.Popen(
        [sys.executable, '-c', 'import sys, time\n'
         'from forcectl_ros.tools.netns import Cell\n'
         'cell = Cell()\n'
         'print(cell.robot.netns, cell.controller.netns, flush=True)\n'
         'time.sleep(60)\n'], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = child.stdout.readline()
        if not line:
            error = child.stderr.read()
            if 'NetnsUnavailable' in error:
                pytest.skip(f'network namespaces cannot be made here: {error[-300:]}')
            pytest.fail(error[-2000:])
        names = set(line.split())
        assert len(names) == 2 and names <= _namespaces()
    finally:
        child.kill()   # SIGKILL: no cleanup of its own runs
        child.wait(timeout=10)
    assert names <= _namespaces()
    assert names <= set(netns.remove_stale())
    assert not names & _namespaces()


@pytest.mark.parametrize('kwargs, message', [
    ({'discovery': 'localhost'}, 'discovery: must be one of subnet, static_peers'),
    ({'transport': 'shm'}, 'transport: must be one of profile, builtin, default'),
])
def test_env_rejects_unknown_settings(kwargs, message):
    with _cell() as cell:
        with pytest.raises(ValueError, match=message):
            cell.env(cell.controller, **kwargs)


@pytest.mark.parametrize('transport, expected', [
    ('profile', {netns.PROFILE_ENV: netns.fastdds_profile_path()}),
    ('builtin', {netns.BUILTIN_TRANSPORTS_ENV: 'UDPv4'}),
    ('default', {}),
])
def test_env_sets_discovery_and_transport_as_between_two_computers(transport, expected):
    base = {'ROS_DOMAIN_ID': '42', 'ROS_LOCALHOST_ONLY': '1', netns.PROFILE_ENV: '/x.xml',
            netns.BUILTIN_TRANSPORTS_ENV: 'SHM', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    with _cell() as cell:
        env = cell.env(cell.controller, base, discovery='static_peers', transport=transport)
    assert env == {'ROS_DOMAIN_ID': '42', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',
                   'ROS_STATIC_PEERS': f'{cell.robot.address};127.0.0.1', **expected}
    assert netns.fastdds_profile_path().endswith(os.path.join('config', 'fastdds_udpv4.xml'))


@pytest.mark.parametrize('transport, shared_memory', [
    ('default', True), ('profile', False), ('builtin', False),
])
def test_only_the_default_transport_maps_shared_memory(transport, shared_memory):
    # The control for the loop test's "no shared memory" check: a participant with Fast
    # DDS's default transports maps /dev/shm/fastrtps_* segments, one with UDPv4 only none.
    script = ('import rclpy, sys\n'
              'rclpy.init()\n'
              'node = rclpy.create_node("shm_probe")\n'
              'print("ready", flush=True)\n'
              'sys.stdin.read()\n')
    with _cell() as cell:
        env = cell.env(cell.robot, transport=transport)
        command = cell.robot.command([sys.executable, '-c', script])
        proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True, env=env)
        try:
            assert proc.stdout.readline().strip() == 'ready'
            segments = shared_memory_segments(proc.pid)
        finally:
            proc.stdin.close()
            proc.wait(timeout=30)
    assert bool(segments) == shared_memory, segments
    assert all(path.startswith('/dev/shm/fastrtps_') for path in segments)


@pytest.mark.parametrize('delay', [0.008, 0.012])
def test_the_margin_read_from_growth_rates_is_the_sampled_loops_margin(delay):
    # The bench reads the gain margin the loop shows from the growth rate of the
    # oscillation after a 1 N set-point step at 0.95 and 1.05 times the predicted margin. On
    # the offline loop (the objects sim_plant and the controller run) that reading must give
    # the sampled loop's margin with the simulator's Euler robot, an independent computation
    # (a frequency response), and the oscillation must decay below it and grow above it.
    from forcectl_ros.analysis.margins import discrete_margins
    from forcectl_ros.analysis.model import plant_from_params
    from forcectl_ros.design.speed_design import design
    from forcectl_ros.tools import bench
    from forcectl_ros.tools.bench import _offline_margin_run, margin_from_growth

    loop = resolve({'plant.delay': delay})
    gains = design(loop).gains
    margin = discrete_margins(plant_from_params(loop), gains, 1000.0, robot='euler').gain_margin
    rates = [(factor * margin, _offline_margin_run(loop, factor * margin, gains, 2.0))
             for factor in bench._MARGIN_FACTORS]
    assert rates[0][1] < -0.3 and rates[1][1] > 0.3, rates
    assert margin_from_growth(rates) == pytest.approx(margin, rel=0.01)
