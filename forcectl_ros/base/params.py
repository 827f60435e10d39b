"""
One parameter schema for the CLI, the nodes and the design service.

Every parameter has a dotted name (``plant.stiffness``), a type, a default, a
description with its unit, and a rule.  The same names are used in
``config/*.yaml`` (ROS 2 parameters files), in ``forcectl --set KEY=VALUE``
and as ROS parameters of the nodes.  Pure Python: no rclpy import.
"""

import difflib
import math
import os
import re
from dataclasses import dataclass, field
from types import MappingProxyType

from .errors import ParameterError, ParameterTypeError, ParamsFileError, UnknownParameterError

__all__ = [
    'ParamSpec',
    'SCHEMA',
    'ParameterSet',
    'specs_for',
    'coerce_value',
    'validate_value',
    'validate_cross',
    'load_params_file',
    'parse_assignments',
    'resolve',
    'default_params_path',
    'load_parameters',
    'check_stiffness_profile',
]

_BOOL_WORDS = {'true': True, 'false': False, 'yes': True, 'no': False,
               'on': True, 'off': False, '1': True, '0': False}

# Scopes: which programs read a key.
ANALYSIS = 'analysis'
CONTROLLER = 'force_controller'
PLANT = 'sim_plant'
DESIGN = 'force_design'
ALL = frozenset({ANALYSIS, CONTROLLER, PLANT, DESIGN})
CORE = frozenset({ANALYSIS, CONTROLLER, PLANT, DESIGN})


@dataclass(frozen=True)
class ParamSpec:
    """
    Description and rule of one parameter.

    Attributes
    ----------
    name : str
        Dotted name.
    type : type
        ``float``, ``int``, ``bool``, ``str`` or ``tuple`` (a list of floats: a ROS
        double array, a YAML flow list ``[a, b]`` on the command line).
    default : object
        Default value (already of ``type``).
    description : str
        One sentence with the unit.
    minimum, maximum : float or None
        Bounds; ``None`` for unbounded.
    exclusive_minimum : bool
        If true the value must be strictly above ``minimum``.
    exclusive_maximum : bool
        If true the value must be strictly below ``maximum``.
    choices : tuple of str
        Allowed values for strings (empty: any string).
    scopes : frozenset of str
        Programs that read it (``analysis``, ``force_controller``, ``sim_plant``,
        ``force_design``).
    """

    name: str
    type: type
    default: object
    description: str
    minimum: float = None
    maximum: float = None
    exclusive_minimum: bool = False
    exclusive_maximum: bool = False
    choices: tuple = ()
    scopes: frozenset = field(default=ALL)

    def bound_text(self):
        """Return the numeric bounds as text, e.g. ``'> 0 and <= 0.01'`` (``''`` if none)."""
        parts = []
        if self.minimum is not None:
            parts.append(('> ' if self.exclusive_minimum else '>= ') + f'{self.minimum:g}')
        if self.maximum is not None:
            parts.append(('< ' if self.exclusive_maximum else '<= ') + f'{self.maximum:g}')
        return ' and '.join(parts)

    def rule_text(self):
        """Return the rule as text, e.g. ``'> 0'`` or ``'one of P, PD'``."""
        if self.choices:
            return 'one of ' + ', '.join(self.choices)
        bounds = self.bound_text()
        if self.type is tuple:
            return 'a list of finite numbers' + (' each ' + bounds if bounds else '')
        return bounds or f'a {self.type.__name__}'

    @property
    def type_name(self):
        """Return the type as the documents show it (``'float[]'`` for a list of floats)."""
        return 'float[]' if self.type is tuple else self.type.__name__


def _p(name, typ, default, description, *, gt=None, ge=None, lt=None, le=None,
       choices=(), scopes=ALL):
    minimum = gt if gt is not None else ge
    maximum = lt if lt is not None else le
    return ParamSpec(name=name, type=typ, default=default, description=description,
                     minimum=minimum, maximum=maximum,
                     exclusive_minimum=gt is not None, exclusive_maximum=lt is not None,
                     choices=tuple(choices), scopes=frozenset(scopes))


_A = {ANALYSIS, DESIGN}
_C = {CONTROLLER}
_S = {PLANT}
_AC = {ANALYSIS, DESIGN, CONTROLLER}
_AS = {ANALYSIS, DESIGN, PLANT}
_ACS = {ANALYSIS, DESIGN, CONTROLLER, PLANT}
_CS = {CONTROLLER, PLANT}
_I = {ANALYSIS, CONTROLLER}
_SA = {ANALYSIS, PLANT}
_CA = {ANALYSIS, CONTROLLER}

