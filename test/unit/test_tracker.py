"""One lockstep step of the distributed tracker (Section II-B, III-A) for a batch of nodes."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mstrack_msgs_py.records import (
    MAX_WAKE,
    MIN_COV_EIGENVALUE,
    NO_WAKE,
    ObservationColumns,
    ReportColumns,
    valid_estimates,
    validate_reports,
)
from mstrack_node.core.connectivity import rng_neighbours
from mstrack_node.core.estimation import mixture_moments, predict
from mstrack_node.core.tracker import (
    NodeState,
    TrackerParams,
    compose_reports,
    neighbours_from_reports,
    network_estimate,
    network_track,
    node_step,
)
from mstrack_world.core.world import World
from mstrack_world.scenario import load_scenario

CONFIG = Path(__file__).resolve().parents[2] / "config" / "point_target.yaml"
OBS = ObservationColumns
POS = slice(OBS.X, OBS.Y + 1)


def run_default(steps, overrides=None, per_step=None):
    """The reference simulator's loop on config/point_target.yaml; calls per_step(...) each step."""
    scenario = load_scenario(CONFIG, {"steps": steps, **(overrides or {})})
    params = scenario.tracker
    world = World(scenario.world_params, scenario.initial_positions())
    n = world.positions.shape[0]
    ids = np.arange(n, dtype=float)
    state = NodeState.initial(n)
    for k in range(steps):
        obs = world.observe()
        reports = compose_reports(ids, obs, state)
        nbrs = neighbours_from_reports(ids, obs[:, POS], reports, params.comm_radius)
        new_state, u = node_step(params, ids, obs, state, nbrs)
        if per_step is not None:
            per_step(k, params, ids, obs, reports, state, new_state, u)
        state = new_state
        world.advance(u)
    return state


@pytest.mark.parametrize("seed", [1, 7])
def test_batch_of_one_equals_batch_of_all_on_default_scenario(seed):
    """Each node stepped alone (as the rclpy node does, reports in arrival order) gives the
    identical state, wake list and u as the whole batch (as the reference simulator does)."""
    rng = np.random.default_rng(60 + seed)
    seen = {"active": 0, "moved": 0, "adopted": 0, "max_diff": 0.0}

    def check(k, params, ids, obs, reports, state, new_state, u):
        for i in range(ids.shape[0]):
            arrival = reports[rng.permutation(reports.shape[0])]
            one = neighbours_from_reports(
                ids[i : i + 1], obs[i : i + 1, POS], arrival, params.comm_radius
            )
            s_i, u_i = node_step(
                params, ids[i : i + 1], obs[i : i + 1], state.take(np.array([i])), one
            )
            assert s_i.has_estimate[0] == new_state.has_estimate[i], (k, i)
            np.testing.assert_array_equal(s_i.wake[0], new_state.wake[i])
            for got, want in (
                (s_i.mean[0], new_state.mean[i]),
                (s_i.cov[0], new_state.cov[i]),
                (u_i[0], u[i]),
            ):
                diff = float(np.max(np.abs(got - want)))
                seen["max_diff"] = max(seen["max_diff"], diff)
                assert diff <= 1e-12, (k, i, got, want)
        seen["active"] += int(new_state.has_estimate.sum())
        seen["moved"] += int(np.count_nonzero(np.linalg.norm(u, axis=1) > 0))
        seen["adopted"] += int(np.count_nonzero(new_state.has_estimate & ~state.has_estimate))

    run_default(40, {"seed": seed}, per_step=check)
    assert seen["active"] > 30 and seen["moved"] > 30 and seen["adopted"] > 5, seen
    assert seen["max_diff"] == 0.0  # in fact bit-identical


@pytest.mark.parametrize("idle_return", [False, True])
def test_idle_nodes_only_return_home_and_previous_rng_edges_stay_within_comm_radius(idle_return):
    """Without idle_return (the paper) u = 0 for every node without an estimate; with it an
    idle node moves only towards its deployment position. No RNG edge of step k exceeds r_c
    at k+1 either way."""
    counts = {"idle": 0, "returned": 0}

    def check(k, params, ids, obs, reports, state, new_state, u):
        idle = ~new_state.has_estimate
        counts["idle"] += int(idle.sum())
        if not idle_return:
            np.testing.assert_array_equal(u[idle], 0.0)
        else:
            home = new_state.home[idle]
            before = np.linalg.norm(home - obs[idle][:, POS], axis=1)
            after = np.linalg.norm(home - (obs[idle][:, POS] + u[idle]), axis=1)
            assert np.all(after <= before + 1e-9)
            counts["returned"] += int(np.count_nonzero(after < before - 1e-9))
        pos = obs[:, POS]
        nbrs = neighbours_from_reports(ids, pos, reports, params.comm_radius)
        edges = rng_neighbours(pos, nbrs.pos, nbrs.mask, params.comm_radius)
        new = pos + u
        for i in range(len(ids)):
            for m in np.flatnonzero(edges[i]):
                j = int(nbrs.ids[i, m])
                assert np.linalg.norm(new[i] - new[j]) <= params.comm_radius

    run_default(30, {"idle_return": idle_return}, per_step=check)
    assert counts["idle"] > 0 and (counts["returned"] > 0) == idle_return


