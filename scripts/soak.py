#!/usr/bin/env python3
"""Soak of ``mcloc_node``: feed it images and odometry for minutes while it refines.

    python scripts/soak.py [--mode street|bag] [--minutes 10] [--out runs/soak] [--domain-id 71]
        [--bag BAG --mesh MESH] [--rate R] [--once]

The real node runs in a subprocess (real mesh, renderer, network, DDS on loopback, its own
ROS_DOMAIN_ID; ``scripts/soak_node.py``: the node with every frame's outcome recorded), fed by
one of two modes (inputs: ``scripts/soak_scene.py``):

- ``street``: the node localizes against the street TSDF-fused from simulated RGB-D
  (``mcloc make-scene --kind street-fused``), while this process publishes renders of the
  original textured street with the fused scenes' camera-like domain shift (``image`` +
  ``camera_info`` at ``--image-hz``, 320x240) and base odometry at ``--odom-hz`` (2 mm/s of
  drift) of a camera walking 6 m of the mapped road and back, looping; a prior 0.18 m off at
  the start (re-sent every 2 s until the first pose).
- ``bag``: ``mcloc play --loop --loop-stamps continue`` of a real bag (default: the SUN3D study
  room's held-out frames with odometry, made with ``mcloc make-queries --bag`` from the mesh
  fused by ``mcloc mesh-from-rgbd``, as benchmarks/results.py does) into the node localizing
  against that mesh. Each loop's stamps run on (the player shifts them by the bag's span plus
  one message gap), so the camera appears carried back to the start with its odometry, not a
  clock that jumps back (which resets the track: reset_on_time_jump); this process sends the
  bag's own prior (0.1 m / 5 deg off) for the next image every 2 s until the first pose.
  ``--once`` plays the bag once (no loop) and stops after it: the held-out check of issue 40
  (a real bag at ``--rate 0.1``), with the share of its images the node published a pose for.

With ``--after-first-pose`` the minutes start at the node's first pose (its first
relocalization can take minutes on a loaded CPU): the minute marks, the RSS baseline and the
services then count from there. While it runs, ``get_parameters`` and the lifecycle
``get_state`` every 5 s, ``~/relocalize`` every ``--relocalize-every`` s (180). Every minute it prints the node's RSS (from /proc, at the
minute mark, and its min / median / max over the minute, sampled every second; and the node's
own RSS right after its last refinement, from /diagnostics), images sent / received / processed /
published / dropped, the pose latency (image published -> its pose received, wall clock), the
service answer times, how stale the frames the worker took were (see ``staleness`` below) and
the true error of the poses. At the end: a summary (printed and in OUT/soak.json) with the
figures of issue 40's "Done when": the share of time tracking after the first relocalization
(``state`` on /diagnostics, 1 Hz; also without the relocalizations the soak itself requested),
poses published per second, every failed frame with its reason and the true error of the pose
the node refined and refused, RSS growth after the first minute, service answer times; a PNG
plot OUT/soak.png, OUT/outcomes.jsonl (every frame's outcome), OUT/node.log.

Staleness: when the worker finishes frame k-1 it takes the newest image after
``input_settle_s``; so the image of frame k cannot have been published much before the pose of
k-1 arrived. ``staleness_k = (pose k-1 received + settle) - (image k published)``: at most
about one image period plus transport when the newest frame is always taken, seconds if the
node worked through a backlog. (Bag mode: "published" is when this process received the
image's camera_info, sent with it.)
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mcloc_ros.ros.memory import rss_mb  # the node's own reader: one definition of RSS

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
DOMAIN_ID = 71  # default; --domain-id sets it
GOOD_M, GOOD_DEG = 0.05, 2.0  # a failed frame whose refined pose was this close to the truth was a good one
BAG_TOPICS = ["/camera/image_raw", "/camera/camera_info", "/odom"]
ONCE_GRACE_S = 15.0  # --once: the soak ends this long after the player ended and the node handled every frame


@dataclass
class Feed:
    """One mode's inputs: the node's parameters and remappings, how to start and stop the
    inputs, and the truth: ``truth_base(stamp_ns)`` -> (4, 4) world_from_base or None."""

    name: str
    params: dict
    remaps: list[str]
    base_from_cam: np.ndarray
    truth_base: Callable[[int], np.ndarray | None]
    start: Callable[[], None]
    stop: Callable[[], None]
    describe: dict = field(default_factory=dict)
    loop_of: Callable[[int], int] | None = None
    done: Callable[[], bool] = lambda: False   # the inputs ended (a bag played once)


def main(minutes: float = 10.0, image_hz: float = 30.0, odom_hz: float = 100.0, width: int = 320, height: int = 240,
         out: Path = ROOT / "runs" / "soak", speed_mps: float = 0.5, overrides: dict | None = None,
         mode: str = "street", domain_id: int = DOMAIN_ID, work: Path = ROOT / "runs" / "soak_work",
         data: Path = ROOT.parent / "shared" / "data", bag: Path | None = None, mesh: Path | None = None,
         rate: float = 1.0, relocalize_every_s: float = 180.0, shift_strength: float = 1.0,
         after_first_pose: bool = False, after_first_pose_max_s: float = 900.0, once: bool = False) -> dict:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from tqdm import tqdm

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from lifecycle_msgs.srv import GetState
    from nav_msgs.msg import Odometry
    from rcl_interfaces.srv import GetParameters
    from sensor_msgs.msg import CameraInfo, Image
    from std_srvs.srv import Trigger

    from mcloc_ros.geometry import pose_errors, pose_to_pq
    from mcloc_ros.ros import conversions as cv

    if mode not in ("street", "bag"):
        raise ValueError(f"mode must be street or bag, got {mode!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="mcloc_soak_"))
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain_id), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "PYOPENGL_PLATFORM": "egl", "PYTHONUNBUFFERED": "1"}
    # --- this side: the soak's own ROS node (publishers, recorders, service clients)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id)
    node = rclpy.create_node("mcloc_soak", context=ctx)
    lock = threading.Lock()
    sent: dict[int, float] = {}                     # image stamp -> publish wall time
    poses: list[tuple[float, int, np.ndarray]] = []  # receive wall time, stamp, pose
    diags: list[tuple[float, dict]] = []
    n_tf = [0]
    status_in: list[tuple[float, dict]] = []
    stop = threading.Event()
    t_start = [math.inf]

    def on_pose(m):
        with lock:
            poses.append((time.monotonic(), cv.stamp_to_ns(m.header.stamp), cv.pose_msg_to_matrix(m.pose.pose)))

    def on_diag(arr):
        for st in arr.status:
            if st.name.startswith("/mcloc_node:"):
                with lock:
                    diags.append((time.monotonic(), {kv.key: kv.value for kv in st.values}))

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
    pub_prior = node.create_publisher(PoseWithCovarianceStamped, "/prior_pose", 10)

    def no_pose() -> bool:
        with lock:
            return not poses

    if mode == "street":
        feed = _street_feed(node, Path(work), tmp, image_hz, odom_hz, width, height, speed_mps, shift_strength,
                            lock, sent, no_pose, pub_prior, stop, t_start, Image, CameraInfo, Odometry, cv)
    else:
        feed = _bag_feed(node, Path(work), Path(data), bag, mesh, rate, once, env, out, lock, sent, no_pose, pub_prior,
                         CameraInfo, cv, qos_profile_sensor_data)
    p, q = pose_to_pq(feed.base_from_cam)
    params = {"autostart": True, "base_from_cam": [float(v) for v in (*p, *q)],
              "update_min_d": 0.0, "update_min_a": 0.0, "saved_pose_path": str(tmp / "pose.yaml"),
              **feed.params, **(overrides or {})}
    (tmp / "params.yaml").write_text(_params_yaml(params))
    print(f"soak ({mode}): {json.dumps(feed.describe)}", flush=True)
    # --- the node
    outcomes_path = out / "outcomes.jsonl"
    outcomes_path.unlink(missing_ok=True)
    log = open(out / "node.log", "w")
    remap_args = [a for r in feed.remaps for a in ("-r", r)]
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "soak_node.py"), str(outcomes_path), "--ros-args",
                             "--params-file", str(ROOT / "config" / "mcloc.yaml"), "--params-file",
                             str(tmp / "params.yaml"), *remap_args],
                            env=env, stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT))
    ex = SingleThreadedExecutor(context=ctx)  # rclpy's multi-threaded executor delays callbacks (DECISIONS)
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
    label = "no answer"
    while time.monotonic() - t_wait < 300:
        r, _ = call(GetState, "/mcloc_node/get_state", GetState.Request(), 5.0)
        label = r.current_state.label if r is not None else "no answer"
        if label == "active":
            break
        if proc.poll() is not None:
            raise SystemExit(f"node exited with {proc.returncode}; see {out / 'node.log'}")
        time.sleep(0.5)
    if label != "active":
        proc.send_signal(signal.SIGINT)
        proc.wait(60)
        raise SystemExit(f"the node did not become active in 300 s (state: {label}); see {out / 'node.log'}")
    t_start[0] = time.monotonic()
    feed.start()
    waited = _wait_first_pose(proc, no_pose, diags, lock, after_first_pose_max_s, t_start[0]) if after_first_pose else 0.0
    t_clock0 = time.monotonic()  # the soak's minutes count from here
    service_times: list[tuple[float, str, float]] = []
    minutes_rows: list[dict] = []
    total_s = minutes * 60.0
    every = float(relocalize_every_s) if relocalize_every_s and relocalize_every_s > 0 else math.inf
    next_srv, next_reloc, next_min, next_rss = 5.0, every, 60.0, 1.0
    rss_window: list[float] = []
    with lock:
        last_counts = {"sent": len(sent), "poses": 0}
    bar = tqdm(total=int(total_s), unit="s", desc="soak", disable=not sys.stderr.isatty())
    t_bar = 0
    crashed = False
    t_done = None
    while True:
        el = time.monotonic() - t_clock0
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
            next_reloc += every
            _, dt = call(Trigger, "/mcloc_node/relocalize", Trigger.Request())
            service_times.append((el, "relocalize", dt))
        if el >= next_min:
            next_min += 60.0
            row = _minute_row(el, proc.pid, lock, sent, poses, [d for _, d in diags], service_times, last_counts,
                              feed.describe.get("image_hz") or image_hz, float(params.get("input_settle_s", 0.05)),
                              feed.truth_base, pose_errors, n_tf[0])
            row["rss_min_mb"] = round(min(rss_window), 1) if rss_window else math.nan
            row["rss_max_mb"] = round(max(rss_window), 1) if rss_window else math.nan
            row["rss_median_mb"] = round(float(np.median(rss_window)), 1) if rss_window else math.nan
            rss_window = []
            minutes_rows.append(row)
            tqdm.write(_fmt(row), file=sys.stdout)
            sys.stdout.flush()
        if el >= total_s:
            break
        if feed.done():
            with lock:
                d = dict(diags[-1][1]) if diags else {}
            if not _drained(d):
                t_done = None      # the node still has frames queued or in hand
            elif t_done is None:
                t_done = el
            elif el - t_done >= ONCE_GRACE_S:
                break
        if int(el) > t_bar:
            bar.update(int(el) - t_bar)
            t_bar = int(el)
        time.sleep(0.05)
    bar.close()
    t_end = time.monotonic()
    stop.set()
    feed.stop()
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

    shutil.rmtree(tmp, ignore_errors=True)
    text = (out / "node.log").read_text()
    outcomes = _read_outcomes(outcomes_path)
    with lock:
        got = list(poses)
        stamps_sent = set(sent)
    posed = stamps_sent & {st for _, st, _ in got}
    first_posed = min((st for _, st, _ in got), default=math.inf)
    # every image sent, and those the node published a pose for (--once: the bag's share; the
    # minute rows count the whole minutes only)
    coverage = {"images_sent_in_all": len(stamps_sent), "images_with_a_pose": len(posed),
                "images_after_the_first_posed_one": sum(1 for st in stamps_sent if st > first_posed),
                "images_with_a_pose_after_the_first": sum(1 for st in posed if st > first_posed),
                "played_once": bool(once)}
    summary = _summary(minutes_rows, service_times, status_in, crashed, rc, "Traceback" in text,
                       [d for _, d in diags])
    summary = {"mode": mode, "inputs": feed.describe, "minutes_started_after_first_pose": bool(after_first_pose),
               "waited_for_the_first_pose_s": waited, **coverage, **summary,
               **_localization(diags, got, outcomes, status_in, service_times, t_start[0], t_clock0, t_end, feed,
                               pose_errors)}
    (out / "soak.json").write_text(json.dumps({"minutes": minutes_rows, "summary": summary,
                                               "service_times": service_times}, indent=1))
    _plot(minutes_rows, service_times, out / "soak.png", diags, got, outcomes, t_clock0, feed, pose_errors)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}, indent=1))
    _print_checks(summary)
    print(f"wrote {out / 'soak.json'}, {out / 'soak.png'}, {out / 'outcomes.jsonl'}, {out / 'node.log'}")
    return summary


def _params_yaml(params: dict) -> str:
    """The node's params file; strings double-quoted (rcl's YAML reads a bare y as a boolean)."""
    import yaml

    class Dumper(yaml.SafeDumper):
        pass

    Dumper.add_representer(str, lambda d, v: d.represent_scalar("tag:yaml.org,2002:str", v, style='"'))
    return yaml.dump({"/**/mcloc_node": {"ros__parameters": params}}, Dumper=Dumper)


def _drained(d: dict) -> bool:
    """From a /diagnostics sample: the node has no frame queued or in hand (every frame it
    received was refined, propagated, skipped, dropped or ignored)."""
    def n(key: str) -> int:
        try:
            return int(d.get(key, "0"))
        except ValueError:
            return 0

    handled = sum(n(k) for k in ("frames processed", "frames propagated", "frames skipped", "frames dropped",
                                 "frames ignored while inactive"))
    return bool(d) and n("frames queued") == 0 and handled >= n("frames received")


def _wait_first_pose(proc, no_pose, diags, lock, max_s: float, t0: float) -> float:
    """Wait (at most ``max_s``) until the node published its first pose; returns the seconds waited."""
    next_note = 30.0
    while no_pose() and proc.poll() is None and time.monotonic() - t0 < max_s:
        el = time.monotonic() - t0
        if el >= next_note:
            next_note += 30.0
            with lock:
                st = diags[-1][1].get("state", "?") if diags else "?"
            print(f"waiting for the first pose: {el:.0f} s (node: {st})", flush=True)
        time.sleep(0.2)
    return time.monotonic() - t0


# --------------------------------------------------------------------------- the two feeds
def _street_feed(node, work, tmp, image_hz, odom_hz, width, height, speed_mps, shift_strength, lock, sent, no_pose,
                 pub_prior, stop, t_start, Image, CameraInfo, Odometry, cv) -> Feed:
    """The street mode: the fused map, the shifted renders, their publishers and the truth."""
    from mcloc_ros.geometry import interpolate_pose, make_pose

    import soak_scene

    walk = soak_scene.street_walk(work, image_hz, speed_mps, width, height, shift_strength=shift_strength)
    bases, rgb, cam = walk.bases, walk.rgb, walk.camera
    period = len(bases)
    t0_ns = 1_000_000_000_000
    pub_img = node.create_publisher(Image, "/image", 5)
    pub_info = node.create_publisher(CameraInfo, "/camera_info", 5)
    pub_odom = node.create_publisher(Odometry, "/odom", 50)

    def base_at(t_s: float) -> np.ndarray:
        """Base pose at time t (s since start): interpolated along the looping path."""
        x = t_s * image_hz
        i = int(math.floor(x))
        return interpolate_pose(bases[i % period], bases[(i + 1) % period], x - i)

    info = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
    info.k = cam.K.reshape(-1).astype(float)
    info.d = [0.0] * 5
    info.header.frame_id = "camera_optical_frame"

    def publish_odom(k: int) -> None:
        t = k / odom_hz
        s = t0_ns + int(round(t * 1e9))
        drift = make_pose(np.eye(3), [0.002 * t, 0.0, 0.0])  # 2 mm/s of drift in odom
        m = Odometry()
        m.header.stamp = cv.ns_to_stamp(s)
        m.header.frame_id, m.child_frame_id = "odom", "base_link"
        m.pose.pose = cv.matrix_to_pose_msg(drift @ base_at(t))
        pub_odom.publish(m)

    def publish_image(k: int) -> None:
        s = t0_ns + int(round(k / image_hz * 1e9))
        info.header.stamp = cv.ns_to_stamp(s)
        pub_info.publish(info)
        msg = cv.rgb_to_image(rgb[k % period], s, "camera_optical_frame")
        with lock:
            sent[s] = time.monotonic()
        pub_img.publish(msg)
        # a prior to start from (0.18 m / 0 deg off the base), as a retrieval node would give;
        # re-sent every 2 s until the first pose arrives (a run once lost its only prior to
        # late discovery)
        if k % int(2 * image_hz) == 2 and no_pose():
            T = bases[k % period].copy()
            T[:3, 3] += [0.15, -0.1, 0.0]
            C = np.diag([0.3 ** 2, 0.3 ** 2, 0.05 ** 2] + [math.radians(5.0) ** 2] * 3)
            pub_prior.publish(cv.pose_with_cov_to_msg(T, C, s, "map"))

    def feed_loop():
        """Odometry and images from one thread in stamp order, each at its time (back to back
        when behind): the odometry of an image's stamp always goes out before the image, as a
        robot's 100 Hz driver leads its camera (two threads starved of the GIL let odometry
        fall behind the images)."""
        ko = ki = 0
        while not stop.is_set():
            to, ti = ko / odom_hz, ki / image_hz
            t = min(to, ti)
            dt = t_start[0] + t - time.monotonic()
            if dt > 0:
                time.sleep(dt)
            if to <= ti:
                publish_odom(ko)
                ko += 1
            else:
                publish_image(ki)
                ki += 1

    threads = [threading.Thread(target=feed_loop, daemon=True)]

    def start():
        for th in threads:
            th.start()

    def stop_feed():
        for th in threads:
            th.join(timeout=5.0)

    return Feed("street", {"mesh_path": str(walk.map_mesh)}, [], walk.base_from_cam,
                lambda s: base_at((s - t0_ns) * 1e-9), start, stop_feed,
                {"map": str(walk.map_mesh), "camera_images": f"renders of {walk.truth_mesh} + domain_shift "
                 f"{shift_strength:g} (one draw an image)", "images_per_loop": period, "image_hz": image_hz,
                 "odom_hz": odom_hz, "size": f"{width}x{height}", "speed_mps": speed_mps,
                 "map_holes_share_on_the_walk": round(walk.map_holes_share, 3)},
                lambda s: int((s - t0_ns) * 1e-9 * image_hz) // period)


def _bag_feed(node, work, data, bag, mesh, rate, once, env, out, lock, sent, no_pose, pub_prior, CameraInfo, cv,
              qos_sensor) -> Feed:
    """The bag mode: mcloc play --loop --loop-stamps continue of the bag (``once``: played once),
    the bag's prior, the truth."""
    import soak_scene

    from mcloc_ros.queries import bag_up_axis

    if bag is None:
        mesh, bag = soak_scene.sun3d_inputs(work, data, mesh)
    elif mesh is None:
        raise ValueError("--bag needs --mesh (the map the bag's scene was fused into)")
    truth = soak_scene.BagTruth(Path(bag), BAG_TOPICS)
    last_prior = [-math.inf]

    def send_prior(nxt):
        ps, T, C = nxt
        pub_prior.publish(cv.pose_with_cov_to_msg(T, np.zeros((6, 6)) if C is None else C, ps, "map"))

    def on_info(m):
        s = cv.stamp_to_ns(m.header.stamp)
        now = time.monotonic()
        with lock:
            sent[s] = now
        # the bag's own prior for the next image, every 2 s until the first pose: a prior must
        # arrive before its image (the node takes an image input_settle_s after it arrives)
        if no_pose() and now - last_prior[0] >= 2.0:
            nxt = truth.next_prior(s)
            if nxt is not None:
                last_prior[0] = now
                send_prior(nxt)

    node.create_subscription(CameraInfo, BAG_TOPICS[1], on_info, qos_sensor)
    play_log = open(out / "play.log", "w")
    procs: list[subprocess.Popen] = []
    cmd = [sys.executable, "-m", "mcloc_ros.cli", "play", str(bag), *([] if once else ["--loop", "--loop-stamps", "continue"]),
           "--rate", str(rate), "--topics", *BAG_TOPICS, "--wait-for-subscribers", "30"]

    def start():
        first = truth.first_prior()
        if first is not None:   # the first image's prior, before it (no image before it can carry it)
            t = time.monotonic()
            while pub_prior.get_subscription_count() == 0 and time.monotonic() - t < 10.0:
                time.sleep(0.05)
            send_prior(first)
        procs.append(subprocess.Popen(cmd, env=env, stdout=play_log, stderr=subprocess.STDOUT, cwd=str(ROOT)))

    def stop_feed():
        for pr in procs:
            if pr.poll() is None:
                pr.send_signal(signal.SIGINT)
                try:
                    pr.wait(30)
                except subprocess.TimeoutExpired:
                    pr.kill()
        play_log.close()

    n_img = len(truth.stamps)
    return Feed("bag", {"mesh_path": str(mesh), "up_axis": bag_up_axis(Path(bag))},
                [f"image:={BAG_TOPICS[0]}", f"camera_info:={BAG_TOPICS[1]}", f"odom:={BAG_TOPICS[2]}"],
                np.eye(4), truth.truth, start, stop_feed,
                {"bag": str(bag), "map": str(mesh), "player": "mcloc " + " ".join(cmd[3:]),
                 "images_per_loop": n_img, "loop_period_s": truth.period_ns * 1e-9, "rate": rate,
                 "image_hz": round(rate * (n_img - 1) / ((truth.stamps[-1] - truth.stamps[0]) * 1e-9), 3)
                 if n_img > 1 else None},
                lambda s: truth.recorded(s)[0], lambda: bool(procs) and procs[-1].poll() is not None)


