"""
Real time at 1 kHz: sim_plant and force_controller processes, a set-point step.

Both nodes run as the installed console scripts; the step goes through the controller's
parameter service.

The tool starts pressed in at 10 N with f_d = 10 N (in contact, above the contact
threshold), then ``force_setpoint`` goes to 50 N: a 40 N step of the linear loop.  The
overshoot of the filtered force (the signal the paper's Table 1 reports) must be within 3
points of the linear prediction for the Table 1 P controller (no derivative kick, so the
saturation and the rate limit stay out of the way), and the force must settle at 50 N.
Then the controller is killed: the plant must hold still (command.timeout).
"""

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Vector3Stamped
from node_harness import PAPER_YAML, Processes, RosHarness
from std_msgs.msg import Float64MultiArray

from forcectl_ros.analysis.model import PidGains, Plant
from forcectl_ros.analysis.stepmetrics import closed_loop_step, step_metrics
from forcectl_ros.nodes.msgs import STATE_QOS

pytestmark = [pytest.mark.ros, pytest.mark.slow]

KP = 0.002229           # Table 1, P row
START, FINAL = 10.0, 50.0
RECORD = 2.5            # s after the step
STIFFNESS = 3000.0


class StateRecorder:
    def __init__(self, node):
        self.samples = []  # (stamp [s] since the first, filtered force, error, command)
        self.epoch = None
        self.diagnostics = {}
        node.create_subscription(Vector3Stamped, '/force_controller/state', self._on_state,
                                 STATE_QOS)
        node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diagnostics, 10)

    def _on_state(self, msg):
        ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        if self.epoch is None:
            self.epoch = ns
        self.samples.append(((ns - self.epoch) / 1e9, msg.vector.x, msg.vector.y, msg.vector.z))

    def _on_diagnostics(self, msg):
        for status in msg.status:
            self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def settled_at(self, value, span=0.3, tolerance=0.2):
        if not self.samples:
            return False
        last = self.samples[-1][0]
        window = [s[1] for s in self.samples if s[0] >= last - span]
        return (len(window) > 20 and self.samples[0][0] < last - span
                and max(abs(f - value) for f in window) < tolerance)


def test_step_at_1khz_settles_with_the_predicted_overshoot():
    common = ['--params-file', PAPER_YAML, '-p', f'force_setpoint:={START}',
              '-p', f'pid.kp:={KP}', '-p', 'pid.kd:=0.0', '-p', 'pid.ki:=0.0',
              '-p', 'surface.profile:=flat',
              # As with a real driver: both topics remapped (-r from:=to).
              '-r', 'wrench:=/ft_sensor/wrench', '-r', 'cmd_vel:=/robot/twist_cmd']
    procs = Processes()
    ros = RosHarness()
    try:
        # The loop runs with a real-time scheduling policy where allowed, as on a robot PC:
        # the measure is the control loop, not the other jobs sharing the machine's 2 cores.
        plant = procs.start('sim_plant', *common,
                            '-p', f'plant.initial_penetration:={START / STIFFNESS!r}',
                            realtime=True)
        controller = procs.start('force_controller', *common, '-p', 'autostart:=true',
                                 realtime=True)
        recorder = StateRecorder(ros.client_node)

        def ready():
            assert plant.poll() is None, procs.output(plant)
            assert controller.poll() is None, procs.output(controller)
            return recorder.settled_at(START)

        ros.spin_until(ready, 40.0, f'the preloaded loop settled at {START} N')
        (result,) = ros.set_parameters('force_controller', {'force_setpoint': FINAL})
        assert result.successful, result.reason
        # The step's sample: the first whose error jumps (the recorder may lag behind).
        ros.spin_until(lambda: recorder.samples[-1][2] > 0.5 * (FINAL - START), 20.0,
                       'the set-point step in ~/state')
        step_stamp = next(s[0] for s in recorder.samples if s[2] > 0.5 * (FINAL - START))
        ros.spin_until(lambda: recorder.samples[-1][0] > step_stamp + RECORD, 40.0,
                       f'{RECORD} s of the step')
        ros.spin_until(lambda: 'force_controller: force control' in recorder.diagnostics,
                       10.0, 'controller diagnostics')
        diagnostics = recorder.diagnostics['force_controller: force control']
        # Controller death: the plant treats the silent command topic as zero velocity.
        truth = []
        ros.client_node.create_subscription(Float64MultiArray, '/sim_plant/truth',
                                            lambda msg: truth.append(tuple(msg.data)), STATE_QOS)
        ros.spin_until(lambda: len(truth) > 10, 10.0, '/sim_plant/truth')
        controller.kill()
        controller.wait(timeout=10)
        killed_at = truth[-1][0]
        ros.spin_until(lambda: truth[-1][0] > killed_at + 1.0, 20.0, '1 s of plant after the kill')
        assert plant.poll() is None, procs.output(plant)
    finally:
        ros.close()
        procs.close()
    data = np.array(recorder.samples)
    after = data[(data[:, 0] >= step_stamp) & (data[:, 0] <= step_stamp + RECORD)]
    t = after[:, 0] - step_stamp
    force = after[:, 1]
    peak = float(np.max(force))
    tail = force[t > RECORD - 0.3]
    if tail.size < 30:
        # Under heavy load the test process (not the loop) can fall behind the reliable
        # depth-100 ~/state stream and lose a stretch: judge the last samples it did get.
        tail = force[-100:]
    final = float(np.mean(tail))
    overshoot = (peak - FINAL) / (FINAL - START) * 100.0
    tl, yl = closed_loop_step(Plant(0.05, 0.008, STIFFNESS, 0.05), PidGains(KP), FINAL - START,
                              3.0, signal='measured')
    predicted = step_metrics(tl, yl).overshoot_percent
    print(f'real time 1 kHz: overshoot {overshoot:.2f} % (linear {predicted:.2f} %), '
          f'final {final:.3f} N, samples {len(after)}, input rate '
          f'{diagnostics["input_rate_hz"]} Hz, latency {diagnostics["latency_mean_us"]} us')
    assert abs(final - FINAL) <= 0.5
    assert abs(overshoot - predicted) <= 3.0
    assert diagnostics['state'] == 'contact' and diagnostics['fault'] == ''
    still = np.array([row for row in truth if row[0] > killed_at + 0.6])
    assert len(still) > 10
    assert np.ptp(still[:, 3]) < 1e-7             # x: holding still
    assert abs(still[-1, 1] - FINAL) < 2.0        # still pressing at about f_d, not drifting
    # Samples on the plant's 1 kHz grid (how many arrive depends on the machine's load).
    assert len(after) > 100
    grid = (after[:, 0] - after[0, 0]) * 1000.0
    assert np.max(np.abs(grid - np.round(grid))) < 0.01
