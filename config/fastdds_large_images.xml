<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for raw camera images between processes on one machine (ROS 2 Jazzy, Fast DDS 2.14).

  Fast DDS's default shared-memory segment is 512 KB per participant: a 640x480 rgb8 image (921 KB)
  does not fit, and the writer waits for the reader to free fragments (about 12 ms per image on our
  machine instead of 3 ms). This profile gives every participant a 16 MB segment (a dozen such images
  in flight) and keeps UDPv4 for discovery and for other machines. Use it for the camera driver and
  the node (the segment belongs to the publishing side):

    export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix motpose)/share/motpose/config/fastdds_large_images.xml
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_images</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="motpose_large_images" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large_images</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
