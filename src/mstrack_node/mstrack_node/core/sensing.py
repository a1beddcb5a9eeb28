"""Acoustic amplitude sensor z = a / ||p - eta|| + v (paper eq. 9) and its derivatives."""

from __future__ import annotations

import numpy as np

from mstrack_node.core.linalg import planar_norm

MIN_RANGE_M = 0.5  # ranges below this are clamped: the model is singular at the source


def _offset(target: np.ndarray, sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = target - sensor
    d = planar_norm(e)
    return e, np.maximum(d, MIN_RANGE_M)


def amplitude(target: np.ndarray, sensor: np.ndarray, a: float) -> np.ndarray:
    """Noise-free amplitude a / ||p - eta|| (eq. 9)."""
    _, d = _offset(target, sensor)
    return a / d


def amplitude_jacobian(target: np.ndarray, sensor: np.ndarray, a: float) -> np.ndarray:
    """Gradient of the amplitude with respect to the target position: -a e / d^3.

    Eq. (10) corrected: the paper divides by d^2, the derivative of a/d has d^3.
    """
    e, d = _offset(target, sensor)
    return -a * e / (d**3)[..., None]


def amplitude_jacobian_sensor_derivative(
    target: np.ndarray, sensor: np.ndarray, a: float
) -> np.ndarray:
    """d(amplitude_jacobian)/d(sensor): a (I / d^3 - 3 e e^T / d^5), symmetric (..., 2, 2).

    Not in the paper; needed for the gradient of eq. (15)-(18) with respect to eta_i.
    """
    e, d = _offset(target, sensor)
    eye = np.eye(2)
    outer_e = e[..., :, None] * e[..., None, :]
    return a * (eye / (d**3)[..., None, None] - 3.0 * outer_e / (d**5)[..., None, None])


def linearization_variance(
    target: np.ndarray, sensor: np.ndarray, cov_pos: np.ndarray, a: float
) -> np.ndarray:
    """Second-order term 1/2 tr(G P G P) of the amplitude, G its Hessian in the target position.

    Beyond the paper: added to the noise variance so that the EKF does not grow
    overconfident when a node is close to the target compared with the estimate's spread.
    The Hessian of a/d in p is the negative of amplitude_jacobian_sensor_derivative.
    """
    g = amplitude_jacobian_sensor_derivative(target, sensor, a)
    gp = (g[..., :, :, None] * cov_pos[..., None, :, :]).sum(axis=-2)
    return 0.5 * (gp * np.swapaxes(gp, -1, -2)).sum(axis=(-1, -2))


def linearization_variance_sensor_gradient(
    target: np.ndarray, sensor: np.ndarray, cov_pos: np.ndarray, a: float
) -> np.ndarray:
    """Gradient of `linearization_variance` with respect to the sensor position (..., 2).

    With D = a (I/d^3 - 3 e e^T/d^5), e = p - eta: d(1/2 tr(D P D P))/d eta_k
    = -tr(D P (dD/de_k) P), with
    dD/de_k = a (-3 e_k I/d^5 - 3 (u_k e^T + e u_k^T)/d^5 + 15 e_k e e^T/d^7).
    """
    e, d = _offset(target, sensor)
    g = amplitude_jacobian_sensor_derivative(target, sensor, a)
    gp = (g[..., :, :, None] * cov_pos[..., None, :, :]).sum(axis=-2)  # D P
    eye = np.eye(2)
    outer_e = e[..., :, None] * e[..., None, :]
    d5 = (d**5)[..., None, None]
    d7 = (d**7)[..., None, None]
    out = []
    for k in range(2):
        ek = e[..., k][..., None, None]
        uk_e = np.zeros(e.shape[:-1] + (2, 2))
        uk_e[..., k, :] = e
        dd = a * (
            -3.0 * ek * eye / d5
            - 3.0 * (uk_e + np.swapaxes(uk_e, -1, -2)) / d5
            + 15.0 * ek * outer_e / d7
        )
        dp = (dd[..., :, :, None] * cov_pos[..., None, :, :]).sum(axis=-2)  # dD P
        out.append(-(gp * np.swapaxes(dp, -1, -2)).sum(axis=(-1, -2)))
    return np.stack(out, axis=-1)
