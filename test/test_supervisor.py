"""Tests of forcectl_ros.runtime.supervisor: the safety state machine and its command bounds."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.plant import PlantSimulator
from forcectl_ros.runtime.simulation import simulate
from forcectl_ros.runtime.supervisor import Command, SafetySettings, Supervisor

DT = 0.001
PD = np.array([0.004211, 0.001111, 0.0])
PID = (0.0053947, 0.0005154, 0.01411)


@pytest.fixture(scope='module')
def params():
    return resolve(load_params_file(default_params_path()))


def make(params=None, law_fields=None, **safety):
    if params is None:
        params = resolve(load_params_file(default_params_path()))
    law = ForceControlLaw(ControlLawSettings.from_params(params, **(law_fields or {})))
    return Supervisor(law, SafetySettings.from_params(params, **safety))


class Feed:
    """Feed samples at 1 kHz with stamps = receive times."""

    def __init__(self, sup, t=0.0):
        self.sup = sup
        self.t = t

    def __call__(self, force, n=1):
        out = None
        for _ in range(n):
            self.t += DT
            out = self.sup.on_sample(force, self.t, self.t)
        return out


def in_contact(sup, force=50.0):
    sup.enable(True)
    feed = Feed(sup)
    feed(force, 300)                 # the filter rises above threshold + hysteresis
    assert sup.state == 'contact'
    return feed


def test_settings_from_params(params):
    s = SafetySettings.from_params(params)
    assert s.wrench_timeout == 0.05 and s.max_bad_samples == 10
    assert s.sample_period == pytest.approx(0.001) and s.max_acceleration == 50.0
    assert s.tangential_velocity == 0.01
    with pytest.raises(ParameterError, match='safety.approach_velocity: must be <= command'):
        SafetySettings(approach_velocity=1.0, max_velocity=0.25)
    with pytest.raises(ParameterError, match='safety.max_bad_samples'):
        SafetySettings(max_bad_samples=0)


def test_disabled_and_before_first_sample_only_zero():
    sup = make()
    assert sup.state == 'disabled'
    assert sup.on_tick(1.0) is None                   # disabled: the watchdog stays quiet
    command = sup.on_sample(0.0, 0.001, 0.001)
    assert (command.normal, command.tangential, command.state) == (0.0, 0.0, 'disabled')
    sup = make()
    assert sup.enable(True) == (True, 'enabled')
    assert sup.on_tick(5.0) == Command(0.0, 0.0, 'approach', '')   # no sample yet: zero
    assert sup.fault_name == ''                        # nothing to go stale before a sample


def test_approach_then_contact_then_tangential():
    sup = make()
    sup.enable(True)
    feed = Feed(sup)
    command = feed(0.0)
    assert command.state == 'approach'
    assert 0.0 < command.normal <= 0.01 and command.tangential == 0.0
    feed(3.9, 200)                                     # below 2 + 2 N: still approach
    assert sup.state == 'approach'
    command = feed(50.0, 100)
    assert command.state == 'contact' and command.tangential == pytest.approx(0.01)
    assert sup.drain_transitions()[-1].to_state == 'contact'


def test_contact_loss_on_the_raw_force_bounds_at_once_then_approach(params):
    sup = make(law_fields=dict(ki=0.01411))
    feed = in_contact(sup)
    feed(55.0, 200)
    integral = sup.law.integral
    command = feed(0.0)                                  # the raw force is gone:
    assert command.state == 'contact'                    # still contact (no timeout yet) ...
    assert 0.0 < command.normal <= 0.01                  # ... but the approach bound at once
    assert sup.law.integral == integral                  # and the integral frozen
    command = feed(0.0, 49)                              # 50 samples = 49 ms below 2 N
    assert command.state == 'contact' and abs(command.normal) <= 0.01
    command = feed(0.0)                                  # 50 ms (summed float stamps): approach
    assert command.state == 'approach'
    assert command.tangential == 0.0 and abs(command.normal) <= 0.01
    filtered = sup.law.filtered_force
    assert filtered > 10.0                               # the filter alone would wait ~100 ms
    reason = sup.status().reason
    assert reason == 'contact lost: force 0.0 N below 2 N for 0.05 s'
    feed(3.9, 10)                                        # raw under 2 + 2 N: no re-entry ...
    assert sup.state == 'approach' and sup.law.filtered_force > 10.0  # ... whatever the filter
    feed(0.0, 100)
    assert sup.law.integral == integral
    feed(50.0, 100)                                      # both above 4 N: contact again
    assert sup.state == 'contact' and sup.status().reason.startswith('contact: filtered')


@pytest.mark.parametrize('stamp', [lambda k: k * 1_000_000 / 1e9, lambda k: k * DT],
                         ids=['node_ns', 'simulate'])
def test_contact_timeout_is_exactly_contact_timeout_of_stamps(stamp):
    sup = make()
    sup.enable(True)
    for k in range(400):
        sup.on_sample(50.0, stamp(k), stamp(k))
    states = [sup.on_sample(0.0, stamp(k), stamp(k)).state for k in range(400, 460)]
    assert states.index('approach') == 50                 # 50 ms after the first 0 N sample


def test_a_short_raw_dip_only_bounds_the_command():
    sup = make()
    feed = in_contact(sup)
    feed(50.0, 1000)
    transitions = sup.status().transitions
    dip = [feed(1.0) for _ in range(40)]                 # 40 ms < contact_timeout
    assert all(c.state == 'contact' and abs(c.normal) <= 0.01 for c in dip)
    after = [feed(50.0) for _ in range(200)]
    assert all(c.state == 'contact' for c in after)
    assert max(abs(c.normal) for c in after) > 0.01      # the bound is released
    steps = np.diff([dip[-1].normal] + [c.normal for c in after])
    assert np.max(np.abs(steps)) <= 50.0 * DT * (1 + 1e-9)  # ... through the rate limit
    assert sup.status().transitions == transitions


class _Shifted:
    """A surface moved by ``offset`` [m] (negative: away from the robot)."""

    def __init__(self, base, offset):
        self.base, self.offset = base, offset

    def height(self, y):
        return self.base.height(y) + self.offset


def _surface_drop(params, extra):
    q = params.replace(**extra) if extra else params
    law = ForceControlLaw(ControlLawSettings.from_params(q))
    law.reset(filtered_force=50.0)
    sup = Supervisor(law, SafetySettings.from_params(q))
    plant = PlantSimulator.from_params(q, dt=DT, initial_penetration=50.0 / 3000.0)
    sup.enable(True)
    xs, states = [], []
    for k in range(800):
        if k == 300:
            assert sup.state == 'contact'
            plant.surface = _Shifted(plant.surface, -0.06)   # the surface drops 60 mm away
        command = sup.on_sample(plant.measured_force, k * DT, k * DT)
        plant.step(command.normal, command.tangential, DT)
        xs.append(plant.x)
        states.append(command.state)
    return np.array(xs) - xs[299], states


@pytest.mark.parametrize('extra', [{}, {'sensor.noise_std': 0.5, 'sensor.seed': 3}])
def test_travel_into_free_space_after_a_surface_drop_is_bounded(params, extra):
    travel, states = _surface_drop(params, extra)
    lost = states.index('approach', 300)
    # 8 ms delay + 50 ms contact_timeout; the filter alone took ~0.2 s (45 mm through the node).
    assert 300 + 55 <= lost <= 300 + 62
    assert abs(travel[lost]) < 0.5e-3                    # measured 0.07 mm, was 40 mm
    assert np.max(travel[:300 + 200]) < 2.0e-3           # 1.25 mm at 200 ms
    assert np.max(travel) < 10e-3                        # then only the 0.01 m/s approach
    assert np.max(travel) < 0.01 * 0.5 + 0.5e-3


# -------------------------------------------------------------------- stamp discontinuity
def test_stamp_jump_is_one_nominal_period_without_derivative_kick():
    sup = make()
    feed = in_contact(sup)
    feed(50.0, 500)
    feed(20.0, 5)                                       # the PD drives into the surface
    before = sup.current_command().normal
    filtered = sup.law.filtered_force
    command = sup.on_sample(20.0, feed.t + 2.0, feed.t + DT)   # stamp +2 s, received 1 ms later
    assert abs(command.normal - before) <= 50.0 * DT * (1 + 1e-9)   # was 0.34 m/s
    alpha = 1.0 - math.exp(-DT / 0.05)                  # the filter took one nominal period
    assert sup.law.filtered_force == pytest.approx(filtered + alpha * (20.0 - filtered),
                                                   rel=1e-12)
    assert sup.law.unsaturated_command == pytest.approx(0.004211 * sup.law.error, rel=1e-12)
    status = sup.status()
    assert status.discontinuities == 1 and status.last_discontinuity == pytest.approx(2.0)
    assert command.state == 'contact'
    feed.t += 2.0
    command = feed(20.0)                                # then ordinary samples again
    assert sup.status().discontinuities == 1
    assert abs(command.normal - sup.law.command) == 0.0


def test_stamp_jump_does_not_count_as_contact_time():
    sup = make()
    feed = in_contact(sup)
    feed(50.0, 200)
    feed(0.0, 10)                                       # 10 ms below the threshold
    command = sup.on_sample(0.0, feed.t + 5.0, feed.t + DT)
    assert command.state == 'contact'                   # 11 ms of stamp time, not 5 s
    feed.t += 5.0
    assert feed(0.0, 38).state == 'contact'
    assert feed(0.0, 3).state == 'approach'


@pytest.mark.parametrize('step', [0.05, 0.0501, 0.2])
def test_discontinuity_threshold_is_the_wrench_timeout(step):
    sup = make()
    feed = in_contact(sup)
    sup.on_sample(50.0, feed.t + step, feed.t + DT)
    assert sup.status().discontinuities == (1 if step > 0.05 else 0)


def test_commands_depend_on_stamps_only(params):
    stamps = np.cumsum(np.r_[np.full(300, DT), 1.5, np.full(100, DT), 0.3, np.full(50, DT)])
    forces = np.r_[np.full(300, 50.0), np.full(151, 30.0), np.full(1, 60.0)]
    runs = []
    for jitter in (0.0, 0.0004):
        sup = make()
        sup.enable(True)
        receive = stamps + jitter * np.sin(np.arange(len(stamps)))
        runs.append([sup.on_sample(f, t, r).normal for f, t, r in zip(forces, stamps, receive)])
    assert runs[0] == runs[1]
    assert sup.status().discontinuities == 2


def test_stale_sensor_times_out_and_resumes():
    sup = make()
    feed = in_contact(sup)
    assert sup.on_tick(feed.t + 0.04) is None
    command = sup.on_tick(feed.t + 0.06)
    assert command == Command(0.0, 0.0, 'fault', 'sensor_timeout')
    assert sup.status().timeouts == 1
    assert sup.on_tick(feed.t + 0.1).normal == 0.0    # keeps publishing zero
    feed.t += 0.2
    command = feed(50.0)                              # fresh sample: resume in approach
    assert command.fault == '' and command.state in ('approach', 'contact')
    assert abs(command.normal) <= 0.01
    feed(50.0, 10)
    assert sup.state == 'contact'


def test_latched_sensor_timeout_needs_reset():
    sup = make(latch_sensor_timeout=True)
    feed = in_contact(sup)
    sup.on_tick(feed.t + 0.06)
    feed.t += 0.1
    assert feed(50.0, 5).fault == 'sensor_timeout'
    ok, reason = sup.reset(now=feed.t + 0.2)
    assert not ok and 'stale' in reason
    ok, reason = sup.reset(now=feed.t)
    assert ok and reason == 'sensor_timeout cleared; state approach'


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf, 2500.0, -1e9])
def test_bad_samples_dropped_counted_and_fault(bad):
    sup = make()
    feed = in_contact(sup)
    for _ in range(9):
        assert feed(bad) is None
    assert sup.status().dropped_bad == 9 and sup.fault_name == ''
    feed(50.0)                                          # a good one resets the run
    for _ in range(9):
        feed(bad)
    command = feed(bad)
    assert command == Command(0.0, 0.0, 'fault', 'bad_samples')
    status = sup.status()
    assert status.dropped_bad == 19 and status.consecutive_bad == 10
    assert feed(50.0).normal == 0.0                      # latched
    assert sup.reset() == (True, 'bad_samples cleared; state approach')


def test_out_of_order_and_duplicate_stamps_never_reach_the_law():
    sup = make()
    feed = in_contact(sup)
    before = (sup.law.filtered_force, sup.law.command)
    assert sup.on_sample(80.0, feed.t, feed.t + 0.0005) is None          # duplicate
    assert sup.on_sample(80.0, feed.t - 0.01, feed.t + 0.0007) is None   # older
    assert sup.on_sample(80.0, math.nan, feed.t + 0.0008) is None
    assert (sup.law.filtered_force, sup.law.command) == before
    assert sup.status().dropped_stamp == 3
    command = sup.on_sample(50.0, None, feed.t + DT)     # no stamp: receive time
    assert command is not None and sup.status().samples == 300 + 4


def test_over_force_latches_and_reset_needs_the_force_back():
    sup = make()
    assert sup.force_limit == 100.0                      # 0 = 2 f_d
    feed = in_contact(sup)
    command = feed(150.0, 200)
    assert command == Command(0.0, 0.0, 'fault', 'over_force')
    ok, reason = sup.reset()
    assert not ok and 'still above the limit 100.0 N' in reason
    feed(50.0, 300)
    assert sup.reset() == (True, 'over_force cleared; state approach')
    assert feed(50.0).state == 'contact'
    assert make(force_limit=80.0).force_limit == 80.0


def test_bounded_retract_after_over_force():
    sup = make(retract_velocity=0.02, retract_time=0.1)
    feed = in_contact(sup)
    commands = []
    for _ in range(400):
        commands.append(feed(150.0))
    faulted = [c.normal for c in commands if c.fault == 'over_force']
    assert faulted[0] == 0.0
    assert min(faulted) == pytest.approx(-0.02) and max(faulted) == 0.0
    steps = np.diff(faulted)
    assert np.all(np.abs(steps[:20]) <= 50.0 * DT + 1e-12)      # ramps at max_acceleration
    assert faulted[-1] == 0.0 and sum(1 for v in faulted if v < 0.0) <= 100


def test_disable_stops_at_once_and_enable_refused_in_fault():
    sup = make()
    feed = in_contact(sup)
    feed(20.0, 20)
    assert sup.current_command().normal > 0.0
    assert sup.enable(False) == (True, 'disabled')
    assert sup.current_command() == Command(0.0, 0.0, 'disabled', '')
    sup.enable(True)
    sup.fault('frame_mismatch', 'wrench frame tool0 != expected sensor', feed.t)
    assert sup.fault('over_force').fault == 'frame_mismatch'     # the first fault wins
    assert sup.enabled and sup.state == 'fault'
    assert sup.enable(True) == (False, 'in fault frame_mismatch: call reset first')
    assert sup.enable(False) == (True, 'disabled')
    assert sup.state == 'fault'                              # disabling does not clear it
    assert sup.reset() == (True, 'frame_mismatch cleared; state disabled')
    with pytest.raises(ValueError, match='unknown fault'):
        sup.fault('gremlins')


def test_tare_averages_raw_samples_and_is_refused_in_contact():
    sup = make()
    feed = Feed(sup)
    assert sup.tare_start(4) == (True, 'taring over the next 4 samples')
    for force in (1.0, 2.0, 3.0, 6.0):
        feed(force)
    assert not sup.tare_active and sup.bias == 3.0
    sup.enable(True)
    feed(53.0, 700)
    assert sup.state == 'contact'
    assert sup.law.filtered_force == pytest.approx(50.0, abs=0.01)
    assert sup.tare_start() == (False, 'cannot tare in contact')
    sup.tare_clear()
    assert sup.bias == 0.0


def test_status_and_transitions_logged_once():
    sup = make()
    feed = in_contact(sup)
    feed(50.0, 1700)
    status = sup.status()
    assert (status.state, status.fault, status.enabled) == ('contact', '', True)
    assert status.samples == 2000 and status.dropped_bad == 0
    assert status.error_rms < 0.1 and status.force_limit == 100.0
    assert status.last_transition.to_state == 'contact'
    names = [(t.from_state, t.to_state) for t in sup.drain_transitions()]
    assert names == [('disabled', 'approach'), ('approach', 'contact')]
    assert sup.drain_transitions() == []
    assert [t.index for t in [status.last_transition]] == [2]


def test_configure_keeps_state_bias_and_counters_and_applies_the_new_limits(params):
    sup = make()
    feed = Feed(sup)
    sup.tare_start(4)
    feed(3.0, 4)
    feed(math.nan)
    sup.enable(True)
    feed(53.0, 300)
    assert sup.state == 'contact'
    law = sup.law
    before = (law.filtered_force, law.command, sup.status().transitions, sup.status().samples)
    sup.configure(SafetySettings.from_params(params, contact_threshold=30.0,
                                             tangential_velocity=0.004))
    status = sup.status()
    assert (sup.state, sup.bias, status.dropped_bad) == ('contact', 3.0, 1)
    assert (law.filtered_force, law.command, status.transitions, status.samples) == before
    assert sup.current_command().tangential == 0.004     # cut to the new bound at once
    assert sup.settings.contact_threshold == 30.0
    feed(23.0, 60)                                       # 20 N raw: below the new threshold
    assert sup.state == 'approach'
    assert 'below 30 N' in sup.status().reason


def test_configure_cuts_the_command_to_a_lower_bound(params):
    sup = make()
    sup.enable(True)
    feed = Feed(sup)
    feed(0.0, 20)
    assert sup.current_command().normal == pytest.approx(0.01)
    sup.configure(SafetySettings.from_params(params, approach_velocity=0.002))
    assert sup.current_command().normal == 0.002 and sup.law.command == 0.002
    command = feed(0.0)
    assert command.normal == 0.002
    with pytest.raises(TypeError, match='SafetySettings'):
        sup.configure(None)


# --------------------------------------------------------- oscillation trip in closed loop
def _first_fault(result):
    for k, fault in enumerate(result.fault):
        if fault:
            return k, fault
    return None, ''


FAST = {'command.max_velocity': 1.0, 'command.max_acceleration': 500.0}


@pytest.mark.parametrize('scenario, extra', [('ramp', {}), ('step', {}), ('ramp', FAST),
                                             ('step', FAST)])
def test_oscillation_trips_before_the_force_limit_with_4x_gains(params, scenario, extra):
    q = params.replace(**extra) if extra else params
    result = simulate(q, scenario, 6.0, supervised=True, gains=tuple(4.0 * PD))
    k, fault = _first_fault(result)
    assert fault == 'oscillation'
    limit = q.force_limit
    assert np.max(result.true_force[:k + 1]) < limit              # never reached 100 N
    assert np.all(result.command[k:] == 0.0)
    assert result.t[k] < 4.0


@pytest.mark.parametrize('scenario, gains, extra', [
    ('step', None, {}), ('step', PID, {}), ('ramp', None, {}), ('sine', PID, {}),
    ('sine', None, {}), ('ramp', None, {'sensor.noise_std': 0.5, 'sensor.seed': 7}),
    ('step', None, {'sensor.noise_std': 0.5}), ('ramp', tuple(3.0 * PD), {}),
])
def test_no_trip_on_the_papers_scenarios(params, scenario, gains, extra):
    q = params.replace(**extra) if extra else params
    duration = 21.0 if scenario == 'sine' else 6.0
    result = simulate(q, scenario, duration, supervised=True, gains=gains)
    assert _first_fault(result) == (None, '')
    assert result.state[-1] == 'contact'


# ------------------------------------------------------------------------ property test
LIMITS = dict(max_velocity=0.25, max_acceleration=50.0)
events = st.lists(st.tuples(
    st.sampled_from(['sample', 'sample', 'sample', 'tick', 'gap', 'reset', 'toggle']),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5.0, 150.0),
              st.sampled_from([0.0, 50.0, 3000.0])),
    st.one_of(st.sampled_from([0.001, 0.001, 0.0, -0.001, 0.05, 0.2, 2.0]),
              st.floats(-0.01, 0.1))),
    min_size=1, max_size=120)


@settings(max_examples=120, deadline=None)
@given(stream=events, retract=st.booleans(), latch=st.booleans())
def test_property_supervisor_commands(stream, retract, latch):
    safety = dict(retract_velocity=0.02 if retract else 0.0, retract_time=0.05,
                  latch_sensor_timeout=latch, max_bad_samples=3)
    sup = make(law_fields=dict(kp=0.02, kd=0.002, ki=0.5, **LIMITS), **safety)
    sup.enable(True)
    clock = 0.0
    last_accepted = None                  # independent model of which samples are accepted
    last = Command(0.0, 0.0, 'approach', '')
    for kind, force, delta in stream:
        if kind == 'gap':
            clock += 0.2
            continue
        if kind in ('reset', 'toggle'):
            if kind == 'reset':
                ok, reason = sup.reset(now=clock)
                stopped = ok and reason != 'no fault'
            else:
                sup.enable(not sup.enabled)
                stopped = True
            last = sup.current_command()
            if stopped:                    # a cleared fault and a toggle both stop at once
                assert last.normal == 0.0 and last.tangential == 0.0
            continue
        dt = None
        if kind == 'tick':
            command = sup.on_tick(clock)
        else:
            stamp = clock + delta
            good = math.isfinite(force) and abs(force) <= 2000.0
            accepted = good and (last_accepted is None or stamp > last_accepted)
            if accepted:
                dt = stamp - last_accepted if last_accepted is not None else 0.001
                if dt > 0.05:              # a stamp discontinuity: one nominal period
                    dt = min(0.001, 0.05)
                last_accepted = stamp
            clock = max(clock, stamp)
            command = sup.on_sample(force, stamp, clock)
            if not good and command is not None:
                assert command.fault == 'bad_samples' and command.normal == 0.0
            if good and not accepted:
                assert command is None
        if command is None:
            continue
        normal, tangential = command.normal, command.tangential
        assert math.isfinite(normal) and math.isfinite(tangential)
        assert abs(normal) <= 0.25 and 0.0 <= tangential <= 0.01
        if last_accepted is None:
            assert normal == 0.0 and tangential == 0.0             # before the first sample
        if command.state == 'fault':
            assert tangential == 0.0
            if command.fault == 'over_force' and retract:
                assert -0.02 <= normal <= 0.0
            else:
                assert normal == 0.0
        elif command.state == 'disabled':
            assert normal == 0.0 and tangential == 0.0
        elif command.state == 'approach':
            assert abs(normal) <= 0.01 and tangential == 0.0
        if dt is not None and command.state != 'fault' and last.state != 'fault':
            for new, old in ((normal, last.normal), (tangential, last.tangential)):
                slowdown = new * old >= 0.0 and abs(new) <= abs(old)
                assert slowdown or abs(new - old) <= 50.0 * dt * (1 + 1e-9) + 1e-15
        last = command


jumps = st.lists(st.tuples(
    st.one_of(st.floats(-5.0, 150.0), st.sampled_from([0.0, 20.0, 50.0, 90.0, math.nan])),
    st.sampled_from([0.001, 0.001, 0.002, 0.0005, 0.05, 0.0501, 0.3, 2.0, 1e3])),
    min_size=1, max_size=80)


@settings(max_examples=60, deadline=None)
@given(stream=jumps, ki=st.sampled_from([0.0, 0.5]))
def test_property_stamp_jumps_in_contact(stream, ki):
    sup = make(law_fields=dict(kp=0.02, kd=0.002, ki=ki, **LIMITS))
    feed = in_contact(sup)
    last = sup.current_command()
    receive = accepted = feed.t
    expected = 0
    for force, step in stream:
        stamp = feed.t + step
        feed.t = stamp
        receive += DT                                   # the receive clock never jumps
        command = sup.on_sample(force, stamp, receive)
        if command is None:
            continue
        dt = stamp - accepted
        accepted = stamp
        expected += dt > 0.05
        cap = dt if dt <= 0.05 else min(0.001, 0.05)
        if command.state != 'fault' and last.state != 'fault':
            for new, old in ((command.normal, last.normal), (command.tangential,
                                                             last.tangential)):
                slowdown = new * old >= 0.0 and abs(new) <= abs(old)
                assert slowdown or abs(new - old) <= 50.0 * cap * (1 + 1e-9) + 1e-15
        assert abs(command.normal) <= 0.25
        last = command
    assert sup.status().discontinuities == expected
