"""Tests of forcectl_ros.runtime.supervisor: the safety state machine and its command bounds."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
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
    """Feed samples at 1 kHz with stamps = receive times (+ ``offset``: a stepped clock)."""

    def __init__(self, sup, t=0.0):
        self.sup = sup
        self.t = t
        self.offset = 0.0

    def __call__(self, force, n=1):
        out = None
        for _ in range(n):
            self.t += DT
            out = self.sup.on_sample(force, self.t + self.offset, self.t)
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
    feed.offset = 5.0                                   # the sensor clock steps 5 s
    command = feed(0.0)
    assert command.state == 'contact'                   # 11 ms of stamp time, not 5 s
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


# ------------------------------------------------------------------ stamps that lie (issue 10)
class Stream:
    """Samples 1 ms apart on the receive clock whose stamps a lying driver chooses."""

    def __init__(self, sup, t=0.0):
        self.sup = sup
        self.receive = t

    def __call__(self, force, stamp):
        self.receive += DT
        command = self.sup.on_sample(force, stamp, self.receive)
        return command if command is not None else self.sup.current_command()


def _lie(kind, k, t0):
    """Stamp of the k-th sample after the lie began at stamp t0 (None: a zero stamp)."""
    return {'frozen': t0,
            'frozen_after_jump': t0 + 3.0,
            'nan': math.nan,
            'creeping': t0 + k * 1e-9,              # advances, but by nothing (a ns as a us)
            }[kind]


@pytest.mark.parametrize('kind', ['frozen', 'frozen_after_jump', 'nan', 'creeping'])
def test_stamps_that_stop_advancing_trip_sensor_timeout_within_the_timeout(kind):
    sup = make()
    feed = in_contact(sup)
    feed(30.0, 50)                                    # the PD commands into the surface
    stream = Stream(sup, feed.t)
    fed = feed.t                                      # receive time of the last good sample
    held = sup.current_command().normal
    assert held > 0.01
    for k in range(1, 200):
        command = stream(30.0, _lie(kind, k, feed.t))
        if command.fault:
            break
        assert command.normal == pytest.approx(held, abs=50.0 * DT * 2)   # the held command
    assert command == Command(0.0, 0.0, 'fault', 'sensor_timeout')
    age = stream.receive - fed
    assert 0.05 < age <= 0.05 + DT + 1e-9            # within one sample of the timeout
    assert 'dropped for their stamp' in sup.status().reason or kind == 'frozen_after_jump'
    assert sup.watchdog_time == fed                   # no dropped sample fed it


@pytest.mark.parametrize('kind, first', [
    ('step_back', lambda t: t - 10.0),               # the sensor clock steps back 10 s
    ('outlier', None),                                # one far-future stamp, then normal again
    ('clock_switch', lambda t: 1e-3),                # another clock (sim time from 0)
    ('zero_stamps', lambda t: 'none'),               # the driver stops stamping
])
def test_a_consistent_new_timeline_is_re_anchored_after_max_bad_samples(kind, first):
    sup = make()                                       # safety.max_bad_samples = 10
    feed = in_contact(sup)
    stream = Stream(sup, feed.t)
    t = feed.t
    if kind == 'outlier':
        assert stream(50.0, t + 1e6).fault == ''      # accepted: a jump, not confirmed
        base = t
    else:
        base = first(t)
    answers = []
    for k in range(1, 30):
        stamp = None if base == 'none' else base + k * DT
        answers.append(stream(50.0, stamp))
        if sup.status().reanchors:
            break
    status = sup.status()
    assert status.reanchors == 1 and len(answers) == 10          # the 10th rejected sample
    assert status.state == 'contact' and status.fault == ''      # no fault, loop goes on
    assert sup.watchdog_time == stream.receive
    fed = sup.status().samples - status.dropped_stamp - status.dropped_bad
    for k in range(11, 60):
        stamp = None if base == 'none' else base + k * DT
        command = stream(50.0 + 0.1 * k, stamp)                   # every sample reaches the law
    status = sup.status()
    assert status.samples - status.dropped_stamp - status.dropped_bad == fed + 49
    assert command.state == 'contact' and command.fault == ''


def test_zero_stamps_mixed_with_real_ones_never_make_a_jump():
    sup = make()
    feed = in_contact(sup)
    stream = Stream(sup, feed.t)
    t = feed.t
    before = sup.status().discontinuities
    for k in range(1, 200):
        stream(50.0, None if k % 2 else t + k * DT)              # every other stamp zero
    status = sup.status()
    assert status.discontinuities == before and status.reanchors == 0
    assert status.dropped_stamp == 100 and status.fault == '' and status.state == 'contact'


def test_a_lone_jump_feeds_no_watchdog_and_a_stream_of_jumps_times_out():
    sup = make()
    feed = in_contact(sup)
    stream = Stream(sup, feed.t)
    fed = feed.t
    for k in range(1, 100):                             # each stamp 1 s after the previous
        command = stream(50.0, feed.t + k * 1.0)
        if command.fault:
            break
    assert command.fault == 'sensor_timeout' and 0.05 < stream.receive - fed <= 0.051
    assert 'unconfirmed stamp jumps' in sup.status().reason


stamp_lies = st.lists(st.tuples(
    st.sampled_from(['ok', 'ok', 'ok', 'frozen', 'back', 'future', 'zero', 'nan', 'random',
                     'nanforce', 'silence']),
    st.floats(0.0, 120.0)), min_size=1, max_size=150)


@settings(max_examples=150, deadline=None)
@given(stream=stamp_lies, ticks=st.booleans())
def test_property_no_command_stands_longer_than_the_timeout_without_a_fresh_sample(stream,
                                                                                   ticks):
    # Whatever the stamps do, a non-zero command is only ever published within
    # safety.wrench_timeout of the newest sample that fed the watchdog (ticks or not).
    sup = make()
    feed = in_contact(sup)
    receive, good = feed.t, feed.t
    for kind, force in stream:
        receive += 0.03 if kind == 'silence' else DT
        good += DT
        stamp = {'ok': good, 'frozen': good - 0.5, 'back': good - 10.0, 'future': good + 1e4,
                 'zero': None, 'nan': math.nan, 'random': (force * 7919.0) % 13.0,
                 'nanforce': good, 'silence': good}[kind]
        value = math.nan if kind == 'nanforce' else force
        command = sup.on_sample(value, stamp, receive) or sup.current_command()
        if command.normal != 0.0 and command.state != 'fault':
            assert receive - sup.watchdog_time <= 0.05 + 1e-9
        if ticks:
            tick = sup.on_tick(receive + 0.0005) or sup.current_command()
            if tick.normal != 0.0 and tick.state != 'fault':
                assert receive + 0.0005 - sup.watchdog_time <= 0.05 + 1e-9


def test_stale_sensor_times_out_and_resumes():
    sup = make()
    feed = in_contact(sup)
    assert sup.on_tick(feed.t + 0.04) is None
    command = sup.on_tick(feed.t + 0.06)
    assert command == Command(0.0, 0.0, 'fault', 'sensor_timeout')
    assert sup.status().timeouts == 1
    assert sup.on_tick(feed.t + 0.1).normal == 0.0    # keeps publishing zero
    feed.t += 0.2
    # The first sample after the silence jumps 0.2 s in its stamp: it reaches the law but
    # clears nothing until the next sample confirms the new timeline.
    assert feed(50.0).fault == 'sensor_timeout'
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
    # An unstamped sample in a stamped stream is on another clock (its receive time): dropped.
    assert sup.on_sample(50.0, None, feed.t + 0.0009) is None
    assert sup.status().dropped_stamp == 4
    command = sup.on_sample(50.0, feed.t + DT, feed.t + DT)
    assert command is not None and sup.status().samples == 300 + 5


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
    for force in (0.5, 1.0, 1.5, 2.0):
        feed(force)
    assert not sup.tare_active and sup.bias == 1.25
    assert sup.status().tare_result == 'tare done: bias 1.250 N from 4 samples'
    sup.enable(True)
    feed(51.25, 700)
    assert sup.state == 'contact'
    assert sup.law.filtered_force == pytest.approx(50.0, abs=0.01)
    assert sup.tare_start() == (False, 'cannot tare in contact')
    sup.tare_clear()
    assert sup.bias == 0.0


def test_tare_in_an_over_force_fault_is_refused_and_cannot_hide_the_force():
    # Issue 10 item 2: at 200 N in over_force a tare took 186 N as the bias and the reset
    # then held 230 N of true force in contact.
    sup = make()
    feed = in_contact(sup)
    assert feed(200.0, 30).fault == 'over_force'
    ok, message = sup.tare_start(20)
    assert not ok and message.startswith('cannot tare in fault over_force')
    feed(200.0, 100)
    assert sup.bias == 0.0
    ok, reason = sup.reset()
    assert not ok and 'still above the limit 100.0 N' in reason
    assert feed(200.0).normal == 0.0


@pytest.mark.parametrize('raw, ok', [(2.5, False), (1.9, True), (-30.0, True)])
def test_tare_is_refused_while_the_raw_force_is_above_the_contact_threshold(raw, ok):
    sup = make()
    feed = Feed(sup)
    feed(raw, 5)
    result, message = sup.tare_start(10)
    assert result == ok
    if not ok:
        assert message == (f'cannot tare: the raw force {raw:.1f} N is above '
                           'safety.contact_threshold 2 N (a bias must not hide contact force)')


def test_a_tare_in_progress_is_abandoned_when_force_comes():
    sup = make()
    feed = Feed(sup)
    sup.enable(True)
    assert sup.tare_start(50)[0]
    feed(0.5, 10)
    feed(30.0, 5)                                      # the tool touches while taring
    status = sup.status()
    assert status.bias == 0.0 and status.tare_pending == 0
    assert status.tare_result.startswith('tare abandoned after 10 samples: raw force 30.0 N')
    assert sup.drain_notes() == [status.tare_result]


def test_the_over_force_latch_sees_the_force_a_bias_took_away():
    sup = make()
    feed = Feed(sup)
    sup.tare_start(10)
    feed(1.9, 10)                                      # the largest bias a tare may take
    assert sup.bias == pytest.approx(1.9)
    sup.enable(True)
    feed(60.0, 300)
    assert sup.state == 'contact'
    command = feed(99.0, 800)                          # net 97.1 N, judged 99.0 N: no trip
    assert command.fault == '' and sup.judged_force == pytest.approx(99.0, abs=1e-3)
    command = feed(100.5, 300)                          # net 98.6 N, judged 100.5 N > 100 N
    assert command.fault == 'over_force'
    # The bias outlives a reset and a re-enable; the latch still judges it back in.
    feed(50.0, 300)
    assert sup.reset()[0] and sup.bias == pytest.approx(1.9)
    sup.enable(False)
    sup.enable(True)
    assert feed(100.5, 300).fault == 'over_force'


# ------------------------------------------------------- a wrong sensor, a bounded approach
def test_a_sign_flipped_sensor_trips_pulling_force_within_the_filter_time():
    sup = make()
    feed = in_contact(sup)
    feed(50.0, 500)
    commands = []
    for _ in range(200):
        commands.append(feed(-50.0))                   # the sensor's sign flips
        if commands[-1].fault:
            break
    assert commands[-1] == Command(0.0, 0.0, 'fault', 'pulling_force')
    # The filtered force falls from 50 toward -50 N and crosses -5 N after
    # tau_LP ln(100 / 45) = 39.9 ms; the approach bound holds the tool meanwhile.
    assert len(commands) == math.ceil(0.05 * math.log(100.0 / 45.0) / DT)
    assert all(abs(c.normal) <= 0.01 for c in commands[:-1])
    assert 'force_sign or axis.normal' in sup.status().reason
    ok, reason = sup.reset()
    assert not ok and 'still pulls' in reason
    feed(50.0, 300)
    assert sup.reset()[0]


def test_a_sensor_reading_below_zero_at_rest_can_be_reset_disabled_and_tared():
    # Enabled before taring a -10 N offset: pulling_force. Reset is refused while enabled
    # and pulling, a tare in a fault too; disabled, the reset goes through and the tare fixes
    # the offset (taring a negative reading hides no pressing force).
    sup = make()
    feed = Feed(sup)
    sup.enable(True)
    assert feed(-10.0, 100).fault == 'pulling_force'
    assert not sup.reset()[0] and not sup.tare_start(20)[0]
    sup.enable(False)
    assert sup.reset() == (True, 'pulling_force cleared; state disabled')
    assert sup.tare_start(20)[0]
    feed(-10.0, 20)
    assert sup.bias == -10.0
    feed(-10.0, 300)                                       # the filter follows the new zero
    assert sup.enable(True)[0]
    assert feed(-10.0, 200).fault == ''


def test_pressing_against_nothing_ends_in_no_contact_after_the_travel_limit():
    # A sensor on the wrong axis reads ~0 N: in approach the tool would push for ever.
    sup = make()
    feed = in_contact(sup)
    travelled = 0.0
    for _ in range(3000):
        command = feed(0.0)
        if command.fault:
            break
        travelled += command.normal * DT
    assert command == Command(0.0, 0.0, 'fault', 'no_contact')
    assert travelled == pytest.approx(0.01, abs=2e-5)       # safety.max_approach_distance
    status = sup.status()
    assert status.approach_travel == pytest.approx(0.01, abs=2e-5)
    assert 'axis.normal' in status.reason and 'max_approach_distance 10 mm' in status.reason
    # A careless operator cannot buy more travel with resets or re-enables.
    ok, reason = sup.reset()
    assert not ok and 'max_approach_distance' in reason
    assert sup.enable(False)[0] and not sup.enable(True)[0]
    # Raising the limit is the explicit way on; the next approach stops at the new limit.
    sup.configure(SafetySettings.from_params(
        resolve(load_params_file(default_params_path())), max_approach_distance=0.015))
    assert sup.reset()[0] and sup.enable(True)[0]
    for _ in range(1000):
        if feed(0.0).fault:
            break
    assert sup.fault_name == 'no_contact'
    assert sup.status().approach_travel == pytest.approx(0.015, abs=2e-5)


def test_the_approach_travel_restarts_only_when_the_force_confirms_contact():
    sup = make()
    feed = in_contact(sup)
    feed(0.0, 400)                                          # 4 mm without force
    assert sup.state == 'approach'
    assert sup.status().approach_travel == pytest.approx(0.004, abs=1e-4)
    feed(50.0, 300)                                         # the surface is there after all
    assert sup.state == 'contact' and sup.status().approach_travel == 0.0


def test_the_travel_limit_pushes_at_most_the_force_ceiling_into_the_modelled_surface(params):
    # 10 mm into 30 kN/m would be 300 N: the limit is capped at max_force / K = 6.67 mm.
    sup = make(params.replace(**{'plant.stiffness': 30000.0}), law_fields=dict(kp=0.0004,
                                                                               kd=0.0001))
    assert sup.settings.approach_limit == pytest.approx(200.0 / 30000.0)
    feed = in_contact(sup)
    travelled = 0.0
    for _ in range(2000):
        command = feed(0.0)
        if command.fault:
            break
        travelled += command.normal * DT
    assert command.fault == 'no_contact'
    assert travelled == pytest.approx(200.0 / 30000.0, abs=2e-5)
    assert 'capped at safety.max_force / plant.stiffness = 6.67 mm' in sup.status().reason


def test_a_crawling_stamp_clock_cannot_slow_the_over_force_latch():
    # Stamps 20 us apart while samples come every ms: the filter runs 50x slow in real time
    # and would need ~1 s to see a 200 N contact; the raw force above the limit for one
    # filter time constant of samples (50) latches over_force on its own.
    sup = make()
    feed = in_contact(sup)
    stream = Stream(sup, feed.t)
    for k in range(1, 200):
        command = stream(200.0, feed.t + k * 20e-6)
        if command.fault:
            break
    assert command.fault == 'over_force' and k == 50
    assert sup.status().reason.startswith('force 200.0 N above the limit 100.0 N for 50 '
                                          'samples in a row')
    assert sup.law.filtered_force < 100.0                    # the filter had not seen it


def test_the_force_ceiling_caps_every_limit_and_every_set_point(params):
    with pytest.raises(ParameterError, match=r'^force_setpoint: must be < safety.max_force '
                                             r'200 N \(got 1000000.0\)$'):
        SafetySettings.from_params(params.replace(force_setpoint=1e6))
    with pytest.raises(ParameterError, match='safety.force_limit: must be <= safety.max_force'):
        SafetySettings(force_limit=300.0)
    with pytest.raises(ParameterError, match='safety.max_force: must be <= safety.sensor_range'):
        SafetySettings(max_force=3000.0)
    sup = make(params)
    sup.law.set_setpoint(150.0)                             # 2 f_d would be 300 N
    assert sup.force_limit == 200.0


@pytest.mark.parametrize('field, value, message', [
    ('wrench_timeout', 1e-12, 'safety.wrench_timeout: must be >= 2 / control.rate = 0.002 s'),
    ('wrench_timeout', 0.0019, 'safety.wrench_timeout: must be >= 2 / control.rate'),
    ('max_approach_distance', 0.0, 'safety.max_approach_distance: must be > 0'),
    ('pull_force_limit', math.nan, 'safety.pull_force_limit: must be > 0'),
])
def test_protective_settings_have_physical_bounds(field, value, message):
    with pytest.raises(ParameterError, match=message):
        SafetySettings(**{field: value})
    SafetySettings(wrench_timeout=0.002)                    # exactly two periods: fine


adversary = st.lists(st.tuples(
    st.sampled_from(['ok', 'ok', 'ok', 'frozen', 'back', 'future', 'zero', 'nan', 'silence',
                     'duplicate', 'flip', 'axis', 'tare', 'reset', 'toggle']),
    st.integers(1, 600)), min_size=1, max_size=12)


@settings(max_examples=80, deadline=None)
@given(phases=adversary, start=st.sampled_from([0.0, 50.0]))
@example(phases=[('axis', 2500)], start=50.0)      # a wrong axis: the approach pushed on
@example(phases=[('frozen', 4000)], start=0.0)     # a frozen stamp: the command stood
@example(phases=[('ok', 300), ('back', 20), ('axis', 3000)], start=0.0)
def test_property_the_true_force_stays_below_the_limit_whatever_the_driver_and_operator_do(
        params, phases, start):
    # The measure of done: a robot and surface (PlantSimulator, the paper's plant) under the
    # supervisor, a sensor driver that lies about stamps, drops samples, sends NaN, flips the
    # sign or reads another axis, and an operator calling tare, reset and enable at any time.
    # The true force never exceeds the over-force limit (2 f_d = 100 N): each protection
    # reacts in time (a wrong axis can add K * max_approach_distance = 30 N to the 50 N held).
    values = dict(params)
    values.update({'plant.initial_penetration': start / 3000.0, 'surface.profile': 'flat'})
    p = resolve(values)
    plant = PlantSimulator.from_params(p, dt=DT)
    sup = make(p)
    sup.enable(True)
    receive = good = 0.0
    peak = plant.true_force
    command = sup.current_command()
    for kind, length in phases:
        if kind == 'tare':
            sup.tare_start(20)
        elif kind == 'reset':
            sup.reset(receive)
        elif kind == 'toggle':
            sup.enable(False)
            sup.enable(True)
        for j in range(length):
            plant.step(command.normal, command.tangential)
            peak = max(peak, plant.true_force)
            receive += DT
            good += DT
            force = plant.measured_force
            stamp = {'frozen': good - DT * (j + 1), 'back': good - 10.0,
                     'future': good + (1e4 if j == 0 else 0.0), 'zero': None,
                     'duplicate': good - DT * (j % 2)}.get(kind, good)
            if kind == 'nan':
                force = math.nan
            elif kind == 'flip':
                force = -force
            elif kind == 'axis':
                force = 0.0
            if kind != 'silence':
                answer = sup.on_sample(force, stamp, receive)
                command = answer if answer is not None else sup.current_command()
            tick = sup.on_tick(receive + 0.0005)
            if tick is not None:
                command = tick
    for _ in range(200):                                   # and the robot comes to rest
        plant.step(command.normal, command.tangential)
        peak = max(peak, plant.true_force)
        receive += DT
        tick = sup.on_tick(receive)
        if tick is not None:
            command = tick
    assert peak < sup.force_limit, (peak, sup.status().fault, sup.status().reason)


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
    feed(1.5, 4)
    feed(math.nan)
    sup.enable(True)
    feed(51.5, 300)
    assert sup.state == 'contact'
    law = sup.law
    before = (law.filtered_force, law.command, sup.status().transitions, sup.status().samples)
    sup.configure(SafetySettings.from_params(params, contact_threshold=30.0,
                                             tangential_velocity=0.004))
    status = sup.status()
    assert (sup.state, sup.bias, status.dropped_bad) == ('contact', 1.5, 1)
    assert (law.filtered_force, law.command, status.transitions, status.samples) == before
    assert sup.current_command().tangential == 0.004     # cut to the new bound at once
    assert sup.settings.contact_threshold == 30.0
    feed(21.5, 60)                                       # 20 N raw: below the new threshold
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


@pytest.mark.parametrize('gains', [PD, PID], ids=['PD', 'PID'])
@pytest.mark.parametrize('start_force', [50.0, 20.0, 80.0])
def test_a_loop_started_in_contact_reads_the_force_it_has(params, gains, start_force):
    # Enabled with the tool already pressing (autostart, a restart in contact), wired as the
    # node wires it (no simulate() start state): the filter starts at the first sample. From
    # 0 N the filter read a step and the law's derivative answered it: the 50 N start dipped
    # to 25.5 N here (20 N: 16.4 N, 80 N: 41.6 N), and over DDS a node pushed to 106 N.
    kp, kd, ki = (float(g) for g in gains)
    q = params.replace(**{'plant.initial_penetration': start_force / params['plant.stiffness'],
                          'pid.kp': kp, 'pid.kd': kd, 'pid.ki': ki})
    sup = Supervisor(ForceControlLaw(ControlLawSettings.from_params(q)),
                     SafetySettings.from_params(q))
    plant = PlantSimulator.from_params(q, dt=DT)
    sup.enable(True, 0.0)
    command, forces, filtered = 0.0, [], []
    for k in range(1500):
        answer = sup.on_sample(plant.measured_force, k * DT, k * DT)
        command = answer.normal if answer is not None else command
        filtered.append(sup.status().filtered_force)
        plant.step(command)
        forces.append(plant.true_force)
    assert sup.fault_name == '' and sup.state == 'contact'
    assert filtered[0] == pytest.approx(start_force, abs=1e-9)
    f_d = q['force_setpoint']
    if start_force == f_d:      # at the equilibrium: nothing to do
        assert max(abs(f - f_d) for f in forces) < 0.5
    else:                       # a set-point step from an equilibrium (the PID: 24 %)
        assert max(forces) < max(start_force, f_d) + 0.3 * abs(f_d - start_force)
        assert forces[-1] == pytest.approx(f_d, abs=1.0)


# ------------------------------------------------------------------------ property test
LIMITS = dict(max_velocity=0.25, max_acceleration=50.0)
events = st.lists(st.tuples(
    st.sampled_from(['sample', 'sample', 'sample', 'tick', 'gap', 'reset', 'toggle']),
    st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-5.0, 150.0),
              st.sampled_from([0.0, 50.0, 3000.0])),
    st.one_of(st.sampled_from([0.001, 0.001, 0.0, -0.001, 0.05, 0.2, 2.0]),
              st.floats(-0.01, 0.1))),
    min_size=1, max_size=120)


class StampModel:
    """An independent model of the stamp rules: which samples reach the law, with which dt."""

    FLOOR = 0.01 * DT          # a smaller step is no step
    TIMEOUT = 0.05             # safety.wrench_timeout

    def __init__(self, reanchor_after):
        self.reanchor_after = max(2, reanchor_after)
        self.last = None
        self.run = None        # (stamp, count) of rejected samples advancing regularly

    def __call__(self, stamp):
        """Return (accepted, dt, feeds)."""
        if self.last is None:
            self.last = stamp
            return True, DT, True
        step = stamp - self.last
        if step >= self.FLOOR:
            self.last, self.run = stamp, None
            return (True, DT, False) if step > self.TIMEOUT else (True, step, True)
        if self.run is not None and self.FLOOR <= stamp - self.run[0] <= self.TIMEOUT:
            count = self.run[1] + 1
        else:
            count = 1
        if count >= self.reanchor_after:
            self.last, self.run = stamp, None
            return True, DT, True
        self.run = (stamp, count)
        return False, None, False


@settings(max_examples=120, deadline=None)
@given(stream=events, retract=st.booleans(), latch=st.booleans())
def test_property_supervisor_commands(stream, retract, latch):
    safety = dict(retract_velocity=0.02 if retract else 0.0, retract_time=0.05,
                  latch_sensor_timeout=latch, max_bad_samples=3)
    sup = make(law_fields=dict(kp=0.02, kd=0.002, ki=0.5, **LIMITS), **safety)
    sup.enable(True)
    clock = 0.0
    model = StampModel(3)
    accepted_any = False
    accepted_count = 0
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
            accepted = False
            if good:
                accepted, dt, _ = model(stamp)
                accepted_any |= accepted
                accepted_count += accepted
            clock = max(clock, stamp)
            command = sup.on_sample(force, stamp, clock)
            if not good and command is not None:
                assert command.fault in ('bad_samples', 'sensor_timeout')
                assert command.normal == 0.0
            if good and not accepted:      # dropped: the previous command, or a timeout
                assert command is None or (command.fault == 'sensor_timeout'
                                           and command.normal == 0.0)
        if command is None:
            continue
        normal, tangential = command.normal, command.tangential
        assert math.isfinite(normal) and math.isfinite(tangential)
        assert abs(normal) <= 0.25 and 0.0 <= tangential <= 0.01
        if not accepted_any:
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
    status = sup.status()
    assert status.samples - status.dropped_bad - status.dropped_stamp == accepted_count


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
