"""Image transport over FastDDS on this machine (issue 40): how many images of a size arrive.

A publisher process sends N ``sensor_msgs/Image`` (rgb8) or ``CompressedImage`` messages at a
rate to a subscriber process with the node's image QoS (best effort, keep last 1) and its
executor (single-threaded; ``--executor multi``: rclpy's multi-threaded one); each
(size, profile, publisher QoS) case runs in fresh processes, so that the middleware profile
is read the way a node reads it (at its first participant). Profiles: ``none`` (FastDDS
defaults: shared memory with a 512 kB segment, UDPv4) and the package's
``config/fastdds.xml`` (exported as ``FASTDDS_DEFAULT_PROFILES_FILE``, as scripts/env.sh does).

Compressed (``--codec``): JPEG (PIL quality 92, as ``mcloc make-bag``) and PNG (PIL level 1)
size, encode cost at the publisher and decode cost at the node (its own
``conversions.compressed_to_rgb``), medians over ``--codec-frames`` frames of the TUM teddy
photos (640x480; 1280x720 by resizing them), and their arrival without a profile.

    python benchmarks/bench_transport.py [--n 60] [--hz 5 30] [--sizes 640x480 1280x720]
        [--profiles none config/fastdds.xml] [--pub-qos reliable best_effort] [--codec]
        [--executor single|multi]

Figures only (printed, and as JSON with --json); it asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TOPIC = "/bench/image"
INFO_TOPIC = "/bench/camera_info"   # one CameraInfo after each image, as a camera driver sends
PROFILE_VARS = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")


# ----------------------------------------------------------------------------- child roles
def _qos(kind: str, depth: int):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE if kind == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel,
                      durability=DurabilityPolicy.VOLATILE)


def _message(kind: str, w: int, h: int):
    """The message sent (content: a photo of the TUM teddy scene resized to w x h, or noise)."""
    rgb = _photo(w, h)
    if kind == "raw":
        from sensor_msgs.msg import Image

        msg = Image(height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w)
        msg.data = rgb.tobytes()
        return msg
    from sensor_msgs.msg import CompressedImage

    from mcloc_ros.bagio import encode_compressed

    return CompressedImage(format=kind, data=encode_compressed(rgb, kind))


def role_sub(args: argparse.Namespace) -> None:
    """Count what arrives until a line on stdin; print {"received": n} as JSON."""
    import rclpy
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from sensor_msgs.msg import CompressedImage, Image

    rclpy.init()
    node = rclpy.create_node("bench_transport_sub")
    from sensor_msgs.msg import CameraInfo

    got, infos = [], []
    cls = Image if args.kind == "raw" else CompressedImage
    # "multi": the executor the node had before issue 40 (6 threads, its inputs in one mutually
    # exclusive group); 2 threads or a group per subscription lost as many.
    group = MutuallyExclusiveCallbackGroup() if args.executor == "multi" else None
    node.create_subscription(cls, TOPIC, lambda m: got.append(time.monotonic()), _qos("best_effort", args.sub_depth),
                             callback_group=group)
    node.create_subscription(CameraInfo, INFO_TOPIC, lambda m: infos.append(time.monotonic()),
                             _qos("best_effort", args.sub_depth), callback_group=group)
    ex = MultiThreadedExecutor(num_threads=6) if args.executor == "multi" else SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    print("ready", flush=True)
    sys.stdin.readline()
    print(json.dumps({"received": len(got), "camera_info": len(infos)}), flush=True)
    ex.shutdown(timeout_sec=1.0)
    node.destroy_node()
    rclpy.try_shutdown()


def role_pub(args: argparse.Namespace) -> None:
    """Publish n messages at hz once a subscriber matched; print {"published": n, "matched_s": t}."""
    import rclpy

    w, h = (int(v) for v in args.size.split("x"))
    rclpy.init()
    node = rclpy.create_node("bench_transport_pub")
    msg = _message(args.kind, w, h)
    from sensor_msgs.msg import Image

    from sensor_msgs.msg import CameraInfo

    depth = 100 if args.pub_qos == "reliable" else 1
    pub = node.create_publisher(type(msg), TOPIC, _qos(args.pub_qos, depth))
    info_pub = node.create_publisher(CameraInfo, INFO_TOPIC, _qos(args.pub_qos, depth))
    info = CameraInfo(width=w, height=h, distortion_model="plumb_bob", d=[0.0] * 5,
                      k=[0.8 * w, 0.0, w / 2, 0.0, 0.8 * w, h / 2, 0.0, 0.0, 1.0])
    t0 = time.monotonic()
    while (pub.get_subscription_count() == 0 or info_pub.get_subscription_count() == 0) and time.monotonic() - t0 < 20.0:
        time.sleep(0.01)
    matched = time.monotonic() - t0
    time.sleep(0.5)  # the reader's side of the match
    period = 1.0 / args.hz
    start = time.monotonic()
    for i in range(args.n):
        target = start + i * period
        time.sleep(max(0.0, target - time.monotonic()))
        ns = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
        info.header.stamp = msg.header.stamp
        pub.publish(msg)
        info_pub.publish(info)
    time.sleep(1.0)  # best effort: no acknowledgements to wait for
    print(json.dumps({"published": args.n, "matched_s": round(matched, 2),
                      "bytes": len(msg.data) if isinstance(msg, Image) else len(bytes(msg.data))}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


# ----------------------------------------------------------------------------- images and codecs
def _photo(w: int, h: int, index: int = 0) -> np.ndarray:
    """(h, w, 3) uint8: the index-th TUM teddy photo resized, or seeded noise without the data."""
    import cv2

    data = ROOT.parent / "shared" / "data" / "tum_fr3_teddy" / "rgb"
    files = sorted([*data.glob("*.png"), *data.glob("*.jpg")]) if data.is_dir() else []
    if not files:
        return np.random.default_rng(index).integers(0, 256, (h, w, 3), dtype=np.uint8)
    bgr = cv2.imread(str(files[(index * 7) % len(files)]), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA)[:, :, ::-1])


def codec_figures(sizes: list[str], frames: int) -> list[dict]:
    """Size, encode and decode time (medians over frames) of JPEG and PNG, and raw's conversion."""
    from sensor_msgs.msg import CompressedImage, Image

    from mcloc_ros.bagio import encode_compressed
    from mcloc_ros.ros import conversions as cv

    rows = []
    for size in sizes:
        w, h = (int(v) for v in size.split("x"))
        imgs = [_photo(w, h, i) for i in range(frames)]
        raw_t = []
        for rgb in imgs:
            m = Image(height=h, width=w, encoding="rgb8", is_bigendian=0, step=3 * w)
            m.data = rgb.tobytes()
            t = time.perf_counter()
            cv.image_to_rgb(m, use_cv_bridge=False)
            raw_t.append(time.perf_counter() - t)
        rows.append({"size": size, "format": "raw", "kB": 3 * w * h / 1e3, "encode_ms": 0.0,
                     "decode_ms": 1e3 * statistics.median(raw_t)})
        for fmt in ("jpeg", "png"):
            enc_t, dec_t, nbytes = [], [], []
            for rgb in imgs:
                t = time.perf_counter()
                data = encode_compressed(rgb, fmt)
                enc_t.append(time.perf_counter() - t)
                nbytes.append(len(data))
                m = CompressedImage(format=fmt, data=data)
                t = time.perf_counter()
                cv.compressed_to_rgb(m)
                dec_t.append(time.perf_counter() - t)
            rows.append({"size": size, "format": fmt, "kB": statistics.median(nbytes) / 1e3,
                         "encode_ms": 1e3 * statistics.median(enc_t), "decode_ms": 1e3 * statistics.median(dec_t)})
    return rows


