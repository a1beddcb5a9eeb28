"""The acoustic amplitude model z = a / ||p - eta|| (eq. 9) and its derivatives (eq. 10)."""

import numpy as np

from mstrack_node.core.sensing import (
    MIN_RANGE_M,
    amplitude,
    amplitude_jacobian,
    amplitude_jacobian_sensor_derivative,
    linearization_variance,
)

A = 100.0
EYE = np.eye(2)


def random_geometry(rng, count, low=1.0, high=60.0):
    """Sensors anywhere, targets at ranges in [low, high] m from them."""
    sensor = rng.uniform(-50.0, 50.0, (count, 2))
    ang = rng.uniform(0.0, 2 * np.pi, count)
    rad = rng.uniform(low, high, count)
    target = sensor + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    return target, sensor


def random_spd(rng, count, low=0.01, high=100.0):
    """Random symmetric positive definite 2x2 matrices with eigenvalues in [low, high]."""
    q, _ = np.linalg.qr(rng.normal(size=(count, 2, 2)))
    ev = np.exp(rng.uniform(np.log(low), np.log(high), (count, 2)))
    return np.einsum("bij,bj,bkj->bik", q, ev, q)


def test_amplitude_is_a_over_range():
    """Eq. (9) without noise: a / ||p - eta||."""
    rng = np.random.default_rng(1)
    target, sensor = random_geometry(rng, 100)
    d = np.linalg.norm(target - sensor, axis=1)
    np.testing.assert_allclose(amplitude(target, sensor, A), A / d, rtol=1e-14)


def test_amplitude_is_clamped_below_min_range():
    """Ranges below MIN_RANGE_M are clamped so the model stays finite at the source."""
    sensor = np.zeros((3, 2))
    target = np.array([[0.0, 0.0], [0.1, 0.0], [0.0, 0.3]])
    np.testing.assert_allclose(amplitude(target, sensor, A), A / MIN_RANGE_M)
    assert np.all(np.isfinite(amplitude_jacobian(target, sensor, A)))


def test_amplitude_jacobian_matches_finite_differences_in_target():
    """Eq. (10) corrected: dh/dp against central differences over random geometries."""
    rng = np.random.default_rng(2)
    target, sensor = random_geometry(rng, 500)
    jac = amplitude_jacobian(target, sensor, A)
    step = 1e-5
    fd = np.empty_like(jac)
    for k in range(2):
        e = EYE[k] * step
        fd[:, k] = (amplitude(target + e, sensor, A) - amplitude(target - e, sensor, A)) / (
            2 * step
        )
    err = np.linalg.norm(jac - fd, axis=1) / np.linalg.norm(jac, axis=1)
    assert err.max() < 1e-6


def test_amplitude_jacobian_norm_is_a_over_range_squared():
    """Eq. (10) needs d^3 in the denominator, so ||H|| = a/d^2 (the printed d^2 gives a/d)."""
    rng = np.random.default_rng(3)
    target, sensor = random_geometry(rng, 300)
    d = np.linalg.norm(target - sensor, axis=1)
    norm = np.linalg.norm(amplitude_jacobian(target, sensor, A), axis=1)
    np.testing.assert_allclose(norm, A / d**2, rtol=1e-12)
    assert not np.allclose(norm, A / d, rtol=1e-3)


def test_amplitude_jacobian_points_from_target_to_sensor():
    """The amplitude grows as the target approaches the sensor: H is parallel to eta - p."""
    rng = np.random.default_rng(4)
    target, sensor = random_geometry(rng, 100)
    jac = amplitude_jacobian(target, sensor, A)
    towards = sensor - target
    cos = (
        (jac * towards).sum(axis=1) / np.linalg.norm(jac, axis=1) / np.linalg.norm(towards, axis=1)
    )
    np.testing.assert_allclose(cos, 1.0, atol=1e-12)


def test_sensor_derivative_matches_finite_differences_of_jacobian():
    """dH/deta (used by eq. 15-18) against central differences of H in the sensor position."""
    rng = np.random.default_rng(5)
    target, sensor = random_geometry(rng, 500)
    deriv = amplitude_jacobian_sensor_derivative(target, sensor, A)
    assert deriv.shape == (500, 2, 2)
    fd = np.empty_like(deriv)
    for k in range(2):
        step = 1e-5 * np.linalg.norm(target - sensor, axis=1)[:, None]
        e = EYE[k] * step
        plus = amplitude_jacobian(target, sensor + e, A)
        minus = amplitude_jacobian(target, sensor - e, A)
        fd[:, :, k] = (plus - minus) / (2 * step)
    err = np.linalg.norm(deriv - fd, axis=(1, 2)) / np.linalg.norm(deriv, axis=(1, 2))
    assert err.max() < 1e-6
    np.testing.assert_allclose(deriv, np.swapaxes(deriv, 1, 2), rtol=0, atol=1e-15)


def finite_difference_hessian(target, sensor, step):
    """Hessian of the amplitude in the target position by central second differences."""
    hess = np.empty((target.shape[0], 2, 2))
    for i in range(2):
        for j in range(2):
            ei, ej = EYE[i] * step, EYE[j] * step
            f = (
                amplitude(target + ei + ej, sensor, A)
                - amplitude(target + ei - ej, sensor, A)
                - amplitude(target - ei + ej, sensor, A)
                + amplitude(target - ei - ej, sensor, A)
            )
            hess[:, i, j] = f / (4 * step[:, 0] ** 2)
    return hess


def test_linearization_variance_matches_finite_difference_hessian():
    """1/2 tr(G P G P) with G the Hessian of a/d in p, computed from a finite-difference G."""
    rng = np.random.default_rng(6)
    target, sensor = random_geometry(rng, 400)
    cov = random_spd(rng, 400)
    step = 1e-4 * np.linalg.norm(target - sensor, axis=1)[:, None]
    g = finite_difference_hessian(target, sensor, step)
    expected = 0.5 * np.trace(g @ cov @ g @ cov, axis1=1, axis2=2)
    got = linearization_variance(target, sensor, cov, A)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    assert np.all(got > 0)


def test_linearization_variance_broadcasts_one_spread_over_many_sensors():
    """The estimator passes one spread (B,1,2,2) for M sensors (B,M,2); results match a loop."""
    rng = np.random.default_rng(7)
    target = rng.uniform(0, 50, (3, 1, 2))
    sensors = rng.uniform(0, 50, (3, 5, 2))
    cov = random_spd(rng, 3)[:, None]
    got = linearization_variance(target, sensors, cov, A)
    assert got.shape == (3, 5)
    for b in range(3):
        for m in range(5):
            one = linearization_variance(target[b], sensors[b, m : m + 1], cov[b], A)
            np.testing.assert_allclose(got[b, m], one[0], rtol=1e-13)
