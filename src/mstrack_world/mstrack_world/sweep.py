"""`mstrack sweep`: the paper's experiments (Section V, Fig. 3-5) in the reference simulator.

A sweep runs a scenario for every value of one swept quantity, every policy and seeds
1..N, and reports, per value and policy, the mean over seeds and its 95% confidence
interval (Student t with N-1 degrees of freedom) of each measure: the paper's four (number
of active nodes, distance moved, det P, estimation error) and `rmse_over_pcrlb`.

The swept quantities are scenario overrides (`SWEEPS`), so any scenario file can be swept,
a point-target one as well as a later gas-source one (a kind that only makes sense for
sources is one more entry of `SWEEPS`); a run is the reference simulator's run of the
scenario with the overrides, the seed and the policy, so every number comes from the same
code as `mstrack sim`. Runs are independent tasks; the seeds of one value and policy are
stepped side by side in batches (`reference_sim.simulate_batch`, whose runs have the
numbers they have alone), and the batches are spread over J worker processes; each task's
numbers depend only on its scenario and seed, and the rows are sorted before they are
written, so the same seeds give the same files whatever J is.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import t as student_t

from mstrack_world.run_record import (
    PARTIAL_FILE,
    SWEEP_FILES,
    naming_file,
    read_partial,
    write_failure,
    write_fix,
)
from mstrack_world.scenario import (
    WORLD_PARAMETERS,
    Scenario,
    ScenarioError,
    load_run_scenario,
    load_scenario,
)

MEASURES: tuple[tuple[str, str], ...] = (
    ("active_nodes_mean", "active nodes (mean per step)"),
    ("distance_m", "distance moved, all nodes (m)"),
    ("mean_det_p", "det P of the network estimate (m^4)"),
    ("rmse_m", "estimation error, RMSE (m)"),
    ("rmse_over_pcrlb", "RMSE / PCRLB"),
)
EXTRA = ("coverage", "connected", "nees_mean", "tracked")
# a gas-source run's own figures (README, "Emission source"), in its sweep's files too
SOURCE_EXTRA = ("source_error_m", "visible")
# a run among obstacles: whether its nodes kept out of them (README, "Metrics")
OBSTACLE_EXTRA = ("collisions", "min_clearance_m")
# runs a worker steps together: stepping 20 seeds of config/point_target.yaml at once takes
# half the CPU time of stepping them one by one (README, "Performance")
BATCH_RUNS = 20
# the largest seed a run takes (world.seed's range): seeds 1..N need N at most this
LARGEST_SEED = int(next(spec.high for spec in WORLD_PARAMETERS if spec.name == "seed"))
# what a sweep holds of each run until its files are written: its task, its key and its
# measures (measured: 0.9-1.2 KiB a run of config/point_target.yaml, 100,000 seeds)
SWEEP_BYTES_PER_RUN = 2048


@dataclass(frozen=True)
class SweepValue:
    """One point of a sweep: the x value plotted and the scenario overrides that make it."""

    x: float
    overrides: dict[str, Any]


def noise_values(base: Scenario) -> list[SweepValue]:
    """Fig. 3: sensing-noise variance |v| on a log grid 0.01 .. 1 (amplitude units^2).

    With a = 100 the amplitude at the edge of the 25 m sensing range is 4, so the noise sd
    goes from 0.1 (2.5 % of the weakest signal) to 1 (25 %); the paper gives no numbers.
    """
    del base
    return [SweepValue(v, {"noise_var": v}) for v in (0.01, 0.0316, 0.1, 0.316, 1.0)]


def speed_values(base: Scenario) -> list[SweepValue]:
    """Fig. 4: target-to-node speed ratio 0.1 .. 10 on a log grid, the node speed limit
    kept at the scenario's (3 m/s) and the target speed varied (0.3 .. 30 m/s)."""
    node_speed = base.shared["max_speed"]
    ratios = (0.1, 0.316, 1.0, 3.16, 10.0)
    return [SweepValue(r, {"target_speed": r * node_speed}) for r in ratios]


