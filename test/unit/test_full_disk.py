"""A disk that fills while `mstrack sim`, `sweep` or `report` writes: a clear error naming
the file and what would fix it, a non-zero exit, and nothing already recorded lost. The
writers are made to fail with ENOSPC (monkeypatch): the real disk is never filled."""

from __future__ import annotations

import errno
import re
from pathlib import Path

import numpy as np
import pytest

import mstrack_world.report as report_module
import mstrack_world.sweep as sweep_module
from mstrack_world.cli import main
from mstrack_world.run_record import PARTIAL_FILE, SWEEP_FILES, read_partial

CONFIG = str(Path(__file__).resolve().parents[2] / "config" / "point_target.yaml")
FULL = "No space left on device"


def _full_disk(*args: object, **kwargs: object) -> None:
    raise OSError(errno.ENOSPC, FULL)


def _sim(out: Path, *extra: str) -> int:
    return main(["sim", CONFIG, "--steps", "3", "--out", str(out), "--quiet", *extra])


def test_a_sim_that_can_write_its_record_nowhere_says_so_and_keeps_the_earlier_run(
    tmp_path, monkeypatch, capsys
):
    """Its folder's disk and the rescue folder's both full: it ended in a traceback (the
    rescue's OSError), leaving a half-written temporary file. Now exit 1, one line naming
    both files and what would fix it, the earlier run in the folder whole."""
    import tempfile

    out = tmp_path / "run"
    assert _sim(out) == 0
    earlier = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(np, "savez_compressed", _full_disk)
    capsys.readouterr()
    assert _sim(out, "--overwrite", "--seed", "9") == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    said = re.fullmatch(
        rf"mstrack sim: error: the record of 3 steps is lost: cannot write {out}/run.npz "
        rf"\({FULL}; [\d.]+ MiB free on its disk now\), nor into a rescue folder: cannot write "
        rf"{tmp_path}/tmp/mstrack-record-\w+/run.npz \({FULL}; [\d.]+ MiB free on its disk "
        r"now\); allowed: free space on that disk, or another output folder\n",
        err,
    )
    assert said, err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == earlier  # no temporary left
    assert list((tmp_path / "tmp").iterdir()) == []  # nor an empty rescue folder


def test_a_sim_whose_params_yaml_cannot_be_written_says_so_after_its_record(
    tmp_path, monkeypatch, capsys
):
    """The record written, the disk full for params.yaml: a traceback. Now exit 1 and a
    line saying what was written and what was not."""
    real = Path.write_text

    def write_text(self: Path, *args: object, **kwargs: object) -> int:
        if self.name == ".params.yaml.tmp":
            _full_disk()
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", write_text)
    out = tmp_path / "run"
    assert _sim(out) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert (
        f"mstrack sim: error: wrote {out}/summary.json and {out}/run.npz, but cannot write "
        f"{out}/params.yaml ({FULL}; "
    ) in err
    assert "allowed: free space on that disk, then the same command again" in err
    assert sorted(p.name for p in out.iterdir()) == ["run.npz", "summary.json"]


def _sweep(out: Path, *extra: str) -> list[str]:
    return ["sweep", "noise", CONFIG, "--seeds", "2", "--steps", "40", "--policy", "paper"] + [
        "greedy",
        "--out",
        str(out),
        "--quiet",
        *extra,
    ]


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_disk_that_fills_mid_sweep_ends_it_keeping_the_runs_written(
    jobs, tmp_path, monkeypatch, capsys
):
    """The disk full while a run's line is appended to PARTIAL_FILE: a traceback (with 2
    workers, after waiting for their batches). Now exit 1, a line naming the file, the runs
    that ended before kept, and `--resume` (once there is space) finishes the sweep."""
    out = tmp_path / "sw"
    lines = 0
    real = sweep_module.partial_line

    def partial_line(key: str, result: dict) -> str:
        nonlocal lines
        lines += 1
        if lines > 4:
            _full_disk()
        return real(key, result)

    monkeypatch.setattr(sweep_module, "partial_line", partial_line)
    assert main(_sweep(out, "--jobs", jobs)) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    said = re.search(
        rf"mstrack sweep: error: cannot write {out}/{PARTIAL_FILE} \({FULL}; [\d.]+ MiB free on "
        r"its disk now\) after (\d+) of 20 runs; sweep.csv, runs.csv, sweep.png not written to "
        rf".*; the (\d+) runs that ended are kept in {out}/{PARTIAL_FILE}: free space on that "
        "disk, then the same command with --resume runs only the others",
        err,
    )
    assert said, err
    assert 2 <= len(read_partial(out / PARTIAL_FILE)) == int(said[2]) <= int(said[1]) < 20
    monkeypatch.setattr(sweep_module, "partial_line", real)
    assert main(_sweep(out, "--jobs", jobs, "--resume")) == 0
    assert all((out / name).exists() for name in SWEEP_FILES)


