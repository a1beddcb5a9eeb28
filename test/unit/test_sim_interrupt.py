"""Ctrl-C in `mstrack sim`: the steps recorded until then are written, marked incomplete,
and equal the same steps of the run left alone."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
from helpers_processes import interrupt_after_progress, terminate_after_progress

from mstrack_world.run_record import RunRecorder

ROOT = Path(__file__).resolve().parents[2]
CONFIG = str(ROOT / "config" / "point_target.yaml")


def _sim(out: Path, steps: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mstrack_world.cli", "sim", CONFIG, "--steps", str(steps)]
        + ["--out", str(out), "--overwrite"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )


def _record_of_a_stopped_sim(
    proc: subprocess.Popen, err: str, out: Path, said: str
) -> tuple[int, np.lib.npyio.NpzFile]:
    """(steps, run.npz) of a sim of 2000 steps stopped midway, checked: exit code 130, no
    traceback, `said` ('interrupted', ...) in its line, the steps recorded written and
    marked incomplete."""
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    steps = summary["steps"]
    assert summary["complete"] is False and 0 < steps < 2000
    assert f"mstrack sim: {said} after step {steps} of 2000; wrote what was recorded" in err
    partial = np.load(out / "run.npz")
    assert {partial[k].shape[0] for k in partial.files} == {steps}
    return steps, partial


def test_ctrl_c_in_a_sim_writes_what_was_recorded_and_exits_130(tmp_path):
    """It used to end in a traceback and write nothing."""
    out = tmp_path / "interrupted"
    proc = _sim(out, 2000)
    err = interrupt_after_progress(proc, "step ")  # once a tenth of the steps is stepped
    steps, partial = _record_of_a_stopped_sim(proc, err, out, "interrupted")
    # the same steps of the run that was not interrupted
    whole = tmp_path / "whole"
    proc = _sim(whole, steps)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "complete" not in json.loads((whole / "summary.json").read_text())
    alone = np.load(whole / "run.npz")
    for key in ("target", "estimate", "nodes", "moves", "active", "det_p"):
        np.testing.assert_array_equal(partial[key], alone[key], err_msg=key)


def test_a_sigterm_to_a_sim_writes_what_was_recorded_as_ctrl_c_does(tmp_path):
    """SIGTERM (`kill PID`, a supervisor, a CI timeout) to `mstrack sim` mid-run: exit 130
    as `mstrack run` stopped by it, the steps recorded until then written (complete: false),
    and a line saying so. It used to kill the program (-15) with nothing written."""
    out = tmp_path / "terminated"
    proc = _sim(out, 2000)
    err = terminate_after_progress(proc, "step ")  # once a tenth of the steps is stepped
    _record_of_a_stopped_sim(proc, err, out, "stopped by SIGTERM")
    assert (out / "params.yaml").exists()


def test_a_step_cut_while_it_was_added_is_left_out_of_the_record():
    """RunRecorder.trim keeps only whole steps (and the density fields of those)."""
    rec = RunRecorder(2)
    rec.rows = {
        "t": [0.0, 1.0, 2.0],
        "target": [np.zeros(2)] * 3,
        "nodes": [np.zeros((2, 2))] * 2,  # step 2 was being added
        "density": [np.zeros((2, 2), np.float32)] * 2,
        "density_steps": [0, 2],
    }
    assert rec.trim() == 2
    assert {k: len(v) for k, v in rec.rows.items()} == {
        "t": 2,
        "target": 2,
        "nodes": 2,
        "density": 1,
        "density_steps": 1,
    }


def test_a_ctrl_c_while_the_summary_is_computed_keeps_the_whole_run(tmp_path, monkeypatch):
    """Every step stepped: a Ctrl-C then (the bound and NEES of a long run take a while) used
    to end `mstrack sim` with nothing written."""
    import mstrack_world.reference_sim as reference_sim
    from mstrack_world.cli import main

    summarize = reference_sim.summarize

    def interrupted_summarize(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGINT)
        return summarize(*args, **kwargs)

    monkeypatch.setattr(reference_sim, "summarize", interrupted_summarize)
    out = tmp_path / "run"
    assert main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 3 and "complete" not in summary
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
