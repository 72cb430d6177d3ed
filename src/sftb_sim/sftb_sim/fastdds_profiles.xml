<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profiles every process of the project loads (sftb_sim.rosutil.apply_network_defaults
  sets FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the user names their own).

  Participant: user data over UDPv4 on 127.0.0.1 only, never over shared memory. A process
  killed while its receive thread held its shared-memory port's mutex made every later send
  to that port wait for the lock's timeout (about 1 s each; the controller's safe command
  was seen 6.4 s late). A dead UDP peer costs a sender nothing: the kernel drops datagrams
  to a closed port, or to a full buffer, at once. Under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
  rmw_fastrtps replaces the transports itself (built-ins off, its own shared-memory and
  UDPv4 transports appended to the profile's, initial peer 127.0.0.1, a UDPv4 metatraffic
  locator), so a UDP-only transport list here does not take shared memory out; fixing the
  default unicast locator to a UDPv4 address does: no shared-memory locator is announced,
  so no peer sends to one (README, Network and security).

  Writers: reliable writers send a heartbeat every 100 ms instead of Fast DDS's 3 s. A reader
  that missed samples (a reader stalled for a moment behind a 10-kHz loop overflows its
  receive buffer) asks for them again only when a heartbeat comes: with the default, a
  recorder waited 6 s for the rest (measured; tests/ros/test_mcap_record.py checks it). Each
  heartbeat lets a reader ask for up to 256 missed samples per writer, so the period also
  bounds how fast the writers repair a reader that was stopped: at 20 ms, an observer
  resumed after 27 s of SIGSTOP had the lockstep loop's writers resend so fast that the loop
  stood still for 0.5 s on a slow day (2026-12-24); at 100 ms it did not.
  rmw_fastrtps applies the ROS QoS (history, depth, reliability, durability) over this.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="sftb_participant" is_default_profile="true">
    <rtps>
      <defaultUnicastLocatorList>
        <locator>
          <udpv4>
            <address>127.0.0.1</address>
          </udpv4>
        </locator>
      </defaultUnicastLocatorList>
    </rtps>
  </participant>
  <data_writer profile_name="sftb_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod>
        <sec>0</sec>
        <nanosec>100000000</nanosec>
      </heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
