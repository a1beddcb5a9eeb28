"""`make bench`: throughput and footprint figures, written to bench/results.json and printed.

Sections (each a function in `SECTIONS` returning a dict of figures with the machine
state at the time; add a section by appending one):
- sim: reference-simulator node-steps per second, 100 nodes, 1000 steps, best of repeats
  (wall time of the stepping, and per CPU second of the process, which a shared machine's
  load disturbs much less), with a cProfile of a shorter run saying where the time goes;
- sim_batch: seeds stepped side by side (`reference_sim.simulate_batch`, as sweeps run
  them): node-steps per second of 1, 5 and 20 seeds of the 100-node scene and of the
  scenario itself;
- crowd: the density sweep's costliest batch (20 seeds of its densest scene, `all-active`,
  40 steps): node-steps per second;
- grid_work: the grid measurement update's point-sensor likelihood terms per node-step on
  the 100-node scene, numpy's time per term, and the rate that arithmetic alone allows;
- run: `mstrack run` lockstep steps per second with 10 and with 30 sensor processes, the
  time from start to all nodes ready with 30, the resident memory (VmRSS) of every sensor
  process sampled during the run, and the CPU seconds the processes used per step;
- sweep: wall time of one sweep (`noise`, policy paper) at 20 seeds on all cores;
- scale: 100 sensor nodes through `mstrack run` (`bench_scale.measure_many_nodes`).
Every figure carries the core count and the load average when it was measured: the machine
may be shared, and a loaded machine gives lower figures.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

CONFIG = "config/point_target.yaml"
TARGETS = {
    "sim_node_steps_per_s": 1_000_000,
    "run_steps_per_s_10": 50,
    "run_steps_per_s_30": 10,
    "rss_mb_per_sensor": 120,
}
# 100 nodes: a 10 x 10 grid 25 m apart in a 250 m field (the scenario's spacing and radii)
SIM_100 = {
    "nodes": 100,
    "layout_columns": 10,
    "field": [0.0, 0.0, 250.0, 250.0],
    "target_start": [125.0, 125.0],
}


def machine() -> dict[str, Any]:
    """Cores and the 1-minute load average now."""
    return {"cores": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2)}


def bench_sim(repeats: int = 3, steps: int = 1000) -> dict[str, Any]:
    """Best-of-`repeats` node-steps/s of the reference simulator on 100 nodes (one core)."""
    from mstrack_world.reference_sim import simulate
    from mstrack_world.scenario import load_scenario

    scenario = load_scenario(CONFIG, {**SIM_100, "steps": steps})
    rates, cpu_rates, loads = [], [], []
    for _ in range(repeats):
        loads.append(round(os.getloadavg()[0], 2))
        cpu0 = time.process_time()
        summary, _ = simulate(scenario)
        cpu = time.process_time() - cpu0  # includes the summary (bound, NEES): a lower bound
        rates.append(summary["steps_per_s"] * summary["nodes"])
        cpu_rates.append(summary["steps"] * summary["nodes"] / cpu)
    profile = cProfile.Profile()
    short = load_scenario(CONFIG, {**SIM_100, "steps": 100})
    profile.enable()
    simulate(short)
    profile.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profile, stream=stream)
    total = sum(v[2] for v in stats.stats.values())  # type: ignore[attr-defined]
    top = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)[:8]  # type: ignore[attr-defined]
    where = [
        f"{Path(f).name}:{line} {name} {100.0 * v[2] / total:.0f}% self"
        for (f, line, name), v in top
    ]
    best = max(rates)
    stages = profile_stages(stats, best)
    calls = stats.total_calls  # type: ignore[attr-defined]
    # 1M node-steps/s on 100 nodes leaves 100 us a step: compare with the calls a step makes
    stages.append(
        f"{calls / short.world['steps']:,.0f} Python function calls a step "
        f"({1e6 * total / calls:.2f} us each on average, profiled)"
    )
    return {
        "node_steps_per_s": round(best, 1),
        "node_steps_per_cpu_s": round(max(cpu_rates), 1),
        "all_repeats": [round(r, 1) for r in rates],
        "all_repeats_per_cpu_s": [round(r, 1) for r in cpu_rates],
        "load_average_at_repeats": loads,
        "target": TARGETS["sim_node_steps_per_s"],
        "met": best >= TARGETS["sim_node_steps_per_s"],
        "profile_top_self_time": where,
        "profile_stages": stages,
        **machine(),
    }


# the stages of a simulator step, by the function that does each (cumulative time)
PROFILE_STAGES = {
    "measurement update": "fuse_measurements",
    "motion planner": "best_step",
    "prediction": "_predictions_and_donor",
    "neighbour reports": "neighbours_from_reports",
    "outlier test": "_residual_outlier",
    "observations": "observe",
    "world advance and recording": "_record",
    "bound, NEES and metrics": "summarize",
}


def profile_stages(stats: pstats.Stats, rate: float) -> list[str]:
    """Share of the profiled run's time in each stage of PROFILE_STAGES, and the rate the
    simulator could reach at most if that stage took no time at all (`rate` / (1 - share))."""
    table = stats.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in table.values())
    out = []
    for stage, func in PROFILE_STAGES.items():
        cum = sum(v[3] for (_, _, name), v in table.items() if name == func)
        if cum == 0.0:
            continue
        share = min(cum / total, 0.999)
        out.append(
            f"{stage} ({func}) {100.0 * share:.0f}% of the time: without it at most "
            f"{rate / (1.0 - share):,.0f} node-steps/s"
        )
    return out


BATCHED_COPIES = 64  # the largest call's rows repeated: numpy's per-call overhead amortized


def bench_grid_work(steps: int = 200) -> dict[str, Any]:
    """The grid measurement update's arithmetic on the 100-node scene: the point-sensor
    likelihood terms it adds per node-step (counted with `loglik_sensors`, the terms
    `grid_loglik` computes), numpy's time per term on the run's largest call, and the rate
    the simulator could reach at most if nothing but those terms took any time (CPU time
    of that call as it was, and with its rows repeated so that numpy's call overhead is
    spread over more terms; the ceiling takes the faster of the two)."""
    from unittest import mock

    import numpy as np

    from mstrack_node.core import estimation
    from mstrack_world.reference_sim import simulate
    from mstrack_world.scenario import load_scenario

    real = estimation.grid_loglik
    seen = {"calls": 0, "rows": 0, "terms": 0, "largest": 0}
    largest: dict[str, Any] = {}  # the arguments of the call with the most terms

    def counting(px, py, readings, a, sensing_radius, kind="strict", *rest, **kw):
        used = estimation.loglik_sensors(px, py, readings, sensing_radius, kind)
        terms = int(used.sum()) * px.shape[1]
        seen["calls"] += 1
        seen["rows"] += px.shape[0]
        seen["terms"] += terms
        if terms > seen["largest"]:
            seen["largest"] = terms
            largest.update(args=(px, py, readings, a, sensing_radius, kind, *rest), kw=kw)
        return real(px, py, readings, a, sensing_radius, kind, *rest, **kw)

    scenario = load_scenario(CONFIG, {**SIM_100, "steps": steps})
    with mock.patch.object(estimation, "grid_loglik", counting):
        summary, _ = simulate(scenario)
    node_steps = summary["steps"] * summary["nodes"]
    (px, py, readings, *rest), kw = largest["args"], largest["kw"]

    def ns_per_term(copies: int) -> float:
        """numpy's time per term of the largest call with its rows repeated `copies` times."""
        rows = np.tile(np.arange(px.shape[0]), copies)
        args = (px[rows], py[rows], readings.take(rows), *rest[:3])
        extra = [np.asarray(x)[rows] if np.ndim(x) else x for x in rest[3:]]
        kws = {k: np.asarray(v)[rows] if np.ndim(v) else v for k, v in kw.items()}
        call = lambda: real(*args, *extra, **kws)  # noqa: E731
        best = min(timeit.repeat(call, timer=time.process_time, number=3, repeat=5)) / 3
        return 1e9 * best / (copies * seen["largest"])

    in_run, batched = ns_per_term(1), ns_per_term(BATCHED_COPIES)
    per_node_step = seen["terms"] / node_steps
    target = TARGETS["sim_node_steps_per_s"]
    return {
        "steps": steps,
        "nodes": summary["nodes"],
        "grid_loglik_calls_per_step": round(seen["calls"] / summary["steps"], 2),
        "grid_rows_per_node_step": round(seen["rows"] / node_steps, 4),
        "terms_per_node_step": round(per_node_step, 1),
        "largest_call_terms": seen["largest"],
        "numpy_ns_per_term_in_run": round(in_run, 2),
        "numpy_ns_per_term_batched": round(batched, 2),
        "batched_copies": BATCHED_COPIES,
        "ceiling_node_steps_per_s": round(1e9 / (per_node_step * min(in_run, batched))),
        "ns_per_term_for_target": round(1e9 / target / per_node_step, 2),
        **machine(),
    }


