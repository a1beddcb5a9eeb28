"""RNG neighbours, the connectivity potential U (eq. 4, 21) and the feasible step fraction."""

import numpy as np
import pytest

from mstrack_node.core import connectivity
from mstrack_node.core.connectivity import (
    EDGE_MARGIN_M,
    NEAREST_WITNESSES,
    feasible_fraction,
    network_potential,
    node_potential,
    node_potential_gradient,
    phi,
    rng_neighbours,
)

RC = 30.0
STRETCH = 0.8
FIELD = (0.0, 0.0, 120.0, 120.0)


def brute_force_rng(points, comm_radius):
    """Global RNG: ij iff d_ij <= r_c and no w with max(d_iw, d_jw) < d_ij."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    n = len(points)
    adj = np.zeros((n, n), bool)
    for i in range(n):
        for j in range(n):
            if i == j or d[i, j] > comm_radius:
                continue
            witness = [w for w in range(n) if w not in (i, j) and max(d[i, w], d[j, w]) < d[i, j]]
            adj[i, j] = not witness
    return adj


def random_points(rng, count, size=100.0):
    return rng.uniform(0.0, size, (count, 2))


def grid_points(rows, spacing):
    i = np.arange(rows * rows)
    return np.stack([spacing * (i % rows), spacing * (i // rows)], axis=1).astype(float)


def all_others(points):
    """Every node's neighbour array: all other nodes, in index order, (N, N-1, 2)."""
    n = len(points)
    idx = np.array([[j for j in range(n) if j != i] for i in range(n)])
    return points[idx], idx


def one_hop(points, comm_radius, rng):
    """Every node's one-hop neighbours only, padded with random far-off junk under mask False."""
    n = len(points)
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    lists = [[j for j in range(n) if j != i and d[i, j] <= comm_radius] for i in range(n)]
    width = max(len(x) for x in lists)
    nbr = rng.uniform(-50.0, 150.0, (n, width, 2))  # junk that would be witnesses if used
    mask = np.zeros((n, width), bool)
    idx = np.full((n, width), -1)
    for i, x in enumerate(lists):
        nbr[i, : len(x)] = points[x]
        mask[i, : len(x)] = True
        idx[i, : len(x)] = x
    return nbr, mask, idx


def as_matrix(edges, idx, n):
    adj = np.zeros((n, n), bool)
    for i in range(n):
        for m, j in enumerate(idx[i]):
            if j >= 0 and edges[i, m]:
                adj[i, j] = True
    return adj


@pytest.mark.parametrize("seed", range(8))
def test_rng_neighbours_match_brute_force_over_all_points(seed):
    """rng_neighbours with every node as candidate equals the global brute-force RNG."""
    rng = np.random.default_rng(100 + seed)
    pts = random_points(rng, int(rng.integers(5, 30)))
    nbr, idx = all_others(pts)
    edges = rng_neighbours(pts, nbr, np.ones(idx.shape, bool), RC)
    expected = brute_force_rng(pts, RC)
    np.testing.assert_array_equal(as_matrix(edges, idx, len(pts)), expected)
    assert expected.any()


@pytest.mark.parametrize("seed", range(8))
def test_rng_from_one_hop_neighbours_only_equals_global_rng(seed):
    """One-hop information suffices: each node's RNG edges from its r_c-neighbours alone
    (padding masked out) are those of the global brute force, and both ends agree."""
    rng = np.random.default_rng(200 + seed)
    pts = random_points(rng, int(rng.integers(5, 30)))
    nbr, mask, idx = one_hop(pts, RC, rng)
    edges = rng_neighbours(pts, nbr, mask, RC)
    got = as_matrix(edges, idx, len(pts))
    np.testing.assert_array_equal(got, brute_force_rng(pts, RC))
    np.testing.assert_array_equal(got, got.T)
    assert not np.any(edges & ~mask)


