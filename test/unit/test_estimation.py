"""Constant-velocity prediction (eq. 11) and the iterated extended information filter (eq. 12)."""

import numpy as np
import pytest

from mstrack_node.core import estimation
from mstrack_node.core.estimation import (
    Readings,
    grid_initial_estimate,
    grid_loglik,
    grid_update,
    information_update,
    loglik_sensors,
    mixture_moments,
    predict,
    process_noise,
    reflect_at_field,
    transition_matrix,
    turn_noise,
    turn_prediction,
)
from mstrack_node.core.sensing import amplitude, amplitude_jacobian, linearization_variance

A = 100.0


def random_spd(rng, count, dim, low, high):
    """Random symmetric positive definite matrices (count, dim, dim), eigenvalues in [low, high]."""
    q, _ = np.linalg.qr(rng.normal(size=(count, dim, dim)))
    ev = np.exp(rng.uniform(np.log(low), np.log(high), (count, dim)))
    return np.einsum("bij,bj,bkj->bik", q, ev, q)


def ring(centre, count, radius, phase=0.0):
    """`count` points evenly on a circle around centre (2,)."""
    ang = phase + 2 * np.pi * np.arange(count) / count
    return centre + radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def test_predict_matches_plain_numpy():
    """Eq. (11) with velocity: mu- = F mu, P- = F P F^T + W."""
    rng = np.random.default_rng(21)
    mean = rng.normal(size=(20, 4)) * 10
    cov = random_spd(rng, 20, 4, 0.1, 10.0)
    for dt, psd in ((1.0, 1.0), (0.3, 2.5), (5.0, 0.01)):
        f = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], float)
        np.testing.assert_array_equal(transition_matrix(dt), f)
        m, c = predict(mean, cov, dt, psd)
        np.testing.assert_allclose(m, mean @ f.T, rtol=1e-14, atol=1e-12)
        expected = f @ cov @ f.T + process_noise(dt, psd)
        np.testing.assert_allclose(c, expected, rtol=1e-13, atol=1e-12)


def test_process_noise_is_symmetric_psd_and_integrates_white_acceleration():
    """W = int_0^dt F(s) G q G^T F(s)^T ds of the white-noise-acceleration model."""
    for dt, psd in ((1.0, 1.0), (0.1, 3.0), (7.0, 0.2)):
        w = process_noise(dt, psd)
        np.testing.assert_array_equal(w, w.T)
        assert np.linalg.eigvalsh(w).min() > -1e-12 * np.abs(w).max()
        s = (np.arange(2000) + 0.5) * dt / 2000  # midpoint rule
        col = np.zeros((s.size, 4, 2))
        col[:, 0, 0] = col[:, 1, 1] = s  # F(s) G with G = [0; I]
        col[:, 2, 0] = col[:, 3, 1] = 1.0
        integral = psd * np.einsum("sik,sjk->ij", col, col) * dt / s.size
        np.testing.assert_allclose(w, integral, rtol=1e-6, atol=1e-12)


def kalman_update(mean, cov, sensors, z, r):
    """Standard one-shot EKF update in Kalman-gain form (eq. 12), plain numpy."""
    h = np.zeros((len(sensors), 4))
    h[:, :2] = amplitude_jacobian(mean[:2], sensors, A)
    pred = amplitude(mean[:2], sensors, A)
    gain = cov @ h.T @ np.linalg.inv(h @ cov @ h.T + np.diag(r))
    return mean + gain @ (z - pred), (np.eye(4) - gain @ h) @ cov


def test_single_iteration_equals_kalman_gain_ekf_update():
    """iterations=1 is one EKF step of eq. (12) with r_eff = r + linearization_variance."""
    rng = np.random.default_rng(22)
    for _ in range(40):
        cov = random_spd(rng, 1, 4, 0.5, 20.0)[0]
        mean = np.concatenate([rng.uniform(30, 70, 2), rng.normal(size=2)])
        sensors = mean[:2] + rng.uniform(-20, 20, (5, 2))
        truth = mean[:2] + rng.normal(size=2)
        r = rng.uniform(0.05, 0.5, 5)
        z = amplitude(truth, sensors, A) + rng.normal(size=5) * np.sqrt(r)
        use = rng.random(5) < 0.8
        use[0] = True
        got_m, got_c = information_update(
            mean[None], cov[None], sensors[None], z[None], r[None], use[None], A, iterations=1
        )
        r_eff = r + linearization_variance(mean[:2], sensors, cov[:2, :2], A)
        exp_m, exp_c = kalman_update(mean, cov, sensors[use], z[use], r_eff[use])
        np.testing.assert_allclose(got_m[0], exp_m, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got_c[0], exp_c, rtol=1e-8, atol=1e-10)


def test_tiny_prior_spread_makes_linearization_term_negligible():
    """With a tight prior the update is the textbook EKF with the plain noise variance r."""
    rng = np.random.default_rng(23)
    cov = np.diag([1e-4, 1e-4, 1.0, 1.0])
    mean = np.array([50.0, 50.0, 1.0, -1.0])
    sensors = ring(mean[:2], 4, 15.0, 0.3)
    r = np.full(4, 0.1)
    z = amplitude(mean[:2] + 0.01, sensors, A) + rng.normal(size=4) * 0.3
    got_m, got_c = information_update(
        mean[None], cov[None], sensors[None], z[None], r[None], np.ones((1, 4), bool), A, 1
    )
    exp_m, exp_c = kalman_update(mean, cov, sensors, z, r)
    np.testing.assert_allclose(got_m[0], exp_m, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got_c[0], exp_c, rtol=1e-6, atol=1e-12)


def test_no_measurement_keeps_the_prior():
    """A node whose `use` row is all False leaves the update with its prior unchanged."""
    rng = np.random.default_rng(24)
    cov = random_spd(rng, 2, 4, 0.5, 5.0)
    mean = rng.uniform(0, 50, (2, 4))
    sensors = rng.uniform(0, 50, (2, 3, 2))
    z = rng.uniform(1, 10, (2, 3))
    use = np.array([[False] * 3, [True, False, True]])
    m, c = information_update(mean, cov, sensors, z, np.full((2, 3), 0.1), use, A)
    np.testing.assert_allclose(m[0], mean[0], atol=1e-12)
    np.testing.assert_allclose(c[0], cov[0], rtol=1e-10, atol=1e-12)
    assert not np.allclose(m[1], mean[1])


def test_posterior_is_consistent_with_its_covariance():
    """Mean NEES of the position over many noisy draws lies in a loose chi-square(2) band."""
    rng = np.random.default_rng(25)
    draws = 600
    truth = np.array([60.0, 60.0])
    sensors = np.broadcast_to(ring(truth, 5, 12.0, 0.2), (draws, 5, 2))
    prior_cov = np.tile(np.diag([9.0, 9.0, 4.0, 4.0]), (draws, 1, 1))
    prior_mean = np.zeros((draws, 4))
    prior_mean[:, :2] = truth + rng.normal(size=(draws, 2)) * 3.0
    prior_mean[:, 2:] = rng.normal(size=(draws, 2)) * 2.0
    r = np.full((draws, 5), 0.1)
    z = amplitude(truth, sensors, A) + rng.normal(size=(draws, 5)) * np.sqrt(0.1)
    mean, cov = information_update(
        prior_mean, prior_cov, sensors, z, r, np.ones((draws, 5), bool), A
    )
    err = mean[:, :2] - truth
    nees = np.einsum("bi,bij,bj->b", err, np.linalg.inv(cov[:, :2, :2]), err)
    # E[chi2_2] = 2, sd of the mean of 600 draws is 2/sqrt(600) = 0.08
    assert 1.5 < nees.mean() < 2.5
    full_err = mean - np.concatenate([truth, [0.0, 0.0]])
    nees4 = np.einsum("bi,bij,bj->b", full_err, np.linalg.inv(cov), full_err)
    assert 3.2 < nees4.mean() < 4.8  # chi-square(4): the velocity keeps its prior spread
    assert np.sqrt((err**2).sum(axis=1).mean()) < 0.5 * 3.0 * np.sqrt(2)  # it learned something


