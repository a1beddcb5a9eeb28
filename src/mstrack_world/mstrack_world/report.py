"""`mstrack report DIR`: pictures of a run from its run.npz (matplotlib, Agg backend).

- snapshot.png in the manner of the paper's Fig. 2: the field, every node as a circle of its
  sensing radius at its final position, the RNG edges at the end, the target's path, the
  active nodes' trajectories, the network's estimates and the 2-sigma ellipse of the last
  one (its recorded covariance); with obstacles also the obstacles (gray, where they stand
  at the end) and every virtual node of the run (red circles), and with a gas source the
  last recorded density (teal shading on a log scale from the detection threshold, with
  its colour bar);
- metrics.png: estimation error (a source run's: the source error, source_error_m, the RMS
  after the burn-in), det P (log scale), number of active nodes and cumulative distance
  travelled over time;
- run.gif: an animation of the run (with its obstacles, its plume and each step's 2-sigma
  ellipse), subsampled to at most `max_frames` frames.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.collections import LineCollection, PatchCollection  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap, LogNorm  # noqa: E402
from matplotlib.image import AxesImage  # noqa: E402
from matplotlib.patches import Circle, Polygon, Rectangle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from mstrack_node.parameters import SHARED_BY_NAME  # noqa: E402
from mstrack_world.core.metrics import source_error_m  # noqa: E402
from mstrack_world.core.obstacles import (  # noqa: E402
    Obstacle,
    ObstacleField,
    ObstacleSyntaxError,
    parse_obstacles,
)
from mstrack_world.core.scene import ellipse_points, rng_edges  # noqa: E402
from mstrack_world.run_record import naming_file, write_failure, write_fix  # noqa: E402
from mstrack_world.scenario import WORLD_PARAMETERS, ScenarioError, load_scenario, shown  # noqa: E402

WORLD_BY_NAME = {spec.name: spec for spec in WORLD_PARAMETERS}

IDLE_COLOR = "#3366e6"
ACTIVE_COLOR = "#ff8c00"
DEAD_COLOR = "#808080"
OBSTACLE_COLOR = "#a6a6a6"
VIRTUAL_COLOR = "#e61a1a"
TARGET_COLOR = "#e61a1a"
ESTIMATE_COLOR = "#b31acc"
RNG_COLOR = "#1aa640"
# the plume: light to dark teal, more opaque the denser (nodes and paths stay visible on it)
PLUME_CMAP = LinearSegmentedColormap.from_list(
    "plume", [(0.55, 0.85, 0.85, 0.45), (0.0, 0.55, 0.55, 0.7), (0.0, 0.3, 0.35, 0.85)]
)
PLUME_FLOOR = 1e-3  # the lowest density shaded when the run's gas_threshold is 0
MAX_FRAMES = 40
GIF_SIZE = (4.4, 4.4)  # inches, of a square field's gif (64 dpi)
GIF_MARGINS = (0.55, 0.15, 0.5, 0.3)  # inches left, right, bottom, top of the gif's axes
RERUN = "rerun the scenario"

# The arrays a report draws: shape after the step axis ("N": one per node).
REQUIRED_ARRAYS: dict[str, tuple[str | int, ...]] = {
    "t": (),
    "target": (2,),
    "estimate": (2,),
    "det_p": (),
    "best_node": (),
    "nodes": ("N", 2),
    "moves": ("N", 2),
    "active": ("N",),
    "alive": ("N",),
    "node_estimate": ("N", 2),
    "node_det_p": ("N",),
}


class ReportError(Exception):
    """A run folder that cannot be reported on; the message says why."""


@dataclass(frozen=True)
class RunData:
    """What a report needs: the recorded arrays and the field's geometry."""

    arrays: dict[str, np.ndarray]
    field: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max
    sensing_radius: float
    comm_radius: float
    title: str
    obstacles: tuple[Obstacle, ...] = ()  # world.obstacles of the run, parsed once
    dt: float = 1.0
    target_kind: str = "point"  # or "source": an emission source and density sensors
    gas_threshold: float = SHARED_BY_NAME["gas_threshold"].default
    source_burn_in_steps: int = 0  # the steps a source run's error does not count


