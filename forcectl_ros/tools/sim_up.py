"""
``forcectl sim``: the three nodes running in simulation, for a user to talk to.

Starts ``sim_plant``, ``force_controller`` and ``design_service`` (the ``force_design``
node, its ``design.apply_to`` set to ``force_controller``) as processes in their own
process groups with the paper's parameters (``--params FILE``, then every ``--set
KEY=VALUE`` as a ``-p`` rule), localhost discovery, on ``--domain`` (default: the
caller's ``ROS_DOMAIN_ID``, else 0, so another shell of the same user sees them
without exporting anything).  Once all three answer (their services are up and the
loop's ``~/state`` flows) it prints what runs where (nodes, processes, logs, topics,
services, the domain) and how to talk to them, then waits.  Ctrl-C (or SIGTERM) stops
all three together (SIGINT, then SIGTERM, then SIGKILL after a grace period) and
prints each exit status; the exit status is 0 when all three stopped cleanly.  A node
that dies meanwhile is named with its last log lines, the others are stopped, exit 1.
"""

import os
import signal
import sys
import tempfile
import threading
import time

from ..base.errors import ForceCtlError

__all__ = ['add_arguments', 'run', 'NODES', 'TOPICS', 'SERVICES']

NODES = (('sim_plant', 'sim_plant', 'robot, surface and force sensor (1 kHz, real time)'),
         ('force_controller', 'force_controller', 'the force controller (PID, force in, '
                                                  'velocity out) with its supervisor'),
         ('design_service', 'force_design', 'gains and v_max on request, pushed to '
                                            'force_controller'))
"""(executable, node name, what it is)."""

TOPICS = (
    ('/wrench', 'geometry_msgs/msg/WrenchStamped', 'sim_plant -> force_controller',
     'the measured force'),
    ('/cmd_vel', 'geometry_msgs/msg/Twist', 'force_controller -> sim_plant',
     'the velocity command'),
    ('/force_controller/state', 'geometry_msgs/msg/Vector3Stamped', 'force_controller',
     'x filtered force [N], y error f_d - f [N], z normal velocity [m/s]'),
    ('/sim_plant/truth', 'std_msgs/msg/Float64MultiArray', 'sim_plant',
     '[time, true_force, measured_force, x, y, surface_x]'),
    ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', 'all', 'state, faults, rates'),
)
"""(topic, type, publisher -> subscriber, content)."""

SERVICES = (
    ('/force_controller/enable', 'std_srvs/srv/SetBool', 'start / stop pressing'),
    ('/force_controller/tare', 'std_srvs/srv/Trigger', 'average the next samples as the bias'),
    ('/force_controller/reset', 'std_srvs/srv/Trigger', 'clear a latched fault'),
    ('/force_design/design', 'std_srvs/srv/Trigger', 'design gains, push them, answer JSON'),
    ('/<node>/set_parameters', 'rcl_interfaces/srv/SetParameters',
     'change a parameter live (e.g. force_setpoint, surface.profile)'),
)
"""(service, type, what it does)."""

_READY_TIMEOUT = 60.0


def add_arguments(parser):
    """Add the options of ``forcectl sim`` to ``parser``."""
    parser.add_argument('--params', metavar='FILE', default=None,
                        help='ROS 2 parameters file for all three nodes (default: '
                             'config/paper.yaml)')
    parser.add_argument('--set', metavar='KEY=VALUE', action='append', default=[],
                        help='override one parameter on every node (repeatable)')
    parser.add_argument('--domain', type=int, default=None, metavar='ID',
                        help='ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)')
    parser.add_argument('--disabled', action='store_true',
                        help='start the controller disabled (call /force_controller/enable)')
    parser.add_argument('--lockstep', action='store_true',
                        help='sim_plant steps once per command instead of in real time '
                             "(the controller's safety.wrench_timeout then at least 10 s: a "
                             'watchdog command would step the plant once more)')
    parser.add_argument('--logs', metavar='DIR', default=None,
                        help="folder for the nodes' logs (default: a new temporary folder)")


