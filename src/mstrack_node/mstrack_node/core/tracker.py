"""One lockstep step of the distributed tracker for a batch of nodes.

The rclpy sensor node calls `node_step` with a batch of one, the reference simulator with a
batch of all nodes; both build the inputs with `neighbours_from_reports` from the same
report rows, so there is one implementation of the algorithm.

Per step k, for each node i (Section II-B, III-A):
1. Neighbour estimates in the reports are posteriors of step k-1; they are predicted to k.
2. Roles: a node without an estimate that detects the target or that a neighbour names in
   its wake list adopts the best (smallest det P) neighbour estimate: the hand-off. With
   no estimate around, a node that detects the target together with at least
   `min_detections - 1` neighbours starts a track from its grid posterior.
3. Active nodes (those holding an estimate) fuse their own and their neighbours' amplitudes
   and silences (`fuse_measurements`: the grid posterior of `grid_update` by default, or
   the paper's iterated EKF). Predictions follow the world's turning target and respect
   the field (the part of the predicted Gaussian beyond a wall is reflected).
   A track restarts from the grid posterior when the sensing ranges contradict it or when
   the detecting sensors' residuals fail a chi-square test (the update found a wrong mode).
   Beyond the paper, with `neighbour_mix` w > 0 a track that an active neighbour's
   contradicts is first replaced by the moments of the mixture (1 - w) own + w
   neighbour's, so that the readings choose between the two (step 1b).
4. A node drops its track when the estimate has left its release radius and it does not
   detect the target, or when the position variance exceeds `lost_variance`.
5. Active nodes take one step of max J, with Q evaluated on the information a linearised
   update would use (noise plus linearization variance under the predicted covariance): Q then
   has a finite standoff instead of a pole at the target. Idle nodes stay where they are,
   as in the paper; with `idle_return` (off by default, beyond the paper) they return
   towards their deployment position under the same speed, connectivity and field
   limits, so that hand-offs leave no coverage holes behind.
6. Active nodes name the idle neighbours within `wake_radius` of the predicted target
   (beyond the paper, with `wake_spread` c > 0: within wake_radius + c sd of the predicted
   position's major axis, so that a broad track wakes the nodes it may reach).

With a range scan (obstacles, Section III-B) every step also turns the scan into virtual
nodes (phi' in U, eq. 20-21) and the hard obstacle constraint of `core/obstacles.py`; an
idle node that a moving obstacle comes too close to steps out of its way (beyond the
paper, whose idle nodes never move: standing still would be a collision).

With `target_kind: source` (Section IV) the measurement is the gas density at the node,
the estimate is the source state [s, v] of `core/source.py`, a node detects when its
density reaches `gas_threshold`, and Q is eq. (24)-(26) plus, beyond the paper,
`information_weight` times the information a reading at the candidate position would give
on the node's source hypotheses (`source.information_gain`); a track starts around the
node whose own reading rose, if the readings in reach show gas beyond noise, and is lost
when its main mode's position variance exceeds `lost_variance`. Rose: by RISE_SD sd since
the last step (a source that approaches), or, where no neighbour holds a track, over the
last 2 RISE_WINDOW steps, the mean of the newer half above the older's (a source that
stands still: its plume accumulates, but by less than noise a step); an old trail thins
where it lies, and starts none there. Beyond the paper, with `neighbour_mix` a node whose
track an active neighbour's contradicts keeps that share of its prior near the
neighbour's track (`source.mix_in_hypothesis`), so that the readings decide between the
two; roles, hand-off and motion are otherwise those of the point target.

`TrackerParams.policy` selects the motion of step 5 (the baselines of issue 5):
- `paper`: as above.
- `static`: nobody moves (also `mobile: false`).
- `greedy`: every node that detects the target steps straight towards the predicted
  estimate (its own when active, else the best neighbour's) at full speed, stopping on it;
  the connectivity constraint of the paper and, with obstacles, the hard obstacle
  constraint are kept (the step is cut back to the feasible set), so only the motion rule
  differs.
- `all-active`: no idle nodes. Every node without a track adopts the best neighbour's
  whenever there is one (detecting or not, woken or not) and keeps it however far the
  estimate is (no release radius: only a track whose variance exceeds `lost_variance`,
  or one contradicted that cannot restart (step 3b, as under every policy), is dropped,
  and is re-adopted from a neighbour); every active node runs the filter and the max-J
  step.
- `fisher`: the nodes run the paper's roles and filter but do not move themselves; the
  world's centralized planner (mstrack_world/core/planner.py) moves the active nodes.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.special import chdtri

from mstrack_msgs_py.records import (
    MAX_ABS_MEAN,
    MAX_COV_CONDITION,
    MAX_COV_EIGENVALUE,
    MAX_WAKE,
    MIN_COV_EIGENVALUE,
    NO_WAKE,
    ObservationColumns,
    ReportColumns,
    valid_estimates,
)
from mstrack_node.core.connectivity import feasible_fraction, rng_neighbours
from mstrack_node.core.estimation import (
    BAND_MARGIN,
    Readings,
    bounded_covariance,
    grid_initial_estimate,
    grid_update,
    information_update,
    mixture_moments,
    predict,
)
from mstrack_node.core.linalg import det2, inv2, major_axis_variance, planar_norm
from mstrack_node.core.motion import MotionProblem, best_step
from mstrack_node.core.obstacles import keepout_fraction, nearby, scan_points, virtual_nodes
from mstrack_node.core.quality import measurement_information
from mstrack_node.core.sensing import amplitude, linearization_variance
from mstrack_node.core.source import (
    PlumeModel,
    information_hypotheses,
    make_still,
    mix_in_hypothesis,
    particle_generators,
    predict_particles,
    reflect_particles,
    sample_particles,
    source_initial_estimate,
    source_quality_problem,
    source_residual_outlier,
    source_update,
)

MAX_VIRTUAL = 8  # virtual nodes a node keeps (the nearest)
STILL_SHARE = 0.5  # a new source track's prior share of the still model (still_switch > 0)


@dataclass(frozen=True)
class TrackerParams:
    """Parameters shared by every node (see config/point_target.yaml for their meaning)."""

    dt: float = 1.0
    comm_radius: float = 30.0
    sensing_radius: float = 25.0
    amplitude: float = 100.0
    max_speed: float = 3.0
    alpha: float = 1.0
    beta: float = 0.001
    mass: float = 1.0
    stretch_start: float = 0.8
    accel_psd: float = 1.0
    turn_sd: float = 0.0  # rad per step: the turning-target part of W (0: the paper's W)
    speed_prior_sd: float = 5.0
    wake_radius: float = 25.0
    release_radius: float = 35.0
    lost_variance: float = 100.0
    min_detections: int = 2
    measurement_update: str = "grid"  # "grid" (grid_update) or "iekf" (eq. 12)
    grid_ranges: bool = False  # the grid update also uses the sensing-range limits and silences
    cell_average: str = "per_sensor"  # the grid update's cell average (CELL_AVERAGES)
    iekf_iterations: int = 3
    field: tuple[float, float, float, float] = (0.0, 0.0, 120.0, 120.0)
    mobile: bool = True
    idle_return: bool = False
    target_kind: str = "point"  # "point" (Section III) or "source" (Section IV)
    safe_distance: float = 3.0  # delta_3 of eq. (19) (m)
    obstacle_margin: float = 0.5  # the hard clearance kept from every scan point (m)
    obstacle_max_speed: float = 0.0  # fastest obstacle (m/s): end points keep margin + v_o dt
    source_rate: float = 100.0
    diffusion: float = 1.0
    plume_cell: float = 2.0
    wind: tuple[float, float] = (0.0, 0.0)
    model_puffs: int = 30
    model_rel_error: float = 0.2
    gas_threshold: float = 0.5
    source_particles: int = 5000  # particles of a node's source filter (core/source.py)
    quality_amplitude: float = 10.0  # a of the point sensing model in the source's Q (eq. 24)
    information_weight: float = 0.0  # weight of the information term in the source's Q
    neighbour_mix: float = 0.0  # prior share of a neighbour's contradicting track (both kinds)
    still_switch: float = 0.0  # source filter: per-step probability of a still <-> moving switch
    wake_spread: float = 0.0  # sd of the predicted position's major axis added to wake_radius
    policy: str = "paper"

    @property
    def motion_policy(self) -> str:
        """The policy in force: `static` when `mobile` is false, else `policy`."""
        return "static" if not self.mobile else self.policy

    @property
    def plume_model(self) -> PlumeModel:
        """The node's model of the plume (core/source.py)."""
        return PlumeModel(
            self.source_rate,
            self.diffusion,
            self.dt,
            self.plume_cell,
            self.wind,
            self.model_puffs,
            self.model_rel_error,
        )


