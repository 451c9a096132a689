"""mcloc_ros: camera pose refinement against a mesh by render-and-compare (MCLoc).

The core (geometry, renderer, features, refiner, tracker, bagio, tools) never imports rclpy;
the ROS 2 side is the subpackage ``mcloc_ros.ros`` (``mcloc_ros.ros.node``: the managed node). Nothing heavy is imported here: import submodules directly.
"""
__version__ = "0.1.0"
__all__ = ["__version__"]
