# The paper's force control loop (Section 4) as one ROS 2 parameters file.
# Read by `forcectl --params`, force_controller, sim_plant and force_design alike.
/**:
  ros__parameters:
    force_setpoint: 50.0            # f_d [N]
    plant:
      robot_time_constant: 0.05     # tau [s]
      delay: 0.008                  # T [s]
      stiffness: 3000.0             # K [N/m]
    filter:
      time_constant: 0.05           # tau_LP [s]
    pid:                            # Table 1, PD row
      kp: 0.004211
      kd: 0.001111
      ki: 0.0
      derivative_on: error          # the paper differentiates the error
    control:
      rate: 1000.0                  # [Hz] the paper's 1 ms step
    command:
      # Limits of a real robot (the paper's loop has none). Kp * f_d = 0.21 m/s fits, but the PD's
      # ideal derivative on the error kicks Kd * f_d / dt = 55 m/s for one sample on a set-point step:
      # that spike is clipped here (step: 0 % overshoot, 1.27 s). Table 1 is the unclipped loop:
      # forcectl simulate --set command.max_velocity=100 --set command.max_acceleration=1e6
      max_velocity: 0.25            # [m/s]
      max_acceleration: 50.0        # [m/s^2]
    task:
      max_force_error: 3.0          # e_max [N] (Section 4.4)
      tangential_velocity: 0.01     # v_y [m/s]
    surface:
      profile: ramp                 # flat | ramp | trapezoid | sine
      slope: 0.314                  # dx_e/dy: M = 0.314 * 0.01 = 0.00314 m/s (Fig. 9)
      amplitude: 0.01               # A [m] (Fig. 10)
      wavelength: 0.1               # lambda [m]: omega = 2 pi 0.01 / 0.1 = 0.628 rad/s
    design:
      structure: PD
      min_gain_margin: 2.0
      min_phase_margin_deg: 45.0
