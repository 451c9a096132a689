"""One-call GPU check for a lent CUDA machine (not run in CI).

    bash scripts/setup.sh && . scripts/env.sh && .venv/bin/python scripts/gpu_check.py [--quick]

1. Renderer: lists the EGL devices moderngl can open and checks that the batched renderer
   draws on the NVIDIA driver (not Mesa's llvmpipe), that its images land in pinned host
   memory (one non-blocking copy to the GPU per step) and that it agrees with pyrender.
2. Features: fp16 on CUDA agrees with fp32.
3. benchmarks/bench_render.py on the synthetic street and room (both backends, same views).
4. Refines a few synthetic street queries with --device cuda (batched renderer), printing
   errors and the time split per candidate.
Exits non-zero on the first failed check. ``--device cpu`` runs the same path on a CPU
machine (without the CUDA-only checks), to test this script where no GPU is lent.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def egl_devices(max_devices: int = 8) -> list[tuple[int, str]]:
    """(index, GL_RENDERER) of every EGL device moderngl can open a context on."""
    import moderngl

    out = []
    for i in range(max_devices):
        try:
            ctx = moderngl.create_standalone_context(backend="egl", device_index=i)
        except Exception:
            break
        out.append((i, ctx.info["GL_RENDERER"]))
        ctx.release()
    return out


def check_renderer(device: str, tmp: Path) -> int:
    from mcloc_ros.queries import load_queries
    from mcloc_ros.render import Renderer
    from mcloc_ros.scenes import make_scene

    sys.path.insert(0, str(ROOT / "test"))
    from render_fixtures import agreement, edges

    devices = egl_devices()
    print("EGL devices:", "; ".join(f"{i}: {name}" for i, name in devices) or "none")
    qpath = make_scene("street", tmp / "street", n_queries=4, seed=0, width=320, height=240)
    qs = load_queries(qpath)
    views = np.stack([np.linalg.inv(q.gt_world_from_cam) for q in qs])
    cam = qs[0].camera
    cuda = device.startswith("cuda")
    with Renderer(tmp / "street" / "mesh_colour.ply", pinned_memory=cuda) as r:
        info = r.info()
        print(f"batched renderer: {info['gl_renderer']} | {info['gl_vendor']} | {info['gl_version']}")
        if cuda and "llvmpipe" in info["gl_renderer"].lower():
            nvidia = [i for i, name in devices if "llvmpipe" not in name.lower()]
            print(f"FAIL: the batched renderer runs on llvmpipe; set GLCONTEXT_DEVICE_INDEX={nvidia[0]}"
                  if nvidia else "FAIL: no hardware EGL device")
            return 1
        out = r.render(views, cam)
        if cuda:
            rgb = torch.from_numpy(out.rgb)
            if not rgb.is_pinned():
                print("FAIL: the renderer's images are not in pinned memory")
                return 1
            t0 = time.perf_counter()
            on_gpu = rgb.to(device, non_blocking=True)
            torch.cuda.synchronize()
            print(f"pinned images, one non-blocking copy of {rgb.numel() / 1e6:.1f} MB: "
                  f"{1e3 * (time.perf_counter() - t0):.2f} ms; equal: {bool((on_gpu.cpu() == rgb).all())}")
    with Renderer(tmp / "street" / "mesh_colour.ply", backend="pyrender") as r:
        ref = r.render(views, cam, depth=True)
    colour, mask = agreement(ref, out, edges(ref.depth, ref.mask))
    print(f"batched vs pyrender: {colour:.3f} of the pixels within 8 grey levels, masks {mask:.4f} (edges aside)")
    if colour < 0.95 or mask < 0.99:
        print("FAIL: the backends disagree")
        return 1
    return 0


def check_features(device: str, queries) -> int:
    from mcloc_ros.features import FeatureExtractor
    from mcloc_ros.queries import load_image

    if not device.startswith("cuda"):
        print("fp16 features: skipped (needs CUDA)")
        return 0
    img = load_image(queries[0].image, queries[0].camera)
    fp16 = FeatureExtractor(device=device)
    fp32 = FeatureExtractor(device=device, half=False)
    for level in ("coarse", "mid", "fine"):
        a = fp16.extract(img[None], level).float()
        b = fp32.extract(img[None], level)
        cos = float((a * b).sum(1).mean())
        print(f"fp16 vs fp32 {level}: mean cosine {cos:.4f}")
        if cos < 0.99:
            print("FAIL: fp16 features disagree with fp32")
            return 1
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="cuda (default) or cpu (a dry run of this script)")
    p.add_argument("--quick", action="store_true", help="fewer views and queries")
    args = p.parse_args()
    if args.device.startswith("cuda"):
        if not torch.cuda.is_available():
            print("no CUDA device: nothing to check (use --device cpu for a dry run)")
            return 2
        print("device:", torch.cuda.get_device_name(0), "torch", torch.__version__)
    from mcloc_ros.geometry import pose_errors
    from mcloc_ros.queries import load_image, load_queries
    from mcloc_ros.refiner import Localizer
    from mcloc_ros.scenes import make_scene

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if check_renderer(args.device, tmp):
            return 1
        qpath = make_scene("street", tmp / "refine", n_queries=2 if args.quick else 5, seed=0)
        queries = load_queries(qpath)
        if check_features(args.device, queries):
            return 1
        bench = [sys.executable, str(ROOT / "benchmarks" / "bench_render.py"), "--work", str(tmp / "bench"),
                 "--scenes", "street", "room", "--poses", "1" if args.quick else "2", "--rounds", "2", "--skip-map"]
        print("$", " ".join(bench[1:]), flush=True)
        if subprocess.run(bench).returncode != 0:
            print("FAIL: bench_render.py")
            return 1
        loc = Localizer(tmp / "refine" / "mesh.glb", device=args.device)
        for i, q in enumerate(queries):
            t = time.perf_counter()
            res = loc.refine(load_image(q.image, q.camera), q.camera, q.world_from_cam, "standalone", seed=i)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            e0 = pose_errors(q.world_from_cam, q.gt_world_from_cam)
            e1 = pose_errors(res.world_from_cam, q.gt_world_from_cam)
            per = {k: 1e3 * v / res.n_candidates for k, v in res.timings.items()}
            print(f"query {i}: {e0[0]:.2f} m {e0[1]:.1f} deg -> {e1[0]:.3f} m {e1[1]:.2f} deg, "
                  f"{time.perf_counter() - t:.2f} s, {res.n_candidates} candidates, per candidate (ms) " +
                  ", ".join(f"{k} {v:.2f}" for k, v in per.items()), flush=True)
        loc.close()
    print("GPU check passed" if args.device.startswith("cuda") else "dry run on CPU passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
