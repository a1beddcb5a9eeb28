"""The gas plume (eq. 22-23): stability sub-steps, mass conservation with closed borders and
obstacles, the analytic Gaussian of an instantaneous release, non-negativity, wind."""

import numpy as np
import pytest

from mstrack_world.core.obstacles import ObstacleField, parse_obstacles
from mstrack_world.core.plume import Plume, PlumeParams, substeps, wind_problem

FIELD = (0.0, 0.0, 100.0, 60.0)


def plume(diffusion=1.0, cell=1.0, wind=(0.0, 0.0), dt=1.0, field=FIELD) -> Plume:
    return Plume(PlumeParams(field, cell, diffusion, 50.0, wind), dt)


def test_substeps_keep_lambda_at_most_an_eighth():
    """lambda <= 1/8 (half the stability limit 1/4, see core/plume.py) with the fewest
    sub-steps; with wind 4 lambda + CFL <= 1/2."""
    for sigma, cell, dt in [(1.0, 2.0, 1.0), (1.0, 1.0, 1.0), (3.0, 0.5, 2.0), (0.01, 5.0, 1.0)]:
        n = substeps(sigma, (0.0, 0.0), cell, dt)
        assert sigma * (dt / n) / cell**2 <= 0.125 + 1e-12
        assert n == 1 or sigma * (dt / (n - 1)) / cell**2 > 0.125
    n = substeps(1.0, (2.0, -1.0), 1.0, 1.0)
    assert 4 * (1.0 / n) + 3.0 * (1.0 / n) <= 0.5 + 1e-12


@pytest.mark.parametrize("wind", [(0.0, 0.0), (1.5, -0.7)])
def test_mass_is_conserved_without_a_source_with_closed_borders_and_obstacles(wind):
    """No source: the total mass stays the same to rounding, though gas presses against the
    borders and an obstacle; the field stays non-negative."""
    p = plume(diffusion=2.0, wind=wind)
    field = ObstacleField(
        parse_obstacles("disk(30, 30, 8); polygon(60,5, 80,5, 70,25)"), FIELD, 1.0
    )
    p.set_open(field.open_cells(p.centres()))
    rng = np.random.default_rng(2)
    p.rho = np.where(p.open, rng.random(p.rho.shape), 0.0)
    p.rho[:3, :] += 5.0  # against the west border
    start, peak = p.mass, p.rho.max()
    for _ in range(200):
        p.diffuse()
        assert p.rho.min() >= 0.0
    assert p.mass == pytest.approx(start, rel=1e-12)
    assert np.all(p.rho[~p.open] == 0.0)  # nothing leaks into an obstacle
    if wind == (0.0, 0.0):
        assert p.rho.max() < 0.5 * peak  # it has spread out


