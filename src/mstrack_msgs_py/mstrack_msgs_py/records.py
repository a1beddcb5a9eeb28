"""Plain records exchanged between nodes and the world, as fixed-width float64 rows.

Pure numpy: the algorithm core and the reference simulator use these layouts without ROS,
and `mstrack_msgs_py.wire` puts the very same rows into standard ROS 2 messages.
The column meaning of every row is documented in `WIRE.md` beside this package.
"""

from __future__ import annotations

import numpy as np

STATE_DIM = 4  # target state [x, y, vx, vy]
MAX_WAKE = 8  # wake slots in one report; further wakes wait for the next step
# what a reported estimate may hold (beyond these a filter's arithmetic overflows or loses
# all precision): |mean| entries, covariance eigenvalues, and their ratio
MAX_ABS_MEAN = 1e6
MIN_COV_EIGENVALUE, MAX_COV_EIGENVALUE = 1e-12, 1e12
MAX_COV_CONDITION = 1e12
# what a measurement may be: |z| and its noise variance (the scenario's limits keep an
# amplitude below 2e9 and noise_var in [1e-9, 1e6]; a neighbour's z of 1e155 overflowed
# (z - h)^2 in the filter, and 1e20 with a variance of 1e-300 the iekf update: the
# receiver's track became NaN for good)
MAX_ABS_MEASUREMENT = 1e30
MIN_NOISE_VAR, MAX_NOISE_VAR = 1e-12, 1e12


class ReportColumns:
    """Column indices of one node's report (one row of the radio bundle)."""

    ID = 0
    STEP = 1
    X = 2
    Y = 3
    DETECTED = 4
    Z = 5
    NOISE_VAR = 6
    ACTIVE = 7
    MEAN = slice(8, 8 + STATE_DIM)
    COV = slice(8 + STATE_DIM, 8 + STATE_DIM + STATE_DIM * STATE_DIM)
    WAKE = slice(8 + STATE_DIM + STATE_DIM**2, 8 + STATE_DIM + STATE_DIM**2 + MAX_WAKE)
    WIDTH = 8 + STATE_DIM + STATE_DIM**2 + MAX_WAKE


class ObservationColumns:
    """Column indices of the world's per-step observation for one node."""

    STEP = 0
    X = 1
    Y = 2
    DETECTED = 3
    Z = 4
    NOISE_VAR = 5
    WIDTH = 6


NO_WAKE = -1.0  # filler of unused wake slots


def empty_reports(count: int) -> np.ndarray:
    """Rows of `count` reports with no estimate and no wake targets."""
    rows = np.zeros((count, ReportColumns.WIDTH))
    rows[:, ReportColumns.WAKE] = NO_WAKE
    return rows


def valid_estimates(mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Which estimates (..., STATE_DIM) and (..., STATE_DIM, STATE_DIM) a filter can take: a
    finite mean within MAX_ABS_MEAN and a symmetric positive definite covariance with
    eigenvalues in [MIN_COV_EIGENVALUE, MAX_COV_EIGENVALUE] and condition <= MAX_COV_CONDITION."""
    finite = np.isfinite(mean).all(axis=-1) & np.isfinite(cov).all(axis=(-2, -1))
    ok = finite & (np.abs(np.where(finite[..., None], mean, 0.0)).max(axis=-1) <= MAX_ABS_MEAN)
    c = np.where(finite[..., None, None], cov, 0.0)
    scale = np.abs(c).max(axis=(-2, -1))
    # a valid covariance's largest entry lies in the eigenvalue bounds: outside, no overflow
    ok &= (scale >= MIN_COV_EIGENVALUE) & (scale <= MAX_COV_EIGENVALUE)
    scale = np.where(ok, scale, 1.0)
    unit = np.where(ok[..., None, None], c / scale[..., None, None], 0.0)
    ok &= np.abs(unit - np.swapaxes(unit, -1, -2)).max(axis=(-2, -1)) <= 1e-9
    e = np.linalg.eigvalsh(0.5 * (unit + np.swapaxes(unit, -1, -2)))
    lo, hi = e[..., 0], e[..., -1]
    ok &= (lo * scale >= MIN_COV_EIGENVALUE) & (hi * scale <= MAX_COV_EIGENVALUE)
    return ok & (hi <= MAX_COV_CONDITION * np.maximum(lo, 0.0))


def valid_measurements(z: np.ndarray, noise_var: np.ndarray) -> np.ndarray:
    """Which measurements a filter can take: |z| within MAX_ABS_MEASUREMENT and a noise
    variance in [MIN_NOISE_VAR, MAX_NOISE_VAR] (NaN fails both)."""
    return (
        (np.abs(z) <= MAX_ABS_MEASUREMENT)
        & (noise_var >= MIN_NOISE_VAR)
        & (noise_var <= MAX_NOISE_VAR)
    )


def validate_reports(rows: np.ndarray, max_rows: int) -> tuple[np.ndarray, int]:
    """Keep only well-formed report rows: finite, integral non-negative id, 0/1 flags,
    a measurement a filter can take (`valid_measurements`), and for an active row an
    estimate a filter can take (`valid_estimates`).

    Returns the kept rows and the number of rows dropped.
    """
    rows = np.asarray(rows, dtype=float)
    if rows.ndim != 2 or rows.shape[1] != ReportColumns.WIDTH or rows.shape[0] > max_rows:
        return np.zeros((0, ReportColumns.WIDTH)), int(rows.shape[0]) if rows.ndim == 2 else 1
    c = ReportColumns
    ok = np.all(np.isfinite(rows), axis=1)
    ok &= rows[:, c.ID] >= 0
    ok &= rows[:, c.ID] == np.floor(rows[:, c.ID])
    ok &= np.isin(rows[:, c.DETECTED], (0.0, 1.0))
    ok &= np.isin(rows[:, c.ACTIVE], (0.0, 1.0))
    ok &= valid_measurements(rows[:, c.Z], rows[:, c.NOISE_VAR])
    active = ok & (rows[:, c.ACTIVE] == 1.0)
    if active.any():
        est = rows[active]
        cov = est[:, c.COV].reshape(-1, STATE_DIM, STATE_DIM)
        ok[active] = valid_estimates(est[:, c.MEAN], cov)
    return rows[ok], int(np.count_nonzero(~ok))
