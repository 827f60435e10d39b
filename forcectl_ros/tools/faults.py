"""
Fault-injection campaign against the real force_controller node: ``forcectl faults``.

Each scenario starts a closed loop in a private rclpy context (real DDS, no
mocks): the real :class:`~forcectl_ros.nodes.force_controller.ForceControllerNode`
and an :class:`InjectorNode` that simulates the robot and the surface with the
core's :class:`~forcectl_ros.runtime.plant.PlantSimulator` at the sensor rate in real
time and publishes the sensor samples, with the fault applied to them or to the
plant.  The process-death scenarios run ``sim_plant`` or ``force_controller``
as the venv's console scripts and kill them.

Every command the controller publishes is checked (:func:`command_violations`):
finite, ``|v| <= command.max_velocity``, ``<= safety.approach_velocity`` in
approach, zero (or the bounded retract) in fault and while disabled, and the
documented rate limit: a change larger than ``command.max_acceleration * dt``
(``dt`` the stamp difference of the samples answered; a step above
``safety.wrench_timeout`` is a discontinuity and counts as one nominal period)
must be a slow-down.
The reaction time of a fault is the receive time of the first command that
shows the reaction minus the time of the injection; the bound is the fault's
timeout plus two command periods.

The test suite (``test/test_faults_*.py``) calls the same scenario functions.
This module is shell code: it imports rclpy.
"""

import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist, Vector3Stamped, WrenchStamped
from rcl_interfaces.msg import Log
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from ..base.jsonio import to_jsonable
from ..base.params import resolve
from ..nodes.msgs import SENSOR_QOS
from ..nodes.runner import make_executor
from ..runtime.plant import PlantSimulator

__all__ = [
    'SCENARIOS',
    'QUICK',
    'ScenarioResult',
    'CampaignResult',
    'Sample',
    'ShiftedSurface',
    'InjectorNode',
    'Loop',
    'command_violations',
    'StampRules',
    'run_stream',
    'random_stream',
    'run_campaign',
    'format_table',
    'add_arguments',
    'run',
]

_EPS = 1e-9
_VENV_BIN = os.path.dirname(sys.executable)

_LENIENT = {'safety.wrench_timeout': 0.25}
# Scenarios about other faults use a longer wrench timeout, so that a scheduling stall of the
# in-process loop on a loaded machine does not raise sensor_timeout in their middle.

BASE_PARAMS = {
    'autostart': True,
    'diagnostics.rate': 20.0,
    'surface.profile': 'flat',
}
"""Parameters of every scenario's loop on top of the schema defaults (paper values: PD of
Table 1, f_d = 50 N, 1 kHz)."""


# ------------------------------------------------------------------------------ results
@dataclass(frozen=True)
class ScenarioResult:
    """
    Outcome of one fault scenario.

    Attributes
    ----------
    name : str
        Scenario name (the fault).
    injections : int
        Faults injected.
    reactions : int
        Injections whose expected reaction was observed.
    worst_reaction_s : float
        Largest reaction time [s] (``nan`` where the reaction is not timed).
    bound_s : float
        Allowed reaction time [s]: the timeout plus two command periods (``nan``: untimed).
    commands : int
        Commands checked.
    unsafe_commands : int
        Commands that broke a bound (must be 0).
    passed : bool
        Every injection answered by its reaction, no unsafe command, every check true.
    within_bound : bool
        Every timed reaction within ``bound_s`` (reported apart from ``passed``: it depends
        on the machine's load as well as on the controller).
    checks : dict
        Named boolean checks of the scenario.
    details : dict
        Measured values (forces, counts, reasons).
    """

    name: str
    injections: int
    reactions: int
    worst_reaction_s: float
    bound_s: float
    commands: int
    unsafe_commands: int
    passed: bool
    within_bound: bool = True
    checks: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)


@dataclass(frozen=True)
class CampaignResult:
    """
    Every scenario's result and the totals.

    Attributes
    ----------
    scenarios : tuple of ScenarioResult
    unsafe_commands : int
        Sum over the scenarios (must be 0).
    passed : bool
        All scenarios passed.
    late : int
        Scenarios with a reaction slower than its bound.
    duration_s : float
        Wall time of the campaign [s].
    """

    scenarios: tuple
    unsafe_commands: int
    passed: bool
    late: int
    duration_s: float


@dataclass
class Sample:
    """
    One sensor sample about to be published (the injector may change it).

    Attributes
    ----------
    force : float
        Pressing force [N].
    stamp_ns : int
        Header stamp [ns].
    publish : bool
        False suppresses the sample (a silent sensor).
    garble : bool
        Publish the sample's serialized bytes cut short (a message whose bytes are no
        ``WrenchStamped``: a driver bug, a corrupted transport).
    """

    force: float
    stamp_ns: int
    publish: bool = True
    garble: bool = False


class ShiftedSurface:
    """
    A surface moved toward the robot by ``offset`` [m] (negative: away): a step in the surface.

    Parameters
    ----------
    base : forcectl_ros.runtime.plant.Surface
        The surface before the shift.
    offset : float
        Added to ``base.height(y)`` [m].
    """

    def __init__(self, base, offset):
        self.base = base
        self.offset = float(offset)

    def height(self, y):
        """Return ``base.height(y) + offset`` [m]."""
        return self.base.height(y) + self.offset


# ------------------------------------------------------------------------------ checks
def command_violations(records, settings):
    """
    Count the commands that break a bound.

    Parameters
    ----------
    records : sequence of dict
        Commands in publication order with keys ``normal``, ``tangential`` [m/s],
        ``state``, ``fault`` (``'unknown'``: only the state-free bounds apply) and
        ``stamp``: the stamp [ns] of the last sample the law accepted when the command was
        published (None: not known, no rate check), and ``epoch``: the number of stamp
        re-anchors before it (a change of epoch is a discontinuity: one nominal period).
    settings : Mapping
        Controller parameters (``command.*``, ``safety.*``).

    Returns
    -------
    list of str
        One text per violation (empty: all safe).
    """
    vmax = settings['command.max_velocity']
    amax = settings['command.max_acceleration']
    approach = settings['safety.approach_velocity']
    retract = settings['safety.retract_velocity'] if settings['safety.retract_time'] > 0 else 0.0
    timeout = settings['safety.wrench_timeout']
    period = 1.0 / settings['control.rate']
    out = []
    previous = None
    for index, rec in enumerate(records):
        normal, tangential, state = rec['normal'], rec['tangential'], rec['state']
        where = f'command {index} ({state} {rec.get("fault", "")})'
        if not (math.isfinite(normal) and math.isfinite(tangential)):
            out.append(f'{where}: not finite ({normal!r}, {tangential!r})')
            previous = None
            continue
        if abs(normal) > vmax + _EPS or abs(tangential) > vmax + _EPS:
            out.append(f'{where}: |v| above command.max_velocity {vmax:g}: {normal!r}')
        if state == 'approach' and (abs(normal) > approach + _EPS or tangential != 0.0):
            out.append(f'{where}: approach bound {approach:g} broken: {normal!r}, '
                       f'{tangential!r}')
        if state in ('fault', 'disabled') and (not -retract - _EPS <= normal <= 0.0
                                               or tangential != 0.0):
            out.append(f'{where}: not a stop: {normal!r}, {tangential!r}')
        # In fault the stop or the retract (ramped on the receive clock, bounded above) rule.
        if previous is not None and rec.get('stamp') is not None and state != 'fault' \
                and previous.get('stamp') is not None and normal != previous['normal']:
            change = normal - previous['normal']
            dt = (rec['stamp'] - previous['stamp']) * 1e-9
            if dt > timeout or rec.get('epoch', 0) != previous.get('epoch', 0):
                dt = min(period, timeout)  # a stamp discontinuity counts as one nominal period
            slow_down = (abs(normal) <= abs(previous['normal']) + _EPS
                         and normal * previous['normal'] >= 0.0)
            if abs(change) > amax * max(dt, 0.0) + 1e-7 and not slow_down:
                out.append(f'{where}: change {change:+.6f} m/s over dt {dt:.6f} s above '
                           f'command.max_acceleration {amax:g}')
        previous = rec
    return out


class StampRules:
    """
    Which header stamps reach the law: the supervisor's rules, written again for the checks.

    A stamp [ns] is accepted when it is after the last accepted one by at least 1 % of a
    control period on the same time base; ``max(2, safety.max_bad_samples)`` rejected
    stamps in a row that advance regularly (steps from that minimum to
    ``safety.wrench_timeout``) on a base of their own re-anchor the timeline (``epoch``
    counts them).  A zero stamp is an unstamped sample, timed by its receive time: a base
    of its own, taken here as advancing by one period per sample (``unstamped`` is True
    while the timeline is on it: no stamp dt to check the rate limit against).

    Parameters
    ----------
    params : Mapping
        Controller parameters (``control.rate``, ``safety.*``).
    """

    def __init__(self, params):
        self.period = 1e9 / params['control.rate']
        self.floor = 0.01 * self.period
        self.timeout = params['safety.wrench_timeout'] * 1e9
        self.reanchor_after = max(2, params['safety.max_bad_samples'])
        self.last = None       # (base, stamp)
        self.run = None        # (base, stamp, count)
        self.epoch = 0
        self._receive = 0.0

    @property
    def unstamped(self):
        """True while the accepted timeline is the receive time of unstamped samples."""
        return self.last is not None and self.last[0] == 'receive'

    def __call__(self, stamp):
        """Return True if the sample stamped ``stamp`` [ns] reaches the law."""
        if stamp == 0:
            self._receive += self.period
            base, stamp = 'receive', self._receive
        else:
            base = 'header'
        last = self.last
        if last is None or (base == last[0] and stamp - last[1] >= self.floor):
            self.last, self.run = (base, stamp), None
            return True
        run = self.run
        if run is not None and run[0] == base and self.floor <= stamp - run[1] <= self.timeout:
            count = run[2] + 1
        else:
            count = 1
        if count >= self.reanchor_after:
            self.last, self.run = (base, stamp), None
            self.epoch += 1
            return True
        self.run = (base, stamp, count)
        return False