@dataclass(frozen=True)
class Scans:
    """Map-aligned range scans of a batch of nodes (a sensor_msgs/LaserScan each)."""

    ranges: np.ndarray  # (B,A), inf where a beam hits nothing; 0 inside an obstacle
    angle_min: float
    angle_increment: float
    range_max: float
    # (B,A): a node inside an obstacle, how far along each beam it leaves the obstacles
    # (inf beyond range_max); NaN rows for nodes outside; None: no node is inside
    exits: np.ndarray | None = None


@dataclass(frozen=True)
class ObstacleView:
    """What a batch of nodes makes of its scans: virtual nodes and the hard constraint."""

    virtual: np.ndarray  # (B,MAX_VIRTUAL,2)
    virtual_mask: np.ndarray
    keep: np.ndarray  # (B,K,2) scan points within reach of a step
    keep_mask: np.ndarray
    path_radius: float
    end_radius: float
    safe_distance: float
    inside: np.ndarray | None = None  # (B,) nodes inside an obstacle (None: none is)
    exit_points: np.ndarray | None = None  # (B,A,2) where each beam leaves the obstacles
    exit_mask: np.ndarray | None = None  # (B,A) beams that leave within range_max

    def take(self, index: np.ndarray) -> dict:
        """MotionProblem keyword arguments for the sub-batch `index`."""
        out = dict(
            virtual=self.virtual[index],
            virtual_mask=self.virtual_mask[index],
            keep_points=self.keep[index],
            keep_mask=self.keep_mask[index],
            path_radius=self.path_radius,
            end_radius=self.end_radius,
            safe_distance=self.safe_distance,
        )
        if self.inside is not None and np.any(self.inside[index]):
            out.update(
                inside=self.inside[index],
                exit_points=self.exit_points[index],
                exit_mask=self.exit_mask[index],
            )
        return out


def obstacle_view(p: TrackerParams, own: np.ndarray, scans: Scans) -> ObstacleView:
    """Virtual nodes (eq. 19) and the scan points that bound a step, for nodes at own (B,2)."""
    pts, hit = scan_points(
        own, scans.ranges, scans.angle_min, scans.angle_increment, scans.range_max
    )
    virt, vmask = virtual_nodes(pts, hit, scans.ranges, p.safe_distance, MAX_VIRTUAL)
    end_radius = p.obstacle_margin + p.obstacle_max_speed * p.dt
    keep, kmask = nearby(pts, hit, scans.ranges, end_radius + p.max_speed * p.dt + 1e-9)
    view = ObstacleView(virt, vmask, keep, kmask, p.obstacle_margin, end_radius, p.safe_distance)
    if scans.exits is None:
        return view
    inside = ~np.isnan(scans.exits).all(axis=1)
    if not np.any(inside):
        return view
    exits, ok = scan_points(own, scans.exits, scans.angle_min, scans.angle_increment, np.inf)
    return replace(view, inside=inside, exit_points=exits, exit_mask=ok)


POLICIES = ("paper", "static", "greedy", "all-active", "fisher")
MEASUREMENT_UPDATES = ("grid", "iekf")


@dataclass(frozen=True)
class NodeState:
    """What each node carries from one step to the next; arrays over a batch of B nodes."""

    has_estimate: np.ndarray  # (B,) bool: active
    mean: np.ndarray  # (B,4) posterior of the last step
    cov: np.ndarray  # (B,4,4)
    wake: np.ndarray  # (B,MAX_WAKE) ids named for waking, NO_WAKE where unused
    home: np.ndarray | None = None  # (B,2) deployment position; NaN (or None) before the first step
    # (B,H) own measurements of the last H <= RISE_HISTORY steps, newest last (NaN before)
    recent_z: np.ndarray | None = None
    particles: np.ndarray | None = None  # (B,N,4) source filter particles (source targets)
    log_weights: np.ndarray | None = None  # (B,N) their log weights (up to a constant)

    @staticmethod
    def initial(count: int) -> NodeState:
        """Nodes that hold no estimate yet."""
        cov = np.tile(np.eye(4), (count, 1, 1))
        return NodeState(
            np.zeros(count, bool),
            np.zeros((count, 4)),
            cov,
            np.full((count, MAX_WAKE), NO_WAKE),
            np.full((count, 2), np.nan),
            np.full((count, RISE_HISTORY), np.nan),
        )

    @staticmethod
    def concatenate(parts: list[NodeState]) -> NodeState:
        """The batches `parts` one after the other (fields that are None stay None)."""
        return NodeState(
            **{
                f.name: None
                if getattr(parts[0], f.name) is None
                else np.concatenate([getattr(part, f.name) for part in parts])
                for f in fields(NodeState)
            }
        )

    def take(self, index: np.ndarray) -> NodeState:
        """The sub-batch `index`."""
        return NodeState(
            self.has_estimate[index],
            self.mean[index],
            self.cov[index],
            self.wake[index],
            None if self.home is None else self.home[index],
            None if self.recent_z is None else self.recent_z[index],
            None if self.particles is None else self.particles[index],
            None if self.log_weights is None else self.log_weights[index],
        )


