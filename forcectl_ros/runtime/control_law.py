"""
The discrete force control law: low-pass filter, PID, saturation and rate limit.

One small stateful class, :class:`ForceControlLaw`, turns each measured pressing
force [N] into a normal velocity command [m/s].  The ``force_controller`` node,
the supervisor and the offline simulator call the very same object, so a
simulation and a run over DDS compute identical commands.

Discretisation (per sample, with the actual ``dt`` of that sample)
------------------------------------------------------------------
Low-pass filter ``G_LP = 1/(tau_LP s + 1)`` with the exact pole and the
current sample (no added sample of lag)::

    alpha = 1 - exp(-dt / tau_LP)
    f_filtered[k] = f_filtered[k-1] + alpha * (f[k] - f_filtered[k-1])

Its step response from rest, ``1 - exp(-(k + 1) dt / tau_LP)``, is the
continuous filter's at every sample one period later, and its gain is 1 at
any ``dt``.  (The zero-order-hold form that uses ``f[k-1]`` adds a sample of
lag: at 1 kHz it lowers the PD gain margin of the sampled loop from 3.18 to
2.88; the paper's continuous value is 3.58.)  The filter starts at 0 like the
paper's Simulink model (``reset(filtered_force)`` starts it elsewhere; the
supervisor, and so the node, starts it at the first force sample).

PID on ``e = f_d - f_filtered`` (control_toolbox vocabulary)::

    P = kp * e
    s = e            (pid.derivative_on = 'error', the paper)
    s = -f_filtered  (pid.derivative_on = 'measurement': no kick on set-point changes)
    rate[k] = (T_f * rate[k-1] + s[k] - s[k-1]) / (T_f + dt)   # T_f = 0: backward difference
    D = kd * rate
    u[k] = P + I[k-1] + D                                          # forward-Euler integral
    I[k] = clamp(I[k-1] + ki * e * dt, i_clamp_min, i_clamp_max)   # in m/s

At rest (after construction or :meth:`reset`) the previous error is 0, so a
set-point ``f_d`` at the first sample is a step from 0, as in the paper's
Fig. 8 (with the derivative on the error this is the discrete derivative kick).

Output: ``command = clamp(prev + clamp(u - prev, +-max_acceleration dt),
+-limit)`` with ``limit = command.max_velocity`` (or a tighter bound passed by
the supervisor).  Anti-windup while the output differs from ``u``:
``conditional_integration`` skips the integration when the error pushes
further into the saturation, ``back_calculation`` adds
``(command - u) dt / tracking_time_constant`` to the integral, ``none`` only
clamps.

A sample with a non-finite force or a non-finite or non-positive ``dt`` never
reaches the filter or the derivative: it is ignored and the previous command
is returned.  Every returned command is finite and within the bounds.

``update(..., restart=True)`` marks a discontinuity (the supervisor's stamp
jump): the derivative restarts on that sample (``rate = 0``, no kick from
whatever the force did during the jump); the filter, integral and rate limit
use the ``dt`` passed (the supervisor passes a capped one).

``update(..., offset=v)`` adds a velocity [m/s] to ``P + I + D`` before the rate
limit and the saturation (the stiffness adaptation's dither,
:mod:`forcectl_ros.runtime.adaptation`), so the bounds hold for the sum.
"""

import math
from dataclasses import dataclass

from ..base.errors import ParameterError

__all__ = ['ControlLawSettings', 'ForceControlLaw', 'ANTIWINDUP_STRATEGIES', 'DERIVATIVE_ON']

ANTIWINDUP_STRATEGIES = ('none', 'conditional_integration', 'back_calculation')
"""Values of ``pid.antiwindup_strategy`` (control_toolbox names)."""

DERIVATIVE_ON = ('error', 'measurement')
"""Values of ``pid.derivative_on``."""


