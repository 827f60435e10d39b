"""
Linear model of the direct force control loop of the paper (Fig. 3).

The open loop is ``L(s) = K Gc(s) G(s) G_LP(s) e^(-Ts)`` with the robot
``G = 1/(s (tau s + 1))``, the force filter ``G_LP = 1/(tau_LP s + 1)``, the
controller ``Gc = Kp + Kd s + Ki/s`` (ideal derivative acting on the error) and
the sensor/hardware transport delay ``e^(-Ts)``.  A position disturbance
``x_d`` (the surface) reaches the true contact force through
``F/X_d = K/(1 + L)`` and the measured force through ``K G_LP e^(-Ts)/(1 + L)``.

Frequency responses here are exact (the delay is ``e^(-j w T)``); only
:func:`loop_transfer_function` approximates the delay (Pade) for tools that
need a rational model (root locus, python-control cross-checks).
"""

from dataclasses import dataclass

import numpy as np

from ..base.errors import ParameterError, checked_number

__all__ = [
    'Plant',
    'PidGains',
    'plant_from_params',
    'gains_from_params',
    'controller_response',
    'robot_response',
    'filter_response',
    'loop_response',
    'sensitivity_force_response',
    'measured_force_response',
    'delay_free_polynomials',
    'loop_transfer_function',
]




@dataclass(frozen=True)
class Plant:
    """
    Robot, contact and sensor chain of the force loop.

    Attributes
    ----------
    robot_time_constant : float
        ``tau`` of the robot velocity loop ``G = 1/(s (tau s + 1))`` [s], > 0.
    delay : float
        Transport delay ``T`` of ``e^(-Ts)`` [s], >= 0.
    stiffness : float
        Accumulated stiffness ``K`` of tool plus surface [N/m], > 0.
    filter_time_constant : float
        ``tau_LP`` of the force filter ``G_LP = 1/(tau_LP s + 1)`` [s], > 0.

    Raises
    ------
    ParameterError
        Naming the parameter key (``plant.stiffness`` ...) of a bad value.
    """

    robot_time_constant: float
    delay: float
    stiffness: float
    filter_time_constant: float

    def __post_init__(self):
        for name, key, rule in (
                ('robot_time_constant', 'plant.robot_time_constant', 'positive'),
                ('delay', 'plant.delay', 'nonnegative'),
                ('stiffness', 'plant.stiffness', 'positive'),
                ('filter_time_constant', 'filter.time_constant', 'positive')):
            value = checked_number(key, getattr(self, name), **{rule: True})
            object.__setattr__(self, name, value)

    def with_stiffness(self, stiffness):
        """Return a copy with another stiffness ``K`` [N/m]."""
        return Plant(self.robot_time_constant, self.delay, stiffness, self.filter_time_constant)


@dataclass(frozen=True)
class PidGains:
    """
    Gains of ``Gc(s) = Kp + Kd s + Ki/s`` (force error in, velocity out).

    Attributes
    ----------
    kp : float
        Proportional gain [(m/s)/N], >= 0.
    kd : float
        Derivative gain [m/N], >= 0.
    ki : float
        Integral gain [(m/s^2)/N], >= 0.

    Raises
    ------
    ParameterError
        For a negative or non-finite gain, or if all three are 0.
    """

    kp: float
    kd: float = 0.0
    ki: float = 0.0

    def __post_init__(self):
        for name in ('kp', 'kd', 'ki'):
            value = checked_number(f'pid.{name}', getattr(self, name), nonnegative=True)
            object.__setattr__(self, name, value)
        if self.kp == 0.0 and self.kd == 0.0 and self.ki == 0.0:
            raise ParameterError('pid.kp', 'pid.kp, pid.kd and pid.ki must not all be 0')

    @property
    def structure(self):
        """Name of the structure from the non-zero gains: ``'P'``, ``'PD'``, ``'PID'``..."""
        return ''.join(letter for letter, gain in (('P', self.kp), ('I', self.ki),
                                                   ('D', self.kd)) if gain > 0.0)

    def scaled(self, factor):
        """
        Return the gains times ``factor`` (the paper's control magnitude ``K_GM``).

        Parameters
        ----------
        factor : float
            Multiplier of all three gains, > 0.
        """
        factor = checked_number('K_GM', factor, positive=True)
        return PidGains(self.kp * factor, self.kd * factor, self.ki * factor)

    def with_kp(self, kp):
        """Return a copy with another proportional gain [(m/s)/N]."""
        return PidGains(kp, self.kd, self.ki)


def plant_from_params(params):
    """
    Build the :class:`Plant` from resolved parameters.

    Parameters
    ----------
    params : Mapping
        A :func:`forcectl_ros.base.params.resolve` result (reads ``plant.robot_time_constant``,
        ``plant.delay``, ``plant.stiffness``, ``filter.time_constant``).
    """
    return Plant(robot_time_constant=params['plant.robot_time_constant'],
                 delay=params['plant.delay'], stiffness=params['plant.stiffness'],
                 filter_time_constant=params['filter.time_constant'])


