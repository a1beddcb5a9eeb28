"""Tracking an emission source from density measurements (paper Section IV).

The node's density field estimate is parametric: the plume of a source at s moving with
velocity v that has emitted `rate` per second for the last M steps, each emission a puff
that spreads by the diffusion model of eq. (22) (and drifts with the wind):

    rho_hat(q; s, v) = sum_{m=0}^{M-1} rate dt G(q - c_m, var_m),
    c_m = s - m dt (v - w),  var_m = 2 sigma m dt + dq^2 / 6,
    G(e, var) = exp(-|e|^2 / (2 var)) / (2 pi var),

G being the exact solution of eq. (22) for an instantaneous release (the limit of the
scheme of eq. 23) and dq^2/6 the spread of the world's bilinear deposit on its grid. The
prediction rho_hat(q, k|k-1) is this field at the predicted state of the constant-velocity
model; the correction weighs particles of the state [s, v] by the likelihood of the own and
neighbours' density measurements (`source_update`): a Bayesian correction of a
low-dimensional source model, in place of the paper's correction of the field itself,
which lets a node hand its estimate off as mean and covariance (the report row), not as a
grid, while the particles, which can hold several hypotheses, stay in the node. Beyond the
paper, a node keeps a share of its prior near a neighbour's track that contradicts its own
(`mix_in_hypothesis`): its particles otherwise all lie on its own side, and the two tracks
never meet. Also beyond it, the state's motion model is a pair (`predict_particles`): the
constant-velocity model of eq. (11) and a still source, between which a hypothesis switches
with probability `still_switch` a step; with eq. (11) alone no hypothesis of a source that
stands stays still. And the covariance of the estimate holds the resolution of the particles
near it (`particle_resolution_variance`), which a mode of a few heavy particles lacks.
Departures: the plume of the last M steps only (older mass is spread out and weak near
the source), a straight back-trajectory, free space (borders and obstacles reflect the real
plume; measurements carry a model-error variance (rel_error * rho_hat)^2 for that).

The newest puff is the narrowest and highest, so rho_hat is largest at s itself: the source
estimate, where the estimated density is highest, is the estimate's position (the mean of
the posterior's main mode, `mode_moments`).

Tracking quality (eq. 24-26): Q(eta) = int_{s_i} rho_hat(q, k|k-1) Q(eta, q) dq /
int_{s_i} rho_hat dq, with Q(eta, q) "the tracking quality measure at point q defined in
Section IIIA" (the paper: each point q a special point target): -det P_pos / det P-_pos of
a point target at q (eq. 13) given the predicted position information A = (P-_pos)^-1 and
the information h h^T / r of the own and the neighbours' measurements, h the Section III
sensing model's Jacobian (eq. 10 corrected) with amplitude `quality_amplitude`, r the
density-noise variance. This is what draws the nodes "toward the region with higher
density": a point's quality grows as a node comes near it, and the points are weighted by
the density. (Before, h was the derivative of the density reading with respect to the
source position; its Q is highest on the plume's flanks, and measured on
config/source_obstacles.yaml active nodes stayed a median 13 m from their estimate.)
The divisions by the total density and by det P-_pos are constants of the step: they
leave the maximiser of eq. (24) alone and give Q a unit scale (-1 without measurements)
next to alpha U and beta C. The integral is a sum over a quadrature grid of the node's
sensing disc at its current position (eq. 26: s_i(k)).
Beyond the paper, Q gains information_weight times `information_gain`, the information a
reading at the candidate position would give on the node's hypotheses of the source: where
the posterior holds several (a ring around a node the source has just left), eq. (24) sees
every direction alike.
Departure: rho_hat in eq. (24) is the gas of the last FRESH_PUFFS steps only: in a closed
field nothing decays, and the long trail the source leaves behind would otherwise hold most
of the weight and draw the nodes away from the source, which is not where the old gas is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # not scipy.stats: it costs a sensor process ~25 MB

from mstrack_node.core.estimation import process_noise
from mstrack_node.core.linalg import det2, inv2, matvec, outer, symmetrize
from mstrack_node.core.sensing import amplitude_jacobian, amplitude_jacobian_sensor_derivative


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


FRESH_PUFFS = 3  # the gas that weights eq. (24): the emission of the last 3 steps
PARTICLE_STREAM = 0x50F7  # first word of every particle generator's seed
PARTICLE_JITTER = np.array([0.1, 0.1, 0.05, 0.05])  # sd (m, m/s) added to resampled copies
RESAMPLE_BELOW_ESS = 0.5  # resample when the effective sample size falls below this * N


def particle_generators(ids: np.ndarray, step: int) -> list[np.random.Generator]:
    """One random generator per node, fixed by (node id, step): a node draws the same
    numbers in a batch of one (the rclpy node) and in the batch of all (the simulator)."""
    return [np.random.default_rng([PARTICLE_STREAM, int(i), int(step)]) for i in ids]


def _normals(rngs: list[np.random.Generator], shape: tuple[int, ...]) -> np.ndarray:
    return np.stack([g.standard_normal(shape) for g in rngs]) if rngs else np.zeros((0, *shape))


def sample_particles(
    mean: np.ndarray, cov: np.ndarray, count: int, rngs: list[np.random.Generator]
) -> np.ndarray:
    """`count` equally weighted particles (B,N,4) drawn from N(mean (B,4), cov (B,4,4))."""
    chol = np.linalg.cholesky(symmetrize(cov) + 1e-9 * np.eye(4))
    return mean[:, None, :] + np.einsum("bij,bnj->bni", chol, _normals(rngs, (count, 4)))


def reflect_particles(particles: np.ndarray, field: tuple[float, float, float, float]):
    """Particles beyond a field border mirrored back inside with the normal velocity
    reversed, as the world moves the target (what `reflect_at_field` does to moments)."""
    out = particles.copy()
    for axis in range(2):
        lo, hi = field[axis], field[axis + 2]
        x, v = out[..., axis], out[..., axis + 2]
        below, above = x < lo, x > hi
        x = np.where(below, 2.0 * lo - x, np.where(above, 2.0 * hi - x, x))
        out[..., axis] = np.clip(x, lo, hi)
        out[..., axis + 2] = np.where(below | above, -v, v)
    return out


def is_still(particles: np.ndarray) -> np.ndarray:
    """Which particles (...,4) are of the still model: velocity exactly zero (...)."""
    return (particles[..., 2] == 0.0) & (particles[..., 3] == 0.0)


def make_still(particles: np.ndarray, share: float) -> np.ndarray:
    """Particles (B,N,4) whose first round(share N) have the still model (velocity 0):
    a new track's prior over the two models (`predict_particles`)."""
    out = particles.copy()
    out[:, : int(round(share * particles.shape[1])), 2:] = 0.0
    return out


