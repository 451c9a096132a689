"""mcloc play: a real bag published over real DDS (loopback only) to real rclpy subscribers."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mcloc_ros import bagio
from mcloc_ros.geometry import Camera, look_at
from mcloc_ros.tools import play

DOMAIN_ID = 57  # this test file's own DDS domain
CAM = Camera(30.0, 30.0, 15.5, 11.5, 32, 24)
N_FRAMES = 10
DT_NS = 50_000_000  # 20 Hz images, 40 Hz odometry


@pytest.fixture(autouse=True)
def _ros_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROS_DOMAIN_ID", str(DOMAIN_ID))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


@pytest.fixture(scope="module")
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bagio.Sequence]:
    rng = np.random.default_rng(1)
    t0 = 1_000 * 10**9
    frames, odom = [], []
    for i in range(N_FRAMES):
        T = look_at(np.array([0.1 * i, 0.0, 1.5]), np.array([5.0, 0.0, 1.5]))
        frames.append(bagio.BagFrame(t0 + i * DT_NS, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), CAM, T))
    for i in range(2 * N_FRAMES - 1):
        T = look_at(np.array([0.05 * i, 0.0, 1.5]), np.array([5.0, 0.0, 1.5]))
        odom.append(bagio.PoseStamp(t0 + i * DT_NS // 2, T, np.eye(6) * 1e-3, bagio.ODOM_FRAME))
    priors = [bagio.PoseStamp(frames[0].stamp_ns, frames[0].gt_world_from_cam, np.eye(6) * 0.1)]
    seq = bagio.Sequence(frames, odom, priors, [])
    path = bagio.write_sequence(tmp_path_factory.mktemp("play") / "bag", seq)
    return path, seq


class _Recorder:
    """A real rclpy node in its own context and executor thread recording what arrives."""

    def __init__(self, topics: dict[str, str], best_effort: tuple[str, ...] = ()) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, qos_profile_sensor_data

        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("test_play_recorder", context=self.ctx)
        self.got: dict[str, list[tuple[float, object]]] = {}
        for key, (topic, msgtype) in {**{t: (t, m) for t, m in topics.items()},
                                      **{f"{t}#be": (t, topics[t]) for t in best_effort}}.items():
            qos = qos_profile_sensor_data if key.endswith("#be") else QoSProfile(depth=1000)
            self.got[key] = []
            self.node.create_subscription(play.message_class(msgtype), topic,
                                          lambda m, k=key: self.got[k].append((time.monotonic(), m)), qos)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def wait_for(self, counts: dict[str, int], timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end and any(len(self.got[k]) < n for k, n in counts.items()):
            time.sleep(0.02)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.ctx.try_shutdown()
        self.thread.join(timeout=2.0)


def _stamp(msg: object) -> int:
    h = msg.header  # type: ignore[attr-defined]
    return h.stamp.sec * 10**9 + h.stamp.nanosec


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_play_in_process(small_bag: tuple[Path, bagio.Sequence], rate: float) -> None:
    path, seq = small_bag
    topics = {t: s.msgtype for t, s in bagio.bag_topics(path).items()}
    rec = _Recorder(topics, best_effort=(bagio.IMAGE_TOPIC, bagio.CAMERA_INFO_TOPIC))
    try:
        stats = play.main(path, rate=rate, wait_for_subscribers_s=5.0)
        rec.wait_for({t: s.count for t, s in bagio.bag_topics(path).items()}, timeout_s=5.0)
    finally:
        rec.close()
    expected = {bagio.IMAGE_TOPIC: N_FRAMES, bagio.CAMERA_INFO_TOPIC: N_FRAMES,
                bagio.ODOM_TOPIC: 2 * N_FRAMES - 1, bagio.PRIOR_TOPIC: 1, bagio.GT_TOPIC: N_FRAMES}
    assert stats.counts == expected
    assert not stats.interrupted and stats.loops == 1
    span_s = (N_FRAMES - 1) * DT_NS / 1e9
    assert stats.bag_span_s == pytest.approx(span_s)
    # Reliable subscribers: every message, in order, with the right type and content.
    for topic, n in expected.items():
        got = rec.got[topic]
        assert len(got) == n, topic
        stamps = [_stamp(m) for _, m in got]
        assert stamps == sorted(stamps)
        assert type(got[0][1]).__name__ == topics[topic].split("/")[-1]
    ims = rec.got[bagio.IMAGE_TOPIC]
    for (_, m), fr in zip(ims, seq.frames):
        assert _stamp(m) == fr.stamp_ns and m.encoding == "rgb8"
        np.testing.assert_array_equal(np.frombuffer(bytes(m.data), np.uint8).reshape(24, 32, 3), fr.rgb)
    odom = rec.got[bagio.ODOM_TOPIC]
    assert [_stamp(m) for _, m in odom] == [o.stamp_ns for o in seq.odom]
    assert odom[0][1].child_frame_id == "camera_optical_frame"
    # Best-effort (sensor-data QoS) subscribers receive too (loss-tolerant count).
    for topic in (bagio.IMAGE_TOPIC, bagio.CAMERA_INFO_TOPIC):
        be = rec.got[f"{topic}#be"]
        assert len(be) >= N_FRAMES // 2
        assert [_stamp(m) for _, m in be] == sorted(_stamp(m) for _, m in be)
    # Timing, loosely: the playback takes about span / rate, never much less. The subscriber
    # side is measured from the first publish, not from the first image received: a loaded
    # machine can delay the receiving executor (it then delivers the first images in a burst),
    # but no delay can make the last image arrive before its scheduled time.
    assert stats.first_publish_monotonic_s is not None
    arrival = ims[-1][0] - stats.first_publish_monotonic_s
    assert stats.wall_s >= 0.8 * span_s / rate
    assert arrival >= 0.8 * span_s / rate
    assert stats.wall_s < span_s / rate + 2.0
    print(f"rate {rate}: span {span_s:.3f} s -> wall {stats.wall_s:.3f} s, last image "
          f"{arrival:.3f} s after the first publish, max lateness {1e3 * stats.max_late_s:.1f} ms")


def test_topics_offset_and_loop(small_bag: tuple[Path, bagio.Sequence]) -> None:
    path, seq = small_bag
    rec = _Recorder({bagio.ODOM_TOPIC: "nav_msgs/msg/Odometry", bagio.IMAGE_TOPIC: "sensor_msgs/msg/Image"})
    try:
        # Skip the first 0.2 s: odometry at 0.2 s ... 0.45 s remains (11 of 19), twice.
        stats = play.main(path, rate=4.0, topics=[bagio.ODOM_TOPIC], start_offset_s=0.2, loop=True, max_loops=2,
                          wait_for_subscribers_s=5.0)
        rec.wait_for({bagio.ODOM_TOPIC: 22}, timeout_s=5.0)
    finally:
        rec.close()
    kept = [o.stamp_ns for o in seq.odom if o.stamp_ns >= seq.odom[0].stamp_ns + 200_000_000]
    assert len(kept) == 11
    assert stats.counts == {bagio.ODOM_TOPIC: 22} and stats.loops == 2
    assert rec.got[bagio.IMAGE_TOPIC] == []
    assert [_stamp(m) for _, m in rec.got[bagio.ODOM_TOPIC]] == kept + kept


def test_loop_with_continued_stamps(small_bag: tuple[Path, bagio.Sequence]) -> None:
    """--loop-stamps continue: the second loop's stamps are the first's plus the span and one
    odometry gap (25 ms), so time never jumps back; the messages' content is the recorded one."""
    path, seq = small_bag
    rec = _Recorder({bagio.ODOM_TOPIC: "nav_msgs/msg/Odometry", bagio.IMAGE_TOPIC: "sensor_msgs/msg/Image"})
    try:
        stats = play.main(path, rate=4.0, topics=[bagio.ODOM_TOPIC, bagio.IMAGE_TOPIC], loop=True, max_loops=2,
                          loop_stamps="continue", wait_for_subscribers_s=5.0)
        rec.wait_for({bagio.ODOM_TOPIC: 2 * len(seq.odom), bagio.IMAGE_TOPIC: 2 * N_FRAMES}, timeout_s=5.0)
    finally:
        rec.close()
    rec_odom = [o.stamp_ns for o in seq.odom]
    period = rec_odom[-1] - rec_odom[0] + DT_NS // 2
    assert stats.loops == 2 and stats.loop_period_ns == period
    got = [_stamp(m) for _, m in rec.got[bagio.ODOM_TOPIC]]
    assert got == rec_odom + [s + period for s in rec_odom]
    ims = rec.got[bagio.IMAGE_TOPIC]
    assert [_stamp(m) for _, m in ims] == [f.stamp_ns for f in seq.frames] + [f.stamp_ns + period for f in seq.frames]
    np.testing.assert_array_equal(np.frombuffer(bytes(ims[N_FRAMES][1].data), np.uint8).reshape(24, 32, 3),
                                  seq.frames[0].rgb)
    poses = [m.pose.pose.position.x for _, m in rec.got[bagio.ODOM_TOPIC]]
    assert poses[len(rec_odom)] == pytest.approx(poses[0])
    # One schedule over the loops: the second loop takes as long as the first (no pause, no burst).
    assert stats.wall_s >= 0.8 * (2 * period / 1e9 - DT_NS / 2e9) / 4.0
    with pytest.raises(ValueError, match="loop_stamps must be one of recorded, continue, got 'shifted'"):
        play.main(path, loop=True, loop_stamps="shifted")