@dataclass(frozen=True)
class Neighbours:
    """One-hop neighbour reports of each node, padded to M and sorted by id."""

    mask: np.ndarray  # (B,M) bool, False for padding
    ids: np.ndarray  # (B,M)
    pos: np.ndarray  # (B,M,2)
    detected: np.ndarray  # (B,M) bool
    z: np.ndarray  # (B,M)
    noise_var: np.ndarray  # (B,M)
    active: np.ndarray  # (B,M) bool
    mean: np.ndarray  # (B,M,4)
    cov: np.ndarray  # (B,M,4,4)
    wake: np.ndarray  # (B,M,MAX_WAKE)

    @staticmethod
    def concatenate(parts: list[Neighbours]) -> Neighbours:
        """The batches `parts` one after the other, padded to the widest M with what
        `neighbours_from_reports` pads with."""
        width = max(part.mask.shape[1] for part in parts)

        def padded(name: str, part: Neighbours) -> np.ndarray:
            a = getattr(part, name)
            fill = {"noise_var": 1.0, "wake": NO_WAKE}.get(name, 0)
            extra = np.full((a.shape[0], width - a.shape[1], *a.shape[2:]), fill, a.dtype)
            return np.concatenate([a, extra], axis=1)

        return Neighbours(
            **{
                f.name: np.concatenate([padded(f.name, part) for part in parts])
                for f in fields(Neighbours)
            }
        )


def compose_reports(ids: np.ndarray, observations: np.ndarray, state: NodeState) -> np.ndarray:
    """Report rows (B, ReportColumns.WIDTH) that the nodes broadcast at the start of a step."""
    c, o = ReportColumns, ObservationColumns
    rows = np.zeros((ids.shape[0], c.WIDTH))
    rows[:, c.ID] = ids
    rows[:, c.STEP] = observations[:, o.STEP]
    rows[:, c.X] = observations[:, o.X]
    rows[:, c.Y] = observations[:, o.Y]
    rows[:, c.DETECTED] = observations[:, o.DETECTED]
    rows[:, c.Z] = np.where(observations[:, o.DETECTED] > 0, observations[:, o.Z], 0.0)
    rows[:, c.NOISE_VAR] = observations[:, o.NOISE_VAR]
    rows[:, c.ACTIVE] = state.has_estimate
    rows[:, c.MEAN] = np.where(state.has_estimate[:, None], state.mean, 0.0)
    rows[:, c.COV] = np.where(state.has_estimate[:, None], state.cov.reshape(-1, 16), 0.0)
    rows[:, c.WAKE] = state.wake
    return rows


def neighbours_from_reports(
    receiver_ids: np.ndarray, receiver_pos: np.ndarray, reports: np.ndarray, comm_radius: float
) -> Neighbours:
    """The reports each receiver (B) keeps: other nodes within r_c, sorted by id."""
    c = ReportColumns
    order = np.argsort(reports[:, c.ID], kind="stable")
    rows = reports[order]
    d = planar_norm(rows[None, :, c.X : c.Y + 1] - receiver_pos[:, None, :])
    keep = (d <= comm_radius) & (rows[None, :, c.ID] != receiver_ids[:, None])
    width = int(keep.sum(axis=1).max()) if keep.size else 0
    # stable sort of "not kept" moves kept rows to the front in id order
    slot = np.argsort(~keep, axis=1, kind="stable")[:, :width]
    mask = np.take_along_axis(keep, slot, axis=1)
    sel = rows[slot]  # (B,M,W)
    sel = np.where(mask[..., None], sel, 0.0)
    return Neighbours(
        mask=mask,
        ids=sel[..., c.ID],
        pos=sel[..., c.X : c.Y + 1],
        detected=mask & (sel[..., c.DETECTED] > 0),
        z=sel[..., c.Z],
        noise_var=np.where(mask, sel[..., c.NOISE_VAR], 1.0),
        active=mask & (sel[..., c.ACTIVE] > 0),
        mean=sel[..., c.MEAN],
        cov=sel[..., c.COV].reshape(*mask.shape, 4, 4),
        wake=np.where(mask[..., None], sel[..., c.WAKE], NO_WAKE),
    )