def _domain(args):
    from ..nodes.environment import domain_id, environment_domain

    if args.domain is not None:
        return domain_id(args.domain, '--domain')
    return environment_domain()


def _rules(params_file, assignments):
    """Validate ``--set`` on top of the file; return ``-p`` rules (one line errors)."""
    from ..base.params import load_parameters, parse_assignments
    from .processes import ros_value

    merged = load_parameters(params_file, assignments)
    return [f'{key}:={ros_value(merged[key])}' for key in parse_assignments(assignments)]


def _commands(params_file, rules, args):
    from .processes import executable

    controller = [f'autostart:={"false" if args.disabled else "true"}']
    if args.lockstep:
        # no watchdog command into a plant that steps on every command: the timeout at
        # least LOCKSTEP_WRENCH_TIMEOUT (the banner shows it)
        from ..base.params import load_parameters
        from ..nodes.sim_plant import lockstep_wrench_timeout

        timeout = load_parameters(params_file, args.set)['safety.wrench_timeout']
        controller.append(f'safety.wrench_timeout:={lockstep_wrench_timeout(timeout)!r}')
    extra = {
        'sim_plant': [f'lockstep:={"true" if args.lockstep else "false"}'],
        'force_controller': controller,
        'design_service': ['design.apply_to:=force_controller'],
    }
    commands = {}
    for name, _, _ in NODES:
        command = [executable(name), '--ros-args', '--params-file', params_file]
        for rule in [*rules, *extra[name]]:
            command += ['-p', rule]
        commands[name] = command
    return commands


