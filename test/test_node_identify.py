"""
The controller's ``~/identify`` and the workflow touch -> identify -> design -> gains applied.

In-process nodes over real DDS in one private context: sim_plant in lockstep (a stiffer
part than the controller is configured for, sensor noise 0.2 N), force_controller, and the
design service reading the controller's plant.  Everything runs as service calls; no file
is edited.
"""

import json

import pytest
from node_harness import PAPER_YAML, parameter
from rcl_interfaces.srv import GetParameters
from std_srvs.srv import SetBool, Trigger

from forcectl_ros.analysis.margins import discrete_margins, stability_margins
from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.base.params import load_params_file
from forcectl_ros.nodes.design_service import DesignServiceNode
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.sim_plant import SimPlantNode

pytestmark = pytest.mark.ros

TRUE_STIFFNESS = 4500.0        # the part is stiffer than the configured 3000 N/m
F_D = 50.0


def _values(node_name, **changes):
    values = load_params_file(PAPER_YAML, node_name)
    values.update(changes)
    return [parameter(k, v) for k, v in values.items()]


def _cell(ros, **controller):
    plant = ros.add(SimPlantNode(context=ros.context, parameter_overrides=_values(
        'sim_plant', **{'lockstep': True, 'surface.profile': 'flat',
                        'plant.stiffness': TRUE_STIFFNESS, 'sensor.noise_std': 0.2,
                        'plant.initial_penetration': F_D / TRUE_STIFFNESS})))
    # One executor thread spins the plant, the controller and the design service here: a
    # design (about a second) holds the loop, which the default 50 ms watchdog would call a
    # dead sensor. The node's own watchdog is not under test in this module.
    node = ros.add(ForceControllerNode(context=ros.context, parameter_overrides=_values(
        'force_controller', **{'identify.robot_model': 'euler', 'safety.wrench_timeout': 5.0,
                               **controller})))
    return plant, node


def _enable_and_settle(ros, controller, plant, seconds=1.0):
    reply = ros.call(SetBool, '/force_controller/enable', SetBool.Request(data=True))
    assert reply.success, reply.message
    ros.spin_until(lambda: controller.state == 'contact', 20.0, 'contact')
    start = plant.steps
    ros.spin_until(lambda: plant.steps >= start + int(seconds * 1000), 30.0, 'settling')


def _identify(ros, timeout=60.0):
    reply = ros.call(Trigger, '/force_controller/identify', Trigger.Request(), timeout)
    return reply, json.loads(reply.message)


def test_touch_identify_design_apply_by_service_calls(ros):
    plant, controller = _cell(ros, **{'identify.apply': True})
    ros.add(DesignServiceNode(context=ros.context, parameter_overrides=_values(
        'force_design', **{'design.plant_from': 'force_controller',
                           'design.apply_to': 'force_controller'})))
    _enable_and_settle(ros, controller, plant)
    reply, doc = _identify(ros)
    assert reply.success, doc['fit.reason']
    assert doc['excitation']['status'] == 'done'
    assert doc['excitation']['max_deviation'] < 0.1 * F_D
    assert doc['plant.stiffness'] == pytest.approx(TRUE_STIFFNESS, rel=0.03)
    assert doc['plant.delay'] == pytest.approx(0.008, abs=0.0005)
    assert doc['plant.robot_time_constant'] == pytest.approx(0.05, rel=0.1)
    assert doc['applied']['successful'] is True
    # the controller's parameters are the identified plant now
    got = ros.call(GetParameters, '/force_controller/get_parameters', GetParameters.Request(
        names=['plant.stiffness', 'plant.delay', 'plant.robot_time_constant']))
    assert [v.double_value for v in got.values] == [
        doc['plant.stiffness'], doc['plant.delay'], doc['plant.robot_time_constant']]
    assert controller.state == 'contact' and controller.supervisor.fault_name == ''
    # the gain-margin gate judges the real loop: 1.55x Table 1's PD has GM 2.3 on the
    # configured 3000 N/m but 1.55 on the identified 4500 N/m: refused
    bold = PidGains(0.004211, 0.001111).scaled(1.55)
    identified = Plant(doc['plant.robot_time_constant'], doc['plant.delay'],
                       doc['plant.stiffness'], 0.05)
    assert stability_margins(Plant(0.05, 0.008, 3000.0, 0.05), bold).gain_margin > 2.0
    assert stability_margins(identified, bold).gain_margin < 2.0
    result = ros.set_parameters('force_controller', {'pid.kp': bold.kp, 'pid.kd': bold.kd},
                                atomically=True)[0]
    assert not result.successful and 'below design.min_gain_margin' in result.reason
    # design on the identified plant, pushed to the controller
    design = ros.call(Trigger, '/force_design/design', Trigger.Request(), 60.0)
    assert design.success, design.message
    designed = json.loads(design.message)
    assert designed['plant_from']['parameters']['plant.stiffness'] == doc['plant.stiffness']
    gains = designed['gains']
    # its margins are those of the identified plant (stiffness_max = K_identified * GM)
    assert designed['stiffness_max'] == pytest.approx(
        doc['plant.stiffness'] * designed['gain_margin'], rel=1e-9)
    assert controller.law.gains == (gains['kp'], gains['kd'], gains['ki'])
    # the designed gains keep the required sampled margin on the true plant too
    truth = Plant(0.05, 0.008, TRUE_STIFFNESS, 0.05)
    exact = discrete_margins(truth, PidGains(**gains), 1000.0, robot='euler')
    assert exact.gain_margin > 2.0 * 0.97


def test_refused_unless_enabled_in_contact(ros):
    _cell(ros)
    reply, doc = _identify(ros)
    assert not reply.success
    assert doc['refused'].startswith('not enabled')
    assert doc['fit.excited'] is False and doc['plant.stiffness'] is None


def test_an_excitation_beyond_the_bound_aborts_and_the_pid_holds(ros):
    plant, controller = _cell(ros, **{'identify.amplitude': 0.25, 'identify.bit_time': 0.05,
                                      'identify.apply': True})
    _enable_and_settle(ros, controller, plant)
    reply, doc = _identify(ros)
    assert not reply.success
    assert doc['excitation']['status'] == 'aborted'
    assert 'beyond identify.max_force_deviation 5 N' in doc['fit.reason']
    assert 'applied' not in doc
    assert controller.params['plant.stiffness'] == 3000.0
    start = plant.steps
    ros.spin_until(lambda: plant.steps >= start + 1000, 30.0, 'one second after the abort')
    assert controller.state == 'contact' and controller.supervisor.fault_name == ''
    assert abs(plant.plant.true_force - F_D) < 2.0