def _finite(value):
    """Return True for a finite real number (numpy scalars too), False for anything else."""
    if isinstance(value, (str, bytes, bool)):
        return False
    try:
        return math.isfinite(value)
    except (TypeError, ValueError):
        return False


@dataclass(frozen=True)
class ControlLawSettings:
    """
    Settings of :class:`ForceControlLaw` (read from the parameter schema).

    Attributes
    ----------
    force_setpoint : float
        Desired pressing force f_d [N].
    filter_time_constant : float
        Low-pass time constant tau_LP [s], > 0.
    kp, kd, ki : float
        PID gains [(m/s)/N], [m/N], [(m/s^2)/N], >= 0.
    derivative_on : str
        ``'error'`` (the paper) or ``'measurement'``.
    derivative_filter_time_constant : float
        First-order filter on the derivative [s]; 0 = ideal backward difference.
    i_clamp_min, i_clamp_max : float
        Bounds of the integral term's contribution to the command [m/s].
    antiwindup_strategy : str
        ``'none'``, ``'conditional_integration'`` or ``'back_calculation'``.
    tracking_time_constant : float
        Back-calculation tracking time constant [s], > 0; also the decay time
        constant of a gain-change transfer term that the integral cannot absorb.
    max_velocity : float
        Output saturation [m/s], > 0.
    max_acceleration : float
        Output rate limit [m/s^2], > 0.
    """

    force_setpoint: float = 50.0
    filter_time_constant: float = 0.05
    kp: float = 0.004211
    kd: float = 0.001111
    ki: float = 0.0
    derivative_on: str = 'error'
    derivative_filter_time_constant: float = 0.0
    i_clamp_min: float = -0.05
    i_clamp_max: float = 0.05
    antiwindup_strategy: str = 'conditional_integration'
    tracking_time_constant: float = 0.1
    max_velocity: float = 0.25
    max_acceleration: float = 5.0

    def __post_init__(self):
        """Check every field (NaN-safe)."""
        checks = [
            ('force_setpoint', self.force_setpoint, 'must be a finite number', _finite),
            ('filter.time_constant', self.filter_time_constant, 'must be > 0',
             lambda v: _finite(v) and v > 0.0),
            ('pid.kp', self.kp, 'must be >= 0', lambda v: _finite(v) and v >= 0.0),
            ('pid.kd', self.kd, 'must be >= 0', lambda v: _finite(v) and v >= 0.0),
            ('pid.ki', self.ki, 'must be >= 0', lambda v: _finite(v) and v >= 0.0),
            ('pid.derivative_filter_time_constant', self.derivative_filter_time_constant,
             'must be >= 0', lambda v: _finite(v) and v >= 0.0),
            ('pid.i_clamp_min', self.i_clamp_min, 'must be a finite number', _finite),
            ('pid.i_clamp_max', self.i_clamp_max, 'must be >= pid.i_clamp_min',
             lambda v: _finite(v) and v >= self.i_clamp_min),
            ('pid.tracking_time_constant', self.tracking_time_constant, 'must be > 0',
             lambda v: _finite(v) and v > 0.0),
            ('command.max_velocity', self.max_velocity, 'must be > 0',
             lambda v: _finite(v) and v > 0.0),
            ('command.max_acceleration', self.max_acceleration, 'must be > 0',
             lambda v: _finite(v) and v > 0.0),
        ]
        for key, value, rule, ok in checks:
            if not ok(value):
                raise ParameterError(key, f'{rule} (got {value!r})')
        if self.derivative_on not in DERIVATIVE_ON:
            raise ParameterError('pid.derivative_on', 'must be one of error, measurement '
                                 f'(got {self.derivative_on!r})')
        if self.antiwindup_strategy not in ANTIWINDUP_STRATEGIES:
            raise ParameterError('pid.antiwindup_strategy',
                                 'must be one of ' + ', '.join(ANTIWINDUP_STRATEGIES)
                                 + f' (got {self.antiwindup_strategy!r})')

    @classmethod
    def from_params(cls, params, **overrides):
        """
        Build the settings from a parameter mapping (dotted names).

        Parameters
        ----------
        params : Mapping
            A :class:`~forcectl_ros.base.params.ParameterSet` (or any mapping holding
            ``force_setpoint``, ``filter.time_constant``, ``pid.*``,
            ``command.max_velocity`` and ``command.max_acceleration``).
        **overrides
            Field values that replace the parameters (e.g. ``kp=0.01``).
        """
        values = dict(
            force_setpoint=float(params['force_setpoint']),
            filter_time_constant=float(params['filter.time_constant']),
            kp=float(params['pid.kp']),
            kd=float(params['pid.kd']),
            ki=float(params['pid.ki']),
            derivative_on=str(params['pid.derivative_on']),
            derivative_filter_time_constant=float(params['pid.derivative_filter_time_constant']),
            i_clamp_min=float(params['pid.i_clamp_min']),
            i_clamp_max=float(params['pid.i_clamp_max']),
            antiwindup_strategy=str(params['pid.antiwindup_strategy']),
            tracking_time_constant=float(params['pid.tracking_time_constant']),
            max_velocity=float(params['command.max_velocity']),
            max_acceleration=float(params['command.max_acceleration']),
        )
        values.update(overrides)
        return cls(**values)


