"""Tests of runtime.plant and runtime.simulation (nonlinear loop vs linear path)."""

import math

import numpy as np
import pytest

from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.plant import PlantSimulator, Surface
from forcectl_ros.runtime.simulation import (
    Scenario,
    closed_loop_poles,
    loop_polynomials,
    simulate,
    simulate_linear,
)

PAPER = Plant(robot_time_constant=0.05, delay=0.008, stiffness=3000.0, filter_time_constant=0.05)
PD = PidGains(0.004211, 0.001111)
PID = PidGains(0.0053947, 0.0005154, 0.01411)
UNLIMITED = {'command.max_velocity': 1e6, 'command.max_acceleration': 1e12,
             'pid.i_clamp_min': -10.0, 'pid.i_clamp_max': 10.0}


@pytest.fixture(scope='module')
def params():
    return resolve(load_params_file(default_params_path()))


# ------------------------------------------------------------------------------ surface
@pytest.mark.parametrize('y, expected', [(-1.0, 0.0), (0.2, 0.0), (0.3, 0.314 * 0.1),
                                         (1.2, 0.314 * 1.0)])
def test_ramp_surface(y, expected):
    surface = Surface('ramp', slope=0.314, start=0.2)
    assert surface.height(y) == pytest.approx(expected, rel=1e-12)


def test_trapezoid_surface_segments_and_period():
    s = Surface('trapezoid', slope=0.5, amplitude=0.01, wavelength=0.1, start=0.0)
    rise = 0.01 / 0.5                       # 0.02 m up, 0.03 top, 0.02 down, 0.03 bottom
    assert s.height(0.01) == pytest.approx(0.005)
    assert s.height(rise + 0.01) == pytest.approx(0.01)
    assert s.height(rise + 0.03 + 0.01) == pytest.approx(0.005)
    assert s.height(2 * rise + 0.03 + 0.01) == 0.0
    for y in (0.013, 0.027, 0.061, 0.095):
        assert s.height(y + 0.1) == pytest.approx(s.height(y), abs=1e-12)
        assert s.height(y + 0.3) == pytest.approx(s.height(y), abs=1e-12)


def test_sine_surface():
    s = Surface('sine', amplitude=0.01, wavelength=0.1, start=0.05)
    assert s.height(0.05) == 0.0
    assert s.height(0.075) == pytest.approx(0.01, rel=1e-12)
    assert s.height(0.125) == pytest.approx(-0.01, rel=1e-12)
    assert Surface('flat').height(3.0) == 0.0