def test_stop_event_and_errors(small_bag: tuple[Path, bagio.Sequence]) -> None:
    path, _ = small_bag
    stop = threading.Event()
    started: list[float] = []

    def on_log(line: str) -> None:
        # Stop 0.3 s after playing starts, not after the call: rclpy's start-up alone can take
        # longer than that on a loaded machine, and nothing would have been published.
        if line.startswith("playing ") and not started:
            started.append(time.monotonic())
            threading.Timer(0.3, stop.set).start()

    stats = play.main(path, rate=0.05, wait_for_subscribers_s=0.0, stop_event=stop, log=on_log)  # would take 9 s
    assert started and stats.interrupted and time.monotonic() - started[0] < 3.0
    assert 0 < stats.n_published < 2 * N_FRAMES + 2 * N_FRAMES
    with pytest.raises(bagio.BagError, match="/nope"):
        play.main(path, topics=["/nope"])
    with pytest.raises(ValueError, match="rate"):
        play.main(path, rate=0.0)
    with pytest.raises(bagio.BagError, match="no_such_pkg/msg/Thing"):
        play.message_class("no_such_pkg/msg/Thing")
    assert play.message_class("sensor_msgs/msg/CameraInfo").__name__ == "CameraInfo"


def test_cli_subprocess_with_clock(small_bag: tuple[Path, bagio.Sequence]) -> None:
    path, _ = small_bag
    rec = _Recorder({"/clock": "rosgraph_msgs/msg/Clock", bagio.IMAGE_TOPIC: "sensor_msgs/msg/Image"})
    try:
        env = {**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        proc = subprocess.run([sys.executable, "-m", "mcloc_ros.cli", "play", str(path), "--clock", "--rate", "2",
                               "--wait-for-subscribers", "5"], env=env, capture_output=True, text=True, timeout=60)
        rec.wait_for({bagio.IMAGE_TOPIC: N_FRAMES}, timeout_s=5.0)
    finally:
        rec.close()
    assert proc.returncode == 0, proc.stderr
    assert "done:" in proc.stdout and "/camera/image_raw" in proc.stdout
    assert len(rec.got[bagio.IMAGE_TOPIC]) == N_FRAMES
    clocks = [m.clock.sec * 10**9 + m.clock.nanosec for _, m in rec.got["/clock"]]
    assert len(clocks) >= N_FRAMES
    assert clocks == sorted(clocks)
    assert clocks[0] >= 1_000 * 10**9 and clocks[-1] <= 1_000 * 10**9 + (N_FRAMES - 1) * DT_NS


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_ctrl_c_stops_cleanly(small_bag: tuple[Path, bagio.Sequence], sig: str) -> None:
    import signal

    path, _ = small_bag
    env = {**os.environ, "ROS_DOMAIN_ID": str(DOMAIN_ID), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    proc = subprocess.Popen([sys.executable, "-m", "mcloc_ros.cli", "play", str(path), "--rate", "0.02", "--loop",
                             "--wait-for-subscribers", "0"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # Interrupt once it plays (imports and DDS start take seconds on a loaded machine).
        seen = []
        for line in iter(proc.stderr.readline, ""):
            seen.append(line)
            if line.startswith("playing "):
                break
        assert seen and seen[-1].startswith("playing "), "".join(seen)
        time.sleep(1.0)  # a few messages
        proc.send_signal(getattr(signal, sig))
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted:" in out and "Traceback" not in err
    assert int(out.split("interrupted: ")[1].split()[0]) > 0, out  # messages went out before


def test_truncated_bag_is_a_clear_error(small_bag: tuple[Path, bagio.Sequence], tmp_path: Path, capsys) -> None:
    import argparse
    import shutil

    path, _ = small_bag
    broken = tmp_path / "broken"
    shutil.copytree(path, broken)
    data = next(f for f in broken.iterdir() if f.name != "metadata.yaml")
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    p = argparse.ArgumentParser()
    play.add_arguments(p)
    assert play.run(p.parse_args([str(broken), "--wait-for-subscribers", "0"])) == 2
    err = capsys.readouterr().err
    assert str(broken) in err and "truncated or corrupt" in err, err
