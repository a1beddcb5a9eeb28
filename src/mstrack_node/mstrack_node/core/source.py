"""Tracking an emission source from density measurements (paper Section IV).

The node's density field estimate is parametric: the plume of a source at s moving with
velocity v that has emitted `rate` per second for the last M steps, each emission a puff
that spreads by the diffusion model of eq. (22) (and drifts with the wind):

    rho_hat(q; s, v) = sum_{m=0}^{M-1} rate dt G(q - c_m, var_m),
    c_m = s - m dt (v - w),  var_m = 2 sigma m dt + dq^2 / 6,
    G(e, var) = exp(-|e|^2 / (2 var)) / (2 pi var),

G being the exact solution of eq. (22) for an instantaneous release (the limit of the
scheme of eq. 23) and dq^2/6 the spread of the world's bilinear deposit on its grid. The
prediction rho_hat(q, k|k-1) is this field at the predicted state mu(k|k-1) of the
constant-velocity model; the correction is an iterated extended Kalman update of the state
[s, v] with the own and neighbours' density measurements: a Kalman-like correction of a
low-dimensional source model, in place of the paper's correction of the field itself, which
lets a node hand its estimate off as mean and covariance (the report row), not as a grid.
Departures: the plume of the last M steps only (older mass is spread out and weak near
the source), a straight back-trajectory, free space (borders and obstacles reflect the real
plume; measurements carry a model-error variance (rel_error * rho_hat)^2 for that).

The newest puff is the narrowest and highest, so rho_hat is largest at s itself: the source
estimate, where the estimated density is highest, is the mean's position.

Tracking quality (eq. 24-26): Q(eta) = int_{s_i} rho_hat(q, k|k-1) Q(eta, q) dq /
int_{s_i} rho_hat dq, with Q(eta, q) = -det P_pos / det P-_pos of a source at q (eq. 13)
given the predicted position information A = (P-_pos)^-1, the neighbours' and the node's
own measurement information h h^T / r, h = d rho(eta; q, v) / d q. The divisions by the
total density and by det P-_pos are constants of the step: they leave the maximiser of
eq. (24) alone and give Q a unit scale (-1 without measurements) next to alpha U and
beta C. The integral is a sum over a
quadrature grid of the node's sensing disc at its current position (eq. 26: s_i(k)).
Departure: rho_hat in eq. (24) is the gas of the last FRESH_PUFFS steps only: in a closed
field nothing decays, and the long trail the source leaves behind would otherwise hold most
of the weight and draw the nodes away from the source, which is not where the old gas is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # not scipy.stats: it costs a sensor process ~25 MB

from mstrack_node.core.linalg import det2, inv2, matvec, outer, symmetrize


@dataclass(frozen=True)
class PlumeModel:
    """What a node knows of the plume: emission rate, diffusion, wind, grid step, dt."""

    rate: float
    diffusion: float
    dt: float
    cell: float
    wind: tuple[float, float] = (0.0, 0.0)
    puffs: int = 30
    rel_error: float = 0.2
    emitted: int = 1_000_000_000  # steps the source has emitted so far (puffs beyond: none)


def _puffs(state: np.ndarray, model: PlumeModel, puffs: int) -> tuple[np.ndarray, np.ndarray]:
    """Puff centres (...,M,2) and variances (M,) of the model plume of states (...,4)."""
    m = np.arange(puffs, dtype=float)
    drift = state[..., None, 2:4] - np.asarray(model.wind)
    centres = state[..., None, :2] - (m * model.dt)[:, None] * drift
    var = 2.0 * model.diffusion * m * model.dt + model.cell**2 / 6.0
    return centres, var


def _emitted(model: PlumeModel, count: int) -> np.ndarray:
    """1 for the puffs the source has emitted, 0 for those before the leak began."""
    return (np.arange(count) < model.emitted).astype(float)


def density(points: np.ndarray, state: np.ndarray, model: PlumeModel, puffs: int | None = None):
    """rho_hat at points (...,P,2) for states (...,4): (...,P) (module docstring)."""
    count = model.puffs if puffs is None else puffs
    centres, var = _puffs(state, model, count)
    e = points[..., :, None, :] - centres[..., None, :, :]  # (...,P,M,2)
    g = _emitted(model, count) * np.exp(-(e * e).sum(axis=-1) / (2.0 * var)) / (2.0 * np.pi * var)
    total = np.zeros(points.shape[:-1])
    for m in range(count):  # fixed order: results do not depend on the batch
        total = total + g[..., m]
    return model.rate * model.dt * total


def density_jacobian(
    points: np.ndarray, state: np.ndarray, model: PlumeModel, puffs: int | None = None
) -> np.ndarray:
    """d rho_hat / d [s, v] at points (...,P,2): (...,P,4)."""
    count = model.puffs if puffs is None else puffs
    centres, var = _puffs(state, model, count)
    e = points[..., :, None, :] - centres[..., None, :, :]
    g = _emitted(model, count) * np.exp(-(e * e).sum(axis=-1) / (2.0 * var)) / (2.0 * np.pi * var)
    ds = g[..., None] * e / var[:, None]  # d/dc of G(q - c) = G e / var; dc/ds = I
    lag = -(np.arange(count) * model.dt)[:, None]  # dc/dv = -m dt I
    out = np.zeros(points.shape[:-1] + (4,))
    for m in range(count):
        out[..., :2] = out[..., :2] + ds[..., m, :]
        out[..., 2:] = out[..., 2:] + lag[m] * ds[..., m, :]
    return model.rate * model.dt * out


def source_gradient_and_sensor_derivative(
    sensors: np.ndarray, source: np.ndarray, velocity: np.ndarray, model: PlumeModel, puffs: int
) -> tuple[np.ndarray, np.ndarray]:
    """h = d rho(eta; q, v) / d q and dh / d eta for sensors eta (...,2) and sources q (...,2).

    Returns h (...,2) and the symmetric dh/deta (...,2,2)."""
    m = np.arange(puffs, dtype=float)
    drift = velocity[..., None, :] - np.asarray(model.wind)
    centres = source[..., None, :] - (m * model.dt)[:, None] * drift
    var = 2.0 * model.diffusion * m * model.dt + model.cell**2 / 6.0
    e = sensors[..., None, :] - centres  # (...,M,2)
    g = _emitted(model, puffs) * np.exp(-(e * e).sum(axis=-1) / (2.0 * var)) / (2.0 * np.pi * var)
    h = np.zeros(sensors.shape)
    dh = np.zeros(sensors.shape + (2,))
    eye = np.eye(2)
    for k in range(puffs):
        gk = (g[..., k] / var[k])[..., None]
        ek = e[..., k, :]
        h = h + gk * ek
        dh = dh + gk[..., None] * (eye - outer(ek, ek) / var[k])
    scale = model.rate * model.dt
    return scale * h, scale * dh


FRESH_PUFFS = 3  # the gas that weights eq. (24): the emission of the last 3 steps
GRID_CELLS = 15  # per axis, of the position grid of source_update
GRID_HALF_WIDTH = (3.0, 12.0)  # m: the position grid spans +-3 sd of the prediction, within these
VELOCITY_CELLS = 5  # per axis, of the velocity grid
VELOCITY_HALF_WIDTH = (0.5, 2.0)  # m/s: the velocity grid spans +-2 sd, within these


def _grid_moments(
    mean: np.ndarray,
    info: np.ndarray,
    centre: np.ndarray,
    half: np.ndarray,
    half_v: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    model: PlumeModel,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Posterior over the grid centre (B,4) +- (half, half, half_v, half_v): its mean, its
    covariance (with the grid's quantisation variance) and its most probable state."""
    b = mean.shape[0]
    u = np.linspace(-1.0, 1.0, GRID_CELLS)
    gx, gy = np.meshgrid(u, u, indexing="ij")
    unit_p = np.stack([gx.ravel(), gy.ravel()], axis=-1)  # (P,2)
    uv = np.linspace(-1.0, 1.0, VELOCITY_CELLS)
    vx, vy = np.meshgrid(uv, uv, indexing="ij")
    unit_v = np.stack([vx.ravel(), vy.ravel()], axis=-1)  # (V,2)
    pos = centre[:, None, None, :2] + half[:, None, None, None] * unit_p[None, :, None, :]
    vel = centre[:, None, None, 2:] + half_v[:, None, None, None] * unit_v[None, None, :, :]
    states = np.concatenate(np.broadcast_arrays(pos, vel), axis=-1).reshape(b, -1, 4)
    pred = density(sensors[:, None, :, :], states, model)  # (B,G,M)
    # model error relative to the larger of measured and predicted density, so that a
    # reading near zero does not make the likelihood arbitrarily sharp
    r = (
        noise_var[:, None, :]
        + (model.rel_error * np.maximum(np.maximum(z[:, None, :], pred), 0.0)) ** 2
    )
    e2 = np.where(use[:, None, :], (z[:, None, :] - pred) ** 2 / r + np.log(r), 0.0)
    logpost = np.zeros(states.shape[:2])
    for m in range(sensors.shape[1]):  # fixed order
        logpost = logpost - 0.5 * e2[..., m]
    d = states - mean[:, None, :]
    logpost = logpost - 0.5 * (d * matvec(info[:, None], d)).sum(axis=-1)
    w = np.exp(logpost - logpost.max(axis=1, keepdims=True))
    w = w / w.sum(axis=1, keepdims=True)
    mu = (w[..., None] * states).sum(axis=1)
    d = states - mu[:, None, :]
    c = (w[..., None, None] * outer(d, d)).sum(axis=1)
    quant = np.stack(
        [(2.0 * half / (GRID_CELLS - 1)) ** 2 / 12.0] * 2
        + [(2.0 * half_v / (VELOCITY_CELLS - 1)) ** 2 / 12.0] * 2,
        axis=-1,
    )
    best = states[np.arange(b), np.argmax(logpost, axis=1)]
    return mu, c + quant[:, :, None] * np.eye(4), best


