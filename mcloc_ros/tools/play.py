"""``mcloc play BAG``: publish a rosbag2 bag over rclpy with its original timing.

A stand-in for ``ros2 bag play`` (not among the ROS 2 wheels here). Node ``mcloc_bag_player``
makes one publisher per topic with the message class named by the bag's type
(``sensor_msgs/msg/Image`` -> ``sensor_msgs.msg.Image``) and publishes the recorded CDR
bytes as they are (rclpy ``Publisher.publish`` accepts serialised ``bytes``).

Timing: message ``i`` goes out at ``wall_start + (bag_time_i - bag_time_first) / rate``
(bag time = header stamp in bags written by :mod:`mcloc_ros.bagio`).

QoS, like ``ros2 bag play``, from the recorded offered profiles: reliable unless every
recorded profile is best effort, transient-local only if every one is; history keep-last
``depth`` (100). Without recorded profiles: reliable, volatile, depth 100. A reliable
publisher matches both reliable and best-effort (sensor-data) subscribers.

Loops (``--loop``): by default every loop replays the recorded stamps, so time jumps back at
each loop, as with ``ros2 bag play --loop`` (``mcloc_node`` then resets its track:
``reset_on_time_jump``). ``loop_stamps="continue"`` (``--loop-stamps continue``) makes time run
on instead: loop ``k`` shifts every header stamp (``header.stamp``, and each
``transforms[i].header.stamp`` of a TF message; other messages go out as recorded) and /clock by
``k`` loop periods (the span played plus the median gap between consecutive messages of the
busiest topic), on a wall schedule without a pause between loops: the data repeat as if the
robot were carried back to the start, its odometry included. Shifted messages are deserialised
and serialised again (rclpy.serialization).

``--clock`` publishes ``rosgraph_msgs/Clock`` on /clock with the bag time (before each message
and at ``clock_hz`` while waiting), reliable depth 10 (matches rclpy's best-effort
``use_sim_time`` subscription).

Before the first message the player waits, at most ``wait_for_subscribers_s``, until a
subscriber matches, then ``settle_s`` more for the others of that participant, so that early
messages are not lost. Ctrl-C or SIGTERM (``stop_event`` from Python) stops cleanly.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from ..bagio import BagError, bag_topics, iter_raw

__all__ = ["PlayStats", "message_class", "main", "add_arguments", "run", "loop_period_ns", "shift_stamps",
           "LOOP_STAMPS"]

NODE_NAME = "mcloc_bag_player"
CLOCK_TOPIC = "/clock"
LOOP_STAMPS = ("recorded", "continue")


@dataclass
class PlayStats:
    """What a play run did: per-topic counts, wall time from the first to the last publish (s),
    bag time span played (s), the worst publish lateness against the schedule (s), completed
    loops, /clock messages sent, the stamp shift of one loop (ns; 0 unless ``loop_stamps`` is
    "continue" and a loop completed), and when the first message went out (``time.monotonic()``,
    None if nothing was published): a subscriber's receive times can be compared with it."""

    counts: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    bag_span_s: float = 0.0
    max_late_s: float = 0.0
    loops: int = 0
    interrupted: bool = False
    clock_msgs: int = 0
    loop_period_ns: int = 0
    first_publish_monotonic_s: float | None = None

    @property
    def n_published(self) -> int:
        return sum(self.counts.values())


def message_class(msgtype: str) -> type:
    """'pkg/msg/Name' -> the rclpy message class ``pkg.msg.Name``; BagError names a type
    whose package is not installed."""
    parts = msgtype.split("/")
    if len(parts) == 2:  # ROS 1 style 'pkg/Name'
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise BagError(f"cannot map message type {msgtype!r} to a Python class (expected 'pkg/msg/Name')")
    pkg, sub, name = parts
    try:
        return getattr(importlib.import_module(f"{pkg}.{sub}"), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f"message type {msgtype!r} is not available in this Python environment "
                       f"(install the ROS 2 package {pkg!r}): {err}") from err


def _qos_for(offered: tuple[Any, ...], depth: int) -> Any:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel = ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.VOLATILE
    if offered:
        if all(q.reliability.name == "BEST_EFFORT" for q in offered):
            rel = ReliabilityPolicy.BEST_EFFORT
        if all(q.durability.name == "TRANSIENT_LOCAL" for q in offered):
            dur = DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel, durability=dur)


def _clock_class() -> type:
    try:
        from rosgraph_msgs.msg import Clock
    except ImportError as err:
        raise BagError("--clock needs rosgraph_msgs (ros-kilted-rosgraph-msgs), which is not installed") from err
    return Clock


