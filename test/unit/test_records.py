"""Report rows: layout and the validation that keeps malformed radio reports out."""

import numpy as np

from mstrack_msgs_py.records import (
    MAX_ABS_MEASUREMENT,
    MAX_NOISE_VAR,
    MIN_NOISE_VAR,
    NO_WAKE,
    ReportColumns,
    empty_reports,
    valid_estimates,
    validate_reports,
)

C = ReportColumns


def good_rows(count):
    rows = empty_reports(count)
    rows[:, C.ID] = np.arange(count)
    rows[:, C.NOISE_VAR] = 0.1
    return rows


def test_report_columns_tile_the_row_without_overlap():
    """ID..ACTIVE, MEAN, COV and WAKE cover 0..WIDTH-1 exactly once."""
    cols = list(range(C.ACTIVE + 1))
    for s in (C.MEAN, C.COV, C.WAKE):
        cols += list(range(s.start, s.stop))
    assert cols == list(range(C.WIDTH))


def test_empty_reports_have_no_wake_targets():
    """Unused wake slots hold NO_WAKE."""
    rows = empty_reports(3)
    assert rows.shape == (3, C.WIDTH)
    np.testing.assert_array_equal(rows[:, C.WAKE], NO_WAKE)


def test_validate_reports_drops_malformed_rows():
    """Non-finite values, bad ids, non-0/1 flags and non-positive noise are dropped."""
    rows = good_rows(7)
    rows[1, C.Z] = np.nan
    rows[2, C.ID] = -1
    rows[3, C.ID] = 2.5
    rows[4, C.DETECTED] = 0.5
    rows[5, C.NOISE_VAR] = 0.0
    kept, dropped = validate_reports(rows, max_rows=10)
    assert dropped == 5
    np.testing.assert_array_equal(kept[:, C.ID], [0.0, 6.0])


def test_validate_reports_drops_measurements_no_filter_can_take():
    """|z| beyond MAX_ABS_MEASUREMENT or a noise variance outside [MIN_NOISE_VAR,
    MAX_NOISE_VAR] is dropped; the bounds themselves are kept."""
    rows = good_rows(7)
    rows[1, C.Z] = 1e300
    rows[2, C.Z] = -1e31
    rows[3, C.NOISE_VAR] = 1e-300
    rows[4, C.NOISE_VAR] = 1e13
    rows[5, [C.Z, C.NOISE_VAR]] = MAX_ABS_MEASUREMENT, MIN_NOISE_VAR
    rows[6, [C.Z, C.NOISE_VAR]] = -MAX_ABS_MEASUREMENT, MAX_NOISE_VAR
    kept, dropped = validate_reports(rows, max_rows=10)
    assert dropped == 4
    np.testing.assert_array_equal(kept[:, C.ID], [0.0, 5.0, 6.0])


def test_validate_reports_rejects_wrong_shape_or_too_many_rows():
    """A bundle of the wrong width or with more rows than allowed is dropped as a whole."""
    kept, dropped = validate_reports(good_rows(4)[:, :-1], max_rows=10)
    assert kept.shape == (0, C.WIDTH) and dropped == 4
    kept, dropped = validate_reports(good_rows(4), max_rows=3)
    assert kept.shape == (0, C.WIDTH) and dropped == 4
    kept, dropped = validate_reports(np.zeros(5), max_rows=3)
    assert kept.shape == (0, C.WIDTH) and dropped == 1


def _active_rows(covs: list[np.ndarray], means: list[np.ndarray] | None = None) -> np.ndarray:
    rows = good_rows(len(covs))
    rows[:, C.ACTIVE] = 1.0
    for k, cov in enumerate(covs):
        rows[k, C.COV] = np.asarray(cov, float).reshape(-1)
        rows[k, C.MEAN] = [30.0, 40.0, 1.0, -1.0] if means is None else means[k]
    return rows


def test_validate_reports_drops_estimates_no_filter_can_take():
    """An active row's covariance must be symmetric positive definite and of bounded
    eigenvalues and condition, and its mean bounded: each forged case is dropped, while
    the extremes a real filter reports (the source tracker's 1e-9 floor) are kept."""
    good = np.diag([4.0, 3.0, 0.5, 0.25])
    floor = np.diag([1e-9, 1e-9, 1e-9, 1e-9])
    skew = good.copy()
    skew[0, 1] = 1.0
    indefinite = good.copy()
    indefinite[0, 1] = indefinite[1, 0] = 10.0
    covs = [
        good,
        floor,
        np.zeros((4, 4)),
        -good,
        indefinite,
        skew,
        1e300 * np.eye(4),
        1e-300 * np.eye(4),
        np.diag([1e11, 1.0, 1.0, 1e-6]),  # condition 1e17
        np.full((4, 4), 1.7e308),
        good,
    ]
    means = [[30.0, 40.0, 1.0, -1.0]] * 10 + [[1e300, 0.0, 0.0, 0.0]]
    with np.errstate(all="raise"):  # and no overflow on the way
        kept, dropped = validate_reports(_active_rows(covs, means), max_rows=20)
    np.testing.assert_array_equal(kept[:, C.ID], [0.0, 1.0])
    assert dropped == 9
    # an inactive row carries no estimate: its (zero) covariance is not checked
    rows = _active_rows([np.zeros((4, 4))])
    rows[0, C.ACTIVE] = 0.0
    assert validate_reports(rows, max_rows=2)[1] == 0


def test_valid_estimates_matches_a_row_by_row_check():
    """The vectorized test agrees with numpy's Cholesky and eigenvalues row by row."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(200, 4, 4)) * rng.choice([1e-7, 1.0, 1e7], size=(200, 1, 1))
    covs = a @ np.swapaxes(a, -1, -2) + rng.choice([-1.0, 0.0, 1e-3], size=(200, 1, 1)) * np.eye(4)
    means = rng.normal(size=(200, 4)) * 10.0
    ok = valid_estimates(means, covs)
    for cov, flag in zip(covs, ok, strict=True):
        e = np.linalg.eigvalsh(cov)
        want = 1e-12 <= e[0] and e[-1] <= 1e12 and e[-1] / e[0] <= 1e12
        assert flag == want
        if flag:
            np.linalg.cholesky(cov)
    assert 20 < ok.sum() < 180
