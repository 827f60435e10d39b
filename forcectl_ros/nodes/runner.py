"""
The ``main()`` of every node executable (the ros2/demos pattern).

``--help`` (or ``-h``) before ``--ros-args`` prints what the node does, its topics and
services (the node module's docstring), every parameter it reads with default and rule
(from the one schema) and where they are documented, and exits 0 without starting ROS.

Otherwise ``rclpy.init``, build the node, spin, and leave cleanly on Ctrl-C (SIGINT),
SIGTERM or an external shutdown: exit status 0, no traceback, no error line.  rclpy's own
signal handlers are not installed (``SignalHandlerOptions.NO``): they shut the context down
from the signal, while a timer or subscription callback may be publishing (``Failed to
publish: publisher's context is invalid``) or ``spin_once`` is waiting on it (``Unable to
convert call argument``).  Here a signal only sets a flag; the spin loop (``spin_once`` with
a 0.1 s timeout) sees it, stops dispatching, and only then the executor is shut down, the
node destroyed (its timers and subscriptions first) and the context shut down, in that order.
An invalid parameter at start prints one line ``<program>: error: <key>: <rule>`` on stderr
and exits with status 2, and so does a ROS argument rcl cannot parse (a bad ``-p`` rule, a
missing ``--params-file``) or an environment rcl would not take as meant (a
``ROS_DOMAIN_ID`` that is not an integer within 0..232, an unknown
``ROS_AUTOMATIC_DISCOVERY_RANGE``: :mod:`forcectl_ros.nodes.environment`).
"""

import os
import re
import signal
import sys
import threading

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from ..base.errors import ForceCtlError
from .environment import EXECUTOR_ENV, check_ros_environment, executor_choice

__all__ = ['run', 'usage', 'executor_choice', 'make_executor', 'EXECUTOR_ENV', 'SPIN_TIMEOUT']

SPIN_TIMEOUT = 0.1
"""Longest wait of one ``spin_once`` [s]: a signal is acted on within this time."""

_DOCS = ('docs/parameters.md (every parameter, what a run-time change does), docs/nodes.md '
         '(topics, services, conventions) and docs/safety.md (states, faults, what resets them)')


def _wants_help(argv):
    for arg in argv:
        if arg == '--ros-args':
            return False
        if arg in ('-h', '--help'):
            return True
    return False


def _plain(text):
    # numpydoc/RST markup to plain text: ``x`` -> x, :class:`~a.b.C` -> C.
    text = re.sub(r':\w+:`~?(?:\w+\.)*(\w+)`', r'\1', text)
    return text.replace('``', '')


def usage(program, description, scope, read_only=()):
    """
    Return the ``--help`` text of a node executable.

    Parameters
    ----------
    program : str
        Executable name.
    description : str
        What the node does, its topics and services (the node module's docstring).
    scope : str
        Schema scope of the node (``force_controller``, ``sim_plant``, ``force_design``).
    read_only : iterable of str
        Keys that can only be set at start.

    Returns
    -------
    str
    """
    from ..base.params import specs_for

    read_only = frozenset(read_only)
    lines = [f'usage: {program} [-h] [--ros-args [-r __ns:=NS] [-p KEY:=VALUE ...] '
             '[--params-file FILE]]', '', _plain(description or '').strip(), '',
             f'Parameters (every key of the forcectl_ros schema that {program} reads; '
             '-p key:=value or --params-file FILE, e.g. the installed config/paper.yaml; '
             'read-only keys only at start):']
    for name, spec in specs_for(scope).items():
        default = spec.default if spec.default != '' else "''"
        flag = '; read-only' if name in read_only else ''
        lines.append(f'  {name} = {default}  ({spec.rule_text()}{flag})')
        lines.append(f'      {spec.description}')
    lines += ['', f'Documented in {_DOCS} of the forcectl_ros package.']
    return '\n'.join(lines)


def _spin(executor, node, stop):
    context = node.context
    while not stop.is_set() and rclpy.ok(context=context):
        executor.spin_once(timeout_sec=SPIN_TIMEOUT)


def make_executor(choice, context, executor_factory=SingleThreadedExecutor):
    """
    Return the executor ``choice`` (:func:`executor_choice`) names, on ``context``.

    ``'single'`` builds ``executor_factory`` (with ``context`` if it takes one).
    """
    if choice == 'events':
        # Measured on the 2-core bench machine at 1 kHz it halves the executor's CPU cost
        # against SingleThreadedExecutor.spin() (controller 55 % vs 97 % of a core).  Its
        # spin() delivers no callback in rclpy 7.1.6 and ignores SIGINT: only spin_once.
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    try:
        return executor_factory(context=context)
    except TypeError:
        return executor_factory()


def run(node_factory, args=None, *, program, executor_factory=SingleThreadedExecutor,
        events_executor=False, scope=None, read_only=()):
    """
    Run one node until a signal or shutdown.

    Parameters
    ----------
    node_factory : callable
        Builds the node (no argument); may raise :class:`ForceCtlError` for bad parameters.
    args : list of str, optional
        Command line (``None``: ``sys.argv``), with ``--ros-args ...``.
    program : str
        Name used in the error line and the usage.
    executor_factory : callable
        Builds the executor (when the EventsExecutor is not used).
    events_executor : bool
        Spin with rclpy's EventsExecutor (a ``spin_once`` loop) unless the environment
        variable ``FORCECTL_EXECUTOR`` is ``single``; for the nodes on the 1 kHz path.
    scope : str, optional
        Schema scope of the node, for ``--help`` (its parameters).
    read_only : iterable of str
        Its start-only keys, for ``--help``.

    Returns
    -------
    int
        Exit status: 0 after ``--help``, a signal or a normal shutdown; 2 for invalid
        parameters.
    """
    argv = sys.argv if args is None else list(args)
    if _wants_help(argv):
        module = sys.modules.get(getattr(node_factory, '__module__', ''), None)
        try:
            print(usage(program, getattr(module, '__doc__', ''), scope or program, read_only))
            sys.stdout.flush()
        except BrokenPipeError:  # `force_controller --help | head`: the reader left early
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    try:
        check_ros_environment()   # ROS_DOMAIN_ID, discovery range, FORCECTL_EXECUTOR
    except ForceCtlError as error:
        print(f'{program}: error: {error}', file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, on_signal)
    node = executor = None
    status = 0
    try:
        try:
            rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        except RuntimeError as error:  # rcl's own argument errors (bad -p rule, missing file)
            text = str(error).split(', at /')[0]
            print(f'{program}: error: {text}', file=sys.stderr)
            return 2
        try:
            if stop.is_set():
                return 0
            node = node_factory()
            choice = executor_choice('events' if events_executor else 'single')
            executor = make_executor(choice, node.context, executor_factory)
            executor.add_node(node)
            _spin(executor, node, stop)
        except ForceCtlError as error:
            print(f'{program}: error: {error}', file=sys.stderr)
            status = 2
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            # Order matters: no callback runs after the loop; the executor lets go of the
            # node, the node's timers and subscriptions go, then the context.
            if executor is not None:
                executor.shutdown(timeout_sec=1.0)
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    return status
