"""How good a run's estimates are against the best possible and against their own claims.

- The posterior Cramér-Rao lower bound (Tichavský, Muravchik and Nehorai, 1998) of the
  target position for the run's actual node positions and measurement model, under the
  world's true motion model (`pcrlb`), and, as a secondary diagnostic, under the filter's
  constant-velocity model (`pcrlb_cv`).
- The normalized estimation error squared (NEES) of the network estimate, the chi-square
  band its mean should fall in if the filter is consistent (with an effective sample size
  for the correlation of consecutive steps), and the fraction of steps inside the per-step
  interval.
"""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from mstrack_node.core.estimation import process_noise, transition_matrix, turn_noise
from mstrack_node.core.sensing import amplitude_jacobian

STATE_DIM = 4
FLIP_TOLERANCE_M = 1e-6  # a recorded step that misses the straight move by more reflected


def measurement_fisher(
    target: np.ndarray,
    nodes: np.ndarray,
    alive: np.ndarray,
    amplitude: float,
    noise_var: float,
    sensing_radius: float,
) -> np.ndarray:
    """M_k = sum_i h_i h_i^T / r (K,2,2) over the live nodes within sensing range of the
    true target, h_i = d(a/||p - eta_i||)/dp (eq. 10 corrected) at the true position p_k.

    The Fisher information of the amplitudes z_i = h(p) + v, v ~ N(0, r), about p
    (Tichavský et al. 1998, eq. 34, additive Gaussian noise), with the expectation over the
    state approximated by its value at the true trajectory. The information in a sensor's
    silence (the target is outside its range) is not counted, so the bound is slightly
    looser than the exact one.
    """
    d = np.linalg.norm(nodes - target[:, None, :], axis=2)
    seeing = alive & (d <= sensing_radius)
    h = amplitude_jacobian(target[:, None, :], nodes, amplitude)  # (K,N,2)
    h = np.where(seeing[..., None], h, 0.0)
    return np.einsum("kni,knj->kij", h, h) / noise_var