def bench_batch(seeds: tuple[int, ...] = (1, 5, 20), steps: int = 200) -> dict[str, Any]:
    """Seeds stepped side by side (`simulate_batch`, as sweeps and `make results` run
    them), one process: node-steps per second and per CPU second of 1, 5 and 20 seeds of
    the 100-node scene and of config/point_target.yaml (25 nodes, the sweeps' scene)."""
    from mstrack_world.scenario import load_scenario

    out = []
    for scene, overrides in (("100 nodes", SIM_100), ("point_target", {})):
        for count in seeds:
            scenarios = [
                load_scenario(CONFIG, {**overrides, "steps": steps, "seed": seed})
                for seed in range(1, count + 1)
            ]
            out.append({"scene": scene, "seeds": count, "steps": steps, **_side_by_side(scenarios)})
    return {"batches": out, **machine()}


def _side_by_side(scenarios: list[Any]) -> dict[str, Any]:
    """Step `scenarios` as one batch (`simulate_batch`): nodes per run, the batch's stepping
    wall time, node-steps per second of it and per CPU second, and the load at the start."""
    from mstrack_world.reference_sim import simulate_batch

    load = round(os.getloadavg()[0], 2)
    cpu0 = time.process_time()
    runs = simulate_batch(scenarios)
    cpu = time.process_time() - cpu0  # includes the summaries (bound, NEES)
    node_steps = sum(summary["nodes"] * summary["steps"] for summary, _ in runs)
    wall = runs[0][0]["wall_s"]  # the whole batch's
    return {
        "nodes_per_run": runs[0][0]["nodes"],
        "wall_s": round(wall, 3),
        "node_steps_per_s": round(node_steps / wall, 1),
        "node_steps_per_cpu_s": round(node_steps / cpu, 1),
        "load_average_at_start": load,
    }


