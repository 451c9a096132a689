# Environment shared by the demo, the tests and CI: headless EGL rendering, DDS on loopback.
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-57}
export RMW_IMPLEMENTATION=${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}
export PYTHONUNBUFFERED=1