@pytest.mark.parametrize('kwargs, match', [
    (dict(profile='bumpy'), 'surface.profile'),
    (dict(profile='trapezoid', slope=0.0, amplitude=0.01), 'surface.slope: must be > 0'),
    (dict(profile='trapezoid', slope=0.1, amplitude=0.01, wavelength=0.1),
     'surface.wavelength: must be >= 2 amplitude / slope = 0.2'),
    (dict(profile='sine', amplitude=-0.01), 'surface.amplitude'),
    (dict(profile='sine', wavelength=0.0), 'surface.wavelength: must be > 0'),
])
def test_surface_rejects(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        Surface(**kwargs)


# -------------------------------------------------------------------------------- plant
def test_plant_euler_integration_and_sign():
    plant = PlantSimulator(robot_time_constant=0.05, stiffness=3000.0, delay=0.0, dt=0.001)
    assert plant.true_force == 0.0
    plant.step(0.1)                       # x[1] = x[0] + dt v[0] = 0, v[1] = dt/tau 0.1
    assert plant.x == 0.0 and plant.normal_velocity == pytest.approx(0.002)
    plant.step(0.1)
    assert plant.x == pytest.approx(0.001 * 0.002)
    assert plant.true_force == pytest.approx(3000.0 * 0.001 * 0.002)
    pulled = PlantSimulator(delay=0.0, initial_penetration=0.001)
    assert pulled.true_force == pytest.approx(3.0)
    for _ in range(200):
        pulled.step(-0.05)
    assert pulled.x < 0.0 and pulled.true_force == 0.0       # unilateral contact


def test_plant_delay_is_an_exact_sample_buffer():
    plant = PlantSimulator(delay=0.008, dt=0.001, initial_penetration=0.01)
    assert plant.delay_samples == 8
    truth, sensed = [plant.true_force], [plant.measured_force]
    for k in range(100):
        sensed.append(plant.step(0.05 * math.sin(k / 7.0)))
        truth.append(plant.true_force)
    assert sensed[:9] == [30.0] * 9                            # the resting force, 8 samples
    assert sensed[8:] == truth[:-8]


def test_plant_surface_pushes_force_up():
    surface = Surface('ramp', slope=0.314, start=0.0)
    plant = PlantSimulator(delay=0.0, surface=surface, initial_penetration=50.0 / 3000.0,
                           tangential_velocity=0.01)
    for _ in range(1000):
        plant.step(0.0, 0.01)
    assert plant.y == pytest.approx(0.01)
    assert plant.surface_x == pytest.approx(0.314 * 0.01)
    assert plant.true_force == pytest.approx(50.0 + 3000.0 * 0.314 * 0.01)


def test_plant_noise_is_seeded_and_bias_added():
    def run(seed):
        plant = PlantSimulator(delay=0.0, initial_penetration=0.01, noise_std=0.5, bias=2.0,
                               seed=seed)
        return np.array([plant.step(0.0) for _ in range(20000)])

    a, b, c = run(3), run(3), run(4)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.mean(a) == pytest.approx(32.0, abs=0.02)
    assert np.std(a) == pytest.approx(0.5, rel=0.03)


def test_plant_from_params(params):
    plant = PlantSimulator.from_params(params)
    assert plant.delay_samples == 8 and plant.dt == 0.001
    assert plant.surface.profile == 'ramp' and plant.true_force == 0.0
    with pytest.raises(ParameterError, match='plant.stiffness'):
        PlantSimulator(stiffness=-1.0)


# ----------------------------------------------------------------------- linear vs nonlinear
CASES = [
    ('step', PD, {}),
    ('step', PID, {}),
    ('step', PD, {'pid.derivative_on': 'measurement'}),
    ('step', PID, {'pid.derivative_filter_time_constant': 0.005}),
    ('ramp', PD, {}),
    ('ramp', PID, {}),
    ('sine', PID, {}),
    ('sine', PD, {'pid.derivative_filter_time_constant': 0.002,
                  'pid.derivative_on': 'measurement'}),
]


@pytest.mark.parametrize('scenario, gains, extra', CASES)
def test_linear_path_equals_nonlinear_loop(params, scenario, gains, extra):
    q = params.replace(**UNLIMITED, **extra)
    duration = 12.0 if scenario == 'sine' else 4.0
    result = simulate(q, scenario, duration, gains=gains)
    linear = simulate_linear(PAPER, gains, rate=1000.0, setpoint=result.setpoint,
                             disturbance=result.surface_x,
                             initial_force=0.0 if scenario == 'step' else 50.0,
                             derivative_on=q['pid.derivative_on'],
                             derivative_filter_time_constant=q[
                                 'pid.derivative_filter_time_constant'])
    assert np.max(np.abs(result.true_force)) > 40.0
    np.testing.assert_allclose(linear.true_force, result.true_force, rtol=0, atol=1e-9)
    np.testing.assert_allclose(linear.filtered_force, result.filtered_force, rtol=0, atol=1e-9)
    np.testing.assert_allclose(linear.command, result.command, rtol=0, atol=1e-9)


def test_poles_match_characteristic_polynomial_for_pd():
    poles = np.sort_complex(closed_loop_poles(PAPER, PD, 1000.0))
    roots = np.sort_complex(np.roots(loop_polynomials(PAPER, (PD.kp, PD.kd, PD.ki),
                                                      1000.0)['characteristic']))
    np.testing.assert_allclose(poles, roots, atol=1e-9)
    assert len(poles) == 8 + 3
    assert np.max(np.abs(poles)) == pytest.approx(0.99687175, abs=1e-8)


@pytest.mark.parametrize('factor, grows', [(3.0, False), (3.3, True)])
def test_pole_radius_predicts_growth(factor, grows):
    gains = PD.scaled(factor)
    radius = np.max(np.abs(closed_loop_poles(PAPER, gains, 1000.0)))
    xd = np.where(np.arange(8001) >= 1000, 1e-5, 0.0)      # a 0.03 N bump at t = 1 s
    e = simulate_linear(PAPER, gains, rate=1000.0, setpoint=50.0, disturbance=xd,
                        initial_force=50.0).error
    late, early = np.ptp(e[7000:]), np.ptp(e[3000:4000])
    assert bool(radius > 1.0) is grows
    assert bool(late > early) is grows


# ---------------------------------------------------------------------------- scenarios
def test_scenarios_from_params(params):
    step = Scenario.from_params(params, 'step')
    assert (step.duration, step.setpoint, step.initial_force, step.onset) == (3.0, 50.0, 0.0, 0.0)
    ramp = Scenario.from_params(params, 'ramp')
    assert ramp.surface.profile == 'ramp' and ramp.initial_force == 50.0
    assert ramp.y0 == pytest.approx(-0.01) and ramp.duration == 6.0
    sine = Scenario.from_params(params, 'sine')
    assert sine.period == pytest.approx(10.0) and sine.duration == pytest.approx(31.0)
    with pytest.raises(ParameterError, match='scenario: must be one of step, ramp'):
        Scenario.from_params(params, 'spiral')
    with pytest.raises(ParameterError, match='duration: must be > 0'):
        Scenario.from_params(params, 'step', -1.0)
    with pytest.raises(ParameterError, match='task.tangential_velocity: must be > 0'):
        Scenario.from_params(params.replace(**{'task.tangential_velocity': 0.0}), 'ramp')


def test_ramp_onset_and_steady_contact(params):
    result = simulate(params, 'ramp')
    assert len(result.t) == 6001 and result.t[-1] == pytest.approx(6.0)
    onset = int(1000)
    assert np.all(result.surface_x[:onset + 1] == 0.0) and result.surface_x[onset + 5] > 0.0
    assert np.all(result.true_force[:onset + 1] == pytest.approx(50.0, abs=1e-12))
    assert result.summary.stable and not result.summary.lost_contact
    assert result.state == ('contact',) * len(result.t)


def test_supervised_step_approaches_then_contacts(params):
    result = simulate(params, 'step', 3.0, supervised=True)
    states = list(result.state)
    first_contact = states.index('contact')
    assert set(states[:first_contact]) == {'approach'}
    assert np.max(np.abs(result.command[:first_contact])) <= 0.01
    assert np.all(result.tangential_command[:first_contact] == 0.0)
    assert result.tangential_command[-1] == pytest.approx(0.01)
    assert result.filtered_force[first_contact] > 4.0
    assert abs(result.true_force[-1] - 50.0) < 0.5
    assert not any(result.fault)


def test_surface_scenario_over_a_trapezoid(params):
    q = params.replace(**{'surface.profile': 'trapezoid', 'surface.slope': 0.314})
    result = simulate(q, 'surface', 11.0)
    assert np.max(result.surface_x) == pytest.approx(0.01)
    # the flanks are ramps of rate M = 0.00314 m/s: |e| about M/Kp = 0.75 N on each flank
    assert result.summary.max_abs_force_error == pytest.approx(0.7457, abs=0.05)
    assert math.isnan(result.summary.overshoot_percent)


def test_supervised_simulation_is_the_documented_sample_loop(params):
    # the order the nodes follow in lockstep: sample k (stamp k dt) -> command -> plant.step
    from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
    from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

    q = params.replace(**{'sensor.noise_std': 0.3, 'sensor.seed': 5})
    result = simulate(q, 'ramp', 2.0, supervised=True)
    law = ForceControlLaw(ControlLawSettings.from_params(q))
    law.reset(filtered_force=50.0)
    supervisor = Supervisor(law, SafetySettings.from_params(q))
    supervisor.enable(True)
    scenario = Scenario.from_params(q, 'ramp', 2.0)
    plant = PlantSimulator.from_params(q, dt=0.001, surface=scenario.surface, y0=scenario.y0,
                                       tangential_velocity=0.01, initial_penetration=50 / 3000)
    normal, tangential = [], []
    for k in range(len(result.t)):
        command = supervisor.on_sample(plant.measured_force, k * 0.001, k * 0.001)
        normal.append(command.normal)
        tangential.append(command.tangential)
        plant.step(command.normal, command.tangential, 0.001)
    assert np.array_equal(result.command, normal)
    assert np.array_equal(result.tangential_command, tangential)


SWITCHES = [
    (Surface('sine', amplitude=0.01, wavelength=0.025), Surface('ramp', slope=0.314)),
    (Surface('ramp', slope=0.314), Surface('sine', amplitude=0.01, wavelength=0.025)),
    (Surface('sine', amplitude=0.01, wavelength=0.025), Surface('flat')),
    (Surface('flat'), Surface('trapezoid', slope=0.5, amplitude=0.004, wavelength=0.05,
                              start=-0.001)),
]


@pytest.mark.parametrize('old, new', SWITCHES, ids=['sine-ramp', 'ramp-sine', 'sine-flat',
                                                    'flat-trapezoid'])
@pytest.mark.parametrize('switch_y', [0.0031, 0.0117])
def test_a_surface_change_at_run_time_is_continuous_under_the_tool(old, new, switch_y):
    # The tool slides at 0.01 m/s pressed 50/3000 m in; the surface changes at switch_y.
    plant = PlantSimulator(surface=old, initial_penetration=50.0 / 3000.0,
                           tangential_velocity=0.01)
    forces = []
    while plant.y < switch_y:
        plant.step(0.0, 0.01)
        forces.append(plant.true_force)
    before = plant.surface_x
    jump = 3000.0 * (new.height(plant.y) - before)     # what replacing it outright does
    offset = plant.set_surface(new)
    assert plant.surface_x == pytest.approx(before, abs=1e-15)
    assert offset == pytest.approx(before - new.height(plant.y), abs=1e-15)
    for _ in range(20):
        plant.step(0.0, 0.01)
        forces.append(plant.true_force)
    steps = np.abs(np.diff(forces))
    # Each 1 ms step moves the tool 10 um: the force changes by at most K * slope * 10 um.
    assert np.max(steps) <= 3000.0 * 2.52 * 1e-5 + 1e-9
    assert plant.surface_x == pytest.approx(new.height(plant.y) + offset, abs=1e-15)
    if abs(jump) > 1.0:
        raw = PlantSimulator(surface=old, initial_penetration=50.0 / 3000.0,
                             tangential_velocity=0.01)
        while raw.y < switch_y:
            raw.step(0.0, 0.01)
        previous = raw.true_force
        raw.set_surface(new, continuous=False)
        assert raw.true_force - previous == pytest.approx(jump, rel=1e-9)
