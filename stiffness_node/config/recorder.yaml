# Parameters of the recorder node (stiffness_node/recorder_node.py); the defaults of
# RecorderConfig (recorder.py). Times in s. All read-only.
# The recorded topics are the table EXPERIMENT_TOPICS plus extra_topics.
# Run: recorder --ros-args --params-file stiffness_node/config/recorder.yaml \
#        -p output_path:=bags/trial_1
# Generated from stiffness_node.recorder.RecorderConfig: python -m iiwa_common.parameters --write
recorder:
  ros__parameters:
    # Bag directory to create (refused if it exists); empty: rosbag2_YYYY_MM_DD-HH_MM_SS in the working directory.
    output_path: ""
    # More topics to record, as 'topic:type' (type pkg/msg/Name) or 'topic:type:transient_local'.
    extra_topics: []
    # History depth of every recorder subscription (reliable unless a publisher offers only best effort).
    qos_depth: 1000
    # Period of the loop that takes all queued messages in batches [s].
    take_period_s: 0.01
    # Close the pending MCAP chunk and flush at least this often [s], take_period_s to 60: the data a SIGKILL can lose.
    chunk_period_s: 0.1
    # MCAP chunk compression: zstd (smaller, at no measurable CPU cost) or none (as ros2 bag record).
    compression: "zstd"
