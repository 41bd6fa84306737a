<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for full-resolution images (about 1.5 MB each).

  With the default transports, best-effort images of that size are mostly lost: the default
  shared-memory segment is too small and UDP fragments large samples. This profile gives
  shared memory a 16 MiB segment (several frames in flight) and keeps UDPv4 for anything that
  is not on this host. Use it in every process of the pipeline (camera driver, this node, viewers):

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix stereonet_ros)/share/stereonet_ros/config/fastdds_large_shm.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>stereonet_shm_16mib</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>stereonet_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="stereonet_large_shm" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>stereonet_shm_16mib</transport_id>
        <transport_id>stereonet_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
