"""Source tracking (Section IV): the node's plume model against the world's grid plume, its
derivatives and the quality of eq. (24)-(26) against finite differences, the source
estimate as the density maximum, and the correction tracking a moving source."""

from dataclasses import replace

import numpy as np
import pytest

from mstrack_node.core.estimation import predict
from mstrack_node.core.linalg import det2
from mstrack_node.core.source import (
    MIX_GATE,
    PlumeModel,
    density,
    density_jacobian,
    information_gain,
    information_hypotheses,
    is_still,
    make_still,
    mix_in_hypothesis,
    mode_moments,
    particle_generators,
    particle_log_likelihood,
    predict_particles,
    reflect_particles,
    sample_particles,
    source_quality,
    source_quality_gradient,
    source_quality_problem,
    source_residual_outlier,
    source_update,
)
from mstrack_world.core.plume import Plume, PlumeParams

FIELD = (0.0, 0.0, 200.0, 100.0)
MODEL = PlumeModel(100.0, 1.0, 1.0, 2.0, (0.0, 0.0), 60, 0.3)


def moving_source_plume(steps: int, v=(1.5, 0.0)) -> tuple[Plume, np.ndarray, np.ndarray]:
    plume = Plume(PlumeParams(FIELD, 2.0, 1.0, 100.0), 1.0)
    s = np.array([40.0, 50.0])
    plume.emit(s)
    for _ in range(steps):
        plume.diffuse()
        s = s + v
        plume.emit(s)
    return plume, s, np.array(v)


def test_model_density_matches_the_world_plume_of_a_straight_source():
    """Away from the source cell, rho_hat within 15 % (+ 0.05) of the world's field."""
    plume, s, v = moving_source_plume(40)
    model = replace(MODEL, emitted=41)
    offs = np.array([[3.0, 0], [-4, 3], [0, -5], [-8, 0], [5, 5], [-20, 2], [-30, -4]])
    world = plume.sample(s + offs)
    ours = density(s + offs, np.r_[s, v], model)
    np.testing.assert_allclose(ours, world, rtol=0.15, atol=0.05)


def test_density_jacobian_matches_finite_differences():
    x = np.array([40.0, 50.0, 1.5, 0.2])
    pts = np.array([[43.0, 50.0], [36.0, 53.0], [40.0, 45.0]])
    j = density_jacobian(pts, x, MODEL)
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1e-6
        fd = (density(pts, x + e, MODEL) - density(pts, x - e, MODEL)) / 2e-6
        np.testing.assert_allclose(j[:, k], fd, rtol=1e-5, atol=1e-8)


def test_estimate_is_where_the_estimated_density_is_highest():
    """The maximum of rho_hat on a fine grid lies at the state's position, within an eighth
    of the plume cell (the older puffs pull it slightly back): the source estimate is the
    density maximum."""
    x = np.array([60.0, 40.0, 1.2, -0.8])
    g = np.linspace(-6, 6, 241)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    pts = x[:2] + np.stack([gx.ravel(), gy.ravel()], axis=1)
    rho = density(pts, x, MODEL)
    assert np.linalg.norm(pts[np.argmax(rho)] - x[:2]) <= MODEL.cell / 8


@pytest.mark.parametrize("information_weight", [0.0, 0.5])
def test_source_quality_gradient_matches_finite_differences(information_weight):
    """With and without the information term (`information_gain`)."""
    model = replace(MODEL, emitted=30)
    own = np.array([[40.0, 50.0], [55.0, 47.0]])
    mean = np.array([[46.0, 51.0, 1.5, 0.0], [50.0, 50.0, 1.0, 0.5]])
    nbr = np.array([[[44.0, 56.0], [30.0, 50.0]], [[52.0, 44.0], [0.0, 0.0]]])
    mask = np.array([[True, True], [True, False]])
    prob = source_quality_problem(
        own,
        mean,
        np.tile(np.eye(2) * 2.0, (2, 1, 1)),
        nbr,
        np.full((2, 2), 0.05),
        mask,
        np.array([0.05, 0.05]),
        10.0,
        model,
        3.0,
        np.concatenate([ring_of_hypotheses(64, m[:2], 4.0, 1.5) for m in mean]),
        information_weight,
    )
    cand = own[:, None, :] + np.array([[0.0, 0.0], [1.3, -0.4], [-2.0, 1.0]])[None]
    g = source_quality_gradient(prob, cand)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-6
        fd = (source_quality(prob, cand + e) - source_quality(prob, cand - e)) / 2e-6
        np.testing.assert_allclose(g[..., k], fd, rtol=1e-4, atol=1e-9)
    if information_weight == 0.0:
        assert np.all(source_quality(prob, cand) < 0) and np.all(source_quality(prob, cand) > -1)