def _wait_ready(domain, processes, stop):
    """Wait until the three nodes answer; return the seconds it took."""
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    from rcl_interfaces.srv import GetParameters
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.signals import SignalHandlerOptions
    from std_srvs.srv import SetBool, Trigger

    from ..nodes.msgs import STATE_QOS

    started = time.monotonic()
    context = Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)
    node = Node('forcectl_sim_probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    states = []
    node.create_subscription(Vector3Stamped, '/force_controller/state', states.append,
                             STATE_QOS)
    clients = [node.create_client(SetBool, '/force_controller/enable'),
               node.create_client(Trigger, '/force_design/design'),
               node.create_client(GetParameters, '/sim_plant/get_parameters')]
    try:
        while not (all(client.service_is_ready() for client in clients) and states):
            for process in processes:
                if not process.alive():
                    raise ForceCtlError(process.failure())
            if stop.is_set():
                return None
            if time.monotonic() - started > _READY_TIMEOUT:
                missing = [client.srv_name for client in clients
                           if not client.service_is_ready()]
                raise ForceCtlError(f'the nodes did not answer within {_READY_TIMEOUT:g} s '
                                    f'(missing: {", ".join(missing) or "~/state"})')
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    return time.monotonic() - started


def _banner(domain, processes, params_file, rules, logs, ready, args):
    lines = [f'forcectl sim: running on ROS_DOMAIN_ID={domain}, '
             f'ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (answering after {ready:.1f} s)',
             f'  parameters: {params_file}' + (f' with {" ".join(rules)}' if rules else ''),
             f'  logs: {logs}', '', 'nodes:']
    for process, (_, node, what) in zip(processes, NODES):
        lines.append(f'  /{node:<17} pid {process.process.pid:<7} {what}')
    lines += ['', 'topics:']
    lines += [f'  {name:<25} {kind:<35} {flow}: {what}' for name, kind, flow, what in TOPICS]
    lines += ['', 'services:']
    lines += [f'  {name:<25} {kind:<35} {what}' for name, kind, what in SERVICES]
    plant = 'lockstep' if args.lockstep else 'real-time'
    state = ('disabled: call /force_controller/enable with data: true' if args.disabled else
             f'enabled: pressing with force_setpoint on a {plant} plant')
    lines += ['', f'the controller is {state}.']
    if args.lockstep:
        from ..nodes.sim_plant import LOCKSTEP_WRENCH_TIMEOUT

        lines.append(f"lockstep: the controller's safety.wrench_timeout is at least "
                     f'{LOCKSTEP_WRENCH_TIMEOUT:g} s (the plant steps on every command; a '
                     'watchdog command would step it once more)')
    lines += ['',
              'talk to them from another shell:',
              f'  export ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST',
              '  ros2 topic echo /force_controller/state          # with a ROS 2 install',
              '  ros2 param set /force_controller force_setpoint 30.0',
              '  ros2 service call /force_design/design std_srvs/srv/Trigger',
              '  # or with the rclpy of this venv (one filtered force, error, command):',
              f'  {sys.executable} -c "import rclpy; from geometry_msgs.msg import '
              "Vector3Stamped; rclpy.init(); n = rclpy.create_node('peek'); "
              "n.create_subscription(Vector3Stamped, '/force_controller/state', "
              "lambda m: print(m.vector), 10); rclpy.spin_once(n, timeout_sec=5)\"",
              '', 'Ctrl-C stops all three.']
    return '\n'.join(lines)


def run(args):
    """
    Run ``forcectl sim`` until Ctrl-C; return the exit status.

    Returns
    -------
    int
        0 when all three nodes stopped cleanly on Ctrl-C / SIGTERM; 1 when a node died
        or did not answer, or did not stop cleanly.
    """
    from ..base.params import default_params_path
    from .processes import DEPRECATED_DISCOVERY, NodeProcess, private_environment, stop_all

    params_file = os.path.abspath(args.params or default_params_path())
    if args.params and not os.path.isfile(params_file):
        from ..base.errors import ParameterError

        raise ParameterError('--params', f'file not found: {args.params}')
    rules = _rules(params_file, args.set)
    domain = _domain(args)
    logs = os.path.abspath(args.logs) if args.logs else tempfile.mkdtemp(prefix='forcectl_sim_')
    os.makedirs(logs, exist_ok=True)
    env = private_environment(domain, log_dir=os.path.join(logs, 'ros'))
    for key in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID'):   # this process's probe too
        os.environ[key] = env[key]
    os.environ.pop(DEPRECATED_DISCOVERY, None)
    commands = _commands(params_file, rules, args)
    processes = [NodeProcess(name, commands[name], os.path.join(logs, f'{name}.log'))
                 for name, _, _ in NODES]
    stop = threading.Event()
    received = []

    def on_signal(signum, frame):
        received.append(signum)
        stop.set()

    main_thread = threading.current_thread() is threading.main_thread()
    saved = {}
    if main_thread:
        for sig in (signal.SIGINT, signal.SIGTERM):
            saved[sig] = signal.signal(sig, on_signal)
    status = 0
    try:
        for process in processes:
            process.start(env)
        ready = _wait_ready(domain, processes, stop)
        if ready is not None:
            print(_banner(domain, processes, params_file, rules, logs, ready, args), flush=True)
        while not stop.is_set():
            dead = [process for process in processes if not process.alive()]
            if dead:
                print(f'forcectl: error: sim: {dead[0].failure()}', file=sys.stderr,
                      flush=True)
                status = 1
                break
            stop.wait(0.2)
    except ForceCtlError as error:
        print(f'forcectl: error: sim: {error}', file=sys.stderr, flush=True)
        status = 1
    finally:
        if main_thread:   # a second Ctrl-C must not leave the nodes running
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, signal.SIG_IGN)
        try:
            print('forcectl sim: stopping the nodes', flush=True)
            stop_all(processes)
        finally:
            for sig, handler in saved.items():
                signal.signal(sig, handler)
    codes = []
    for process in processes:
        code = process.process.returncode if process.process is not None else None
        codes.append(code)
        print(f'  {process.name} exited with status {code}', flush=True)
    if status == 0 and any(code != 0 for code in codes):
        status = 1
    return status
