"""
``forcectl demo``: the three ROS 2 nodes closing the paper's loop over DDS.

Starts ``sim_plant``, ``force_controller`` and ``design_service`` as separate
processes (each ``--ros-args --params-file <file> -p ...``, in its own process
group, on a private ``ROS_DOMAIN_ID`` with localhost-only discovery), then runs
the phases of :data:`PHASES` from a small rclpy client node in this process:

1. ``approach``: enable the controller (``~/enable``); it approaches the surface from
   a 2 mm gap and holds a low force;
2. ``step``: the set-point to ``force_setpoint`` (parameter service): overshoot and
   2 % settling of the filtered force;
3. ``sine``: a sinusoidal surface (``sim_plant`` ``surface.*`` changed at run time):
   force error amplitude;
4. ``ramp``: a ramp surface, switched in at a zero of the sine: the steady error and
   the force change at the switch (a surface change is continuous under the tool);
5. ``design``: ask ``force_design`` for gains (``design.apply_to: force_controller``
   pushes them) and keep the ramp going: the error with the designed gains;
6. ``identify``: ``~/identify`` measures K, T, tau in contact and applies them,
   ``~/design`` designs on them, the gains are applied
   (:mod:`forcectl_ros.tools.demo_identify`);
7. ``adaptation``: Table 1's PD over a part that is 15 000 N/m in the middle, once per
   ``adapt.mode``: off trips, monitor warns first, schedule rides through
   (:mod:`forcectl_ros.tools.demo_adaptation`; its trips are expected faults).

A real-time run is recorded as a rosbag2 bag in the MCAP storage (``bag/`` in the output
folder: ``wrench``, ``cmd_vel``, ``/force_controller/state``, ``/diagnostics``,
``/sim_plant/truth``), which ``ros2 bag``, Foxglove and PlotJuggler open and
``forcectl identify --bag`` reads (a lockstep loop runs faster than this process could
record it, so ``--lockstep`` records none).

The client records ``~/truth``, ``~/state``, ``/diagnostics`` and
``/parameter_events``.  After the nodes stopped, the whole run is replayed offline
(:func:`offline_twin`: the same law, supervisor and plant from the same start, every
parameter change the nodes announced at the time it was heard), and each phase
compares what it measured over DDS with the same quantity of the replay: one
:class:`~forcectl_ros.tools.demo_phase.Row` per quantity with its tolerance and
verdict; the linear model and the paper's Eq. (6) are shown beside, as further
references.  Every fault the nodes reported on ``/diagnostics`` is listed (a fault
status, or a sensor timeout counted between two statuses) and makes a row fail, except
those a phase declares it raises on purpose (``Phase.expected_faults``).

It prints the rows, writes ``force.png``, ``demo.json`` (rows, faults, the expected faults
apart, facts),
``recording.npz`` (the streams), the nodes' logs and the report into the output
folder, and exits 1 when a phase or a row fails.  It stops its processes on exit, on
Ctrl-C and on SIGTERM; a failure names the process that died and shows its last log
lines.  :mod:`forcectl_ros.tools.demo_phase` says how to add a phase.
"""

import html
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from .demo_identify import CONTROLLER_OVERRIDES, DESIGN_OVERRIDES, IDENTIFY
from .demo_phase import (
    DemoError,
    Phase,
    PhaseContext,
    Recording,
    Row,
    format_rows,
    relative_tolerance,
    rows_html,
)
from .processes import NodeProcess, demo_domain_id, private_environment, ros_value, stop_all
from .processes import executable as _executable

__all__ = ['DemoError', 'DemoTiming', 'NodeProcess', 'stop_all', 'run_demo', 'demo_domain_id',
           'PHASES', 'select_phases', 'node_faults', 'diagnostic_records', 'offline_twin']

_NODES = ('sim_plant', 'force_controller', 'design_service')
_GAP = 0.002                  # initial gap to the surface: the approach [m]
_LOW_FORCE = 10.0             # force held before the set-point step [N]
_SINE_PERIOD = 2.5            # sine period in the demo: lambda = v_y * period [s]


@dataclass(frozen=True)
class DemoTiming:
    """
    Durations of the demo phases in simulated time [s].

    Attributes
    ----------
    settle : float
        Hold at the low force before the step.
    step : float
        Record after the set-point step.
    sine_periods : float
        Sine periods run (the amplitude is read over the last one).
    ramp : float
        Ramp with the configured gains (e_ss averaged over the last second).
    ramp_designed : float
        Ramp after the designed gains are applied.
    average : float
        Window of the ramp error averages, at the end of each ramp phase.
    """

    settle: float = 1.5
    step: float = 2.5
    sine_periods: float = 2.5
    ramp: float = 3.5
    ramp_designed: float = 3.0
    average: float = 1.0

    @classmethod
    def quick(cls):
        """Shorter phases (tests): about 10 s of simulated time."""
        return cls(settle=0.5, step=1.5, sine_periods=2.0, ramp=1.8, ramp_designed=1.2,
                   average=0.5)