def density_values(base: Scenario) -> list[SweepValue]:
    """Fig. 5: node density (nodes per m^2), a grid of nodes with spacing s = shorter field
    side / c over the whole field: c nodes along the shorter side and round(longer side / s)
    along the longer (c x c on a square field), cell-centred, the margins of the longer
    side between s / 4 and 3 s / 4; c starts where the grid is connected (s <= r_c)."""
    f = base.shared["field"]
    width, height = f[2] - f[0], f[3] - f[1]
    side = min(width, height)
    area = width * height
    first = math.ceil(side / base.shared["comm_radius"] - 1e-9)
    out = []
    for c in sorted({max(first, 2), first + 1, first + 2, first + 4, first + 6}):
        s = side / c
        columns, rows = _grid_counts(width, s, c), _grid_counts(height, s, c)
        out.append(
            SweepValue(
                columns * rows / area,
                {
                    "nodes": columns * rows,
                    "layout": "grid",
                    "positions": [],  # a scenario's own layout 'positions' (the grid refuses it)
                    "layout_spacing": s,
                    "layout_columns": columns,
                    "layout_origin": [
                        _grid_start(f[0], width, s, columns),
                        _grid_start(f[1], height, s, rows),
                    ],
                },
            )
        )
    return out


def _grid_counts(length: float, spacing: float, shorter: int) -> int:
    """Nodes along a field side of `length` at `spacing`: `shorter` on the shorter side (the
    one spacing was made from), else the nearest whole number of spacings."""
    return max(shorter, math.floor(length / spacing + 0.5))


def _grid_start(low: float, length: float, spacing: float, count: int) -> float:
    """The first node of `count` nodes `spacing` apart centred on a side from `low` of
    `length` (half a spacing in when they fill it, as on the shorter side)."""
    margin = (length - count * spacing) / 2.0
    return low + spacing / 2.0 + (margin if abs(margin) > 1e-9 * length else 0.0)


SWEEPS: dict[str, tuple[str, Callable[[Scenario], list[SweepValue]]]] = {
    "noise": ("sensing-noise variance |v|", noise_values),
    "speed": ("target-to-node speed ratio", speed_values),
    "density": ("node density (nodes per m^2)", density_values),
}