_SPECS = [
    # --- plant (robot + environment) -------------------------------------------------------
    _p('plant.robot_time_constant', float, 0.05,
       'Time constant tau of the robot velocity loop G = 1/(s(tau s + 1)) [s].', ge=1e-4,
       le=10.0, scopes=_AS | _C),
    _p('plant.delay', float, 0.008,
       'Sensor/hardware transport delay T of e^(-Ts) [s].', ge=0.0, le=1.0, scopes=_AS | _C),
    _p('plant.stiffness', float, 3000.0,
       'Accumulated stiffness K of tool plus surface [N/m].', ge=1.0, le=1e9,
       scopes=_AS | _C),
    _p('plant.initial_penetration', float, 0.0,
       'Initial tool position relative to the surface at start, positive = pressed in [m].',
       scopes=_S),
    # --- sensor filter ------------------------------------------------------------------------
    _p('filter.time_constant', float, 0.05,
       'Time constant tau_LP of the force low-pass filter G_LP = 1/(tau_LP s + 1) [s].',
       ge=1e-4, le=10.0, scopes=_AC),
    # --- PID (control_toolbox vocabulary where it applies) ------------------------------------
    _p('pid.kp', float, 0.004211, 'Proportional gain Kp [(m/s)/N].', ge=0.0, le=1.0,
       scopes=_AC),
    _p('pid.kd', float, 0.001111, 'Derivative gain Kd [m/N].', ge=0.0, le=1.0, scopes=_AC),
    _p('pid.ki', float, 0.0, 'Integral gain Ki [(m/s^2)/N].', ge=0.0, le=100.0, scopes=_AC),
    _p('pid.derivative_on', str, 'error',
       'Differentiate the error (the paper) or the measurement (no kick on set-point changes).',
       choices=('error', 'measurement'), scopes=_AC),
    _p('pid.derivative_filter_time_constant', float, 0.0,
       'Time constant of the first-order filter on the derivative term, 0 = ideal [s].',
       ge=0.0, scopes=_AC),
    _p('pid.i_clamp_max', float, 0.05,
       'Upper clamp of the integral term contribution to the command [m/s].', scopes=_AC),
    _p('pid.i_clamp_min', float, -0.05,
       'Lower clamp of the integral term contribution to the command [m/s].', scopes=_AC),
    _p('pid.antiwindup_strategy', str, 'conditional_integration',
       'Anti-windup while the output saturates.',
       choices=('none', 'conditional_integration', 'back_calculation'), scopes=_AC),
    _p('pid.tracking_time_constant', float, 0.1,
       'Back-calculation tracking time constant [s].', gt=0.0, scopes=_AC),
    # --- task ---------------------------------------------------------------------------------
    _p('force_setpoint', float, 50.0, 'Desired normal contact force f_d [N].', ge=0.0,
       scopes=_ACS),
    _p('task.max_force_error', float, 3.0, 'Tolerated force error e_max [N].', gt=0.0,
       scopes=_A),
    _p('task.tangential_velocity', float, 0.01,
       'Tangential speed v_y along the surface [m/s].', ge=0.0, scopes=_AC),
    # --- surface ------------------------------------------------------------------------------
    _p('surface.profile', str, 'ramp', 'Shape of the surface unevenness x_e(y).',
       choices=('flat', 'ramp', 'trapezoid', 'sine'), scopes=_AS),
    _p('surface.slope', float, 0.314,
       'Slope dx_e/dy of a ramp or trapezoid surface; ramp rate M = slope * v_y [m/m].',
       scopes=_AS),
    _p('surface.amplitude', float, 0.01,
       'Amplitude A of a sinusoidal surface (also the height of a trapezoid) [m].', ge=0.0,
       scopes=_AS),
    _p('surface.wavelength', float, 0.1,
       'Wavelength lambda of a sinusoidal surface; omega = 2 pi v_y / lambda [m].', ge=1e-4,
       le=100.0, scopes=_AS),
    _p('surface.start', float, 0.0,
       'Tangential position y where the unevenness begins [m].', ge=0.0, scopes=_AS),
    _p('surface.stiffness_positions', tuple, (),
       'Tangential positions y where the contact stiffness changes, increasing; empty = '
       'plant.stiffness everywhere [m].', scopes=_SA),
    _p('surface.stiffness_values', tuple, (),
       'Contact stiffness from each of surface.stiffness_positions on (same length); before '
       'the first it is plant.stiffness [N/m].', gt=0.0, scopes=_SA),
    # --- control rate -------------------------------------------------------------------------
    _p('control.rate', float, 1000.0,
       'Controller sample rate: discrete margins, simulation step, timer mode [Hz]; at most '
       '10 kHz (the nodes sustain 3-4 kHz, docs/benchmarks.md).', ge=1.0, le=10000.0,
       scopes=_ACS),
    _p('control.mode', str, 'event',
       'Run the control law on each sample (event) or on a timer at control.rate (timer).',
       choices=('event', 'timer'), scopes=_C),
    # --- design -------------------------------------------------------------------------------
    _p('design.structure', str, 'PD', 'Controller structure to tune or design.',
       choices=('P', 'PI', 'PD', 'PID'), scopes=_A),
    _p('design.min_gain_margin', float, 2.0,
       'Smallest accepted gain margin (2.0 = 6 dB) [-].', gt=1.0, scopes=_AC),
    _p('design.min_phase_margin_deg', float, 45.0,
       'Smallest accepted phase margin [deg].', ge=0.0, lt=180.0, scopes=_A),
    _p('design.apply_to', str, '',
       'Node whose pid.* parameters the design service sets on success (empty = off).',
       scopes={DESIGN}),
    # --- identification (identify.*): ~/identify, forcectl identify --------------------------
    _p('identify.method', str, 'prbs',
       'Excitation of ~/identify: a PRBS or a chirp added to the PID command, or a relay in '
       'its place (Astrom-Hagglund).', choices=('prbs', 'chirp', 'relay'), scopes=_I),
    _p('identify.duration', float, 5.0, 'Length of the excitation [s].', gt=0.0, le=60.0,
       scopes=_I),
    _p('identify.amplitude', float, 0.0,
       'PRBS/chirp amplitude or relay amplitude d, 0 = from the configured loop, adapted '
       'to the measured force [m/s].', ge=0.0, scopes=_I),
    _p('identify.max_force_deviation', float, 0.0,
       'Abort the excitation when |F - f_d| exceeds this, 0 = 10 % of force_setpoint [N].',
       ge=0.0, scopes=_I),
    _p('identify.bit_time', float, 0.0,
       'PRBS bit length, 0 = the shortest of 10-80 ms the rate limit allows [s].', ge=0.0,
       le=1.0, scopes=_I),
    _p('identify.chirp_start_frequency', float, 0.5, 'Chirp start frequency [Hz].', gt=0.0,
       scopes=_I),
    _p('identify.chirp_end_frequency', float, 30.0, 'Chirp end frequency [Hz].', gt=0.0,
       scopes=_I),
    _p('identify.relay_hysteresis', float, 0.0,
       'Relay hysteresis on the filtered force error, 0 = 1 % of the deviation bound [N].',
       ge=0.0, scopes=_I),
    _p('identify.seed', int, 1, 'Seed of the PRBS.', ge=0, scopes=_I),
    _p('identify.hold_tangential', bool, True,
       'Stop the tangential motion while the excitation runs.', scopes=_I),
    _p('identify.apply', bool, False,
       "Set the identified plant.* as the controller's parameters after ~/identify.",
       scopes=_I),
    _p('identify.robot_model', str, 'zoh',
       'Robot model of the fit: zoh = a physical robot (the held command, exact), euler = '
       'the forward-Euler robot of sim_plant and forcectl simulate.', choices=('zoh', 'euler'),
       scopes=_I),
    _p('identify.max_delay', float, 0.05,
       'Largest delay the fit searches; also the warm-up dropped per segment [s].', gt=0.0,
       le=1.0, scopes=_I),
    _p('identify.drift_time', float, 1.0,
       'Knot spacing of a spline that absorbs slow drift of the surface or sensor (a record '
       'of a moving task), 0 = a constant offset [s].', ge=0.0, scopes=_I),
    _p('identify.max_gap', float, 0.05,
       'A gap between samples longer than this splits the record [s].', gt=0.0, scopes=_I),
    _p('identify.max_residual_ratio', float, 1.5,
       "Largest residual RMS of the fit as a multiple of the sensor noise (from the force's "
       'second differences); above it the model does not explain the data, 0 = no check [-].',
       ge=0.0, scopes=_I),
    _p('design.plant_from', str, '',
       'Node whose plant.* parameters the design service reads before each design (e.g. '
       'force_controller after ~/identify), empty = its own.', scopes={DESIGN}),
    # --- adapt: online stiffness estimate, live margins, gain schedule (docs/adaptation.md) -
    _p('adapt.mode', str, 'off',
       'Online stiffness adaptation: off, monitor (estimate and live margins) or schedule '
       '(gains scaled by adapt.reference_stiffness / estimate).',
       choices=('off', 'monitor', 'schedule'), scopes=_CA),
    _p('adapt.reference_stiffness', float, 0.0,
       'Stiffness the running gains are kept for: scale = this / estimate; 0 = '
       'plant.stiffness [N/m].', ge=0.0, scopes=_CA),
    _p('adapt.min_stiffness', float, 100.0,
       'Lower bound of the stiffness estimate [N/m].', gt=0.0, scopes=_CA),
    _p('adapt.max_stiffness', float, 1.0e6,
       'Upper bound of the stiffness estimate [N/m].', gt=0.0, scopes=_CA),
    _p('adapt.min_scale', float, 0.05,
       'Smallest gain scale of the schedule (0.05: up to 20x the reference stiffness) [-].',
       gt=0.0, scopes=_CA),
    _p('adapt.max_scale', float, 1.0,
       'Largest gain scale of the schedule (1: never above the configured gains) [-].',
       gt=0.0, scopes=_CA),
    _p('adapt.scale_rate_down', float, 20.0,
       'Fastest decrease of the gain scale, |d ln(scale)/dt| [1/s].', gt=0.0, scopes=_CA),
    _p('adapt.scale_rate_up', float, 5.0,
       'Fastest increase of the gain scale, d ln(scale)/dt [1/s].', gt=0.0, scopes=_CA),
    _p('adapt.forgetting_time', float, 0.15,
       'Time constant of the exponential forgetting of the estimator [s].', gt=0.0, le=10.0,
       scopes=_CA),
    _p('adapt.max_uncertainty', float, 0.03,
       'Relative standard error at or below which an estimate is trusted and published (a '
       'lower dither lock-in one up to 2.5 times it, on its stiff side) [-].',
       gt=0.0, lt=1.0, scopes=_CA),
    _p('adapt.dither_amplitude', float, 0.0,
       'Largest velocity amplitude of the dither that keeps the estimate fresh; 0 = off '
       '[m/s].', ge=0.0, scopes=_CA),
    _p('adapt.dither_frequency', float, 0.0,
       'Dither frequency; 0 = half the phase-crossover frequency of the loop [Hz].', ge=0.0,
       scopes=_CA),
    _p('adapt.dither_ripple', float, 0.007,
       'Force ripple the dither amplitude is regulated to, as a fraction of force_setpoint '
       '[-].', gt=0.0, le=0.01, scopes=_CA),
    _p('adapt.scale_speed', bool, False,
       'In schedule, move along the surface at task.tangential_velocity times the gain scale '
       '(at most 1): on a part k times stiffer the tool goes k times slower and the force '
       'error the surface causes stays the designed one.', scopes=_CA),
    _p('adapt.observer_threshold', float, 1.5,
       'Force amplitude at the phase-crossover frequency that counts as incipient '
       'oscillation [N].', gt=0.0, scopes=_CA),
    _p('adapt.backoff_factor', float, 0.5,
       'Factor on the gain scale each time the stability observer fires (schedule) [-].',
       gt=0.0, lt=1.0, scopes=_CA),
    # --- ROS interface: axes, frames, commands ------------------------------------------------
    _p('axis.normal', str, 'x', 'Axis of the normal force and velocity.',
       choices=('x', 'y', 'z'), scopes=_CS),
    _p('axis.tangential', str, 'y', 'Axis of the tangential velocity.',
       choices=('x', 'y', 'z'), scopes=_CS),
    _p('force_sign', float, 1.0,
       'Sign that turns the sensor reading on axis.normal into pressing force (+1 or -1).',
       choices=(), scopes=_CS),
    _p('sensor.frame_id', str, '',
       'Frame of the wrench; checked by the controller when not empty.', scopes=_CS),
    _p('sensor.rate', float, 1000.0, 'Rate at which the sim plant publishes wrench [Hz].',
       ge=1.0, le=10000.0, scopes=_S),
    _p('sensor.tare_samples', int, 100, 'Samples averaged by ~/tare.', ge=1, le=100000,
       scopes=_C),
    _p('sensor.noise_std', float, 0.0, 'Standard deviation of sim sensor noise [N].', ge=0.0,
       le=100.0, scopes=_S),
    _p('sensor.bias', float, 0.0, 'Constant bias added by the sim sensor [N].', ge=-1e4,
       le=1e4, scopes=_S),
    _p('sensor.seed', int, 0, 'Seed of the sim sensor noise.', ge=0, scopes=_S),
    _p('command.max_velocity', float, 0.25,
       'Saturation of every commanded velocity component [m/s].', gt=0.0, scopes=_AC),
    _p('command.max_acceleration', float, 5.0,
       'Rate limit of the commanded velocity [m/s^2].', gt=0.0, scopes=_AC),
    _p('command.stamped', bool, False,
       'Publish/accept geometry_msgs/TwistStamped instead of Twist.', scopes=_CS),
    _p('command.frame_id', str, '', 'Frame id of TwistStamped commands.', scopes=_C),
    _p('command.timeout', float, 0.1,
       'The sim plant treats a command older than this as zero velocity [s].', gt=0.0,
       scopes=_S),
    _p('autostart', bool, False,
       'Enable the controller at start instead of waiting for ~/enable.', scopes=_C),
    _p('lockstep', bool, False,
       'Sim plant advances one step per command received (deterministic, faster than real '
       'time).', scopes=_S),
    _p('diagnostics.rate', float, 1.0, 'Rate of /diagnostics [Hz].', gt=0.0, le=100.0,
       scopes=_CS),
    # --- safety -------------------------------------------------------------------------------
    # Every protective key has a physical bound: a value the rules accept cannot switch a
    # protection off (docs/safety.md, "Bounds of the protective keys").
    _p('safety.wrench_timeout', float, 0.05,
       'No fresh force sample for this long (receive time) -> fault sensor_timeout; '
       'at least 2 / control.rate [s].', gt=0.0, le=60.0, scopes=_C),
    _p('safety.latch_sensor_timeout', bool, False,
       'Keep sensor_timeout until ~/reset instead of resuming on fresh samples.', scopes=_C),
    _p('safety.sensor_range', float, 2000.0,
       'Samples with |force| above this are dropped as absurd [N].', gt=0.0, le=1e5,
       scopes=_C),
    _p('safety.max_bad_samples', int, 10,
       'Consecutive dropped samples that raise fault bad_samples; also the rejected stamps '
       'after which a consistent new stamp timeline is taken (re-anchor).', ge=1, le=1000,
       scopes=_C),
    _p('safety.max_force', float, 200.0,
       'Absolute force ceiling, set at start: no force_setpoint or force_limit reaches it, '
       'the over-force limit never exceeds it [N].', gt=0.0, le=1e5, scopes=_C),
    _p('safety.force_limit', float, 0.0,
       'Filtered normal force above this latches fault over_force; 0 = 2 * force_setpoint; '
       'capped at safety.max_force [N].', ge=0.0, scopes=_C),
    _p('safety.pull_force_limit', float, 5.0,
       'Filtered pulling (negative) force beyond this while enabled latches fault '
       'pulling_force: the sensor sign or axis is wrong [N].', gt=0.0, le=1e5, scopes=_C),
    _p('safety.max_approach_distance', float, 0.01,
       'Travel toward the surface without contact (the commanded normal velocity integrated '
       'on the stamps and on the receive clock, from what the robot still carried at the last '
       'contact) after which fault no_contact latches [m].', gt=0.0, le=1.0, scopes=_C),
    _p('safety.retract_velocity', float, 0.0,
       'Speed of the bounded retract after over_force, 0 = off [m/s].', ge=0.0, scopes=_C),
    _p('safety.retract_time', float, 0.0, 'Duration of the bounded retract [s].', ge=0.0,
       le=10.0, scopes=_C),
    _p('safety.contact_threshold', float, 2.0,
       'Force below which contact counts as lost; a tare above it is refused [N].', ge=0.0,
       scopes=_C),
    _p('safety.contact_timeout', float, 0.05,
       'Force below contact_threshold this long -> state approach [s].', gt=0.0, le=10.0,
       scopes=_C),
    _p('safety.contact_hysteresis', float, 2.0,
       'Force above contact_threshold + this re-enters contact [N].', ge=0.0, scopes=_C),
    _p('safety.approach_velocity', float, 0.01,
       'Bound of the normal velocity in state approach [m/s].', gt=0.0, scopes=_C),
    _p('safety.allow_low_margin', bool, False,
       'Accept gains whose gain margin is below design.min_gain_margin.', scopes=_C),
    _p('safety.oscillation_window', float, 0.5,
       'Window of the oscillation detector [s].', gt=0.0, le=10.0, scopes=_C),
    _p('safety.oscillation_threshold', float, 5.0,
       'Error envelope amplitude above which a rising envelope trips fault oscillation [N].',
       gt=0.0, scopes=_C),
]

