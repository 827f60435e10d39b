"""
The ``force_design`` node: the JSON reply, infeasible requests, and pushing gains.

In-process nodes over real DDS: the design service and a force_controller in one
private context; the push goes through the controller's standard parameter service.
"""

import json
import math
import time

import pytest
from node_harness import PAPER_YAML, parameter
from rcl_interfaces.srv import GetParameters
from std_srvs.srv import Trigger

from forcectl_ros.analysis.margins import stability_margins
from forcectl_ros.analysis.model import PidGains, plant_from_params
from forcectl_ros.base.jsonio import to_json
from forcectl_ros.base.params import load_params_file, resolve
from forcectl_ros.design.documents import design_summary
from forcectl_ros.nodes.design_service import DesignServiceNode
from forcectl_ros.nodes.force_controller import ForceControllerNode

pytestmark = pytest.mark.ros


def _paper(node_name, **changes):
    values = load_params_file(PAPER_YAML, node_name)
    values.update(changes)
    return values


def _overrides(values):
    return [parameter(k, v) for k, v in values.items()]


def _design(ros, node_name='force_design', timeout=60.0):
    start = time.perf_counter()
    reply = ros.call(Trigger, f'/{node_name}/design', Trigger.Request(), timeout)
    return reply, time.perf_counter() - start


def test_reply_is_the_forcectl_design_document(ros):
    values = _paper('force_design')
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, latency = _design(ros)
    print(f'design service latency {latency * 1e3:.0f} ms')
    assert reply.success, reply.message
    document = json.loads(reply.message)
    expected = json.loads(to_json(design_summary(resolve(values))))
    assert document == expected
    assert 'applied' not in document
    gains = document['gains']
    assert set(gains) == {'kp', 'kd', 'ki'}
    assert all(isinstance(gains[k], float) and gains[k] >= 0.0 for k in gains)
    assert document['structure'] == 'PD'
    # Independent check: the margin of the returned gains, recomputed from the core.
    margins = stability_margins(plant_from_params(resolve(values)),
                                PidGains(gains['kp'], gains['kd'], gains['ki']))
    assert margins.gain_margin >= 2.0 - 1e-9
    assert math.isclose(float(document['gain_margin']), margins.gain_margin, rel_tol=1e-6)
    assert float(document['v_max']) > 0.0


def test_infeasible_request_answers_false_with_the_reason(ros):
    values = _paper('force_design', **{'design.min_gain_margin': 50.0})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, _ = _design(ros)
    assert not reply.success
    assert reply.message.startswith('infeasible: ')
    assert 'margin' in reply.message
    # The same parameters are infeasible for the CLI too.
    from forcectl_ros.base.errors import InfeasibleDesignError
    with pytest.raises(InfeasibleDesignError):
        design_summary(resolve(values))


def test_unmet_sampled_constraints_answer_false_with_the_reason(ros):
    # 0.068 m/s would pass with the continuous margins (0.0686 m/s), not on the loop that
    # runs at control.rate (0.0676 m/s): no solution, nothing pushed
    values = _paper('force_design', **{'task.tangential_velocity': 0.068,
                                       'design.apply_to': 'force_controller'})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, _ = _design(ros)
    assert not reply.success
    assert reply.message.startswith('infeasible: task.tangential_velocity: 0.068 m/s exceeds')
    assert 'on the loop sampled at 1000 Hz' in reply.message


def test_apply_to_sets_the_controller_gains(ros):
    controller = ros.add(ForceControllerNode(
        context=ros.context,
        parameter_overrides=_overrides(_paper('force_controller', autostart=True))))
    law = controller.law
    values = _paper('force_design', **{'design.apply_to': 'force_controller'})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, latency = _design(ros)
    print(f'design + apply latency {latency * 1e3:.0f} ms')
    assert reply.success, reply.message
    document = json.loads(reply.message)
    gains = document['gains']
    assert document['applied'] == {
        'node': 'force_controller', 'successful': True, 'reason': '',
        'parameters': {'pid.kp': gains['kp'], 'pid.kd': gains['kd'], 'pid.ki': gains['ki']}}
    assert (gains['kp'], gains['kd'], gains['ki']) != (0.004211, 0.001111, 0.0)
    assert controller.law is law
    assert law.gains == (gains['kp'], gains['kd'], gains['ki'])
    request = GetParameters.Request(names=['pid.kp', 'pid.kd', 'pid.ki'])
    got = ros.call(GetParameters, '/force_controller/get_parameters', request)
    assert [v.double_value for v in got.values] == [gains['kp'], gains['kd'], gains['ki']]


def test_a_refused_push_is_reported(ros):
    # The controller demands a gain margin of 5: the designed gains (margin >= 2) are refused.
    controller_values = _paper('force_controller', **{
        'design.min_gain_margin': 5.0, 'pid.kp': 0.001, 'pid.kd': 0.0})
    controller = ros.add(ForceControllerNode(
        context=ros.context, parameter_overrides=_overrides(controller_values)))
    values = _paper('force_design', **{'design.apply_to': 'force_controller'})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, _ = _design(ros)
    assert not reply.success
    document = json.loads(reply.message)
    applied = document['applied']
    assert applied['successful'] is False
    assert 'force_controller refused the gains: pid.kp: gain margin' in applied['reason']
    assert 'below design.min_gain_margin 5' in applied['reason']
    assert controller.law.gains == (0.001, 0.0, 0.0)


def test_a_missing_target_is_reported(ros):
    values = _paper('force_design', **{'design.apply_to': 'no_such_controller'})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_overrides(values)))
    reply, _ = _design(ros)
    assert not reply.success
    applied = json.loads(reply.message)['applied']
    assert applied['successful'] is False
    assert "node 'no_such_controller' has no parameter service" in applied['reason']


@pytest.mark.parametrize('value, text', [
    (math.inf, '"inf"'),
    (-math.inf, '"-inf"'),
    (math.nan, '"nan"'),
    (1.5, '1.5'),
    (3, '3'),
    (True, 'true'),
    (None, 'null'),
])
def test_jsonio_scalars(value, text):
    import numpy as np

    assert to_json(value) == text
    if isinstance(value, float):
        assert to_json(np.float64(value)) == text
        decoded = json.loads(to_json(value))
        assert math.isnan(float(decoded)) if math.isnan(value) else float(decoded) == value


def test_jsonio_nested_dataclasses_and_arrays_are_strict_json():
    import dataclasses

    import numpy as np

    @dataclasses.dataclass(frozen=True)
    class Inner:
        margin: float
        poles: object

    @dataclasses.dataclass(frozen=True)
    class Outer:
        name: str
        inner: Inner
        values: tuple

    doc = Outer('pd', Inner(math.inf, np.array([-1.0 + 2.0j, math.nan])),
                (np.int64(2), np.array([[1.0, -math.inf]])))
    text = to_json(doc)
    assert 'Infinity' not in text and 'NaN' not in text
    assert json.loads(text) == {
        'name': 'pd',
        'inner': {'margin': 'inf', 'poles': [{'real': -1.0, 'imag': 2.0},
                                             {'real': 'nan', 'imag': 0.0}]},
        'values': [2, [[1.0, '-inf']]],
    }
    with pytest.raises(TypeError, match='cannot convert function'):
        to_json({'f': lambda: 0})