def mean_ci(values: Iterable[float], confidence: float = 0.95) -> tuple[float, float, float, int]:
    """(mean, lower, upper, n) of the finite values: mean +- t_{(1+c)/2, n-1} s / sqrt(n),
    s the sample standard deviation; one value has no interval (lower and upper NaN: a
    single seed says nothing about the spread)."""
    x = np.array([v for v in values if v is not None and np.isfinite(v)], float)
    n = x.size
    if n == 0:
        return float("nan"), float("nan"), float("nan"), 0
    m = float(x.mean())
    if n == 1:
        return m, float("nan"), float("nan"), 1
    half = float(student_t.ppf(0.5 + confidence / 2.0, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return m, m - half, m + half, n


@dataclass(frozen=True)
class Task:
    """One run of a sweep."""

    index: int
    config: str
    overrides: dict[str, Any]
    value: int  # index into the sweep's values
    policy: str
    seed: int


def run_tasks(tasks: list[Task]) -> list[tuple[int, dict[str, Any]]]:
    """Simulate tasks of one value and policy side by side (`simulate_batch`); returns
    (index, the summary's measures) of each."""
    from mstrack_world.reference_sim import simulate_batch

    scenarios = [
        load_run_scenario(t.config, {**t.overrides, "seed": t.seed, "policy": t.policy})
        for t in tasks
    ]
    keys = [k for k, _ in MEASURES] + list(EXTRA) + list(SOURCE_EXTRA)
    # collisions is in every summary (0 without obstacles): only a run among them has it here
    keys_of = [
        keys + list(OBSTACLE_EXTRA) if sc.world["obstacles"].strip() else keys for sc in scenarios
    ]
    return [
        (t.index, {k: summary[k] for k in run_keys if k in summary})
        for t, run_keys, (summary, _) in zip(tasks, keys_of, simulate_batch(scenarios), strict=True)
    ]


def task_batches(tasks: list[Task], jobs: int, largest: int = BATCH_RUNS) -> list[list[Task]]:
    """The tasks cut into batches of the same value and policy, at most `largest` runs
    each and small enough that every worker gets about four of them; the costliest first
    (runs x steps x nodes^2: a node step costs more with more neighbours), so that the
    workers end together. Runs with obstacles or an emission source run one by one:
    batching them was slower (3 source runs of 15 steps: 14.8 s side by side, 12.2 s
    alone; 5 obstacle runs of 100 steps: 5.4 s and 5.0 s)."""
    size = max(1, min(largest, math.ceil(len(tasks) / (4 * max(jobs, 1)))))
    groups: dict[tuple[int, str], list[Task]] = {}
    for t in tasks:
        groups.setdefault((t.value, t.policy), []).append(t)
    batches: list[tuple[float, list[Task]]] = []
    for group in groups.values():
        t = group[0]
        sc = load_scenario(t.config, {**t.overrides, "seed": t.seed, "policy": t.policy})
        alone = sc.tracker.target_kind != "point" or bool(sc.world["obstacles"].strip())
        step = 1 if alone else size
        unit = float(sc.world["steps"] * sc.world["nodes"] ** 2)
        batches += [
            (-unit * len(b), b) for b in (group[i : i + step] for i in range(0, len(group), step))
        ]
    return [b for _, b in sorted(batches, key=lambda cb: cb[0])]


def available_memory() -> int | None:
    """Bytes of memory a process can still take without swapping (MemAvailable of
    /proc/meminfo, else the free physical pages), or None where neither is known."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def check_seed_range(option: str, last_seed: int, allowed: str) -> None:
    """ScenarioError naming `option` (and what is `allowed`) if its runs' seeds, the highest
    `last_seed`, go beyond LARGEST_SEED."""
    if last_seed > LARGEST_SEED:
        raise ScenarioError(
            f"{option}: its runs' seeds would go up to {last_seed}, beyond the largest seed "
            f"a run takes, {LARGEST_SEED} (world.seed); allowed: {allowed}"
        )


def check_seed_memory(
    option: str, runs: int, runs_per_seed: int, bytes_per_run: int, what: str
) -> None:
    """ScenarioError naming `option` if its `runs` runs (`what` they are), at
    `bytes_per_run` each until their results are written, need more memory than is
    available; the message gives the most seeds that fit."""
    free = available_memory()
    need = runs * bytes_per_run
    if free is not None and need > free:
        gib = 2.0**30
        raise ScenarioError(
            f"{option}: {runs} runs ({what}) need about {need / gib:.3g} GiB of memory until "
            f"their results are written ({bytes_per_run} bytes a run), more than the "
            f"{free / gib:.3g} GiB available now; allowed: at most "
            f"{free // (runs_per_seed * bytes_per_run)} here"
        )


# what a sweep writes besides its runs' lines and rows: sweep.png (measured 100 KB) and
# sweep.csv (about 0.4 KB a value and policy)
SWEEP_FIXED_BYTES = 2**20
FLOAT_TEXT = 24  # the longest text of a float in its files: repr(-1.2345678901234567e-300)


def sweep_disk_bytes(keys: list[str], tasks: list[Task]) -> int:
    """An upper bound of the disk space the runs of `tasks` (their PARTIAL_FILE `keys`)
    take until the sweep's files are written: each run's line in PARTIAL_FILE (its key and
    every measure a run may have, each the longest float) and its row of runs.csv, which
    stand on the disk together at the end, and SWEEP_FIXED_BYTES."""
    names = [k for k, _ in MEASURES] + [*EXTRA, *SOURCE_EXTRA, *OBSTACLE_EXTRA]
    measures = sum(len(json.dumps(name)) + 2 + FLOAT_TEXT for name in names)
    row = len(names) * (FLOAT_TEXT + 1)
    lines = sum(len(k) + len(t.policy) + FLOAT_TEXT + 60 for k, t in zip(keys, tasks, strict=True))
    return lines + len(tasks) * (measures + row) + SWEEP_FIXED_BYTES


def check_sweep_disk(out: Path, keys: list[str], tasks: list[Task]) -> None:
    """ScenarioError if the disk of `out` has less free space than `sweep_disk_bytes`: the
    sweep would end on a full disk (its runs written until then kept)."""
    need, free = sweep_disk_bytes(keys, tasks), shutil.disk_usage(out).free
    if need > free:
        mib = 2.0**20
        raise ScenarioError(
            f"--out {out}: its {len(tasks)} runs need up to {need / mib:.1f} MiB on its disk "
            f"until the sweep's files are written, more than the {free / mib:.1f} MiB free "
            "there; allowed: free space on that disk, another --out, or fewer --seeds"
        )


def plan_values(
    kind: str,
    config: str,
    seeds: int,
    policies: list[str],
    overrides: dict[str, Any] | None = None,
) -> list[SweepValue]:
    """The values of a sweep, with every check `plan_tasks` makes, without its tasks."""
    if kind not in SWEEPS:
        raise ScenarioError(f"sweep kind {kind!r}: unknown; allowed: {', '.join(SWEEPS)}")
    if seeds < 1:
        raise ScenarioError(f"--seeds {seeds}: allowed: an integer >= 1")
    twice = sorted({p for p in policies if policies.count(p) > 1})
    if twice:
        # each of its runs would count twice in the mean and the interval over the seeds
        raise ScenarioError(
            f"--policy {' '.join(policies)}: {', '.join(twice)} given more than once; "
            "allowed: each policy once"
        )
    base = load_scenario(config, overrides)
    renamed = [p for p in policies if p != "static"]
    if not base.shared["mobile"] and renamed:
        # each run says `static`, and sweep.csv would label them paper, greedy, ...
        raise ScenarioError(
            f"/**.mobile: false makes every policy static (nobody moves), so the runs of "
            f"{', '.join(renamed)} would be static runs under another name; allowed: "
            "--policy static, or mobile true"
        )
    values = SWEEPS[kind][1](base)
    swept = sorted({key for value in values for key in value.overrides})
    for key in overrides or {}:
        if key in swept:
            raise ScenarioError(
                f"--set {key}: the {kind} sweep varies the {SWEEPS[kind][0]} and sets "
                f"{', '.join(swept)} itself; allowed: --set of any other parameter"
            )
        if key in ("seed", "policy"):
            own = "--seeds N (seeds 1..N)" if key == "seed" else "--policy P ..."
            raise ScenarioError(
                f"--set {key}: a sweep sets the {key} of each run itself; allowed: {own}"
            )
    for value in values:
        for policy in policies:
            try:  # validates before running
                load_scenario(config, {**(overrides or {}), **value.overrides, "policy": policy})
            except ScenarioError as exc:
                sets = ", ".join(f"{k}={v}" for k, v in value.overrides.items())
                raise ScenarioError(
                    f"{kind} sweep, value {value.x:g} ({sets}), policy {policy}: {exc}"
                ) from None
    # a count beyond these used to be taken: the tasks filled the memory (3e9 seeds: a
    # MemoryError after 104 s under a 3 GB limit) before any run or any word
    per_seed = len(values) * len(policies)
    check_seed_range(f"--seeds {seeds}", seeds, f"at most {LARGEST_SEED}")
    check_seed_memory(
        f"--seeds {seeds}",
        per_seed * seeds,
        per_seed,
        SWEEP_BYTES_PER_RUN,
        sweep_size(values, policies, seeds),
    )
    return values


def sweep_size(values: list[SweepValue], policies: list[str], seeds: int) -> str:
    """'V values x P policies x N seeds'."""
    return (
        f"{len(values)} value{'s' * (len(values) != 1)} x {len(policies)} "
        f"polic{'ies' if len(policies) != 1 else 'y'} x {seeds} seed{'s' * (seeds != 1)}"
    )


def plan_tasks(
    kind: str,
    config: str,
    seeds: int,
    policies: list[str],
    overrides: dict[str, Any] | None = None,
) -> tuple[list[SweepValue], list[Task]]:
    """The values and tasks of a sweep; ScenarioError on a bad kind, an override of what the
    sweep sets itself (the swept parameters, seed, policy), a scenario any value makes
    invalid, or a seed count beyond the seeds or the memory (checked before anything runs)."""
    values = plan_values(kind, config, seeds, policies, overrides)
    return values, sweep_tasks(config, values, policies, seeds, overrides)


def sweep_tasks(
    config: str,
    values: list[SweepValue],
    policies: list[str],
    seeds: int,
    overrides: dict[str, Any] | None = None,
) -> list[Task]:
    """The tasks of checked values (`plan_values`): every value, policy and seed 1..N."""
    tasks = []
    for vi, value in enumerate(values):
        merged = {**(overrides or {}), **value.overrides}
        for policy in policies:
            for seed in range(1, seeds + 1):
                tasks.append(Task(len(tasks), config, merged, vi, policy, seed))
    return tasks


def _progress(done: int, total: int, start: float, before: int) -> None:
    """Progress bar on a terminal; else a line whenever `before` -> `done` crosses a tenth."""
    elapsed = time.monotonic() - start
    eta = elapsed / done * (total - done) if done else float("nan")
    if sys.stderr.isatty():
        bar = "#" * int(30 * done / max(total, 1))
        print(
            f"\r[{bar:<30}] {done}/{total} runs  {elapsed:6.1f} s  eta {eta:6.1f} s",
            end="" if done < total else "\n",
            file=sys.stderr,
            flush=True,
        )
    elif done == total or 10 * done // max(total, 1) > 10 * before // max(total, 1):
        print(f"{done}/{total} runs  {elapsed:.1f} s", file=sys.stderr, flush=True)


class SweepInterruptedError(Exception):
    """Ctrl-C (SIGINT; `mstrack sweep` makes a SIGTERM one too) while a sweep's runs were
    under way: `done` of `total` had ended, and
    none of them was written (a sweep's files are of all its runs or none)."""

    def __init__(self, done: int, total: int) -> None:
        super().__init__(f"interrupted after {done} of {total} runs")
        self.done, self.total = done, total


class SweepWorkerError(Exception):
    """A worker process died (killed: the out-of-memory killer, SIGKILL) in the middle of a
    batch: its runs are lost, so none is written (a sweep's files are of all its runs)."""

    def __init__(self, done: int, total: int) -> None:
        super().__init__(
            f"a worker process died (killed, e.g. out of memory) after {done} of {total} runs"
        )
        self.done, self.total = done, total


class SweepWriteError(Exception):
    """A file of the sweep could not be written (a full disk) after `done` of `total` runs
    had ended; those PARTIAL_FILE holds are kept, the workers have been ended. `fix`: what
    would let the write succeed."""

    def __init__(self, exc: OSError, path: Path, done: int, total: int) -> None:
        super().__init__(f"{write_failure(exc, path)} after {done} of {total} runs")
        self.done, self.total, self.fix = done, total, write_fix(exc)


def _ignore_interrupt() -> None:
    """A worker's initializer: Ctrl-C is the parent's to handle, which ends the workers (a
    worker that died of it left the pool waiting forever for its batch) by SIGTERM, which
    kills a worker (the parent's own SIGTERM handler, inherited by the fork, does not)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def execute(
    tasks: list[Task],
    jobs: int,
    progress: bool = True,
    run: Callable[[list[Task]], list[tuple[int, Any]]] | None = None,
    on_rows: Callable[[list[tuple[int, Any]]], None] | None = None,
) -> list[Any]:
    """Run the tasks on `jobs` worker processes (1: in this process), in batches of the
    same value and policy (`task_batches`), with `run` (default `run_tasks`: the summary's
    measures), handing each batch's (index, result) rows to `on_rows` as they come; results
    in task order. SweepInterruptedError on Ctrl-C, once the workers have been ended;
    SweepWorkerError if a worker dies (a multiprocessing.Pool waited for ever for its batch,
    and at exit for the lock it held)."""
    run = run_tasks if run is None else run
    results: dict[int, Any] = {}
    start = time.monotonic()
    done = 0
    batches = task_batches(tasks, jobs)
    if jobs <= 1:
        stream: Iterable[list[tuple[int, Any]]] = map(run, batches)
        pool = None
    else:
        context = get_context("spawn" if sys.platform == "darwin" else "fork")
        pool = ProcessPoolExecutor(jobs, mp_context=context, initializer=_ignore_interrupt)
        stream = (f.result() for f in as_completed([pool.submit(run, b) for b in batches]))
    try:
        for rows in stream:
            for index, row in rows:
                results[index] = row
            if on_rows is not None:
                on_rows(rows)
            done += len(rows)
            if progress:
                _progress(done, len(tasks), start, done - len(rows))
    except KeyboardInterrupt:
        if pool is not None:  # a shutdown would wait for the batches under way
            _end_workers(pool)
            pool = None
        raise SweepInterruptedError(done, len(tasks)) from None
    except OSError:  # `on_rows` could not write (a full disk): nothing more can be kept
        if pool is not None:
            _end_workers(pool)
            pool = None
        raise
    except BrokenProcessPool:  # the executor has ended the other workers
        raise SweepWorkerError(done, len(tasks)) from None
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return [results[t.index] for t in sorted(tasks, key=lambda t: t.index)]


def task_key(task: Task, config_sha256: str, code_sha256: str) -> str:
    """What a run's numbers depend on, as canonical JSON: the code (`code_sha256`), the
    scenario file's content, the overrides (with the swept value's), the policy and the
    seed."""
    return json.dumps(
        {
            "code_sha256": code_sha256,
            "config_sha256": config_sha256,
            "overrides": task.overrides,
            "policy": task.policy,
            "seed": task.seed,
        },
        sort_keys=True,
        default=_plain,
    )


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes, hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def code_sha256() -> str:
    """SHA-256 over the Python sources of mstrack_node, mstrack_msgs_py and mstrack_world
    (paths and contents, in path order): the code a sweep's runs came from, so that a resumed
    sweep takes no run of other code (which may have other numbers, or other columns)."""
    import mstrack_msgs_py
    import mstrack_node
    import mstrack_world

    digest = hashlib.sha256()
    for package in (mstrack_msgs_py, mstrack_node, mstrack_world):
        root = Path(package.__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{package.__name__}/{path.relative_to(root).as_posix()}\0".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _plain(value: Any) -> Any:
    """A result's value as JSON takes it (numpy scalars as Python's; floats round-trip)."""
    return value.item() if isinstance(value, np.generic) else value


def partial_line(key: str, result: dict[str, Any]) -> str:
    """One line of PARTIAL_FILE: a run's key (`task_key`) and its measures."""
    return json.dumps({"key": key, "result": {k: _plain(v) for k, v in result.items()}}) + "\n"


@contextmanager
def stop_signals_ignored() -> Iterator[None]:
    """Ctrl-C and SIGTERM ignored inside (in the main thread; elsewhere none arrive): for
    the steps of a stop or a write that a second signal must not cut in two."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate the pool's worker processes (their batches are dropped) and shut it down.
    A second Ctrl-C or SIGTERM meanwhile is ignored: it cut the loop, and the workers not
    yet terminated waited for ever."""
    with stop_signals_ignored():
        workers = list(getattr(pool, "_processes", {}).values())  # no public way before 3.14
        pool.shutdown(wait=False, cancel_futures=True)
        for worker in workers:
            worker.terminate()
        for worker in workers:
            worker.join()


def aggregate(
    values: list[SweepValue], tasks: list[Task], results: list[dict[str, Any]]
) -> list[dict[str, Any]]:
    """One row per (value, policy): mean and 95% CI of every measure over the seeds."""
    rows = []
    policies = list(dict.fromkeys(t.policy for t in tasks))
    for vi, value in enumerate(values):
        for policy in policies:
            picked = [
                r
                for t, r in zip(tasks, results, strict=True)
                if t.value == vi and t.policy == policy
            ]
            row: dict[str, Any] = {"x": value.x, "policy": policy, "seeds": len(picked)}
            for key in results[0]:  # every run of a sweep has the same measures
                m, lo, hi, n = mean_ci(r[key] for r in picked)
                row.update({f"{key}_mean": m, f"{key}_lo": lo, f"{key}_hi": hi, f"{key}_n": n})
            rows.append(row)
    return rows


def write_csv(path: Path, kind: str, rows: list[dict[str, Any]]) -> None:
    """DIR/sweep.csv: the aggregate rows, the sweep kind in the first column."""
    fields = ["kind", *rows[0].keys()]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for row in rows:
            w.writerow({"kind": kind, **{k: _fmt(v) for k, v in row.items()}})


def write_runs_csv(
    path: Path,
    kind: str,
    values: list[SweepValue],
    tasks: list[Task],
    results: list[dict[str, Any]],
) -> None:
    """DIR/runs.csv: every run's measures (one row per value, policy and seed), each row
    with the swept x value as sweep.csv has it and the value's index."""
    keys = list(results[0].keys())
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["kind", "x", "value_index", "policy", "seed", *keys])
        for t, r in zip(tasks, results, strict=True):
            row = [kind, _fmt(values[t.value].x), t.value, t.policy, t.seed]
            w.writerow(row + [_fmt(r[k]) for k in keys])