def _minute_row(el, pid, lock, sent, poses, diags, service_times, last, image_hz, settle, truth_base, pose_errors,
                n_tf) -> dict:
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
        gt = truth_base(s)
        if gt is not None:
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


def _nan_stat(f, v) -> float:
    """``f`` (np.nanmedian, np.nanmax) of the finite values of ``v``; NaN if none (no warning)."""
    v = [x for x in v if math.isfinite(x)]
    return float(f(v)) if v else math.nan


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
        "latency_median_s": _nan_stat(np.nanmedian, [r["latency_median_s"] for r in rows]),
        "latency_max_s": _nan_stat(np.nanmax, [r["latency_max_s"] for r in rows]),
        "staleness_max_s": _nan_stat(np.nanmax, [r["staleness_max_s"] for r in rows]),
    }


def _read_outcomes(path: Path) -> list[dict]:
    """The node's frame outcomes (scripts/soak_node.py), in order; [] if none."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # a line cut by the node's exit
    return rows


def _cam_error(entry: dict, feed: Feed, pose_errors) -> tuple[float, float] | None:
    """True error (m, deg) of an outcome's camera pose, None without a pose or a truth."""
    T = entry.get("world_from_cam")
    gt = feed.truth_base(int(entry["stamp_ns"]))
    if T is None or gt is None:
        return None
    e = pose_errors(np.asarray(T, dtype=float), gt @ feed.base_from_cam)
    return float(e[0]), float(e[1])