def predict_particles(
    particles: np.ndarray,
    dt: float,
    accel_psd: float,
    turn_sd: float,
    field: tuple[float, float, float, float],
    rngs: list[np.random.Generator],
    switch_prob: float = 0.0,
    start_speed_sd: float = 0.0,
) -> np.ndarray:
    """Sampled time update of particles (B,N,4), the model `predict` takes the moments of
    (eq. 11): the velocity turns by N(0, turn_sd^2) rad, the source moves dt with it, and the
    white-noise acceleration of `accel_psd` adds N(0, W); then the field walls reflect.

    With switch_prob > 0, beyond the paper, a second model: a still source (particles of
    velocity exactly 0, `is_still`), which stays where it is. Each step a particle changes
    model with probability switch_prob (a jump-Markov pair, the sampled form of interacting
    multiple models): a still one starts with velocity N(0, start_speed_sd^2), a moving
    one stops where the constant-velocity step took it. Without it, W spreads the velocity
    of every hypothesis by accel_psd dt a step, and a still source has no hypothesis that
    stays still (measured: a standing source's track speeding up to 1-3 m/s and drifting)."""
    n = particles.shape[1]
    turn = turn_sd * _normals(rngs, (n,))
    c, s_ = np.cos(turn), np.sin(turn)
    v = particles[..., 2:]
    turned = np.stack([c * v[..., 0] - s_ * v[..., 1], s_ * v[..., 0] + c * v[..., 1]], -1)
    chol = np.linalg.cholesky(process_noise(dt, accel_psd) + 1e-12 * np.eye(4))
    noise = _normals(rngs, (n, 4)) @ chol.T
    moved = np.concatenate([particles[..., :2] + dt * turned, turned], axis=-1) + noise
    if switch_prob > 0.0:
        still = is_still(particles)
        uniform = np.stack([g.random(n) for g in rngs]) if rngs else np.ones(still.shape)
        switch = uniform < switch_prob
        start = start_speed_sd * _normals(rngs, (n, 2))
        stays = still & ~switch
        moved[stays] = particles[stays]
        starts = still & switch
        moved[starts] = np.concatenate([particles[starts][:, :2], start[starts]], axis=-1)
        moved[~still & switch, 2:] = 0.0
    return reflect_particles(moved, field)


