"""The simulated world: a bounded field, a target with unknown random motion at constant
speed, node kinematics eta_i(k+1) = eta_i(k) + u_i(k) (eq. 1) under the speed limit, and
each node's noisy amplitude measurement inside its sensing range (eq. 9).

With obstacles (Section III-B) the world also casts every node's range scan, moves the
obstacles, and checks every move: a node's path may not enter an obstacle as it stands
at step k and its end point may not lie in one at step k+1. A move that would is cut
short 1 mm before the contact (so no node is ever integrated into an obstacle) and counted
in `collisions`, as is a node that a moving obstacle runs into; the node's own hard
constraint (mstrack_node/core/obstacles.py) is what keeps the count at zero. Only the nodes
taking part in a step are counted: a dead or absent node's last position stays in the world,
but an obstacle that passes over it is no collision, and its clearance is NaN.

With `target_kind: source` (Section IV) the target is an emission source (a gas tank car)
leaking into the plume of `core/plume.py`, and a node measures the density at its
position, plus noise, everywhere.

The target's heading is a random walk; with `target_path` it is also pulled towards the
next waypoint (a road) until it comes within two steps of it or passes it, and it reflects
off the field borders and off the obstacles (keeping `target_clearance` from them). A moving
obstacle that runs over it pushes it out ahead of itself (`_push_target`).

Random draws happen in a fixed order every step (all nodes' noise, then the target's turn),
whether or not a node is alive, so a run is reproducible from its seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mstrack_msgs_py.records import ObservationColumns
from mstrack_node.core.sensing import amplitude
from mstrack_world.core.obstacles import ObstacleField, parse_obstacles, scan_angles
from mstrack_world.core.plume import Plume, PlumeParams

CONTACT_GAP_M = 1e-3  # a move cut short at an obstacle stops this far before it


@dataclass(frozen=True)
class WorldParams:
    """What the world simulates; see config/point_target.yaml."""

    field: tuple[float, float, float, float]
    dt: float
    sensing_radius: float
    amplitude: float
    noise_var: float
    max_speed: float
    target_start: tuple[float, float]
    target_speed: float
    target_heading_deg: float
    target_turn_sd: float
    seed: int
    target_kind: str = "point"
    obstacles: str = ""
    scan_beams: int = 360
    scan_range: float = 9.0
    target_path: tuple[float, ...] = ()
    target_path_gain: float = 0.0
    target_clearance: float = 2.0
    plume: PlumeParams | None = None


class World:
    """State and one-step dynamics of the simulated world."""

    def __init__(self, params: WorldParams, node_positions: np.ndarray) -> None:
        self.params = params
        self.rng = np.random.default_rng(params.seed)
        self.positions = np.array(node_positions, dtype=float)
        self.target = np.array(params.target_start, dtype=float)
        self.heading = np.deg2rad(params.target_heading_deg)
        self.step = 0
        self.obstacles = ObstacleField(parse_obstacles(params.obstacles), params.field, params.dt)
        self.angle_min, self.angle_increment = scan_angles(params.scan_beams)
        # the beams' angles as a node rebuilds them from its LaserScan's float32 fields
        self.beam_angles = float(self.angle_min) + float(self.angle_increment) * np.arange(
            params.scan_beams
        )
        self.waypoints = np.array(params.target_path, float).reshape(-1, 2)
        self.waypoint = 0
        self.leg_start = self.target.copy()  # where the road's current leg begins
        self.collisions = 0
        self.last_clearance = self.obstacles.clearance(self.positions)
        self.plume: Plume | None = None
        if params.target_kind == "source":
            assert params.plume is not None
            self.plume = Plume(params.plume, params.dt)
            self.plume.set_open(self.obstacles.open_cells(self.plume.centres()))
            self.plume.emit(self.target)

    @property
    def has_obstacles(self) -> bool:
        """Whether there are obstacles (and so range scans)."""
        return self.obstacles.count > 0

    def scans(self) -> np.ndarray:
        """Every node's map-aligned range scan of step `step`: (N, scan_beams) float32, inf
        where a beam hits nothing within scan_range (the values a LaserScan carries)."""
        p = self.params
        return self.obstacles.cast(self.positions, self.beam_angles, p.scan_range).astype(
            np.float32
        )

    def scan_exits(self) -> np.ndarray:
        """For every node inside an obstacle at step `step`, the distance along each beam of
        its scan to where the beam leaves the obstacles (inf beyond scan_range); NaN rows for
        the nodes outside: (N, scan_beams) float32, a LaserScan's `intensities` (WIRE.md).
        Its scan's ranges are all 0 and tell it nothing of the way out; these do."""
        p = self.params
        out = np.full((self.positions.shape[0], p.scan_beams), np.nan, np.float32)
        inside = np.flatnonzero(self.obstacles.clearance(self.positions) <= 0.0)
        if inside.size:
            u = np.stack([np.cos(self.beam_angles), np.sin(self.beam_angles)], axis=-1)
            origins = np.repeat(self.positions[inside], p.scan_beams, axis=0)
            d = self.obstacles.leave_distance(origins, np.tile(u, (inside.size, 1)), p.scan_range)
            out[inside] = d.reshape(inside.size, p.scan_beams)
        return out

    @property
    def target_velocity(self) -> np.ndarray:
        """Current target velocity (m/s)."""
        return self.params.target_speed * np.array([np.cos(self.heading), np.sin(self.heading)])

    @property
    def target_state(self) -> np.ndarray:
        """The target's true state [x, y, vx, vy]."""
        return np.concatenate([self.target, self.target_velocity])

    def observe(self) -> np.ndarray:
        """Observation rows (N, ObservationColumns.WIDTH) of step `step` for every node."""
        p, o = self.params, ObservationColumns
        n = self.positions.shape[0]
        noise = self.rng.normal(0.0, np.sqrt(p.noise_var), size=n)
        if self.plume is not None:  # density everywhere (Section IV)
            rows = np.zeros((n, o.WIDTH))
            rows[:, o.STEP] = self.step
            rows[:, o.X : o.Y + 1] = self.positions
            rows[:, o.DETECTED] = 1.0
            rows[:, o.Z] = self.plume.sample(self.positions) + noise
            rows[:, o.NOISE_VAR] = p.noise_var
            return rows
        d = np.linalg.norm(self.positions - self.target, axis=1)
        detected = d <= p.sensing_radius
        rows = np.zeros((n, o.WIDTH))
        rows[:, o.STEP] = self.step
        rows[:, o.X : o.Y + 1] = self.positions
        rows[:, o.DETECTED] = detected
        rows[:, o.Z] = np.where(
            detected, amplitude(self.target, self.positions, p.amplitude) + noise, 0.0
        )
        rows[:, o.NOISE_VAR] = p.noise_var
        return rows

    def advance(self, controls: np.ndarray, taking_part: np.ndarray | None = None) -> np.ndarray:
        """Apply displacements u (N,2), clipped to the speed limit and the field; move the
        target; return the displacements actually applied. `taking_part` (N,) bool says which
        nodes take part in the step (default: all); the others' collisions are not counted
        and their `last_clearance` is NaN."""
        p = self.params
        n = self.positions.shape[0]
        taking_part = np.ones(n, bool) if taking_part is None else np.asarray(taking_part, bool)
        u = np.nan_to_num(np.asarray(controls, dtype=float), nan=0.0, posinf=0.0, neginf=0.0)
        limit = p.max_speed * p.dt
        norm = np.linalg.norm(u, axis=1)
        scale = np.where(norm > limit, limit / np.where(norm > 0, norm, 1.0), 1.0)
        u = u * scale[:, None]
        lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
        new = np.clip(self.positions + u, lo, hi)
        if self.has_obstacles:
            new = self._stop_at_obstacles(self.positions, new, taking_part)
            placed = self.obstacles.offsets.copy()
            self.obstacles.advance()
            self._push_target(self.obstacles.offsets - placed)
            end = self.obstacles.clearance(new)
            hit = (end <= 0.0) & taking_part
            self.collisions += int(np.count_nonzero(hit))  # a moving obstacle ran into it
            self.last_clearance = np.where(
                taking_part, np.minimum(self.last_clearance, end), np.nan
            )
        applied = new - self.positions
        self.positions = new
        self._move_target()
        if self.plume is not None:
            if self.obstacles.moving:
                self.plume.set_open(self.obstacles.open_cells(self.plume.centres()))
            self.plume.diffuse()
            self.plume.emit(self.target)
        self.step += 1
        return applied

    def _stop_at_obstacles(
        self, start: np.ndarray, end: np.ndarray, taking_part: np.ndarray
    ) -> np.ndarray:
        """Cut short every move whose path enters an obstacle (counted as a collision of the
        nodes `taking_part`, (N,) bool).

        A node that a moving obstacle has run over (it starts the step inside one) may move
        out: its path is checked only from where it leaves the obstacles (`_leave`). The
        world does not push such a node out instead: it knows no physics of contact, a push
        could have nowhere to go against a border or a second obstacle, and a move the node
        did not command would break eta(k+1) = eta(k) + u(k); the node gets the way out from
        its scan (WIRE.md) and takes it (mstrack_node/core/motion.py `_way_out`)."""
        clear = self.obstacles.segment_clearance(start, end)
        self.last_clearance = clear.copy()
        bad = np.flatnonzero(clear <= 0.0)
        if not bad.size:
            return end
        out = end.copy()
        start_clear = self.obstacles.clearance(start[bad])
        held = bad[start_clear <= 0.0]
        if held.size:
            out[held] = self._leave(start[held], end[held], taking_part[held])
            bad = bad[start_clear > 0.0]
        self.collisions += int(np.count_nonzero(taking_part[bad]))
        for i in bad:
            lo_t, hi_t = 0.0, 1.0  # the largest fraction whose path stays clear (bisection)
            for _ in range(40):
                mid = 0.5 * (lo_t + hi_t)
                seg_end = start[i] + mid * (end[i] - start[i])
                ok = self.obstacles.segment_clearance(start[i : i + 1], seg_end[None])[0]
                lo_t, hi_t = (mid, hi_t) if ok > CONTACT_GAP_M else (lo_t, mid)
            out[i] = start[i] + lo_t * (end[i] - start[i])
        if bad.size:
            self.last_clearance[bad] = self.obstacles.segment_clearance(start[bad], out[bad])
        return out

    def _leave(self, start: np.ndarray, end: np.ndarray, counted: np.ndarray) -> np.ndarray:
        """The moves start -> end (P,2) of nodes inside an obstacle: the part of a path
        inside the obstacles is not judged (the node is in them already; the end-of-step
        count has it while it stays), the part after it has left them is: a path that
        enters an obstacle again stops where it left (counted if `counted`, (P,) bool)."""
        move = end - start
        length = np.hypot(move[:, 0], move[:, 1])
        unit = move / np.where(length > 0, length, 1.0)[:, None]
        out_at = self.obstacles.leave_distance(start, unit, float(length.max()))
        res = end.copy()
        for j in np.flatnonzero(out_at < length):
            exit_point = start[j] + out_at[j] * unit[j]
            again = self.obstacles.segment_clearance(exit_point[None], end[j : j + 1])[0]
            if again <= 0.0:
                res[j] = exit_point
                self.collisions += int(counted[j])
        return res

    def _push_target(self, shifts: np.ndarray) -> None:
        """A moving obstacle that has run over the target pushes it ahead of itself: along
        the obstacle's move of this step (`shifts`, (O,2), the fastest of those holding it)
        to where it leaves the obstacles, at most that move (the target lay outside before
        it). A push that would cross the field border takes instead the shortest way out
        along the scan beams' directions that ends in the field; without one the target
        stays where it is."""
        if self.obstacles.clearance(self.target[None])[0] > 0.0:
            return
        pushers = [i for i in self.obstacles.holding(self.target) if np.hypot(*shifts[i]) > 0]
        if not pushers:
            return
        shift = shifts[max(pushers, key=lambda i: float(np.hypot(*shifts[i])))]
        directions = np.vstack(
            [
                shift / np.hypot(*shift),
                np.stack([np.cos(self.beam_angles), np.sin(self.beam_angles)], axis=1),
            ]
        )
        f = self.params.field
        reach = float(np.hypot(f[2] - f[0], f[3] - f[1]))
        origins = np.broadcast_to(self.target, directions.shape)
        out_at = self.obstacles.leave_distance(origins, directions, reach)
        ends = self.target + np.where(np.isfinite(out_at), out_at, 0.0)[:, None] * directions
        in_field = (
            np.isfinite(out_at)
            & np.all(ends >= np.array(f[:2]), axis=1)
            & np.all(ends <= np.array(f[2:]), axis=1)
        )
        if in_field[0]:  # along the obstacle's motion
            self.target = ends[0]
        elif in_field.any():
            self.target = ends[np.flatnonzero(in_field)[np.argmin(out_at[in_field])]]

    def _move_target(self) -> None:
        p = self.params
        turn = self.rng.normal(0.0, p.target_turn_sd)
        if not self.waypoints.size and not self.has_obstacles:
            # the plain motion: the one implementation shared with the bound
            self.target, self.heading, _ = move_target(
                self.target, self.heading, turn, p.target_speed, p.dt, p.field
            )
            return
        self.heading += turn
        if self.waypoint < len(self.waypoints):  # the road: pull towards the next waypoint
            goal = self.waypoints[self.waypoint]
            to = goal - self.target
            # reached (within two steps), or passed: beyond the line through the waypoint
            # across its leg, where pursuing it would turn the target back round it
            passed = float((goal - self.leg_start) @ to) < 0.0
            if np.hypot(*to) <= max(p.target_speed * p.dt, 1e-9) * 2.0 or passed:
                self.waypoint += 1
                self.leg_start = goal.copy()
            else:
                want = np.arctan2(to[1], to[0])
                err = np.angle(np.exp(1j * (want - self.heading)))
                self.heading += p.target_path_gain * err
        heading = self.heading
        if self._target_sub_step(p.dt) or not self.has_obstacles or p.target_clearance <= 0.0:
            return
        # the whole step and its reflection are both blocked (a fast target among
        # obstacles): take it again in sub-steps no longer than target_clearance, each
        # reflecting off the surface it meets, rather than stand still
        sub_steps = int(np.ceil(p.target_speed * p.dt / p.target_clearance))
        if sub_steps > 1:
            self.heading = heading
            for _ in range(sub_steps):
                self._target_sub_step(p.dt / sub_steps)

    def _target_sub_step(self, h: float) -> bool:
        """Move the target straight on for h seconds, reflecting off the obstacles and the
        field borders; False if both ways are blocked and it stood still."""
        p = self.params
        moved = True
        pos = self.target + h * self.target_velocity
        vel = self.target_velocity
        if self.has_obstacles and self._target_blocked(pos):
            # reflect off the nearest obstacle surface; stay put if that is blocked too
            near = self.obstacles.nearest_points(self.target)
            q = near[int(np.argmin([np.hypot(*(self.target - x)) for x in near]))]
            normal = self.target - q
            normal = normal / max(np.hypot(*normal), 1e-12)
            if vel @ normal < 0:
                vel = vel - 2.0 * (vel @ normal) * normal
            pos = self.target + h * vel
            if self._target_blocked(pos):
                pos = self.target.copy()
                moved = False
        lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
        reflected = pos.copy()
        for axis in range(2):  # reflect off the field borders
            if reflected[axis] < lo[axis]:
                reflected[axis] = 2 * lo[axis] - reflected[axis]
                vel[axis] = -vel[axis]
            elif reflected[axis] > hi[axis]:
                reflected[axis] = 2 * hi[axis] - reflected[axis]
                vel[axis] = -vel[axis]
        if self.has_obstacles and np.any(reflected != pos):
            # the way back from the border (the way there passed _target_blocked) must not
            # end in or pass through an obstacle either; else the target stands this step
            step = pos - self.target
            with np.errstate(divide="ignore", invalid="ignore"):
                out_lo = np.where(pos < lo, (lo - self.target) / step, np.inf)
                out_hi = np.where(pos > hi, (hi - self.target) / step, np.inf)
            hit = self.target + float(np.min([out_lo, out_hi])) * step
            if (
                self.obstacles.clearance(reflected[None])[0] < p.target_clearance
                or self.obstacles.segment_clearance(hit[None], reflected[None])[0] <= 0.0
            ):
                reflected = self.target.copy()
                moved = False
        self.target = reflected
        self.heading = float(np.arctan2(vel[1], vel[0]))
        return moved

    def _target_blocked(self, end: np.ndarray) -> bool:
        """Whether the target's step to `end` ends within target_clearance of an obstacle or
        passes through one on the way (a fast target's step can jump a thin obstacle whole)."""
        if self.obstacles.clearance(end[None])[0] < self.params.target_clearance:
            return True
        return bool(self.obstacles.segment_clearance(self.target[None], end[None])[0] <= 0.0)


