"""
The ``force_controller`` node: force in (WrenchStamped), velocity out (Twist).

A thin shell around the core: the very :class:`~forcectl_ros.runtime.control_law.ForceControlLaw`
and :class:`~forcectl_ros.runtime.supervisor.Supervisor` objects the offline simulator
uses, called in the same order, so a lockstep run over DDS equals
``forcectl simulate`` sample for sample.

Topics
------
``wrench`` (in, geometry_msgs/WrenchStamped, best effort, so reliable and
best-effort publishers both match; keep last 100, so a stalled process loses no
sample; ``qos_overrides./<ns>/wrench.subscription.*`` change it at start)
    The pressing force is ``force_sign * wrench.force.<axis.normal>``; with
    ``sensor.frame_id`` set, a sample in another frame raises the latched fault
    ``frame_mismatch``.  The filter and the derivative use the interval between
    header stamps (a zero stamp is an unstamped sample, timed by its receive
    time, a clock of its own).  A sample the supervisor drops (non-finite, out of
    range, stamp not after the last) republishes the previous command, for at
    most ``safety.wrench_timeout`` after the last fresh sample (then
    ``sensor_timeout``); before the first sample nothing is published.
``cmd_vel`` (out, geometry_msgs/Twist or TwistStamped with ``command.stamped``;
reliable, depth 10)
    ``linear.<axis.normal> = force_sign * v_normal`` (positive = into the
    surface for ``force_sign = +1``), ``linear.<axis.tangential> =
    task.tangential_velocity`` only while in contact and enabled, all else 0.
``~/state`` (out, geometry_msgs/Vector3Stamped, one per command)
    ``x`` filtered force [N], ``y`` error ``f_d - f_filtered`` [N], ``z`` normal
    velocity command [m/s]; stamp of the sample.
``~/adaptation`` (out, std_msgs/Float64MultiArray, one per command while ``adapt.mode``
is not ``off`` and someone subscribes)
    ``data`` as :data:`ADAPTATION_FIELDS`: the sample's header stamp [s], the stiffness
    estimate [N/m], the gain scale, the live gain and phase margins [-], [deg], the
    estimate's relative uncertainty, 1 if trusted, the stability observer's amplitude
    [N], the dither amplitude [m/s] (docs/adaptation.md).  Labelled layout.
``/diagnostics`` (out, diagnostic_msgs/DiagnosticArray at ``diagnostics.rate``)
    State, fault reason, input rate, filtered force, error RMS, processing
    latency, dropped-sample counters, stamp discontinuities and re-anchors,
    approach travel, tare bias and outcome; with ``adapt.mode`` monitor or schedule
    the stiffness estimate and live margins, level WARN while the live gain margin
    is below ``design.min_gain_margin`` or the stability observer sees incipient
    oscillation (a warning of the adaptation is also logged, and the diagnostics
    published, at the sample that raised it).

Services
--------
``~/enable`` (std_srvs/SetBool), ``~/tare`` (std_srvs/Trigger: average the next
``sensor.tare_samples`` samples as the bias; refused in a fault, in contact and
above ``safety.contact_threshold``), ``~/reset`` (std_srvs/Trigger: clear a
latched fault; refused, with the reason, while its cause persists), ``~/identify``
(std_srvs/Trigger: excite the loop in contact, fit K, T and tau, answer with the
``forcectl identify --json`` document; with ``identify.apply`` set the identified
``plant.*``; :mod:`forcectl_ros.nodes.identify_service`).

Timing
------
``control.mode: event`` (default) runs the law on each sample;
``control.mode: timer`` at ``control.rate`` on the latest sample.  The watchdog
runs on the steady clock, judged by the receive time of the newest fresh sample
(accepted, with a stamp that continues the timeline: a frozen or stepped-back
stamp feeds nothing); see docs/safety.md, "Stamps".

Parameters
----------
Every schema key of the ``force_controller`` scope is declared; the keys in
:data:`READ_ONLY` are set at start, every other key (:data:`LIVE_KEYS`) changes at
run time, in any state, through ``configure`` on the law and the supervisor
(bumpless, tare bias kept).  An invalid value is refused with the key and the
schema's rule; gains are judged on the start plant too (docs/safety.md).
"""

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Vector3Stamped, WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos_overriding_options import QoSOverridingOptions
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from std_srvs.srv import SetBool, Trigger

from ..analysis.margins import stability_margins
from ..analysis.model import gains_from_params, plant_from_params
from ..base.errors import ParameterError
from ..base.params import CONTROLLER, specs_for
from ..runtime.adaptation import AdaptSettings, attach, loop_tables
from ..runtime.control_law import ControlLawSettings, ForceControlLaw
from ..runtime.supervisor import SafetySettings, Supervisor
from .identify_service import IdentifyService
from .msgs import COMMAND_QOS, SENSOR_QOS, STATE_QOS, TwistWriter, WrenchReader, set_stamp
from .ros_params import NodeParameters
from .runner import run

