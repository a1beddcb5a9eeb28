"""Tracking quality Q = -det(P+_pos) (eq. 13) and its gradient in the own position (eq. 15-18)."""

import numpy as np

from mstrack_node.core.quality import (
    measurement_information,
    tracking_quality,
    tracking_quality_gradient,
)
from mstrack_node.core.sensing import amplitude_jacobian

A = 100.0


def random_spd(rng, count, dim, low, high):
    """Random symmetric positive definite matrices (count, dim, dim), eigenvalues in [low, high]."""
    q, _ = np.linalg.qr(rng.normal(size=(count, dim, dim)))
    ev = np.exp(rng.uniform(np.log(low), np.log(high), (count, dim)))
    return np.einsum("bij,bj,bkj->bik", q, ev, q)


def around(rng, centre, count, low, high):
    """Points (B,count,2) at distances in [low, high] from centre (B,2)."""
    b = centre.shape[0]
    ang = rng.uniform(0, 2 * np.pi, (b, count))
    rad = rng.uniform(low, high, (b, count))
    return centre[:, None, :] + rad[..., None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def test_tracking_quality_gradient_matches_finite_differences():
    """Eq. (15)-(18), corrected: dQ/deta_i against central differences, 250 geometries x 3."""
    rng = np.random.default_rng(11)
    b, c = 250, 3
    base = random_spd(rng, b, 2, 0.01, 10.0)
    target = rng.uniform(0, 100, (b, 2))
    own = around(rng, target, c, 2.0, 40.0)
    own_var = rng.uniform(0.05, 1.0, b)
    grad = tracking_quality_gradient(base, target, own, own_var, A)
    assert grad.shape == (b, c, 2)
    step = 1e-4
    fd = np.empty_like(grad)
    for k in range(2):
        e = np.eye(2)[k] * step
        plus = tracking_quality(base, target, own + e, own_var, A)
        minus = tracking_quality(base, target, own - e, own_var, A)
        fd[..., k] = (plus - minus) / (2 * step)
    err = np.linalg.norm(grad - fd, axis=-1) / np.linalg.norm(grad, axis=-1)
    assert err.max() < 1e-5


def test_tracking_quality_is_minus_det_of_inverse_information():
    """Q = -det(M^-1) with M = base_info + h h^T / r (information form of eq. 12-13)."""
    rng = np.random.default_rng(12)
    base = random_spd(rng, 50, 2, 0.01, 10.0)
    target = rng.uniform(0, 100, (50, 2))
    own = around(rng, target, 2, 2.0, 40.0)
    own_var = rng.uniform(0.05, 1.0, 50)
    q = tracking_quality(base, target, own, own_var, A)
    for bi in range(50):
        for ci in range(2):
            h = amplitude_jacobian(target[bi], own[bi, ci], A)
            m = base[bi] + np.outer(h, h) / own_var[bi]
            np.testing.assert_allclose(q[bi, ci], -np.linalg.det(np.linalg.inv(m)), rtol=1e-10)


def kalman_gain_posterior(prior, target, sensors, noise_var):
    """P+ of eq. (12): K = P H^T (H P H^T + V)^-1, P+ = (I - K H) P, plain numpy, 4x4 state."""
    h = np.zeros((sensors.shape[0], 4))
    for j, s in enumerate(sensors):
        h[j, :2] = amplitude_jacobian(target, s, A)
    v = np.diag(noise_var)
    gain = prior @ h.T @ np.linalg.inv(h @ prior @ h.T + v)
    return (np.eye(4) - gain @ h) @ prior


def test_tracking_quality_equals_kalman_gain_form_of_full_state_posterior():
    """Q equals -det of the position block of the 4x4 EKF posterior of eq. (12)."""
    rng = np.random.default_rng(13)
    for _ in range(100):
        prior = random_spd(rng, 1, 4, 0.1, 50.0)[0]
        target = rng.uniform(20, 80, 2)
        count = int(rng.integers(0, 6))
        others = around(rng, target[None], count, 2.0, 30.0)[0]
        other_var = rng.uniform(0.05, 1.0, count)
        own = around(rng, target[None], 2, 2.0, 30.0)  # two candidate own positions
        own_var = rng.uniform(0.05, 1.0)
        base = np.linalg.inv(prior[:2, :2])[None] + measurement_information(
            target[None], others[None], other_var[None], np.ones((1, count), bool), A
        )
        q = tracking_quality(base, target[None], own, np.array([own_var]), A)[0]
        for ci in range(2):
            sensors = np.concatenate([others, own[0, ci][None]])
            noise = np.concatenate([other_var, [own_var]])
            post = kalman_gain_posterior(prior, target, sensors, noise)
            np.testing.assert_allclose(q[ci], -np.linalg.det(post[:2, :2]), rtol=1e-8)


def test_measurement_information_ignores_masked_sensors():
    """S = sum_j h_j h_j^T / r_j only over the sensors that `use` selects (padding is inert)."""
    rng = np.random.default_rng(14)
    target = rng.uniform(0, 50, (1, 2))
    sensors = rng.uniform(0, 50, (1, 4, 2))
    var = rng.uniform(0.1, 1.0, (1, 4))
    use = np.array([[True, False, True, False]])
    got = measurement_information(target, sensors, var, use, A)[0]
    expected = np.zeros((2, 2))
    for j in (0, 2):
        h = amplitude_jacobian(target[0], sensors[0, j], A)
        expected += np.outer(h, h) / var[0, j]
    np.testing.assert_allclose(got, expected, rtol=1e-13)


def test_moving_towards_target_improves_quality_when_far():
    """Q rises as a lone node approaches the target: its measurement gets more informative."""
    base = np.eye(2)[None] * 0.05
    target = np.array([[50.0, 50.0]])
    own = np.array([[[80.0, 50.0], [70.0, 50.0], [60.0, 50.0]]])
    q = tracking_quality(base, target, own, np.array([0.1]), A)[0]
    assert q[0] < q[1] < q[2]
    grad = tracking_quality_gradient(base, target, own[:, :1], np.array([0.1]), A)[0, 0]
    assert grad[0] < 0 and abs(grad[1]) < 1e-12 * abs(grad[0])


def test_tracking_quality_gradient_with_linearization_variance_matches_finite_differences():
    """With cov_pos the own measurement's variance is r + 1/2 tr(G P G P); the analytic
    gradient (including d r_eff / d eta_i) matches central differences."""
    rng = np.random.default_rng(31)
    b, c = 8, 5
    target = rng.uniform(40, 60, (b, 2))
    own = target[:, None] + rng.uniform(-15, 15, (b, c, 2))
    q, _ = np.linalg.qr(rng.normal(size=(b, 2, 2)))
    cov = np.einsum("bij,bj,bkj->bik", q, rng.uniform(0.2, 2.0, (b, 2)), q)
    base = np.einsum("bij,bj,bkj->bik", q, rng.uniform(0.1, 3.0, (b, 2)), q)
    var = rng.uniform(0.05, 0.5, b)
    got = tracking_quality_gradient(base, target, own, var, 100.0, cov)
    eps = 1e-5
    fd = np.zeros_like(got)
    for k in range(2):
        d = np.zeros(2)
        d[k] = eps
        fd[..., k] = (
            tracking_quality(base, target, own + d, var, 100.0, cov)
            - tracking_quality(base, target, own - d, var, 100.0, cov)
        ) / (2 * eps)
    np.testing.assert_allclose(got, fd, rtol=1e-6, atol=1e-9 * np.abs(fd).max())


def test_linearization_variance_gives_quality_a_standoff():
    """Q with cov_pos is largest at a finite distance from the predicted target, not at it."""
    target = np.array([[50.0, 50.0]])
    d = np.linspace(0.6, 20.0, 400)
    own = target[:, None] + np.stack([d, np.zeros_like(d)], axis=-1)[None]
    q = tracking_quality(
        np.eye(2)[None] * 0.5, target, own, np.array([0.1]), 100.0, np.eye(2)[None] * 0.5
    )
    best = d[np.argmax(q[0])]
    assert 2.0 < best < 15.0
