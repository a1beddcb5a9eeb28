"""The lossy radio receiver (mstrack_node/radio.py) and `mstrack sim --drop`."""

from __future__ import annotations

import numpy as np
import pytest

from mstrack_msgs_py.records import ReportColumns as Rep
from mstrack_msgs_py.records import empty_reports
from mstrack_node.core.tracker import TrackerParams
from mstrack_node.radio import LossyReceiver, capped_params, drop_draws
from mstrack_world.reference_sim import simulate
from mstrack_world.scenario import load_scenario


def _rows(ids, xy, step=0):
    rows = empty_reports(len(ids))
    rows[:, Rep.ID] = ids
    rows[:, Rep.STEP] = step
    rows[:, Rep.X : Rep.Y + 1] = xy
    rows[:, Rep.NOISE_VAR] = 0.1
    return rows


def test_drop_draws_are_fixed_by_the_key_and_uniform():
    senders = np.arange(2000)
    a = drop_draws(3, 7, 11, senders)
    np.testing.assert_array_equal(a[::-1], drop_draws(3, 7, 11, senders[::-1]))
    assert not np.array_equal(a, drop_draws(3, 8, 11, senders))
    assert not np.array_equal(a, drop_draws(3, 7, 12, senders))
    assert not np.array_equal(a, drop_draws(4, 7, 11, senders))
    assert a.min() >= 0.0 and a.max() < 1.0
    assert abs(np.mean(a < 0.2) - 0.2) < 0.03


def test_no_loss_keeps_every_row_and_does_not_cap():
    rx = LossyReceiver(0, 0.0, 1, comm_radius=30.0, max_step=3.0)
    rows = _rows([0, 1, 2], [[0, 0], [10, 0], [100, 100]])
    kept, cap = rx.receive(0, np.array([0.0, 0.0]), rows)
    np.testing.assert_array_equal(kept, rows)
    assert cap == 3.0


def test_own_report_always_gets_through():
    rx = LossyReceiver(5, 1.0, 1, comm_radius=30.0, max_step=3.0)
    kept, cap = rx.receive(0, np.array([0.0, 0.0]), _rows([5, 6], [[0, 0], [10, 0]]))
    assert kept[:, Rep.ID].tolist() == [5]
    assert cap == 0.0  # node 6 was never heard: hold still


def test_cap_from_the_stand_in_keeps_the_edge_within_comm_radius():
    """i heard j at distance 20 m two steps ago and loses j's report now: j is now at most
    20 + 2*3 = 26 m away, so i may move (30 - 26) / 2 = 2 m; far nodes impose nothing."""
    rx = LossyReceiver(0, 0.0, 1, comm_radius=30.0, max_step=3.0)
    rx.receive(0, np.array([0.0, 0.0]), _rows([0, 1, 2], [[0, 0], [20, 0], [80, 0]]))
    rx.probability = 1.0
    kept, cap = rx.receive(2, np.array([0.0, 0.0]), _rows([0, 1, 2], [[0, 0], [23, 0], [80, 0]]))
    assert kept[:, Rep.ID].tolist() == [0]
    assert cap == pytest.approx(2.0)
    assert rx.dropped == 2
    # worst case: j moved 6 m straight away and then keeps within r_c/2 of the midpoint
    i_new, j_now = np.array([-2.0, 0.0]), np.array([26.0, 0.0])
    j_new = 0.5 * (np.zeros(2) + j_now) + np.array([15.0, 0.0])
    assert np.linalg.norm(j_new - i_new) <= 30.0 + 1e-12


def test_capped_params():
    p = TrackerParams(max_speed=3.0, dt=1.0)
    assert capped_params(p, 3.0) is p
    assert capped_params(p, 1.5).max_speed == pytest.approx(1.5)
    assert capped_params(p, 0.0).mobile is False


def test_sim_with_a_loss_that_never_happens_equals_the_batch_path():
    """The per-node path of `mstrack sim --drop` (one core call per node, as in the rclpy
    node) gives the batch path's run when nothing is lost."""
    base = {"steps": 60, "seed": 2}
    _, batch = simulate(load_scenario("config/point_target.yaml", base))
    never = {**base, "drop_probability": 1e-300}
    _, lossy = simulate(load_scenario("config/point_target.yaml", never))
    np.testing.assert_array_equal(batch["active"], lossy["active"])
    for key in ("nodes", "node_estimate"):
        np.testing.assert_allclose(batch[key], lossy[key], rtol=0, atol=1e-9, err_msg=key)


@pytest.mark.parametrize("seed", [1, 3])
def test_sim_with_twenty_percent_loss_stays_connected_and_covers(seed):
    """--drop 0.2 on config/point_target.yaml: connected = 1.0, coverage >= 0.9."""
    summary, _ = simulate(
        load_scenario(
            "config/point_target.yaml",
            {"seed": seed, "drop_probability": 0.2, "drop_seed": seed},
        )
    )
    assert summary["connected"] == 1.0
    assert summary["coverage"] >= 0.9
    assert summary["radio_lost_reports"] > 0