def test_static_network_never_moves():
    """mobile=False (the --static comparison): u = 0 for all nodes, yet nodes track."""
    tracked = {"active": 0}

    def check(k, params, ids, obs, reports, state, new_state, u):
        np.testing.assert_array_equal(u, 0.0)
        tracked["active"] += int(new_state.has_estimate.sum())

    run_default(20, {"mobile": False}, per_step=check)
    assert tracked["active"] > 0


# --- hand-off, built by hand ------------------------------------------------------------

# Explicit radii: the hand-made geometries below depend on them, not on tuned defaults.
PARAMS = replace(
    TrackerParams(),
    comm_radius=30.0,
    sensing_radius=20.0,
    wake_radius=20.0,
    release_radius=30.0,
    lost_variance=400.0,
    dt=1.0,
    accel_psd=1.0,
)


def observation(x, y, detected=False, z=0.0, var=0.1):
    row = np.zeros(OBS.WIDTH)
    row[OBS.X], row[OBS.Y], row[OBS.DETECTED], row[OBS.Z], row[OBS.NOISE_VAR] = (
        x,
        y,
        detected,
        z,
        var,
    )
    return row


def states(active, means, covs, wakes):
    """NodeState of several nodes from per-node lists."""
    n = len(active)
    wake = np.full((n, MAX_WAKE), NO_WAKE)
    for i, w in enumerate(wakes):
        wake[i, : len(w)] = w
    return NodeState(np.array(active), np.array(means, float), np.array(covs, float), wake)


def step_node(index, ids, obs, state, params=PARAMS):
    """node_step for node `index` alone, from the reports of all."""
    reports = compose_reports(ids, obs, state)
    nbrs = neighbours_from_reports(
        ids[index : index + 1], obs[index : index + 1, POS], reports, params.comm_radius
    )
    return node_step(
        params, ids[index : index + 1], obs[index : index + 1], state.take(np.array([index])), nbrs
    )


HANDOFF_MEAN = [60.0, 85.0, 0.0, -2.0]  # heading for node 1 at (60, 60)
HANDOFF_COV = np.diag([1.0, 1.0, 0.5, 0.5])


def handoff_case(wake_of_0, active_0=True):
    ids = np.array([0.0, 1.0])
    obs = np.stack([observation(40.0, 60.0), observation(60.0, 60.0)])  # nobody detects
    state = states(
        [active_0, False], [HANDOFF_MEAN, np.zeros(4)], [HANDOFF_COV, np.eye(4)], [wake_of_0, []]
    )
    return ids, obs, state