SCHEMA = MappingProxyType({spec.name: spec for spec in _SPECS})
"""Mapping dotted name -> :class:`ParamSpec` of every parameter."""


def specs_for(scope):
    """
    Return the specs a program reads.

    Parameters
    ----------
    scope : str
        ``'analysis'``, ``'force_controller'``, ``'sim_plant'`` or ``'force_design'``.

    Returns
    -------
    dict
        Dotted name -> :class:`ParamSpec`, in schema order.
    """
    return {name: spec for name, spec in SCHEMA.items() if scope in spec.scopes}


def _spec(key):
    try:
        return SCHEMA[key]
    except KeyError:
        hint = difflib.get_close_matches(key, list(SCHEMA), n=1)
        raise UnknownParameterError(key, hint[0] if hint else '') from None


def coerce_value(key, value):
    """
    Convert a raw value (from YAML, ``--set`` text or ROS) to the key's type.

    Parameters
    ----------
    key : str
        Dotted parameter name.
    value : object
        Raw value; strings are parsed (``'0.5'``, ``'true'``).

    Returns
    -------
    object
        The value as ``float``, ``int``, ``bool`` or ``str``.

    Raises
    ------
    UnknownParameterError
        If ``key`` is not in the schema.
    ParameterTypeError
        If the value cannot be read as the key's type.
    """
    spec = _spec(key)
    typ = spec.type
    if typ is tuple:
        return _coerce_list(key, value)
    if typ is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _BOOL_WORDS:
            return _BOOL_WORDS[value.strip().lower()]
        raise ParameterTypeError(key, f'must be true or false (got {value!r})')
    if typ is str:
        if isinstance(value, str):
            return value
        if isinstance(value, bool) and spec.choices:
            # YAML 1.1 (ROS parameter files, -p, ros2 param set) reads off/on/yes/no as
            # booleans: `adapt.mode: off` is False.
            for candidate in (('off', 'on'), ('false', 'true'), ('no', 'yes')):
                if candidate[int(value)] in spec.choices:
                    return candidate[int(value)]
            raise ParameterError(key, f'must be {spec.rule_text()} (got {value!r}: YAML reads '
                                 'on/off/yes/no/true/false as a boolean; quote the word)')
        raise ParameterTypeError(key, f'must be text (got {value!r})')
    if isinstance(value, bool):
        raise ParameterTypeError(key, f'must be a number (got {value!r})')
    if typ is int:
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise ParameterTypeError(key, f'must be an integer (got {value!r})') from None
        if not math.isfinite(number) or number != int(number):
            raise ParameterTypeError(key, f'must be an integer (got {value!r})')
        return int(number)
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ParameterTypeError(key, f'must be a number (got {value!r})') from None


