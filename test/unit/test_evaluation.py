"""PCRLB and NEES (issue 5's yardsticks), against direct computations."""

import numpy as np
import pytest

from mstrack_node.core.estimation import predict, process_noise, transition_matrix
from mstrack_node.core.sensing import amplitude_jacobian
from mstrack_world.core.evaluation import (
    effective_sample_size,
    measurement_fisher,
    nees,
    nees_band,
    pcrlb,
    pcrlb_cv,
    pooled_mean_interval,
    step_interval,
    turn_linearisation,
)
from mstrack_world.core.world import move_target

A, R, RS = 100.0, 0.1, 25.0


def _track(steps: int, rng: np.random.Generator):
    target = np.cumsum(np.tile([[3.0, 1.0]], (steps, 1)), axis=0) + 20.0
    nodes = rng.uniform(0.0, 80.0, size=(steps, 12, 2))
    alive = rng.random((steps, 12)) > 0.2
    return target, nodes, alive


def test_pcrlb_equals_the_information_filter_linearised_at_the_truth():
    """Tichavský's recursion for linear dynamics: the EKF covariance recursion with H taken
    at the true position, predicted with F and W between steps."""
    rng = np.random.default_rng(3)
    target, nodes, alive = _track(30, rng)
    bounds = pcrlb_cv(
        target, nodes, alive, 1.0, 1.5, A, R, RS, prior_position_sd=10.0, prior_speed_sd=4.0
    )
    cov = np.diag([100.0, 100.0, 16.0, 16.0])
    for k in range(30):
        if k:
            _, cov_b = predict(np.zeros((1, 4)), cov[None], 1.0, 1.5)
            cov = cov_b[0]
        seeing = alive[k] & (np.linalg.norm(nodes[k] - target[k], axis=1) <= RS)
        info = np.linalg.inv(cov)
        for h in amplitude_jacobian(target[k][None], nodes[k][seeing], A):
            info[:2, :2] += np.outer(h, h) / R
        cov = np.linalg.inv(info)
        np.testing.assert_allclose(bounds[k], cov, rtol=1e-9, atol=1e-12)


def test_pcrlb_without_measurements_grows_like_the_prediction():
    """No node in range: the bound is the prior propagated by F and W."""
    target = np.array([[500.0, 500.0]] * 3)
    nodes = np.zeros((3, 2, 2))
    bounds = pcrlb_cv(target, nodes, np.ones((3, 2), bool), 1.0, 2.0, A, R, RS, 5.0, 3.0)
    f, w = transition_matrix(1.0), process_noise(1.0, 2.0)
    expected = np.diag([25.0, 25.0, 9.0, 9.0])
    for k in range(3):
        if k:
            expected = f @ expected @ f.T + w
        np.testing.assert_allclose(bounds[k], expected, rtol=1e-12)


def test_more_sensors_never_loosen_the_cv_bound():
    """Adding live nodes can only add information."""
    rng = np.random.default_rng(8)
    target, nodes, alive = _track(20, rng)
    fewer = pcrlb_cv(target, nodes, alive, 1.0, 1.0, A, R, RS, 10.0, 4.0)
    more = pcrlb_cv(target, nodes, np.ones_like(alive), 1.0, 1.0, A, R, RS, 10.0, 4.0)
    assert np.all(np.trace(more, axis1=1, axis2=2) <= np.trace(fewer, axis1=1, axis2=2) + 1e-12)


def test_nees_of_consistent_errors_averages_the_dimension():
    """Errors drawn from the claimed covariance have mean NEES ~ dim, inside the band."""
    rng = np.random.default_rng(5)
    k = 4000
    m = rng.normal(size=(k, 4, 4))
    cov = m @ np.swapaxes(m, 1, 2) + 0.5 * np.eye(4)
    err = np.einsum("kij,kj->ki", np.linalg.cholesky(cov), rng.normal(size=(k, 4)))
    values = nees(err, cov)
    lo, hi = nees_band(k)
    assert lo < values.mean() < hi
    assert nees(2.0 * err, cov).mean() > hi  # overconfident by 2x in sd
    assert nees(0.5 * err, cov).mean() < lo


def test_nees_ignores_steps_without_estimate_and_band_shrinks_with_samples():
    """NaN rows give NaN; the band narrows around dim as samples grow."""
    err = np.array([[np.nan] * 4, [1.0, 0.0, 0.0, 0.0]])
    cov = np.stack([np.full((4, 4), np.nan), np.eye(4)])
    out = nees(err, cov)
    assert np.isnan(out[0]) and out[1] == 1.0
    lo1, hi1 = nees_band(10)
    lo2, hi2 = nees_band(1000)
    assert lo1 < lo2 < 4.0 < hi2 < hi1