def bench_crowd(seeds: int = 20, steps: int = 40) -> dict[str, Any]:
    """The density sweep's costliest batch, stepped as `make results` steps it: `seeds`
    runs of its densest scene (the last `sweep.density_values` value) under `all-active`,
    whose nodes gather round the target and hear about every other node."""
    from mstrack_world.scenario import load_scenario
    from mstrack_world.sweep import density_values

    densest = density_values(load_scenario(CONFIG))[-1].overrides
    policy = "all-active"
    scenarios = [
        load_scenario(CONFIG, {**densest, "policy": policy, "steps": steps, "seed": seed})
        for seed in range(1, seeds + 1)
    ]
    figures = _side_by_side(scenarios)
    return {"seeds": seeds, "steps": steps, "policy": policy, **figures, **machine()}


def _sensor_pids(marker: str) -> list[int]:
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmd and ("sensor_node" in cmd or "world_node" in cmd):
            pids.append(int(entry.name))
    return pids


def _read_status(pid: int) -> tuple[str, float] | None:
    try:
        text = Path(f"/proc/{pid}/status").read_text()
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return ("sensor" if "sensor_node" in cmd else "world"), float(line.split()[1]) / 1024
    return None


def _cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_once(nodes: int, steps: int, extra: list[str]) -> dict[str, Any]:
    """One `mstrack run`: its steps/s, the time to all nodes ready, RSS and CPU samples."""
    with tempfile.TemporaryDirectory(prefix="mstrack-bench-") as tmp:
        out = Path(tmp) / "run"
        env = dict(os.environ)
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        env.setdefault("ROS_DOMAIN_ID", str(141 + os.getpid() % 20))
        cmd = [
            sys.executable,
            "-m",
            "mstrack_world.cli",
            "run",
            CONFIG,
            "--nodes",
            str(nodes),
            "--steps",
            str(steps),
            "--out",
            str(out),
            "--quiet",
            *extra,
        ]
        load = round(os.getloadavg()[0], 2)
        start = time.monotonic()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        rss: dict[int, float] = {}
        cpu: dict[int, float] = {}
        ready_s: list[float] = []
        cpu_at_ready: dict[int, float] = {}
        stop = threading.Event()

        def sample() -> None:
            log = out / "logs" / "world.log"
            while not stop.is_set():
                for pid in _sensor_pids(str(out)):
                    st = _read_status(pid)
                    if st is not None and st[0] == "sensor":
                        rss[pid] = max(rss.get(pid, 0.0), st[1])
                    c = _cpu_seconds(pid)
                    if c is not None:
                        cpu[pid] = c
                if not ready_s and log.exists() and "nodes ready" in log.read_text():
                    ready_s.append(time.monotonic() - start)
                    cpu_at_ready.update(cpu)
                stop.wait(0.25)

        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        _, err = proc.communicate(timeout=3600)
        stop.set()
        thread.join()
        summary_path = out / "summary.json"
        if proc.returncode != 0 or not summary_path.exists():
            raise RuntimeError(f"mstrack run failed ({proc.returncode}): {err.decode()[-500:]}")
        summary = json.loads(summary_path.read_text())
    values = sorted(rss.values())
    return {
        "steps_per_s": summary["steps_per_s"],
        "complete": summary.get("complete"),
        "failed_nodes": summary.get("failed_nodes"),
        "ready_s": round(ready_s[0], 2) if ready_s else None,
        "rss_mb_mean": round(sum(values) / len(values), 1) if values else None,
        "rss_mb_max": round(values[-1], 1) if values else None,
        "rss_samples": len(values),
        # CPU of the stepping only: what every process used after all were ready
        "cpu_s_per_step_all_processes": round(
            sum(cpu[p] - cpu_at_ready.get(p, 0.0) for p in cpu) / steps, 4
        )
        if cpu_at_ready
        else None,
        "cpu_s_startup_all_processes": round(sum(cpu_at_ready.values()), 2)
        if cpu_at_ready
        else None,
        "load_average_at_start": load,
    }