_YAML_EXPONENT = re.compile(r'[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+')


def _coerce_list(key, value):
    # A list of floats: a sequence (YAML, ROS double/integer array) or its text '[a, b]'.
    if isinstance(value, str):
        import yaml  # local: keeps module import light

        text = value.strip()
        try:
            value = yaml.safe_load(text) if text else []
        except yaml.YAMLError:
            raise ParameterTypeError(key, f'must be a list of numbers like [0.1, 0.2] '
                                     f'(got {text!r})') from None
        if value is None:
            value = []
    if isinstance(value, (str, bytes, bool, dict)) or not hasattr(value, '__iter__'):
        raise ParameterTypeError(key, f'must be a list of numbers like [0.1, 0.2] '
                                 f'(got {value!r})')
    items = []
    for item in value:
        if isinstance(item, str) and _YAML_EXPONENT.fullmatch(item.strip()):
            item = float(item)    # YAML 1.1 reads 2e4 and 1e+06 (no dot) as text
        if isinstance(item, (bool, str, bytes)):
            raise ParameterTypeError(key, f'must be a list of numbers (got item {item!r})')
        try:
            items.append(float(item))
        except (TypeError, ValueError):
            raise ParameterTypeError(key, f'must be a list of numbers (got item {item!r})'
                                     ) from None
    return tuple(items)