def test_woken_idle_node_adopts_neighbours_predicted_estimate():
    """Hand-off: an idle node named in an active neighbour's wake list takes that
    neighbour's estimate predicted to this step (eq. 11) when it detects nothing itself."""
    ids, obs, state = handoff_case([1.0])
    new, _ = step_node(1, ids, obs, state)
    mean, cov = predict(np.array([HANDOFF_MEAN]), HANDOFF_COV[None], PARAMS.dt, PARAMS.accel_psd)
    assert new.has_estimate[0]
    np.testing.assert_allclose(new.mean[0], mean[0], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(new.cov[0], cov[0], rtol=1e-14, atol=1e-14)


def test_idle_node_not_named_in_a_wake_list_stays_idle():
    """Without a wake entry (or with an idle waker) an idle node that detects nothing stays idle."""
    for wake, active in (([], True), ([0.0], True), ([1.0], False)):
        ids, obs, state = handoff_case(wake, active)
        new, u = step_node(1, ids, obs, state)
        assert not new.has_estimate[0]
        np.testing.assert_array_equal(u, 0.0)


def test_woken_node_adopts_the_best_neighbour_estimate():
    """With several active neighbours the adopted estimate is the one of smallest det P_pos."""
    ids = np.array([0.0, 1.0, 2.0])
    obs = np.stack([observation(40.0, 60.0), observation(60.0, 60.0), observation(80.0, 60.0)])
    tight = np.diag([0.2, 0.2, 0.5, 0.5])
    other_mean = [61.0, 84.0, 0.0, -2.0]
    state = states(
        [True, False, True],
        [HANDOFF_MEAN, np.zeros(4), other_mean],
        [HANDOFF_COV, np.eye(4), tight],
        [[1.0], [], []],
    )
    new, _ = step_node(1, ids, obs, state)
    mean, _ = predict(np.array([other_mean]), tight[None], PARAMS.dt, PARAMS.accel_psd)
    assert new.has_estimate[0]
    np.testing.assert_allclose(new.mean[0], mean[0], rtol=1e-14)


def sensed(x, y, target=(60.0, 85.0)):
    """Observation of a node at (x, y) of a target at `target`, noise-free, within r_s only."""
    d = float(np.hypot(x - target[0], y - target[1]))
    inside = d <= PARAMS.sensing_radius
    return observation(x, y, inside, PARAMS.amplitude / d if inside else 0.0)


def test_active_node_wakes_idle_neighbours_near_predicted_target():
    """Step 6: the wake list holds the idle neighbours within wake_radius of mu(k+1|k), by id."""
    ids = np.array([5.0, 3.0, 9.0, 7.0, 1.0])
    obs = np.stack(
        [
            sensed(42.0, 62.0),  # 5: the active node, 29 m from the target
            sensed(60.0, 62.0),  # 3: idle, 21 m from the predicted target (60, 83): not woken
            sensed(55.0, 80.0),  # 9: idle, 6 m from it: woken
            sensed(64.0, 70.0),  # 7: idle, 14 m: woken
            sensed(50.0, 75.0),  # 1: near, but already active: not woken
        ]
    )
    state = states(
        [True, False, False, False, True],
        [HANDOFF_MEAN, np.zeros(4), np.zeros(4), np.zeros(4), HANDOFF_MEAN],
        [HANDOFF_COV, np.eye(4), np.eye(4), np.eye(4), HANDOFF_COV],
        [[], [], [], [], []],
    )
    new, _ = step_node(0, ids, obs, state)
    assert new.has_estimate[0]
    assert np.linalg.norm(new.mean[0, :2] - [60.0, 85.0]) < 1.0
    assert list(new.wake[0]) == [7.0, 9.0] + [NO_WAKE] * (MAX_WAKE - 2)


def test_neighbours_from_reports_keeps_others_within_radius_sorted_by_id():
    """The one-hop neighbourhood: other nodes within r_c, sorted by id, padding masked."""
    ids = np.array([4.0, 2.0, 0.0, 1.0])
    obs = np.stack(
        [
            observation(0.0, 0.0),
            observation(10.0, 0.0),
            observation(50.0, 0.0),
            observation(0.0, 30.0),
        ]
    )
    state = NodeState.initial(4)
    reports = compose_reports(ids, obs, state)
    nbrs = neighbours_from_reports(ids[[0, 2]], obs[[0, 2], POS], reports, 30.0)
    assert nbrs.mask.shape == (2, 2)
    np.testing.assert_array_equal(nbrs.mask, [[True, True], [False, False]])
    np.testing.assert_array_equal(nbrs.ids[0], [1.0, 2.0])
    np.testing.assert_array_equal(nbrs.pos[0], [[0.0, 30.0], [10.0, 0.0]])
    assert not nbrs.active.any() and not nbrs.detected.any()
    assert reports.shape == (4, ReportColumns.WIDTH)


def test_network_estimate_picks_smallest_det_with_lowest_id_on_ties():
    """The network's estimate is the active node's with the smallest det P_pos."""
    cov = np.tile(np.eye(4), (3, 1, 1))
    cov[1, :2, :2] *= 0.5
    cov[2, :2, :2] *= 0.5
    state = NodeState(
        np.array([True, True, True]),
        np.arange(12.0).reshape(3, 4),
        cov,
        np.full((3, MAX_WAKE), NO_WAKE),
    )
    mean, det_p, index = network_estimate(state)
    assert index == 1 and det_p == pytest.approx(0.25)
    np.testing.assert_array_equal(mean, [4.0, 5.0, 6.0, 7.0])
    mean, det_p, index = network_estimate(NodeState.initial(3))
    assert index == -1 and np.isnan(det_p) and np.all(np.isnan(mean))


def _track_by_counting(active, mean, cov, rule, radius):
    """network_track by explicit loops: each track's count of tracks within `radius`, the
    narrowest of the best-supported (or of all, for narrowest), lowest id on ties."""
    best, best_key = -1, None
    tracks = [i for i in range(len(active)) if active[i]]
    for i in tracks:
        near = sum(1 for j in tracks if np.hypot(*(mean[i, :2] - mean[j, :2])) <= radius)
        p = cov[i, :2, :2]
        det = p[0, 0] * p[1, 1] - p[0, 1] * p[1, 0]
        key = (-near if rule == "consensus" else 0, det, i)
        if best_key is None or key < best_key:
            best, best_key = i, key
    return best


@pytest.mark.parametrize("rule", ["narrowest", "consensus"])
def test_network_track_matches_counting_by_loops(rule):
    """On 300 random networks of 1-12 nodes, tracks in two or three clusters with random
    widths (some equal, for ties), the chosen track is the brute-force count's."""
    rng = np.random.default_rng(7)
    for _ in range(300):
        n = int(rng.integers(1, 13))
        active = rng.random(n) < 0.7
        centres = rng.uniform(0.0, 40.0, (3, 2))
        mean = np.zeros((n, 4))
        mean[:, :2] = centres[rng.integers(0, 3, n)] + rng.normal(0.0, 2.0, (n, 2))
        scale = rng.choice([0.5, 1.0, 2.0], n)
        a = rng.normal(size=(n, 4, 4))
        cov = scale[:, None, None] * (a @ np.swapaxes(a, 1, 2) + np.eye(4))
        expected = _track_by_counting(active, mean, cov, rule, 5.0)
        assert network_track(active, mean, cov, rule, 5.0) == expected


def lone_narrow_track() -> NodeState:
    """Four active nodes: three tracks agreeing near (50, 50), det P 9, 4, 16 (node 1 the
    narrowest), and a narrower one (det P 0.01) alone at (90, 50), as a track on old gas."""
    mean = np.array([[50.0, 50, 0, 0], [52.0, 51, 0, 0], [49.0, 47, 0, 0], [90.0, 50, 0, 0]])
    cov = np.tile(np.eye(4), (4, 1, 1)) * np.array([3.0, 2.0, 4.0, 0.1])[:, None, None]
    return NodeState(np.ones(4, bool), mean, cov, np.full((4, MAX_WAKE), NO_WAKE))


def test_consensus_passes_over_one_narrow_track_away_from_the_others():
    """Of `lone_narrow_track`: narrowest takes the lone one, consensus the narrowest of
    the three."""
    state = lone_narrow_track()
    mean = state.mean
    assert network_estimate(state)[2] == 3
    est, det_p, index = network_estimate(state, "consensus", 5.0)
    assert index == 1 and det_p == pytest.approx(4.0)
    np.testing.assert_array_equal(est, mean[1])
    # within 45 m every track agrees with every other: the narrowest again
    assert network_estimate(state, "consensus", 45.0)[2] == 3
    with pytest.raises(ValueError, match="'median'.*narrowest, consensus"):
        network_estimate(state, "median")


def test_track_start_in_a_sliver_stays_near_the_target():
    """A track started where no grid cell meets every range limit (see test_estimation) is
    consistent with the target (Mahalanobis distance < 13.8), not a tight one at the origin."""
    truth = np.array([50.4, 30.05])
    nodes = [(50.0, 50.0), (52.4, 50.0), (61.5, 46.6)]  # detects, silent, detects
    ids = np.array([0.0, 1.0, 2.0])
    obs = np.stack([sensed(x, y, truth) for x, y in nodes])
    np.testing.assert_array_equal(obs[:, OBS.DETECTED], [1.0, 0.0, 1.0])
    new, _ = step_node(0, ids, obs, NodeState.initial(3))
    assert new.has_estimate[0]
    err = new.mean[0, :2] - truth
    assert err @ np.linalg.solve(new.cov[0, :2, :2], err) < 13.8
    assert np.linalg.norm(new.mean[0, :2] - nodes[0]) <= PARAMS.sensing_radius


def test_square_spaced_at_comm_radius_still_moves():
    """Four nodes on a square of side exactly r_c (accepted as connected) around the target:
    with both RNG edges of each node at r_c, active nodes can still close in diagonally, and
    every RNG edge stays within r_c."""
    moved = {"count": 0}

    def check(k, params, ids, obs, reports, state, new_state, u):
        moved["count"] += int(np.count_nonzero(np.linalg.norm(u, axis=1) > 0))
        pos = obs[:, POS]
        nbrs = neighbours_from_reports(ids, pos, reports, params.comm_radius)
        edges = rng_neighbours(pos, nbrs.pos, nbrs.mask, params.comm_radius)
        new = pos + u
        for i in range(len(ids)):
            for m in np.flatnonzero(edges[i]):
                j = int(nbrs.ids[i, m])
                assert np.linalg.norm(new[i] - new[j]) <= params.comm_radius

    square = {
        "nodes": 4,
        "layout_spacing": 30.0,
        "comm_radius": 30.0,
        "layout_origin": [45.0, 45.0],
    }
    run_default(10, square, per_step=check)
    assert moved["count"] > 5


@pytest.mark.parametrize(
    "config, steps, overrides",
    [
        ("point_obstacles.yaml", 25, {}),
        ("source_obstacles.yaml", 12, {"seed": 5}),  # seed 5: a mix-in at steps 6-7
    ],
)
def test_batch_of_one_equals_batch_of_all_with_obstacles_and_source(config, steps, overrides):
    """With range scans (and for an emission source) each node stepped alone gives the
    identical state and u as the whole batch: `mstrack run` and `mstrack sim` agree."""
    from mstrack_world.reference_sim import world_scans

    scenario = load_scenario(CONFIG.parent / config, {"steps": steps, **overrides})
    params = scenario.tracker
    world = World(scenario.world_params, scenario.initial_positions())
    n = world.positions.shape[0]
    ids = np.arange(n, dtype=float)
    state = NodeState.initial(n)
    rng = np.random.default_rng(5)
    seen = {"active": 0, "moved": 0}
    for k in range(steps):
        obs = world.observe()
        scans = world_scans(world)
        reports = compose_reports(ids, obs, state)
        nbrs = neighbours_from_reports(ids, obs[:, POS], reports, params.comm_radius)
        new_state, u = node_step(params, ids, obs, state, nbrs, scans)
        for i in range(n):
            arrival = reports[rng.permutation(n)]
            one = neighbours_from_reports(
                ids[i : i + 1], obs[i : i + 1, POS], arrival, params.comm_radius
            )
            scan_i = replace(scans, ranges=scans.ranges[i : i + 1])
            s_i, u_i = node_step(
                params, ids[i : i + 1], obs[i : i + 1], state.take(np.array([i])), one, scan_i
            )
            assert s_i.has_estimate[0] == new_state.has_estimate[i], (k, i)
            np.testing.assert_array_equal(s_i.mean[0], new_state.mean[i])
            np.testing.assert_array_equal(s_i.cov[0], new_state.cov[i])
            np.testing.assert_array_equal(u_i[0], u[i])
        seen["active"] += int(new_state.has_estimate.sum())
        seen["moved"] += int(np.count_nonzero(np.linalg.norm(u, axis=1) > 0))
        state = new_state
        world.advance(u)
    assert seen["active"] > 5 and seen["moved"] > 5, seen


def _source_pair_run(neighbour_mix: float, steps: int = 3):
    """Node 0 holds a source track 15 m off the car, node 1 (6 m away) the right one; both
    read the world's plume. Returns node 0's estimate errors and both nodes' active flags
    per step."""
    from mstrack_node.core.source import particle_generators, sample_particles
    from mstrack_world.core.plume import Plume, PlumeParams

    field = (0.0, 0.0, 200.0, 100.0)
    params = TrackerParams(
        target_kind="source", field=field, dt=1.0, sensing_radius=10.0, source_particles=2000,
        model_puffs=60, model_rel_error=0.3, gas_threshold=0.5, accel_psd=0.1,
        speed_prior_sd=2.0, wake_radius=15.0, release_radius=25.0, min_detections=1,
        mobile=False, neighbour_mix=neighbour_mix,
    )  # fmt: skip
    plume = Plume(PlumeParams(field, 2.0, 1.0, 100.0), 1.0)
    s, v = np.array([40.0, 50.0]), np.array([1.5, 0.0])
    plume.emit(s)
    for _ in range(20):
        plume.diffuse()
        s = s + v
        plume.emit(s)
    ids = np.array([0.0, 1.0])
    truth = np.array([*s, *v])
    means = np.stack([truth + [0.0, -15.0, 0.0, 0.0], truth])
    cov = np.tile(np.diag([1.0, 1.0, 0.04, 0.04]), (2, 1, 1))
    particles = sample_particles(means, cov, 2000, particle_generators(ids, 99))
    state = replace(
        NodeState.initial(2), has_estimate=np.ones(2, bool), mean=means, cov=cov,
        particles=particles, log_weights=np.zeros((2, 2000)),
    )  # fmt: skip
    errors, active = [], []
    for k in range(20, 20 + steps):
        plume.diffuse()
        s = s + v
        plume.emit(s)
        pos = np.stack([s + [3.0, 0.0], s + [-3.0, 2.0]])
        obs = np.zeros((2, OBS.WIDTH))
        obs[:, OBS.STEP], obs[:, POS], obs[:, OBS.NOISE_VAR] = k + 1, pos, 0.05
        noise = np.sqrt(0.05) * np.random.default_rng(k).normal(size=2)
        obs[:, OBS.Z] = plume.sample(pos) + noise
        obs[:, OBS.DETECTED] = obs[:, OBS.Z] >= 0.5
        nbrs = neighbours_from_reports(ids, pos, compose_reports(ids, obs, state), 30.0)
        state, _ = node_step(params, ids, obs, state, nbrs)
        errors.append(np.linalg.norm(state.mean[0, :2] - s))
        active.append(state.has_estimate.tolist())
    return np.array(errors), active


def test_a_source_track_contradicted_by_a_neighbours_gets_its_hypothesis_and_the_readings_decide():
    """With `neighbour_mix` the wrong track takes up the neighbour's right one within the
    three steps, without being released on the way; without it, the node holds its wrong
    track (measured: 15-18 m off, active all along), the failure the mix-in is for."""
    errors, active = _source_pair_run(0.1)
    assert np.all(active)
    assert errors[-1] < 2.0, errors
    errors, active = _source_pair_run(0.0)
    assert np.all(active) and errors.min() > 10.0, errors


@pytest.mark.parametrize("z, last, starts", [(0.69, -0.46, False), (1.5, 0.2, True)])
def test_a_source_track_starts_on_gas_not_on_a_noise_peak(monkeypatch, z, last, starts):
    """A lone node and four silent neighbours: 0.69 after -0.46 (noise sd 0.22; seed 26's
    false start) passes the detection and rise tests but not the no-gas test; 1.5 after 0.2
    starts a track. Without the no-gas test the noise peak would start one too."""
    import mstrack_node.core.tracker as tracker

    params = TrackerParams(
        target_kind="source", field=(0.0, 0.0, 200.0, 100.0), sensing_radius=10.0,
        source_particles=500, gas_threshold=0.5, min_detections=1, mobile=False,
    )  # fmt: skip
    ids = np.arange(5.0)
    pos = np.array([[150.0, 50.0], [162.0, 50.0], [138.0, 50.0], [150.0, 62.0], [150.0, 38.0]])
    obs = np.zeros((5, OBS.WIDTH))
    obs[:, OBS.STEP], obs[:, POS], obs[:, OBS.NOISE_VAR] = 30, pos, 0.05
    obs[:, OBS.Z] = [z, 0.1, -0.2, 0.05, 0.15]
    obs[:, OBS.DETECTED] = obs[:, OBS.Z] >= 0.5
    state = replace(NodeState.initial(5), recent_z=np.array([[last], [0.1], [-0.1], [0.0], [0.1]]))
    nbrs = neighbours_from_reports(ids, pos, compose_reports(ids, obs, state), 30.0)
    new, _ = node_step(params, ids, obs, state, nbrs)
    assert new.has_estimate.tolist() == [starts, False, False, False, False]
    if not starts:
        monkeypatch.setattr(tracker, "_no_gas_in_reach", lambda z, v, p: np.zeros(len(z), bool))
        new, _ = node_step(params, ids, obs, state, nbrs)
        assert new.has_estimate[0]


def test_no_gas_in_reach_is_the_chi_square_test_of_zero_density():
    from scipy.stats import chi2

    from mstrack_node.core.tracker import NO_GAS_PROB, _no_gas_in_reach

    var = np.array([[0.05, 0.05, 0.1, 1.0]])
    present = np.array([[True, True, True, False]])
    limit = chi2.ppf(NO_GAS_PROB, 3)
    for stat in (0.5 * limit, 0.999 * limit, 1.001 * limit, 3.0 * limit):
        z = np.sqrt(np.array([[stat / 3, stat / 3, stat / 3, 50.0]]) * var)  # slot 3 absent
        assert _no_gas_in_reach(z, var, present)[0] == (stat <= limit), stat
    assert _no_gas_in_reach(np.zeros((1, 4)), var, np.zeros((1, 4), bool))[0]


def test_wake_spread_widens_the_wake_radius_by_the_major_axis_sd():
    """Step 6 beyond the paper: with wake_spread c, idle neighbours within wake_radius + c
    sd of the predicted position's major axis are woken; c = 0 is the paper's radius."""
    from mstrack_node.core.linalg import major_axis_variance
    from mstrack_node.core.tracker import Neighbours, _wake_list

    rot = np.array([[np.cos(0.6), -np.sin(0.6)], [np.sin(0.6), np.cos(0.6)]])
    cov = rot @ np.diag([9.0, 1.0]) @ rot.T  # major axis sd 3 m, turned
    assert np.isclose(major_axis_variance(cov[None])[0], np.linalg.eigvalsh(cov)[-1])
    pos = np.array([[[20.0, 0.0], [16.0, 0.0], [22.0, 0.0], [5.0, 0.0]]])  # from (0, 0)
    nbrs = Neighbours(
        mask=np.array([[True, True, True, True]]),
        ids=np.array([[4.0, 6.0, 8.0, 9.0]]),
        pos=pos,
        detected=np.zeros((1, 4), bool),
        z=np.zeros((1, 4)),
        noise_var=np.ones((1, 4)),
        active=np.array([[False, False, False, True]]),
        mean=np.zeros((1, 4, 4)),
        cov=np.tile(np.eye(4), (1, 4, 1, 1)),
        wake=np.full((1, 4, MAX_WAKE), NO_WAKE),
    )
    active, target = np.array([True]), np.zeros((1, 2))
    paper = _wake_list(active, nbrs, target, 15.0, cov[None], 0.0)
    wide = _wake_list(active, nbrs, target, 15.0, cov[None], 2.0)  # radius 15 + 2 * 3 = 21 m
    assert list(paper[0]) == [NO_WAKE] * MAX_WAKE
    assert list(wide[0]) == [4.0, 6.0] + [NO_WAKE] * (MAX_WAKE - 2)  # not 8 (22 m), not 9
    idle = _wake_list(np.array([False]), nbrs, target, 15.0, cov[None], 2.0)
    assert list(idle[0]) == [NO_WAKE] * MAX_WAKE


def test_fuse_measurements_runs_the_update_the_parameters_name():
    """`measurement_update` picks grid_update (the default) or the paper's iterated EKF,
    each called with exactly the node's predictions and sensors."""
    from mstrack_node.core.estimation import Readings, grid_update, information_update
    from mstrack_node.core.sensing import amplitude
    from mstrack_node.core.tracker import fuse_measurements

    rng = np.random.default_rng(11)
    mean = np.array([[50.0, 50.0, 3.0, -1.0]])
    cov = np.diag([4.0, 4.0, 1.0, 1.0])[None]
    sensors = mean[:, None, :2] + rng.uniform(-15, 15, (1, 4, 2))
    det = np.array([[True, True, True, False]])
    z = np.where(det, amplitude(np.array([51.0, 49.0]), sensors, 100.0), 0.0)
    var = np.full((1, 4), 0.1)
    present = np.ones((1, 4), bool)
    grid = TrackerParams()
    assert grid.measurement_update == "grid" and not grid.grid_ranges
    readings = Readings(sensors, z, var, det, present)
    got = fuse_measurements(grid, mean, cov, readings)
    want = grid_update(mean, cov, readings, 100.0, grid.sensing_radius, ranges=False)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    iekf = replace(grid, measurement_update="iekf", iekf_iterations=5)
    got = fuse_measurements(iekf, mean, cov, readings)
    want = information_update(mean, cov, sensors, z, var, det, 100.0, 5)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)


