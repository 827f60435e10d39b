"""
The controller's ``~/identify`` service: excite the loop in contact, fit it, answer, apply.

``~/identify`` (std_srvs/Trigger) of ``force_controller``.  The experiment runs inside the
control loop: the service hands an :class:`~forcectl_ros.runtime.excitation.Excitation`
to the supervisor (``Supervisor.start_excitation``, refused unless enabled and in contact),
which shapes the command sample by sample for ``identify.duration`` seconds and aborts the
moment ``|F - f_d|`` exceeds ``identify.max_force_deviation`` or a fault trips (the PID
takes over through the rate limit).  Then the record is fitted
(:func:`~forcectl_ros.analysis.identification.identify_loop`) and the reply's ``message`` is
the document of :func:`~forcectl_ros.design.documents.identification_summary`, the same
``forcectl identify --json`` prints; ``success`` is true when the experiment ran its
duration and the data excited the loop.  With ``identify.apply`` the identified
``plant.*`` become the controller's parameters (the gain-margin gate judges later gain
changes on the real loop; the plant change itself is a measurement and is not refused for
the gains already running, the reply warns instead).

Threads: the controller spins on the EventsExecutor, whose service callbacks cannot wait.
The service therefore lives on a hidden helper node (``_<controller>_identify``, same
context and namespace, service name ``<controller>/identify``) spun by its own executor
thread: its callback waits for the experiment, then runs the fit in a process of its own
(:func:`~forcectl_ros.runtime.fit_process.identify_loop_in_process`: in this process the fit
and a busy control thread would hand the interpreter lock to each other a switch interval
at a time), while the control thread keeps processing samples.
Everything that touches the supervisor or the parameters (start, apply) is handed to the
control thread and done between two samples (:meth:`IdentifyService.on_sample`).
"""

import threading
import time

from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from ..base.errors import ForceCtlError
from ..base.jsonio import to_json
from ..design.identified import IDENTIFIED_KEYS, identification_summary, refusal_document
from ..runtime.excitation import Excitation, ExcitationSettings
from ..runtime.fit_process import identify_loop_in_process

__all__ = ['IdentifyService', 'START_TIMEOUT', 'APPLY_TIMEOUT']

START_TIMEOUT = 1.0
"""Longest wait for the control thread to start the experiment (it starts on a sample) [s];
the experiment itself ends by its duration in sample time (a lockstep plant may run slower
or faster than the wall clock) or is aborted when no sample came for ``10 wrench_timeout``."""

APPLY_TIMEOUT = 2.0
"""Longest wait for the control thread to apply the identified plant [s]."""


class _Handoff:
    """A request for the control thread and its answer."""

    def __init__(self, kind, payload):
        self.kind = kind
        self.payload = payload
        self.done = threading.Event()
        self.ok = False
        self.message = ''

    def answer(self, ok, message):
        self.ok = bool(ok)
        self.message = message
        self.done.set()