def test_iterations_refine_a_poor_linearization_point():
    """Three relinearisations end closer to the truth than one when the prior is off."""
    rng = np.random.default_rng(26)
    draws = 200
    truth = np.array([50.0, 50.0])
    sensors = np.broadcast_to(ring(truth, 4, 8.0), (draws, 4, 2))
    prior_cov = np.tile(np.diag([16.0, 16.0, 4.0, 4.0]), (draws, 1, 1))
    prior_mean = np.zeros((draws, 4))
    prior_mean[:, :2] = truth + rng.normal(size=(draws, 2)) * 4.0
    z = amplitude(truth, sensors, A) + rng.normal(size=(draws, 4)) * 0.1
    args = (sensors, z, np.full((draws, 4), 0.01), np.ones((draws, 4), bool), A)
    one, _ = information_update(prior_mean, prior_cov, *args, iterations=1)
    three, _ = information_update(prior_mean, prior_cov, *args, iterations=3)
    err1 = np.linalg.norm(one[:, :2] - truth, axis=1).mean()
    err3 = np.linalg.norm(three[:, :2] - truth, axis=1).mean()
    assert err3 < err1


def test_converged_iterations_reach_the_map_stationary_point():
    """The iterated update is Gauss-Newton on the MAP problem: at convergence
    H^T R_eff^-1 (z - h(x)) = P-^-1 (x - mu-), with a prior as strong as the measurements."""
    rng = np.random.default_rng(28)
    b = 50
    truth = rng.uniform(40, 80, (b, 2))
    sensors = truth[:, None] + rng.uniform(-25, 25, (b, 3, 2))
    prior_cov = random_spd(rng, b, 4, 0.5, 4.0)
    prior_mean = np.concatenate([truth, np.zeros((b, 2))], axis=1) + rng.normal(size=(b, 4))
    r = np.full((b, 3), 0.1)
    z = amplitude(truth[:, None], sensors, A) + rng.normal(size=(b, 3)) * np.sqrt(0.1)
    use = np.ones((b, 3), bool)
    x, cov = information_update(prior_mean, prior_cov, sensors, z, r, use, A, iterations=40)
    pos = x[:, None, :2]
    h = amplitude_jacobian(pos, sensors, A)
    r_eff = r + linearization_variance(pos, sensors, cov[:, None, :2, :2], A)
    meas = np.zeros((b, 4))
    meas[:, :2] = np.einsum("bm,bmi->bi", (z - amplitude(pos, sensors, A)) / r_eff, h)
    prior = np.einsum("bij,bj->bi", np.linalg.inv(prior_cov), x - prior_mean)
    np.testing.assert_allclose(meas, prior, atol=1e-8 * np.abs(prior).max())
    assert np.abs(prior).max() > 0.1  # the prior term is not negligible


def test_grid_initial_estimate_finds_the_target_from_three_sensors():
    """The track-start grid posterior is centred near the truth with little noise."""
    rng = np.random.default_rng(27)
    for _ in range(10):
        truth = rng.uniform(40, 80, 2)
        sensors = ring(truth, 3, rng.uniform(6, 14), rng.uniform(0, 2 * np.pi))
        var = np.full(3, 1e-4)
        z = amplitude(truth, sensors, A) + rng.normal(size=3) * 1e-2
        centre = sensors[0]
        ones = np.ones((1, 3), bool)
        readings = Readings(sensors[None], z[None], var[None], ones, ones)
        mean, cov = grid_initial_estimate(centre[None], readings, A, 20.0, 5.0)
        assert np.linalg.norm(mean[0, :2] - truth) < 1.0
        np.testing.assert_array_equal(mean[0, 2:], 0.0)
        np.testing.assert_allclose(np.diag(cov[0])[2:], 25.0)
        assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


def test_a_wide_sensing_range_zooms_the_start_grid_to_the_brute_force_posterior():
    """At r_s = 1000 m the first grid is spaced 62.5 m, far wider than the posterior (its
    spacing^2 / 12 alone was 325 m^2 a axis, over lost_variance: every track released at
    once); zoomed, the moments match a 0.05 m brute-force grid around the truth (the
    likelihood is nil beyond it), and at r_s = 25 m nothing changes (no zoom)."""
    rng = np.random.default_rng(31)
    for _ in range(5):
        truth = rng.uniform(40, 80, 2)
        sensors = ring(truth, 3, rng.uniform(6, 14), rng.uniform(0, 2 * np.pi))
        var = np.full(3, 0.1)
        z = amplitude(truth, sensors, A) + rng.normal(size=3) * np.sqrt(0.1)
        ones = np.ones((1, 3), bool)
        readings = Readings(sensors[None], z[None], var[None], ones, ones)
        mean, cov = grid_initial_estimate(sensors[:1], readings, A, 1000.0, 5.0)
        offsets = np.arange(-6.0, 6.0 + 1e-9, 0.05)
        gx, gy = np.meshgrid(offsets, offsets, indexing="ij")
        px, py = truth[0] + gx.ravel()[None], truth[1] + gy.ravel()[None]
        loglik = estimation.grid_loglik(px, py, readings, A, 1000.0)[0]
        w = np.exp(loglik - loglik.max())
        w /= w.sum()
        ref = np.array([(w * px[0]).sum(), (w * py[0]).sum()])
        dev = np.stack([px[0], py[0]], axis=-1) - ref
        ref_cov = (w[:, None, None] * dev[:, :, None] * dev[:, None, :]).sum(axis=0)
        assert w[np.abs(dev).max(axis=1) > 5.0].sum() < 1e-6  # the window holds it all
        # the last grid's spacing is at most the paper-range grid's (START_SPACING_M), whose
        # own resolution (spacing^2 / 12 a axis) the covariance carries, as the r_s = 25 m
        # start does: the grid's mean is off the exact one by less than its claimed sd
        off = mean[0, :2] - ref
        assert off @ np.linalg.solve(cov[0, :2, :2], off) < 1.0
        extra = np.linalg.eigvalsh(cov[0, :2, :2] - ref_cov)
        assert np.all(extra > -0.1 * np.abs(ref_cov).max())
        assert np.all(extra < estimation.START_SPACING_M**2 / 12.0)
        assert cov[0, 0, 0] + cov[0, 1, 1] < 100.0  # lost_variance of the configs