class _Recorder:
    """The demo's rclpy client: records ``~/truth`` and ``~/state``, calls services."""

    def __init__(self, context, processes, bag=None, bag_topics=None, *, events=True):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import Vector3Stamped
        from rcl_interfaces.msg import ParameterEvent
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically
        from rclpy.node import Node
        from rclpy.qos import qos_profile_parameter_events
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import SetBool, Trigger

        from ..nodes.msgs import STATE_QOS
        from ..nodes.runner import make_executor

        self.processes = processes
        self.node = Node('forcectl_demo', context=context)
        self.truth = []     # (time, true_force, measured_force, x, y, surface_x, recv)
        self.applied = []   # (stamp, command_normal) of ~/truth: when each command acted
        self.state = []     # (stamp, filtered_force, error, command, recv)
        self.diagnostics = []   # dicts: node, name, level, message, values, receive, sim_time
        self.parameter_events = []   # (receive, node, {name: value}) of changed parameters
        streams = {'/sim_plant/truth': self._on_truth, '/force_controller/state': self._on_state,
                   '/diagnostics': self._on_diagnostics}
        self.bag = None
        if bag is not None:   # the run as a rosbag2 (MCAP) bag
            from .bags import BagRecorder

            # The EventsExecutor cannot pass a raw subscription its message info: the bag
            # is stamped when each callback runs.  The streams this client follows are the
            # bag's taps: one subscription each (two would deliver and call back each of
            # 2 000 messages a second twice on the demo's two cores).
            taps = {topic: callback for topic, callback in streams.items() if topic in bag_topics}
            self.bag = BagRecorder(self.node, bag, bag_topics, arrival_stamps=not events,
                                   taps=taps)
            streams = {topic: callback for topic, callback in streams.items()
                       if topic not in taps}
        kinds = {'/sim_plant/truth': (Float64MultiArray, STATE_QOS),
                 '/force_controller/state': (Vector3Stamped, STATE_QOS),
                 '/diagnostics': (DiagnosticArray, 100)}
        for topic, callback in streams.items():
            kind, qos = kinds[topic]
            self.node.create_subscription(kind, topic, callback, qos)
        self.node.create_subscription(ParameterEvent, '/parameter_events',
                                      self._on_parameter_event, qos_profile_parameter_events)
        self.enable = self.node.create_client(SetBool, '/force_controller/enable')
        self.reset = self.node.create_client(Trigger, '/force_controller/reset')
        self.controller_params = self.node.create_client(
            SetParameters, '/force_controller/set_parameters')
        self.plant_params = self.node.create_client(SetParametersAtomically,
                                                    '/sim_plant/set_parameters_atomically')
        self.design = self.node.create_client(Trigger, '/force_design/design')
        # rclpy's EventsExecutor, as the 1 kHz nodes spin (FORCECTL_EXECUTOR=single: the
        # SingleThreadedExecutor): this recorder takes about 4 000 messages a second (the
        # bag's four 1 kHz topics; ~/truth and ~/state reach it once, as the bag's taps), and
        # with the SingleThreadedExecutor it used 82-87 % of a core on the two-core machine,
        # beside the nodes at about 45 % each: the loop then waited for a core, and the
        # commands reached sim_plant 1.0-1.7 samples late on average. In lockstep the loop
        # outruns this recorder (gaps in ~/truth), so the demo's rows are judged on the
        # real-time run.
        self.executor = make_executor('events' if events else 'single', context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        # spin_once in a loop that close() ends: the executor and the node are torn down
        # only after this thread has left them. Executor.shutdown() from the main thread
        # while spin() still waits here races on the wait set; the demo once died with
        # SIGSEGV that way in a full test run (a node process killed under it).
        from rclpy.executors import ExternalShutdownException

        try:
            while not self._stop.is_set():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, KeyboardInterrupt):
            pass

    def _on_truth(self, msg):
        data = msg.data
        self.truth.append((data[0], data[1], data[2], data[3], data[4], data[5],
                           time.monotonic()))
        if len(data) > 8:
            self.applied.append((data[7], data[8]))

    def _on_parameter_event(self, msg):
        from rclpy.parameter import parameter_value_to_python

        if msg.changed_parameters:
            values = {item.name: parameter_value_to_python(item.value)
                      for item in msg.changed_parameters}
            self.parameter_events.append((time.monotonic(), msg.node.lstrip('/'), values))

    def _on_diagnostics(self, msg):
        self.diagnostics += diagnostic_records(msg, time.monotonic(), self.sim_time())

    def _on_state(self, msg):
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        vector = msg.vector
        self.state.append((stamp, vector.x, vector.y, vector.z, time.monotonic()))

    # ------------------------------------------------------------------ helpers
    def check_processes(self):
        for process in self.processes:
            if not process.alive():
                raise DemoError(process.failure())

    def wait_until(self, condition, timeout, what, poll=0.01):
        deadline = time.monotonic() + timeout
        while not condition():
            self.check_processes()
            if time.monotonic() > deadline:
                raise DemoError(f'timed out after {timeout:g} s waiting for {what}')
            time.sleep(poll)

    def wait_for_services(self, timeout):
        for client in (self.enable, self.controller_params, self.plant_params, self.design):
            self.wait_until(client.service_is_ready, timeout, f'service {client.srv_name}')

    def call(self, client, request, timeout, what):
        future = client.call_async(request)
        self.wait_until(future.done, timeout, what)
        if future.exception() is not None:
            raise DemoError(f'{what} failed: {future.exception()}')
        return future.result()

    def set_parameters(self, client, values, timeout=5.0):
        """
        Set ``values`` through ``client`` (``set_parameters`` or ``set_parameters_atomically``).

        The atomic service applies every value in one change (one surface rebuild, one
        ``/parameter_events`` message); either way a refusal raises :class:`DemoError`.
        """
        from rcl_interfaces.srv import SetParameters, SetParametersAtomically
        from rclpy.parameter import Parameter

        messages = [Parameter(name, value=value).to_parameter_msg()
                    for name, value in values.items()]
        target = client.srv_name.rsplit('/', 1)[0]
        what = f'setting {", ".join(values)} on {target}'
        if client.srv_type is SetParametersAtomically:
            response = self.call(client, SetParametersAtomically.Request(parameters=messages),
                                 timeout, what)
            if not response.result.successful:
                raise DemoError(f'{target} refused {values!r}: {response.result.reason}')
            return
        response = self.call(client, SetParameters.Request(parameters=messages), timeout, what)
        for name, result in zip(values, response.results):
            if not result.successful:
                raise DemoError(f'{target} refused {name}={values[name]!r}: {result.reason}')

    def sim_time(self):
        return self.truth[-1][0] if self.truth else 0.0

    def latest(self):
        return self.truth[-1] if self.truth else None

    def tail(self, seconds):
        """Return the ``~/truth`` samples of the last ``seconds`` of simulated time."""
        truth = self.truth
        if not truth:
            return []
        end = truth[-1][0]
        i = len(truth) - 1
        while i > 0 and truth[i - 1][0] > end - seconds:
            i -= 1
        return truth[i:]

    def wait_settled(self, minimum, longest, window, tolerance, what, near=None):
        """
        Wait ``minimum`` s of simulated time, then until the true force is steady.

        Steady: its peak-to-peak over the last ``window`` s is at most ``tolerance`` N
        (and, with ``near``, its mean within 0.5 N of ``near``: a tool that lost
        contact is steady at 0 N but not settled); give up waiting (and go on) after
        ``longest`` s.  A loop slowed down by a busy machine then still reaches its
        steady state before it is measured.
        """
        start = self.sim_time()

        def settled():
            now = self.sim_time()
            if now < start + minimum:
                return False
            if now >= start + longest:
                return True
            forces = [row[1] for row in self.tail(window)]
            if near is not None and forces and abs(sum(forces) / len(forces) - near) > 0.5:
                return False
            return len(forces) > 10 and max(forces) - min(forces) <= tolerance

        self.wait_until(settled, max(10.0, 6.0 * longest), what)

    def sine_periods_agree(self, zero, wavelength, f_d, tolerance=0.1):
        """Return whether the error amplitudes of the two periods before ``zero`` agree."""
        last, previous = [], []
        for row in reversed(self.truth):
            y = row[4]
            if y < zero - 2.0 * wavelength:
                break
            if y <= zero:
                (last if y > zero - wavelength else previous).append(f_d - row[1])
        if len(last) < 10 or len(previous) < 10:
            return False
        a_last = (max(last) - min(last)) / 2.0
        a_previous = (max(previous) - min(previous)) / 2.0
        return abs(a_last - a_previous) <= tolerance * max(a_last, 1e-9)

    def wait_steady(self, window=1.0, gap=0.02, timeout=10.0):
        """
        Wait until ``~/truth`` has arrived for ``window`` s without a receive gap above ``gap``.

        Right after the client joins, DDS matches its endpoints with the nodes'; one such
        start-up hiccup held the streams 0.34 s (seen in 2 of 8 runs), long enough for a
        ``sensor_timeout`` had the controller been enabled.  Gives up (and goes on) after
        ``timeout`` s.
        """
        deadline = time.monotonic() + timeout

        def steady():
            truth = self.truth
            if not truth or truth[-1][6] - truth[0][6] < window:
                return time.monotonic() > deadline
            last = truth[-1][6]
            i = len(truth) - 1
            while i > 0 and truth[i - 1][6] > last - window:
                if truth[i][6] - truth[i - 1][6] > gap:
                    return time.monotonic() > deadline
                i -= 1
            return True

        self.wait_until(steady, timeout + 5.0, 'steady ~/truth and ~/state streams')

    def wait_sim(self, duration, what):
        start = self.sim_time()
        # Real time or lockstep: simulated time advances at its own pace; allow a slow loop.
        self.wait_until(lambda: self.sim_time() >= start + duration,
                        max(10.0, 6.0 * duration), what)

    def close(self):
        # The spin thread first: the bag's close destroys its subscriptions, and destroying
        # an entity while another thread waits on it in spin_once races in rclpy (the demo
        # died with SIGSEGV in a full test run after a node process was killed under it).
        self._stop.set()
        self._thread.join(timeout=5.0)
        if self.bag is not None:
            self.bag.close()
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def _arrays(recorder):
    truth = np.array(recorder.truth, dtype=float).reshape(-1, 7)
    state = np.array(recorder.state, dtype=float).reshape(-1, 5)
    return truth, state


