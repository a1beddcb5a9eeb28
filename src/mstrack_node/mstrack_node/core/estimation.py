"""The target's motion model and the filter's updates.

State x = [px, py, vx, vy]. Prediction: the constant-velocity model of eq. (2), (11) with
the exact moments of the world's turning target (`turn_prediction`) and the field's walls
(`reflect_at_field`). Measurements are acoustic amplitudes of the node itself and of its
one-hop neighbours (eq. 8-10, corrected: W is the process noise and V the measurement
noise, the Jacobian has d^3). Updates: `grid_update`, the posterior moments on a zooming
position grid (the default), and `information_update`, the paper's linearised eq. (12)
iterated; tracks start from `grid_initial_estimate`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from mstrack_msgs_py.records import MAX_COV_CONDITION, MAX_COV_EIGENVALUE, MIN_COV_EIGENVALUE
from mstrack_node.core.linalg import (
    det2,
    inv2,
    major_axis_variance,
    matmul,
    matvec,
    outer,
    planar_norm,
    symmetrize,
)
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


def turn_noise(velocity: np.ndarray, dt: float, turn_sd: float) -> np.ndarray:
    """Covariance (B,4,4) of the state increment of a target with known velocity (B,2) that
    turns it by N(0, turn_sd^2) rad at constant speed, then moves with the new velocity (the
    world's motion): `turn_prediction` of a state without uncertainty.

    The process noise of the PCRLB's true trajectory; the filter, whose velocity is
    uncertain, takes the exact moments of `turn_prediction` instead. Beyond the paper, whose
    W (eq. 11) is isotropic.
    """
    state = np.concatenate([np.zeros_like(velocity), velocity], axis=-1)
    return turn_prediction(state, np.zeros(state.shape + (4,)), dt, turn_sd)[1]


def rotation_second_moment(x: np.ndarray, turn_sd: float) -> np.ndarray:
    """E[R X R^T] (...,2,2) over rotations R by N(0, turn_sd^2):
    E[cos^2] X + E[sin^2] R90 X R90^T (the E[sin cos] terms vanish)."""
    mean_sin2 = 0.5 * (1.0 - np.exp(-2.0 * turn_sd**2))
    return (1.0 - mean_sin2) * x + mean_sin2 * matmul(matmul(ROTATE_90, x), ROTATE_90.T)


def turn_prediction(
    mean: np.ndarray, cov: np.ndarray, dt: float, turn_sd: float
) -> tuple[np.ndarray, np.ndarray]:
    """Exact moments of x' = (p + dt R v, R v) for x ~ N(mean, cov) (B,4) and R a rotation by
    N(0, turn_sd^2), independent of x: the world's turning constant-speed target.

    With c = E[cos] = exp(-s^2/2): E[x'] = (mu_p + dt c mu_v, c mu_v), and with
    V = E[R (P_vv + mu_v mu_v^T) R^T] - c^2 mu_v mu_v^T: P'_vv = V, P'_pv = c P_pv + dt V,
    P'_pp = P_pp + dt c (P_pv + P_vp) + dt^2 V. Beyond the paper (eq. 11's W is isotropic and
    additive); at turn_sd = 0 it is F P F^T.
    """
    c = np.exp(-0.5 * turn_sd**2)
    mv = mean[..., 2:]
    speed = outer(mv, mv)
    v = rotation_second_moment(cov[..., 2:, 2:] + speed, turn_sd) - c**2 * speed
    pv = cov[..., :2, 2:]
    out_mean = np.concatenate([mean[..., :2] + dt * c * mv, c * mv], axis=-1)
    out_cov = np.empty_like(cov)
    out_cov[..., :2, :2] = cov[..., :2, :2] + dt * c * (pv + np.swapaxes(pv, -1, -2)) + dt**2 * v
    out_cov[..., :2, 2:] = c * pv + dt * v
    out_cov[..., 2:, :2] = np.swapaxes(out_cov[..., :2, 2:], -1, -2)
    out_cov[..., 2:, 2:] = v
    return out_mean, out_cov


def mixture_moments(
    mean_a: np.ndarray, cov_a: np.ndarray, mean_b: np.ndarray, cov_b: np.ndarray, weight_b: float
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (B,n) and covariance (B,n,n) of the mixture (1 - w) N(mean_a, cov_a) +
    w N(mean_b, cov_b): (1 - w) a + w b and (1 - w) P_a + w P_b + w (1 - w) d d^T, d = b - a.

    Beyond the paper: the prior of a track that a neighbour's contradicts (tracker step 1b).
    """
    d = mean_b - mean_a
    mean = mean_a + weight_b * d
    cov = (1.0 - weight_b) * cov_a + weight_b * cov_b + weight_b * (1.0 - weight_b) * outer(d, d)
    return mean, symmetrize(cov)


# how far inside the band a neighbour takes (records.valid_estimates) a clamped covariance
# lands: rounding V diag(w) V^T errs by ~1e-16 of the largest eigenvalue, far less than that
BAND_MARGIN = 1e3


def bounded_covariance(cov: np.ndarray) -> np.ndarray:
    """Covariances (B,n,n) with each eigenvalue moved into the band a neighbour takes, BAND_MARGIN
    inside it: the largest into [MIN_COV_EIGENVALUE, MAX_COV_EIGENVALUE], the others up to
    the largest / MAX_COV_CONDITION and to MIN_COV_EIGENVALUE. Raising an eigenvalue only
    widens the estimate (never overconfident). Beyond the paper, whose filter has no floor."""
    w, v = np.linalg.eigh(symmetrize(cov))
    hi = np.clip(w[..., -1], MIN_COV_EIGENVALUE * BAND_MARGIN, MAX_COV_EIGENVALUE / BAND_MARGIN)
    lo = np.maximum(MIN_COV_EIGENVALUE * BAND_MARGIN, hi * BAND_MARGIN / MAX_COV_CONDITION)
    w = np.clip(w, lo[..., None], hi[..., None])
    return symmetrize(matmul(v * w[..., None, :], np.swapaxes(v, -1, -2)))


def predict(
    mean: np.ndarray,
    cov: np.ndarray,
    dt: float,
    accel_psd: float,
    field: tuple[float, float, float, float] | None = None,
    turn_sd: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Time update mu(k|k-1) = F mu, P(k|k-1) = F P F^T + W (eq. 11 with velocity).

    W is the white-noise acceleration of `accel_psd`. With `turn_sd` > 0 the velocity also
    turns by N(0, turn_sd^2) per step at constant speed, and F mu, F P F^T become the exact
    moments of `turn_prediction`. With `field`, the target cannot leave the field box: the
    prediction is reflected at its walls (`reflect_at_field`).
    """
    if turn_sd > 0.0:
        mean_p, cov_p = turn_prediction(mean, cov, dt, turn_sd)
    else:
        f = transition_matrix(dt)
        mean_p, cov_p = matvec(f, mean), matmul(matmul(f, cov), f.T)
    cov_p = cov_p + process_noise(dt, accel_psd)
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


@dataclass(frozen=True)
class Readings:
    """One step's readings of the sensors a track's update hears, per row (B) and sensor
    slot (M): positions (B,M,2), amplitudes z (B,M) (any value where not detected),
    noise variances (B,M), whether the sensor detects the target (B,M) and whether the
    slot holds a sensor at all (B,M; a present sensor that does not detect is silent)."""

    sensors: np.ndarray
    z: np.ndarray
    noise_var: np.ndarray
    detected: np.ndarray
    present: np.ndarray

    def take(self, rows: np.ndarray | slice) -> Readings:
        """The readings of the given rows."""
        return Readings(
            self.sensors[rows],
            self.z[rows],
            self.noise_var[rows],
            self.detected[rows],
            self.present[rows],
        )


LIKELIHOOD_KINDS = ("strict", "relaxed", "amplitudes")
CELL_AVERAGES = ("per_sensor", "joint")  # how `grid_loglik` averages over a grid cell


def loglik_sensors(
    px: np.ndarray, py: np.ndarray, readings: Readings, sensing_radius: float, kind: str
) -> np.ndarray:
    """The sensors (B,M) whose terms `grid_loglik` adds for each row's points (px, py) (B,G):
    the detecting ones, and for the kinds with range limits the silent ones that reach
    some point (a silent sensor farther than the sensing radius from every point's
    bounding box excludes nothing: skipped, since adding zeros would not change a bit)."""
    detected = readings.detected & readings.present
    if kind == "amplitudes":
        return detected
    low = np.stack([px.min(axis=1), py.min(axis=1)], axis=1)[:, None, :]
    high = np.stack([px.max(axis=1), py.max(axis=1)], axis=1)[:, None, :]
    gap = np.maximum(np.maximum(low - readings.sensors, readings.sensors - high), 0.0)
    return detected | (~readings.detected & readings.present & (planar_norm(gap) <= sensing_radius))


def cell_moments(
    ex: np.ndarray, ey: np.ndarray, d: np.ndarray, cell_cov: np.ndarray, a: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Second-order moments of the amplitude h = a / max(d, 0.5) over a cell offset
    delta ~ N(0, C) from points at offsets (ex, ey) (b,G) and distances d from a sensor,
    C = `cell_cov` (b,2,2): the gradient's |grad h| / d = a / d^3 (zero inside the 0.5 m
    clamp, where h is flat), the mean shift E[h] - h = tr(H C) / 2 and the curvature's
    variance tr((H C)^2) / 2, H = a / d^3 (3 u u^T - I) the Hessian, u = e / d."""
    clamped = np.maximum(d, 0.5)
    slope = np.where(d > 0.5, a / clamped**3, 0.0)
    ux, uy = ex / clamped, ey / clamped
    c00, c01, c11 = (cell_cov[:, i, j, None] for i, j in ((0, 0), (0, 1), (1, 1)))
    s00, s01, s11 = c00 * c00 + c01 * c01, c01 * (c00 + c11), c01 * c01 + c11 * c11  # C^2
    u_c_u = c00 * ux * ux + 2.0 * c01 * ux * uy + c11 * uy * uy
    u_cc_u = s00 * ux * ux + 2.0 * s01 * ux * uy + s11 * uy * uy
    mean_shift = 0.5 * slope * (3.0 * u_c_u - (c00 + c11))
    spread = 0.5 * slope * slope * (9.0 * u_c_u * u_c_u - 6.0 * u_cc_u + (s00 + s11))
    return slope, mean_shift, spread


GRID_BLOCK_POINTS = 65536  # grid points (rows x points) that `grid_loglik` takes at a time


def grid_loglik(
    px: np.ndarray,
    py: np.ndarray,
    readings: Readings,
    a: float,
    sensing_radius: float,
    kind: str = "strict",
    slack: np.ndarray | float = 0.0,
    cell_cov: np.ndarray | None = None,
    cell_average: str = "per_sensor",
) -> np.ndarray:
    """Log-likelihood (B,G) of target positions (px, py) (B,G) given the readings.

    `strict`: each detecting sensor contributes its Gaussian amplitude likelihood (eq. 9)
    and a hard sensing-range limit, each present but silent sensor rules out its sensing
    disc. `relaxed`: the same with every range limit widened by `slack` (B,), for a sliver
    thinner than the grid spacing that no point hits. `amplitudes`: no range limits.

    With `cell_cov` (B,2,2), the covariance C of a point's grid cell, the amplitude
    likelihoods are averaged over the cell, so that a range ring thinner than the spacing
    still weighs the points next to it by how near they are (both beyond the paper, whose
    eq. 12 linearises instead). `cell_average` "per_sensor": each on its own to first
    order, N(z; h, r + grad h^T C grad h). "joint": their product, with each h expanded to
    second order about the point (`cell_moments`): N(e; 0, R' + G C G^T) for the residuals
    e = z - E[h] (M,), gradients G (M,2) and R' = R + each curvature's variance (taken as
    independent from sensor to sensor, which it is not for sensors at one place). Sensors
    that see the point along one gradient (several at one place) are then averaged
    together; one by one, each counts the same cell offset again, which sharpens their
    joint ring by their number.
    """
    if kind not in LIKELIHOOD_KINDS:
        raise ValueError(f"likelihood kind {kind!r}: expected one of {LIKELIHOOD_KINDS}")
    if cell_average not in CELL_AVERAGES:
        raise ValueError(f"cell average {cell_average!r}: expected one of {CELL_AVERAGES}")
    slack = np.broadcast_to(np.asarray(slack, float), (px.shape[0],))
    block = max(1, GRID_BLOCK_POINTS // max(px.shape[1], 1))
    if px.shape[0] <= block:
        return _grid_loglik_rows(
            px, py, readings, a, sensing_radius, kind, slack, cell_cov, cell_average
        )
    # row by row the same terms in the same order: blocks only keep the temporaries in cache
    out = np.empty(px.shape)
    for start in range(0, px.shape[0], block):
        rows = slice(start, start + block)
        out[rows] = _grid_loglik_rows(
            px[rows],
            py[rows],
            readings.take(rows),
            a,
            sensing_radius,
            kind,
            slack[rows],
            None if cell_cov is None else cell_cov[rows],
            cell_average,
        )
    return out


def _grid_loglik_rows(
    px: np.ndarray,
    py: np.ndarray,
    readings: Readings,
    a: float,
    sensing_radius: float,
    kind: str,
    slack: np.ndarray,
    cell_cov: np.ndarray | None,
    cell_average: str,
) -> np.ndarray:
    """`grid_loglik` of one block of rows; `slack` (B,)."""
    sensors, z, noise_var = readings.sensors, readings.z, readings.noise_var
    detected = readings.detected & readings.present
    out = np.zeros(px.shape)
    used = loglik_sensors(px, py, readings, sensing_radius, kind)
    joint_average = cell_cov is not None and cell_average == "joint"
    if joint_average:  # the cell average's sums over the detecting sensors, per point
        joint = _CellAverage(px.shape)
    # each row's used sensors in ascending index, packed to the front: slot k of a row is
    # its k-th used sensor, so every row adds its terms in sensor order whatever the batch
    order = np.argsort(~used, axis=1, kind="stable")
    counts = used.sum(axis=1)
    for k in range(int(counts.max(initial=0))):
        idx = np.flatnonzero(counts > k)
        m = order[idx, k]
        # the rows' own arrays by a slice where every row takes part: no copies of the points
        rows = slice(None) if idx.size == counts.size else idx
        # in place where it saves a temporary, each operation in the order written out
        ex = px[rows] - sensors[idx, m, 0, None]
        ey = py[rows] - sensors[idx, m, 1, None]
        d = ex * ex
        d += ey * ey
        np.sqrt(d, out=d)
        clamped = np.maximum(d, 0.5)
        term = z[idx, m, None] - a / clamped
        if kind != "amplitudes":  # under the amplitudes alone every used sensor detects
            det = detected[idx, m][:, None]
        if not joint_average:
            term **= 2
            term *= -0.5
        if cell_cov is None:  # -0.5 (z - h)^2 / r
            term /= noise_var[idx, m, None]
        elif not joint_average:  # -0.5 (z - h)^2 / r' - 0.5 log r', r' = r + grad h^T C grad h
            c = cell_cov[rows]
            r = c[:, 0, 0, None] * ex
            r *= ex
            # one buffer in turn: the cross and y terms of e^T C e, (a / d^3)^2, log r'
            scratch = 2.0 * c[:, 0, 1, None] * ex
            scratch *= ey
            r += scratch
            np.multiply(c[:, 1, 1, None], ey, out=scratch)
            scratch *= ey
            r += scratch
            np.power(clamped, 3, out=scratch)
            np.divide(a, scratch, out=scratch)
            scratch **= 2
            r *= scratch
            np.add(noise_var[idx, m, None], r, out=r)
            term /= r
            np.log(r, out=scratch)
            scratch *= 0.5
            term -= scratch
        else:  # the cell's residual, gradient and variance go into the sums; no term here
            slope, mean_shift, spread = cell_moments(ex, ey, d, cell_cov[rows], a)
            term -= mean_shift
            weight = 1.0 / (noise_var[idx, m, None] + spread)
            if kind != "amplitudes":
                weight = np.where(det, weight, 0.0)
            joint.add(rows, term, ex, ey, slope, weight)
            if kind == "amplitudes":  # no range limit to add: the sums hold all of it
                continue
            term = 0.0
        if kind == "strict":
            inside = d <= sensing_radius
            add = np.where(det, np.where(inside, term, -np.inf), np.where(inside, -np.inf, 0.0))
        elif kind == "relaxed":
            edge = slack[rows, None]
            add = np.where(
                det,
                np.where(d <= sensing_radius + edge, term, -np.inf),
                np.where(d < sensing_radius - edge, -np.inf, 0.0),
            )
        else:
            add = term
        out[rows] += add
    if joint_average:
        out += joint.loglik(cell_cov)
    return out


class _CellAverage:
    """Sums over a grid's detecting sensors, per point (B,G): sum e^2 / r', b = G^T R'^-1 e,
    F = G^T R'^-1 G and sum log r', from which `loglik` averages their product over a cell."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.sq, self.bx, self.by = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        self.fxx, self.fxy, self.fyy = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        self.log_r = np.zeros(shape)

    def add(
        self,
        rows: slice | np.ndarray,
        resid: np.ndarray,
        ex: np.ndarray,
        ey: np.ndarray,
        slope: np.ndarray,
        weight: np.ndarray,
    ) -> None:
        """One sensor per row in `rows`: residuals (b,G), offsets from the sensor (b,G),
        |grad h| / d (b,G) and 1 / r' (b,G), zero where the sensor adds no amplitude."""
        gx, gy = slope * ex, slope * ey
        wx, wy = gx * weight, gy * weight  # G^T R'^-1
        self.bx[rows] += wx * resid
        self.fxx[rows] += wx * gx
        self.fxy[rows] += wx * gy
        self.by[rows] += wy * resid
        self.fyy[rows] += wy * gy
        resid *= resid
        resid *= weight
        self.sq[rows] += resid
        self.log_r[rows] -= np.log(weight, out=np.zeros_like(weight), where=weight > 0.0)

    def loglik(self, cell_cov: np.ndarray) -> np.ndarray:
        """log N(e; 0, R' + G C G^T) (B,G) for cell covariances C (B,2,2): by Woodbury and
        the determinant lemma, -0.5 (sum e^2/r' - b^T (C^-1 + F)^-1 b + log det(I + C F) +
        sum log r'), with (C^-1 + F)^-1 = C (I + F C)^-1, which needs no C^-1."""
        c00, c01, c11 = (cell_cov[:, i, j, None] for i, j in ((0, 0), (0, 1), (1, 1)))
        n00 = 1.0 + self.fxx * c00 + self.fxy * c01  # N = I + F C
        n01 = self.fxx * c01 + self.fxy * c11
        n10 = self.fxy * c00 + self.fyy * c01
        n11 = 1.0 + self.fxy * c01 + self.fyy * c11
        det_n = n00 * n11 - n01 * n10  # det(I + F C) = det(I + C F) >= 1
        vx = (n11 * self.bx - n01 * self.by) / det_n  # N^-1 b
        vy = (n00 * self.by - n10 * self.bx) / det_n
        quad = (c00 * self.bx + c01 * self.by) * vx + (c01 * self.bx + c11 * self.by) * vy
        return -0.5 * (self.sq - quad + np.log(det_n) + self.log_r)


def _cholesky2(m: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of symmetric positive definite (B,2,2) matrices, closed form."""
    out = np.zeros_like(m)
    out[:, 0, 0] = np.sqrt(m[:, 0, 0])
    out[:, 1, 0] = m[:, 1, 0] / out[:, 0, 0]
    out[:, 1, 1] = np.sqrt(np.maximum(m[:, 1, 1] - out[:, 1, 0] ** 2, 0.0))
    return out


def _weighted_moments(
    logpost: np.ndarray, px: np.ndarray, py: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mean (B,2) and covariance (B,2,2) of grid points (px, py) under weights exp(logpost)."""
    w = np.exp(logpost - np.max(logpost, axis=1, keepdims=True))
    w = w / w.sum(axis=1, keepdims=True)
    mx, my = (w * px).sum(axis=1), (w * py).sum(axis=1)
    dx, dy = px - mx[:, None], py - my[:, None]
    cov = np.empty((px.shape[0], 2, 2))
    cov[:, 0, 0] = (w * dx * dx).sum(axis=1)
    cov[:, 0, 1] = cov[:, 1, 0] = (w * dx * dy).sum(axis=1)
    cov[:, 1, 1] = (w * dy * dy).sum(axis=1)
    return np.stack([mx, my], axis=1), cov


GRID_CELLS = 31  # points per axis of the update's grids
PRIOR_SPAN_SD = 5.0  # the first grid spans +-5 prior standard deviations on each axis
ZOOM_SPAN_SD = 6.0  # each zoomed grid spans +-6 sd of the previous grid's posterior
RESOLVED_SPACING_SD = 0.5  # a grid resolves a posterior whose sd is >= 2 spacings everywhere
MAX_GRIDS = 6


def _spacing_over_sd(cell_cov: np.ndarray, post_cov: np.ndarray) -> np.ndarray:
    """Largest ratio (B,) of grid spacing to posterior sd over all directions: the square
    root of 12 times the largest eigenvalue of post_cov^-1 cell_cov (both SPD, 2x2)."""
    m = matmul(inv2(post_cov), cell_cov)
    half_trace = 0.5 * (m[:, 0, 0] + m[:, 1, 1])
    top = half_trace + np.sqrt(np.maximum(half_trace**2 - det2(m), 0.0))
    return np.sqrt(12.0 * top)


def grid_update(
    mean: np.ndarray,
    cov: np.ndarray,
    readings: Readings,
    a: float,
    sensing_radius: float,
    cells: int = GRID_CELLS,
    max_grids: int = MAX_GRIDS,
    ranges: bool = True,
    cell_average: str = "per_sensor",
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior moments of the state (B,4) given its Gaussian prediction and one step's
    amplitudes, detections and silences, computed on a position grid.

    Replaces eq. (12)'s linearised update (the paper's; `information_update` here): the
    prior density times `grid_loglik`'s cell-averaged likelihood is evaluated on a grid of
    +-5 prior sd, then, for each row whose posterior that grid does not resolve (spacing
    above RESOLVED_SPACING_SD of its sd in some direction), on a grid zoomed to +-6 sd of
    the posterior found so far, up to `max_grids` grids. So an update far from the
    prediction, a thin range ring or the two solutions of an ambiguous geometry are weighed
    as they are. The measurements see only the position, so the velocity follows exactly
    from its Gaussian conditional given the position: E[v|p] = mu_v + K (p - mu_p),
    K = P_vp P_pp^-1. A row where no grid point meets the range limits falls back to the
    relaxed limits, then to the amplitudes alone, and keeps that choice on its later grids;
    with `ranges` false every row uses the amplitudes alone (what the PCRLB counts).
    `cell_average` is `grid_loglik`'s.
    """
    b = mean.shape[0]
    prior_pos = mean[:, :2]
    prior_cov = symmetrize(cov[:, :2, :2])
    prior_info = inv2(prior_cov)
    unit = np.linspace(-1.0, 1.0, cells)
    ux, uy = (g.ravel()[None, :] for g in np.meshgrid(unit, unit, indexing="ij"))
    post_mean, post_cov = prior_pos.copy(), prior_cov.copy()
    level = np.full(b, 0 if ranges else LIKELIHOOD_KINDS.index("amplitudes"))
    rows = np.arange(b)  # the rows still zooming
    span = PRIOR_SPAN_SD
    for _ in range(max_grids):
        centre, chol = post_mean[rows], _cholesky2(post_cov[rows])
        px = centre[:, 0, None] + span * chol[:, 0, 0, None] * ux
        py = centre[:, 1, None] + span * (chol[:, 1, 0, None] * ux + chol[:, 1, 1, None] * uy)
        dx, dy = px - prior_pos[rows, 0, None], py - prior_pos[rows, 1, None]
        info = prior_info[rows]
        logpost = -0.5 * (
            info[:, 0, 0, None] * dx * dx
            + 2.0 * info[:, 0, 1, None] * dx * dy
            + info[:, 1, 1, None] * dy * dy
        )
        spacing = 2.0 * span / (cells - 1)
        cell_cov = matmul(chol, np.swapaxes(chol, -1, -2)) * (spacing**2 / 12.0)
        # half a cell diagonal: a cell extends sqrt(12) sd along each grid axis
        slack = np.sqrt(6.0 * major_axis_variance(cell_cov))
        pending = np.ones(rows.size, bool)
        for k, kind in enumerate(LIKELIHOOD_KINDS):
            sub = np.flatnonzero(pending & (level[rows] <= k))
            if sub.size == 0:
                continue
            r = rows[sub]
            loglik = grid_loglik(
                px[sub],
                py[sub],
                readings.take(r),
                a,
                sensing_radius,
                kind,
                slack[sub],
                cell_cov[sub],
                cell_average,
            )
            ok = np.isfinite(np.max(loglik, axis=1)) | (k == len(LIKELIHOOD_KINDS) - 1)
            logpost[sub[ok]] += loglik[ok]
            level[r[ok]] = k
            pending[sub[ok]] = False
        m, c = _weighted_moments(logpost, px, py)
        c = symmetrize(c + cell_cov)  # the grid's own resolution
        post_mean[rows], post_cov[rows] = m, c
        rows = rows[_spacing_over_sd(cell_cov, c) > RESOLVED_SPACING_SD]
        if rows.size == 0:
            break
        span = ZOOM_SPAN_SD
    gain = matmul(cov[:, 2:, :2], prior_info)  # K = P_vp P_pp^-1 (B,2,2)
    out_mean = mean.copy()
    out_mean[:, :2] = post_mean
    out_mean[:, 2:] = mean[:, 2:] + matvec(gain, post_mean - prior_pos)
    out_cov = np.empty_like(cov)
    out_cov[:, :2, :2] = post_cov
    out_cov[:, 2:, :2] = matmul(gain, post_cov)
    out_cov[:, :2, 2:] = np.swapaxes(out_cov[:, 2:, :2], -1, -2)
    out_cov[:, 2:, 2:] = (
        cov[:, 2:, 2:]
        - matmul(gain, cov[:, :2, 2:])
        + matmul(matmul(gain, post_cov), np.swapaxes(gain, -1, -2))
    )
    return out_mean, symmetrize(out_cov)


# the start grid's spacing at the paper's 25 m sensing range (33 points across +-25 m); a
# wider range's grid is zoomed until it is as fine (`grid_initial_estimate`)
START_SPACING_M = 50.0 / 32.0


def grid_initial_estimate(
    centre: np.ndarray,
    readings: Readings,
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

    A grid spaced wider than START_SPACING_M (a sensing range above 25 m) that does not
    resolve its posterior (as `grid_update` judges it) is followed by one zoomed to +-6 sd
    of that posterior, inside the square, up to MAX_GRIDS grids: at 1000 m the 62.5 m
    spacing alone (its spacing^2 / 12 on each axis) exceeded lost_variance, so every track
    was released as soon as it started.
    """
    b = centre.shape[0]
    mean_pos = centre.astype(float)
    half = np.full(b, float(sensing_radius))
    cov_pos = np.zeros((b, 2, 2))
    rows = np.arange(b)  # the rows still zooming
    for _ in range(MAX_GRIDS):
        m, c, spacing = _start_grid_moments(
            mean_pos[rows], half[rows], centre[rows], readings.take(rows), a, sensing_radius, cells
        )
        mean_pos[rows], cov_pos[rows] = m, c
        coarse = spacing > START_SPACING_M * (1.0 + 1e-12)
        if not coarse.any():  # a range of 25 m or less: one grid
            break
        cell_cov = np.eye(2) * (spacing**2 / 12.0)[:, None, None]
        zoom = coarse & (_spacing_over_sd(cell_cov, c) > RESOLVED_SPACING_SD)
        half[rows] = ZOOM_SPAN_SD * np.sqrt(np.linalg.eigvalsh(c)[:, -1])
        rows = rows[zoom]
        if rows.size == 0:
            break
    mean = np.zeros((b, 4))
    mean[:, :2] = mean_pos
    cov = np.zeros((b, 4, 4))
    cov[:, :2, :2] = cov_pos
    cov[:, 2, 2] = cov[:, 3, 3] = speed_sd**2
    return mean, cov


def _start_grid_moments(
    middle: np.ndarray,
    half: np.ndarray,
    centre: np.ndarray,
    readings: Readings,
    a: float,
    sensing_radius: float,
    cells: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position mean (B,2), covariance (B,2,2) with the grid's own resolution, and spacing
    (B,) of the start posterior on the square grid of half-width `half` (B,) around
    `middle` (B,2); the prior is uniform on the square of half-width `sensing_radius`
    around `centre` (B,2), which points beyond it do not weigh."""
    offsets = np.linspace(-half, half, cells, axis=-1)  # (B,cells)
    gx = np.repeat(offsets, cells, axis=1)
    gy = np.tile(offsets, (1, cells))
    grid = middle[:, None, :] + np.stack([gx, gy], axis=-1)  # (B,G,2)
    spacing = offsets[:, 1] - offsets[:, 0]
    outside = np.any(np.abs(grid - centre[:, None, :]) > sensing_radius * (1.0 + 1e-12), axis=-1)
    loglik = grid_loglik(grid[..., 0], grid[..., 1], readings, a, sensing_radius)
    loglik[outside] = -np.inf
    # where the ranges leave a sliver thinner than a cell that no grid point hits (all of
    # loglik is -inf), every range limit widened by half a cell diagonal
    empty = np.flatnonzero(~np.isfinite(np.max(loglik, axis=1)))
    if empty.size:
        loglik[empty] = grid_loglik(
            grid[empty, :, 0],
            grid[empty, :, 1],
            readings.take(empty),
            a,
            sensing_radius,
            "relaxed",
            spacing[empty] / np.sqrt(2.0),
        )
        loglik[empty] = np.where(outside[empty], -np.inf, loglik[empty])
    best = np.max(loglik, axis=1, keepdims=True)
    best = np.where(np.isfinite(best), best, 0.0)
    w = np.exp(loglik - best)
    total = w.sum(axis=1, keepdims=True)
    # ranges that contradict each other even so: a uniform posterior over the grid's points
    # inside the square
    inside = (~outside).astype(float)
    uniform = inside / inside.sum(axis=1, keepdims=True)
    w = np.where(total > 0, w / np.where(total > 0, total, 1.0), uniform)
    mean_pos = (w[..., None] * grid).sum(axis=1)
    dev = grid - mean_pos[:, None, :]
    cell_var = spacing**2 / 12.0
    cov_pos = (w[..., None, None] * outer(dev, dev)).sum(axis=1) + np.eye(2) * cell_var[
        :, None, None
    ]
    return mean_pos, cov_pos, spacing
