"""
The ``sim_plant`` node: robot, uneven surface and force sensor closing the loop over DDS.

Subscribes ``cmd_vel`` (geometry_msgs/Twist, or TwistStamped when
``command.stamped``), steps :class:`forcectl_ros.runtime.plant.PlantSimulator` (the
object the offline simulator uses) and publishes ``wrench``
(geometry_msgs/WrenchStamped, ``sensor.frame_id``, the pressing force times
``force_sign`` on ``axis.normal``) and ``~/truth`` (std_msgs/Float64MultiArray,
layout :data:`TRUTH_FIELDS`).

Clock
-----
Real time (default): a timer at ``sensor.rate`` advances the plant in fixed
steps of ``1/sensor.rate`` until it has caught up with the steady clock and
publishes each new sample (the last :data:`PUBLISH_BURST` of a late tick on ``wrench``,
the last :data:`TRUTH_BURST` on ``~/truth``; the worst lateness is in ``/diagnostics``:
``largest_catch_up`` [s] ending at the simulated time ``largest_catch_up_at`` [s]),
stamped ``t0 + n/sensor.rate`` (ROS time of the start plus the simulated time).  A
command older than ``command.timeout`` (receive time) counts as zero velocity, so a dead
controller leaves the plant holding still.

Surface
-------
``surface.*`` change at run time; the change is continuous under the tool
(:meth:`~forcectl_ros.runtime.plant.PlantSimulator.set_surface`: the new profile is
shifted to the height at the tool now, reported as ``surface_offset`` in
``/diagnostics``), so a switch from a sine to a ramp makes no step in the force.

Lockstep (``lockstep: true``): sample ``k`` is published, the plant waits for
the next command, steps once with it and publishes sample ``k+1``; the run is
deterministic and as fast as the loop allows.  Sample 0 goes out once the
``wrench`` subscriber and the ``cmd_vel`` publisher are both matched; if no
command arrives for :data:`LOCKSTEP_RESEND` seconds the current sample is sent
again (a best-effort subscriber may have missed it; the controller drops a
duplicate stamp).
"""

import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..base.params import PLANT
from ..runtime.plant import PlantSimulator
from .msgs import COMMAND_QOS, SENSOR_PUBLISHER_QOS, STATE_QOS, TwistReader, WrenchWriter
from .ros_params import NodeParameters
from .runner import run

__all__ = ['SimPlantNode', 'main', 'NODE_NAME', 'TRUTH_FIELDS', 'READ_ONLY',
           'LOCKSTEP_RESEND', 'LOCKSTEP_WRENCH_TIMEOUT', 'lockstep_wrench_timeout',
           'MAX_CATCH_UP_STEPS', 'PUBLISH_BURST', 'TRUTH_BURST']

NODE_NAME = 'sim_plant'

TRUTH_FIELDS = ('time', 'true_force', 'measured_force', 'x', 'y', 'surface_x', 'stiffness',
                'stamp', 'command_normal')
"""Layout of ``~/truth`` ``data``: simulated time [s] since the start, true contact force [N],
sensor force (delayed, biased, noisy, before ``force_sign``) [N], normal position x [m]
(positive into the surface), tangential position y [m], surface unevenness x_d(y) [m]
(positive toward the robot), contact stiffness under the tool [N/m]
(``surface.stiffness_*``), the header stamp of the ``wrench`` sample of this step [s]
(``sec + 1e-9 nanosec``), and the normal velocity command the step applied [m/s] (before
``force_sign``, positive into the surface; 0 when the command had timed out).  The last two
tell when each command took effect: matched with the controller's ``~/state`` (the stamp of
the sample each command answers, and the command), they measure the samples the transport
and the scheduling add to ``plant.delay`` in real time
(:func:`forcectl_ros.analysis.command_lag.command_lag`)."""

READ_ONLY = ('sensor.rate', 'lockstep', 'command.stamped', 'axis.normal', 'axis.tangential',
             'force_sign', 'plant.delay', 'plant.initial_penetration', 'sensor.seed',
             'control.rate', 'diagnostics.rate')
