"""
``forcectl bench``: the controller at 1 kHz beside a bare relay, closed-loop fidelity, core speed.

Sections of the JSON document:

``machine``
    CPU, cores, Python, rclpy and RMW, load average before and after.
``latency``
    A driver process (:mod:`forcectl_ros.tools.bench_nodes`) publishes WrenchStamped at 1 kHz and
    times the Twist coming back.  The targets are (a) the real ``force_controller`` console
    script as deployed (nobody subscribes its ``~/state``), (b) the bare relay (same topics,
    no computation) on the same executor, the floor; each in its own process, both alive
    for the whole run, the driver sending to one at a time in interleaved 1 s slices.
    ``latency.controller`` and ``latency.relay`` hold ``p50_ms, p99_ms, max_ms, lost,
    cpu_percent`` (round trip; CPU share of one core of the target from
    ``/proc/<pid>/stat``); ``latency.ratio_p99`` is controller / relay;
    ``latency.controller.node_latency_mean_us`` is the node's own receive -> publish time
    from its ``/diagnostics``.  (c) ``latency.controller_adapt``: the same controller with
    the stiffness adaptation on (:data:`ADAPT_PARAMS`), interleaved with the other two;
    ``latency.ratio_p99_adapt`` is its p99 / the relay's.
``max_rate``
    Highest input rate of a sweep (250 Hz .. 8 kHz, up to two failures in a row) with no
    loss and p99 round trip < 2 ms, per target (0: none).
``experiments``
    The same 1 kHz measurement with other rclpy set-ups (:data:`TARGETS`): the relay and
    the controller node class on other executors, a new Twist per sample instead of a
    reused one, the controller with a ``~/state`` subscriber.
``fidelity``
    sim_plant + force_controller (processes, real time at 1 kHz, over DDS) against the
    offline :func:`forcectl_ros.runtime.simulation.simulate` of the same supervised step:
    ``rms_percent`` of f_d, and the extra effective delay (the extra plant delay with which
    the offline run fits the DDS run best).
``two_hosts``
    The controller on one host, the robot (sim_plant, the F/T sensor) on another: two network
    namespaces joined by a veth pair (:mod:`forcectl_ros.tools.netns`), DDS over UDPv4 only on
    the controller host (``config/fastdds_udpv4.xml``), discovery by ``SUBNET`` multicast.
    The 1 kHz round trip to the controller on the other host beside one on the same host
    (interleaved in one driver run: ``p50_ms``, ``p99_ms``, ``max_ms``, ``lost``,
    ``cpu_percent``, ``same_host_*``), the highest sustainable rate across the hosts, the
    closed-loop step across them against the offline run (``transport_delay_ms``: the extra
    ``plant.delay`` the loop shows, ``fidelity_rms_percent`` with it added), and
    ``added_delay``: sim_plant's delay 4 ms longer, the design for it, and the ``v_max`` and
    gain margin the loop across the hosts shows against the predicted ones.
``core``
    Margins of one loop, a 200 x 200 design sweep, 60 s simulations (nonlinear and linear),
    design service request latency, the per-sample cost of the stiffness adaptation
    (``adaptation``: ``Supervisor.on_sample`` off / monitor / schedule with dither).
``identification``
    Accuracy of ``K``, ``T``, ``tau``, the predicted gain margin and the relay's ``w_u``,
    ``K_u`` on seven plants, a CSV round trip, ``~/identify`` over DDS with its MCAP bag
    identified offline, and the fit time of a 5 s, 1 kHz record
    (:mod:`forcectl_ros.tools.identify_bench`).

This is shell code: it starts processes and imports rclpy.
"""

import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from ..base.jsonio import to_jsonable
from .arguments import finite_number
from .bench_nodes import percentile

__all__ = [
    'machine',
    'TARGETS',
    'ADAPT_PARAMS',
    'measure_latency',
    'fidelity',
    'compare_with_offline',
    'TWO_HOSTS_SETUP',
    'two_hosts_latency',
    'two_hosts_loop',
    'ADDED_DELAY',
    'two_hosts_added_delay',
    'margin_from_growth',
    'two_hosts',
    'core_speed',
    'design_service_latency',
    'run_bench',
    'format_report',
    'add_arguments',
    'run',
]

_VENV_BIN = os.path.dirname(sys.executable)
_PAUSE_TIMEOUT = 30.0
"""``safety.wrench_timeout`` of the measured controllers [s]: longer than the pauses while
the other targets of an interleaved run take their turn (up to 6 targets x 1 s; the default,
50 ms, would trip ``sensor_timeout`` in every pause and answer it with a 1 kHz
zero-command stream)."""
_SWEEP = (250.0, 500.0, 1000.0, 2000.0, 3000.0, 4000.0, 6000.0, 8000.0)


def _env():
    from ..nodes.environment import check_ros_environment, environment_domain

    env = os.environ.copy()
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['ROS_DOMAIN_ID'] = str(environment_domain(env, default=151 + os.getpid() % 80))
    check_ros_environment(env)
    env.setdefault('ROS_LOG_DIR', os.path.join(tempfile.gettempdir(), 'forcectl_bench_log'))
    return env


def _start(command, env):
    log = tempfile.TemporaryFile(mode='w+')
    proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True)
    proc.log = log
    return proc


def _stop(proc):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=5)
    proc.log.close()


def machine():
    """Describe the machine: CPU model, cores, OS, Python, rclpy, RMW and load average."""
    model = platform.processor() or ''
    try:
        with open('/proc/cpuinfo', encoding='ascii', errors='replace') as stream:
            for line in stream:
                if line.startswith('model name'):
                    model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        rclpy_version = version('ros-jazzy-rclpy')
    except Exception:  # noqa: BLE001 - metadata absent in a colcon install
        rclpy_version = 'unknown'
    return {
        'cpu': model,
        'cores': os.cpu_count(),
        'system': f'{platform.system()} {platform.release()}',
        'python': platform.python_version(),
        'rclpy': rclpy_version,
        'rmw': os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp (default)'),
        'load_average': list(os.getloadavg()),
    }


def _driver(env, targets, rates, duration, sweep=(), sweep_duration=1.0, slice_s=1.0, *,
            host=None, sweep_targets=()):
    """
    Run one driver process over ``targets`` ``(name, namespace, pid, pairing)``.

    ``host``: a :class:`forcectl_ros.tools.netns.Host` to run the driver on (its network
    namespace); ``sweep_targets``: sweep only these targets (default all).
    """
    command = [sys.executable, '-m', 'forcectl_ros.tools.bench_nodes', 'driver',
               '--duration', str(duration), '--rates', *[str(r) for r in rates],
               '--warmup', str(min(1.0, duration / 3.0)), '--slice', str(slice_s),
               '--sweep-duration', str(sweep_duration)]
    for name, namespace, pid, pairing in targets:
        command += ['--target', name, namespace, str(pid), pairing]
    if sweep:
        command += ['--sweep', *[str(r) for r in sweep]]
    if sweep_targets:
        command += ['--sweep-targets', *sweep_targets]
    if host is not None:
        command = host.command(command)
    timeout = 60.0 + len(targets) * (duration * len(rates) + sweep_duration * len(sweep))
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=timeout)
    for line in reversed(done.stdout.splitlines()):
        if line.startswith('{'):
            return json.loads(line)
    raise RuntimeError(f'bench driver failed (status {done.returncode}): '
                       f'{done.stderr.strip()[-400:]}')