def load_run(run_dir: Path) -> RunData:
    """run.npz of `run_dir` and the geometry from its params.yaml (mstrack run) or from
    the scenario named in summary.json (mstrack sim); ReportError naming the file and what
    is wrong if one cannot be used."""
    run_dir = Path(run_dir)
    npz = run_dir / "run.npz"
    if not npz.exists():
        raise ReportError(_no_record(run_dir))
    arrays = _run_arrays(npz)
    summary = _summary(run_dir / "summary.json")
    shared = _shared_parameters(run_dir, summary)
    ended = ", interrupted" if summary.get("complete") is False else ""  # (Ctrl-C)
    title = f"{summary.get('scenario', run_dir.name)} ({summary.get('mode', '?')}{ended})"
    return RunData(
        arrays,
        tuple(shared["field"]),
        shared["sensing_radius"],
        shared["comm_radius"],
        title,
        shared.get("obstacles", ()),
        shared.get("dt", 1.0),
        shared["target_kind"],
        shared["gas_threshold"],
        shared["source_burn_in_steps"],
    )


def _no_record(run_dir: Path) -> str:
    """Why `run_dir` has no run.npz to draw, and what would be right."""
    allowed = "allowed: the output folder of mstrack run/sim, which holds run.npz"
    if run_dir.is_file():
        return f"{run_dir} is a file; {allowed}"
    npz = run_dir / "run.npz"
    if not ((run_dir / "params.yaml").exists() or (run_dir / "logs").is_dir()):
        return f"{npz} does not exist; {allowed}"
    # mstrack run writes params.yaml and logs/ at the start, the world run.npz at the end
    log = run_dir / "logs" / "world.log"
    bag = run_dir / "bag"
    return (
        f"{npz} does not exist: the run in {run_dir} is still running, or it ended before "
        f"its world wrote a record (interrupted before its first step, or the world died"
        f"{f'; see {log}' if log.exists() else ''}), so there is nothing to draw"
        f"{f'; the messages it sent are in the bag {bag}' if bag.is_dir() else ''}; {RERUN}"
    )


def _run_arrays(npz: Path) -> dict[str, np.ndarray]:
    """The arrays of run.npz, checked to be every array a report draws, one row per step."""
    if npz.is_dir():
        raise ReportError(f"{npz}: is a folder, not a run record; {RERUN}")
    try:
        with np.load(npz) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zlib.error) as exc:
        raise ReportError(
            f"{npz}: not a complete run record (truncated or corrupt: {_reason(exc)}); {RERUN}"
        ) from None
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise ReportError(
            f"{npz}: not a complete run record (no array {', '.join(missing)}); {RERUN}"
        )
    if arrays["t"].size == 0:
        raise ReportError(f"{npz} holds no step")
    steps = arrays["t"].shape[0]
    nodes = arrays["nodes"].shape[1] if arrays["nodes"].ndim == 3 else -1
    for name, tail in REQUIRED_ARRAYS.items():
        a = arrays[name]
        expected = (steps, *(nodes if d == "N" else d for d in tail))
        if a.shape != expected or a.dtype.kind not in "biuf":
            shape = ", ".join(["steps", *("nodes" if d == "N" else str(d) for d in tail)])
            raise ReportError(
                f"{npz}: not a run record: array {name!r} is {a.dtype} of shape {a.shape}; "
                f"allowed: numbers of shape ({shape}) with {steps} steps; {RERUN}"
            )
    return arrays


def _reason(exc: BaseException) -> str:
    """What an exception says, bounded."""
    text = str(exc) or type(exc).__name__
    return text if len(text) <= 200 else text[:200] + "..."


def _summary(path: Path) -> dict[str, Any]:
    """summary.json as a mapping, {} if there is none."""
    if not path.exists():
        return {}
    try:
        summary = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ReportError(f"{path}: not a readable run summary ({_reason(exc)}); {RERUN}") from None
    if not isinstance(summary, dict):
        raise ReportError(f"{path}: not a run summary (not a JSON object); {RERUN}")
    return summary


def _shared_parameters(run_dir: Path, summary: dict) -> dict:
    """field, sensing_radius and comm_radius from params.yaml or the summary's scenario."""
    params = run_dir / "params.yaml"
    if params.exists():
        shared, world = _params_file(params)
        out = _geometry(shared, str(params))
        out.update(_run_obstacles(shared, world, params))
        out.update(_source_parameters(shared, world, str(params)))
        return out
    scenario = summary.get("scenario")
    if isinstance(scenario, str) and Path(scenario).is_file():
        try:
            s = load_scenario(scenario, {})
            return {
                **s.shared,
                "obstacles": tuple(parse_obstacles(s.world["obstacles"])),
                "source_burn_in_steps": s.world["source_burn_in_steps"],
            }
        except ScenarioError as exc:
            raise ReportError(
                f"{run_dir / 'summary.json'} names the scenario {scenario}, which does not load "
                f"now: {exc}"
            ) from None
    raise ReportError(
        f"{run_dir} has neither params.yaml nor a summary.json naming a readable scenario; "
        "the field and the radii are unknown"
    )


