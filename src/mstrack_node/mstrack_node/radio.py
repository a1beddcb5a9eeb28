"""A lossy radio receiver, in the shell around the algorithm core (pure numpy, no rclpy).

`--drop P`: every node drops each report it receives from another node with probability P.
The draw for (seed, receiver, sender, step) is a counter-based hash, so it does not depend
on the order in which rows arrive or on which other nodes are alive: the rclpy sensor node
and the reference simulator (`mstrack sim --drop P`) drop exactly the same reports.

Connectivity with lost reports. The core keeps every RNG edge (i, j) of the start of a step
within r_c because *both* ends stay within r_c/2 of the edge's midpoint. A node i that lost
j's report does not know that edge. Two facts make up for it:

* Losing reports only removes rows, never adds false ones, so the RNG edges a node computes
  from what it did hear contain every true RNG edge to a node it heard (a missing witness can
  only add edges). The end j that heard i therefore still keeps within r_c/2 of the midpoint.
* The end i that lost j's report knows that it lost it (the radio tells a corrupted frame
  from silence) and where j was when i last heard it, m steps ago. Nodes move at most
  s = max_speed * dt per step (the world enforces it), so now d_ij <= D = |p_i - p_j'| + m s.
  If i moves at most (r_c - D) / 2, then |p_i(k+1) - mid| <= d_ij/2 + (r_c - d_ij)/2, and with
  j within r_c/2 of mid the edge ends no longer than r_c. If both ends lost each other, both
  move at most (r_c - D)/2 and the edge grows by at most r_c - d_ij.

So the receiver keeps the last known position of every node it heard (the stand-in) and caps
the step of its node: the core gets an ordinary, smaller `max_speed` (or `mobile: false` when
the cap is zero, e.g. for a node never heard). Feeding the stand-in to the core as a
neighbour row instead would not be safe: a stale position moves the edge midpoint by up to
m s / 2 and can act as a false RNG witness that removes a true edge. A node whose stand-in is
surely out of range (|p_i - p_j'| - m s > r_c) imposes no cap.

The stand-ins come from every row of the world's radio bundle that got through, in range or
not (a real radio would only hear nodes within r_c; there a lost frame from a sender never
heard means "hold still", as here). A node never heard imposes a cap of zero, so every lost
report is covered. Not covered: a node that is alive but missed the world's report deadline
is absent from the bundle altogether (not lost), so its neighbours do not know to cap their
step; it holds still itself (it gets no bundle with its row), which bounds its edges' growth
by one neighbour step. With P = 0.2 on config/point_target.yaml `connected` stays 1.0
(test/unit/test_radio.py, test/system/test_faults.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_node.core.tracker import TrackerParams

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser of uint64 values (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + _GOLDEN
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


def drop_draws(seed: int, receiver: int, step: int, senders: np.ndarray) -> np.ndarray:
    """Uniform numbers in [0, 1), one per sender, fixed by (seed, receiver, sender, step)."""
    s = np.asarray(senders, dtype=np.int64).astype(np.uint64)
    h = _mix(np.full(s.shape, np.uint64(seed & 0xFFFFFFFFFFFFFFFF), dtype=np.uint64))
    h = _mix(h ^ np.uint64(receiver))
    h = _mix(h ^ np.uint64(step & 0xFFFFFFFFFFFFFFFF))
    h = _mix(h ^ s)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass
class LossyReceiver:
    """The receiving side of one node's radio: drops, stand-ins and the step cap."""

    node_id: int
    probability: float
    seed: int
    comm_radius: float
    max_step: float  # max_speed * dt: how far any node moves in one step
    last_heard: dict[int, tuple[int, float, float]] = field(default_factory=dict)
    dropped: int = 0

    def receive(self, step: int, own_xy: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, float]:
        """The report rows of `step` that get through, and the largest step (m) the node may
        take this step (module docstring). Own rows always get through."""
        ids = rows[:, Rep.ID].astype(np.int64)
        others = ids != self.node_id
        lost = np.zeros(rows.shape[0], bool)
        if self.probability > 0 and rows.shape[0]:
            lost = others & (drop_draws(self.seed, self.node_id, step, ids) < self.probability)
        kept = rows[~lost]
        for row in kept:
            j = int(row[Rep.ID])
            if j != self.node_id:
                self.last_heard[j] = (step, float(row[Rep.X]), float(row[Rep.Y]))
        self.dropped += int(lost.sum())
        cap = self.max_step
        for j in ids[lost]:
            heard = self.last_heard.get(int(j))
            if heard is None:
                return kept, 0.0  # somewhere unknown: hold still
            then, x, y = heard
            slack = (step - then) * self.max_step
            dist = float(np.hypot(own_xy[0] - x, own_xy[1] - y))
            if dist - slack > self.comm_radius:
                continue  # surely out of range
            cap = min(cap, max(0.0, 0.5 * (self.comm_radius - dist - slack)))
        return kept, cap


def capped_params(params: TrackerParams, cap: float) -> TrackerParams:
    """The core's parameters for a node whose step is capped at `cap` metres."""
    limit = params.max_speed * params.dt
    if cap >= limit:
        return params
    if cap <= 0.0:
        return replace(params, mobile=False)
    return replace(params, max_speed=cap / params.dt)
