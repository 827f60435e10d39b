"""
Launch-free helpers for the node tests: private rclpy contexts and node subprocesses.

No mocks: real rclpy, real DDS.  Waiting is always "spin until a condition holds,
with a deadline"; subprocesses are killed in ``close()`` whatever happened.
"""

import os
import signal
import subprocess
import tempfile
import time

import rclpy
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VENV_BIN = os.path.join(REPO, '.venv', 'bin')
PAPER_YAML = os.path.join(REPO, 'config', 'paper.yaml')


def parameter(name, value):
    """Return an ``rclpy.parameter.Parameter`` (floats stay floats, ints stay ints)."""
    return Parameter(name, value=value)


class RosHarness:
    """A private context, one executor and the nodes spun in it."""

    def __init__(self, executor_class=SingleThreadedExecutor):
        self.context = Context()
        rclpy.init(args=[], context=self.context)
        self.executor = executor_class(context=self.context)
        self.nodes = []
        self.client_node = self.add(Node('forcectl_test_client', context=self.context))

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def spin_until(self, condition, timeout, what='condition'):
        # what: a text, or a callable whose text (the state at the timeout) is reported
        deadline = time.monotonic() + timeout
        while not condition():
            if time.monotonic() > deadline:
                text = what() if callable(what) else what
                raise AssertionError(f'timed out after {timeout} s waiting for {text}')
            self.executor.spin_once(timeout_sec=0.005)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.005)

    def call(self, srv_type, name, request, timeout=10.0):
        client = self.client_node.create_client(srv_type, name)
        try:
            self.spin_until(client.service_is_ready, timeout, f'service {name}')
            future = client.call_async(request)
            self.spin_until(future.done, timeout, f'reply of {name}')
            return future.result()
        finally:
            self.client_node.destroy_client(client)

    def set_parameters(self, node_name, values, atomically=False, timeout=10.0):
        """Set parameters through the node's parameter service; return the results."""
        msgs = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        if atomically:
            request = SetParametersAtomically.Request(parameters=msgs)
            return [self.call(SetParametersAtomically, f'/{node_name}/set_parameters_atomically',
                              request, timeout).result]
        request = SetParameters.Request(parameters=msgs)
        return list(self.call(SetParameters, f'/{node_name}/set_parameters', request,
                              timeout).results)

    def close(self):
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        self.executor.shutdown()
        rclpy.shutdown(context=self.context)


class Processes:
    """Node executables started as subprocesses; all killed by ``close()``."""

    def __init__(self):
        self.procs = []
        self.logs = []

    def start(self, executable, *ros_args, env=None, realtime=False):
        """
        Start an executable (a name in the venv's bin, or a path).

        ``realtime`` runs it with the real-time scheduling policy ``SCHED_FIFO`` (priority
        10) where allowed, as a control loop runs on a robot PC (the kernel's RT throttling
        still leaves 5 % to the rest); without the privilege it falls back to ``nice -10``,
        then to the normal policy.
        """
        log = tempfile.TemporaryFile(mode='w+')
        command = [executable if os.sep in executable else os.path.join(VENV_BIN, executable)]
        if ros_args:
            command += ['--ros-args', *ros_args]

        def raise_priority():
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
                return
            except (OSError, AttributeError):
                pass
            try:
                os.nice(-10)
            except OSError:
                pass

        proc = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                env=env or os.environ.copy(), start_new_session=True,
                                preexec_fn=raise_priority if realtime else None)
        self.procs.append(proc)
        self.logs.append(log)
        return proc

    def output(self, proc):
        log = self.logs[self.procs.index(proc)]
        log.flush()
        log.seek(0)
        return log.read()

    def interrupt(self, proc, timeout=10.0):
        """Send SIGINT and return the exit status."""
        proc.send_signal(signal.SIGINT)
        return proc.wait(timeout=timeout)

    def close(self):
        for proc in self.procs:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=10)
        for log in self.logs:
            log.close()


def run_to_exit(executable, *ros_args, timeout=30.0):
    """Run an executable to its end; return (status, combined output)."""
    command = [os.path.join(VENV_BIN, executable), '--ros-args', *ros_args]
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    return proc.returncode, proc.stdout + proc.stderr


__all__ = ['RosHarness', 'Processes', 'parameter', 'run_to_exit', 'REPO', 'VENV_BIN',
           'PAPER_YAML']