def _tracking_share(diags, since: float, exclude: list[tuple[float, float]]) -> tuple[float, int]:
    """Share of the /diagnostics samples after ``since`` whose state is tracking, leaving out
    those inside the ``exclude`` windows (wall times); and the number of samples counted."""
    n = k = 0
    for t, d in diags:
        if t < since or any(a <= t <= b for a, b in exclude):
            continue
        n += 1
        k += d.get("state") == "tracking"
    return (k / n if n else math.nan), n


def _localization(diags, poses, outcomes, status_in, service_times, t_start, t_clock0, t_end, feed,
                  pose_errors) -> dict:
    """Issue 40's figures: time tracking, poses per second, each failure with its true error.
    t_start: the inputs started; t_clock0: the soak's minutes started (service times count from it)."""
    t_track = next((t for t, d in diags if d.get("state") == "tracking"), None)
    # windows of the relocalizations this soak requested: from the call to its outcome
    requested = []
    for el, name, dt in service_times:
        if name == "relocalize":
            a = t_clock0 + el
            b = next((t for t, kv in status_in if t > a and kv.get("status") not in ("queued", None)), t_end)
            requested.append((a, b))
    share, n = _tracking_share(diags, t_track, []) if t_track is not None else (math.nan, 0)
    share_x, _ = _tracking_share(diags, t_track, requested) if t_track is not None else (math.nan, 0)
    t_pose0 = poses[0][0] if poses else None
    states = [d.get("state") for t, d in diags if t_track is not None and t >= t_track]
    lost_times = sum(1 for a, b in zip(states, states[1:]) if a == "tracking" and b != "tracking")
    errs = [pose_errors(T, gt) for _, s, T in poses if (gt := feed.truth_base(s)) is not None]
    e_m = np.array([float(e[0]) for e in errs])
    e_d = np.array([float(e[1]) for e in errs])
    refined = [o for o in outcomes if o.get("preset")]
    failures = []
    for o in outcomes:
        if o.get("status") != "failed":
            continue
        e = _cam_error(o, feed, pose_errors)
        failures.append({"stamp": round(o["stamp_ns"] * 1e-9, 3),
                         "loop": feed.loop_of(int(o["stamp_ns"])) if feed.loop_of else None,
                         "state_after": o.get("state"), "preset": o.get("preset"), "prior": o.get("prior_source"),
                         "reason": o.get("reason"), "score": o.get("score"), "seconds": round(o.get("seconds", 0.0), 2),
                         "true_error_m": None if e is None else round(e[0], 4),
                         "true_error_deg": None if e is None else round(e[1], 3),
                         "good_frame_refused": None if e is None else bool(e[0] < GOOD_M and e[1] < GOOD_DEG)})
    by_status: dict[str, int] = {}
    for o in outcomes:
        by_status[o.get("status", "?")] = by_status.get(o.get("status", "?"), 0) + 1
    span = (t_end - t_pose0) if t_pose0 is not None else math.nan
    return {
        "first_pose_after_s": (t_pose0 - t_start) if t_pose0 is not None else None,
        "first_tracking_after_s": (t_track - t_start) if t_track is not None else None,
        "tracking_share_after_first_relocalization": share,
        "tracking_share_without_requested_relocalizations": share_x,
        "diagnostics_samples_counted": n,
        "tracking_lost_or_left": lost_times,
        "poses_per_s_after_first_pose": (len(poses) / span) if poses and span > 0 else 0.0,
        "refinements_per_s": len(refined) / (t_end - t_start) if t_end > t_start else math.nan,
        # what bounds the pose rate with update_min_d 0: one refinement at a time
        "tracking_refinement_median_s": _nan_stat(np.median, [o.get("seconds", math.nan) for o in refined
                                                              if o.get("preset") == "tracking"]),
        "standalone_refinements_s": [round(o.get("seconds", 0.0), 1) for o in refined if o.get("preset") == "standalone"],
        "frame_outcomes": by_status,
        "pose_true_error_median_m": float(np.median(e_m)) if len(e_m) else math.nan,
        "pose_true_error_median_deg": float(np.median(e_d)) if len(e_d) else math.nan,
        "pose_true_error_p95_m": float(np.percentile(e_m, 95)) if len(e_m) else math.nan,
        "pose_true_error_max_m": float(np.max(e_m)) if len(e_m) else math.nan,
        "pose_true_error_max_deg": float(np.max(e_d)) if len(e_d) else math.nan,
        "poses_over_0.25m_or_5deg": int(np.sum((e_m > 0.25) | (e_d > 5.0))) if len(e_m) else 0,
        "failures": failures,
        "failures_n": len(failures),
        "failures_of_good_frames": sum(1 for f in failures if f["good_frame_refused"]),
        "failures_without_a_pose": sum(1 for f in failures if f["good_frame_refused"] is None),
    }


