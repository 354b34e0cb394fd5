"""``kite-replay BAG`` (node executable ``replay_node``): publish a recorded run again.

Publishes the recorded topics as raw CDR with their recorded timing (log times, scaled
by ``--rate``) and the QoS their publishers offered (adapted as rosbag2's player does,
see :func:`kite_control.bags.replay.adapt_qos`), with the options of ``ros2 bag play``:
``--rate``, ``--loop``, ``--topics``, ``--exclude-topics``, ``--start-offset``,
``--clock [HZ]`` (publish /clock from the bag's log time, at HZ and just before each
message with its log time; /clock is not recorded by default), ``--remap old:=new``,
``--delay``, ``--wait-for-all-acked MS``; plus ``--wait-for-subscribers N`` so that the
first messages reach subscribers that are still being discovered. SIGINT or SIGTERM
stops it cleanly. ``--json`` prints what was published at the end.

The schedule is built by the ROS-free :mod:`kite_control.bags.replay`; this node only
publishes, from a thread of its own so that the timing does not depend on the executor
(``run_node`` spins the node for its graph events and handles the signals).

On a full ROS install: ``ros2 run kite_towing replay_node BAG --rate 10``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import replace

from builtin_interfaces.msg import Time
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from kite_control.bags.replay import (CLOCK_TOPIC, DEFAULT_CLOCK_HZ, Playback, Recording,
                                      RecordingReadError, ReplayOptions, ReplayQos, adapt_qos,
                                      build_schedule, load_recording, parse_remap)
from kite_control.cli import OneLineParser
from kite_plant.params import SettingsError, check_int, check_real
from kite_plant.ros.messages import message_class
from kite_plant.ros.runner import run_node

PROG = 'kite-replay'
#: /clock: reliable (matches reliable and best-effort subscribers), keep last 1.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)
#: Longest wait for the playback thread when stopping [s].
JOIN_TIMEOUT_S = 10.0


def qos_profile(q: ReplayQos) -> QoSProfile:
    """rclpy QoSProfile of a :class:`ReplayQos`."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.transient_local
                    else DurabilityPolicy.VOLATILE),
        deadline=Duration(nanoseconds=q.deadline_ns), lifespan=Duration(nanoseconds=q.lifespan_ns),
        liveliness_lease_duration=Duration(nanoseconds=q.liveliness_lease_ns))


