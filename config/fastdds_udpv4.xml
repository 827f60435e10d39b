<?xml version="1.0" encoding="UTF-8" ?>
<!--
  forcectl_ros: Fast DDS transport profile for a cell of two or more computers.

  Use it on every host of the cell:
      export FASTRTPS_DEFAULT_PROFILES_FILE=<share>/forcectl_ros/config/fastdds_udpv4.xml
  (Fast DDS 2.14, the version of ROS 2 Jazzy, reads FASTRTPS_DEFAULT_PROFILES_FILE; Fast DDS 3
  reads FASTDDS_DEFAULT_PROFILES_FILE.)  docs/two_hosts.md explains every choice.

  What it does: the participant of every ROS 2 process (one per context) uses UDPv4 only.
  The built-in transports (UDPv4 and shared memory) are replaced by the one UDPv4 transport
  below, so no sample takes the shared-memory path.  Between two real computers shared memory
  is never used anyway; it must be off where two "hosts" share one kernel (containers without
  a common /dev/shm namespace, network namespaces, the forcectl bench and tests), or Fast DDS
  would talk through /dev/shm instead of the network.

  Discovery is not set here: ROS_AUTOMATIC_DISCOVERY_RANGE and ROS_STATIC_PEERS keep working
  with this profile (rmw_fastrtps adds them on top of it).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>forcectl_udpv4</transport_id>
        <type>UDPv4</type>
        <!--
          Optional: keep DDS on the cell's network only.  List this host's address on the
          robot network (and 127.0.0.1 for processes on the same host), e.g.
          <interfaceWhiteList>
            <address>192.168.10.2</address>
            <address>127.0.0.1</address>
          </interfaceWhiteList>
        -->
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="forcectl_udpv4" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>forcectl_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
