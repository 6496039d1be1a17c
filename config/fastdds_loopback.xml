<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for egoallo_ros: loopback only.
  The default participant uses a UDPv4 transport white-listed to 127.0.0.1 plus shared memory,
  no built-in transports (which would bind every interface), and discovery (metatraffic unicast
  and initial peers) on 127.0.0.1. Nothing leaves the host. Use it with
  FASTRTPS_DEFAULT_PROFILES_FILE=<this file>, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a
  per-run ROS_DOMAIN_ID (tools/ros_env.sh sets all three).
  Shared-memory segments are 4 MiB, not Fast DDS' 512 KiB: a best-effort sample larger than the
  writer's segment (an RGB image over ~520 KB) was often lost between processes (6 of 10 1 MB
  images at 10 Hz arrived); with 4 MiB, images up to ~3 MB arrive at 30 Hz. Each participant
  maps its own segment (~4 MB of /dev/shm); it is the *publisher's* profile that counts.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>egoallo_udpv4_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>egoallo_shm</transport_id>
      <type>SHM</type>
      <segment_size>4194304</segment_size>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="egoallo_loopback_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>egoallo_udpv4_loopback</transport_id>
        <transport_id>egoallo_shm</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
