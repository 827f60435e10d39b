"""Tests of forcectl_ros.runtime.control_law: discretisation, PID terms, limits, bumpless gains."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw

DT = 0.001
FREE = dict(max_velocity=1e6, max_acceleration=1e12)  # no saturation, no rate limit


def make(**fields):
    values = dict(force_setpoint=50.0, kp=0.004211, kd=0.001111, ki=0.0)
    values.update(fields)
    return ForceControlLaw(ControlLawSettings(**values))


def test_from_params_reads_paper_yaml():
    params = resolve(load_params_file(default_params_path()))
    s = ControlLawSettings.from_params(params)
    assert (s.kp, s.kd, s.ki) == (0.004211, 0.001111, 0.0)
    assert s.force_setpoint == 50.0
    assert s.filter_time_constant == 0.05
    assert s.max_velocity == 0.25
    assert s.max_acceleration == 50.0
    assert s.derivative_on == 'error'
    assert ControlLawSettings.from_params(params, kp=0.01).kp == 0.01


@pytest.mark.parametrize('field, value, match', [
    ('filter_time_constant', 0.0, 'filter.time_constant: must be > 0'),
    ('filter_time_constant', math.nan, 'filter.time_constant'),
    ('kp', -1.0, 'pid.kp: must be >= 0'),
    ('kd', math.inf, 'pid.kd'),
    ('max_velocity', 0.0, 'command.max_velocity: must be > 0'),
    ('max_acceleration', -5.0, 'command.max_acceleration'),
    ('i_clamp_min', 1.0, 'pid.i_clamp_max: must be >= pid.i_clamp_min'),
    ('derivative_on', 'output', 'pid.derivative_on: must be one of error, measurement'),
    ('antiwindup_strategy', 'clamp', 'pid.antiwindup_strategy: must be one of none'),
    ('tracking_time_constant', 0.0, 'pid.tracking_time_constant'),
])
def test_settings_reject_bad_values(field, value, match):
    with pytest.raises(ParameterError, match=match):
        ControlLawSettings(**{field: value})


@pytest.mark.parametrize('dt', [0.001, 0.0005, 0.004])
def test_filter_step_from_rest_is_exact_pole_on_current_sample(dt):
    law = make(kp=1e-9, kd=0.0, **FREE)
    tau = 0.05
    for k in range(40):
        law.update(10.0, dt)
        assert law.filtered_force == pytest.approx(10.0 * (1.0 - math.exp(-(k + 1) * dt / tau)),
                                                   rel=1e-12)


def test_filter_uses_each_samples_own_dt():
    law = make(kp=1e-9, kd=0.0, **FREE)
    law.update(10.0, 0.001)
    law.update(10.0, 0.003)
    # two exact pole steps: 1 - e^{-(0.001 + 0.003)/0.05}
    assert law.filtered_force == pytest.approx(10.0 * (1.0 - math.exp(-0.004 / 0.05)), rel=1e-12)


def test_proportional_and_derivative_kick_on_error():
    law = make(kp=0.004, kd=0.001, **FREE)
    u = law.update(0.0, DT)
    # at rest the previous error is 0: the set-point 50 N is a step -> kd * 50 / dt
    assert u == pytest.approx(0.004 * 50.0 + 0.001 * 50.0 / DT, rel=1e-12)
    assert law.error == 50.0


def test_derivative_on_measurement_has_no_setpoint_kick():
    law = make(kp=0.004, kd=0.001, derivative_on='measurement', **FREE)
    u0 = law.update(0.0, DT)
    assert u0 == pytest.approx(0.004 * 50.0, rel=1e-12)
    law.set_setpoint(60.0)
    u1 = law.update(0.0, DT)
    assert u1 - u0 == pytest.approx(0.004 * 10.0, rel=1e-9)
    on_error = make(kp=0.004, kd=0.001, **FREE)
    on_error.update(0.0, DT)
    on_error.set_setpoint(60.0)
    assert on_error.update(0.0, DT) - u0 == pytest.approx(0.004 * 10.0 + 0.001 * 10.0 / DT)


def test_derivative_filter_first_order():
    tf = 0.01
    law = make(kp=0.0, kd=0.001, derivative_filter_time_constant=tf, **FREE)
    u0 = law.update(0.0, DT)
    assert u0 == pytest.approx(0.001 * 50.0 / (tf + DT), rel=1e-12)
    u1 = law.update(0.0, DT)
    assert u1 == pytest.approx(tf / (tf + DT) * u0, rel=1e-12)


@pytest.mark.parametrize('on, tf', [('error', 0.0), ('error', 0.01), ('measurement', 0.0)])
def test_restart_drops_the_derivative_memory(on, tf):
    law = make(kp=0.004, kd=0.001, derivative_on=on, derivative_filter_time_constant=tf, **FREE)
    law.reset(filtered_force=50.0)
    law.update(50.0, DT)
    u = law.update(0.0, DT, restart=True)              # the force fell during a stamp jump
    alpha = 1.0 - math.exp(-DT / 0.05)
    assert law.filtered_force == pytest.approx(50.0 * (1.0 - alpha), rel=1e-12)
    assert u == pytest.approx(0.004 * law.error, rel=1e-12)   # P only: no derivative kick
    e1 = law.error
    u2 = law.update(0.0, DT)                           # the next sample differences against it
    e2 = law.error
    assert u2 == pytest.approx(0.004 * e2 + 0.001 * (e2 - e1) / (tf + DT), rel=1e-9)
    kicked = make(kp=0.004, kd=0.001, derivative_on=on, derivative_filter_time_constant=tf,
                  **FREE)
    kicked.reset(filtered_force=50.0)
    kicked.update(50.0, DT)
    assert kicked.update(0.0, DT) - u == pytest.approx(0.001 * e1 / (tf + DT), rel=1e-9)


def test_integral_forward_euler_and_clamp():
    law = make(kp=0.0, kd=0.0, ki=0.02, i_clamp_min=-0.05, i_clamp_max=0.05,
               antiwindup_strategy='none', **FREE)
    u0 = law.update(0.0, DT)
    assert u0 == 0.0                       # u[k] uses I[k-1]
    assert law.integral == pytest.approx(0.02 * 50.0 * DT)
    u1 = law.update(0.0, DT)
    assert u1 == pytest.approx(0.02 * 50.0 * DT)
    for _ in range(200):
        law.update(0.0, DT)
    assert law.integral == 0.05              # i_clamp_max is on the term, in m/s


def _saturated_integral(strategy):
    law = make(kp=0.004, kd=0.0, ki=0.02, max_velocity=0.1, max_acceleration=1e9,
               i_clamp_min=-1.0, i_clamp_max=1.0, antiwindup_strategy=strategy,
               tracking_time_constant=0.1)
    for _ in range(100):
        law.update(0.0, DT)                 # e = 50 N: kp e = 0.2 > 0.1, saturated
    return law


def test_antiwindup_strategies():
    assert _saturated_integral('none').integral == pytest.approx(100 * 0.02 * 50.0 * DT)
    assert _saturated_integral('conditional_integration').integral == 0.0
    # back calculation: I' = ki e + (u_sat - u)/T_t settles where both balance
    law = _saturated_integral('back_calculation')
    e, tt = 50.0, 0.1
    # fixed point of I += dt (ki e + (0.1 - (kp e + I)) / tt)
    i_star = 0.1 - 0.004 * e + 0.02 * e * tt
    assert law.integral < 100 * 0.02 * 50.0 * DT
    for _ in range(5000):
        law.update(0.0, DT)
    assert law.integral == pytest.approx(i_star, rel=1e-6)
    assert law.command == 0.1


def test_saturation_and_rate_limit():
    law = make(kp=0.01, kd=0.0, max_velocity=0.25, max_acceleration=50.0)
    commands = [law.update(0.0, DT) for _ in range(10)]
    assert commands[:5] == pytest.approx([0.05, 0.10, 0.15, 0.20, 0.25])
    assert max(commands) == 0.25
    law = make(kp=0.01, kd=0.0, max_velocity=0.25, max_acceleration=50.0)
    assert law.update(0.0, DT, max_velocity=0.01) == 0.01
    assert law.update(0.0, DT, max_velocity=0.0) == 0.0


@pytest.mark.parametrize('ki', [0.0, 0.01411])
def test_set_gains_is_bumpless(ki):
    law = make(kp=0.0053947, kd=0.0005154, ki=ki, i_clamp_min=-10.0, i_clamp_max=10.0, **FREE)
    for _ in range(3000):                 # open loop, constant 25 N: filter settled, e = 25 N
        before = law.update(25.0, DT)
    law.set_gains(3 * 0.0053947, 3 * 0.0005154, 3 * ki)
    after = law.update(25.0, DT)
    # without the transfer the output would jump by 2 kp e = 0.27 m/s.  Bumpless: with ki > 0
    # the integral takes the offset and the output moves by the previous sample's integral
    # increment (u[k] uses I[k-1]); a PD holds it in a term decaying with tracking_time_constant
    kp_old, kp_new = 0.0053947, 3 * 0.0053947
    if ki > 0.0:
        assert after - before == pytest.approx(ki * 25.0 * DT, abs=1e-12)
        assert law.integral == pytest.approx(after - kp_new * 25.0 + 3 * ki * 25.0 * DT,
                                             abs=1e-12)
    else:
        decay = -math.expm1(-DT / 0.1)
        assert after - before == pytest.approx((kp_new - kp_old) * 25.0 * decay, rel=1e-9)
    assert abs(after - before) < 0.003
    assert law.gains == (kp_new, 3 * 0.0005154, 3 * ki)


def test_set_gains_transfer_decays_to_the_new_pd():
    law = make(kp=0.004, kd=0.0, ki=0.0, tracking_time_constant=0.1, **FREE)
    law.update(30.0, DT)
    law.set_gains(0.008, 0.0, 0.0)
    for _ in range(2000):                 # 20 tracking time constants
        u = law.update(30.0, DT)
    assert u == pytest.approx(0.008 * law.error, rel=1e-8)


@pytest.mark.parametrize('kp, kd, ki, match', [
    (-1.0, 0.0, 0.0, 'pid.kp'), (0.0, math.nan, 0.0, 'pid.kd'), (0.0, 0.0, 0.0, 'must not all'),
])
def test_set_gains_rejects(kp, kd, ki, match):
    with pytest.raises(ParameterError, match=match):
        make().set_gains(kp, kd, ki)


@pytest.mark.parametrize('force, dt', [
    (math.nan, DT), (math.inf, DT), (-math.inf, DT), (10.0, 0.0), (10.0, -DT),
    (10.0, math.nan), (10.0, math.inf), (None, DT), ('10', DT),
])
def test_invalid_sample_never_reaches_the_filter(force, dt):
    law = make(max_velocity=0.25, max_acceleration=50.0)
    for _ in range(3):
        law.update(5.0, DT)
    state = (law.filtered_force, law.error, law.integral, law.command)
    assert law.update(force, dt) == state[3]
    assert (law.filtered_force, law.error, law.integral, law.command) == state


def test_reset_to_steady_contact():
    law = make(**FREE)
    law.reset(filtered_force=50.0)
    assert law.filtered_force == 50.0 and law.error == 0.0 and law.command == 0.0
    assert law.update(50.0, DT) == 0.0


LIMITS = dict(max_velocity=0.25, max_acceleration=50.0)
forces = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-1e3, 1e3), st.sampled_from([1e308, -1e308, 0.0]))
dts = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(1e-6, 0.05),
                st.sampled_from([0.0, -0.001, 1e-300, 1e300]))


@settings(max_examples=150, deadline=None)
@given(samples=st.lists(st.tuples(forces, dts), min_size=1, max_size=60),
       strategy=st.sampled_from(['none', 'conditional_integration', 'back_calculation']),
       on=st.sampled_from(['error', 'measurement']),
       tf=st.sampled_from([0.0, 0.01]),
       ki=st.sampled_from([0.0, 0.5]))
def test_property_commands_finite_bounded_rate_limited(samples, strategy, on, tf, ki):
    law = make(kp=0.01, kd=0.002, ki=ki, antiwindup_strategy=strategy, derivative_on=on,
               derivative_filter_time_constant=tf, **LIMITS)
    previous = 0.0
    for force, dt in samples:
        u = law.update(force, dt)
        assert math.isfinite(u)
        assert abs(u) <= LIMITS['max_velocity']
        valid = math.isfinite(force) and math.isfinite(dt) and dt > 0.0
        if valid:
            assert abs(u - previous) <= LIMITS['max_acceleration'] * dt * (1 + 1e-12) + 1e-15
        else:
            assert u == previous
        assert math.isfinite(law.filtered_force) and math.isfinite(law.integral)
        previous = u


def test_numpy_scalars_are_samples():
    import numpy as np

    law, twin = make(**FREE), make(**FREE)
    assert law.update(np.float32(10.0), np.float64(DT)) == twin.update(10.0, DT)
    assert law.update(np.int64(12), DT) == twin.update(12.0, DT)
    assert law.update(True, DT) == law.command        # a bool is not a force


def _settings(**fields):
    values = dict(force_setpoint=50.0, kp=0.004211, kd=0.001111, ki=0.0)
    values.update(fields)
    return ControlLawSettings(**values)


def test_configure_keeps_the_state_and_uses_the_new_filter():
    law = make(ki=0.5, **FREE)
    for _ in range(200):
        law.update(30.0, DT)
    before = (law.filtered_force, law.integral, law.command, law.error)
    law.configure(_settings(ki=0.5, filter_time_constant=0.02, **FREE))
    assert (law.filtered_force, law.integral, law.command, law.error) == before
    assert law.settings.filter_time_constant == 0.02
    yf = law.filtered_force
    law.update(30.0, DT)
    assert law.filtered_force == pytest.approx(yf + (1.0 - math.exp(-DT / 0.02)) * (30.0 - yf),
                                               rel=1e-12)


def test_configure_gains_equal_set_gains():
    law, twin = make(ki=0.5, **FREE), make(ki=0.5, **FREE)
    for force in (0.0, 10.0, 20.0, 25.0):
        law.update(force, DT)
        twin.update(force, DT)
    law.configure(_settings(kp=0.003, kd=0.0005, ki=0.2, **FREE))
    twin.set_gains(0.003, 0.0005, 0.2)
    assert law.gains == twin.gains == (0.003, 0.0005, 0.2)
    for force in (26.0, 27.0, 30.0):
        assert law.update(force, DT) == twin.update(force, DT)


def test_configure_tighter_limits_no_jump_then_effective():
    law = make(kp=0.001, kd=0.0, ki=2.0, antiwindup_strategy='none', **FREE)
    twin = make(kp=0.001, kd=0.0, ki=2.0, antiwindup_strategy='none', **FREE)
    for _ in range(100):
        law.update(40.0, DT)                            # e > 10 N: the integral reaches 0.05
        twin.update(40.0, DT)
    assert law.integral == 0.05
    law.configure(_settings(kp=0.001, kd=0.0, ki=2.0, antiwindup_strategy='none',
                            i_clamp_max=0.01, i_clamp_min=-0.01, **FREE))
    assert law.integral == 0.01                         # clamped at once ...
    u1, u_twin = law.update(40.0, DT), twin.update(40.0, DT)
    # ... and the 0.04 m/s cut off decays with tracking_time_constant 0.1 s: no jump
    assert u1 - u_twin == pytest.approx(-0.04 * (1.0 - math.exp(-DT / 0.1)), rel=1e-9)
    for _ in range(2000):
        u = law.update(40.0, DT)
    assert u == pytest.approx(0.001 * law.error + 0.01, abs=1e-9)
    law.configure(_settings(kp=0.001, kd=0.0, ki=2.0, max_velocity=0.01,
                            max_acceleration=1.0))
    assert law.command == 0.01                          # a lower bound: a slow-down at once


def test_configure_derivative_on_switch_has_no_kick():
    law = make(**FREE)
    law.reset(filtered_force=50.0)
    law.update(50.0, DT)
    law.configure(_settings(derivative_on='measurement', **FREE))
    law.set_setpoint(50.0)
    assert law.update(50.0, DT) == pytest.approx(0.0, abs=1e-15)
    law.configure(_settings(**FREE))
    assert law.update(50.0, DT) == pytest.approx(0.0, abs=1e-15)
    with pytest.raises(TypeError, match='ControlLawSettings'):
        law.configure({'kp': 1.0})
