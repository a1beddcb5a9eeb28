"""The motion policies of issue 5: greedy, all-active and static in the node core, and the
world's centralized fisher planner (core/planner.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from mstrack_msgs_py.records import ReportColumns
from mstrack_node.core.connectivity import rng_neighbours
from mstrack_node.core.estimation import predict
from mstrack_node.core.linalg import det2, inv2
from mstrack_node.core.tracker import TrackerParams, neighbours_from_reports, node_step
from mstrack_world.core.planner import apply_plan, fisher_plan, sensor_information
from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import ScenarioError, load_scenario

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_tracker import CONFIG, POS, run_default  # noqa: E402


def _edges_kept(params, ids, obs, reports, u):
    pos = obs[:, POS]
    nbrs = neighbours_from_reports(ids, pos, reports, params.comm_radius)
    edges = rng_neighbours(pos, nbrs.pos, nbrs.mask, params.comm_radius)
    new = pos + u
    for i in range(len(ids)):
        for m in np.flatnonzero(edges[i]):
            assert np.linalg.norm(new[i] - new[int(nbrs.ids[i, m])]) <= params.comm_radius


def test_greedy_moves_only_detecting_nodes_straight_at_the_predicted_estimate():
    """A moving node detects the target and steps along (predicted own estimate - own), at
    most max_speed*dt, full length unless the connectivity set cuts it; RNG edges hold."""
    seen = {"moved": 0, "full": 0}

    def check(k, params, ids, obs, reports, state, new_state, u):
        moved = np.linalg.norm(u, axis=1) > 0
        assert np.all(obs[moved, 3] > 0)  # ObservationColumns.DETECTED
        nxt, _ = predict(
            new_state.mean, new_state.cov, params.dt, params.accel_psd, params.field, params.turn_sd
        )
        for i in np.flatnonzero(moved & new_state.has_estimate):
            goal = nxt[i, :2] - obs[i, POS]
            cross = goal[0] * u[i, 1] - goal[1] * u[i, 0]
            assert abs(cross) <= 1e-9 * np.linalg.norm(goal) * np.linalg.norm(u[i]) + 1e-12
            assert u[i] @ goal > 0
            length = np.linalg.norm(u[i])
            assert length <= params.max_speed * params.dt + 1e-9
            seen["full"] += int(length > params.max_speed * params.dt - 1e-9)
        seen["moved"] += int(moved.sum())
        _edges_kept(params, ids, obs, reports, u)

    run_default(25, {"policy": "greedy"}, per_step=check)
    assert seen["moved"] > 20 and seen["full"] > 10, seen


def test_greedy_keeps_the_hard_obstacle_constraint():
    """Among obstacles the greedy step is cut short at the margin, as the paper's is: only
    the motion rule differs. Seed 2 of point_obstacles.yaml before: a node heading for the
    estimate across an obstacle was stopped by the world on steps 183-188 (13 collisions)."""
    summary, arrays = simulate(
        load_scenario("config/point_obstacles.yaml", {"seed": 2, "steps": 190, "policy": "greedy"})
    )
    assert summary["distance_m"] > 100.0, "greedy nodes must move for this to mean anything"
    assert summary["collisions"] == 0, np.flatnonzero(arrays["collisions"])
    assert summary["min_clearance_m"] > 0.0


@pytest.mark.parametrize("policy", ["paper", "all-active"])
def test_all_active_adopts_everywhere_and_never_releases_for_distance(policy):
    """With all-active, most nodes with an active neighbour hold a track after the
    step (an adopted track that the ranges contradict and that cannot restart is still
    dropped, and re-adopted the step after), and
    nodes keep tracks whose estimate is beyond release_radius without detecting; the paper
    policy releases those."""
    counts = {"donor": 0, "held": 0, "far": 0, "active": []}

    def check(k, params, ids, obs, reports, state, new_state, u):
        nbrs = neighbours_from_reports(ids, obs[:, POS], reports, params.comm_radius)
        had_donor = np.any(nbrs.active, axis=1)
        counts["donor"] += int(had_donor.sum())
        counts["held"] += int((had_donor & new_state.has_estimate).sum())
        dist = np.linalg.norm(new_state.mean[:, :2] - obs[:, POS], axis=1)
        far = new_state.has_estimate & (obs[:, 3] == 0) & (dist > params.release_radius)
        counts["far"] += int(far.sum())
        counts["active"].append(int(new_state.has_estimate.sum()))
        _edges_kept(params, ids, obs, reports, u)

    run_default(12, {"policy": policy}, per_step=check)
    if policy == "all-active":
        assert counts["held"] >= 0.7 * counts["donor"] and counts["far"] > 20, counts
        assert max(counts["active"]) >= 20
    else:
        assert counts["far"] == 0 and max(counts["active"]) < 15, counts


def test_static_policy_equals_mobile_false():
    """policy static and mobile false are the same run, with no motion."""
    a, arr_a = simulate(load_scenario(CONFIG, {"steps": 25, "policy": "static"}))
    b, arr_b = simulate(load_scenario(CONFIG, {"steps": 25, "mobile": False}))
    assert a["distance_m"] == 0.0 and a["policy"] == b["policy"] == "static"
    np.testing.assert_array_equal(arr_a["estimate"], arr_b["estimate"])


@pytest.mark.parametrize("policy", ["greedy", "all-active"])
def test_batch_of_one_equals_batch_of_all_for_the_new_policies(policy):
    """Each node stepped alone gives the bit-identical state and u as the whole batch."""

    def check(k, params, ids, obs, reports, state, new_state, u):
        for i in range(ids.shape[0]):
            one = neighbours_from_reports(
                ids[i : i + 1], obs[i : i + 1, POS], reports[::-1], params.comm_radius
            )
            s_i, u_i = node_step(
                params, ids[i : i + 1], obs[i : i + 1], state.take(np.array([i])), one
            )
            assert s_i.has_estimate[0] == new_state.has_estimate[i]
            np.testing.assert_array_equal(s_i.mean[0], new_state.mean[i])
            np.testing.assert_array_equal(u_i[0], u[i])

    run_default(12, {"policy": policy}, per_step=check)


def _reports(positions, active, mean, cov_pos):
    c = ReportColumns
    rows = np.zeros((len(positions), c.WIDTH))
    rows[:, c.ID] = np.arange(len(positions))
    rows[:, c.X : c.Y + 1] = positions
    rows[:, c.NOISE_VAR] = 0.1
    rows[:, c.ACTIVE] = active
    cov = np.diag([cov_pos, cov_pos, 1.0, 1.0])
    rows[:, c.MEAN] = np.where(np.array(active)[:, None], mean, 0.0)
    rows[:, c.COV] = np.where(np.array(active)[:, None], cov.reshape(16), 0.0)
    return rows


def _info(p, rows, u):
    c = ReportColumns
    act = rows[:, c.ACTIVE] > 0
    best = int(np.argmin(np.where(act, rows[:, c.COV][:, 0] * rows[:, c.COV][:, 5], np.inf)))
    mean, cov = rows[best : best + 1, c.MEAN], rows[best : best + 1, c.COV].reshape(1, 4, 4)
    for _ in range(2):  # the test reports carry no detection: predictions only
        mean, cov = predict(mean, cov, p.dt, p.accel_psd, p.field, p.turn_sd)
    t, cp = mean[0, :2], cov[0, :2, :2]
    pos = rows[:, c.X : c.Y + 1] + u
    return det2(inv2(cp) + sensor_information(t, pos, rows[:, c.NOISE_VAR], cp, p).sum(axis=0))


def test_fisher_plan_improves_det_information_within_the_speed_limit_and_is_order_free():
    """The plan never lowers det I below standing still, moves only active nodes by at most
    max_speed*dt, keeps them in the field and does not depend on the order of the rows."""
    p = TrackerParams()
    rng = np.random.default_rng(4)
    for _ in range(5):
        pos = rng.uniform(10.0, 110.0, size=(8, 2))
        active = [True, True, True, False, False, True, False, False]
        mean = np.array([60.0, 60.0, 2.0, -1.0]) + rng.normal(0, 3, 4)
        rows = _reports(pos, active, mean, 2.0)
        ids, u = fisher_plan(p, rows)
        np.testing.assert_array_equal(ids, [0, 1, 2, 5])
        assert np.all(np.linalg.norm(u, axis=1) <= p.max_speed * p.dt + 1e-12)
        full = apply_plan(np.arange(8), np.zeros((8, 2)), ids, u)
        assert np.all((pos + full >= 0) & (pos + full <= 120))
        assert _info(p, rows, full) >= _info(p, rows, np.zeros((8, 2)))
        order = rng.permutation(8)
        ids2, u2 = fisher_plan(p, rows[order])
        np.testing.assert_array_equal(ids2, ids)
        np.testing.assert_array_equal(u2, u)


def test_fisher_plan_of_one_node_is_the_best_candidate_by_brute_force():
    """With a single mover, coordinate ascent is a search over its candidate steps: its
    choice is the argmax of det I over those candidates, evaluated here directly."""
    from mstrack_world.core.planner import _candidate_steps

    p = TrackerParams()
    rows = _reports(np.array([[50.0, 60.0], [75.0, 60.0]]), [True, False], [62, 60, 1, 0], 3.0)
    ids, u = fisher_plan(p, rows)
    cand = _candidate_steps(p.max_speed * p.dt)
    values = [_info(p, rows, np.array([c, [0.0, 0.0]])) for c in cand]
    assert _info(p, rows, np.array([u[0], [0.0, 0.0]])) == pytest.approx(max(values), rel=1e-12)
    assert np.linalg.norm(u[0]) > 0


def test_fisher_plan_plans_around_the_world_s_network_estimate():
    """Under `consensus` the planner takes the narrowest of three agreeing tracks, not a
    narrower one alone 40 m away: its plan is the one `narrowest` makes once that lone
    track is the widest (the other rows' covariances play no other part in the plan)."""
    p = TrackerParams()
    pos = np.array([[50.0, 55.0], [55.0, 65.0], [65.0, 55.0], [95.0, 60.0], [70.0, 70.0]])
    rows = _reports(pos, [True, True, True, True, False], [0.0, 0.0, 0.0, 0.0], 1.0)
    c = ReportColumns
    rows[:4, c.MEAN] = [
        [60.0, 60.0, 1, 0],
        [61.0, 59.0, 1, 0],
        [58.0, 62.0, 1, 0],
        [100.0, 60, 0, 1],
    ]
    for i, var in enumerate([2.0, 3.0, 4.0, 0.5]):
        rows[i, c.COV] = np.diag([var, var, 1.0, 1.0]).reshape(16)
    lone_widest = rows.copy()
    lone_widest[3, c.COV] = np.diag([9.0, 9.0, 1.0, 1.0]).reshape(16)
    ids, u = fisher_plan(p, rows, None, "consensus", 5.0)
    ids_w, u_w = fisher_plan(p, lone_widest)
    np.testing.assert_array_equal(ids, ids_w)
    np.testing.assert_array_equal(u, u_w)
    assert not np.array_equal(fisher_plan(p, rows)[1], u)  # narrowest: around the lone one


def test_no_active_node_no_plan():
    """Without any track the planner moves nobody."""
    ids, u = fisher_plan(TrackerParams(), _reports(np.zeros((3, 2)), [False] * 3, np.zeros(4), 1))
    assert ids.size == 0 and u.shape == (0, 2)


def test_bad_policy_is_a_scenario_error():
    """An unknown policy name is rejected naming the allowed ones."""
    with pytest.raises(ScenarioError, match="all-active"):
        load_scenario(CONFIG, {"policy": "random"})


def test_fisher_keeps_its_planned_steps_clear_of_obstacles():
    """The world's planner checks the true geometry: on seed 2 of point_obstacles.yaml it
    used to plan nodes into the obstacles (the world stopped them: collisions on steps
    12-18)."""
    summary, arrays = simulate(
        load_scenario("config/point_obstacles.yaml", {"seed": 2, "steps": 30, "policy": "fisher"})
    )
    assert summary["distance_m"] > 10.0, "the planner must move nodes for this to mean anything"
    assert summary["collisions"] == 0, np.flatnonzero(arrays["collisions"])


def test_fisher_with_a_gas_source_is_a_scenario_error():
    """The planner's Fisher information is of amplitude sensors, not of density readings."""
    source = str(Path(CONFIG).parent / "source_obstacles.yaml")
    with pytest.raises(ScenarioError, match="allowed with target_kind source: paper"):
        load_scenario(source, {"policy": "fisher"})
    load_scenario(source, {"policy": "fisher", "mobile": False})  # static: nobody is planned


def test_greedy_step_of_a_node_without_a_track_is_not_overwritten_by_its_return_home(
    monkeypatch,
):
    """With idle_return, a greedy node that detects the target and heads for its
    neighbour's estimate without holding a track (its adopted track was released in the
    same step) keeps its greedy step. Before, the idle nodes' return home overwrote it:
    seed 1, step 104, nodes 21 and 22 stepped west towards home instead of east."""
    import mstrack_node.core.tracker as tracker

    greedy = []
    original = tracker._greedy_step

    def recording(p, own, detected, active, target, nbr_mean, donor, has_donor, *rest):
        u, steered = original(p, own, detected, active, target, nbr_mean, donor, has_donor, *rest)
        rows = np.flatnonzero(steered & ~active & (np.linalg.norm(u, axis=1) > 0))
        greedy.append((rows, u[rows].copy()))
        return u, steered

    monkeypatch.setattr(tracker, "_greedy_step", recording)
    checked = []

    def check(k, params, ids, obs, reports, state, new_state, u):
        rows, steps = greedy[-1]
        np.testing.assert_array_equal(u[rows], steps, err_msg=f"step {k}, nodes {rows}")
        checked.extend((k, int(r)) for r in rows)

    run_default(110, {"policy": "greedy", "idle_return": True, "seed": 1}, per_step=check)
    assert checked, "no greedy node without a track moved: the case was not reached"


def test_static_with_a_gas_source_moves_nobody():
    """`--policy static` on a gas source: nobody moves, as with `mobile: false`. The
    source's node step read only `mobile`, so its active nodes went on moving (seed 1, 8
    steps: the same distance as `paper`) while summary.json said `static`."""
    source = str(Path(CONFIG).parent / "source_obstacles.yaml")
    base = {"steps": 8, "source_particles": 500}
    paper, _ = simulate(load_scenario(source, base))
    assert paper["distance_m"] > 1.0, "paper must move nodes for this to mean anything"
    static, arrays = simulate(load_scenario(source, {**base, "policy": "static"}))
    assert static["policy"] == "static"
    assert static["distance_m"] == 0.0 and not np.any(arrays["moves"])
    assert static["active_nodes_mean"] > 0.0  # the nodes track, they only stand still


@pytest.mark.parametrize("policy", ["greedy", "all-active"])
def test_a_point_target_baseline_with_a_gas_source_is_a_scenario_error(policy):
    """greedy and all-active are of the point target's node step; with a source they ran as
    `paper` and were reported as themselves."""
    source = str(Path(CONFIG).parent / "source_obstacles.yaml")
    with pytest.raises(ScenarioError, match=f"{policy} is a baseline.*allowed with"):
        load_scenario(source, {"policy": policy})
    load_scenario(source, {"policy": policy, "mobile": False})  # static: nobody moves


def test_static_nodes_do_not_step_out_of_a_moving_obstacles_way():
    """`static` is "nobody moves", as `mobile: false` is: with a wall sweeping over a node
    its nodes stand, and the run equals the immobile one. Before, static nodes stepped out
    of the wall's way (the idle nodes' obstacle step read `mobile` alone): 17.2 m on steps
    13-21, 2 collisions against the immobile run's 9."""
    from test_obstacle_overrun import wall_scenario

    static = simulate(wall_scenario(30, policy="static"))[1]
    immobile = simulate(wall_scenario(30, mobile=False))[1]
    assert not np.any(static["moves"]), np.abs(static["moves"]).sum(axis=(1, 2))
    for key in ("nodes", "moves", "collisions", "estimate"):
        np.testing.assert_array_equal(static[key], immobile[key], err_msg=key)
