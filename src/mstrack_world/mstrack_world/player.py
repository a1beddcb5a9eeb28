"""`mstrack bag play`: publish a bag's messages again as they were recorded, in the manner of
`ros2 bag play`, so that RViz, Foxglove or `mstrack echo` can look at a recorded run.

Each topic gets a publisher of its recorded type, reliable, and transient local where every
recorded publisher offered that (`playback_qos`); the serialized messages go out unchanged,
each at its recorded time offset from the bag's first message divided by `rate`. A
recorded `/clock` is published like any topic, so that nodes with `use_sim_time` follow the
run's simulated time. For a bag without one, `clock_hz` publishes `/clock` at that rate
from the playback position in the bag's own timeline, as `ros2 bag play --clock` does.

Before it makes its publishers, the player watches the ROS graph and refuses to publish onto
a topic that a live publisher already publishes (`live_publishers`): a running world's
observations, say, whose subscribers would take the bag's as their own (a live sensor node
takes the bag's end of run and ends), unless asked to (`allow_live_publishers`). It goes on
watching while it plays (`ForeignPublisherWatch`, every WATCH_PERIOD_S between messages): a
publisher that appears later, a run started beside a `--loop`, stops the playback the same
way.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from builtin_interfaces.msg import Time
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import Qos, QosDurability
from rosgraph_msgs.msg import Clock

from mstrack_world.bag import BagError, open_reader
from mstrack_world.cli_tools import GRAPH_SETTLE_S
from mstrack_world.graph import DISCOVERY_PERIOD_S, GraphError, message_class
from mstrack_world.introspect import EXIT_BAD_INPUT, UNKNOWN_NODE_NAME, ToolSession

WAIT_SLICE_S = 0.05  # longest sleep between two checks for a stop signal
CLOCK_TOPIC = "/clock"
MAX_CLOCK_HZ = 1000.0
# topics every ROS node publishes onto, its messages naming their sender (an RViz that a bag
# is played to publishes them too): played beside their live publishers
SHARED_TOPICS = ("/rosout", "/parameter_events")
# how long the graph is watched for live publishers of the topics to be played: Fast DDS
# announces a participant every 3 s (a new process first saw a running one after 0.06-3.1 s)
LIVE_PUBLISHERS_WAIT_S = GRAPH_SETTLE_S
# once a live publisher is seen, for the rest of its system's endpoints and the names of
# their nodes to arrive (a name came 82 ms after its endpoint in one trace)
SIGHTED_SETTLE_S = 1.0
ALLOW_LIVE_OPTION = "--allow-live-publishers"
# how often the graph is looked at while playing (one look asks each played topic once):
# Fast DDS's discovery takes up to 3 s anyway
WATCH_PERIOD_S = 0.5


def playback_qos(offered: Iterable[Qos]) -> QoSProfile:
    """Publisher QoS for a recorded topic: reliable (a reliable publisher matches reliable
    and best-effort subscribers alike), transient local only if every recorded publisher
    offered it (a latched topic stays latched; one that was not is not made so), keep-last
    as deep as the deepest recorded one, and at least 10."""
    offered = list(offered)
    latched = bool(offered) and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max([q.depth for q in offered] + [10]),
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def bag_time(first_ns: int, elapsed_s: float, rate: float) -> Time:
    """The bag's timeline at `elapsed_s` of playback: first message's time + elapsed x rate."""
    ns = first_ns + int(round(elapsed_s * rate * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def due_s(timestamp_ns: int, first_ns: int, rate: float) -> float:
    """Seconds after the start of playback at which a message recorded at `timestamp_ns` is
    published, the bag's first message being recorded at `first_ns`."""
    return max(0, timestamp_ns - first_ns) / 1e9 / rate