def _source_parameters(shared: dict, world: dict, source: str) -> dict[str, Any]:
    """target_kind, gas_threshold and source_burn_in_steps of a run's parameters (their
    defaults where not given), checked; a ReportError naming `source` if one is wrong."""
    kind = shared.get("target_kind", SHARED_BY_NAME["target_kind"].default)
    threshold = shared.get("gas_threshold", SHARED_BY_NAME["gas_threshold"].default)
    burn_in = world.get("source_burn_in_steps", WORLD_BY_NAME["source_burn_in_steps"].default)
    if kind not in ("point", "source"):
        raise ReportError(
            f"{source}: target_kind is {shown(kind)}; allowed: point or source; {RERUN}"
        )
    if not _is_number(threshold) or not threshold >= 0:
        raise ReportError(
            f"{source}: gas_threshold is {shown(threshold)}; allowed: a number >= 0; {RERUN}"
        )
    if not isinstance(burn_in, int) or isinstance(burn_in, bool) or burn_in < 0:
        raise ReportError(
            f"{source}: world.source_burn_in_steps is {shown(burn_in)}; allowed: an integer "
            f">= 0; {RERUN}"
        )
    return {"target_kind": kind, "gas_threshold": float(threshold), "source_burn_in_steps": burn_in}


def _is_number(value: Any) -> bool:
    """A finite int or float, not a bool."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    return ok and math.isfinite(value)


def _run_obstacles(shared: dict, world: dict, path: Path) -> dict[str, Any]:
    """world.obstacles (parsed) and dt of the parameter file `path` ({} without
    obstacles); a ReportError if the obstacles there do not parse."""
    text, dt = world.get("obstacles", ""), shared.get("dt", 1.0)
    if not isinstance(text, str) or not text.strip():
        return {}
    try:
        obstacles = tuple(parse_obstacles(text))
    except ObstacleSyntaxError as exc:
        raise ReportError(f"{path}: world.obstacles: {exc}; {RERUN}") from None
    return {"obstacles": obstacles, "dt": float(dt)}


class ObstacleTimeline:
    """The run's obstacles moved as the world moves them, one advance a step: asked for
    steps in increasing order (the frames of a gif), it advances as often as the last step
    in all, not from the start again for every step asked."""

    def __init__(self, run: RunData) -> None:
        self.run = run
        self.field: ObstacleField | None = None
        self.step = 0

    def patches(self, steps: int) -> list[Any]:
        """Gray patches of the obstacles where they stand after `steps` steps."""
        if not self.run.obstacles:
            return []
        if self.field is None or steps < self.step:  # (only going back starts again)
            self.field = ObstacleField(list(self.run.obstacles), self.run.field, self.run.dt)
            self.step = 0
        while self.step < steps and self.field.moving:
            self.field.advance()
            self.step += 1
        self.step = max(self.step, steps)
        out: list[Any] = []
        for cx, cy, r, _ in self.field.disks:
            out.append(Circle((cx, cy), r, facecolor=OBSTACLE_COLOR, edgecolor="#666666", zorder=1))
        for _, vertices in self.field.polygons:
            out.append(Polygon(vertices, facecolor=OBSTACLE_COLOR, edgecolor="#666666", zorder=1))
        return out


def obstacle_patches(run: RunData, steps: int) -> list[Any]:
    """Gray patches of the run's obstacles where they stand after `steps` steps."""
    return ObstacleTimeline(run).patches(steps)


def plume_norm(run: RunData) -> LogNorm | None:
    """The shading scale of the gas density, the same for every picture of a run: log, from
    the density a node detects (gas_threshold) to the largest recorded (at least ten times
    that); None if the run recorded no density."""
    a = run.arrays
    if "density" not in a or not len(a["density"]):
        return None
    low = run.gas_threshold if run.gas_threshold > 0 else PLUME_FLOOR
    highest = float(np.nanmax(a["density"])) if np.isfinite(a["density"]).any() else low
    return LogNorm(vmin=low, vmax=max(highest, 10.0 * low))


