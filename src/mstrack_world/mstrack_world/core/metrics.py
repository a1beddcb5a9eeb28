"""Run metrics, computed the same way for `mstrack run` and `mstrack sim` (see README)."""

from __future__ import annotations

from typing import Any

import numpy as np

from mstrack_world.core.world import disc_graph_connected


def run_metrics(
    target: np.ndarray,
    estimate: np.ndarray,
    det_p: np.ndarray,
    nodes: np.ndarray,
    moves: np.ndarray,
    active: np.ndarray,
    alive: np.ndarray,
    comm_radius: float,
    sensing_radius: float,
) -> dict[str, Any]:
    """Metrics of one run from its recorded arrays (K steps, N nodes).

    target, estimate (K,2); det_p (K,); nodes (K,N,2) positions at the start of each step;
    moves (K,N,2) displacements the world applied; active, alive (K,N) bool.
    Steps without any estimate have NaN estimate and det_p.
    """
    k = target.shape[0]
    has = np.isfinite(estimate).all(axis=1)
    err2 = np.sum((estimate - target) ** 2, axis=1)
    d_target = np.linalg.norm(nodes - target[:, None, :], axis=2)
    covered = np.any(active & alive & (d_target <= sensing_radius), axis=1)
    connected = np.array([disc_graph_connected(nodes[i][alive[i]], comm_radius) for i in range(k)])
    per_node = np.linalg.norm(moves, axis=2).sum(axis=0)
    return {
        "rmse_m": float(np.sqrt(err2[has].mean())) if has.any() else float("nan"),
        "mean_det_p": float(det_p[has].mean()) if has.any() else float("nan"),
        "tracked": float(has.mean()) if k else 0.0,
        "coverage": float(covered.mean()) if k else 0.0,
        "connected": float(connected.mean()) if k else 0.0,
        "active_nodes_mean": float(active.sum(axis=1).mean()) if k else 0.0,
        "moved_nodes": int(np.count_nonzero(per_node > 1e-9)),
        "distance_m": float(per_node.sum()),
    }


def source_error_m(estimate: np.ndarray, target: np.ndarray, burn_in_steps: int) -> float | None:
    """The error of a source run (README, "Metrics"): the RMS distance between the network's
    estimate (K,2) and the source (K,2) over the steps after the first `burn_in_steps`
    that have an estimate; None if there is no such step."""
    err2 = np.sum((estimate - target) ** 2, axis=1)[burn_in_steps:]
    ok = np.isfinite(err2)
    return float(np.sqrt(err2[ok].mean())) if ok.any() else None