def bench_run(repeats: int = 2) -> dict[str, Any]:
    """`mstrack run` with 10 and 30 sensor processes, best of `repeats` each."""
    out: dict[str, Any] = {}
    # viewer topics off, the switch issue 4 provides for benchmarks (they cost about 25 %)
    runs = ((10, 200, ["--no-viz"]), (30, 100, ["--no-viz", "--set", "layout_spacing=20"]))
    for nodes, steps, extra in runs:
        tries = [run_once(nodes, steps, extra) for _ in range(repeats)]
        best = max(tries, key=lambda r: r["steps_per_s"] or 0.0)
        key = f"steps_per_s_{nodes}"
        out[f"processes_{nodes}"] = {
            **best,
            "all_steps_per_s": [t["steps_per_s"] for t in tries],
            "target_steps_per_s": TARGETS[f"run_{key}"],
            "met": (best["steps_per_s"] or 0.0) >= TARGETS[f"run_{key}"],
        }
    thirty = out["processes_30"]
    out["ready_s_30"] = thirty["ready_s"]
    rss = max(out[k]["rss_mb_max"] or 0.0 for k in ("processes_10", "processes_30"))
    out["rss_mb_per_sensor_max"] = rss
    out["rss_met"] = rss <= TARGETS["rss_mb_per_sensor"]
    cores = os.cpu_count() or 1
    notes = []
    for k in ("processes_10", "processes_30"):
        r = out[k]
        cpu = r["cpu_s_per_step_all_processes"]
        if cpu and r["steps_per_s"]:
            notes.append(
                f"{k}: the processes used about {cpu * 1000:.0f} ms of CPU per step (from all "
                f"ready to exit, so shutdown and the world's summary included); {cores} cores "
                f"then allow roughly {cores / cpu:.0f} steps/s when CPU-bound, measured "
                f"{r['steps_per_s']:.1f}"
            )
    out["notes"] = notes
    out.update(machine())
    return out


def bench_sweep(seeds: int = 20) -> dict[str, Any]:
    """Wall time of `mstrack sweep noise CONFIG --seeds 20` (policy paper) on all cores."""
    from mstrack_world.sweep import sweep

    load = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(prefix="mstrack-bench-sweep-") as tmp:
        start = time.monotonic()
        sweep("noise", CONFIG, seeds, ["paper"], Path(tmp), None, progress=False)
        wall = time.monotonic() - start
    return {
        "sweep": "noise",
        "seeds": seeds,
        "runs": 5 * seeds,
        "workers": os.cpu_count(),
        "wall_s": round(wall, 1),
        "load_average_at_start": load,
        **machine(),
    }


def bench_scale() -> dict[str, Any]:
    """100 sensor nodes through `mstrack run` (the reliability branch's
    `bench_scale.measure_many_nodes`, nodes per process chosen by the launcher)."""
    from mstrack_world.bench_scale import measure_many_nodes

    return {**measure_many_nodes(100, 100), **machine()}


SECTIONS: list[tuple[str, Callable[[], dict[str, Any]]]] = [
    ("sim", bench_sim),
    ("sim_batch", bench_batch),
    ("crowd", bench_crowd),
    ("grid_work", bench_grid_work),
    ("run", bench_run),
    ("sweep", bench_sweep),
    ("scale", bench_scale),
]


