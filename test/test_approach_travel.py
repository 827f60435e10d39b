"""
The approach travel bound against the robot's real travel (``safety.max_approach_distance``).

A sensor that reads nothing in contact (another axis, a broken cable) leaves the approach
travel as the only protection: the supervisor integrates the commands and trips
``no_contact`` at the limit.  That only protects if the count covers what the robot really
does.  The reference here is independent of the supervisor's own model: the project's
:class:`~forcectl_ros.runtime.plant.PlantSimulator` robot (explicit Euler, ``tau`` = 50 ms)
behind a command delay of ``plant.delay`` samples, run on the wall clock one millisecond at a
time and executing the last published command until the next one arrives (what a robot
driver does), whatever the controller's samples, stamps and stalls are.
"""

import collections
import copy

import pytest

from forcectl_ros.base.errors import ParameterError
from forcectl_ros.base.params import default_params_path, load_params_file, resolve
from forcectl_ros.runtime.control_law import ControlLawSettings, ForceControlLaw
from forcectl_ros.runtime.plant import PlantSimulator
from forcectl_ros.runtime.supervisor import SafetySettings, Supervisor

MS = 0.001
TOLERANCE = 1e-4   # [m] 0.1 mm = 0.3 N at 3000 N/m: the reference's Euler step and one sample


@pytest.fixture(scope='module')
def params():
    return resolve(load_params_file(default_params_path()))


class Robot:
    """The reference robot: delay of ``plant.delay``, then PlantSimulator's velocity lag."""

    def __init__(self, params):
        self.plant = PlantSimulator.from_params(params, dt=MS, initial_penetration=-1.0)
        self.delay = collections.deque([0.0] * round(params['plant.delay'] / MS))

    def run(self, command, ms=1):
        for _ in range(ms):
            self.delay.append(command)
            self.plant.step(self.delay.popleft())

    def coast(self):
        """Run with zero commands until it stands; return its position [m]."""
        self.run(0.0, 1000)
        return self.plant.x


class Loop:
    """Supervisor + reference robot on a 1 ms wall clock; samples arrive when told."""

    def __init__(self, params):
        law = ForceControlLaw(ControlLawSettings.from_params(params))
        self.sup = Supervisor(law, SafetySettings.from_params(params))
        self.robot = Robot(params)
        self.now = 0.0
        self.stamp = 0.0
        self.command = 0.0
        self.sup.enable(True, 0.0)

    def sample(self, force, stamp):
        answer = self.sup.on_sample(force, stamp, self.now)
        if answer is not None:
            self.command = answer.normal

    def tick(self):
        answer = self.sup.on_tick(self.now)
        if answer is not None:
            self.command = answer.normal

    def advance(self, ms=1):
        self.robot.run(self.command, ms)
        self.now += ms * MS

    def steady(self, force, n):
        """``n`` samples at 1 kHz, stamps = receive times."""
        for _ in range(n):
            self.stamp += MS
            self.sample(force, self.stamp)
            self.advance()


def _pressed(params, force=50.0):
    # In contact (the filter above threshold + hysteresis), then 100 ms at ``force``: the
    # lower it is, the faster the law drives the robot into the surface.
    loop = Loop(params)
    loop.steady(50.0, 300)
    assert loop.sup.state == 'contact'
    loop.steady(force, 100)
    assert loop.sup.state == 'contact'
    return loop


@pytest.mark.parametrize('force', [50.0, 45.0, 30.0, 10.0])
def test_the_travel_limit_covers_the_motion_the_robot_still_has_when_the_force_vanishes(
        params, force):
    # The robot moves into the surface at -3, 41, 159, 208 mm/s when the sensor starts to
    # read 0 N: it carries up to 12.4 mm (the commands in plant.delay, tau times its speed)
    # beyond the commands after the loss.  Counted from 0 mm there, the robot went 9.88,
    # 12.31, 18.93 and 22.14 mm for the 10 mm limit (the in-process fault loop, loaded:
    # 44.7 N for at most 32 N).  The count now starts at what the robot carries: 9.87-9.97
    # mm, and with more than the limit to carry, no_contact at the first sample (12.38 mm).
    loop = _pressed(params, force)
    robot = loop.robot
    x_lost = robot.plant.x
    speed = robot.plant.normal_velocity
    carried = copy.deepcopy(robot).coast() - x_lost   # what it carries with zero commands
    samples = 0
    while not loop.sup.fault_name and samples < 3000:
        loop.steady(0.0, 1)
        samples += 1
    status = loop.sup.status()
    assert status.fault == 'no_contact', status.reason
    travel = robot.coast() - x_lost
    limit = loop.sup.settings.approach_limit
    assert travel <= max(limit, carried) + TOLERANCE, (speed, carried, travel)
    assert status.approach_travel >= travel - TOLERANCE       # the count covers the robot
    if carried > limit:                                       # nothing more to push: stop
        assert samples == 1


