"""
The ``force_design`` node: gains and the maximum task speed on request.

Service ``~/design`` (std_srvs/srv/Trigger) runs the core's design with the
node's parameters (the CLI's keys) and answers ``success=True`` with, in
``message``, the same JSON document as ``forcectl design --json``; when no
gains meet the constraints it answers ``success=False`` and the reason.

With ``design.apply_to`` set to a node name (e.g. ``force_controller``) the
designed ``pid.kp``, ``pid.kd`` and ``pid.ki`` are pushed, all three at once,
through that node's standard ``set_parameters_atomically`` service
(rcl_interfaces/srv/SetParametersAtomically: one change, so the controller
checks the margin of the final gains and applies them in one bumpless step).
The reply's document then holds ``"applied": {"node", "successful", "reason",
"parameters"}`` and ``success`` is false if the push was refused or timed out.
The service callback is a coroutine: it awaits the push on a reentrant
callback group, so the executor keeps spinning meanwhile (no deadlock).

At start, before ``~/design`` is offered, the node runs one design with its
parameters and creates the clients of ``design.apply_to`` / ``design.plant_from``
(:meth:`DesignServiceNode._warm_up`): the first answer is then as fast as the
later ones (``forcectl bench`` reports the first request beside the others).

With ``design.plant_from`` set to a node name (e.g. ``force_controller``, after its
``~/identify`` with ``identify.apply``) the service first reads that node's
``plant.stiffness``, ``plant.delay`` and ``plant.robot_time_constant`` through its
standard ``get_parameters`` service and designs on them; the reply's document holds
``"plant_from": {"node", "parameters"}``, and ``success`` is false if they could not be read.
"""

import time

from rcl_interfaces.srv import GetParameters, SetParametersAtomically
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.task import Future
from std_srvs.srv import Trigger

from ..base.errors import ForceCtlError, InfeasibleDesignError
from ..base.jsonio import to_json
from ..base.params import DESIGN, resolve
from ..design.documents import IDENTIFIED_KEYS, design_summary
from .ros_params import NodeParameters
from .runner import run

__all__ = ['DesignServiceNode', 'main', 'NODE_NAME', 'PUSH_TIMEOUT']

NODE_NAME = 'force_design'
PUSH_TIMEOUT = 3.0
"""Longest wait for the target's parameter service to appear and to answer [s]."""


