"""Plain records exchanged between nodes and the world, as fixed-width float64 rows.

Pure numpy: the algorithm core and the reference simulator use these layouts without ROS,
and `mstrack_msgs_py.wire` puts the very same rows into standard ROS 2 messages.
The column meaning of every row is documented in `WIRE.md` beside this package.
"""

from __future__ import annotations

import numpy as np

STATE_DIM = 4  # target state [x, y, vx, vy]
MAX_WAKE = 8  # wake slots in one report; further wakes wait for the next step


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


def validate_reports(rows: np.ndarray, max_rows: int) -> tuple[np.ndarray, int]:
    """Keep only well-formed report rows: finite, integral non-negative id, 0/1 flags.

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
    ok &= rows[:, c.NOISE_VAR] > 0
    return rows[ok], int(np.count_nonzero(~ok))