def _state_time(truth, state):
    """Map controller stamps onto the plant's simulated time (receive-time alignment)."""
    if len(truth) < 2 or len(state) == 0:
        return state[:, 0] - (state[0, 0] if len(state) else 0.0)
    sim_at_receive = np.interp(state[:, 4], truth[:, 6], truth[:, 0])
    offset = float(np.median(state[:, 0] - sim_at_receive))
    return state[:, 0] - offset


_T0 = [time.monotonic()]


def _say(text):
    if text.startswith('demo: '):
        text = f'demo [{time.monotonic() - _T0[0]:5.1f} s]: {text[6:]}'
    sys.stdout.write(text + '\n')
    sys.stdout.flush()


def _fmt(value, digits=4):
    return '-' if value is None else f'{value:.{digits}g}'


# --------------------------------------------------------------------------------------------
# The phases (see demo_phase.py for how to add one)
# --------------------------------------------------------------------------------------------

def _run_approach(ctx):
    from std_srvs.srv import SetBool

    recorder = ctx.recorder
    recorder.wait_until(lambda: len(recorder.truth) > 0, 20.0, 'the first ~/truth sample')
    # force_design offers ~/design once its warm-up design (0.4-2 s of one core) is done:
    # started meanwhile, the loop shared the two cores with it and stalled past the 50 ms
    # watchdog (a sensor_timeout 4.3 s into a make demo run).
    recorder.wait_until(recorder.design.service_is_ready, 30.0, 'force_design ready')
    recorder.wait_steady()
    ctx.say(f'demo: enable the controller (approach from a {_GAP * 1000:g} mm gap, '
            f'hold {_LOW_FORCE:g} N)')
    ctx.mark('approach')
    ctx.facts['start'] = recorder.sim_time()
    response = recorder.call(recorder.enable, SetBool.Request(data=True), 5.0,
                             '/force_controller/enable')
    if not response.success:
        raise DemoError(f'/force_controller/enable refused: {response.message}')
    recorder.wait_until(lambda: recorder.latest()[1] > 0.5 * _LOW_FORCE, 15.0,
                        'contact (true force above half the low set-point)')
    ctx.facts['contact'] = recorder.sim_time()
    ctx.mark(f'hold {_LOW_FORCE:g} N')
    recorder.wait_settled(ctx.timing.settle, 4.0 * ctx.timing.settle, 0.3, 0.02,
                          'the low-force hold', near=_LOW_FORCE)
    ctx.facts['end'] = recorder.sim_time()


def _run_step(ctx):
    recorder = ctx.recorder
    f_d = float(ctx.params['force_setpoint'])
    ctx.say(f'demo: step the set-point {_LOW_FORCE:g} -> {f_d:g} N (parameter service)')
    ctx.mark(f'step to {f_d:g} N')
    ctx.facts['start'] = recorder.sim_time()
    recorder.set_parameters(recorder.controller_params, {'force_setpoint': f_d})
    recorder.wait_sim(ctx.timing.step, 'the step response')
    ctx.facts['end'] = recorder.sim_time()


def _run_sine(ctx):
    recorder = ctx.recorder
    params = ctx.params
    f_d = float(params['force_setpoint'])
    v_y = float(params['task.tangential_velocity'])
    amplitude = float(params['surface.amplitude'])
    wavelength = v_y * _SINE_PERIOD
    start = recorder.latest()[4] + 0.002
    ctx.say(f'demo: sinusoidal surface A = {amplitude:g} m, lambda = {wavelength:g} m '
            f'(omega = {2 * math.pi / _SINE_PERIOD:.3g} rad/s at v_y = {v_y:g} m/s)')
    recorder.set_parameters(recorder.plant_params, {
        'surface.amplitude': amplitude, 'surface.wavelength': float(wavelength),
        'surface.start': float(start), 'surface.profile': 'sine'})
    recorder.wait_until(lambda: recorder.latest()[4] >= start, 10.0,
                        'the tool reaching the sine')
    ctx.mark('sine')
    ctx.facts.update(start=recorder.sim_time(), start_y=start, wavelength=wavelength,
                     amplitude=amplitude)
    periods = max(1, math.ceil(ctx.timing.sine_periods))
    while True:
        zero = start + periods * wavelength   # a zero of the sine, rising
        # Poll fast: the next phase switches the surface at this zero.
        recorder.wait_until(lambda end=zero: recorder.latest()[4] >= end,
                            max(20.0, 6.0 * _SINE_PERIOD), 'the end of a sine period',
                            poll=0.001)
        if periods >= 2 * max(2, math.ceil(ctx.timing.sine_periods)) or \
                recorder.sine_periods_agree(zero, wavelength, f_d):
            break
        periods += 1   # not steady yet (a slow loop on a busy machine): one more period
    ctx.facts.update(periods=periods, zero=zero, end=recorder.sim_time())


