"""The objective J = Q + alpha U - beta C (eq. 7) and one constrained step of max J."""

import numpy as np
import pytest

from mstrack_node.core.connectivity import EDGE_MARGIN_M, rng_neighbours
from mstrack_node.core.motion import (
    MotionProblem,
    best_step,
    kinetic_energy,
    kinetic_energy_gradient,
    objective,
    objective_gradient,
)
from mstrack_world.core.world import disc_graph_connected

RC = 30.0
FIELD = (0.0, 0.0, 120.0, 120.0)
MAX_STEP = 3.0


def random_spd(rng, count, low, high):
    q, _ = np.linalg.qr(rng.normal(size=(count, 2, 2)))
    ev = np.exp(rng.uniform(np.log(low), np.log(high), (count, 2)))
    return np.einsum("bij,bj,bkj->bik", q, ev, q)


def unit(angle):
    return np.stack([np.cos(angle), np.sin(angle)], axis=-1)


def make_problem(own, nbr, mask, target, rng, alpha=1.0, beta=0.001):
    """A MotionProblem for the batch; RNG edges from the masked neighbours."""
    b = own.shape[0]
    return MotionProblem(
        own=own,
        own_var=rng.uniform(0.05, 1.0, b),
        target=target,
        base_info=random_spd(rng, b, 0.01, 2.0),
        nbr=nbr,
        edges=rng_neighbours(own, nbr, mask, RC),
        amplitude=100.0,
        comm_radius=RC,
        stretch_start=0.8,
        alpha=alpha,
        beta=beta,
        mass=1.0,
        dt=1.0,
        max_step=MAX_STEP,
        field=FIELD,
    )


def random_problems(rng, b, max_nbrs=5, alpha=1.0):
    """B independent nodes: up to max_nbrs neighbours within r_c (padded), target 2-30 m away."""
    own = rng.uniform(5.0, 115.0, (b, 2))
    nbr = own[:, None] + rng.uniform(-RC, RC, (b, max_nbrs, 2))
    count = rng.integers(0, max_nbrs + 1, b)
    mask = (np.arange(max_nbrs)[None] < count[:, None]) & (
        np.linalg.norm(nbr - own[:, None], axis=-1) <= RC
    )
    nbr = np.where(mask[..., None], nbr, 0.0)
    target = own + rng.uniform(2.0, 30.0, (b, 1)) * unit(rng.uniform(0, 2 * np.pi, b))
    return make_problem(own, nbr, mask, target, rng, alpha=alpha)


def sub_problem(p, i):
    """Node i of a batched problem as a batch of one."""
    s = slice(i, i + 1)
    return MotionProblem(
        own=p.own[s],
        own_var=p.own_var[s],
        target=p.target[s],
        base_info=p.base_info[s],
        nbr=p.nbr[s],
        edges=p.edges[s],
        amplitude=p.amplitude,
        comm_radius=p.comm_radius,
        stretch_start=p.stretch_start,
        alpha=p.alpha,
        beta=p.beta,
        mass=p.mass,
        dt=p.dt,
        max_step=p.max_step,
        field=p.field,
    )


def violation(p, steps):
    """Largest excess over speed disc, r_c/2 midpoint discs and field box; (B,C), > 0 breaks."""
    speed = np.linalg.norm(steps, axis=-1) - p.max_step
    new = p.own[:, None] + steps
    mid = 0.5 * (p.own[:, None] + p.nbr)
    dist = np.linalg.norm(new[:, :, None] - mid[:, None], axis=-1) - (0.5 * RC - EDGE_MARGIN_M)
    disc = np.where(p.edges[:, None], dist, -np.inf).max(axis=-1, initial=-np.inf)
    lo, hi = np.array(p.field[:2]), np.array(p.field[2:])
    box = np.maximum(lo - new, new - hi).max(axis=-1)
    return np.maximum(np.maximum(speed, disc), box)


def test_kinetic_energy_is_half_m_v_squared():
    """C of eq. (5) read as m ||u||^2 / (2 dt^2), with gradient m u / dt^2."""
    u = np.array([[3.0, 4.0]])
    assert kinetic_energy(u, 2.0, 3.0)[0] == pytest.approx(0.5 * 3.0 * 25.0 / 4.0)
    np.testing.assert_allclose(kinetic_energy_gradient(u, 2.0, 3.0), 3.0 * u / 4.0)


def test_objective_is_sum_of_its_terms():
    """Eq. (7): J = Q + alpha U - beta C, checked by switching the weights."""
    rng = np.random.default_rng(40)
    p = random_problems(rng, 20, alpha=0.0)
    steps = rng.normal(size=(20, 3, 2))
    j_q = objective(p.__class__(**{**p.__dict__, "beta": 0.0}), steps)
    j_qc = objective(p, steps)
    np.testing.assert_allclose(
        j_q - j_qc, 0.001 * kinetic_energy(steps, 1.0, 1.0), rtol=1e-9, atol=1e-15
    )


def test_objective_gradient_matches_finite_differences():
    """dJ/du of eq. (7) (eq. 15-18 for Q, eq. 21 for U) against central differences."""
    rng = np.random.default_rng(41)
    p = random_problems(rng, 150, alpha=1.0)
    steps = rng.uniform(-MAX_STEP, MAX_STEP, (150, 4, 2))
    grad = objective_gradient(p, steps)
    h = 1e-5
    fd = np.empty_like(grad)
    for k in range(2):
        e = np.eye(2)[k] * h
        fd[..., k] = (objective(p, steps + e) - objective(p, steps - e)) / (2 * h)
    scale = np.linalg.norm(grad, axis=-1, keepdims=True)
    assert np.all(np.abs(grad - fd) <= 1e-5 * scale + 1e-9)