def turn_linearisation(
    target: np.ndarray, velocity: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true headings, the headings before reflection and the reflection flips of a
    recorded trajectory, for `move_target`'s motion.

    target, velocity (K,2) are the recorded true states (velocity after reflection).
    Returns heading (K,) = atan2(v_k); pre (K-1,) the heading of step k -> k+1 before the
    reflection, h_k + n_{k+1}; flip (K-1,2) = -1 on an axis reflected in that step, else +1.
    A step that reflects on axis a moves by 2 b_a - 2 p_a - dt v_a instead of dt v_a, so the
    flip is read off the recorded positions.
    """
    heading = np.arctan2(velocity[:, 1], velocity[:, 0])
    straight = target[:-1] + dt * velocity[1:]
    flip = np.where(np.abs(target[1:] - straight) > FLIP_TOLERANCE_M, -1.0, 1.0)
    pre_vel = flip * velocity[1:]
    pre = np.arctan2(pre_vel[:, 1], pre_vel[:, 0])
    return heading, pre, flip


def pcrlb(
    target: np.ndarray,
    velocity: np.ndarray,
    nodes: np.ndarray,
    alive: np.ndarray,
    dt: float,
    speed: float,
    turn_sd: float,
    amplitude: float,
    noise_var: float,
    sensing_radius: float,
    prior_position_sd: float,
    prior_heading_sd: float = np.pi,
) -> np.ndarray:
    """The filtering PCRLB of the target position under the world's true motion: (K,2,2).

    Model (World / `move_target`): parameters phi = [p_0 (2), theta_0, n_1 .. n_{K-1}] with
    priors p_0 ~ N(true p_0, prior_position_sd^2 I), theta_0 ~ N(., prior_heading_sd^2),
    n_j ~ N(0, turn_sd^2) (the turn of step j-1 -> j), the speed known; p_k(phi) follows by
    the exact propagation with reflections. Bound at step k (Van Trees / Tichavský et al.
    1998 for a function of the parameters, expectation over phi approximated at the truth):

        B_k = G_k J_k^-1 G_k^T,   J_k = prior info + sum_{j<=k} G_j^T M_j G_j,
        G_j = dp_j / dphi,        M_j = `measurement_fisher`.

    Evaluated recursively: p_k(phi) is, to first order at the truth, the state of the linear
    system x = (p, h), x_{k+1} = A_k x_k + b_k n_{k+1} with, F = diag(flip_k), h' = h_k + n,
    dp_{k+1} = F (dp_k + dt s (-sin h', cos h') dh'),  dh_{k+1} = det(F) dh'
    (a reflection mirrors the heading: pi - h', -h' or h' + pi). With Gaussian priors the
    covariance of that linear system's Kalman filter is exactly G_k J_k^-1 G_k^T (tested
    against the batch form with finite-difference G in test_evaluation.py). The bound is
    for an estimator that knows the motion model (constant speed, the turn variance, the
    reflections); it does not assume the filter's constant-velocity model.
    """
    k_steps = target.shape[0]
    info_m = measurement_fisher(target, nodes, alive, amplitude, noise_var, sensing_radius)
    _, pre, flip = turn_linearisation(target, velocity, dt)
    cov = np.diag([prior_position_sd**2, prior_position_sd**2, prior_heading_sd**2])
    bounds = np.empty((k_steps, 2, 2))
    for k in range(k_steps):
        if k > 0:
            f = flip[k - 1]
            dv = dt * speed * np.array([-np.sin(pre[k - 1]), np.cos(pre[k - 1])])
            a = np.zeros((3, 3))
            a[0, 0], a[1, 1] = f
            a[:2, 2] = f * dv
            a[2, 2] = f[0] * f[1]
            b = a[:, 2]  # the turn enters exactly like the heading
            cov = a @ cov @ a.T + turn_sd**2 * np.outer(b, b)
        info = np.linalg.inv(cov)
        info[:2, :2] += info_m[k]
        cov = np.linalg.inv(info)
        cov = 0.5 * (cov + cov.T)
        bounds[k] = cov[:2, :2]
    return bounds


def pcrlb_cv(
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
    turn_sd: float = 0.0,
    velocity: np.ndarray | None = None,
) -> np.ndarray:
    """The PCRLB of the state (K,4,4) under the filter's constant-velocity model: a
    secondary diagnostic, not a bound for the world's target (see `pcrlb`). With
    `turn_sd` > 0, W(k) adds the filter's turn noise at the true velocity (K,2) of step k-1.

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
            wk = w
            if turn_sd > 0.0 and velocity is not None:
                wk = w + turn_noise(velocity[k - 1][None], dt, turn_sd)[0]
            info = np.linalg.inv(wk + f @ np.linalg.inv(info) @ f.T)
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


def nees_band(
    samples: float, dim: int = STATE_DIM, confidence: float = 0.95
) -> tuple[float, float]:
    """Two-sided band of the mean of `samples` independent NEES values of a consistent
    filter: chi-square with dim*samples degrees of freedom, divided by samples. `samples`
    may be an effective sample size (`effective_sample_size`), not an integer."""
    if samples <= 0:
        return float("nan"), float("nan")
    tail = (1.0 - confidence) / 2.0
    dof = dim * samples
    return float(chi2.ppf(tail, dof) / samples), float(chi2.ppf(1.0 - tail, dof) / samples)


def effective_sample_size(values: np.ndarray) -> float:
    """M / (1 + 2 sum_l rho_l) of a series (NaNs dropped), rho_l its sample autocorrelation
    at lag l, summed while positive (the initial positive sequence); in [1, M].

    Consecutive NEES values of a tracking filter share most of their error, so the mean of
    M of them varies like the mean of far fewer independent ones.
    """
    x = np.asarray(values, float)
    x = x[np.isfinite(x)]
    m = x.size
    if m < 3:
        return float(max(m, 1))
    x = x - x.mean()
    var = float(np.dot(x, x)) / m
    if var <= 0:
        return float(m)
    spectrum = np.fft.rfft(x, 2 * m)
    acov = np.fft.irfft(spectrum * np.conj(spectrum))[:m] / m
    rho = acov / var
    total = 0.0
    for lag in range(1, m):
        if rho[lag] <= 0:
            break
        total += rho[lag]
    return float(min(max(m / (1.0 + 2.0 * total), 1.0), m))


def step_interval(dim: int = STATE_DIM, confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided interval a single NEES value of a consistent filter falls in with
    probability `confidence`: the chi-square quantiles with dim degrees of freedom."""
    tail = (1.0 - confidence) / 2.0
    return float(chi2.ppf(tail, dim)), float(chi2.ppf(1.0 - tail, dim))


def pooled_mean_interval(
    runs: list[np.ndarray], confidence: float = 0.95, resamples: int = 4000, seed: int = 0
) -> tuple[float, float]:
    """Percentile interval of the pooled mean (all values of all runs over their count) when
    whole runs are resampled with replacement (a seed bootstrap): how far the pooled NEES of
    this many runs moves from one set of seeds to another, whatever the tails of the NEES.
    Values within a run stay together, so their correlation is kept."""
    sums = np.array([float(np.nansum(r)) for r in runs])
    counts = np.array([float(np.isfinite(np.asarray(r, float)).sum()) for r in runs])
    if sums.size == 0 or counts.sum() == 0:
        return float("nan"), float("nan")
    pick = np.random.default_rng(seed).integers(0, sums.size, (resamples, sums.size))
    means = sums[pick].sum(axis=1) / np.maximum(counts[pick].sum(axis=1), 1.0)
    tail = (1.0 - confidence) / 2.0
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))