def gains_from_params(params):
    """
    Build the :class:`PidGains` from resolved parameters.

    Parameters
    ----------
    params : Mapping
        A :func:`forcectl_ros.base.params.resolve` result (reads ``pid.kp``, ``pid.kd``,
        ``pid.ki``).
    """
    return PidGains(kp=params['pid.kp'], kd=params['pid.kd'], ki=params['pid.ki'])


def _jw(omega):
    return 1j * np.asarray(omega, dtype=float)


def controller_response(gains, omega):
    """
    Return ``Gc(j w) = Kp + Kd j w + Ki/(j w)`` (ideal derivative).

    Parameters
    ----------
    gains : PidGains
    omega : float or array_like
        Angular frequency [rad/s], > 0 where ``Ki > 0``.

    Returns
    -------
    complex or ndarray of complex
        [(m/s)/N].
    """
    s = _jw(omega)
    with np.errstate(divide='ignore', invalid='ignore'):
        integral = gains.ki / s if gains.ki else 0.0
    return gains.kp + gains.kd * s + integral


def robot_response(plant, omega):
    """Return the robot's ``G(j w) = 1/(j w (tau j w + 1))`` [m/(m/s)]."""
    s = _jw(omega)
    with np.errstate(divide='ignore', invalid='ignore'):
        return 1.0 / (s * (plant.robot_time_constant * s + 1.0))


def filter_response(plant, omega):
    """Return the force filter's ``G_LP(j w) = 1/(tau_LP j w + 1)``."""
    return 1.0 / (plant.filter_time_constant * _jw(omega) + 1.0)


def loop_response(plant, gains, omega):
    """
    Return the open-loop frequency response with the exact delay.

    ``L(j w) = K Gc(j w) G(j w) G_LP(j w) e^(-j w T)``.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    omega : float or array_like
        Angular frequency [rad/s], > 0.

    Returns
    -------
    complex or ndarray of complex
        Dimensionless loop gain.
    """
    s = _jw(omega)
    return (plant.stiffness * controller_response(gains, omega) * robot_response(plant, omega)
            * filter_response(plant, omega) * np.exp(-s * plant.delay))


def sensitivity_force_response(plant, gains, omega):
    """
    Return ``K/(1 + L(j w))``: true contact-force error per position disturbance [N/m].

    The error ``e = f_d - f`` of the true contact force ``f = K (x - x_e)`` when the
    surface moves by ``x_d`` (with ``f_d`` fixed) is ``E/X_d = K/(1 + L)``.
    """
    return plant.stiffness / (1.0 + loop_response(plant, gains, omega))


def measured_force_response(plant, gains, omega):
    """
    Return ``K G_LP e^(-j w T)/(1 + L)``: measured-force error per disturbance [N/m].

    This is what the controller sees (after the filter and the delay).
    """
    s = _jw(omega)
    return (sensitivity_force_response(plant, gains, omega) * filter_response(plant, omega)
            * np.exp(-s * plant.delay))


def delay_free_polynomials(plant, gains):
    """
    Return ``(num, den)`` of ``K Gc(s) G(s) G_LP(s)`` (the delay left out).

    ``Gc G = (Kd s^2 + Kp s + Ki)/(s^2 (tau s + 1))`` is proper; common powers of ``s``
    are cancelled (one when ``Ki = 0``, two when ``Kp = Ki = 0``).

    Returns
    -------
    tuple of ndarray
        Polynomial coefficients, highest power first.
    """
    num = np.array([gains.kd, gains.kp, gains.ki], dtype=float)
    den = np.array([1.0, 0.0, 0.0])
    while num[-1] == 0.0 and den[-1] == 0.0:
        num = num[:-1]
        den = den[:-1]
    num = np.trim_zeros(num, 'f')
    tau, tau_lp = plant.robot_time_constant, plant.filter_time_constant
    den = np.polymul(den, np.polymul([tau, 1.0], [tau_lp, 1.0]))
    return plant.stiffness * num, den


def loop_transfer_function(plant, gains, pade_order=None):
    """
    Return ``L(s)`` as a python-control transfer function with a Pade delay.

    Parameters
    ----------
    plant : Plant
    gains : PidGains
    pade_order : int, optional
        Order of the Pade approximation of ``e^(-Ts)`` (the paper's root locus uses 2);
        ``None`` or 0 leaves the delay out.

    Returns
    -------
    control.TransferFunction
        Continuous-time ``K Gc G G_LP [pade]``.

    Raises
    ------
    ParameterError
        For a negative ``pade_order``.
    """
    import control  # local: python-control is heavy and only needed here

    num, den = delay_free_polynomials(plant, gains)
    if pade_order is None:
        pade_order = 0
    if not (isinstance(pade_order, (int, np.integer)) and pade_order >= 0):
        raise ParameterError('pade_order', f'must be an integer >= 0 (got {pade_order!r})')
    if pade_order > 0 and plant.delay > 0.0:
        pnum, pden = control.pade(plant.delay, int(pade_order))
        num = np.polymul(num, pnum)
        den = np.polymul(den, pden)
    return control.tf(num, den)
