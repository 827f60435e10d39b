"""
The ``main()`` of every node executable (the ros2/demos pattern).

``rclpy.init``, build the node, spin, leave quietly on Ctrl-C or an external
shutdown, and always destroy the node and ``rclpy.try_shutdown()``.  An invalid
parameter at start prints one line ``<program>: error: <key>: <rule>`` on
stderr and exits with status 2, and so does a ROS argument rcl cannot parse (a bad
``-p`` rule, a missing ``--params-file``).
"""

import os
import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from ..base.errors import ForceCtlError

__all__ = ['run', 'EXECUTOR_ENV']

EXECUTOR_ENV = 'FORCECTL_EXECUTOR'
"""Environment variable choosing the executor of the 1 kHz nodes: ``events`` or ``single``."""


def _spin_events(node):
    """
    Spin ``node`` with rclpy's EventsExecutor in a ``spin_once`` loop until shutdown.

    Measured on the 2-core bench machine at 1 kHz it halves the executor's CPU cost against
    ``SingleThreadedExecutor.spin()`` (controller 55 % vs 97 % of a core).  Its ``spin()``
    delivers no callback in rclpy 7.1.6 and ignores SIGINT, so it is never called here.
    """
    from rclpy.experimental import EventsExecutor

    executor = EventsExecutor(context=node.context)
    executor.add_node(node)
    try:
        while rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown(timeout_sec=0.0)


def run(node_factory, args=None, *, program, executor_factory=SingleThreadedExecutor,
        events_executor=False):
    """
    Run one node until shutdown.

    Parameters
    ----------
    node_factory : callable
        Builds the node (no argument); may raise :class:`ForceCtlError` for bad parameters.
    args : list of str, optional
        Command line (``None``: ``sys.argv``), with ``--ros-args ...``.
    program : str
        Name used in the error line.
    executor_factory : callable
        Builds the executor (when the EventsExecutor is not used).
    events_executor : bool
        Spin with rclpy's EventsExecutor (a ``spin_once`` loop) unless the environment
        variable ``FORCECTL_EXECUTOR`` is ``single``; for the nodes on the 1 kHz path.

    Returns
    -------
    int
        Exit status: 0 after a normal shutdown, 2 for invalid parameters.
    """
    try:
        rclpy.init(args=args)
    except RuntimeError as error:  # rcl's own argument errors (bad -p rule, missing file)
        text = str(error).split(', at /')[0]
        print(f'{program}: error: {text}', file=sys.stderr)
        return 2
    node = None
    status = 0
    try:
        node = node_factory()
        choice = os.environ.get(EXECUTOR_ENV, 'events' if events_executor else 'single')
        if choice not in ('events', 'single'):
            raise ForceCtlError(f'{EXECUTOR_ENV}: must be one of events, single (got {choice!r})')
        if choice == 'events':
            _spin_events(node)
        else:
            executor = executor_factory()
            executor.add_node(node)
            executor.spin()
    except ForceCtlError as error:
        print(f'{program}: error: {error}', file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status