def validate_value(key, value):
    """
    Check one typed value against its rule (NaN-safe).

    Raises
    ------
    ParameterError
        With a message ``'<key>: must be <rule> (got <value>)'``.
    """
    spec = _spec(key)
    if spec.type is tuple:
        for item in value:
            _check_number(spec, key, item, f' (item {item!r} of {list(value)!r})')
        return
    if spec.choices:
        if value not in spec.choices:
            raise ParameterError(key, f'must be {spec.rule_text()} (got {value!r})')
        return
    if spec.type in (float, int):
        _check_number(spec, key, value, f' (got {value!r})')
    if key == 'force_sign' and value not in (1.0, -1.0):
        raise ParameterError(key, f'must be +1 or -1 (got {value!r})')


def _check_number(spec, key, value, got):
    if not math.isfinite(value):
        raise ParameterError(key, f'must be a finite number{got}')
    low, high = spec.minimum, spec.maximum
    ok = True
    if low is not None:
        ok = value > low if spec.exclusive_minimum else value >= low
    if ok and high is not None:
        ok = value < high if spec.exclusive_maximum else value <= high
    if not ok:
        raise ParameterError(key, f'must be {spec.bound_text()}{got}')


def check_stiffness_profile(positions, values):
    """
    Check a stiffness profile: ``surface.stiffness_positions`` and ``surface.stiffness_values``.

    Parameters
    ----------
    positions : sequence of float
        Tangential positions [m], finite and strictly increasing.
    values : sequence of float
        Stiffness from each position on [N/m], finite and > 0, as many as ``positions``.

    Returns
    -------
    (tuple, tuple)
        The two as tuples of floats.

    Raises
    ------
    ParameterError
        Naming the key whose rule fails (one line).
    """
    positions = _coerce_list('surface.stiffness_positions', positions)
    values = _coerce_list('surface.stiffness_values', values)
    for y in positions:
        if not math.isfinite(y):
            raise ParameterError('surface.stiffness_positions',
                                 f'must be finite numbers (got {list(positions)!r})')
    for previous, y in zip(positions, positions[1:]):
        if not y > previous:
            raise ParameterError('surface.stiffness_positions',
                                 f'must be strictly increasing (got {list(positions)!r})')
    for k in values:
        if not (math.isfinite(k) and k > 0.0):
            raise ParameterError('surface.stiffness_values',
                                 f'must be finite numbers > 0 (got {list(values)!r})')
    if len(values) != len(positions):
        raise ParameterError('surface.stiffness_values',
                             f'must have as many values as surface.stiffness_positions '
                             f'({len(positions)}) (got {len(values)})')
    return positions, values


