"""The `mstrack` command line: `run` (ROS 2 processes) and `sim` (reference simulator), and
the tools around a run (`record`, `bag`, `topics`, `nodes`, `echo`, `hz`, `report`:
`mstrack_world.cli_tools`)."""

from __future__ import annotations

from mstrack_node.start_interrupt import quiet_interrupt_while_starting, started_program

with quiet_interrupt_while_starting("mstrack", 130):
    import argparse
    import difflib
    import json
    import os
    import signal
    import sys
    from dataclasses import replace
    from pathlib import Path
    from typing import TYPE_CHECKING, Any

    import yaml

    from mstrack_node.core.tracker import POLICIES
    from mstrack_world import cli_tools
    from mstrack_world.run_record import (
        PARTIAL_FILE,
        RUN_FILES,
        SWEEP_FILES,
        ExistingRunError,
        check_run_dir,
        held_run_files,
        read_partial,
        recorded_run_files,
        unwritable_reason,
    )
    from mstrack_world.scenario import ScenarioError, load_run_scenario, yaml_value

if TYPE_CHECKING:
    from mstrack_world.launcher import FaultPlan

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as `mstrack run` ends on Ctrl-C
EXIT_FAILED = 1  # a sweep whose worker process died
# what ends `mstrack sim` and `mstrack sweep` with what was recorded, as it ends `mstrack run`
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def output_folder(text: str) -> Path:
    """An --out argument: any folder but an empty name, which Path reads as the current
    folder (`--out ''`, an unset shell variable, wrote the run into it)."""
    if not text.strip():
        raise argparse.ArgumentTypeError(
            f"{text!r} is an empty folder name; allowed: a folder, e.g. runs/mine (or . for "
            "this one)"
        )
    return Path(text)


def _scenario_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "config", help="scenario file (ROS 2 parameter file), e.g. config/point_target.yaml"
    )
    p.add_argument("--nodes", type=int, help="number of sensor nodes (world.nodes)")
    p.add_argument("--steps", type=int, help="number of steps (world.steps)")
    p.add_argument("--seed", type=int, help="random seed (world.seed)")
    p.add_argument(
        "--out", type=output_folder, help="output folder (default runs/<scenario>-<mode>)"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the run the output folder holds (summary.json, run.npz); without it "
        "such a folder is refused",
    )
    p.add_argument(
        "--policy",
        action="append",
        help="motion policy: " + ", ".join(POLICIES) + " (default: the scenario's, paper)",
    )
    p.add_argument("--static", action="store_true", help="alias of --policy static")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any scenario parameter, e.g. --set noise_var=0.5 (value read as YAML)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument(
        "--drop",
        type=float,
        metavar="P",
        help="lossy radio: each node drops each report it receives with probability P "
        "(seeded by --drop-seed, default the scenario seed)",
    )
    p.add_argument("--drop-seed", type=int, metavar="S", help="seed of the lossy radio")