"""Keys fixed at start (message types, clock, delay buffer, initial state)."""

LOCKSTEP_RESEND = 0.5
"""Lockstep: wall time without a command after which the current sample is sent again [s]."""

LOCKSTEP_WRENCH_TIMEOUT = 10.0
"""``safety.wrench_timeout`` [s] the tools give the controller of a lockstep plant.  The plant
steps on every command it receives, so a watchdog command the controller sends while a
sample is late (a stall of the machine longer than the timeout) steps it once more and adds
a sample of delay to the loop for good (the bench's lockstep identification found T +1.0 and
+8.9 ms that way in two of six runs with the default 0.05 s)."""


def lockstep_wrench_timeout(configured):
    """
    Return the ``safety.wrench_timeout`` for the controller of a lockstep plant [s].

    Parameters
    ----------
    configured : float
        The configured timeout [s].

    Returns
    -------
    float
        ``configured``, at least :data:`LOCKSTEP_WRENCH_TIMEOUT` (a longer one stays).
    """
    return max(float(configured), LOCKSTEP_WRENCH_TIMEOUT)


MAX_CATCH_UP_STEPS = 1000
"""Real time: most steps taken in one tick; after a longer stall the clock is re-based."""

PUBLISH_BURST = 5
"""Real time: a late tick publishes the samples of its last this-many steps (a sensor
delivers every sample; older ones of a long stall would only be stale)."""

TRUTH_BURST = 100
"""Real time: a late tick publishes ``~/truth`` for its last this-many steps (the record of
what the plant did, including the steps whose samples a late tick did not send)."""