FIELD = (0.0, 0.0, 60.0, 50.0)
SPEED, DT, TURN_SD, PRIOR_SD = 4.0, 1.0, 0.3, 12.5


def _positions(phi: np.ndarray, steps: int) -> np.ndarray:
    """p_k(phi) by the world's propagation, phi = [p0 (2), theta0, n_1 .. n_{K-1}]."""
    pos, heading = phi[:2].copy(), phi[2]
    out = [pos]
    for k in range(1, steps):
        pos, heading, _ = move_target(pos, heading, phi[2 + k], SPEED, DT, FIELD)
        out.append(pos)
    return np.array(out)


def _true_run(steps: int, seed: int):
    """A trajectory of the world's motion that reflects several times, its velocities and
    random live sensors."""
    rng = np.random.default_rng(seed)
    phi = np.concatenate([[30.0, 25.0, 0.4], rng.normal(0.0, TURN_SD, steps - 1)])
    target = _positions(phi, steps)
    heading = phi[2]
    vel = [SPEED * np.array([np.cos(heading), np.sin(heading)])]
    pos = phi[:2]
    for k in range(1, steps):
        pos, heading, _ = move_target(pos, heading, phi[2 + k], SPEED, DT, FIELD)
        vel.append(SPEED * np.array([np.cos(heading), np.sin(heading)]))
    nodes = rng.uniform(0.0, 60.0, size=(steps, 9, 2))
    alive = rng.random((steps, 9)) > 0.3
    return phi, target, np.array(vel), nodes, alive


def test_turn_linearisation_recovers_the_reflections_of_the_world():
    """Headings, pre-reflection headings and flips read off a recorded trajectory reproduce
    it through move_target, and the trajectory did reflect."""
    phi, target, vel, _, _ = _true_run(60, 4)
    heading, pre, flip = turn_linearisation(target, vel, DT)
    assert np.any(flip < 0)
    for k in range(59):
        turn = pre[k] - heading[k]
        pos, _, f = move_target(target[k], heading[k], turn, SPEED, DT, FIELD)
        np.testing.assert_allclose(pos, target[k + 1], atol=1e-9)
        np.testing.assert_array_equal(f, flip[k])


def test_true_motion_bound_equals_the_batch_form_with_finite_difference_jacobians():
    """B_k = G_k J_k^-1 G_k^T, J_k = prior info + sum_{j<=k} G_j^T M_j G_j, with G_j = dp_j/dphi
    by central differences of the world's own propagation, equals the recursive bound."""
    steps = 40
    phi, target, vel, nodes, alive = _true_run(steps, 4)
    bounds = pcrlb(target, vel, nodes, alive, DT, SPEED, TURN_SD, A, R, RS, PRIOR_SD)
    n = phi.size
    g = np.zeros((steps, 2, n))
    eps = 1e-6
    for i in range(n):
        d = np.zeros(n)
        d[i] = eps
        g[:, :, i] = (_positions(phi + d, steps) - _positions(phi - d, steps)) / (2 * eps)
    prior = np.diag([PRIOR_SD**-2] * 2 + [np.pi**-2] + [TURN_SD**-2] * (n - 3))
    m = measurement_fisher(target, nodes, alive, A, R, RS)
    info = prior.copy()
    for k in range(steps):
        info = info + g[k].T @ m[k] @ g[k]
        brute = g[k] @ np.linalg.solve(info, g[k].T)
        np.testing.assert_allclose(bounds[k], brute, rtol=2e-5, atol=1e-9)


def test_true_motion_bound_of_a_standing_target_is_the_summed_information():
    """Linear-Gaussian special case: speed 0, p_k = p_0, so B_k = (P0^-1 + sum_{j<=k} M_j)^-1."""
    rng = np.random.default_rng(2)
    steps = 15
    target = np.tile([[20.0, 30.0]], (steps, 1))
    vel = np.zeros((steps, 2))
    nodes = rng.uniform(0.0, 50.0, size=(steps, 6, 2))
    alive = np.ones((steps, 6), bool)
    bounds = pcrlb(target, vel, nodes, alive, DT, 0.0, TURN_SD, A, R, RS, PRIOR_SD)
    m = measurement_fisher(target, nodes, alive, A, R, RS)
    info = np.eye(2) / PRIOR_SD**2
    for k in range(steps):
        info = info + m[k]
        np.testing.assert_allclose(bounds[k], np.linalg.inv(info), rtol=1e-10)