def validate_cross(values):
    """
    Check the rules that involve several parameters.

    Parameters
    ----------
    values : Mapping
        Dotted name -> typed value; keys that are absent are not checked.

    Raises
    ------
    ParameterError
        Naming the first key whose rule fails.
    """
    def have(*keys):
        return all(k in values for k in keys)

    if have('pid.i_clamp_min', 'pid.i_clamp_max'):
        if not values['pid.i_clamp_min'] <= values['pid.i_clamp_max']:
            raise ParameterError('pid.i_clamp_min', 'must be <= pid.i_clamp_max '
                                 f"(got {values['pid.i_clamp_min']!r} > "
                                 f"{values['pid.i_clamp_max']!r})")
    if have('safety.approach_velocity', 'command.max_velocity'):
        if not values['safety.approach_velocity'] <= values['command.max_velocity']:
            raise ParameterError('safety.approach_velocity', 'must be <= command.max_velocity '
                                 f"(got {values['safety.approach_velocity']!r} > "
                                 f"{values['command.max_velocity']!r})")
    if have('safety.retract_velocity', 'command.max_velocity'):
        if not values['safety.retract_velocity'] <= values['command.max_velocity']:
            raise ParameterError('safety.retract_velocity', 'must be <= command.max_velocity '
                                 f"(got {values['safety.retract_velocity']!r})")
    if have('task.tangential_velocity', 'command.max_velocity'):
        if not values['task.tangential_velocity'] <= values['command.max_velocity']:
            raise ParameterError('task.tangential_velocity', 'must be <= command.max_velocity '
                                 f"(got {values['task.tangential_velocity']!r})")
    if have('axis.normal', 'axis.tangential'):
        if values['axis.normal'] == values['axis.tangential']:
            raise ParameterError('axis.tangential', 'must differ from axis.normal '
                                 f"(both {values['axis.normal']!r})")
    if have('pid.kp', 'pid.kd', 'pid.ki'):
        if values['pid.kp'] == 0.0 and values['pid.kd'] == 0.0 and values['pid.ki'] == 0.0:
            raise ParameterError('pid.kp', 'pid.kp, pid.kd and pid.ki must not all be 0')
    if have('identify.chirp_start_frequency', 'identify.chirp_end_frequency'):
        if not values['identify.chirp_end_frequency'] > values['identify.chirp_start_frequency']:
            raise ParameterError('identify.chirp_end_frequency',
                                 'must be > identify.chirp_start_frequency '
                                 f"(got {values['identify.chirp_end_frequency']!r})")
    if have('surface.stiffness_positions', 'surface.stiffness_values'):
        check_stiffness_profile(values['surface.stiffness_positions'],
                                values['surface.stiffness_values'])
    if have('adapt.min_stiffness', 'adapt.max_stiffness'):
        if not values['adapt.min_stiffness'] < values['adapt.max_stiffness']:
            raise ParameterError('adapt.min_stiffness', 'must be < adapt.max_stiffness '
                                 f"(got {values['adapt.min_stiffness']!r} >= "
                                 f"{values['adapt.max_stiffness']!r})")
    if have('adapt.min_scale', 'adapt.max_scale'):
        if not values['adapt.min_scale'] <= values['adapt.max_scale']:
            raise ParameterError('adapt.min_scale', 'must be <= adapt.max_scale '
                                 f"(got {values['adapt.min_scale']!r} > "
                                 f"{values['adapt.max_scale']!r})")
    if have('safety.force_limit', 'force_setpoint'):
        limit = values['safety.force_limit']
        if limit != 0.0 and not limit > values['force_setpoint']:
            raise ParameterError('safety.force_limit', 'must be > force_setpoint or 0 (auto) '
                                 f'(got {limit!r})')