def _fmt(v: Any) -> Any:
    return repr(float(v)) if isinstance(v, (float, np.floating)) else v


def plot(path: Path, kind: str, rows: list[dict[str, Any]]) -> None:
    """DIR/sweep.png: one panel per measure, one line (mean, 95% CI band) per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(MEASURES), figsize=(4.2 * len(MEASURES), 3.6))
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    for ax, (key, label) in zip(axes, MEASURES, strict=True):
        ax.set_title(label, fontsize=10)
        means = np.array([r[f"{key}_mean"] for r in rows], float)
        if not np.isfinite(means).any():
            # rmse_over_pcrlb of a gas source: the bound is of amplitude sensors (README)
            ax.text(0.5, 0.5, "no value in these runs", ha="center", va="center", fontsize=9)
            ax.set_axis_off()
            continue
        for policy in policies:
            sel = [r for r in rows if r["policy"] == policy]
            x = np.array([r["x"] for r in sel])
            m = np.array([r[f"{key}_mean"] for r in sel], float)
            lo = np.array([r[f"{key}_lo"] for r in sel], float)
            hi = np.array([r[f"{key}_hi"] for r in sel], float)
            (line,) = ax.plot(x, m, marker="o", label=policy)
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2)
        ax.set_xscale("log")
        # log where every value is positive (nobody moves under `static`: distance 0)
        if key in ("mean_det_p", "rmse_m", "distance_m") and np.all(means[np.isfinite(means)] > 0):
            ax.set_yscale("log")
        if key == "rmse_over_pcrlb":
            ax.axhline(1.0, color="k", lw=0.8, ls=":")
        ax.set_xlabel(SWEEPS[kind][0])
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"sweep {kind}: mean over seeds with 95% CI")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_sweep_files(
    out: Path,
    kind: str,
    values: list[SweepValue],
    tasks: list[Task],
    results: list[dict[str, Any]],
    rows: list[dict[str, Any]],
) -> None:
    """DIR/sweep.csv, DIR/runs.csv and DIR/sweep.png, each first into a temporary file and
    renamed only once all three are made, so that a Ctrl-C while they are written (the plot
    takes seconds) leaves the folder's earlier sweep whole instead of mixed with this one."""
    out.mkdir(parents=True, exist_ok=True)
    temporary = {name: out / f".{name}.tmp{Path(name).suffix}" for name in SWEEP_FILES}
    try:
        with naming_file(temporary["sweep.csv"], out / "sweep.csv"):
            write_csv(temporary["sweep.csv"], kind, rows)
        with naming_file(temporary["runs.csv"], out / "runs.csv"):
            write_runs_csv(temporary["runs.csv"], kind, values, tasks, results)
        with naming_file(temporary["sweep.png"], out / "sweep.png"):
            plot(temporary["sweep.png"], kind, rows)
        with stop_signals_ignored():  # the renames go together
            for name in SWEEP_FILES:
                os.replace(temporary[name], out / name)
    finally:
        for path in temporary.values():
            path.unlink(missing_ok=True)


