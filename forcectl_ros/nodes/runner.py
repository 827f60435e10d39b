"""
The ``main()`` of every node executable (the ros2/demos pattern).

``rclpy.init``, build the node, spin, leave quietly on Ctrl-C or an external
shutdown, and always destroy the node and ``rclpy.try_shutdown()``.  An invalid
parameter at start prints one line ``<program>: error: <key>: <rule>`` on
stderr and exits with status 2, and so does a ROS argument rcl cannot parse (a bad
``-p`` rule, a missing ``--params-file``).
"""

import sys

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from ..errors import ForceCtlError

__all__ = ['run']


def run(node_factory, args=None, *, program, executor_factory=SingleThreadedExecutor):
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
        Builds the executor.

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
