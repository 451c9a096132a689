#!/usr/bin/env python3
"""Soak of ``mcloc_node``: flood it with images and odometry for minutes while it refines.

    python scripts/soak.py [--minutes 10] [--image-hz 30] [--odom-hz 100] [--out runs/soak]

The real node runs in a subprocess on a synthetic street (real mesh, renderer, network, DDS on
loopback, its own ROS_DOMAIN_ID); this process renders a camera walking up and down the
street and publishes ``image`` + ``camera_info`` at ``--image-hz`` and base odometry at
``--odom-hz``, a prior at the start (until the first pose), and calls services while it runs: ``get_parameters``
and the lifecycle ``get_state`` every 5 s, ``~/relocalize`` every 3 minutes. Every minute it
prints the node's RSS (from /proc, at the minute mark, and its min / median / max over the minute,
sampled every second), images sent / received / processed / published /
dropped, the pose latency (image published -> its pose received, wall clock), the service
answer times and how stale the frames the worker took were (see ``staleness`` below).
Every minute also the node's own RSS right after its last refinement (``/diagnostics``: the heap
trimmed, its live memory; the figure that a leak raises whatever the worker is doing).
At the end: RSS growth after the first minute (at the marks, of the per-minute medians, lows
and post-refinement values, and the trends of the last three), whether the node stayed up, a JSON summary
and a PNG plot in ``--out``.

Staleness: when the worker finishes frame k-1 it takes the newest image after
``input_settle_s``; so the image of frame k cannot have been published much before the pose of
k-1 arrived. ``staleness_k = (pose k-1 received + settle) - (image k published)``: at most
about one image period plus transport when the newest frame is always taken, seconds if the
node worked through a backlog.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from mcloc_ros.ros.memory import rss_mb  # the node's own reader: one definition of RSS

ROOT = Path(__file__).resolve().parents[1]
DOMAIN_ID = 71


def _path(start: np.ndarray, n_frames: int, length_m: float) -> np.ndarray:
    """(2 n, 4, 4) camera poses walking ``length_m`` along the street and back."""
    from mcloc_ros.geometry import make_pose

    fwd = start[:3, 2].copy()
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    s = np.concatenate([np.linspace(0.0, length_m, n_frames), np.linspace(length_m, 0.0, n_frames)])
    # Turn around at the ends: the camera faces the walking direction.
    back = make_pose(np.diag([-1.0, 1.0, -1.0]) @ np.eye(3), [0, 0, 0])  # 180 deg about optical y (up)
    out = []
    for i, d in enumerate(s):
        R = start[:3, :3] if i < n_frames else start[:3, :3] @ back[:3, :3]
        out.append(make_pose(R, start[:3, 3] + d * fwd))
    return np.stack(out)


def main(minutes: float = 10.0, image_hz: float = 30.0, odom_hz: float = 100.0, width: int = 320, height: int = 240,
         out: Path = ROOT / "runs" / "soak", speed_mps: float = 0.5, overrides: dict | None = None) -> dict:
    import rclpy
    import yaml
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tqdm import tqdm

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from lifecycle_msgs.srv import GetState
    from nav_msgs.msg import Odometry
    from rcl_interfaces.srv import GetParameters
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger

    from mcloc_ros import scenes
    from mcloc_ros.geometry import Camera, invert_pose, make_pose, pose_errors, pose_to_pq
    from mcloc_ros.render import Renderer
    from mcloc_ros.ros import conversions as cv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="mcloc_soak_"))
    # --- scene, camera path, images
    scene = scenes.build_scene("street", seed=0)
    mesh = work / "street.glb"
    scene.export(mesh)
    start = scenes.sample_camera_poses("street", 1, np.random.default_rng(1))[0]
    fwd = start[:3, 2].copy()
    fwd[2] = 0.0
    fwd /= np.linalg.norm(fwd)
    base0 = make_pose(np.stack([fwd, np.cross([0.0, 0.0, 1.0], fwd), [0.0, 0.0, 1.0]], axis=1), [start[0, 3], start[1, 3], 0.0])
    E = invert_pose(base0) @ start                       # base_from_cam
    length = 6.0
    n_leg = int(round(length / speed_mps * image_hz))
    cams = _path(start, n_leg, length)
    cam = Camera(width * 0.9, width * 0.9, (width - 1) / 2, (height - 1) / 2, width, height)
    print(f"rendering {len(cams)} images of {width}x{height} ...", flush=True)
    with Renderer(scene) as r:
        rgb = np.concatenate([r.render(invert_pose(cams[i:i + 60]), cam).rgb for i in range(0, len(cams), 60)])
    bases = cams @ invert_pose(E)
    period = len(cams)

    def base_at(t_s: float) -> np.ndarray:
        """Base pose at time t (s since start): interpolated along the looping path."""
        from mcloc_ros.geometry import interpolate_pose

        x = t_s * image_hz
        i = int(math.floor(x))
        return interpolate_pose(bases[i % period], bases[(i + 1) % period], x - i)

    # --- the node
    p, q = pose_to_pq(E)
    params = {"mesh_path": str(mesh), "autostart": True, "base_from_cam": [float(v) for v in (*p, *q)],
              "update_min_d": 0.0, "update_min_a": 0.0, "saved_pose_path": str(work / "pose.yaml"),
              **(overrides or {})}
    (work / "params.yaml").write_text(yaml.safe_dump({"/**/mcloc_node": {"ros__parameters": params}}))
    env = {**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "PYOPENGL_PLATFORM": "egl", "PYTHONUNBUFFERED": "1"}
    log = open(out / "node.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "mcloc_ros.ros.node", "--ros-args", "--params-file",
                             str(ROOT / "config" / "mcloc.yaml"), "--params-file", str(work / "params.yaml")],
                            env=env, stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT))
    # --- this side: publishers, recorders, service clients
    ctx = Context()
    rclpy.init(context=ctx, domain_id=DOMAIN_ID)
    node = rclpy.create_node("mcloc_soak", context=ctx)
    lock = threading.Lock()
    sent: dict[int, float] = {}                     # image stamp -> publish wall time
    poses: list[tuple[float, int, np.ndarray]] = []  # receive wall time, stamp, pose
    diags: list[dict] = []
    n_tf = [0]
    status_in: list[tuple[float, dict]] = []

    def on_pose(m):
        with lock:
            poses.append((time.monotonic(), cv.stamp_to_ns(m.header.stamp), cv.pose_msg_to_matrix(m.pose.pose)))

    def on_diag(arr):
        for st in arr.status:
            if st.name.startswith("/mcloc_node:"):
                with lock:
                    diags.append({kv.key: kv.value for kv in st.values})

    def on_status(st):
        with lock:
            status_in.append((time.monotonic(), {kv.key: kv.value for kv in st.values}))

    def on_tf(_):
        n_tf[0] += 1

    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(PoseWithCovarianceStamped, "/mcloc_node/pose", on_pose, latched)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    node.create_subscription(DiagnosticStatus, "/mcloc_node/relocalize_status", on_status, latched)
    node.create_subscription(TransformStamped, "/mcloc_node/map_to_odom", on_tf, 10)
    pub_img = node.create_publisher(Image, "/image", 5)
    pub_info = node.create_publisher(CameraInfo, "/camera_info", 5)
    pub_odom = node.create_publisher(Odometry, "/odom", 50)
    pub_prior = node.create_publisher(PoseWithCovarianceStamped, "/prior_pose", 10)
    ex = MultiThreadedExecutor(num_threads=3, context=ctx)
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()

    def call(srv, name, req, timeout=30.0):
        cli = node.create_client(srv, name)
        if not cli.wait_for_service(timeout_sec=timeout):
            return None, math.inf
        t = time.monotonic()
        fut = cli.call_async(req)
        while not fut.done() and time.monotonic() - t < timeout:
            time.sleep(0.001)
        dt = time.monotonic() - t
        node.destroy_client(cli)
        return (fut.result() if fut.done() else None), dt

    print("waiting for the node to be active ...", flush=True)
    t_wait = time.monotonic()
    while time.monotonic() - t_wait < 300:
        r, _ = call(GetState, "/mcloc_node/get_state", GetState.Request(), 5.0)
        if r is not None and r.current_state.label == "active":
            break
        if proc.poll() is not None:
            raise SystemExit(f"node exited with {proc.returncode}; see {out / 'node.log'}")
        time.sleep(0.5)
    t0_ns = 1_000_000_000_000
    stop = threading.Event()
    t_start = time.monotonic()

    def stamp_at(t_wall: float) -> int:
        return t0_ns + int(round((t_wall - t_start) * 1e9))

    def odom_loop():
        err = make_pose(np.eye(3), [0.0, 0.0, 0.0])
        k = 0
        while not stop.is_set():
            t = t_start + k / odom_hz
            dt = t - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            s = stamp_at(t)
            drift = make_pose(np.eye(3), [0.002 * (t - t_start), 0.0, 0.0])  # 2 mm/s of drift in odom
            m = Odometry()
            m.header.stamp = cv.ns_to_stamp(s)
            m.header.frame_id, m.child_frame_id = "odom", "base_link"
            m.pose.pose = cv.matrix_to_pose_msg(drift @ base_at(t - t_start) @ err)
            pub_odom.publish(m)
            k += 1

    def image_loop():
        info = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
        info.k = cam.K.reshape(-1).astype(float)
        info.d = [0.0] * 5
        info.header.frame_id = "camera_optical_frame"
        k = 0
        while not stop.is_set():
            t = t_start + k / image_hz
            dt = t - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            s = stamp_at(t)
            info.header.stamp = cv.ns_to_stamp(s)
            pub_info.publish(info)
            msg = cv.rgb_to_image(rgb[k % period], s, "camera_optical_frame")
            with lock:
                sent[s] = time.monotonic()
            pub_img.publish(msg)
            # a prior to start from (0.2 m / 3 deg off), as a retrieval node would give; re-sent every
            # 2 s until the first pose arrives (a run once lost its only prior to late discovery)
            with lock:
                no_pose = not poses
            if k % int(2 * image_hz) == 2 and no_pose:
                T = bases[k % period].copy()
                T[:3, 3] += [0.15, -0.1, 0.0]
                Tc, Cc = T, np.diag([0.3 ** 2, 0.3 ** 2, 0.05 ** 2] + [math.radians(5.0) ** 2] * 3)
                pub_prior.publish(cv.pose_with_cov_to_msg(Tc, Cc, s, "map"))
            k += 1

    threads = [threading.Thread(target=odom_loop, daemon=True), threading.Thread(target=image_loop, daemon=True)]
    for th in threads:
        th.start()
    service_times: list[tuple[float, str, float]] = []
    minutes_rows: list[dict] = []
    total_s = minutes * 60.0
    next_srv, next_reloc, next_min, next_rss = 5.0, 180.0, 60.0, 1.0
    rss_window: list[float] = []
    last_counts = {"sent": 0, "poses": 0}
    bar = tqdm(total=int(total_s), unit="s", desc="soak", disable=not sys.stderr.isatty())
    t_bar = 0
    crashed = False
    while True:
        el = time.monotonic() - t_start
        if proc.poll() is not None:
            crashed = True
            break
        if el >= next_srv:
            next_srv += 5.0
            _, dt = call(GetParameters, "/mcloc_node/get_parameters", GetParameters.Request(names=["global_frame_id"]))
            service_times.append((el, "get_parameters", dt))
            _, dt = call(GetState, "/mcloc_node/get_state", GetState.Request())
            service_times.append((el, "get_state", dt))
        if el >= next_rss:
            next_rss += 1.0
            rss_window.append(rss_mb(proc.pid))
        if el >= next_reloc:
            next_reloc += 180.0
            _, dt = call(Trigger, "/mcloc_node/relocalize", Trigger.Request())
            service_times.append((el, "relocalize", dt))
        if el >= next_min:
            next_min += 60.0
            row = _minute_row(el, proc.pid, lock, sent, poses, diags, service_times, last_counts, image_hz,
                              float(params.get("input_settle_s", 0.05)), base_at, t_start, t0_ns, pose_errors, n_tf[0])
            row["rss_min_mb"] = round(min(rss_window), 1) if rss_window else math.nan
            row["rss_max_mb"] = round(max(rss_window), 1) if rss_window else math.nan
            row["rss_median_mb"] = round(float(np.median(rss_window)), 1) if rss_window else math.nan
            rss_window = []
            minutes_rows.append(row)
            tqdm.write(_fmt(row), file=sys.stdout)
            sys.stdout.flush()
        if el >= total_s:
            break
        if int(el) > t_bar:
            bar.update(int(el) - t_bar)
            t_bar = int(el)
        time.sleep(0.05)
    bar.close()
    stop.set()
    for th in threads:
        th.join(timeout=5.0)
    rc = None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait(10)
    else:
        rc = proc.returncode
    ex.shutdown(timeout_sec=2.0)
    node.destroy_node()
    ctx.try_shutdown()
    log.close()
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    text = (out / "node.log").read_text()
    summary = _summary(minutes_rows, service_times, status_in, crashed, rc, "Traceback" in text, diags)
    (out / "soak.json").write_text(json.dumps({"minutes": minutes_rows, "summary": summary,
                                               "service_times": service_times}, indent=1))
    _plot(minutes_rows, service_times, out / "soak.png")
    print(json.dumps(summary, indent=1))
    print(f"wrote {out / 'soak.json'}, {out / 'soak.png'}, {out / 'node.log'}")
    return summary


def _minute_row(el, pid, lock, sent, poses, diags, service_times, last, image_hz, settle, base_at, t_start, t0_ns,
                pose_errors, n_tf) -> dict:
    with lock:
        d = dict(diags[-1]) if diags else {}
        got = list(poses)
        sent_n = len(sent)
        pub = dict(sent)
    new = got[last["poses"]:]
    lat = [r - pub[s] for r, s, _ in new if s in pub]
    # staleness of each taken frame (see the module docstring), over consecutive poses. A frame
    # refined in between but not published leaves no pose to mark its end, and the pair then
    # reads as more negative than one image period: such pairs are not consecutive frames and
    # are left out.
    stale = []
    for (r0, s0, _), (r1, s1, _) in zip(got[max(0, last["poses"] - 1):-1], got[max(0, last["poses"] - 1) + 1:]):
        if s1 in pub:
            v = (r0 + settle) - pub[s1]
            if v >= -(1.0 / image_hz + 0.1):
                stale.append(v)
    errs = []
    for _, s, T in new:
        gt = base_at((s - t0_ns) * 1e-9)
        errs.append(pose_errors(T, gt))
    srv = [dt for t, _, dt in service_times if t > el - 60.0]
    row = {
        "minute": round(el / 60.0, 2), "rss_mb": round(rss_mb(pid), 1),
        "images_sent": sent_n - last["sent"], "poses": len(new),
        "received": int(d.get("frames received", 0)), "processed": int(d.get("frames processed", 0)),
        "published": int(d.get("frames published", 0)), "dropped": int(d.get("frames dropped", 0)),
        "failed": int(d.get("frames failed", 0)), "skipped": int(d.get("frames skipped", 0)),
        "worker_errors": int(d.get("worker errors", 0)), "state": d.get("state", "?"),
        # the node's RSS right after its last refinement, heap trimmed: its live memory, which a
        # leak raises whatever the worker was doing at the mark
        "rss_after_refinement_mb": float(d.get("RSS after the last refinement (MB)", "nan")),
        "latency_median_s": float(np.median(lat)) if lat else math.nan,
        "latency_max_s": float(np.max(lat)) if lat else math.nan,
        "staleness_max_s": float(np.max(stale)) if stale else math.nan,
        "service_median_s": float(np.median(srv)) if srv else math.nan,
        "service_max_s": float(np.max(srv)) if srv else math.nan,
        "error_median_m": float(np.median([e[0] for e in errs])) if errs else math.nan,
        "error_median_deg": float(np.median([e[1] for e in errs])) if errs else math.nan,
        "map_to_odom_msgs": n_tf,
    }
    last["sent"], last["poses"] = sent_n, len(got)
    return row


def _fmt(r: dict) -> str:
    return (f"min {r['minute']:5.2f}  RSS {r['rss_mb']:7.1f} MB (min {r['rss_min_mb']:.0f} median {r['rss_median_mb']:.0f} max {r['rss_max_mb']:.0f}; after the last refinement {r['rss_after_refinement_mb']:.1f})  sent {r['images_sent']:5d}  poses {r['poses']:4d}  "
            f"node: received {r['received']} processed {r['processed']} published {r['published']} dropped "
            f"{r['dropped']} failed {r['failed']} skipped {r['skipped']} errors {r['worker_errors']} ({r['state']})  "
            f"latency {r['latency_median_s']:.2f} / {r['latency_max_s']:.2f} s  staleness max {r['staleness_max_s']:.3f} s  "
            f"services {1e3 * r['service_median_s']:.1f} / {1e3 * r['service_max_s']:.1f} ms  "
            f"error {r['error_median_m']:.3f} m {r['error_median_deg']:.2f} deg")


def _trend_pct(y: list[float]) -> float:
    """Least-squares slope of the values after the first (NaN left out) against the minute,
    times the minutes they span, in % of the first value."""
    pts = [(i, float(v)) for i, v in enumerate(y) if math.isfinite(v)]
    if len(pts) < 3:
        return math.nan
    x, v = np.array([i for i, _ in pts[1:]], dtype=float), np.array([w for _, w in pts[1:]])
    slope = float(np.polyfit(x, v, 1)[0])
    return 100.0 * slope * (x[-1] - x[0]) / pts[0][1]


def _growth_pct(y: list[float]) -> float:
    """Last value against the first (NaN left out), in %."""
    v = [float(w) for w in y if math.isfinite(w)]
    return 100.0 * (v[-1] - v[0]) / v[0] if len(v) > 1 else math.nan


def _summary(rows, service_times, status_in, crashed, rc, traceback, diags) -> dict:
    rss = [r["rss_mb"] for r in rows]
    peak = [r["rss_max_mb"] for r in rows]
    low = [r["rss_min_mb"] for r in rows]
    med = [r["rss_median_mb"] for r in rows]
    after = [r["rss_after_refinement_mb"] for r in rows]
    reloc_outcomes = sum(1 for _, kv in status_in if kv.get("status") not in ("queued", None))
    return {
        "minutes": len(rows),
        "rss_mb_per_minute": rss,
        "rss_growth_after_minute_1_pct": (100.0 * (rss[-1] - rss[0]) / rss[0]) if len(rss) > 1 else math.nan,
        "rss_max_over_minute_1_pct": (100.0 * (max(rss) - rss[0]) / rss[0]) if len(rss) > 1 else math.nan,
        "rss_peak_mb_per_minute": peak, "rss_low_mb_per_minute": low,
        "rss_peak_growth_after_minute_1_pct": (100.0 * (max(peak[1:]) - peak[0]) / peak[0]) if len(peak) > 1 else math.nan,
        "rss_low_growth_after_minute_1_pct": (100.0 * (low[-1] - low[0]) / low[0]) if len(low) > 1 else math.nan,
        # the median of the minute's 60 one-second samples: not tied to where the worker is in
        # its refinement at the mark, as the value at the mark is
        "rss_median_mb_per_minute": med,
        "rss_median_growth_after_minute_1_pct": _growth_pct(med),
        "rss_median_max_over_minute_1_pct": (100.0 * (max(med) - med[0]) / med[0]) if len(med) > 1 else math.nan,
        # a leak is a trend: the least-squares slope over the minutes after the first, times the
        # minutes it spans, relative to the first value (_trend_pct)
        "rss_median_trend_after_minute_1_pct": _trend_pct(med),
        "rss_low_trend_after_minute_1_pct": _trend_pct(low),
        "rss_after_refinement_mb_per_minute": after,
        "rss_after_refinement_growth_after_minute_1_pct": _growth_pct(after),
        "rss_after_refinement_trend_after_minute_1_pct": _trend_pct(after),
        "node_crashed": crashed, "node_exit_code": rc, "traceback_in_log": traceback,
        "service_answer_max_s": max((dt for _, _, dt in service_times), default=math.nan),
        "service_answer_median_s": float(np.median([dt for _, _, dt in service_times])) if service_times else math.nan,
        "relocalize_calls": sum(1 for _, n, _ in service_times if n == "relocalize"),
        "relocalize_outcomes": reloc_outcomes,
        "images_sent": sum(r["images_sent"] for r in rows),
        "poses": sum(r["poses"] for r in rows),
        "node_last": diags[-1] if diags else {},
        "latency_median_s": float(np.nanmedian([r["latency_median_s"] for r in rows])) if rows else math.nan,
        "latency_max_s": float(np.nanmax([r["latency_max_s"] for r in rows])) if rows else math.nan,
        "staleness_max_s": float(np.nanmax([r["staleness_max_s"] for r in rows])) if rows else math.nan,
    }


def _plot(rows, service_times, path: Path) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = [r["minute"] for r in rows]
    fig, ax = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    ax[0].plot(m, [r["rss_mb"] for r in rows], "o-", label="at the minute")
    ax[0].plot(m, [r["rss_median_mb"] for r in rows], "s-", label="median over the minute")
    ax[0].plot(m, [r["rss_after_refinement_mb"] for r in rows], "^-", label="after the last refinement (node)")
    ax[0].fill_between(m, [r["rss_min_mb"] for r in rows], [r["rss_max_mb"] for r in rows], alpha=0.3,
                       label="min-max over the minute")
    ax[0].legend(fontsize=8)
    ax[0].set_ylabel("node RSS (MB)")
    ax[1].plot(m, [r["latency_median_s"] for r in rows], "o-", label="median")
    ax[1].plot(m, [r["latency_max_s"] for r in rows], "s--", label="max")
    ax[1].set_ylabel("pose latency (s)")
    ax[1].legend(fontsize=8)
    for name in ("get_parameters", "get_state", "relocalize"):
        pts = [(t / 60.0, 1e3 * dt) for t, n, dt in service_times if n == name]
        if pts:
            ax[2].plot(*zip(*pts), ".", label=name)
    ax[2].set_ylabel("service answer (ms)")
    ax[2].set_xlabel("minute")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--image-hz", type=float, default=30.0)
    ap.add_argument("--odom-hz", type=float, default=100.0)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--speed", type=float, default=0.5, help="walking speed (m/s)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "soak")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                    help="a node parameter, e.g. tracking.beams=1 (YAML value)")
    a = ap.parse_args()
    import yaml as _yaml

    ov = {}
    for kv in a.overrides:
        k, _, v = kv.partition("=")
        ov[k] = _yaml.safe_load(v)
    s = main(a.minutes, a.image_hz, a.odom_hz, a.width, a.height, a.out, a.speed, ov)
    sys.exit(0 if not s["node_crashed"] and s["node_exit_code"] == 0 else 1)
