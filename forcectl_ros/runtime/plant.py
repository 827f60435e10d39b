"""
The simulated robot, surface and force sensor (the paper's Fig. 3 plant).

Conventions
-----------
``x`` is the tool position along the normal axis [m], positive into the
surface, measured from the undisturbed surface (``x = 0`` touches it).  The
surface unevenness ``x_d(y) = Surface.height(y)`` [m] is the paper's
disturbance ``x_d``: positive means the surface has moved *toward* the robot,
so the force rises.  The unilateral contact force is::

    f = K * max(0, x + x_d(y))        # the paper's f = K (x - x_e) with x_e = -x_d

``PlantSimulator.surface_x`` reports ``x_d(y)`` (the disturbance the paper
plots in Figs. 9, 10, 14).

Robot ``1/(s (tau s + 1))`` on the normal and on the tangential axis, forward
Euler like the paper's Simulink ``ode1`` (velocity state ``v``)::

    x[k+1] = x[k] + dt * v[k]
    v[k+1] = v[k] + dt / tau * (u[k] - v[k])

The sensor returns the true force of ``n = round(delay / dt)`` steps ago (the
transport delay as a sample buffer: 8 ms = 8 samples at 1 kHz), plus the
constant ``sensor.bias`` and seeded Gaussian noise ``sensor.noise_std``.

A surface changed while the plant runs (:meth:`PlantSimulator.set_surface`, the
``sim_plant`` node's ``surface.*`` parameters) is continuous under the tool: the
new profile is shifted by ``offset = x_d,old(y) - x_d,new(y)`` at the tool's
position ``y`` at the change, so the height and the contact force do not jump
(only their slope changes, as when the tool passes from one part of a real
surface to the next).  The offset stays until the next change
(:attr:`PlantSimulator.surface_offset`) and is part of ``surface_x``.

Surfaces whose stiffness changes
--------------------------------
``surface.stiffness_positions`` ``[y_1, y_2, ...]`` (increasing) and
``surface.stiffness_values`` ``[K_1, K_2, ...]``: from ``y >= y_i`` on the
contact stiffness is ``K_i``; before ``y_1`` it is ``plant.stiffness``.  A
change is a stiffer (or softer) material under the same surface, not a wall:
the force is continuous and its slope is not.  When the tool enters a region
(in either direction) the new material's rest position ``c`` is offset so that
the force at that instant is unchanged::

    f = K_i * max(0, x + x_d(y) - c)          # c = 0 until the first change
    c_new = x + x_d(y) - f / K_new            # at the change, if f > 0 (else c stays)

so from there on ``df = K_new dx``.  The same holds when the profile or
``plant.stiffness`` is changed at run time (:meth:`PlantSimulator.set_stiffness_profile`,
the :attr:`PlantSimulator.stiffness` setter).  :attr:`PlantSimulator.active_stiffness`
is the stiffness under the tool (``true_stiffness`` of the simulations).
"""

import bisect
import math
import random
from collections import deque

from ..base.errors import ParameterError
from ..base.params import check_stiffness_profile

__all__ = ['Surface', 'PlantSimulator', 'PROFILES']

PROFILES = ('flat', 'ramp', 'trapezoid', 'sine')
"""Values of ``surface.profile``."""