def _predict_batch(
    mean: np.ndarray, cov: np.ndarray, p: TrackerParams, which: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Predict tracks (..., 4) to the next step; with `which` (...) only those rows (the
    others, which nobody reads, are returned as they are)."""
    shape = mean.shape[:-1]
    m, c = mean.reshape(-1, 4).copy(), cov.reshape(-1, 4, 4).copy()
    rows = np.arange(m.shape[0]) if which is None else np.flatnonzero(which.reshape(-1))
    if rows.size:
        m[rows], c[rows] = predict(m[rows], c[rows], p.dt, p.accel_psd, p.field, p.turn_sd)
    return m.reshape(*shape, 4), c.reshape(*shape, 4, 4)


def _predictions_and_donor(
    p: TrackerParams, ids: np.ndarray, state: NodeState, nbrs: Neighbours
) -> tuple[np.ndarray, ...]:
    """Own and neighbours' tracks predicted to this step, whether an active neighbour names
    the node in its wake list, the best neighbour (smallest predicted det P_pos) and
    whether there is any: (mean, cov, nbr_mean, nbr_cov, woken, donor, has_donor)."""
    mean, cov = _predict_batch(state.mean, state.cov, p, state.has_estimate)
    nbr_mean, nbr_cov = _predict_batch(
        nbrs.mean, np.where(nbrs.active[..., None, None], nbrs.cov, np.eye(4)), p, nbrs.active
    )
    woken = np.any(nbrs.active[..., None] & (nbrs.wake == ids[:, None, None]), axis=(1, 2))
    nbr_det = np.where(nbrs.active, det2(nbr_cov[..., :2, :2]), np.inf)
    b = ids.shape[0]
    donor = np.argmin(nbr_det, axis=1) if nbrs.mask.shape[1] else np.zeros(b, int)
    return mean, cov, nbr_mean, nbr_cov, woken, donor, np.any(nbrs.active, axis=1)


def fuse_measurements(
    p: TrackerParams, mean: np.ndarray, cov: np.ndarray, readings: Readings
) -> tuple[np.ndarray, np.ndarray]:
    """The measurement update of `p.measurement_update` for predictions (B,4), (B,4,4) and
    the readings of the sensors that hear the target or are there and silent."""
    if p.measurement_update == "grid":
        return grid_update(
            mean,
            cov,
            readings,
            p.amplitude,
            p.sensing_radius,
            ranges=p.grid_ranges,
            cell_average=p.cell_average,
        )
    r = readings
    return information_update(
        mean, cov, r.sensors, r.z, r.noise_var, r.detected, p.amplitude, p.iekf_iterations
    )


def _start_tracks(
    p: TrackerParams, own: np.ndarray, readings: Readings
) -> tuple[np.ndarray, np.ndarray]:
    """New tracks (B,4), (B,4,4) around the nodes' own positions (B,2) from the readings."""
    return grid_initial_estimate(own, readings, p.amplitude, p.sensing_radius, p.speed_prior_sd)


def node_step(
    p: TrackerParams,
    ids: np.ndarray,
    observations: np.ndarray,
    state: NodeState,
    nbrs: Neighbours,
    scans: Scans | None = None,
) -> tuple[NodeState, np.ndarray]:
    """Advance every node of the batch by one step; returns the new state and u (B,2).

    `scans` (the nodes' range scans) enables obstacle avoidance; without it there are no
    obstacles."""
    step = _source_step if p.target_kind == "source" else _point_step
    new, u = step(p, ids, observations, state, nbrs, scans)
    return _reportable_tracks(new), u


def _point_step(
    p: TrackerParams,
    ids: np.ndarray,
    observations: np.ndarray,
    state: NodeState,
    nbrs: Neighbours,
    scans: Scans | None,
) -> tuple[NodeState, np.ndarray]:
    """node_step for a point target (module docstring)."""
    o = ObservationColumns
    b = ids.shape[0]
    own = observations[:, o.X : o.Y + 1]
    detected = observations[:, o.DETECTED] > 0
    z = np.where(detected, observations[:, o.Z], 0.0)
    own_var = observations[:, o.NOISE_VAR]

    # 1. predictions of own and neighbour tracks to step k
    mean, cov, nbr_mean, nbr_cov, woken, donor, has_donor = _predictions_and_donor(
        p, ids, state, nbrs
    )
    has = state.has_estimate.copy()
    # 1b. a track that an active neighbour's contradicts takes their mixture as its prior:
    # two tracks on the two crossings of the same rings otherwise never meet, and the wrong
    # one, heard by fewer sensors, can be the narrower
    mix, slot = _tracks_to_mix(p, has, mean, cov, nbr_mean, nbr_cov, nbrs)
    if mix.size:
        mean[mix], cov[mix] = mixture_moments(
            mean[mix], cov[mix], nbr_mean[mix, slot], nbr_cov[mix, slot], p.neighbour_mix
        )

    # 2. hand-off and track start
    policy = p.motion_policy
    if policy == "all-active":
        adopt = ~has & has_donor
    else:
        adopt = ~has & (detected | woken) & has_donor
    if np.any(adopt):
        mean = np.where(
            adopt[:, None], nbr_mean[np.arange(b), donor] if has_donor.any() else mean, mean
        )
        cov = np.where(adopt[:, None, None], nbr_cov[np.arange(b), donor], cov)
    all_pos = np.concatenate([own[:, None, :], nbrs.pos], axis=1)
    all_det = np.concatenate([detected[:, None], nbrs.detected], axis=1)
    all_z = np.concatenate([z[:, None], nbrs.z], axis=1)
    all_var = np.concatenate([own_var[:, None], nbrs.noise_var], axis=1)
    all_present = np.concatenate([np.ones((b, 1), bool), nbrs.mask], axis=1)
    readings = Readings(all_pos, all_z, all_var, all_det, all_present)
    start = ~has & ~adopt & detected & (all_det.sum(axis=1) >= p.min_detections)
    if np.any(start):
        s = np.flatnonzero(start)
        mean[s], cov[s] = _start_tracks(p, own[s], readings.take(s))

    # 3. fusion of own and neighbour measurements (tracks just started have used them)
    fuse = (has | adopt) & np.any(all_det, axis=1)
    if np.any(fuse):
        f = np.flatnonzero(fuse)
        mean[f], cov[f] = fuse_measurements(p, mean[f], cov[f], readings.take(f))
    active = has | adopt | start
    mean[:, :2] = np.clip(mean[:, :2], p.field[:2], p.field[2:])  # the target is in the field

    # 3b. a track that the sensing ranges or the residuals contradict restarts from the grid
    # posterior
    conflict = (
        active
        & ~start
        & (
            _contradicted(p, mean, cov, all_pos, all_det, all_present)
            | _residual_outlier(p, mean, cov, all_pos, all_z, all_var, all_det)
        )
    )
    restart = conflict & detected & (all_det.sum(axis=1) >= p.min_detections)
    if np.any(restart):
        s = np.flatnonzero(restart)
        mean[s], cov[s] = _start_tracks(p, own[s], readings.take(s))
    active = active & ~(conflict & ~restart)

    # 4. release
    dist = planar_norm(mean[:, :2] - own)
    var_pos = cov[:, 0, 0] + cov[:, 1, 1]
    left = (~detected & (dist > p.release_radius)) if policy != "all-active" else False
    release = active & (left | (var_pos > p.lost_variance))
    active = active & ~release

    # 5. motion of active nodes
    u = np.zeros((b, 2))
    next_mean, next_cov = predict(mean, cov, p.dt, p.accel_psd, p.field, p.turn_sd)
    target = next_mean[:, :2]
    edges = rng_neighbours(own, nbrs.pos, nbrs.mask, p.comm_radius)
    view = obstacle_view(p, own, scans) if scans is not None else None
    movers = active if policy in ("paper", "all-active") else np.zeros(b, bool)
    steered = movers
    if policy == "greedy":
        u, steered = _greedy_step(
            p, own, detected, active, target, nbr_mean, donor, has_donor, nbrs, edges, view
        )
    if np.any(movers):
        mv = np.flatnonzero(movers)
        sensing = nbrs.mask[mv] & (
            planar_norm(nbrs.pos[mv] - target[mv, None, :]) <= p.sensing_radius
        )
        # every measurement of step k+1 carries the information the filter will give it:
        # noise plus linearization variance under the predicted covariance
        pred_pos = next_cov[mv, :2, :2]
        nbr_r = nbrs.noise_var[mv] + linearization_variance(
            target[mv, None, :], nbrs.pos[mv], pred_pos[:, None], p.amplitude
        )
        base = inv2(pred_pos) + measurement_information(
            target[mv], nbrs.pos[mv], nbr_r, sensing, p.amplitude
        )
        # J's potential and the feasible set involve the RNG edges only: keep just those
        # slots, in id order (dropped slots added exact zeros / minima of 1, so the
        # numbers are the same, and cheaper with many neighbours)
        width = int(edges[mv].sum(axis=1).max()) if edges.shape[1] else 0
        slot = np.argsort(~edges[mv], axis=1, kind="stable")[:, :width]
        problem = MotionProblem(
            own=own[mv],
            own_var=own_var[mv],
            target=target[mv],
            base_info=base,
            nbr=np.take_along_axis(nbrs.pos[mv], slot[..., None], axis=1),
            edges=np.take_along_axis(edges[mv], slot, axis=1),
            **_motion_constants(p),
            max_step=p.max_speed * p.dt,
            cov_pos=pred_pos,
            **(view.take(mv) if view is not None else {}),
        )
        u[mv] = best_step(problem)

    home = _idle_motion(p, own, active | steered, state, nbrs, edges, view, u)
    wake = _wake_list(active, nbrs, target, p.wake_radius, next_cov[:, :2, :2], p.wake_spread)
    mean = np.where(active[:, None], mean, 0.0)
    cov = np.where(active[:, None, None], cov, np.eye(4))
    return replace(state, has_estimate=active, mean=mean, cov=cov, wake=wake, home=home), u


def _motion_constants(p: TrackerParams) -> dict:
    """The MotionProblem fields every motion step takes straight from the parameters."""
    return dict(
        amplitude=p.amplitude,
        comm_radius=p.comm_radius,
        stretch_start=p.stretch_start,
        alpha=p.alpha,
        beta=p.beta,
        mass=p.mass,
        dt=p.dt,
        field=p.field,
    )


def _idle_motion(
    p: TrackerParams,
    own: np.ndarray,
    steered: np.ndarray,
    state: NodeState,
    nbrs: Neighbours,
    edges: np.ndarray,
    view: ObstacleView | None,
    u: np.ndarray,
) -> np.ndarray:
    """5b. Idle nodes (those no policy `steered`: a greedy node without a track that
    heads for its neighbour's estimate is steered): with `idle_return` back towards home
    under the same limits; a node that an obstacle comes too close to steps away (max
    alpha U - beta C under the hard constraint). Writes u in place; returns the home
    positions."""
    b = own.shape[0]
    home = own if state.home is None else np.where(np.isnan(state.home), own, state.home)
    limit = p.max_speed * p.dt
    moving = p.motion_policy != "static"  # static: nobody moves, not even out of the way
    if moving and p.idle_return:
        idle = np.flatnonzero(~steered)
        if idle.size:
            u[idle] = _straight_step(p, own, home[idle], nbrs.pos, edges, view, idle)
    if moving and view is not None:
        _, stay_ok = keepout_fraction(
            own,
            np.zeros((b, 1, 2)),
            np.ones((b, 1)),
            view.keep,
            view.keep_mask,
            view.path_radius,
            view.end_radius,
        )
        danger = np.flatnonzero(~steered & ~stay_ok[:, 0])
        if danger.size:
            problem = MotionProblem(
                own=own[danger],
                own_var=np.ones(danger.size),
                target=own[danger],
                base_info=np.tile(np.eye(2), (danger.size, 1, 1)),
                nbr=nbrs.pos[danger],
                edges=edges[danger],
                **_motion_constants(p),
                max_step=limit,
                quality="none",
                **view.take(danger),
            )
            u[danger] = best_step(problem)
    return home


def _wake_list(
    active: np.ndarray,
    nbrs: Neighbours,
    target: np.ndarray,
    wake_radius: float,
    target_cov: np.ndarray,
    wake_spread: float,
) -> np.ndarray:
    """6. wake list: idle neighbours within wake_radius of the predicted target, widened by
    wake_spread sd of its position's major axis (target_cov (B,2,2)) when wake_spread > 0."""
    b = active.shape[0]
    radius = np.full(b, wake_radius)
    if wake_spread > 0.0:
        radius = radius + wake_spread * np.sqrt(major_axis_variance(target_cov))
    dist = planar_norm(nbrs.pos - target[:, None, :])
    near = dist <= radius[:, None]
    wake_mask = active[:, None] & nbrs.mask & ~nbrs.active & near
    wake = np.full((b, MAX_WAKE), NO_WAKE)
    if nbrs.mask.shape[1]:
        slot = np.argsort(~wake_mask, axis=1, kind="stable")[:, :MAX_WAKE]
        chosen = np.take_along_axis(wake_mask, slot, axis=1)
        wake[:, : slot.shape[1]] = np.where(
            chosen, np.take_along_axis(nbrs.ids, slot, axis=1), NO_WAKE
        )
    return wake


RISE_SD = 3.0  # a track starts on a rise of the own density by this many sd (false: 1e-3)
RISE_WINDOW = 10  # steps of each of the two means the slow-rise test compares
RISE_HISTORY = 2 * RISE_WINDOW - 1  # own readings a node keeps for the rise tests


def _padded_history(recent_z: np.ndarray | None, count: int) -> np.ndarray:
    """The own readings (B,RISE_HISTORY) of the last steps, newest last, NaN where a node
    has none (before its first step, or a shorter `recent_z`)."""
    history = np.full((count, RISE_HISTORY), np.nan)
    if recent_z is not None:
        kept = recent_z[:, -RISE_HISTORY:]
        history[:, RISE_HISTORY - kept.shape[1] :] = kept
    return history


def _density_rising(
    history: np.ndarray, z: np.ndarray, var: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Whether the own density (B,) has risen beyond noise, suddenly and slowly. Sudden: by
    RISE_SD sd of the difference of two readings since the last step (a source that
    approaches). Slow: the mean of the last RISE_WINDOW readings (z the newest) over that
    of the RISE_WINDOW before, by RISE_SD sd of the difference of two such means (a source
    that stands: its plume accumulates by about rate dt / (4 pi sigma t) a step, 0.08 at
    step 100 in config/source_obstacles, below one step's noise; a rise of 0.03 a step
    passes at var 0.05). Where an old trail lies its gas thins: it passes neither but by
    noise (1.3e-3 each)."""
    # beyond the paper, which does not say how a source track starts
    last = history[:, -1]
    sudden = np.isfinite(last) & (
        z - np.where(np.isfinite(last), last, 0.0) > RISE_SD * np.sqrt(2.0 * var)
    )
    window = np.concatenate([history, z[:, None]], axis=1)
    before, recent = np.zeros(z.shape[0]), np.zeros(z.shape[0])
    for m in range(RISE_WINDOW):  # fixed order: results do not depend on the batch
        before = before + window[:, m]
        recent = recent + window[:, RISE_WINDOW + m]
    mean_rise = (recent - before) / RISE_WINDOW
    slow = np.isfinite(mean_rise) & (
        np.where(np.isfinite(mean_rise), mean_rise, 0.0)
        > RISE_SD * np.sqrt(2.0 * var / RISE_WINDOW)
    )
    return sudden, slow


def _source_step(
    p: TrackerParams,
    ids: np.ndarray,
    observations: np.ndarray,
    state: NodeState,
    nbrs: Neighbours,
    scans: Scans | None,
) -> tuple[NodeState, np.ndarray]:
    """node_step for an emission source (Section IV; module docstring)."""
    o = ObservationColumns
    b = ids.shape[0]
    step = int(observations[0, o.STEP]) if b else 0
    model = replace(p.plume_model, emitted=step + 1)  # the leak began at step 0
    own = observations[:, o.X : o.Y + 1]
    z = observations[:, o.Z]
    own_var = observations[:, o.NOISE_VAR]
    detected = z >= p.gas_threshold
    nbr_detected = nbrs.mask & (nbrs.z >= p.gas_threshold)

    # 1. predictions of own and neighbour source tracks to step k (own: the particles too)
    mean, cov, nbr_mean, nbr_cov, woken, donor, has_donor = _predictions_and_donor(
        p, ids, state, nbrs
    )
    count = p.source_particles
    if state.particles is None or state.particles.shape[1] != count:
        particles, log_w = np.zeros((b, count, 4)), np.zeros((b, count))
    else:
        particles, log_w = state.particles.copy(), state.log_weights.copy()
    rngs = particle_generators(ids, step)
    has = state.has_estimate.copy()
    if np.any(has):
        h = np.flatnonzero(has)
        particles[h] = predict_particles(
            particles[h],
            p.dt,
            p.accel_psd,
            p.turn_sd,
            p.field,
            [rngs[i] for i in h],
            p.still_switch,
            p.speed_prior_sd,
        )
    # a neighbour's track that contradicts the own keeps some prior mass in the own
    # particles: tracks started apart (a ring read as one side) otherwise never meet
    mix, slot = _tracks_to_mix(p, has, mean, cov, nbr_mean, nbr_cov, nbrs)
    if mix.size:
        particles[mix], log_w[mix] = mix_in_hypothesis(
            particles[mix],
            log_w[mix],
            nbr_mean[mix, slot],
            nbr_cov[mix, slot],
            p.neighbour_mix,
            p.field,
            [rngs[i] for i in mix],
        )

    # 2. hand-off (woken, or detecting gas near a neighbour's source estimate) and start
    rows = np.arange(b)
    donor_mean = nbr_mean[rows, donor] if nbrs.mask.shape[1] else mean
    donor_cov = nbr_cov[rows, donor] if nbrs.mask.shape[1] else cov
    donor_near = planar_norm(donor_mean[:, :2] - own) <= p.wake_radius
    adopt = ~has & has_donor & (woken | (detected & donor_near))
    mean = np.where(adopt[:, None], donor_mean, mean)
    cov = np.where(adopt[:, None, None], donor_cov, cov)
    all_pos = np.concatenate([own[:, None, :], nbrs.pos], axis=1)
    all_z = np.concatenate([z[:, None], nbrs.z], axis=1)
    all_var = np.concatenate([own_var[:, None], nbrs.noise_var], axis=1)
    all_present = np.concatenate([np.ones((b, 1), bool), nbrs.mask], axis=1)
    all_det = np.concatenate([detected[:, None], nbr_detected], axis=1)
    # a track starts only where the gas rises at the own sensor (the source approaches, or
    # stands and its plume accumulates), not in the old trail it left behind, which thins
    # (the slow rise only where no neighbour holds a track: beside a trail that track's car
    # has just passed, the gas spreads in as slowly; measured, seed 1 went from 4.7 to 8.4 m)
    history = _padded_history(state.recent_z, b)
    sudden, slow = _density_rising(history, z, own_var)
    rising = sudden | (slow & ~has_donor)
    # (a neighbour's track elsewhere does not stop it: that track may be a wrong one)
    start = ~has & ~adopt & ~(has_donor & donor_near) & detected & rising
    # and only where the readings in reach show gas beyond noise: a reading of 0.69 after
    # -0.46 (noise sd 0.22) passes the rise test, and the track it started held nodes 60 m
    # from the car on most of steps 3-31, fresh and narrow, at times the network estimate
    start &= ~_no_gas_in_reach(all_z, all_var, all_present)
    start &= all_det.sum(axis=1) >= p.min_detections
    if np.any(start):
        s = np.flatnonzero(start)
        # around the own position, where the gas rose, not the strongest reading in reach,
        # which can be the old trail's pool (measured: a node 2 m from the car started 20 m
        # behind it, at a neighbour in the trail, and woke the nodes there)
        mean[s], cov[s] = source_initial_estimate(
            own[s],
            all_pos[s],
            all_z[s],
            all_var[s],
            all_present[s],
            model,
            p.sensing_radius / 2.0,
            p.speed_prior_sd,
        )
    fresh = np.flatnonzero(adopt | start)  # a new track: particles drawn from its Gaussian
    if fresh.size:
        drawn = sample_particles(mean[fresh], cov[fresh], count, [rngs[i] for i in fresh])
        if p.still_switch > 0.0:  # half of them still: the switching chain's stationary share
            drawn = make_still(drawn, STILL_SHARE)
        particles[fresh] = reflect_particles(drawn, p.field)
        log_w[fresh] = 0.0

    # 3. correction with the own and neighbours' densities (low readings inform too)
    active = has | adopt | start
    best = mean.copy()
    if np.any(active):
        f = np.flatnonzero(active)
        particles[f], log_w[f], mean[f], cov[f], best[f] = source_update(
            particles[f],
            log_w[f],
            all_pos[f],
            all_z[f],
            all_var[f],
            all_present[f],
            model,
            [rngs[i] for i in f],
        )

    # 4. release: the source estimate has left, is lost, or the measurements contradict it
    dist = planar_norm(mean[:, :2] - own)
    # contradicted: even the most probable particle does not explain the readings
    wrong = source_residual_outlier(best, all_pos, all_z, all_var, all_present, model)
    # lost: even the main mode is broad. Not the spread of all the particles: a source that
    # has just left a lone node leaves a ring of hypotheses whose spread passes
    # lost_variance within four steps, before the information term has told them apart
    # (measured: released so at step 7 on seeds 2, 12 and 19, and the car lost)
    var_mode = cov[:, 0, 0] + cov[:, 1, 1]
    active = active & ~((dist > p.release_radius) | (var_mode > p.lost_variance) | wrong)

    # 5. motion of active nodes: max J with Q of eq. (24)-(26)
    u = np.zeros((b, 2))
    next_mean, next_cov = predict(mean, cov, p.dt, p.accel_psd, p.field, p.turn_sd)
    target = next_mean[:, :2]
    edges = rng_neighbours(own, nbrs.pos, nbrs.mask, p.comm_radius)
    view = obstacle_view(p, own, scans) if scans is not None else None
    movers = active if p.motion_policy == "paper" else np.zeros(b, bool)  # or static
    if np.any(movers):
        mv = np.flatnonzero(movers)
        quality = source_quality_problem(
            own[mv],
            next_mean[mv],
            next_cov[mv, :2, :2],
            nbrs.pos[mv],
            nbrs.noise_var[mv],
            nbrs.mask[mv],
            own_var[mv],
            p.sensing_radius,
            model,
            p.quality_amplitude,
            information_hypotheses(particles[mv], log_w[mv], p.dt)
            if p.information_weight > 0.0
            else None,
            p.information_weight,
        )
        problem = MotionProblem(
            own=own[mv],
            own_var=own_var[mv],
            target=target[mv],
            base_info=np.tile(np.eye(2), (mv.size, 1, 1)),
            nbr=nbrs.pos[mv],
            edges=edges[mv],
            **_motion_constants(p),
            max_step=p.max_speed * p.dt,
            quality="source",
            source=quality,
            **(view.take(mv) if view is not None else {}),
        )
        u[mv] = best_step(problem)
    home = _idle_motion(p, own, active, state, nbrs, edges, view, u)
    wake = _wake_list(active, nbrs, target, p.wake_radius, next_cov[:, :2, :2], p.wake_spread)
    mean = np.where(active[:, None], mean, 0.0)
    cov = np.where(active[:, None, None], cov, np.eye(4))
    particles = np.where(active[:, None, None], particles, 0.0)
    log_w = np.where(active[:, None], log_w, 0.0)
    new = replace(state, has_estimate=active, mean=mean, cov=cov, wake=wake, home=home)
    recent_z = np.concatenate([history[:, 1:], z[:, None]], axis=1)
    return replace(new, recent_z=recent_z, particles=particles, log_weights=log_w), u


CONTRADICTION_GATE = float(chdtri(2, 1.0 - 0.999))  # tracks whose positions differ beyond it


def _tracks_to_mix(
    p: TrackerParams,
    has: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    nbr_mean: np.ndarray,
    nbr_cov: np.ndarray,
    nbrs: Neighbours,
) -> tuple[np.ndarray, np.ndarray]:
    """With `neighbour_mix` on, the rows (R,) holding a track that an active neighbour's
    contradicts and, for each, that neighbour's slot (R,) in the neighbour arrays (the
    narrowest such neighbour); both empty otherwise."""
    none = np.zeros(0, int)
    if p.neighbour_mix <= 0.0 or not nbrs.mask.shape[1]:
        return none, none
    other, has_other = _contradicting_neighbour(mean, cov, nbr_mean, nbr_cov, nbrs.active)
    mix = np.flatnonzero(has & has_other)
    return mix, other[mix]


def _contradicting_neighbour(
    mean: np.ndarray,
    cov: np.ndarray,
    nbr_mean: np.ndarray,
    nbr_cov: np.ndarray,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """For each node (B) the active neighbour whose predicted track contradicts the node's
    own (squared Mahalanobis distance of the positions under the sum of both covariances
    beyond CONTRADICTION_GATE) with the smallest det P_pos, and whether there is one."""
    d = nbr_mean[..., :2] - mean[:, None, :2]
    info = inv2(nbr_cov[..., :2, :2] + cov[:, None, :2, :2])
    d2 = np.einsum("bmi,bmij,bmj->bm", d, info, d)
    contra = active & (d2 > CONTRADICTION_GATE)
    dets = np.where(contra, det2(nbr_cov[..., :2, :2]), np.inf)
    return np.argmin(dets, axis=1), np.any(contra, axis=1)


NO_GAS_PROB = 0.999  # chi-square quantile below which the readings in reach show no gas


def _no_gas_in_reach(z: np.ndarray, var: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Whether the readings (B,M) of the own and neighbour sensors are all noise about zero
    density: sum_j z_j^2 / var_j within the NO_GAS_PROB quantile of chi-square with one
    degree of freedom per reading."""
    e2 = np.where(present, z * z / np.where(present, var, 1.0), 0.0)
    total = np.zeros(z.shape[0])
    for m in range(z.shape[1]):  # fixed order: results do not depend on the batch
        total = total + e2[:, m]
    return total <= chdtri(np.maximum(present.sum(axis=1), 1), 1.0 - NO_GAS_PROB)


def _greedy_step(
    p: TrackerParams,
    own: np.ndarray,
    detected: np.ndarray,
    active: np.ndarray,
    target: np.ndarray,
    nbr_mean: np.ndarray,
    donor: np.ndarray,
    has_donor: np.ndarray,
    nbrs: Neighbours,
    edges: np.ndarray,
    view: ObstacleView | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The greedy baseline's displacements (B,2) and which nodes it steered (B,): a node
    that detects the target heads for the estimate predicted to step k+1 (its own if
    active, else its best neighbour's, predicted once more) at full speed, stopping on it,
    cut back to the feasible set of the connectivity constraint and, with obstacles, of the
    hard obstacle constraint (as the paper's step is; a node whose end condition fails even
    standing still stays). Other nodes stay."""
    b = own.shape[0]
    goal = target
    if nbrs.mask.shape[1]:
        nbr_next, _ = predict(
            nbr_mean[np.arange(b), donor],
            np.tile(np.eye(4), (b, 1, 1)),
            p.dt,
            p.accel_psd,
            p.field,
            p.turn_sd,
        )
        goal = np.where(active[:, None], target, nbr_next[:, :2])
    steered = detected & (active | has_donor)
    go = np.flatnonzero(steered)
    u = np.zeros((b, 2))
    u[go] = _straight_step(p, own, goal[go], nbrs.pos, edges, view, go)
    return u, steered


def _straight_step(
    p: TrackerParams,
    own: np.ndarray,
    goal: np.ndarray,
    nbr_pos: np.ndarray,
    edges: np.ndarray,
    view: ObstacleView | None,
    rows: np.ndarray,
) -> np.ndarray:
    """The steps (R,2) of nodes `rows` straight at `goal` (R,2) at full speed, stopping on
    it, cut back along the ray into the feasible set of the connectivity constraint and,
    with obstacles, of the hard obstacle constraint (none where even standing still fails
    its end condition)."""
    limit = p.max_speed * p.dt
    start = own[rows]
    step = goal - start
    norm = planar_norm(step)
    step = step * np.where(norm > limit, limit / np.where(norm > 0, norm, 1.0), 1.0)[:, None]
    t = feasible_fraction(
        start, step[:, None], nbr_pos[rows], edges[rows], p.comm_radius, limit, p.field
    )
    if view is not None:
        t, ok = keepout_fraction(
            start,
            step[:, None],
            t,
            view.keep[rows],
            view.keep_mask[rows],
            view.path_radius,
            view.end_radius,
        )
        t = np.where(ok, t, 0.0)
    return step * t[:, 0, None]


def _contradicted(
    p: TrackerParams,
    mean: np.ndarray,
    cov: np.ndarray,
    pos: np.ndarray,
    det: np.ndarray,
    present: np.ndarray,
) -> np.ndarray:
    """Whether an estimate lies well inside the range of a silent sensor or well outside the
    range of a detecting one; the margin grows with the estimate's own uncertainty."""
    d = planar_norm(pos - mean[:, None, :2])
    margin = (2.0 * np.sqrt(cov[:, 0, 0] + cov[:, 1, 1]) + 1.0)[:, None]
    silent = present & ~det & (d < p.sensing_radius - margin)
    far = det & (d > p.sensing_radius + margin)
    return np.any(silent | far, axis=1)


RESIDUAL_GATE_PROB = 0.999  # chi-square quantile of the residual test of a track


def _residual_outlier(
    p: TrackerParams,
    mean: np.ndarray,
    cov: np.ndarray,
    pos: np.ndarray,
    z: np.ndarray,
    var: np.ndarray,
    det: np.ndarray,
) -> np.ndarray:
    """Whether the detecting sensors' normalised residuals at the posterior,
    sum_j (z_j - h_j(x+))^2 / r_eff_j, exceed the RESIDUAL_GATE_PROB quantile of the
    chi-square distribution with one degree of freedom per detection: the update has
    settled on a wrong mode (e.g. the far side of a close sensor's range circle)."""
    x = mean[:, None, :2]
    r = var + linearization_variance(x, pos, cov[:, None, :2, :2], p.amplitude)
    e2 = np.where(det, (z - amplitude(x, pos, p.amplitude)) ** 2 / np.where(det, r, 1.0), 0.0)
    total = np.zeros(mean.shape[0])
    for m in range(pos.shape[1]):  # fixed order: results do not depend on the batch
        total = total + e2[:, m]
    count = det.sum(axis=1)
    limit = np.where(count > 0, chdtri(np.maximum(count, 1), 1.0 - RESIDUAL_GATE_PROB), np.inf)
    return total > limit


def _may_be_refused(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Which estimates (B,4), (B,4,4) may fail records.valid_estimates: all but those a cheap
    sufficient bound clears (lambda_max <= g, the largest absolute row sum, so lambda_min >=
    det / g^3 and the condition number <= g^4 / det), BAND_MARGIN inside the band."""
    g = np.abs(cov).sum(axis=-1).max(axis=-1)
    det = np.linalg.det(cov)
    clear = (
        (np.abs(mean).max(axis=-1) <= MAX_ABS_MEAN)
        & (g <= MAX_COV_EIGENVALUE / BAND_MARGIN)
        & (det >= MIN_COV_EIGENVALUE * BAND_MARGIN * g**3)
        & (g**4 <= MAX_COV_CONDITION / BAND_MARGIN * det)
        & (cov == np.swapaxes(cov, -1, -2)).all(axis=(-2, -1))
    )
    return ~clear


def _reportable_tracks(state: NodeState) -> NodeState:
    """Beyond the paper: every track held is one a neighbour takes (records.valid_estimates).
    A covariance outside the band is clamped into it (`bounded_covariance`): a neighbour's
    estimate of variance 1e-12, adopted, left the posterior at 5e-13, and with no process
    noise it stayed there, so that every report of the node, its reading too, was refused.
    A track that is still refused (a mean beyond MAX_ABS_MEAN, not finite) is dropped."""
    check = state.has_estimate & _may_be_refused(state.mean, state.cov)
    if not np.any(check):
        return state
    rows = np.flatnonzero(check)
    rows = rows[~valid_estimates(state.mean[rows], state.cov[rows])]
    if not rows.size:
        return state
    has, mean, cov = state.has_estimate.copy(), state.mean.copy(), state.cov.copy()
    finite = rows[np.isfinite(cov[rows]).all(axis=(-2, -1))]
    cov[finite] = bounded_covariance(cov[finite])
    lost = rows[~valid_estimates(mean[rows], cov[rows])]
    has[lost], mean[lost], cov[lost] = False, 0.0, np.eye(4)
    new = replace(state, has_estimate=has, mean=mean, cov=cov)
    if state.particles is not None and lost.size:
        particles, log_w = state.particles.copy(), state.log_weights.copy()
        particles[lost], log_w[lost] = 0.0, 0.0
        new = replace(new, particles=particles, log_weights=log_w)
    return new


NETWORK_ESTIMATES = ("narrowest", "consensus")  # the rules `network_estimate` knows
CONSENSUS_RADIUS_M = 5.0  # the default `consensus_radius` (m)


def network_track(
    active: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    rule: str = "narrowest",
    consensus_radius: float = CONSENSUS_RADIUS_M,
) -> int:
    """Index of the track that is the network's estimate among the tracks (mean (N,4), cov
    (N,4,4)) of the active nodes (N,), or -1 when none is active (not in the paper, which
    has no network-wide estimate). `rule`:
    - "narrowest": the track with the smallest det P_pos;
    - "consensus": among the tracks that agree with the most others (another track's
      position within `consensus_radius` of theirs, themselves included), the narrowest;
      one overconfident track far from the rest is not the network's estimate.
    Ties go to the lowest id."""
    if rule not in NETWORK_ESTIMATES:
        raise ValueError(f"network estimate rule {rule!r}; allowed: {', '.join(NETWORK_ESTIMATES)}")
    if not np.any(active):
        return -1
    dets = np.where(active, det2(cov[:, :2, :2]), np.inf)
    if rule == "consensus":
        tracks = np.flatnonzero(active)
        pos = mean[tracks, :2]
        support = (planar_norm(pos[:, None, :] - pos[None, :, :]) <= consensus_radius).sum(axis=1)
        dets[tracks[support < support.max()]] = np.inf
    return int(np.argmin(dets))


def network_estimate(
    state: NodeState, rule: str = "narrowest", consensus_radius: float = CONSENSUS_RADIUS_M
) -> tuple[np.ndarray, float, int]:
    """The network's estimate (`network_track`): (mean (4,), det P_pos, index), or (NaNs,
    NaN, -1) when no node is active."""
    i = network_track(state.has_estimate, state.mean, state.cov, rule, consensus_radius)
    if i < 0:
        return np.full(4, np.nan), float("nan"), -1
    return state.mean[i].copy(), float(det2(state.cov[i, :2, :2])), i
