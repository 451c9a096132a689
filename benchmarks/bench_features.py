"""Feature extraction cost: ms per image for each level, image size and batch size.

    python benchmarks/bench_features.py [--device cpu|cuda] [--backbone efficientnet-lite0]
                                   [--checkpoint PATH] [--half] [--repeats 5] [--ablation]
                                   [--threads N] [--batch-pixels 0 20000 ... 640000]

Times ``FeatureExtractor.extract`` on uint8 batches (one warm-up call per configuration, then
the median and the minimum of ``--repeats`` calls; the extractor's own pixel budget a pass).
``--batch-pixels`` times one step's 96 candidates at each preset stage's image size and levels
with each ``max_batch_pixels`` given (0: ``max_batch`` images a pass), for choosing it on a
machine. ``--ablation`` also times the raw EfficientNet-Lite0 forward with and without
BatchNorm folding, in NCHW and channels_last. Torch's own thread count is kept unless
``--threads`` is given (on an oversubscribed CPU one thread can beat two: OpenMP barriers wait
for descheduled workers). Wall-clock times on a shared machine are noisy: compare the minima, or
the process CPU time printed by ``--ablation``.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcloc_ros.features import (  # noqa: E402
    LEVELS,
    LITE_MEAN,
    LITE_STD,
    EfficientNetLite0,
    FeatureExtractor,
    efficientnet_lite0_checkpoint_path,
    load_checkpoint,
    load_state_dict_strict,
)

SIZES = ((160, 120), (320, 240))
BATCHES = (1, 16, 48)


def _time(fn: Callable[[], object], repeats: int, device: torch.device) -> tuple[list[float], list[float]]:
    """Wall and process-CPU seconds of ``repeats`` calls after one warm-up call."""
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    fn()
    sync()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return wall, cpu


def bench_extract(fx: FeatureExtractor, repeats: int) -> list[dict]:
    """One row per (size, batch, level): ms per image, median and minimum over repeats."""
    rng = np.random.default_rng(0)
    rows = []
    for w, h in SIZES:
        for batch in BATCHES:
            images = rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8)
            for level in LEVELS:
                wall, _ = _time(lambda: fx.extract(images, level), repeats, fx.device)
                rows.append({"size": f"{w}x{h}", "batch": batch, "level": level,
                             "median_ms": 1e3 * statistics.median(wall) / batch,
                             "min_ms": 1e3 * min(wall) / batch})
                print(f"{w}x{h:<4d} batch {batch:3d} {level:6s}  median {rows[-1]['median_ms']:7.2f} "
                      f"min {rows[-1]['min_ms']:7.2f} ms/img", flush=True)
    return rows


# (width, height, levels) of the presets' stages: coarse + mid and mid + fine at 120 px, fine at
# 180 and 240 px.
STAGE_SHAPES = ((160, 120, ("coarse", "mid")), (160, 120, ("mid", "fine")), (240, 180, ("fine",)),
                (320, 240, ("fine",)))


def bench_batch_pixels(args: argparse.Namespace, budgets: list[int], n: int = 96) -> list[dict]:
    """ms per image of ``n`` images at each stage shape for each ``max_batch_pixels``."""
    rng = np.random.default_rng(0)
    rows = []
    print(f"\n{n} images a call; ms per image (median of {args.repeats}) and images per pass")
    extractors = {budget: FeatureExtractor(args.backbone, device=args.device, checkpoint=args.checkpoint,
                                           half=args.half, max_batch_pixels=budget) for budget in budgets}
    for w, h, levels in STAGE_SHAPES:
        images = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
        line = f"{w}x{h:<4d} {'+'.join(levels):12s}"
        for budget, fx in extractors.items():
            wall, _ = _time(lambda: fx.extract_levels(images, levels), args.repeats, fx.device)
            per_pass = fx.batch_size(h, w)
            rows.append({"size": f"{w}x{h}", "levels": list(levels), "max_batch_pixels": budget,
                         "images_per_pass": per_pass, "median_ms": 1e3 * statistics.median(wall) / n})
            line += f"  {budget:>7d}: {rows[-1]['median_ms']:5.2f} ({per_pass})"
        print(line, flush=True)
    return rows


def bench_ablation(repeats: int, batch: int = 16) -> None:
    """Raw Lite0 forward at 320x240: BN folded or not x NCHW or channels_last (CPU)."""
    plain = EfficientNetLite0()
    path = efficientnet_lite0_checkpoint_path()
    load_state_dict_strict(plain, load_checkpoint(path), str(path))
    plain.eval()
    folded = copy.deepcopy(plain).fold_batchnorm_()
    images = np.random.default_rng(1).integers(0, 256, (batch, 240, 320, 3), dtype=np.uint8)
    x = (torch.from_numpy(images).permute(0, 3, 1, 2).float() - LITE_MEAN[0]) / LITE_STD[0]
    cpu = torch.device("cpu")
    print(f"\nablation: EfficientNet-Lite0 forward_level, 320x240, batch {batch}, ms per image")
    for name, net in (("BN kept  ", plain), ("BN folded", folded)):
        for fmt_name, fmt in (("NCHW         ", torch.contiguous_format), ("channels_last", torch.channels_last)):
            net = net.to(memory_format=fmt)
            xf = x.contiguous(memory_format=fmt)
            for level in ("coarse", "fine"):
                with torch.inference_mode():
                    wall, proc = _time(lambda: net.forward_level(xf, level), repeats, cpu)
                print(f"{name} {fmt_name} {level:6s}  wall median {1e3 * statistics.median(wall) / batch:7.2f} "
                      f"min {1e3 * min(wall) / batch:7.2f}  process-CPU median "
                      f"{1e3 * statistics.median(proc) / batch:7.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    parser.add_argument("--backbone", default="efficientnet-lite0")
    parser.add_argument("--checkpoint", default=None, help="weights path (needed for resnet18)")
    parser.add_argument("--half", action="store_true", default=None, help="fp16 (default: on CUDA only)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--ablation", action="store_true", help="also time BN folding x memory layout")
    parser.add_argument("--batch-pixels", type=int, nargs="*", default=None,
                        help="also time the preset stages' shapes at these max_batch_pixels (0: no limit)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    fx = FeatureExtractor(args.backbone, device=args.device, checkpoint=args.checkpoint, half=args.half)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, backbone {args.backbone}, "
          f"device {fx.device}, dtype {fx.dtype}, repeats {args.repeats}")
    print(f"max_batch {fx.max_batch}, max_batch_pixels {fx.max_batch_pixels}")
    bench_extract(fx, args.repeats)
    if args.batch_pixels is not None:
        bench_batch_pixels(args, args.batch_pixels or [0, 20_000, 40_000, 80_000, 160_000, 320_000, 640_000])
    if args.ablation:
        bench_ablation(args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
