"""Source tracking (Section IV): the node's plume model against the world's grid plume, its
derivatives and the quality of eq. (24)-(26) against finite differences, the source
estimate as the density maximum, and the correction tracking a moving source."""

from dataclasses import replace

import numpy as np
import pytest

from mstrack_node.core.estimation import predict
from mstrack_node.core.source import (
    PlumeModel,
    density,
    density_jacobian,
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


def test_source_quality_gradient_matches_finite_differences():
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
    )
    cand = own[:, None, :] + np.array([[0.0, 0.0], [1.3, -0.4], [-2.0, 1.0]])[None]
    g = source_quality_gradient(prob, cand)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1e-6
        fd = (source_quality(prob, cand + e) - source_quality(prob, cand - e)) / 2e-6
        np.testing.assert_allclose(g[..., k], fd, rtol=1e-4, atol=1e-9)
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
    )
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    cand = own[:, None] + 3.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)[None]
    best = cand[0, np.argmax(source_quality(prob, cand)[0])]
    assert np.linalg.norm(best - mean[0, :2]) < np.linalg.norm(own[0] - mean[0, :2])


def test_correction_tracks_a_moving_source_from_a_wrong_start():
    """Five sensors around a source moving at 1.5 m/s (the world's grid plume, noise sd
    0.22): from a 3.6 m wrong start with zero velocity the error falls below 2 m within 10
    steps and stays below 3 m for 30 steps."""
    plume = Plume(PlumeParams(FIELD, 2.0, 1.0, 100.0), 1.0)
    s, v = np.array([40.0, 50.0]), np.array([1.5, 0.0])
    plume.emit(s)
    rng = np.random.default_rng(0)
    mean = np.array([[43.0, 52.0, 0.0, 0.0]])
    cov = np.diag([9.0, 9.0, 4.0, 4.0])[None]
    offs = np.array([[3.0, 0], [-4, 3], [0, -5], [-8, 0], [5, 5]])
    errors = []
    for k in range(30):
        model = replace(MODEL, emitted=k + 1)
        sensors = s + offs
        z = plume.sample(sensors) + rng.normal(0, np.sqrt(0.05), 5)
        mean, cov = predict(mean, cov, 1.0, 0.1, FIELD)
        mean, cov = source_update(
            mean, cov, sensors[None], z[None], np.full((1, 5), 0.05), np.ones((1, 5), bool), model
        )
        errors.append(float(np.linalg.norm(mean[0, :2] - s)))
        plume.diffuse()
        s = s + v
        plume.emit(s)
    assert min(errors[:10]) < 2.0
    assert max(errors[10:]) < 3.0, errors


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
