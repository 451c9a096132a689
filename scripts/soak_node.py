#!/usr/bin/env python3
"""``mcloc_node`` for the soak, every frame's outcome recorded as a JSON line.

    python scripts/soak_node.py OUTCOMES.jsonl --ros-args --params-file ...

The node is the real one (:func:`mcloc_ros.ros.node.main`, same arguments, same behaviour);
only :meth:`mcloc_ros.tracker.Tracker.process_frame` is wrapped, at the class, so that each
:class:`~mcloc_ros.tracker.FrameOutcome` it returns is also written to OUTCOMES.jsonl (one
``refine_bag.outcome_to_json`` entry a line, flushed: stamp, status, reason, state, preset,
score, and the refined camera pose ``world_from_cam`` also for a frame the node did not publish).
The soak needs that pose: the true error of every failed frame is the error of what the node
refined and then refused, which no topic carries.
"""
from __future__ import annotations

import json
import sys
import threading
from pathlib import Path


def install_recorder(path: Path) -> None:
    """Wrap Tracker.process_frame so that every outcome is appended to ``path`` (JSON lines)."""
    from mcloc_ros.tools.refine_bag import outcome_to_json
    from mcloc_ros.tracker import Tracker

    inner = Tracker.process_frame
    lock = threading.Lock()
    out = open(path, "a", buffering=1)

    def process_frame(self, *args, **kwargs):
        o = inner(self, *args, **kwargs)
        try:
            line = json.dumps(outcome_to_json(o))
        except Exception as err:  # noqa: BLE001 - recording never changes what the node does
            line = json.dumps({"stamp_ns": int(getattr(o, "stamp_ns", 0)), "record_error": repr(err)})
        with lock:
            out.write(line + "\n")
        return o

    Tracker.process_frame = process_frame


def main(argv: list[str]) -> int:
    if len(argv) < 2 or argv[1].startswith("-"):
        print("usage: soak_node.py OUTCOMES.jsonl --ros-args ...", file=sys.stderr)
        return 2
    install_recorder(Path(argv[1]))
    from mcloc_ros.ros.node import main as node_main

    return node_main([argv[0], *argv[2:]])


if __name__ == "__main__":
    sys.exit(main(sys.argv))