class SimPlantNode(Node):
    """
    Node ``sim_plant``.

    Parameters
    ----------
    node_name : str
        Node name (default ``sim_plant``).
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context=``, ``parameter_overrides=``...).

    Raises
    ------
    ForceCtlError
        For invalid parameters (the message names the key).
    """

    def __init__(self, node_name=NODE_NAME, **kwargs):
        super().__init__(node_name, **kwargs)
        self._schema = NodeParameters(self, PLANT, read_only=READ_ONLY,
                                      check=self._check, on_change=self._apply)
        p = self._schema.params
        self.lockstep = p['lockstep']
        self._dt_ns = max(1, round(1e9 / p['sensor.rate']))
        self.plant = PlantSimulator.from_params(p, dt=1.0 / p['sensor.rate'])
        self._writer = WrenchWriter(normal_axis=p['axis.normal'], sign=p['force_sign'],
                                    frame_id=p['sensor.frame_id'])
        command_reader = TwistReader(p['command.stamped'], p['axis.normal'],
                                     p['axis.tangential'], p['force_sign'])
        self._read_command = command_reader.read
        self._command_timeout_ns = round(p['command.timeout'] * 1e9)
        self._wrench_pub = self.create_publisher(WrenchStamped, 'wrench', SENSOR_PUBLISHER_QOS)
        self._truth_pub = self.create_publisher(Float64MultiArray, '~/truth', STATE_QOS)
        self._truth = Float64MultiArray()
        self._truth.layout.dim = [MultiArrayDimension(
            label=','.join(TRUTH_FIELDS), size=len(TRUTH_FIELDS), stride=len(TRUTH_FIELDS))]
        self._truth.data = [0.0] * len(TRUTH_FIELDS)
        # Raw: the commands are read from their bytes (msgs.TwistReader), not built as messages.
        self._command_sub = self.create_subscription(command_reader.msg_type, 'cmd_vel',
                                                     self._on_command, COMMAND_QOS, raw=True)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # State of the loop.
        self.steps = 0                     # plant steps taken (sample index)
        self.commands_received = 0
        self.unreadable_commands = 0       # cmd_vel messages whose bytes did not read
        self._applied_normal = 0.0         # normal velocity the last step applied
        self._v_normal = 0.0
        self._v_tangential = 0.0
        self._last_command_ns = None       # steady clock
        self._t0_ros_ns = self.get_clock().now().nanoseconds
        self._t0_mono_ns = time.monotonic_ns()
        self._started = False
        self._last_publish_mono = 0.0
        self._rebases = 0
        self._largest_catch_up = 0         # most steps one late tick had to take ...
        self._largest_catch_up_step = 0    # ... and the step it ended at
        if self.lockstep:
            self._timer = self.create_timer(0.02, self._on_lockstep_timer)
        else:
            self._timer = self.create_timer(self._dt_ns * 1e-9, self._on_realtime_timer)
        self._diag_timer = self.create_timer(1.0 / p['diagnostics.rate'], self._on_diagnostics)
        self.get_logger().info(
            f'{self.get_name()} ready: {"lockstep" if self.lockstep else "real time"} at '
            f'{p["sensor.rate"]:g} Hz, K={self.plant.stiffness:g} N/m, '
            f'tau={self.plant.robot_time_constant:g} s, T={self.plant.delay:g} s '
            f'({self.plant.delay_samples} samples), surface {p["surface.profile"]}, '
            f'start force {self.plant.true_force:g} N')

    # --------------------------------------------------------------- parameters
    @property
    def params(self):
        """The node's current parameters (:class:`forcectl_ros.base.params.ParameterSet`)."""
        return self._schema.params

    @staticmethod
    def _check(params, changed):
        # The plant's own rules (e.g. trapezoid geometry) on the candidate values.
        PlantSimulator.from_params(params)

    def _apply(self, params, changed):
        plant = self.plant
        # The core applies them (a surface change is continuous under the tool: the new
        # profile is shifted to the height there now; a stiffness change too: the new
        # material's rest position is offset), as the offline simulator does.
        offset = plant.configure(params, changed)
        if any(key.startswith('surface.stiffness_') for key in changed):
            self.get_logger().info(f'stiffness profile changed at y={plant.y:.6f} m: '
                                   f'{plant.active_stiffness:g} N/m under the tool')
        if any(key.startswith('surface.') and not key.startswith('surface.stiffness_')
               for key in changed):
            self.get_logger().info(f'surface changed at y={plant.y:.6f} m: offset '
                                   f'{offset:.6g} m keeps x_d={plant.surface_x:.6g} m')
        self._writer.msg.header.frame_id = params['sensor.frame_id']
        self._command_timeout_ns = round(params['command.timeout'] * 1e9)
        self.get_logger().info('parameters changed: ' + ', '.join(
            f'{key}={params[key]!r}' for key in changed))

    # ------------------------------------------------------------------- loop
    def _on_command(self, data):
        command = self._read_command(data)
        if command is None:        # bytes that are no Twist: ignored, as a robot would
            self.unreadable_commands += 1
            return
        self._v_normal, self._v_tangential = command
        self._last_command_ns = time.monotonic_ns()
        self.commands_received += 1
        if self.lockstep and self._started:
            self.plant.step(self._v_normal, self._v_tangential)
            self.steps += 1
            self._applied_normal = self._v_normal
            self._publish()

    def _on_lockstep_timer(self):
        now = time.monotonic()
        if not self._started:
            if (self._wrench_pub.get_subscription_count() > 0
                    and self._command_sub.get_publisher_count() > 0):
                self._started = True
                self._publish()
            return
        if now - self._last_publish_mono > LOCKSTEP_RESEND:
            self._publish()

    def _on_realtime_timer(self):
        now_ns = time.monotonic_ns()
        target = (now_ns - self._t0_mono_ns) // self._dt_ns
        behind = target - self.steps
        if behind <= 0:
            return
        if behind > MAX_CATCH_UP_STEPS:
            # A long stall: take the most steps allowed and re-base the clock on them.
            self._t0_mono_ns += (behind - MAX_CATCH_UP_STEPS) * self._dt_ns
            self._rebases += 1
            behind = MAX_CATCH_UP_STEPS
        if (self._last_command_ns is None
                or now_ns - self._last_command_ns > self._command_timeout_ns):
            v_normal = v_tangential = 0.0
        else:
            v_normal, v_tangential = self._v_normal, self._v_tangential
        if behind > self._largest_catch_up:
            self._largest_catch_up = behind
            self._largest_catch_up_step = self.steps + behind
        step = self.plant.step
        self._applied_normal = v_normal
        for remaining in range(behind - 1, -1, -1):
            step(v_normal, v_tangential)
            self.steps += 1
            if remaining < PUBLISH_BURST:
                self._publish()
            elif remaining < TRUTH_BURST:
                self._publish_truth()
        self._started = True

    def _publish(self):
        stamp_ns = self._t0_ros_ns + self.steps * self._dt_ns
        self._wrench_pub.publish(self._writer.fill(self.plant.measured_force, stamp_ns))
        self._publish_truth(stamp_ns)
        self._last_publish_mono = time.monotonic()

    def _publish_truth(self, stamp_ns=None):
        # ~/truth of the current step; stamp_ns: its wrench stamp when _publish has it.
        plant = self.plant
        steps = self.steps
        if stamp_ns is None:
            stamp_ns = self._t0_ros_ns + steps * self._dt_ns
        data = self._truth.data
        data[0] = steps * self._dt_ns * 1e-9
        data[1] = plant.true_force
        data[2] = plant.measured_force
        data[3] = plant.x
        data[4] = plant.y
        data[5] = plant.surface_x
        data[6] = plant.active_stiffness
        data[7] = stamp_ns // 1_000_000_000 + (stamp_ns % 1_000_000_000) * 1e-9
        data[8] = self._applied_normal
        self._truth_pub.publish(self._truth)

    # ------------------------------------------------------------ diagnostics
    def command_age(self):
        """Seconds since the last command (steady clock); ``inf`` before the first."""
        if self._last_command_ns is None:
            return float('inf')
        return (time.monotonic_ns() - self._last_command_ns) * 1e-9

    def _on_diagnostics(self):
        age = self.command_age()
        holding = age > self._command_timeout_ns * 1e-9
        status = DiagnosticStatus()
        status.name = f'{self.get_name()}: simulation'
        status.hardware_id = self.get_fully_qualified_name()
        status.level = DiagnosticStatus.OK
        if self.lockstep:
            status.message = 'lockstep' if self._started else 'lockstep: waiting for the loop'
        else:
            status.message = 'real time' + (': no command, holding still' if holding else '')
            if holding and self._last_command_ns is not None:
                status.level = DiagnosticStatus.WARN
        plant = self.plant
        values = [
            ('mode', 'lockstep' if self.lockstep else 'real_time'),
            ('steps', str(self.steps)),
            ('sim_time', f'{self.steps * self._dt_ns * 1e-9:.6f}'),
            ('commands_received', str(self.commands_received)),
            ('unreadable_commands', str(self.unreadable_commands)),
            ('command_age', f'{age:.6f}'),
            ('holding_still', str(holding).lower()),
            ('true_force', f'{plant.true_force:.6f}'),
            ('measured_force', f'{plant.measured_force:.6f}'),
            ('x', f'{plant.x:.9f}'),
            ('y', f'{plant.y:.9f}'),
            ('surface_x', f'{plant.surface_x:.9f}'),
            ('surface_offset', f'{plant.surface_offset:.9f}'),
            ('clock_rebases', str(self._rebases)),
            # The timer's worst lateness: a tick that had to take n steps at once published
            # only the last PUBLISH_BURST of them (the process was held, not the loop).
            ('largest_catch_up', f'{self._largest_catch_up * self._dt_ns * 1e-9:.6f}'),
            ('largest_catch_up_at', f'{self._largest_catch_up_step * self._dt_ns * 1e-9:.6f}'),
        ]
        status.values = [KeyValue(key=key, value=value) for key, value in values]
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [status]
        self._diag_pub.publish(msg)


def main(args=None):
    """Run the ``sim_plant`` node."""
    return run(SimPlantNode, args, program='sim_plant', events_executor=True, scope=PLANT,
               read_only=READ_ONLY)


if __name__ == '__main__':
    raise SystemExit(main())