def test_quality_draws_a_node_towards_the_source():
    """Eq. (24): from 10 m behind the source the best nearby position is closer to it."""
    model = replace(MODEL, emitted=30)
    own = np.array([[40.0, 50.0]])
    mean = np.array([[50.0, 50.0, 1.5, 0.0]])
    prob = source_quality_problem(
        own,
        mean,
        np.eye(2)[None] * 2.0,
        np.zeros((1, 0, 2)),
        np.ones((1, 0)),
        np.zeros((1, 0), bool),
        np.array([0.05]),
        10.0,
        model,
        3.0,
    )
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    cand = own[:, None] + 3.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)[None]
    best = cand[0, np.argmax(source_quality(prob, cand)[0])]
    assert np.linalg.norm(best - mean[0, :2]) < np.linalg.norm(own[0] - mean[0, :2])


def ring_of_hypotheses(count: int, centre, radius: float, speed: float) -> np.ndarray:
    """Sources that left `centre` in every direction: (1,count,4) at `radius`."""
    ang = 2.0 * np.pi * (np.arange(count) + 0.5) / count
    out = np.zeros((1, count, 4))
    out[0, :, 0] = centre[0] + radius * np.cos(ang)
    out[0, :, 1] = centre[1] + radius * np.sin(ang)
    out[0, :, 2] = speed * np.cos(ang)
    out[0, :, 3] = speed * np.sin(ang)
    return out


def test_information_gain_gradient_matches_finite_differences():
    model = replace(MODEL, emitted=20)
    rng = np.random.default_rng(4)
    hyp = np.concatenate(
        [ring_of_hypotheses(64, (50.0, 50.0), 6.0, 1.5), ring_of_hypotheses(64, (60, 45), 2, 1)]
    )
    hyp[1, :, :2] += rng.normal(0.0, 1.0, (64, 2))
    cand = np.array([[50.0, 50.0], [57.0, 48.0]])[:, None] + rng.normal(0.0, 3.0, (2, 5, 2))
    noise = np.array([0.05, 0.1])
    gain, grad = information_gain(hyp, cand, noise, model, gradient=True)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-6
        up, _ = information_gain(hyp, cand + e, noise, model, gradient=False)
        down, _ = information_gain(hyp, cand - e, noise, model, gradient=False)
        np.testing.assert_allclose(grad[..., k], (up - down) / 2e-6, rtol=1e-5, atol=1e-9)
    assert np.all(gain >= 0.0)


def test_information_gain_against_a_brute_force_mixture():
    """I = 1/2 log(1 + V / r) with V and the mean taken hypothesis by hypothesis."""
    model = replace(MODEL, emitted=20)
    hyp = ring_of_hypotheses(16, (50.0, 50.0), 5.0, 1.5)
    cand = np.array([[[53.0, 51.0], [50.0, 50.0]]])
    gain, _ = information_gain(hyp, cand, np.array([0.05]), model, gradient=False)
    for c in range(2):
        rho = np.array([density(cand[0, c : c + 1], h, model)[0] for h in hyp[0]])
        r = 0.05 + (model.rel_error * rho.mean()) ** 2
        assert gain[0, c] == pytest.approx(0.5 * np.log(1.0 + rho.var() / r), rel=1e-10)


