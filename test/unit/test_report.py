"""`mstrack report`: the figures are written and show something."""

import numpy as np
import pytest
from PIL import Image

from mstrack_world.cli import main
from mstrack_world.report import ReportError, load_run


def _check_picture(path, min_colours=6):
    img = np.asarray(Image.open(path).convert("RGB"), dtype=float)
    assert img.shape[0] > 200 and img.shape[1] > 200
    assert img.std() > 10.0  # not blank
    colours = np.unique((img // 32).reshape(-1, 3), axis=0)
    assert len(colours) >= min_colours


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    assert (
        main(["sim", "config/point_target.yaml", "--steps", "30", "--out", str(out), "--quiet"])
        == 0
    )
    return out


def test_report_writes_snapshot_metrics_and_gif(sim_run, capsys):
    assert main(["report", str(sim_run)]) == 0
    for name in ("snapshot.png", "metrics.png"):
        _check_picture(sim_run / name)
    gif = Image.open(sim_run / "run.gif")
    assert gif.n_frames >= 10
    gif.seek(gif.n_frames - 1)
    frame = sim_run / "last_frame.png"
    gif.convert("RGB").save(frame)
    _check_picture(frame)
    assert "wrote" in capsys.readouterr().out


def test_report_geometry_comes_from_the_scenario(sim_run):
    run = load_run(sim_run)
    assert run.field == (0.0, 0.0, 120.0, 120.0) and run.sensing_radius == 25.0


def test_report_of_a_folder_without_run(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == 2
    assert "run.npz" in capsys.readouterr().err
    with pytest.raises(ReportError):
        load_run(tmp_path)