def live_publishers(
    node: Node, topics: Iterable[str], own_gids: frozenset[bytes] = frozenset()
) -> dict[str, list[str]]:
    """{topic: the names of the nodes that publish it} of `topics` (SHARED_TOPICS aside)
    that have a publisher in the graph as `node` sees it now, but those whose endpoint gids
    are `own_gids`."""
    live = {}
    for topic in topics:
        if topic in SHARED_TOPICS:
            continue
        infos = [
            i
            for i in node.get_publishers_info_by_topic(topic)
            if bytes(i.endpoint_gid) not in own_gids
        ]
        if infos:
            live[topic] = sorted({_node_name(i.node_namespace, i.node_name) for i in infos})
    return live


def _node_name(namespace: str, name: str) -> str:
    if name == UNKNOWN_NODE_NAME:
        return "a node whose name has not arrived"
    return f"{namespace.rstrip('/')}/{name}"


def live_publishers_problem(live: dict[str, list[str]], domain: str) -> str:
    """Why the topics of `live` ({topic: publishing nodes}, not empty) are not played onto,
    and what would be allowed."""
    topics = sorted(live)
    shown = ", ".join(topics[:3]) + (f" and {len(topics) - 3} more" if len(topics) > 3 else "")
    nodes = sorted({name for names in live.values() for name in names})
    by = ", ".join(nodes[:3]) + (f" and {len(nodes) - 3} more" if len(nodes) > 3 else "")
    return (
        f"{shown} already {'have' if len(topics) > 1 else 'has'} a live publisher on ROS "
        f"domain {domain} ({by}): the bag's messages would reach that system's subscribers as "
        "their own (a running sensor node takes the bag's end of run and ends); allowed: "
        f"another --domain-id, --topics without {'them' if len(topics) > 1 else 'it'}, or "
        f"{ALLOW_LIVE_OPTION} to play onto {'them' if len(topics) > 1 else 'it'} anyway"
    )


def _wait_for_live_publishers(
    session: ToolSession,
    topics: list[str],
    wait_s: float,
    own_gids: frozenset[bytes] = frozenset(),
) -> dict[str, list[str]]:
    """The live publishers of `topics` (`live_publishers`, but `own_gids`) after `wait_s` of
    discovery, or SIGHTED_SETTLE_S after the first is seen if that is later; empty on a stop
    signal. A sighting does not cut the wait short: another process of the same system may
    be discovered seconds after the first."""
    end = time.monotonic() + wait_s
    sighted = False
    while session.stop.running():
        live = live_publishers(session.node, topics, own_gids)
        if live and not sighted:
            sighted, end = True, max(end, time.monotonic() + SIGHTED_SETTLE_S)
        if time.monotonic() >= end:
            return live
        session.spin_for(min(DISCOVERY_PERIOD_S, max(0.0, end - time.monotonic())))
    return {}


class ForeignPublisherWatch:
    """Watches the played topics while the player publishes them: `sighted()` is True once a
    publisher that is not the player's own has appeared on one (looked for at most every
    WATCH_PERIOD_S). The player's own are its node's publishers in the graph when the watch
    starts, after they are made and after the look before them found no other."""

    def __init__(self, node: Node, topics: list[str]) -> None:
        self.node = node
        self.topics = [t for t in topics if t not in SHARED_TOPICS]
        name, namespace = node.get_name(), node.get_namespace()
        self.own_gids = frozenset(
            bytes(i.endpoint_gid)
            for topic in self.topics
            for i in node.get_publishers_info_by_topic(topic)
            if i.node_name == name and i.node_namespace == namespace
        )
        self._next_look = time.monotonic() + WATCH_PERIOD_S
        self._sighted = False

    def sighted(self) -> bool:
        """Whether a foreign publisher of a played topic has been seen (a look is taken if
        WATCH_PERIOD_S has passed since the last)."""
        now = time.monotonic()
        if not self._sighted and now >= self._next_look:
            self._next_look = now + WATCH_PERIOD_S
            self._sighted = bool(live_publishers(self.node, self.topics, self.own_gids))
        return self._sighted


@dataclass
class PlayResult:
    """What one playback published."""

    messages: int = 0
    passes: int = 0  # whole passes over the bag
    wall_s: float = 0.0
    short_pass: int | None = None  # the messages a whole pass read, if fewer than indexed
    live: dict[str, list[str]] | None = None  # a live publisher that appeared: {topic: nodes}


