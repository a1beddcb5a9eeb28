"""Small batched matrix products with a fixed summation order.

Each entry is a plain sum of at most a few terms, so the result for one node does not
depend on how many other nodes share the batch: the rclpy node (batch of one) and the
reference simulator (batch of all) get bit-identical numbers.
"""

from __future__ import annotations

import numpy as np


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched a @ b over the last two axes."""
    return (a[..., :, :, None] * b[..., None, :, :]).sum(axis=-2)


def matvec(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched a @ x for matrices (..., n, m) and vectors (..., m)."""
    return (a * x[..., None, :]).sum(axis=-1)


def quadratic(a: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched x^T a x."""
    return (x * matvec(a, x)).sum(axis=-1)


def planar_norm(v: np.ndarray) -> np.ndarray:
    """Euclidean length of planar vectors (..., 2): the same bits as summing their squares
    over the last axis, several times faster than numpy's reduction over a length-2 axis."""
    x, y = v[..., 0], v[..., 1]
    return np.sqrt(x * x + y * y)


def outer(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Batched outer product x y^T."""
    return x[..., :, None] * y[..., None, :]


def det2(m: np.ndarray) -> np.ndarray:
    """Determinant of (..., 2, 2) matrices."""
    return m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]


def inv2(m: np.ndarray) -> np.ndarray:
    """Inverse of (..., 2, 2) matrices by the adjugate."""
    out = np.empty_like(m)
    d = det2(m)
    out[..., 0, 0] = m[..., 1, 1] / d
    out[..., 1, 1] = m[..., 0, 0] / d
    out[..., 0, 1] = -m[..., 0, 1] / d
    out[..., 1, 0] = -m[..., 1, 0] / d
    return out


def symmetrize(m: np.ndarray) -> np.ndarray:
    """(m + m^T) / 2 over the last two axes."""
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def major_axis_variance(m: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of symmetric (..., 2, 2) matrices, in closed form."""
    half_trace = 0.5 * (m[..., 0, 0] + m[..., 1, 1])
    half_diff = 0.5 * (m[..., 0, 0] - m[..., 1, 1])
    return half_trace + np.sqrt(half_diff * half_diff + m[..., 0, 1] * m[..., 1, 0])