class ParameterSet(dict):
    """
    Validated, typed parameters of one program: a read-only dict of dotted name -> value.

    Build it with :func:`resolve`.  ``params['plant.stiffness']`` gives a float.
    """

    def __setitem__(self, key, value):
        raise TypeError('ParameterSet is read-only; use ParameterSet.replace()')

    def __delitem__(self, key):
        raise TypeError('ParameterSet is read-only')

    def _read_only(self, *args, **kwargs):
        raise TypeError('ParameterSet is read-only; use ParameterSet.replace()')

    update = pop = popitem = clear = setdefault = _read_only

    def __reduce__(self):
        # Pickled as its items (a worker process receives the validated set as it is).
        return (ParameterSet, (dict(self),))

    def replace(self, **changes):
        """
        Return a new validated set with some values changed.

        Dotted keys are passed by unpacking a dict:
        ``params.replace(**{'pid.kp': 0.01})``.
        """
        merged = dict(self)
        merged.update(changes)
        return resolve(merged, scope=None)

    @property
    def force_limit(self):
        """Effective over-force limit [N]: ``safety.force_limit`` or 2 * force_setpoint."""
        limit = self.get('safety.force_limit', 0.0)
        return limit if limit > 0.0 else 2.0 * self['force_setpoint']


def _flatten(tree, prefix=''):
    flat = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            flat.update(_flatten(value, name + '.'))
        else:
            flat[name] = value
    return flat