def test_information_gain_sends_a_lone_node_off_the_centre_of_a_ring():
    """A source left a node in an unknown direction (a ring of hypotheses 6 m out): at the
    node every hypothesis predicts the same reading (its trail passes there), so a reading
    there tells nothing; 3 m out, towards any part of the ring, the hypotheses disagree.
    Batch rows give the same figures as rows alone."""
    model = replace(MODEL, emitted=20)
    hyp = ring_of_hypotheses(64, (50.0, 50.0), 6.0, 1.5)
    ang = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
    out = 50.0 + 3.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    cand = np.concatenate([[[50.0, 50.0]], out])[None]
    gain, _ = information_gain(hyp, cand, np.array([0.05]), model, gradient=False)
    assert gain[0, 0] < 0.1 and np.all(gain[0, 1:] > 5.0 * gain[0, 0])
    pair = np.concatenate([hyp, ring_of_hypotheses(64, (70.0, 40.0), 3.0, 1.0)])
    both, _ = information_gain(pair, np.concatenate([cand, cand]), np.full(2, 0.05), model, False)
    assert np.array_equal(both[0], gain[0])


def test_information_hypotheses_are_systematic_draws_moved_one_step():
    """Equal-weight draws reproduce the weighted mean; zero-weight particles never appear;
    each draw moves by its velocity times dt."""
    rng = np.random.default_rng(5)
    particles = rng.normal(0.0, 1.0, (2, 3000, 4))
    log_w = np.log(rng.uniform(0.0, 1.0, (2, 3000)))
    log_w[:, :1000] = -np.inf
    hyp = information_hypotheses(particles, log_w, 2.0, count=2000)
    w = np.exp(log_w)
    w /= w.sum(axis=1, keepdims=True)
    moved = particles.copy()
    moved[..., :2] += 2.0 * moved[..., 2:]
    for i in range(2):
        np.testing.assert_allclose(hyp[i].mean(axis=0), w[i] @ moved[i], atol=0.05)
        rows = {tuple(r) for r in moved[i, 1000:].round(12)}
        assert all(tuple(r) in rows for r in hyp[i].round(12))
    np.testing.assert_array_equal(
        information_hypotheses(particles[1:], log_w[1:], 2.0, 2000), hyp[1:]
    )