def _run_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--kill-fraction",
        type=float,
        metavar="F",
        help="SIGKILL round(F * nodes) random sensor processes at random steps",
    )
    p.add_argument(
        "--kill-seed",
        type=int,
        action=cli_tools.InRange,
        default=0,
        metavar="S",
        help="seed of --kill-fraction",
    )
    p.add_argument(
        "--kill",
        action="append",
        default=[],
        metavar="ID@STEP",
        help="SIGKILL the process of sensor node ID (or 'world') when step STEP begins",
    )
    p.add_argument(
        "--rejoin",
        action="append",
        default=[],
        metavar="ID@STEP",
        help="start the process of sensor node ID again at step STEP if it has ended: after "
        "a kill of it (--kill ID@K or --kill-fraction, K < STEP), or, with no kill of it "
        "planned, if it died by itself",
    )
    p.add_argument(
        "--nodes-per-process",
        type=int,
        metavar="K",
        help="sensor nodes per OS process (default 1 while the processes fit in Fast DDS's "
        "participant limit of one host)",
    )
    p.add_argument(
        "--transport",
        default="auto",
        help="Fast DDS transport: auto (shared memory up to 40 processes, else UDPv4), shm, udp",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `mstrack`."""
    parser = argparse.ArgumentParser(
        prog="mstrack", description="Mobile sensor network tracking (ROS 2 Jazzy)."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run", help="run a scenario as ROS 2 processes: the world and one per sensor node"
    )
    _scenario_arguments(run)
    _run_arguments(run)
    cli_tools.add_run_options(run)
    sim = sub.add_parser("sim", help="run a scenario in one process with the reference simulator")
    _scenario_arguments(sim)
    sw = sub.add_parser(
        "sweep", help="the paper's experiments (Fig. 3-5) in the reference simulator"
    )
    sw.add_argument("kind", help="what to sweep: noise (Fig. 3), speed (Fig. 4), density (Fig. 5)")
    sw.add_argument("config", help="scenario file, e.g. config/point_target.yaml")
    sw.add_argument("--seeds", type=int, default=20, help="seeds 1..N per value (default 20)")
    sw.add_argument(
        "--policy",
        nargs="+",
        action="extend",  # --policy a b and --policy a --policy b alike (the last one won)
        default=None,
        help="policies to compare (default: paper); any of " + ", ".join(POLICIES),
    )
    sw.add_argument("--out", type=output_folder, help="output folder (default runs/sweep-<kind>)")
    sw.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the sweep the output folder holds (" + ", ".join(SWEEP_FILES) + ")",
    )
    sw.add_argument(
        "--resume",
        action="store_true",
        help="finish the interrupted sweep in --out: keep the runs that ended (its "
        "runs.partial.jsonl) and run only the others",
    )
    sw.add_argument("--jobs", type=int, help="worker processes (default: os.cpu_count())")
    sw.add_argument("--steps", type=int, help="steps per run (world.steps)")
    sw.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a parameter"
    )
    sw.add_argument("--quiet", action="store_true", help="no progress output")
    cli_tools.add_subcommands(sub)
    return parser


def _overrides(args: argparse.Namespace) -> dict:
    out = {}
    for item in args.set:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ScenarioError(f"--set {item!r}: expected KEY=VALUE, e.g. --set noise_var=0.5")
        shown = item if len(item) <= 80 else f"{item[:60]}...({len(item)} characters)"
        key = key.strip()
        if key in out:  # the last used to win silently, the other never checked
            raise ScenarioError(
                f"--set {shown!r}: {key} is set by an earlier --set too; give each key once"
            )
        try:
            out[key] = yaml_value(text)
        except yaml.YAMLError:
            raise ScenarioError(f"--set {shown!r}: the value is not valid YAML") from None
        except (ValueError, RecursionError) as exc:  # a 5000-digit int, nesting too deep
            why = "nested too deep" if isinstance(exc, RecursionError) else str(exc)[:120]
            raise ScenarioError(f"--set {shown!r}: the value cannot be read ({why})") from None
    given = dict(out)  # what --set gave: an option that sets the same key contradicts it

    def from_option(key: str, value: object, option: str) -> None:
        if key in given:
            raise ScenarioError(
                f"--set {key}={given[key]!r} and {option} both set {key}; give one of them"
            )
        out[key] = value

    for key in ("nodes", "steps", "seed"):
        value = getattr(args, key, None)
        if value is not None:
            from_option(key, value, f"--{key} {value}")
    policy = getattr(args, "policy", None)
    if args.command == "sweep":  # the policies are swept, not overridden
        policy = None
    elif policy is not None:
        if len(policy) > 1:  # the last one used to win silently
            raise ScenarioError(
                f"--policy given {len(policy)} times ({', '.join(policy)}); allowed: one "
                "(mstrack sweep compares several)"
            )
        (policy,) = policy
    if policy is not None and policy not in POLICIES:
        raise ScenarioError(f"--policy {policy!r}: unknown policy; allowed: {', '.join(POLICIES)}")
    if getattr(args, "static", False):
        if policy not in (None, "static"):
            raise ScenarioError(f"--static contradicts --policy {policy}; give one of them")
        policy = "static"
    if policy is not None:
        shown = "--static" if getattr(args, "static", False) else f"--policy {policy}"
        from_option("policy", policy, shown)
    if getattr(args, "drop", None) is not None:
        from_option("drop_probability", args.drop, f"--drop {args.drop}")
    if getattr(args, "drop_seed", None) is not None:
        from_option("drop_seed", args.drop_seed, f"--drop-seed {args.drop_seed}")
    return out


def _load(args: argparse.Namespace):
    """The scenario of the arguments; the lossy radio's seed defaults to the scenario seed."""
    return load_run_scenario(args.config, _overrides(args))


def _fault_plan(args: argparse.Namespace, nodes: int, steps: int):
    """The FaultPlan of --kill-fraction, --kill and --rejoin; ScenarioError if malformed or
    if a --rejoin does not follow a kill of its node."""
    from mstrack_world.launcher import FaultPlan

    plan = FaultPlan()
    if args.kill_fraction is not None:
        if not 0.0 <= args.kill_fraction <= 1.0:
            raise ScenarioError(
                f"--kill-fraction {args.kill_fraction}; allowed: a number in [0, 1]"
            )
        plan = FaultPlan.random(nodes, steps, args.kill_fraction, args.kill_seed)
    by_fraction = f"--kill-fraction {args.kill_fraction} --kill-seed {args.kill_seed}"
    events = [(k, i, "kill", by_fraction) for k, ids in plan.kills.items() for i in ids]
    for option, items in (("--kill", args.kill), ("--rejoin", args.rejoin)):
        for item in items:
            who, sep, at = item.partition("@")
            try:
                node = -1 if who == "world" and option == "--kill" else int(who)
                step = int(at)
            except ValueError:
                node, step = -2, -1
            # -1 is the world's id in the plan, not a node id: `--rejoin=-1@5` restarted the
            # last sensor process (a list index) and `--kill=-1@5` killed the world
            if node == -1 and who != "world":
                node = -2
            if not sep or not (-1 <= node < nodes) or not (0 <= step <= steps):
                raise ScenarioError(
                    f"{option} {item!r}; allowed: ID@STEP with ID in [0, {nodes - 1}]"
                    f"{' or world' if option == '--kill' else ''} and STEP in [0, {steps}]"
                )
            table = {step: [node]}
            plan = plan.merged(
                FaultPlan(kills=table) if option == "--kill" else FaultPlan(rejoins=table)
            )
            events.append((step, node, option.lstrip("-"), f"{option} {item}"))
    _check_rejoins(events)
    _check_kills(events)
    return plan


def rejoins_not_taken(plan: FaultPlan, summary: dict[str, Any]) -> list[tuple[int, int]]:
    """(node, step) of each --rejoin of a node the plan kills that the run's summary does not
    show back (neither in `rejoined_nodes` nor in `joined_late`): one too close to the end
    came to nothing, silently."""
    back = set(summary.get("rejoined_nodes") or []) | set(summary.get("joined_late") or [])
    killed = {i for ids in plan.kills.values() for i in ids}
    return [
        (i, step)
        for step, ids in sorted(plan.rejoins.items())
        for i in ids
        if i in killed and i not in back
    ]


def _check_kills(events: list[tuple[int, int, str, str]]) -> None:
    """ScenarioError if a kill finds its node (or the world, id -1) killed already by an
    earlier one that no rejoin undid: it would do nothing (it was silently ignored)."""
    for node in sorted({i for _, i, what, _ in events if what == "kill"}):
        name = "the world" if node == -1 else f"node {node}"
        # at one step a rejoin counts before a kill, as in _check_rejoins
        timeline = sorted((k, what == "kill", by) for k, i, what, by in events if i == node)
        killed_by = ""
        for step, is_kill, by in timeline:
            if is_kill and killed_by:
                again = "" if node == -1 else f" a --rejoin {node}@S in between, or"
                raise ScenarioError(
                    f"{by}: {name} is killed already ({killed_by}) and not started again "
                    f"before step {step}, so this kill would do nothing; allowed:{again} one "
                    "kill"
                )
            killed_by = by if is_kill else ""


def _check_rejoins(events: list[tuple[int, int, str, str]]) -> None:
    """ScenarioError unless each rejoin of a node the plan kills comes at a step after a
    kill of it that no other rejoin has undone (a node the plan never kills may be rejoined:
    its process is started again if it has died by itself). `events`: (step, node id, "kill"
    or "rejoin", the option)."""
    for node in sorted({i for _, i, what, _ in events if what == "rejoin"}):
        # at one step a rejoin counts before a kill: it is not after that kill
        timeline = sorted((k, what == "kill", by) for k, i, what, by in events if i == node)
        if not any(is_kill for _, is_kill, _ in timeline):
            continue
        killed, restarted_by = False, ""
        for step, is_kill, by in timeline:
            if is_kill:
                killed = True
            elif killed:
                killed, restarted_by = False, by
            else:
                later_kills = [(k, b) for k, kill, b in timeline if kill]
                if restarted_by:
                    why = f"node {node} runs again since {restarted_by} and is not killed between"
                else:  # the node's kills all come later
                    first, first_by = later_kills[0]
                    why = f"node {node} is killed at step {first} ({first_by}), "
                    why += f"not before step {step}"
                raise ScenarioError(
                    f"{by}: {why}; allowed: a --rejoin of node {node} at a step after its "
                    f"kill, e.g. --kill {node}@K --rejoin {node}@STEP with K < STEP"
                )


def _output_dir(args: argparse.Namespace, mode: str) -> Path:
    """The writable output folder: --out, refused if it holds results of `mode` (a run:
    summary.json, run.npz; a sweep: SWEEP_FILES) unless --overwrite; without --out,
    runs/<scenario>-<mode> (runs/sweep-<kind>), or the first of ...-2, -3, ... that holds
    none, so that nothing recorded is replaced unless asked for."""
    sweep = mode == "sweep"
    name = f"sweep-{args.kind}" if sweep else f"{Path(args.config).stem}-{mode}"
    names, what = (SWEEP_FILES, "a sweep") if sweep else (RUN_FILES, "a run")
    if args.out is None:
        default = out = Path("runs") / name
        k = 2

        def holds(folder: Path) -> list[str]:
            # a folder with an interrupted sweep's runs is not free either, nor one with
            # the logs of a run that recorded nothing
            return (
                recorded_run_files(folder, (*names, PARTIAL_FILE))
                if sweep
                else held_run_files(folder)
            )

        while holds(out) and not args.overwrite:
            out, k = default.with_name(f"{name}-{k}"), k + 1
    else:
        out = args.out
        if sweep:
            _check_partial_sweep(out, args.overwrite, args.resume)
        try:
            if not (sweep and args.resume):  # resuming replaces what the sweep began
                check_run_dir(out, args.overwrite, names, what)
        except ExistingRunError as exc:
            raise ScenarioError(str(exc)) from None
        replaced = not sweep and args.overwrite and recorded_run_files(out)
        if replaced and (out / "bag").exists() and not getattr(args, "bag", False):
            # a bag is never deleted, and left there it would pass for the new run's own (a
            # run with --bag is refused for it by the launcher: "exists already")
            raise ScenarioError(
                f"--overwrite: {out / 'bag'} is the bag of the run it would replace, and would "
                "stay beside the new run as if it were its own; allowed: move or remove that "
                "bag first, or another --out"
            )
    # the nearest existing place of `out`: mkdir said "File exists" of a file given as --out
    held_by = next((place for place in (out, *out.parents) if place.exists()), None)
    if held_by is not None and not held_by.is_dir():
        what = "it" if held_by == out else str(held_by)
        raise ScenarioError(f"--out {out}: {what} is a file; allowed: a folder (made if new)")
    problem = unwritable_reason(out)
    if problem:
        raise ScenarioError(
            f"--out {out}: cannot write there ({problem}); allowed: a writable folder"
        )
    out.mkdir(parents=True, exist_ok=True)
    return out


def _check_partial_sweep(out: Path, overwrite: bool, resume: bool) -> None:
    """ScenarioError unless --resume goes with a folder that holds an interrupted sweep's
    runs (PARTIAL_FILE), and a folder that holds them gets --resume or --overwrite."""
    partial = out / PARTIAL_FILE
    if resume and overwrite:
        raise ScenarioError(
            "--resume keeps the runs that ended and --overwrite starts again; allowed: one"
        )
    if resume and not partial.exists():
        raise ScenarioError(
            f"--resume: {out} holds no interrupted sweep ({PARTIAL_FILE}); allowed: the --out "
            "of a sweep that was interrupted"
        )
    if partial.exists() and not (resume or overwrite):
        raise ScenarioError(
            f"{out} holds the runs of an interrupted sweep ({PARTIAL_FILE}, "
            f"{len(read_partial(partial))} runs); allowed: --resume to keep them and run only "
            "the others, --overwrite to start again, or another --out"
        )


# The figures of the one-line summary by target kind (README, "Metrics"): a source run's
# PCRLB and NEES are those of a point target's motion model, and visible is its coverage.
POINT_FIGURES = ("rmse_m", "rmse_over_pcrlb", "nees_mean", "mean_det_p", "coverage")
SOURCE_FIGURES = ("source_error_m", "visible", "mean_det_p")
RUN_FIGURES = ("connected", "active_nodes_mean", "distance_m", "steps_per_s")
# mstrack run only: failed_nodes always, the others when not empty
NODE_LISTS = ("failed_nodes", "absent_at_start", "joined_late", "rejoined_nodes")


def _print_summary(out: Path) -> None:
    """One line of the run's main figures (those of its target kind), and where it is."""
    path = out / "summary.json"
    if not path.exists():
        return
    s = json.loads(path.read_text())
    keys = [*(SOURCE_FIGURES if "source_error_m" in s else POINT_FIGURES), *RUN_FIGURES]
    if s.get("min_clearance_m") is not None:  # obstacles: the hard constraint's count
        keys.append("collisions")
    keys += NODE_LISTS

    def shown(value: object) -> object:
        return f"{value:.4g}" if isinstance(value, float) else value

    present = [k for k in keys if s.get(k) is not None]
    present = [k for k in present if s[k] or k not in NODE_LISTS[1:]]
    print("  ".join(f"{k}={shown(s[k])}" for k in present))
    if s.get("overrun_steps"):
        print(_real_time_not_kept(s), file=sys.stderr)
    print(f"wrote {path} and {out / 'run.npz'}")


def _real_time_not_kept(s: dict) -> str:
    """What a real-time run whose steps overran their period says (summary `s`)."""
    least = s.get("least_period_all_s")
    need = (
        f"; its steps needed up to {least:g} s (9 in 10 of them {s['least_period_9_in_10_s']:g} "
        f"s): allowed: --set step_period_s={least:g} or more on this machine as loaded now, or "
        "0 (lockstep)"
        if least is not None
        else ""
    )
    n = s["overrun_steps"]
    return (
        f"mstrack run: real time not kept: {n} step{'s' if n != 1 else ''} overran step_period_s "
        f"{s['step_period_s']:g} s and the run fell {s['behind_real_time_s']:g} s behind "
        f"(those steps waited for the nodes as in lockstep: no node counted failed for it){need}"
    )


def _subcommand_parser(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The parser of the (innermost) subcommand `args` were parsed for, e.g. `mstrack sim`'s
    or `mstrack bag play`'s; `parser` itself when there is none."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            chosen = action.choices.get(getattr(args, action.dest, None))
            if chosen is not None:
                return _subcommand_parser(chosen, args)
    return parser


def _parse(argv: list[str] | None) -> argparse.Namespace:
    """The arguments; an unknown one ends the program (exit 2) with the usage of the
    subcommand it was given to and the nearest of that subcommand's options."""
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        sub = _subcommand_parser(parser, args)
        options = [o for a in sub._actions for o in a.option_strings if o.startswith("--")]
        hints = []
        for item in unknown:
            name = item.partition("=")[0]
            near = difflib.get_close_matches(name, options, n=2, cutoff=0.75)
            if name.startswith("-") and near:
                hints.append(f"{name}: did you mean {' or '.join(near)}?")
        sub.error(f"unrecognized arguments: {' '.join(unknown)}" + "".join(f"; {h}" for h in hints))
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `mstrack` console script. Output into a pipe that closes early
    (`mstrack bag info B | head`) ends the command quietly with 141, as SIGPIPE would. A
    Ctrl-C or a SIGTERM before a command's own signal handling is in place (the modules
    `mstrack run --bag` or a tool imports after mstrack's start) ends it with `mstrack:
    interrupted` and exit code 130, the code of a run stopped by either; the SIGTERM killed
    it (-15), and the Ctrl-C in the recorder module's import said `recorder: interrupted
    while starting` and exited 0."""
    try:
        with started_program():
            code = _main(argv)
        sys.stdout.flush()  # here, not at the interpreter's exit, where it cannot be caught
        return code
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # the interpreter's final flush must not fail
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt:  # before a command's own Ctrl-C handling is in place
        print("mstrack: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: list[str] | None) -> int:
    args = _parse(argv)
    if args.command == "sweep":
        return _sweep(args)
    if args.command in cli_tools.TOOL_COMMANDS:
        return cli_tools.dispatch(args)
    try:
        scenario = _load(args)
        if args.command == "run":
            from mstrack_world.launcher import LaunchError, plan_processes

            faults = _fault_plan(args, scenario.world["nodes"], scenario.world["steps"])
            try:
                plan_processes(scenario.world["nodes"], args.nodes_per_process, args.transport)
            except LaunchError as exc:
                raise ScenarioError(str(exc)) from None
            port_taken = cli_tools.foxglove_port_problem(args)  # a refused run makes no --out
            if port_taken:
                raise ScenarioError(port_taken)
        out = _output_dir(args, args.command)
    except ScenarioError as exc:
        print(f"mstrack {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.command == "sim":
        from mstrack_world.reference_sim import simulate

        stop = _StopSignal(once=True)

        def progress(k: int, total: int) -> None:
            if k == total:  # every step is recorded: a stop must not lose the summary now
                stop.ignore_further()
            if not args.quiet and (k == total or k % max(1, total // 10) == 0):
                print(f"step {k}/{total}", file=sys.stderr, flush=True)

        previous = {s: signal.signal(s, stop) for s in STOP_SIGNALS}
        try:
            summary, arrays = simulate(scenario, progress, interruptible=True)
            where, why_not = _write_sim_record(out, scenario, summary, arrays)
        except KeyboardInterrupt:  # before the first step ended, or while summarizing
            print(f"\nmstrack sim: {stop.what()}; nothing written to {out}", file=sys.stderr)
            return EXIT_INTERRUPTED
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        if where is None:  # written nowhere, or without its params.yaml: said
            return 1
        if why_not is not None:  # the folder went away during the run, the disk is full
            print(
                f"mstrack sim: error: could not write the record into {out} ({why_not}): it "
                f"is in {where} instead (summary.json, run.npz, params.yaml)",
                file=sys.stderr,
            )
            return 1
        _print_summary(out)
        if summary.get("complete") is False:
            print(
                f"mstrack sim: {stop.what()} after step {summary['steps']} of "
                f"{scenario.world['steps']}; wrote what was recorded (complete: false)",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
        return 0
    from mstrack_world.launcher import launch

    options = cli_tools.run_options(args, out)
    problem = options if isinstance(options, str) else cli_tools.apply_domain(args)
    if problem:
        print(f"mstrack run: error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    options = replace(
        options,
        faults=faults,
        nodes_per_process=args.nodes_per_process,
        transport=args.transport,
        overwrite=args.overwrite,
    )
    code = launch(scenario, out, quiet=args.quiet, options=options)
    _print_summary(out)
    summary_path = out / "summary.json"
    if summary_path.exists():
        for node, step in rejoins_not_taken(faults, json.loads(summary_path.read_text())):
            print(
                f"mstrack run: --rejoin {node}@{step}: node {node} did not take part again "
                "before the run ended (a process started again needs seconds to come up and "
                "join); allowed: an earlier rejoin, or more steps",
                file=sys.stderr,
            )
    if options.bag and (out / "bag" / "metadata.yaml").exists():
        print(f"wrote the bag {out / 'bag'}")
    return code


def _write_sim_record(
    out: Path, scenario: Any, summary: dict[str, Any], arrays: dict[str, Any]
) -> tuple[Path | None, str | None]:
    """Write what `mstrack sim` recorded into `out` (else a rescue folder) with its
    params.yaml: (where it went, why not into `out` or None). None where, after saying why,
    if it could be written nowhere (a full disk: a traceback) or its params.yaml could not."""
    from mstrack_world.run_record import (
        PARAMETERS_FILE,
        RecordLostError,
        remove_earlier_run_files,
        write_failure,
        write_fix,
        write_parameters,
        write_run_or_rescue,
    )

    try:
        where, why_not = write_run_or_rescue(out, summary, arrays)
    except RecordLostError as exc:
        print(
            f"mstrack sim: error: the record of {summary['steps']} steps is lost: {exc}",
            file=sys.stderr,
        )
        return None, None
    try:
        write_parameters(where, scenario)  # what `mstrack report` draws the run with
    except OSError as exc:
        print(
            f"mstrack sim: error: wrote {where / 'summary.json'} and {where / 'run.npz'}, "
            f"but {write_failure(exc, where / PARAMETERS_FILE)}, which `mstrack report` draws "
            f"the run's field and obstacles from; allowed: {write_fix(exc)}, then the same "
            "command again",
            file=sys.stderr,
        )
        return None, None
    if why_not is None:  # a run's logs/ beside this record would pass for its own
        remove_earlier_run_files(out, keep=(*RUN_FILES, PARAMETERS_FILE))
    return where, why_not


class _StopSignal:
    """SIGINT and SIGTERM handler of `mstrack sim` and `mstrack sweep`: a Ctrl-C or a SIGTERM
    ends the stepping (KeyboardInterrupt), and the signal is kept for the message. With
    `once` (sim), later ones of either are ignored, so that they do not cut the writing of
    what was recorded. A SIGTERM used to kill both: the sim wrote nothing, and the sweep's
    worker processes stayed behind, waiting for ever."""

    def __init__(self, once: bool) -> None:
        self.once = once
        self.signal: signal.Signals | None = None

    def __call__(self, signum: int, frame: object) -> None:
        self.signal = signal.Signals(signum)
        if self.once:
            self.ignore_further()
        raise KeyboardInterrupt

    @staticmethod
    def ignore_further() -> None:
        """From now on neither stop signal interrupts the program."""
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)

    def what(self) -> str:
        """'interrupted' (Ctrl-C), or 'stopped by SIGTERM'."""
        return "stopped by SIGTERM" if self.signal == signal.SIGTERM else "interrupted"


def _sweep(args: argparse.Namespace) -> int:
    from mstrack_world.sweep import (
        SWEEPS,
        SweepInterruptedError,
        SweepWorkerError,
        SweepWriteError,
        plan_values,
        sweep,
    )

    try:
        if args.kind not in SWEEPS:
            raise ScenarioError(f"sweep kind {args.kind!r}: unknown; allowed: {', '.join(SWEEPS)}")
        policies = args.policy or ["paper"]
        for policy in policies:
            if policy not in POLICIES:
                raise ScenarioError(
                    f"--policy {policy!r}: unknown policy; allowed: {', '.join(POLICIES)}"
                )
        if args.jobs is not None and args.jobs < 1:
            raise ScenarioError(f"--jobs {args.jobs}: allowed: an integer >= 1")
        if args.resume and args.out is None:
            raise ScenarioError("--resume: name the folder of the interrupted sweep with --out DIR")
        overrides = _overrides(args)
        plan_values(args.kind, args.config, args.seeds, policies, overrides)
        out = _output_dir(args, "sweep")
    except ScenarioError as exc:
        print(f"mstrack sweep: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    stop = _StopSignal(once=False)
    previous = signal.signal(signal.SIGTERM, stop)  # Ctrl-C: Python's KeyboardInterrupt
    try:
        sweep(
            args.kind,
            args.config,
            args.seeds,
            policies,
            out,
            args.jobs,
            overrides,
            not args.quiet,
            args.resume,
        )
    except ScenarioError as exc:  # too little space on the disk of --out: nothing ran
        print(f"mstrack sweep: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (SweepInterruptedError, SweepWorkerError, SweepWriteError, KeyboardInterrupt) as exc:
        # KeyboardInterrupt: a Ctrl-C while the files are written; a SIGTERM to the whole
        # process group ends the workers too, which may come first (SweepWorkerError)
        failed = isinstance(exc, SweepWriteError) or (
            isinstance(exc, SweepWorkerError) and stop.signal is None
        )
        what = str(exc) if failed else stop.what()
        if isinstance(exc, SweepWriteError):
            what = f"error: {what}"
        if not failed and not isinstance(exc, KeyboardInterrupt):
            what += f" after {exc.done} of {exc.total} runs"
        held = recorded_run_files(out, SWEEP_FILES)
        kept = f" (the {', '.join(held)} it held before unchanged)" if held else ""
        ended = len(read_partial(out / PARTIAL_FILE))
        again = "the same command with " + ("--resume" if args.out else f"--out {out} --resume")
        if isinstance(exc, SweepWriteError):
            again = f"{exc.fix}, then {again}"
        tail = (
            f"; the {ended} runs that ended are kept in {out / PARTIAL_FILE}: {again} runs "
            "only the others"
            if ended
            else ""
        )
        print(
            f"\nmstrack sweep: {what}; {', '.join(SWEEP_FILES)} not written to {out}{kept}{tail}",
            file=sys.stderr,
        )
        return EXIT_FAILED if failed else EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous)
    if args.quiet:  # where it went (without --out, runs/sweep-<kind>-K), as `sim --quiet` says
        print(f"wrote {', '.join(str(out / name) for name in SWEEP_FILES)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