__all__ = ['ForceControllerNode', 'main', 'NODE_NAME', 'READ_ONLY', 'LIVE_KEYS', 'ENVELOPE',
           'check_gain_margin', 'check_schedule_margin', 'check_envelope', 'STATE_CODES',
           'ADAPTATION_FIELDS']

NODE_NAME = 'force_controller'

READ_ONLY = ('control.mode', 'control.rate', 'command.stamped', 'axis.normal',
             'axis.tangential', 'force_sign', 'autostart', 'safety.max_force')
"""Keys fixed at start.

``control.mode`` and ``command.stamped`` choose the callbacks and the ``cmd_vel``
message type (a publisher cannot change type; a subscriber matched to it would be
left behind).  ``axis.normal``, ``axis.tangential`` and ``force_sign`` choose what the
measured force *is*: a new axis or sign turns 50 N of pressing into another
component's reading (an input step the filter and the PID cannot make bumpless).
``control.rate`` is the period of the watchdog/control timer, the nominal ``dt``
of the first sample and of a stamp discontinuity, and the sampled loop the
gains were designed for; changing it would rebuild the timer in the middle of the
loop (one irregular period in timer mode), so it is set at start.
``autostart`` only means something at start.  ``safety.max_force`` is the absolute force
ceiling: no set-point or force limit may reach it, so no run-time change may move it."""

LIVE_KEYS = tuple(name for name in specs_for(CONTROLLER) if name not in READ_ONLY)
"""Keys applied at once while running, also while enabled, in contact or in a fault.

Validated first (schema rules, cross rules, the gain margin unless
``safety.allow_low_margin``), then applied bumplessly with
:meth:`ForceControlLaw.configure` and :meth:`Supervisor.configure`: the filter value,
integral, command, state, fault, tare bias, counters and timers stay; gains change
as :meth:`ForceControlLaw.set_gains`; a lower ``command.max_velocity`` (or approach
bound) cuts the current command at once (a slow-down); every later command obeys
the rate limit.  ``diagnostics.rate`` rebuilds only the diagnostics timer."""

STATE_CODES = {'disabled': 0, 'approach': 1, 'contact': 2, 'fault': 3}
"""Numeric state in ``/diagnostics`` (``state_code``)."""

ADAPTATION_FIELDS = ('stamp', 'stiffness_estimate', 'gain_scale', 'gain_margin_live',
                     'phase_margin_live', 'uncertainty', 'trusted', 'observer_amplitude',
                     'dither_amplitude')
"""Layout of ``~/adaptation`` ``data``: header stamp of the sample [s] (sec + nanosec 1e-9),
stiffness estimate [N/m], gain scale [-], live gain margin [-], live phase margin [deg],
relative uncertainty of the estimate [-], 1.0 if trusted else 0.0, stability observer's
force amplitude at the phase-crossover frequency [N], dither velocity amplitude [m/s]."""

_MIN_WATCHDOG_PERIOD_NS = 100_000
"""Shortest re-arm of the event-mode watchdog [ns]: a tick due sooner waits 0.1 ms."""

_MARGIN_KEYS = ('pid.kp', 'pid.kd', 'pid.ki', 'plant.robot_time_constant', 'plant.delay',
                'plant.stiffness', 'filter.time_constant', 'design.min_gain_margin')
_PLANT_KEYS = ('plant.robot_time_constant', 'plant.delay', 'plant.stiffness',
               'filter.time_constant')