def print_table(results: dict[str, Any]) -> None:
    """The human-readable table of bench/results.json."""
    rows = []
    s = results.get("sim")
    if s:
        rows.append(
            (
                "sim node-steps/s (100 nodes, 1000 steps)",
                f"{s['node_steps_per_s']:,.0f}",
                f">= {s['target']:,}",
                s["met"],
                s["cores"],
                s["load_average_at_repeats"],
            )
        )
        rows.append(
            (
                "sim node-steps per CPU second (same runs)",
                f"{s['node_steps_per_cpu_s']:,.0f}",
                f">= {s['target']:,}",
                s["node_steps_per_cpu_s"] >= s["target"],
                s["cores"],
                "",
            )
        )
    r = results.get("run")
    if r:
        for n in (10, 30):
            p = r[f"processes_{n}"]
            rows.append(
                (
                    f"run steps/s, {n} sensor processes",
                    p["steps_per_s"],
                    f">= {p['target_steps_per_s']}",
                    p["met"],
                    r["cores"],
                    p["load_average_at_start"],
                )
            )
        rows.append(
            (
                "run: start to all ready, 30 processes (s)",
                r["ready_s_30"],
                "",
                "",
                r["cores"],
                r["processes_30"]["load_average_at_start"],
            )
        )
        rows.append(
            (
                "RSS per sensor process, max (MB)",
                r["rss_mb_per_sensor_max"],
                "<= 120",
                r["rss_met"],
                r["cores"],
                r["load_average_1min"],
            )
        )
    w = results.get("sweep")
    if w:
        rows.append(
            (
                f"sweep noise, {w['seeds']} seeds, {w['runs']} runs (s)",
                w["wall_s"],
                "",
                "",
                w["cores"],
                w["load_average_at_start"],
            )
        )
    width = max((len(x[0]) for x in rows), default=0)
    if rows:
        print(f"{'figure':<{width}}  {'value':>12}  {'target':>12}  {'met':>5}  cores  load")
    for name, value, target, met, cores, load in rows:
        print(f"{name:<{width}}  {value!s:>12}  {target:>12}  {met!s:>5}  {cores:>5}  {load}")
    sc = results.get("scale")
    if sc:
        print(f"  scale: {json.dumps(sc)}")
    g = results.get("grid_work")
    if g:
        print(
            f"  grid_work: {g['terms_per_node_step']:,.0f} point-sensor likelihood terms per "
            f"node-step ({g['nodes']} nodes, {g['steps']} steps); numpy: "
            f"{g['numpy_ns_per_term_in_run']} ns a term in the run's largest call, "
            f"{g['numpy_ns_per_term_batched']} ns with its rows x {g['batched_copies']}: at most "
            f"{g['ceiling_node_steps_per_s']:,} node-steps/s if nothing else took time; "
            f"1,000,000 needs {g['ns_per_term_for_target']} ns a term"
        )
    for b in results.get("sim_batch", {}).get("batches", []):
        print(
            f"  sim_batch: {b['seeds']} x {b['scene']} ({b['nodes_per_run']} nodes) side by "
            f"side: {b['node_steps_per_s']:,.0f} node-steps/s, "
            f"{b['node_steps_per_cpu_s']:,.0f} per CPU s (load {b['load_average_at_start']})"
        )
    c = results.get("crowd")
    if c:
        print(
            f"  crowd: {c['seeds']} x {c['nodes_per_run']} nodes, {c['policy']}, {c['steps']} "
            f"steps side by side: {c['wall_s']} s, {c['node_steps_per_s']:,.0f} node-steps/s, "
            f"{c['node_steps_per_cpu_s']:,.0f} per CPU s (load {c['load_average_at_start']})"
        )
    for key in ("sim", "run"):
        part = results.get(key, {})
        notes = part.get("notes", []) + part.get("profile_top_self_time", [])
        for note in notes + part.get("profile_stages", []):
            print(f"  {key}: {note}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m mstrack_world.bench` (`make bench`)."""
    ap = argparse.ArgumentParser(prog="mstrack-bench", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("bench/results.json"))
    ap.add_argument("--only", nargs="+", choices=[n for n, _ in SECTIONS])
    args = ap.parse_args(argv)
    results: dict[str, Any] = {"machine_at_start": machine()}
    if args.out.exists():  # keep sections not re-run
        results.update(json.loads(args.out.read_text()))
    for name, fn in SECTIONS:
        if args.only and name not in args.only:
            continue
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        results[name] = fn()
    results["machine_at_end"] = machine()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print_table(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
