<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of every process of the furuta graph (furuta_sim_node.qos.use_stream_profile points
  FASTRTPS_DEFAULT_PROFILES_FILE here unless it is already set).

  The stream topics are reliable and keep-all (qos.STREAM): a writer keeps every sample until its
  readers acknowledge it, and they acknowledge on the writer's heartbeat. Fast DDS's default heartbeat
  period is 3 s, so at 500 Hz a writer held 1,500 samples a topic and released them all at once every
  3 s: a 20-45 ms stall in each process every 3 s, the latency tail of the streaming predictor on a
  real run (five topics into it; scripts/bench_predictor.py, docs/ros.md). A heartbeat every 0.1 s
  releases 50 samples a topic at a time. The ROS QoS (reliability, history, durability) still comes
  from the code; this sets only what ROS cannot.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="furuta stream writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