def test_rng_keeps_every_edge_of_a_square_grid():
    """Ties: on a square grid nothing is strictly closer to both ends, every side is kept."""
    pts = grid_points(5, 25.0)
    nbr, idx = all_others(pts)
    got = as_matrix(rng_neighbours(pts, nbr, np.ones(idx.shape, bool), RC), idx, 25)
    np.testing.assert_array_equal(got, brute_force_rng(pts, RC))
    assert got.sum() == 2 * 40  # 40 grid sides, counted from both ends


def blocked_only_beyond_nearest(points, comm_radius, nearest):
    """Pairs (i, j) within r_c that some witness blocks, but none of i's `nearest` nearest
    other nodes: the edges the two-pass test decides in its second pass."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    n = len(points)
    count = 0
    for i in range(n):
        near = [w for w in np.argsort(d[i], kind="stable") if w != i][:nearest]
        for j in range(n):
            if i == j or d[i, j] > comm_radius:
                continue
            blocks = [max(d[i, w], d[j, w]) < d[i, j] for w in range(n) if w not in (i, j)]
            if any(blocks) and not any(max(d[i, w], d[j, w]) < d[i, j] for w in near if w != j):
                count += 1
    return count


@pytest.mark.parametrize("seed", range(4))
def test_rng_of_a_crowd_takes_two_passes_and_matches_brute_force(seed):
    """A crowd (every node within r_c of most others, as under `all-active`) is tested in two
    passes, the nearest witnesses first; the edges are the brute force's, also with ties (a
    fine grid), with junk padding, and where only a farther witness blocks an edge."""
    rng = np.random.default_rng(300 + seed)
    crowd = random_points(rng, 60, size=40.0)
    fine = grid_points(8, 5.0) + rng.uniform(0.0, 40.0, 2)
    for pts in (crowd, fine):
        nbr, mask, idx = one_hop(pts, RC, rng)
        assert len(pts) * nbr.shape[1] ** 2 >= connectivity.FIRST_PASS_MIN_TRIPLES
        expected = brute_force_rng(pts, RC)
        got = as_matrix(rng_neighbours(pts, nbr, mask, RC), idx, len(pts))
        np.testing.assert_array_equal(got, expected)
    assert blocked_only_beyond_nearest(crowd, RC, NEAREST_WITNESSES) > 0


def test_rng_one_pass_and_two_passes_agree(monkeypatch):
    """The same edges from the single pass (forced by a high threshold) and the two passes,
    row by row, on random crowds of several sizes."""
    rng = np.random.default_rng(17)
    for count in (8, 20, 45):
        pts = random_points(rng, count, size=35.0)
        nbr, mask, _ = one_hop(pts, RC, rng)
        two = rng_neighbours(pts, nbr, mask, RC)
        monkeypatch.setattr(connectivity, "FIRST_PASS_MIN_TRIPLES", 10**12)
        one = rng_neighbours(pts, nbr, mask, RC)
        monkeypatch.undo()
        np.testing.assert_array_equal(two, one)
        assert two.any()


def test_phi_is_zero_while_slack_and_minus_one_at_comm_radius():
    """phi (eq. 4 as chosen here): 0 up to stretch_start * r_c, -1 at r_c."""
    d = np.array([0.0, 10.0, STRETCH * RC, RC])
    np.testing.assert_allclose(phi(d, RC, STRETCH), [0.0, 0.0, 0.0, -1.0])


def test_node_potential_gradient_matches_finite_differences():
    """Eq. (21) without obstacles: dU_i/deta_i against central differences."""
    rng = np.random.default_rng(31)
    b, c, m = 60, 4, 5
    own = rng.uniform(20, 100, (b, c, 2))
    ang = rng.uniform(0, 2 * np.pi, (b, m))
    rad = rng.uniform(0.5 * RC, 1.05 * RC, (b, m))
    nbr = own[:, :1] + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    edges = rng.random((b, m)) < 0.7
    grad = node_potential_gradient(own, nbr, edges, RC, STRETCH)
    step = 1e-6
    fd = np.empty_like(grad)
    for k in range(2):
        e = np.eye(2)[k] * step
        fd[..., k] = (
            node_potential(own + e, nbr, edges, RC, STRETCH)
            - node_potential(own - e, nbr, edges, RC, STRETCH)
        ) / (2 * step)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8)
    assert np.abs(grad).max() > 0.01


def stretched_network(rng, count):
    """A random meandering chain of `count` nodes, links 0.75-0.98 r_c: connected, and its
    RNG has edges longer than d0 = stretch_start * r_c."""
    pts = [np.zeros(2)]
    heading = rng.uniform(0, 2 * np.pi)
    while len(pts) < count:
        heading += rng.uniform(-0.8, 0.8)
        link = rng.uniform(0.75 * RC, 0.98 * RC)
        pts.append(pts[-1] + link * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(pts)


def fixed_edge_potential(points, adj):
    """U = sum_i sum_{j in N(i)} phi(d_ij) over fixed edges adj (eq. 4), summed directly."""
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return float(np.sum(np.where(adj, phi(d, RC, STRETCH), 0.0)))


@pytest.mark.parametrize("seed", range(5))
def test_network_potential_gradient_is_node_potential_gradient(seed):
    """dU/deta_k of the whole network (RNG edges held fixed) equals node k's eq. (21)
    gradient, factor 2 included; U itself matches the direct double sum."""
    rng = np.random.default_rng(300 + seed)
    pts = stretched_network(rng, 10)
    adj = brute_force_rng(pts, RC)
    assert network_potential(pts, RC, STRETCH) == pytest.approx(
        fixed_edge_potential(pts, adj), rel=1e-13
    )
    nbr, idx = all_others(pts)
    edges = rng_neighbours(pts, nbr, np.ones(idx.shape, bool), RC)
    grad = node_potential_gradient(pts[:, None], nbr, edges, RC, STRETCH)[:, 0]
    step = 1e-6
    checked = 0
    for k in range(len(pts)):
        fd = np.empty(2)
        for axis in range(2):
            plus, minus = pts.copy(), pts.copy()
            plus[k, axis] += step
            minus[k, axis] -= step
            fd[axis] = (fixed_edge_potential(plus, adj) - fixed_edge_potential(minus, adj)) / (
                2 * step
            )
        np.testing.assert_allclose(grad[k], fd, rtol=1e-6, atol=1e-8)
        checked += np.abs(fd).max() > 1e-3
    assert checked > 0  # some node sits on a stretched edge


def test_node_potential_change_equals_network_potential_change():
    """Moving node k changes U (fixed edges) by exactly node k's share 2 sum_j phi(d_kj)."""
    rng = np.random.default_rng(33)
    pts = stretched_network(rng, 8)
    adj = brute_force_rng(pts, RC)
    nbr, idx = all_others(pts)
    edges = rng_neighbours(pts, nbr, np.ones(idx.shape, bool), RC)
    for k in range(len(pts)):
        moved = pts.copy()
        moved[k] += rng.normal(size=2)
        d_u = fixed_edge_potential(moved, adj) - fixed_edge_potential(pts, adj)
        share = node_potential(
            np.stack([pts[k], moved[k]])[None], nbr[k : k + 1], edges[k : k + 1], RC, STRETCH
        )
        assert share[0, 1] - share[0, 0] == pytest.approx(d_u, abs=1e-12)


