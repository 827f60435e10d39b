"""Surfaces whose stiffness changes (runtime.plant) and the online estimate (runtime.stiffness)."""

import math
import random

import numpy as np
import pytest

from forcectl_ros.base.errors import ParameterError, ParameterTypeError
from forcectl_ros.base.params import load_parameters, resolve
from forcectl_ros.runtime.plant import PlantSimulator, Surface
from forcectl_ros.runtime.stiffness import StiffnessEstimator

PAPER_PLANT = dict(robot_time_constant=0.05, delay=0.008, dt=0.001)


# ----------------------------------------------------------------------- the plant
@pytest.mark.parametrize('values, direction', [
    ((15000.0, 3000.0), 1.0), ((1000.0, 6000.0), 1.0), ((15000.0, 3000.0), -1.0)])
def test_force_is_continuous_at_a_change_and_its_slope_is_the_new_stiffness(values,
                                                                             direction):
    # Steady pressing (50 N at 3000 N/m), moving along y across [0.001, 0.002]; the robot
    # moves into the surface at a constant 1 mm/s so that every step has dx = 1e-6 m.
    y0 = -0.0045 if direction > 0 else 0.0065     # the crossing falls after the settling
    plant = PlantSimulator(**PAPER_PLANT, stiffness=3000.0, initial_penetration=50.0 / 3000.0,
                           y0=y0, tangential_velocity=0.01 * direction,
                           stiffness_positions=(0.001, 0.002), stiffness_values=values)
    for _ in range(400):            # the robot's velocity settles at the command
        plant.step(0.001, 0.01 * direction)
    forces, stiffness, xs = [], [], []
    for _ in range(400):
        plant.step(0.001, 0.01 * direction)
        forces.append(plant.true_force)
        stiffness.append(plant.active_stiffness)
        xs.append(plant.x)
    forces, stiffness, xs = np.array(forces), np.array(stiffness), np.array(xs)
    steps = np.diff(forces)
    dx = np.diff(xs)
    assert set(stiffness) >= set(values)    # both regions crossed
    changes = np.nonzero(np.diff(stiffness))[0]
    assert len(changes) == 2
    for i in changes:
        # the step into the new region: the old material's slope, no jump (a wall would
        # add (K_new - K_old) times the whole penetration, tens of newtons) ...
        assert steps[i] == pytest.approx(stiffness[i] * dx[i], rel=1e-6)
        # ... and from there on the new slope
        assert steps[i + 1] == pytest.approx(stiffness[i + 1] * dx[i + 1], rel=1e-6)
    # everywhere: df = K dx with K the material under the tool at the start of the step
    np.testing.assert_allclose(steps, stiffness[:-1] * dx, rtol=1e-6)


def test_a_change_out_of_contact_keeps_the_rest_position():
    plant = PlantSimulator(**PAPER_PLANT, stiffness=3000.0, initial_penetration=-0.001,
                           tangential_velocity=0.01, stiffness_positions=(0.0005,),
                           stiffness_values=(15000.0,))
    for _ in range(100):
        plant.step(0.0, 0.01)
    assert plant.active_stiffness == 15000.0 and plant.rest_offset == 0.0
    assert plant.true_force == 0.0


def test_run_time_profile_and_base_stiffness_changes_are_continuous():
    plant = PlantSimulator(**PAPER_PLANT, stiffness=3000.0, initial_penetration=50.0 / 3000.0)
    plant.step(0.0)
    before = plant.true_force
    plant.set_stiffness_profile([-1.0], [12000.0])    # the tool is already past -1 m
    assert plant.active_stiffness == 12000.0
    assert plant.true_force == pytest.approx(before, rel=1e-12)
    plant.step(0.001)
    plant.step(0.001)
    assert plant.true_force - before == pytest.approx(12000.0 * 0.001 * plant.dt / 0.05 * 0.001,
                                                      rel=1e-6)
    plant.set_stiffness_profile([], [])
    plant.stiffness = 6000.0                          # plant.stiffness live (sim_plant)
    force = plant.true_force
    plant.step(0.0)
    assert plant.active_stiffness == 6000.0
    assert abs(plant.true_force - force) < 0.01


@pytest.mark.parametrize('positions, values, key, rule', [
    ((0.02, 0.01), (1.0, 2.0), 'surface.stiffness_positions', 'strictly increasing'),
    ((0.02, 0.02), (1.0, 2.0), 'surface.stiffness_positions', 'strictly increasing'),
    ((0.02,), (1.0, 2.0), 'surface.stiffness_values', 'as many values'),
    ((0.02, 0.03), (1.0,), 'surface.stiffness_values', 'as many values'),
    ((0.02,), (0.0,), 'surface.stiffness_values', '> 0'),
    ((0.02,), (math.inf,), 'surface.stiffness_values', 'finite'),
    ((math.nan,), (1.0,), 'surface.stiffness_positions', 'finite'),
])
def test_bad_profiles_are_refused_with_one_line_naming_the_key(positions, values, key, rule):
    with pytest.raises(ParameterError, match=rf'^{key}: .*{rule}'):
        PlantSimulator(**PAPER_PLANT, stiffness_positions=positions, stiffness_values=values)
    plant = PlantSimulator(**PAPER_PLANT)
    with pytest.raises(ParameterError, match=rf'^{key}: .*{rule}'):
        plant.set_stiffness_profile(positions, values)
    assert plant.stiffness_profile == ((), ())
    with pytest.raises(ParameterError, match=rf'^{key}: .*{rule}'):
        resolve({'surface.stiffness_positions': list(positions),
                 'surface.stiffness_values': list(values)})