def test_a_start_grid_as_fine_as_the_papers_is_not_zoomed(monkeypatch):
    """r_s = 25 m (spacing START_SPACING_M): one grid, as before the zoom existed."""
    calls = []
    real = estimation.grid_loglik
    monkeypatch.setattr(estimation, "grid_loglik", lambda *a, **k: calls.append(1) or real(*a, **k))
    sensors = ring(np.array([60.0, 60.0]), 3, 8.0)
    z = amplitude(np.array([60.0, 60.0]), sensors, A)
    ones = np.ones((1, 3), bool)
    readings = Readings(sensors[None], z[None], np.full((1, 3), 0.1), ones, ones)
    grid_initial_estimate(sensors[:1], readings, A, 25.0, 5.0)
    assert len(calls) == 1
    grid_initial_estimate(sensors[:1], readings, A, 100.0, 5.0)
    assert len(calls) > 2


def test_grid_initial_estimate_excludes_silent_sensor_discs():
    """A present but silent sensor rules out its sensing disc: one detector plus a silent
    neighbour put the mass on the side away from the silent one."""
    sensors = np.array([[[50.0, 50.0], [35.0, 50.0]]])
    truth = np.array([62.0, 50.0])
    z = amplitude(truth, sensors[0, :1], A)
    zz = np.array([[z[0], 0.0]])
    readings = Readings(
        sensors, zz, np.full((1, 2), 0.01), np.array([[True, False]]), np.array([[True, True]])
    )
    mean, _ = grid_initial_estimate(sensors[:, 0], readings, A, 20.0, 5.0)
    assert mean[0, 0] > 55.0 - 1e-9
    assert np.linalg.norm(mean[0, :2] - sensors[0, 1]) > 20.0


# own detects, a neighbour 2.4 m away is silent, a third node detects: the target lies in a
# crescent about 0.1 m wide, thinner than a grid cell (1.25 m), that no grid point hits
SLIVER_SENSORS = np.array([[50.0, 50.0], [52.4, 50.0], [61.5, 46.6]])
SLIVER_TRUTH = np.array([50.4, 30.05])


def test_grid_initial_estimate_handles_a_sliver_thinner_than_a_cell():
    """No grid cell meets every range limit: the estimate must stay consistent with the
    truth (Mahalanobis distance within the 99.9 % chi-square(2) bound), not collapse to the
    world origin with a cell-sized covariance."""
    d = np.linalg.norm(SLIVER_SENSORS - SLIVER_TRUTH, axis=1)
    det = d <= 20.0
    np.testing.assert_array_equal(det, [True, False, True])
    z = np.where(det, amplitude(SLIVER_TRUTH, SLIVER_SENSORS, A), 0.0)
    readings = Readings(
        SLIVER_SENSORS[None], z[None], np.full((1, 3), 0.1), det[None], np.ones((1, 3), bool)
    )
    mean, cov = grid_initial_estimate(SLIVER_SENSORS[:1], readings, A, 20.0, 5.0)
    assert np.all(np.abs(mean[0, :2] - SLIVER_SENSORS[0]) <= 20.0)
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)
    err = mean[0, :2] - SLIVER_TRUTH
    assert err @ np.linalg.solve(cov[0, :2, :2], err) < 13.8


def test_grid_initial_estimate_stays_in_its_grid_square():
    """Random track starts as the tracker makes them (own detects, >= 2 detections,
    neighbours within r_c = 30 m, some close together): the mean always lies in the grid
    square around the centre and is never farther than the square's diagonal from truth."""
    rng = np.random.default_rng(29)
    b, m, rs = 3000, 5, 20.0
    own = rng.uniform(40, 80, (b, 2))
    ang = rng.uniform(0, 2 * np.pi, (b, m))
    nbr = own[:, None] + rng.uniform(1.0, 30.0, (b, m))[..., None] * np.stack(
        [np.cos(ang), np.sin(ang)], axis=-1
    )
    t_ang = rng.uniform(0, 2 * np.pi, b)
    truth = own + rs * np.sqrt(rng.uniform(0, 1, (b, 1))) * np.stack(
        [np.cos(t_ang), np.sin(t_ang)], axis=-1
    )
    sensors = np.concatenate([own[:, None], nbr], axis=1)
    det = np.linalg.norm(sensors - truth[:, None], axis=-1) <= rs
    noise = rng.normal(size=det.shape) * np.sqrt(0.1)
    z = np.where(det, amplitude(truth[:, None], sensors, A) + noise, 0.0)
    readings = Readings(sensors, z, np.full(det.shape, 0.1), det, np.ones(det.shape, bool))
    mean, cov = grid_initial_estimate(own, readings, A, rs, 5.0)
    starts = det.sum(axis=1) >= 2
    assert np.all(np.abs(mean[starts, :2] - own[starts]) <= rs + 1e-9)
    assert np.all(np.linalg.norm(mean[starts, :2] - truth[starts], axis=1) <= 2 * np.sqrt(2) * rs)
    assert np.all(np.linalg.eigvalsh(cov[starts]) > 0)


def test_grid_initial_estimate_with_contradicting_ranges_is_uniform():
    """Two detections 60 m apart cannot both hold with r_s = 20 m: the posterior is the
    uniform prior over the grid square (centred, wide), not a tight point at the origin."""
    sensors = np.array([[[50.0, 50.0], [110.0, 50.0]]])
    z = np.array([[5.0, 5.0]])
    both = np.ones((1, 2), bool)
    readings = Readings(sensors, z, np.full((1, 2), 0.1), both, both)
    mean, cov = grid_initial_estimate(sensors[:, 0], readings, A, 20.0, 5.0)
    np.testing.assert_allclose(mean[0, :2], [50.0, 50.0], atol=1e-9)
    assert np.all(np.diag(cov[0])[:2] > 0.9 * 40.0**2 / 12)


def _reflect_samples(x: np.ndarray, field: tuple[float, float, float, float]) -> np.ndarray:
    """The world's wall map applied to state samples (N,4): mirror, reverse normal velocity."""
    x = x.copy()
    for axis in range(2):
        for bound, upper in ((field[axis], False), (field[axis + 2], True)):
            beyond = x[:, axis] > bound if upper else x[:, axis] < bound
            x[beyond, axis] = 2 * bound - x[beyond, axis]
            x[beyond, axis + 2] = -x[beyond, axis + 2]
    return x


@pytest.mark.parametrize(
    "mean",
    [[99.0, 50.0, 4.0, 1.0], [101.0, 50.0, 4.0, 1.0], [1.5, 40.0, -3.0, 2.0], [104.0, 50, 5, 0]],
)
def test_reflection_moments_match_monte_carlo(mean):
    """The moment-matched reflection of a Gaussian straddling (or beyond) one wall equals the
    sample moments of the exact wall map applied to 400,000 draws."""
    field = (0.0, 0.0, 100.0, 100.0)
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 4))
    cov = a @ a.T * 0.5 + np.diag([1.5, 1.0, 0.5, 0.5])
    x = rng.multivariate_normal(mean, cov, size=400_000)
    y = _reflect_samples(x, field)
    m, c = reflect_at_field(np.array([mean]), cov[None], field)
    scale = np.sqrt(np.diag(np.cov(y.T)))
    np.testing.assert_allclose(m[0], y.mean(axis=0), atol=0.01 * scale.max())
    np.testing.assert_allclose(c[0], np.cov(y.T), atol=0.03 * scale.max() ** 2)