@pytest.mark.parametrize("gap", [10.0, 1.0])
def test_a_track_a_neighbours_contradicts_takes_their_mixture_as_prior(gap):
    """neighbour_mix w: node 0's prediction and its active neighbour's, 10 m apart with
    unit variances (beyond the contradiction gate), become the moments of the mixture
    (1 - w) own + w neighbour's before anything else (nobody detects: nothing is fused); 1 m
    apart they agree and the own prediction stays; with w = 0 it always stays."""
    ids = np.array([0.0, 1.0])
    # both tracks beyond the nodes' sensing range (their silence rules nothing out) and
    # within node 0's release radius
    obs = np.stack([observation(40.0, 60.0), observation(40.0, 85.0)])
    own, theirs = [40.0, 35.0, 1.0, 0.0], [40.0 + gap, 35.0, 0.0, 1.0]
    cov = np.diag([1.0, 1.0, 0.5, 0.5])
    state = states([True, True], [own, theirs], [cov, 2.0 * cov], [[], []])
    pred_own = predict(np.array([own]), cov[None], PARAMS.dt, PARAMS.accel_psd)
    pred_theirs = predict(np.array([theirs]), 2.0 * cov[None], PARAMS.dt, PARAMS.accel_psd)
    for w in (0.0, 0.5, 0.2):
        new, _ = step_node(0, ids, obs, state, replace(PARAMS, neighbour_mix=w))
        assert new.has_estimate[0]
        if w == 0.0 or gap < 5.0:
            want = pred_own
        else:
            want = mixture_moments(*pred_own, *pred_theirs, w)
        np.testing.assert_array_equal(new.mean[0], want[0][0])
        np.testing.assert_array_equal(new.cov[0], want[1][0])


