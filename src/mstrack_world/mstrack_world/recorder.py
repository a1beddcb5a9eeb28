"""The recorder: a node that subscribes to serialized messages and writes them into a rosbag2
bag (MCAP) as they came, without decoding, like `ros2 bag record`.

It records the named topics or, with `all_topics`, every non-hidden topic, picking up new
topics as they appear (graph polled every `DISCOVERY_PERIOD_S`). Each topic is recorded with
the type, type description hash and QoS profiles its publishers advertise. SIGINT or SIGTERM
closes the bag completely; after SIGKILL at most the last `CHECKPOINT_PERIOD_S` is lost and
`mstrack bag reindex` makes the bag readable (see `mstrack_world.bag`).

As a process: `python -m mstrack_world.recorder -o DIR [--all] [TOPIC ...]`; it prints
`recording` on stdout once the bag is open.
"""

from __future__ import annotations

from mstrack_node.start_interrupt import quiet_interrupt_while_starting

with quiet_interrupt_while_starting("recorder", 0):
    import argparse
    import faulthandler
    import sys
    import time
    from pathlib import Path

    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    from mstrack_node.sensor_node import TEARDOWN_LIMIT_S, make_executor
    from mstrack_node.stop_signal import (
        add_stop_with_parent_argument,
        followed_parent,
        parent_alive,
        rclpy_stopped_by_signals,
    )
    from mstrack_world.bag import BagError, BagWriter, TopicSpec, check_new_bag_dir, qos_from_rclpy
    from mstrack_world.graph import (
        DISCOVERY_TIMEOUT_S,
        GraphError,
        RawTopicFollower,
        wait_for_topics,
    )
    from mstrack_world.number_option import InRange

EXIT_BAD_INPUT = 2


class RecorderNode(RawTopicFollower):
    """Subscribes raw to topics and writes every message into `bag` as it came."""

    def __init__(
        self, bag: BagWriter, topics: list[str] | None, name: str = "mstrack_recorder"
    ) -> None:
        """`topics` None records every non-hidden topic, present and future."""
        self.bag = bag
        super().__init__(name, topics)

    def accept_topic(self, name: str, msgtype: str, publishers: list) -> None:
        self.bag.add_topic(
            TopicSpec(
                name,
                msgtype,
                str(publishers[0].topic_type_hash),
                tuple(qos_from_rclpy(i.qos_profile) for i in publishers),
            )
        )

    def on_message(self, topic: str, data: bytes) -> None:
        self.bag.write(topic, time.time_ns(), data)

    def tick(self) -> None:
        """Flush what was received (called between spins)."""
        self.bag.checkpoint_if_due()


def record(
    out: Path,
    topics: list[str],
    all_topics: bool,
    discovery_timeout_s: float = DISCOVERY_TIMEOUT_S,
    announce: bool = True,
    parent_pid: int | None = None,
) -> int:
    """Record until SIGINT/SIGTERM (or the context shuts down), with `parent_pid` also until
    that process ends (`mstrack run --bag` killed: the recorder never ends by itself);
    returns an exit code.

    Bad input (a bag folder that exists, an unwritable place, a topic without publishers)
    is reported on stderr with exit code 2 before anything is written. Once the bag is
    closed, a teardown that outlives TEARDOWN_LIMIT_S ends the process with code 1 and
    every thread's stack (Fast DDS's teardown deadlock, README "One node by hand").
    """
    try:
        return _record(out, topics, all_topics, discovery_timeout_s, announce, parent_pid)
    finally:
        faulthandler.cancel_dump_traceback_later()  # _record's executor is gone by now


def _record(
    out: Path,
    topics: list[str],
    all_topics: bool,
    discovery_timeout_s: float,
    announce: bool,
    parent: int | None,
) -> int:
    if not topics and not all_topics:
        print("record: error: name one or more topics or give --all", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        check_new_bag_dir(out)
    except BagError as exc:
        print(f"record: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    with rclpy_stopped_by_signals() as stop:
        executor = make_executor()
        probe = Node("mstrack_recorder_probe")
        executor.add_node(probe)
        node = None
        bag = None
        try:
            if topics:
                try:
                    wait_for_topics(probe, executor, topics, discovery_timeout_s)
                except GraphError as exc:
                    print(f"record: error: {exc}", file=sys.stderr)
                    return EXIT_BAD_INPUT
            executor.remove_node(probe)
            probe.destroy_node()
            probe = None
            try:
                bag = BagWriter(out)
            except BagError as exc:
                print(f"record: error: {exc}", file=sys.stderr)
                return EXIT_BAD_INPUT
            stop.interrupt = False  # from here a signal ends the loop, never a write
            if stop.requested:
                return 0
            node = RecorderNode(bag, None if all_topics else topics)
            executor.add_node(node)
            if announce:
                print("recording", flush=True)
            while stop.running() and parent_alive(parent):
                executor.spin_once(timeout_sec=0.2)
                node.tick()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            stop.interrupt = False
            if bag is not None:
                bag.close()
                if announce:
                    received = node.received if node else 0
                    print(f"recorded {received} messages into {out}", flush=True)
            faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)  # bag closed
            for n in (node, probe):
                if n is not None:
                    n.destroy_node()
    return 0


def build_parser(prog: str = "mstrack record") -> argparse.ArgumentParser:
    """Arguments of the recorder process and of `mstrack record`."""
    p = argparse.ArgumentParser(prog=prog, description="Record topics into a rosbag2 bag.")
    add_record_arguments(p)
    return p


def add_record_arguments(p: argparse.ArgumentParser) -> None:
    """The recorder's arguments on an existing parser."""
    p.add_argument("topics", nargs="*", metavar="TOPIC", help="topics to record")
    p.add_argument("--all", action="store_true", help="every topic, also those that appear later")
    p.add_argument(
        "-o", "--output", type=Path, required=True, help="bag folder to create (must not exist)"
    )
    p.add_argument(
        "--discovery-timeout",
        type=float,
        action=InRange,
        default=DISCOVERY_TIMEOUT_S,
        help="seconds to wait for the named topics to appear (default %(default)s)",
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of the recorder process; `--stop-with-parent` (mstrack run's) closes the
    bag and ends it when the process that started it ends."""
    p = build_parser("mstrack_world.recorder")
    add_stop_with_parent_argument(p)
    args = p.parse_args(argv)
    return record(
        args.output,
        args.topics,
        args.all,
        args.discovery_timeout,
        parent_pid=followed_parent(args.stop_with_parent),
    )


if __name__ == "__main__":
    sys.exit(main())