def check_gain_margin(params, changed, reference=None):
    """
    Refuse gains whose gain margin on the configured plant is below ``design.min_gain_margin``.

    Parameters
    ----------
    params : Mapping
        Candidate parameters (``pid.*``, ``plant.*``, ``filter.time_constant``,
        ``design.min_gain_margin``, ``safety.allow_low_margin``).
    changed : tuple of str
        Keys being changed; nothing is computed unless one of them affects the margin.
    reference : Mapping, optional
        The parameters the node started with.  A run-time change is judged on the candidate
        plant *and* on the start plant, against the larger of the two minimum margins: a
        lower ``plant.stiffness`` (or a shorter delay, time constant, filter) set at run time
        makes the gate stricter, never looser than at start, so it cannot let gains through
        that the start plant would refuse.  A looser gate needs a restart with the new plant
        (or ``safety.allow_low_margin``, the explicit override).

    Raises
    ------
    ParameterError
        Naming the first changed gain (or plant key), unless ``safety.allow_low_margin``.
    """
    if reference is not None and 'design.min_gain_margin' in changed:
        start = reference['design.min_gain_margin']
        if params['design.min_gain_margin'] < start:
            raise ParameterError('design.min_gain_margin', f'must be >= {start:g} at run time '
                                 '(its value at start): restart the node to lower it (got '
                                 f'{params["design.min_gain_margin"]!r})')
    if params['safety.allow_low_margin']:
        return
    relevant = [key for key in changed if key in _MARGIN_KEYS]
    if not relevant:
        return
    gains = gains_from_params(params)
    limit = params['design.min_gain_margin']
    plants = [('this plant', params)]
    if reference is not None:
        limit = max(limit, reference['design.min_gain_margin'])
        if any(params[key] != reference[key] for key in _PLANT_KEYS):
            plants.append(('the plant of the start', reference))
    names = [key for key in relevant if key.startswith('pid.')]
    key = (names or relevant)[0]
    for label, plant_params in plants:
        margins = stability_margins(plant_from_params(plant_params), gains)
        if not margins.gain_margin >= limit:
            raise ParameterError(
                key, f'gain margin {margins.gain_margin:.3g} of kp={params["pid.kp"]:g} '
                f'kd={params["pid.kd"]:g} ki={params["pid.ki"]:g} on {label} '
                f'(stiffness {plant_params["plant.stiffness"]:g} N/m) is below '
                f'design.min_gain_margin {limit:g} (set safety.allow_low_margin to accept it)')


_SCHEDULE_KEYS = ('adapt.mode', 'adapt.reference_stiffness', 'adapt.max_scale',
                  'adapt.min_scale', 'adapt.min_stiffness', 'adapt.max_stiffness', *_MARGIN_KEYS)


def check_schedule_margin(params, changed, reference=None, adaptation=None):
    """
    Refuse adaptation settings that would run the gains below ``design.min_gain_margin``.

    The margin gate (:func:`check_gain_margin`) judges the configured gains on the
    configured plant; the schedule runs them times a scale, and the adaptation knows the
    stiffness under the tool.  Two more rules close the ways around the gate (unless
    ``safety.allow_low_margin``):

    - With ``adapt.mode: schedule`` the highest loop gain the schedule can produce on the
      configured plant is the gains times ``max(adapt.max_scale, K_ref / plant.stiffness)``
      (``adapt.max_scale`` when the estimate is too low, ``K_ref / K_0`` when it is right:
      ``K_hat s = K_ref``).  Those gains must pass the margin gate.
    - At run time, with a published estimate ``K_hat`` stiffer than ``plant.stiffness``:
      the live gain margin the running loop would have after the change,
      ``GM_0 K_0 / (K_hat s)`` with the scale ``s`` the new settings give at ``K_hat``
      (1 outside ``schedule``; the estimate as the new bounds would clamp it), must reach
      ``design.min_gain_margin`` or at least not fall below the live margin now.  This
      refuses leaving ``schedule``, a higher ``adapt.min_scale`` or a lower
      ``adapt.max_stiffness`` on a surface known to need lower gains, and higher gains.

    Parameters
    ----------
    params : Mapping
        Candidate parameters.
    changed : tuple of str
        Keys being changed.
    reference : Mapping, optional
        The parameters the node started with (the larger minimum margin of the two).
    adaptation : forcectl_ros.runtime.adaptation.Adaptation, optional
        The running adaptation (``None`` at start or with ``adapt.mode: off``).

    Raises
    ------
    ParameterError
        Naming the first changed key that matters.
    """
    relevant = [key for key in changed if key in _SCHEDULE_KEYS]
    if params['safety.allow_low_margin'] or not relevant:
        return
    limit = params['design.min_gain_margin']
    if reference is not None:
        limit = max(limit, reference['design.min_gain_margin'])
    mode = params['adapt.mode']
    stiffness = params['plant.stiffness']
    if mode == 'schedule':
        k_ref = params['adapt.reference_stiffness'] or stiffness
        by_reference = k_ref / stiffness
        factor = max(params['adapt.max_scale'], by_reference)
        if factor > 1.0:
            gains = gains_from_params(params).scaled(factor)
            margin = stability_margins(plant_from_params(params), gains).gain_margin
            if not margin >= limit:
                if by_reference >= params['adapt.max_scale']:
                    key, what = 'adapt.reference_stiffness', f'K_ref {k_ref:g} N/m'
                else:
                    key, what = 'adapt.max_scale', f'adapt.max_scale {factor:g}'
                raise ParameterError(key, (
                    f'the schedule would run the gains x{factor:.3g} ({what} on plant.stiffness '
                    f'{stiffness:g} N/m): gain margin {margin:.3g} below design.min_gain_margin '
                    f'{limit:g} (set safety.allow_low_margin to accept it)'))
    if adaptation is None:
        return
    estimate = adaptation.stiffness_estimate
    if not estimate > stiffness:
        return    # softer than configured: the rules above and the gate judged it
    settings = AdaptSettings.from_params(params, mode='monitor' if mode == 'off' else mode)
    scale = 1.0
    if mode == 'schedule':
        seen = min(max(estimate, settings.min_stiffness), settings.max_stiffness)
        scale = min(max(settings.reference_stiffness / seen, settings.min_scale),
                    settings.max_scale)
    live = loop_tables(settings).gain_margin * stiffness / (estimate * scale)
    # "no lower than now" up to rounding: the same gains computed in another order may come
    # out an ulp lower (monitor -> off at 12 498 N/m was refused so in a demo run)
    if live >= limit or live >= adaptation.gain_margin_live() * (1.0 - 1e-12):
        return
    key = relevant[0]
    raise ParameterError(key, (
        f'the running gains would have a live gain margin {live:.3g} at the stiffness '
        f'estimate {estimate:.0f} N/m (gain scale {scale:.3g}), below design.min_gain_margin '
        f'{limit:g} (set safety.allow_low_margin to accept it)'))


