<?xml version="1.0" encoding="UTF-8" ?>
<!--
  FastDDS profile for mcloc_ros (and any node on the same machine that sends or receives camera
  images): a shared-memory transport with a 16 MB segment beside UDPv4 with 4 MB socket buffers.

  Why: FastDDS's default shared-memory segment is 512 kB, and between two processes on one machine
  the data go through shared memory only; a 640x480 rgb8 image (922 kB) does not fit, and almost
  every such best-effort sample is lost (measured here: 0-3 % of 640x480 and 1280x720 images
  arrived, 100 % with this profile). Between machines the images go over UDP, where the default
  208 kB socket receive buffer loses fragmented samples (20-70 % arrived here over UDP on
  loopback, 100 % with 4 MB buffers).

  Use: export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds.xml in every shell that starts a node
  of this graph (publisher and subscriber alike); scripts/env.sh and launch/mcloc.launch.py set it
  when it is not already set. The participant profile must stay is_default_profile="true": rmw_fastrtps
  takes only the default participant profile. Costs: each participant maps a 16 MB segment in
  /dev/shm (pages are allocated as samples are written: the image publisher's grows up to 16 MB,
  a participant that sends only small messages uses a few hundred kB); socket buffers of up to 4 MB
  per socket, capped by net.core.rmem_max / wmem_max (4194304 on this machine).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>mcloc_shm</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>mcloc_udp</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="mcloc_large_images" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>mcloc_shm</transport_id>
          <transport_id>mcloc_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