def main(
    bag: str | Path,
    rate: float = 1.0,
    clock: bool = False,
    loop: bool = False,
    topics: list[str] | None = None,
    start_offset_s: float = 0.0,
    wait_for_subscribers_s: float = 2.0,
    settle_s: float = 0.3,
    depth: int = 100,
    clock_hz: float = 40.0,
    max_loops: int | None = None,
    loop_stamps: str = "recorded",
    stop_event: threading.Event | None = None,
    progress: bool = False,
    domain_id: int | None = None,
    log: Callable[[str], None] | None = None,
) -> PlayStats:
    """Publish ``bag`` over rclpy (own context, node ``mcloc_bag_player``); returns PlayStats.

    rate: playback speed factor (> 0). topics: subset to play (all when None).
    start_offset_s: skip the first seconds of the bag. loop: replay until stopped (or
    ``max_loops`` passes); loop_stamps: "recorded" (each loop replays the recorded stamps) or
    "continue" (each loop shifts them on by one loop period; see the module docstring). Raises BagError for an unreadable bag, unknown topic or a message
    type whose Python package is missing; ValueError for a bad rate / offset.
    """
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    bag = Path(bag)
    if not (rate > 0 and rate < float("inf")):
        raise ValueError(f"rate must be a positive finite number, got {rate!r}")
    if not start_offset_s >= 0:
        raise ValueError(f"start_offset_s must be >= 0, got {start_offset_s!r}")
    if depth < 1:
        raise ValueError(f"depth must be >= 1, got {depth!r}")
    if loop_stamps not in LOOP_STAMPS:
        raise ValueError(f"loop_stamps must be one of {', '.join(LOOP_STAMPS)}, got {loop_stamps!r}")
    info = _topics_to_play(bag, topics)
    classes = {t: message_class(s.msgtype) for t, s in info.items()}
    Clock = _clock_class() if clock else None
    stop = stop_event or threading.Event()
    stats = PlayStats(counts={t: 0 for t in info})

    # Bag start time (over all topics) defines the offset origin, as in ros2 bag play.
    first_times = [m.timestamp_ns for m in _first_messages(bag, list(info))]
    if not first_times:
        return stats
    start_ns = min(first_times) + int(round(start_offset_s * 1e9))

    ctx = Context()
    rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    bar = None
    try:
        node = rclpy.create_node(NODE_NAME, context=ctx)
        pubs = {t: node.create_publisher(classes[t], t, _qos_for(info[t].offered_qos, depth)) for t in info}
        clock_pub = None
        if Clock is not None:
            from rclpy.qos import QoSProfile

            clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=10))
        if log is not None:
            log(f"playing '{bag}': {len(info)} topics, {sum(s.count for s in info.values())} messages, "
                f"rate {rate:g}{f', looped ({loop_stamps} stamps)' if loop else ''}")
        _wait_for_subscribers(list(pubs.values()), wait_for_subscribers_s, settle_s, stop)

        publish_clock = _clock_publisher(clock_pub, Clock, stats)
        if progress:
            from tqdm import tqdm

            total = sum(s.count for s in info.values())
            bar = tqdm(total=None if loop else total, unit="msg", desc=f"play {bag.name}")
        shift = {t: classes[t] for t in info} if loop and loop_stamps == "continue" else None
        _play_loops(bag, info, pubs, start_ns, rate, loop, max_loops, stop, stats, bar, publish_clock,
                    clock_pub is not None, clock_hz, shift)
        _drain(pubs, stop, settle_s)
    except KeyboardInterrupt:
        stats.interrupted = True
    finally:
        if bar is not None:
            bar.close()
        if node is not None:
            node.destroy_node()
        ctx.try_shutdown()
    if stop.is_set():
        stats.interrupted = True
    return stats


def _topics_to_play(bag: Path, topics: list[str] | None) -> dict[str, Any]:
    """The bag's topics (name -> info), only ``topics`` where given (BagError: one is missing)."""
    info = bag_topics(bag)
    if topics:
        missing = [t for t in topics if t not in info]
        if missing:
            raise BagError(f"bag '{bag}' has no topic {missing[0]!r}; it has {', '.join(sorted(info))}")
        info = {t: info[t] for t in topics}
    return info


def _clock_publisher(clock_pub: Any, Clock: type | None, stats: PlayStats) -> Callable[[int], None]:
    """A function publishing bag time (ns) on /clock, counted in ``stats`` (no-op without a publisher)."""
    def publish_clock(bag_ns: int) -> None:
        if clock_pub is not None and Clock is not None:
            from builtin_interfaces.msg import Time

            sec, nsec = divmod(int(bag_ns), 1_000_000_000)
            clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=nsec)))
            stats.clock_msgs += 1

    return publish_clock


