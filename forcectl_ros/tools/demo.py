"""
``forcectl demo``: the three ROS 2 nodes closing the paper's loop over DDS.

Starts ``sim_plant``, ``force_controller`` and ``design_service`` as separate
processes (each ``--ros-args --params-file <file> -p ...``, in its own process
group, on a private ``ROS_DOMAIN_ID`` with localhost-only discovery), then runs
the paper's scenario from a small rclpy client node in this process:

1. enable the controller (``~/enable``); it approaches the surface from a small gap
   and settles at a low force;
2. step the set-point to ``force_setpoint`` (parameter service): overshoot and 2 %
   settling of the filtered force;
3. a sinusoidal surface (``sim_plant`` ``surface.*`` changed at run time): force error
   amplitude;
4. a ramp surface, switched in at a zero of the sine: steady-state error ``M/Kp``;
5. ask ``force_design`` for gains (``design.apply_to: force_controller`` pushes them)
   and keep the ramp going: the error with the designed gains.

It prints measured against predicted values, writes ``force.png``, ``demo.json``,
the nodes' logs and the report into the output folder, and stops its processes on
exit, on Ctrl-C and on SIGTERM.  A failure names the process that died and shows
its last log lines.
"""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..base.errors import ForceCtlError

__all__ = ['DemoError', 'DemoTiming', 'NodeProcess', 'stop_all', 'run_demo', 'demo_domain_id']

_NODES = ('sim_plant', 'force_controller', 'design_service')
_GAP = 0.002                  # initial gap to the surface: the approach [m]
_LOW_FORCE = 10.0             # force held before the set-point step [N]
_SINE_PERIOD = 2.5            # sine period in the demo: lambda = v_y * period [s]


class DemoError(ForceCtlError):
    """The demo could not complete; the message says which step or process failed."""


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


def demo_domain_id(pid=None):
    """
    Return the private ROS domain of a demo run: ``FORCECTL_DEMO_DOMAIN`` or from the pid.

    The ids 1..100 are inside the range every RMW accepts and avoid the default 0; the
    caller's own ``ROS_DOMAIN_ID`` (a test session, a running system) is skipped.
    """
    override = os.environ.get('FORCECTL_DEMO_DOMAIN')
    if override:
        return int(override)
    domain = 1 + (os.getpid() if pid is None else pid) % 100
    if os.environ.get('ROS_DOMAIN_ID') == str(domain):
        domain = 1 + domain % 100
    return domain


def _executable(name):
    here = os.path.join(os.path.dirname(sys.executable), name)
    if os.path.isfile(here) and os.access(here, os.X_OK):
        return here
    found = shutil.which(name)
    if not found:
        raise DemoError(f'{name}: executable not found next to {sys.executable} nor on PATH '
                        '(run `make venv` or `pip install -e .`)')
    return found


@dataclass
class NodeProcess:
    """
    One node executable run in its own process group, output in a log file.

    Attributes
    ----------
    name : str
    command : list of str
    log_path : str
    process : subprocess.Popen or None
    """

    name: str
    command: list
    log_path: str
    process: object = None
    _log: object = field(default=None, repr=False)

    def start(self, env):
        """Start the process (new session: its own process group)."""
        self._log = open(self.log_path, 'w', encoding='utf-8')  # noqa: SIM115 - kept open
        self.process = subprocess.Popen(self.command, stdout=self._log,
                                        stderr=subprocess.STDOUT, env=env,
                                        start_new_session=True)

    def alive(self):
        """Return True while the process runs."""
        return self.process is not None and self.process.poll() is None

    def tail(self, lines=6):
        """Return the last ``lines`` lines of its log."""
        try:
            with open(self.log_path, encoding='utf-8', errors='replace') as stream:
                text = stream.read().splitlines()
        except OSError:
            return []
        return [line for line in text if line.strip()][-lines:]

    def failure(self):
        """Describe the exit of a dead process, with its last log lines."""
        code = self.process.returncode if self.process is not None else None
        tail = '\n    '.join(self.tail()) or '(no output)'
        return f'{self.name} exited with status {code}; last lines of {self.log_path}:\n' \
               f'    {tail}'

    def signal(self, sig):
        """Send ``sig`` to the process group if the process still runs."""
        if self.alive():
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                pass

    def close_log(self):
        """Close the log file."""
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_all(processes, timeout=3.0):
    """
    Stop the processes' groups together: SIGINT, then SIGTERM, then SIGKILL.

    Parameters
    ----------
    processes : sequence of NodeProcess
    timeout : float
        Wait after SIGINT [s]; 2 s more after SIGTERM and after SIGKILL.
    """
    for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        running = [p for p in processes if p.alive()]
        if not running:
            break
        for process in running:
            process.signal(sig)
        deadline = time.monotonic() + wait
        for process in running:
            try:
                process.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    for process in processes:
        if process.process is not None and process.process.poll() is None:
            process.process.wait()
        process.close_log()


