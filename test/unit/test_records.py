"""Report rows: layout and the validation that keeps malformed radio reports out."""

import numpy as np

from mstrack_msgs_py.records import NO_WAKE, ReportColumns, empty_reports, validate_reports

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


def test_validate_reports_rejects_wrong_shape_or_too_many_rows():
    """A bundle of the wrong width or with more rows than allowed is dropped as a whole."""
    kept, dropped = validate_reports(good_rows(4)[:, :-1], max_rows=10)
    assert kept.shape == (0, C.WIDTH) and dropped == 4
    kept, dropped = validate_reports(good_rows(4), max_rows=3)
    assert kept.shape == (0, C.WIDTH) and dropped == 4
    kept, dropped = validate_reports(np.zeros(5), max_rows=3)
    assert kept.shape == (0, C.WIDTH) and dropped == 1