class Surface:
    """
    Surface unevenness ``x_d(y)`` along the tangential position ``y``.

    Profiles (``u = y - start``; every profile is 0 for ``u <= 0``):

    - ``flat``: 0.
    - ``ramp``: ``slope * u`` (rises without end; ramp rate ``M = slope * v_y``).
    - ``trapezoid``: periodic with period ``wavelength``: up with ``slope``
      over ``r = amplitude / slope``, flat at ``amplitude`` for
      ``(wavelength - 2 r) / 2``, down with ``slope`` over ``r``, flat at 0
      for ``(wavelength - 2 r) / 2``; needs ``slope > 0`` and
      ``wavelength >= 2 amplitude / slope``.
    - ``sine``: ``amplitude * sin(2 pi u / wavelength)``
      (``omega = 2 pi v_y / wavelength``).

    Parameters
    ----------
    profile : str
        One of :data:`PROFILES`.
    slope : float
        dx_d/dy of the ramp and trapezoid flanks [m/m].
    amplitude : float
        Sine amplitude / trapezoid height [m], >= 0.
    wavelength : float
        Sine / trapezoid period [m], > 0.
    start : float
        Position where the unevenness begins [m].
    """

    def __init__(self, profile='flat', slope=0.0, amplitude=0.0, wavelength=0.1, start=0.0):
        if profile not in PROFILES:
            raise ParameterError('surface.profile',
                                 f'must be one of {", ".join(PROFILES)} (got {profile!r})')
        for key, value in (('surface.slope', slope), ('surface.start', start)):
            if not math.isfinite(value):
                raise ParameterError(key, f'must be a finite number (got {value!r})')
        if not (math.isfinite(amplitude) and amplitude >= 0.0):
            raise ParameterError('surface.amplitude', f'must be >= 0 (got {amplitude!r})')
        if not (math.isfinite(wavelength) and wavelength > 0.0):
            raise ParameterError('surface.wavelength', f'must be > 0 (got {wavelength!r})')
        if profile == 'trapezoid':
            if not slope > 0.0:
                raise ParameterError('surface.slope',
                                     f'must be > 0 for a trapezoid (got {slope!r})')
            if wavelength < 2.0 * amplitude / slope:
                raise ParameterError(
                    'surface.wavelength',
                    f'must be >= 2 amplitude / slope = {2.0 * amplitude / slope:g} m for a '
                    f'trapezoid (got {wavelength!r})')
        self.profile = profile
        self.slope = float(slope)
        self.amplitude = float(amplitude)
        self.wavelength = float(wavelength)
        self.start = float(start)
        self._k = 2.0 * math.pi / self.wavelength
        self._rise = self.amplitude / self.slope if profile == 'trapezoid' else 0.0
        self._flat = (self.wavelength - 2.0 * self._rise) / 2.0

    @classmethod
    def from_params(cls, params):
        """Build from ``surface.profile/slope/amplitude/wavelength/start``."""
        return cls(profile=str(params['surface.profile']),
                   slope=float(params['surface.slope']),
                   amplitude=float(params['surface.amplitude']),
                   wavelength=float(params['surface.wavelength']),
                   start=float(params['surface.start']))

    def height(self, y):
        """
        Return the unevenness ``x_d(y)`` [m] at tangential position ``y`` [m].

        Positive is toward the robot (the force rises).
        """
        u = y - self.start
        if u <= 0.0:
            return 0.0
        profile = self.profile
        if profile == 'ramp':
            return self.slope * u
        if profile == 'sine':
            return self.amplitude * math.sin(self._k * u)
        if profile == 'trapezoid':
            u = math.fmod(u, self.wavelength)
            rise, flat = self._rise, self._flat
            if u < rise:
                return self.slope * u
            if u < rise + flat:
                return self.amplitude
            if u < 2.0 * rise + flat:
                return self.amplitude - self.slope * (u - rise - flat)
            return 0.0
        return 0.0

    def __repr__(self):
        return (f'Surface({self.profile!r}, slope={self.slope!r}, amplitude={self.amplitude!r}, '
                f'wavelength={self.wavelength!r}, start={self.start!r})')