class _Recorder:
    """The demo's rclpy client: records ``~/truth`` and ``~/state``, calls services."""

    def __init__(self, context, processes):
        from geometry_msgs.msg import Vector3Stamped
        from rcl_interfaces.srv import SetParameters
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from std_msgs.msg import Float64MultiArray
        from std_srvs.srv import SetBool, Trigger

        from ..nodes.msgs import STATE_QOS

        self.processes = processes
        self.node = Node('forcectl_demo', context=context)
        self.truth = []     # (time, true_force, measured_force, x, y, surface_x, recv)
        self.state = []     # (stamp, filtered_force, error, command, recv)
        self.node.create_subscription(Float64MultiArray, '/sim_plant/truth', self._on_truth,
                                      STATE_QOS)
        self.node.create_subscription(Vector3Stamped, '/force_controller/state',
                                      self._on_state, STATE_QOS)
        self.enable = self.node.create_client(SetBool, '/force_controller/enable')
        self.controller_params = self.node.create_client(
            SetParameters, '/force_controller/set_parameters')
        self.plant_params = self.node.create_client(SetParameters,
                                                    '/sim_plant/set_parameters')
        self.design = self.node.create_client(Trigger, '/force_design/design')
        self.executor = SingleThreadedExecutor(context=context)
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
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        request = SetParameters.Request()
        request.parameters = [Parameter(name, value=value).to_parameter_msg()
                              for name, value in values.items()]
        target = client.srv_name.rsplit('/', 1)[0]
        response = self.call(client, request, timeout, f'setting {", ".join(values)} on '
                                                       f'{target}')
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

    def wait_settled(self, minimum, longest, window, tolerance, what):
        """
        Wait ``minimum`` s of simulated time, then until the true force is steady.

        Steady: its peak-to-peak over the last ``window`` s is at most ``tolerance`` N;
        give up waiting (and go on) after ``longest`` s.  A loop slowed down by a busy
        machine then still reaches its steady state before it is measured.
        """
        start = self.sim_time()

        def settled():
            now = self.sim_time()
            if now < start + minimum:
                return False
            if now >= start + longest:
                return True
            forces = [row[1] for row in self.tail(window)]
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

    def wait_sim(self, duration, what):
        start = self.sim_time()
        # Real time or lockstep: simulated time advances at its own pace; allow a slow loop.
        self.wait_until(lambda: self.sim_time() >= start + duration,
                        max(10.0, 6.0 * duration), what)

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5.0)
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


def _step_predictions(params, low_force):
    """Step metrics of the linear model and of the offline twin (same law, 1 ms)."""
    from ..analysis.model import gains_from_params, plant_from_params
    from ..analysis.stepmetrics import step_metrics, step_response_metrics
    from ..runtime.plant import Surface
    from ..runtime.simulation import Scenario, simulate

    plant = plant_from_params(params)
    gains = gains_from_params(params)
    f_d = params['force_setpoint']
    model = step_response_metrics(plant, gains, setpoint=f_d, duration=3.0)
    twin = Scenario(name='ramp', duration=3.0, setpoint=f_d, initial_force=low_force,
                    surface=Surface('flat'), tangential_velocity=0.0, y0=0.0, onset=0.0,
                    period=math.nan)
    offline = simulate(params, twin)
    metrics = step_metrics(offline.t, offline.filtered_force - low_force,
                           final=f_d - low_force)
    return {
        'step_overshoot_percent': model.overshoot_percent,
        'step_settling_time': model.settling_time,
        'step_overshoot_percent_offline': metrics.overshoot_percent,
        'step_settling_time_offline': metrics.settling_time,
    }


class _Background(threading.Thread):
    """Compute the step predictions and import matplotlib while the design service works."""

    def __init__(self, params):
        super().__init__(daemon=True)
        self._params = params
        self.result = None
        self.error = None

    def run(self):
        try:
            self.result = _step_predictions(self._params, _LOW_FORCE)
            from . import plots  # noqa: F401 - warm import for the final plot
        except Exception as error:  # noqa: BLE001 - re-raised in the main thread
            self.error = error

    def get(self):
        """Return the step predictions (computed here if the thread never started)."""
        if self.ident is None:
            self.run()
        else:
            self.join()
        if self.error is not None:
            raise self.error
        return self.result