def test_best_step_respects_speed_box_and_midpoint_discs():
    """The step stays in ||u|| <= v dt, the field, and r_c/2 of every RNG edge's midpoint."""
    rng = np.random.default_rng(42)
    p = random_problems(rng, 400)
    u = best_step(p)
    assert u.shape == (400, 2)
    assert violation(p, u[:, None])[:, 0].max() <= 1e-9
    assert np.mean(np.linalg.norm(u, axis=1) > 0.5) > 0.5  # it does move


def test_best_step_is_never_worse_than_standing_still():
    """J(u*) >= J(0): u = 0 is always a candidate."""
    rng = np.random.default_rng(43)
    p = random_problems(rng, 400)
    u = best_step(p)
    j_best = objective(p, u[:, None])[:, 0]
    j_zero = objective(p, np.zeros((400, 1, 2)))[:, 0]
    assert np.all(j_best >= j_zero)
    assert np.mean(j_best > j_zero) > 0.5


def test_best_step_of_a_batch_equals_each_node_alone():
    """Batch of all and batch of one give bit-identical steps (ROS node vs simulator)."""
    rng = np.random.default_rng(44)
    p = random_problems(rng, 30)
    u = best_step(p)
    for i in range(30):
        np.testing.assert_array_equal(best_step(sub_problem(p, i))[0], u[i])


GRID = np.linspace(-MAX_STEP, MAX_STEP, 201)  # 0.03 m spacing
GRID_STEPS = np.stack(np.meshgrid(GRID, GRID, indexing="ij"), axis=-1).reshape(-1, 2)


def test_best_step_is_close_to_dense_grid_maximum():
    """Against max J over a 201x201 grid of feasible displacements, 200 random problems.

    Tolerance: the shortfall J_grid - J(u*) is at most 1 % of the available improvement
    J_grid - J(0) in at least 97 % of the problems and at most 25 % in every one. The
    pattern search is a heuristic; its misses are where the optimum slides along a
    curved constraint (a stretched RNG edge's midpoint disc) or lies between directions.
    Measured on this seed: 3 problems of 200 above 1 %, the worst 14.5 % of the gain
    (1.4 % of |J|); in 91 % of the problems best_step beats the grid maximum.
    """
    rng = np.random.default_rng(45)
    b = 200
    p = random_problems(rng, b)
    u = best_step(p)
    j_best = objective(p, u[:, None])[:, 0]
    j_zero = objective(p, np.zeros((b, 1, 2)))[:, 0]
    shortfall = np.empty(b)
    for i in range(b):
        one = sub_problem(p, i)
        feasible = GRID_STEPS[violation(one, GRID_STEPS[None])[0] <= 0]
        j_grid = objective(one, feasible[None])[0].max()
        gain = j_grid - j_zero[i]
        shortfall[i] = (j_grid - j_best[i]) / gain if gain > 1e-12 * abs(j_grid) else 0.0
    assert np.mean(shortfall <= 0.01) >= 0.97
    assert shortfall.max() <= 0.25
    assert np.median(shortfall) <= 1e-3


def spread_network(rng, count):
    """A random tree grown inside the field: each node 0.8-0.99 r_c from its parent and at
    least 0.6 r_c from all others, so the network is connected with stretched links."""
    pts = [rng.uniform(40.0, 80.0, 2)]
    while len(pts) < count:
        cand = pts[rng.integers(len(pts))] + rng.uniform(0.8, 0.99) * RC * unit(
            rng.uniform(0, 2 * np.pi)
        )
        inside = np.all((cand > 1.0) & (cand < 119.0))
        if inside and np.linalg.norm(np.array(pts) - cand, axis=1).min() >= 0.6 * RC:
            pts.append(cand)
    return np.array(pts)


def one_hop_arrays(pos):
    """Each node's one-hop neighbours (within r_c), padded with zeros under mask False."""
    n = len(pos)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    near = (d <= RC) & ~np.eye(n, dtype=bool)
    width = max(1, int(near.sum(axis=1).max()))
    nbr = np.zeros((n, width, 2))
    mask = np.zeros((n, width), bool)
    idx = np.full((n, width), -1)
    for i in range(n):
        js = np.flatnonzero(near[i])
        nbr[i, : len(js)] = pos[js]
        mask[i, : len(js)] = True
        idx[i, : len(js)] = js
    return nbr, mask, idx


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_simultaneous_steps_keep_every_rng_edge_within_comm_radius(alpha):
    """All nodes step at once towards random, diverging targets; every RNG edge of the
    previous positions stays <= r_c and the disc graph stays connected (module docstring of
    connectivity: the r_c/2 midpoint discs)."""
    rng = np.random.default_rng(46 + int(alpha))
    stepped = 0
    for _ in range(4):
        pos = spread_network(rng, 12)
        for _ in range(30):
            nbr, mask, idx = one_hop_arrays(pos)
            far = rng.uniform(5.0, 40.0, (len(pos), 1)) * unit(rng.uniform(0, 2 * np.pi, len(pos)))
            p = make_problem(pos, nbr, mask, pos + far, rng, alpha=alpha, beta=1e-4)
            u = best_step(p)
            new = pos + u
            assert np.all(np.linalg.norm(u, axis=1) <= MAX_STEP + 1e-9)
            assert np.all((new >= 0.0) & (new <= 120.0))
            for i in range(len(pos)):
                for m in np.flatnonzero(p.edges[i]):
                    assert np.linalg.norm(new[i] - new[idx[i, m]]) <= RC
            assert disc_graph_connected(new, RC)
            stepped += int(np.count_nonzero(np.linalg.norm(u, axis=1) > 0.1))
            pos = new
    assert stepped > 500  # nodes really moved