def particle_log_likelihood(
    particles: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    model: PlumeModel,
) -> np.ndarray:
    """log p(z | particle) (B,N) of the density measurements z (B,M) at sensors (B,M,2)
    under rho_hat: Gaussian errors of variance noise_var + (rel_error * max(z, rho_hat))^2,
    the model error relative to the larger of measured and predicted density (so that a
    reading near zero does not make the likelihood arbitrarily sharp)."""
    b, n = particles.shape[:2]
    total = np.zeros((b, n))
    for m in range(sensors.shape[1]):  # fixed order; one sensor at a time bounds memory
        rows = np.flatnonzero(use[:, m])
        if rows.size == 0:
            continue
        pts = np.broadcast_to(sensors[rows, None, m : m + 1, :], (rows.size, n, 1, 2))
        pred = density(pts, particles[rows], model)[..., 0]  # (R,N)
        zm = z[rows, m, None]
        r = (
            noise_var[rows, m, None]
            + (model.rel_error * np.maximum(np.maximum(zm, pred), 0.0)) ** 2
        )
        total[rows] = total[rows] - 0.5 * ((zm - pred) ** 2 / r + np.log(r))
    return total


def normalised_weights(log_weights: np.ndarray) -> np.ndarray:
    """Weights (B,N) summing to 1 per row from log weights known up to a constant."""
    w = np.exp(log_weights - log_weights.max(axis=1, keepdims=True))
    return w / w.sum(axis=1, keepdims=True)


def systematic_indices(weights: np.ndarray, offset: float, count: int) -> np.ndarray:
    """Systematic resampling of one row of normalised weights (N,): the indices (count,) hit
    by the evenly spaced points (offset + j) / count, offset in [0, 1)."""
    u = (offset + np.arange(count)) / count
    return np.minimum(np.searchsorted(np.cumsum(weights), u), weights.shape[0] - 1)


def particle_moments(particles: np.ndarray, log_weights: np.ndarray):
    """Normalised weights (B,N), weighted mean (B,4) and covariance (B,4,4) of particles."""
    w = normalised_weights(log_weights)
    mean = np.einsum("bn,bni->bi", w, particles)
    d = particles - mean[:, None, :]
    cov = np.einsum("bn,bni,bnj->bij", w, d, d)
    return w, mean, symmetrize(cov) + 1e-9 * np.eye(4)


MODE_CELL = 2.0  # m: the smallest cell in which mode_moments looks for the main mode
MODE_RADIUS = 5.0  # m: the smallest radius around the main mode that makes the estimate