def _run_ramp(ctx):
    recorder = ctx.recorder
    params = ctx.params
    slope = float(params['surface.slope'])
    v_y = float(params['task.tangential_velocity'])
    sine = ctx.all_facts.get('sine', {})
    start = sine.get('zero', recorder.latest()[4] + 0.002)
    ctx.say(f'demo: ramp surface slope {slope:g} (M = {slope * v_y:.3g} m/s)')
    ctx.facts['switch_request'] = recorder.sim_time()
    recorder.set_parameters(recorder.plant_params, {
        'surface.slope': slope, 'surface.start': float(start), 'surface.profile': 'ramp'})
    ctx.facts['switch'] = recorder.sim_time()
    ctx.mark('ramp')
    recorder.wait_settled(ctx.timing.ramp, 3.0 * ctx.timing.ramp, ctx.timing.average, 0.05,
                          'the ramp')
    ctx.facts.update(start=ctx.facts['switch'], end=recorder.sim_time())


def _run_design(ctx):
    import json as json_module

    from std_srvs.srv import Trigger

    recorder = ctx.recorder
    ctx.say('demo: ask force_design for gains (apply_to force_controller)')
    started = time.monotonic()
    reply = recorder.call(recorder.design, Trigger.Request(), 60.0, '/force_design/design')
    ctx.facts['latency'] = time.monotonic() - started
    if not reply.success:
        raise DemoError(f'/force_design/design failed: {reply.message}')
    try:
        design = json_module.loads(reply.message)
    except ValueError:
        raise DemoError(f'/force_design/design answered no JSON: {reply.message[:200]}') \
            from None
    applied = design.get('applied') or {}
    if applied and not applied.get('successful', False):
        raise DemoError(f'the designed gains were not applied: {applied.get("reason")}')
    ctx.facts['design'] = design
    ctx.facts['start'] = recorder.sim_time()
    ctx.mark('designed gains')
    ctx.say('demo: designed gains kp={kp:.5g} kd={kd:.5g} ki={ki:.5g} applied'.format(
        **design['gains']))
    if 'ramp' not in ctx.all_facts:   # run on its own: put the ramp under the tool
        recorder.set_parameters(recorder.plant_params, {
            'surface.slope': float(ctx.params['surface.slope']),
            'surface.start': float(recorder.latest()[4]), 'surface.profile': 'ramp'})
    recorder.wait_settled(ctx.timing.ramp_designed, 3.0 * ctx.timing.ramp_designed,
                          ctx.timing.average, 0.05, 'the ramp with the designed gains')
    ctx.facts['end'] = recorder.sim_time()


# --------------------------------------------------------------------------------------------
# The reference: the whole demo replayed offline, then each phase's rows
# --------------------------------------------------------------------------------------------

def offline_twin(params, recording):
    """
    Replay the demo offline: the same law, supervisor and plant, the same parameter changes.

    The run starts at the sample where the controller's first non-zero command went out
    (the enable), from the demo's start state (``_GAP`` off a flat surface, the low
    set-point), supervised like the node, and applies every parameter change the nodes
    announced on ``/parameter_events`` (the set-point step, the surfaces, the designed
    gains, and those of any added phase) at the simulated time it was heard.

    Parameters
    ----------
    params : ParameterSet
        The demo's parameters file (what the controller assumes).
    recording : Recording
        Streams and parameter events of the run.

    Returns
    -------
    (SimulationResult, float) or (None, nan)
        The offline run and the plant time of its first sample [s].
    """
    from ..runtime.simulation import ParameterChange, simulate

    start = recording.facts.get('approach', {}).get('start')
    state, state_t = recording.state, recording.state_time
    if start is None or not len(state):
        return None, math.nan
    moving = np.nonzero((state_t >= start - 0.01) & (state[:, 3] != 0.0))[0]
    end = recording.facts.get('end_time')
    if not moving.size or end is None:
        return None, math.nan
    t0 = float(state_t[moving[0]])
    changes = [ParameterChange(sim_time - t0, node, values)
               for sim_time, node, values in recording.parameter_events
               if node in ('force_controller', 'sim_plant') and sim_time >= t0]
    twin = params.replace(**{'force_setpoint': _LOW_FORCE, 'plant.initial_penetration': -_GAP,
                             'surface.profile': 'flat'})
    return simulate(twin, 'step', end - t0, supervised=True, changes=changes), t0


def _window(recording, start, end):
    """Masks of the ROS truth rows and of the offline samples with ``start < t <= end``."""
    t = recording.truth[:, 0]
    ros = (t > start) & (t <= end)
    offline = recording.offline
    if offline is None:
        return ros, None
    shifted = offline.t + recording.offline_t0
    return ros, (shifted > start + 1e-9) & (shifted <= end + 1e-9)


def _mean_force(recording, start, end):
    ros, offline = _window(recording, start, end)
    measured = float(np.mean(recording.truth[ros, 1])) if np.count_nonzero(ros) > 10 else None
    reference = None
    if offline is not None and np.count_nonzero(offline) > 10:
        reference = float(np.mean(recording.offline.true_force[offline]))
    return measured, reference


_TWIN = 'offline replay of the demo (same law, supervisor, plant, parameter changes; 1 ms)'


def _rows_approach(recording):
    facts = recording.facts.get('approach', {})
    if 'end' not in facts:
        return []
    measured, reference = _mean_force(recording, facts['end'] - 0.2, facts['end'])
    ros, offline = _window(recording, facts['start'], facts['end'])
    peak = float(np.max(recording.truth[ros, 1])) if np.any(ros) else None
    peak_offline = (float(np.max(recording.offline.true_force[offline]))
                    if offline is not None and np.any(offline) else None)
    return [
        Row('approach', f'contact force held at the {_LOW_FORCE:g} N set-point', 'N',
            measured, reference, 0.1, reference_kind=_TWIN,
            others=(('set-point', _LOW_FORCE),)),
        Row('approach', 'peak true force of the touch-down and hold', 'N', peak, peak_offline,
            relative_tolerance(peak_offline, 0.05, 0.3), reference_kind=_TWIN,
            note='the supervisor approaches at safety.approach_velocity until contact'),
    ]


def _step_metrics_from(t, y, start, window, low, size):
    from ..analysis.stepmetrics import step_metrics

    inside = (t >= start) & (t <= start + window)
    if np.count_nonzero(inside) <= 10:
        return None
    return step_metrics(t[inside] - start, y[inside] - low, final=size)


