# Parameters of the iiwa_ik node (iiwa_ik_node/ik_node.py); the defaults of
# IKConfig (ik_core.py). Angles in rad, lengths in m, times in s.
# Read-only parameters take effect at start only; the others may change at run time.
# Run: iiwa_ik --ros-args --params-file iiwa_ik_node/config/iiwa_ik.yaml
# Generated from iiwa_ik_node.ik_core.IKConfig: python -m iiwa_common.parameters --write
iiwa_ik:
  ros__parameters:
    # IK solver: lm (Levenberg-Marquardt), nr (Newton-Raphson) or bfgs.
    method: "lm"
    # Solver convergence tolerance on position [m].
    position_tolerance_m: 1.0e-06
    # Solver convergence tolerance on orientation [rad].
    rotation_tolerance_rad: 1.0e-06
    # Solver iteration budget per target.
    max_iterations: 50
    # Cost weight of the position error.
    weight_position: 1.0
    # Cost weight of the orientation error.
    weight_orientation: 1.0
    # Cost weight of the elbow error (used only with a fresh elbow target).
    weight_elbow: 0.1
    # Tool length past KUKA's flange <prefix>link_ee along its z axis [m]: the end effector (targets, measured pose, the hand) is that frame (-0.0061: the thesis's frame 7).
    tool_length_m: 0.0
    # Commands stay this far inside every joint limit [rad] (read-only: a change could not be met without a jump). (read-only)
    joint_limit_margin_rad: 0.05
    # Fraction (0, 1] of the joint velocity limits that commands may use.
    velocity_limit_scale: 0.5
    # Command loop period [s]: longest wait for a target, and the dt cap of the rate limit.
    command_period_s: 0.001
    # What a command answers: target (each new target, and every command_period_s while the arm is on its way) or joint_state (each measured joint state, once, as an FRI client answers each robot cycle: at most one command per robot period, never a burst after a stall). (read-only)
    command_trigger: "target"
    # A target (or elbow target, joint state) older than this is stale: hold the last command [s].
    stale_timeout_s: 0.2
    # Expected frame_id of targets; others are rejected.
    frame_id: "iiwa_link_0"
    # Names of the seven joints, base to flange, in joint states (matched by name) and commands (in this order); lbr_fri_ros2_stack: lbr_A1 .. lbr_A7. (read-only)
    joint_names: ["iiwa_joint_1", "iiwa_joint_2", "iiwa_joint_3", "iiwa_joint_4", "iiwa_joint_5", "iiwa_joint_6", "iiwa_joint_7"]
    # Targets stamped further than this in the future are rejected [s].
    max_future_stamp_s: 0.1
    # A joint state older than this (by arrival) is not used to seed or to check divergence [s].
    measurement_timeout_s: 0.05
    # Consecutive fresh joint states that must diverge from the command before a re-seed; until then the node holds (publishes nothing).
    reseed_confirmations: 3
    # Re-seed from the measured joints when any differs by more from every command of the last follow_lag_s [rad]: the robot did not follow (stopped, or moved by something else).
    reseed_threshold_rad: 0.05
    # How far the measured joints may lag behind the commands (transport, scheduling, servo) and still count as following: they are compared with every command of this window [s].
    follow_lag_s: 0.1
    # History depth of the real-time topics. (read-only)
    qos_depth: 1
    # Reliability of the real-time topics: best_effort or reliable. (read-only)
    qos_reliability: "best_effort"
    # Also publish std_msgs/Float64MultiArray for a ros2_control forward command controller. (read-only)
    publish_forward_commands: false
    # Rate of /iiwa_ik/diagnostics [Hz], 1 to 10. (read-only)
    diagnostics_rate_hz: 2.0
    # SCHED_FIFO priority (1-99) of the loop thread and, when the node runs as its own process, of all its threads (DDS's too); 0: normal scheduling. Needs CAP_SYS_NICE or an rtprio limit; if refused, the node warns and runs with normal scheduling. (read-only)
    realtime_priority: 0