def play(
    bag_dir: Path,
    topics: list[str] | None = None,
    rate: float = 1.0,
    loop: bool = False,
    delay_s: float = 1.0,
    clock_hz: float | None = None,
    allow_live_publishers: bool = False,
) -> int:
    """Publish the bag's messages (of `topics`, or all) until the end, or forever with
    `loop`, or until SIGINT/SIGTERM; returns the exit code. Bad input (no bag, a topic the
    bag does not have, a named topic of a type this environment lacks, a rate <= 0) is exit
    code 2 before anything is published; without `topics`, a topic of a type this
    environment lacks is left out with a warning. `delay_s` is waited after the publishers
    are made, so that subscribers that are already running match them before the first
    message. With `clock_hz`, `/clock` is published that often from the bag's timeline; a
    bag whose played topics include `/clock` already is then exit code 2. A topic to be
    played (or `/clock` with `clock_hz`) that a live publisher already publishes, found
    within LIVE_PUBLISHERS_WAIT_S of discovery, is exit code 2 before any publisher is made,
    unless `allow_live_publishers`; one that appears while the bag plays stops it, exit
    code 2 too (looked for every WATCH_PERIOD_S; not with `allow_live_publishers`). A whole
    pass that reads fewer messages than the bag's index counts (a damaged chunk, which the
    reader skips without a word) is said, and the exit code is then 1."""
    if not rate > 0:
        return _bad(f"--rate {rate}: allowed: a number > 0")
    if clock_hz is not None and not 0 < clock_hz <= MAX_CLOCK_HZ:
        return _bad(f"--clock {clock_hz}: allowed: a number in (0, {MAX_CLOCK_HZ:g}] (Hz)")
    if not delay_s >= 0:
        return _bad(f"--delay {delay_s}: allowed: a number >= 0")
    try:
        reader = open_reader(bag_dir)
    except BagError as exc:
        return _bad(str(exc))
    try:
        connections = list(reader.connections)
        recorded = sorted({c.topic for c in connections})
        unknown = sorted(set(topics or ()) - set(recorded))
        if unknown:
            return _bad(
                f"{bag_dir} has no topic {', '.join(unknown)}; its topics: {', '.join(recorded)}"
            )
        chosen = [c for c in connections if topics is None or c.topic in topics]
        classes: dict[str, type] = {}
        for c in chosen:
            try:
                classes[c.topic] = message_class(c.msgtype)
            except GraphError as exc:
                if topics is not None:  # asked for by name: an error
                    return _bad(str(exc))
                print(f"mstrack bag play: not playing {c.topic}: {exc}", file=sys.stderr)
        chosen = [c for c in chosen if c.topic in classes]
        if clock_hz is not None and CLOCK_TOPIC in classes:
            return _bad(
                f"--clock: {bag_dir} records {CLOCK_TOPIC} itself, which is played as it is; "
                f"allowed: no --clock, or --topics without {CLOCK_TOPIC}"
            )
        if not chosen or reader.message_count == 0:
            print(f"mstrack bag play: {bag_dir} has no messages to play", file=sys.stderr)
            return 0
        played = [*classes, *([CLOCK_TOPIC] if clock_hz is not None else [])]
        with ToolSession("mstrack_player") as session:
            if not allow_live_publishers:
                live = _wait_for_live_publishers(session, played, LIVE_PUBLISHERS_WAIT_S)
                if live:
                    return _bad(live_publishers_problem(live, os.environ.get("ROS_DOMAIN_ID", "0")))
                if not session.stop.running():
                    print("mstrack bag play: stopped before playing", file=sys.stderr)
                    return 130
            offered: dict[str, list[Qos]] = {}
            for c in chosen:
                offered.setdefault(c.topic, []).extend(c.ext.offered_qos_profiles)
            publishers = {
                topic: session.node.create_publisher(cls, topic, playback_qos(offered[topic]))
                for topic, cls in classes.items()
            }
            clock = None
            if clock_hz is not None:
                clock_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
                clock = (session.node.create_publisher(Clock, CLOCK_TOPIC, clock_qos), clock_hz)
            watch = None if allow_live_publishers else ForeignPublisherWatch(session.node, played)
            result = PlayResult()
            start = time.monotonic()
            try:
                session.spin_for(delay_s)
                indexed = sum(c.msgcount for c in chosen)
                while session.stop.running():
                    before = result.messages
                    if not _play_once(
                        session, reader, chosen, publishers, rate, result, clock, watch
                    ):
                        if watch is not None and watch.sighted():
                            live = _wait_for_live_publishers(
                                session, played, SIGHTED_SETTLE_S, watch.own_gids
                            )
                            result.live = live if session.stop.running() else None
                        break
                    result.passes += 1
                    if result.messages - before < indexed and result.short_pass is None:
                        result.short_pass = result.messages - before
                    if not loop:
                        break
            except (KeyboardInterrupt, ExternalShutdownException):
                pass
            result.wall_s = time.monotonic() - start
            stopped = not session.stop.running() or result.live is not None
            n = result.passes
            print(
                f"played {result.messages} messages of {len(publishers)} "
                f"topic{'s' if len(publishers) != 1 else ''} from {bag_dir} "
                f"({n} whole pass{'es' if n != 1 else ''}{', then stopped' if stopped else ''}, "
                f"{result.wall_s:.1f} s)",
                flush=True,
            )
            for pub in publishers.values():
                session.node.destroy_publisher(pub)
        if result.live:
            return _bad(live_publishers_problem(result.live, os.environ.get("ROS_DOMAIN_ID", "0")))
        if result.live is not None:  # gone again before its nodes were named: stopped all the same
            return _bad(
                "a live publisher appeared on a played topic and was gone again: stopped; "
                f"allowed: {ALLOW_LIVE_OPTION} to play on anyway"
            )
        if result.short_pass is not None:
            print(
                f"mstrack bag play: error: a pass over {bag_dir} read {result.short_pass} of "
                f"the {indexed} messages its index counts for these topics: the bag is damaged "
                f"(`mstrack bag reindex {bag_dir}` rewrites what can be read, keeping the old "
                "files)",
                file=sys.stderr,
            )
        return 130 if stopped else 1 if result.short_pass is not None else 0
    finally:
        reader.close()


