"""What a run records step by step, and how it is written: `summary.json` and `run.npz`."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mstrack_node.core.linalg import det2
from mstrack_node.core.tracker import NodeState, network_estimate
from mstrack_world.core.metrics import run_metrics


@dataclass
class RunRecorder:
    """Accumulates one row per step; the same for the reference simulator and the ROS world."""

    node_count: int
    rows: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(
        self,
        t: float,
        target: np.ndarray,
        nodes: np.ndarray,
        moves: np.ndarray,
        state: NodeState,
        alive: np.ndarray,
    ) -> None:
        """Record step k: true target, node positions at the start of the step, the moves
        the world applied, and every node's state after the step."""
        mean, det_p, best = network_estimate(state)
        node_det = np.where(state.has_estimate, det2(state.cov[:, :2, :2]), np.nan)
        node_est = np.where(state.has_estimate[:, None], state.mean[:, :2], np.nan)
        row = {
            "t": np.float64(t),
            "target": np.asarray(target, float).copy(),
            "estimate": mean[:2],
            "det_p": np.float64(det_p),
            "best_node": np.int64(best),
            "nodes": np.asarray(nodes, float).copy(),
            "moves": np.asarray(moves, float).copy(),
            "active": state.has_estimate.copy(),
            "alive": np.asarray(alive, bool).copy(),
            "node_estimate": node_est,
            "node_det_p": node_det,
        }
        for key, value in row.items():
            self.rows.setdefault(key, []).append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded rows stacked over steps."""
        return {key: np.stack(values) for key, values in self.rows.items()}


def summarize(
    arrays: dict[str, np.ndarray],
    scenario_path: str,
    mode: str,
    seed: int,
    dt: float,
    comm_radius: float,
    sensing_radius: float,
    wall_s: float,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary of a run (README, "Metrics")."""
    steps = int(arrays["t"].shape[0])
    metrics = run_metrics(
        arrays["target"],
        arrays["estimate"],
        arrays["det_p"],
        arrays["nodes"],
        arrays["moves"],
        arrays["active"],
        arrays["alive"],
        comm_radius,
        sensing_radius,
    )
    summary: dict[str, Any] = {
        "scenario": scenario_path,
        "mode": mode,
        "seed": seed,
        "nodes": int(arrays["nodes"].shape[1]),
        "steps": steps,
        "dt_s": dt,
        **metrics,
        "wall_s": round(wall_s, 4),
        "steps_per_s": round(steps / wall_s, 3) if wall_s > 0 else None,
    }
    summary.update(extra or {})
    return summary


def write_run(out_dir: str | Path, summary: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write summary.json and run.npz into out_dir, each atomically (temp file, rename)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".run.npz.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, out / "run.npz")
    tmp_json = out / ".summary.json.tmp"
    tmp_json.write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n")
    os.replace(tmp_json, out / "summary.json")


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
