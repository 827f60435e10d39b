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


@pytest.fixture(scope='module')
def document():
    done = subprocess.run([FORCECTL, 'bench', '--quick', '--json', '--window', '0.5'],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


@pytest.mark.parametrize('target', ['controller', 'relay'])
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
    # Replies are paired with their samples exactly (relay: sequence tag; controller:
    # the ~/state stamp), never by arrival order.
    assert latency['relay']['matching'] == 'exact'
    assert latency['controller']['matching'] == 'exact_by_state_stamp'
    assert latency['controller']['node_latency_windows'] >= 0


def test_other_sections(document):
    assert set(document['max_rate']) >= {'controller_hz', 'relay_hz'}
    fidelity = document['fidelity']
    assert math.isfinite(fidelity['rms_percent']) and fidelity['rms_percent'] >= 0.0
    assert 0.0 <= fidelity['extra_delay_ms'] <= 6.0
    assert fidelity['samples'] > 500
    core = document['core']
    for key in ('margins_ms', 'design_sweep_200x200_s', 'simulate_60s_nonlinear_s',
                'simulate_60s_linear_ms'):
        assert core[key] > 0.0
    assert core['design_service']['successful'] == core['design_service']['requests'] == 2
    assert core['design_service']['p50_ms'] <= core['design_service']['p99_ms']
    machine = document['machine']
    assert machine['cores'] >= 1 and machine['cpu'] and len(machine['load_average']) == 3


def test_percentile_matches_numpy():
    import random

    import numpy as np

    from forcectl_ros.bench_nodes import percentile

    rng = random.Random(3)
    data = [rng.expovariate(2.0) for _ in range(1001)]
    for q in (0, 1, 50, 99, 100):
        assert percentile(data, q) == pytest.approx(float(np.percentile(data, q)), rel=1e-12)
    assert math.isnan(percentile([], 50))


def test_cpu_seconds_reads_proc_stat():
    import time

    from forcectl_ros.bench_nodes import cpu_seconds

    before, own_before = cpu_seconds(os.getpid()), time.process_time()
    end = time.process_time() + 0.3
    while time.process_time() < end:
        pass
    after, own_after = cpu_seconds(os.getpid()), time.process_time()
    # /proc/<pid>/stat counts whole clock ticks (10 ms): agree with process_time to 3 ticks.
    assert after - before == pytest.approx(own_after - own_before, abs=0.03)
    assert math.isnan(cpu_seconds(2 ** 22 + 12345))
