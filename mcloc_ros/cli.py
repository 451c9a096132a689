"""``mcloc``: offline command-line tools (no ROS graph needed).

Each subcommand lives in ``mcloc_ros/tools/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; only the chosen one is imported, so ``mcloc demo`` never pays for
rclpy and ``mcloc play`` never pays for torch.
"""
from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, one-line help)
TOOLS: dict[str, tuple[str, str]] = {
    "demo": ("mcloc_ros.tools.demo", "make a synthetic scene, refine perturbed poses, print errors and timings"),
    "make-scene": ("mcloc_ros.tools.make_scene", "write a synthetic street or room scene: meshes and a queries file"),
    "refine": ("mcloc_ros.tools.refine", "refine the poses of a queries file against a mesh"),
    "make-bag": ("mcloc_ros.tools.make_bag", "write a synthetic rosbag2 sequence through a scene"),
    "play": ("mcloc_ros.tools.play", "publish a bag over rclpy with its original timing"),
    "refine-bag": ("mcloc_ros.tools.refine_bag", "refine every frame of a bag offline (no ROS graph)"),
    "evaluate": ("mcloc_ros.tools.evaluate", "compare estimated poses with ground truth: errors, recall, calibration, plots"),
    "mesh-from-rgbd": ("mcloc_ros.tools.mesh_from_rgbd", "fuse posed RGB-D frames into a vertex-coloured mesh (TSDF)"),
    "make-queries": ("mcloc_ros.tools.make_queries", "queries, ground truth and a bag from held-out RGB-D frames"),
    "bench": ("mcloc_ros.tools.bench", "accuracy, convergence, basin, ablation and cost report with plots"),
    "make-index": ("mcloc_ros.tools.make_index", "views over a mesh's free space and their descriptors, for retrieval"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mcloc", description="MCLoc camera pose refinement tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in TOOLS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in TOOLS:
        parser = build_parser()
        if argv and argv[0] not in ("-h", "--help"):
            parser.error(f"unknown command {argv[0]!r}; choose one of: {', '.join(TOOLS)}")
        parser.print_help()
        return 0 if argv else 2
    module_name, help_text = TOOLS[argv[0]]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"mcloc {argv[0]}", description=help_text,
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    module.add_arguments(parser)
    return int(module.run(parser.parse_args(argv[1:])) or 0)


if __name__ == "__main__":
    sys.exit(main())