# ----------------------------------------------------------------------------- orchestration
def _env(profile: str, domain: str, discovery_range: str = "LOCALHOST") -> dict:
    env = dict(os.environ)
    for k in PROFILE_VARS:
        env.pop(k, None)
    env.update(ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE=discovery_range, RMW_IMPLEMENTATION="rmw_fastrtps_cpp")
    if profile != "none":
        var, _, path = profile.rpartition("=")
        env[var or "FASTDDS_DEFAULT_PROFILES_FILE"] = str(Path(path).resolve())
    return env


def run_case(size: str, hz: float, n: int, profile: str, pub_qos: str, kind: str, domain: str,
             discovery_range: str = "LOCALHOST", profile_at: str = "both", sub_depth: int = 1,
             executor: str = "single") -> dict:
    """One case in two fresh processes (the profile exported to both, or only to the "sub" or
    "pub" one); returns the counts."""
    env = _env(profile, domain, discovery_range)
    bare = _env("none", domain, discovery_range)
    env_sub, env_pub = (env if profile_at in ("both", "sub") else bare), (env if profile_at in ("both", "pub") else bare)
    me = [sys.executable, str(Path(__file__).resolve())]
    sub = subprocess.Popen(me + ["--role", "sub", "--kind", kind, "--sub-depth", str(sub_depth),
                                 "--executor", executor], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env_sub)
    try:
        assert sub.stdout.readline().strip() == "ready", sub.stderr.read()
        pub = subprocess.run(me + ["--role", "pub", "--kind", kind, "--size", size, "--hz", str(hz), "--n", str(n),
                                   "--pub-qos", pub_qos], env=env_pub, capture_output=True, text=True, timeout=600)
        if pub.returncode != 0:
            raise RuntimeError(f"publisher failed: {pub.stderr[-2000:]}")
        p = json.loads(pub.stdout.strip().splitlines()[-1])
        out, err = sub.communicate("stop\n", timeout=30)
        r = json.loads(out.strip().splitlines()[-1])
    finally:
        if sub.poll() is None:
            sub.kill()
    return {"size": size, "hz": hz, "kind": kind, "profile": profile, "profile_at": profile_at, "sub_depth": sub_depth,
            "executor": executor, "pub_qos": pub_qos, "n": n,
            "received": r["received"], "camera_info": r["camera_info"], "bytes": p["bytes"], "share": r["received"] / n}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", choices=("sub", "pub"), help=argparse.SUPPRESS)
    ap.add_argument("--kind", default="raw", help=argparse.SUPPRESS)
    ap.add_argument("--size", default="640x480", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=60, help="messages per case")
    ap.add_argument("--hz", type=float, nargs="+", default=[5.0, 30.0], help="publish rates")
    ap.add_argument("--sizes", nargs="+", default=["320x240", "640x480", "1280x720"])
    ap.add_argument("--profiles", nargs="+", default=["none", str(ROOT / "config" / "fastdds.xml")],
                    help="'none', a profile path (exported as FASTDDS_DEFAULT_PROFILES_FILE) or VAR=path")
    ap.add_argument("--pub-qos", nargs="+", default=["reliable", "best_effort"],
                    help="publisher reliability (mcloc play: reliable depth 100; camera drivers: best effort)")
    ap.add_argument("--kinds", nargs="+", default=["raw"], help="raw, jpeg, png")
    ap.add_argument("--codec", action="store_true", help="also JPEG / PNG size, encode and decode cost")
    ap.add_argument("--codec-frames", type=int, default=50)
    ap.add_argument("--domain", default=os.environ.get("ROS_DOMAIN_ID", "91"))
    ap.add_argument("--discovery-range", default="LOCALHOST", choices=("LOCALHOST", "SYSTEM_DEFAULT"),
                    help="SYSTEM_DEFAULT only with a profile that binds every locator to 127.0.0.1 (the UDP-only "
                         "experiment: with LOCALHOST, rmw_fastrtps adds its own shared-memory transport)")
    ap.add_argument("--profile-at", nargs="+", default=["both"], choices=("both", "sub", "pub"),
                    help="which process gets the profile")
    ap.add_argument("--sub-depth", type=int, default=1, help="subscriber history depth (the node's: 1)")
    ap.add_argument("--executor", default="single", choices=("single", "multi"),
                    help="subscriber's executor: single-threaded (the node's), or multi-threaded (6 threads)")
    ap.add_argument("--json", type=Path, help="write every row here")
    args = ap.parse_args(argv)
    if args.role == "sub":
        role_sub(args)
        return 0
    if args.role == "pub":
        args.hz = args.hz[0]
        role_pub(args)
        return 0
    rows: list[dict] = []
    print(f"{'size':>9} {'kind':>5} {'Hz':>4} {'publisher':>11} {'profile':>16} {'kB':>7} {'received':>12} "
          f"{'camera_info':>11}")
    for size in args.sizes:
        for hz in args.hz:
            for kind in args.kinds:
                for pq in args.pub_qos:
                    for prof in args.profiles:
                        for at in (args.profile_at if prof != "none" else ["both"]):
                            r = run_case(size, hz, args.n, prof, pq, kind, args.domain, args.discovery_range, at,
                                         args.sub_depth, args.executor)
                            rows.append(r)
                            name = Path(prof).name[:11] + ("" if at == "both" else f"@{at}")
                            print(f"{size:>9} {kind:>5} {hz:>4g} {pq:>11} {name:>16} {r['bytes'] / 1e3:>7.0f} "
                                  f"{r['received']:>4}/{r['n']:<3} {100 * r['share']:3.0f} % {r['camera_info']:>7}/{r['n']:<3}", flush=True)
    if args.codec:
        print(f"\ncodecs (medians over {args.codec_frames} TUM photos): size, encode at the publisher (PIL), "
              f"decode at the node (conversions)")
        print(f"{'size':>9} {'format':>6} {'kB':>7} {'encode ms':>10} {'decode ms':>10}")
        for r in codec_figures(args.sizes, args.codec_frames):
            rows.append(r)
            print(f"{r['size']:>9} {r['format']:>6} {r['kB']:>7.0f} {r['encode_ms']:>10.2f} {r['decode_ms']:>10.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
