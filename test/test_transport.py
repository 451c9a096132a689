"""Images of real size reach the real node over real DDS (FastDDS, loopback only).

Bags of 640x480 and 1280x720 rgb8 images with a CameraInfo each (written by rosbags through
``mcloc_ros.bagio``) are played at their own rate (``mcloc play``, a subprocess) into one
``mcloc_node`` process that is configured but not active (idle: every image is counted on
/diagnostics, none is refined). Both processes get the FastDDS profile the way a user's shell
does, from ``scripts/env.sh`` (config/fastdds.xml). A bag played without the profile shows
what /diagnostics says when images are lost.

Domain: MCLOC_TRANSPORT_TEST_DOMAIN_ID (default 91), so that runs side by side do not meet.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from mcloc_ros.ros.diagnostics import ARRIVAL_MIN_INFOS, ImageArrival  # noqa: E402

DOMAIN_ID = int(os.environ.get("MCLOC_TRANSPORT_TEST_DOMAIN_ID", "91"))
ROOT = Path(__file__).resolve().parents[1]
NODE = "/mcloc_node"
FPS = 10.0            # the bags' camera rate, played at rate 1
N_FRAMES = 40         # 4 s of bag per size
PROFILE_VARS = ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE")
WARN = b"\x01"


def test_image_arrival_judges_images_against_camera_info():
    """Under half the camera_info rate is low; too few camera_info is not judged."""
    low = ImageArrival(images=3, infos=30, window_s=5.0)
    assert low.low and "0.6 Hz" in low.warning() and "6.0 Hz" in low.warning() and low.text().startswith("10 %")
    assert not ImageArrival(images=29, infos=30, window_s=5.0).low
    assert not ImageArrival(images=16, infos=30, window_s=5.0).low
    unjudged = ImageArrival(images=0, infos=ARRIVAL_MIN_INFOS - 1, window_s=5.0)
    assert unjudged.share is None and not unjudged.low and "not judged" in unjudged.text()


# ----------------------------------------------------------------------------- fixtures
def _env_sh() -> dict:
    """The environment scripts/env.sh gives a shell with no profile chosen, on this test's domain."""
    base = {k: v for k, v in os.environ.items() if k not in PROFILE_VARS}
    out = subprocess.run(["bash", "-c", ". scripts/env.sh && env -0"], cwd=ROOT, env=base, capture_output=True,
                         check=True).stdout
    env = dict(kv.split("=", 1) for kv in out.decode().split("\0") if "=" in kv)
    env.update(ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    return env


@pytest.fixture(scope="module")
def env() -> dict:
    e = _env_sh()
    assert e.get("FASTDDS_DEFAULT_PROFILES_FILE") == str(ROOT / "config" / "fastdds.xml"), e.get(
        "FASTDDS_DEFAULT_PROFILES_FILE")
    return e


def _bag(path: Path, width: int, height: int) -> Path:
    from mcloc_ros import bagio
    from mcloc_ros.geometry import Camera

    cam = Camera(0.8 * width, 0.8 * width, (width - 1) / 2, (height - 1) / 2, width, height)
    rgb = np.random.default_rng(width).integers(0, 256, (height, width, 3), dtype=np.uint8)
    t0 = 50 * 10**9
    frames = [bagio.BagFrame(t0 + int(i * 1e9 / FPS), rgb, cam) for i in range(N_FRAMES)]
    return bagio.write_sequence(path, bagio.Sequence(frames=frames))


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("transport")
    return {size: _bag(d / size, *map(int, size.split("x"))) for size in ("640x480", "1280x720")}


class DiagProbe:
    """A test-side node on its own context: records the node's /diagnostics, drives its lifecycle."""

    def __init__(self) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=DOMAIN_ID)
        self.node = rclpy.create_node(f"mcloc_transport_probe_{os.getpid()}", context=self.ctx)
        self.lock = threading.Lock()
        self.diags: list[dict] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_diag(self, arr) -> None:
        for st in arr.status:
            if st.name.startswith(NODE + ":"):
                d = {kv.key: kv.value for kv in st.values}
                d.update(_level=st.level, _message=st.message)
                with self.lock:
                    self.diags.append(d)

    def last(self) -> dict:
        with self.lock:
            return dict(self.diags[-1]) if self.diags else {}

    def wait(self, pred, timeout: float, what: str, node: subprocess.Popen, log: Path) -> dict:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and node.poll() is None:
            d = self.last()
            if d and pred(d):
                return d
            time.sleep(0.2)
        raise AssertionError(f"timed out waiting for {what}; last diagnostics {self.last()}\n{log.read_text()[-3000:]}")

    def configure(self, timeout: float = 180.0) -> bool:
        from lifecycle_msgs.srv import ChangeState

        cli = self.node.create_client(ChangeState, f"{NODE}/change_state")
        assert cli.wait_for_service(timeout_sec=30.0), "change_state not available"
        req = ChangeState.Request()
        req.transition.label = "configure"
        fut = cli.call_async(req)
        t_end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < t_end:
            time.sleep(0.05)
        return fut.done() and fut.result().success

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)
        self.thread.join(timeout=10.0)