def _stalls(loop):
    # The controller stalls 300 ms of every 400: the sensor's samples wait in a keep-last
    # 100 queue (SENSOR_QOS) and come in one burst; the robot keeps the last command.
    cycle = 0
    while True:
        for _ in range(100):
            loop.stamp += MS
            loop.sample(0.0, loop.stamp)
            loop.tick()
            loop.advance()
            yield
        loop.advance(300)
        queued = [loop.stamp + MS * (k + 1) for k in range(300)][-100:]
        loop.stamp += 300 * MS
        for stamp in queued:
            loop.sample(0.0, stamp)
        loop.tick()
        cycle += 1
        yield


def _silences(loop):
    # The sensor is silent 120 ms of every 150 (lost in transport); the watchdog ticks each
    # ms and stops the robot one safety.wrench_timeout after the last sample, and the fault
    # clears with the next sample.
    while True:
        for _ in range(30):
            loop.stamp += MS
            loop.sample(0.0, loop.stamp)
            loop.tick()
            loop.advance()
            yield
        for _ in range(120):
            loop.stamp += MS
            loop.tick()
            loop.advance()
        yield


def _crawling(loop):
    # The sensor clock runs 50x slow: stamps 20 us apart, samples every ms.
    while True:
        loop.stamp += MS / 50.0
        loop.sample(0.0, loop.stamp)
        loop.tick()
        loop.advance()
        yield


def _steady(loop):
    while True:
        loop.stamp += MS
        loop.sample(0.0, loop.stamp)
        loop.tick()
        loop.advance()
        yield


@pytest.mark.parametrize('timing, overshoot', [
    (_steady, 0.0),
    (_stalls, 0.01 * 0.300),       # the limit may be crossed in a stall: 300 ms at 10 mm/s
    (_silences, 0.0),
    (_crawling, 0.0),
])
def test_the_travel_counts_each_command_for_as_long_as_the_robot_executed_it(
        params, timing, overshoot):
    # Counted on the stamps alone, a stall, a silence (the watchdog stops the robot one
    # wrench_timeout late, and the fault clears) or a slow sensor clock left most of the
    # travel uncounted: the robot went 19.98 mm (stalls) and 27.58 mm (silences) for the 10 mm
    # limit, and 49.8 mm in 5.4 s without a fault (crawling: 500 mm to the limit).  Counted
    # also on the receive clock, the count covers the robot: 11.87 mm (the limit crossed in
    # a 300 ms stall), 9.88 mm, 9.87 mm.
    loop = _pressed(params)
    robot = loop.robot
    x_lost = robot.plant.x
    steps = timing(loop)
    for _ in range(5000):
        next(steps)
        if loop.sup.fault_name == 'no_contact':
            break
    status = loop.sup.status()
    assert status.fault == 'no_contact', status.reason
    travel = robot.coast() - x_lost
    limit = loop.sup.settings.approach_limit
    assert status.approach_travel >= travel - TOLERANCE, (status.approach_travel, travel)
    assert travel <= limit + overshoot + TOLERANCE, travel
    assert travel >= limit - 1e-3                            # and the approach was not cut


def test_a_stall_is_counted_at_the_command_that_stood(params):
    # One 200 ms stall in the approach: the 10 mm/s command stood for it and the period
    # before (2.01 mm) although the next sample's stamp jumps beyond safety.wrench_timeout
    # (one nominal period on the stamps).
    loop = _pressed(params)
    loop.steady(0.0, 200)                                    # 2 mm of approach
    before = loop.sup.approach_travel
    command = loop.command
    assert command == pytest.approx(0.01)
    loop.advance(200)
    loop.stamp += 200 * MS
    loop.sample(0.0, loop.stamp)
    assert loop.sup.approach_travel - before == pytest.approx(command * 0.201, rel=1e-9)


@pytest.mark.parametrize('field, value, message', [
    ('robot_time_constant', -0.01, 'plant.robot_time_constant: must be >= 0'),
    ('delay', float('nan'), 'plant.delay: must be >= 0'),
])
def test_the_robot_model_settings_are_checked(field, value, message):
    with pytest.raises(ParameterError, match=message):
        SafetySettings(**{field: value})


def test_the_robot_model_comes_from_the_plant_parameters(params):
    s = SafetySettings.from_params(params.replace(**{'plant.robot_time_constant': 0.08,
                                                     'plant.delay': 0.012}))
    assert (s.robot_time_constant, s.delay) == (0.08, 0.012)