class ReplayNode(Node):
    """Publishes a :class:`Recording` under :class:`ReplayOptions`.

    ``wait_for_subscribers``: before playing, wait until every publisher of the replay
    (/clock included) has at least this many subscribers; ``delay`` [s]: then wait this
    long; ``wait_for_all_acked`` [s]: at the end, wait this long for the subscribers of
    the reliable topics to acknowledge every message (0: without limit; None: not at all,
    as ``ros2 bag play``; Fast DDS acknowledges on its heartbeat, every 3 s). Sets
    ``finished`` when the playback is over (never with ``loop``), ``report`` holds what
    was published."""

    def __init__(self, recording: Recording, options: ReplayOptions, *,
                 wait_for_subscribers: int = 0, delay: float = 0.0,
                 wait_for_all_acked: float | None = None, **kwargs) -> None:
        super().__init__('kite_replay', **kwargs)
        self.finished = False
        self.exit_code = 0
        self.recording = recording
        self.options = options
        schedule = build_schedule(recording, options)
        missing = {}
        for topic in schedule.topics.values():
            try:
                message_class(topic.type_name)
            except (ImportError, AttributeError, ValueError) as err:
                missing[topic.name] = (topic, err)
        if missing:
            for name, (topic, err) in missing.items():
                self.get_logger().warning(
                    f"not replaying {', '.join(topic.sources)}: message type "
                    f"{topic.type_name!r} is not installed ({err})")
            excluded = tuple(s for topic, _ in missing.values() for s in topic.sources)
            options = replace(options, exclude_topics=options.exclude_topics + excluded)
            schedule = build_schedule(recording, options)
        self.schedule = schedule
        self.playback = Playback(schedule, options.loop)
        self._replay_pubs = {
            name: self.create_publisher(message_class(t.type_name), name,
                                        qos_profile(adapt_qos(t.offered_qos)))
            for name, t in schedule.topics.items()}
        self._clock_pub = (self.create_publisher(Clock, CLOCK_TOPIC, CLOCK_QOS)
                           if options.clock_hz is not None else None)
        self._wait_for = int(wait_for_subscribers)
        self._delay = float(delay)
        self._ack_timeout = wait_for_all_acked
        self._stop = threading.Event()
        self._wall_s = 0.0
        self._clock_count = 0
        self._last_clock_ns: int | None = None
        self._closed = False
        self.ready_line = None
        self._thread = threading.Thread(target=self._play, name='kite_replay', daemon=True)
        n = len(schedule.messages)
        self.get_logger().info(
            f"replaying {recording.path}: {n} messages on {len(schedule.topics)} topics, "
            f"{schedule.period_s:.3f} s per pass at rate {schedule.rate:g}"
            + (', looping' if options.loop else '')
            + (f', /clock at {options.clock_hz:g} Hz' if options.clock_hz else ''))
        self._thread.start()

    # --- playback thread -------------------------------------------------------------
    def _all_matched(self) -> bool:
        pubs = list(self._replay_pubs.values())
        if self._clock_pub is not None:
            pubs.append(self._clock_pub)
        return all(p.get_subscription_count() >= self._wait_for for p in pubs)

    def _publish_clock(self, ns: int) -> None:
        assert self._clock_pub is not None
        self._clock_pub.publish(Clock(clock=Time(sec=ns // 1_000_000_000,
                                                 nanosec=ns % 1_000_000_000)))
        self._clock_count += 1
        self._last_clock_ns = ns

    def _play(self) -> None:
        try:
            if self._wait_for > 0:
                self.get_logger().info(
                    f"waiting for {self._wait_for} subscriber(s) on every replayed topic")
                while not self._stop.is_set() and not self._all_matched():
                    self._stop.wait(0.01)
                self.get_logger().info('subscribers matched')
            if self._delay > 0:
                self._stop.wait(self._delay)
            if self._stop.is_set():
                return
            self._run_schedule()
            if self._ack_timeout is not None and not self._stop.is_set():
                timeout = Duration(nanoseconds=-1 if self._ack_timeout == 0
                                   else int(self._ack_timeout * 1e9))
                acked = all(pub.wait_for_all_acked(timeout) for pub in self._replay_pubs.values()
                            if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE)
                if not acked:
                    self.get_logger().warning('not every message was acknowledged in '
                                              f'{self._ack_timeout:g} s')
        except Exception as err:  # noqa: BLE001 - reported, the process exits with status 1
            self.get_logger().error(f"replay failed: {type(err).__name__}: {err}")
            self.exit_code = 1
        finally:
            self.finished = True

    def _run_schedule(self) -> None:
        """Publish the messages when due. With --clock, /clock carries the bag time at the
        requested rate and, just before each message, that message's log time (when it
        differs from the last value), so a use_sim_time recorder logs the recorded
        times."""
        playback, publishers = self.playback, self._replay_pubs
        clock = self._clock_pub is not None
        clock_dt = 1.0 / self.options.clock_hz if self.options.clock_hz else math.inf
        next_clock = 0.0 if clock else math.inf
        n_total = len(self.schedule.messages)
        next_report = 0.1
        report = n_total >= 10 and self.schedule.period_s >= 5.0 and not self.options.loop
        t0 = time.monotonic()
        while not self._stop.is_set():
            elapsed = time.monotonic() - t0
            for message in playback.pop_due(elapsed):
                if clock and message.log_time_ns != self._last_clock_ns:
                    self._publish_clock(message.log_time_ns)
                publishers[message.topic].publish(message.raw)
            if clock and elapsed >= next_clock:
                self._publish_clock(playback.clock_ns(elapsed))
                next_clock = max(next_clock + clock_dt, elapsed)
            if report and sum(playback.published.values()) >= next_report * n_total:
                self.get_logger().info(f"progress: {next_report:.0%} of the messages")
                next_report += 0.1
            due = playback.next_due()
            if due is None:
                break
            wait = min(due, next_clock) - (time.monotonic() - t0)
            if wait > 0:
                self._stop.wait(min(wait, 0.5))
        self._wall_s = time.monotonic() - t0
        if clock and not self._stop.is_set():
            self._publish_clock(playback.clock_ns(self._wall_s))  # the bag's last time

    # --- end -------------------------------------------------------------------------
    @property
    def report(self) -> dict:
        """What was published: per topic, passes, /clock messages, wall time [s]."""
        return {
            'bag': str(self.recording.path),
            'published': dict(self.playback.published),
            'messages': sum(self.playback.published.values()),
            'passes': self.playback.passes,
            'clock_messages': self._clock_count,
            'rate': self.schedule.rate,
            'wall_time_s': self._wall_s,
            'stopped': self._stop.is_set() and not self.playback.finished,
        }

    def stop(self) -> None:
        """Stop the playback thread and wait for it."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=JOIN_TIMEOUT_S)

    def close(self) -> dict:
        """Stop the playback and log what was published (once)."""
        self.stop()
        report = self.report
        if not self._closed:
            self._closed = True
            self.get_logger().info(
                f"published {report['messages']} messages in {report['wall_time_s']:.2f} s"
                + (' (stopped)' if report['stopped'] else ''))
        return report

    def destroy_node(self) -> None:
        self.stop()  # never publish from the thread on a destroyed node
        super().destroy_node()


# ----------------------------------------------------------------------------- command

def parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog=PROG,
        description='Publish a recorded run (rosbag2 directory) with its recorded timing and '
                    'QoS, like ros2 bag play. ROS arguments go after --ros-args.',
        epilog='Put BAG first (or use --clock=HZ): a bare --clock takes the next word as HZ.')
    ap.add_argument('bag', metavar='BAG', help='rosbag2 directory (metadata.yaml + .mcap)')
    ap.add_argument('-r', '--rate', type=float, default=1.0,
                    help='playback speed factor, in (0, 10000] (default 1)')
    ap.add_argument('-l', '--loop', action='store_true', help='replay forever')
    ap.add_argument('--topics', nargs='+', default=[], metavar='TOPIC',
                    help='replay only these recorded topics (default all)')
    ap.add_argument('--exclude-topics', '--exclude', nargs='+', default=[], metavar='TOPIC',
                    dest='exclude_topics', help='do not replay these recorded topics')
    ap.add_argument('--start-offset', type=float, default=0.0, metavar='SEC',
                    help='skip this much bag time from its start [s] (default 0)')
    ap.add_argument('--clock', type=float, nargs='?', const=DEFAULT_CLOCK_HZ, default=None,
                    metavar='HZ', help='publish /clock from the bag time at HZ (wall time; '
                                       f'default {DEFAULT_CLOCK_HZ:g} Hz); a recorded /clock '
                                       'is then not replayed')
    ap.add_argument('-m', '--remap', nargs='+', action='extend', default=[],
                    metavar='OLD:=NEW', help='publish recorded topic OLD on NEW')
    ap.add_argument('-d', '--delay', type=float, default=0.0, metavar='SEC',
                    help='wall time to wait before playing [s] (default 0)')
    ap.add_argument('--wait-for-subscribers', type=int, default=0, metavar='N',
                    help='before playing, wait until every replayed topic has N subscribers')
    ap.add_argument('--wait-for-all-acked', type=float, default=None, metavar='MS',
                    help='at the end, wait up to MS ms for every reliable message to be '
                         'acknowledged (0: without limit; default: do not wait)')
    ap.add_argument('--json', action='store_true',
                    help='print what was published as JSON on stdout at the end')
    return ap


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """(this command's arguments, the ``--ros-args ... [--]`` part).

    rcl's own filter is not used: it takes any ``a:=b`` word as a (deprecated) ROS remap
    rule, which would swallow ``--remap old:=new``."""
    argv = list(argv)
    if '--ros-args' not in argv:
        return argv, []
    start = argv.index('--ros-args')
    end = argv.index('--', start) if '--' in argv[start:] else len(argv)
    return argv[:start] + argv[end + 1:], argv[start:end + 1]


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """ReplayOptions from the command line; raises SettingsError naming the option."""
    remaps: dict[str, str] = {}
    for text in args.remap:
        old, new = parse_remap(text)
        if old in remaps and remaps[old] != new:
            raise SettingsError('--remap', text, f'one target per topic ({old} is remapped twice)')
        remaps[old] = new
    check_real('--delay', args.delay, 0.0, 1e6)
    check_int('--wait-for-subscribers', args.wait_for_subscribers, 0, 1000)
    if args.wait_for_all_acked is not None:
        check_real('--wait-for-all-acked', args.wait_for_all_acked, 0.0, 1e9)
    return ReplayOptions(rate=args.rate, start_offset=args.start_offset, loop=args.loop,
                         topics=tuple(args.topics), exclude_topics=tuple(args.exclude_topics),
                         remaps=remaps, clock_hz=args.clock)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    user_args, ros_args = split_ros_args(argv)
    args = parser().parse_args(user_args)
    try:
        options = options_from_args(args)
        recording = load_recording(args.bag)
        build_schedule(recording, options)  # refuse bad filters before starting ROS
    except (SettingsError, RecordingReadError) as err:
        print(f'{PROG}: {err}', file=sys.stderr, flush=True)
        sys.exit(2)

    node_box: list[ReplayNode] = []

    def make() -> ReplayNode:
        acked = args.wait_for_all_acked
        node = ReplayNode(recording, options, wait_for_subscribers=args.wait_for_subscribers,
                          delay=args.delay,
                          wait_for_all_acked=None if acked is None else acked * 1e-3)
        node_box.append(node)
        return node

    code = run_node(make, PROG, [PROG] + ros_args, errors=(RecordingReadError,))
    if node_box:
        report = node_box[0].report
        if args.json:
            print(json.dumps(report, indent=2), flush=True)
        else:
            topics = ', '.join(f'{t} {n}' for t, n in report['published'].items())
            print(f"{PROG}: published {report['messages']} messages in "
                  f"{report['wall_time_s']:.2f} s, {report['passes']} pass(es)"
                  f"{' (stopped)' if report['stopped'] else ''}: {topics}", flush=True)
    sys.exit(code)


if __name__ == '__main__':
    main()