def test_predict_reflects_at_the_field_and_leaves_the_inside_alone():
    """Far beyond a border the prediction is the mirror image (normal velocity reversed,
    covariance through the same sign map); deep inside, predict is unchanged."""
    field = (0.0, 0.0, 100.0, 100.0)
    mean = np.array([[96.0, 50.0, 8.0, 1.0], [50.0, 50.0, 1.0, -2.0]])
    cov = np.tile(np.eye(4) * 0.01, (2, 1, 1))
    m0, c0 = predict(mean, cov, 1.0, 0.01)
    m, c = predict(mean, cov, 1.0, 0.01, field)
    np.testing.assert_allclose(m[0], [96.0, 51.0, -8.0, 1.0], atol=1e-9)
    s = np.array([-1.0, 1.0, -1.0, 1.0])
    np.testing.assert_allclose(c[0], c0[0] * s[:, None] * s[None, :], atol=1e-9)
    np.testing.assert_array_equal(m[1], m0[1])
    np.testing.assert_array_equal(c[1], c0[1])


def _turned(rng, states, turn_sd, dt):
    """The world's motion: the velocity turns by N(0, turn_sd^2), then the position moves
    with the new velocity."""
    delta = rng.normal(0.0, turn_sd, size=states.shape[0])
    cos, sin = np.cos(delta), np.sin(delta)
    vx, vy = states[:, 2], states[:, 3]
    vel = np.stack([cos * vx - sin * vy, sin * vx + cos * vy], axis=1)
    return np.concatenate([states[:, :2] + dt * vel, vel], axis=1)


@pytest.mark.parametrize("turn_sd", [0.1, 0.3])
def test_turn_noise_matches_monte_carlo_turns_of_a_known_velocity(turn_sd):
    """W of `turn_noise` (the PCRLB's) against the sample covariance of the state increment
    of a known velocity turned by N(0, turn_sd^2) at constant speed."""
    rng = np.random.default_rng(2)
    state = np.tile([10.0, 20.0, 4.0, -3.0], (400_000, 1))
    dt = 1.0
    sample = np.cov(_turned(rng, state, turn_sd, dt).T)
    w = turn_noise(state[:1, 2:], dt, turn_sd)[0]
    np.testing.assert_allclose(w, sample, atol=0.01 * np.abs(sample).max())


@pytest.mark.parametrize("turn_sd", [0.1, 0.3, 0.6])
def test_turn_prediction_matches_monte_carlo_of_the_worlds_motion(turn_sd):
    """Mean and covariance of `turn_prediction` against states drawn from N(mean, P) and
    moved as the world moves its target; the velocity's own uncertainty turns with it, so
    the increment is not independent of the state (P + cov(increment) would be wrong)."""
    rng = np.random.default_rng(3)
    mean = np.array([10.0, 20.0, 4.0, -3.0])
    cov = np.array(
        [[2.0, 0.3, 0.8, 0.1], [0.3, 1.5, 0.2, 0.6], [0.8, 0.2, 1.2, 0.3], [0.1, 0.6, 0.3, 0.9]]
    )
    dt = 1.5
    draws = _turned(rng, rng.multivariate_normal(mean, cov, size=1_000_000), turn_sd, dt)
    m, c = turn_prediction(mean[None], cov[None], dt, turn_sd)
    sample_m, sample_c = draws.mean(axis=0), np.cov(draws.T)
    tol = 0.005 * np.abs(sample_c).max()
    np.testing.assert_allclose(m[0], sample_m, atol=0.01)
    np.testing.assert_allclose(c[0], sample_c, atol=tol)
    if turn_sd >= 0.3:  # the independent-increment form misses by far more than that
        f = transition_matrix(dt)
        naive = f @ cov @ f.T + turn_noise(mean[None, 2:], dt, turn_sd)[0]
        assert np.abs(naive - sample_c).max() > 3 * tol


