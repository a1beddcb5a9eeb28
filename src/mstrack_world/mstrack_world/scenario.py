"""Scenario files: ROS 2 parameter files with `/**:` (shared by every node) and `world:`.

`load_scenario` validates every key against the parameter tables before anything starts and
raises `ScenarioError` with one message naming the key, the value and what is allowed.
"""

from __future__ import annotations

import difflib
import math
import re
import reprlib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mstrack_node.core.tracker import CONSENSUS_RADIUS_M, NETWORK_ESTIMATES, TrackerParams
from mstrack_node.parameters import (
    SHARED_PARAMETERS,
    ParamSpec,
    tracker_params,
    void_shared_parameter,
)
from mstrack_world.core.obstacles import ObstacleField, ObstacleSyntaxError, parse_obstacles
from mstrack_world.core.plume import PlumeParams, substeps, wind_problem
from mstrack_world.core.world import WorldParams, disc_graph_connected, grid_layout

# what places the nodes on a grid: layout 'positions' ignores them (check_layout_sources)
GRID_SETTINGS = ("layout_spacing", "layout_origin", "layout_columns")
# the policies a gas source's node step has (core/tracker.py, `_source_step`)
SOURCE_POLICIES = ("paper", "static")
MAX_PLUME_SUBSTEPS = 1000  # more sub-steps per step than this: the scenario is refused

WORLD_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("nodes", int, 25, 1, 1000, "number of sensor nodes"),
    ParamSpec("steps", int, 200, 1, 10_000_000, "number of lockstep steps"),
    ParamSpec("seed", int, 1, 0, 2**31 - 1, "seed of every random draw of the world"),
    ParamSpec(
        "layout", str, "grid", description="initial node layout", choices=("grid", "positions")
    ),
    ParamSpec("layout_spacing", float, 25.0, 0.0, 1e4, "grid spacing (m)"),
    ParamSpec(
        "layout_origin",
        list,
        [10.0, 10.0],
        description="position of the first grid node (m)",
        length=2,
    ),
    ParamSpec("layout_columns", int, 0, 0, 1000, "grid columns; 0 takes ceil(sqrt(nodes))"),
    ParamSpec(
        "positions",
        list,
        [],
        description="layout 'positions': [x0, y0, x1, y1, ...], one pair per node (m)",
    ),
    ParamSpec(
        "target_start", list, [60.0, 60.0], description="initial target position (m)", length=2
    ),
    ParamSpec("target_speed", float, 5.0, 0.0, 1e3, "constant target speed (m/s)"),
    ParamSpec("target_heading_deg", float, 30.0, -360.0, 360.0, "initial target heading (degrees)"),
    ParamSpec(
        "target_turn_sd",
        float,
        0.3,
        0.0,
        10.0,
        "standard deviation of the target's turn per step (rad)",
    ),
    ParamSpec(
        "obstacles",
        str,
        "",
        description="obstacles, ';'-separated: disk(cx, cy, r) or polygon(x1, y1, x2, y2, ...), "
        "each optionally followed by velocity(vx, vy) or path(speed, dx1, dy1, ...)",
    ),
    ParamSpec("scan_beams", int, 360, 8, 100_000, "beams of each node's range scan"),
    ParamSpec("scan_range", float, 9.0, 0.1, 1e4, "range limit of the range scan (m)"),
    ParamSpec(
        "target_path",
        list,
        [],
        description="waypoints [x0, y0, x1, y1, ...] the target's heading is pulled towards "
        "(a road); empty: none",
    ),
    ParamSpec(
        "target_path_gain",
        float,
        0.0,
        0.0,
        1.0,
        "fraction of the heading error to the next waypoint corrected per step",
    ),
    ParamSpec(
        "target_clearance",
        float,
        2.0,
        0.0,
        1e3,
        "distance the target keeps from obstacles (it reflects off them) (m)",
    ),
    ParamSpec(
        "source_burn_in_steps",
        int,
        10,
        0,
        1_000_000,
        "steps before source_error_m starts counting",
    ),
    ParamSpec(
        "network_estimate",
        str,
        "narrowest",
        description="which node's track is the network's estimate (summary.json, "
        "/mstrack/estimate): narrowest, the smallest det P_pos; consensus, the narrowest of "
        "the tracks that agree with the most others (core/tracker.py, network_estimate)",
        choices=NETWORK_ESTIMATES,
    ),
    ParamSpec(
        "consensus_radius",
        float,
        CONSENSUS_RADIUS_M,
        0.0,
        1e4,
        "network_estimate consensus: two tracks agree within this distance (m)",
    ),
    ParamSpec(
        "density_every", int, 10, 1, 1_000_000, "run.npz keeps the density field every N steps"
    ),
    ParamSpec(
        "step_deadline_s",
        float,
        2.0,
        0.001,
        600.0,
        "wall-clock time the world waits for a step's messages (s)",
    ),
    ParamSpec(
        "adaptive_deadline",
        bool,
        False,
        description="shorten the step deadline to 20 x the slowest recent phase, at least "
        "min_step_deadline_s, once every live node has answered 10 phases",
    ),
    ParamSpec(
        "min_step_deadline_s",
        float,
        0.5,
        0.001,
        600.0,
        "shortest step deadline of the adaptive deadline (s)",
    ),
    ParamSpec(
        "step_period_s",
        float,
        0.0,
        0.0,
        3600.0,
        "wall-clock period of a step (s): 0, lockstep (the next step as soon as every live "
        "node has answered); > 0, real time (a step every step_period_s, reports closed "
        "half a period after its start, controls at its end, whoever is late)",
    ),
    ParamSpec(
        "startup_timeout_s",
        float,
        120.0,
        1.0,
        3600.0,
        "wall-clock time the world waits for all nodes at start (s)",
    ),
)


