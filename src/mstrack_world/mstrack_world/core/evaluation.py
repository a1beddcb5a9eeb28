"""How good a run's estimates are against the best possible and against their own claims.

- The posterior Cramér-Rao lower bound (Tichavský, Muravchik and Nehorai, 1998) of the
  target state for the run's actual node positions and measurement model.
- The normalized estimation error squared (NEES) of the network estimate and the
  chi-square band its mean should fall in if the filter is consistent.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from mstrack_node.core.estimation import process_noise, transition_matrix
from mstrack_node.core.sensing import amplitude_jacobian

STATE_DIM = 4


def pcrlb(
    target: np.ndarray,
    nodes: np.ndarray,
    alive: np.ndarray,
    dt: float,
    accel_psd: float,
    amplitude: float,
    noise_var: float,
    sensing_radius: float,
    prior_position_sd: float,
    prior_speed_sd: float,
) -> np.ndarray:
    """The PCRLB of the state at every step: (K, 4, 4) covariance bounds J_k^-1.

    Linear dynamics x(k+1) = F x(k) + w (the filter's constant-velocity model, W = process
    noise), so J(k+1) = (W + F J(k)^-1 F^T)^-1 + sum_i H_i^T H_i / r over the live nodes
    within sensing range of the true target at k+1, H_i evaluated at the true position
    (Tichavský et al. 1998, eq. 21 with additive Gaussian noise). J(0) is the prior
    diag(prior_position_sd^2, ..., prior_speed_sd^2)^-1 plus the measurements of step 0.
    """
    k_steps = target.shape[0]
    f = transition_matrix(dt)
    w = process_noise(dt, accel_psd)
    prior = np.diag([prior_position_sd**2] * 2 + [prior_speed_sd**2] * 2)
    bounds = np.empty((k_steps, STATE_DIM, STATE_DIM))
    info = np.linalg.inv(prior)
    for k in range(k_steps):
        if k > 0:
            info = np.linalg.inv(w + f @ np.linalg.inv(info) @ f.T)
        d = np.linalg.norm(nodes[k] - target[k], axis=1)
        seeing = alive[k] & (d <= sensing_radius)
        h = amplitude_jacobian(target[k][None, :], nodes[k][seeing], amplitude)
        info = info.copy()
        info[:2, :2] += h.T @ h / noise_var
        bounds[k] = np.linalg.inv(info)
    return bounds


def nees(error: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e for errors (K, n) and covariances (K, n, n); NaN where e is NaN."""
    out = np.full(error.shape[0], np.nan)
    ok = np.isfinite(error).all(axis=1) & np.isfinite(cov).all(axis=(1, 2))
    if ok.any():
        e = error[ok]
        out[ok] = np.einsum("ki,ki->k", e, np.linalg.solve(cov[ok], e[..., None])[..., 0])
    return out


def nees_band(samples: int, dim: int = STATE_DIM, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of `samples` NEES values of a consistent filter:
    chi-square with dim*samples degrees of freedom, divided by samples."""
    if samples <= 0:
        return float("nan"), float("nan")
    tail = (1.0 - confidence) / 2.0
    dof = dim * samples
    return float(chi2.ppf(tail, dof) / samples), float(chi2.ppf(1.0 - tail, dof) / samples)
