<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile of the recorder process of the experiment's graph (stiffness_node.graph gives
  it to the recorder in place of fastdds_graph.xml, whose transport it repeats).

  This is the recorder's copy of fastdds_graph.xml (see there) with a 3 s health check: a port
  whose listener has not run for healthy_check_timeout_ms (default 1 s, exactly the stall to
  cover) is taken for the port of a dead process and dropped with all it holds. The check belongs
  to the port's creator, so only the recorder's ports wait longer; a participant that reopens the
  port of a killed recorder waits up to that long at its start.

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
        <healthy_check_timeout_ms>3000</healthy_check_timeout_ms>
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