def plume_field_at(run: RunData, step: int) -> int | None:
    """The index in `density` of the last density recorded at or before `step` (run.npz
    keeps one every density_every steps); None if there is none."""
    steps = run.arrays.get("density_steps")
    if steps is None or not len(steps):
        return None
    index = int(np.searchsorted(steps, step, side="right")) - 1
    return index if index >= 0 else None


def draw_plume(ax: plt.Axes, run: RunData, step: int) -> AxesImage | None:
    """The gas density last recorded at or before `step` as teal shading (transparent below
    the detection threshold, darker the denser on a log scale), under everything else."""
    norm, index = plume_norm(run), plume_field_at(run, step)
    if norm is None or index is None:
        return None
    x0, y0, x1, y1 = run.field
    density = np.asarray(run.arrays["density"][index], float)
    return ax.imshow(
        np.ma.masked_less(density, norm.vmin).T,
        origin="lower",
        extent=(x0, x1, y0, y1),
        cmap=PLUME_CMAP,
        norm=norm,
        zorder=0,
        interpolation="nearest",
    )


def _density_and_obstacles(ax: plt.Axes, run: RunData) -> AxesImage | None:
    """The last recorded gas density (teal shading; returned, for its colour bar), the
    obstacles at the end of the run and every virtual node of the run (red circles, as in
    the paper's Fig. 2)."""
    a = run.arrays
    plume = draw_plume(ax, run, len(a["t"]) - 1)
    for patch in obstacle_patches(run, len(a["t"])):
        ax.add_patch(patch)
    if "virtual" in a and a["virtual"].size:
        v = a["virtual"].reshape(-1, 2)
        v = v[np.isfinite(v).all(axis=1)]
        ax.scatter(
            v[:, 0],
            v[:, 1],
            s=16,
            facecolors="none",
            edgecolors=VIRTUAL_COLOR,
            linewidths=0.8,
            zorder=4,
            label="virtual nodes" if len(v) else None,
        )
    return plume


def _params_file(path: Path) -> tuple[Any, dict[str, Any]]:
    """The '/**' parameters of the parameter file `path` as written by mstrack run, and its
    'world' ones ({} if it has none)."""
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError, yaml.YAMLError) as exc:
        problem = getattr(exc, "problem", None) or _reason(exc)
        raise ReportError(f"{path}: not a readable parameter file ({problem}); {RERUN}") from None
    try:
        shared = doc["/**"]["ros__parameters"]
    except (KeyError, TypeError):
        raise ReportError(
            f"{path}: not a parameter file of mstrack run (no '/**: ros__parameters:'); {RERUN}"
        ) from None
    try:
        world = doc["world"]["ros__parameters"]
    except (KeyError, TypeError):
        world = {}
    return shared, world if isinstance(world, dict) else {}


def _geometry(shared: Any, source: str) -> dict[str, Any]:
    """`shared` reduced to a checked field (4 finite numbers, not empty) and radii (> 0)."""

    def number(value: Any) -> float | None:
        return float(value) if _is_number(value) else None

    if not isinstance(shared, dict):
        raise ReportError(f"{source}: '/**: ros__parameters' is not a mapping; {RERUN}")
    field = shared.get("field")
    box = [number(v) for v in field] if isinstance(field, list) and len(field) == 4 else None
    if box is None or None in box or not (box[0] < box[2] and box[1] < box[3]):
        given = shown(field) if "field" in shared else "missing"
        raise ReportError(
            f"{source}: field is {given}; allowed: [xmin, ymin, xmax, ymax] with xmin < xmax "
            f"and ymin < ymax; {RERUN}"
        )
    out: dict[str, Any] = {"field": box}
    for key in ("sensing_radius", "comm_radius"):
        radius = number(shared.get(key))
        if radius is None or radius <= 0:
            raise ReportError(
                f"{source}: {key} is {shown(shared.get(key))}; allowed: a number > 0; {RERUN}"
            )
        out[key] = radius
    return out