def test_turn_prediction_without_turns_is_the_constant_velocity_model():
    """At turn_sd = 0 the moments are F mu and F P F^T (eq. 11 without W)."""
    rng = np.random.default_rng(4)
    mean = rng.normal(size=(5, 4)) * 10
    cov = random_spd(rng, 5, 4, 0.1, 10.0)
    f = transition_matrix(2.0)
    m, c = turn_prediction(mean, cov, 2.0, 0.0)
    np.testing.assert_allclose(m, mean @ f.T, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(c, f @ cov @ f.T, rtol=1e-13, atol=1e-12)


def _brute_force_posterior(mean, cov, sensors, z, var, det, present, radius, half_width, n):
    """Posterior moments of the position on a fine n x n grid of +-half_width around the prior
    mean, exact likelihood (no cell averaging), the velocity by the Gaussian conditional."""
    axis = np.linspace(-half_width, half_width, n)
    gx, gy = np.meshgrid(axis, axis, indexing="ij")
    pts = mean[:2] + np.stack([gx.ravel(), gy.ravel()], axis=-1)
    dev = pts - mean[:2]
    logw = -0.5 * np.einsum("gi,ij,gj->g", dev, np.linalg.inv(cov[:2, :2]), dev)
    for m in range(sensors.shape[0]):
        d = np.linalg.norm(pts - sensors[m], axis=1)
        if det[m]:
            logw += np.where(
                d <= radius, -0.5 * (z[m] - A / np.maximum(d, 0.5)) ** 2 / var[m], -np.inf
            )
        elif present[m]:
            logw += np.where(d <= radius, -np.inf, 0.0)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    pos = w @ pts
    pos_cov = np.einsum("g,gi,gj->ij", w, pts - pos, pts - pos)
    return pos, pos_cov


GRID_CASES = {
    # three sensors at 6-15 m around a prior 2 m off the truth
    "three sensors": (
        [52.0, 48.5],
        np.diag([4.0, 4.0]),
        [[44.0, 50.0], [57.0, 61.0], [60.0, 42.0]],
        [True, True, True],
    ),
    # a sensor 2.2 m from the target: its range ring is 1.5 cm wide, far thinner than a cell
    "thin ring": (
        [104.1, 85.6],
        np.array([[0.62, 0.1], [0.1, 1.93]]),
        [[106.8, 85.9], [95.9, 69.6], [101.7, 90.3]],
        [True, True, True],
    ),
    # two sensors: their rings cross twice; a silent sensor rules one crossing out
    "two solutions and a silent sensor": (
        [50.0, 50.0],
        np.diag([16.0, 16.0]),
        [[44.0, 50.0], [56.0, 50.0], [50.0, 70.0]],
        [True, True, False],
    ),
}


@pytest.mark.parametrize("case", sorted(GRID_CASES))
def test_grid_update_matches_a_brute_force_posterior(case):
    """`grid_update`'s position moments against a 1201 x 1201 grid with the exact
    likelihood, and its velocity against the Gaussian conditional E[v|p]."""
    rng = np.random.default_rng(5)
    prior_pos, prior_pp, sensors, det = GRID_CASES[case]
    sensors, det = np.array(sensors), np.array(det)
    truth = np.array(prior_pos) + np.array([1.5, -1.0])
    cov = np.zeros((4, 4))
    cov[:2, :2] = prior_pp
    cov[2:, 2:] = np.diag([1.0, 1.5])
    cov[0, 2] = cov[2, 0] = 0.5 * np.sqrt(prior_pp[0, 0])
    cov[1, 3] = cov[3, 1] = -0.4 * np.sqrt(prior_pp[1, 1])
    mean = np.array([*prior_pos, 4.0, 2.0])
    var = np.full(3, 0.1)
    z = np.where(det, amplitude(truth, sensors, A) + rng.normal(0, 0.3, 3), 0.0)
    present = np.ones(3, bool)
    readings = Readings(sensors[None], z[None], var[None], det[None], present[None])
    got_m, got_c = grid_update(mean[None], cov[None], readings, A, 25.0)
    half = 6.0 * np.sqrt(np.linalg.eigvalsh(prior_pp).max())
    pos, pos_cov = _brute_force_posterior(
        mean, cov, sensors, z, var, det, present, 25.0, half, 1201
    )
    sd = np.sqrt(np.diag(pos_cov))
    np.testing.assert_allclose(got_m[0, :2], pos, atol=0.1 * sd.min() + 1e-3)
    np.testing.assert_allclose(np.sqrt(np.diag(got_c[0, :2, :2])), sd, rtol=0.15, atol=2e-3)
    gain = cov[2:, :2] @ np.linalg.inv(cov[:2, :2])
    np.testing.assert_allclose(got_m[0, 2:], mean[2:] + gain @ (got_m[0, :2] - mean[:2]), atol=1e-9)
    v_cov = cov[2:, 2:] - gain @ cov[:2, 2:] + gain @ got_c[0, :2, :2] @ gain.T
    np.testing.assert_allclose(got_c[0, 2:, 2:], v_cov, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(got_c[0]) > 0)


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_joint_cell_average_keeps_both_crossings_of_sensors_at_one_place(seed):
    """`cell_average` joint: four sensors at one place 0.6 m from the target (as `greedy`
    gathers them) and one more 1.6 m away; their rings cross twice, about 1.2 m apart, and
    the prior cannot tell the crossings apart. The posterior's moments span both, as a
    2401 x 2401 brute-force grid shows. Averaging each sensor over the cell on its own
    (per_sensor, the default) weighs one crossing by the grid's alignment: on seeds 1, 3
    and 4 its sd along x comes out 45, 28 and 98 % too small, on seed 2 its mean 0.37 m
    off along x."""
    rng = np.random.default_rng(seed)
    truth = np.array([60.0, 60.0])
    place = truth + 0.6 * np.array([np.cos(2.6), np.sin(2.6)])
    others = truth + np.array([[-1.14, -1.06], [-11.4, 12.0], [7.8, 12.2]])
    sensors = np.concatenate([[place] * 4, others])
    det, present, var = np.ones(7, bool), np.ones(7, bool), np.full(7, 1.0)
    z = amplitude(truth, sensors, A) + rng.normal(0.0, 1.0, 7)
    cov = np.zeros((4, 4))
    cov[:2, :2] = [[0.0816, -0.0338], [-0.0338, 0.0209]]
    cov[2:, 2:] = np.eye(2)
    mean = np.array([*place, 0.9, 0.0])
    readings = Readings(sensors[None], z[None], var[None], det[None], present[None])
    got_m, got_c = grid_update(
        mean[None], cov[None], readings, A, 25.0, ranges=False, cell_average="joint"
    )
    half = 6.0 * np.sqrt(np.linalg.eigvalsh(cov[:2, :2]).max())
    pos, pos_cov = _brute_force_posterior(mean, cov, sensors, z, var, det, present, 1e9, half, 2401)
    got_sd, want_sd = np.sqrt(np.diag(got_c[0, :2, :2])), np.sqrt(np.diag(pos_cov))
    np.testing.assert_allclose(got_sd, want_sd, rtol=0.25)
    off = got_m[0, :2] - pos
    assert off @ np.linalg.solve(pos_cov, off) <= 1.0


def test_grid_update_velocity_matches_importance_sampling_of_the_full_state():
    """The velocity's posterior moments against importance sampling of the 4-d prior (no
    conditional-Gaussian shortcut): draws from N(mean, P) weighted by the likelihood."""
    rng = np.random.default_rng(6)
    mean = np.array([50.0, 50.0, 4.0, -2.0])
    cov = np.array(
        [[3.0, 0.5, 1.2, 0.2], [0.5, 2.0, 0.1, 0.8], [1.2, 0.1, 1.5, 0.2], [0.2, 0.8, 0.2, 1.0]]
    )
    sensors = np.array([[40.0, 52.0], [58.0, 62.0], [61.0, 41.0]])
    truth = np.array([51.0, 49.0])
    z = amplitude(truth, sensors, A) + rng.normal(0, 0.3, 3)
    var = np.full(3, 0.1)
    draws = rng.multivariate_normal(mean, cov, size=2_000_000)
    d = np.linalg.norm(draws[:, None, :2] - sensors[None], axis=-1)
    logw = np.where(d <= 25.0, -0.5 * (z - A / d) ** 2 / var, -np.inf).sum(axis=1)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    ref_m = w @ draws
    ref_c = np.einsum("g,gi,gj->ij", w, draws - ref_m, draws - ref_m)
    ones = np.ones((1, 3), bool)
    m, c = grid_update(
        mean[None], cov[None], Readings(sensors[None], z[None], var[None], ones, ones), A, 25.0
    )
    sd = np.sqrt(np.diag(ref_c))
    np.testing.assert_allclose(m[0], ref_m, atol=0.05 * sd.min())
    np.testing.assert_allclose(np.sqrt(np.diag(c[0])), sd, rtol=0.05)


def test_grid_update_is_consistent_over_targets_drawn_from_the_prior():
    """Targets drawn from the prior, sensors at 3-30 m: the mean NEES of the posterior is
    the state dimension (4), as for an exact Bayesian update. The iterated EKF of eq. (12)
    fails the same draws by far (a mean above 100)."""
    rng = np.random.default_rng(7)
    n, m_count = 3000, 5
    mean = np.zeros((n, 4))
    mean[:, :2], mean[:, 2] = 60.0, 5.0
    sd = rng.uniform(0.5, 3.0, (n, 2))
    cov = np.zeros((n, 4, 4))
    cov[:, 0, 0], cov[:, 1, 1] = sd[:, 0] ** 2, sd[:, 1] ** 2
    cov[:, 2, 2] = cov[:, 3, 3] = 1.0
    cov[:, 0, 2] = cov[:, 2, 0] = 0.5 * sd[:, 0]
    cov[:, 1, 3] = cov[:, 3, 1] = 0.5 * sd[:, 1]
    truth = mean + np.einsum("bij,bj->bi", np.linalg.cholesky(cov), rng.normal(size=(n, 4)))
    ang, rad = rng.uniform(0, 2 * np.pi, (n, m_count)), rng.uniform(3, 30, (n, m_count))
    sensors = mean[:, None, :2] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], -1)
    det = np.linalg.norm(sensors - truth[:, None, :2], axis=-1) <= 25.0
    noise = rng.normal(0, np.sqrt(0.1), (n, m_count))
    z = np.where(det, amplitude(truth[:, None, :2], sensors, A) + noise, 0.0)
    var = np.full((n, m_count), 0.1)
    present = np.ones((n, m_count), bool)
    keep = det.any(axis=1)

    def mean_nees(m, c):
        e = (m - truth)[keep]
        return np.einsum("bi,bij,bj->b", e, np.linalg.inv(c[keep]), e).mean()

    grid = mean_nees(*grid_update(mean, cov, Readings(sensors, z, var, det, present), A, 25.0))
    assert 3.6 <= grid <= 4.2, grid
    iekf = mean_nees(*information_update(mean, cov, sensors, z, var, det, A, 3))
    assert iekf > 20.0, iekf