def source_update(
    mean: np.ndarray,
    cov: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    model: PlumeModel,
) -> tuple[np.ndarray, np.ndarray]:
    """Correct predicted source states (B,4) with density measurements: the Bayesian
    correction (what eq. 12 linearises) of the prior N(mean, cov) by the likelihood of every
    measurement under rho_hat, on a point-mass grid, because the density is far from linear
    in the source state and its likelihood is sharp. A coarse grid around the prediction
    (positions GRID_CELLS^2 over +-3 sd, velocities VELOCITY_CELLS^2 over +-2 sd: the
    plume's trail depends on the velocity, so the two are scored jointly) finds the most
    probable state; a fine grid of two coarse cells around it gives the posterior mean and
    covariance (with each spacing's quantisation variance, spacing^2 / 12).

    sensors (B,M,2), z, noise_var, use (B,M). Each measurement's variance is its noise
    variance plus (rel_error * max(z, rho_hat))^2, the model error (module docstring)."""
    info = np.linalg.inv(cov)
    sd = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
    half = np.clip(3.0 * sd, *GRID_HALF_WIDTH)
    half_v = np.clip(2.0 * np.sqrt(np.maximum(cov[:, 2, 2], cov[:, 3, 3])), *VELOCITY_HALF_WIDTH)
    args = (sensors, z, noise_var, use, model)
    _, _, best = _grid_moments(mean, info, mean, half, half_v, *args)
    fine = 2.0 / (GRID_CELLS - 1)
    fine_v = 2.0 / (VELOCITY_CELLS - 1)
    mu, c, _ = _grid_moments(mean, info, best, half * fine * 2.0, half_v * fine_v * 2.0, *args)
    return mu, symmetrize(c)