def _field_axes(ax: plt.Axes, run: RunData) -> None:
    x0, y0, x1, y1 = run.field
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.2, color="black"))
    pad = 0.05 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _sensing_discs(centres: np.ndarray, radius: float, colors: list[str]) -> PatchCollection:
    """Sensing ranges: active nodes' discs shaded, the others outlined only."""
    discs = [Circle((x, y), radius) for x, y in centres]
    faces = [(*matplotlib.colors.to_rgb(c), 0.18 if c == ACTIVE_COLOR else 0.0) for c in colors]
    edges = [(*matplotlib.colors.to_rgb(c), 0.45) for c in colors]
    return PatchCollection(discs, facecolors=faces, edgecolors=edges, linewidths=0.7)


def snapshot(run: RunData, path: Path) -> None:
    """The run at its last step over the whole path (see the module docstring)."""
    a = run.arrays
    nodes, active, alive = a["nodes"], a["active"], a["alive"]
    final = nodes[-1] + a["moves"][-1]
    ever_active = active.any(axis=0)
    moved = np.linalg.norm(a["moves"], axis=2).sum(axis=0) > 1e-9
    fig, ax = plt.subplots(figsize=(9.5, 7.0), dpi=110)
    _field_axes(ax, run)
    plume = _density_and_obstacles(ax, run)
    colors = [
        ACTIVE_COLOR if active[-1, i] else (IDLE_COLOR if alive[-1, i] else DEAD_COLOR)
        for i in range(final.shape[0])
    ]
    ax.add_collection(_sensing_discs(final, run.sensing_radius, colors))
    edges = rng_edges(final, alive[-1], run.comm_radius)
    ax.add_collection(LineCollection(edges, colors=RNG_COLOR, linewidths=0.8, alpha=0.7))
    for i in np.flatnonzero(moved & ever_active):
        track = np.vstack([nodes[:, i], final[i][None, :]])
        ax.plot(track[:, 0], track[:, 1], color=ACTIVE_COLOR, lw=1.0, alpha=0.8)
    ax.plot(a["target"][:, 0], a["target"][:, 1], color=TARGET_COLOR, lw=2.0, label="target")
    est = a["estimate"]
    ax.plot(est[:, 0], est[:, 1], ".", color=ESTIMATE_COLOR, ms=3, label="estimate")
    ax.scatter(
        nodes[0, :, 0], nodes[0, :, 1], s=12, marker="x", color="#999999", label="start", zorder=3
    )
    ax.scatter(
        final[:, 0], final[:, 1], s=30, c=colors, edgecolors="black", linewidths=0.5, zorder=4
    )
    ax.plot(*a["target"][-1], "*", color=TARGET_COLOR, ms=14, mec="black", zorder=5)
    draw_ellipse(ax, a, len(a["t"]) - 1, lw=1.2, label="2-sigma ellipse (end)")
    ax.plot([], [], color=ACTIVE_COLOR, label="active nodes' paths")
    ax.plot([], [], color=RNG_COLOR, label="RNG edges (end)")
    ax.scatter([], [], s=30, color=ACTIVE_COLOR, edgecolors="black", label="active node")
    ax.scatter([], [], s=30, color=IDLE_COLOR, edgecolors="black", label="idle node")
    if not alive[-1].all():
        ax.scatter([], [], s=30, color=DEAD_COLOR, edgecolors="black", label="dead node")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    if plume is not None:
        step = int(a["density_steps"][plume_field_at(run, len(a["t"]) - 1)])
        bar = fig.colorbar(plume, ax=ax, orientation="horizontal", fraction=0.05, pad=0.1)
        bar.set_label(f"gas density at step {step} (shaded from the detection threshold)")
    ax.set_title(f"{run.title}: step {len(a['t']) - 1}, sensing radius {run.sensing_radius:g} m")
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")  # (a wide field leaves bands above and below)
    plt.close(fig)


def draw_ellipse(ax: plt.Axes, a: dict[str, np.ndarray], step: int, **style: Any) -> None:
    """The 2-sigma ellipse of the network estimate of `step` (the best node's, from its
    recorded covariance), above the target's star; nothing in a step without an estimate."""
    best = int(a["best_node"][step])
    if best < 0:
        return
    centre = np.asarray(a["node_estimate"][step, best], float)
    cov = _estimate_cov(a, step, best)
    if not (np.isfinite(centre).all() and np.isfinite(cov).all()):
        return
    ring = ellipse_points(centre[None, :], cov, sides=48)[0]
    ax.plot(ring[:, 0], ring[:, 1], color=ESTIMATE_COLOR, zorder=6, **style)