def _play_loops(bag: Path, info: dict[str, Any], pubs: dict[str, Any], start_ns: int, rate: float, loop: bool,
                max_loops: int | None, stop: threading.Event, stats: PlayStats, bar: Any,
                publish_clock: Callable[[int], None], clock_on: bool, clock_hz: float,
                shift: dict[str, type] | None = None) -> None:
    """Publish the bag's messages from ``start_ns`` on schedule, once or (``loop``) until
    stopped or ``max_loops`` passes; counts into ``stats``; /clock while waiting if ``clock_on``.
    ``shift`` (topic -> message class): loop k's stamps go out ``k * stats.loop_period_ns``
    later, on one schedule across the loops (``loop_stamps="continue"``)."""
    t_play0: float | None = None   # continue: wall time and stamp of the first message played
    first_ns0 = 0
    gaps: dict[str, list[int]] = {}
    last_of: dict[str, int] = {}
    while not stop.is_set():
        t_loop0 = time.monotonic()
        first_ns: int | None = None    # this loop's first recorded stamp
        sched_ns = 0                   # the published stamp due at t_loop0
        last_ns = start_ns
        offset = stats.loops * stats.loop_period_ns if shift is not None else 0
        for msg in iter_raw(bag, list(info)):
            if msg.timestamp_ns < start_ns:
                continue
            if first_ns is None:  # the schedule starts with the first message read
                first_ns = msg.timestamp_ns
                t_loop0, sched_ns = time.monotonic(), first_ns
                if shift is not None:  # one schedule over all loops
                    if t_play0 is None:
                        t_play0, first_ns0 = t_loop0, first_ns
                    t_loop0, sched_ns = t_play0, first_ns0
            if shift is not None and stats.loops == 0:
                if msg.topic in last_of:
                    gaps.setdefault(msg.topic, []).append(msg.timestamp_ns - last_of[msg.topic])
                last_of[msg.topic] = msg.timestamp_ns
            stamp_ns = msg.timestamp_ns + offset
            target = t_loop0 + (stamp_ns - sched_ns) / 1e9 / rate
            if not _sleep_until(target, stop, rate, sched_ns, t_loop0, publish_clock if clock_on else None,
                                clock_hz):
                break
            publish_clock(stamp_ns)
            data = msg.data if not offset else shift_stamps(msg.data, shift[msg.topic], offset)
            pubs[msg.topic].publish(data)
            if stats.first_publish_monotonic_s is None:
                stats.first_publish_monotonic_s = time.monotonic()
            stats.max_late_s = max(stats.max_late_s, time.monotonic() - target)
            stats.counts[msg.topic] += 1
            stats.wall_s = time.monotonic() - stats.first_publish_monotonic_s
            last_ns = msg.timestamp_ns
            if bar is not None:
                bar.update(1)
        else:
            if shift is not None and stats.loops == 0 and first_ns is not None:
                stats.loop_period_ns = loop_period_ns(first_ns, last_ns, gaps)
            stats.loops += 1
        if first_ns is not None:
            stats.bag_span_s = max(stats.bag_span_s, (last_ns - first_ns) / 1e9)
        if not loop or (max_loops is not None and stats.loops >= max_loops):
            break


def loop_period_ns(first_ns: int, last_ns: int, gaps: dict[str, list[int]]) -> int:
    """The stamp shift of one loop (ns): the span played (last - first) plus the median gap
    between consecutive messages of the topic with the most gaps (1 ns where no topic has two
    messages), so that the next loop's first message follows the last one as the bag's own
    messages follow each other."""
    import statistics

    busiest = max(gaps.values(), key=len, default=[])
    step = int(statistics.median(busiest)) if busiest else 1
    return int(last_ns - first_ns) + max(step, 1)


def shift_stamps(data: bytes, cls: type, offset_ns: int) -> bytes:
    """CDR ``data`` of a ``cls`` message with ``header.stamp`` (and each
    ``transforms[i].header.stamp``) moved ``offset_ns`` later; unchanged if it has neither."""
    from rclpy.serialization import deserialize_message, serialize_message

    msg = deserialize_message(data, cls)
    stamps = [msg.header] if hasattr(msg, "header") else []
    stamps += [t.header for t in getattr(msg, "transforms", []) if hasattr(t, "header")]
    if not stamps:
        return data
    for h in stamps:
        sec, nsec = divmod(h.stamp.sec * 1_000_000_000 + h.stamp.nanosec + int(offset_ns), 1_000_000_000)
        h.stamp.sec, h.stamp.nanosec = int(sec), int(nsec)
    return serialize_message(msg)