@pytest.mark.parametrize('text, expected', [
    ('[0.02, 0.05]', (0.02, 0.05)), ('[1, 2]', (1.0, 2.0)), ('[]', ()), ('', ()),
    ('[2e-2, 5E-2]', (0.02, 0.05)), ('[1e+00]', (1.0,))])   # YAML 1.1 reads these as text
def test_set_takes_yaml_flow_lists(text, expected):
    params = load_parameters(None, [f'surface.stiffness_positions={text}',
                                    'surface.stiffness_values=' + (
                                        '[3000' + ', 3000' * (len(expected) - 1) + ']'
                                        if expected else '[]')])
    assert params['surface.stiffness_positions'] == expected


@pytest.mark.parametrize('text', ['0.02', '[a, b]', '[0.02, true]', '{a: 1}', '[0.02',
                                  '[2e-2x]', "['0.02']"])
def test_set_refuses_what_is_not_a_list_of_numbers(text):
    with pytest.raises(ParameterTypeError, match=r'^surface\.stiffness_positions: must be a '
                                                 r'list of numbers'):
        load_parameters(None, [f'surface.stiffness_positions={text}'])


# ------------------------------------------------------------------- the estimator
def _open_loop(stiffness, commands, *, noise=0.2, seed=0, surface=None, positions=(),
               values=()):
    """Drive the plant with exogenous commands; return (forces, commands, true stiffness)."""
    plant = PlantSimulator(**PAPER_PLANT, stiffness=stiffness,
                           initial_penetration=50.0 / stiffness, noise_std=noise, seed=seed,
                           surface=surface, tangential_velocity=0.01 if surface else 0.0,
                           stiffness_positions=positions, stiffness_values=values)
    forces, truth = [], []
    for u in commands:
        forces.append(plant.measured_force)
        truth.append(plant.active_stiffness)
        plant.step(u, 0.01 if surface else 0.0)
    return np.array(forces), np.asarray(commands), np.array(truth)


def _estimate(forces, commands, *, initial=3000.0, dither=False, **kwargs):
    est = StiffnessEstimator(0.05, 0.008, 0.001, initial=initial, band_frequency=8.3,
                             dither_frequency=kwargs.pop('dither_frequency', 0.0), **kwargs)
    values, trusted = [], []
    for m, u in zip(forces, commands):
        est.observe(float(m), float(u), 0.001, True, dither)
        values.append(est.value)
        trusted.append(est.trusted)
    return est, np.array(values), np.array(trusted)


def _excitation(n, seed=1, amplitude=0.02):
    # A random multisine in the estimator's band: 4-15 Hz, exogenous (open loop).
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.001
    freqs = rng.uniform(4.0, 15.0, 6)
    phases = rng.uniform(0.0, 2.0 * np.pi, 6)
    return amplitude * np.sum(np.sin(2 * np.pi * freqs[:, None] * t + phases[:, None]), axis=0)


@pytest.mark.parametrize('stiffness', [1500.0, 3000.0, 15000.0, 40000.0])
@pytest.mark.parametrize('surface', [None, Surface('ramp', slope=0.02),
                                     Surface('sine', amplitude=0.0005, wavelength=0.1)],
                         ids=['flat', 'ramp', 'sine'])
def test_excited_estimate_converges_to_the_true_stiffness(stiffness, surface):
    # Open loop (no feedback: the least-squares cross-check is unbiased too), about 1.6 N
    # rms of force swing against 0.2 N of noise, a surface drifting under the tool (small
    # enough, at 40 000 N/m, to keep contact without a controller).
    commands = 2.0 * _excitation(3000) * 3000.0 / stiffness
    forces, commands, _ = _open_loop(stiffness, commands, surface=surface)
    assert forces.min() > 5.0
    est, values, trusted = _estimate(forces, commands)
    assert trusted[-1000:].mean() > 0.8
    assert values[-1] == pytest.approx(stiffness, rel=0.03)
    assert est.ringing_estimate == pytest.approx(stiffness, rel=0.05)


def test_a_calm_loop_holds_the_estimate_and_says_it_is_not_trusted():
    forces, commands, _ = _open_loop(3000.0, np.zeros(3000), noise=0.2,
                                     surface=Surface('ramp', slope=0.314))
    est, values, trusted = _estimate(forces, commands, initial=12345.0)
    assert not trusted.any()
    assert np.all(values == 12345.0) and est.updates == 0