TARGETS = {
    'controller': ('controller', None, True, 'order'),
    'relay': ('relay', 'events', True, 'tag'),
    'relay_single': ('relay', 'single', True, 'tag'),
    'relay_single_new_message': ('relay', 'single', False, 'tag'),
    'relay_spin_once': ('relay', 'spin_once', True, 'tag'),
    'relay_multi': ('relay', 'multi', True, 'tag'),
    'controller_with_state_subscriber': ('controller', None, True, 'state'),
    'controller_single': ('controller', 'single', True, 'order'),
    'controller_spin_once': ('controller', 'spin_once', True, 'order'),
    'controller_multi': ('controller', 'multi', True, 'order'),
    'controller_adapt': ('controller', None, True, 'order'),
}
"""The measured set-ups: ``(kind, executor, reuse, pairing)``.  ``controller`` is the
``force_controller`` console script as deployed (EventsExecutor loop, nobody subscribes
``~/state``, replies paired in arrival order); ``relay`` the bare relay on the same
executor (the floor); the others are the rclpy set-ups compared in the experiments
(executor None: the console script; ``single``, ``spin_once``, ``multi``: the same node
class hosted by :mod:`forcectl_ros.tools.bench_nodes` on another executor);
``controller_adapt`` is the console script with :data:`ADAPT_PARAMS`."""

ADAPT_PARAMS = ('adapt.mode:=schedule', 'adapt.dither_amplitude:=0.02')
"""Parameters of the ``controller_adapt`` target: the stiffness estimator, the stability
observer, the schedule and the dither all run on every sample in contact
(docs/adaptation.md)."""
_TARGET_PARAMS = {'controller_adapt': ADAPT_PARAMS}


def _target_command(kind, namespace, executor=None, reuse=True, extra=()):
    ns = ['-r', f'__ns:={namespace}']
    if kind == 'controller':
        # The targets take turns: a 1 s pause of the samples must not be a sensor fault.
        params = ['-p', 'autostart:=true', '-p', f'safety.wrench_timeout:={_PAUSE_TIMEOUT}']
        for rule in extra:
            params += ['-p', rule]
        if executor is None:
            return [os.path.join(_VENV_BIN, 'force_controller'), '--ros-args', *ns, *params]
        return [sys.executable, '-m', 'forcectl_ros.tools.bench_nodes', 'controller', '--executor',
                executor, '--ros-args', *ns, *params]
    command = [sys.executable, '-m', 'forcectl_ros.tools.bench_nodes', 'relay',
               '--executor', executor or 'single']
    if not reuse:
        command.append('--no-reuse')
    return command + ['--ros-args', *ns]


def _summary(phase):
    keys = ('p50_ms', 'p99_ms', 'max_ms', 'lost', 'cpu_percent', 'sent', 'received', 'paired',
            'matching', 'achieved_rate_hz', 'driver_cpu_percent')
    out = {key: phase[key] for key in keys}
    out['lost'] = int(out['lost'])
    own = phase['node_latency']   # the controller's /diagnostics; none from a relay
    out['node_latency_mean_us'] = own['mean_us']
    out['node_latency_max_us'] = own['max_us']
    out['node_latency_windows'] = own['windows']
    return out


def measure_latency(names, window, *, sweep=(), sweep_duration=1.0, env=None):
    """
    Measure the 1 kHz round trip through target processes, interleaved in 1 s slices.

    Every target runs in its own process for the whole measurement; one driver process
    sends to one target at a time, taking turns every second, so slow drifts of the
    machine's load fall on all targets alike.

    Parameters
    ----------
    names : sequence of str
        Keys of :data:`TARGETS`.
    window : float
        Measurement time at 1 kHz per target [s].
    sweep : sequence of float
        Rates [Hz] tried afterwards per target, up to two failures in a row.
    sweep_duration : float
        Time per sweep rate [s].
    env : dict, optional
        Process environment.

    Returns
    -------
    dict
        Per name: ``latency`` (the 1 kHz summary), ``sweep`` (per rate) and
        ``max_rate_hz`` (highest rate with no loss and p99 < 2 ms, 0 for none).
    """
    env = env or _env()
    tag = f'{os.getpid()}_{int(time.monotonic() * 1000) % 100000}'
    procs = {}
    targets = []
    try:
        for name in names:
            kind, executor, reuse, pairing = TARGETS[name]
            namespace = f'/bench_{tag}_{name}'
            procs[name] = _start(_target_command(kind, namespace, executor, reuse,
                                                 _TARGET_PARAMS.get(name, ())), env)
            targets.append((name, namespace, procs[name].pid, pairing))
        result = _driver(env, targets, [1000.0], window, sweep, sweep_duration,
                         slice_s=min(1.0, window))
    finally:
        for proc in procs.values():
            _stop(proc)
    if result.get('error'):
        raise RuntimeError(result['error'])
    return {name: _target_summary(result['targets'][name]) for name in names}


def _target_summary(measured):
    # One target of a latency run: the window, its slices, the rate sweep and the highest
    # rate sustained without loss at p99 < 2 ms.
    sustained = [p['rate_hz'] for p in measured['sweep'] if p['lost'] == 0 and p['p99_ms'] < 2.0]
    return {'latency': _summary(measured['phases'][0]),
            'slice_p99_ms': measured['phases'][0]['slice_p99_ms'],
            'sweep': [_summary(p) | {'rate_hz': p['rate_hz']} for p in measured['sweep']],
            'max_rate_hz': max(sustained) if sustained else 0.0}


# ------------------------------------------------------------------------------ fidelity
def _record_truth(env, namespace, duration):
    """Start controller and plant processes, enable, and record ``~/truth``."""
    from .bench_nodes import record_truth

    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    ns = ['-r', f'__ns:={namespace}']
    controller = _start([os.path.join(_VENV_BIN, 'force_controller'), '--ros-args', *ns],
                        env)
    plant = _start([os.path.join(_VENV_BIN, 'sim_plant'), '--ros-args', *ns,
                    '-p', 'surface.profile:=flat'], env)
    try:
        recorded = record_truth(namespace, duration, from_motion=True)
    finally:
        _stop(controller)
        _stop(plant)
    if recorded['error']:
        raise RuntimeError(f'fidelity: {recorded["error"]}')
    return {k: (data[2], data[3]) for k, data in recorded['truth'].items()}


def _aligned(truth):
    """Measured force from the sample where the tool starts to move (index -> force)."""
    keys = sorted(truth)
    start = next((k for k in keys if truth[k][1] > 0.0), None)
    if start is None:
        raise RuntimeError(f'fidelity: the plant never moved in the {len(keys)} samples '
                           'recorded (no command arrived)')
    return {k - start: truth[k][0] for k in keys if k >= start}


def fidelity(duration=3.0, env=None):
    """
    Compare the closed loop over DDS in real time with the offline simulation of the step.

    Both runs: the tool touches a flat surface at zero force, the controller is enabled at
    ``t = 0`` (approach, then the PD of Table 1 to 50 N).  The traces are aligned on the
    first sample where the tool moves and compared over ``duration`` [s].

    Returns
    -------
    dict
        :func:`compare_with_offline` of the recorded trace.
    """
    env = env or _env()
    namespace = f'/bench_{os.getpid()}_fidelity'
    truth = _record_truth(env, namespace, duration + 0.2)
    return compare_with_offline(truth, duration)