def move_target(
    position: np.ndarray,
    heading: float,
    turn: float,
    speed: float,
    dt: float,
    field: tuple[float, float, float, float],
) -> tuple[np.ndarray, float, np.ndarray]:
    """One step of the target's true motion: turn, move at constant speed, reflect.

    The heading turns by `turn`, the target moves dt * speed along the new heading, and a
    position beyond a border is mirrored back with that velocity component reversed.
    Returns (new position (2,), new heading, flip (2,) with -1 on each reflected axis, else
    +1). The one implementation of the motion, used by the world and by the bound of
    core/evaluation.py.
    """
    heading = heading + turn
    vel = speed * np.array([np.cos(heading), np.sin(heading)])
    pos = np.asarray(position, dtype=float) + dt * vel
    flip = np.ones(2)
    for axis in range(2):  # reflect off the field borders
        lo, hi = field[axis], field[axis + 2]
        if pos[axis] < lo:
            pos[axis] = 2 * lo - pos[axis]
            vel[axis] = -vel[axis]
            flip[axis] = -1.0
        elif pos[axis] > hi:
            pos[axis] = 2 * hi - pos[axis]
            vel[axis] = -vel[axis]
            flip[axis] = -1.0
    return pos, float(np.arctan2(vel[1], vel[0])), flip


def grid_layout(
    count: int, spacing: float, origin: tuple[float, float], columns: int
) -> np.ndarray:
    """`count` positions row by row on a square grid of `columns` columns."""
    cols = columns if columns > 0 else int(np.ceil(np.sqrt(count)))
    i = np.arange(count)
    return np.stack(
        [origin[0] + spacing * (i % cols), origin[1] + spacing * (i // cols)], axis=1
    ).astype(float)


def disc_graph_connected(positions: np.ndarray, radius: float) -> bool:
    """Whether the graph with edges of length <= radius over `positions` is connected."""
    n = positions.shape[0]
    if n <= 1:
        return True
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    adj = d <= radius
    seen = np.zeros(n, bool)
    seen[0] = True
    frontier = seen.copy()
    while frontier.any():
        nxt = adj[frontier].any(axis=0) & ~seen
        seen |= nxt
        frontier = nxt
    return bool(seen.all())
