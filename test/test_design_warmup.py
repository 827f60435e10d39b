"""
The design service warms up before it offers ``~/design``: one design, the push client open.

Timings belong to ``forcectl bench`` (its design-service row has the first request beside the
later ones); here the order of things: the warm-up design ran once before the service existed,
the client of ``design.apply_to`` was made then, a request adds exactly one design, and a
configuration with no solution still starts and answers why.
"""

import json
import math

import pytest
from node_harness import PAPER_YAML, parameter
from std_srvs.srv import Trigger

from forcectl_ros.base.params import load_params_file
from forcectl_ros.nodes.design_service import DesignServiceNode

pytestmark = pytest.mark.ros


def _node(ros, **changes):
    values = load_params_file(PAPER_YAML, 'force_design')
    values.update(changes)
    return ros.add(DesignServiceNode(context=ros.context, parameter_overrides=[
        parameter(key, value) for key, value in values.items()]))


def test_one_design_and_the_push_client_before_the_service_exists(ros):
    node = _node(ros, **{'design.apply_to': 'force_controller'})
    assert node.designs_run == 1
    assert math.isfinite(node.warm_up_latency) and node.warm_up_latency > 0.0
    assert list(node._push_clients) == ['force_controller']
    assert node._push_clients['force_controller'].srv_name == \
        'force_controller/set_parameters_atomically'


def test_a_request_after_the_warm_up_designs_once_more(ros):
    node = _node(ros)
    reply = ros.call(Trigger, '/force_design/design', Trigger.Request(), 60.0)
    assert reply.success, reply.message
    assert json.loads(reply.message)['gains']['kp'] == pytest.approx(0.00708, rel=0.01)
    assert node.designs_run == 2


def test_a_configuration_without_a_solution_still_starts_and_answers_why(ros):
    node = _node(ros, **{'design.min_phase_margin_deg': 179.0})
    assert node.designs_run == 1
    reply = ros.call(Trigger, '/force_design/design', Trigger.Request(), 60.0)
    assert not reply.success
    assert reply.message.startswith('infeasible: ')