def _estimate_cov(a: dict[str, np.ndarray], step: int, i: int) -> np.ndarray:
    """The (1, 2, 2) position covariance of the network estimate of `step`, node i's: the
    recorded `estimate_cov`; a run.npz without it keeps det P only, and the ellipse is then
    the circle of the same area (radius (det P)^(1/4) per axis)."""
    if "estimate_cov" in a and a["estimate_cov"].shape[1:] == (4, 4):
        cov = np.asarray(a["estimate_cov"][step, :2, :2], float)
        if np.isfinite(cov).all():
            return cov[None]
    det = float(a["node_det_p"][step, i])
    s = np.sqrt(max(det, 0.0))
    return np.array([[[s, 0.0], [0.0, s]]])


def _isolated(values: np.ndarray) -> np.ndarray:
    """The finite values without a finite neighbour, where a line draws nothing (the one
    step of a one-step run, or a step between two without an estimate)."""
    finite = np.isfinite(values)
    before = np.concatenate([[False], finite[:-1]])
    after = np.concatenate([finite[1:], [False]])
    return finite & ~before & ~after


def _mark_isolated(ax: plt.Axes, t: np.ndarray, values: np.ndarray, color: str) -> None:
    """A dot at each isolated value of a series drawn as a line (see `_isolated`)."""
    alone = _isolated(np.asarray(values, float))
    ax.plot(t[alone], np.asarray(values)[alone], "o", color=color, ms=4)


