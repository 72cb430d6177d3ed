<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profiles every process of the project loads (sftb_sim.rosutil.apply_network_defaults
  sets FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user names their own).

  Reliable writers send a heartbeat every 20 ms instead of Fast DDS's 3 s. A reader that
  missed samples (its shared-memory port holds 512 messages; a reader stalled for a moment
  behind a 10-kHz loop overflows it) asks for them again only when a heartbeat comes: with the
  default, a recorder waited 6 s for the rest (measured; tests/test_mcap_cli.py checks it).
  rmw_fastrtps applies the ROS QoS (history, depth, reliability, durability) over this.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="sftb_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>20000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
