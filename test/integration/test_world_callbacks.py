"""Integration: the world's uplink and control callbacks fed forged messages directly in a
running lockstep (no DDS timing): every message it does not take is counted, a second
control of a node in one step does not replace the first, and the counts stay a fixed set of
reasons however many ids and lines a sender makes up."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from helpers_in_process import (
    new_context_and_executor,
    nodes_in_process,
    report_msg,
    ros_parameters,
    sensor_node,
    spin_until_done,
)

from mstrack_msgs_py import wire
from mstrack_node.ros_parameters import ParameterError
from mstrack_world.scenario import load_scenario
from mstrack_world.world_node import WorldNode

pytestmark = pytest.mark.integration

NODES = 3


def test_the_world_counts_every_message_it_does_not_take_under_a_fixed_set_of_reasons():
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 60})
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, sensors, executor, _):
        guard = time.monotonic() + 60.0
        while not (world.phase == "cmds" and world.step >= 3 and world.controls):
            assert not world.done.done() and time.monotonic() < guard, "no step with a control"
            executor.spin_once(timeout_sec=0.01)
        j = next(iter(world.controls))
        first = world.controls[j].copy()
        world._on_cmd(j, wire.cmd_msg(world.step, world.dt, first + 1.0))
        np.testing.assert_array_equal(world.controls[j], first)
        assert world.dropped["duplicate control"] == 1
        # a report of this step after its reports closed, from a node already in
        world._on_uplink(report_msg(j, world.step, world.world.positions[j]))
        assert world.dropped["duplicate report"] == 1
        # made-up ids and lines: counted, each under one reason
        for i in range(NODES, NODES + 500):
            world._on_uplink(report_msg(i, world.step, world.world.positions[0]))
            world.absences.put(f"absent x{i}\n")
        world._take_absences()
        assert world.dropped["report from an unknown node id"] == 500
        assert world.dropped["malformed absence line"] == 500
        assert spin_until_done(executor, world.done, 60.0), "the run did not finish"
        # after the end, a report of the last step from any node is counted too
        before = sum(world.dropped.values())
        for i in range(NODES):
            world._on_uplink(report_msg(i, world.step, world.world.positions[i]))
        assert sum(world.dropped.values()) == before + NODES, dict(world.dropped)
        assert set(world.dropped) <= {
            "duplicate control",
            "duplicate report",
            "report after its step's reports closed",
            "report from an unknown node id",
            "malformed absence line",
        }, dict(world.dropped)


def test_a_world_that_could_not_write_its_output_dir_refuses_to_start(tmp_path):
    """Checked at the start, as `mstrack run --out` is: a world started by hand with such an
    output_dir ran the whole run and then died with a traceback, its record lost. A folder
    that can be written is left as it was until the end of the run."""
    (tmp_path / "file").write_text("x")
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES})
    values = {**scenario.world, **scenario.shared, "use_sim_time": False}
    with new_context_and_executor() as (context, _):
        bad = ros_parameters({**values, "output_dir": str(tmp_path / "file" / "run")})
        with pytest.raises(ParameterError, match="parameter 'output_dir': cannot write into"):
            WorldNode(context=context, parameter_overrides=bad)
        good = ros_parameters({**values, "output_dir": str(tmp_path / "new" / "run")})
        WorldNode(context=context, parameter_overrides=good).destroy_node()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_two_sensor_nodes_with_one_node_id_are_named():
    """A node_id given to two processes by hand: every step brings two reports of that node,
    which the world used to count only as 'duplicate report' (a warning every 5 s); it now
    says once what is most likely wrong, naming the id."""
    scenario = load_scenario(
        "config/point_target.yaml", {"nodes": NODES, "steps": 20, "step_deadline_s": 30.0}
    )
    with nodes_in_process(scenario, NODES, max_nodes=NODES) as (world, _, executor, context):
        executor.add_node(sensor_node(scenario, context, 1, max_nodes=NODES))
        assert spin_until_done(executor, world.done, 60.0), "the run did not finish"
        assert world.reported_twice == {1}
        assert world.dropped["duplicate report"] > 0 and not world.failed


def _five_steps_into_a_blocked_folder(out, temporary_folder, monkeypatch) -> WorldNode:
    """A 5-step lockstep run whose output folder `out` is blocked by a file once it has
    started, with `temporary_folder` as the rescue folders' parent while it runs (pytest's
    capture needs the real one afterwards); the ended world node."""
    import tempfile

    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 5})
    values = {**scenario.world, **scenario.shared, "use_sim_time": False, "output_dir": str(out)}
    with monkeypatch.context() as patch, new_context_and_executor() as (context, executor):
        patch.setattr(tempfile, "tempdir", str(temporary_folder))
        world = WorldNode(context=context, parameter_overrides=ros_parameters(values))
        for node in (world, *(sensor_node(scenario, context, i) for i in range(NODES))):
            executor.add_node(node)
        out.write_text("in the way")  # the folder cannot be made now
        assert spin_until_done(executor, world.done, 60.0), "the run did not finish"
    return world


def test_a_record_that_cannot_be_written_at_the_end_goes_to_a_new_folder(
    tmp_path, monkeypatch, capfd
):
    """A folder that became unwritable during the run (removed, a full disk): the world died
    in write_run with a traceback and the whole record was lost. Now it writes the record
    into a new folder, says where, and ends with code 1."""
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "run"
    world = _five_steps_into_a_blocked_folder(out, tmp_path / "tmp", monkeypatch)
    assert world.write_failed
    (rescue,) = (tmp_path / "tmp").iterdir()
    assert json.loads((rescue / "summary.json").read_text())["steps"] == 5
    assert (rescue / "run.npz").exists() and out.read_text() == "in the way"
    assert f"it is in {rescue} instead" in capfd.readouterr().err


def test_a_record_that_fits_neither_its_folder_nor_a_rescue_folder_is_said_lost(
    tmp_path, monkeypatch, capfd
):
    """Neither the run's folder nor the temporary folder can take the record (both paths
    blocked by files): the world says in one error line that the record of its 5 steps is
    lost, names both places and what would help, leaves no rescue folder, and ends with
    code 1 (write_failed), with no traceback."""
    blocked_tmp = tmp_path / "tmp"
    blocked_tmp.write_text("not a folder")
    out = tmp_path / "run"
    world = _five_steps_into_a_blocked_folder(out, blocked_tmp, monkeypatch)
    assert world.write_failed
    err = capfd.readouterr().err
    (line,) = [x for x in err.splitlines() if "the record of 5 steps is lost" in x]
    assert str(out) in line and str(blocked_tmp) in line, line
    assert "nor into a rescue folder" in line and "allowed: " in line, line
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run", "tmp"]
    assert out.read_text() == "in the way" and blocked_tmp.read_text() == "not a folder"
