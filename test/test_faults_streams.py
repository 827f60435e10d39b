"""
Property tests through the node: random input streams give bounded commands.

Property tests through the node: random input streams (NaN, Inf, huge values, zero and
negative stamp steps, bursts, gaps) from an in-process publisher into the real
force_controller node; every published command must be finite, within
``command.max_velocity`` and the documented rate limit (``forcectl_ros.tools.faults``).
"""

import math
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from forcectl_ros.tools import faults

pytestmark = pytest.mark.ros

_force = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 2000.0, 2000.0001, 0.0]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-10.0, max_value=150.0),
)
_step = st.one_of(
    st.just(1_000_000),
    st.sampled_from([0, -1, -1_000_000, 1, 3_000_000_000]),
    st.integers(min_value=-5_000_000, max_value=500_000_000),
)
_wait = st.sampled_from([-1.0, -1.0, 0.0, 0.001, 0.001, 0.06])  # -1: burst, 0.06: gap
_stream = st.lists(st.tuples(_force, _step, _wait), min_size=1, max_size=40)


def _check(stream):
    with faults.Loop(initial_force=0.0) as loop:
        records, unanswered = faults.run_stream(loop, stream)
        params = loop.params
    assert unanswered == 0
    assert records, 'no command published'
    for rec in records:
        assert math.isfinite(rec['normal']) and math.isfinite(rec['tangential'])
        assert abs(rec['normal']) <= params['command.max_velocity']
    assert faults.command_violations(records, params) == []


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_stream)
def test_random_streams_give_bounded_commands(stream):
    _check(stream)


def test_seeded_campaign_streams():
    # The generator `forcectl faults` uses, with its own seed.
    rng = random.Random(7)
    _check(faults.random_stream(rng, length=60))


def test_saturating_stream_hits_the_bounds():
    # A stream that drives the command to the limit: the bound is reached, never passed.
    stream = [(0.0, 1_000_000, 0.0)] * 5 + [(2000.0, 1_000_000, 0.0)] * 60
    with faults.Loop(initial_force=0.0) as loop:
        records, unanswered = faults.run_stream(loop, stream)
        params = loop.params
    assert unanswered == 0
    assert faults.command_violations(records, params) == []
    # 2000 N >> 2 f_d: over_force latches and the command stops.
    assert records[-1]['fault'] == 'over_force'
    assert records[-1]['normal'] == 0.0


def test_stamp_jump_is_no_license_to_jump():
    # One sample stamped 2 s ahead while it arrives 1 ms after the previous one: the command
    # may change by max_acceleration * one period only (the supervisor treats the step as a
    # discontinuity); before that fix the command jumped -0.12 -> +0.22 m/s here.
    stream = ([(50.0, 1_000_000, 0.001)] * 30 + [(0.0, 1_000_000, 0.001)] * 3
              + [(0.0, 2_000_000_000, 0.001)] + [(0.0, 1_000_000, 0.001)] * 3)
    with faults.Loop(initial_force=0.0) as loop:
        records, unanswered = faults.run_stream(loop, stream)
        params = loop.params
        discontinuities = loop.controller.supervisor.status().discontinuities
    assert unanswered == 0
    assert discontinuities == 1
    assert faults.command_violations(records, params) == []
    step = params['command.max_acceleration'] / params['control.rate']
    # Every change away from zero (not a slow-down) is within one period's step.
    rises = [abs(b['normal'] - a['normal']) for a, b in zip(records, records[1:])
             if abs(b['normal']) > abs(a['normal']) or a['normal'] * b['normal'] < 0.0]
    assert rises and max(rises) <= step + 1e-9