def borderline_handoff():
    """Node 0, idle, detects the target and adopts node 1's estimate at node 0's own position
    whose x variance is 1e-12, the smallest a neighbour takes."""
    ids = np.array([0.0, 1.0])
    target = (65.0, 62.0)
    obs = np.stack([sensed(60.0, 60.0, target), sensed(70.0, 60.0, target)])
    tight = np.diag([1e-12, 1.0, 1.0, 1.0])
    state = states(
        [False, True], [np.zeros(4), [60.0, 60.0, 0.0, 0.0]], [np.eye(4), tight], [[], [0.0]]
    )
    return ids, obs, state


def test_a_track_is_always_one_a_neighbour_takes():
    """A neighbour's estimate at the very edge of what the wire takes (x variance 1e-12),
    adopted and fused, left the posterior at 5e-13 and, with no process noise, there for
    good: every report of the node, its reading too, was refused. The posterior is clamped
    into the band instead (its eigenvalues raised, never lowered) and the report passes."""
    scenario = load_scenario(CONFIG, {})
    params = scenario.tracker
    assert params.accel_psd == 0.0  # the scenario's: nothing lifts a collapsed variance
    ids, obs, state = borderline_handoff()
    for _ in range(3):
        new, _ = step_node(0, ids, obs, state, params)
        assert new.has_estimate[0]
        assert valid_estimates(new.mean, new.cov)[0]
        assert np.linalg.eigvalsh(new.cov[0])[0] >= 1e3 * MIN_COV_EIGENVALUE
        report = compose_reports(ids[:1], obs[:1], new)
        kept, dropped = validate_reports(report, 10)
        assert dropped == 0 and kept.shape[0] == 1
        state = states(
            [True, True], [new.mean[0], state.mean[1]], [new.cov[0], state.cov[1]], [[], []]
        )