def test_grid_update_rows_do_not_depend_on_the_batch():
    """Each row alone gives bit for bit what it gives in a batch of many (the rclpy node
    runs batches of one, the reference simulator batches of all)."""
    rng = np.random.default_rng(8)
    b, m_count = 7, 4
    mean = np.concatenate([rng.uniform(40, 60, (b, 2)), rng.normal(size=(b, 2))], axis=1)
    cov = random_spd(rng, b, 4, 0.2, 5.0)
    sensors = mean[:, None, :2] + rng.uniform(-20, 20, (b, m_count, 2))
    truth = mean[:, :2] + rng.normal(size=(b, 2))
    det = rng.uniform(size=(b, m_count)) < 0.7
    present = det | (rng.uniform(size=(b, m_count)) < 0.5)
    z = np.where(det, amplitude(truth[:, None], sensors, A), 0.0)
    var = np.full((b, m_count), 0.1)
    readings = Readings(sensors, z, var, det, present)
    all_m, all_c = grid_update(mean, cov, readings, A, 25.0)
    for i in range(b):
        s = slice(i, i + 1)
        one_m, one_c = grid_update(mean[s], cov[s], readings.take(s), A, 25.0)
        np.testing.assert_array_equal(one_m[0], all_m[i])
        np.testing.assert_array_equal(one_c[0], all_c[i])


def test_grid_update_with_contradicting_ranges_falls_back_to_the_amplitudes():
    """A detection 40 m from a sensor of range 25 m and a silent sensor on top of the other
    detector: no point meets the limits, not even relaxed; the update uses the amplitudes
    alone and stays finite, positive definite and near the amplitudes' solution."""
    sensors = np.array([[[40.0, 50.0], [60.0, 50.0], [60.0, 50.5]]])
    truth = np.array([50.0, 50.0])
    z = np.array([[10.0, 10.0, 0.0]])
    det = np.array([[True, True, False]])
    mean = np.array([[50.0, 52.0, 0.0, 0.0]])
    cov = np.diag([9.0, 9.0, 1.0, 1.0])[None]
    readings = Readings(sensors, z, np.full((1, 3), 0.1), det, np.ones((1, 3), bool))
    m, c = grid_update(mean, cov, readings, A, 8.0)
    assert np.all(np.isfinite(m)) and np.all(np.linalg.eigvalsh(c[0]) > 0)
    assert np.linalg.norm(m[0, :2] - truth) < 1.0


def test_grid_loglik_names_the_kinds_it_knows():
    """An unknown likelihood kind is an error that lists the right ones."""
    pts = np.zeros((1, 4))
    with pytest.raises(ValueError, match="strict"):
        one = np.ones((1, 1), bool)
        readings = Readings(np.zeros((1, 1, 2)), np.zeros((1, 1)), np.ones((1, 1)), one, one)
        grid_loglik(pts, pts, readings, A, 25.0, kind="loose")
    with pytest.raises(ValueError, match="per_sensor"):
        grid_loglik(pts, pts, readings, A, 25.0, cell_average="both")


def _amplitude_hessian(x, y, sx, sy):
    """Hessian of a / d at (x, y), d the distance to (sx, sy) > 0.5 m, written out."""
    e = np.array([x - sx, y - sy])
    d = float(np.hypot(*e))
    return A * (3.0 * np.outer(e, e) / d**5 - np.eye(2) / d**3)


def _loglik_one_point(
    x, y, sensors, z, var, det, present, kind, slack, cell, radius, average="per_sensor"
):
    """grid_loglik of one point, written out sensor by sensor (eq. 9 and the range limits).
    With a cell covariance C, `per_sensor`: each detection's N(z; h, r + g^T C g); `joint`:
    the detecting sensors' joint density N(e; 0, R' + G C G^T), e_i = z_i - h_i - tr(H_i C)
    / 2, r'_i = r_i + tr((H_i C)^2) / 2, evaluated as an M-dimensional Gaussian."""
    if cell is not None and average == "per_sensor":
        return _loglik_one_point_per_sensor(
            x, y, sensors, z, var, det, present, kind, slack, cell, radius
        )
    total, resid, grads, noise = 0.0, [], [], []
    for (sx, sy), zm, rm, dm, pm in zip(sensors, z, var, det, present, strict=True):
        if not pm:
            continue
        d = float(np.hypot(x - sx, y - sy))
        if dm:
            h = A / max(d, 0.5)
            if cell is None:
                total += -0.5 * (zm - h) ** 2 / rm
            elif d > 0.5:
                hc = _amplitude_hessian(x, y, sx, sy) @ cell
                resid.append(zm - h - 0.5 * np.trace(hc))
                grads.append(-A * np.array([x - sx, y - sy]) / d**3)
                noise.append(rm + 0.5 * np.trace(hc @ hc))
            else:  # inside the clamp h is flat
                resid.append(zm - h)
                grads.append(np.zeros(2))
                noise.append(rm)
            limit = radius + (slack if kind == "relaxed" else 0.0)
            total += 0.0 if kind == "amplitudes" or d <= limit else -np.inf
        elif kind == "strict" and d <= radius:
            total += -np.inf
        elif kind == "relaxed" and d < radius - slack:
            total += -np.inf
    if cell is not None and resid:
        e, g = np.array(resid), np.array(grads)
        joint = np.diag(noise) + g @ cell @ g.T
        total += -0.5 * (e @ np.linalg.solve(joint, e) + np.linalg.slogdet(joint)[1])
    return total


def _loglik_one_point_per_sensor(x, y, sensors, z, var, det, present, kind, slack, cell, radius):
    total = 0.0
    for (sx, sy), zm, rm, dm, pm in zip(sensors, z, var, det, present, strict=True):
        if not pm:
            continue
        d = float(np.hypot(x - sx, y - sy))
        if dm:
            grad = -A * np.array([x - sx, y - sy]) / max(d, 0.5) ** 3
            r = rm + grad @ cell @ grad
            term = -0.5 * (zm - A / max(d, 0.5)) ** 2 / r - 0.5 * np.log(r)
            limit = radius + (slack if kind == "relaxed" else 0.0)
            total += term if kind == "amplitudes" or d <= limit else -np.inf
        elif kind == "strict" and d <= radius:
            total += -np.inf
        elif kind == "relaxed" and d < radius - slack:
            total += -np.inf
    return total


def test_amplitude_hessian_matches_finite_differences():
    rng = np.random.default_rng(4)
    for _ in range(5):
        (x, y), (sx, sy) = rng.uniform(0.0, 10.0, (2, 2))
        step = 1e-4

        def grad(px, py, sx=sx, sy=sy):
            d = np.hypot(px - sx, py - sy)
            return -A * np.array([px - sx, py - sy]) / d**3

        numeric = np.stack(
            [
                (grad(x + step, y) - grad(x - step, y)) / (2 * step),
                (grad(x, y + step) - grad(x, y - step)) / (2 * step),
            ],
            axis=1,
        )
        np.testing.assert_allclose(_amplitude_hessian(x, y, sx, sy), numeric, rtol=1e-6)