class ScenarioError(ValueError):
    """A scenario file or override that cannot run; the message says what and why."""


class _ShortRepr(reprlib.Repr):
    """reprlib with limits that keep an echoed value short, however large or deeply nested
    (an alias bomb's repr alone would take gigabytes)."""

    def __init__(self) -> None:
        super().__init__()
        self.maxlevel = 2
        self.maxlist = self.maxtuple = self.maxdict = self.maxset = self.maxfrozenset = 5
        self.maxstring = self.maxother = 50
        self.maxlong = 40

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:  # repr() refuses ints beyond 4300 digits
            return f"<an integer of about {int(x.bit_length() * math.log10(2)) + 1} digits>"
        return super().repr_int(x, level)


def shown(value: Any) -> str:
    """`value` as a bounded repr for an error message."""
    return _ShortRepr().repr(value)


def _clipped(message: str, limit: int = 300) -> str:
    """`message` with its middle cut out if longer than `limit` (its start names the part,
    its end what is wrong)."""
    if len(message) <= limit:
        return message
    return f"{message[: limit // 2]}...{message[-limit // 2 :]}"


class _DuplicateKeyError(yaml.constructor.ConstructorError):
    """A key given twice in one YAML mapping."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, except that a key repeated in one mapping is an error (PyYAML
    keeps the last value, silently merging two sections or dropping a parameter), and that
    a plain number with an exponent but no dot or no exponent sign (`1e9`, `1.0e5`) is a
    float, as ROS 2 and YAML 1.2 read it (YAML 1.1, which PyYAML follows, reads a string)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # keys merged in with `<<:` may be overridden
            key = self.construct_object(key_node, deep=deep)
            try:
                seen = key in first_line
            except TypeError:
                continue  # an unhashable key: the base class reports it
            if seen:
                raise _DuplicateKeyError(
                    None,
                    None,
                    f"duplicate key {shown(key)} (first at line {first_line[key]})",
                    key_node.start_mark,
                )
            first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def yaml_value(text: str) -> Any:
    """`text` read as the scenario loader reads YAML (as `--set KEY=VALUE` gives a value)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    path: str
    shared: dict[str, Any]
    world: dict[str, Any]

    @property
    def tracker(self) -> TrackerParams:
        """Parameters of the algorithm core."""
        return tracker_params(self.shared)

    @property
    def world_params(self) -> WorldParams:
        """Parameters of the world core."""
        s, w = self.shared, self.world
        return WorldParams(
            field=tuple(s["field"]),
            dt=s["dt"],
            sensing_radius=s["sensing_radius"],
            amplitude=s["amplitude"],
            noise_var=s["noise_var"],
            max_speed=s["max_speed"],
            target_start=tuple(w["target_start"]),
            target_speed=w["target_speed"],
            target_heading_deg=w["target_heading_deg"],
            target_turn_sd=w["target_turn_sd"],
            seed=w["seed"],
            target_kind=s["target_kind"],
            obstacles=w["obstacles"],
            scan_beams=w["scan_beams"],
            scan_range=w["scan_range"],
            target_path=tuple(w["target_path"]),
            target_path_gain=w["target_path_gain"],
            target_clearance=w["target_clearance"],
            plume=PlumeParams(
                field=tuple(s["field"]),
                cell=s["plume_cell"],
                diffusion=s["diffusion"],
                rate=s["source_rate"],
                wind=tuple(s["wind"]),
            )
            if s["target_kind"] == "source"
            else None,
        )

    def initial_positions(self) -> np.ndarray:
        """Initial node positions (N,2)."""
        w = self.world
        if w["layout"] == "positions":
            return np.array(w["positions"][: 2 * w["nodes"]], dtype=float).reshape(-1, 2)
        return grid_layout(
            w["nodes"], w["layout_spacing"], tuple(w["layout_origin"]), w["layout_columns"]
        )

    def ros_parameters(self) -> dict[str, dict[str, Any]]:
        """The scenario as a ROS 2 parameter file mapping, overrides applied, without the
        grid settings a layout 'positions' ignores (a file that gave them is refused)."""
        ignored = GRID_SETTINGS if self.world["layout"] == "positions" else ()
        return {
            "/**": {"ros__parameters": dict(self.shared)},
            "world": {"ros__parameters": {k: v for k, v in self.world.items() if k not in ignored}},
        }


