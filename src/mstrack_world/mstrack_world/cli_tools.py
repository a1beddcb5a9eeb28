"""The `mstrack` subcommands around a run: `record`, `bag info|reindex`, `topics`, `nodes`,
`echo`, `hz` and `report`, and the options `mstrack run` gets for them."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mstrack_world.launcher import FOXGLOVE_HOST, RunOptions, port_problem, ros_environment
from mstrack_world.number_option import InRange

EXIT_BAD_INPUT = 2
MAX_DOMAIN_ID = 232
TOOL_COMMANDS = ("record", "bag", "topics", "nodes", "echo", "hz", "report")
MAX_WINDOW = 1_000_000
# Fast DDS announces a participant every 3 s; a new process first saw a running talker
# after 0.06-3.08 s (25 tries on an idle machine), so 3 s missed it now and then
GRAPH_SETTLE_S = 4.0
WAIT_HELP = f"discovery time (s, default {GRAPH_SETTLE_S:g})"


def _domain_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--domain-id",
        type=int,
        action=InRange,
        high=MAX_DOMAIN_ID,
        help="ROS_DOMAIN_ID of the system (default: $ROS_DOMAIN_ID; mstrack run prints its own)",
    )


def add_run_options(run: argparse.ArgumentParser) -> None:
    """The recording, viewer and Foxglove options of `mstrack run`."""
    run.add_argument("--bag", action="store_true", help="record every topic into OUT/bag")
    run.add_argument(
        "--no-viz", action="store_true", help="no viewer topics (markers, estimate), for benchmarks"
    )
    run.add_argument(
        "--foxglove", action="store_true", help="serve the run live over Foxglove WebSocket"
    )
    run.add_argument(
        "--foxglove-port",
        type=int,
        action=InRange,
        high=65535,
        default=8765,
        help="port on 127.0.0.1 (default 8765)",
    )
    _domain_argument(run)


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """`record`, `bag`, `topics`, `nodes`, `echo`, `hz`, `report`."""
    from mstrack_world.recorder import add_record_arguments

    record = sub.add_parser("record", help="record topics of a running system into a bag")
    add_record_arguments(record)
    _domain_argument(record)

    bag = sub.add_parser("bag", help="inspect or repair a bag")
    verbs = bag.add_subparsers(dest="bag_command", required=True)
    info = verbs.add_parser("info", help="topics, types, counts and duration of a bag")
    info.add_argument("bag_dir", type=Path, metavar="DIR")
    reindex = verbs.add_parser("reindex", help="make a bag readable after its recorder was killed")
    reindex.add_argument("bag_dir", type=Path, metavar="DIR")
    play = verbs.add_parser(
        "play", help="publish a bag's messages again at their recorded pace (ros2 bag play)"
    )
    play.add_argument("bag_dir", type=Path, metavar="DIR", help="the bag folder (metadata.yaml)")
    play.add_argument(
        "--topics", nargs="+", metavar="TOPIC", help="only these (default: all); after DIR"
    )
    play.add_argument(
        "--rate",
        type=float,
        action=InRange,
        above=True,
        default=1.0,
        help="speed factor (default 1)",
    )
    play.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    play.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=40.0,
        action=InRange,
        above=True,
        high=1000,
        metavar="HZ",
        help="publish /clock from the bag's timeline, HZ times a second (default 40), for a "
        "bag that has no /clock of its own",
    )
    play.add_argument(
        "--delay",
        type=float,
        action=InRange,
        default=1.0,
        help="seconds between making the publishers and the first message, for running "
        "subscribers to match them (default 1)",
    )
    play.add_argument(
        "--allow-live-publishers",
        action="store_true",
        help="play also onto topics that a live publisher already publishes (a running "
        "world's, say), whose subscribers then take the bag's messages as their own; without "
        f"it such topics are refused (exit 2), looked for during {GRAPH_SETTLE_S:g} s",
    )
    _domain_argument(play)

    topics = sub.add_parser("topics", help="topics with type and publisher/subscriber counts")
    topics.add_argument(
        "--wait", type=float, action=InRange, default=GRAPH_SETTLE_S, help=WAIT_HELP
    )
    _domain_argument(topics)
    nodes = sub.add_parser("nodes", help="nodes of the running system")
    nodes.add_argument("--wait", type=float, action=InRange, default=GRAPH_SETTLE_S, help=WAIT_HELP)
    _domain_argument(nodes)

    echo = sub.add_parser("echo", help="print a topic's messages as YAML")
    echo.add_argument("topic")
    echo.add_argument("--once", action="store_true", help="print one message and exit")
    echo.add_argument(
        "--count", type=int, action=InRange, default=0, help="exit after this many messages"
    )
    echo.add_argument(
        "--timeout", type=float, action=InRange, default=5.0, help="wait for the topic (s)"
    )
    _domain_argument(echo)

    hz = sub.add_parser("hz", help="receive rate of a topic")
    hz.add_argument("topic")
    hz.add_argument(
        "--window",
        type=int,
        action=InRange,
        low=1,
        high=MAX_WINDOW,
        default=100,
        help="messages averaged over",
    )
    hz.add_argument(
        "--duration", type=float, action=InRange, default=0.0, help="stop after (s); 0: Ctrl-C"
    )
    hz.add_argument(
        "--timeout", type=float, action=InRange, default=5.0, help="wait for the topic (s)"
    )
    _domain_argument(hz)

    report = sub.add_parser(
        "report", help="snapshot.png, metrics.png and run.gif of a run folder (run.npz)"
    )
    report.add_argument("run_dir", type=Path, metavar="DIR")
    report.add_argument("--no-gif", action="store_true", help="skip the animation")


def _error(command: str, message: str) -> int:
    print(f"mstrack {command}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def apply_domain(args: argparse.Namespace) -> str | None:
    """Put --domain-id and localhost discovery into this process's environment (as
    `mstrack run` gives its processes); returns an error message if there is no domain (the
    parser checks the range of --domain-id)."""
    domain = getattr(args, "domain_id", None)
    if domain is not None:
        os.environ["ROS_DOMAIN_ID"] = str(domain)
    elif args.command != "run" and not os.environ.get("ROS_DOMAIN_ID"):
        return (
            "no domain: pass --domain-id N or set ROS_DOMAIN_ID "
            "(mstrack run prints the domain of its run)"
        )
    os.environ.update({k: v for k, v in ros_environment().items() if k.startswith("ROS_")})
    return None


def foxglove_port_problem(args: argparse.Namespace) -> str | None:
    """Why `mstrack run --foxglove` could not serve on --foxglove-port now, or None. Asked
    before the output folder is made: a refused start leaves no new folder."""
    problem = port_problem(args.foxglove_port) if args.foxglove else None
    if problem:
        return (
            f"--foxglove-port {args.foxglove_port}: cannot listen on "
            f"{FOXGLOVE_HOST}:{args.foxglove_port} ({problem}); allowed: a port no other "
            "program uses, or 0 for any free one"
        )
    return None


def run_options(args: argparse.Namespace, out: Path) -> RunOptions | str:
    """RunOptions of `mstrack run`, or an error message naming what is wrong (the Foxglove
    port is `foxglove_port_problem`'s)."""
    if args.bag:
        from mstrack_world.bag import BagError, check_new_bag_dir

        try:
            check_new_bag_dir(out / "bag")
        except BagError as exc:
            return f"--bag: {exc}"
    return RunOptions(
        bag=args.bag,
        visualization=not args.no_viz,
        foxglove_port=args.foxglove_port if args.foxglove else None,
    )


def dispatch(args: argparse.Namespace) -> int:
    """Run one of TOOL_COMMANDS."""
    if args.command == "report":
        from mstrack_world.report import ReportError, write_report

        try:
            for path in write_report(args.run_dir, gif=not args.no_gif):
                print(f"wrote {path}")
        except ReportError as exc:
            return _error("report", str(exc))
        except KeyboardInterrupt:
            print(
                "\nmstrack report: interrupted; the pictures not yet drawn are as they were",
                file=sys.stderr,
            )
            return 130
        return 0
    if args.command == "bag" and args.bag_command == "play":
        from mstrack_world.bag import BagError, open_reader

        try:  # the bag first: a missing one was told to give a domain
            open_reader(args.bag_dir).close()
        except BagError as exc:
            return _error("bag play", str(exc))
        problem = apply_domain(args)
        if problem:
            return _error("bag play", problem)
        from mstrack_world.player import play

        return play(
            args.bag_dir,
            args.topics,
            args.rate,
            args.loop,
            args.delay,
            args.clock,
            allow_live_publishers=args.allow_live_publishers,
        )
    if args.command == "bag":
        from mstrack_world.bag import BagError, bag_info, format_info, reindex

        try:
            if args.bag_command == "info":
                print(format_info(bag_info(args.bag_dir)))
            else:
                print(format_info(reindex(args.bag_dir)))
        except BagError as exc:
            return _error(f"bag {args.bag_command}", str(exc))
        return 0
    problem = apply_domain(args)
    if problem:
        return _error(args.command, problem)
    from mstrack_world import introspect

    if args.command == "record":
        from mstrack_world.recorder import record

        return record(args.output, args.topics, args.all, args.discovery_timeout)
    if args.command == "topics":
        return introspect.topics(args.wait)
    if args.command == "nodes":
        return introspect.nodes(args.wait)
    if args.command == "echo":
        return introspect.echo(args.topic, args.once, args.count, args.timeout)
    return introspect.hz(args.topic, args.window, args.duration, args.timeout)