ENVELOPE = ('command.max_velocity', 'command.max_acceleration', 'safety.approach_velocity',
            'safety.wrench_timeout', 'safety.max_bad_samples', 'safety.sensor_range',
            'safety.pull_force_limit', 'safety.contact_timeout', 'safety.contact_threshold',
            'safety.oscillation_window', 'safety.oscillation_threshold')
"""Protective bounds a larger value loosens: at run time each may fall, never rise above its
value at start (the envelope the integrator started the node with; a looser one needs a
restart).  ``safety.latch_sensor_timeout`` may be set, not cleared, at run time likewise."""


def check_envelope(params, changed, reference):
    """
    Refuse a run-time change that loosens a protective bound beyond its start value.

    Parameters
    ----------
    params : Mapping
        Candidate parameters.
    changed : tuple of str
        Keys being changed.
    reference : Mapping or None
        The parameters the node started with (``None`` at start: nothing to judge).

    Raises
    ------
    ParameterError
        Naming the first key that would loosen the envelope.
    """
    if reference is None:
        return
    for key in changed:
        if key in ENVELOPE and params[key] > reference[key]:
            raise ParameterError(key, f'must be <= {reference[key]:g} at run time (its value '
                                 'at start; a looser protection needs a restart) '
                                 f'(got {params[key]!r})')
    key = 'safety.latch_sensor_timeout'
    if key in changed and reference[key] and not params[key]:
        raise ParameterError(key, 'was true at start: it cannot be cleared at run time')


