"""
``tools.bags.BagRecorder`` on a running cell: what it writes is what the nodes published.

sim_plant in lockstep and force_controller in one private context, the recorder a guest on
the harness's client node (as ``forcectl record`` and the real-time demo use it).  The bag
is read back with rosbags and the identification reader and compared, sample for sample,
with the plant's own ``~/truth`` received by a plain subscription.
"""

import os
import signal
import subprocess

import numpy as np
import pytest
from node_harness import PAPER_YAML, VENV_BIN, Processes, RosHarness, parameter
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
    tapped = []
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
                               arrival_stamps=executor == 'single',
                               taps={'/sim_plant/truth': lambda msg: tapped.append(
                                   tuple(msg.data))})
        plant = ros.add(SimPlantNode(context=ros.context, parameter_overrides=overrides))
        # (a fresh-clone run under xdist timed out here once and passed on its rerun: the
        # text says where the loop stood)
        ros.spin_until(lambda: len(truth) >= STEPS and controller.state == 'contact', 60.0,
                       lambda: f'{STEPS} lockstep samples in contact (truth {len(truth)}, '
                               f'plant steps {plant.steps}, controller {controller.state} '
                               f'{controller.supervisor.fault_name!r} '
                               f'{controller.supervisor.status().reason!r})')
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
    # The tap (the demo follows ~/truth that way) got every ~/truth message of the bag, in
    # the bag's order, deserialized: the same values as the plain subscription's.
    assert tapped == _bag_messages(bag, '/sim_plant/truth')
    assert len(tapped) >= STEPS - 1
    assert all(truth[int(round(row[0] * 1000.0))] == row for row in tapped)
    with pytest.raises(RecordingError, match='exists already'):
        BagRecorder(None, str(bag), TOPICS)
    with pytest.raises(RecordingError, match='^/rosout: a tap on a topic that is not recorded$'):
        BagRecorder(None, str(tmp_path / 'other'), TOPICS, taps={'/rosout': print})
    assert not (tmp_path / 'other').exists()


def _bag_messages(bag, topic):
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return [tuple(float(x) for x in reader.deserialize(raw, c.msgtype).data)
                for c, _, raw in reader.messages(connections=connections)]


@pytest.mark.parametrize('sig, executor', [(signal.SIGINT, 'single'), (signal.SIGTERM, 'single'),
                                           (signal.SIGINT, 'events')],
                         ids=['sigint', 'sigterm', 'sigint-events'])
def test_forcectl_record_closes_a_whole_bag_on_a_signal_amid_messages(tmp_path, sig, executor):
    # `forcectl record` stopped while messages pour in (5 000 in bursts): the signal only
    # ends the loop between two callbacks, the bag is closed and reads back whole.  (A
    # KeyboardInterrupt inside a write once left the last MCAP chunk a record short, which
    # rosbags refused as "Truncated record"; SIGTERM, as `stop_all` sends it after 3 s,
    # ended the process without metadata.yaml.)
    from geometry_msgs.msg import WrenchStamped
    from rosbags.highlevel import AnyReader

    topic = '/record_signal_test/wrench'
    bag = tmp_path / 'bag'
    ros = RosHarness()
    procs = Processes()
    try:
        publisher = ros.client_node.create_publisher(WrenchStamped, topic, 1000)
        env = dict(os.environ, PYTHONUNBUFFERED='1', FORCECTL_EXECUTOR=executor)
        recorder = subprocess.Popen(
            [os.path.join(VENV_BIN, 'forcectl'), 'record', '--out', str(bag), '--topic', topic,
             '--wait', '20'], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=env, start_new_session=True)
        procs.procs.append(recorder)
        ros.spin_until(lambda: ros.client_node.get_subscriptions_info_by_topic(topic), 30.0,
                       'the recorder to subscribe')
        message = WrenchStamped()
        for burst in range(50):
            for i in range(100):
                message.wrench.force.z = float(100 * burst + i)
                publisher.publish(message)
            if burst == 25:
                recorder.send_signal(sig)
            ros.spin_for(0.002)
        output, _ = recorder.communicate(timeout=20)
    finally:
        procs.close()
        ros.close()
    assert recorder.returncode == 0, output
    assert f'bag written to {bag}' in output
    # FORCECTL_EXECUTOR=events: half the CPU, the bag stamped at each callback (it says so)
    assert ('stamped at each callback' in output) == (executor == 'events')
    written = int(output.split(topic)[-1].split()[0])
    assert written > 0
    with AnyReader([bag]) as reader:                  # whole: every message reads back
        values = [reader.deserialize(raw, conn.msgtype).wrench.force.z
                  for conn, _, raw in reader.messages()]
        assert reader.message_count == written == len(values)
    assert values == sorted(values)                   # in order, none invented


@pytest.mark.parametrize(('argv', 'line'), [
    (['--topic', 'bad//name'],
     "--topic: 'bad//name' is not a topic name: topic name must not contain repeated '/'"),
    (['--topic', ''], "--topic: '' is not a topic name: topic name must not be empty string"),
    (['--topic', '1abc'],
     "--topic: '1abc' is not a topic name: topic name token must not start with a number"),
    (['--topic', 'wrench', '--topic', '/wrench'],
     "--topic: /wrench named twice ('wrench' and '/wrench')"),
    (['--topic', '~/x', '--topic', '/forcectl_record/x'],
     "--topic: /forcectl_record/x named twice ('~/x' and '/forcectl_record/x')"),
    (['--wait', '-5'], '--wait: must be >= 0 (got -5.0)'),
    (['--wait', 'nan'], "argument --wait: must be a finite number (got 'nan')"),
    (['--duration', '0'], '--duration: must be > 0 (got 0.0)')])
def test_forcectl_record_refuses_bad_input_before_it_joins_the_graph(tmp_path, capsys, argv,
                                                                     line):
    # rcl's own refusals of a topic name came out of the recording as an internal error
    # (exit 1); a NaN wait waited for ever; a topic named twice, subscribed twice
    from forcectl_ros.tools.cli import main

    status = main(['record', '--out', str(tmp_path / 'bag'), *argv])
    captured = capsys.readouterr()
    assert status == 2
    assert captured.err.splitlines() == [f'forcectl: error: {line}']
    assert not (tmp_path / 'bag').exists()


@pytest.mark.parametrize('case', ['exists', 'no_folder'])
def test_forcectl_record_refuses_an_out_it_cannot_create_before_it_waits(tmp_path, capsys,
                                                                         case):
    # was: a wait of --wait seconds for the publishers, and only then the refusal
    from forcectl_ros.tools.cli import main

    if case == 'exists':
        out = tmp_path / 'bag'
        out.write_text('')
        line = f'{out}: exists already (a bag is written into a new directory)'
    else:
        out = tmp_path / 'missing' / 'bag'
        line = f'{out}: its folder {tmp_path / "missing"} does not exist'
    status = main(['record', '--out', str(out), '--wait', '30'])
    captured = capsys.readouterr()
    assert status == 2
    assert captured.err.splitlines() == [f'forcectl: error: {line}']
