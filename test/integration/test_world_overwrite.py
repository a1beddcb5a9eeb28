"""Integration: a world started by hand with `-p overwrite:=true` replaces the run its
output folder holds, the earlier run's other files (logs/, params.yaml, fastdds_udp.xml)
too, but never the parameter file it reads nor, when its output goes into the folder's
logs/ (a launcher's run), those logs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from helpers_in_process import (
    new_context_and_executor,
    ros_parameters,
    sensor_node,
    spin_until_done,
)

import mstrack_world.world_node as world_node
from mstrack_world.launcher import write_parameter_file
from mstrack_world.scenario import load_scenario
from mstrack_world.world_node import WorldNode

pytestmark = pytest.mark.integration

NODES = 3
EARLIER = ("summary.json", "run.npz", "snapshot.png", "fastdds_udp.xml", "logs/world.log")


def _earlier_run(out: Path) -> None:
    """A folder that holds an earlier `mstrack run`'s files, its params.yaml among them."""
    (out / "logs").mkdir(parents=True)
    for name in (*EARLIER, "logs/sensor_0.log"):
        (out / name).write_text(f"the earlier run's {name}")


def _run_world(out: Path, params_file: Path) -> None:
    """A world of 5 steps into `out` with overwrite, started from `params_file`."""
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 5})
    values = {**scenario.world, **scenario.shared, "use_sim_time": False}
    values.update(output_dir=str(out), overwrite=True)
    argv = ["world_node", "--ros-args", "--params-file", str(params_file)]
    with new_context_and_executor() as (context, executor):
        world = WorldNode(argv, context=context, parameter_overrides=ros_parameters(values))
        for node in (world, *(sensor_node(scenario, context, i) for i in range(NODES))):
            executor.add_node(node)
        assert spin_until_done(executor, world.done, 60.0), "the run did not finish"
    assert json.loads((out / "summary.json").read_text())["steps"] == 5


@pytest.mark.parametrize("started_from_it", [True, False], ids=["its-params", "other-params"])
def test_an_overwrite_removes_the_earlier_run_but_the_parameter_file_it_reads(
    tmp_path, started_from_it
):
    """The earlier run's logs/ and params.yaml stayed beside the new record as if they were
    of it; the params.yaml the world was started from must stay, byte for byte."""
    out = tmp_path / "run"
    _earlier_run(out)
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 5})
    write_parameter_file(scenario, out / "params.yaml", out)
    params_file = out / "params.yaml" if started_from_it else tmp_path / "other.yaml"
    if not started_from_it:
        write_parameter_file(scenario, params_file, out)
    before = (out / "params.yaml").read_bytes()
    _run_world(out, params_file)
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert left == ["params.yaml"] * started_from_it + ["run.npz", "summary.json"], left
    if started_from_it:
        assert (out / "params.yaml").read_bytes() == before


def test_an_overwrite_keeps_the_logs_its_own_output_goes_to(tmp_path, monkeypatch):
    """A world whose stderr is the folder's logs/world.log (as a launcher starts it) keeps
    logs/, the sensors' logs with it: they are of the run under way."""
    out = tmp_path / "run"
    _earlier_run(out)
    scenario = load_scenario("config/point_target.yaml", {"nodes": NODES, "steps": 5})
    params_file = tmp_path / "params.yaml"
    write_parameter_file(scenario, params_file, out)
    fd = os.open(out / "logs" / "world.log", os.O_WRONLY | os.O_APPEND)
    try:
        monkeypatch.setattr(world_node, "OUTPUT_FDS", (fd,))
        _run_world(out, params_file)
    finally:
        os.close(fd)
    left = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert left == ["logs", "logs/sensor_0.log", "logs/world.log", "run.npz", "summary.json"]