class DesignServiceNode(Node):
    """
    Node ``force_design`` serving ``~/design``.

    Parameters
    ----------
    node_name : str
        Node name (default ``force_design``).
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``...).
    """

    def __init__(self, node_name=NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._schema = NodeParameters(self, DESIGN)
        self._push_group = ReentrantCallbackGroup()
        self._push_clients = {}
        self._get_clients = {}
        self.last_latency = float('nan')
        self.designs_run = 0
        self.warm_up_latency = self._warm_up()
        self._service = self.create_service(
            Trigger, '~/design', self._on_design,
            callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(
            f'{self.get_name()} ready: ~/design ({self._schema["design.structure"]}, '
            f'min gain margin {self._schema["design.min_gain_margin"]:g}, apply_to '
            f'{self._schema["design.apply_to"] or "off"}; warmed up in '
            f'{self.warm_up_latency:.2f} s)')

    def _warm_up(self):
        """
        Run one design and open the clients a request will use, before ``~/design`` exists.

        The first design of a process costs about twice a later one (paper's PD: 0.50 s
        against 0.27 s, the first use of the numerical code and of the per-loop caches of
        the disturbance and simulation modules), and the first push or read of another
        node's parameters waits for DDS to discover its service.  Both are paid here, so
        the first answer is as fast as the rest.  Returns the time it took [s].
        """
        start = time.perf_counter()
        params = self._schema.params
        if params['design.apply_to']:
            self._client(params['design.apply_to'])
        if params['design.plant_from']:
            self._get_client(params['design.plant_from'])
        try:
            self._design(resolve(dict(params)))
        except ForceCtlError as error:   # infeasible or bad values: the requests say so
            self.get_logger().warning(f'warm-up design: {error}')
        return time.perf_counter() - start

    def _design(self, params):
        self.designs_run += 1
        return design_summary(params)

    @property
    def params(self):
        """The node's current parameters (:class:`forcectl_ros.base.params.ParameterSet`)."""
        return self._schema.params

    async def _on_design(self, request, response):
        start = time.perf_counter()
        values = dict(self._schema.params)  # every key, defaults outside the scope
        source = self._schema.params['design.plant_from']
        plant_from = None
        if source:
            ok, fetched = await self._fetch(source, IDENTIFIED_KEYS)
            if not ok:
                response.success = False
                response.message = f'error: design.plant_from: {fetched}'
                self.get_logger().error(f'design: {response.message}')
                self.last_latency = time.perf_counter() - start
                return response
            values.update(fetched)
            plant_from = {'node': source, 'parameters': fetched}
        try:
            params = resolve(values)
        except ForceCtlError as error:
            response.success = False
            response.message = f'error: design.plant_from {source}: {error}'
            self.last_latency = time.perf_counter() - start
            return response
        try:
            document = self._design(params)
        except InfeasibleDesignError as error:
            response.success = False
            response.message = f'infeasible: {error}'
            self.get_logger().warning(f'design: {response.message}')
            self.last_latency = time.perf_counter() - start
            return response
        except ForceCtlError as error:
            response.success = False
            response.message = f'error: {error}'
            self.get_logger().error(f'design: {response.message}')
            self.last_latency = time.perf_counter() - start
            return response
        response.success = True
        if plant_from is not None:
            document['plant_from'] = plant_from
        target = params['design.apply_to']
        if target:
            gains = document['gains']
            values = {'pid.kp': float(gains['kp']), 'pid.kd': float(gains['kd']),
                      'pid.ki': float(gains['ki'])}
            ok, reason = await self._push(target, values)
            document['applied'] = {'node': target, 'successful': ok, 'reason': reason,
                                   'parameters': values}
            response.success = ok
            if ok:
                self.get_logger().info(
                    f'design: set pid.kp={values["pid.kp"]:.6g} pid.kd={values["pid.kd"]:.6g} '
                    f'pid.ki={values["pid.ki"]:.6g} on {target}')
            else:
                self.get_logger().error(f'design: pushing the gains to {target} failed: '
                                        f'{reason}')
        response.message = to_json(document)
        self.last_latency = time.perf_counter() - start
        return response

    def _client(self, target):
        client = self._push_clients.get(target)
        if client is None:
            client = self.create_client(SetParametersAtomically,
                                        f'{target}/set_parameters_atomically',
                                        callback_group=self._push_group)
            self._push_clients[target] = client
        return client

    async def _until(self, condition, timeout):
        # Await ``condition()`` becoming true, polled by a timer of the reentrant group.
        if condition():
            return True
        waiter = Future()
        deadline = time.monotonic() + timeout

        def poll():
            if waiter.done():
                return
            if condition():
                waiter.set_result(True)
            elif time.monotonic() > deadline:
                waiter.set_result(False)

        timer = self.create_timer(0.01, poll, callback_group=self._push_group)
        try:
            return await waiter
        finally:
            self.destroy_timer(timer)

    def _get_client(self, target):
        client = self._get_clients.get(target)
        if client is None:
            client = self.create_client(GetParameters, f'{target}/get_parameters',
                                        callback_group=self._push_group)
            self._get_clients[target] = client
        return client

    async def _fetch(self, target, names):
        """Read ``names`` (double parameters) of ``target``; return ``(ok, values or reason)``."""
        client = self._get_client(target)
        if not await self._until(client.service_is_ready, PUSH_TIMEOUT):
            return False, (f'node {target!r} has no parameter service '
                           f'({client.srv_name} not available after {PUSH_TIMEOUT:g} s)')
        future = client.call_async(GetParameters.Request(names=list(names)))
        if not await self._until(future.done, PUSH_TIMEOUT):
            client.remove_pending_request(future)
            return False, f'{client.srv_name} did not answer within {PUSH_TIMEOUT:g} s'
        answers = future.result().values
        values = {}
        for name, value in zip(names, answers):
            if value.type != Parameter.Type.DOUBLE.value:
                return False, f'{target} has no double parameter {name}'
            values[name] = float(value.double_value)
        return True, values

    async def _push(self, target, values):
        client = self._client(target)
        if not await self._until(client.service_is_ready, PUSH_TIMEOUT):
            return False, (f'node {target!r} has no parameter service '
                           f'({client.srv_name} not available after {PUSH_TIMEOUT:g} s)')
        request = SetParametersAtomically.Request()
        request.parameters = [Parameter(name, Parameter.Type.DOUBLE, value).to_parameter_msg()
                              for name, value in values.items()]
        future = client.call_async(request)
        if not await self._until(future.done, PUSH_TIMEOUT):
            client.remove_pending_request(future)
            return False, f'{client.srv_name} did not answer within {PUSH_TIMEOUT:g} s'
        result = future.result().result
        if not result.successful:
            return False, f'{target} refused the gains: {result.reason}'
        return True, ''


def main(args=None):
    """
    Run the ``force_design`` node (``design_service`` executable).

    A multi-threaded executor keeps the parameter services answering while a design
    (about a second or two of computing) is running.
    """
    return run(DesignServiceNode, args, program='design_service',
               executor_factory=MultiThreadedExecutor, scope=DESIGN)


if __name__ == '__main__':
    raise SystemExit(main())