def feasibility_violation(own, steps, nbr, edges, comm_radius, max_step, field):
    """Largest excess (>0: violated) over speed disc, RNG midpoint discs and box; (B,C)."""
    speed = np.linalg.norm(steps, axis=-1) - max_step
    new = own[:, None] + steps
    mid = 0.5 * (own[:, None] + nbr)  # (B,M,2)
    dist = np.linalg.norm(new[:, :, None] - mid[:, None], axis=-1) - (
        0.5 * comm_radius - EDGE_MARGIN_M
    )
    disc = np.where(edges[:, None], dist, -np.inf).max(axis=-1, initial=-np.inf)
    lo, hi = np.array(field[:2]), np.array(field[2:])
    box = np.maximum(lo - new, new - hi).max(axis=-1)
    return np.maximum(np.maximum(speed, disc), box)


def random_feasibility_problem(rng, b, c, m, max_step):
    own = rng.uniform(0.5, 119.5, (b, 2))
    own[: b // 4] = rng.uniform(0.5, 4.0, (b // 4, 2))  # some close to the box corner
    ang = rng.uniform(0, 2 * np.pi, (b, m))
    rad = rng.uniform(0.3 * RC, RC - 1e-3, (b, m))
    nbr = own[:, None] + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    edges = rng_neighbours(own, nbr, np.ones((b, m), bool), RC)
    sang = rng.uniform(0, 2 * np.pi, (b, c))
    slen = rng.uniform(0.0, 2.5 * max_step, (b, c))
    steps = slen[..., None] * np.stack([np.cos(sang), np.sin(sang)], axis=-1)
    return own, steps, nbr, edges


def test_feasible_fraction_keeps_scaled_steps_inside_all_constraints():
    """t*u stays in the speed disc, every RNG midpoint disc of radius r_c/2 and the field."""
    rng = np.random.default_rng(34)
    own, steps, nbr, edges = random_feasibility_problem(rng, 200, 20, 6, 3.0)
    t = feasible_fraction(own, steps, nbr, edges, RC, 3.0, FIELD)
    assert t.shape == (200, 20)
    assert np.all((t >= 0) & (t <= 1))
    viol = feasibility_violation(own, t[..., None] * steps, nbr, edges, RC, 3.0, FIELD)
    assert viol.max() <= 1e-9
    assert np.mean(t < 1) > 0.3  # the constraints bind often enough to matter


def test_feasible_fraction_is_maximal():
    """Where t < 1, the step (t + 1e-6) u breaks some constraint: t is the exit point."""
    rng = np.random.default_rng(35)
    own, steps, nbr, edges = random_feasibility_problem(rng, 200, 20, 6, 3.0)
    t = feasible_fraction(own, steps, nbr, edges, RC, 3.0, FIELD)
    longer = (t + 1e-6)[..., None] * steps
    viol = feasibility_violation(own, longer, nbr, edges, RC, 3.0, FIELD)
    short = t < 1
    assert short.sum() > 100
    assert np.all(viol[short] > 0)


def test_feasible_fraction_without_neighbours_uses_speed_and_box_only():
    """No RNG edges: only the speed disc and the field bound the step."""
    own = np.array([[60.0, 60.0], [1.0, 60.0]])
    steps = np.array([[[6.0, 0.0], [1.0, 1.0]], [[-2.0, 0.0], [0.0, 2.0]]])
    t = feasible_fraction(own, steps, np.zeros((2, 0, 2)), np.zeros((2, 0), bool), RC, 3.0, FIELD)
    np.testing.assert_allclose(t, [[0.5, 1.0], [0.5, 1.0]])


@pytest.mark.parametrize("length", [RC - 2e-6, RC - 1e-7, RC])
def test_node_on_an_edge_at_comm_radius_can_still_move_inwards(length):
    """An RNG edge at (or within 2e-6 m of) r_c, e.g. a grid of spacing r_c, which the
    scenario accepts: a step that shortens the edge is feasible, one that lengthens it is
    not, and no scaled step makes the edge longer than it was."""
    rng = np.random.default_rng(36)
    b = 400
    own = rng.uniform(40, 80, (b, 2))
    ang = rng.uniform(0, 2 * np.pi, b)
    nbr = own + length * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    towards = (nbr - own) / length
    tangent = np.stack([-towards[:, 1], towards[:, 0]], axis=-1)
    steps = np.stack([towards, -towards, 0.7 * towards + 0.7 * tangent], axis=1) * 2.0
    edges = np.ones((b, 1), bool)
    t = feasible_fraction(own, steps, nbr[:, None], edges, RC, 3.0, FIELD)
    assert np.all(t[:, 0] == 1.0)  # straight towards the neighbour
    assert np.all(t[:, 1] <= 1e-9)  # straight away from it
    assert np.all(t[:, 2] > 0.0)  # obliquely inwards
    new = own[:, None] + t[..., None] * steps
    assert np.all(np.linalg.norm(new - nbr[:, None], axis=-1) <= length + 1e-9)
