"""Obstacles of the world: disks and polygons (convex or not), static or moving, their
scenario syntax, exact geometry (signed distance, containment, nearest points, ray casting)
and the simulated range sensor (paper Section III-B: the node sees obstacles, the world
knows them).

Scenario syntax (`world.obstacles`, one string; obstacles separated by `;`):

    disk(cx, cy, r) [motion]
    polygon(x1, y1, x2, y2, x3, y3, ...) [motion]

with the optional motion

    velocity(vx, vy)              constant velocity (m/s), bouncing off the field borders
                                  (one across a border turns round where it is)
    path(speed, dx1, dy1, ...)    back and forth at `speed` (m/s) along the polyline of
                                  offsets (0, 0) -> (dx1, dy1) -> ... from the initial place

Example: `disk(100, 82, 20); polygon(20,20, 40,20, 30,35) velocity(0.5, 0)`.
A polygon needs at least three vertices and must be simple (no two edges cross).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_CALL = re.compile(r"\s*([a-z]+)\s*\(([^()]*)\)\s*")
LEAVE_NUDGE_M = 1e-6  # leave_distance steps this far past each exit (off the surface)


class ObstacleSyntaxError(ValueError):
    """An obstacle description that cannot be used; the message says which and why."""


@dataclass(frozen=True)
class Obstacle:
    """One obstacle at its initial place, and how it moves."""

    kind: str  # "disk" or "polygon"
    centre: np.ndarray  # (2,) disk centre (polygon: vertex centroid, for reference only)
    radius: float  # disk radius (0 for polygons)
    vertices: np.ndarray  # (V,2) polygon vertices (empty for disks)
    motion: str  # "static", "velocity" or "path"
    velocity: np.ndarray  # (2,) for "velocity"
    speed: float  # for "path"
    path: np.ndarray  # (P,2) offsets, starting with (0, 0), for "path"

    @property
    def max_speed(self) -> float:
        """The fastest this obstacle ever moves (m/s)."""
        if self.motion == "velocity":
            return float(np.hypot(*self.velocity))
        return self.speed if self.motion == "path" else 0.0

    def bounds(self, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo, hi) when translated by `offset`."""
        if self.kind == "disk":
            c = self.centre + offset
            return c - self.radius, c + self.radius
        v = self.vertices + offset
        return v.min(axis=0), v.max(axis=0)


def _numbers(text: str, where: str) -> list[float]:
    parts = [p.strip() for p in text.split(",")]
    if parts == [""]:
        return []
    out = []
    for p in parts:
        if not re.fullmatch(_NUMBER, p):
            raise ObstacleSyntaxError(f"{where}: {p!r} is not a number")
        out.append(float(p))
    if not all(np.isfinite(out)):
        raise ObstacleSyntaxError(f"{where}: numbers must be finite")
    return out


