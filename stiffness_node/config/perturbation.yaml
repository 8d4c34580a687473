# Parameters of the perturbation node (stiffness_node/perturbation_node.py); the
# defaults of PerturbationNodeConfig (perturbation.py).
# Lengths in m, times in s, rates in Hz. All read-only (fixed for the trial).
# Run: perturbation --ros-args --params-file stiffness_node/config/perturbation.yaml
# Generated from stiffness_node.perturbation.PerturbationNodeConfig: python -m iiwa_common.parameters --write
perturbation:
  ros__parameters:
    # Low-pass cutoff of the perturbation [Hz] (brick wall; the thesis example used 5).
    cutoff_hz: 10.0
    # Sample (and publish) rate of the perturbation [Hz]; the FRI rate.
    sample_rate_hz: 500.0
    # RMS displacement per perturbed axis over the full-amplitude part [m] (used when peak_m is 0).
    rms_m: 0.0015
    # If > 0: scale each perturbed axis to this largest |offset| [m] instead of rms_m.
    peak_m: 0.0
    # Length of the perturbation including both fades [s].
    duration_s: 45.0
    # Raised-cosine fade-in and fade-out time at each end [s].
    fade_s: 1.0
    # Perturbed axes of the base frame, any of x, y, z (the others stay at 0).
    axes: ["x", "y", "z"]
    # Seed of the random streams (one independent stream per axis).
    seed: 0
    # Nominal pose: measured (the first measured robot sample after the start) or parameter (nominal_position, nominal_orientation).
    nominal_source: "measured"
    # The robot's measured samples: ee_pose (PoseStamped on iiwa/ee_pose) or joint_states (JointState on joint_states, KUKA convention: the pose by forward kinematics of the flange plus tool_length_m).
    measured_source: "ee_pose"
    # Names of the seven joints, base to flange, in joint states (matched by name) and commands (in this order); lbr_fri_ros2_stack: lbr_A1 .. lbr_A7.
    joint_names: ["iiwa_joint_1", "iiwa_joint_2", "iiwa_joint_3", "iiwa_joint_4", "iiwa_joint_5", "iiwa_joint_6", "iiwa_joint_7"]
    # Tool length past KUKA's flange <prefix>link_ee along its z axis [m]: the end effector (targets, measured pose, the hand) is that frame (-0.0061: the thesis's frame 7).
    tool_length_m: 0.0
    # Nominal end-effector position x, y, z in frame_id [m] (nominal_source parameter).
    nominal_position: [0.5, 0.0, 0.5]
    # Nominal orientation quaternion x, y, z, w (normalised; nominal_source parameter).
    nominal_orientation: [0.0, 1.0, 0.0, 0.0]
    # What paces the samples: robot (one target per measured robot sample, stamped with its stamp: locked to the robot's period, as an FRI client answers each state) or monotonic (its own loop at sample_rate_hz, stamped with the node clock).
    clock_source: "robot"
    # With clock_source robot: the target answering a robot sample is for the sample this many periods (1 / sample_rate_hz) later, and stamped with its time, so it is at the IK node before that sample is (0: the same sample).
    robot_lead_periods: 1
    # With clock_source robot: end the trial (exit 1) when no measured robot sample came for this long [s].
    robot_timeout_s: 2.0
    # Before starting, wait until the target and offset topics each have this many subscriptions (e.g. 2: iiwa_ik and the recorder).
    wait_for_subscribers: 0
    # Give up (exit 1) if the subscribers or, with nominal_source measured, a measured robot sample have not come within this time [s].
    start_timeout_s: 15.0
    # Frame of the targets and offsets (and of the measured pose).
    frame_id: "iiwa_link_0"
    # Publish the nominal pose this long before the perturbation starts [s].
    start_delay_s: 1.0
    # Publish the nominal pose this long after the perturbation ends [s].
    hold_s: 1.0
    # After the hold: exit (stop, exit code 0) or hold (keep publishing the nominal pose until shut down).
    end_action: "exit"
    # History depth of the reliable target and offset publishers (covers a burst of caught-up ticks, so that a reliable recorder loses none).
    qos_depth: 100
    # SCHED_FIFO priority (1-99) of the loop thread and, when the node runs as its own process, of all its threads (DDS's too); 0: normal scheduling. Needs CAP_SYS_NICE or an rtprio limit; if refused, the node warns and runs with normal scheduling.
    realtime_priority: 0
    # Rate of /perturbation/diagnostics (progress) [Hz], 0.1 to 10.
    diagnostics_rate_hz: 2.0