def _predictions(params, gains_designed, omega, amplitude, step):
    from ..analysis.disturbance import (
        ramp_steady_state_error,
        sine_force_error_amplitude,
        sine_force_error_amplitude_paper,
    )
    from ..analysis.model import gains_from_params, plant_from_params

    plant = plant_from_params(params)
    gains = gains_from_params(params)
    rate = params['surface.slope'] * params['task.tangential_velocity']
    predicted = dict(step)
    predicted.update({
        'sine_amplitude': sine_force_error_amplitude(plant, gains, omega, amplitude),
        'sine_amplitude_paper': sine_force_error_amplitude_paper(plant, gains, omega,
                                                                 amplitude),
        'ramp_steady_state_error': ramp_steady_state_error(gains, rate),
    })
    if gains_designed is not None:
        predicted['ramp_steady_state_error_designed'] = ramp_steady_state_error(
            gains_designed, rate)
    return predicted


def _table(rows):
    lines = [f'{"quantity":<40} {"ROS":>10} {"model":>10} {"offline":>10}  note']
    for name, measured, predicted, offline, note in rows:
        def fmt(value):
            if value is None:
                return '-'
            return 'nan' if math.isnan(value) else f'{value:.4g}'
        lines.append(f'{name:<40} {fmt(measured):>10} {fmt(predicted):>10} '
                     f'{fmt(offline):>10}  {note}')
    return '\n'.join(lines)


_T0 = [time.monotonic()]


def _say(text):
    if text.startswith('demo: '):
        text = f'demo [{time.monotonic() - _T0[0]:5.1f} s]: {text[6:]}'
    sys.stdout.write(text + '\n')
    sys.stdout.flush()


def _scenario(recorder, params, timing, marks, facts, on_design=None):
    """Drive the nodes through the phases, filling ``facts`` (times, design reply) as it goes."""
    from std_srvs.srv import SetBool, Trigger

    f_d = params['force_setpoint']
    v_y = params['task.tangential_velocity']
    recorder.wait_until(lambda: len(recorder.truth) > 0, 20.0, 'the first ~/truth sample')

    _say('demo: enable the controller (approach from a 2 mm gap)')
    marks.append(('approach', recorder.sim_time()))
    response = recorder.call(recorder.enable, SetBool.Request(data=True), 5.0,
                             '/force_controller/enable')
    if not response.success:
        raise DemoError(f'/force_controller/enable refused: {response.message}')
    recorder.wait_until(lambda: recorder.latest()[1] > 0.5 * _LOW_FORCE, 15.0,
                        'contact (true force above half the low set-point)')
    marks.append((f'hold {_LOW_FORCE:g} N', recorder.sim_time()))
    recorder.wait_sim(timing.settle, 'the low-force hold')

    _say(f'demo: step the set-point {_LOW_FORCE:g} -> {f_d:g} N (parameter service)')
    marks.append((f'step to {f_d:g} N', recorder.sim_time()))
    facts['step_request_wall'] = time.monotonic()
    recorder.set_parameters(recorder.controller_params, {'force_setpoint': float(f_d)})
    recorder.wait_sim(timing.step, 'the step response')

    amplitude = params['surface.amplitude']
    wavelength = v_y * _SINE_PERIOD
    facts['sine_wavelength'] = wavelength
    facts['sine_amplitude'] = amplitude
    start = recorder.latest()[4] + 0.002
    _say(f'demo: sinusoidal surface A = {amplitude:g} m, lambda = {wavelength:g} m '
         f'(omega = {2 * math.pi / _SINE_PERIOD:.3g} rad/s at v_y = {v_y:g} m/s)')
    recorder.set_parameters(recorder.plant_params, {
        'surface.amplitude': float(amplitude), 'surface.wavelength': float(wavelength),
        'surface.start': float(start), 'surface.profile': 'sine'})
    recorder.wait_until(lambda: recorder.latest()[4] >= start, 10.0,
                        'the tool reaching the sine')
    marks.append(('sine', recorder.sim_time()))
    facts['sine_start_time'] = recorder.sim_time()
    periods = max(1, math.ceil(timing.sine_periods))
    while True:
        zero = start + periods * wavelength   # a zero of the sine, rising
        # Poll fast: the ramp replaces the sine at its zero, the sooner the smaller the jump.
        recorder.wait_until(lambda end=zero: recorder.latest()[4] >= end,
                            max(20.0, 6.0 * _SINE_PERIOD), 'the end of a sine period',
                            poll=0.001)
        if periods >= 2 * max(2, math.ceil(timing.sine_periods)) or \
                recorder.sine_periods_agree(zero, wavelength, f_d):
            break
        periods += 1   # not steady yet (a slow loop on a busy machine): one more period
    facts['sine_periods'] = periods
    facts['sine_end_time'] = recorder.sim_time()

    slope = params['surface.slope']
    _say(f'demo: ramp surface slope {slope:g} (M = {slope * v_y:.3g} m/s)')
    recorder.set_parameters(recorder.plant_params, {
        'surface.slope': float(slope), 'surface.start': float(zero),
        'surface.profile': 'ramp'})
    marks.append(('ramp', recorder.sim_time()))
    recorder.wait_settled(timing.ramp, 3.0 * timing.ramp, timing.average, 0.05, 'the ramp')
    facts['ramp_end_time'] = recorder.sim_time()

    _say('demo: ask force_design for gains (apply_to force_controller)')
    if on_design is not None:
        on_design()   # our own post-processing work overlaps the design, not a measurement
    reply = recorder.call(recorder.design, Trigger.Request(), 60.0, '/force_design/design')
    if not reply.success:
        raise DemoError(f'/force_design/design failed: {reply.message}')
    try:
        design = json.loads(reply.message)
    except ValueError:
        raise DemoError(f'/force_design/design answered no JSON: {reply.message[:200]}') \
            from None
    applied = design.get('applied') or {}
    if applied and not applied.get('successful', False):
        raise DemoError(f'the designed gains were not applied: {applied.get("reason")}')
    facts['design'] = design
    facts['design_time'] = recorder.sim_time()
    marks.append(('designed gains', recorder.sim_time()))
    _say('demo: designed gains kp={kp:.5g} kd={kd:.5g} ki={ki:.5g} applied'.format(
        **design['gains']))
    recorder.wait_settled(timing.ramp_designed, 3.0 * timing.ramp_designed, timing.average,
                          0.05, 'the ramp with the designed gains')
    facts['end_time'] = recorder.sim_time()
    recorder.call(recorder.enable, SetBool.Request(data=False), 5.0,
                  '/force_controller/enable (off)')