def _hermite_offsets(cell, points=40):
    """Gauss-Hermite nodes (2,Q,Q) and weights (Q,Q) for offsets delta ~ N(0, cell)."""
    nodes, weights = np.polynomial.hermite_e.hermegauss(points)  # weight exp(-u^2 / 2)
    weights = weights / np.sqrt(2.0 * np.pi)
    u1, u2 = np.meshgrid(nodes, nodes, indexing="ij")
    offsets = np.einsum("ij,jab->iab", np.linalg.cholesky(cell), np.stack([u1, u2]))
    return offsets, np.outer(weights, weights)


def test_cell_moments_are_those_of_the_second_order_expansion():
    """`cell_moments`' mean shift and variance against quadrature of h's second-order
    expansion h + g.delta + delta^T H delta / 2 over delta ~ N(0, C): the mean shift is
    tr(HC)/2 and the variance g^T C g + tr((HC)^2)/2, of which the function gives the
    curvature's part; and its gradient is zero inside the 0.5 m clamp."""
    from mstrack_node.core.estimation import cell_moments

    rng = np.random.default_rng(6)
    points = rng.uniform(0.0, 10.0, (6, 2))
    sensor = np.array([5.0, 5.0])
    points[0] = sensor + [0.3, -0.2]  # inside the clamp
    cells = random_spd(rng, 6, 2, 0.01, 1.0)
    ex, ey = (points - sensor).T
    d = np.hypot(ex, ey)
    slope, shift, spread = cell_moments(ex[:, None], ey[:, None], d[:, None], cells, A)
    assert slope[0, 0] == shift[0, 0] == spread[0, 0] == 0.0
    for b in range(1, 6):
        offsets, weights = _hermite_offsets(cells[b])
        g = -A * (points[b] - sensor) / d[b] ** 3
        hess = _amplitude_hessian(*points[b], *sensor)
        change = np.einsum("i,iab->ab", g, offsets) + 0.5 * np.einsum(
            "iab,ij,jab->ab", offsets, hess, offsets
        )
        mean = np.sum(weights * change)
        var = np.sum(weights * (change - mean) ** 2)
        np.testing.assert_allclose(slope[b, 0], A / d[b] ** 3, rtol=1e-12)
        np.testing.assert_allclose(shift[b, 0], mean, rtol=1e-9)
        np.testing.assert_allclose(spread[b, 0] + g @ cells[b] @ g, var, rtol=1e-9)


def test_cell_averaged_gaussian_is_the_cell_integral_of_the_linearised_likelihoods():
    """`_CellAverage`'s closed form (Woodbury, the determinant lemma) of N(e; 0, R + G C G^T)
    against the integral over delta ~ N(0, C) of the product of N(e_i - g_i . delta; 0, r_i)
    by Gauss-Hermite quadrature, for four sensors, two of them at one place."""
    rng = np.random.default_rng(3)
    angle, distance = rng.uniform(0.0, 2.0 * np.pi, 4), rng.uniform(5.0, 10.0, 4)
    angle[1], distance[1] = angle[0], distance[0]
    ex, ey = distance * np.cos(angle), distance * np.sin(angle)  # the point from each sensor
    slope = A / distance**3  # |grad h| / d
    g = slope[:, None] * np.stack([ex, ey], axis=1)
    var = rng.uniform(0.05, 0.5, 4)
    e = rng.normal(0.0, 2.0 * np.sqrt(var))
    cell = random_spd(rng, 1, 2, 0.001, 0.01)[0]
    offsets, weights = _hermite_offsets(cell, 60)
    density = weights.copy()
    for gm, em, rm in zip(g, e, var, strict=True):
        lin = em - np.einsum("i,iab->ab", gm, offsets)
        density = density * np.exp(-0.5 * lin**2 / rm) / np.sqrt(2.0 * np.pi * rm)
    sums = estimation._CellAverage((1, 1))
    for m in range(4):
        one = (np.full((1, 1), v) for v in (e[m], ex[m], ey[m], slope[m], 1.0 / var[m]))
        sums.add(slice(None), *one)
    want = sums.loglik(cell[None])[0, 0] - 0.5 * 4 * np.log(2 * np.pi)
    np.testing.assert_allclose(np.log(density.sum()), want, rtol=1e-9)


@pytest.mark.parametrize("kind", ["strict", "relaxed", "amplitudes"])
@pytest.mark.parametrize("average", [None, *estimation.CELL_AVERAGES])
def test_grid_loglik_matches_a_point_by_point_sum(kind, average):
    """Every row, point and sensor against the likelihood written out one at a time: rows
    with different numbers of present, detecting and silent sensors in one batch, silent
    sensors inside and far outside the range, and sensors closer than the 0.5 m clamp."""
    rng = np.random.default_rng(8)
    rows, sensors_per_row, points, radius = 7, 6, 40, 25.0
    sensors = rng.uniform(0.0, 60.0, (rows, sensors_per_row, 2))
    sensors[0, 0] = [500.0, 500.0]  # silent and out of reach of every point
    present = rng.random((rows, sensors_per_row)) < 0.7
    present[1] = False  # a row without readings
    detected = rng.random((rows, sensors_per_row)) < 0.5
    detected[0, 0] = False
    z = rng.uniform(3.0, 40.0, (rows, sensors_per_row))
    var = rng.uniform(0.05, 0.5, (rows, sensors_per_row))
    px, py = rng.uniform(10.0, 50.0, (2, rows, points))
    px[2, 0], py[2, 0] = sensors[2, 1] + 0.1  # inside the clamp of sensor 1
    slack = rng.uniform(0.0, 3.0, rows)
    cells = random_spd(rng, rows, 2, 0.01, 1.0) if average else None
    readings = Readings(sensors, z, var, detected, present)
    got = grid_loglik(px, py, readings, A, radius, kind, slack, cells, average or "per_sensor")
    want = np.zeros((rows, points))
    for b in range(rows):
        row = (sensors[b], z[b], var[b], detected[b], present[b], kind, slack[b])
        cell = None if cells is None else cells[b]
        for g in range(points):
            want[b, g] = _loglik_one_point(px[b, g], py[b, g], *row, cell, radius, average)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    assert np.isfinite(want).any() and (kind == "amplitudes" or np.isinf(want).any())
    np.testing.assert_allclose(got[np.isfinite(want)], want[np.isfinite(want)], rtol=1e-12)
    assert np.all(got[1] == 0.0)