def _is_finite_number(value: Any) -> bool:
    """True for an int or float (not a bool) that is a finite float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond the float range
        return False


def _coerce(spec: ParamSpec, value: Any, where: str) -> Any:
    def fail(reason: str) -> ScenarioError:
        return ScenarioError(
            f"{where}.{spec.name}: {shown(value)} {reason}; allowed: {spec.allowed()}"
        )

    if spec.kind is bool:
        if not isinstance(value, bool):
            raise fail("is not a boolean")
        return value
    if spec.kind is str:
        if value is None and not spec.choices:  # `key:` or `--set key=` reads as YAML null
            raise fail("is empty (YAML null); write '' for an empty string")
        if not isinstance(value, str):
            raise fail("is not a string")
        if spec.choices and value not in spec.choices:
            raise fail("is not an allowed choice")
        return value
    if spec.kind is list:
        numbers = value if isinstance(value, list) else None
        if numbers is None or not all(_is_finite_number(v) for v in numbers):
            raise fail("is not a list of finite numbers")
        if spec.length is not None and len(numbers) != spec.length:
            raise fail(f"has {len(numbers)} entries")
        return [float(v) for v in numbers]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail("has the wrong type")
    if spec.kind is int:
        if isinstance(value, float):
            raise fail("is not an integer")
    else:
        try:
            value = float(value)
        except OverflowError:
            raise fail("is out of range") from None
        if not math.isfinite(value):
            raise fail("is not finite")
    if (spec.low is not None and value < spec.low) or (spec.high is not None and value > spec.high):
        raise fail("is out of range")
    return value


def _section(doc: dict[str, Any], key: str, path: str) -> dict[str, Any]:
    part = doc.get(key, {})
    if part is None:
        return {}
    if not isinstance(part, dict) or set(part) - {"ros__parameters"}:
        raise ScenarioError(f"{path}: section '{key}' must hold only 'ros__parameters'")
    params = part.get("ros__parameters")
    if params is None:
        return {}
    if not isinstance(params, dict):
        raise ScenarioError(f"{path}: '{key}.ros__parameters' must be a mapping of parameter names")
    return params


SECTION_PARAMETERS = {"/**": SHARED_PARAMETERS, "world": WORLD_PARAMETERS}


def _unknown_parameter(key: str, where: str) -> ScenarioError:
    """The error for `key`, unknown in section `where` ('/**', 'world', or --set for both):
    the parameter of the other section it is, or the nearest names, and all known ones."""
    sections = {w: specs for w, specs in SECTION_PARAMETERS.items() if where in (w, "--set")}
    known = sorted(s.name for specs in sections.values() for s in specs)
    other = [w for w, specs in SECTION_PARAMETERS.items() if key in {s.name for s in specs}]
    if other:
        hint = f" here; it is a parameter of section '{other[0]}'"
    else:
        near = difflib.get_close_matches(str(key), known, n=3) if len(str(key)) < 100 else []
        hint = f" (did you mean {' or '.join(near)}?)" if near else ""
    name = key if isinstance(key, str) and len(key) <= 60 else shown(key)
    label = f"--set {name}" if where == "--set" else f"{where}.{name}"
    return ScenarioError(f"{label}: unknown parameter{hint}; known: {', '.join(known)}")


def _validated(specs: tuple[ParamSpec, ...], given: dict[str, Any], where: str) -> dict[str, Any]:
    known = {s.name: s for s in specs}
    for key in given:
        if key not in known:
            raise _unknown_parameter(key, where)
    return {
        name: _coerce(spec, given.get(name, spec.default), where) for name, spec in known.items()
    }


def _read_yaml(path: str) -> Any:
    """The YAML document of the scenario file at `path`; ScenarioError naming the file and
    what is wrong if it cannot be read, is not UTF-8 text or is not valid YAML."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario file ({exc.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            f"{path}: not a text file (byte {data[exc.start]:#04x} at offset {exc.start} is not "
            "UTF-8); allowed: a ROS 2 parameter file (YAML, UTF-8)"
        ) from None
    try:
        return yaml_value(text)
    except _DuplicateKeyError as exc:
        mark = exc.problem_mark
        raise ScenarioError(
            f"{path}: line {mark.line + 1}, column {mark.column + 1}: {exc.problem}; allowed: "
            "each section and parameter once"
        ) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        if mark is None and isinstance(exc, yaml.reader.ReaderError):
            line = text.count("\n", 0, exc.position) + 1
            where, problem = f" at line {line}", f"character #x{exc.character:04x}: {exc.reason}"
        else:
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            problem = getattr(exc, "problem", None) or "syntax error"
        raise ScenarioError(
            f"{path}: not valid YAML{where}: {problem}; allowed: a ROS 2 parameter file"
        ) from None
    except RecursionError:
        raise ScenarioError(
            f"{path}: nested too deeply to read; allowed: a ROS 2 parameter file"
        ) from None
    except ValueError as exc:  # a value PyYAML cannot build: a 5000-digit int, 2024-13-01
        raise ScenarioError(
            f"{path}: not valid YAML: {exc}; allowed: a ROS 2 parameter file"
        ) from None


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read, validate and return a scenario; `overrides` replace `world:` or `/**:` keys."""
    path = str(path)
    doc = _read_yaml(path)
    if not isinstance(doc, dict):
        raise ScenarioError(
            f"{path}: {'is empty' if doc is None else 'is not a mapping'}; expected a ROS 2 "
            "parameter file with '/**:' and 'world:' sections"
        )
    for key in doc:
        if key not in ("/**", "world"):
            raise ScenarioError(
                f"{path}: unknown section {shown(key)}; allowed sections: '/**', 'world'"
            )
    shared_in = dict(_section(doc, "/**", path))
    world_in = dict(_section(doc, "world", path))
    shared_names = {s.name for s in SHARED_PARAMETERS}
    world_names = {s.name for s in WORLD_PARAMETERS}
    for key, value in (overrides or {}).items():
        if key not in shared_names | world_names:
            raise _unknown_parameter(key, "--set")
        (shared_in if key in shared_names else world_in)[key] = value
    shared = _validated(SHARED_PARAMETERS, shared_in, "/**")
    world = _validated(WORLD_PARAMETERS, world_in, "world")
    scenario = Scenario(path=path, shared=shared, world=world)
    file_keys = set(_section(doc, "world", path))
    check_layout_sources(world, [(path, file_keys), ("--set", set(overrides or {}))])
    check_consistency(scenario)
    return scenario


def load_run_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """load_scenario for a run of `mstrack run`, `sim` or `sweep`: with the lossy radio on
    and `drop_seed` given neither among the overrides nor in the file, the radio is seeded by
    the scenario seed (README, `--drop`), so that each seed of a sweep has its own drops,
    those of `mstrack sim --seed`."""
    overrides = dict(overrides or {})
    scenario = load_scenario(path, overrides)
    in_file = _section(_read_yaml(str(path)), "/**", str(path))  # load_scenario read it
    chosen = "drop_seed" in overrides or "drop_seed" in in_file
    if scenario.shared["drop_probability"] > 0 and not chosen:
        scenario = load_scenario(path, {**overrides, "drop_seed": scenario.world["seed"]})
    return scenario


MIN_STEP_PERIOD_S = 0.01  # a real-time step holds two rounds of messages between processes


def check_positions(w: dict[str, Any]) -> None:
    """ScenarioError unless `positions` holds one x, y pair per node with layout
    'positions', and nothing with layout 'grid' (which ignores it)."""
    given, nodes = len(w["positions"]), w["nodes"]
    if w["layout"] == "positions" and given != 2 * nodes:
        # more used to be cut to the first nodes silently, an odd one out included
        left_out = " (the positions beyond them would be left out)" if given > 2 * nodes else ""
        raise ScenarioError(
            f"world.positions: {given} numbers for {nodes} nodes{left_out}; allowed: exactly "
            f"2 * nodes = {2 * nodes} numbers, an x, y pair per node (or nodes "
            f"{given // 2} for these {given // 2} pairs)"
        )
    if w["layout"] == "grid" and given:
        raise ScenarioError(
            f"world.positions: {given} numbers with layout grid, which places the nodes on "
            "its grid (layout_spacing, layout_origin, layout_columns) and ignores them; "
            "allowed: layout positions to place the nodes there, or positions [] with grid"
        )


def check_layout_sources(world: dict[str, Any], sources: list[tuple[str, set[str]]]) -> None:
    """ScenarioError if layout 'positions' goes with a grid setting (GRID_SETTINGS), which it
    ignores, given by the source that chose the layout or a later one. `sources`: (name, the
    keys it gives) in the order they apply, each winning over those before; checked here,
    where what was given is still known (a loaded scenario holds every default too). A grid
    setting of a source before the one that chose positions is not refused: that choice
    replaced the grid it was for (`--set layout=positions` on config/point_target.yaml)."""
    if world["layout"] != "positions":
        return
    chose = max((i for i, (_, keys) in enumerate(sources) if "layout" in keys), default=0)
    for name, keys in sources[chose:]:
        for key in GRID_SETTINGS:
            if key in keys:
                raise ScenarioError(
                    f"world.{key}: {shown(world[key])} ({name}) with layout positions, which "
                    f"places the nodes at `positions` and ignores it; allowed: no {key} with "
                    "layout positions, or layout grid to place the nodes on that grid"
                )


def check_consistency(s: Scenario) -> None:
    """ScenarioError unless the layout, field and target start make a runnable scenario."""
    f = s.shared["field"]
    if not (f[0] < f[2] and f[1] < f[3]):
        raise ScenarioError(f"/**.field: {f} is empty; allowed: xmin < xmax and ymin < ymax")
    w = s.world
    check_positions(w)
    void = void_shared_parameter(s.shared)
    if void is not None:
        raise ScenarioError(f"/**.{void[0]}: {void[1]}")
    pos = s.initial_positions()
    lo, hi = np.array(f[:2]), np.array(f[2:])
    outside = np.flatnonzero(np.any((pos < lo) | (pos > hi), axis=1))
    if outside.size:
        i = int(outside[0])
        raise ScenarioError(
            f"world.layout: node {i} starts at {pos[i].tolist()}, outside the field {f}; "
            "allowed: every node inside the field (change layout_spacing, layout_origin or field)"
        )
    t = np.array(w["target_start"])
    if np.any(t < lo) or np.any(t > hi):
        raise ScenarioError(f"world.target_start: {w['target_start']} is outside the field {f}")
    side, dt = float(min(hi - lo)), s.shared["dt"]
    if w["target_speed"] * dt > side:
        # a border mirrors a step's overshoot once (core/world.py, the bound and the filter's
        # prediction alike): an overshoot beyond the whole field left the target outside it
        raise ScenarioError(
            f"world.target_speed: {w['target_speed']:g} m/s moves the target "
            f"{w['target_speed'] * dt:g} m a step (dt {dt:g} s), more than the field's smaller "
            f"side {side:g} m, and one reflection off a border would leave it outside the "
            f"field; allowed: at most {side / dt:g} m/s (or a larger field or a shorter dt)"
        )
    check_obstacles_and_plume(s, pos)
    if 0.0 < w["step_period_s"] < MIN_STEP_PERIOD_S:
        raise ScenarioError(
            f"world.step_period_s: {w['step_period_s']:g} s is shorter than one round of "
            f"messages can be; allowed: 0 (lockstep) or at least {MIN_STEP_PERIOD_S:g} s"
        )
    if not disc_graph_connected(pos, s.shared["comm_radius"]):
        raise ScenarioError(
            f"world.layout: the {len(pos)} nodes do not start connected within comm_radius "
            f"{s.shared['comm_radius']:g} m; allowed: a connected layout (reduce layout_spacing)"
        )


def _divides(cell: float, side: float) -> bool:
    """Whether `side` is a whole number of cells `cell` (to 1e-6 of a cell per cell)."""
    cells = side / cell
    return abs(cells - round(cells)) <= 1e-6 * max(1.0, cells)


def _dividing_cell(cell: float, sides: tuple[float, float]) -> float | None:
    """The plume_cell nearest `cell` that divides both sides, sides[0] / n for n within 100 of
    sides[0] / cell; else the one nearest `cell` among the divisors of the sides' largest
    common cell, if their ratio is a fraction of terms up to 1000 (None if it is not)."""
    first = max(1, round(sides[0] / cell))
    counts = sorted(range(max(1, first - 100), first + 101), key=lambda n: abs(sides[0] / n - cell))
    near = next((sides[0] / n for n in counts if _divides(sides[0] / n, sides[1])), None)
    if near is not None:
        return near
    ratio = Fraction(sides[0] / sides[1]).limit_denominator(1000)
    common = sides[0] / ratio.numerator  # 200 m and 100.5 m (ratio 400 / 201): 0.5 m
    if not _divides(common, sides[1]):
        return None
    return common / max(1, round(common / cell))


def check_obstacles_and_plume(s: Scenario, pos: np.ndarray) -> None:
    """ScenarioError unless obstacles, range scan and plume make sense together."""
    sh, w = s.shared, s.world
    try:
        obstacles = parse_obstacles(w["obstacles"])
    except ObstacleSyntaxError as exc:
        raise ScenarioError(f"world.obstacles: {_clipped(str(exc))}") from None
    fastest = max((o.max_speed for o in obstacles), default=0.0)
    if fastest > sh["obstacle_max_speed"] + 1e-12:
        i = int(np.argmax([o.max_speed for o in obstacles]))
        raise ScenarioError(
            f"/**.obstacle_max_speed: {sh['obstacle_max_speed']:g} m/s is below the speed "
            f"{fastest:g} m/s of obstacle {i}; allowed: at least the fastest obstacle's speed"
        )
    if fastest > 0 and sh["obstacle_max_speed"] >= sh["max_speed"]:
        raise ScenarioError(
            f"/**.obstacle_max_speed: {sh['obstacle_max_speed']:g} m/s; allowed: below max_speed "
            f"{sh['max_speed']:g} m/s, or a node could not get out of a moving obstacle's way"
        )
    field = ObstacleField(obstacles, tuple(sh["field"]), sh["dt"])
    if obstacles and not sh["range_sensor"]:
        raise ScenarioError(
            "/**.range_sensor: false with obstacles; allowed: true (the nodes see obstacles "
            "only through their range scans)"
        )
    if obstacles:
        end = sh["obstacle_margin"] + sh["obstacle_max_speed"] * sh["dt"]
        reach = end + sh["max_speed"] * sh["dt"]
        if w["scan_range"] < max(reach, sh["safe_distance"]):
            raise ScenarioError(
                f"world.scan_range: {w['scan_range']:g} m; allowed: at least "
                f"{max(reach, sh['safe_distance']):g} m (safe_distance, and obstacle_margin + "
                "(obstacle_max_speed + max_speed) * dt: what one step can reach)"
            )
        spacing = 2.0 * np.pi * reach / w["scan_beams"]
        if spacing > sh["obstacle_margin"]:
            raise ScenarioError(
                f"world.scan_beams: {w['scan_beams']} beams are {spacing:.3g} m apart at the "
                f"reach of a step ({reach:g} m); allowed: at most obstacle_margin "
                f"{sh['obstacle_margin']:g} m apart, i.e. at least "
                f"{int(np.ceil(2 * np.pi * reach / sh['obstacle_margin']))} beams"
            )
        clear = field.clearance(pos)
        bad = np.flatnonzero(clear < end)
        if bad.size:
            i = int(bad[0])
            where = "inside an obstacle" if clear[i] <= 0 else f"{clear[i]:.3g} m from an obstacle"
            raise ScenarioError(
                f"world.layout: node {i} starts at {pos[i].tolist()}, {where}; allowed: at least "
                f"obstacle_margin + obstacle_max_speed * dt = {end:g} m from every obstacle"
            )
        t = np.array(w["target_start"], float)
        if field.clearance(t[None])[0] < w["target_clearance"]:
            raise ScenarioError(
                f"world.target_start: {w['target_start']} is inside or within target_clearance "
                f"{w['target_clearance']:g} m of an obstacle"
            )
    if len(w["target_path"]) % 2:
        raise ScenarioError(
            f"world.target_path: {len(w['target_path'])} numbers; allowed: x, y pairs"
        )
    waypoints, gain = len(w["target_path"]) // 2, w["target_path_gain"]
    if waypoints and gain == 0.0:
        raise ScenarioError(
            f"world.target_path_gain: 0 with a target_path of {waypoints} "
            f"waypoint{'s' if waypoints > 1 else ''}, which then never pulls the target (it "
            "runs as without them); allowed: a gain in (0, 1] with waypoints "
            "(config/source_obstacles.yaml: 0.2), or target_path []"
        )
    if gain > 0.0 and not waypoints:
        raise ScenarioError(
            f"world.target_path_gain: {gain:g} without a target_path pulls the target towards "
            "nothing; allowed: 0 without waypoints, or target_path [x0, y0, x1, y1, ...] "
            "for the gain to pull it along"
        )
    f = sh["field"]
    for k, point in enumerate(np.array(w["target_path"], float).reshape(-1, 2)):
        # the target pursues a waypoint until within 2 steps of it or past it: one it
        # cannot reach would pull it against a border or an obstacle for the rest of the run
        if np.any(point < f[:2]) or np.any(point > f[2:]):
            raise ScenarioError(
                f"world.target_path: waypoint {k} {point.tolist()} is outside the field {f}; "
                "allowed: waypoints inside the field"
            )
        if obstacles and field.clearance(point[None])[0] < w["target_clearance"]:
            raise ScenarioError(
                f"world.target_path: waypoint {k} {point.tolist()} is inside or within "
                f"target_clearance {w['target_clearance']:g} m of an obstacle; allowed: "
                "waypoints the target can reach"
            )
    for k, o in enumerate(obstacles):
        lo, hi = o.bounds(np.zeros(2))
        if np.any(hi <= f[:2]) or np.any(lo >= f[2:]):
            raise ScenarioError(
                f"world.obstacles: obstacle {k} lies wholly outside the field {f}; allowed: "
                "obstacles that reach into the field"
            )
    if sh["target_kind"] != "source":
        return
    if sh["policy"] == "fisher" and sh["mobile"]:
        raise ScenarioError(
            "/**.policy: fisher plans with the Fisher information of amplitude sensors (a point "
            "target, mstrack_world/core/planner.py), not of density readings; allowed with "
            f"target_kind source: {', '.join(SOURCE_POLICIES)}"
        )
    if sh["policy"] not in SOURCE_POLICIES and sh["mobile"]:
        # the source's node step has the paper's motion only: these ran as `paper`
        raise ScenarioError(
            f"/**.policy: {sh['policy']} is a baseline of the point target's node step, which "
            f"a gas source's does not have; allowed with target_kind source: "
            f"{', '.join(SOURCE_POLICIES)}"
        )
    cell = sh["plume_cell"]
    if cell > min(f[2] - f[0], f[3] - f[1]) / 4.0:
        raise ScenarioError(
            f"/**.plume_cell: {cell:g} m; allowed: at most a quarter of the field's smaller side"
        )
    sides = (f[2] - f[0], f[3] - f[1])
    for axis, side in enumerate(sides):
        cells = side / cell
        if not _divides(cell, side):
            # the example divides both sides, and is shown exactly enough to be taken as it is
            near = _dividing_cell(cell, sides)
            allowed = (
                f"one that divides both sides, {sides[0]:g} m and {sides[1]:g} m (they have "
                "no common cell size: change the field)"
            )
            if near is not None:
                allowed = f"{sides[0]:g} / n m that also divides {sides[1]:g} m, e.g. {near:.12g}"
            raise ScenarioError(
                f"/**.plume_cell: {cell:g} m does not divide the field's {'xy'[axis]} side "
                f"{side:g} m ({cells:.4g} cells): the density grid would not cover the field; "
                f"allowed: a plume_cell of {allowed}"
            )
    n_sub = substeps(sh["diffusion"], tuple(sh["wind"]), cell, sh["dt"])
    if n_sub > MAX_PLUME_SUBSTEPS:
        raise ScenarioError(
            f"/**.diffusion: sigma = {sh['diffusion']:g} m^2/s with plume_cell {cell:g} m and dt "
            f"{sh['dt']:g} s needs {n_sub} sub-steps per step for a stable, non-negative field "
            f"(sigma dt_s / dq^2 <= 1/8); allowed: at most {MAX_PLUME_SUBSTEPS} "
            "(raise plume_cell or lower diffusion)"
        )
    problem = wind_problem(sh["diffusion"], tuple(sh["wind"]), cell, sh["dt"])
    if problem:
        raise ScenarioError(f"/**.wind: {problem}")