class ForceControllerNode(Node):
    """
    Node ``force_controller``.

    Parameters
    ----------
    node_name : str
        Node name (default ``force_controller``).
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``...).

    Raises
    ------
    ForceCtlError
        For invalid parameters at start (the message names the key).
    """

    def __init__(self, node_name=NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._schema = NodeParameters(self, CONTROLLER, read_only=READ_ONLY,
                                      check=self._check, on_change=self._apply)
        p = self._schema.params
        self._gate_reference = p   # the margin gate also judges on the plant of the start
        self._build_core(p)
        self._timer_mode = p['control.mode'] == 'timer'
        self._read_wrench = WrenchReader(p['axis.normal']).read
        self._sign = p['force_sign']
        self._frame_id = p['sensor.frame_id']
        self._writer = TwistWriter(stamped=p['command.stamped'], normal_axis=p['axis.normal'],
                                   tangential_axis=p['axis.tangential'], sign=p['force_sign'],
                                   frame_id=p['command.frame_id'])
        self._ros_clock = self.get_clock()
        self._stamp_epoch_ns = None
        self._have_sample = False
        self._state_msg = Vector3Stamped()
        self._state_msg.header.frame_id = p['sensor.frame_id']
        self._last_state = None
        self._last_fault = None
        self._reset_window()
        self.commands_published = 0
        self.frame_mismatches = 0
        self.unreadable_samples = 0     # wrench messages whose bytes did not read
        self._mismatched_frame = None   # frame of the last sample if it was the wrong one
        self._cmd_pub = self.create_publisher(self._writer.msg_type, 'cmd_vel', COMMAND_QOS)
        self._state_pub = self.create_publisher(Vector3Stamped, '~/state', STATE_QOS)
        self._adapt_pub = self.create_publisher(Float64MultiArray, '~/adaptation', STATE_QOS)
        self._adapt_msg = Float64MultiArray()
        self._adapt_msg.layout.dim = [MultiArrayDimension(
            label=','.join(ADAPTATION_FIELDS), size=len(ADAPTATION_FIELDS),
            stride=len(ADAPTATION_FIELDS))]
        self._adapt_msg.data = [0.0] * len(ADAPTATION_FIELDS)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # qos_overrides./<ns>/wrench.subscription.{depth,history,reliability} may replace
        # SENSOR_QOS at start (-p or --params-file), the standard ROS 2 way.  Raw: the
        # samples are read from their bytes (msgs.WrenchReader), not built as messages.
        self._wrench_sub = self.create_subscription(
            WrenchStamped, 'wrench', self._on_wrench, SENSOR_QOS,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(), raw=True)
        self.create_service(SetBool, '~/enable', self._on_enable)
        self.create_service(Trigger, '~/tare', self._on_tare)
        self.create_service(Trigger, '~/reset', self._on_reset)
        self._identify = IdentifyService(self)   # ~/identify, on a thread of its own
        # Event mode: the watchdog is due safety.wrench_timeout after the newest sample that
        # fed the supervisor's watchdog (Supervisor.watchdog_time: accepted, with a stamp that
        # continues the timeline; a dropped or badly stamped sample feeds nothing). The tick
        # that finds a newer one re-arms the timer for it + timeout (one tick per timeout at
        # any input rate, no per-sample timer call). A tick that finds none trips the
        # supervisor and ticks at control.rate (the zero/retract stream) until fresh samples
        # return. Steady clock: sim time cannot stop the watchdog. Timer mode: control.rate.
        # (Costs measured in docs/benchmarks.md.)
        self._fast_period_ns = int(round(1e9 / p['control.rate']))
        self._tick_fast = self._timer_mode
        self._start_time = time.monotonic()   # until a sample feeds it: counted from start
        self._steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._tick_timer = self.create_timer(
            1.0 / p['control.rate'] if self._timer_mode else p['safety.wrench_timeout'],
            self._on_tick, clock=self._steady_clock)
        self._diag_timer = self.create_timer(1.0 / p['diagnostics.rate'], self._on_diagnostics,
                                             clock=self._steady_clock)
        if p['autostart']:
            self.supervisor.enable(True, time.monotonic())
        self._log_transitions()
        self.get_logger().info(
            f'{self.get_name()} ready: {p["control.mode"]} mode at {p["control.rate"]:g} Hz, '
            f'f_d={p["force_setpoint"]:g} N, kp={p["pid.kp"]:g} kd={p["pid.kd"]:g} '
            f'ki={p["pid.ki"]:g}, normal axis {p["axis.normal"]} (sign {p["force_sign"]:+g}), '
            + ('enabled' if p['autostart'] else 'waiting for ~/enable'))

    # ------------------------------------------------------------- the core
    def _build_core(self, params):
        self.law = ForceControlLaw(ControlLawSettings.from_params(params))
        self.supervisor = Supervisor(self.law, SafetySettings.from_params(params))
        attach(self.supervisor, AdaptSettings.from_params(params))
        self._latest = None

    @property
    def params(self):
        """The node's current parameters (:class:`forcectl_ros.base.params.ParameterSet`)."""
        return self._schema.params

    @property
    def stamp_epoch(self):
        """Header stamp of the first sample [s] (stamps reach the core relative to it)."""
        return None if self._stamp_epoch_ns is None else self._stamp_epoch_ns * 1e-9

    @property
    def state(self):
        """Supervisor state: ``disabled``, ``approach``, ``contact`` or ``fault``."""
        return self.supervisor.state

    # ------------------------------------------------------------ parameters
    def _safety_settings(self, params):
        # The approach travel is capped by max_force / stiffness with the stiffest plant the
        # node has been told of, and counts what the slowest robot it was told of still has
        # to execute: a lower plant.stiffness, delay or time constant at run time never
        # loosens it.
        reference = getattr(self, '_gate_reference', None)
        keys = ('plant.stiffness', 'plant.robot_time_constant', 'plant.delay')
        values = {key: params[key] for key in keys}
        if reference is not None:
            values = {key: max(value, reference[key]) for key, value in values.items()}
        return SafetySettings.from_params(params, stiffness=values['plant.stiffness'],
                                          robot_time_constant=values['plant.robot_time_constant'],
                                          delay=values['plant.delay'])

    def _check(self, params, changed):
        reference = getattr(self, '_gate_reference', None)   # None at start
        check_envelope(params, changed, reference)
        identify = getattr(self, '_identify', None)
        if identify is None or not identify.applying:  # an identified plant is a measurement
            check_gain_margin(params, changed, reference)
            supervisor = getattr(self, 'supervisor', None)
            check_schedule_margin(params, changed, reference,
                                  supervisor.adaptation if supervisor is not None else None)
        # Build the new settings now so that their own checks can refuse the change.
        ControlLawSettings.from_params(params)
        self._safety_settings(params)
        adapt = AdaptSettings.from_params(params)
        if adapt.mode != 'off':
            loop_tables(adapt)   # precomputed here (cached), not in the sample callback

    def _apply(self, params, changed):
        # Bumpless: filter, integral, command, state, fault, tare bias and counters stay.
        law_settings = ControlLawSettings.from_params(params)
        if law_settings != self.law.settings:
            self.law.configure(law_settings)
        safety_settings = self._safety_settings(params)
        if safety_settings != self.supervisor.settings:
            self.supervisor.configure(safety_settings)
        attach(self.supervisor, AdaptSettings.from_params(params))
        self._frame_id = params['sensor.frame_id']
        self._state_msg.header.frame_id = params['sensor.frame_id']
        if self._writer.stamped:
            self._writer.msg.header.frame_id = params['command.frame_id']
        if 'safety.wrench_timeout' in changed and not self._timer_mode and not self._tick_fast:
            self._arm_watchdog(time.monotonic())
        if 'diagnostics.rate' in changed:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(1.0 / params['diagnostics.rate'],
                                                 self._on_diagnostics, clock=self._steady_clock)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{key}={params[key]!r}' for key in changed))

    # ------------------------------------------------------------ the loop
    def _stamp(self, sec, nanosec):
        # Header stamp as seconds since the first stamp (exact integer nanoseconds first, so
        # the interval keeps full precision); None (receive time) for an unset stamp.
        stamp_ns = sec * 1_000_000_000 + nanosec
        if stamp_ns == 0:
            return None
        if self._stamp_epoch_ns is None:
            self._stamp_epoch_ns = stamp_ns
        return (stamp_ns - self._stamp_epoch_ns) / 1e9

    def _watchdog_reference(self):
        fed = self.supervisor.watchdog_time
        return self._start_time if fed is None else fed

    def _arm_watchdog(self, now):
        """Event mode: make the next tick due one timeout after the newest fresh sample."""
        due_ns = (self._watchdog_reference() + self.params['safety.wrench_timeout'] - now) * 1e9
        self._tick_timer.timer_period_ns = max(int(due_ns), _MIN_WATCHDOG_PERIOD_NS)
        self._tick_timer.reset()

    def _on_wrench(self, data):
        start = time.perf_counter_ns()
        receive = time.monotonic()
        self._have_sample = True
        self._window_samples += 1
        sample = self._read_wrench(data)
        if sample is None:
            # Bytes that are no WrenchStamped: a bad sample (NaN force, receive time), which
            # the supervisor drops and counts like any other.
            self.unreadable_samples += 1
            header_stamp = stamp = None
            frame = self._frame_id
            force = math.nan
        else:
            sec, nanosec, frame, force = sample
            force *= self._sign
            header_stamp = (sec, nanosec)     # the answer carries the sample's stamp
            stamp = self._stamp(sec, nanosec)
        if self._frame_id and frame != self._frame_id:
            self.frame_mismatches += 1
            self._mismatched_frame = frame
            command = self.supervisor.fault(
                'frame_mismatch', f'wrench in frame {frame!r}, expected '
                f'{self._frame_id!r}', receive)
        elif self._timer_mode:
            self._latest = (force, stamp, receive, header_stamp)
            return
        else:
            self._mismatched_frame = None
            supervisor = self.supervisor
            command = supervisor.on_sample(force, stamp, receive)
            if command is None:  # dropped sample: the previous command stands
                command = supervisor.current_command()
            elif self._tick_fast and supervisor.watchdog_time == receive:
                self._tick_fast = False  # fresh samples are back after a timeout
                self._arm_watchdog(receive)
        self._publish(command, header_stamp)
        elapsed = time.perf_counter_ns() - start
        self._window_latency_ns += elapsed
        if elapsed > self._window_latency_max_ns:
            self._window_latency_max_ns = elapsed

    def _on_tick(self):
        now = time.monotonic()
        supervisor = self.supervisor
        if self._timer_mode:
            latest = self._latest
            if latest is not None:
                self._latest = None
                self._mismatched_frame = None
                force, stamp, receive, header_stamp = latest
                command = supervisor.on_sample(force, stamp, receive)
                if command is None:
                    command = supervisor.current_command()
                self._publish(command, header_stamp)
                return
        if not self._tick_fast:
            if now - self._watchdog_reference() < self.params['safety.wrench_timeout']:
                self._arm_watchdog(now)  # a fresh sample came since the timer was armed
                return
            # A whole timeout without a message: tick at control.rate until samples return.
            self._tick_fast = True
            self._tick_timer.timer_period_ns = self._fast_period_ns
            self._tick_timer.reset()
        if not self._have_sample:
            return  # before the first sample nothing is published (the robot holds still)
        command = supervisor.on_tick(now)
        if command is None and self._timer_mode and supervisor.enabled:
            command = supervisor.current_command()  # a steady stream at control.rate
        if command is not None:
            self._publish(command, None)

    def _publish(self, command, stamp):
        # stamp: the answered sample's header stamp (sec, nanosec), or None (a watchdog tick,
        # an unreadable sample): then ~/state and ~/adaptation carry the node's clock.
        writer = self._writer
        now_ns = self._ros_clock.now().nanoseconds if writer.stamped or stamp is None else None
        self._cmd_pub.publish(writer.fill(command.normal, command.tangential, now_ns))
        self.commands_published += 1
        law = self.law
        error = law.error
        self._window_error_sq += error * error
        self._window_errors += 1
        # ~/state is for plotting and tests: serialised only while someone listens (a
        # reliable publication per sample is a third of the node's publishing cost).
        if self._state_pub.get_subscription_count():
            state = self._state_msg
            if stamp is None:
                set_stamp(state.header.stamp, now_ns)
            else:
                header_stamp = state.header.stamp
                header_stamp.sec, header_stamp.nanosec = stamp
            vector = state.vector
            vector.x = law.filtered_force
            vector.y = error
            vector.z = command.normal
            self._state_pub.publish(state)
        adapt = self.supervisor.adaptation
        if adapt is not None:
            if self._adapt_pub.get_subscription_count():
                self._publish_adaptation(adapt, stamp, now_ns)
            if adapt.has_events:
                self._log_adaptation(adapt)
        if command.state != self._last_state or command.fault != self._last_fault:
            self._log_transitions()
        if self._identify.busy:
            self._identify.on_sample()

    def _publish_adaptation(self, adapt, stamp, now_ns):
        data = self._adapt_msg.data
        if stamp is None:
            data[0] = (now_ns or 0) * 1e-9
        else:
            data[0] = stamp[0] + stamp[1] * 1e-9
        estimate = adapt.estimator
        data[1] = estimate.value
        data[2] = adapt.gain_scale
        data[3] = adapt.gain_margin_live()
        data[4] = adapt.phase_margin_live()
        data[5] = estimate.uncertainty
        data[6] = 1.0 if estimate.trusted else 0.0
        data[7] = adapt.observer_amplitude
        data[8] = adapt.dither_amplitude
        self._adapt_pub.publish(self._adapt_msg)

    def _log_adaptation(self, adapt):
        logger = self.get_logger()
        warn = False
        for event in adapt.drain_events():
            if event.kind == 'margin_ok':
                logger.info(f'adaptation: {event.message}')
            else:
                warn = True
                logger.warning(f'adaptation: {event.message}')
        if warn:
            self._on_diagnostics()   # the WARN now, not at the next diagnostics tick

    def _log_transitions(self):
        supervisor = self.supervisor
        self._last_state, self._last_fault = supervisor.state, supervisor.fault_name
        logger = self.get_logger()
        for note in supervisor.drain_notes():
            if note.startswith('tare done'):
                logger.info(note)
            else:
                logger.warning(note)
        for change in supervisor.drain_transitions():
            text = f'{change.from_state} -> {change.to_state}: {change.reason}'
            if change.to_state == 'fault':
                logger.error(f'fault {change.fault}: {text}')
            else:
                logger.info(text)

    def destroy_node(self):
        """Stop the ``~/identify`` thread, then destroy the node."""
        identify = getattr(self, '_identify', None)
        if identify is not None:
            identify.close()
        return super().destroy_node()

    # -------------------------------------------------------------- services
    def _on_enable(self, request, response):
        ok, message = self.supervisor.enable(bool(request.data), time.monotonic())
        self._log_transitions()
        response.success = bool(ok)
        response.message = f'{message}; state {self.supervisor.state}'
        return response

    def _on_tare(self, request, response):
        ok, message = self.supervisor.tare_start(self.params['sensor.tare_samples'])
        if not ok:
            self.get_logger().warning(f'tare refused: {message}')
        response.success = bool(ok)
        response.message = message
        return response

    def _on_reset(self, request, response):
        supervisor = self.supervisor
        frame = self._mismatched_frame
        if supervisor.fault_name == 'frame_mismatch' and frame is not None \
                and frame != self._frame_id:
            # The last sample was in the wrong frame too: a reset would fault again at once.
            response.success = False
            response.message = (f'wrench samples still arrive in frame {frame!r}, expected '
                                f'{self._frame_id!r} (sensor.frame_id): fix the driver or the '
                                'parameter, then reset')
            return response
        ok, reason = supervisor.reset(time.monotonic())
        self._log_transitions()
        response.success = bool(ok)
        response.message = reason
        return response

    # ----------------------------------------------------------- diagnostics
    def _reset_window(self):
        self._window_start = time.monotonic()
        self._window_samples = 0
        self._window_error_sq = 0.0
        self._window_errors = 0
        self._window_latency_ns = 0
        self._window_latency_max_ns = 0

    def diagnostic_status(self):
        """Return the ``DiagnosticStatus`` of the last window and start a new window."""
        elapsed = max(time.monotonic() - self._window_start, 1e-9)
        samples = self._window_samples
        rms = (self._window_error_sq / self._window_errors) ** 0.5 if self._window_errors else 0.0
        latency = self._window_latency_ns / samples * 1e-3 if samples else 0.0
        st = self.supervisor.status()
        status = DiagnosticStatus()
        status.name = f'{self.get_name()}: force control'
        status.hardware_id = self._frame_id or self.get_fully_qualified_name()
        adaptation = st.adaptation
        if st.state == 'fault':
            status.level = DiagnosticStatus.ERROR
            status.message = f'fault: {st.fault}: {st.reason}'
        elif adaptation is not None and adaptation.warning:
            status.level = DiagnosticStatus.WARN
            status.message = f'{st.state}: {adaptation.warning}'
        else:
            status.level = DiagnosticStatus.OK
            status.message = st.state
        values = [
            ('state', st.state),
            ('state_code', str(STATE_CODES.get(st.state, -1))),
            ('fault', st.fault),
            ('reason', st.reason),
            ('enabled', str(st.enabled).lower()),
            ('input_rate_hz', f'{samples / elapsed:.1f}'),
            ('filtered_force', f'{st.filtered_force:.6f}'),
            ('force_setpoint', f'{self.law.setpoint:.6f}'),
            ('force_limit', f'{st.force_limit:.6f}'),
            ('command', f'{st.normal:.6f}'),
            ('tangential_command', f'{st.tangential:.6f}'),
            ('error_rms', f'{rms:.6f}'),
            ('error_peak_window', f'{st.error_peak:.6f}'),
            ('latency_mean_us', f'{latency:.1f}'),
            ('latency_max_us', f'{self._window_latency_max_ns * 1e-3:.1f}'),
            ('samples_received', str(st.samples)),
            ('dropped_bad_samples', str(st.dropped_bad)),
            ('dropped_stamp_samples', str(st.dropped_stamp)),
            ('consecutive_bad_samples', str(st.consecutive_bad)),
            ('sensor_timeouts', str(st.timeouts)),
            ('stamp_discontinuities', str(st.discontinuities)),
            ('last_stamp_discontinuity_s', f'{st.last_discontinuity:.6f}'),
            ('stamp_reanchors', str(st.reanchors)),
            ('approach_travel_m', f'{st.approach_travel:.6f}'),
            ('frame_mismatches', str(self.frame_mismatches)),
            ('unreadable_samples', str(self.unreadable_samples)),
            ('commands_published', str(self.commands_published)),
            ('tare_bias', f'{st.bias:.6f}'),
            ('tare_pending', str(st.tare_pending)),
            ('tare_result', st.tare_result),
            ('transitions', str(st.transitions)),
            ('adapt_mode', adaptation.mode if adaptation is not None else 'off'),
        ]
        if adaptation is not None:
            values += [
                ('stiffness_estimate', f'{adaptation.stiffness_estimate:.6g}'),
                ('stiffness_trusted', str(adaptation.trusted).lower()),
                ('stiffness_uncertainty', f'{adaptation.uncertainty:.6g}'),
                ('gain_scale', f'{adaptation.gain_scale:.6g}'),
                ('speed_factor', f'{adaptation.speed_factor:.6g}'),
                ('gain_margin_live', f'{adaptation.gain_margin_live:.6g}'),
                ('phase_margin_live', f'{adaptation.phase_margin_live:.6g}'),
                ('observer_amplitude', f'{adaptation.observer_amplitude:.6g}'),
                ('observer_firings', str(adaptation.observer_firings)),
                ('dither_amplitude', f'{adaptation.dither_amplitude:.6g}'),
                ('dither_ripple', f'{adaptation.dither_ripple:.6g}'),
                ('adaptation_warning', adaptation.warning),
            ]
        status.values = [KeyValue(key=key, value=value) for key, value in values]
        self._reset_window()
        return status

    def _on_diagnostics(self):
        self._log_transitions()
        msg = DiagnosticArray()
        msg.header.stamp = self._ros_clock.now().to_msg()
        msg.status = [self.diagnostic_status()]
        self._diag_pub.publish(msg)


def main(args=None):
    """Run the ``force_controller`` node."""
    return run(ForceControllerNode, args, program='force_controller', events_executor=True,
               scope=CONTROLLER, read_only=READ_ONLY)


if __name__ == '__main__':
    raise SystemExit(main())