class PlantSimulator:
    """
    Robot, unilateral elastic contact and delayed force sensor.

    Parameters
    ----------
    robot_time_constant : float
        tau of the robot velocity loop [s], > 0.
    stiffness : float
        K [N/m], > 0.
    delay : float
        Transport delay T [s], >= 0; held as ``round(T / dt)`` samples.
    dt : float
        Nominal step [s], > 0 (sets the delay buffer length).
    surface : Surface, optional
        Default: flat.
    initial_penetration : float
        ``x`` at start [m] (positive pressed in: force ``K x``).
    y0 : float
        Initial tangential position [m].
    tangential_velocity : float
        Initial tangential velocity [m/s] (the robot already moving).
    noise_std, bias : float
        Sensor noise standard deviation and constant bias [N].
    seed : int
        Seed of the noise generator.
    stiffness_positions, stiffness_values : sequence of float
        Where the contact stiffness changes [m] and its value from there on [N/m]
        (module docstring); empty: ``stiffness`` everywhere.

    Notes
    -----
    The plant starts at rest (normal velocity 0); the delay buffer holds the
    initial true force, as if it had been there forever.  Sample ``k`` is
    :attr:`measured_force` before the ``k``-th call of :meth:`step`.
    """

    def __init__(self, robot_time_constant=0.05, stiffness=3000.0, delay=0.008, dt=0.001, *,
                 surface=None, initial_penetration=0.0, y0=0.0, tangential_velocity=0.0,
                 noise_std=0.0, bias=0.0, seed=0, stiffness_positions=(), stiffness_values=()):
        if not (math.isfinite(robot_time_constant) and robot_time_constant > 0.0):
            raise ParameterError('plant.robot_time_constant',
                                 f'must be > 0 (got {robot_time_constant!r})')
        if not (math.isfinite(stiffness) and stiffness > 0.0):
            raise ParameterError('plant.stiffness', f'must be > 0 (got {stiffness!r})')
        if not (math.isfinite(delay) and delay >= 0.0):
            raise ParameterError('plant.delay', f'must be >= 0 (got {delay!r})')
        if not (math.isfinite(dt) and dt > 0.0):
            raise ParameterError('control.rate', f'step must be > 0 (got dt={dt!r})')
        if robot_time_constant < dt:
            # forward Euler: v[k+1] = v[k] + dt/tau (u - v) overshoots for dt > tau and
            # diverges for dt > 2 tau (1e-4 s at 1 kHz: the force overflowed in 50 ms)
            raise ParameterError('plant.robot_time_constant', (
                f'{robot_time_constant:g} s is shorter than the simulation step {dt:g} s: the '
                'robot model (forward Euler) does not hold below it (a higher control.rate or '
                'sensor.rate)'))
        if not (math.isfinite(noise_std) and noise_std >= 0.0):
            raise ParameterError('sensor.noise_std', f'must be >= 0 (got {noise_std!r})')
        for key, value in (('plant.initial_penetration', initial_penetration),
                           ('sensor.bias', bias), ('y0', y0),
                           ('task.tangential_velocity', tangential_velocity)):
            if not math.isfinite(value):
                raise ParameterError(key, f'must be a finite number (got {value!r})')
        self.robot_time_constant = float(robot_time_constant)
        self._base_stiffness = float(stiffness)
        self._positions, self._values = check_stiffness_profile(stiffness_positions,
                                                                stiffness_values)
        self._rest = 0.0                     # rest offset c of the material under the tool
        self._k = self._base_stiffness       # stiffness under the tool
        self._region = 0
        self._lo = -math.inf                 # the tool's region is lo <= y < hi
        self._hi = math.inf
        self.delay = float(delay)
        self.dt = float(dt)
        self.surface = surface if surface is not None else Surface('flat')
        self.noise_std = float(noise_std)
        self.bias = float(bias)
        self.seed = int(seed)
        self.delay_samples = int(round(self.delay / self.dt))
        self._rng = random.Random(self.seed)
        self._x = float(initial_penetration)
        self._vx = 0.0
        self._y = float(y0)
        self._vy = float(tangential_velocity)
        self._t = 0.0
        self._offset = 0.0
        self._xd = self.surface.height(self._y)
        self._locate(rebase=False)
        self._f = self._force()
        self._buffer = deque([self._f] * self.delay_samples)
        self._measured = self._sense(self._f)

    @classmethod
    def from_params(cls, params, dt=None, **overrides):
        """
        Build from ``plant.*``, ``surface.*`` and ``sensor.*`` parameters.

        Parameters
        ----------
        params : Mapping
            Parameter set (dotted names).
        dt : float, optional
            Step [s]; default ``1 / sensor.rate`` if present, else ``1 / control.rate``.
        **overrides
            Constructor keywords that replace the parameters (``y0``,
            ``tangential_velocity``, ``initial_penetration``, ``surface``...).
        """
        if dt is None:
            rate = params['sensor.rate'] if 'sensor.rate' in params else params['control.rate']
            dt = 1.0 / float(rate)
        kwargs = dict(
            robot_time_constant=float(params['plant.robot_time_constant']),
            stiffness=float(params['plant.stiffness']),
            delay=float(params['plant.delay']),
            dt=float(dt),
            surface=Surface.from_params(params),
            initial_penetration=float(params.get('plant.initial_penetration', 0.0)),
            noise_std=float(params.get('sensor.noise_std', 0.0)),
            bias=float(params.get('sensor.bias', 0.0)),
            seed=int(params.get('sensor.seed', 0)),
            stiffness_positions=params.get('surface.stiffness_positions', ()),
            stiffness_values=params.get('surface.stiffness_values', ()),
        )
        kwargs.update(overrides)
        return cls(**kwargs)

    def _force(self):
        pen = self._x + self._xd - self._rest
        return self._k * pen if pen > 0.0 else 0.0

    # ------------------------------------------------------------- stiffness
    def _locate(self, rebase=True):
        """Find the tool's stiffness region; on a change keep the force continuous."""
        positions = self._positions
        region = bisect.bisect_right(positions, self._y)
        new = self._base_stiffness if region == 0 else self._values[region - 1]
        self._region = region
        self._lo = positions[region - 1] if region > 0 else -math.inf
        self._hi = positions[region] if region < len(positions) else math.inf
        if new != self._k:
            if rebase:
                force = self._force()
                if force > 0.0:
                    self._rest = self._x + self._xd - force / new
            self._k = new

    @property
    def stiffness(self):
        """``plant.stiffness`` [N/m]: the stiffness before the first stiffness position."""
        return self._base_stiffness

    @stiffness.setter
    def stiffness(self, value):
        value = float(value)
        if not (math.isfinite(value) and value > 0.0):
            raise ParameterError('plant.stiffness', f'must be > 0 (got {value!r})')
        self._base_stiffness = value
        self._locate()

    @property
    def active_stiffness(self):
        """Contact stiffness under the tool now [N/m] (the true stiffness)."""
        return self._k

    @property
    def stiffness_profile(self):
        """``(positions, values)``: ``surface.stiffness_positions`` and ``_values``."""
        return self._positions, self._values

    def set_stiffness_profile(self, positions, values):
        """
        Replace the stiffness profile at run time; the force stays continuous.

        Parameters
        ----------
        positions, values : sequence of float
            As ``surface.stiffness_positions`` / ``surface.stiffness_values``.

        Raises
        ------
        ParameterError
            Naming the key whose rule fails; the profile is then unchanged.
        """
        self._positions, self._values = check_stiffness_profile(positions, values)
        self._locate()

    @property
    def rest_offset(self):
        """Rest-position offset ``c`` of the material under the tool [m] (0 before a change)."""
        return self._rest

    def _sense(self, delayed):
        if self.noise_std > 0.0:
            return delayed + self.bias + self._rng.gauss(0.0, self.noise_std)
        return delayed + self.bias

    def step(self, v_normal, v_tangential=0.0, dt=None):
        """
        Advance one step with the commanded velocities held over ``dt``.

        Parameters
        ----------
        v_normal, v_tangential : float
            Commanded velocities [m/s] (positive normal = into the surface).
            A non-finite command is treated as 0 (the robot stops).
        dt : float, optional
            Step [s], > 0; default the nominal :attr:`dt`.  The delay stays
            :attr:`delay_samples` steps long.

        Returns
        -------
        float
            The new :attr:`measured_force` [N].
        """
        if dt is None:
            dt = self.dt
        elif not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f'dt must be > 0 (got {dt!r})')
        if v_normal - v_normal != 0.0:  # NaN or infinite (x - x is NaN): the robot stops
            v_normal = 0.0
        if v_tangential - v_tangential != 0.0:
            v_tangential = 0.0
        a = dt / self.robot_time_constant
        vx, vy = self._vx, self._vy
        self._x += dt * vx
        self._y += dt * vy
        self._vx = vx + a * (v_normal - vx)
        self._vy = vy + a * (v_tangential - vy)
        self._t += dt
        self._xd = xd = self.surface.height(self._y) + self._offset
        if not self._lo <= self._y < self._hi:
            self._locate()   # a stiffness change under the tool: force continuous
        pen = self._x + xd - self._rest  # as _force(), inlined: this runs every sample
        f = self._k * pen if pen > 0.0 else 0.0
        self._f = f
        buffer = self._buffer
        if buffer:
            buffer.append(f)
            delayed = buffer.popleft()
        else:
            delayed = f
        if self.noise_std > 0.0:  # as _sense()
            measured = delayed + self.bias + self._rng.gauss(0.0, self.noise_std)
        else:
            measured = delayed + self.bias
        self._measured = measured
        return measured

    def set_surface(self, surface, *, continuous=True):
        """
        Replace the surface while the plant runs.

        Parameters
        ----------
        surface : Surface
            The new profile.
        continuous : bool
            Shift the new profile so that its height at the tool's current ``y``
            equals the height there now (no jump of ``x_d`` nor of the force); the
            shift is :attr:`surface_offset`.  ``False``: the profile as given
            (offset 0; the force jumps by ``K`` times the height difference).

        Returns
        -------
        float
            The new :attr:`surface_offset` [m].
        """
        if not isinstance(surface, Surface):
            raise TypeError(f'surface must be a Surface (got {type(surface).__name__})')
        self._offset = (self._xd - surface.height(self._y)) if continuous else 0.0
        self.surface = surface
        self._xd = surface.height(self._y) + self._offset
        self._f = self._force()
        return self._offset

    def configure(self, params, changed=None):
        """
        Apply changed parameters while the plant runs (what ``sim_plant`` does live).

        Parameters
        ----------
        params : Mapping
            The full, validated parameter set after the change.
        changed : iterable of str, optional
            The keys that changed (default: all).  A ``surface.*`` key rebuilds the
            surface through :meth:`set_surface` (continuous under the tool), a
            ``surface.stiffness_*`` key the stiffness profile through
            :meth:`set_stiffness_profile` (the force continuous too); the
            stiffness, robot time constant, noise and bias take their new values.  The
            delay, the step and the initial state stay (fixed at start).

        Returns
        -------
        float
            :attr:`surface_offset` after the change [m].
        """
        keys = set(params) if changed is None else set(changed)
        if any(key.startswith('surface.stiffness_') for key in keys):
            # Force continuous under the tool: the new material's rest position is offset.
            self.set_stiffness_profile(params.get('surface.stiffness_positions', ()),
                                       params.get('surface.stiffness_values', ()))
        if any(key.startswith('surface.') and not key.startswith('surface.stiffness_')
               for key in keys):
            self.set_surface(Surface.from_params(params))
        self.stiffness = float(params['plant.stiffness'])
        self.robot_time_constant = float(params['plant.robot_time_constant'])
        self.noise_std = float(params.get('sensor.noise_std', self.noise_std))
        self.bias = float(params.get('sensor.bias', self.bias))
        return self._offset

    @property
    def surface_offset(self):
        """Shift of the surface profile since the last :meth:`set_surface` [m]."""
        return self._offset

    def snapshot(self):
        """
        Return ``(measured_force, true_force, x, y, surface_x)`` in one call.

        The offline loop reads these every sample; one call instead of five
        property reads is a tenth of its time.
        """
        return self._measured, self._f, self._x, self._y, self._xd

    @property
    def measured_force(self):
        """Sensor output [N]: delayed true force plus bias and noise."""
        return self._measured

    @property
    def true_force(self):
        """Contact force now [N], ``K max(0, x + x_d(y) - c)`` (module docstring)."""
        return self._f

    @property
    def x(self):
        """Normal tool position [m], positive into the undisturbed surface."""
        return self._x

    @property
    def y(self):
        """Tangential position [m]."""
        return self._y

    @property
    def normal_velocity(self):
        """Robot normal velocity [m/s]."""
        return self._vx

    @property
    def tangential_velocity(self):
        """Robot tangential velocity [m/s]."""
        return self._vy

    @property
    def surface_x(self):
        """Surface unevenness ``x_d(y)`` at the tool [m], positive toward the robot."""
        return self._xd

    @property
    def time(self):
        """Simulated time since construction [s]."""
        return self._t