def _play_once(
    session,
    reader,
    connections,
    publishers,
    rate: float,
    result: PlayResult,
    clock=None,
    watch: ForeignPublisherWatch | None = None,
) -> bool:
    """One pass over the bag, ticking `clock` (publisher, Hz) if given; False if a stop
    signal ended it, or `watch` sighted a foreign publisher."""

    def go_on() -> bool:
        return session.stop.running() and (watch is None or not watch.sighted())

    first = reader.start_time
    start = time.monotonic()
    next_tick = start

    def tick(now: float) -> float:
        """Publish /clock if a tick is due; the time of the next one (inf without a clock)."""
        nonlocal next_tick
        if clock is None:
            return float("inf")
        if now >= next_tick:
            clock[0].publish(Clock(clock=bag_time(first, now - start, rate)))
            period = 1.0 / clock[1]
            # on schedule, or one period from now after a stall (no burst to catch up)
            next_tick = next_tick + period if next_tick + period > now else now + period
        return next_tick

    for conn, timestamp, raw in reader.messages(connections=connections):
        due = start + due_s(timestamp, first, rate)
        while (wait := due - (now := time.monotonic())) > 0:
            if not go_on():
                return False
            time.sleep(max(0.0, min(wait, WAIT_SLICE_S, tick(now) - now)))
        if not go_on():
            return False
        tick(time.monotonic())
        publishers[conn.topic].publish(bytes(raw))
        result.messages += 1
    return True


def _bad(message: str) -> int:
    print(f"mstrack bag play: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT
