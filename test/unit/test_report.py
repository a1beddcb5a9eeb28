"""`mstrack report`: the figures are written and show something."""

import json
import shutil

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


def _truncate(run):
    data = (run / "run.npz").read_bytes()
    (run / "run.npz").write_bytes(data[: len(data) // 2])


def _without_alive(run):
    arrays = dict(np.load(run / "run.npz"))
    del arrays["alive"]
    np.savez(run / "run.npz", **arrays)


def _short_moves(run):
    arrays = dict(np.load(run / "run.npz"))
    arrays["moves"] = arrays["moves"][:2]
    np.savez(run / "run.npz", **arrays)


def _npz_folder(run):
    (run / "run.npz").unlink()
    (run / "run.npz").mkdir()


def _png_folder(run):
    (run / "snapshot.png").unlink(missing_ok=True)
    (run / "snapshot.png").mkdir()


def _params(text):
    return lambda run: (run / "params.yaml").write_text(text)


@pytest.mark.parametrize(
    ("damage", "file", "reason"),
    [
        (_truncate, "run.npz", "not a complete run record (truncated or corrupt: "),
        (lambda run: (run / "run.npz").write_bytes(b""), "run.npz", "(truncated or corrupt: "),
        (_npz_folder, "run.npz", "is a folder, not a run record"),
        (_without_alive, "run.npz", "not a complete run record (no array alive)"),
        (_short_moves, "run.npz", "array 'moves' is float64 of shape (2, "),
        (lambda run: (run / "summary.json").write_text('{"a":'), "summary.json", "not a readable"),
        (lambda run: (run / "summary.json").write_text("[1]"), "summary.json", "not a JSON object"),
        (_params("/**: [\n"), "params.yaml", "not a readable parameter file"),
        (_params("a: 1\n"), "params.yaml", "no '/**: ros__parameters:'"),
        (_params("/**:\n  ros__parameters:\n    sensing_radius: 5\n"), "params.yaml", "field is"),
        (
            _params("/**:\n  ros__parameters:\n    field: [0, 0, 9, 9]\n    sensing_radius: x\n"),
            "params.yaml",
            "sensing_radius is 'x'; allowed: a number > 0",
        ),
        (_png_folder, "snapshot.png", "cannot write"),
        (
            _params(
                "/**:\n  ros__parameters:\n    field: [0, 0, 9, 9]\n    sensing_radius: 5\n"
                "    comm_radius: 5\n    target_kind: gas\n"
            ),
            "params.yaml",
            "target_kind is 'gas'; allowed: point or source",
        ),
    ],
    ids=[
        "truncated",
        "empty",
        "folder",
        "no-array",
        "shape",
        "bad-json",
        "json-list",
        "bad-yaml",
        "no-section",
        "no-field",
        "bad-radius",
        "unwritable",
        "bad-target-kind",
    ],
)
def test_a_damaged_run_folder_is_an_error_naming_the_file(
    sim_run, tmp_path, capsys, damage, file, reason
):
    """Exit 2 and one line naming the file and what is wrong; the files are left as they are."""
    run = tmp_path / "run"
    shutil.copytree(sim_run, run)
    damage(run)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert main(["report", str(run), "--no-gif"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{run / file}" in err[0] and reason in err[0], err
    assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_a_scenario_that_no_longer_loads_is_named(sim_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(sim_run, run)
    (run / "params.yaml").unlink()  # a folder without one: a sim's before it wrote one
    scenario = tmp_path / "gone.yaml"
    scenario.write_text("world:\n  ros__parameters:\n    nodes: 0\n")
    (run / "summary.json").write_text(json.dumps({"scenario": str(scenario), "mode": "sim"}))
    assert main(["report", str(run), "--no-gif"]) == 2
    err = capsys.readouterr().err
    assert f"names the scenario {scenario}, which does not load now" in err
    assert "world.nodes: 0 is out of range" in err


def test_the_snapshot_of_an_obstacle_run_shows_its_obstacles_and_virtual_nodes(tmp_path):
    """As the paper's Fig. 2: the obstacles in gray where they stand at the end (the moving
    disk of config/point_obstacles.yaml 20 m north after 40 steps at 0.5 m/s) and the
    virtual nodes as red circles."""
    from mstrack_world.report import OBSTACLE_COLOR, obstacle_patches

    out = tmp_path / "run"
    args = ["sim", "config/point_obstacles.yaml", "--steps", "40", "--out", str(out), "--quiet"]
    assert main(args) == 0
    run = load_run(out)
    patches = obstacle_patches(run, len(run.arrays["t"]))
    circles = sorted(tuple(np.round(p.center, 6)) for p in patches if hasattr(p, "center"))
    assert circles == [(47.0, 47.0), (97.0, 92.0)]
    assert len(patches) == 4
    assert main(["report", str(out), "--no-gif"]) == 0
    img = np.asarray(Image.open(out / "snapshot.png").convert("RGB"))
    gray = np.round(np.array(matplotlib_rgb(OBSTACLE_COLOR)) * 255)
    assert np.all(img == gray, axis=-1).sum() > 1000  # the obstacles' fill
    assert np.isfinite(run.arrays["virtual"]).any()


def matplotlib_rgb(color):
    import matplotlib.colors

    return matplotlib.colors.to_rgb(color)


@pytest.fixture(scope="module")
def obstacle_run(tmp_path_factory):
    """A short run of config/point_obstacles.yaml (its disk moves), with the params.yaml that
    mstrack run writes, so that the report reads the obstacles from there."""
    from mstrack_world.scenario import load_scenario

    out = tmp_path_factory.mktemp("obstacles")
    args = ["sim", "config/point_obstacles.yaml", "--steps", "30", "--out", str(out), "--quiet"]
    assert main(args) == 0
    scenario = load_scenario("config/point_obstacles.yaml", {"steps": 30})
    import yaml

    (out / "params.yaml").write_text(yaml.safe_dump(scenario.ros_parameters()))
    return out


def test_the_gif_moves_the_obstacles_once_a_step_and_the_report_parses_them_once(
    obstacle_run, tmp_path, monkeypatch
):
    """Before: every frame advanced a fresh copy of the obstacles from step 0 (the sum of the
    frames' steps, quadratic in the run's length) and parsed the obstacle string again."""
    from mstrack_world import report
    from mstrack_world.core.obstacles import ObstacleField

    advances, parses = [], []
    real_advance, real_parse = ObstacleField.advance, report.parse_obstacles
    monkeypatch.setattr(ObstacleField, "advance", lambda f: advances.append(1) or real_advance(f))
    monkeypatch.setattr(report, "parse_obstacles", lambda t: parses.append(t) or real_parse(t))
    run = report.load_run(obstacle_run)
    assert len(parses) == 1
    frames = report.animation(run, tmp_path / "run.gif", max_frames=30)
    assert frames == 30 and len(advances) == 29  # frames 0..29: one advance between two
    advances.clear()
    report.snapshot(run, tmp_path / "snapshot.png")
    assert len(advances) == 30 and len(parses) == 1


def test_the_incremental_obstacles_stand_where_a_fresh_advance_puts_them(obstacle_run):
    """The timeline asked for steps in any order gives the obstacles of a fresh field
    advanced that often (so the pictures are the same as before)."""
    from mstrack_world import report
    from mstrack_world.core.obstacles import ObstacleField

    run = report.load_run(obstacle_run)
    timeline = report.ObstacleTimeline(run)
    for steps in (0, 3, 3, 17, 29, 5, 12):
        got = [p.center if hasattr(p, "center") else p.get_xy() for p in timeline.patches(steps)]
        fresh = ObstacleField(list(run.obstacles), run.field, run.dt)
        for _ in range(steps):
            fresh.advance()
        want = [d[:2] for d in fresh.disks] + [v for _, v in fresh.polygons]
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g)[: len(w)], w)


def test_a_sim_run_is_drawn_with_its_own_parameters_from_anywhere(tmp_path, monkeypatch):
    """The report of a `mstrack sim` took the field, radii and obstacles from the scenario
    file as it is now and without the run's --set: a run with sensing_radius 40 and one disk
    was drawn with the file's 25 m and four obstacles; and from another folder the
    relative scenario path did not load at all."""
    out = tmp_path / "run"
    args = ["sim", "config/point_obstacles.yaml", "--steps", "3", "--out", str(out), "--quiet"]
    sets = ["--set", "obstacles=disk(35, 100, 8)", "--set", "sensing_radius=40"]
    assert main([*args, *sets]) == 0
    monkeypatch.chdir(tmp_path)
    run = load_run(out)
    assert run.sensing_radius == 40.0 and len(run.obstacles) == 1
    assert main(["report", str(out), "--no-gif"]) == 0


def test_ctrl_c_while_the_gif_is_drawn_exits_130_and_keeps_the_earlier_gif(
    sim_run, tmp_path, monkeypatch, capsys
):
    """It ended in a traceback; now one line, exit 130, the earlier run.gif as it was and no
    temporary file left (the gif was drawn straight into run.gif)."""
    import mstrack_world.report as report

    run = tmp_path / "run"
    shutil.copytree(sim_run, run)
    (run / "run.gif").write_bytes(b"the earlier gif")

    def interrupted_animation(data, path):
        path.write_bytes(b"half a gif")
        raise KeyboardInterrupt

    monkeypatch.setattr(report, "animation", interrupted_animation)
    assert main(["report", str(run)]) == 130
    assert "mstrack report: interrupted" in capsys.readouterr().err
    assert (run / "run.gif").read_bytes() == b"the earlier gif"
    assert not [p.name for p in run.iterdir() if p.name.startswith(".")]


def _pixels_of(path, color):
    """How many pixels of the picture at `path` have exactly the colour `color`."""
    img = np.asarray(Image.open(path).convert("RGB"))
    rgb = np.round(np.array(matplotlib_rgb(color)) * 255)
    return int(np.all(img == rgb, axis=-1).sum())


def test_the_metrics_of_a_one_step_run_show_its_values(tmp_path):
    """A line through one point draws nothing: the four panels of a one-step run were empty
    (only the RMSE line), and so was any step with an estimate between two without one."""
    from mstrack_world.report import ACTIVE_COLOR, ESTIMATE_COLOR, IDLE_COLOR, RNG_COLOR

    out = tmp_path / "run"
    args = ["sim", "config/point_target.yaml", "--steps", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert main(["report", str(out), "--no-gif"]) == 0
    for color in (ESTIMATE_COLOR, RNG_COLOR, ACTIVE_COLOR, IDLE_COLOR):
        assert _pixels_of(out / "metrics.png", color) > 5, color


def test_isolated_values_are_those_without_a_finite_neighbour():
    from mstrack_world.report import _isolated

    values = np.array([np.nan, 1.0, np.nan, 2.0, 3.0, np.nan, 4.0])
    assert _isolated(values).tolist() == [False, True, False, False, False, False, True]
    assert _isolated(np.array([5.0])).tolist() == [True]


def test_the_snapshot_ellipse_is_the_recorded_covariance_of_the_last_estimate(sim_run):
    """The ellipse was the circle of the same area (run.npz once kept det P only), 2.9 times
    longer one way than the other on the median step of config/point_target.yaml; run.npz
    holds the network estimate's covariance (`estimate_cov`), and without it (an older
    record) the circle is still drawn."""
    from mstrack_world.report import _estimate_cov

    arrays = dict(load_run(sim_run).arrays)
    best = int(arrays["best_node"][-1])
    assert best >= 0
    arrays["estimate_cov"] = arrays["estimate_cov"].copy()
    arrays["estimate_cov"][-1, :2, :2] = [[9.0, 2.0], [2.0, 1.0]]
    np.testing.assert_array_equal(_estimate_cov(arrays, -1, best), [[[9.0, 2.0], [2.0, 1.0]]])
    del arrays["estimate_cov"]
    det = float(arrays["node_det_p"][-1, best])
    np.testing.assert_allclose(np.linalg.det(_estimate_cov(arrays, -1, best)[0]), det)


def _snapshot_legend(run, path, monkeypatch):
    """The legend texts of the snapshot of `run` (the figure kept from plt.close)."""
    from mstrack_world import report

    figures = []
    monkeypatch.setattr(report.plt, "close", figures.append)
    report.snapshot(run, path)
    return [t.get_text() for t in figures[0].axes[0].get_legend().get_texts()]


def test_the_snapshot_legend_names_the_dead_nodes_when_there_are_any(
    sim_run, tmp_path, monkeypatch
):
    """A node whose process died is drawn gray; the legend named only active and idle."""
    import dataclasses

    run = load_run(sim_run)
    assert "dead node" not in _snapshot_legend(run, tmp_path / "a.png", monkeypatch)
    alive = run.arrays["alive"].copy()
    alive[-5:, 3] = False
    dead = dataclasses.replace(run, arrays={**run.arrays, "alive": alive})
    assert "dead node" in _snapshot_legend(dead, tmp_path / "b.png", monkeypatch)


def test_a_run_folder_without_a_record_says_why_and_a_file_is_named(sim_run, tmp_path, capsys):
    """The folder of a `mstrack run` whose world died, or that was interrupted before its
    first step (params.yaml, logs/, bag/, no run.npz), was refused with "allowed: the
    output folder of mstrack run/sim", which it is; a file given as DIR was taken as a
    folder ("summary.json/run.npz does not exist")."""
    run = tmp_path / "run"
    (run / "logs").mkdir(parents=True)
    (run / "logs" / "world.log").write_text("")
    (run / "bag").mkdir()
    shutil.copy(sim_run / "params.yaml", run)
    assert main(["report", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ended before its world wrote a record" in err[0], err
    assert f"see {run / 'logs' / 'world.log'}" in err[0] and f"the bag {run / 'bag'}" in err[0]
    assert main(["report", str(sim_run / "summary.json")]) == 2
    err = capsys.readouterr().err
    assert f"{sim_run / 'summary.json'} is a file; allowed: the output folder" in err


def test_the_pictures_of_an_interrupted_run_say_so(sim_run, tmp_path):
    """A run ended by Ctrl-C (summary.json `complete: false`) was titled as one that ran to
    its end, "config/point_target.yaml (sim): step 25"."""
    run = tmp_path / "run"
    shutil.copytree(sim_run, run)
    assert load_run(run).title == "config/point_target.yaml (sim)"
    summary = json.loads((run / "summary.json").read_text())
    (run / "summary.json").write_text(json.dumps({**summary, "complete": False}))
    assert load_run(run).title == "config/point_target.yaml (sim, interrupted)"


def _kept_figures(monkeypatch):
    """The figures the report draws, kept from plt.close (a list, filled as they are drawn)."""
    from mstrack_world import report

    figures = []
    monkeypatch.setattr(report.plt, "close", figures.append)
    return figures


@pytest.fixture(scope="module")
def source_run(tmp_path_factory):
    """A short run of config/source_obstacles.yaml past its 10-step burn-in (few particles,
    a density field every 5 steps)."""
    out = tmp_path_factory.mktemp("source")
    sets = ["--set", "source_particles=300", "--set", "density_every=5"]
    args = ["sim", "config/source_obstacles.yaml", "--steps", "14", "--out", str(out), "--quiet"]
    assert main([*args, *sets]) == 0
    return out


def _error_panel(run_dir, tmp_path, monkeypatch):
    """The error panel of the metrics of `run_dir`: (ylabel, legend texts, dashed level)."""
    from mstrack_world import report

    figures = _kept_figures(monkeypatch)
    report.metrics(load_run(run_dir), tmp_path / "metrics.png")
    ax = figures[0].axes[0]
    levels = [line.get_ydata()[0] for line in ax.get_lines() if line.get_linestyle() == "--"]
    return ax.get_ylabel(), [t.get_text() for t in ax.get_legend().get_texts()], levels


def test_the_error_panel_of_a_source_run_shows_its_source_error(
    source_run, sim_run, tmp_path, monkeypatch
):
    """The panel of a source run drew rmse_m as "RMSE" (over every step, 1.74 m in this
    run), not the source error the summary reports (source_error_m, the RMS after the
    burn-in, 1.22 m); a point run's panel still shows rmse_m as RMSE."""
    summary = json.loads((source_run / "summary.json").read_text())
    assert abs(summary["source_error_m"] - summary["rmse_m"]) > 0.01  # the two differ here
    ylabel, legend, levels = _error_panel(source_run, tmp_path, monkeypatch)
    assert ylabel == "source error (m)"
    assert levels == [pytest.approx(summary["source_error_m"], rel=1e-12)]
    assert legend == [
        "burn-in (10 steps)",
        f"source error {summary['source_error_m']:.2f} m (RMS after the burn-in)",
    ]
    point = json.loads((sim_run / "summary.json").read_text())
    ylabel, legend, levels = _error_panel(sim_run, tmp_path, monkeypatch)
    assert (ylabel, legend) == ("error (m)", [f"RMSE {point['rmse_m']:.2f} m"])
    assert levels == [pytest.approx(point["rmse_m"], rel=1e-12)]


def _composited_over_white(image):
    """The RGB (0-1) of each cell of a drawn AxesImage over a white background."""
    rgba = image.to_rgba(image.get_array())
    alpha = rgba[..., 3:] * (1.0 if image.get_alpha() is None else image.get_alpha())
    return rgba[..., :3] * alpha + (1.0 - alpha)


def test_the_plume_is_clearly_visible_and_under_everything_else(source_run, tmp_path, monkeypatch):
    """The density was shaded gray on a linear scale up to its peak at alpha 0.6: a cell a
    node detects (gas_threshold 0.5, peak 25) came out 99.4 % white, so that the plume was
    all but invisible. Now every cell at or above the threshold is at least 15 % off white
    and none is opaque, and the shading is below every other artist (nodes, paths,
    obstacles)."""
    from mstrack_world import report

    figures = _kept_figures(monkeypatch)
    run = load_run(source_run)
    report.snapshot(run, tmp_path / "snapshot.png")
    ax = figures[0].axes[0]
    (plume,) = ax.get_images()
    density = np.asarray(run.arrays["density"][-1], float).T
    shaded = _composited_over_white(plume)
    import yaml

    params = yaml.safe_load((source_run / "params.yaml").read_text())
    detected = density >= params["/**"]["ros__parameters"]["gas_threshold"]
    assert detected.sum() > 10
    assert (1.0 - shaded[detected]).max(axis=-1).min() > 0.15
    assert plume.to_rgba(plume.get_array())[..., 3].max() < 0.9
    others = [*ax.get_lines(), *ax.collections, *ax.patches]
    assert min(a.get_zorder() for a in others) > plume.get_zorder()
    assert "gas density" in figures[0].axes[-1].get_xlabel()  # its colour bar


def test_the_gif_shows_the_plume_of_its_step_and_each_steps_ellipse(
    source_run, tmp_path, monkeypatch
):
    """The gif drew neither the plume nor any ellipse; each frame now has the density last
    recorded at or before its step (the snapshot's scale) and the 2-sigma ellipse of that
    step's network estimate, drawn by the snapshot's own function."""
    import dataclasses

    from mstrack_world import report
    from mstrack_world.core.scene import ellipse_points

    run = load_run(source_run)
    for steps in (8, 12):  # the gif's last frame is the run's last step
        arrays = {k: v[:steps] for k, v in run.arrays.items() if k not in ("density_steps",)}
        kept = run.arrays["density_steps"] < steps
        arrays["density"], arrays["density_steps"] = (
            run.arrays["density"][kept],
            run.arrays["density_steps"][kept],
        )
        cut = dataclasses.replace(run, arrays=arrays)
        figures = _kept_figures(monkeypatch)
        report.animation(cut, tmp_path / "run.gif", max_frames=5)
        report.snapshot(cut, tmp_path / "snapshot.png")
        gif_ax, snapshot_ax = figures[0].axes[0], figures[1].axes[0]
        (plume,) = gif_ax.get_images()
        last = int(np.flatnonzero(arrays["density_steps"] <= steps - 1)[-1])
        np.testing.assert_array_equal(
            plume.get_array().filled(0),
            np.where(arrays["density"][last] >= run.gas_threshold, arrays["density"][last], 0).T,
        )
        assert plume.norm.vmin == snapshot_ax.get_images()[0].norm.vmin
        best = int(arrays["best_node"][-1])
        want = ellipse_points(
            arrays["node_estimate"][-1, best][None, :],
            arrays["estimate_cov"][-1, :2, :2][None],
            sides=48,
        )[0]

        def rings(ax):
            return [
                line.get_xydata()
                for line in ax.get_lines()
                if line.get_color() == report.ESTIMATE_COLOR and len(line.get_xydata()) == 49
            ]

        (gif_ring,) = rings(gif_ax)
        (snapshot_ring,) = rings(snapshot_ax)
        np.testing.assert_allclose(gif_ring, want)
        np.testing.assert_array_equal(gif_ring, snapshot_ring)


def test_the_snapshot_ellipse_is_drawn_over_the_target_star(sim_run, tmp_path, monkeypatch):
    """The ellipse of the last estimate (0.4 m across in config/point_target.yaml) was drawn
    under the target's star, which hid it whole: the legend named a line the picture
    did not show."""
    from mstrack_world import report

    figures = _kept_figures(monkeypatch)
    report.snapshot(load_run(sim_run), tmp_path / "snapshot.png")
    lines = figures[0].axes[0].get_lines()
    (star,) = [line for line in lines if line.get_marker() == "*"]
    (ring,) = [line for line in lines if line.get_label() == "2-sigma ellipse (end)"]
    assert ring.get_zorder() > star.get_zorder()


def test_the_active_nodes_axis_has_integer_ticks(tmp_path, monkeypatch):
    """A count was ticked 4.950, 4.975, ... 5.050 (a run whose count stays 5): now integer
    ticks, from 0."""
    from mstrack_world import report

    out = tmp_path / "run"
    args = ["sim", "config/point_target.yaml", "--steps", "1", "--out", str(out), "--quiet"]
    assert main(args) == 0
    figures = _kept_figures(monkeypatch)
    report.metrics(load_run(out), tmp_path / "metrics.png")
    ax = figures[0].axes[2]
    low, high = ax.get_ylim()
    ticks = [v for v in ax.get_yticks() if low <= v <= high]
    assert len(ticks) >= 2 and all(float(v).is_integer() for v in ticks), ticks
    assert low < 0 <= ticks[0]


def test_the_gif_of_a_wide_field_is_wide(source_run, tmp_path):
    """The gif was square whatever the field: the 200 x 100 m field of
    config/source_obstacles.yaml a strip across the middle of a 281 x 281 frame."""
    from mstrack_world import report

    report.animation(load_run(source_run), tmp_path / "run.gif", max_frames=2)
    width, height = Image.open(tmp_path / "run.gif").size
    assert 1.4 < width / height < 1.9


def test_the_snapshot_of_a_wide_field_has_no_white_bands(source_run, tmp_path):
    """The snapshot of the 200 x 100 m field was a 9.5 x 7 in picture whose top fifth and
    bottom sixth were blank; it is now cut to what is drawn."""
    from mstrack_world import report

    report.snapshot(load_run(source_run), tmp_path / "snapshot.png")
    img = np.asarray(Image.open(tmp_path / "snapshot.png").convert("L"))
    drawn = np.flatnonzero((img < 250).any(axis=1))
    assert drawn[0] < 0.03 * img.shape[0] and drawn[-1] > 0.97 * img.shape[0]
