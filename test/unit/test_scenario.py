"""Scenario files: validation by load_scenario with messages that name the offending key."""

import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from mstrack_node.parameters import SHARED_PARAMETERS
from mstrack_world.scenario import WORLD_PARAMETERS, ScenarioError, load_scenario, yaml_value

CONFIG = Path(__file__).resolve().parents[2] / "config" / "point_target.yaml"


def write(tmp_path, doc, name="scenario.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
    return path


def base_doc():
    return yaml.safe_load(CONFIG.read_text())


def with_value(section, key, value):
    doc = base_doc()
    doc[section]["ros__parameters"][key] = value
    return doc


def test_default_scenario_loads_with_overrides():
    """config/point_target.yaml is valid; overrides land in the right section."""
    s = load_scenario(CONFIG, {"steps": 7, "alpha": 2.5, "mobile": False, "seed": 3})
    assert s.world["steps"] == 7 and s.world["seed"] == 3
    assert s.shared["alpha"] == 2.5 and s.shared["mobile"] is False
    assert s.tracker.alpha == 2.5 and s.tracker.mobile is False
    assert s.world_params.seed == 3
    assert isinstance(s.tracker.field, tuple) and len(s.tracker.field) == 4
    pos = s.initial_positions()
    assert pos.shape == (s.world["nodes"], 2)
    params = s.ros_parameters()
    assert params["/**"]["ros__parameters"]["alpha"] == 2.5
    assert params["world"]["ros__parameters"]["steps"] == 7


def test_loaded_scenario_holds_every_declared_parameter():
    """After validation every declared parameter has a value, none more."""
    s = load_scenario(CONFIG)
    assert set(s.shared) == {p.name for p in SHARED_PARAMETERS}
    assert set(s.world) == {p.name for p in WORLD_PARAMETERS}


def test_empty_sections_take_defaults(tmp_path):
    """`/**:` and `world:` may be empty; every parameter then has its declared default."""
    s = load_scenario(write(tmp_path, {"/**": None, "world": {"ros__parameters": {}}}))
    for spec in SHARED_PARAMETERS:
        assert s.shared[spec.name] == spec.default
    for spec in WORLD_PARAMETERS:
        assert s.world[spec.name] == spec.default


def test_integer_is_accepted_for_a_float():
    """dt: 2 is the number 2.0."""
    s = load_scenario(CONFIG, {"dt": 2})
    assert s.shared["dt"] == 2.0 and isinstance(s.shared["dt"], float)


def test_missing_file_is_reported(tmp_path):
    """A missing file raises ScenarioError naming the path."""
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ScenarioError, match="nope.yaml"):
        load_scenario(missing)


def test_malformed_yaml_is_reported(tmp_path):
    """Invalid YAML raises ScenarioError naming the file."""
    path = write(tmp_path, "/**:\n  ros__parameters: [dt: 1\n", "bad.yaml")
    with pytest.raises(ScenarioError, match=r"bad\.yaml.*not valid YAML"):
        load_scenario(path)


def test_non_mapping_document_is_reported(tmp_path):
    """A YAML list is not a parameter file."""
    with pytest.raises(ScenarioError, match="expected a ROS 2 parameter file"):
        load_scenario(write(tmp_path, "- 1\n- 2\n"))


@pytest.mark.parametrize(
    ("section", "key", "where"),
    [("/**", "comm_radus", "/**.comm_radus"), ("world", "node_count", "world.node_count")],
)
def test_unknown_key_is_reported(tmp_path, section, key, where):
    """A misspelt parameter is an error naming it, not silently ignored."""
    with pytest.raises(ScenarioError, match=re.escape(f"{where}: unknown parameter")):
        load_scenario(write(tmp_path, with_value(section, key, 1.0)))