def _measure(truth, state_t, state, facts, f_d, low_force, v_y, timing):
    from ..analysis.stepmetrics import step_metrics

    measured = {}
    # Step: the first controller sample whose error jumps above half the step.
    step_size = f_d - low_force
    jump = np.nonzero(state[:, 2] > 0.5 * step_size)[0]
    if jump.size:
        i0 = jump[0]
        t = state_t[i0:] - state_t[i0]
        y = state[i0:, 1] - low_force
        inside = t <= timing.step
        if np.count_nonzero(inside) > 10:
            metrics = step_metrics(t[inside], y[inside], final=step_size)
            measured['step_overshoot_percent'] = metrics.overshoot_percent
            measured['step_settling_time'] = metrics.settling_time
    if len(truth) == 0:
        return measured
    time_axis = truth[:, 0]
    error = f_d - truth[:, 1]

    def window(end, length):
        return (time_axis > end - length) & (time_axis <= end)

    if 'sine_end_time' in facts:
        sine = window(facts['sine_end_time'], facts['sine_wavelength'] / v_y)
        if np.count_nonzero(sine) > 10:
            measured['sine_amplitude'] = float(np.ptp(error[sine]) / 2.0)
    for key, name in (('ramp_end_time', 'ramp_steady_state_error'),
                      ('end_time', 'ramp_steady_state_error_designed')):
        if key in facts:
            ramp = window(facts[key], timing.average)
            if np.count_nonzero(ramp) > 10:
                measured[name] = float(-np.mean(error[ramp]))
    return measured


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
    error = truth[:, 1] - setpoint if setpoint is not None else None
    figure = plots.force_trace_figure(
        t, series, phases=phases, title='forcectl demo: force over DDS (three nodes)',
        error=('true force - f_d', error) if error is not None else None, error_limit=6.0)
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


def _ros_run(args, params, params_file, out_dir, timing, background):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    domain = demo_domain_id()
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_LOG_DIR', os.path.join(out_dir, 'logs', 'ros'))
    env['PYTHONUNBUFFERED'] = '1'
    logs = os.path.join(out_dir, 'logs')
    os.makedirs(logs, exist_ok=True)
    lockstep = 'true' if args.lockstep else 'false'
    overrides = {
        'sim_plant': [f'lockstep:={lockstep}', 'surface.profile:=flat',
                      f'plant.initial_penetration:={-_GAP}'],
        'force_controller': [f'force_setpoint:={_LOW_FORCE}', 'autostart:=false'],
        'design_service': ['design.apply_to:=force_controller'],
    }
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
        recorder = _Recorder(context, processes)
        recorder.wait_for_services(30.0)
        _scenario(recorder, params, timing, marks, facts, on_design=background.start)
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
    return facts, truth, state, marks, failure


