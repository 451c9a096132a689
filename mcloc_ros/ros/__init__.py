"""The ROS 2 side of mcloc_ros: the managed node ``mcloc_node`` and what adapts ROS to the core.

    node         MclocNode (rclpy lifecycle node), main() (console script ``mcloc_node``)
    worker       the worker thread: localizer, frame queue, map reloads
    pose_store   the start pose: initial_pose parameters or the saved pose (YAML)
    diagnostics  /diagnostics: input rates and the node's DiagnosticStatus
    memory       the process's RSS and glibc heap settings
    parameters   every parameter: declaration specs, validation, config/mcloc.yaml
    conversions  ROS messages <-> arrays (images, camera models, poses, transforms)
    frames       TF (tf2_ros when it imports): camera extrinsic lookup, map->odom broadcast

These modules import rclpy and the message packages at the top; the core (``mcloc_ros.*``
outside this package) never does. Import the submodules directly.
"""