class IdentifyService:
    """
    ``~/identify`` of a :class:`~forcectl_ros.nodes.force_controller.ForceControllerNode`.

    Parameters
    ----------
    node : ForceControllerNode
        The controller (its ``supervisor``, ``params``, ``set_parameters``).

    Notes
    -----
    The controller calls :meth:`on_sample` from its control thread after each sample
    (and watchdog tick) while :attr:`busy`, and :meth:`close` before it is destroyed.
    :attr:`applying` is true while the identified plant is being set (its gain-margin
    gate lets that change through).
    """

    def __init__(self, node):
        self._node = node
        self.busy = False
        self.applying = False
        self._handoff = None
        self._excitation = None
        self._finished = threading.Event()
        self._lock = threading.Lock()
        self.last_document = None
        self._helper = Node(f'_{node.get_name()}_identify', namespace=node.get_namespace(),
                            context=node.context, start_parameter_services=False,
                            use_global_arguments=False)
        self.service_name = node.get_fully_qualified_name() + '/identify'
        self._service = self._helper.create_service(
            Trigger, node.resolve_service_name('~/identify'), self._on_identify)
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(self._helper)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name='identify', daemon=True)
        self._thread.start()

    # ------------------------------------------------------------ threads
    def _spin(self):
        try:
            while not self._stop.is_set():
                self._executor.spin_once(timeout_sec=0.1)
        except (ExternalShutdownException, KeyboardInterrupt):
            pass

    def close(self):
        """Abort a running experiment, stop the service thread, destroy the helper node."""
        excitation = self._excitation
        if excitation is not None:
            excitation.abort('the controller is shutting down')
        self._finished.set()
        handoff = self._handoff
        if handoff is not None:
            handoff.answer(False, 'the controller is shutting down')
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._executor.shutdown(timeout_sec=1.0)
        self._helper.destroy_node()

    def on_sample(self):
        """Control thread, between samples: start or apply what is asked, notice the end."""
        handoff = self._handoff
        if handoff is not None:
            self._handoff = None
            if handoff.kind == 'start':
                ok, message = self._node.supervisor.start_excitation(handoff.payload)
                if ok:
                    self._excitation = handoff.payload
                handoff.answer(ok, message)
            else:
                handoff.answer(*self._apply(handoff.payload))
        excitation = self._excitation
        if excitation is not None and not excitation.active:
            self._excitation = None
            self._finished.set()

    def _request(self, kind, payload, timeout):
        handoff = _Handoff(kind, payload)
        self._handoff = handoff
        if not handoff.done.wait(timeout):
            self._handoff = None
            return False, None
        return handoff.ok, handoff.message

    # ----------------------------------------------------------- service
    def _refuse(self, response, reason):
        response.success = False
        response.message = to_json(refusal_document(reason))
        self._node.get_logger().warning(f'identify refused: {reason}')
        return response

    def _on_identify(self, request, response):
        del request
        if not self._lock.acquire(blocking=False):
            return self._refuse(response, 'an identification is already running')
        try:
            self.busy = True
            return self._identify(response)
        except Exception as error:  # noqa: BLE001 - a service answers, whatever went wrong
            excitation = self._excitation
            if excitation is not None:
                excitation.abort('identification failed')
            self._node.get_logger().error(f'identify failed: {type(error).__name__}: {error}')
            return self._refuse(response, f'identification failed: {type(error).__name__}: '
                                f'{error}')
        finally:
            self.busy = False
            self._lock.release()

    def _wait_end(self, excitation, stall):
        """Wait for the experiment's end; abort it when no sample came for ``stall`` s."""
        recorded = -1
        while not self._finished.wait(stall):
            count = len(excitation._t)
            if count == recorded:
                excitation.abort(f'no force sample for {stall:g} s: the samples stopped')
                self._finished.wait(1.0)
                return
            recorded = count

    def _identify(self, response):
        node = self._node
        params = node.params
        logger = node.get_logger()
        try:
            excitation = Excitation(ExcitationSettings.from_params(params))
        except ForceCtlError as error:
            return self._refuse(response, str(error))
        self._finished.clear()
        ok, message = self._request('start', excitation, START_TIMEOUT)
        if message is None:
            return self._refuse(response, f'no force sample within {START_TIMEOUT:g} s '
                                '(is the sensor publishing?)')
        if not ok:
            return self._refuse(response, f'{message} (identification needs the controller '
                                'enabled and in contact)')
        settings = excitation.settings
        logger.info(f'identify: {settings.method} excitation for {settings.duration:g} s, '
                    f'amplitude {settings.amplitude:.4g} m/s, bound '
                    f'{settings.max_force_deviation:g} N')
        self._wait_end(excitation, max(0.5, 10.0 * params['safety.wrench_timeout']))
        self._excitation = None
        record = excitation.result()
        if record.samples < 2:
            return self._refuse(response, f'the experiment {record.status} before it '
                                f'recorded a sample: {record.reason}')
        start = time.perf_counter()
        result = identify_loop_in_process(record.t, record.command, record.force, params)
        source = {'kind': 'node', 'node': node.get_fully_qualified_name(),
                  'fit_seconds': time.perf_counter() - start}
        document = identification_summary(result, excitation=record, source=source)
        epoch = node.stamp_epoch
        if epoch is not None and record.samples:
            # the experiment's window on the wrench header clock (seconds), to find it in a bag
            document['excitation']['stamp_start'] = epoch + record.start
            document['excitation']['stamp_end'] = epoch + record.end
        success = record.status == 'done' and result.excited
        if success and params['identify.apply']:
            values = {key: float(document[key]) for key in IDENTIFIED_KEYS}
            applied, reason = self._request('apply', values, APPLY_TIMEOUT)
            if reason is None:
                applied, reason = False, f'the control thread did not apply it within ' \
                                         f'{APPLY_TIMEOUT:g} s'
            document['applied'] = {'node': node.get_fully_qualified_name(),
                                   'successful': bool(applied), 'reason': reason,
                                   'parameters': values}
            success = bool(applied)
            margin = document['margins']['gain_margin']
            limit = params['design.min_gain_margin']
            if applied and not margin >= limit:
                warning = (f'the running gains have gain margin {margin:.3g} on the '
                           f'identified plant, below design.min_gain_margin {limit:g}: design '
                           'new gains (~/design)')
                document['applied']['warning'] = warning
                logger.warning(f'identify: {warning}')
        if record.status != 'done':
            document['fit.reason'] = (f'experiment {record.status}: {record.reason}'
                                      + (f'; {document["fit.reason"]}'
                                         if document['fit.reason'] else ''))
        response.success = bool(success)
        response.message = to_json(document)
        self.last_document = document
        if success:
            logger.info(
                f'identify: K={document["plant.stiffness"]:.5g} N/m '
                f'T={1e3 * document["plant.delay"]:.4g} ms '
                f'tau={1e3 * document["plant.robot_time_constant"]:.4g} ms'
                + (' (applied)' if 'applied' in document else ''))
        else:
            logger.warning(f'identify: {document["fit.reason"] or "not applied"}')
        return response

    def _apply(self, values):
        """Control thread: set the identified plant.* (the margin gate lets it through)."""
        node = self._node
        self.applying = True
        try:
            results = node.set_parameters_atomically(
                [Parameter(key, Parameter.Type.DOUBLE, value) for key, value in values.items()])
        finally:
            self.applying = False
        return bool(results.successful), results.reason
