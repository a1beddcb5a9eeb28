"""Constant-velocity prediction (eq. 11) and the iterated extended information filter (eq. 12)."""

import numpy as np
import pytest

from mstrack_node.core.estimation import (
    grid_initial_estimate,
    information_update,
    predict,
    process_noise,
    reflect_at_field,
    transition_matrix,
    turn_noise,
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
        mean, cov = grid_initial_estimate(
            centre[None],
            sensors[None],
            z[None],
            var[None],
            np.ones((1, 3), bool),
            np.ones((1, 3), bool),
            A,
            20.0,
            5.0,
        )
        assert np.linalg.norm(mean[0, :2] - truth) < 1.0
        np.testing.assert_array_equal(mean[0, 2:], 0.0)
        np.testing.assert_allclose(np.diag(cov[0])[2:], 25.0)
        assert np.all(np.linalg.eigvalsh(cov[0]) > 0)


def test_grid_initial_estimate_excludes_silent_sensor_discs():
    """A present but silent sensor rules out its sensing disc: one detector plus a silent
    neighbour put the mass on the side away from the silent one."""
    sensors = np.array([[[50.0, 50.0], [35.0, 50.0]]])
    truth = np.array([62.0, 50.0])
    z = amplitude(truth, sensors[0, :1], A)
    zz = np.array([[z[0], 0.0]])
    mean, _ = grid_initial_estimate(
        sensors[:, 0],
        sensors,
        zz,
        np.full((1, 2), 0.01),
        np.array([[True, False]]),
        np.array([[True, True]]),
        A,
        20.0,
        5.0,
    )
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
    mean, cov = grid_initial_estimate(
        SLIVER_SENSORS[:1],
        SLIVER_SENSORS[None],
        z[None],
        np.full((1, 3), 0.1),
        det[None],
        np.ones((1, 3), bool),
        A,
        20.0,
        5.0,
    )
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
    mean, cov = grid_initial_estimate(
        own, sensors, z, np.full(det.shape, 0.1), det, np.ones(det.shape, bool), A, rs, 5.0
    )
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
    mean, cov = grid_initial_estimate(
        sensors[:, 0], sensors, z, np.full((1, 2), 0.1), both, both, A, 20.0, 5.0
    )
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


@pytest.mark.parametrize("turn_sd", [0.1, 0.3])
def test_turn_noise_matches_monte_carlo_turns(turn_sd):
    """W of `turn_noise` against the sample covariance of [dt dv, dv] for velocities drawn
    from N(v, P_vv) turned by N(0, turn_sd^2) (the world's motion) at constant speed."""
    rng = np.random.default_rng(2)
    v = np.array([4.0, -3.0])
    pvv = np.array([[0.3, 0.1], [0.1, 0.2]])
    dt = 1.0
    vel = rng.multivariate_normal(v, pvv, size=400_000)
    delta = rng.normal(0.0, turn_sd, size=vel.shape[0])
    cos, sin = np.cos(delta), np.sin(delta)
    turned = np.stack([cos * vel[:, 0] - sin * vel[:, 1], sin * vel[:, 0] + cos * vel[:, 1]], 1)
    dv = turned - vel
    # the increment's second moment (its mean, a second-order shrink, is not noise)
    dv = dv - dv.mean(axis=0)
    sample = np.cov(np.concatenate([dt * dv, dv], axis=1).T)
    w = turn_noise(v[None], pvv[None], dt, turn_sd)[0]
    np.testing.assert_allclose(w, sample, atol=0.03 * np.abs(sample).max())