def test_a_track_that_is_not_finite_is_dropped():
    """A held track whose mean has become NaN is dropped, not reported (a neighbour would
    refuse it) nor carried along."""
    ids = np.array([0.0, 1.0])
    obs = np.stack([observation(40.0, 60.0), observation(60.0, 60.0)])
    state = states(
        [True, False], [[np.nan, 60.0, 0.0, 0.0], np.zeros(4)], [np.eye(4)] * 2, [[], []]
    )
    new, u = step_node(0, ids, obs, state)
    assert not new.has_estimate[0]
    assert np.isfinite(new.mean).all() and np.isfinite(new.cov).all()
    assert np.isfinite(u).all()


def test_the_cheap_screen_never_passes_an_estimate_a_neighbour_refuses():
    """`_may_be_refused` only skips the eigenvalues where its bound proves them inside the
    band: brute force over covariances from far inside to beyond each edge."""
    from mstrack_node.core.tracker import _may_be_refused

    rng = np.random.default_rng(11)
    count = 4000
    q, _ = np.linalg.qr(rng.normal(size=(count, 4, 4)))
    w = 10.0 ** (rng.uniform(-14, 14, size=(count, 1)) + rng.uniform(-3, 3, size=(count, 4)))
    cov = np.einsum("bij,bj,bkj->bik", q, w, q)
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    mean = rng.normal(size=(count, 4)) * 10.0 ** rng.uniform(0, 7, size=(count, 1))
    skipped = ~_may_be_refused(mean, cov)
    assert skipped.sum() > 100 and (~skipped).sum() > 100
    assert valid_estimates(mean[skipped], cov[skipped]).all()


