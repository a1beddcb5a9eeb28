"""The gas plume: a density field on a grid of square cells over the field (paper Section IV).

rho is advanced by the explicit scheme of eq. (23) written in flux form: across every open
face between two open cells flows sigma * dt_s / dq^2 * (rho_j - rho_i) per sub-step, and
nothing flows across the field border or into an obstacle cell (zero flux), so the total
mass changes only by what the source emits. The scheme is stable and keeps rho >= 0 when
lambda = sigma dt_s / dq^2 <= 1/4 (2-D). At the limit itself a cell's own weight 1 - 4 lambda
vanishes and a point release splits into a checkerboard (stable, but each cell then holds
twice or nothing), so the world keeps lambda <= 1/8: n = ceil(8 sigma dt / dq^2) sub-steps
of dt_s = dt / n per step.

Beyond the paper, an optional uniform wind w adds first-order upwind advection across the
same open faces; the sub-steps then satisfy 4 lambda + (|wx| + |wy|) dt_s / dq <= 1/2,
which keeps every cell's update a convex combination of its and its neighbours' values
(with at least half its own): stable and non-negative. Upwind advection diffuses by itself:
a sub-step of Courant number c = w dt_s / dq spreads a puff by (|c| - c^2) dq^2 along w, a
numerical diffusion |w| dq / 2 (1 - |c|) on top of sigma (with sigma = 1, dq = 2 and a wind
of 1 m/s the plume spread along the wind as with sigma = 1.83). With wind the diffusion
of each axis is therefore lowered by that amount, and the sub-step is split, first x then
y, so that the two axes spread independently (unsplit, the wind would skew the puff by
-wx wy dt_s per second): a puff then spreads by exactly 2 sigma t per axis and drifts by
w t, as eq. (22) with advection, and as the nodes' model (mstrack_node/core/source.py)
assumes. `wind_problem` refuses a wind whose numerical diffusion alone exceeds sigma.

The source emits `rate` (mass per second) at its current position each step: rate * dt
deposited bilinearly on the four nearest open cell centres (the weights of closed cells
go to the open ones). Moving obstacles: a cell an obstacle covers keeps its mass, frozen,
until it is uncovered, so mass is conserved then too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlumeParams:
    """Grid and physics of the plume."""

    field: tuple[float, float, float, float]
    cell: float  # dq (m)
    diffusion: float  # sigma (m^2/s)
    rate: float  # source emission (mass/s)
    wind: tuple[float, float] = (0.0, 0.0)  # m/s


def substeps(diffusion: float, wind: tuple[float, float], cell: float, dt: float) -> int:
    """Sub-steps per step that keep the scheme stable and non-negative (module docstring)."""
    rate = 8.0 * diffusion / cell**2 + 2.0 * (abs(wind[0]) + abs(wind[1])) / cell
    return max(1, math.ceil(rate * dt - 1e-9))  # exactly 1/8 (4 lambda + CFL = 1/2) is allowed


def axis_lambdas(
    diffusion: float, wind: tuple[float, float], cell: float, dt_s: float
) -> tuple[float, float]:
    """Per-axis diffusion numbers sigma dt_s / dq^2 less the upwind scheme's own diffusion
    (|c| - c^2) / 2 per sub-step, c the axis's Courant number (module docstring)."""
    lam = diffusion * dt_s / cell**2
    c = [w * dt_s / cell for w in wind]
    return lam - 0.5 * (abs(c[0]) - c[0] ** 2), lam - 0.5 * (abs(c[1]) - c[1] ** 2)


def wind_problem(diffusion: float, wind: tuple[float, float], cell: float, dt: float) -> str:
    """Why the grid cannot carry this wind at this diffusion, or "" when it can: the upwind
    scheme's numerical diffusion |w| dq / 2 (1 - |c|) must not exceed sigma."""
    dt_s = dt / substeps(diffusion, wind, cell, dt)
    lams = axis_lambdas(diffusion, wind, cell, dt_s)
    for axis, lam in enumerate(lams):
        if lam < -1e-12:
            w = abs(wind[axis])
            return (
                f"a wind of {w:g} m/s along {'xy'[axis]} diffuses the plume on a grid of "
                f"{cell:g} m by {w * cell / 2 * (1 - w * dt_s / cell):.3g} m^2/s by itself, "
                f"more than sigma = {diffusion:g} m^2/s; allowed: plume_cell at most "
                f"2 sigma / |w| = {2 * diffusion / w:.3g} m (or a larger diffusion)"
            )
    return ""