@pytest.fixture(scope="module")
def idle_node(env, street_scene, tmp_path_factory):
    """mcloc_node configured on the street mesh and left inactive (it counts images, refines none)."""
    import yaml

    d = tmp_path_factory.mktemp("transport_node")
    extra = d / "params.yaml"
    extra.write_text(yaml.safe_dump({"/**/mcloc_node": {"ros__parameters": {
        "mesh_path": str(street_scene / "mesh.glb"), "autostart": False}}}))
    log_path = d / "node.log"
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "mcloc_ros.ros.node", "--ros-args", "--params-file",
                             str(ROOT / "config" / "mcloc.yaml"), "--params-file", str(extra),
                             "-r", "image:=/camera/image_raw", "-r", "camera_info:=/camera/camera_info"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT))
    probe = DiagProbe()
    try:
        probe.wait(lambda d: d.get("lifecycle state") == "unconfigured", 60.0, "the node", proc, log_path)
        assert probe.configure(), log_path.read_text()[-3000:]
        probe.wait(lambda d: d.get("lifecycle state") == "inactive", 60.0, "the inactive node", proc, log_path)
        yield proc, probe, log_path
    finally:
        probe.close()
        if proc.poll() is None:
            proc.send_signal(2)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        log.close()
    assert proc.returncode == 0, f"node exit code {proc.returncode}:\n{log_path.read_text()[-3000:]}"
    assert "Traceback" not in log_path.read_text(), log_path.read_text()[-3000:]


def _counts(d: dict) -> tuple[int, int]:
    return int(d.get("frames received", "0")), int(d.get("camera_info received", "0"))


def _play(bag: Path, env: dict, idle_node) -> tuple[int, int, list[dict]]:
    """Play ``bag`` at its rate; (images, camera_info) the node received, and the diagnostics meanwhile."""
    proc, probe, log = idle_node
    img0, info0 = _counts(probe.last())
    with probe.lock:
        seen = len(probe.diags)
    # mcloc play's own code in a process of its own; it waits 1 s after its first match (not the
    # CLI's 0.3 s) so that on a loaded machine the camera_info writer has matched too.
    code = (f"from mcloc_ros.tools import play; "
            f"play.main({str(bag)!r}, rate=1.0, wait_for_subscribers_s=20.0, settle_s=1.0)")
    subprocess.run([sys.executable, "-c", code], env=env, cwd=str(ROOT), check=True, timeout=120, capture_output=True)
    t_end = time.monotonic() + 20.0
    while time.monotonic() < t_end and _counts(probe.last())[1] - info0 < N_FRAMES and proc.poll() is None:
        time.sleep(0.2)
    time.sleep(2.5)  # the next diagnostics carry every message that is still on its way
    img, info = _counts(probe.last())
    with probe.lock:
        during = probe.diags[seen:]
    return img - img0, info - info0, during


@pytest.mark.parametrize("size", ["640x480", "1280x720"])
def test_images_of_real_size_arrive_with_the_profile(size, bags, env, idle_node):
    """At least 95 % of the frames reach the idle node; /diagnostics never warns of their arrival."""
    images, infos, during = _play(bags[size], env, idle_node)
    print(f"{size} with the profile: {images} of {N_FRAMES} images, {infos} camera_info")
    assert infos >= 0.95 * N_FRAMES, (size, images, infos)
    assert images >= 0.95 * N_FRAMES, f"{size}: {images} of {N_FRAMES} images received (camera_info {infos})"
    warned = [d["_message"] for d in during if d["_message"].startswith("images arrive at")]
    assert not warned, warned
    assert all(d["_level"] != WARN for d in during[-2:]), during[-2:]


def test_lost_images_are_reported(bags, env, idle_node):
    """The camera's side without the profile (FastDDS's default 512 kB shared-memory segment, where
    a 922 kB image gets through only when the node frees the segment's buffers in time): every
    /diagnostics agrees with its own 'image arrival' line (WARN naming both rates exactly when
    under half of the images arrived in the window), and it warns when most images were lost."""
    bare = {k: v for k, v in env.items() if k not in PROFILE_VARS}
    images, infos, during = _play(bags["640x480"], bare, idle_node)
    warned = [d for d in during if d["_message"].startswith("images arrive at")]
    print(f"640x480 without the profile: {images} of {N_FRAMES} images, {infos} camera_info, "
          f"{len(warned)} of {len(during)} diagnostics warn")
    assert infos >= 0.95 * N_FRAMES, (images, infos)
    judged = 0
    for d in during:
        arrival = d["image arrival"]
        if arrival.startswith("not judged"):
            continue
        pct = int(arrival.split(" %")[0])
        if pct != 50:
            judged += 1
            low = d["_message"].startswith("images arrive at")
            assert low == (pct < 50), (arrival, d["_message"])
            assert not low or (d["_level"] == WARN and " Hz, camera_info at " in d["_message"]
                               and "fastdds.xml" in d["_message"]), d
    assert judged >= 2, [d["image arrival"] for d in during]
    if images < 0.4 * N_FRAMES:
        assert warned, (images, [d["_message"] for d in during])
