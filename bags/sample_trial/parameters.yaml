recorder:
  ros__parameters:
    output_path: bags/sample_trial
    compression: zstd
sim_bridge:
  ros__parameters:
    period_s: 0.002
    seed: 1
iiwa_ik:
  ros__parameters:
    command_period_s: 0.002
    qos_reliability: reliable
    qos_depth: 10
    command_trigger: joint_state
perturbation:
  ros__parameters:
    sample_rate_hz: 500.0
    duration_s: 20.0
    rms_m: 0.0015
    seed: 1
    nominal_source: measured
    wait_for_subscribers: 1
    start_delay_s: 2.0