def run_demo(args):
    """
    Run the demo (``forcectl demo``); return the exit status.

    Parameters
    ----------
    args : argparse.Namespace
        ``params``, ``out``, ``quick``, ``no_report``, ``lockstep``.

    Returns
    -------
    int
        0 when the scenario ran; 1 when a step failed (the reason is printed).

    Raises
    ------
    ForceCtlError
        For bad parameters (exit status 2 from the CLI).
    """
    from ..analysis.model import PidGains
    from ..base.params import default_params_path, load_parameters

    params_file = os.path.abspath(args.params or default_params_path())
    params = load_parameters(params_file)
    out_dir = os.path.abspath(args.out)
    os.makedirs(out_dir, exist_ok=True)
    timing = DemoTiming.quick() if args.quick else DemoTiming()
    started = time.monotonic()
    _T0[0] = started

    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term) \
        if threading.current_thread() is threading.main_thread() else None
    background = _Background(params)
    try:
        facts, truth, state, marks, failure = _ros_run(args, params, params_file, out_dir,
                                                       timing, background)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    f_d = params['force_setpoint']
    v_y = params['task.tangential_velocity']
    state_t = _state_time(truth, state)
    design = facts.get('design', {})
    designed = PidGains(**design['gains']) if 'gains' in design else None
    wavelength = facts.get('sine_wavelength', v_y * _SINE_PERIOD)
    omega = 2.0 * math.pi * v_y / wavelength
    predicted = _predictions(params, designed, omega,
                             facts.get('sine_amplitude', params['surface.amplitude']),
                             background.get())
    measured = _measure(truth, state_t, state, facts, f_d, _LOW_FORCE, v_y, timing)
    design_note = (f"kp {designed.kp:.4g}, v_max {design.get('v_max', float('nan')):.3g} m/s"
                   if designed is not None else 'no design')
    rows = [
        ('step overshoot [%] (filtered force)', measured.get('step_overshoot_percent'),
         predicted['step_overshoot_percent'], predicted['step_overshoot_percent_offline'],
         'model: continuous linear loop (Table 1); offline: same discrete law'),
        ('step settling time [s] (2 %)', measured.get('step_settling_time'),
         predicted['step_settling_time'], predicted['step_settling_time_offline'], ''),
        (f'sine error amplitude [N] (w {omega:.3g} rad/s)', measured.get('sine_amplitude'),
         predicted['sine_amplitude'], predicted['sine_amplitude_paper'],
         'model: exact |K/(1+L)| A; offline column: Eq. (6)'),
        ('ramp e_ss [N], configured gains', measured.get('ramp_steady_state_error'),
         predicted['ramp_steady_state_error'], None, 'M/Kp'),
        ('ramp e_ss [N], designed gains', measured.get('ramp_steady_state_error_designed'),
         predicted.get('ramp_steady_state_error_designed'), None, design_note),
    ]
    _say('')
    _say(_table(rows))
    force_png = os.path.join(out_dir, 'force.png')
    if len(truth) > 1:
        _plot(force_png, truth, state_t, state, marks, facts.get('end_time', truth[-1, 0]))
    document = {'measured': measured, 'predicted': predicted, 'design': design,
                'failure': str(failure) if failure is not None else None,
                'samples': {'truth': int(len(truth)), 'state': int(len(state))},
                'lockstep': bool(args.lockstep), 'phases': marks,
                'sine_periods': facts.get('sine_periods'),
                'elapsed': time.monotonic() - started}
    from ..base.jsonio import to_json

    with open(os.path.join(out_dir, 'demo.json'), 'w', encoding='utf-8') as stream:
        stream.write(to_json(document, indent=2) + '\n')
    _say(f'\ndemo: force plot {force_png}')
    if failure is not None:
        sys.stderr.write(f'forcectl: error: demo: {failure}\n')
        return 1
    if not (args.quick or args.no_report):
        from .report import build_report, html_table

        body = (html_table(('quantity', 'ROS (measured)', 'model', 'offline / Eq. (6)', 'note'),
                           rows)
                + '<figure style="max-width: 1000px"><img src="force.png" alt="force.png">'
                "<figcaption>Force over DDS: sim_plant truth and the controller's filtered "
                'force, phases shaded.</figcaption></figure>')
        index = build_report(params, out_dir, params_file=params_file,
                             extra_sections=[('ROS 2 demo: measured vs predicted', body)],
                             design=design or None)
        _say(f'demo: report {index}')
    _say(f'demo: done in {time.monotonic() - started:.1f} s')
    return 0