def _rows_step(recording):
    from ..analysis.model import gains_from_params, plant_from_params
    from ..analysis.stepmetrics import step_response_metrics

    facts = recording.facts.get('step', {})
    if 'end' not in facts:
        return []
    params = recording.params
    f_d = float(params['force_setpoint'])
    size = f_d - _LOW_FORCE
    window = recording.timing.step
    state, state_t = recording.state, recording.state_time
    measured = reference = None
    # The step: the first controller sample after the request whose error jumps above half.
    jump = np.nonzero((state_t >= facts['start'] - 0.05) & (state[:, 2] > 0.5 * size))[0]
    if jump.size:
        measured = _step_metrics_from(state_t, state[:, 1], state_t[jump[0]], window,
                                      _LOW_FORCE, size)
    offline = recording.offline
    if offline is not None:
        stepped = np.nonzero(offline.setpoint == f_d)[0]
        if stepped.size:
            reference = _step_metrics_from(offline.t, offline.filtered_force,
                                           offline.t[stepped[0]], window, _LOW_FORCE, size)
    model = step_response_metrics(plant_from_params(params), gains_from_params(params),
                                  setpoint=size, duration=3.0)
    kick = float(params['pid.kd']) * size * float(params['control.rate'])
    limits = (f"command.max_velocity {params['command.max_velocity']:g} m/s, "
              f"max_acceleration {params['command.max_acceleration']:g} m/s^2")
    clipped = kick > float(params['command.max_velocity'])
    why = (f'The PD differentiates the error: the {size:g} N set-point step kicks '
           f'Kd*{size:g} N*rate = {kick:.3g} m/s for one sample. '
           + ('The robot limits (' + limits + ') clip that kick on the nodes and in the '
              "offline replay alike, so neither shows the linear model's overshoot (Table 1 "
              'is the unclipped loop: forcectl simulate --set command.max_velocity=100 --set '
              'command.max_acceleration=1e6)' if clipped else 'It fits within the limits.'))

    def value(metrics, name):
        return None if metrics is None else getattr(metrics, name)

    settling = value(reference, 'settling_time')
    return [
        Row('step', f'overshoot of the filtered force, {_LOW_FORCE:g} -> {f_d:g} N', '%',
            value(measured, 'overshoot_percent'), value(reference, 'overshoot_percent'), 2.0,
            reference_kind=_TWIN,
            others=(('continuous linear model, no limits (Table 1)', model.overshoot_percent),),
            note=why),
        Row('step', '2 % settling time of the filtered force', 's',
            value(measured, 'settling_time'), settling,
            relative_tolerance(settling, 0.05, 0.03), reference_kind=_TWIN,
            others=(('continuous linear model, no limits', model.settling_time),)),
    ]


def _rows_sine(recording):
    from ..analysis.disturbance import (
        sine_force_error_amplitude,
        sine_force_error_amplitude_paper,
    )
    from ..analysis.model import gains_from_params, plant_from_params

    facts = recording.facts.get('sine', {})
    if 'end' not in facts:
        return []
    params = recording.params
    f_d = float(params['force_setpoint'])
    v_y = float(params['task.tangential_velocity'])
    wavelength, amplitude = facts['wavelength'], facts['amplitude']
    zero = facts['zero']

    def amplitude_of(y, force):
        last = (y > zero - wavelength) & (y <= zero)
        return float(np.ptp(f_d - force[last]) / 2.0) if np.count_nonzero(last) > 10 else None

    measured = amplitude_of(recording.truth[:, 4], recording.truth[:, 1])
    offline = recording.offline
    reference = (amplitude_of(offline.y, offline.true_force) if offline is not None else None)
    plant, gains = plant_from_params(params), gains_from_params(params)
    omega = 2.0 * math.pi * v_y / wavelength
    return [Row(
        'sine', f'force error amplitude, last of {facts["periods"]} periods '
        f'(w {omega:.3g} rad/s)', 'N', measured, reference,
        relative_tolerance(reference, 0.05, 0.05), reference_kind=_TWIN,
        others=(('exact linear |K/(1+L(jw))| A', sine_force_error_amplitude(
                    plant, gains, omega, amplitude)),
                ("the paper's Eq. (6) A/(|Gc||G|)", sine_force_error_amplitude_paper(
                    plant, gains, omega, amplitude))))]


def _ramp_row(recording, facts, phase, kp, label):
    params = recording.params
    f_d = float(params['force_setpoint'])
    rate = float(params['surface.slope']) * float(params['task.tangential_velocity'])
    average = recording.timing.average
    measured, reference = _mean_force(recording, facts['end'] - average, facts['end'])
    return Row(phase, f'steady ramp error e = f_d - f, {label}', 'N',
               None if measured is None else f_d - measured,
               None if reference is None else f_d - reference,
               relative_tolerance(reference and f_d - reference, 0.05, 0.02),
               reference_kind=_TWIN,
               others=(('-M/Kp (the limit it tends to)', -rate / kp if kp > 0 else math.inf),),
               note=f'mean over the last {average:g} s of the phase')


def _rows_ramp(recording):
    facts = recording.facts.get('ramp', {})
    if 'end' not in facts:
        return []
    rows = [_ramp_row(recording, facts, 'ramp', float(recording.params['pid.kp']),
                      'configured gains')]
    if 'sine' in recording.facts:
        start, end = facts['switch_request'] - 0.05, facts['switch'] + 0.3
        ros, offline = _window(recording, start, end)

        period = 1.0 / float(recording.params['sensor.rate'])

        def largest_step(time, force, mask):
            # Per sample period: a truth sample the recorder lost (a loaded machine) makes
            # one difference span two periods; that is two samples' change, not a step.
            index = np.nonzero(mask)[0]
            if index.size < 3:
                return None
            span = slice(index[0] - 1, index[-1] + 1)
            periods = np.maximum(1.0, np.round(np.diff(time[span]) / period))
            return float(np.max(np.abs(np.diff(force[span])) / periods))

        measured = largest_step(recording.truth[:, 0], recording.truth[:, 1], ros)
        reference = (largest_step(recording.offline.t, recording.offline.true_force, offline)
                     if offline is not None else None)
        rows.append(Row(
            'ramp', 'largest change of the true force in one sample at the sine -> ramp '
            'switch', 'N', measured, reference, relative_tolerance(reference, 0.5, 0.1),
            rule='at_most', reference_kind=_TWIN,
            note='sim_plant (and the replay) shift a new surface profile to the height '
                 'under the tool (surface_offset), so a profile change makes no force step; '
                 'per sample period (a recorded sample lost spans two)'))
    return rows


def _rows_design(recording):
    from ..design.documents import design_summary

    facts = recording.facts.get('design', {})
    if 'design' not in facts:
        return []
    design = facts['design']
    offline = design_summary(recording.params)
    rows = [Row('design', 'v_max of the designed gains (force_design over DDS vs offline)',
                'm/s', design.get('v_max'), offline['v_max'],
                relative_tolerance(offline['v_max'], 1e-9),
                reference_kind='forcectl design with the same parameters (same core)',
                others=(('kp over DDS', design['gains']['kp']),
                        ('kp offline', offline['gains']['kp'])),
                note=f"the service answered in {facts['latency']:.2f} s")]
    if 'end' in facts:
        kp = float(design['gains']['kp'])
        rows.append(_ramp_row(recording, facts, 'design', kp, f'designed gains (kp {kp:.4g})'))
    return rows


# --------------------------------------------------------------------------------------------
# Faults the nodes raised, from /diagnostics
# --------------------------------------------------------------------------------------------

