"""Constant-velocity target model and the iterated extended information filter.

State x = [px, py, vx, vy]. Measurements are acoustic amplitudes of the node itself and of
its one-hop neighbours (eq. 8-12, corrected: W is the process noise and V the measurement
noise, the Jacobian has d^3).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from mstrack_node.core.linalg import matmul, matvec, outer, symmetrize
from mstrack_node.core.sensing import amplitude, amplitude_jacobian, linearization_variance


def transition_matrix(dt: float) -> np.ndarray:
    """F of the constant-velocity model, eq. (2) with the velocity carried along."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    return f


def process_noise(dt: float, accel_psd: float) -> np.ndarray:
    """W of the white-noise-acceleration model with spectral density `accel_psd` (m^2/s^3)."""
    q = np.zeros((4, 4))
    for i in range(2):
        q[i, i] = dt**3 / 3.0
        q[i, i + 2] = q[i + 2, i] = dt**2 / 2.0
        q[i + 2, i + 2] = dt
    return accel_psd * q


ROTATE_90 = np.array([[0.0, -1.0], [1.0, 0.0]])


def turn_noise(velocity: np.ndarray, velocity_cov: np.ndarray, dt: float, turn_sd: float):
    """Process noise (B,4,4) of a target that turns its velocity by N(0, turn_sd^2) rad per
    step at constant speed, then moves with the new velocity (the world's motion).

    A turn by delta maps v to v cos(delta) + R90 v sin(delta). With M = E[v v^T] = v v^T +
    P_vv over the uncertain velocity, the increment's covariance is E[sin^2] R90 M R90^T +
    Var(cos) M + (E[cos] - 1)^2 P_vv (E[cos] = exp(-s^2/2), E[sin^2] = (1 - exp(-2 s^2))/2,
    E[cos^2] = 1 - E[sin^2]); the position takes dt times the same increment. Beyond the
    paper, whose W (eq. 11) is isotropic.
    """
    mean_cos = np.exp(-0.5 * turn_sd**2)
    mean_sin2 = 0.5 * (1.0 - np.exp(-2.0 * turn_sd**2))
    var_cos = 1.0 - mean_sin2 - mean_cos**2
    second = outer(velocity, velocity) + velocity_cov
    qv = mean_sin2 * matmul(matmul(ROTATE_90, second), ROTATE_90.T)
    qv = qv + var_cos * second + (mean_cos - 1.0) ** 2 * velocity_cov
    q = np.zeros(velocity.shape[:-1] + (4, 4))
    q[..., :2, :2] = dt**2 * qv
    q[..., :2, 2:] = q[..., 2:, :2] = dt * qv
    q[..., 2:, 2:] = qv
    return q


