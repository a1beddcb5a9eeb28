"""Tracking quality Q = -det(P) of the position estimate and its gradient (eq. 13-18).

In information form the position block of the posterior is
P+ = (A + S_others + h_i h_i^T / r_i)^-1 with A = (P-_pos)^-1, because the amplitude
measurements see only the position. Only h_i depends on the node's own position eta_i, so

    dQ/deta_i = (2 / (r_i det M)) D_i M^-1 h_i,   M = A + S_others + h_i h_i^T / r_i,

with D_i = dh_i/deta_i (symmetric). This is eq. (15)-(18) with eq. (14)'s determinant rule
corrected to d det(A)/dA = det(A) A^-T and the Jacobian of eq. (10) corrected to d^3.
"""

from __future__ import annotations

import numpy as np

from mstrack_node.core.linalg import det2, inv2, matvec, outer
from mstrack_node.core.sensing import (
    amplitude_jacobian,
    amplitude_jacobian_sensor_derivative,
    linearization_variance,
    linearization_variance_sensor_gradient,
)


def measurement_information(
    target: np.ndarray, sensors: np.ndarray, noise_var: np.ndarray, use: np.ndarray, a: float
) -> np.ndarray:
    """S = sum_j h_j h_j^T / r_j (B,2,2) of the sensors (B,M,2) that `use` (B,M) selects."""
    h = amplitude_jacobian(target[:, None, :], sensors, a)
    weight = np.where(use, 1.0 / np.where(use, noise_var, 1.0), 0.0)
    info = np.zeros((target.shape[0], 2, 2))
    for m in range(sensors.shape[1]):
        info = info + weight[:, m, None, None] * outer(h[:, m], h[:, m])
    return info


def _effective_variance(
    target: np.ndarray, own: np.ndarray, own_var: np.ndarray, cov_pos: np.ndarray | None, a: float
) -> np.ndarray:
    """r_i (B,C): the noise variance plus, when cov_pos (B,2,2) is given, the filter's
    linearization variance at the predicted target, as information_update will use it."""
    r = np.broadcast_to(own_var[:, None], own.shape[:2])
    if cov_pos is None:
        return r
    return r + linearization_variance(target[:, None, :], own, cov_pos[:, None], a)


def _posterior_information(
    base_info: np.ndarray, target: np.ndarray, own: np.ndarray, r: np.ndarray, a: float
) -> tuple[np.ndarray, np.ndarray]:
    """M for own positions `own` (B,C,2); base_info (B,2,2), target (B,2), r (B,C)."""
    h = amplitude_jacobian(target[:, None, :], own, a)  # (B,C,2)
    m = base_info[:, None] + outer(h, h) / r[..., None, None]
    return m, h


def tracking_quality(
    base_info: np.ndarray,
    target: np.ndarray,
    own: np.ndarray,
    own_var: np.ndarray,
    a: float,
    cov_pos: np.ndarray | None = None,
) -> np.ndarray:
    """Q = -det(P+_pos) (eq. 13) for each candidate own position; own (B,C,2) -> (B,C).

    base_info = A + S_others, the position information without the node's own measurement.
    With cov_pos (the predicted position covariance) the own measurement carries the
    information the filter will give it, noise plus linearization variance.
    """
    r = _effective_variance(target, own, own_var, cov_pos, a)
    m, _ = _posterior_information(base_info, target, own, r, a)
    return -1.0 / det2(m)


def tracking_quality_gradient(
    base_info: np.ndarray,
    target: np.ndarray,
    own: np.ndarray,
    own_var: np.ndarray,
    a: float,
    cov_pos: np.ndarray | None = None,
) -> np.ndarray:
    """dQ/deta_i (eq. 15-18, corrected) for each candidate own position; (B,C,2)."""
    r = _effective_variance(target, own, own_var, cov_pos, a)
    m, h = _posterior_information(base_info, target, own, r, a)
    d = amplitude_jacobian_sensor_derivative(target[:, None, :], own, a)  # (B,C,2,2)
    m_inv_h = matvec(inv2(m), h)
    det_m = det2(m)
    grad = (2.0 / (r * det_m))[..., None] * matvec(d, m_inv_h)
    if cov_pos is not None:  # d(1/r)/deta = -dr/deta / r^2
        dr = linearization_variance_sensor_gradient(target[:, None, :], own, cov_pos[:, None], a)
        hmh = (h * m_inv_h).sum(axis=-1)
        grad = grad - (hmh / (r * r * det_m))[..., None] * dr
    return grad
