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
(with at least half its own): stable and non-negative.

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
    return max(1, math.ceil(rate * dt - 1e-9))  # exactly 1/4 is allowed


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
        for _ in range(self.n_sub):
            # eq. (23): flux lam * (rho_j - rho_i) across each open face; + upwind advection
            fx = lam * (rho[1:, :] - rho[:-1, :])
            fy = lam * (rho[:, 1:] - rho[:, :-1])
            if cx:
                fx = fx - (cx * rho[:-1, :] if cx > 0 else cx * rho[1:, :])
            if cy:
                fy = fy - (cy * rho[:, :-1] if cy > 0 else cy * rho[:, 1:])
            fx = np.where(face_x, fx, 0.0)
            fy = np.where(face_y, fy, 0.0)
            new = rho.copy()
            new[:-1, :] += fx
            new[1:, :] -= fx
            new[:, :-1] += fy
            new[:, 1:] -= fy
            rho = np.maximum(new, 0.0)  # only rounding can go below zero
        self.rho = rho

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
