# Parameters of the sim_bridge node (sim_bridge/bridge_node.py); the defaults of
# SimConfig (sim_core.py). Angles in rad, lengths in m, times in s; matrices 3x3
# row-major in the base frame iiwa_link_0. All read-only.
# Run: sim_bridge --ros-args --params-file sim_bridge/config/sim_bridge.yaml
# Generated from sim_bridge.sim_core.SimConfig: python -m iiwa_common.parameters --write
sim_bridge:
  ros__parameters:
    # FRI period [s]: 0.001, 0.002, 0.005 or 0.01.
    period_s: 0.002
    # Natural frequency of the joint position servos [Hz].
    servo_bandwidth_hz: 20.0
    # Damping ratio of the joint position servos.
    servo_damping_ratio: 0.7
    # Servo stiffness of every joint [Nm/rad]: 0 = infinitely stiff (the hand cannot move the robot); > 0 lets the hand force act back through J^T F.
    joint_stiffness_nm_per_rad: 0.0
    # Joint positions at start [rad], KUKA convention, iiwa_joint_1..7.
    initial_joint_positions: [0.0, 0.6, 0.0, -1.3, 0.0, 1.2, 0.0]
    # Tool length past KUKA's flange <prefix>link_ee along its z axis [m]: the end effector (targets, measured pose, the hand) is that frame (-0.0061: the thesis's frame 7).
    tool_length_m: 0.0
    # Hand inertia I [kg], 3x3 row-major, base frame.
    limb_inertia_kg: [1.5, -0.4, 0.05, -0.4, 1.2, 0.0, 0.05, 0.0, 1.0]
    # Hand viscosity B [N s/m], 3x3 row-major, base frame.
    limb_viscosity_n_s_per_m: [17.0, -3.0, 1.0, -3.0, 9.5, 0.75, 1.0, 0.75, 12.0]
    # Hand stiffness K [N/m], 3x3 row-major, base frame.
    limb_stiffness_n_per_m: [300.0, -60.0, 20.0, -60.0, 150.0, 15.0, 20.0, 15.0, 200.0]
    # White noise on the measured force, std per axis [N].
    force_noise_std_n: 0.5
    # Slow voluntary force drift of the hand, RMS per axis [N].
    force_drift_rms_n: 0.3
    # Cut-off of the voluntary drift (2nd-order low-pass) [Hz].
    force_drift_bandwidth_hz: 0.5
    # White noise on the measured joint positions, std [rad].
    position_noise_std_rad: 0.0
    # Seed of every random stream (drift, force noise, position noise).
    seed: 0
    # Periods without a command after which commanding stops (safety stop command_timeout).
    command_timeout_periods: 100
    # COMMANDING_WAIT accepts a first command only this close to the measured joints [rad].
    start_tolerance_rad: 0.05
    # A command further than this from the measured joints is a jump: safety stop [rad].
    max_command_deviation_rad: 0.2
    # Go to COMMANDING_WAIT by itself when the session is first MONITORING_READY (no service call).
    auto_start_commanding: true
    # History depth of the published topics (reliable, keep-last; covers the periods a late loop publishes back to back, so that a reliable recorder loses none).
    qos_depth: 100
    # Lock-step (0: real time): while commanding, each period waits up to this long for the client's answer to the sample just published before the robot steps, and never skips ahead; the guard counts time in periods [s].
    lock_step_timeout_s: 0.0
    # Busy-wait this long before each deadline instead of sleeping [s] (less jitter, more CPU).
    spin_wait_s: 5.0e-05
    # SCHED_FIFO priority (1-99) of the loop thread and, when the node runs as its own process, of all its threads (DDS's too); 0: normal scheduling. Needs CAP_SYS_NICE or an rtprio limit; if refused, the node warns and runs with normal scheduling.
    realtime_priority: 0
    # Names of the seven joints, base to flange, in joint states (matched by name) and commands (in this order); lbr_fri_ros2_stack: lbr_A1 .. lbr_A7.
    joint_names: ["iiwa_joint_1", "iiwa_joint_2", "iiwa_joint_3", "iiwa_joint_4", "iiwa_joint_5", "iiwa_joint_6", "iiwa_joint_7"]
    # frame_id of the end-effector pose and the wrench (the robot's base frame).
    base_frame: "iiwa_link_0"
    # The interface: 'fri' (iiwa/joint_command in; joint_states, iiwa/ee_pose, iiwa/ee_wrench, iiwa/commanded_joint_states every period) or 'lbr_stack' (lbr_fri_ros2_stack's ros2_control: forward_position_controller/commands in, joint_states and force_torque_broadcaster/wrench at the controller rate, command smoothing, the stack's command guard; the lbr_stack parameters below).
    interface_profile: "fri"
    # lbr_stack: controller manager update_rate [Hz]: joint states and the wrench are published, and the newest forward command becomes the target, at this rate; it divides the FRI rate 1/period_s.
    controller_update_rate_hz: 100
    # lbr_stack: time constant of the stack's command smoothing at every FRI sample [s] (joint_position_tau; 0: none).
    joint_position_tau_s: 0.04
    # lbr_stack: the servos saturate at this times the joint velocity limits (fri: at the limits), so that commands too fast for the robot show in the measured velocity that the stack's command guard checks.
    drive_velocity_limit_scale: 1.5
    # lbr_stack: cut-off of the stack's low-pass of the external joint torque at every FRI sample [Hz] (external_torque_cutoff_frequency), below the Nyquist frequency.
    external_torque_cutoff_hz: 10.0
    # lbr_stack: update rate of the estimated force-torque sensor [Hz]; it divides controller_update_rate_hz.
    ft_update_rate_hz: 100
    # lbr_stack: damping of the flange Jacobian's damped pseudo-inverse in the wrench estimate.
    ft_damping: 0.2
    # lbr_stack: soft deadband of the estimated wrench, per component in the base frame: force x, y, z [N], torque x, y, z [Nm].
    ft_thresholds: [2.0, 2.0, 2.0, 0.5, 0.5, 0.5]
    # lbr_stack: frame_id of the estimated wrench, KUKA's flange; '': base_frame's prefix and link_ee (lbr_link_0 -> lbr_link_ee).
    flange_frame: ""