def mode_moments(
    particles: np.ndarray, weights: np.ndarray, spread_sd: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (B,4) and covariance (B,4,4) of the posterior's main mode: the weighted
    particles within max(MODE_RADIUS, spread_sd) of the cell of side max(MODE_CELL,
    spread_sd / 2) (smoothed over its 3x3 block) that holds the most weight; spread_sd (B,)
    is the position sd of all particles, so that a broad unimodal cloud is taken whole.
    For a multimodal posterior (a ring of sources around a lone sensor, a source ahead and
    one behind on a trail) the result is one hypothesis, where the mean of all would lie
    between them, where no source is.

    Beyond the paper, the position block gains the resolution of the particle set near the
    mode (`particle_resolution_variance`): a mode of one or two heavy particles otherwise
    has a covariance of ~0 (measured: det P_pos 2.7e-17, 22.8 m from the source, on
    config/source_obstacles.yaml seed 1 step 84, one particle holding 0.89 of the weight)."""
    b = particles.shape[0]
    mean, cov = np.zeros((b, 4)), np.zeros((b, 4, 4))
    for i in range(b):
        xy, w = particles[i, :, :2], weights[i]
        side = max(MODE_CELL, 0.5 * float(spread_sd[i]))
        radius = max(MODE_RADIUS, float(spread_sd[i]))
        low = xy.min(axis=0)
        cell = np.floor((xy - low) / side).astype(int)
        shape = cell.max(axis=0) + 3
        mass = np.zeros(shape)
        np.add.at(mass, (cell[:, 0] + 1, cell[:, 1] + 1), w)
        block = sum(
            np.roll(np.roll(mass, dx, axis=0), dy, axis=1) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
        )
        peak = np.array(np.unravel_index(np.argmax(block), shape)) - 1
        centre = low + (peak + 0.5) * side
        near = ((xy - centre) ** 2).sum(axis=1) <= radius**2
        wn = np.where(near, w, 0.0)
        wn = wn / wn.sum() if wn.sum() > 0 else w
        mean[i] = wn @ particles[i]
        d = particles[i] - mean[i]
        cov[i] = (wn[:, None] * d).T @ d
        cov[i, :2, :2] += particle_resolution_variance(radius, int(near.sum())) * np.eye(2)
    return mean, symmetrize(cov) + 1e-9 * np.eye(4)


def particle_resolution_variance(radius: float, count: int) -> float:
    """Per-axis variance (m^2) that `count` particles in a disc of `radius` cannot resolve:
    each stands for a cell of area a = pi radius^2 / count, and a position uniform over a
    square cell of area a has variance a / 12 per axis (Sheppard's correction of moments
    taken from grouped values). The weighted covariance of the particles omits it: where
    the weight falls on a few particles, the source may lie anywhere in their cells, and
    their own spread says nothing of that. Beyond the paper (whose eq. 12 gives the
    covariance of a linearised update, not the moments of particles)."""
    return float(np.pi * radius**2 / max(count, 1) / 12.0)


MIX_GATE_PROB = 0.99  # a particle within this probability gate is "near" a hypothesis
MIX_GATE = float(chdtri(2, 1.0 - MIX_GATE_PROB))


def mix_in_hypothesis(
    particles: np.ndarray,
    log_weights: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    fraction: float,
    field: tuple[float, float, float, float],
    rngs: list[np.random.Generator],
) -> tuple[np.ndarray, np.ndarray]:
    """Particles (B,N,4) whose prior holds at least `fraction` of its mass near another
    hypothesis N(mean (B,4), cov (B,4,4)), a neighbour's track (beyond the paper, which
    hands tracks over only to nodes without one). Where the particles within the 99 %
    position gate of that Gaussian hold a mass below 0.99 fraction, H = that mass / 0.99,
    the lightest particles outside the gate, round((fraction - H) N) of them, make way for
    draws from it, which share fraction - H; the particles inside keep their weights, the
    others outside their relative weights. The readings then decide between the two
    hypotheses over the following steps; with no evidence either way the other one's mass
    stays at `fraction`. Rows already holding it are returned as they are."""
    n = particles.shape[1]
    out, out_w = particles.copy(), log_weights.copy()
    w = normalised_weights(log_weights)
    d = particles[..., :2] - mean[:, None, :2]
    info = inv2(cov[:, :2, :2])
    inside = np.einsum("bni,bij,bnj->bn", d, info, d) <= MIX_GATE
    # the mass near the hypothesis, counting the 1 % of it that lies outside the gate
    held = np.where(inside, w, 0.0).sum(axis=1)
    need = fraction - held / MIX_GATE_PROB
    for i in np.flatnonzero(need * n >= 0.5):
        outside = np.flatnonzero(~inside[i])
        k = min(int(round(need[i] * n)), outside.size - 1)
        if k <= 0:
            continue
        drop = outside[np.argsort(w[i, outside], kind="stable")[:k]]
        new_w = w[i].copy()
        new_w[drop] = 0.0
        rest, share = new_w[outside].sum(), 1.0 - held[i] - need[i]
        if rest > 0.0:
            new_w[outside] *= share / rest
        else:  # every remaining particle outside weighs nothing: they share it evenly
            new_w[outside] = share / (outside.size - k)
        new_w[drop] = need[i] / k
        drawn = sample_particles(mean[i : i + 1], cov[i : i + 1], k, [rngs[i]])
        out[i, drop] = reflect_particles(drawn, field)[0]
        out_w[i] = np.log(np.maximum(new_w, 1e-300))
    return out, out_w


def source_update(
    particles: np.ndarray,
    log_weights: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    noise_var: np.ndarray,
    use: np.ndarray,
    model: PlumeModel,
    rngs: list[np.random.Generator],
) -> tuple[np.ndarray, ...]:
    """Correct predicted source particles (B,N,4) with density measurements: the Bayesian
    correction that eq. (12) linearises, by importance weights, because the density is far
    from linear in the source state and its posterior is often multimodal (a source ahead
    and one behind on the same trail fit one step's readings alike; only their motion tells
    them apart over later steps, so both must survive). Rows whose effective sample size
    falls below RESAMPLE_BELOW_ESS * N are resampled (systematic) and jittered.

    sensors (B,M,2), z, noise_var, use (B,M). Returns (particles, log_weights, mean, cov,
    best): the posterior particles; the moments of its main mode (`mode_moments`), the
    estimate and its covariance; and the most probable particle (B,4)."""
    log_w = log_weights + particle_log_likelihood(particles, sensors, z, noise_var, use, model)
    w, _, spread = particle_moments(particles, log_w)
    mean, cov = mode_moments(particles, w, np.sqrt(spread[:, 0, 0] + spread[:, 1, 1]))
    best = particles[np.arange(particles.shape[0]), np.argmax(log_w, axis=1)]
    n = particles.shape[1]
    ess = 1.0 / (w * w).sum(axis=1)
    out, out_w = particles.copy(), log_w - log_w.max(axis=1, keepdims=True)
    for i in np.flatnonzero(ess < RESAMPLE_BELOW_ESS * n):
        pick = systematic_indices(w[i], rngs[i].random(), n)
        jitter = PARTICLE_JITTER * rngs[i].standard_normal((n, 4))
        jitter[is_still(particles[i, pick]), 2:] = 0.0  # a still copy stays of the still model
        out[i] = particles[i, pick] + jitter
        out_w[i] = 0.0
    return out, out_w, mean, cov, best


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
    chi-square distribution with one degree of freedom per measurement (the source is far
    from every particle of source_update, e.g. a track that fell into the old trail)."""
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
    own_var: np.ndarray  # (B,) own measurement variance
    prior_det: np.ndarray  # (B,) det of the predicted position covariance: Q's unit
    amplitude: float  # a of the Section III sensing model that Q(eta, q) gives each point q
    # the information term (beyond the paper, `information_gain`): equally weighted
    # hypotheses (B,S,4) of the source at k+1, and the weight of the term in Q
    hypotheses: np.ndarray | None = None
    information_weight: float = 0.0
    model: PlumeModel | None = None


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
    amplitude: float,
    hypotheses: np.ndarray | None = None,
    information_weight: float = 0.0,
) -> SourceQualityProblem:
    """Assemble eq. (24)-(26) for nodes at own (B,2) with predicted source mean (B,4), and
    the information term over `hypotheses` (B,S,4) when information_weight > 0."""
    quad = quadrature(own, sensing_radius)
    rho = density(quad, pred_mean, model, FRESH_PUFFS)  # (B,Q): the gas of the last steps only
    total = np.zeros(own.shape[0])
    for q in range(quad.shape[1]):
        total = total + rho[:, q]
    weight = rho / np.maximum(total, 1e-300)[:, None]
    info = np.broadcast_to(inv2(pred_cov_pos)[:, None], quad.shape + (2,)).copy()
    for j in range(nbr.shape[1]):
        h = amplitude_jacobian(quad, np.broadcast_to(nbr[:, None, j, :], quad.shape), amplitude)
        w = np.where(nbr_mask[:, j], 1.0 / nbr_var[:, j], 0.0)
        info = info + w[:, None, None, None] * outer(h, h)
    use = hypotheses is not None and information_weight > 0.0
    return SourceQualityProblem(
        quad,
        weight,
        info,
        own_var,
        det2(pred_cov_pos),
        amplitude,
        hypotheses if use else None,
        information_weight if use else 0.0,
        model if use else None,
    )