def _print_checks(s: dict) -> None:
    """The failures, one a line, and issue 40's targets against this run."""
    print(f"failures ({s['failures_n']}; true error of the refined pose the node refused):")
    for f in s["failures"]:
        e = "no pose" if f["true_error_m"] is None else f"{100 * f['true_error_m']:.1f} cm / {f['true_error_deg']:.2f} deg"
        good = "  <- a GOOD frame refused" if f["good_frame_refused"] else ""
        loop = f" loop {f['loop']}" if f["loop"] is not None else ""
        print(f"  {f['stamp']:.3f}{loop} {f['preset']} -> {f['state_after']}: true error {e}{good}; {f['reason']}")
    # Growth of the node's memory: at the minute marks and right after a refinement (heap trimmed:
    # its live memory, the figures issue 40 quoted); the median over a minute is printed beside
    # them, high in a minute with a relocalization in progress (its draws and feature maps).
    rss = max(s.get("rss_growth_after_minute_1_pct", math.nan),
              s.get("rss_after_refinement_growth_after_minute_1_pct", math.nan))
    ok = lambda c: "ok " if c else "NOT"  # noqa: E731
    share = s["tracking_share_after_first_relocalization"]
    first = s["first_pose_after_s"]
    print(f"first pose {'never' if first is None else f'{first:.0f} s'} after the inputs started (the first "
          f"relocalization); {s['frame_outcomes']}")
    print("targets (issue 40):")
    if s.get("played_once"):
        n, k = s["images_sent_in_all"], s["images_with_a_pose"]
        n1, k1 = s["images_after_the_first_posed_one"], s["images_with_a_pose_after_the_first"]
        print(f"  [{ok(n > 0 and k >= 0.9 * n)}] a pose for {k} of the {n} images played ({100 * k / max(n, 1):.0f} %; "
              f"after the first posed one {k1} of {n1}; target >= 90 %)")
    print(f"  [{ok(share >= 0.95)}] tracking {100 * share:.1f} % of the time after the first relocalization "
          f"({100 * s['tracking_share_without_requested_relocalizations']:.1f} % without the soak's own "
          f"~/relocalize requests; target >= 95 %)")
    print(f"  [{ok(s['poses_per_s_after_first_pose'] >= 1.0)}] {s['poses_per_s_after_first_pose']:.2f} poses/s "
          f"published after the first pose ({s['refinements_per_s']:.2f} refinements/s over the run; a tracking "
          f"refinement takes {s['tracking_refinement_median_s']:.2f} s median, standalone ones "
          f"{s['standalone_refinements_s']} s; target >= 1)")
    print(f"  [{ok(s['failures_of_good_frames'] == 0)}] {s['failures_of_good_frames']} of {s['failures_n']} failures "
          f"refused a pose within {100 * GOOD_M:.0f} cm / {GOOD_DEG:g} deg of the truth (target 0)")
    print(f"  [{ok(math.isfinite(rss) and rss < 5.0)}] RSS growth after the first minute: at the marks "
          f"{s['rss_growth_after_minute_1_pct']:.1f} %, after a refinement "
          f"{s.get('rss_after_refinement_growth_after_minute_1_pct', math.nan):.1f} % (medians over the minute "
          f"{s.get('rss_median_growth_after_minute_1_pct', math.nan):.1f} %, peaks in relocalizations; target < 5 %)")
    srv = s["service_answer_max_s"]
    print(f"  [{ok(srv < 1.0)}] services answered in {1e3 * s['service_answer_median_s']:.0f} ms median, "
          f"{1e3 * srv:.0f} ms max (target < 1 s)")
    print(f"  node crashed: {s['node_crashed']}, exit code {s['node_exit_code']}, traceback in log: "
          f"{s['traceback_in_log']}")


