"""
Smoke test of ``forcectl bench``: it runs end to end and writes every documented key.

``--quick`` on a short hidden ``--window``; no timing assertion (the numbers belong to
docs/benchmarks.md, measured on a quiet machine), only the document's shape and types.
"""

import json
import math
import os
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

FORCECTL = os.path.join(os.path.dirname(sys.executable), 'forcectl')


def _machine_lost_samples(document):
    # A sample or a reply the loaded machine lost leaves the controller's one 0.5 s window
    # unpaired (replies paired in arrival order only when they are as many as the samples):
    # its latencies are NaN.  A fresh-clone CI run had that on the plain controller.
    latency = document['latency']
    return any(latency[target]['lost'] or latency[target]['matching'] == 'arrival_order_partial'
               for target in ('controller', 'relay', 'controller_adapt'))


@pytest.fixture(scope='module')
def document():
    # Real time on the machine of the suite: like the other real-time tests (test/conftest.py,
    # whose rerun would reuse this module's document) it runs once more when the machine
    # lost a sample; the tests then judge the second document whatever it holds.
    for _ in range(2):
        done = subprocess.run([FORCECTL, 'bench', '--quick', '--json', '--window', '0.5'],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]
        document = json.loads(done.stdout)
        if not _machine_lost_samples(document):
            break
        print('first bench run: the machine lost a sample; once more')
    return document


@pytest.mark.parametrize('target', ['controller', 'relay', 'controller_adapt'])
def test_latency_keys(document, target):
    section = document['latency'][target]
    for key in ('p50_ms', 'p99_ms', 'max_ms', 'cpu_percent'):
        assert isinstance(section[key], float) and math.isfinite(section[key]), key
        assert section[key] >= 0.0
    assert isinstance(section['lost'], int) and not isinstance(section['lost'], bool)
    assert 0 <= section['lost'] <= section['sent'] == 500
    assert section['p50_ms'] <= section['p99_ms'] <= section['max_ms']


def test_ratio_and_pairing(document):
    latency = document['latency']
    assert latency['ratio_p99'] == pytest.approx(
        latency['controller']['p99_ms'] / latency['relay']['p99_ms'])
    assert latency['ratio_p99_adapt'] == pytest.approx(
        latency['controller_adapt']['p99_ms'] / latency['relay']['p99_ms'])
    # Replies are paired with their samples exactly: the relay by the sequence tag, the
    # controller as deployed (no ~/state subscriber) in arrival order within each window,
    # exact when the window has as many replies as samples ('arrival_order_partial' if not).
    assert latency['relay']['matching'] == 'exact'
    assert latency['controller']['matching'] in ('arrival_order', 'arrival_order_partial')
    assert latency['controller']['node_latency_windows'] >= 0
    assert latency['setup']['interleaved_slice_s'] == 0.5


def test_other_sections(document):
    assert set(document['max_rate']) >= {'controller_hz', 'relay_hz', 'controller_adapt_hz'}
    fidelity = document['fidelity']
    assert math.isfinite(fidelity['rms_percent']) and fidelity['rms_percent'] >= 0.0
    assert 0.0 <= fidelity['extra_delay_ms'] <= 6.0
    assert fidelity['samples'] > 500
    core = document['core']
    for key in ('margins_ms', 'design_sweep_200x200_s', 'simulate_60s_nonlinear_s',
                'simulate_60s_linear_ms'):
        assert core[key] > 0.0
    adaptation = core['adaptation']
    for section in (adaptation, adaptation['without_dither']):
        assert section['added_us'] == pytest.approx(section['schedule_us'] - section['off_us'])
        assert all(section[key] > 0.0 for key in ('off_us', 'monitor_us', 'schedule_us'))
    assert adaptation['samples'] == 8001
    assert core['design_service']['successful'] == core['design_service']['requests'] == 2
    assert core['design_service']['p50_ms'] <= core['design_service']['p99_ms']
    machine = document['machine']
    assert machine['cores'] >= 1 and machine['cpu'] and len(machine['load_average']) == 3


def test_identification_keys(document):
    section = document['identification']
    case = section['cases'][0]
    assert case['name'] == 'paper' and case['status'] == 'done'
    for key in ('stiffness_error_percent', 'delay_error_ms', 'robot_time_constant_error_percent',
                'gain_margin_error_percent', 'max_deviation_percent'):
        assert isinstance(case[key], float) and math.isfinite(case[key]), key
    assert case['csv']['same_as_in_memory'] is True
    assert case['relay']['valid'] is True
    assert section['timing']['samples'] == 4999 and section['timing']['identify_s_median'] > 0