def _own_terms(p: SourceQualityProblem, cand: np.ndarray):
    shape = cand.shape[:2] + p.quad.shape[1:2]
    sensors = np.broadcast_to(cand[:, :, None, :], shape + (2,))
    points = np.broadcast_to(p.quad[:, None], shape + (2,))
    h = amplitude_jacobian(points, sensors, p.amplitude)  # eq. (10) corrected, q a target
    dh = amplitude_jacobian_sensor_derivative(points, sensors, p.amplitude)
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
    if p.hypotheses is not None:
        gain, _ = information_gain(p.hypotheses, cand, p.own_var, p.model, gradient=False)
        total = total + p.information_weight * gain
    return total


def source_quality_gradient(p: SourceQualityProblem, cand: np.ndarray) -> np.ndarray:
    """dQ/deta_i of eq. (25)-(26) with eq. (15): sum_q w_q 2 (M^-1 h)^T dh/deta / (r det M);
    (B,C,2)."""
    h, dh, m, r = _own_terms(p, cand)
    m_inv_h = matvec(inv2(m), h)
    coef = 2.0 / (r * det2(m) * p.prior_det[:, None, None])
    g = coef[..., None] * matvec(dh, m_inv_h)  # dh symmetric
    total = np.zeros(cand.shape)
    for q in range(p.quad.shape[1]):
        total = total + p.weight[:, None, q, None] * g[..., q, :]
    if p.hypotheses is not None:
        _, gain_gradient = information_gain(p.hypotheses, cand, p.own_var, p.model, gradient=True)
        total = total + p.information_weight * gain_gradient
    return total


