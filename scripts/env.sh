# Environment shared by the demo, the tests and CI: headless EGL rendering, DDS on loopback.
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-57}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
export PYTHONUNBUFFERED=1
# FastDDS profile for images of real size (config/fastdds.xml: an 8 MB shared-memory segment,
# 4 MB socket buffers; the default 512 kB segment loses almost every 640x480 rgb8 image), unless
# the user has chosen one. Every process of the graph needs it, the camera's publisher first.
if [ -z "${FASTDDS_DEFAULT_PROFILES_FILE:-}" ] && [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ]; then
  _mcloc_xml="$(cd "$(dirname "${BASH_SOURCE:-$0}")/.." 2>/dev/null && pwd)/config/fastdds.xml"
  [ -f "$_mcloc_xml" ] || _mcloc_xml="$PWD/config/fastdds.xml"   # sourced by a shell that does not say from where
  if [ -f "$_mcloc_xml" ]; then export FASTDDS_DEFAULT_PROFILES_FILE="$_mcloc_xml"; fi
  unset _mcloc_xml
fi