def source_residual_outlier(
    mean: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    model: PlumeModel,
    prob: float = 0.999,
) -> np.ndarray:
    """Whether the measurements (B,M) contradict the estimates (B,4): their normalised
    residuals under rho_hat, sum_j (z_j - rho_j)^2 / r_j, exceed the `prob` quantile of the
    chi-square distribution with one degree of freedom per measurement (the source has left
    the grid of source_update, e.g. a track that fell into the old trail)."""
    pred = density(sensors, mean, model)
    r = noise_var + (model.rel_error * np.maximum(np.maximum(z, pred), 0.0)) ** 2
    e2 = np.where(use, (z - pred) ** 2 / r, 0.0)
    total = np.zeros(mean.shape[0])
    for m in range(sensors.shape[1]):  # fixed order
        total = total + e2[:, m]
    count = use.sum(axis=1)
    return total > np.where(count > 0, chdtri(np.maximum(count, 1), 1.0 - prob), np.inf)


def source_initial_estimate(
    centre: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    present: np.ndarray,
    model: PlumeModel,
    radius: float,
    speed_sd: float,
    cells: int = 25,
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior moments of a still source's position on a grid around `centre` (B,2)
    given the density measurements of the present sensors (B,M); beyond the paper, which
    does not say how a track starts. Velocity starts at zero with sd `speed_sd`."""
    offsets = np.linspace(-radius, radius, cells)
    gx, gy = np.meshgrid(offsets, offsets, indexing="ij")
    grid = centre[:, None, :] + np.stack([gx.ravel(), gy.ravel()], axis=-1)[None]  # (B,G,2)
    states = np.concatenate([grid, np.zeros(grid.shape)], axis=-1)  # (B,G,4)
    pred = density(sensors[:, None, :, :], states, model)  # (B,G,M)
    r = noise_var[:, None, :] + (model.rel_error * pred) ** 2
    e2 = np.where(present[:, None, :], (z[:, None, :] - pred) ** 2 / r + np.log(r), 0.0)
    loglik = np.zeros(grid.shape[:2])
    for m in range(sensors.shape[1]):
        loglik = loglik - 0.5 * e2[..., m]
    w = np.exp(loglik - loglik.max(axis=1, keepdims=True))
    w = w / w.sum(axis=1, keepdims=True)
    mu = (w[..., None] * grid).sum(axis=1)
    d = grid - mu[:, None, :]
    cpos = (w[..., None, None] * outer(d, d)).sum(axis=1)
    cpos = cpos + (model.cell**2 / 4.0 + (offsets[1] - offsets[0]) ** 2 / 12.0) * np.eye(2)
    mean = np.concatenate([mu, np.zeros_like(mu)], axis=1)
    cov = np.zeros((centre.shape[0], 4, 4))
    cov[:, :2, :2] = cpos
    cov[:, 2, 2] = cov[:, 3, 3] = speed_sd**2
    return mean, cov


def quadrature(centre: np.ndarray, radius: float, per_axis: int = 7) -> np.ndarray:
    """Quadrature points (B,Q,2) of the sensing disc of radius `radius` around centre (B,2):
    a square grid of per_axis^2 points clipped to the disc, equal weights."""
    off = np.linspace(-radius, radius, per_axis)
    gx, gy = np.meshgrid(off, off, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    pts = pts[(pts * pts).sum(axis=1) <= radius**2 * (1 + 1e-9)]
    return centre[:, None, :] + pts[None]


@dataclass(frozen=True)
class SourceQualityProblem:
    """Eq. (24)-(26) for a batch of B moving nodes."""

    quad: np.ndarray  # (B,Q,2) quadrature points of s_i(k)
    weight: np.ndarray  # (B,Q) rho_hat(q, k|k-1) / sum, the normalised density weights
    base_info: np.ndarray  # (B,Q,2,2) predicted position information + neighbours' h h^T/r
    velocity: np.ndarray  # (B,2) predicted source velocity
    own_var: np.ndarray  # (B,) own measurement variance
    model: PlumeModel
    prior_det: np.ndarray  # (B,) det of the predicted position covariance: Q's unit
    puffs: int = 10


def source_quality_problem(
    own: np.ndarray,
    pred_mean: np.ndarray,
    pred_cov_pos: np.ndarray,
    nbr: np.ndarray,
    nbr_var: np.ndarray,
    nbr_mask: np.ndarray,
    own_var: np.ndarray,
    sensing_radius: float,
    model: PlumeModel,
    puffs: int = 10,
) -> SourceQualityProblem:
    """Assemble eq. (24)-(26) for nodes at own (B,2) with predicted source mean (B,4)."""
    quad = quadrature(own, sensing_radius)
    rho = density(quad, pred_mean, model, FRESH_PUFFS)  # (B,Q): the gas of the last steps only
    total = np.zeros(own.shape[0])
    for q in range(quad.shape[1]):
        total = total + rho[:, q]
    weight = rho / np.maximum(total, 1e-300)[:, None]
    vel = np.broadcast_to(pred_mean[:, None, 2:4], quad.shape)
    info = np.broadcast_to(inv2(pred_cov_pos)[:, None], quad.shape + (2,)).copy()
    for j in range(nbr.shape[1]):
        h, _ = source_gradient_and_sensor_derivative(
            np.broadcast_to(nbr[:, None, j, :], quad.shape), quad, vel, model, puffs
        )
        w = np.where(nbr_mask[:, j], 1.0 / nbr_var[:, j], 0.0)
        info = info + w[:, None, None, None] * outer(h, h)
    return SourceQualityProblem(
        quad, weight, info, pred_mean[:, 2:4], own_var, model, det2(pred_cov_pos), puffs
    )


def _own_terms(p: SourceQualityProblem, cand: np.ndarray):
    shape = cand.shape[:2] + p.quad.shape[1:2]
    sensors = np.broadcast_to(cand[:, :, None, :], shape + (2,))
    sources = np.broadcast_to(p.quad[:, None], shape + (2,))
    vel = np.broadcast_to(p.velocity[:, None, None, :], shape + (2,))
    h, dh = source_gradient_and_sensor_derivative(sensors, sources, vel, p.model, p.puffs)
    r = p.own_var[:, None, None]
    m = p.base_info[:, None] + outer(h, h) / r[..., None, None]
    return h, dh, m, r


def source_quality(p: SourceQualityProblem, cand: np.ndarray) -> np.ndarray:
    """Q of eq. (24) (normalised, module docstring) at candidate positions (B,C,2) -> (B,C)."""
    _, _, m, _ = _own_terms(p, cand)
    q_point = -1.0 / (det2(m) * p.prior_det[:, None, None])  # eq. (13): -det P_pos / det P-
    total = np.zeros(cand.shape[:2])
    for q in range(p.quad.shape[1]):  # eq. (24)/(26): density-weighted sum over s_i(k)
        total = total + p.weight[:, None, q] * q_point[..., q]
    return total


def source_quality_gradient(p: SourceQualityProblem, cand: np.ndarray) -> np.ndarray:
    """dQ/deta_i of eq. (25)-(26): sum_q w_q 2 (M^-1 h)^T dh/deta / (r det M); (B,C,2)."""
    h, dh, m, r = _own_terms(p, cand)
    m_inv_h = matvec(inv2(m), h)
    coef = 2.0 / (r * det2(m) * p.prior_det[:, None, None])
    g = coef[..., None] * matvec(dh, m_inv_h)  # dh symmetric
    total = np.zeros(cand.shape)
    for q in range(p.quad.shape[1]):
        total = total + p.weight[:, None, q, None] * g[..., q, :]
    return total