def parse_obstacles(text: str) -> list[Obstacle]:
    """The obstacles of a `world.obstacles` string (module docstring); strict."""
    out: list[Obstacle] = []
    items = [s for s in text.split(";")]
    if items and not items[-1].strip():
        items = items[:-1]
    for i, item in enumerate(items):
        where = f"obstacle {i} ({item.strip()!r})"
        calls = []
        pos = 0
        while pos < len(item):
            if not item[pos:].strip():
                break
            m = _CALL.match(item, pos)
            if m is None:
                raise ObstacleSyntaxError(
                    f"{where}: expected disk(cx, cy, r) or polygon(x1, y1, ...) and optionally "
                    "velocity(vx, vy) or path(speed, dx1, dy1, ...)"
                )
            calls.append((m.group(1), _numbers(m.group(2), where)))
            pos = m.end()
        if not calls or len(calls) > 2:
            raise ObstacleSyntaxError(f"{where}: expected one shape and at most one motion")
        (shape, args), motion = calls[0], calls[1] if len(calls) == 2 else ("static", [])
        if shape == "disk":
            if len(args) != 3:
                raise ObstacleSyntaxError(f"{where}: disk takes 3 numbers (cx, cy, r)")
            if args[2] <= 0:
                raise ObstacleSyntaxError(f"{where}: the radius must be > 0")
            centre, radius, vertices = np.array(args[:2]), args[2], np.zeros((0, 2))
        elif shape == "polygon":
            if len(args) % 2:
                raise ObstacleSyntaxError(f"{where}: polygon takes x, y pairs")
            vertices = np.array(args).reshape(-1, 2)
            if len(vertices) < 3:
                raise ObstacleSyntaxError(
                    f"{where}: a polygon needs at least 3 vertices, got {len(vertices)}"
                )
            problem = polygon_problem(vertices)
            if problem:
                raise ObstacleSyntaxError(f"{where}: {problem}")
            centre, radius = vertices.mean(axis=0), 0.0
        else:
            raise ObstacleSyntaxError(f"{where}: unknown shape {shape!r}; allowed: disk, polygon")
        kind, margs = motion
        velocity, speed, path = np.zeros(2), 0.0, np.zeros((1, 2))
        if kind == "velocity":
            if len(margs) != 2:
                raise ObstacleSyntaxError(f"{where}: velocity takes 2 numbers (vx, vy)")
            velocity = np.array(margs)
        elif kind == "path":
            if len(margs) < 3 or len(margs) % 2 != 1:
                raise ObstacleSyntaxError(
                    f"{where}: path takes speed and at least one offset pair (dx, dy)"
                )
            speed = margs[0]
            if speed <= 0:
                raise ObstacleSyntaxError(f"{where}: the path speed must be > 0")
            path = np.vstack([np.zeros((1, 2)), np.array(margs[1:]).reshape(-1, 2)])
            if np.any(np.hypot(*np.diff(path, axis=0).T) <= 0):
                raise ObstacleSyntaxError(f"{where}: path offsets must differ from the previous")
        elif kind != "static":
            raise ObstacleSyntaxError(
                f"{where}: unknown motion {kind!r}; allowed: velocity(vx, vy), path(speed, ...)"
            )
        out.append(Obstacle(shape, centre, radius, vertices, kind, velocity, speed, path))
    return out


