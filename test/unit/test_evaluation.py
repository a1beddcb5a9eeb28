"""PCRLB and NEES (issue 5's yardsticks), against direct computations."""

import numpy as np

from mstrack_node.core.estimation import predict, process_noise, transition_matrix
from mstrack_node.core.sensing import amplitude_jacobian
from mstrack_world.core.evaluation import nees, nees_band, pcrlb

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
    bounds = pcrlb(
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
    bounds = pcrlb(target, nodes, np.ones((3, 2), bool), 1.0, 2.0, A, R, RS, 5.0, 3.0)
    f, w = transition_matrix(1.0), process_noise(1.0, 2.0)
    expected = np.diag([25.0, 25.0, 9.0, 9.0])
    for k in range(3):
        if k:
            expected = f @ expected @ f.T + w
        np.testing.assert_allclose(bounds[k], expected, rtol=1e-12)


def test_more_sensors_never_loosen_the_bound():
    """Adding live nodes can only add information."""
    rng = np.random.default_rng(8)
    target, nodes, alive = _track(20, rng)
    fewer = pcrlb(target, nodes, alive, 1.0, 1.0, A, R, RS, 10.0, 4.0)
    more = pcrlb(target, nodes, np.ones_like(alive), 1.0, 1.0, A, R, RS, 10.0, 4.0)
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
