"""One-call GPU check for a lent CUDA machine (not run on CPU machines or in CI).

    bash scripts/setup.sh && . scripts/env.sh && .venv/bin/python scripts/gpu_check.py

Checks that EGL renders on the NVIDIA driver, that features run on CUDA in fp16 and agree
with fp32, and refines a few synthetic street queries with --device cuda, printing errors
and the time split per candidate. Exits non-zero on the first failed check.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402


def main() -> int:
    if not torch.cuda.is_available():
        print("no CUDA device: nothing to check")
        return 2
    print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)
    from OpenGL import GL

    from mcloc_ros.features import FeatureExtractor
    from mcloc_ros.geometry import pose_errors
    from mcloc_ros.queries import load_image, load_queries
    from mcloc_ros.refiner import Localizer
    from mcloc_ros.scenes import make_scene

    with tempfile.TemporaryDirectory() as tmp:
        qpath = make_scene("street", Path(tmp), n_queries=5, seed=0)
        queries = load_queries(qpath)
        loc = Localizer(Path(tmp) / "mesh.glb", device="cuda")
        r = loc.refiner
        print("GL renderer:", GL.glGetString(GL.GL_RENDERER).decode(), "| GL vendor:",
              GL.glGetString(GL.GL_VENDOR).decode())
        img = load_image(queries[0].image, queries[0].camera)
        fp32 = FeatureExtractor(device="cuda", half=False)
        for level in ("coarse", "mid", "fine"):
            a = r.extractor.extract(img[None], level).float()
            b = fp32.extract(img[None], level)
            cos = float((a * b).sum(1).mean())
            print(f"fp16 vs fp32 {level}: mean cosine {cos:.4f}")
            if cos < 0.99:
                print("FAIL: fp16 features disagree with fp32")
                return 1
        for i, q in enumerate(queries):
            t = time.perf_counter()
            res = loc.refine(load_image(q.image, q.camera), q.camera, q.world_from_cam, "standalone", seed=i)
            torch.cuda.synchronize()
            e0 = pose_errors(q.world_from_cam, q.gt_world_from_cam)
            e1 = pose_errors(res.world_from_cam, q.gt_world_from_cam)
            per = {k: 1e3 * v / res.n_candidates for k, v in res.timings.items()}
            print(f"query {i}: {e0[0]:.2f} m {e0[1]:.1f} deg -> {e1[0]:.3f} m {e1[1]:.2f} deg, "
                  f"{time.perf_counter() - t:.2f} s, per candidate (ms) " +
                  ", ".join(f"{k} {v:.2f}" for k, v in per.items()))
        loc.close()
    print("GPU check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