def compare_with_offline(truth, duration, values=None, extra_delays_ms=range(0, 7)):
    """
    Compare a recorded supervised step with the offline simulation of the same step.

    Parameters
    ----------
    truth : dict
        Sample index -> ``(measured_force, x)`` of the plant's ``~/truth``.
    duration : float
        Time compared from the first sample where the tool moves [s].
    values : dict, optional
        Parameter values of the run besides ``surface.profile: flat`` (e.g. the plant's
        ``plant.delay``).
    extra_delays_ms : sequence of int
        Whole-sample extra plant delays [ms] the offline run is repeated with (from 0, in
        steps of 1).

    Returns
    -------
    dict
        ``rms_percent`` (RMS of the measured-force difference as % of f_d, no extra delay),
        ``max_abs_difference_n``, ``extra_delay_ms`` (extra plant delay with the best
        offline fit, parabolic refinement between whole samples),
        ``rms_percent_at_fit``, ``rms_percent_by_extra_delay_ms``, ``samples`` compared
        and ``missing`` samples of the DDS trace.
    """
    from ..base.params import resolve
    from ..runtime.simulation import simulate

    ros = _aligned(truth)
    params = resolve({'surface.profile': 'flat', **(values or {})})
    f_d = params['force_setpoint']
    n = int(duration * 1000.0)

    def offline(extra):
        p = params.replace(**{'plant.delay': params['plant.delay'] + extra})
        result = simulate(p, 'step', duration + 0.5, supervised=True)
        keys = range(len(result.t))
        trace = {k: (result.measured_force[k], result.x[k]) for k in keys}
        return _aligned(trace)

    def rms(sim):
        diffs = [ros[k] - sim[k] for k in range(n) if k in ros and k in sim]
        return math.sqrt(sum(d * d for d in diffs) / len(diffs)), diffs

    fits, base_diffs = [], None
    for extra in extra_delays_ms:
        value, diffs = rms(offline(extra * 1e-3))
        fits.append(value)
        base_diffs = diffs if base_diffs is None else base_diffs
    best = min(range(len(fits)), key=fits.__getitem__)
    # Vertex of the parabola through the best whole-sample fit and its neighbours (the
    # first three at the edge); an effective delay cannot be negative.
    centre = min(max(best, 1), len(fits) - 2)
    a, b, c = fits[centre - 1], fits[centre], fits[centre + 1]
    denominator = a - 2 * b + c
    refined = float(best)
    if denominator > 0:
        refined = min(max(centre + 0.5 * (a - c) / denominator, 0.0), len(fits) - 1.0)
    return {
        'rms_percent': 100.0 * fits[0] / f_d,
        'max_abs_difference_n': max(abs(d) for d in base_diffs),
        'extra_delay_ms': refined,
        'rms_percent_at_fit': 100.0 * fits[best] / f_d,
        'rms_percent_by_extra_delay_ms': [100.0 * v / f_d for v in fits],
        'samples': len(base_diffs),
        'missing': n - len(base_diffs),
        'duration_s': duration,
    }


# ------------------------------------------------------------------------------ two hosts
TWO_HOSTS_SETUP = {
    'robot_host': 'Fast DDS defaults (shared memory with processes on the same host, UDPv4 '
                  'to other hosts): the bench driver, the same-host controller, sim_plant',
    'controller_host': 'config/fastdds_udpv4.xml (UDPv4 only): force_controller',
    'discovery': 'ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET (multicast on the veth link)',
}
"""How the two hosts of the ``two_hosts`` section are configured."""


def _recorded(cell, host, env, namespace, duration, options=(), timeout=60.0):
    """Run the ``bench_nodes recorder`` on ``host``; return its JSON document."""
    command = host.command([sys.executable, '-m', 'forcectl_ros.tools.bench_nodes',
                            'recorder', '--namespace', namespace,
                            '--duration', str(duration), *options])
    done = subprocess.run(command, capture_output=True, text=True, env=env,
                          timeout=timeout + duration)
    line = next((text for text in reversed(done.stdout.splitlines()) if text.startswith('{')),
                None)
    if line is None:
        raise RuntimeError(f'recorder failed (status {done.returncode}): '
                           f'{done.stderr.strip()[-400:]}')
    recorded = json.loads(line)
    if recorded['error']:
        seen = recorded.get('nodes_seen')
        raise RuntimeError(f'recorder: {recorded["error"]}'
                           + (f' (nodes seen: {", ".join(seen) or "none"})'
                              if seen is not None else ''))
    failed = [reason for _, successful, reason in recorded['actions'] if not successful]
    if failed:
        raise RuntimeError(f'recorder: a parameter change was refused: {failed[0]}')
    recorded['truth'] = {int(k): data for k, data in recorded['truth'].items()}
    return recorded