def _segments_cross(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether segments p1p2 and q1q2 (broadcast, (...,2)) intersect, touching included."""

    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
            c[..., 0] - a[..., 0]
        )

    def on_segment(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return (
            (np.minimum(a[..., 0], b[..., 0]) <= c[..., 0])
            & (c[..., 0] <= np.maximum(a[..., 0], b[..., 0]))
            & (np.minimum(a[..., 1], b[..., 1]) <= c[..., 1])
            & (c[..., 1] <= np.maximum(a[..., 1], b[..., 1]))
        )

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)
    touch = (
        ((d1 == 0) & on_segment(q1, q2, p1))
        | ((d2 == 0) & on_segment(q1, q2, p2))
        | ((d3 == 0) & on_segment(p1, p2, q1))
        | ((d4 == 0) & on_segment(p1, p2, q2))
    )
    return proper | touch


def polygon_problem(vertices: np.ndarray) -> str:
    """Why `vertices` (V,2) is not a simple polygon, or "" when it is."""
    v = np.asarray(vertices, float)
    n = len(v)
    a, b = v, np.roll(v, -1, axis=0)
    if np.any(np.hypot(*(b - a).T) <= 0):
        return "two consecutive vertices coincide"
    i, j = np.triu_indices(n, k=1)
    adjacent = (j == i + 1) | ((i == 0) & (j == n - 1))
    i, j = i[~adjacent], j[~adjacent]
    cross = _segments_cross(a[i], b[i], a[j], b[j])
    if np.any(cross):
        k = int(np.flatnonzero(cross)[0])
        return f"the polygon is self-intersecting (edges {int(i[k])} and {int(j[k])} cross)"
    area = 0.5 * np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1])
    if abs(area) <= 1e-12:
        return "the polygon has zero area"
    if n == 3:
        return ""
    # adjacent edges that fold back onto each other overlap along a segment
    e1, e2 = b - a, np.roll(b - a, -1, axis=0)
    crs = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    dot = (e1 * e2).sum(axis=1)
    if np.any((np.abs(crs) <= 1e-12) & (dot < 0)):
        return "the polygon is self-intersecting (an edge folds back onto the next)"
    return ""


def _path_offset(path: np.ndarray, speed: float, t: float) -> np.ndarray:
    """Offset at time t moving back and forth along the polyline `path` at `speed`."""
    seg = np.hypot(*np.diff(path, axis=0).T)
    total = float(seg.sum())
    s = (speed * t) % (2.0 * total)
    if s > total:
        s = 2.0 * total - s
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    frac = (s - cum[k]) / seg[k]
    return path[k] + frac * (path[k + 1] - path[k])


class ObstacleField:
    """All obstacles of a run, their current placement, and exact geometry against them."""

    def __init__(
        self, obstacles: list[Obstacle], field: tuple[float, float, float, float], dt: float
    ) -> None:
        self.obstacles = obstacles
        self.field = field
        self.dt = dt
        self.t = 0.0
        self.offsets = np.zeros((len(obstacles), 2))
        self.velocities = np.array([o.velocity for o in obstacles]).reshape(-1, 2).copy()
        self._rebuild()

    @property
    def count(self) -> int:
        """Number of obstacles."""
        return len(self.obstacles)

    @property
    def moving(self) -> bool:
        """Whether any obstacle moves."""
        return any(o.motion != "static" for o in self.obstacles)

    def advance(self) -> None:
        """Move every obstacle by one step dt."""
        self.t += self.dt
        lo, hi = np.array(self.field[:2]), np.array(self.field[2:])
        for i, o in enumerate(self.obstacles):
            if o.motion == "path":
                self.offsets[i] = _path_offset(o.path, o.speed, self.t)
            elif o.motion == "velocity":
                self.offsets[i] = self.offsets[i] + self.dt * self.velocities[i]
                b_lo, b_hi = o.bounds(self.offsets[i])
                # bounce off the field borders: the overshoot of this step, at most its own
                # move (an obstacle that starts across a border turns round where it is
                # instead of jumping back by all of its part outside the field)
                moved = self.dt * np.abs(self.velocities[i])
                for axis in range(2):
                    if b_lo[axis] < lo[axis] and self.velocities[i, axis] < 0:
                        self.offsets[i, axis] += 2 * min(lo[axis] - b_lo[axis], moved[axis])
                        self.velocities[i, axis] *= -1
                    elif b_hi[axis] > hi[axis] and self.velocities[i, axis] > 0:
                        self.offsets[i, axis] -= 2 * min(b_hi[axis] - hi[axis], moved[axis])
                        self.velocities[i, axis] *= -1
        self._rebuild()

    def _rebuild(self) -> None:
        disks, edges, owner, polys = [], [], [], []
        for i, o in enumerate(self.obstacles):
            if o.kind == "disk":
                c = o.centre + self.offsets[i]
                disks.append([c[0], c[1], o.radius, i])
            else:
                v = o.vertices + self.offsets[i]
                polys.append((i, v))
                edges.append(np.stack([v, np.roll(v, -1, axis=0)], axis=1))
                owner.append(np.full(len(v), i))
        self.disks = np.array(disks, float).reshape(-1, 4)  # cx, cy, r, obstacle index
        self.edges = np.concatenate(edges) if edges else np.zeros((0, 2, 2))  # (E, 2, 2)
        self.edge_owner = np.concatenate(owner) if owner else np.zeros(0, int)
        self.polygons = polys

    def inside(self, points: np.ndarray) -> np.ndarray:
        """(P,) whether each point (P,2) lies inside (or on) some obstacle."""
        return self.clearance(points) <= 0.0

    def _edge_distance(self, pts: np.ndarray) -> np.ndarray:
        """Unsigned distance of points (P,2) to the nearest polygon edge, inf without edges."""
        if not len(self.edges):
            return np.full(len(pts), np.inf)
        _, d = _nearest_on_segments(pts, self.edges)
        return d.min(axis=1)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (P,) from points to the obstacle surfaces: negative inside."""
        pts = np.asarray(points, float).reshape(-1, 2)
        d = np.full(len(pts), np.inf)
        if len(self.disks):
            dc = np.hypot(
                pts[:, None, 0] - self.disks[None, :, 0], pts[:, None, 1] - self.disks[None, :, 1]
            )
            d = np.minimum(d, (dc - self.disks[None, :, 2]).min(axis=1))
        if len(self.edges):
            de = self._edge_distance(pts)
            inside_poly = np.zeros(len(pts), bool)
            if self.polygons:
                inside_poly = self._inside_polygons(pts)
            d = np.minimum(d, np.where(inside_poly, -de, de))
        return d

    def holding(self, point: np.ndarray) -> list[int]:
        """Indices of the obstacles that hold `point` (2,), their surface included."""
        p = np.asarray(point, float).reshape(1, 2)
        out = [int(i) for cx, cy, r, i in self.disks if np.hypot(p[0, 0] - cx, p[0, 1] - cy) <= r]
        if self.polygons:
            crosses = self._crossings(p)[0]
            _, dist = _nearest_on_segments(p, self.edges)
            for i, _ in self.polygons:
                mine = self.edge_owner == i
                if crosses[mine].sum() % 2 == 1 or dist[0, mine].min() <= 0.0:
                    out.append(i)
        return sorted(out)

    def _crossings(self, pts: np.ndarray) -> np.ndarray:
        """(P,E) whether the ray from each point towards +x crosses each polygon edge."""
        a, b = self.edges[None, :, 0], self.edges[None, :, 1]
        p = pts[:, None, :]
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[..., 0] + (p[..., 1] - a[..., 1]) * (b[..., 0] - a[..., 0]) / (
                b[..., 1] - a[..., 1]
            )
        return ((a[..., 1] > p[..., 1]) != (b[..., 1] > p[..., 1])) & (p[..., 0] < x_cross)

    def _inside_polygons(self, pts: np.ndarray) -> np.ndarray:
        crosses = self._crossings(pts)
        out = np.zeros(len(pts), bool)
        for i, _ in self.polygons:
            out |= (crosses[:, self.edge_owner == i].sum(axis=1) % 2) == 1
        return out

    def segment_clearance(self, start: np.ndarray, end: np.ndarray) -> np.ndarray:
        """Smallest signed distance (P,) to the obstacles along segments start -> end (P,2):
        negative when a segment enters an obstacle."""
        start = np.asarray(start, float).reshape(-1, 2)
        end = np.asarray(end, float).reshape(-1, 2)
        out = np.minimum(self.clearance(start), self.clearance(end))
        if len(self.disks):
            c = self.disks[None, :, :2]
            _, d = _nearest_on_segments(c[0], np.stack([start, end], axis=1))  # (D,P)
            out = np.minimum(out, (d.T - self.disks[None, :, 2]).min(axis=1))
        if len(self.edges):
            seg = np.stack([start, end], axis=1)
            crosses = _segments_cross(
                seg[:, None, 0], seg[:, None, 1], self.edges[None, :, 0], self.edges[None, :, 1]
            ).any(axis=1)
            verts = self.edges[:, 0]
            _, dv = _nearest_on_segments(verts, seg)  # (E,P): vertex to node segment
            out = np.minimum(out, dv.min(axis=0))
            out = np.where(crosses, np.minimum(out, 0.0), out)
        return out

    def nearest_points(self, point: np.ndarray) -> list[np.ndarray]:
        """For each obstacle, its surface point nearest to `point` (2,) (eq. 19, exact)."""
        out = []
        p = np.asarray(point, float)
        for i, o in enumerate(self.obstacles):
            if o.kind == "disk":
                c = o.centre + self.offsets[i]
                e = p - c
                n = np.hypot(*e)
                out.append(c + o.radius * (e / n if n > 0 else np.array([1.0, 0.0])))
            else:
                edges = self.edges[self.edge_owner == i]
                q, d = _nearest_on_segments(p[None], edges)
                out.append(q[0, int(np.argmin(d[0]))])
        return out

    def cast(self, origins: np.ndarray, angles: np.ndarray, range_max: float) -> np.ndarray:
        """Range (P,A) from each origin (P,2) along each map-frame angle (A,) to the first
        obstacle surface; inf when nothing is hit within range_max. An origin inside an
        obstacle reads 0."""
        o = np.asarray(origins, float).reshape(-1, 2)
        u = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (A,2)
        best = np.full((len(o), len(angles)), np.inf)
        if len(self.disks):
            rel = o[:, None, :] - self.disks[None, :, :2]  # (P,D,2)
            bb = (rel[:, None, :, :] * u[None, :, None, :]).sum(axis=-1)  # (P,A,D)
            cc = (rel * rel).sum(axis=-1)[:, None, :] - self.disks[None, None, :, 2] ** 2
            disc = bb * bb - cc
            root = np.sqrt(np.maximum(disc, 0.0))
            t1 = -bb - root
            t = np.where(t1 >= 0, t1, -bb + root)
            t = np.where(cc <= 0, 0.0, t)  # inside
            ok = (disc >= 0) & (t >= 0)
            best = np.minimum(best, np.where(ok, t, np.inf).min(axis=-1))
        if len(self.edges):
            a = self.edges[None, None, :, 0]  # (1,1,E,2)
            e = self.edges[None, None, :, 1] - self.edges[None, None, :, 0]
            r = u[None, :, None, :]
            w = a - o[:, None, None, :]
            den = r[..., 0] * e[..., 1] - r[..., 1] * e[..., 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
                s = (w[..., 0] * r[..., 1] - w[..., 1] * r[..., 0]) / den
            ok = (den != 0) & (t >= 0) & (s >= 0) & (s <= 1)
            best = np.minimum(best, np.where(ok, t, np.inf).min(axis=-1))
            inside = self._inside_polygons(o)
            best = np.where(inside[:, None], 0.0, best)
        return np.where(best <= range_max, best, np.inf)

    def leave_distance(self, points: np.ndarray, dirs: np.ndarray, limit: float) -> np.ndarray:
        """Distance (P,) along each unit direction (P,2) from each point (P,2) to where the
        ray first lies outside every obstacle (clearance > 0): 0 for a point already outside,
        inf when the ray is still inside beyond `limit`. Exact per obstacle, to within
        LEAVE_NUDGE_M per obstacle left (each exit is stepped over by that much)."""
        p0 = np.asarray(points, float).reshape(-1, 2)
        u = np.asarray(dirs, float).reshape(-1, 2)
        total = np.zeros(len(p0))
        todo = np.arange(len(p0))
        while todo.size:
            pts = p0[todo] + total[todo, None] * u[todo]
            stuck = self.clearance(pts) <= 0.0
            todo = todo[stuck]
            if not todo.size:
                break
            total[todo] += self._exit_along(pts[stuck], u[todo]) + LEAVE_NUDGE_M
            over = total[todo] > limit
            total[todo[over]] = np.inf
            todo = todo[~over]
        return total

    def _exit_along(self, pts: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Distance (P,) along u (P,2) from pts (P,2) out of every obstacle that holds them
        (0 for those that hold none): the largest of their exits along the ray."""
        out = np.zeros(len(pts))
        if len(self.disks):
            rel = pts[:, None, :] - self.disks[None, :, :2]  # (P,D,2)
            bb = (rel * u[:, None, :]).sum(axis=-1)
            cc = (rel * rel).sum(axis=-1) - self.disks[None, :, 2] ** 2
            exit_t = -bb + np.sqrt(np.maximum(bb * bb - cc, 0.0))
            out = np.maximum(out, np.where(cc <= 0.0, exit_t, 0.0).max(axis=1))
        for i, v in self.polygons:
            a, b = v, np.roll(v, -1, axis=0)
            e = (b - a)[None]  # (1,E,2)
            w = a[None] - pts[:, None, :]  # (P,E,2)
            r = u[:, None, :]
            den = r[..., 0] * e[..., 1] - r[..., 1] * e[..., 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (w[..., 0] * e[..., 1] - w[..., 1] * e[..., 0]) / den
                s = (w[..., 0] * r[..., 1] - w[..., 1] * r[..., 0]) / den
            ok = (den != 0) & (t > 0) & (s >= 0) & (s <= 1)
            first = np.where(ok, t, np.inf).min(axis=1)
            held = ((self.edge_owner == i)[None] & self._crossings(pts)).sum(axis=1) % 2 == 1
            out = np.maximum(out, np.where(held & np.isfinite(first), first, 0.0))
        return out

    def open_cells(self, centres: np.ndarray) -> np.ndarray:
        """Whether each cell centre (...,2) lies outside every obstacle."""
        shape = centres.shape[:-1]
        return ~self.inside(centres.reshape(-1, 2)).reshape(shape)


def _nearest_on_segments(points: np.ndarray, segments: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest point (P,S,2) on each segment (S,2,2) to each point (P,2), and the distances."""
    a = segments[None, :, 0]
    ab = segments[None, :, 1] - a
    ap = points[:, None, :] - a
    den = (ab * ab).sum(axis=-1)
    t = np.clip((ap * ab).sum(axis=-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    q = a + t[..., None] * ab
    return q, np.hypot(*(points[:, None, :] - q).transpose(2, 0, 1))


def scan_angles(beams: int) -> tuple[np.float32, np.float32]:
    """(angle_min, angle_increment) of the map-aligned scan as the float32 values of a
    sensor_msgs/LaserScan: beams start at -pi and go counter-clockwise round the circle."""
    return np.float32(-np.pi), np.float32(2.0 * np.pi / beams)
