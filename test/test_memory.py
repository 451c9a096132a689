"""The node process's memory settings (mcloc_ros.ros.memory): no rclpy, no GL needed."""
from __future__ import annotations

import os

from mcloc_ros.ros.memory import llvmpipe_in_caller_thread, rss_mb


def test_llvmpipe_rasterizes_in_the_caller_thread_unless_the_user_chose(monkeypatch):
    monkeypatch.delenv("LP_NUM_THREADS", raising=False)
    assert llvmpipe_in_caller_thread() and os.environ["LP_NUM_THREADS"] == "0"
    monkeypatch.setenv("LP_NUM_THREADS", "4")
    assert not llvmpipe_in_caller_thread() and os.environ["LP_NUM_THREADS"] == "4"


def test_rss_is_read_for_this_process_and_nan_for_none():
    assert 10.0 < rss_mb() < 1e6
    assert rss_mb(2**31 - 1) != rss_mb(2**31 - 1)  # NaN: no such process