def filter_step(
    particles: np.ndarray,
    log_w: np.ndarray,
    sensors: np.ndarray,
    z: np.ndarray,
    model: PlumeModel,
    k: int,
    switch_prob: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of a lone node's source filter (batch of one, node 0, accel_psd 0.1, speed
    prior sd 2) on readings z (M,) at sensors (M,2) of noise variance 0.05: the prediction
    (from step 1 on), then the correction. Returns particles, log weights and the mean."""
    rngs = particle_generators(np.array([0]), k)
    if k > 0:
        particles = predict_particles(particles, 1.0, 0.1, 0.0, FIELD, rngs, switch_prob, 2.0)
    m = sensors.shape[0]
    particles, log_w, mean, _, _ = source_update(
        particles,
        log_w,
        sensors[None],
        z[None],
        np.full((1, m), 0.05),
        np.ones((1, m), bool),
        model,
        rngs,
    )
    return particles, log_w, mean


def test_correction_tracks_a_moving_source_from_a_wrong_start():
    """Five sensors around a source moving at 1.5 m/s (the world's grid plume, noise sd
    0.22): from particles around a 3.6 m wrong start with zero velocity the error falls
    below 2 m within 10 steps; over steps 10-29 its RMS stays below 2.5 m and every error
    below 4 m (the posterior's position sd there is 2-3 m)."""
    plume = Plume(PlumeParams(FIELD, 2.0, 1.0, 100.0), 1.0)
    s, v = np.array([40.0, 50.0]), np.array([1.5, 0.0])
    plume.emit(s)
    rng = np.random.default_rng(0)
    start = np.array([[43.0, 52.0, 0.0, 0.0]])
    cov = np.diag([9.0, 9.0, 4.0, 4.0])[None]
    particles = sample_particles(start, cov, 2000, particle_generators(np.array([0]), 10_000))
    log_w = np.zeros((1, 2000))
    offs = np.array([[3.0, 0], [-4, 3], [0, -5], [-8, 0], [5, 5]])
    errors = []
    for k in range(30):
        model = replace(MODEL, emitted=k + 1)
        sensors = s + offs
        z = plume.sample(sensors) + rng.normal(0, np.sqrt(0.05), 5)
        particles, log_w, mean = filter_step(particles, log_w, sensors, z, model, k)
        errors.append(float(np.linalg.norm(mean[0, :2] - s)))
        plume.diffuse()
        s = s + v
        plume.emit(s)
    late = np.array(errors[10:])
    assert min(errors[:10]) < 2.0
    assert np.sqrt((late**2).mean()) < 2.5 and late.max() < 4.0, errors


def test_residual_test_flags_a_track_far_from_the_gas():
    plume, s, v = moving_source_plume(30)
    model = replace(MODEL, emitted=31)
    sensors = (s + np.array([[3.0, 0], [-4, 3], [0, -5], [-8, 0]]))[None]
    z = plume.sample(sensors[0])[None]
    use = np.ones((1, 4), bool)
    var = np.full((1, 4), 0.05)
    good = np.r_[s, v][None]
    bad = np.r_[s - [25.0, 0.0], v][None]
    assert not source_residual_outlier(good, sensors, z, var, use, model)[0]
    assert source_residual_outlier(bad, sensors, z, var, use, model)[0]


@pytest.mark.parametrize("emitted", [1, 5])
def test_no_gas_before_the_leak(emitted):
    """Puffs older than the leak do not exist: with `emitted` steps there are that many."""
    m = replace(MODEL, emitted=emitted)
    far_behind = np.array([[40.0 - 1.5 * (emitted + 10), 50.0]])
    assert density(far_behind, np.array([40.0, 50.0, 1.5, 0.0]), m)[0] < 1e-6


def _weighted_moments(x):
    return x.mean(axis=0), np.cov(x.T)


def test_predicted_particles_have_the_moments_of_the_gaussian_prediction():
    """Away from the walls, predict_particles samples the model that `predict` summarises
    (turning velocity and white-noise acceleration), 400,000 particles: their mean is the
    exact one (a turn by N(0, s^2) shrinks the mean velocity by exp(-s^2/2)) and their
    second moments about `predict`'s mean, which keeps F mu and puts that shrink into W,
    are `predict`'s covariance."""
    mean = np.array([[100.0, 50.0, 1.5, -0.5]])
    cov = np.diag([0.5, 0.8, 0.1, 0.2])[None]
    cov[0, 0, 2] = cov[0, 2, 0] = 0.1
    particles = sample_particles(mean, cov, 400_000, particle_generators(np.array([3]), 7))
    moved = predict_particles(particles, 1.0, 0.1, 0.3, FIELD, particle_generators([3], 8))[0]
    m, c = predict(mean, cov, 1.0, 0.1, FIELD, turn_sd=0.3)
    shrink = np.exp(-0.5 * 0.3**2)
    exact = np.r_[mean[0, :2] + shrink * mean[0, 2:], shrink * mean[0, 2:]]
    sd = np.sqrt(np.diag(c[0]))
    assert np.all(np.abs(moved.mean(axis=0) - exact) < 5.0 * sd / np.sqrt(400_000))
    d = moved - m[0]
    assert np.allclose(d.T @ d / d.shape[0], c[0], atol=0.02 * sd.max() ** 2)


def test_reflected_particles_match_the_reflected_gaussian_at_a_wall():
    """A cloud straddling the east wall: mirrored particles have the moments that
    reflect_at_field gives the Gaussian."""
    from mstrack_node.core.estimation import reflect_at_field

    mean = np.array([[199.0, 50.0, 1.0, 0.0]])
    cov = np.diag([1.0, 1.0, 0.3, 0.3])[None]
    particles = sample_particles(mean, cov, 400_000, particle_generators(np.array([1]), 2))
    m_mc, c_mc = _weighted_moments(reflect_particles(particles, FIELD)[0])
    m, c = reflect_at_field(mean, cov, FIELD)
    assert reflect_particles(particles, FIELD)[0, :, 0].max() <= 200.0
    assert np.allclose(m_mc, m[0], atol=0.01)
    assert np.allclose(c_mc, c[0], atol=0.01)


def test_log_likelihood_matches_a_particle_by_particle_sum():
    rng = np.random.default_rng(4)
    particles = np.concatenate(
        [rng.uniform(30, 60, (2, 50, 2)), rng.normal(0, 1.5, (2, 50, 2))], axis=-1
    )
    sensors = rng.uniform(30, 60, (2, 4, 2))
    z = rng.uniform(0, 5, (2, 4))
    var = np.full((2, 4), 0.05)
    use = np.array([[True, True, False, True], [True, False, False, False]])
    got = particle_log_likelihood(particles, sensors, z, var, use, MODEL)
    for b in range(2):
        for n in range(50):
            want = 0.0
            for m in np.flatnonzero(use[b]):
                rho = density(sensors[b, m][None], particles[b, n], MODEL)[0]
                r = 0.05 + (MODEL.rel_error * max(z[b, m], rho)) ** 2
                want -= 0.5 * ((z[b, m] - rho) ** 2 / r + np.log(r))
            assert got[b, n] == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_mode_moments_take_the_heavier_mode_and_a_broad_cloud_whole():
    rng = np.random.default_rng(5)
    heavy = rng.normal([50.0, 50.0, 1.0, 0.0], 0.8, (1400, 4))
    light = rng.normal([70.0, 50.0, -1.0, 0.0], 0.8, (600, 4))
    cloud = np.concatenate([heavy, light])[None]
    w = np.full((1, 2000), 1.0 / 2000)
    mean, cov = mode_moments(cloud, w, np.array([9.0]))
    assert np.allclose(mean[0], heavy.mean(axis=0), atol=0.05)
    assert np.allclose(np.diag(cov[0]), 0.64, rtol=0.2)
    broad = rng.normal([50.0, 50.0, 0.0, 0.0], [8.0, 8.0, 1.0, 1.0], (2000, 4))[None]
    mean, _ = mode_moments(broad, w, np.array([np.sqrt(128.0)]))
    assert np.linalg.norm(mean[0, :2] - broad[0, :, :2].mean(axis=0)) < 2.0


def test_mode_moments_of_a_mode_of_one_heavy_particle_stay_honest():
    """The collapse of config/source_obstacles.yaml seed 1 step 84: two particles in the old
    trail, 22 m behind the cloud around the source, one of them holding 0.89 of the weight
    after a reading it fits by chance. The mode is that particle, and its weighted
    covariance was ~0 (det P_pos 2.7e-17): a source 1.5 m from it lay 1e8 sd off. Now the
    covariance holds the cell each particle stands for, and that source lies within the
    99.9 % gate."""
    rng = np.random.default_rng(84)
    cloud = rng.normal([162.0, 45.0, 1.3, -0.4], [1.5, 1.5, 0.3, 0.3], (4998, 4))
    trail = np.array([[140.0, 55.3, -0.3, 0.1], [140.6, 54.9, -0.2, 0.0]])
    particles = np.concatenate([cloud, trail])[None]
    w = np.full((1, 5000), 0.11 / 4999)
    w[0, 4998] = 0.89
    spread = np.sqrt(
        np.einsum("n,ni->i", w[0], (particles[0, :, :2] - w[0] @ particles[0, :, :2]) ** 2).sum()
    )
    mean, cov = mode_moments(particles, w, np.array([spread]))
    assert np.linalg.norm(mean[0, :2] - trail[0, :2]) < 1.0  # the mode is the heavy particle
    off = trail[0, :2] + np.array([1.5, 0.0]) - mean[0, :2]
    nees = off @ np.linalg.solve(cov[0, :2, :2], off)
    assert nees < 13.8, (nees, cov[0, :2, :2])  # chi-square(2) 99.9 %
    assert det2(cov[:, :2, :2])[0] > 1e-2


def test_a_well_sampled_mode_keeps_its_covariance():
    """Where the mode holds many particles the resolution term is small against the
    posterior's own spread (5 % here): a broad cloud keeps its covariance."""
    rng = np.random.default_rng(3)
    cloud = rng.normal([50.0, 50.0, 0.0, 0.0], [0.8, 0.8, 0.5, 0.5], (5000, 4))[None]
    w = np.full((1, 5000), 1.0 / 5000)
    _, cov = mode_moments(cloud, w, np.array([np.sqrt(1.28)]))
    assert np.allclose(np.diag(cov[0])[:2], 0.64, rtol=0.1)


def test_still_hypotheses_stay_and_switch_at_the_rate():
    """predict_particles with the still model: a still particle that does not switch stays
    where it is, exactly; each model switches with probability switch_prob; a switched
    still particle starts with velocity of sd start_speed_sd, a switched moving one stops."""
    n = 20_000
    rngs = particle_generators(np.array([0]), 1)
    moving = np.tile([50.0, 50.0, 1.0, 0.0], (n, 1))
    particles = make_still(np.concatenate([moving, moving])[None], 0.5)
    assert is_still(particles).sum() == n
    out = predict_particles(particles, 1.0, 0.1, 0.0, FIELD, rngs, 0.1, 2.0)[0]
    was_still, now_still = is_still(particles[0]), is_still(out)
    stayed = was_still & now_still
    assert np.array_equal(out[stayed], particles[0, stayed])
    assert (was_still & ~now_still).mean() * 2 == pytest.approx(0.1, abs=0.01)
    assert (~was_still & now_still).mean() * 2 == pytest.approx(0.1, abs=0.01)
    started = out[was_still & ~now_still, 2:]
    assert started.std(axis=0) == pytest.approx([2.0, 2.0], rel=0.1)
    before = predict_particles(particles, 1.0, 0.1, 0.0, FIELD, particle_generators([0], 1))
    assert not is_still(before[0]).any()  # switch_prob 0: the constant-velocity model alone


def test_still_particles_of_a_batch_are_those_of_each_row():
    """Batch of all = batch of one, bit for bit, with the still model on."""
    rng = np.random.default_rng(8)
    ids = np.array([2, 5, 7])
    particles = make_still(rng.normal(50.0, 2.0, (3, 300, 4)), 0.5)
    both = predict_particles(particles, 1.0, 0.1, 0.1, FIELD, particle_generators(ids, 4), 0.2, 2.0)
    for i, node in enumerate(ids):
        one = predict_particles(
            particles[i : i + 1], 1.0, 0.1, 0.1, FIELD, particle_generators([node], 4), 0.2, 2.0
        )
        assert np.array_equal(both[i : i + 1], one)


def still_source_errors(switch_prob: float, steps: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Errors and speed estimates of a source filter on a still source (the world's grid
    plume, 15 steps of emission before the start, noise sd 0.22) from a start 5.5 m off on
    the side of the nearest sensor, 6 m from the source (config/source_obstacles.yaml with
    target_speed 0, seed 1: its track started 5.5-6.3 m off there)."""
    plume = Plume(PlumeParams(FIELD, 2.0, 1.0, 100.0), 1.0)
    s = np.array([40.0, 50.0])
    plume.emit(s)
    for _ in range(15):
        plume.diffuse()
        plume.emit(s)
    rng = np.random.default_rng(0)
    sensors = np.array([[46.0, 50.0], [58.0, 38.0], [58.0, 62.0], [70.0, 50.0], [34.0, 56.0]])
    start, cov = np.array([[45.5, 50.0, 0.0, 0.0]]), np.diag([4.0, 4.0, 4.0, 4.0])[None]
    particles = sample_particles(start, cov, 2000, particle_generators(np.array([0]), 10_000))
    particles = make_still(particles, 0.5) if switch_prob > 0.0 else particles
    log_w = np.zeros((1, 2000))
    errors, speeds = [], []
    for k in range(steps):
        z = plume.sample(sensors) + rng.normal(0, np.sqrt(0.05), 5)
        model = replace(MODEL, emitted=k + 17)
        particles, log_w, mean = filter_step(particles, log_w, sensors, z, model, k, switch_prob)
        errors.append(float(np.linalg.norm(mean[0, :2] - s)))
        speeds.append(float(np.linalg.norm(mean[0, 2:])))
        plume.diffuse()
        plume.emit(s)
    return np.array(errors), np.array(speeds)


def test_a_still_source_is_held_with_the_still_model():
    """Constant-velocity model alone (switch 0, the filter before): the speed estimate grows
    to 1.5-3 m/s and the estimate drifts off, 15-30 m over steps 15-29 (measured). With
    the still model (switch 0.05; config/source_obstacles.yaml keeps 0) the estimate settles on the
    source: RMS error over steps 15-29 below 1.5 m, speed below 0.3 m/s."""
    errors, speeds = still_source_errors(0.05)
    late = errors[15:]
    assert np.sqrt((late**2).mean()) < 1.5, errors
    assert speeds[15:].max() < 0.3, speeds
    cv_errors, _ = still_source_errors(0.0)
    assert np.sqrt((cv_errors[15:] ** 2).mean()) > 5.0, cv_errors  # the defect, for contrast


def test_source_update_of_a_batch_is_the_update_of_each_row():
    """Batch of all = batch of one, bit for bit (the simulator and the rclpy node)."""
    rng = np.random.default_rng(6)
    ids = np.array([0, 4, 9])
    particles = np.concatenate(
        [rng.normal(50, 3, (3, 300, 2)), rng.normal(0, 1, (3, 300, 2))], axis=-1
    )
    log_w = rng.normal(0, 1, (3, 300))
    sensors = rng.uniform(40, 60, (3, 3, 2))
    z = rng.uniform(0, 10, (3, 3))
    var = np.full((3, 3), 0.05)
    use = np.array([[True, True, True], [True, False, True], [True, False, False]])
    together = source_update(
        particles, log_w, sensors, z, var, use, MODEL, particle_generators(ids, 5)
    )
    for i in range(3):
        alone = source_update(
            particles[i : i + 1],
            log_w[i : i + 1],
            sensors[i : i + 1],
            z[i : i + 1],
            var[i : i + 1],
            use[i : i + 1],
            MODEL,
            particle_generators(ids[i : i + 1], 5),
        )
        for a, t in zip(alone, together, strict=True):
            assert np.array_equal(a[0], t[i])


def _gated_mass(particles, log_w, mean, cov):
    w = np.exp(log_w - log_w.max())
    w = w / w.sum()
    d = particles[:, :2] - mean[:2]
    m2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov[:2, :2]), d)
    return w[m2 <= MIX_GATE].sum(), m2 <= MIX_GATE, w


def test_mix_in_gives_a_contradicting_hypothesis_its_share_and_no_more():
    """A cloud around (50, 50) and a neighbour's track at (70, 50): afterwards 10 % of the
    mass is carried by 200 draws from the track, in place of the lightest particles; the
    rest keep their relative weights. Mixing again without evidence tops up a few draws
    that fell outside the gate at most."""
    rng = np.random.default_rng(8)
    particles = np.concatenate([rng.normal(50, 1.0, (2000, 2)), rng.normal(0, 0.3, (2000, 2))], 1)
    log_w = rng.normal(0.0, 0.5, 2000)
    other = np.array([70.0, 50.0, 1.0, 0.0])
    other_cov = np.diag([1.0, 2.0, 0.1, 0.1])
    out, out_w = mix_in_hypothesis(
        particles[None], log_w[None], other[None], other_cov[None], 0.1, FIELD,
        particle_generators(np.array([3]), 7),
    )  # fmt: skip
    assert np.exp(out_w[0]).sum() == pytest.approx(1.0, abs=1e-12)
    changed = np.any(out[0] != particles, axis=1)
    assert changed.sum() == 200
    assert np.exp(out_w[0, changed]).sum() == pytest.approx(0.1, abs=1e-12)
    assert np.allclose(out[0, changed].mean(axis=0), other, atol=0.25)
    drawn_cov = np.cov(out[0, changed, :2].T)  # 200 draws: variance sd ~10 %
    assert np.allclose(np.diag(drawn_cov), [1.0, 2.0], rtol=0.3)
    assert abs(drawn_cov[0, 1]) < 0.3
    # the particles kept: the same relative weights, 90 % of the mass
    w0 = np.exp(log_w - log_w.max())
    ratio = np.exp(out_w[0, ~changed]) / w0[~changed]
    assert np.allclose(ratio, ratio[0], rtol=1e-9)
    # the lightest were replaced
    assert w0[changed].max() <= w0[~changed].min()
    held, _, _ = _gated_mass(out[0], out_w[0], other, other_cov)
    assert held == pytest.approx(0.099, abs=0.003)  # the 99 % gate
    again = mix_in_hypothesis(
        out, out_w, other[None], other_cov[None], 0.1, FIELD, particle_generators(np.array([3]), 8)
    )
    assert np.any(again[0][0] != out[0], axis=1).sum() <= 5
    held_again, _, _ = _gated_mass(again[0][0], again[1][0], other, other_cov)
    assert held_again == pytest.approx(0.099, abs=0.003)


def test_mix_in_leaves_a_cloud_that_already_holds_the_hypothesis():
    rng = np.random.default_rng(9)
    near = rng.normal([70.0, 50.0, 1.0, 0.0], 0.5, (300, 4))
    far = rng.normal([50.0, 50.0, 1.0, 0.0], 0.5, (700, 4))
    particles = np.concatenate([near, far])[None]
    log_w = np.zeros((1, 1000))
    out = mix_in_hypothesis(
        particles, log_w, np.array([[70.0, 50, 1, 0]]), np.eye(4)[None], 0.1, FIELD,
        particle_generators(np.array([0]), 1),
    )  # fmt: skip
    assert np.array_equal(out[0], particles) and np.array_equal(out[1], log_w)


@pytest.mark.parametrize("right", ["own", "neighbour"])
def test_readings_decide_between_the_own_and_a_mixed_in_track(right):
    """Three sensors round the true source read its plume; one track is 15 m off. After the
    mix-in and one correction the main mode is the right track, whichever holds it."""
    plume, s, v = moving_source_plume(20)
    model = replace(MODEL, emitted=21)
    sensors = (s + np.array([[3.0, 0.0], [-3.0, 2.0], [0.0, -4.0]]))[None]
    z = plume.sample(sensors[0])[None]
    truth = np.array([*s, *v])
    wrong = truth + np.array([0.0, -15.0, 0.0, 0.0])
    own, other = (truth, wrong) if right == "own" else (wrong, truth)
    rngs = particle_generators(np.array([2]), 21)
    rng = np.random.default_rng(10)
    particles = (own + rng.normal(0.0, [1.0, 1.0, 0.2, 0.2], (3000, 4)))[None]
    cov = np.diag([1.0, 1.0, 0.04, 0.04])[None]
    mixed, log_w = mix_in_hypothesis(
        particles, np.zeros((1, 3000)), other[None], cov, 0.1, FIELD, rngs
    )
    var = np.full((1, 3), 0.05)
    _, _, mean, _, _ = source_update(
        mixed, log_w, sensors, z, var, np.ones((1, 3), bool), model, rngs
    )
    assert np.linalg.norm(mean[0, :2] - s) < 1.5


def test_mix_in_of_a_batch_is_the_mix_in_of_each_row():
    rng = np.random.default_rng(11)
    ids = np.array([1, 5, 7])
    particles = np.concatenate([rng.normal(50, 2, (3, 400, 2)), rng.normal(0, 1, (3, 400, 2))], -1)
    log_w = rng.normal(0, 1, (3, 400))
    mean = np.array([[60.0, 50, 0, 0], [50.0, 50, 0, 0], [40.0, 60, 1, 0]])
    cov = np.tile(np.eye(4), (3, 1, 1))
    together = mix_in_hypothesis(
        particles, log_w, mean, cov, 0.2, FIELD, particle_generators(ids, 3)
    )
    for i in range(3):
        alone = mix_in_hypothesis(
            particles[i : i + 1], log_w[i : i + 1], mean[i : i + 1], cov[i : i + 1], 0.2,
            FIELD, particle_generators(ids[i : i + 1], 3),
        )  # fmt: skip
        assert np.array_equal(alone[0][0], together[0][i])
        assert np.array_equal(alone[1][0], together[1][i])