def diagnostic_records(msg, receive, sim_time):
    """
    Return the statuses of a ``DiagnosticArray`` as plain dicts (what :func:`node_faults` reads).

    Parameters
    ----------
    msg : diagnostic_msgs.msg.DiagnosticArray
    receive : float
        Receive time [s] (steady clock).
    sim_time : float
        The plant's simulated time when it was heard [s].

    Returns
    -------
    list of dict
        ``node`` (hardware id or name), ``name``, ``level`` (0 OK, 1 WARN, 2 ERROR,
        3 STALE), ``message``, ``values`` (key -> text), ``receive``, ``sim_time``.
    """
    records = []
    for status in msg.status:
        level = status.level
        records.append({
            'node': status.hardware_id or status.name, 'name': status.name,
            'level': level[0] if isinstance(level, (bytes, bytearray)) else int(level),
            'message': status.message,
            'values': {value.key: value.value for value in status.values},
            'receive': receive, 'sim_time': sim_time})
    return records


def node_faults(diagnostics):
    """
    Return every fault and warning the nodes reported on ``/diagnostics``.

    Parameters
    ----------
    diagnostics : list of dict
        The statuses heard, oldest first (:func:`diagnostic_records`).

    Returns
    -------
    (list of dict, list of dict)
        Faults (``node``, ``fault``, ``reason``, ``count``, ``sim_time`` first seen,
        ``last_time``) and warnings (``node``, ``message``, ``sim_time``).  A fault is
        a status at level ERROR (counted once until it clears) or a rise of a node's
        ``sensor_timeouts`` counter (a sensor timeout that tripped and cleared between
        two statuses is counted too).  Consecutive reports of the same fault on the
        same node are one entry with their count.
    """
    faults, warnings = [], []
    active = {}
    timeouts = {}
    for status in diagnostics:
        node, values, level = status['node'], status['values'], status['level']
        rise = 0
        if 'sensor_timeouts' in values:
            try:
                count = int(values['sensor_timeouts'])
            except ValueError:
                count = timeouts.get(node, 0)
            rise = max(0, count - timeouts.get(node, 0))
            timeouts[node] = count
        found = []
        if level >= 2:
            key = (values.get('fault', '') or 'error', values.get('reason', '') or
                   status['message'])
            new = active.get(node) != key
            active[node] = key
            count = max(int(new), rise) if key[0] == 'sensor_timeout' else int(new)
            if count:
                found.append((key[0], key[1], count))
            if key[0] != 'sensor_timeout' and rise:
                found.append(('sensor_timeout', 'tripped and cleared between two statuses',
                              rise))
        else:
            active.pop(node, None)
            if rise:
                found.append(('sensor_timeout', 'tripped and cleared between two statuses',
                              rise))
            if level == 1 and (not warnings or warnings[-1]['node'] != node
                               or warnings[-1]['message'] != status['message']):
                warnings.append({'node': node, 'message': status['message'],
                                 'sim_time': status['sim_time']})
        for fault, reason, count in found:
            last = faults[-1] if faults else None
            if last is not None and last['node'] == node and last['fault'] == fault:
                last['count'] += count
                last['last_time'] = status['sim_time']
                if last['reason'].startswith('tripped and cleared') and \
                        not reason.startswith('tripped and cleared'):
                    last['reason'] = reason
            else:
                faults.append({'node': node, 'fault': fault, 'reason': reason,
                               'count': count, 'sim_time': status['sim_time'],
                               'last_time': status['sim_time']})
    return faults, warnings


def _fault_text(fault):
    times = (f"at {fault['sim_time']:.3f} s" if fault['count'] == 1 else
             f"{fault['count']} times from {fault['sim_time']:.3f} to {fault['last_time']:.3f} s")
    return f"{fault['fault']} on {fault['node']} {times}: {fault['reason']}"


def _split_faults(recording, phases=()):
    """Return the nodes' faults as (unexpected, expected: inside a phase's trip windows)."""
    faults, _ = node_faults(recording.diagnostics)
    windows = [window for phase in phases if phase.expected_faults is not None
               for window in phase.expected_faults(recording)]
    expected = [fault for fault in faults
                if any(start <= fault['sim_time'] <= end for start, end in windows)]
    return [fault for fault in faults if fault not in expected], expected


def _plant_stall(recording):
    """``(seconds, simulated time)`` of sim_plant's most late tick (its /diagnostics), or None."""
    for status in reversed(recording.diagnostics):
        values = status['values']
        if status['node'].endswith('sim_plant') and 'largest_catch_up' in values:
            try:
                return float(values['largest_catch_up']), float(values['largest_catch_up_at'])
            except ValueError:
                return None
    return None


def _sensor_stall(recording, faults):
    """
    ``{'late_s', 'sim_time'}`` when a sensor_timeout came while sim_plant's own timer was held.

    A tick later than the watchdog, ending within 1 s of a sensor_timeout: the machine stopped
    the simulated sensor (no sample published meanwhile), the controller reacted as it must.
    ``None`` otherwise.
    """
    stall = _plant_stall(recording)
    timeout = _demo_watchdog(False, recording.params['safety.wrench_timeout'])
    if stall is None or stall[0] < timeout:
        return None
    late, at = stall
    if not any(fault['fault'] == 'sensor_timeout' and abs(fault['sim_time'] - at) <= 1.0
               for fault in faults):
        return None
    return {'late_s': late, 'sim_time': at}


def _stall_text(recording, faults):
    stall = _sensor_stall(recording, faults)
    if stall is None:
        return ''
    return (f"; sim_plant's own timer ran {stall['late_s']:.3f} s late (the tick ending at "
            f"{stall['sim_time']:.3f} s of simulated time caught up at once and published only "
            'its last few steps): this machine held the simulated sensor, the controller '
            'reacted as it must')


def _fault_rows(recording, phases=()):
    faults, expected = _split_faults(recording, phases)
    heard = len(recording.diagnostics)
    listing = '; '.join(_fault_text(fault) for fault in faults) + _stall_text(recording, faults)
    if expected:
        listing += ('; ' if listing else '') + 'expected (a phase trips on purpose): ' + \
            '; '.join(_fault_text(fault) for fault in expected)
    return [Row('all', 'faults raised by the nodes (/diagnostics)', '',
                float(sum(f['count'] for f in faults)) if heard else None, 0.0, 0.0,
                rule='at_most', reference_kind='none expected in this scenario',
                note=(listing or f'none in {heard} statuses heard'))]


_DEMO_WATCHDOG = 0.25   # safety.wrench_timeout of the demo's controller, at least [s]


def _demo_watchdog(lockstep, configured):
    """
    Return the demo controller's ``safety.wrench_timeout`` [s].

    At least ``_DEMO_WATCHDOG``; with a lockstep plant at least
    :func:`~forcectl_ros.nodes.sim_plant.lockstep_wrench_timeout` (a lockstep plant steps on
    every command, so a watchdog command would step it once more: a sample of delay for good).
    """
    timeout = max(_DEMO_WATCHDOG, float(configured))
    if lockstep:
        from ..nodes.sim_plant import lockstep_wrench_timeout

        timeout = lockstep_wrench_timeout(timeout)
    return timeout