def _plot(rows, service_times, path: Path, diags, poses, outcomes, t_start, feed, pose_errors) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = [r["minute"] for r in rows]
    fig, ax = plt.subplots(4, 1, figsize=(8, 10.5), sharex=True)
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
    ax[2].legend(fontsize=8)
    # true error of the published poses and of the refused ones; the tracking state below
    pts = [((r - t_start) / 60.0, 100 * float(pose_errors(T, gt)[0])) for r, s, T in poses
           if (gt := feed.truth_base(s)) is not None]
    if pts:
        ax[3].semilogy(*zip(*pts), ".", ms=5, label="published pose")
    t_of = {s: r for r, s, _ in poses}
    fails = []
    for o in outcomes:
        if o.get("status") == "failed":
            e = _cam_error(o, feed, pose_errors)
            # a failed frame has no pose message: place it at the next pose's arrival
            t = next((r for r, s, _ in poses if s >= o["stamp_ns"]), None) or t_of.get(o["stamp_ns"])
            if e is not None and t is not None:
                fails.append(((t - t_start) / 60.0, max(100 * e[0], 0.1)))
    if fails:
        ax[3].semilogy(*zip(*fails), "rx", label="failed frame (refined, refused)")
    ax[3].axhline(100 * GOOD_M, color="g", lw=0.8, ls="--", label=f"{100 * GOOD_M:.0f} cm")
    trk = [((t - t_start) / 60.0, d.get("state") == "tracking") for t, d in diags if t >= t_start]
    if trk:
        tt, on = zip(*trk)
        ax[3].fill_between(tt, 0.1, 1e3, where=[not v for v in on], color="0.85", step="post",
                           label="not tracking (/diagnostics)")
    ax[3].set_ylim(0.1, 1e3)
    ax[3].set_ylabel("true error (cm)")
    ax[3].set_xlabel("minute")
    ax[3].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--mode", choices=("street", "bag"), default="street",
                    help="street: the fused street and shifted renders; bag: mcloc play --loop of a real bag")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--image-hz", type=float, default=30.0, help="street: image rate")
    ap.add_argument("--odom-hz", type=float, default=100.0, help="street: odometry rate")
    ap.add_argument("--width", type=int, default=320, help="street: image width")
    ap.add_argument("--height", type=int, default=240, help="street: image height")
    ap.add_argument("--speed", type=float, default=0.5, help="street: walking speed (m/s)")
    ap.add_argument("--shift", type=float, default=1.0, help="street: domain_shift strength of the camera images")
    ap.add_argument("--bag", type=Path, default=None,
                    help="bag: the bag to loop (default: the SUN3D one, made under --work); needs --mesh")
    ap.add_argument("--mesh", type=Path, default=None, help="bag: the map (default: SUN3D, fused under --work)")
    ap.add_argument("--rate", type=float, default=1.0, help="bag: playback rate")
    ap.add_argument("--once", action="store_true",
                    help="bag: play it once (no loop); the soak ends %g s after the player ended and the node "
                         "handled every frame (or at --minutes)"
                         % ONCE_GRACE_S)
    ap.add_argument("--work", type=Path, default=ROOT / "runs" / "soak_work",
                    help="where the fused street and the SUN3D mesh and bag are made (kept for the next run)")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data", help="the RGB-D sequences")
    ap.add_argument("--relocalize-every", type=float, default=180.0, help="call ~/relocalize every S s (0: never)")
    ap.add_argument("--after-first-pose", action="store_true",
                    help="the minutes (and their marks, the RSS baseline) start at the node's first pose, after its "
                         "first relocalization (waited for at most 15 minutes; the wait is reported)")
    ap.add_argument("--domain-id", type=int, default=DOMAIN_ID, help="ROS_DOMAIN_ID of the node and the soak")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "soak")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                    help="a node parameter, e.g. tracking.beams=1 (YAML value)")
    a = ap.parse_args()
    import yaml as _yaml

    ov = {}
    for kv in a.overrides:
        k, _, v = kv.partition("=")
        ov[k] = _yaml.safe_load(v)
    s = main(a.minutes, a.image_hz, a.odom_hz, a.width, a.height, a.out, a.speed, ov, mode=a.mode,
             domain_id=a.domain_id, work=a.work, data=a.data, bag=a.bag, mesh=a.mesh, rate=a.rate,
             relocalize_every_s=a.relocalize_every, shift_strength=a.shift, after_first_pose=a.after_first_pose,
             once=a.once)
    sys.exit(0 if not s["node_crashed"] and s["node_exit_code"] == 0 else 1)