def sweep(
    kind: str,
    config: str,
    seeds: int,
    policies: list[str],
    out: Path,
    jobs: int | None = None,
    overrides: dict[str, Any] | None = None,
    progress: bool = True,
    resume: bool = False,
) -> list[dict[str, Any]]:
    """Run a sweep and write DIR/sweep.csv, DIR/runs.csv and DIR/sweep.png. Each run that
    ends is appended to DIR/PARTIAL_FILE; with `resume` the runs that file holds for this
    very scenario file, overrides, policy and seed are taken from it and not run again
    (without, it is started afresh). SweepInterruptedError on Ctrl-C, SweepWorkerError when
    a worker dies, before all runs have ended: then the three files are not written and
    PARTIAL_FILE keeps the runs that ended. Once the files are written it is removed."""
    values = plan_values(kind, config, seeds, policies, overrides)
    jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    start = time.monotonic()
    if progress:  # a long sweep takes a while to plan before its first run ends
        runs = len(values) * len(policies) * seeds
        print(
            f"sweep {kind}: {runs} runs ({sweep_size(values, policies, seeds)}) on {jobs} "
            f"worker{'s' * (jobs != 1)}",
            file=sys.stderr,
            flush=True,
        )
    tasks = sweep_tasks(config, values, policies, seeds, overrides)
    out.mkdir(parents=True, exist_ok=True)
    partial = out / PARTIAL_FILE
    kept = read_partial(partial) if resume else {}
    digest, code = file_sha256(config), code_sha256()
    keys = [task_key(t, digest, code) for t in tasks]
    remaining = [t for t in tasks if keys[t.index] not in kept]
    check_sweep_disk(out, [keys[t.index] for t in remaining], remaining)
    # written anew with the kept runs alone: without a line a kill cut short, which the
    # next one appended would extend
    tmp = out / f".{PARTIAL_FILE}.tmp"
    fresh: dict[int, dict[str, Any]] = {}
    writing = partial
    try:
        try:
            tmp.write_text("".join(partial_line(k, r) for k, r in kept.items()))
        except OSError:
            tmp.unlink(missing_ok=True)  # the file it was made from is left as it was
            raise
        os.replace(tmp, partial)
        with open(partial, "a") as record:

            def keep(rows: list[tuple[int, Any]]) -> None:
                fresh.update(rows)
                record.writelines(partial_line(keys[index], row) for index, row in rows)
                record.flush()

            execute(remaining, jobs, progress, on_rows=keep)
        results = [fresh[t.index] if t.index in fresh else kept[keys[t.index]] for t in tasks]
        rows = aggregate(values, tasks, results)
        writing = out
        write_sweep_files(out, kind, values, tasks, results, rows)
    except OSError as exc:  # a full disk: a traceback, the runs written before kept
        done = len(tasks) - len(remaining) + len(fresh)
        raise SweepWriteError(exc, writing, done, len(tasks)) from exc
    partial.unlink(missing_ok=True)
    if progress:
        reused = f" ({len(tasks) - len(remaining)} of them from {PARTIAL_FILE})" if kept else ""
        print(
            f"sweep {kind}: {len(tasks)} runs{reused} on {jobs} workers in "
            f"{time.monotonic() - start:.1f} s; wrote {out / 'sweep.csv'}, {out / 'sweep.png'}",
            file=sys.stderr,
        )
    return rows