def _drain(pubs: dict[str, Any], stop: threading.Event, settle_s: float) -> None:
    """Before the writers go away: wait for reliable subscribers' acknowledgements, then linger."""
    from rclpy.duration import Duration

    for p in pubs.values():
        if p.get_subscription_count() > 0:
            p.wait_for_all_acked(Duration(seconds=2.0))
    # Best-effort readers (sensor-data QoS) send no acknowledgements: linger so that the
    # last samples leave this process before its writers are destroyed.
    if not stop.is_set():
        time.sleep(settle_s)


def _first_messages(bag: Path, topics: list[str]) -> list[Any]:
    it = iter_raw(bag, topics)
    try:
        first = next(it, None)
    finally:
        it.close()
    return [] if first is None else [first]


def _wait_for_subscribers(pubs: list[Any], timeout_s: float, settle_s: float, stop: threading.Event) -> None:
    """Wait up to ``timeout_s`` until one publisher has a subscriber, then ``settle_s`` (or
    until all have one) so that the other endpoints of that participant match too."""
    t_end = time.monotonic() + max(0.0, timeout_s)
    t_matched: float | None = None
    while not stop.is_set() and time.monotonic() < t_end:
        counts = [p.get_subscription_count() for p in pubs]
        if all(c > 0 for c in counts):
            return
        if any(c > 0 for c in counts):
            if t_matched is None:
                t_matched = time.monotonic()
            elif time.monotonic() - t_matched >= settle_s:
                return
        time.sleep(0.01)


def _sleep_until(target: float, stop: threading.Event, rate: float, first_ns: int, t_loop0: float,
                 publish_clock: Any, clock_hz: float) -> bool:
    """Sleep until monotonic ``target`` (publishing /clock at ``clock_hz``); False if stopped."""
    next_clock = time.monotonic()
    while True:
        now = time.monotonic()
        if stop.is_set():
            return False
        remaining = target - now
        if remaining <= 0:
            return True
        if publish_clock is not None and now >= next_clock:
            publish_clock(first_ns + int((now - t_loop0) * rate * 1e9))
            next_clock = now + 1.0 / clock_hz
        step = min(remaining, 0.05)
        if publish_clock is not None:
            step = min(step, max(0.0, next_clock - now))
        time.sleep(step)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, help="rosbag2 folder (mcap or sqlite3)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    parser.add_argument("--clock", action="store_true", help="publish /clock (rosgraph_msgs/Clock) with the bag time")
    parser.add_argument("--clock-hz", type=float, default=40.0, help="/clock rate while waiting between messages")
    parser.add_argument("--loop", action="store_true", help="replay the bag until interrupted")
    parser.add_argument("--loop-stamps", choices=LOOP_STAMPS, default="recorded",
                        help="with --loop: 'recorded' replays the recorded stamps (time jumps back at each loop, "
                             "as ros2 bag play --loop; the node resets its track), 'continue' shifts each loop's "
                             "stamps on by the bag's span plus one message gap, so time runs on")
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics")
    parser.add_argument("--start-offset", type=float, default=0.0, help="skip the first S seconds of the bag")
    parser.add_argument("--wait-for-subscribers", type=float, default=2.0,
                        help="wait at most N seconds for subscribers before the first message")
    parser.add_argument("--depth", type=int, default=100, help="publisher history depth")


def run(args: argparse.Namespace) -> int:
    # Ctrl-C and SIGTERM set the stop event, which the player checks between messages (and
    # every 50 ms while it waits), so that it always leaves through its own clean-up instead of
    # a KeyboardInterrupt raised inside rclpy or the bag reader.
    stop = threading.Event()
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        stats = main(args.bag, rate=args.rate, clock=args.clock, loop=args.loop, loop_stamps=args.loop_stamps,
                     topics=args.topics,
                     start_offset_s=args.start_offset, wait_for_subscribers_s=args.wait_for_subscribers,
                     depth=args.depth, clock_hz=args.clock_hz, progress=sys.stderr.isatty(), stop_event=stop,
                     log=lambda line: print(line, file=sys.stderr, flush=True))
    except (BagError, ValueError) as err:
        print(f"mcloc play: error: {err}", file=sys.stderr)
        return 2
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    for topic, n in sorted(stats.counts.items()):
        print(f"{topic:40s} {n:7d}")
    state = "interrupted" if stats.interrupted else "done"
    print(f"{state}: {stats.n_published} messages, bag span {stats.bag_span_s:.2f} s, wall {stats.wall_s:.2f} s, "
          f"max lateness {1e3 * stats.max_late_s:.1f} ms, loops {stats.loops}")
    return 130 if stats.interrupted else 0
