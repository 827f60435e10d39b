"""
``tools.bags.BagRecorder`` on a running cell: what it writes is what the nodes published.

sim_plant in lockstep and force_controller in one private context, the recorder a guest on
the harness's client node (as ``forcectl record`` and the real-time demo use it).  The bag
is read back with rosbags and the identification reader and compared, sample for sample,
with the plant's own ``~/truth`` received by a plain subscription.
"""

import numpy as np
import pytest
from node_harness import PAPER_YAML, RosHarness, parameter
from std_msgs.msg import Float64MultiArray

from forcectl_ros.base.errors import RecordingError
from forcectl_ros.base.params import load_params_file
from forcectl_ros.nodes.force_controller import ForceControllerNode
from forcectl_ros.nodes.msgs import STATE_QOS
from forcectl_ros.nodes.sim_plant import TRUTH_FIELDS, SimPlantNode
from forcectl_ros.tools.bags import BagRecorder, read_series

pytestmark = pytest.mark.ros

STEPS = 1500    # 1.5 s of simulated time: approach and contact at the 50 N set-point

TOPICS = {'/wrench': 'geometry_msgs/msg/WrenchStamped',
          '/cmd_vel': 'geometry_msgs/msg/Twist',
          '/force_controller/state': 'geometry_msgs/msg/Vector3Stamped',
          '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
          '/sim_plant/truth': 'std_msgs/msg/Float64MultiArray'}


def _events_executor(context):
    from rclpy.experimental import EventsExecutor

    return EventsExecutor(context=context)


@pytest.mark.parametrize('storage, executor', [
    ('mcap', 'single'), ('sqlite3', 'single'),
    # the demo's recorder: rclpy's EventsExecutor, which cannot hand a raw subscription its
    # message info (SystemError: null argument to internal routine), so the bag is stamped
    # when each callback runs (arrival_stamps=False)
    ('mcap', 'events'),
])
def test_recorded_bag_holds_what_the_cell_published(tmp_path, storage, executor):
    values = load_params_file(PAPER_YAML)
    values.update({'surface.profile': 'flat', 'autostart': True, 'lockstep': True,
                   'diagnostics.rate': 20.0, 'safety.wrench_timeout': 10.0})
    overrides = [parameter(k, v) for k, v in values.items()]
    truth = {}
    ros = RosHarness(*(() if executor == 'single' else (_events_executor,)))
    bag = tmp_path / 'bag'
    try:
        ros.client_node.create_subscription(
            Float64MultiArray, '/sim_plant/truth',
            lambda msg: truth.setdefault(int(round(msg.data[0] * 1000.0)), tuple(msg.data)),
            STATE_QOS)
        controller = ros.add(ForceControllerNode(context=ros.context,
                                                 parameter_overrides=overrides))
        recorder = BagRecorder(ros.client_node, str(bag), TOPICS, storage=storage,
                               arrival_stamps=executor == 'single')
        plant = ros.add(SimPlantNode(context=ros.context, parameter_overrides=overrides))
        ros.spin_until(lambda: len(truth) >= STEPS and controller.state == 'contact', 60.0,
                       f'{STEPS} lockstep samples')
        recorder.close()
        counts = dict(recorder.counts)
        steps = plant.steps
    finally:
        ros.close()
    assert (bag / 'metadata.yaml').exists()
    assert list(bag.glob('*.mcap' if storage == 'mcap' else '*.db3'))
    # Every stream made it into the bag, and none was invented (lockstep: one wrench,
    # one command, one state per step; the diagnostics at 20 Hz of wall time).
    for topic in ('/wrench', '/cmd_vel', '/force_controller/state', '/sim_plant/truth'):
        assert STEPS - 1 <= counts[topic] <= steps + 1, (topic, counts, steps)
    assert counts['/diagnostics'] >= 1
    # The wrench forces in the bag are the sensor forces the plant reported in ~/truth.
    series = read_series(str(bag), wrench_topic='/wrench',
                         cmd_topic='/force_controller/state')
    measured = np.array([truth[k][TRUTH_FIELDS.index('measured_force')]
                         for k in sorted(truth)])
    n = min(len(series.force), len(measured))
    assert n >= STEPS - 1
    np.testing.assert_allclose(series.force[:n], measured[:n], rtol=0, atol=1e-9)
    assert np.max(series.force) > 40.0               # it pressed: the record is in contact
    with pytest.raises(RecordingError, match='exists already'):
        BagRecorder(None, str(bag), TOPICS)