def test_a_disk_that_fills_while_the_sweep_files_are_written_keeps_every_run(
    tmp_path, monkeypatch, capsys
):
    """Every run ended, the disk full for sweep.png: a traceback. Now exit 1 naming the
    file, the folder's earlier sweep files as they were, no temporary file left, and every
    run kept in PARTIAL_FILE for `--resume`, which runs none of them again."""
    out = tmp_path / "sw"
    out.mkdir()
    earlier = {name: f"an earlier {name}".encode() for name in SWEEP_FILES}
    for name, content in earlier.items():
        (out / name).write_bytes(content)
    monkeypatch.setattr(sweep_module, "plot", _full_disk)
    assert main(_sweep(out, "--jobs", "1", "--overwrite")) == 1
    err = capsys.readouterr().err
    assert f"mstrack sweep: error: cannot write {out}/sweep.png ({FULL}; " in err, err
    assert "after 20 of 20 runs; " in err and "the 20 runs that ended are kept" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != PARTIAL_FILE} == earlier
    assert len(read_partial(out / PARTIAL_FILE)) == 20
    monkeypatch.undo()
    ran = []
    real = sweep_module.execute
    monkeypatch.setattr(
        sweep_module, "execute", lambda tasks, *a, **k: ran.extend(tasks) or real(tasks, *a, **k)
    )
    assert main(_sweep(out, "--jobs", "1", "--resume")) == 0
    assert ran == [] and (out / "sweep.png").read_bytes() != earlier["sweep.png"]


def test_a_report_on_a_full_disk_names_the_picture_and_what_would_fix_it(
    tmp_path, monkeypatch, capsys
):
    """It said `allowed: a writable folder` of a folder that is writable but full."""
    out = tmp_path / "run"
    assert _sim(out) == 0
    monkeypatch.setattr(report_module, "metrics", _full_disk)
    assert main(["report", str(out), "--no-gif"]) != 0
    err = capsys.readouterr().err
    assert f"mstrack report: error: cannot write {out}/metrics.png ({FULL}; " in err, err
    assert err.rstrip().endswith("allowed: free space on that disk")
    assert (out / "snapshot.png").exists() and not list(out.glob(".*"))


def test_a_sweep_whose_runs_would_not_fit_on_the_disk_is_refused_before_it_runs(
    tmp_path, monkeypatch, capsys
):
    """The space a sweep needs was not checked: with too little free it ran until the disk
    was full. Now exit 2 before any run, naming the need, the space free and what helps."""
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(sweep_module.shutil, "disk_usage", lambda path: usage(10**6, 0, 10**5))
    monkeypatch.setattr(sweep_module, "execute", _full_disk)  # no run may start
    out = tmp_path / "sw"
    assert main(_sweep(out, "--jobs", "1")) == 2
    err = capsys.readouterr().err
    said = re.fullmatch(
        rf"mstrack sweep: error: --out {out}: its 20 runs need up to ([\d.]+) MiB on its disk "
        r"until the sweep's files are written, more than the 0.1 MiB free there; allowed: free "
        "space on that disk, another --out, or fewer --seeds\n",
        err,
    )
    assert said and float(said[1]) >= 1.0, err
    assert not (out / PARTIAL_FILE).exists()


def test_the_disk_space_a_sweep_is_checked_for_is_at_least_what_it_writes(tmp_path, monkeypatch):
    """The estimate is an upper bound: its runs' lines in PARTIAL_FILE and the three files,
    measured when they all stand on the disk, take no more."""
    checked: list[int] = []
    check, write = sweep_module.check_sweep_disk, sweep_module.write_sweep_files
    written: list[int] = []

    def check_and_keep(out: Path, keys: list[str], tasks: list) -> None:
        checked.append(sweep_module.sweep_disk_bytes(keys, tasks))
        check(out, keys, tasks)

    def write_and_measure(out: Path, *args: object) -> None:
        write(out, *args)
        names = (*SWEEP_FILES, PARTIAL_FILE)
        written.append(sum((out / name).stat().st_size for name in names))

    monkeypatch.setattr(sweep_module, "check_sweep_disk", check_and_keep)
    monkeypatch.setattr(sweep_module, "write_sweep_files", write_and_measure)
    assert main(_sweep(tmp_path / "sw", "--jobs", "1")) == 0
    assert len(checked) == len(written) == 1
    assert written[0] <= checked[0] <= 4 * written[0] + sweep_module.SWEEP_FIXED_BYTES