def test_two_hosts_keys(document):
    section = document['two_hosts']
    if 'skipped' in section:
        pytest.skip(f'two hosts: {section["skipped"]}')
    for key in ('p50_ms', 'p99_ms', 'same_host_p99_ms', 'fidelity_rms_percent',
                'transport_delay_ms', 'cpu_percent', 'ratio_p99'):
        assert isinstance(section[key], float) and math.isfinite(section[key]), key
    assert isinstance(section['lost'], int) and 0 <= section['lost'] <= section['sent'] == 500
    assert section['p50_ms'] <= section['p99_ms'] <= section['max_ms']
    assert section['ratio_p99'] == pytest.approx(section['p99_ms'] / section['same_host_p99_ms'])
    assert 0.0 <= section['transport_delay_ms'] <= 6.0
    assert section['fidelity']['samples'] > 500
    # UDPv4 between the hosts: the controller there maps no shared memory, the same-host one
    # does, and the samples crossed the veth link (1000 Hz, warm-up + window + sweep).
    assert section['shm_segments']['two_hosts'] == 0 == section['shm_segments']['loop_controller']
    assert section['shm_segments']['same_host'] > 0
    assert section['link']['rx_packets'] >= section['sent']
    assert section['setup']['addresses']['robot'].startswith('10.77.')
    # The step across the hosts identified (a short run: 1 s of contact) and the added-delay
    # runs left out of a short run.
    assert section['identification']['expected_delay_ms'] >= 8.0
    assert math.isfinite(section['identification']['delay_ms'])
    assert section['added_delay'] == {'skipped': 'short run'}


MS = 1_000_000  # ns


@pytest.mark.parametrize('pairing, replies, states, expected', [
    # tag: the sequence number comes back; a reply without one (watchdog) answers nothing.
    ('tag', [(1 * MS, 0), (3 * MS, 2), (4 * MS, None)], (), [1.0, math.nan, 1.0]),
    # state: the n-th reply and the n-th ~/state stamp belong together.
    ('state', [(2 * MS, None), (4 * MS, None)], [(0, 0), (0, 20)], [2.0, math.nan, 2.0]),
])
def test_pair_replies_by_tag_and_state(pairing, replies, states, expected):
    import numpy as np

    from forcectl_ros.tools.bench_nodes import pair_replies

    send_ns = [0, 1 * MS, 2 * MS]
    stamp_index = {(0, 0): 0, (0, 10): 1, (0, 20): 2}
    latency, unpaired = pair_replies(pairing, send_ns, replies, states, stamp_index)
    assert unpaired == {}
    assert np.allclose(latency, expected, equal_nan=True)


def test_pair_replies_in_arrival_order_per_window():
    from forcectl_ros.tools.bench_nodes import pair_replies

    # Two windows of 3 samples starting at 0 and 100 ms. The first has a reply short (a
    # loss): it stays unpaired, and the second window is still paired exactly.
    send_ns = [0, 1 * MS, 2 * MS, 100 * MS, 101 * MS, 102 * MS]
    windows = [(0, 3, 0), (3, 3, 100 * MS)]
    replies = [(1 * MS, None), (3 * MS, None),
               (100 * MS + 500_000, None), (101 * MS + 700_000, None), (103 * MS, None)]
    latency, unpaired = pair_replies('order', send_ns, replies, windows=windows)
    assert unpaired == {0: 2}   # window 0 (first sample 0): 2 replies for 3 samples
    assert all(math.isnan(v) for v in latency[:3])
    assert latency[3:] == pytest.approx([0.5, 0.7, 1.0])
    complete = replies[:1] + [(2 * MS, None)] + replies[1:]
    latency, unpaired = pair_replies('order', send_ns, complete, windows=windows)
    assert unpaired == {} and latency == pytest.approx([1.0, 1.0, 1.0, 0.5, 0.7, 1.0])
    with pytest.raises(ValueError, match='pairing: must be one of tag, state, order'):
        pair_replies('nearest', send_ns, replies)


def test_percentile_matches_numpy():
    import random

    import numpy as np

    from forcectl_ros.tools.bench_nodes import percentile

    rng = random.Random(3)
    data = [rng.expovariate(2.0) for _ in range(1001)]
    for q in (0, 1, 50, 99, 100):
        assert percentile(data, q) == pytest.approx(float(np.percentile(data, q)), rel=1e-12)
    assert math.isnan(percentile([], 50))


def test_cpu_seconds_reads_proc_stat():
    import time

    from forcectl_ros.tools.bench_nodes import cpu_seconds

    before, own_before = cpu_seconds(os.getpid()), time.process_time()
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass
    after, own_after = cpu_seconds(os.getpid()), time.process_time()
    # /proc/<pid>/stat counts whole clock ticks (10 ms): agree with process_time to 3 ticks.
    assert after - before == pytest.approx(own_after - own_before, abs=0.03)
    assert math.isnan(cpu_seconds(2 ** 22 + 12345))


@pytest.mark.parametrize('doc, expected', [
    ({'experiments': {'step': {'p99_ms': 1.0}}, 'identification': {'passed': True}}, []),
    ({'experiments': {'step': {'error': 'sim_plant did not start'}}},
     ['experiment step: sim_plant did not start']),
    ({'identification': {'passed': False}},
     ['identification: a case is outside its tolerances (the table says which)']),
    ({'identification': {'passed': True, 'dds': {'node': {}},
                         'dds_real_time': {'error': 'the recorded bag cannot be read: x'}}},
     ['identification dds_real_time: the recorded bag cannot be read: x']),
    # a real-time fit that the machine's load refused is reported, not a failure
    ({'identification': {'passed': True,
                         'dds_real_time': {'node': {'success': False, 'reason': 'mismatch'}}}},
     []),
])
def test_what_fails_the_bench(doc, expected):
    from forcectl_ros.tools.bench import failures

    assert failures(doc) == expected