class Plume:
    """Density grid rho[ix, iy] with cell centres field_min + (i + 1/2) dq."""

    def __init__(self, params: PlumeParams, dt: float) -> None:
        self.params = params
        self.dt = dt
        f = params.field
        self.nx = max(1, int(round((f[2] - f[0]) / params.cell)))
        self.ny = max(1, int(round((f[3] - f[1]) / params.cell)))
        self.origin = np.array(f[:2], float)
        self.rho = np.zeros((self.nx, self.ny))
        self.open = np.ones((self.nx, self.ny), bool)
        self.n_sub = substeps(params.diffusion, params.wind, params.cell, dt)

    def centres(self) -> np.ndarray:
        """Cell centres (nx, ny, 2)."""
        q = self.params.cell
        x = self.origin[0] + (np.arange(self.nx) + 0.5) * q
        y = self.origin[1] + (np.arange(self.ny) + 0.5) * q
        gx, gy = np.meshgrid(x, y, indexing="ij")
        return np.stack([gx, gy], axis=-1)

    @property
    def mass(self) -> float:
        """Total mass sum(rho) dq^2."""
        return float(self.rho.sum() * self.params.cell**2)

    def set_open(self, open_cells: np.ndarray) -> None:
        """Mark the cells outside obstacles (no-flux cells elsewhere)."""
        self.open = np.asarray(open_cells, bool)

    def diffuse(self) -> None:
        """Advance rho by one step dt: n_sub sub-steps of eq. (23) (+ upwind wind)."""
        p = self.params
        dts = self.dt / self.n_sub
        lam = p.diffusion * dts / p.cell**2
        cx, cy = p.wind[0] * dts / p.cell, p.wind[1] * dts / p.cell
        face_x = self.open[1:, :] & self.open[:-1, :]
        face_y = self.open[:, 1:] & self.open[:, :-1]
        rho = self.rho
        if cx or cy:
            self.rho = self._advect_diffuse(rho, dts, cx, cy, face_x, face_y)
            return
        for _ in range(self.n_sub):
            # eq. (23): flux lam * (rho_j - rho_i) across each open face
            fx = np.where(face_x, lam * (rho[1:, :] - rho[:-1, :]), 0.0)
            fy = np.where(face_y, lam * (rho[:, 1:] - rho[:, :-1]), 0.0)
            new = rho.copy()
            new[:-1, :] += fx
            new[1:, :] -= fx
            new[:, :-1] += fy
            new[:, 1:] -= fy
            rho = np.maximum(new, 0.0)  # only rounding can go below zero
        self.rho = rho

    def _advect_diffuse(
        self,
        rho: np.ndarray,
        dts: float,
        cx: float,
        cy: float,
        face_x: np.ndarray,
        face_y: np.ndarray,
    ) -> np.ndarray:
        """n_sub sub-steps with wind, split x then y, each axis's diffusion lowered by the
        upwind scheme's own (module docstring)."""
        p = self.params
        lam_x, lam_y = axis_lambdas(p.diffusion, p.wind, p.cell, dts)
        lam_x, lam_y = max(lam_x, 0.0), max(lam_y, 0.0)  # wind_problem refuses the rest
        for _ in range(self.n_sub):
            fx = lam_x * (rho[1:, :] - rho[:-1, :])  # flux from cell i+1 into cell i
            if cx:
                fx = fx - (cx * rho[:-1, :] if cx > 0 else cx * rho[1:, :])
            fx = np.where(face_x, fx, 0.0)
            new = rho.copy()
            new[:-1, :] += fx
            new[1:, :] -= fx
            rho = np.maximum(new, 0.0)
            fy = lam_y * (rho[:, 1:] - rho[:, :-1])
            if cy:
                fy = fy - (cy * rho[:, :-1] if cy > 0 else cy * rho[:, 1:])
            fy = np.where(face_y, fy, 0.0)
            new = rho.copy()
            new[:, :-1] += fy
            new[:, 1:] -= fy
            rho = np.maximum(new, 0.0)  # only rounding can go below zero
        return rho

    def _bilinear(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Corner cell indices (P,4,2) and weights (P,4) of bilinear interpolation between
        cell centres, clamped at the border."""
        q = self.params.cell
        g = (np.asarray(points, float).reshape(-1, 2) - self.origin) / q - 0.5
        g[:, 0] = np.clip(g[:, 0], 0.0, self.nx - 1.0)
        g[:, 1] = np.clip(g[:, 1], 0.0, self.ny - 1.0)
        i0 = np.minimum(np.floor(g).astype(int), [max(self.nx - 2, 0), max(self.ny - 2, 0)])
        f = g - i0
        idx = np.stack([i0, i0 + [1, 0], i0 + [0, 1], i0 + [1, 1]], axis=1)  # (P,4,2)
        idx[..., 0] = np.minimum(idx[..., 0], self.nx - 1)
        idx[..., 1] = np.minimum(idx[..., 1], self.ny - 1)
        w = np.stack(
            [
                (1 - f[:, 0]) * (1 - f[:, 1]),
                f[:, 0] * (1 - f[:, 1]),
                (1 - f[:, 0]) * f[:, 1],
                f[:, 0] * f[:, 1],
            ],
            axis=1,
        )
        return idx, w, f

    def emit(self, position: np.ndarray) -> None:
        """Deposit rate * dt at `position` on the nearest open cell centres (bilinear)."""
        idx, w, _ = self._bilinear(position)
        idx, w = idx[0], w[0]
        w = np.where(self.open[idx[:, 0], idx[:, 1]], w, 0.0)
        if w.sum() <= 0:  # every corner closed: the open cell nearest to the source
            centres = self.centres()[self.open]
            ij = np.argwhere(self.open)
            k = int(np.argmin(((centres - position) ** 2).sum(axis=1)))
            idx, w = ij[k : k + 1], np.ones(1)
        w = w / w.sum()
        amount = self.params.rate * self.dt / self.params.cell**2
        np.add.at(self.rho, (idx[:, 0], idx[:, 1]), amount * w)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Density at points (P,2): bilinear between open cell centres (closed corners get no
        weight; a point with only closed corners reads 0)."""
        idx, w, _ = self._bilinear(points)
        ok = self.open[idx[..., 0], idx[..., 1]]
        w = np.where(ok, w, 0.0)
        tot = w.sum(axis=1)
        val = (w * self.rho[idx[..., 0], idx[..., 1]]).sum(axis=1)
        return np.where(tot > 0, val / np.where(tot > 0, tot, 1.0), 0.0)
