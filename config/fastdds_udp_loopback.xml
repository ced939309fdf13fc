<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile: every participant on one machine, over UDPv4 on 127.0.0.1 only.
  Use it with both
      export FASTRTPS_DEFAULT_PROFILES_FILE=<this file>
      export ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
  (rmw_fastrtps's LOCALHOST mode replaces a profile's transports with shared memory + UDP;
  SUBNET keeps them, and this profile keeps discovery on loopback). The test runs use it
  (test/conftest.py), and so may a single-machine set-up whose nodes get killed.

  Every participant talks UDPv4 on 127.0.0.1 only: no shared-memory transport (Fast DDS
  2.14's does not survive peers killed with SIGKILL, which the tests do on purpose), no
  multicast, no socket on another interface. Discovery goes by unicast to the first 64
  participant ports of the domain on 127.0.0.1; runs stay apart by ROS_DOMAIN_ID.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>elirl_test_udp_loopback</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>64</maxInitialPeersRange>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="elirl_test_udp_loopback" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>elirl_test_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
