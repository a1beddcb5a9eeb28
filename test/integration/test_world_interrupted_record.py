"""Integration: a world interrupted while it adds a step to its record (Ctrl-C lands
anywhere in a callback) writes the whole steps before it, not arrays of unequal length."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from helpers_in_process import nodes_in_process

from mstrack_world.scenario import load_scenario

pytestmark = pytest.mark.integration

NODES = 3


def test_a_step_cut_while_it_was_recorded_is_left_out_of_what_is_written(tmp_path):
    """It used to reach summarize with `target` one row longer than `nodes`: a ValueError,
    and nothing of the run written."""
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 60})
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, _, executor, _):
        guard = time.monotonic() + 60.0
        while len(world.recorder.rows.get("t", [])) < 4:
            assert not world.done.done() and time.monotonic() < guard, "no steps recorded"
            executor.spin_once(timeout_sec=0.01)
        rows = world.recorder.rows
        steps = len(rows["t"])
        for key in ("t", "target", "target_velocity"):  # the next step, cut after these
            rows[key].append(rows[key][-1])
        world.output_dir = str(tmp_path)
        world.write_outputs()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["steps"] == steps and summary["complete"] is False
    arrays = np.load(tmp_path / "run.npz")
    assert {arrays[k].shape[0] for k in arrays.files} == {steps}