from .demo_adaptation import ADAPTATION, RETRACT_OVERRIDES  # noqa: E402 (a phase of its own module)

APPROACH = Phase('approach', 'enable, approach from a gap, hold a low force', _run_approach,
                 _rows_approach)
STEP = Phase('step', 'set-point step to force_setpoint', _run_step, _rows_step)
SINE = Phase('sine', 'sinusoidal surface', _run_sine, _rows_sine)
RAMP = Phase('ramp', 'ramp surface, switched in at a zero of the sine', _run_ramp, _rows_ramp)
DESIGN = Phase('design', 'force_design gains applied, ramp with them', _run_design,
               _rows_design)

PHASES = [APPROACH, STEP, SINE, RAMP, DESIGN, IDENTIFY, ADAPTATION]
"""The demo's phases in order (``approach`` always runs first).  Append a :class:`Phase`
to add one."""


def select_phases(names):
    """
    Return the phases to run for ``--phases NAME ...`` (``None``: all), in :data:`PHASES` order.

    Raises
    ------
    ParameterError
        For an unknown name (one line naming ``--phases``).
    """
    from ..base.errors import ParameterError

    if not names:
        return list(PHASES)
    known = {phase.name for phase in PHASES}
    for name in names:
        if name not in known:
            raise ParameterError('--phases', f'unknown phase {name!r} (one of '
                                 f'{", ".join(phase.name for phase in PHASES)})')
    return [phase for phase in PHASES if phase.name in names or phase is APPROACH]


def _plot(path, truth, state_t, state, marks, end_time):
    from . import plots

    begin = max(0.0, marks[0][1] - 0.5) if marks else truth[0, 0]
    truth = truth[truth[:, 0] >= begin]
    t = truth[:, 0]
    series = [('true contact force (sim_plant ~/truth)', truth[:, 1])]
    phases = []
    for index, (label, start) in enumerate(marks):
        stop = marks[index + 1][1] if index + 1 < len(marks) else end_time
        phases.append((label, start, stop))
    filtered = np.interp(t, state_t, state[:, 1]) if len(state) else np.full_like(t, np.nan)
    setpoint = np.interp(t, state_t, state[:, 1] + state[:, 2]) if len(state) else None
    series.append(('filtered force (force_controller ~/state)', filtered))
    if setpoint is not None:
        series.append(('set-point f_d', setpoint))
    error = setpoint - truth[:, 1] if setpoint is not None else None
    figure = plots.force_trace_figure(
        t, series, phases=phases, title='forcectl demo: force over DDS (three nodes)',
        error=('e = f_d - f (true force)', error) if error is not None else None,
        error_limit=6.0)
    figure.axes[-1].set_xlabel('simulated time of sim_plant [s]')
    plots.save_figure(figure, path)