class ForceControlLaw:
    """
    Stateful discrete force control law: ``update(force, dt) -> command``.

    Parameters
    ----------
    settings : ControlLawSettings
        Gains, filter, limits.  ``set_gains`` and ``set_setpoint`` change them
        at run time.

    Examples
    --------
    >>> law = ForceControlLaw(ControlLawSettings(kp=0.004211, kd=0.0))
    >>> law.update(0.0, 0.001)          # e = 50 N: Kp e = 0.21 m/s, rate-limited to 5 mm/s
    0.005
    >>> round(law.error, 6)
    50.0
    """

    def __init__(self, settings):
        if not isinstance(settings, ControlLawSettings):
            raise TypeError('settings must be a ControlLawSettings')
        self._s = settings
        self._setpoint = settings.force_setpoint
        self._kp = settings.kp
        self._kd = settings.kd
        self._ki = settings.ki
        self._on_error = settings.derivative_on == 'error'
        self._limits(settings)
        self.reset()

    def _limits(self, settings):
        self._tf = settings.derivative_filter_time_constant
        self._tau = settings.filter_time_constant
        self._vmax = settings.max_velocity
        self._amax = settings.max_acceleration
        self._imin = settings.i_clamp_min
        self._imax = settings.i_clamp_max
        self._aw = settings.antiwindup_strategy
        self._tt = settings.tracking_time_constant
        self._dt_cache = None
        self._alpha = 0.0

    # ------------------------------------------------------------------ state
    def reset(self, filtered_force=0.0):
        """
        Put the law at rest.

        Parameters
        ----------
        filtered_force : float
            Filter state [N] (0: the paper's start; ``f_d`` for steady contact).
            The previous error is 0; integral, derivative and command are 0.
        """
        f = float(filtered_force) if _finite(filtered_force) else 0.0
        self._yf = f
        self._e = self._setpoint - f
        self._s_prev = 0.0 if self._on_error else -f
        self._rate = 0.0
        self._i = 0.0
        self._bump = 0.0
        self._p = 0.0
        self._raw = 0.0
        self._cmd = 0.0

    @property
    def settings(self):
        """The :class:`ControlLawSettings` given at construction or by :meth:`configure`."""
        return self._s

    @property
    def filtered_force(self):
        """Low-pass filtered force [N] after the last accepted sample."""
        return self._yf

    @property
    def error(self):
        """Force error ``f_d - f_filtered`` [N] of the last accepted sample."""
        return self._e

    @property
    def command(self):
        """Last returned normal velocity command [m/s]."""
        return self._cmd

    @property
    def integral(self):
        """Integral term's contribution to the command [m/s]."""
        return self._i

    @property
    def setpoint(self):
        """Desired force f_d [N]."""
        return self._setpoint

    @property
    def gains(self):
        """Current ``(kp, kd, ki)``."""
        return (self._kp, self._kd, self._ki)

    @property
    def unsaturated_command(self):
        """``P + I + D`` of the last sample, before saturation and rate limit [m/s]."""
        return self._raw

    # ---------------------------------------------------------------- changes
    def set_setpoint(self, force):
        """
        Change the desired force f_d [N].

        With ``derivative_on='error'`` the next sample sees the step in the
        error (the paper's behaviour); ``'measurement'`` has no kick.
        """
        if not _finite(force):
            raise ParameterError('force_setpoint', f'must be a finite number (got {force!r})')
        self._setpoint = float(force)

    def configure(self, settings):
        """
        Apply new settings keeping the state: bumpless, no reset.

        The filter value, integral, derivative memory and last command stay.
        New gains go through the bumpless transfer of :meth:`set_gains` (all
        three 0 are accepted here, as in the settings); an integral outside a
        new clamp is clamped and the part cut off joins the decaying transfer
        term, so the output does not jump either; the last command is clamped
        to a lower ``max_velocity`` (a slow-down).  A new ``derivative_on``
        differences against the last sample's signal (no kick); a new
        ``force_setpoint`` is a set-point step like :meth:`set_setpoint`.

        Parameters
        ----------
        settings : ControlLawSettings
        """
        if not isinstance(settings, ControlLawSettings):
            raise TypeError('settings must be a ControlLawSettings')
        if (settings.kp, settings.kd, settings.ki) != (self._kp, self._kd, self._ki):
            self._transfer(settings.kp, settings.kd, settings.ki)
        self._s = settings
        self._setpoint = settings.force_setpoint
        on_error = settings.derivative_on == 'error'
        if on_error != self._on_error:
            self._on_error = on_error
            self._s_prev = self._e if on_error else -self._yf
        self._limits(settings)
        clamped = min(self._imax, max(self._imin, self._i))
        self._bump += self._i - clamped
        self._i = clamped
        self._cmd = min(self._vmax, max(-self._vmax, self._cmd))

    def set_gains(self, kp, kd, ki):
        """
        Change the PID gains without a jump of the output (bumpless).

        The unsaturated output ``P + I + D`` evaluated on the last sample with
        the new gains is made equal to the old one: the difference goes into
        the integral (within its clamp) when ``ki > 0``; what the integral
        cannot take is held in a transfer term that decays with
        ``pid.tracking_time_constant``, so a PD ends up as a pure PD.

        Raises
        ------
        ParameterError
            If a gain is negative or not finite, or all three are 0.
        """
        for key, value in (('pid.kp', kp), ('pid.kd', kd), ('pid.ki', ki)):
            if not (_finite(value) and value >= 0.0):
                raise ParameterError(key, f'must be >= 0 (got {value!r})')
        if kp == 0.0 and kd == 0.0 and ki == 0.0:
            raise ParameterError('pid.kp', 'pid.kp, pid.kd and pid.ki must not all be 0')
        self._transfer(kp, kd, ki)

    def _transfer(self, kp, kd, ki):
        old = self._kp * self._e + self._kd * self._rate
        new = kp * self._e + kd * self._rate
        delta = old - new
        self._kp, self._kd, self._ki = float(kp), float(kd), float(ki)
        if self._ki > 0.0:
            target = self._i + delta
            clamped = min(self._imax, max(self._imin, target))
            self._i = clamped
            delta = target - clamped
        self._bump += delta

    def track(self, command):
        """
        Tell the law the command actually sent when a supervisor overrode it [m/s].

        The next rate limit and the back-calculation start from it.
        """
        if _finite(command):
            self._cmd = min(self._vmax, max(-self._vmax, float(command)))

    # ----------------------------------------------------------------- update
    def update(self, force, dt, *, max_velocity=None, hold_integral=False, restart=False,
               excitation=None, offset=0.0):
        """
        Process one sample and return the normal velocity command.

        Parameters
        ----------
        force : float
            Measured pressing force [N].
        dt : float
            Time since the previous sample [s] (difference of stamps), > 0.
        max_velocity : float, optional
            A tighter output bound for this sample [m/s] (the supervisor's
            approach bound, 0 to hold still); never looser than
            ``command.max_velocity``.
        hold_integral : bool
            Freeze the integral (the supervisor's approach state).
        restart : bool
            The sample follows a discontinuity of the stamps: the derivative
            memory restarts (``D = 0`` on this sample, the next one differences
            against it).
        excitation : object, optional
            An identification experiment (:mod:`forcectl_ros.runtime.excitation`): its
            ``shape(raw, error)`` turns the unsaturated PID command into the command
            to send [m/s] (a PRBS added to it, or a relay in its place); the rate limit
            and the saturation apply after it, so the command stays within the bounds.
        offset : float
            Velocity added to ``P + I + D`` before the rate limit and saturation
            [m/s] (the adaptation's dither); ignored unless finite.

        Returns
        -------
        float
            Command [m/s], finite, ``|command| <= limit`` and
            ``|command - previous| <= max_acceleration * dt`` (a tighter
            ``max_velocity`` may cut it further toward 0).  An invalid sample
            (non-finite force, non-finite or non-positive dt) is ignored and
            the previous command is returned.
        """
        limit = self._vmax
        if max_velocity is not None:
            if not (_finite(max_velocity) and max_velocity >= 0.0):
                max_velocity = 0.0
            limit = min(limit, max_velocity)
        if type(force) is float and type(dt) is float:  # the per-sample fast path
            valid = force - force == 0.0 and dt - dt == 0.0 and dt > 0.0  # finite, dt > 0
        else:
            valid = _finite(force) and _finite(dt) and dt > 0.0
        if not valid:
            prev = self._cmd
            return min(limit, max(-limit, prev))
        force = float(force)
        dt = float(dt)
        if dt != self._dt_cache:
            self._dt_cache = dt
            self._alpha = -math.expm1(-dt / self._tau)
        yf = self._yf + self._alpha * (force - self._yf)
        e = self._setpoint - yf
        s = e if self._on_error else -yf
        tf = self._tf
        rate = 0.0 if restart else (tf * self._rate + (s - self._s_prev)) / (tf + dt)
        p = self._kp * e
        d = self._kd * rate
        bump = self._bump
        if bump != 0.0:
            bump *= math.exp(-dt / self._tt)
            if abs(bump) < 1e-15:
                bump = 0.0
        i_old = self._i
        raw = p + i_old + d + bump
        if offset and offset - offset == 0.0:
            raw += offset
        if excitation is not None:
            raw = excitation.shape(raw, e)
        step = self._amax * dt
        prev = self._cmd
        cmd = min(prev + step, max(prev - step, raw))
        cmd = min(limit, max(-limit, cmd))
        i_new = i_old
        if not hold_integral and self._ki > 0.0:
            increment = self._ki * e * dt
            if self._aw == 'conditional_integration':
                if cmd != raw and (raw - cmd) * increment > 0.0:
                    increment = 0.0
            elif self._aw == 'back_calculation':
                increment += (cmd - raw) * dt / self._tt
            i_new = min(self._imax, max(self._imin, i_old + increment))
        # x - x is 0.0 for a finite x and NaN otherwise: one exact test for all six values.
        if ((yf - yf) + (rate - rate) + (i_new - i_new) + (raw - raw) + (cmd - cmd)
                + (bump - bump)) != 0.0:
            return min(limit, max(-limit, prev))
        self._yf = yf
        self._e = e
        self._s_prev = s
        self._rate = rate
        self._p = p
        self._i = i_new
        self._bump = bump
        self._raw = raw
        self._cmd = cmd
        return cmd