def _moments(p: Plume) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (2,) and covariance (2,2) of the density."""
    c, w = p.centres().reshape(-1, 2), p.rho.ravel() / p.rho.sum()
    mean = w @ c
    d = c - mean
    return mean, (w[:, None] * d).T @ d


@pytest.mark.parametrize("cell", [1.0, 2.0])
def test_instantaneous_release_matches_the_analytic_gaussian(cell):
    """A mass M released in one cell spreads as M exp(-r^2 / (4 sigma t)) / (4 pi sigma t)
    (the solution of eq. 22): the scheme's spread is exactly 2 sigma t per axis (a
    one-cell release has none of its own), and after 40 s with sigma = 1 the density is
    within 0.5 % of the peak of the analytic one, on the grid of config/source_obstacles.yaml
    (dq = 2) too."""
    p = plume(diffusion=1.0, cell=cell, field=(0.0, 0.0, 101.0 * cell, 101.0 * cell))
    mass = 1000.0
    p.rho[50, 50] = mass / p.params.cell**2
    t = 40.0
    for _ in range(int(t)):
        p.diffuse()
    _, cov = _moments(p)
    np.testing.assert_allclose(cov, 2.0 * t * np.eye(2), atol=1e-6)
    c = p.centres() - 50.5 * cell
    r2 = (c**2).sum(axis=-1)
    exact = mass * np.exp(-r2 / (4.0 * t)) / (4.0 * np.pi * t)
    err = np.abs(p.rho - exact).max()
    assert err <= 0.005 * exact.max()
    assert p.mass == pytest.approx(mass, rel=1e-12)


@pytest.mark.parametrize("wind", [(1.0, 0.0), (-0.8, 0.5), (1.0, 1.0)])
def test_a_puff_in_wind_spreads_by_the_diffusion_alone_and_drifts_with_the_wind(wind):
    """The solution of eq. (22) with advection: a puff drifts by w t and spreads by
    2 sigma t per axis, uncorrelated, whatever the wind (the upwind scheme's own diffusion
    taken off, core/plume.py); sigma = 1, dq = 2 as in config/source_obstacles.yaml.
    Uncorrected, a wind of 1 m/s spread it along x as with sigma = 1.83."""
    p = plume(diffusion=1.0, cell=2.0, wind=wind, field=(0.0, 0.0, 200.0, 200.0))
    mass = 1000.0
    p.rho[40, 40] = mass / p.params.cell**2
    start = p.centres()[40, 40]
    t = 30.0
    for _ in range(int(t)):
        p.diffuse()
    mean, cov = _moments(p)
    np.testing.assert_allclose(mean - start, np.array(wind) * t, atol=1e-6)
    np.testing.assert_allclose(cov, 2.0 * t * np.eye(2), atol=1e-6)
    r2 = ((p.centres() - start - np.array(wind) * t) ** 2).sum(axis=-1)
    exact = mass * np.exp(-r2 / (4.0 * t)) / (4.0 * np.pi * t)
    # upwind skews it (third cumulant ~ w t dq^2): 6 % of the peak at wind (1, 1), where the
    # scheme's own diffusion is 7/8 of sigma; uncorrected the error was 20-50 %
    assert np.abs(p.rho - exact).max() <= 0.07 * exact.max()


def test_a_wind_the_grid_diffuses_more_than_sigma_is_refused():
    """The upwind scheme alone diffuses by |w| dq / 2 (1 - |c|): more than sigma cannot be
    taken off, and `wind_problem` says so, naming the largest plume_cell that would do."""
    assert wind_problem(1.0, (1.0, 0.0), 2.0, 1.0) == ""
    assert wind_problem(1.0, (0.0, 0.0), 2.0, 1.0) == ""
    problem = wind_problem(1.0, (0.0, -2.0), 2.0, 1.0)
    assert "along y" in problem and "plume_cell at most 2 sigma / |w| = 1 m" in problem


def test_field_stays_non_negative_from_a_spiky_start_and_with_wind():
    p = plume(diffusion=0.5, cell=1.0, wind=(3.0, 2.0))
    p.rho[::7, ::5] = 1e6
    for _ in range(50):
        p.diffuse()
        assert p.rho.min() >= 0.0


def test_wind_carries_the_centre_of_mass():
    """Upwind advection moves the centre of mass with the wind (w t)."""
    p = plume(diffusion=0.2, cell=1.0, wind=(1.0, 0.5), field=(0.0, 0.0, 200.0, 200.0))
    p.rho[40, 40] = 100.0
    c = p.centres()
    before = (p.rho[..., None] * c).sum(axis=(0, 1)) / p.rho.sum()
    for _ in range(30):
        p.diffuse()
    after = (p.rho[..., None] * c).sum(axis=(0, 1)) / p.rho.sum()
    np.testing.assert_allclose(after - before, [30.0, 15.0], atol=0.05)


def test_emission_adds_rate_dt_and_sampling_interpolates():
    p = plume()
    p.emit(np.array([10.3, 20.8]))
    assert p.mass == pytest.approx(50.0)
    com = (p.rho[..., None] * p.centres()).sum(axis=(0, 1)) / p.rho.sum()
    np.testing.assert_allclose(com, [10.3, 20.8], atol=1e-9)  # bilinear: the mean is kept
    p.rho[:] = 0.0
    p.rho[4, 4], p.rho[5, 4] = 1.0, 3.0
    assert p.sample(np.array([[5.0, 4.5]]))[0] == pytest.approx(2.0)  # halfway between centres


def test_emission_next_to_an_obstacle_goes_to_open_cells_only():
    p = plume()
    field = ObstacleField(parse_obstacles("disk(20, 20, 5)"), FIELD, 1.0)
    p.set_open(field.open_cells(p.centres()))
    p.emit(np.array([25.2, 20.0]))
    assert p.mass == pytest.approx(50.0)
    assert np.all(p.rho[~p.open] == 0.0)


def test_a_release_next_to_the_border_matches_the_method_of_images():
    """Zero flux across the field border is a mirror at the border face: a puff released
    in the fourth cell from x = 0 is the free Gaussian plus its image about x = 0 (within
    0.5 % of the peak after 30 s; an absorbing or a leaky border would miss by far more)."""
    p = plume(diffusion=1.0, cell=2.0, field=(0.0, 0.0, 200.0, 200.0))
    p.rho[3, 50] = 1000.0 / p.params.cell**2
    x0, y0 = p.centres()[3, 50]
    t = 30.0
    for _ in range(int(t)):
        p.diffuse()
    c = p.centres()

    def gauss(cx):
        r2 = (c[..., 0] - cx) ** 2 + (c[..., 1] - y0) ** 2
        return 1000.0 * np.exp(-r2 / (4.0 * t)) / (4.0 * np.pi * t)

    exact = gauss(x0) + gauss(-x0)
    assert np.abs(p.rho - exact).max() <= 0.005 * exact.max()