def load_params_file(path, node_name=None):
    """
    Read a ROS 2 parameters file into a flat dict of dotted names.

    The ``/**`` section is read first, then the section of ``node_name``
    (also accepted as ``/node_name``) on top of it.  Nested keys are joined
    with dots, so ``plant: {stiffness: 3000}`` gives ``plant.stiffness``.

    Parameters
    ----------
    path : str or os.PathLike
        The YAML file.
    node_name : str, optional
        Node whose own section to merge.

    Returns
    -------
    dict
        Dotted name -> raw value (not yet validated).

    Raises
    ------
    ParamsFileError
        If the file is missing, is not YAML, or has no ``ros__parameters``.
    """
    import yaml  # local: keeps module import light

    path = os.fspath(path)
    try:
        with open(path, encoding='utf-8') as stream:
            document = yaml.safe_load(stream)
    except FileNotFoundError:
        raise ParamsFileError(f'--params: file not found: {path}') from None
    except OSError as error:
        raise ParamsFileError(f'--params: cannot read {path}: {error.strerror}') from None
    except yaml.YAMLError as error:
        line = getattr(getattr(error, 'problem_mark', None), 'line', None)
        where = f' (line {line + 1})' if line is not None else ''
        raise ParamsFileError(f'--params: {path} is not valid YAML{where}') from None
    if not isinstance(document, dict):
        raise ParamsFileError(f'--params: {path} is not a ROS 2 parameters file '
                              '(expected "/**: ros__parameters: ...")')
    sections = []
    for name in ('/**', '**'):
        if name in document:
            sections.append((name, document[name]))
    if node_name:
        for name in (node_name, '/' + node_name):
            if name in document:
                sections.append((name, document[name]))
    if not sections:
        raise ParamsFileError(f'--params: {path} has no "/**" section'
                              + (f' nor "{node_name}"' if node_name else ''))
    flat = {}
    for name, section in sections:
        if not isinstance(section, dict) or not isinstance(
                section.get('ros__parameters'), dict):
            raise ParamsFileError(f'--params: section {name!r} of {path} has no '
                                  '"ros__parameters" mapping')
        flat.update(_flatten(section['ros__parameters']))
    return flat


def parse_assignments(assignments):
    """
    Parse ``KEY=VALUE`` strings (the CLI's ``--set``) into a dict.

    Raises
    ------
    ParameterError
        If an item has no ``=`` or an empty key.
    """
    result = {}
    for item in assignments or ():
        key, sep, value = item.partition('=')
        key = key.strip()
        if not sep or not key:
            raise ParameterError(item, 'expected KEY=VALUE')
        result[key] = value.strip()
    return result


def resolve(values, scope=None, *, strict=True):
    """
    Merge values over the defaults, type and validate them.

    Parameters
    ----------
    values : Mapping
        Dotted name -> raw value (from a file, ``--set`` or ROS).
    scope : str, optional
        Restrict the result to the keys this program reads.  Keys of other
        scopes that are in ``values`` are still type-checked, so one file can
        serve every node.
    strict : bool
        Unknown keys raise :class:`UnknownParameterError` (default).

    Returns
    -------
    ParameterSet
        Every key of ``scope`` (or of the schema) with a valid typed value.

    Raises
    ------
    UnknownParameterError, ParameterTypeError, ParameterError
        For the first bad key.
    """
    typed = {name: spec.default for name, spec in SCHEMA.items()}
    for key, raw in values.items():
        if key not in SCHEMA:
            if strict:
                _spec(key)
            continue
        typed[key] = coerce_value(key, raw)
        validate_value(key, typed[key])
    validate_cross(typed)
    if scope is not None:
        keys = specs_for(scope)
        typed = {k: v for k, v in typed.items() if k in keys}
    return ParameterSet(typed)


def default_params_path():
    """
    Return the path of ``config/paper.yaml``.

    Looks next to the source tree first, then in the installed share directory.
    """
    package_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    candidates = [os.path.join(package_dir, '..', 'config', 'paper.yaml'),
                  os.path.join(package_dir, 'config', 'paper.yaml')]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(os.path.join(get_package_share_directory('forcectl_ros'),
                                       'config', 'paper.yaml'))
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        pass
    for candidate in candidates:
        if os.path.isfile(candidate):
            return os.path.normpath(candidate)
    return os.path.normpath(candidates[0])


def load_parameters(params_file=None, assignments=()):
    """
    Read the parameters file, apply ``--set`` assignments and validate.

    Parameters
    ----------
    params_file : str, optional
        ROS 2 parameters file; ``None`` for ``config/paper.yaml``.
    assignments : sequence of str
        ``KEY=VALUE`` items; they take precedence over the file.

    Returns
    -------
    forcectl_ros.base.params.ParameterSet
        Every schema key with a valid typed value.

    Raises
    ------
    ParamsFileError, ParameterError, ParameterTypeError, UnknownParameterError
        For a missing file or the first bad key.
    """
    from ..base.params import default_params_path, load_params_file, parse_assignments, resolve

    values = load_params_file(params_file or default_params_path())
    values.update(parse_assignments(assignments))
    return resolve(values)