def test_nothing_before_contact_and_a_restart_after_it():
    est = StiffnessEstimator(0.05, 0.008, 0.001, initial=3000.0)
    rng = random.Random(0)
    for _ in range(500):
        est.observe(rng.gauss(0.0, 50.0), rng.gauss(0.0, 0.1), 0.001, False)
    assert est.samples == 500 and math.isinf(est.uncertainty) and not est.trusted


def test_the_dither_lock_in_refreshes_a_decrease_the_calm_loop_cannot_show():
    # 15 000 -> 3 000 N/m at 1.5 s; a 5 Hz dither of 10 mm/s (about 0.5 N of ripple at
    # 3 000 N/m), noise 0.2 N: the ringing estimate has little to see, the lock-in does.
    n = 4000
    t = np.arange(n) * 0.001
    w = 2 * np.pi * 5.0
    commands = 0.01 * np.sin(w * t)
    forces, commands, truth = _open_loop(15000.0, commands, positions=(-1.0, 0.015),
                                         values=(15000.0, 3000.0),
                                         surface=Surface('ramp', slope=0.0))
    est, values, _ = _estimate(forces, commands, initial=15000.0, dither=True,
                               dither_frequency=w)
    change = int(np.argmax(truth < 10000.0))
    assert 1400 < change < 1600
    assert values[change - 1] == pytest.approx(15000.0, rel=0.05)
    assert values[change + 1000] == pytest.approx(3000.0, rel=0.05)   # within 1 s
    # the lock-in restarted (on its own change detector, or because the ringing estimate,
    # which the open-loop dither excites too, saw the new stiffness first) and agrees
    assert est.dither_estimate == pytest.approx(3000.0, rel=0.05)


def test_a_restarted_lock_in_is_unbiased_and_knows_its_scatter():
    # The decrease of the test above over 40 noise draws, 1.1 s after it: the lock-in
    # restarts on the change, waits for the band-pass to forget the old stiffness and
    # averages only what came after.  Its estimate is unbiased, its reported standard error
    # is its scatter, and what it publishes until it is trusted stays below the value from
    # before the decrease (the stiff side of the evidence).  (A restart from the fast
    # lock-in, which still held the old stiffness, scattered by 5 % while reporting 2.2 %.)
    n = 2600
    t = np.arange(n) * 0.001
    w = 2 * np.pi * 5.0
    commands = 0.01 * np.sin(w * t)
    errors, reported = [], []
    for seed in range(40):
        forces, commands, truth = _open_loop(15000.0, commands, positions=(-1.0, 0.015),
                                             values=(15000.0, 3000.0), seed=seed,
                                             surface=Surface('ramp', slope=0.0))
        est = StiffnessEstimator(0.05, 0.008, 0.001, initial=15000.0, band_frequency=8.3,
                                 dither_frequency=w)
        change = int(np.argmax(truth < 10000.0))
        highest = math.inf
        for k, (m, u) in enumerate(zip(forces, commands)):
            if k == change:
                highest = est.value
            est.observe(float(m), float(u), 0.001, True, True)
            if not est.trusted:
                assert est.value <= highest      # an uncertain estimate never raises it
            highest = max(highest, est.value) if k >= change else highest
        assert not est.restarting
        errors.append(est.dither_estimate / 3000.0 - 1.0)
        reported.append(est.dither_uncertainty)
    scatter = float(np.std(errors))
    assert abs(np.mean(errors)) < 2.5 * scatter / math.sqrt(len(errors))
    assert scatter < 0.03
    assert 0.67 < float(np.mean(reported)) / scatter < 1.5


@pytest.mark.parametrize('kwargs, key', [
    (dict(min_stiffness=5000.0, max_stiffness=4000.0), 'adapt.min_stiffness'),
    (dict(forgetting_time=0.0), 'adapt.forgetting_time'),
    (dict(max_uncertainty=math.nan), 'adapt.max_uncertainty'),
    (dict(band_frequency=600.0), 'adapt.band_frequency'),
    (dict(dither_frequency=-1.0), 'adapt.dither_frequency'),
])
def test_estimator_refuses_bad_settings(kwargs, key):
    with pytest.raises(ParameterError, match=rf'^{key}: '):
        StiffnessEstimator(0.05, 0.008, 0.001, initial=3000.0, **kwargs)


@pytest.mark.parametrize('q', [0.1, 0.3, 0.7, 5.0])
@pytest.mark.parametrize('frequency', [1.0, 8.3, 100.0, 400.0])
def test_a_restart_waits_four_time_constants_of_the_band_pass_whatever_its_poles(q, frequency):
    # Over-damped band-passes (q < 0.5) have two real poles: the slowest one sets the wait
    # (sqrt(a2), the radius of complex poles, is not even real for some of them).
    from forcectl_ros.runtime.stiffness import SETTLE

    est = StiffnessEstimator(0.05, 0.008, 0.001, initial=3000.0, band_frequency=frequency,
                             band_q=q)
    radius = max(abs(np.roots([1.0, est._a1, est._a2])))
    assert est._settle == math.ceil(-SETTLE / math.log(radius))