def _standing_source_starts(source: tuple[float, float], steps: int) -> list[int]:
    """Four static nodes (config/source_obstacles.yaml's west end) read the world's plume of
    a source that stands at `source` and their own noise; the steps at which a node holds
    a source track."""
    from mstrack_world.core.plume import Plume, PlumeParams

    field = (0.0, 0.0, 200.0, 100.0)
    params = TrackerParams(
        target_kind="source", field=field, dt=1.0, sensing_radius=10.0, source_particles=300,
        model_puffs=60, model_rel_error=0.3, gas_threshold=0.5, accel_psd=0.1,
        speed_prior_sd=2.0, wake_radius=15.0, release_radius=25.0, min_detections=1,
        mobile=False,
    )  # fmt: skip
    plume = Plume(PlumeParams(field, 2.0, 1.0, 100.0), 1.0)
    plume.emit(np.array(source))
    ids = np.arange(4.0)
    pos = np.array([[46.0, 50.0], [58.0, 38.0], [58.0, 62.0], [70.0, 50.0]])
    rng = np.random.default_rng(5)
    state, held = NodeState.initial(4), []
    for k in range(steps):
        obs = np.zeros((4, OBS.WIDTH))
        obs[:, OBS.STEP], obs[:, POS], obs[:, OBS.NOISE_VAR] = k, pos, 0.05
        obs[:, OBS.Z] = plume.sample(pos) + np.sqrt(0.05) * rng.normal(size=4)
        obs[:, OBS.DETECTED] = obs[:, OBS.Z] >= 0.5
        nbrs = neighbours_from_reports(ids, pos, compose_reports(ids, obs, state), 30.0)
        state, _ = node_step(params, ids, obs, state, nbrs)
        if state.has_estimate.any():
            held.append(k)
        plume.diffuse()
        plume.emit(np.array(source))
    return held