def _hold_signals():
    """Ignore SIGINT/SIGTERM (main thread only); return the function that restores them."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    saved = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore():
        for sig, handler in saved.items():
            signal.signal(sig, handler)
    return restore


def _plant_overrides(params_file, items):
    """
    Check ``--plant-set KEY=VALUE`` (sim_plant keys only); return the ROS ``-p`` rules.

    The values are validated on top of the parameters file, so the plant runs with what
    the schema accepts; the controller, the design service and every offline reference
    keep the file's values (a plant that differs from what the controller assumes).
    """
    from ..base.errors import ParameterError
    from ..base.params import PLANT, load_parameters, parse_assignments, specs_for

    values = parse_assignments(items)
    merged = load_parameters(params_file, items)
    keys = specs_for(PLANT)
    for key in values:
        if key not in keys:
            raise ParameterError(key, 'not a sim_plant parameter (--plant-set)')
    return [f'{key}:={ros_value(merged[key])}' for key in values]


def _ros_run(args, params, params_file, out_dir, timing, phases, plant_rules, domain,
             events_executor):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from std_srvs.srv import SetBool

    env = private_environment(domain, log_dir=os.path.join(out_dir, 'logs', 'ros'))
    logs = os.path.join(out_dir, 'logs')
    os.makedirs(logs, exist_ok=True)
    lockstep = 'true' if args.lockstep else 'false'
    overrides = {
        'sim_plant': [f'lockstep:={lockstep}', 'surface.profile:=flat',
                      f'plant.initial_penetration:={-_GAP}', 'diagnostics.rate:=10.0',
                      *plant_rules],
        # max_approach_distance 50 mm: an unstable loop in the adaptation phase may bounce
        # off the hard part and retract further than the default 10 mm before it trips.
        # The watchdog at 0.25 s at least: the demo's five processes on a shared two-core
        # machine hold one another 50-250 ms now and then (docs/cli.md, forcectl demo);
        # 10 s with --lockstep (_demo_watchdog).
        'force_controller': [f'force_setpoint:={_LOW_FORCE}', 'autostart:=false',
                             'diagnostics.rate:=10.0', 'safety.max_approach_distance:=0.05',
                             'safety.wrench_timeout:=' + repr(_demo_watchdog(
                                 args.lockstep, params['safety.wrench_timeout'])),
                             *RETRACT_OVERRIDES, *CONTROLLER_OVERRIDES],
        'design_service': ['design.apply_to:=force_controller', *DESIGN_OVERRIDES],
    }
    bag = os.path.join(out_dir, 'bag')
    if os.path.isdir(bag) and os.path.isfile(os.path.join(bag, 'metadata.yaml')):
        import shutil

        shutil.rmtree(bag)   # the demo's own bag of a previous run
    if args.lockstep:
        bag = None
    twist = 'TwistStamped' if params['command.stamped'] else 'Twist'
    bag_topics = {'/wrench': 'geometry_msgs/msg/WrenchStamped',
                  '/cmd_vel': f'geometry_msgs/msg/{twist}',
                  '/force_controller/state': 'geometry_msgs/msg/Vector3Stamped',
                  '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
                  '/sim_plant/truth': 'std_msgs/msg/Float64MultiArray'}
    processes = []
    for name in _NODES:
        command = [_executable(name), '--ros-args', '--params-file', params_file]
        for item in overrides[name]:
            command += ['-p', item]
        processes.append(NodeProcess(name, command, os.path.join(logs, f'{name}.log')))
    saved = {key: os.environ.get(key) for key in ('ROS_DOMAIN_ID',
                                                  'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                                  'ROS_LOG_DIR')}
    context = None
    recorder = None
    marks = []
    facts = {}
    failure = None
    try:
        _say(f'demo: ROS_DOMAIN_ID={domain} (localhost only), '
             f'{"lockstep" if args.lockstep else "real time"}, logs in {logs}')
        for process in processes:
            process.start(env)
            _say(f'demo: started {process.name} (pid {process.process.pid})')
        os.environ['ROS_DOMAIN_ID'] = str(domain)
        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        os.environ['ROS_LOG_DIR'] = env['ROS_LOG_DIR']
        context = Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        recorder = _Recorder(context, processes, bag, bag_topics, events=events_executor)
        facts['bag'] = recorder.bag.path if recorder.bag is not None else None
        recorder.wait_for_services(30.0)
        for phase in phases:
            phase.run(PhaseContext(recorder, params, timing, facts.setdefault(phase.name, {}),
                                   marks, _say, facts))
        facts['end_time'] = recorder.sim_time()
        recorder.call(recorder.enable, SetBool.Request(data=False), 5.0,
                      '/force_controller/enable (off)')
    except DemoError as error:
        failure = error
    finally:
        # A second Ctrl-C must not leave the nodes running: finish the clean-up first.
        held = _hold_signals()
        try:
            _say('demo: stopping the nodes')
            if recorder is not None:
                recorder.close()
            if context is not None:
                rclpy.try_shutdown(context=context)
            stop_all(processes)
            _say('demo: nodes stopped')
        finally:
            held()
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    truth, state = _arrays(recorder) if recorder is not None else (np.zeros((0, 7)),
                                                                    np.zeros((0, 5)))
    diagnostics = list(recorder.diagnostics) if recorder is not None else []
    events = list(recorder.parameter_events) if recorder is not None else []
    return facts, truth, state, marks, diagnostics, events, failure


def run_demo(args):
    """
    Run the demo (``forcectl demo``); return the exit status.

    Parameters
    ----------
    args : argparse.Namespace
        ``params``, ``out``, ``quick``, ``no_report``, ``lockstep``, ``phases``,
        ``plant_set``.

    Returns
    -------
    int
        0 when every phase ran and every row passed; 1 when a phase failed (the reason
        is printed) or a row's verdict is FAIL.

    Raises
    ------
    ForceCtlError
        For bad parameters (exit status 2 from the CLI).
    """
    from ..base.params import default_params_path, load_parameters

    params_file = os.path.abspath(args.params or default_params_path())
    params = load_parameters(params_file)
    phases = select_phases(getattr(args, 'phases', None))
    plant_rules = _plant_overrides(params_file, getattr(args, 'plant_set', None) or [])
    from ..nodes.environment import executor_choice

    # FORCECTL_DEMO_DOMAIN and FORCECTL_EXECUTOR, checked before anything is written or
    # started; the recorder spins as the nodes do (FORCECTL_EXECUTOR).
    domain = demo_domain_id()
    events_executor = executor_choice('events') == 'events'
    out_dir = os.path.abspath(args.out)
    os.makedirs(out_dir, exist_ok=True)
    timing = DemoTiming.quick() if args.quick else DemoTiming()
    started = time.monotonic()
    _T0[0] = started

    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term) \
        if threading.current_thread() is threading.main_thread() else None
    try:
        facts, truth, state, marks, diagnostics, events, failure = _ros_run(
            args, params, params_file, out_dir, timing, phases, plant_rules, domain,
            events_executor)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    state_t = _state_time(truth, state)
    if len(truth) > 1:   # heard at receive time: on the plant's time axis like the streams
        events = [(float(np.interp(receive, truth[:, 6], truth[:, 0])), node, values)
                  for receive, node, values in events]
    else:
        events = []
    recording = Recording(truth, state, state_t, facts, params, timing, diagnostics, events)
    recording.offline, recording.offline_t0 = offline_twin(params, recording)
    rows = []
    for phase in phases:
        rows += phase.rows(recording)
    rows += _fault_rows(recording, phases)
    figures = []
    for phase in phases:
        made = phase.figure(recording) if phase.figure is not None else None
        if made is not None:
            from . import plots

            name, figure, caption = made
            plots.save_figure(figure, os.path.join(out_dir, name))
            figures.append((name, caption))
    _, warnings = node_faults(diagnostics)
    faults, expected_faults = _split_faults(recording, phases)
    _say('')
    _say(format_rows(rows))
    for fault in faults:
        _say(f'fault: {_fault_text(fault)}')
    for fault in expected_faults:
        _say(f'expected fault (a phase trips on purpose): {_fault_text(fault)}')
    for warning in warnings:
        _say(f"warning: {warning['node']} at {warning['sim_time']:.3f} s: "
             f"{warning['message']}")
    failed = [row for row in rows if not row.passed]
    force_png = os.path.join(out_dir, 'force.png')
    if len(truth) > 1:
        _plot(force_png, truth, state_t, state, marks, facts.get('end_time', truth[-1, 0]))
    design = facts.get('design', {}).get('design', {})
    document = {'rows': [row.to_dict() for row in rows],
                'passed': not failed and failure is None,
                'failed': [f'{row.phase}: {row.quantity}' for row in failed],
                'faults': faults, 'expected_faults': expected_faults, 'warnings': warnings,
                'sensor_stall': _sensor_stall(recording, faults),
                'design': design,
                'failure': str(failure) if failure is not None else None,
                'samples': {'truth': int(len(truth)), 'state': int(len(state)),
                            'diagnostics': len(diagnostics)},
                'lockstep': bool(args.lockstep), 'phases': marks,
                'plant_set': list(getattr(args, 'plant_set', None) or []),
                'facts': {name: value for name, value in facts.items()
                          if isinstance(value, dict)},
                'elapsed': time.monotonic() - started}
    from ..base.jsonio import to_json

    with open(os.path.join(out_dir, 'demo.json'), 'w', encoding='utf-8') as stream:
        stream.write(to_json(document, indent=2) + '\n')
    np.savez_compressed(os.path.join(out_dir, 'recording.npz'), truth=truth, state=state,
                        state_time=state_t)
    _say(f'\ndemo: force plot {force_png}; rows, faults and facts in '
         f'{os.path.join(out_dir, "demo.json")}')
    if failure is not None:
        sys.stderr.write(f'forcectl: error: demo: {failure}\n')
        return 1
    if not (args.quick or args.no_report):
        from .report import build_report

        body = (rows_html(rows)
                + '<figure style="max-width: 1000px"><img src="force.png" alt="force.png">'
                "<figcaption>Force over DDS: sim_plant truth and the controller's filtered "
                'force, phases shaded.</figcaption></figure>'
                + ''.join(f'<figure style="max-width: 1300px"><img src="{name}" '
                          f'alt="{name}"><figcaption>{html.escape(caption)}</figcaption>'
                          '</figure>' for name, caption in figures))
        index = build_report(params, out_dir, params_file=params_file,
                             extra_sections=[('ROS 2 demo: measured vs reference', body)],
                             design=design or None)
        _say(f'demo: report {index}')
    if failed:
        sys.stderr.write(f'forcectl: error: demo: {len(failed)} of {len(rows)} rows failed: '
                         + '; '.join(f'{row.phase}: {row.quantity} (ROS {_fmt(row.measured)} '
                                     f'vs {_fmt(row.reference)} {row.unit}, '
                                     f'{row.tolerance_text()})' for row in failed) + '\n')
        return 1
    _say(f'demo: all {len(rows)} rows pass; done in {time.monotonic() - started:.1f} s')
    return 0