def predict(
    mean: np.ndarray,
    cov: np.ndarray,
    dt: float,
    accel_psd: float,
    field: tuple[float, float, float, float] | None = None,
    turn_sd: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Time update mu(k|k-1) = F mu, P(k|k-1) = F P F^T + W (eq. 11 with velocity).

    W is the white-noise acceleration of `accel_psd`, plus with `turn_sd` > 0 the noise of a
    turning constant-speed target (`turn_noise`). With `field`, the target cannot leave the
    field box: the prediction is reflected at its walls (`reflect_at_field`).
    """
    f = transition_matrix(dt)
    mean_p = matvec(f, mean)
    cov_p = matmul(matmul(f, cov), f.T) + process_noise(dt, accel_psd)
    if turn_sd > 0.0:
        cov_p = cov_p + turn_noise(mean[..., 2:], cov[..., 2:, 2:], dt, turn_sd)
    if field is not None:
        mean_p, cov_p = reflect_at_field(mean_p, cov_p, field)
    return mean_p, symmetrize(cov_p)


def reflect_at_field(
    mean: np.ndarray, cov: np.ndarray, field: tuple[float, float, float, float]
) -> tuple[np.ndarray, np.ndarray]:
    """Moments of the predicted state after the reflecting walls of the field box.

    The target's true motion mirrors a position beyond a border back inside and reverses
    the velocity normal to it. For the predicted Gaussian N(mean, cov) (B,4) that map is
    applied exactly to the part beyond each border in turn and the result moment-matched:
    a prediction straddling a border becomes the mixture of "not yet there" and "bounced",
    whose normal velocity spreads over both signs. Beyond the paper (eq. 11 has no walls).
    """
    mean, cov = mean.copy(), symmetrize(cov)
    # rows more than 10 sd from every wall are left as they are: the mass beyond (< 1e-23)
    # is below double precision; every choice is per row, so a row's result is its own alone
    sd = np.sqrt(np.maximum(np.stack([cov[:, 0, 0], cov[:, 1, 1]], axis=1), 1e-300))
    gap = np.minimum(mean[:, :2] - np.asarray(field[:2]), np.asarray(field[2:]) - mean[:, :2])
    near = np.flatnonzero(np.any(gap / sd < 10.0, axis=1))
    if near.size == 0:
        return mean, cov
    m, c = mean[near], cov[near]
    for axis in range(2):
        for bound, upper in ((field[axis], False), (field[axis + 2], True)):
            sd, alpha, pdf, p = _beyond(m, c, axis, bound, upper)
            rows = np.flatnonzero((p > 0.0) | (pdf > 0.0))
            if rows.size:
                tails = (sd[rows], alpha[rows], pdf[rows], p[rows])
                m[rows], c[rows] = _reflect_beyond(m[rows], c[rows], axis, bound, upper, tails)
    mean[near], cov[near] = m, c
    return mean, cov


def _beyond(
    mean: np.ndarray, cov: np.ndarray, axis: int, bound: float, upper: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """sd of the coordinate, alpha = (bound - mean) / sd, the normal pdf at alpha and the
    probability beyond the border."""
    sd = np.sqrt(np.maximum(cov[:, axis, axis], 1e-300))
    alpha = (bound - mean[:, axis]) / sd
    pdf = np.exp(-0.5 * alpha**2) / np.sqrt(2.0 * np.pi)
    return sd, alpha, pdf, ndtr(-alpha) if upper else ndtr(alpha)


def _reflect_beyond(
    mean: np.ndarray,
    cov: np.ndarray,
    axis: int,
    bound: float,
    upper: bool,
    tails: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray]:
    """Exact first two moments of y = x inside, y = S x + c beyond one border (x ~ N);
    `tails` is what `_beyond` gives for these rows."""
    sd, alpha, pdf, p = tails
    if upper:  # beyond: u > bound
        m1 = sd * pdf  # E[(u - m_u) 1_beyond]
        m2 = sd**2 * (p + alpha * pdf)  # E[(u - m_u)^2 1_beyond]
    else:  # beyond: u < bound
        m1 = -sd * pdf
        m2 = sd**2 * (p - alpha * pdf)
    gain = cov[:, :, axis] / sd[:, None] ** 2  # regression of the state on u (B,4)
    rest = cov - sd[:, None, None] ** 2 * outer(gain, gain)
    # centred moments of x over the part beyond: E[e 1], E[e e^T 1] with e = x - mean
    first = gain * m1[:, None]
    second = p[:, None, None] * rest + m2[:, None, None] * outer(gain, gain)
    flip = np.ones(4)
    flip[axis] = flip[axis + 2] = -1.0
    shift = np.zeros_like(mean)  # beyond: y - mean = S e + shift (S mean + c - mean)
    shift[:, axis] = 2.0 * (bound - mean[:, axis])
    shift[:, axis + 2] = -2.0 * mean[:, axis + 2]
    sf = flip * first
    # y - mean: e inside, S e + shift beyond
    mu = sf + p[:, None] * shift - first  # E[y - mean] (the inside part's E[e 1] = -first)
    full = cov - second  # E[e e^T 1_inside]
    reflected = (
        second * flip[:, None] * flip[None, :]
        + outer(sf, shift)
        + outer(shift, sf)
        + p[:, None, None] * outer(shift, shift)
    )
    new_cov = full + reflected - outer(mu, mu)
    return mean + mu, symmetrize(new_cov)


def information_update(
    mean: np.ndarray,
    cov: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    a: float,
    iterations: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """Iterated EKF measurement update in information form (eq. 12 written as
    P+^-1 = P-^-1 + sum_j H_j^T H_j / r_j, relinearised `iterations` times).

    mean (B,4), cov (B,4,4) are the prediction; sensors (B,M,2), z, noise_var, use (B,M)
    hold the measurements, `use` masks the padding. Nodes with no measurement keep the prior.
    """
    prior_info = np.linalg.inv(cov)
    x = mean.copy()
    info = prior_info
    m_count = sensors.shape[1]
    spread = cov[:, None, :2, :2]  # the prior first, then the current posterior (IPLF-like)
    for _ in range(max(1, iterations)):
        pos = x[:, None, :2]
        h = amplitude_jacobian(pos, sensors, a)  # (B,M,2)
        r_eff = noise_var + linearization_variance(pos, sensors, spread, a)
        weight = np.where(use, 1.0 / np.where(use, r_eff, 1.0), 0.0)
        resid = np.where(use, z - amplitude(pos, sensors, a), 0.0)
        info_pos = np.zeros((x.shape[0], 2, 2))
        grad_pos = np.zeros((x.shape[0], 2))
        for m in range(m_count):  # fixed order: results do not depend on the batch
            w = weight[:, m]
            info_pos = info_pos + w[:, None, None] * outer(h[:, m], h[:, m])
            grad_pos = grad_pos + (w * resid[:, m])[:, None] * h[:, m]
        info = prior_info.copy()
        info[:, :2, :2] += info_pos
        # Gauss-Newton step of the MAP problem: info dx = H^T R^-1 resid - P^-1 (x - mean)
        rhs = -matvec(prior_info, x - mean)
        rhs[:, :2] += grad_pos
        x = x + np.linalg.solve(info, rhs[..., None])[..., 0]
        cov_new = symmetrize(np.linalg.inv(info))
        spread = cov_new[:, None, :2, :2]
    return x, cov_new


def grid_initial_estimate(
    centre: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    detected: np.ndarray,
    present: np.ndarray,
    a: float,
    sensing_radius: float,
    speed_sd: float,
    cells: int = 33,
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior moments of the target position on a grid around `centre` (B,2).

    Beyond the paper, which does not say how a track starts. Uniform prior on the square of
    half-width `sensing_radius`; each detecting sensor contributes its Gaussian amplitude
    likelihood and a hard sensing-range limit, each present but silent sensor rules out its
    sensing disc. Velocity starts at zero with standard deviation `speed_sd`.
    """
    offsets = np.linspace(-sensing_radius, sensing_radius, cells)
    gx, gy = np.meshgrid(offsets, offsets, indexing="ij")
    grid = centre[:, None, :] + np.stack([gx.ravel(), gy.ravel()], axis=-1)[None]  # (B,G,2)
    loglik = np.zeros(grid.shape[:2])
    # The same with every range limit widened by half a cell diagonal: used where the ranges
    # leave a sliver thinner than a cell that no grid point hits (all of loglik is -inf).
    relaxed = np.zeros(grid.shape[:2])
    slack = (offsets[1] - offsets[0]) / np.sqrt(2.0)
    for m in range(sensors.shape[1]):
        e = grid - sensors[:, m, None, :]
        d = np.sqrt((e * e).sum(axis=-1))
        inside = d <= sensing_radius
        det_m = (detected[:, m] & present[:, m])[:, None]
        silent_m = (~detected[:, m] & present[:, m])[:, None]
        r = np.where(present[:, m], noise_var[:, m], 1.0)[:, None]
        term = -0.5 * (z[:, m, None] - a / np.maximum(d, 0.5)) ** 2 / r
        loglik = loglik + np.where(det_m, np.where(inside, term, -np.inf), 0.0)
        loglik = loglik + np.where(silent_m & inside, -np.inf, 0.0)
        near = d <= sensing_radius + slack
        relaxed = relaxed + np.where(det_m, np.where(near, term, -np.inf), 0.0)
        relaxed = relaxed + np.where(silent_m & (d < sensing_radius - slack), -np.inf, 0.0)
    loglik = np.where(np.isfinite(np.max(loglik, axis=1, keepdims=True)), loglik, relaxed)
    best = np.max(loglik, axis=1, keepdims=True)
    best = np.where(np.isfinite(best), best, 0.0)
    w = np.exp(loglik - best)
    total = w.sum(axis=1, keepdims=True)
    # ranges that contradict each other even so: a uniform posterior over the square
    w = np.where(total > 0, w / np.where(total > 0, total, 1.0), 1.0 / w.shape[1])
    mean_pos = (w[..., None] * grid).sum(axis=1)
    dev = grid - mean_pos[:, None, :]
    cell = offsets[1] - offsets[0]
    cov_pos = (w[..., None, None] * outer(dev, dev)).sum(axis=1) + np.eye(2) * cell**2 / 12.0
    mean = np.zeros((centre.shape[0], 4))
    mean[:, :2] = mean_pos
    cov = np.zeros((centre.shape[0], 4, 4))
    cov[:, :2, :2] = cov_pos
    cov[:, 2, 2] = cov[:, 3, 3] = speed_sd**2
    return mean, cov
