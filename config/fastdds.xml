<?xml version="1.0" encoding="UTF-8" ?>
<!--
  FastDDS profile for mcloc_ros and every node of its graph that sends or receives camera images
  (the camera driver first: the sender's shared-memory segment is the one that must hold the image):
  a shared-memory transport with an 8 MB segment beside UDPv4 with 4 MB socket buffers.

  Why (measured on this machine, issue 40; benchmarks/bench_transport.py): between processes on one
  machine FastDDS sends through shared memory only, and its default segment is 512 kB. A 640x480 rgb8
  image (922 kB) is sent in fragments that must all find room in the sender's segment before the
  receiver frees them; best effort, a sample missing one fragment is lost whole: 0-72 % of the 640x480
  and 1280x720 images arrived without this profile (the share varies with how fast the receiver frees
  buffers), 100 % with it (30 Hz, 150 frames of 1280x720). Between machines images go over UDP, where the
  default 208 kB receive buffer drops fragments (20-70 % arrived over UDP here, 100 % with 4 MB).

  Use: export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds.xml in every shell that starts a node of the
  graph (FASTRTPS_DEFAULT_PROFILES_FILE, the old name, works too with a deprecation warning);
  scripts/env.sh exports it and launch/mcloc.launch.py sets it for the node when neither is set. Keep
  is_default_profile="true": rmw_fastrtps takes its participant settings from the default participant
  profile only (a profile without it changed nothing: 0-3 % arrived). RMW_FASTRTPS_USE_QOS_FROM_XML is
  not needed (it is about topic QoS, not transports). With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST,
  rmw_fastrtps adds its own default shared-memory (512 kB) and UDPv4 transports beside these.

  Costs: each participant (each ROS process or context) allocates its segment in /dev/shm when it
  starts, in RAM, for its lifetime: 8 MB here (plus rmw's 512 kB one); a Docker container's default
  /dev/shm is 64 MB (raise it with shm-size). 8 MB holds three 1280x720 rgb8 images, or one 1920x1080
  (6.2 MB): raise segment_size for larger images. Socket buffers up to 4 MB per socket, only as filled,
  capped by net.core.rmem_max / wmem_max (4194304 here; 212992 on a default Linux: raise them with
  sysctl for images between machines).
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>mcloc_shm</transport_id>
        <type>SHM</type>
        <segment_size>8388608</segment_size>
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