def _ros_value(value):
    """Return a parameter value as ``-p name:=VALUE`` text (floats keep a decimal point)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        mantissa, e, exponent = repr(value).partition('e')
        if '.' not in mantissa:
            mantissa += '.0'
        return mantissa + (f'e{int(exponent):+03d}' if e else '')
    return str(value)


def two_hosts_loop(cell, duration, *, plant_values=None, controller_values=None, actions=(),
                   state=False, robot_transport='default', env=None, from_motion=True):
    """
    Run the loop with sim_plant on the robot host and the controller on the other.

    ``force_controller`` (console script, the shipped UDPv4 profile) runs on the controller
    host, ``sim_plant`` (real time, 1 kHz) and the recorder, which enables the controller
    across the link and records ``~/truth``, on the robot host.  Both nodes start from the
    schema's defaults (the supervised step to 50 N from touching a flat surface) changed by
    ``plant_values`` and ``controller_values``.

    Parameters
    ----------
    cell : forcectl_ros.tools.netns.Cell
        The two hosts.
    duration : float
        Recording time after the enable [s] (with ``from_motion``: after the tool first moved).
    plant_values, controller_values : dict, optional
        ``sim_plant`` and ``force_controller`` parameters (e.g. ``{'plant.delay': 0.012}``).
    actions : sequence of tuple
        ``(seconds after enable, {parameter: value})`` set on the controller during the run
        (with ``from_motion``: seconds after the tool first moved).
    state : bool
        Also record the controller's ``~/state`` and the plant's ``wrench`` (the command
        and the force per sample stamp, for identification).
    env : dict, optional
        Base environment (``ROS_DOMAIN_ID``).
    from_motion : bool
        Count ``duration`` and ``actions`` from the first truth sample in which the tool
        moved (the recorder's ``--from-motion``): across the link the controller can answer
        ``~/enable`` before its commands reach the plant, and a recording timed from the
        enable held a plant that had not moved yet (a ``make test`` run: "the plant never
        moved").

    Returns
    -------
    dict
        The recorder's document (``truth`` by sample index, ``state`` and ``wrench`` by
        stamp) and ``shm_segments``: the Fast DDS shared-memory segments the controller
        process mapped (0 with UDPv4 only).
    """
    from .netns import shared_memory_segments

    base = env or _env()
    namespace = f'/bench_{os.getpid()}_two_hosts_loop'
    ns = ['-r', f'__ns:={namespace}']

    def assignments(values):
        return [word for key, value in values.items()
                for word in ('-p', f'{key}:={_ros_value(value)}')]

    robot_env = cell.env(cell.robot, base, transport=robot_transport)
    controller = cell.start(cell.controller,
                            [os.path.join(_VENV_BIN, 'force_controller'), '--ros-args', *ns,
                             *assignments(controller_values or {})],
                            cell.env(cell.controller, base, transport='profile'))
    plant = cell.start(cell.robot, [os.path.join(_VENV_BIN, 'sim_plant'), '--ros-args', *ns,
                                    *assignments({'surface.profile': 'flat',
                                                  **(plant_values or {})})], robot_env)
    options = ['--state', '--wrench'] if state else []
    if from_motion:
        options.append('--from-motion')
    for at, values in actions:
        options += ['--set-at', str(at), *[f'{k}={_ros_value(v)}' for k, v in values.items()]]
    try:
        try:
            recorded = _recorded(cell, cell.robot, robot_env, namespace, duration, options)
        except (RuntimeError, subprocess.TimeoutExpired) as error:
            logs = {name: cell.output(proc).strip()[-300:]
                    for name, proc in (('force_controller', controller), ('sim_plant', plant))}
            raise RuntimeError(f'{error}; {logs}') from error
        recorded['shm_segments'] = len(shared_memory_segments(controller.pid))
    finally:
        cell.stop(controller)
        cell.stop(plant)
    return recorded


def two_hosts_latency(cell, window, *, sweep=(), sweep_duration=1.0, env=None):
    """
    Round trip at 1 kHz to a controller on the other host and to one on the same host.

    One driver on the robot host sends to both ``force_controller`` processes (console
    script as deployed), interleaved in 1 s slices: ``two_hosts`` on the controller host
    (UDPv4 over the veth link), ``same_host`` beside the driver on the robot host (Fast
    DDS's defaults: shared memory).  Only ``two_hosts`` is swept.

    Returns
    -------
    dict
        Per target ``latency``, ``slice_p99_ms``, ``sweep``, ``max_rate_hz`` as
        :func:`measure_latency`; ``link``: the controller host's veth counters over the
        driver's run; ``shm_segments``: shared-memory segments each controller mapped.
    """
    from .netns import shared_memory_segments

    base = env or _env()
    tag = f'{os.getpid()}_{int(time.monotonic() * 1000) % 100000}'
    hosts = {'two_hosts': (cell.controller, 'profile'), 'same_host': (cell.robot, 'default')}
    procs, targets = {}, []
    for name, (host, transport) in hosts.items():
        namespace = f'/bench_{tag}_{name}'
        procs[name] = cell.start(host, _target_command('controller', namespace),
                                 cell.env(host, base, transport=transport))
        targets.append((name, namespace, procs[name].pid, 'order'))
    try:
        before = cell.link_statistics(cell.controller)
        result = _driver(cell.env(cell.robot, base, transport='default'), targets, [1000.0],
                         window, sweep, sweep_duration, slice_s=min(1.0, window),
                         host=cell.robot, sweep_targets=('two_hosts',))
        after = cell.link_statistics(cell.controller)
        shm = {name: len(shared_memory_segments(proc.pid)) for name, proc in procs.items()}
    finally:
        for proc in procs.values():
            cell.stop(proc)
    if result.get('error'):
        raise RuntimeError(result['error'])
    out = {'link': {key: after[key] - before[key] for key in after}, 'shm_segments': shm}
    out.update({name: _target_summary(result['targets'][name]) for name in hosts})
    return out


ADDED_DELAY = 0.004
"""Delay added to sim_plant's ``plant.delay`` in the ``two_hosts.added_delay`` runs [s]."""

_MARGIN_FACTORS = (0.95, 1.05)
"""Gain scales of the margin runs, in units of the predicted margin: close enough for the
growth rate to be linear in the scale (0.9 and 1.1 read 2 % low at 8 ms, where the growth
rate bends above the margin), far enough for it to stand out (about 0.6/s)."""
_SETPOINT_STEP = 1.0    # [N] the small set-point step that excites the margin runs
_LINEAR_LIMIT = 2.0     # [N] force deviation up to which a margin run is fitted (no saturation)


def _identified(recorded, expected_delay):
    """
    Identify the loop from a run's ``~/state`` commands and ``wrench`` forces (by stamp).

    The forcectl identification (:func:`forcectl_ros.analysis.identification.identify`)
    with the simulator's forward-Euler robot, the model sim_plant steps.
    """
    from ..analysis.identification import IdentificationSettings, identify
    from ..base.params import resolve

    state = {int(k): v for k, v in recorded['state'].items()}
    wrench = {int(k): v for k, v in recorded['wrench'].items()}
    stamps = sorted(set(state) & set(wrench))
    if len(stamps) < 2:
        return {'skipped': f'{len(stamps)} samples with both a command and a force'}
    t = (np.array(stamps) - stamps[0]) * 1e-9
    settings = IdentificationSettings.from_params(resolve({}), robot='euler')
    fit = identify(t, [state[k][2] for k in stamps], [wrench[k][0] for k in stamps], settings)
    return {'delay_ms': fit.delay * 1e3, 'delay_std_ms': fit.delay_std * 1e3,
            'expected_delay_ms': expected_delay * 1e3,
            'stiffness': fit.stiffness, 'robot_time_constant': fit.robot_time_constant,
            'excited': fit.excited, 'reason': fit.reason, 'samples': fit.samples,
            'rms_percent': fit.rms_percent}


def _first_moving(truth):
    return next(k for k in sorted(truth) if truth[k][3] > 0.0)


def _growth_rate(t, deviation, start):
    """Growth rate [1/s] of the oscillation in ``deviation`` after ``start``, up to 2 N."""
    from ..analysis.oscillation import find_oscillation

    first = int(np.searchsorted(t, start))
    over = np.nonzero(np.abs(deviation[first:]) > _LINEAR_LIMIT)[0]
    end = first + int(over[0]) if over.size else len(t)
    return find_oscillation(t[first:end], deviation[first:end]).growth_rate


def margin_from_growth(points):
    """
    Return the gain scale where the oscillation neither grows nor decays.

    Parameters
    ----------
    points : sequence of tuple
        Two ``(gain scale, growth rate [1/s])`` measurements, one on each side of the
        margin; the growth rate is close to linear in the scale there.

    Returns
    -------
    float
        The scale of growth rate 0 by linear interpolation (``nan`` if the rates are
        equal or not finite).

    Examples
    --------
    >>> round(margin_from_growth([(2.7, -1.25), (3.3, 1.25)]), 6)
    3.0
    """
    (low, rate_low), (high, rate_high) = points
    if not (math.isfinite(rate_low) and math.isfinite(rate_high)) or rate_low == rate_high:
        return math.nan
    return low - rate_low * (high - low) / (rate_high - rate_low)


def _offline_margin_run(params, scale, gains, duration):
    """Offline counterpart of a margin run: 50 N steady contact, gains x scale, +1 N step."""
    from ..runtime.simulation import simulate

    f_d = params['force_setpoint']
    p = params.replace(**{'pid.kp': scale * gains.kp, 'pid.kd': scale * gains.kd,
                          'pid.ki': scale * gains.ki, 'pid.derivative_on': 'measurement',
                          'force_setpoint': f_d + _SETPOINT_STEP,
                          'plant.initial_penetration': f_d / params['plant.stiffness']})
    result = simulate(p, 'step', duration)
    return _growth_rate(result.t, f_d + _SETPOINT_STEP - result.true_force, 0.1)


def two_hosts_added_delay(cell, *, extra_delay=ADDED_DELAY, transport_delay_ms=0.0,
                          quick=False, env=None):
    """
    Show that the design for a larger delay predicts what the loop across the hosts does.

    sim_plant's ``plant.delay`` is raised by ``extra_delay``; the loop's delay is that plus
    the measured ``transport_delay_ms``.  The speed design for that delay gives gains, their
    gain margin and ``v_max``; the loop across the hosts then shows them:

    ``v_max``
        The designed gains on the ramp surface at the designed ``v_max``: the loop's peak
        force error after the ramp's onset, against ``task.max_force_error``; the loop is
        linear there, so its own ``v_max`` is ``v * e_max / peak``.  With the design for
        the smaller delay at its own ``v_max`` (not ``quick``) the error exceeds ``e_max``.
    ``margin``
        The designed gains scaled live to 0.95 and 1.05 times the predicted margin (the
        sampled loop with sim_plant's Euler robot), then a 1 N set-point step: the growth
        rate of the oscillation (negative: it decays) interpolated to zero is the margin
        the loop shows.
    ``identification``
        The supervised step with the added delay, identified from the controller's
        commands and the sensor's forces (the forcectl identification): the delay it finds.

    Returns
    -------
    dict
        ``design`` (gains, predicted margins, ``v_max``), ``v_max`` (predicted, observed,
        peak errors loop and offline, fidelity), ``nominal_design`` (the smaller delay's
        design on this loop), ``margin`` (predicted, observed, the runs),
        ``identification`` (the loop with the added delay identified from a step: the
        delay found against the loop's).
    """
    from ..analysis.margins import discrete_margins
    from ..analysis.model import plant_from_params
    from ..base.params import resolve
    from ..design.speed_design import design
    from ..runtime.plant import Surface
    from ..runtime.simulation import Scenario, simulate

    base = env or _env()
    nominal = resolve({})
    rate = nominal['control.rate']
    plant_delay = nominal['plant.delay'] + extra_delay
    transport = transport_delay_ms * 1e-3
    loop = resolve({'plant.delay': plant_delay + transport})
    designed = design(loop)
    gains = designed.gains
    sim_margin = discrete_margins(plant_from_params(loop), gains, rate, robot='euler')
    e_max = nominal['task.max_force_error']
    f_d = nominal['force_setpoint']
    doc = {'extra_delay_ms': extra_delay * 1e3, 'plant_delay_ms': plant_delay * 1e3,
           'loop_delay_ms': (plant_delay + transport) * 1e3,
           'design': {'kp': gains.kp, 'kd': gains.kd, 'ki': gains.ki, 'v_max': designed.v_max,
                      'gain_margin': sim_margin.gain_margin,
                      'gain_margin_physical_robot': designed.discrete.gain_margin,
                      'phase_margin_deg': sim_margin.phase_margin_deg,
                      'binding_constraint': designed.binding_constraint}}
    whole = round(transport * rate) / rate     # the offline plant's delay is whole samples

    def speed_run(run_gains, speed):
        start = 1.5 * speed                     # onset 1.5 s of travel after contact
        surface = {'surface.profile': 'ramp', 'surface.start': start}
        values = {'pid.kp': run_gains.kp, 'pid.kd': run_gains.kd, 'pid.ki': run_gains.ki,
                  'task.tangential_velocity': speed}
        recorded = two_hosts_loop(cell, 3.5, plant_values={'plant.delay': plant_delay,
                                                           **surface},
                                  controller_values=values | {'plant.delay': plant_delay
                                                              + transport},
                                  env=base)
        truth = recorded['truth']
        after = [abs(f_d - data[1]) for data in truth.values() if data[4] >= start]
        if not after:
            reached = max((data[4] for data in truth.values()), default=math.nan)
            raise RuntimeError(f'the tool never reached the ramp at y = {start:.4f} m in '
                               f'{len(truth)} samples (y at most {reached:.4f} m)')
        peak = max(after)
        k0 = _first_moving(truth)
        params = resolve({'plant.delay': plant_delay + whole, **surface, **values})
        scenario = Scenario(name='surface', duration=4.0, setpoint=f_d, initial_force=0.0,
                            surface=Surface.from_params(params), tangential_velocity=0.0,
                            y0=0.0, onset=0.0, period=math.nan)
        offline = simulate(params, scenario, supervised=True)
        j0 = int(np.argmax(offline.x > 0.0))
        onset = offline.y >= start
        diffs = [truth[k0 + i][2] - offline.measured_force[j0 + i]
                 for i in range(len(offline.t) - j0) if k0 + i in truth]
        return {'tangential_velocity': speed, 'peak_error_n': peak,
                'offline_peak_error_n': float(np.max(np.abs(f_d - offline.true_force[onset]))),
                'fidelity_rms_percent': 100.0 * math.sqrt(sum(d * d for d in diffs)
                                                          / len(diffs)) / f_d,
                'samples': len(diffs)}

    run = speed_run(gains, designed.v_max)
    doc['v_max'] = run | {'predicted': designed.v_max, 'max_force_error_n': e_max,
                          'observed': designed.v_max * e_max / run['peak_error_n']}
    doc['v_max']['ratio'] = doc['v_max']['observed'] / designed.v_max
    if not quick:
        older = design(resolve({'plant.delay': nominal['plant.delay'] + transport}))
        run = speed_run(older.gains, older.v_max)
        doc['nominal_design'] = run | {
            'kp': older.gains.kp, 'kd': older.gains.kd, 'v_max': older.v_max,
            'gain_margin': discrete_margins(plant_from_params(loop), older.gains, rate,
                                            robot='euler').gain_margin}
    runs = []
    switch, step, duration = 2.0, 2.2, 4.0   # the step to f_d has settled (< 1 mN) at 2 s
    for factor in _MARGIN_FACTORS:
        scale = factor * sim_margin.gain_margin
        values = {'pid.kp': gains.kp, 'pid.kd': gains.kd, 'pid.ki': gains.ki,
                  'pid.derivative_on': 'measurement', 'safety.allow_low_margin': True,
                  'safety.oscillation_threshold': 100.0, 'plant.delay': plant_delay + transport}
        recorded = two_hosts_loop(
            cell, duration, plant_values={'plant.delay': plant_delay},
            controller_values=values,
            actions=[(switch, {'pid.kp': scale * gains.kp, 'pid.kd': scale * gains.kd,
                               'pid.ki': scale * gains.ki}),
                     (step, {'force_setpoint': f_d + _SETPOINT_STEP})], env=base)
        truth = recorded['truth']
        keys = sorted(truth)
        t = np.array([truth[k][0] for k in keys])
        deviation = f_d + _SETPOINT_STEP - np.array([truth[k][1] for k in keys])
        # The set-point step reached the controller about ``step`` s after the tool first
        # moved (the recorder times the actions from there); the fit starts 0.1 s later.
        begin = truth[_first_moving(truth)][0] + step + 0.1
        runs.append({'factor': factor, 'gain_scale': scale,
                     'growth_rate': _growth_rate(t, deviation, begin),
                     'offline_growth_rate': _offline_margin_run(loop, scale, gains, 2.0)})
    observed = margin_from_growth([(r['gain_scale'], r['growth_rate']) for r in runs])
    doc['margin'] = {'predicted': sim_margin.gain_margin, 'observed': observed,
                     'ratio': observed / sim_margin.gain_margin, 'runs': runs}
    # Identification on the step from touching (the loop's own excitation).
    recorded = two_hosts_loop(cell, 3.0, plant_values={'plant.delay': plant_delay}, state=True,
                              env=base)
    doc['identification'] = _identified(recorded, plant_delay + transport)
    return doc


def two_hosts(window, *, fidelity_duration=3.0, sweep=(), sweep_duration=1.0, added_delay=True,
              quick=False, env=None):
    """
    Measure the loop with the controller on one host and the robot on another (``two_hosts``).

    Builds a :class:`forcectl_ros.tools.netns.Cell` (two network namespaces joined by a veth
    pair), measures the round trip (:func:`two_hosts_latency`) and the closed-loop step
    (:func:`two_hosts_loop`) across it, and removes the cell.

    Returns
    -------
    dict
        ``lost``, ``p50_ms``, ``p99_ms``, ``max_ms``, ``cpu_percent`` (the controller on the
        other host), ``same_host_*`` (the same in the same driver run on one host),
        ``ratio_p99`` (two hosts / same host), ``ratio_p99_slices``, ``max_rate_hz``,
        ``round_trip_added_ms`` (p50 two hosts - p50 same host), ``transport_delay_ms``
        (the extra loop delay the closed loop across the hosts shows: the extra
        ``plant.delay`` that fits the offline run best), ``fidelity_rms_percent`` (RMS
        difference to the offline run with ``plant.delay`` + the transport delay in whole
        samples, % of f_d), ``fidelity`` (the whole comparison), ``link`` (veth packets),
        ``shm_segments``, ``setup``, ``identification`` (the loop identified from the
        step's commands and forces: ``delay_ms`` and the others of :func:`_identified`),
        ``added_delay`` (:func:`two_hosts_added_delay`, not with ``added_delay=False``);
        or ``{'skipped': reason}`` where network namespaces cannot be made.
    """
    from ..base.params import resolve
    from .netns import Cell, NetnsUnavailable

    base = env or _env()
    try:
        cell = Cell()
    except NetnsUnavailable as error:
        return {'skipped': str(error)}
    with cell:
        measured = two_hosts_latency(cell, window, sweep=sweep, sweep_duration=sweep_duration,
                                     env=base)
        recorded = two_hosts_loop(cell, fidelity_duration + 1.0, state=True, env=base)
        addresses = {'robot': cell.robot.address, 'controller': cell.controller.address,
                     'subnet': cell.subnet}
        truth = {k: (data[2], data[3]) for k, data in recorded['truth'].items()}
        loop = compare_with_offline(truth, fidelity_duration)
        transport = loop['extra_delay_ms']
        identified = _identified(recorded, resolve({})['plant.delay'] + transport * 1e-3)
        delayed = {'skipped': 'short run'}
        if added_delay:
            try:
                delayed = two_hosts_added_delay(cell, transport_delay_ms=transport,
                                                quick=quick, env=base)
            except (RuntimeError, subprocess.TimeoutExpired) as error:
                delayed = {'error': str(error)}
    whole = min(int(round(transport)), len(loop['rms_percent_by_extra_delay_ms']) - 1)
    two, same = measured['two_hosts'], measured['same_host']
    doc = {key: two['latency'][key] for key in ('p50_ms', 'p99_ms', 'max_ms', 'lost',
                                                 'cpu_percent', 'sent', 'matching')}
    doc.update({f'same_host_{key}': same['latency'][key]
                for key in ('p50_ms', 'p99_ms', 'max_ms', 'lost', 'cpu_percent')})
    doc.update({
        'ratio_p99': _ratio(two['latency']['p99_ms'], same['latency']['p99_ms']),
        'ratio_p99_slices': _slice_ratio(two['slice_p99_ms'], same['slice_p99_ms']),
        'round_trip_added_ms': two['latency']['p50_ms'] - same['latency']['p50_ms'],
        'max_rate_hz': two['max_rate_hz'],
        'sweep': two['sweep'],
        'transport_delay_ms': transport,
        'fidelity_rms_percent': loop['rms_percent_by_extra_delay_ms'][whole],
        'fidelity': loop,
        'link': measured['link'],
        'shm_segments': measured['shm_segments'] | {'loop_controller': recorded['shm_segments']},
        'setup': TWO_HOSTS_SETUP | {'addresses': addresses},
        'identification': identified,
        'added_delay': delayed,
    })
    return doc


# ------------------------------------------------------------------------------ core
def _timed(func, repeat):
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        func()
        times.append(time.perf_counter() - start)
    return min(times), percentile(times, 50)


def core_speed(quick=False):
    """
    Time the core: margins of one loop, a 200 x 200 design sweep, 60 s simulations.

    The design sweep is the paper's Figs. 16/18 grid: 200 control magnitudes ``K_GM``
    (0.05 .. 1.0 of the gain margin) x 200 disturbance frequencies (0.1 .. 100 rad/s): the
    sine force-error amplitude ``|K / (1 + L(jw))| A`` at every point and the gain margin of
    every ``K_GM`` loop (200 :func:`stability_margins`).

    Returns
    -------
    dict
        Seconds (``*_s``: median of the repeats) or milliseconds (``*_ms``).
    """
    import numpy as np

    from ..analysis.margins import stability_margins
    from ..analysis.model import gains_from_params, plant_from_params, sensitivity_force_response
    from ..base.params import resolve
    from ..runtime.simulation import simulate, simulate_linear

    params = resolve({'surface.profile': 'flat'})
    plant = plant_from_params(params)
    gains = gains_from_params(params)
    repeat = 3 if quick else 10
    _, margins_s = _timed(lambda: stability_margins(plant, gains), repeat * 3)
    gm = stability_margins(plant, gains).gain_margin
    scales = np.linspace(0.05, 1.0, 200) * gm
    omega = np.logspace(-1, 2, 200)

    def sweep():
        grid = np.empty((200, 200))
        margins = np.empty(200)
        for i, scale in enumerate(scales):
            scaled = gains.scaled(scale)
            grid[i] = np.abs(sensitivity_force_response(plant, scaled, omega)) * 0.01
            margins[i] = stability_margins(plant, scaled).gain_margin
        return grid, margins

    _, sweep_s = _timed(sweep, 1 if quick else 3)
    _, nonlinear_s = _timed(lambda: simulate(params, 'step', 60.0), 1 if quick else 3)
    _, supervised_s = _timed(lambda: simulate(params, 'step', 60.0, supervised=True),
                             1 if quick else 2)
    _, linear_s = _timed(lambda: simulate_linear(plant, gains, 60.0), repeat)
    return {
        'margins_ms': margins_s * 1e3,
        'design_sweep_200x200_s': sweep_s,
        'simulate_60s_nonlinear_s': nonlinear_s,
        'simulate_60s_supervised_s': supervised_s,
        'simulate_60s_linear_ms': linear_s * 1e3,
        'adaptation': adaptation_cost(quick),
    }


def adaptation_cost(quick=False):
    """
    Time what the stiffness adaptation adds to ``Supervisor.on_sample``, per sample.

    A recorded stream of 8 s (the paper's PD crossing a 3 000 -> 15 000 -> 3 000 N/m part
    with noise 0.2 N, ``adapt.mode: schedule``) is fed to a fresh supervisor with the
    adaptation and to one without it; the difference of the two loops' times per sample.
    Twice: with the dither (``adapt.dither_amplitude`` 0.02 m/s: the estimator, its
    lock-in, observer, dither and schedule all work) and without it (the estimator,
    observer and schedule: what the adaptation costs without the optional dither), each on
    its own recorded stream.  No plant, no ROS.

    Returns
    -------
    dict
        With the dither: ``off_us``, ``schedule_us``, ``monitor_us`` (per ``on_sample``
        call [us], the fastest of the repeats) and ``added_us`` (schedule minus off);
        ``without_dither`` the same four keys without it; ``samples`` per stream.
    """
    from ..base.params import load_parameters
    from ..runtime.adaptation import AdaptSettings, attach
    from ..runtime.control_law import ControlLawSettings, ForceControlLaw
    from ..runtime.simulation import simulate
    from ..runtime.supervisor import SafetySettings, Supervisor

    def timed(dither):
        params = load_parameters(None, [
            'adapt.mode=schedule', f'adapt.dither_amplitude={dither}', 'sensor.noise_std=0.2',
            'surface.stiffness_positions=[0.02, 0.05]',
            'surface.stiffness_values=[15000, 3000]'])
        stream = [float(f) for f in
                  simulate(params, 'ramp', 8.0, supervised=True).measured_force]
        stamps = [k * 0.001 for k in range(len(stream))]

        def loop(mode):
            def run():
                law = ForceControlLaw(ControlLawSettings.from_params(params))
                law.reset(filtered_force=params['force_setpoint'])
                supervisor = Supervisor(law, SafetySettings.from_params(params))
                attach(supervisor, AdaptSettings.from_params(params.replace(
                    **{'adapt.mode': mode})))
                supervisor.enable(True)
                on_sample = supervisor.on_sample
                start = time.perf_counter()
                for force, stamp in zip(stream, stamps):
                    on_sample(force, stamp, stamp)
                return time.perf_counter() - start
            return min(run() for _ in range(2 if quick else 5)) / len(stream) * 1e6

        off, monitor, schedule = loop('off'), loop('monitor'), loop('schedule')
        return {'off_us': off, 'monitor_us': monitor, 'schedule_us': schedule,
                'added_us': schedule - off}, len(stream)

    with_dither, samples = timed(0.02)
    without_dither, _ = timed(0.0)
    return dict(with_dither, without_dither=without_dither, samples=samples)


def design_service_latency(requests=10, env=None):
    """
    Time ``~/design`` requests to a ``design_service`` process just started (p50/p99 [ms]).

    The first request, sent as soon as the service appears, is reported on its own
    (``first_ms``) beside the later ones (``later_p50_ms``): the node warms up before it
    offers the service, so the two should agree.
    """
    import rclpy
    from rclpy.context import Context
    from std_srvs.srv import Trigger

    env = env or _env()
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    namespace = f'/bench_{os.getpid()}_design'
    proc = _start([os.path.join(_VENV_BIN, 'design_service'), '--ros-args', '-r',
                   f'__ns:={namespace}'], env)
    context = Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node('bench_design_client', context=context, namespace=namespace)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    client = node.create_client(Trigger, f'{namespace}/force_design/design')
    times, ok = [], 0
    try:
        deadline = time.monotonic() + 30.0
        while not client.service_is_ready() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if not client.service_is_ready():
            raise RuntimeError('design_service did not start')
        for _ in range(requests):
            start = time.perf_counter()
            future = client.call_async(Trigger.Request())
            end = time.monotonic() + 30.0
            while not future.done() and time.monotonic() < end:
                executor.spin_once(timeout_sec=0.01)
            times.append(time.perf_counter() - start)
            ok += bool(future.done() and future.result().success)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        _stop(proc)
    later = times[1:] or times
    return {'p50_ms': percentile(times, 50) * 1e3, 'p99_ms': percentile(times, 99) * 1e3,
            'first_ms': times[0] * 1e3, 'later_p50_ms': percentile(later, 50) * 1e3,
            'requests': requests, 'successful': ok}


# ------------------------------------------------------------------------------ the run
def run_bench(quick=False, window=None, progress=None):
    """
    Run every section; return the JSON document (a dict).

    Parameters
    ----------
    quick : bool
        Short windows, fewer experiments (under 60 s).
    window : float, optional
        1 kHz measurement window per target [s] (default 20 s, quick 3 s); also scales the
        other sections down when small (the smoke test).
    progress : callable, optional
        Called with a text line per finished section.
    """
    say = progress or (lambda text: None)
    started = time.monotonic()
    window = float(window) if window is not None else (3.0 if quick else 20.0)
    short = window < 2.0
    env = _env()
    doc = {'machine': machine(), 'quick': bool(quick), 'window_s': window}
    sweep_duration = 0.5 if short or quick else 2.0
    sweep = _SWEEP[1:3] if short else _SWEEP
    main = measure_latency(('controller', 'relay', 'controller_adapt'), window, sweep=sweep,
                           sweep_duration=sweep_duration, env=env)
    controller, relay, adapt = main['controller'], main['relay'], main['controller_adapt']
    say(f'controller: p99 {controller["latency"]["p99_ms"]:.3f} ms, relay: p99 '
        f'{relay["latency"]["p99_ms"]:.3f} ms')
    doc['latency'] = {
        'rate_hz': 1000.0, 'controller': controller['latency'], 'relay': relay['latency'],
        'ratio_p99': _ratio(controller['latency']['p99_ms'], relay['latency']['p99_ms']),
        'ratio_p50': _ratio(controller['latency']['p50_ms'], relay['latency']['p50_ms']),
        'ratio_p99_slices': _slice_ratio(controller['slice_p99_ms'], relay['slice_p99_ms']),
        'controller_adapt': adapt['latency'],
        'ratio_p99_adapt': _ratio(adapt['latency']['p99_ms'], relay['latency']['p99_ms']),
        'ratio_p99_adapt_slices': _slice_ratio(adapt['slice_p99_ms'], relay['slice_p99_ms']),
        'setup': {'controller': 'force_controller console script as deployed: EventsExecutor '
                                'spin_once loop, no ~/state subscriber, replies paired in '
                                'arrival order',
                  'relay': 'bare relay on the same executor (EventsExecutor spin_once loop)',
                  'controller_adapt': 'the controller with ' + ', '.join(ADAPT_PARAMS),
                  'interleaved_slice_s': min(1.0, window),
                  'slices': len(controller['slice_p99_ms'])}}
    doc['max_rate'] = {'controller_hz': controller['max_rate_hz'],
                       'controller_adapt_hz': adapt['max_rate_hz'],
                       'relay_hz': relay['max_rate_hz'], 'criterion': 'no loss, p99 < 2 ms',
                       'controller_sweep': controller['sweep'], 'relay_sweep': relay['sweep']}
    experiments = {}
    if not short:
        exp_window = 1.5 if quick else 5.0
        groups = [('relay_single', 'relay_single_new_message',
                   'controller_with_state_subscriber')]
        if not quick:
            groups[0] += ('controller_single', 'relay_spin_once', 'controller_spin_once')
            # Each alone: their backlog would spill into the other targets' slices.
            groups += [('relay_multi',), ('controller_multi',)]
        for group in groups:
            try:
                for name, result in measure_latency(group, exp_window, env=env).items():
                    experiments[name] = result['latency']
            except (RuntimeError, subprocess.TimeoutExpired) as error:
                experiments.update({name: {'error': str(error)} for name in group})
        say(f'experiments: {len(experiments)}')
    doc['experiments'] = experiments
    doc['fidelity'] = fidelity(1.0 if short else (2.0 if quick else 3.0), env=env)
    say(f'fidelity: {doc["fidelity"]["rms_percent"]:.3f} % of f_d')
    doc['two_hosts'] = two_hosts(window, sweep=sweep, sweep_duration=sweep_duration, env=env,
                                 fidelity_duration=1.0 if short else (2.0 if quick else 3.0),
                                 added_delay=not short, quick=quick)
    say(_two_hosts_line(doc['two_hosts']))
    doc['core'] = core_speed(quick or short)
    doc['core']['design_service'] = design_service_latency(2 if short else (3 if quick else 10),
                                                           env=env)
    say('core speed')
    from .identify_bench import identification_bench

    doc['identification'] = identification_bench(quick or short, dds=not short, env=env)
    say('identification')
    doc['machine']['load_average_after'] = list(os.getloadavg())
    doc['duration_s'] = time.monotonic() - started
    return doc


def _ratio(numerator, denominator):
    return numerator / denominator if denominator > 0 else math.nan


def _slice_ratio(controller, relay):
    """Median over the interleaved slice pairs of controller p99 / relay p99."""
    ratios = [c / r for c, r in zip(controller, relay)
              if math.isfinite(c) and math.isfinite(r) and r > 0]
    return percentile(ratios, 50)


def _two_hosts_line(section):
    if 'skipped' in section:
        return f'two hosts: skipped ({section["skipped"]})'
    return (f'two hosts: p99 {section["p99_ms"]:.3f} ms (same host '
            f'{section["same_host_p99_ms"]:.3f} ms), {section["lost"]} lost, transport delay '
            f'{section["transport_delay_ms"]:.2f} ms')


def _two_hosts_report(section):
    """Text lines of the ``two_hosts`` section."""
    if 'skipped' in section:
        return ['', f'two hosts: skipped ({section["skipped"]})']
    where = section['setup']['addresses']
    lines = ['', f'two hosts (robot {where["robot"]}, controller {where["controller"]}, UDPv4)',
             'round trip at 1 kHz            p50 [ms]  p99 [ms]  max [ms]  lost  CPU [% core]']
    for label, key in (('controller, other host', ''), ('controller, same host', 'same_host_')):
        row = [_fmt(section[key + name]) for name in ('p50_ms', 'p99_ms', 'max_ms')]
        lines.append(f'{label:<30}  {row[0]:>8}  {row[1]:>8}  {row[2]:>8}  '
                     f'{section[key + "lost"]:>4}  {_fmt(section[key + "cpu_percent"], 1):>12}')
    fid, link = section['fidelity'], section['link']
    lines += [f'ratio p99 two hosts/same host: {_fmt(section["ratio_p99"])} (slice pairs '
              f'{_fmt(section["ratio_p99_slices"])}); p50 added by the network '
              f'{_fmt(section["round_trip_added_ms"])} ms; highest sustainable rate '
              f'{section["max_rate_hz"]:g} Hz',
              f'controller host: {link["rx_packets"]} packets in, {link["tx_packets"]} out on '
              f'its link, {section["shm_segments"]["two_hosts"]} shared-memory segments',
              f'closed loop across the hosts: transport delay '
              f'{_fmt(section["transport_delay_ms"], 2)} ms; RMS '
              f'{_fmt(section["fidelity_rms_percent"])} % of f_d against the offline run with '
              f'it added ({fid["samples"]} samples, {fid["missing"]} missing)']
    added = section.get('added_delay', {})
    if 'error' in added:
        return lines + [f'added delay: failed: {added["error"][:300]}']
    if 'skipped' in added or not added:
        return lines + [f'added delay: skipped ({added.get("skipped", "not run")})']
    speed, margin, design = added['v_max'], added['margin'], added['design']
    lines += [f'plant.delay + {added["extra_delay_ms"]:g} ms (loop {added["loop_delay_ms"]:.2f} '
              f'ms): design kp {design["kp"]:.5g}, kd {design["kd"]:.5g}',
              f'  v_max predicted {speed["predicted"]:.4f} m/s, shown by the loop '
              f'{speed["observed"]:.4f} m/s (peak error {speed["peak_error_n"]:.3f} N at the '
              f'predicted speed, offline {speed["offline_peak_error_n"]:.3f} N, e_max '
              f'{speed["max_force_error_n"]:g} N; fidelity '
              f'{_fmt(speed["fidelity_rms_percent"])} %)',
              f'  gain margin predicted {margin["predicted"]:.3f}, shown by the loop '
              f'{_fmt(margin["observed"])} (growth '
              + ', '.join(f'{r["growth_rate"]:+.2f}/s at {r["factor"]:g}x' for r in margin['runs'])
              + ')']
    if 'nominal_design' in added:
        old = added['nominal_design']
        lines.append(f'  the design for the shorter delay at its v_max {old["v_max"]:.4f} m/s: '
                     f'peak error {old["peak_error_n"]:.3f} N (offline '
                     f'{old["offline_peak_error_n"]:.3f} N)')
    nominal = section.get('identification', {})
    if 'identification' in added:
        ident = added['identification']
        lines.append('  identified T: ' + (
            f'skipped ({ident["skipped"]})' if 'skipped' in ident else
            f'{ident["delay_ms"]:.3f} +- {ident["delay_std_ms"]:.3f} ms (loop '
            f'{ident["expected_delay_ms"]:.2f} ms; {_fmt(nominal.get("delay_ms", math.nan), 2)}'
            f' ms identified without the added delay)'))
    return lines


def _fmt(value, digits=3):
    if isinstance(value, float):
        return '-' if not math.isfinite(value) else f'{value:.{digits}f}'
    return str(value)


def format_report(doc):
    """Return the benchmark document as text tables."""
    lat = doc['latency']
    lines = [f'machine: {doc["machine"]["cpu"]}, {doc["machine"]["cores"]} cores, '
             f'Python {doc["machine"]["python"]}, rclpy {doc["machine"]["rclpy"]}, '
             f'load {doc["machine"]["load_average"][0]:.2f} before / '
             f'{doc["machine"]["load_average_after"][0]:.2f} after', '',
             'round trip at 1 kHz   p50 [ms]  p99 [ms]  max [ms]  lost  CPU [% core]']
    for name in ('controller', 'controller_adapt', 'relay'):
        if name not in lat:
            continue
        r = lat[name]
        lines.append(f'{name:<20}  {_fmt(r["p50_ms"]):>8}  {_fmt(r["p99_ms"]):>8}  '
                     f'{_fmt(r["max_ms"]):>8}  {r["lost"]:>4}  {_fmt(r["cpu_percent"], 1):>12}')
    lines.append(f'ratio p99 controller/relay: {_fmt(lat["ratio_p99"])} (median of the '
                 f'{lat["setup"]["slices"]} slice pairs: '
                 f'{_fmt(lat["ratio_p99_slices"])}); node receive->publish '
                 f'mean {_fmt(lat["controller"]["node_latency_mean_us"], 1)} us, max '
                 f'{_fmt(lat["controller"]["node_latency_max_us"], 1)} us')
    if 'controller_adapt' in lat:
        lines.append(f'ratio p99 controller_adapt/relay: {_fmt(lat["ratio_p99_adapt"])} '
                     f'(slice pairs {_fmt(lat["ratio_p99_adapt_slices"])}); node '
                     'receive->publish mean '
                     f'{_fmt(lat["controller_adapt"]["node_latency_mean_us"], 1)} us')
    lines.append(f'highest sustainable rate (no loss, p99 < 2 ms): controller '
                 f'{doc["max_rate"]["controller_hz"]:g} Hz, relay '
                 f'{doc["max_rate"]["relay_hz"]:g} Hz')
    if doc['experiments']:
        lines += ['', 'experiment (1 kHz)                  p50 [ms]  p99 [ms]  lost  CPU [% core]']
        for name, r in doc['experiments'].items():
            if 'error' in r:
                lines.append(f'{name:<34}  error: {r["error"][:60]}')
                continue
            lines.append(f'{name:<34}  {_fmt(r["p50_ms"]):>8}  {_fmt(r["p99_ms"]):>8}  '
                         f'{r["lost"]:>4}  {_fmt(r["cpu_percent"], 1):>12}')
    fid = doc['fidelity']
    core = doc['core']
    lines += ['', f'fidelity: RMS {_fmt(fid["rms_percent"])} % of f_d over '
              f'{fid["duration_s"]:g} s ({fid["samples"]} samples, {fid["missing"]} missing), '
              f'extra effective delay {_fmt(fid["extra_delay_ms"], 2)} ms '
              f'(RMS at the fit {_fmt(fid["rms_percent_at_fit"])} %)']
    if 'two_hosts' in doc:
        lines += _two_hosts_report(doc['two_hosts']) + ['']
    lines += [f'core: margins {_fmt(core["margins_ms"], 2)} ms, 200x200 design sweep '
              f'{_fmt(core["design_sweep_200x200_s"])} s, simulate 60 s nonlinear '
              f'{_fmt(core["simulate_60s_nonlinear_s"])} s (supervised '
              f'{_fmt(core["simulate_60s_supervised_s"])} s), linear '
              f'{_fmt(core["simulate_60s_linear_ms"], 2)} ms',
              f'adaptation: Supervisor.on_sample {_fmt(core["adaptation"]["off_us"], 2)} us '
              f'off, {_fmt(core["adaptation"]["monitor_us"], 2)} us monitor, '
              f'{_fmt(core["adaptation"]["schedule_us"], 2)} us schedule with dither '
              f'(+{_fmt(core["adaptation"]["added_us"], 2)} us per sample; without the '
              f'dither +{_fmt(core["adaptation"]["without_dither"]["added_us"], 2)} us)',
              f'design service: first request {_fmt(core["design_service"]["first_ms"], 1)} '
              f'ms, later p50 {_fmt(core["design_service"]["later_p50_ms"], 1)} ms; p50 '
              f'{_fmt(core["design_service"]["p50_ms"], 1)} ms, p99 '
              f'{_fmt(core["design_service"]["p99_ms"], 1)} ms '
              f'({core["design_service"]["successful"]}/{core["design_service"]["requests"]} '
              'successful)',
              f'bench time {doc["duration_s"]:.1f} s']
    if 'identification' in doc:
        from .identify_bench import format_identification

        lines[-1:-1] = format_identification(doc['identification'])
    return '\n'.join(lines)




def add_arguments(parser):
    """Add the options of ``forcectl bench`` to ``parser``."""
    import argparse

    parser.add_argument('--json', action='store_true', help='print one JSON document')
    parser.add_argument('--quick', action='store_true', help='short windows (under 60 s)')
    parser.add_argument('--window', type=finite_number, default=None, help=argparse.SUPPRESS)


def failures(doc):
    """
    Return what in a bench document failed (one line each; empty when nothing did).

    A measurement that could not be made (a section's ``error``) and the identification's
    checks against its tolerances fail; numbers that are only reported (latencies, a
    real-time fit the machine's load refused) do not.
    """
    lines = []
    for name, experiment in (doc.get('experiments') or {}).items():
        if isinstance(experiment, dict) and 'error' in experiment:
            lines.append(f'experiment {name}: {experiment["error"]}')
    identification = doc.get('identification') or {}
    if identification and not identification.get('passed', True):
        lines.append('identification: a case is outside its tolerances (the table says which)')
    for key in ('dds', 'dds_real_time'):
        if 'error' in (identification.get(key) or {}):
            lines.append(f'identification {key}: {identification[key]["error"]}')
    return lines


def run(args):
    """Run ``forcectl bench``; print the tables or the JSON document; return 0 or 1."""
    if args.window is not None and not args.window > 0:
        from ..base.errors import ParameterError
        raise ParameterError('--window', f'must be > 0 (got {args.window!r})')
    quiet = args.json
    doc = run_bench(args.quick, args.window,
                    progress=None if quiet else (lambda text: print(f'  {text}',
                                                                    file=sys.stderr)))
    if args.json:
        print(json.dumps(to_jsonable(doc), indent=2))
    else:
        print(format_report(doc))
    failed = failures(doc)
    for line in failed:
        print(f'forcectl bench: failed: {line}', file=sys.stderr)
    return 1 if failed else 0