def _error_panel(ax: plt.Axes, run: RunData, err: np.ndarray) -> None:
    """The error over time and the run's error as its summary gives it: a point run's RMSE
    (rmse_m) over every step with an estimate; a source run's source error (source_error_m),
    the RMS after the burn-in, whose steps are shaded."""
    t = run.arrays["t"]
    ax.plot(t, err, color=ESTIMATE_COLOR, lw=1.2)
    if run.target_kind == "source":
        burn_in = run.source_burn_in_steps
        ax.set_ylabel("source error (m)")
        level = source_error_m(run.arrays["estimate"], run.arrays["target"], burn_in)
        label = f"source error {level:.2f} m (RMS after the burn-in)" if level is not None else ""
        if burn_in > 0:
            end = t[burn_in] if burn_in < len(t) else t[-1]
            ax.axvspan(
                t[0], end, color="gray", alpha=0.15, lw=0, label=f"burn-in ({burn_in} steps)"
            )
    else:
        ax.set_ylabel("error (m)")
        finite = np.isfinite(err)
        level = float(np.sqrt(np.mean(err[finite] ** 2))) if finite.any() else None
        label = f"RMSE {level:.2f} m" if level is not None else ""
    if level is not None:
        ax.axhline(level, color="gray", ls="--", lw=0.8, label=label)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def metrics(run: RunData, path: Path) -> None:
    """Error, det P, active nodes and cumulative distance over time; a value that a line
    cannot show (no neighbour) is a dot."""
    a = run.arrays
    t = a["t"]
    err = np.linalg.norm(a["estimate"] - a["target"], axis=1)
    dist = np.cumsum(np.linalg.norm(a["moves"], axis=2).sum(axis=1))
    active = a["active"].sum(axis=1)
    fig, axes = plt.subplots(4, 1, figsize=(7.5, 8.0), dpi=110, sharex=True)
    _error_panel(axes[0], run, err)
    axes[1].semilogy(t, a["det_p"], color=RNG_COLOR, lw=1.2)
    axes[1].set_ylabel("det P (m^4)")
    axes[2].step(t, active, where="post", color=ACTIVE_COLOR, lw=1.2)
    axes[2].set_ylabel("active nodes")
    axes[2].yaxis.set_major_locator(MaxNLocator(integer=True))
    axes[2].set_ylim(-0.5, max(int(active.max()), 1) + 0.5)  # a constant count too: from 0
    axes[3].plot(t, dist, color=IDLE_COLOR, lw=1.2)
    series = ((err, ESTIMATE_COLOR), (a["det_p"], RNG_COLOR), (active, ACTIVE_COLOR))
    for ax, (values, color) in zip(axes, (*series, (dist, IDLE_COLOR)), strict=True):
        _mark_isolated(ax, t, values, color)
    axes[3].set_ylabel("distance (m)")
    axes[3].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].set_title(run.title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _shape_like_the_field(fig: plt.Figure, field: tuple[float, float, float, float]) -> None:
    """Size `fig` (one axes) so that its axes have the shape of the padded field and the
    area of GIF_SIZE's, with fixed margins (inches) for the title and the tick labels: a
    wide field is drawn wide, not as a strip across a square frame."""
    x0, y0, x1, y1 = field
    pad = 0.1 * max(x1 - x0, y1 - y0)
    shape = (y1 - y0 + pad) / (x1 - x0 + pad)  # height / width, as _field_axes pads it
    left, right, bottom, top = GIF_MARGINS
    side = math.sqrt((GIF_SIZE[0] - left - right) * (GIF_SIZE[1] - bottom - top))
    width, height = side / math.sqrt(shape) + left + right, side * math.sqrt(shape) + bottom + top
    fig.set_size_inches(width, height)
    fig.subplots_adjust(
        left=left / width, right=1 - right / width, bottom=bottom / height, top=1 - top / height
    )


def animation(run: RunData, path: Path, max_frames: int = MAX_FRAMES, fps: int = 8) -> int:
    """run.gif: the run at up to `max_frames` evenly spaced steps; returns the frame count."""
    a = run.arrays
    k = len(a["t"])
    frames = np.unique(np.linspace(0, k - 1, min(k, max_frames)).round().astype(int))
    fig, ax = plt.subplots(figsize=GIF_SIZE, dpi=64)
    _shape_like_the_field(fig, run.field)
    obstacles = ObstacleTimeline(run)  # the frames come in increasing order

    def draw(f: int) -> None:
        ax.clear()
        _field_axes(ax, run)
        draw_plume(ax, run, f)
        for patch in obstacles.patches(f):  # where they stand at the start of step f
            ax.add_patch(patch)
        nodes, act, alive = a["nodes"][f], a["active"][f], a["alive"][f]
        colors = [
            ACTIVE_COLOR if act[i] else (IDLE_COLOR if alive[i] else DEAD_COLOR)
            for i in range(nodes.shape[0])
        ]
        ax.add_collection(_sensing_discs(nodes, run.sensing_radius, colors))
        edges = rng_edges(nodes, alive, run.comm_radius)
        ax.add_collection(LineCollection(edges, colors=RNG_COLOR, linewidths=0.7, alpha=0.7))
        ax.scatter(
            nodes[:, 0], nodes[:, 1], s=18, c=colors, edgecolors="black", linewidths=0.4, zorder=3
        )
        ax.plot(a["target"][: f + 1, 0], a["target"][: f + 1, 1], color=TARGET_COLOR, lw=1.2)
        ax.plot(*a["target"][f], "*", color=TARGET_COLOR, ms=11, mec="black", zorder=5)
        est = a["node_estimate"][f][act]
        ax.scatter(est[:, 0], est[:, 1], s=10, color=ESTIMATE_COLOR, zorder=4)
        draw_ellipse(ax, a, f, lw=1.0)
        ax.set_title(f"t = {a['t'][f]:.0f} s, active {int(act.sum())}", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.xaxis.label.set_size(8)
        ax.yaxis.label.set_size(8)

    anim = FuncAnimation(fig, draw, frames=frames, interval=1000 / fps)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return len(frames)


def write_report(run_dir: Path, out_dir: Path | None = None, gif: bool = True) -> list[Path]:
    """snapshot.png, metrics.png and run.gif of a run; returns the files written. Each is
    drawn into a temporary file and renamed into place, so that a Ctrl-C (KeyboardInterrupt)
    while one is drawn leaves the picture there was before, not part of a new one."""
    run = load_run(run_dir)
    out = Path(out_dir or run_dir)
    written = [out / "snapshot.png", out / "metrics.png"] + ([out / "run.gif"] if gif else [])
    temporary, path = None, out
    try:
        out.mkdir(parents=True, exist_ok=True)
        for path, draw in zip(written, (snapshot, metrics, animation), strict=False):
            temporary = path.with_name(f".{path.stem}.tmp{path.suffix}")
            with naming_file(temporary, path):
                draw(run, temporary)
                os.replace(temporary, path)
        temporary = None
    except OSError as exc:  # a full disk too: its pictures drawn before are kept
        plt.close("all")
        raise ReportError(f"{write_failure(exc, path)}; allowed: {write_fix(exc)}") from None
    finally:
        if temporary is not None:
            temporary.unlink(missing_ok=True)
    return written
