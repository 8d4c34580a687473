<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of every node process of the experiment's graph (stiffness_node.graph:
  graph_environment sets FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the caller set one).

  A shared-memory receive port whose queue holds what the recorder is sent while it is held off
  the CPU: a process that does not run does not empty its port, and once the queue is full the
  writers drop what they send it (the reliable repair then recovers only what is still in their
  histories of 100 samples, 0.2 s at 500 Hz). The recorder is sent every experiment topic, about
  3,100 messages/s at 500 Hz and 6,200 at 1 kHz: 16384 entries (the default is 512) hold more than
  2 s at 1 kHz. The entries point into the writer's segment, so the segment holds them too: the
  sim bridge sends about 1,500 robot messages/s at 500 Hz; 8 MiB overflowed within a 2 s hold,
  32 MiB (the default is 512 KiB) do not. A full segment costs the writer a scan of its buffers
  at every send (the robot's loop slows down), so it must not overflow within the hold covered.
  Only the pages a stall fills are touched: the memory of a process is bounded by the segment.

  A port whose listener has not run for healthy_check_timeout_ms (default 1 s) is taken for the
  port of a dead process and dropped with all it holds: the recorder's ports wait longer
  (fastdds_recorder.xml, the same transport with a 3 s check, given to the recorder alone); every
  other node keeps the default, with which a node restarted after a SIGKILL reopens its ports at
  once (3 s made a restarted IK node hang at its start).

  With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, rmw_fastrtps_cpp keeps these transports and
  appends its own (shared memory and UDPv4 on localhost), so no UDP transport is declared here;
  the first shared-memory transport, this one, creates the participant's ports.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>graph_shm</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
        <port_queue_capacity>16384</port_queue_capacity>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="iiwa_stiffness_graph" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>graph_shm</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