def test_a_standing_source_starts_a_track_once_its_plume_has_risen_for_two_windows():
    """A source standing 8 m from node 0: its plume at the node rises by at most 0.18 a
    step, below the one-step test's 3 sd (0.95), so the old rule never started a track (not
    in 60 steps here). The slow-rise test compares two RISE_WINDOW means and starts one at
    the first step that has them both, step 2 RISE_WINDOW - 1."""
    from mstrack_node.core.tracker import RISE_WINDOW

    held = _standing_source_starts((38.0, 50.0), 60)
    assert held and held[0] == 2 * RISE_WINDOW - 1, held


def test_a_field_without_gas_in_reach_starts_no_source_track():
    """The source 110 m away (no gas reaches the nodes in 200 steps): noise alone passes
    neither rise test together with the detection and no-gas tests."""
    assert _standing_source_starts((180.0, 50.0), 200) == []


@pytest.mark.parametrize("neighbour_tracks", [False, True])
def test_a_slow_rise_starts_a_source_track_only_where_no_neighbour_holds_one(neighbour_tracks):
    """Node 0's reading rose by 0.1 a step for 20 steps (the one-step test needs 0.95):
    it starts a track; beside the trail of a car that neighbour 1 tracks far off, the gas
    spreads in as slowly, and the slow rise starts none (the sudden rise still would)."""
    params = TrackerParams(
        target_kind="source", field=(0.0, 0.0, 200.0, 100.0), sensing_radius=10.0,
        source_particles=300, gas_threshold=0.5, min_detections=1, mobile=False,
    )  # fmt: skip
    ids = np.arange(3.0)
    pos = np.array([[100.0, 50.0], [112.0, 50.0], [88.0, 50.0]])
    obs = np.zeros((3, OBS.WIDTH))
    obs[:, OBS.STEP], obs[:, POS], obs[:, OBS.NOISE_VAR] = 40, pos, 0.05
    obs[:, OBS.Z] = [3.0, 0.1, -0.1]
    obs[:, OBS.DETECTED] = obs[:, OBS.Z] >= 0.5
    history = np.zeros((3, 19))
    history[0] = 3.0 - 0.1 * np.arange(19, 0, -1)
    far = [160.0, 50.0, 0.0, 0.0]  # beyond wake_radius of node 0
    state = replace(
        states([False, neighbour_tracks, False], [[0.0] * 4, far, [0.0] * 4],
               [np.eye(4)] * 3, [[], [], []]),
        recent_z=history,
    )  # fmt: skip
    nbrs = neighbours_from_reports(ids, pos, compose_reports(ids, obs, state), 30.0)
    new, _ = node_step(params, ids, obs, state, nbrs)
    assert new.has_estimate[0] == (not neighbour_tracks)