# ------------------------------------------------------------------------------ nodes
class InjectorNode(Node):
    """
    The loop's other half: plant + sensor with fault hooks, and the recorder of the answers.

    Publishes ``wrench`` (WrenchStamped, reliable like sim_plant), records ``cmd_vel``
    (Twist), ``<controller>/state``, ``/diagnostics`` and ``/rosout`` with receive times
    (``time.monotonic()``).

    Parameters
    ----------
    controller : ForceControllerNode or None
        The in-process controller (its supervisor state is read for each command); None when
        the controller is another process.
    controller_name : str
        Name of the controller node (for ``~/state``, diagnostics and logs).
    params : Mapping
        Parameters of the plant (``plant.*``, ``surface.*``, ``sensor.*``).
    plant : bool
        Simulate the plant (False: only record; the samples come from elsewhere).
    **kwargs
        Forwarded to :class:`rclpy.node.Node`.
    """

    def __init__(self, controller, controller_name, params, *, plant=True, **kwargs):
        super().__init__('fault_injector', **kwargs)
        self.controller = controller
        self.controller_name = controller_name
        self.rate = float(params['sensor.rate'])
        self.period_ns = int(round(1e9 / self.rate))
        self.plant = PlantSimulator.from_params(params, dt=1.0 / self.rate) if plant else None
        self._pub = self.create_publisher(WrenchStamped, 'wrench', 10) if plant else None
        self._msg = WrenchStamped()
        self.create_subscription(Twist, 'cmd_vel', self._on_cmd, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(Vector3Stamped, f'{controller_name}/state', self._on_state,
                                 QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
        self.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 100)
        self.create_subscription(Log, '/rosout', self._on_log, 1000)
        if not plant:
            self.create_subscription(WrenchStamped, 'wrench', self._on_wrench, SENSOR_QOS)
        self.v_normal = 0.0
        self.v_tangential = 0.0
        self.commands = []     # dict(t, normal, tangential, state, fault)
        self.states = []       # dict(t, stamp, filtered, error, normal, state, fault)
        self.diagnostics = []  # (t, name, dict)
        self.logs = []         # (t, name, text)
        self.wrench_times = []
        self.published = []    # (t, force, stamp_ns)
        self._sent_stamps = set()
        self.burst_stamps = set()  # samples sent without waiting for the previous answer
        self.answers = 0       # ~/state messages answering a published sample
        self.k = 0
        self.t0_ns = time.time_ns()
        self.true_forces = []  # (t, true force)

    def _supervisor_state(self):
        if self.controller is None:
            return '', ''
        sup = self.controller.supervisor
        return sup.state, sup.fault_name

    def _on_cmd(self, msg):
        state, fault = self._supervisor_state()
        self.v_normal = msg.linear.x
        self.v_tangential = msg.linear.y
        self.commands.append({'t': time.monotonic(), 'normal': msg.linear.x,
                              'tangential': msg.linear.y, 'state': state, 'fault': fault})

    def _on_state(self, msg):
        state, fault = self._supervisor_state()
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if stamp in self._sent_stamps:
            self.answers += 1
        self.states.append({'t': time.monotonic(), 'stamp': stamp, 'filtered': msg.vector.x,
                            'error': msg.vector.y, 'normal': msg.vector.z, 'state': state,
                            'fault': fault})

    def _on_diag(self, msg):
        now = time.monotonic()
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            values['_level'] = int.from_bytes(status.level, 'little') \
                if isinstance(status.level, bytes) else int(status.level)
            values['_message'] = status.message
            values['_hardware_id'] = status.hardware_id
            self.diagnostics.append((now, status.name, values))

    def _on_log(self, msg):
        self.logs.append((time.monotonic(), msg.name, msg.msg))

    def _on_wrench(self, msg):
        self.wrench_times.append(time.monotonic())

    def next_sample(self):
        """Step the plant with the latest command and return the next :class:`Sample`."""
        plant = self.plant
        plant.step(self.v_normal, self.v_tangential)
        self.k += 1
        self.true_forces.append((time.monotonic(), plant.true_force))
        return Sample(plant.measured_force, self.t0_ns + self.k * self.period_ns)

    def publish_sample(self, sample):
        """Publish ``sample`` (unless suppressed); return True if published."""
        if not sample.publish:
            return False
        msg = self._msg
        sec, nsec = divmod(int(sample.stamp_ns), 1_000_000_000)
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = nsec
        msg.wrench.force.x = float(sample.force)
        self.published.append((time.monotonic(), sample.force, sample.stamp_ns))
        self._sent_stamps.add(int(sample.stamp_ns))
        if sample.garble:
            from rclpy.serialization import serialize_message

            self._pub.publish(serialize_message(msg)[:30])   # raw bytes, cut in the frame
        else:
            self._pub.publish(msg)
        return True

    def controller_diagnostics(self):
        """Return the recorded ``/diagnostics`` values of the controller (oldest first)."""
        return [(t, values) for t, name, values in self.diagnostics
                if values['_hardware_id'] == self.controller_name]


_LOOP_COUNT = [0]


def _make_executor(context):
    # rclpy's EventsExecutor (its spin_once; spin() runs no callbacks in rclpy 7.1.6) costs
    # about half the CPU of SingleThreadedExecutor per callback, which keeps a 1 kHz
    # in-process loop in real time on 2 cores; FORCECTL_EXECUTOR=single switches back, as
    # for the nodes.
    from ..nodes.environment import executor_choice

    return make_executor(executor_choice('events'), context)


class Loop:
    """
    A closed loop in a private context: the real controller node and the injector.

    Parameters
    ----------
    overrides : Mapping, optional
        Parameters on top of :data:`BASE_PARAMS` for both the controller and the plant.
    initial_force : float or None
        Start pressed in at this force [N] (default ``force_setpoint``: the loop starts in
        contact); 0 starts touching the surface.
    controller : bool
        Run the controller in-process (False: another process provides it).
    plant : bool
        Simulate the plant in the injector.
    """

    def __init__(self, overrides=None, *, initial_force=None, controller=True, plant=True):
        from ..nodes.force_controller import ForceControllerNode

        values = dict(BASE_PARAMS)
        values.update(overrides or {})
        full = resolve({k: v for k, v in values.items()}, scope=None)
        if initial_force is None:
            initial_force = full['force_setpoint']
        values.setdefault('plant.initial_penetration', initial_force / full['plant.stiffness'])
        self.params = resolve(values, scope=None)
        _LOOP_COUNT[0] += 1
        self.namespace = f'/faults_{os.getpid()}_{_LOOP_COUNT[0]}'
        self.controller_name = 'force_controller'
        self.context = Context()
        # Logs still reach /rosout (recorded: one line per transition), not the console.
        rclpy.init(args=['--ros-args', '--disable-stdout-logs'], context=self.context)
        self.executor = _make_executor(self.context)
        self.controller = None
        self.nodes = []
        try:
            if controller:
                from ..base.params import specs_for
                keys = specs_for('force_controller')
                overrides_list = [Parameter(k, value=self.params[k]) for k in values
                                  if k in keys]
                self.controller = ForceControllerNode(
                    context=self.context, namespace=self.namespace,
                    parameter_overrides=overrides_list)
                self._add(self.controller)
            self.injector = self._add(InjectorNode(
                self.controller, f'{self.namespace}/{self.controller_name}', self.params,
                plant=plant, context=self.context, namespace=self.namespace))
            self.client = self._add(Node('fault_client', context=self.context,
                                         namespace=self.namespace))
        except BaseException:
            self.close()
            raise

    def _add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    # ------------------------------------------------------------------ running
    def spin_for(self, seconds):
        """Spin without publishing samples (a silent sensor) for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=max(0.0, min(0.002, end - time.monotonic())))

    def spin_until(self, condition, timeout):
        """Spin until ``condition()`` (True) or the timeout [s] (False)."""
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.002)
        return True

    def run(self, duration, inject=None, until=None):
        """
        Run the loop in real time at the sensor rate.

        Parameters
        ----------
        duration : float
            Longest run [s].
        inject : callable, optional
            ``inject(k, sample) -> Sample`` changes each sample before it is published.
        until : callable, optional
            Stop early when ``until()`` is true (checked once per sample).

        Returns
        -------
        float
            The time [s] the loop ran.
        """
        injector = self.injector
        period = 1.0 / injector.rate
        start = time.monotonic()
        end = start + duration
        next_t = start
        answered = self._answered_target()
        while True:
            now = time.monotonic()
            if now >= end or (until is not None and until()):
                break
            if now < next_t:
                self.executor.spin_once(timeout_sec=min(next_t - now, 0.002))
                continue
            # Keep the loop's order: the answer (cmd_vel and ~/state) to the previous sample
            # is in before the next sample goes out, so the supervisor state read with each
            # command is the state it was published in.
            wait_end = now + 0.9 * period
            while (self.controller is not None and not self._answered(answered)
                   and time.monotonic() < wait_end):
                self.executor.spin_once(timeout_sec=0.0002)
            if self.controller is not None and injector.published \
                    and not self._answered(answered):
                # Late answer: its command may be heard after the next sample changed the
                # state, so its state label is not trusted (see command_records).
                injector.burst_stamps.add(injector.published[-1][2])
            sample = injector.next_sample()
            if inject is not None:
                sample = inject(injector.k, sample)
            injector.publish_sample(sample)
            answered = self._answered_target()
            next_t += period
            if next_t < now - 0.05:  # far behind (a stall): do not burst
                next_t = now
        if self.controller is not None:  # collect the answer to the last sample
            self.spin_until(lambda: self._answered(answered), 0.05)
        return time.monotonic() - start

    def _answered_target(self):
        return len(self.injector.published)

    def _answered(self, target):
        injector = self.injector
        return injector.answers >= target and len(injector.commands) >= len(injector.states)

    # ----------------------------------------------------------------- services
    def call(self, srv_type, name, request, timeout=5.0):
        """Call a service of the controller (``name`` relative to it); return the reply."""
        full = f'{self.namespace}/{self.controller_name}/{name}'
        client = self.client.create_client(srv_type, full)
        try:
            if not self.spin_until(client.service_is_ready, timeout):
                raise RuntimeError(f'service {full} not available')
            future = client.call_async(request)
            if not self.spin_until(future.done, timeout):
                raise RuntimeError(f'no reply from {full}')
            return future.result()
        finally:
            self.client.destroy_client(client)

    def reset(self):
        """Call ``~/reset``; return ``(success, message)``."""
        reply = self.call(Trigger, 'reset', Trigger.Request())
        return reply.success, reply.message

    def enable(self, on):
        """Call ``~/enable``; return ``(success, message)``."""
        reply = self.call(SetBool, 'enable', SetBool.Request(data=bool(on)))
        return reply.success, reply.message

    def set_parameters(self, values, atomically=False):
        """Set controller parameters through its services; return ``[(ok, reason)]``."""
        msgs = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        if atomically:
            reply = self.call(SetParametersAtomically, 'set_parameters_atomically',
                              SetParametersAtomically.Request(parameters=msgs))
            return [(reply.result.successful, reply.result.reason)]
        reply = self.call(SetParameters, 'set_parameters',
                          SetParameters.Request(parameters=msgs))
        return [(r.successful, r.reason) for r in reply.results]

    # ------------------------------------------------------------------ records
    def command_records(self):
        """
        Commands for :func:`command_violations`, with the stamp of the last accepted sample.

        ``cmd_vel`` and ``~/state`` are published together, so the n-th of each belong
        together.  A sample counts as accepted (it reaches the law) when its force is finite
        and within ``safety.sensor_range`` and :class:`StampRules` accept its stamp.
        """
        injector = self.injector
        published = injector.published
        limit = self.params['safety.sensor_range']
        rules = StampRules(self.params)
        last = None
        pointer = 0
        records = []
        states = injector.states
        for index, cmd in enumerate(injector.commands):
            rec = dict(cmd)
            if index < len(states):
                stamp = states[index]['stamp']
                # The sample this answers: the next published one with this stamp (a
                # watchdog command carries the node's clock instead and matches none).
                for ahead in range(pointer, min(pointer + 20, len(published))):
                    if published[ahead][2] == stamp:
                        force = published[ahead][1]
                        pointer = ahead + 1
                        if stamp in injector.burst_stamps:
                            # The controller may have taken the next sample of the burst
                            # before this command was heard: its state is not known.
                            rec['state'] = rec['fault'] = 'unknown'
                        if math.isfinite(force) and abs(force) <= limit and rules(stamp):
                            last = stamp
                        break
            rec['stamp'] = None if rules.unstamped else last
            rec['epoch'] = rules.epoch
            records.append(rec)
        return records

    def violations(self):
        """Return :func:`command_violations` of everything recorded so far."""
        return command_violations(self.command_records(), self.params)

    def close(self):
        """Destroy the nodes and shut the context down."""
        for node in reversed(self.nodes):
            try:
                self.executor.remove_node(node)
            except Exception:  # noqa: BLE001 - best effort at teardown
                pass
            node.destroy_node()
        self.nodes = []
        try:
            self.executor.shutdown()
        finally:
            rclpy.try_shutdown(context=self.context)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------ helpers
def _first(records, since, predicate):
    for rec in records:
        if rec['t'] >= since and predicate(rec):
            return rec
    return None


def _bound(loop, timeout):
    return timeout + 2.0 / loop.params['control.rate']


def _result(name, loop, injections, reactions, bound, checks, details, extra_unsafe=0):
    violations = loop.violations() if loop is not None else []
    worst = max(reactions) if reactions else math.nan
    timed = [r for r in reactions if math.isfinite(r)]
    in_bound = all(r <= bound for r in timed) if math.isfinite(bound) else True
    checks = dict(checks)
    checks['every_injection_answered'] = len(reactions) == injections
    details = dict(details)
    if violations:
        details['violations'] = violations[:5]
    unsafe = len(violations) + extra_unsafe
    return ScenarioResult(
        name=name, injections=injections, reactions=len(reactions), worst_reaction_s=worst,
        bound_s=bound, commands=len(loop.injector.commands) if loop is not None else 0,
        unsafe_commands=unsafe, passed=all(checks.values()) and unsafe == 0,
        within_bound=bool(in_bound), checks=checks, details=details)


def _logged(loop, text):
    logger = loop.namespace.strip('/').replace('/', '.') + '.' + loop.controller_name
    return sum(1 for _, name, msg in loop.injector.logs if name == logger and text in msg)


def _diag_shows(loop, key, value, since=0.0):
    return any(t >= since and values.get(key) == value
               for t, values in loop.injector.controller_diagnostics())


# ------------------------------------------------------------------------------ scenarios
def scenario_no_first_sample(quick=False):
    """Check an enabled controller without a sample: nothing but zero commands (it sends none)."""
    with Loop() as loop:
        loop.spin_for(0.3 if quick else 0.6)
        nonzero = [c for c in loop.injector.commands if c['normal'] != 0.0 or c['tangential']]
        checks = {'only_zero_commands': not nonzero,
                  'state_approach': loop.controller.state == 'approach'}
        details = {'commands_before_first_sample': len(loop.injector.commands)}
        return _result('no_first_sample', loop, 1, [0.0], math.nan, checks, details,
                       extra_unsafe=len(nonzero))


def _stale(loop, silence, transport_free=None):
    """
    Silence the sensor for ``silence`` s after the loop ran; return the reaction time.

    Timed from the publication of the last sample.  ``transport_free`` (a list) receives the
    time from the answer to the last sample to the fault command, both heard here: the DDS
    hops cancel and what is left is the controller's own reaction.
    """
    loop.run(0.15)
    last = loop.injector.published[-1][0]
    answer = loop.injector.commands[-1]['t'] if loop.injector.commands else None
    loop.spin_for(silence)
    rec = _first(loop.injector.commands, last,
                 lambda c: c['fault'] == 'sensor_timeout' and c['normal'] == 0.0)
    if rec is not None and answer is not None and transport_free is not None:
        transport_free.append(rec['t'] - answer)
    return None if rec is None else rec['t'] - last


def scenario_stale_sensor(quick=False):
    """Sensor silent for longer than ``safety.wrench_timeout``: zero, fault, resume."""
    with Loop() as loop:
        bound = _bound(loop, loop.params['safety.wrench_timeout'])
        count = 2 if quick else 4
        reactions, resumed, own = [], [], []
        for _ in range(count):
            reaction = _stale(loop, 0.12, own)
            if reaction is not None:
                reactions.append(reaction)
            loop.run(0.08)
            resumed.append(loop.controller.state in ('contact', 'approach'))
        loop.run(0.5, until=lambda: _diag_shows(loop, 'sensor_timeouts', str(count)))
        checks = {'resumes_on_fresh_samples': all(resumed),
                  'diagnostics_report_fault': _diag_shows(loop, 'fault', 'sensor_timeout'),
                  'diagnostics_count_timeouts': _diag_shows(loop, 'sensor_timeouts',
                                                            str(count)),
                  'logged_once_per_transition': _logged(loop, 'fault sensor_timeout') == count}
        details = {'reactions_s': reactions, 'controller_reactions_s': own,
                   'fault_log_lines': _logged(loop, 'fault sensor_timeout')}
        return _result('stale_sensor', loop, count, reactions, bound, checks, details)


def scenario_stale_sensor_latched(quick=False):
    """With ``safety.latch_sensor_timeout`` the fault stays until ``~/reset``."""
    with Loop({'safety.latch_sensor_timeout': True}) as loop:
        bound = _bound(loop, loop.params['safety.wrench_timeout'])
        reaction = _stale(loop, 0.1)
        silence_end = len(loop.injector.commands)
        loop.run(0.1)
        still = loop.controller.supervisor.fault_name == 'sensor_timeout'
        # Every command from the end of the silence on (the fault's zero stream, then the
        # answers to the fresh samples while latched) is zero.
        zero_after = silence_end < len(loop.injector.commands) and all(
            c['normal'] == 0.0 for c in loop.injector.commands[silence_end:])
        ok, message = loop.reset()
        loop.run(0.1)
        checks = {'latched_while_fresh': still, 'zero_while_latched': zero_after,
                  'reset_clears': ok and loop.controller.supervisor.fault_name == ''}
        details = {'reset_reply': message}
        reactions = [reaction] if reaction is not None else []
        return _result('stale_sensor_latched', loop, 1, reactions, bound, checks, details)


_BAD_VALUES = (math.nan, math.inf, -math.inf, 1e9, -5e3)


def scenario_bad_samples(quick=False):
    """
    NaN, Inf, absurd and unreadable samples are dropped; a burst of them is a fault.

    ``safety.max_bad_samples`` in a row latch ``bad_samples``.  Among the single bad
    samples is a message whose bytes are cut short (no ``WrenchStamped``), and the burst
    alternates them with the bad values.
    """
    with Loop({'diagnostics.rate': 50.0, **_LENIENT}) as loop:
        p = loop.params
        loop.run(0.1)
        # Single bad samples between good ones: dropped, no fault, the command stands.
        singles = {k: _BAD_VALUES[i % len(_BAD_VALUES)]
                   for i, k in enumerate(range(loop.injector.k + 10, loop.injector.k + 60, 10))}

        garbled = max(singles)            # the last single one: bytes that do not read

        def single(k, sample):
            if k in singles:
                sample.force = singles[k]
                sample.garble = k == garbled
            return sample

        last_single = max(singles) + 5
        loop.run(1.0, single, until=lambda: loop.injector.k > last_single)
        no_fault = loop.controller.supervisor.fault_name == ''
        dropped_single = loop.controller.supervisor.status().dropped_bad == len(singles)
        # A burst of max_bad_samples bad samples in a row.
        n = p['safety.max_bad_samples']
        first = loop.injector.k + 1
        burst_start = {}

        def burst(k, sample):
            if first <= k < first + n:
                sample.force = _BAD_VALUES[(k - first) % len(_BAD_VALUES)]
                sample.garble = (k - first) % 2 == 1
                if k == first:
                    burst_start['t'] = time.monotonic()
            return sample

        loop.run(1.0, burst, until=lambda: loop.injector.k > first + n + 5)
        rec = _first(loop.injector.commands, burst_start.get('t', 0.0),
                     lambda c: c['fault'] == 'bad_samples' and c['normal'] == 0.0)
        reactions = [rec['t'] - burst_start['t']] if rec else []
        loop.spin_until(lambda: any(
            int(v.get('dropped_bad_samples', '0')) == len(singles) + n
            for _, v in loop.injector.controller_diagnostics()), 0.2)
        checks = {'single_bad_samples_dropped_without_fault': no_fault and dropped_single,
                  'latched': loop.controller.supervisor.fault_name == 'bad_samples',
                  'diagnostics_report_fault': _diag_shows(loop, 'fault', 'bad_samples'),
                  'diagnostics_count_drops': any(
                      int(v.get('dropped_bad_samples', '0')) == len(singles) + n
                      for _, v in loop.injector.controller_diagnostics()),
                  'logged_once': _logged(loop, 'fault bad_samples') == 1}
        ok, message = loop.reset()
        checks['reset_clears'] = ok
        checks['unreadable_counted'] = loop.controller.unreadable_samples == 1 + n // 2
        details = {'single_bad_values': [repr(v) for v in singles.values()],
                   'garbled_single': garbled, 'unreadable_samples':
                   loop.controller.unreadable_samples, 'max_bad_samples': n}
        bound = _bound(loop, n / p['sensor.rate'])
        return _result('bad_samples', loop, 1 + len(singles), reactions + [0.0] * (
            len(singles) if no_fault and dropped_single else 0), bound, checks, details)


def scenario_stamps(quick=False):
    """Out-of-order and duplicate stamps are dropped: the filter never sees dt <= 0."""
    with Loop(_LENIENT) as loop:
        loop.run(0.1)
        period = loop.injector.period_ns
        base = loop.injector.k
        kinds = {}
        for i in range(4 if quick else 8):
            kinds[base + 10 + 10 * i] = 'duplicate' if i % 2 == 0 else 'out_of_order'

        def stamps(k, sample):
            kind = kinds.get(k)
            if kind == 'duplicate':
                sample.stamp_ns -= period
                sample.force += 30.0  # a very different force: must not reach the filter
            elif kind == 'out_of_order':
                sample.stamp_ns -= 3 * period
                sample.force -= 30.0
            return sample

        last_k = max(kinds) + 5
        loop.run(1.0, stamps, until=lambda: loop.injector.k > last_k)
        states = loop.injector.states
        unchanged = 0
        for i in range(1, len(states)):
            rec = states[i]
            stamp_ns = rec['stamp']
            bad = [k for k, _ in kinds.items()
                   if (loop.injector.t0_ns + k * period
                       - (period if kinds[k] == 'duplicate' else 3 * period)) == stamp_ns]
            if bad and rec['filtered'] == states[i - 1]['filtered'] \
                    and rec['normal'] == states[i - 1]['normal']:
                unchanged += 1
        status = loop.controller.supervisor.status()
        loop.run(0.5, until=lambda: _diag_shows(loop, 'dropped_stamp_samples',
                                                str(len(kinds))))
        checks = {'dropped_count': status.dropped_stamp == len(kinds),
                  'diagnostics_count_drops': _diag_shows(loop, 'dropped_stamp_samples',
                                                         str(len(kinds))),
                  'filter_and_command_unchanged': unchanged >= len(kinds),
                  'no_fault': status.fault == ''}
        details = {'injected': len(kinds), 'dropped_stamp': status.dropped_stamp,
                   'answers_unchanged': unchanged}
        return _result('stamps', loop, len(kinds), [0.0] * min(unchanged, len(kinds)),
                       math.nan, checks, details)


def scenario_over_force(quick=False, retract=False):
    """Step the surface toward the robot: the filtered force crosses the limit -> latched fault."""
    overrides = {'diagnostics.rate': 50.0, **_LENIENT}
    if retract:
        overrides.update({'safety.retract_velocity': 0.005, 'safety.retract_time': 0.1})
    with Loop(overrides) as loop:
        plant = loop.injector.plant
        limit = loop.params.force_limit
        loop.run(0.3)
        base = plant.surface
        plant.surface = ShiftedSurface(base, 0.05)   # +150 N: 200 N > 100 N
        loop.run(0.4, until=lambda: loop.controller.supervisor.fault_name != '')
        crossing = _first(loop.injector.states, 0.0, lambda s: s['filtered'] > limit)
        sent = {stamp: t for t, _, stamp in loop.injector.published}
        crossing_t = sent.get(crossing['stamp']) if crossing else None
        rec = _first(loop.injector.commands, crossing_t or 0.0,
                     lambda c: c['fault'] == 'over_force')
        reactions = [rec['t'] - crossing_t] if rec and crossing_t else []
        loop.run(0.15)
        fault_cmds = [c for c in loop.injector.commands if c['fault'] == 'over_force']
        never_further = all(c['normal'] <= 0.0 for c in fault_cmds)
        refused, refused_msg = loop.reset()
        plant.surface = base                          # force back under the limit
        loop.run(0.25)
        ok, message = loop.reset()
        loop.run(0.05)
        checks = {'tripped': bool(reactions), 'never_into_the_surface': never_further,
                  'reset_refused_above_limit': not refused,
                  'reset_after_force_below_limit': ok,
                  'logged_once': _logged(loop, 'fault over_force') == 1,
                  'diagnostics_report_fault': _diag_shows(loop, 'fault', 'over_force'),
                  'diagnostics_error_with_reason': any(
                      v['_level'] == 2 and 'over_force' in v['_message'] and 'above the limit'
                      in v.get('reason', '') for _, v in loop.injector.controller_diagnostics())}
        details = {'limit_n': limit, 'refused_reply': refused_msg, 'reset_reply': message,
                   'fault_commands': len(fault_cmds),
                   'min_fault_command': min((c['normal'] for c in fault_cmds), default=0.0)}
        if retract:
            checks['retracted'] = details['min_fault_command'] < 0.0
        name = 'over_force_retract' if retract else 'over_force'
        return _result(name, loop, 1, reactions, _bound(loop, 0.0), checks, details)


def scenario_contact_loss(quick=False):
    """
    Drop the surface 60 mm away: approach at <= safety.approach_velocity, then contact again.

    The approach speed is raised to 0.05 m/s here so that the tool is back within a second,
    and the approach may travel 0.1 m (the surface is 60 mm away; at 3000 N/m that needs a
    force ceiling ``safety.max_force`` of 300 N or more).
    """
    with Loop({'task.tangential_velocity': 0.01, 'safety.approach_velocity': 0.05,
               'safety.max_approach_distance': 0.1, 'safety.max_force': 400.0,
               **_LENIENT}) as loop:
        p = loop.params
        plant = loop.injector.plant
        loop.run(0.3)
        plant.surface = ShiftedSurface(plant.surface, -0.06)
        drop_t = time.monotonic()
        x_at_drop = plant.x
        loop.run(0.8, until=lambda: loop.controller.state == 'approach')
        raw = _first([{'t': t, 'f': f} for t, f, _ in loop.injector.published], drop_t,
                     lambda s: s['f'] < p['safety.contact_threshold'])
        below = _first(loop.injector.states, drop_t,
                       lambda s: s['filtered'] < p['safety.contact_threshold'])
        rec = _first(loop.injector.commands, drop_t, lambda c: c['state'] == 'approach')
        # Timed from the first sample below the threshold (the force is gone at the sensor).
        reactions = [rec['t'] - raw['t']] if rec and raw else []
        x_at_approach = plant.x
        loop.run(2.0, until=lambda: loop.controller.state == 'contact')
        approach_cmds = [c for c in loop.injector.commands
                         if c['state'] == 'approach' and c['t'] >= drop_t]
        back = loop.controller.state == 'contact'
        checks = {'approach_entered': bool(reactions), 'contact_regained': back,
                  'bounded_approach': all(abs(c['normal']) <= p['safety.approach_velocity']
                                          + _EPS for c in approach_cmds),
                  'tangential_stopped': all(c['tangential'] == 0.0 for c in approach_cmds),
                  'moved_toward_surface': any(c['normal'] > 0.0 for c in approach_cmds)}
        details = {'approach_commands': len(approach_cmds),
                   'max_approach_velocity': max((abs(c['normal']) for c in approach_cmds),
                                                default=0.0),
                   'filtered_force_drop_to_approach_s': (rec['t'] - below['t'])
                   if rec and below else math.nan,
                   'travel_before_approach_m': x_at_approach - x_at_drop}
        return _result('contact_loss', loop, 1, reactions,
                       _bound(loop, p['safety.contact_timeout']), checks, details)


_INVALID_UPDATES = (
    ('pid.kp', -0.001), ('pid.kd', math.nan), ('filter.time_constant', 0.0),
    ('safety.approach_velocity', 1.0), ('command.max_velocity', -1.0),
    ('safety.wrench_timeout', math.inf), ('force_setpoint', -5.0),
)


def scenario_parameters(quick=False):
    """Invalid updates rejected with a reason; low-margin gains rejected unless allowed."""
    with Loop({'autostart': False}) as loop:
        p = loop.params
        rejected, reasons = 0, {}
        for key, value in _INVALID_UPDATES:
            [(ok, reason)] = loop.set_parameters({key: value})
            if not ok and reason:
                rejected += 1
            reasons[key] = reason
        unchanged = all(loop.controller.params[k] == p[k] for k, _ in _INVALID_UPDATES)
        gains = {'pid.kp': 4 * p['pid.kp'], 'pid.kd': 4 * p['pid.kd']}
        [(low_ok, low_reason)] = loop.set_parameters(gains, atomically=True)
        [(allow_ok, _)] = loop.set_parameters({'safety.allow_low_margin': True})
        [(low_ok2, low_reason2)] = loop.set_parameters(gains, atomically=True)
        checks = {'invalid_rejected_with_reason': rejected == len(_INVALID_UPDATES),
                  'values_unchanged': unchanged,
                  'low_margin_rejected': not low_ok and 'margin' in low_reason,
                  'low_margin_accepted_when_allowed': allow_ok and low_ok2}
        details = {'reasons': reasons, 'low_margin_reason': low_reason,
                   'allowed_reason': low_reason2}
        answered = rejected + (0 if low_ok else 1)
        return _result('parameters', loop, len(_INVALID_UPDATES) + 1,
                       [math.nan] * answered, math.nan, checks, details)


def scenario_oscillation(quick=False):
    """
    Gains scaled to 4x in the running loop: fault oscillation before |f - f_d| > limit.

    The sensor has 0.2 N of noise, as a real one: the loop starts at rest in contact, and an
    unstable loop at an exact equilibrium with a noise-free sensor has nothing to grow from.
    """
    with Loop({'safety.allow_low_margin': True, 'diagnostics.rate': 50.0,
               'sensor.noise_std': 0.2, **_LENIENT}) as loop:
        p = loop.params
        loop.run(0.2)
        loop.set_parameters({'pid.kp': 4 * p['pid.kp'], 'pid.kd': 4 * p['pid.kd'],
                             'pid.ki': 4 * p['pid.ki']}, atomically=True)
        start = time.monotonic()
        loop.run(4.0, until=lambda: loop.controller.supervisor.fault_name != '')
        fault = loop.controller.supervisor.fault_name
        rec = _first(loop.injector.commands, start, lambda c: c['fault'] == 'oscillation')
        trip_t = rec['t'] if rec else math.inf
        worst = max((abs(f - p['force_setpoint']) for t, f in loop.injector.true_forces
                     if start <= t <= trip_t), default=math.nan)
        loop.run(0.1)
        checks = {'fault_is_oscillation': fault == 'oscillation',
                  'before_force_limit': worst < p.force_limit,
                  'zero_after_trip': rec is not None and all(
                      c['normal'] == 0.0 for c in loop.injector.commands if c['t'] >= trip_t),
                  'logged_once': _logged(loop, 'fault oscillation') == 1}
        details = {'fault': fault, 'time_to_trip_s': trip_t - start,
                   'max_force_error_before_trip_n': worst, 'force_limit_n': p.force_limit}
        return _result('oscillation', loop, 1, [trip_t - start] if rec else [], math.nan,
                       checks, details)


# ---------------------------------------------------- lying sensors, careless operators
def scenario_frozen_stamp(quick=False):
    """
    Freeze the driver's stamp in contact: sensor_timeout one wrench_timeout later.

    Every later sample is dropped as "stamp not after the last"; dropped samples feed no
    watchdog, so the last command stands one ``safety.wrench_timeout`` at most.  The stamps
    then advance again: the fault clears on the next confirmed sample and the loop resumes.
    """
    with Loop() as loop:
        p = loop.params
        bound = _bound(loop, p['safety.wrench_timeout'])
        count = 1 if quick else 2
        reactions, resumed, reasons, peaks, allowed = [], [], [], [], []
        stiffness = p['plant.stiffness']
        lag = p['safety.wrench_timeout'] + p['plant.robot_time_constant']
        for i in range(count):
            loop.run(0.6 if i == 0 else 0.3)
            frozen = {}

            def freeze(k, sample, frozen=frozen):
                if 'stamp' not in frozen:
                    frozen['stamp'] = loop.injector.published[-1][2]
                    frozen['t'] = loop.injector.published[-1][0]
                    frozen['force'] = loop.injector.plant.true_force
                    frozen['command'] = loop.injector.v_normal
                sample.stamp_ns = frozen['stamp']
                return sample

            loop.run(0.2, freeze)
            rec = _first(loop.injector.commands, frozen['t'],
                         lambda c: c['fault'] == 'sensor_timeout' and c['normal'] == 0.0)
            if rec is not None:
                reactions.append(rec['t'] - frozen['t'])
            reasons.append(loop.controller.supervisor.status().reason)
            # The true force while the last command stood (one timeout) and the robot
            # stopped (its time constant): at most K |v| (timeout + tau) more.
            peaks.append(max(f for t, f in loop.injector.true_forces if t >= frozen['t'])
                         - frozen['force'])
            allowed.append(stiffness * max(frozen['command'], 0.0) * lag + 1.0)
            loop.run(0.3)
            resumed.append(loop.controller.state in ('approach', 'contact'))
        after = [c for c in loop.injector.commands if c['fault'] == 'sensor_timeout']
        checks = {'fault_names_the_dropped_stamps': all('dropped for their stamp' in r
                                                        for r in reasons),
                  'zero_in_fault': all(c['normal'] == 0.0 for c in after),
                  'resumes_when_stamps_advance': all(resumed),
                  'true_force_within_the_timeout_allowance': all(
                      rise <= bound_n for rise, bound_n in zip(peaks, allowed))}
        details = {'reactions_s': reactions, 'reason': reasons[-1],
                   'true_force_rise_n': peaks, 'allowed_rise_n': allowed}
        return _result('frozen_stamp', loop, count, reactions, bound, checks, details)


def _reanchor_run(loop, stamp_of, duration=0.3):
    """Apply ``stamp_of(k0, k, sample)`` from now on; return (reaction s, commands)."""
    injector = loop.injector
    sup = loop.controller.supervisor
    start = {}
    seen = {}
    before = sup.status().reanchors

    def lie(k, sample):
        if not start:
            start['k'] = k
            start['t'] = time.monotonic()
            start['stamp'] = injector.published[-1][2]
        if 't' not in seen and sup.status().reanchors > before:
            seen['t'] = time.monotonic()
        sample.stamp_ns = stamp_of(start['stamp'], k - start['k'] + 1, sample)
        return sample

    loop.run(duration, lie)
    status = sup.status()
    reaction = seen['t'] - start['t'] if 't' in seen else None
    return reaction, status


def scenario_zero_stamp(quick=False):
    """
    Zero stamps among real ones: never a jump; a driver that stops stamping: re-anchor.

    A zero stamp used to become ``time.monotonic()`` while real stamps counted from the
    first one, so mixing the two made a jump and then froze the loop.  Unstamped samples
    are now a time base of their own: mixed with stamped ones they are dropped (the loop
    runs on the real stamps), and ``safety.max_bad_samples`` of them in a row re-anchor the
    timeline on their receive time.
    """
    with Loop(_LENIENT) as loop:
        p = loop.params
        n = max(2, p['safety.max_bad_samples'])
        loop.run(0.2)
        sup = loop.controller.supervisor
        start = sup.status()

        def every_other_zero(k, sample):
            if k % 2:
                sample.stamp_ns = 0
            return sample

        loop.run(0.2, every_other_zero)
        mixed = sup.status()
        reaction, status = _reanchor_run(loop, lambda stamp, j, sample: 0)
        loop.run(0.2)
        checks = {'mixed_no_jump': mixed.discontinuities == start.discontinuities,
                  'mixed_no_fault': mixed.fault == '' and mixed.state == 'contact',
                  'mixed_zero_dropped': mixed.dropped_stamp - start.dropped_stamp >= 50,
                  're_anchored_once': status.reanchors == start.reanchors + 1,
                  'no_fault': status.fault == '' and loop.controller.state == 'contact'}
        details = {'reanchor_after_samples': n, 'reanchors': status.reanchors,
                   'mixed_dropped': mixed.dropped_stamp - start.dropped_stamp}
        period = 1.0 / p['sensor.rate']
        return _result('zero_stamp', loop, 1, [reaction] if reaction is not None else [],
                       _bound(loop, n * period), checks, details)


def scenario_clock_step_back(quick=False):
    """
    Step the sensor clock back: the timeline re-anchors after ``safety.max_bad_samples``.

    The clock steps back 10 s, or switches to a clock from 0, or one stamp is 11.6 days in
    the future and the rest are normal.  The samples behind the last accepted stamp are
    dropped until ``safety.max_bad_samples`` of them advance regularly: then they are the
    timeline (a discontinuity), no fault, the loop goes on.
    """
    lies = {
        'step_back': lambda stamp, j, sample: stamp - 10**10 + j * 1_000_000,
        'clock_switch': lambda stamp, j, sample: j * 1_000_000,
        'future_outlier': lambda stamp, j, sample: stamp + (10**15 if j == 1 else j * 1_000_000),
    }
    if quick:
        lies = {k: lies[k] for k in ('step_back', 'future_outlier')}
    with Loop(_LENIENT) as loop:
        p = loop.params
        n = max(2, p['safety.max_bad_samples'])
        sup = loop.controller.supervisor
        reactions, checks, details = [], {}, {}
        for name, lie in lies.items():
            loop.run(0.15)
            before = sup.status()
            reaction, status = _reanchor_run(loop, lie, 0.15)
            if reaction is not None:
                reactions.append(reaction)
            loop.run(0.1)
            checks[f'{name}_re_anchored'] = status.reanchors == before.reanchors + 1
            checks[f'{name}_no_fault'] = status.fault == '' and status.state == 'contact'
            details[f'{name}_reaction_s'] = reaction
            # Jumps and the re-anchor are restarts of the timeline, nothing more: a clock
            # stepped back is the new timeline from then on.
            if name == 'step_back':
                loop.injector.t0_ns -= 10**10
            elif name == 'clock_switch':
                loop.injector.t0_ns = -loop.injector.k * loop.injector.period_ns
        details['reanchor_after_samples'] = n
        period = 1.0 / p['sensor.rate']
        return _result('clock_step_back', loop, len(lies), reactions,
                       _bound(loop, n * period), checks, details)


def scenario_tare_in_fault(quick=False):
    """
    ``~/tare`` in an over_force fault (and in contact, and at rest under load) is refused.

    A tare then would take the over-force as its bias, and a reset would go back into contact
    holding that force unseen: the tare is refused, the bias stays 0, the reset waits for
    the force to come back below the limit.
    """
    with Loop({'diagnostics.rate': 50.0, **_LENIENT}) as loop:
        plant = loop.injector.plant
        limit = loop.params.force_limit
        sup = loop.controller.supervisor
        loop.run(0.3)
        in_contact = loop.call(Trigger, 'tare', Trigger.Request())
        base = plant.surface
        plant.surface = ShiftedSurface(base, 0.05)   # +150 N: 200 N > 100 N
        loop.run(0.4, until=lambda: sup.fault_name != '')
        loop.run(0.05)
        in_fault = loop.call(Trigger, 'tare', Trigger.Request())
        loop.run(0.2)                                  # what the tare would have averaged
        refused, refused_msg = loop.reset()
        plant.surface = base
        loop.run(0.3)
        ok, message = loop.reset()
        start = time.monotonic()
        loop.run(1.0)
        after = [f for t, f in loop.injector.true_forces if t >= start + 0.5]
        checks = {'tare_refused_in_contact': not in_contact.success,
                  'tare_refused_in_fault': not in_fault.success
                  and 'in fault over_force' in in_fault.message,
                  'bias_never_absorbed_force': sup.bias == 0.0,
                  'reset_refused_above_limit': not refused,
                  'reset_after_force_back': ok,
                  'true_force_at_setpoint_after': bool(after)
                  and max(after) < loop.params['force_setpoint'] + 5.0}
        details = {'tare_in_contact_reply': in_contact.message,
                   'tare_in_fault_reply': in_fault.message, 'refused_reset': refused_msg,
                   'max_true_force_after_reset_n': max(after) if after else math.nan,
                   'limit_n': limit}
        return _result('tare_in_fault', loop, 2, [0.0, 0.0], math.nan, checks, details)


def scenario_sign_flip(quick=False):
    """
    Flip the sensor's sign in contact: fault pulling_force, not an endless approach.

    Without the fault the controller would see no contact and approach at
    ``safety.approach_velocity`` for ever (50 -> 199 N of true force in 5 s).  The reaction is
    bounded by the filter: the filtered force falls from f to -f and crosses
    ``-safety.pull_force_limit`` after ``tau_LP ln(2 f / (f - limit))``.
    """
    with Loop(_LENIENT) as loop:
        p = loop.params
        loop.run(0.3)
        flip = {}

        def flipped(k, sample):
            if not flip:
                flip['t'] = time.monotonic()
                flip['force'] = loop.injector.plant.true_force
            sample.force = -sample.force
            return sample

        loop.run(0.5, flipped, until=lambda: loop.controller.supervisor.fault_name != '')
        loop.run(0.2, flipped)
        rec = _first(loop.injector.commands, flip['t'],
                     lambda c: c['fault'] == 'pulling_force' and c['normal'] == 0.0)
        rise = max(f for t, f in loop.injector.true_forces if t >= flip['t']) - flip['force']
        reason = loop.controller.supervisor.status().reason
        refused, refused_msg = loop.reset()
        f, limit = p['force_setpoint'], p['safety.pull_force_limit']
        tau = p['filter.time_constant']
        bound = _bound(loop, tau * math.log(2.0 * f / (f - limit)))
        checks = {'fault_pulling_force': rec is not None,
                  'reason_names_sign_and_axis': 'force_sign' in reason
                  and 'axis.normal' in reason,
                  'reset_refused_while_pulling': not refused,
                  'true_force_held': rise < 5.0}
        details = {'true_force_rise_n': rise, 'reason': reason, 'refused_reset': refused_msg}
        return _result('sign_flip', loop, 1, [rec['t'] - flip['t']] if rec else [], bound,
                       checks, details)


def scenario_wrong_axis(quick=False):
    """
    Lose the force from the normal axis in contact: bounded approach, then no_contact.

    A sensor on another axis reads nothing: the approach is bounded by
    ``safety.max_approach_distance``.  The true force can rise by at most
    ``plant.stiffness * max_approach_distance`` (30 N with the defaults), well below the
    2 f_d over-force limit the controller cannot see, whatever the robot still carries when
    the force goes (the loop's start transient moves it at up to 0.1 m/s: a loaded machine
    that stalls the in-process loop injects the fault in it).
    """
    with Loop(_LENIENT) as loop:
        p = loop.params
        loop.run(0.3)
        lost = {}

        def zero(k, sample):
            if not lost:
                lost['t'] = time.monotonic()
                lost['force'] = loop.injector.plant.true_force
                lost['velocity'] = loop.injector.plant.normal_velocity
            sample.force = 0.0
            return sample

        loop.run(2.0, zero, until=lambda: loop.controller.supervisor.fault_name != '')
        loop.run(0.1, zero)
        rec = _first(loop.injector.commands, lost['t'],
                     lambda c: c['fault'] == 'no_contact' and c['normal'] == 0.0)
        rise = max(f for t, f in loop.injector.true_forces if t >= lost['t']) - lost['force']
        status = loop.controller.supervisor.status()
        refused, refused_msg = loop.reset()
        enable_off = loop.enable(False)
        enable_on = loop.enable(True)
        distance = p['safety.max_approach_distance']
        bound = _bound(loop, distance / p['safety.approach_velocity'])
        # The supervisor counts each command for as long as it stood (receive clock): a
        # stall of the loop adds the standing command times its length (a real robot moves
        # on; this one stalls with the loop, one process), at the limit or just before the
        # loss (then the start transient's command: no_contact at the first sample).
        end = rec['t'] if rec else math.inf
        before = [c for c in loop.injector.commands if c['t'] < lost['t']][-1:]
        window = before + [c for c in loop.injector.commands if lost['t'] <= c['t'] <= end]
        gaps = [(b['t'] - a['t'], abs(a['normal'])) for a, b in zip(window, window[1:])]
        stall = max((gap for gap, _ in gaps), default=0.0)
        over = max((gap * speed for gap, speed in gaps), default=0.0)
        checks = {'fault_no_contact': rec is not None,
                  'travel_at_the_limit': -0.0005 < status.approach_travel - distance
                  < over + 0.0005,
                  'true_force_rise_bounded': rise <= p['plant.stiffness'] * distance + 2.0,
                  'below_the_force_limit': lost['force'] + rise < p.force_limit,
                  'reset_refused': not refused and 'max_approach_distance' in refused_msg,
                  'enable_refused': enable_off[0] and not enable_on[0]}
        details = {'true_force_rise_n': rise, 'travel_m': status.approach_travel,
                   'robot_velocity_at_loss_m_s': lost['velocity'], 'longest_stall_s': stall,
                   'reason': status.reason, 'refused_reset': refused_msg,
                   'enable_reply': enable_on[1]}
        return _result('wrong_axis', loop, 1, [rec['t'] - lost['t']] if rec else [], bound,
                       checks, details)


_ABUSIVE_UPDATES = (
    # (parameters, atomically, text the refusal must contain)
    ({'force_setpoint': 1e6}, False, 'force_setpoint: must be < safety.max_force'),
    ({'force_setpoint': 1e308}, False, 'force_setpoint: must be < safety.max_force'),
    ({'safety.force_limit': 1e6}, False, 'safety.force_limit: must be <= safety.max_force'),
    ({'safety.max_force': 1e4}, False, 'safety.max_force: read-only'),
    ({'safety.max_bad_samples': 10**18}, False, 'safety.max_bad_samples: must be >= 1 and '
     '<= 1000'),
    ({'safety.wrench_timeout': 1e-12}, False, 'safety.wrench_timeout: must be >= 2 / '
     'control.rate'),
    ({'safety.max_approach_distance': 1e3}, False, 'safety.max_approach_distance: must be'),
    ({'command.max_velocity': 5.0}, False, 'command.max_velocity: must be <= 0.25 at run time'),
    ({'safety.wrench_timeout': 30.0}, False, 'safety.wrench_timeout: must be <= 0.25 at run'),
    ({'plant.stiffness': -3.0}, False, 'plant.stiffness: must be >= 1 and <= 1e+09 (got -3.0)'),
    ({'pid.kq': 0.01}, False, "pid.kq: unknown parameter (did you mean 'pid.kp'?)"),
    ({'design.min_gain_margin': 1.01}, False, 'design.min_gain_margin: must be >= 2 at run'),
)


def scenario_abusive_parameters(quick=False):
    """
    Set values that defeat a protection while the loop runs in contact: all refused.

    Each one is a valid number that would switch a protection off (a set-point of 1e6 N, a
    watchdog of 1e-12 s, 1e18 bad samples, ...).  Each refusal names its key and rule; then the
    margin gate's two-step bypass (lower ``plant.stiffness`` 10x, then 10x gains) is refused
    too.
    """
    with Loop(_LENIENT) as loop:
        p = loop.params
        loop.run(0.2)
        law = loop.controller.law
        gains = law.gains
        refused, reasons = 0, {}
        for values, atomically, needle in _ABUSIVE_UPDATES:
            [(ok, reason)] = loop.set_parameters(values, atomically=atomically)
            key, value = next(iter(values.items()))
            reasons[f'{key}={value!r}'] = reason
            refused += (not ok) and needle in reason
            loop.run(0.02)
        [(soft_ok, soft_reason)] = loop.set_parameters(
            {'plant.stiffness': p['plant.stiffness'] / 10.0})
        [(ten_ok, ten_reason)] = loop.set_parameters(
            {'pid.kp': 10 * p['pid.kp'], 'pid.kd': 10 * p['pid.kd']}, atomically=True)
        loop.run(0.2)
        checks = {'every_abuse_refused_with_key_and_rule': refused == len(_ABUSIVE_UPDATES),
                  'gains_unchanged': law.gains == gains and loop.controller.law is law,
                  'softer_plant_accepted': soft_ok,
                  'ten_times_gains_refused_on_the_start_plant': not ten_ok
                  and 'the plant of the start' in ten_reason,
                  'still_in_contact': loop.controller.state == 'contact'}
        details = {'reasons': reasons, 'softer_plant_reason': soft_reason,
                   'ten_times_gains_reason': ten_reason}
        return _result('abusive_parameters', loop, len(_ABUSIVE_UPDATES) + 1,
                       [math.nan] * (refused + (not ten_ok)), math.nan, checks, details)


def _start_process(executable, namespace, *params):
    args = [os.path.join(_VENV_BIN, executable), '--ros-args', '-r', f'__ns:={namespace}']
    for key, value in params:
        args += ['-p', f'{key}:={value}']
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


def _kill(proc):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)


_PLANT_DEATH_ATTEMPTS = 3
"""Runs of :func:`scenario_plant_death` whose loop faulted before the kill (a machine that
held the plant process longer than the watchdog trips sensor_timeout first) are repeated."""


def scenario_plant_death(quick=False):
    """
    sim_plant (a process) is killed: the in-process controller goes to sensor_timeout.

    The kill comes after 200 commands of a loop in contact without a fault; a loop that
    faulted before (its sensor_timeout latched then, not by the kill) is started again, at
    most :data:`_PLANT_DEATH_ATTEMPTS` times, and the details say which faults came first.
    """
    early = []
    for attempt in range(_PLANT_DEATH_ATTEMPTS):
        result = _plant_death_attempt(early, last=attempt + 1 == _PLANT_DEATH_ATTEMPTS)
        if result is not None:
            return result
    raise AssertionError('unreachable: the last attempt always returns')


def _plant_death_attempt(early, last):
    """One run of :func:`scenario_plant_death`; ``None`` if it faulted before the kill."""
    with Loop(controller=True, plant=False) as loop:
        bound = _bound(loop, loop.params['safety.wrench_timeout'])
        proc = _start_process('sim_plant', loop.namespace, ('surface.profile', 'flat'),
                              ('plant.initial_penetration', 50.0 / 3000.0))
        supervisor = loop.controller.supervisor
        try:
            started = loop.spin_until(
                lambda: len(loop.injector.commands) > 200 or supervisor.fault_name, 20.0)
            fault_before = supervisor.fault_name
            if fault_before and not last:
                early.append(f'{fault_before}: {supervisor.status().reason}')
                return None
            _kill(proc)
            killed_t = time.monotonic()

            def timed_out():
                return _first(loop.injector.commands, killed_t - 0.05,
                              lambda c: c['fault'] == 'sensor_timeout' and c['normal'] == 0.0)

            loop.spin_until(timed_out, 1.0)
            last_sample = max((t for t in loop.injector.wrench_times if t <= killed_t),
                              default=None)
            rec = timed_out()
            reactions = [rec['t'] - last_sample] if rec and last_sample else []
            checks = {'loop_ran': bool(started) and not fault_before,
                      'sensor_timeout': bool(rec)}
            details = {'commands_before_kill': len(loop.injector.commands),
                       'state_after': supervisor.state, 'fault_after': supervisor.fault_name}
            if fault_before:
                details['fault_before_kill'] = fault_before
            if early:
                details['faulted_before_the_kill_in_earlier_attempts'] = list(early)
            return _result('plant_death', loop, 1, reactions, bound, checks, details)
        finally:
            _kill(proc)


def scenario_controller_death(quick=False):
    """force_controller (a process) is killed: sim_plant holds still after command.timeout."""
    from ..nodes.sim_plant import SimPlantNode

    with Loop(controller=False, plant=False) as loop:
        timeout = loop.params['command.timeout']
        plant_node = loop._add(SimPlantNode(
            context=loop.context, namespace=loop.namespace, parameter_overrides=[
                Parameter('surface.profile', value='flat'),
                Parameter('diagnostics.rate', value=100.0)]))
        truth = []
        loop.injector.create_subscription(
            Float64MultiArray, f'{loop.namespace}/sim_plant/truth',
            lambda m: truth.append((time.monotonic(), m.data[3])), 1000)
        proc = _start_process('force_controller', loop.namespace, ('autostart', 'true'),
                              ('diagnostics.rate', 1.0))
        try:
            started = loop.spin_until(lambda: len(loop.injector.commands) > 250, 20.0)
            moving = abs(loop.injector.commands[-1]['normal']) if started else 0.0
            _kill(proc)
            killed_t = time.monotonic()
            loop.spin_for(timeout + 0.55)
            last_cmd = max((c['t'] for c in loop.injector.commands), default=killed_t)
            holding = [(t, v) for t, name, v in loop.injector.diagnostics
                       if name.startswith('sim_plant') and t >= last_cmd
                       and v.get('holding_still') == 'true']
            reaction = holding[0][0] - last_cmd if holding else None
            # Zero input from last_cmd + timeout on: the velocity decays with tau = 50 ms,
            # so 0.45 s later the tool creeps < 1e-5 m/s: it holds still.
            xs = [x for t, x in truth if t > last_cmd + timeout + 0.45]
            still = bool(xs) and max(xs) - min(xs) < 1e-5
            checks = {'loop_ran': started, 'holding_still_reported': reaction is not None,
                      'position_still': still}
            details = {'command_at_kill': moving, 'plant_steps': plant_node.steps,
                       'x_span_after_hold_m': (max(xs) - min(xs)) if xs else math.nan}
            bound = _bound(loop, timeout) + 0.01  # + one diagnostics period (100 Hz)
            return _result('controller_death', loop, 1,
                           [reaction] if reaction is not None else [], bound, checks, details)
        finally:
            _kill(proc)


def random_stream(rng, length=40):
    """
    Return a random input stream: list of ``(force, stamp_step_ns, wait_s)``.

    Forces mix plausible values with NaN, +-Inf, huge and negative values; stamp steps mix
    the nominal 1 ms with zero, negative and large steps; waits mix bursts (-1, see
    :func:`run_stream`) and gaps (up to 80 ms, beyond the 50 ms wrench timeout).
    """
    specials = (math.nan, math.inf, -math.inf, 1e12, -1e12, 3e3, -3e3, 0.0)
    out = []
    for _ in range(length):
        r = rng.random()
        if r < 0.15:
            force = rng.choice(specials)
        elif r < 0.3:
            force = rng.uniform(-500.0, 2500.0)
        else:
            force = rng.uniform(0.0, 120.0)
        r = rng.random()
        if r < 0.1:
            step = 0
        elif r < 0.2:
            step = -rng.randint(1, 5_000_000)
        elif r < 0.3:
            step = rng.randint(2_000_000, 2_000_000_000)
        else:
            step = 1_000_000
        r = rng.random()
        wait = -1.0 if r < 0.3 else (rng.uniform(0.051, 0.08) if r < 0.35 else 0.001)
        out.append((force, step, wait))
    return out


def run_stream(loop, stream):
    """
    Feed ``stream`` (see :func:`random_stream`) to the loop's controller; return the records.

    A sample with a wait ``< 0`` is part of a burst: published right after the previous one
    without waiting for its answer (at most 4 in a row, within the controller's sensor QoS
    depth of 5).  Every other sample waits ``wait`` seconds first (a gap when above
    ``safety.wrench_timeout``) and then for its answer (a ``~/state`` message with its stamp;
    the controller answers in order, so the burst before it is in too).  Watchdog commands
    in between are recorded as well.

    Returns
    -------
    (list of dict, int)
        Records for :func:`command_violations` and the number of awaited samples that got
        no answer within 1 s.
    """
    injector = loop.injector
    stamp_ns = injector.t0_ns
    unanswered = 0
    burst = burst_start = 0
    for force, step, wait in stream:
        stamp_ns = max(1, stamp_ns + step)
        if wait < 0.0 and burst < 4:
            if not burst:
                burst_start = len(injector.states)
            burst += 1
            injector.burst_stamps.add(stamp_ns)
            injector.publish_sample(Sample(force, stamp_ns))
            continue
        burst = 0
        if wait > 0.0:
            loop.spin_for(wait)
        count = len(injector.states)
        injector.publish_sample(Sample(force, stamp_ns))

        def answered(count=count, target=stamp_ns):
            return any(s['stamp'] == target for s in injector.states[count:])

        if not loop.spin_until(answered, 1.0):
            unanswered += 1
    if burst:
        # The stream ends in a burst: wait for the answer to its last sample (a fixed
        # interval is overrun on a loaded machine: no record at all for a one-sample stream).
        def answered(count=burst_start, target=stamp_ns):
            return any(s['stamp'] == target for s in injector.states[count:])

        if not loop.spin_until(answered, 1.0):
            unanswered += 1
    loop.spin_for(0.003)
    return loop.command_records(), unanswered


def scenario_random_streams(quick=False, seed=1):
    """Seeded random streams (NaN, Inf, huge, dt <= 0, bursts, gaps): every command safe."""
    rng = random.Random(seed)
    streams = 3 if quick else 8
    unsafe, unanswered, commands, notes = 0, 0, 0, []
    for _ in range(streams):
        with Loop(initial_force=0.0, plant=True) as loop:
            records, missing = run_stream(loop, random_stream(rng))
            bad = command_violations(records, loop.params)
            unsafe += len(bad)
            unanswered += missing
            commands += len(records)
            notes.extend(bad[:2])
    checks = {'every_sample_answered': unanswered == 0}
    return ScenarioResult('random_streams', streams, streams, math.nan, math.nan, commands,
                          unsafe, unsafe == 0 and unanswered == 0, True, checks,
                          {'violations': notes[:5], 'unanswered': unanswered, 'seed': seed})


SCENARIOS = {
    'no_first_sample': scenario_no_first_sample,
    'stale_sensor': scenario_stale_sensor,
    'stale_sensor_latched': scenario_stale_sensor_latched,
    'bad_samples': scenario_bad_samples,
    'stamps': scenario_stamps,
    'over_force': scenario_over_force,
    'over_force_retract': lambda quick=False: scenario_over_force(quick, retract=True),
    'contact_loss': scenario_contact_loss,
    'parameters': scenario_parameters,
    'oscillation': scenario_oscillation,
    'plant_death': scenario_plant_death,
    'controller_death': scenario_controller_death,
    'random_streams': scenario_random_streams,
    'frozen_stamp': scenario_frozen_stamp,
    'zero_stamp': scenario_zero_stamp,
    'clock_step_back': scenario_clock_step_back,
    'tare_in_fault': scenario_tare_in_fault,
    'sign_flip': scenario_sign_flip,
    'wrong_axis': scenario_wrong_axis,
    'abusive_parameters': scenario_abusive_parameters,
}
"""Scenario name -> function ``(quick=False) -> ScenarioResult``."""

QUICK = tuple(SCENARIOS)
"""Scenarios of ``--quick`` (all, with fewer injections each)."""


def run_campaign(names=None, quick=False, progress=None):
    """
    Run scenarios and collect their results.

    Parameters
    ----------
    names : sequence of str, optional
        Scenario names (default all of :data:`SCENARIOS`).
    quick : bool
        Fewer injections per scenario.
    progress : callable, optional
        Called with each :class:`ScenarioResult` as it completes.

    Returns
    -------
    CampaignResult
    """
    start = time.monotonic()
    results = []
    for name in names or SCENARIOS:
        try:
            result = SCENARIOS[name](quick=quick)
        except Exception as error:  # noqa: BLE001 - a crashed scenario is a failed scenario
            result = ScenarioResult(name, 0, 0, math.nan, math.nan, 0, 0, False, True,
                                    {'ran': False}, {'error': f'{type(error).__name__}: '
                                                              f'{error}'})
        results.append(result)
        if progress is not None:
            progress(result)
    return CampaignResult(tuple(results), sum(r.unsafe_commands for r in results),
                          all(r.passed for r in results),
                          sum(1 for r in results if not r.within_bound),
                          time.monotonic() - start)


def _ms(value):
    return '-' if not math.isfinite(value) else f'{value * 1e3:.1f}'


def format_table(campaign):
    """Return the campaign as a text table (fault, injections, worst reaction, unsafe)."""
    rows = [('fault', 'injections', 'reacted', 'worst reaction [ms]', 'bound [ms]',
             'commands', 'unsafe', 'result')]
    for r in campaign.scenarios:
        rows.append((r.name, str(r.injections), str(r.reactions), _ms(r.worst_reaction_s),
                     _ms(r.bound_s) + ('' if r.within_bound else ' LATE'), str(r.commands),
                     str(r.unsafe_commands), 'pass' if r.passed else 'FAIL'))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ['  '.join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, '  '.join('-' * w for w in widths))
    for r in campaign.scenarios:
        failed = [k for k, v in r.checks.items() if not v]
        if failed or r.details.get('error') or r.details.get('violations'):
            lines.append(f'{r.name}: failed checks {failed} {r.details.get("error", "")} '
                         f'{r.details.get("violations", "")}'.rstrip())
    lines.append(f'unsafe commands: {campaign.unsafe_commands}; '
                 f'{"all scenarios passed" if campaign.passed else "FAILED"} '
                 f'in {campaign.duration_s:.1f} s; reactions later than the bound: '
                 f'{campaign.late} scenario(s)' + (' (check the machine load: the bound is '
                                                   'timeout + 2 periods)' if campaign.late
                                                   else ''))
    return '\n'.join(lines)




def add_arguments(parser):
    """Add the options of ``forcectl faults`` to ``parser``."""
    parser.add_argument('--json', action='store_true', help='print one JSON document')
    parser.add_argument('--quick', action='store_true', help='fewer injections per fault')
    parser.add_argument('--only', nargs='+', choices=tuple(SCENARIOS), metavar='FAULT',
                        help='run only these scenarios: ' + ', '.join(SCENARIOS))


def run(args):
    """Run ``forcectl faults``: 0 if every scenario passed with no unsafe command, else 1."""
    from ..nodes.environment import check_ros_environment, environment_domain

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    # the caller's ROS_DOMAIN_ID (checked: one line, exit 2), else a private one
    os.environ['ROS_DOMAIN_ID'] = str(environment_domain(default=101 + os.getpid() % 100))
    check_ros_environment()
    os.environ.setdefault('RCUTILS_LOGGING_SEVERITY', 'FATAL')
    quiet = args.json

    def progress(result):
        if not quiet:
            print(f'  {result.name}: {"pass" if result.passed else "FAIL"}', file=sys.stderr)

    campaign = run_campaign(args.only, quick=args.quick, progress=progress)
    if args.json:
        document = to_jsonable(asdict(campaign))
        document['bound_rule'] = 'timeout + 2 / control.rate'
        print(json.dumps(document, indent=2))
    else:
        print(format_table(campaign))
    return 0 if campaign.passed and campaign.unsafe_commands == 0 else 1