INFORMATION_HYPOTHESES = 64  # systematic draws of the posterior that information_gain uses


def information_hypotheses(
    particles: np.ndarray, log_weights: np.ndarray, dt: float, count: int = INFORMATION_HYPOTHESES
) -> np.ndarray:
    """`count` equally weighted draws (B,S,4) of weighted particles (B,N,4), by systematic
    resampling with the fixed offset 1/2 (no random numbers: a row's draws depend on that
    row alone), each moved one step at its own velocity: the source at k+1 given k."""
    w = normalised_weights(log_weights)
    out = np.zeros((particles.shape[0], count, 4))
    for i in range(particles.shape[0]):
        out[i] = particles[i, systematic_indices(w[i], 0.5, count)]
    out[..., :2] = out[..., :2] + dt * out[..., 2:]
    return out


def information_gain(
    hypotheses: np.ndarray,
    cand: np.ndarray,
    noise_var: np.ndarray,
    model: PlumeModel,
    gradient: bool,
) -> tuple[np.ndarray, np.ndarray | None]:
    """What a density reading at candidate positions cand (B,C,2) would tell about the
    source, over equally weighted hypotheses (B,S,4): I = 1/2 log(1 + V / r), the mutual
    information of a Gaussian reading whose mean varies across the hypotheses with variance
    V, r = noise_var + (rel_error * mean)^2 the reading's own variance (as in
    particle_log_likelihood). Returns (I (B,C), dI/dcand (B,C,2) or None).

    Beyond the paper: its Q of eq. (24) is the quality of one Gaussian estimate; where the
    posterior holds several hypotheses (a source that left a lone node in an unknown
    direction: a ring of them), every direction looks alike to Q, while I is largest where
    the hypotheses disagree, so the node goes where its next reading tells them apart.
    (The log-det reduction of a Gaussian posterior, the paper's det P criterion in log
    form, is the same quantity for a linear Gaussian reading.)"""
    b, s = hypotheses.shape[:2]
    points = np.broadcast_to(cand[:, None], (b, s) + cand.shape[1:])
    rho = density(points, hypotheses, model)  # (B,S,C)
    mean = np.zeros(cand.shape[:2])
    for j in range(s):  # fixed order: results do not depend on the batch
        mean = mean + rho[:, j]
    mean = mean / s
    dev = rho - mean[:, None]
    var = np.zeros(cand.shape[:2])
    for j in range(s):
        var = var + dev[:, j] ** 2
    var = var / s
    r = noise_var[:, None] + (model.rel_error * mean) ** 2
    gain = 0.5 * np.log1p(var / r)
    if not gradient:
        return gain, None
    d_rho = -density_jacobian(points, hypotheses, model)[..., :2]  # d/dq = -d/ds (B,S,C,2)
    d_mean = np.zeros(cand.shape)
    for j in range(s):
        d_mean = d_mean + d_rho[:, j]
    d_mean = d_mean / s
    d_var = np.zeros(cand.shape)
    for j in range(s):
        d_var = d_var + 2.0 * dev[:, j, :, None] * (d_rho[:, j] - d_mean)
    d_var = d_var / s
    d_r = 2.0 * model.rel_error**2 * mean[..., None] * d_mean
    d_gain = (
        0.5 / (1.0 + var / r)[..., None] * (d_var / r[..., None] - (var / r**2)[..., None] * d_r)
    )
    return gain, d_gain