@pytest.mark.parametrize("kind", ["strict", "relaxed", "amplitudes"])
@pytest.mark.parametrize("average", [None, *estimation.CELL_AVERAGES])
def test_grid_loglik_in_blocks_of_rows_equals_each_row_alone(kind, average):
    """A batch larger than a block (GRID_BLOCK_POINTS points) is taken block by block: every
    row is bit for bit what it is alone, with other numbers of sensors in other blocks."""
    rng = np.random.default_rng(21)
    points = 961  # a 31 x 31 grid, as in grid_update
    block = estimation.GRID_BLOCK_POINTS // points
    rows, sensors_per_row = 2 * block + 5, 8
    sensors = rng.uniform(0.0, 60.0, (rows, sensors_per_row, 2))
    present = rng.random((rows, sensors_per_row)) < 0.7
    present[block:] &= rng.random((rows - block, sensors_per_row)) < 0.5  # fewer further on
    detected = rng.random((rows, sensors_per_row)) < 0.5
    z = rng.uniform(3.0, 40.0, (rows, sensors_per_row))
    var = rng.uniform(0.05, 0.5, (rows, sensors_per_row))
    px, py = rng.uniform(10.0, 50.0, (2, rows, points))
    slack = rng.uniform(0.0, 3.0, rows)
    cells = random_spd(rng, rows, 2, 0.01, 1.0) if average else None
    readings = Readings(sensors, z, var, detected, present)
    how = average or "per_sensor"
    got = grid_loglik(px, py, readings, A, 25.0, kind, slack, cells, how)
    for b in range(rows):
        s = slice(b, b + 1)
        cell = None if cells is None else cells[s]
        one = grid_loglik(px[s], py[s], readings.take(s), A, 25.0, kind, slack[s], cell, how)
        np.testing.assert_array_equal(got[b], one[0])
    assert np.isfinite(got).any()


@pytest.mark.parametrize("kind", ["strict", "relaxed", "amplitudes"])
def test_loglik_sensors_leaves_out_only_sensors_that_change_nothing(kind):
    """Every detecting sensor is used; a sensor left out is a silent one whose term is zero
    at every point: beyond reach of all of them, or any under `amplitudes`."""
    rng = np.random.default_rng(12)
    rows, count, points = 5, 8, 30
    sensors = rng.uniform(0.0, 150.0, (rows, count, 2))
    present = rng.random((rows, count)) < 0.8
    detected = rng.random((rows, count)) < 0.4
    z, var = rng.uniform(3.0, 40.0, (rows, count)), np.full((rows, count), 0.2)
    px, py = rng.uniform(60.0, 90.0, (2, rows, points))
    used = loglik_sensors(px, py, Readings(sensors, z, var, detected, present), 25.0, kind)
    assert np.all(used[detected & present]) and not np.any(used[~present])
    if kind == "amplitudes":  # no range limits: the silent sensors add nothing anywhere
        assert np.array_equal(used, detected & present)
        return
    left_out = np.argwhere(present & ~used)
    assert left_out.size and np.any(used & ~detected)
    slack = 1.0
    reach = {"strict": 25.0, "relaxed": 25.0 - slack}[kind]
    for b, m in left_out:  # a silent sensor's term is -inf at points within its reach, else 0
        nearest = np.min(np.hypot(px[b] - sensors[b, m, 0], py[b] - sensors[b, m, 1]))
        assert nearest > reach
    # and the sensors that reach a point are there (so that the check above has teeth)
    reached = [
        np.min(np.hypot(px[b] - sensors[b, m, 0], py[b] - sensors[b, m, 1])) <= reach
        for b, m in np.argwhere(present & ~detected)
    ]
    assert 0 < sum(reached) < len(reached)


def test_grid_update_without_ranges_ignores_silences_and_range_limits():
    """ranges=False: the amplitudes alone (what the PCRLB counts). A silent sensor that
    rules out one of two ring crossings moves the ranged posterior, not this one."""
    prior_pos, prior_pp, sensors, det = GRID_CASES["two solutions and a silent sensor"]
    sensors, det = np.array(sensors)[None], np.array(det)[None]
    mean = np.array([[*prior_pos, 0.0, 0.0]])
    cov = np.zeros((1, 4, 4))
    cov[0, :2, :2], cov[0, 2:, 2:] = prior_pp, np.eye(2)
    z = np.where(det, amplitude(np.array([51.5, 49.0]), sensors, A), 0.0)
    var = np.full((1, 3), 0.1)
    silent_there = np.ones((1, 3), bool)
    silent_gone = np.array([[True, True, False]])
    for ranges in (True, False):
        there, gone = (
            grid_update(mean, cov, Readings(sensors, z, var, det, present), A, 25.0, ranges=ranges)
            for present in (silent_there, silent_gone)
        )
        moved = np.linalg.norm(there[0][0, :2] - gone[0][0, :2])
        if ranges:
            assert moved > 1.0, moved
        else:
            np.testing.assert_array_equal(there[0], gone[0])
            np.testing.assert_array_equal(there[1], gone[1])


def test_mixture_moments_match_samples_of_the_mixture():
    """(1 - w) N(a, P_a) + w N(b, P_b): mean and covariance against 2M draws of the mixture;
    w = 0 gives the first component exactly."""
    rng = np.random.default_rng(12)
    mean_a, mean_b = np.array([50.0, 40.0, 2.0, -1.0]), np.array([58.0, 35.0, -1.0, 1.0])
    cov_a, cov_b = (0.5 * (c + c.T) for c in random_spd(rng, 2, 4, 0.3, 3.0))
    w = 0.3
    n = 2_000_000
    pick_b = rng.uniform(size=n) < w
    draws = np.where(
        pick_b[:, None],
        rng.multivariate_normal(mean_b, cov_b, size=n),
        rng.multivariate_normal(mean_a, cov_a, size=n),
    )
    m, c = mixture_moments(mean_a[None], cov_a[None], mean_b[None], cov_b[None], w)
    sd = np.sqrt(np.diag(np.cov(draws.T)))
    np.testing.assert_allclose(m[0], draws.mean(axis=0), atol=5e-3 * sd.max())
    np.testing.assert_allclose(c[0], np.cov(draws.T), atol=0.01 * sd.max() ** 2)
    m0, c0 = mixture_moments(mean_a[None], cov_a[None], mean_b[None], cov_b[None], 0.0)
    np.testing.assert_array_equal(m0[0], mean_a)
    np.testing.assert_array_equal(c0[0], cov_a)


def test_bounded_covariance_moves_only_the_eigenvalues_outside_the_band():
    """Each clamped covariance is one a neighbour takes; eigenvalues inside the band and the
    eigenvectors stay; one below the floor is raised, never lowered."""
    from mstrack_msgs_py.records import valid_estimates

    rng = np.random.default_rng(5)
    q, _ = np.linalg.qr(rng.normal(size=(200, 4, 4)))
    w = np.stack(
        [
            10.0 ** rng.uniform(-16, -13, 200),
            np.full(200, 0.3),
            np.ones(200),
            10.0 ** rng.uniform(-1, 13, 200),
        ],
        axis=1,
    )
    cov = np.einsum("bij,bj,bkj->bik", q, w, q)
    out = estimation.bounded_covariance(cov)
    assert valid_estimates(np.zeros((200, 4)), out).all()
    got_w = np.einsum("bji,bjk,bki->bi", q, out, q)  # out's spectrum in cov's eigenvectors
    off = np.einsum("bji,bjk,bkl->bil", q, out, q) - got_w[..., None] * np.eye(4)
    assert np.abs(off).max() <= 1e-9 * np.abs(out).max(axis=(1, 2)).max()
    hi = np.clip(w.max(axis=1), 1e-9, 1e9)  # BAND_MARGIN inside [1e-12, 1e12], condition 1e12
    want = np.clip(w, np.maximum(1e-9, 1e-9 * hi)[:, None], hi[:, None])
    # the input's own eigenvalues are known to ~1e-16 of its largest, not better
    assert (np.abs(got_w - want) <= 1e-6 * want + 1e-14 * w.max(axis=1)[:, None]).all()
    assert (got_w[:, 0] >= w[:, 0]).all()