def test_unknown_override_is_reported_with_the_nearest_names_of_both_sections():
    """An override (`--set`) may name a parameter of either section: an unknown one is an
    error naming it, the nearest known names, and the known names of both sections."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(CONFIG, {"stepz": 3})
    message = str(err.value)
    assert message.startswith("--set stepz: unknown parameter (did you mean steps"), message
    assert "comm_radius" in message and "startup_timeout_s" in message, message


def test_a_parameter_in_the_wrong_section_is_named_with_its_section(tmp_path):
    """A node parameter put under 'world' (or a world one under '/**') says where it goes."""
    with pytest.raises(ScenarioError, match=re.escape(
        "world.comm_radius: unknown parameter here; it is a parameter of section '/**'"
    )):  # fmt: skip
        load_scenario(write(tmp_path, with_value("world", "comm_radius", 30.0)))
    with pytest.raises(ScenarioError, match=re.escape(
        "/**.steps: unknown parameter here; it is a parameter of section 'world'"
    )):  # fmt: skip
        load_scenario(write(tmp_path, with_value("/**", "steps", 30)))


def test_an_unknown_name_with_no_near_one_gets_no_guess(tmp_path):
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, with_value("world", "zzzzqqq", 1)))
    assert "did you mean" not in str(err.value) and "known: " in str(err.value)


def test_unknown_section_is_reported(tmp_path):
    """Only '/**' and 'world' sections are allowed."""
    doc = base_doc()
    doc["sensor_3"] = {"ros__parameters": {}}
    with pytest.raises(ScenarioError, match="unknown section 'sensor_3'"):
        load_scenario(write(tmp_path, doc))


@pytest.mark.parametrize(
    ("section", "key", "value", "where"),
    [
        ("/**", "dt", "fast", "/**.dt"),  # string for a float
        ("/**", "comm_radius", "30 m", "/**.comm_radius"),  # a string, not a number
        ("/**", "comm_radius", "30", "/**.comm_radius"),  # quoted: a string, as ROS reads it
        ("/**", "comm_radius", "nan", "/**.comm_radius"),
        ("/**", "noise_var", "-inf", "/**.noise_var"),
        ("world", "nodes", "25", "world.nodes"),
        ("world", "nodes", 25.0, "world.nodes"),  # float for an int
        ("world", "steps", 12.5, "world.steps"),
        ("/**", "alpha", True, "/**.alpha"),  # bool for a float
        ("world", "seed", False, "world.seed"),  # bool for an int
        ("/**", "mobile", 1, "/**.mobile"),  # number for a bool
        ("world", "layout", "ring", "world.layout"),  # not a choice
        ("/**", "field", "0 0 120 120", "/**.field"),  # string for a list
        ("/**", "field", [0.0, 0.0, "x", 120.0], "/**.field"),
    ],
)
def test_wrong_type_is_reported(tmp_path, section, key, value, where):
    """A value of the wrong type names the key, the value and what is allowed."""
    with pytest.raises(ScenarioError, match="allowed") as err:
        load_scenario(write(tmp_path, with_value(section, key, value)))
    assert str(err.value).startswith(f"{where}: {value!r}")


@pytest.mark.parametrize(
    ("key", "value", "where"),
    [
        ("dt", 0.0, "/**.dt"),
        ("comm_radius", -1.0, "/**.comm_radius"),
        ("stretch_start", 1.0, "/**.stretch_start"),
        ("min_detections", 0, "/**.min_detections"),
        ("nodes", 0, "world.nodes"),
        ("seed", -1, "world.seed"),
        ("target_turn_sd", 11.0, "world.target_turn_sd"),
        ("noise_var", float("inf"), "/**.noise_var"),
    ],
)
def test_value_out_of_range_is_reported(key, value, where):
    """A value outside the declared range names the key and the allowed range."""
    with pytest.raises(ScenarioError, match=r"allowed: a number|allowed: an integer") as err:
        load_scenario(CONFIG, {key: value})
    assert str(err.value).startswith(f"{where}: ")


@pytest.mark.parametrize(
    ("key", "value", "where"),
    [
        ("field", [0.0, 0.0, 120.0], "/**.field"),
        ("layout_origin", [10.0, 10.0, 10.0], "world.layout_origin"),
        ("target_start", [60.0], "world.target_start"),
    ],
)
def test_wrong_length_list_is_reported(key, value, where):
    """Fixed-length lists must have exactly their length."""
    with pytest.raises(ScenarioError, match=f"has {len(value)} entries") as err:
        load_scenario(CONFIG, {key: value})
    assert str(err.value).startswith(f"{where}: ")


def test_empty_field_is_reported():
    """xmin < xmax and ymin < ymax."""
    with pytest.raises(ScenarioError, match=r"/\*\*\.field: .* is empty"):
        load_scenario(CONFIG, {"field": [10.0, 0.0, 10.0, 120.0]})


def test_disconnected_layout_is_reported():
    """Nodes that do not start connected within r_c are refused, naming the layout."""
    with pytest.raises(ScenarioError, match="world.layout: .*do not start connected"):
        load_scenario(CONFIG, {"nodes": 4, "layout_spacing": 40.0, "comm_radius": 30.0})
    load_scenario(CONFIG, {"nodes": 4, "layout_spacing": 30.0, "comm_radius": 30.0})


def test_node_outside_field_is_reported():
    """A grid that reaches past the field names the first node outside it."""
    with pytest.raises(ScenarioError, match=r"world.layout: node 0 starts at \[-5.0, 10.0\]"):
        load_scenario(CONFIG, {"layout_origin": [-5.0, 10.0]})
    with pytest.raises(ScenarioError, match="world.layout: node 2 .*outside the field"):
        load_scenario(
            CONFIG,
            {
                "nodes": 3,
                "layout": "positions",
                "positions": [10.0, 10.0, 20.0, 10.0, 20.0, 130.0],
            },
        )


def test_explicit_positions_layout():
    """layout 'positions' reads x0, y0, x1, y1, ... and needs exactly 2 numbers per node:
    those beyond 2 * nodes (even an odd one) were cut off silently."""
    s = load_scenario(
        CONFIG, {"nodes": 2, "layout": "positions", "positions": [10.0, 10.0, 30.0, 10.0]}
    )
    np.testing.assert_allclose(s.initial_positions(), [[10.0, 10.0], [30.0, 10.0]])
    for numbers in ([10.0, 10.0, 30.0], [10.0, 10.0, 30.0, 10.0, 99.0]):
        with pytest.raises(ScenarioError, match=f"world.positions: {len(numbers)} numbers for 2"):
            load_scenario(CONFIG, {"nodes": 2, "layout": "positions", "positions": numbers})


SOURCE_FILE = Path(__file__).resolve().parents[2] / "config" / "source_obstacles.yaml"
OBSTACLES_FILE = Path(__file__).resolve().parents[2] / "config" / "point_obstacles.yaml"
SHARED_NAMES = {spec.name for spec in SHARED_PARAMETERS}


@pytest.mark.parametrize(
    ("config", "settings", "said"),
    [
        # the nodes keep obstacle_margin from every scan point: no virtual node ever
        (OBSTACLES_FILE, {"safe_distance": 0.5}, "/**.safe_distance: 0.5 m is not above "),
        (OBSTACLES_FILE, {"safe_distance": 0.3}, "obstacle_margin 0.5 m"),
        (SOURCE_FILE, {"target_path_gain": 0.0}, "target_path_gain: 0 with a target_path of 2 "),
        (CONFIG, {"target_path": [100.0, 100.0]}, "target_path_gain: 0 with a target_path of 1 "),
        (SOURCE_FILE, {"target_path": []}, "world.target_path_gain: 0.2 without a target_path"),
        (CONFIG, {"target_path_gain": 0.5}, "world.target_path_gain: 0.5 without a target_path"),
        (SOURCE_FILE, {"nodes": 5}, "world.positions: 20 numbers for 5 nodes (the positions "),
        (SOURCE_FILE, {"layout": "grid"}, "world.positions: 20 numbers with layout grid"),
        # a grid setting with layout positions, even at its default value
        (SOURCE_FILE, {"layout_spacing": 25.0}, "world.layout_spacing: 25.0 ("),
        (SOURCE_FILE, {"layout_origin": [5.0, 5.0]}, "world.layout_origin: [5.0, 5.0] ("),
        (SOURCE_FILE, {"layout_columns": 0}, "world.layout_columns: 0 ("),
    ],
)
def test_a_setting_that_would_have_no_effect_is_refused_from_the_file_and_from_set(
    config, settings, said, tmp_path, capsys
):
    """Each of these ran as if it were not there (measured: the same summary.json as without
    it): refused with one message naming both values and what is allowed, whether the
    values come from --set or from the scenario file."""
    with pytest.raises(ScenarioError, match=re.escape(said)) as err:
        load_scenario(config, settings)
    assert "allowed: " in str(err.value)
    doc = yaml.safe_load(Path(config).read_text())
    for key, value in settings.items():
        doc["/**" if key in SHARED_NAMES else "world"]["ros__parameters"][key] = value
    with pytest.raises(ScenarioError, match=re.escape(said)):
        load_scenario(write(tmp_path, doc))
    code, err = run_sim(config, capsys, *(f"--set={k}={v}" for k, v in settings.items()))
    assert code == 2 and len(err) == 1 and said in err[0], err


def test_settings_that_act_are_still_accepted():
    """The neighbours of the refused settings: safe_distance just above obstacle_margin,
    a gain with its path, positions one pair per node, no range sensor (where neither
    safe_distance nor obstacle_margin is used)."""
    load_scenario(OBSTACLES_FILE, {"safe_distance": 0.51})
    load_scenario(CONFIG, {"safe_distance": 0.5, "range_sensor": False})
    load_scenario(CONFIG, {"target_path": [100.0, 100.0], "target_path_gain": 0.1})
    positions = yaml.safe_load(SOURCE_FILE.read_text())["world"]["ros__parameters"]["positions"]
    load_scenario(SOURCE_FILE, {"nodes": 5, "positions": positions[:10]})
    grid = {"layout": "grid", "positions": [], "nodes": 4, "layout_origin": [40.0, 40.0]}
    load_scenario(SOURCE_FILE, {**grid, "layout_spacing": 20.0})


def test_a_grid_setting_with_layout_positions_is_refused_naming_where_it_was_given(tmp_path):
    """layout_spacing, layout_origin and layout_columns were silently ignored with layout
    positions: refused, whether from the file or --set, naming the source and what is
    allowed. A grid setting of a file whose layout --set replaces stays accepted (it was for
    the file's grid), and so does the params.yaml a run of layout positions writes."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(SOURCE_FILE, {"layout_spacing": 20.0})
    assert str(err.value) == (
        "world.layout_spacing: 20.0 (--set) with layout positions, which places the nodes at "
        "`positions` and ignores it; allowed: no layout_spacing with layout positions, or "
        "layout grid to place the nodes on that grid"
    )
    doc = yaml.safe_load(SOURCE_FILE.read_text())
    doc["world"]["ros__parameters"]["layout_columns"] = 3
    path = write(tmp_path, doc)
    with pytest.raises(ScenarioError, match=re.escape(f"world.layout_columns: 3 ({path})")):
        load_scenario(path)
    # --set layout=positions over config/point_target.yaml's grid (spacing, origin)
    pairs = {"nodes": 2, "positions": [50.0, 50.0, 60.0, 60.0]}
    load_scenario(CONFIG, {"layout": "positions", **pairs})
    with pytest.raises(ScenarioError, match=re.escape("world.layout_origin: [1.0, 1.0] (--set)")):
        load_scenario(CONFIG, {"layout": "positions", **pairs, "layout_origin": [1.0, 1.0]})
    params = load_scenario(SOURCE_FILE).ros_parameters()
    assert not {"layout_spacing", "layout_origin", "layout_columns"} & set(
        params["world"]["ros__parameters"]
    )
    load_scenario(write(tmp_path, params, "params.yaml"))


def test_target_outside_field_is_reported():
    """The target must start inside the field."""
    with pytest.raises(ScenarioError, match="world.target_start"):
        load_scenario(CONFIG, {"target_start": [60.0, 500.0]})


SOURCE = Path(__file__).resolve().parents[2] / "config" / "source_obstacles.yaml"
OBSTACLES = Path(__file__).resolve().parents[2] / "config" / "point_obstacles.yaml"


def test_obstacle_and_source_scenarios_load():
    s = load_scenario(SOURCE)
    assert s.tracker.target_kind == "source" and s.world_params.plume is not None
    assert "disk" in s.world_params.obstacles
    assert load_scenario(OBSTACLES).world_params.plume is None


@pytest.mark.parametrize(
    "config, key, value, where, reason",
    [
        (SOURCE, "diffusion", -1.0, "/**.diffusion", "out of range"),
        (SOURCE, "plume_cell", 0.0, "/**.plume_cell", "out of range"),
        (SOURCE, "diffusion", 5000.0, "/**.diffusion", "sub-steps"),
        (SOURCE, "wind", [3.0, 0.0], "/**.wind", "allowed: plume_cell at most"),
        (SOURCE, "plume_cell", 3.0, "/**.plume_cell", "does not divide the field's x side"),
        (SOURCE, "target_path", [100.0, 80.0, 185.0, 50.0], "world.target_path", "waypoint 0"),
        (SOURCE, "target_path", [100.0, 50.0, 185.0, 150.0], "world.target_path", "outside"),
        (SOURCE, "obstacles", "disk(500, 500, 10)", "world.obstacles", "wholly outside"),
        (SOURCE, "target_start", [250.0, 50.0], "world.target_start", "outside the field"),
        (SOURCE, "obstacles", "polygon(1, 1, 5, 5)", "world.obstacles", "at least 3 vertices"),
        (SOURCE, "obstacles", "polygon(0,0,4,4,4,0,0,4)", "world.obstacles", "self-intersecting"),
        (SOURCE, "obstacles", "disk(46, 50, 3)", "world.layout", "node 0 starts at"),
        (SOURCE, "obstacles", "disk(40, 51, 2)", "world.target_start", "obstacle"),
        (SOURCE, "range_sensor", False, "/**.range_sensor", "with obstacles"),
        (SOURCE, "scan_beams", 16, "world.scan_beams", "apart"),
        (SOURCE, "scan_range", 2.0, "world.scan_range", "at least"),
        (OBSTACLES, "obstacle_max_speed", 0.1, "/**.obstacle_max_speed", "below the speed"),
        (OBSTACLES, "obstacle_max_speed", 3.5, "/**.obstacle_max_speed", "below max_speed"),
    ],
)
def test_bad_obstacles_and_plumes_exit_2_naming_the_key(config, key, value, where, reason, capsys):
    """`mstrack sim` refuses them before anything runs: exit 2, one line naming the key."""
    from mstrack_world.cli import main

    code = main(
        [
            "sim",
            str(config),
            "--set",
            f"{key}={yaml.safe_dump(value).strip()}",
            "--steps",
            "1",
            "--out",
            "/tmp/mstrack-never-written",
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert where in err[0] and reason in err[0], err[0]


def test_an_unknown_cell_average_names_the_known_ones():
    with pytest.raises(ScenarioError, match=r"cell_average.*one of per_sensor, joint"):
        load_scenario(CONFIG, {"cell_average": "both"})


def test_an_unknown_measurement_update_names_the_known_ones():
    """measurement_update must be grid or iekf; anything else is refused with both named."""
    with pytest.raises(ScenarioError, match=r"measurement_update.*one of grid, iekf"):
        load_scenario(CONFIG, {"measurement_update": "ukf"})


def test_an_unknown_network_estimate_names_the_known_ones():
    """network_estimate must be narrowest or consensus; a median is refused with both named."""
    with pytest.raises(ScenarioError, match=r"network_estimate.*one of narrowest, consensus"):
        load_scenario(CONFIG, {"network_estimate": "median"})
    with pytest.raises(ScenarioError, match=r"consensus_radius.*-1.*\[0, 10000\]"):
        load_scenario(CONFIG, {"consensus_radius": -1.0})


def run_sim(config, capsys, *extra):
    """`mstrack sim CONFIG` for one step: (exit code, lines on stderr)."""
    from mstrack_world.cli import main

    code = main(["sim", str(config), "--steps", "1", "--out", "/tmp/mstrack-never-written", *extra])
    return code, capsys.readouterr().err.strip().splitlines()


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\xff\xfe\x00garbage", "not a text file (byte 0xff at offset 0 is not UTF-8)"),
        (b"", "is empty"),
        (b"/**:\n  ros__parameters:\n    dt: 1.0\x00\n", "at line 3: character #x0000"),
        (b"world:\n  ros__parameters:\n    seed: 1" + b"0" * 5000, "not valid YAML: Exceeds"),
        (b"world:\n  ros__parameters:\n    seed: 2024-13-01", "not valid YAML: month"),
        (b"world: " + b"[" * 5000 + b"]" * 5000, "nested too deeply"),
    ],
    ids=["binary", "empty", "nul", "long-int", "bad-date", "deep"],
)
def test_an_unreadable_scenario_file_exits_2_naming_it(tmp_path, capsys, content, reason):
    """Binary, empty, control characters, values PyYAML cannot build: one line, exit 2."""
    path = tmp_path / "bad.yaml"
    path.write_bytes(content)
    code, err = run_sim(path, capsys)
    assert code == 2 and len(err) == 1, err
    assert f"{path}: " in err[0] and reason in err[0], err[0]


def test_a_folder_as_scenario_exits_2(tmp_path, capsys):
    code, err = run_sim(tmp_path, capsys)
    assert code == 2 and len(err) == 1, err
    assert f"{tmp_path}: cannot read the scenario file (Is a directory)" in err[0], err[0]


def test_an_alias_bomb_is_echoed_short(tmp_path):
    """Nested aliases make a small file a huge value: the error shows a bounded part of it."""
    lines = ['    dt: [&a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for k in range(1, 6):
        lines.append(f"      , &a{k} [{', '.join([f'*a{k - 1}'] * 9)}]")
    text = "/**:\n  ros__parameters:\n" + "\n".join(lines) + "]\n"
    with pytest.raises(ScenarioError, match=r"^/\*\*\.dt: \[\['lol', .* has the wrong type") as err:
        load_scenario(write(tmp_path, text))
    assert len(str(err.value)) < 500, len(str(err.value))


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [
        ("amplitude", 1 << 20000, "<an integer of about 6021 digits> is out of range"),
        ("nodes", 1 << 20000, "<an integer of about 6021 digits> is out of range"),
        ("field", [1 << 20000, 0, 1, 1], "[<an integer of about 6021 digits>, 0, 1, 1] is not"),
        ("obstacles", "disk(" + "1, " * 50_000, "expected disk(cx, cy, r) or polygon"),
        ("layout", "x" * 100_000, "'xxxxxxxxxxxxxxxxxxxxxx...xxxxxxxxxxxxxxxxxxxxxxx' is not"),
        ("target_start", [[[1.0]]], "[[[...]]] is not a list"),
    ],
    ids=["float", "int", "list", "obstacles", "string", "nested"],
)
def test_a_huge_value_is_echoed_short(key, value, shown):
    with pytest.raises(ScenarioError) as err:
        load_scenario(CONFIG, {key: value})
    assert shown in str(err.value) and len(str(err.value)) < 500, str(err.value)[:500]


def test_a_long_or_odd_unknown_name_is_echoed_short(tmp_path):
    with pytest.raises(ScenarioError, match=r"^world\.5: unknown parameter; known: "):
        load_scenario(write(tmp_path, "world:\n  ros__parameters:\n    5: 1\n"))
    with pytest.raises(ScenarioError, match=r"unknown section 'yyyyyy.*\.\.\.yyy") as err:
        load_scenario(write(tmp_path, {"y" * 100_000: {}}))
    assert len(str(err.value)) < 500


def test_plain_numbers_with_an_exponent_are_floats_as_ros_reads_them(tmp_path):
    """PyYAML (YAML 1.1) reads `1e9` and `1.0e5` (no dot, no exponent sign) as strings; ROS 2
    reads them as numbers and so does the scenario loader, in a file and in --set."""
    text = (
        "/**:\n  ros__parameters:\n    amplitude: 1e9\n    noise_var: 1.0e-1\n"
        "    field: [0, 0, 1.2e2, 12e1]\nworld:\n  ros__parameters:\n    target_speed: 5e0\n"
    )
    s = load_scenario(write(tmp_path, text))
    assert s.shared["amplitude"] == 1e9 and isinstance(s.shared["amplitude"], float)
    assert s.shared["noise_var"] == 0.1 and s.world["target_speed"] == 5.0
    assert s.shared["field"] == [0.0, 0.0, 120.0, 120.0]
    assert yaml_value("2e-1") == 0.2 and yaml_value("-3E+2") == -300.0  # as --set reads it
    assert yaml_value("30") == 30 and isinstance(yaml_value("30"), int)  # an int stays one
    assert yaml_value("'1e9'") == "1e9"  # quoted: a string


@pytest.mark.parametrize(
    ("text", "key", "line", "first"),
    [
        ("/**:\n  ros__parameters:\n    dt: 1.0\n/**:\n  ros__parameters:\n    dt: 2.0\n",
         "'/**'", 4, 1),
        ("world:\n  ros__parameters:\n    nodes: 4\n    seed: 2\n    nodes: 5\n", "'nodes'", 5, 3),
        ("world: {ros__parameters: {nodes: 4, nodes: 4}}\n", "'nodes'", 1, 1),
    ],
    ids=["section", "parameter", "flow"],
)  # fmt: skip
def test_a_duplicate_key_is_an_error_naming_it_and_its_lines(tmp_path, text, key, line, first):
    """PyYAML keeps the last of two equal keys: a second section or parameter would be
    merged or dropped silently. The loader refuses it."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text, "dup.yaml"))
    message = str(err.value)
    assert message.startswith(f"{tmp_path / 'dup.yaml'}: line {line}, column "), message
    assert f"duplicate key {key} (first at line {first})" in message, message


def test_merge_keys_may_be_overridden(tmp_path):
    """`<<:` merges a mapping whose keys the mapping may set again: not a duplicate."""
    text = (
        "/**:\n  ros__parameters: &shared\n    dt: 1.0\n"
        "world:\n  ros__parameters:\n    nodes: 4\n    <<: {seed: 3, nodes: 9}\n"
    )
    s = load_scenario(write(tmp_path, text))
    assert s.world["nodes"] == 4 and s.world["seed"] == 3


def test_an_integer_range_is_stated_in_full():
    from mstrack_node.parameters import SHARED_BY_NAME

    assert SHARED_BY_NAME["drop_seed"].allowed() == "an integer in [0, 2147483647]"
    assert SHARED_BY_NAME["noise_var"].allowed() == "a number in [1e-09, 1e+06]"


def test_a_target_faster_than_the_field_is_wide_is_refused():
    """A border mirrors a step's overshoot once: with target_speed * dt beyond the field's
    smaller side the target was left outside the field (1000 m/s in the 120 m field of
    point_target.yaml: x = -819 m after step 1), and every figure of the run with it.
    The fastest target allowed stays inside the field."""
    with pytest.raises(ScenarioError, match=r"target_speed: 200 m/s .* allowed: at most 120 m/s"):
        load_scenario(CONFIG, {"target_speed": 200.0})
    with pytest.raises(ScenarioError, match=r"at most 240 m/s"):  # dt 0.5 s: 240 m/s allowed
        load_scenario(CONFIG, {"target_speed": 250.0, "dt": 0.5})
    from mstrack_world.core.world import World

    scenario = load_scenario(CONFIG, {"target_speed": 120.0, "target_turn_sd": 1.0})
    world = World(scenario.world_params, scenario.initial_positions())
    field = np.array(scenario.shared["field"], float)
    for _ in range(200):
        world.advance(np.zeros_like(world.positions))
        assert np.all(world.target >= field[:2]) and np.all(world.target <= field[2:])


def test_a_drop_seed_the_file_sets_is_kept_for_a_run(tmp_path):
    """`drop_seed` in the file's `/**` was replaced by the scenario seed for `mstrack sim`,
    `run` and `sweep` (params.yaml said 1 for a file's 99): only an unset one defaults."""
    from mstrack_world.scenario import load_run_scenario

    doc = with_value("/**", "drop_probability", 0.3)
    unset = write(tmp_path, doc, "unset.yaml")
    doc["/**"]["ros__parameters"]["drop_seed"] = 99
    chosen = write(tmp_path, doc, "chosen.yaml")
    assert load_run_scenario(unset, {"seed": 4}).shared["drop_seed"] == 4
    assert load_run_scenario(chosen, {"seed": 4}).shared["drop_seed"] == 99
    assert load_run_scenario(chosen, {"seed": 4, "drop_seed": 7}).shared["drop_seed"] == 7


@pytest.mark.parametrize("cell", [3.0, 2.98507, 1.7, 0.45])
def test_the_plume_cell_a_refusal_suggests_is_taken(cell):
    """The refusal of a plume_cell that does not divide the field suggested one that was
    refused in turn: 200 / 67 shown as 2.98507 (67.0001 cells), and on the 200 m x 100 m
    field of config/source_obstacles.yaml a divisor of the x side alone (3 -> 2.98507)."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(SOURCE, {"plume_cell": cell})
    message = str(err.value)
    assert "allowed: a plume_cell of 200 / n m that also divides 100 m, e.g. " in message, message
    suggested = float(message.rpartition("e.g. ")[2])
    assert abs(suggested - cell) < 0.1 * cell
    assert load_scenario(SOURCE, {"plume_cell": suggested}).shared["plume_cell"] == suggested


@pytest.mark.parametrize("height", [100.5, 141.42135, 314.159265])
def test_a_field_whose_sides_share_no_cell_near_the_plume_cell_is_told_one_they_share(height):
    """A 200 m x 100.5 m field with plume_cell 2 was told "allowed: a plume_cell of 100.5 / n
    m", which does not divide 200 m either; now it is told one that divides both (0.5)."""
    field = [0.0, 0.0, 200.0, height]
    with pytest.raises(ScenarioError) as err:
        load_scenario(SOURCE, {"field": field})
    message = str(err.value)
    assert f"200 / n m that also divides {height:g} m, e.g. " in message, message
    suggested = float(message.rpartition("e.g. ")[2])
    assert load_scenario(SOURCE, {"field": field, "plume_cell": suggested}).shared["field"] == field


@pytest.mark.parametrize(
    ("value", "complaint"),
    [
        (None, "None is empty (YAML null); write '' for an empty string"),
        (["disk(47, 47, 6)", "disk(20, 100, 3)"], "is not a string"),
    ],
)
def test_obstacles_that_are_not_a_string_are_told_so(value, complaint):
    """`--set obstacles=` (YAML null) and a YAML list of obstacles were refused as "not an
    allowed choice", although world.obstacles has no choices: it is one string."""
    with pytest.raises(ScenarioError) as err:
        load_scenario(OBSTACLES, {"obstacles": value})
    assert "world.obstacles: " in str(err.value) and complaint in str(err.value), err.value
    assert "allowed: a string" in str(err.value)
