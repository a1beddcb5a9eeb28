"""What a run records step by step, and how it is written: `summary.json` and `run.npz`."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mstrack_node.core.linalg import det2
from mstrack_node.core.tracker import (
    CONSENSUS_RADIUS_M,
    NodeState,
    Scans,
    TrackerParams,
    network_estimate,
    obstacle_view,
)
from mstrack_node.parameters import effective_policy
from mstrack_world.core.evaluation import (
    effective_sample_size,
    nees,
    nees_band,
    pcrlb,
    pcrlb_cv,
    step_interval,
)
from mstrack_world.core.metrics import run_metrics, source_error_m
from mstrack_world.scenario import Scenario


@dataclass
class RunRecorder:
    """Accumulates one row per step; the same for the reference simulator and the ROS world."""

    node_count: int
    estimate_rule: str = "narrowest"  # `network_estimate`'s rule and radius (the world's)
    consensus_radius: float = CONSENSUS_RADIUS_M
    rows: dict[str, list[np.ndarray]] = field(default_factory=dict)

    @classmethod
    def for_scenario(cls, scenario: Scenario, node_count: int) -> RunRecorder:
        """The recorder of a run of `scenario`, with its world's network-estimate rule."""
        world = scenario.world
        return cls(node_count, world["network_estimate"], float(world["consensus_radius"]))

    def add(
        self,
        t: float,
        target: np.ndarray,
        nodes: np.ndarray,
        moves: np.ndarray,
        state: NodeState,
        alive: np.ndarray,
        extras: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Record step k: true target state [x, y, vx, vy], node positions at the start of
        the step, the moves the world applied, and every node's state after the step;
        `extras` (obstacles: `virtual`, `clearance`, `collisions`) are recorded as given."""
        mean, det_p, best = network_estimate(state, self.estimate_rule, self.consensus_radius)
        cov = state.cov[best] if best >= 0 else np.full((4, 4), np.nan)
        node_det = np.where(state.has_estimate, det2(state.cov[:, :2, :2]), np.nan)
        node_est = np.where(state.has_estimate[:, None], state.mean[:, :2], np.nan)
        row = {
            "t": np.float64(t),
            "target": np.asarray(target[:2], float).copy(),
            "target_velocity": np.asarray(target[2:4], float).copy(),
            "estimate": mean[:2],
            "estimate_state": mean,
            "estimate_cov": cov.copy(),
            "det_p": np.float64(det_p),
            "best_node": np.int64(best),
            "nodes": np.asarray(nodes, float).copy(),
            "moves": np.asarray(moves, float).copy(),
            "active": state.has_estimate.copy(),
            "alive": np.asarray(alive, bool).copy(),
            "node_estimate": node_est,
            "node_det_p": node_det,
            **(extras or {}),
        }
        for key, value in row.items():
            self.rows.setdefault(key, []).append(value)

    def add_density(self, step: int, rho: np.ndarray) -> None:
        """Keep the density field (float32) of `step`."""
        self.rows.setdefault("density", []).append(np.asarray(rho, np.float32).copy())
        self.rows.setdefault("density_steps", []).append(np.int64(step))

    def trim(self) -> int:
        """Cut the record to its whole steps (a step interrupted while it was added keeps
        none of its entries; so do density fields of steps not recorded); returns their
        number."""
        per_step = [v for k, v in self.rows.items() if k not in ("density", "density_steps")]
        steps = min((len(v) for v in per_step), default=0)
        for values in per_step:
            del values[steps:]
        if "density_steps" in self.rows:
            kept = sum(1 for k in self.rows["density_steps"] if k < steps)
            kept = min(kept, len(self.rows.get("density", [])))
            del self.rows["density_steps"][kept:]
            del self.rows["density"][kept:]
        return steps

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded rows stacked over steps."""
        return {key: np.stack(values) for key, values in self.rows.items()}


def virtual_record(p: TrackerParams, positions: np.ndarray, scans: Scans | None) -> np.ndarray:
    """The virtual nodes (N,V,2) each node derives from its scan (NaN where none), computed
    by the node core's own function, for run.npz."""
    if scans is None:
        return np.zeros((positions.shape[0], 0, 2))
    view = obstacle_view(p, positions, scans)
    return np.where(view.virtual_mask[..., None], view.virtual, np.nan)


def summarize(
    arrays: dict[str, np.ndarray],
    scenario: Scenario,
    mode: str,
    wall_s: float,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary of a run (README, "Metrics"); adds the per-step `pcrlb` (K,2,2),
    `pcrlb_cv` (K,4,4) and `nees` (K,) to `arrays`."""
    sh = scenario.shared
    steps = int(arrays["t"].shape[0])
    metrics = run_metrics(
        arrays["target"],
        arrays["estimate"],
        arrays["det_p"],
        arrays["nodes"],
        arrays["moves"],
        arrays["active"],
        arrays["alive"],
        sh["comm_radius"],
        sh["sensing_radius"],
    )
    if sh["target_kind"] == "source":
        # the bound is of amplitude sensors (eq. 9); a source's nodes read the density
        bounds, bounds_cv = np.full((steps, 2, 2), np.nan), np.full((steps, 4, 4), np.nan)
    else:
        bounds = pcrlb(
            arrays["target"],
            arrays["target_velocity"],
            arrays["nodes"],
            arrays["alive"],
            sh["dt"],
            scenario.world["target_speed"],
            scenario.world["target_turn_sd"],
            sh["amplitude"],
            sh["noise_var"],
            sh["sensing_radius"],
            prior_position_sd=sh["sensing_radius"] / 2.0,
        )
        bounds_cv = pcrlb_cv(
            arrays["target"],
            arrays["nodes"],
            arrays["alive"],
            sh["dt"],
            sh["accel_psd"],
            sh["amplitude"],
            sh["noise_var"],
            sh["sensing_radius"],
            prior_position_sd=sh["sensing_radius"] / 2.0,
            prior_speed_sd=sh["speed_prior_sd"],
            turn_sd=sh["turn_sd"],
            velocity=arrays["target_velocity"],
        )
    truth = np.concatenate([arrays["target"], arrays["target_velocity"]], axis=1)
    step_nees = nees(arrays["estimate_state"] - truth, arrays["estimate_cov"])
    arrays["pcrlb"] = bounds
    arrays["pcrlb_cv"] = bounds_cv
    arrays["nees"] = step_nees
    has = np.isfinite(arrays["estimate"]).all(axis=1)

    def bound_rmse(b: np.ndarray) -> float:
        return float(np.sqrt(np.mean(b[has, 0, 0] + b[has, 1, 1]))) if has.any() else float("nan")

    rmse_bound, rmse_bound_cv = (
        (None, None)
        if sh["target_kind"] == "source"
        else (bound_rmse(bounds), bound_rmse(bounds_cv))
    )
    ess = effective_sample_size(step_nees[has]) if has.any() else 0.0
    band = nees_band(ess)
    lo_step, hi_step = step_interval()
    nees_mean = float(np.mean(step_nees[has])) if has.any() else float("nan")
    inside_steps = (step_nees[has] >= lo_step) & (step_nees[has] <= hi_step)
    summary: dict[str, Any] = {
        "scenario": scenario.path,
        "mode": mode,
        "seed": scenario.world["seed"],
        "nodes": int(arrays["nodes"].shape[1]),
        "steps": steps,
        "dt_s": sh["dt"],
        "policy": effective_policy(sh),
        "network_estimate": scenario.world["network_estimate"],
        **metrics,
        "pcrlb_rmse_m": rmse_bound,
        "rmse_over_pcrlb": (
            None
            if rmse_bound is None
            else metrics["rmse_m"] / rmse_bound
            if rmse_bound > 0
            else float("nan")
        ),
        "pcrlb_cv_rmse_m": rmse_bound_cv,
        "nees_mean": nees_mean,
        "nees_ess": ess,
        "nees_band": list(band),
        # null, not false, when no step has an estimate: there is no mean to be outside
        "nees_inside": bool(band[0] <= nees_mean <= band[1]) if np.isfinite(nees_mean) else None,
        "nees_band_iid": list(nees_band(int(has.sum()))),
        "nees_step_inside": float(inside_steps.mean()) if has.any() else float("nan"),
        "wall_s": round(wall_s, 4),
        "steps_per_s": round(steps / wall_s, 3) if wall_s > 0 else None,
    }
    summary.update(obstacle_and_source_metrics(arrays, scenario))
    summary.update(extra or {})
    return summary


def obstacle_and_source_metrics(arrays: dict[str, np.ndarray], scenario: Scenario) -> dict:
    """min_clearance_m and collisions (README, "Metrics"); with an emission source also
    source_error_m and visible; adds `source` and `source_estimate` to arrays."""
    out: dict[str, Any] = {}
    clear = arrays.get("clearance")
    finite = clear[np.isfinite(clear)] if clear is not None else np.zeros(0)
    out["min_clearance_m"] = float(finite.min()) if finite.size else None
    out["collisions"] = int(arrays["collisions"].sum()) if "collisions" in arrays else 0
    if scenario.shared["target_kind"] == "source":
        arrays["source"] = arrays["target"]
        arrays["source_estimate"] = arrays["estimate"]
        burn = scenario.world["source_burn_in_steps"]
        out["source_error_m"] = source_error_m(arrays["estimate"], arrays["target"], burn)
        ok = np.isfinite(arrays["estimate"][burn:]).all(axis=1)
        out["source_burn_in_steps"] = burn
        # null when the run ends within the burn-in: there is no such step to be tracked
        out["source_tracked_after_burn_in"] = float(ok.mean()) if ok.size else None
        steps = arrays["t"].shape[0]
        d = np.linalg.norm(arrays["nodes"] - arrays["target"][:, None, :], axis=2)
        seen = np.any(
            arrays["active"] & arrays["alive"] & (d <= scenario.shared["sensing_radius"]), axis=1
        )
        out["visible"] = float(seen.mean()) if steps else 0.0
    return out


RUN_FILES = ("summary.json", "run.npz")  # what write_run writes: a recorded run
SWEEP_FILES = ("sweep.csv", "runs.csv", "sweep.png")  # what `mstrack sweep` writes
REPORT_FILES = ("snapshot.png", "metrics.png", "run.gif")  # what `mstrack report` draws
PARAMETERS_FILE = "params.yaml"  # the scenario a run ran (write_parameters; mstrack run)
FASTDDS_PROFILE_FILE = "fastdds_udp.xml"  # mstrack run --transport udp's Fast DDS profile
LOGS_FOLDER = "logs"  # mstrack run's process logs, one `*.log` each
# the runs of a sweep that have ended, one JSON line each, appended as they end: an
# interrupted sweep keeps them, and `--resume` runs only the others; removed once the
# sweep's files are written
PARTIAL_FILE = "runs.partial.jsonl"


class ExistingRunError(ValueError):
    """An output folder that already holds a recorded run, and no leave to replace it."""


def read_partial(path: Path) -> dict[str, dict[str, Any]]:
    """{key: measures} of the runs PARTIAL_FILE holds (none if it does not exist); a line
    that is not a whole record (the last one, cut by a kill while it was written) is
    skipped, and so is one of a key already read."""
    kept: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return kept
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
            key, result = record["key"], record["result"]
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
        if isinstance(key, str) and isinstance(result, dict):
            kept.setdefault(key, result)
    return kept


def recorded_run_files(out_dir: str | Path, names: tuple[str, ...] = RUN_FILES) -> list[str]:
    """The `names` (RUN_FILES: a run's; SWEEP_FILES: a sweep's) that `out_dir` holds."""
    return [name for name in names if (Path(out_dir) / name).exists()]


def earlier_run_logs(out_dir: str | Path) -> list[str]:
    """The process logs (LOGS_FOLDER/*.log) an earlier `mstrack run` left in `out_dir`."""
    logs = Path(out_dir) / LOGS_FOLDER
    return [f"{LOGS_FOLDER}/{p.name}" for p in sorted(logs.glob("*.log"))] if logs.is_dir() else []


def held_run_files(out_dir: str | Path) -> list[str]:
    """What of an earlier run `out_dir` holds that a new run would replace: its RUN_FILES,
    and the logs of one that recorded nothing (a run that failed: its only account)."""
    held = recorded_run_files(out_dir)
    logs = earlier_run_logs(out_dir)
    if logs:
        held.append(
            f"{LOGS_FOLDER}/: {len(logs)} log{'s' if len(logs) > 1 else ''} of an earlier run"
        )
    return held


def check_run_dir(
    out_dir: str | Path, overwrite: bool, names: tuple[str, ...] = RUN_FILES, what: str = "a run"
) -> None:
    """ExistingRunError if `out_dir` holds any of `names` (`what` they are; for a run, also
    an earlier run's logs) and `overwrite` is false: nothing recorded is replaced unless
    asked for."""
    held = held_run_files(out_dir) if names == RUN_FILES else recorded_run_files(out_dir, names)
    if held and not overwrite:
        raise ExistingRunError(
            f"{out_dir} already holds {what} ({', '.join(held)}); choose another --out "
            "or pass --overwrite"
        )


def remove_earlier_run_files(
    out_dir: str | Path, keep: tuple[str, ...] = (), spare: Collection[Path] = ()
) -> list[str]:
    """Remove the files an earlier run left in `out_dir` but `keep` (the new run's, already
    written) and `spare` (files in use: the parameter file a world reads): RUN_FILES,
    PARAMETERS_FILE, REPORT_FILES, FASTDDS_PROFILE_FILE and LOGS_FOLDER/*.log (and
    LOGS_FOLDER once empty), so that they do not stand beside the new run's files as if
    they were of it (an `--overwrite` with fewer nodes kept the extra nodes' logs; `mstrack
    sim` over a run's folder kept its logs/). Never a bag (a run over one is refused before)
    nor a file mstrack does not write. The names removed, in order."""
    out = Path(out_dir)
    spared = {Path(p).resolve() for p in spare}
    removed = []
    names = (*RUN_FILES, PARAMETERS_FILE, *REPORT_FILES, FASTDDS_PROFILE_FILE)
    logs = earlier_run_logs(out) if LOGS_FOLDER not in keep else []
    for name in [n for n in names if n not in keep] + logs:
        path = out / name
        if path.is_file() and path.resolve() not in spared:
            path.unlink()
            removed.append(name)
    if LOGS_FOLDER not in keep:
        with contextlib.suppress(OSError):  # it holds something else, or is not there
            (out / LOGS_FOLDER).rmdir()
    return removed


def unwritable_reason(out_dir: str | Path) -> str | None:
    """Why a run could not be written into `out_dir` (the system's word for it), or None:
    tried by making the folder and a file in it, then removing what was made."""
    out = Path(out_dir)
    made: list[Path] = []
    try:
        for folder in reversed([p for p in (out, *out.parents) if not p.exists()]):
            folder.mkdir()
            made.append(folder)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        return exc.strerror or str(exc)
    finally:
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()
    return None


FULL_DISK = (errno.ENOSPC, errno.EDQUOT)  # no space left on the disk, or over a quota


class RecordLostError(Exception):
    """A run's record could be written neither into its folder nor into a rescue folder
    (the message names both and why)."""


def write_failure(exc: OSError, path: str | Path) -> str:
    """'cannot write FILE (why)' of a write into `path` that failed with `exc`: FILE is the
    one the error names, else `path`; on a full disk, with the space left on it."""
    named = Path(exc.filename) if exc.filename else Path(path)
    why = exc.strerror or str(exc)
    if exc.errno in FULL_DISK:
        free = next((p for p in (named, *named.parents) if p.exists()), None)
        if free is not None:
            why += f"; {shutil.disk_usage(free).free / 2**20:.1f} MiB free on its disk now"
    return f"cannot write {named} ({why})"


def write_fix(exc: OSError) -> str:
    """What would let a write that failed with `exc` succeed."""
    if exc.errno in FULL_DISK:
        return "free space on that disk"
    return "a writable folder"


@contextlib.contextmanager
def naming_file(temporary: Path, final: Path) -> Iterator[None]:
    """An OSError in the block, which writes `temporary` to be renamed to `final`, names
    `final` if it names no file or `temporary` (numpy's and the zip module's write errors
    name none), and `temporary` is removed (half written, it would stay behind, taking space
    on a disk that is full)."""
    try:
        yield
    except OSError as exc:
        if exc.filename in (None, str(temporary)):
            exc.filename = str(final)
        temporary.unlink(missing_ok=True)
        raise


def write_run_or_rescue(
    out_dir: str | Path, summary: dict[str, Any], arrays: dict[str, np.ndarray]
) -> tuple[Path, str | None]:
    """`write_run` into `out_dir`, or, if that fails (the folder removed during the run, a
    full disk), into a new folder `$TMPDIR/mstrack-record-*`, so that nothing recorded is
    lost; (where it went, why not into `out_dir`, or None). RecordLostError if neither can
    be written (the rescue folder is removed again)."""
    try:
        write_run(out_dir, summary, arrays)
        return Path(out_dir), None
    except OSError as exc:
        failed = write_failure(exc, out_dir)
        rescue = None
        try:
            rescue = Path(tempfile.mkdtemp(prefix="mstrack-record-"))
            write_run(rescue, summary, arrays)
        except OSError as again:
            if rescue is not None:
                shutil.rmtree(rescue, ignore_errors=True)
            raise RecordLostError(
                f"{failed}, nor into a rescue folder: {write_failure(again, tempfile.gettempdir())}"
                f"; allowed: {write_fix(exc)}, or another output folder"
            ) from exc
        return rescue, str(exc.strerror or exc)


def write_run(out_dir: str | Path, summary: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write summary.json and run.npz into out_dir, each atomically (temp file, rename), and
    remove the pictures of a run they replace (REPORT_FILES: `mstrack report` of the earlier
    run, which would otherwise stand next to this run's record as if they were of it). An
    OSError names the file it could not write and leaves no temporary file."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".run.npz.tmp.npz"
    tmp_json = out / ".summary.json.tmp"
    with naming_file(tmp, out / "run.npz"):
        np.savez_compressed(tmp, **arrays)
    try:  # both made before either replaces the earlier run's, which stays whole else
        with naming_file(tmp_json, out / "summary.json"):
            tmp_json.write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n")
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, out / "run.npz")
    os.replace(tmp_json, out / "summary.json")
    for name in REPORT_FILES:
        (out / name).unlink(missing_ok=True)


def write_parameters(out_dir: str | Path, scenario: Scenario) -> None:
    """DIR/params.yaml: the scenario the run ran, overrides applied (`mstrack run` writes
    one for its processes; `mstrack report` takes the field, radii and obstacles from it)."""
    out = Path(out_dir)
    tmp = out / f".{PARAMETERS_FILE}.tmp"
    with naming_file(tmp, out / PARAMETERS_FILE):
        tmp.write_text(yaml.safe_dump(scenario.ros_parameters(), sort_keys=False))
    os.replace(tmp, out / PARAMETERS_FILE)


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    return value