def test_measurement_fisher_counts_only_live_sensors_in_range():
    """M = sum h h^T / r over live sensors within r_s, h the amplitude Jacobian."""
    target = np.array([[0.0, 0.0]])
    nodes = np.array([[[3.0, 4.0], [0.0, 30.0], [-6.0, 0.0]]])
    alive = np.array([[True, True, False]])
    h = amplitude_jacobian(target[0], nodes[0, 0], A)
    np.testing.assert_allclose(
        measurement_fisher(target, nodes, alive, A, R, RS)[0], np.outer(h, h) / R
    )


def test_more_sensors_never_loosen_the_true_motion_bound():
    """Loewner order: adding live sensors can only shrink the bound."""
    _, target, vel, nodes, alive = _true_run(50, 9)
    fewer = pcrlb(target, vel, nodes, alive, DT, SPEED, TURN_SD, A, R, RS, PRIOR_SD)
    more = pcrlb(target, vel, nodes, np.ones_like(alive), DT, SPEED, TURN_SD, A, R, RS, PRIOR_SD)
    gaps = np.linalg.eigvalsh(fewer - more)
    assert gaps.min() > -1e-10 and np.trace(fewer - more, axis1=1, axis2=2).max() > 1e-3


def test_true_motion_bound_is_tighter_than_a_less_predictable_target():
    """A larger turn variance makes the target less predictable: the bound grows."""
    _, target, vel, nodes, alive = _true_run(50, 9)
    calm = pcrlb(target, vel, nodes, alive, DT, SPEED, 0.1, A, R, RS, PRIOR_SD)
    wild = pcrlb(target, vel, nodes, alive, DT, SPEED, 0.6, A, R, RS, PRIOR_SD)
    assert np.all(np.trace(wild - calm, axis1=1, axis2=2)[1:] > 0)


def test_effective_sample_size_of_independent_and_correlated_series():
    """White noise keeps (nearly) all its samples; an AR(1) series with rho 0.9 keeps about
    M (1 - rho) / (1 + rho) of them."""
    rng = np.random.default_rng(1)
    white = rng.chisquare(4, 4000)
    assert effective_sample_size(white) > 3000
    ar = np.zeros(20000)
    e = rng.normal(size=20000)
    for k in range(1, 20000):
        ar[k] = 0.9 * ar[k - 1] + e[k]
    ess = effective_sample_size(ar)
    assert ess == pytest.approx(20000 * 0.1 / 1.9, rel=0.3)
    lo, hi = nees_band(ess)
    lo_iid, hi_iid = nees_band(20000)
    assert lo < lo_iid and hi > hi_iid


def test_step_interval_holds_95_percent_of_consistent_nees():
    """The per-step interval is the chi-square(4) 2.5 % and 97.5 % quantiles."""
    rng = np.random.default_rng(3)
    lo, hi = step_interval()
    x = rng.chisquare(4, 20000)
    assert np.mean((x >= lo) & (x <= hi)) == pytest.approx(0.95, abs=0.01)


def test_pooled_mean_interval_matches_the_exact_bootstrap_distribution():
    # four runs: all 4^4 resamples are equally likely, so the bootstrap law is exact
    runs = [np.array([1.0, 2.0]), np.array([30.0]), np.array([4.0, 5.0, 6.0]), np.array([0.5])]
    sums = np.array([r.sum() for r in runs])
    counts = np.array([r.size for r in runs], float)
    grid = np.array(np.meshgrid(*[range(4)] * 4, indexing="ij")).reshape(4, -1).T
    exact = np.sort(sums[grid].sum(axis=1) / counts[grid].sum(axis=1))
    lo, hi = pooled_mean_interval(runs, resamples=20000)
    assert np.quantile(exact, 0.015) <= lo <= np.quantile(exact, 0.035)
    assert np.quantile(exact, 0.965) <= hi <= np.quantile(exact, 0.985)


def test_pooled_mean_interval_of_consistent_nees_is_close_to_the_chi_square_band():
    rng = np.random.default_rng(4)
    runs = [rng.chisquare(4, 200) for _ in range(20)]
    lo, hi = pooled_mean_interval(runs)
    band = nees_band(4000)
    assert lo < 4.0 < hi
    assert abs((hi - lo) / (band[1] - band[0]) - 1.0) < 0.25
    same = pooled_mean_interval([np.array([3.0, 5.0])] * 5)
    assert same == (4.0, 4.0)
