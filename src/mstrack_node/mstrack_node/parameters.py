"""Parameters every sensor node shares with the world (`/**:` in a scenario file).

One table drives the rclpy parameter declarations (descriptors with ranges), the scenario
validation of `mstrack run` / `mstrack sim`, and the core's `TrackerParams`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from mstrack_node.core.estimation import CELL_AVERAGES
from mstrack_node.core.tracker import MEASUREMENT_UPDATES, POLICIES, TrackerParams


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its name, type, default, allowed range and meaning."""

    name: str
    kind: type  # float, int, bool, str, or list (of floats)
    default: Any
    low: float | None = None
    high: float | None = None
    description: str = ""
    length: int | None = None  # for lists: exact length
    choices: tuple[str, ...] | None = None
    box: bool = False  # a list [xmin, ymin, xmax, ymax] of finite numbers, xmin < xmax, ymin < ymax

    def allowed(self) -> str:
        """Human-readable statement of the allowed values."""
        if self.kind is bool:
            return "true or false"
        if self.kind is str:
            return "one of " + ", ".join(self.choices) if self.choices else "a string"
        if self.box:
            return "[xmin, ymin, xmax, ymax], finite, with xmin < xmax and ymin < ymax"
        if self.kind is list:
            return f"a list of {self.length} numbers" if self.length else "a list of numbers"
        kind = "an integer" if self.kind is int else "a number"

        def text(v: float) -> str:  # an integer bound in full: 2147483647, not 2.14748e+09
            return str(int(v)) if self.kind is int else f"{v:g}"

        lo = "-inf" if self.low is None else text(self.low)
        hi = "inf" if self.high is None else text(self.high)
        return f"{kind} in [{lo}, {hi}]"


SHARED_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("use_sim_time", bool, True, description="take time from the world's /clock"),
    ParamSpec("dt", float, 1.0, 0.01, 60.0, "sampling interval of one lockstep step (s)"),
    ParamSpec("comm_radius", float, 30.0, 1.0, 1e4, "communication radius r_c (m)"),
    ParamSpec(
        "sensing_radius", float, 25.0, 0.5, 1e4, "sensing radius r_s of the amplitude sensor (m)"
    ),
    ParamSpec("amplitude", float, 100.0, 1e-6, 1e9, "source constant a of z = a/||p - eta|| + v"),
    ParamSpec("noise_var", float, 0.1, 1e-9, 1e6, "variance of the sensing noise v"),
    ParamSpec("max_speed", float, 3.0, 0.0, 1e3, "node speed limit (m/s), enforced by the world"),
    ParamSpec("alpha", float, 1.0, 0.0, 1e9, "weight of the connectivity potential U in J"),
    ParamSpec("beta", float, 0.001, 0.0, 1e9, "weight of the kinetic energy C in J"),
    ParamSpec("mass", float, 1.0, 1e-6, 1e6, "node mass m in C (kg)"),
    ParamSpec(
        "stretch_start",
        float,
        0.8,
        0.0,
        0.99,
        "edge length, as a fraction of r_c, where phi starts to fall",
    ),
    ParamSpec(
        "accel_psd",
        float,
        1.0,
        0.0,
        1e6,
        "process-noise density of the constant-velocity model (m^2/s^3)",
    ),
    ParamSpec(
        "turn_sd",
        float,
        0.0,
        0.0,
        3.14,
        "heading change per step (rad, sd) that the filter's process noise adds for a turning"
        " constant-speed target; 0: white-noise acceleration only",
    ),
    ParamSpec(
        "speed_prior_sd",
        float,
        5.0,
        1e-6,
        1e3,
        "prior standard deviation of a new track's velocity (m/s)",
    ),
    ParamSpec(
        "wake_radius",
        float,
        25.0,
        0.0,
        1e4,
        "active nodes wake idle neighbours within this distance of the predicted target (m)",
    ),
    ParamSpec(
        "release_radius",
        float,
        35.0,
        0.0,
        1e4,
        "a node drops its track when the estimate is farther than this and it does not detect (m)",
    ),
    ParamSpec(
        "lost_variance",
        float,
        100.0,
        1e-6,
        1e12,
        "a node drops its track when trace(P_pos) exceeds this (m^2)",
    ),
    ParamSpec(
        "min_detections",
        int,
        2,
        1,
        1000,
        "detections (own and neighbours') needed to start a track",
    ),
    ParamSpec(
        "measurement_update",
        str,
        "grid",
        description="filter update: grid (posterior moments on a zooming position grid, "
        "with the sensing-range limits; beyond the paper) or iekf (the paper's linearised "
        "eq. 12, iterated)",
        choices=MEASUREMENT_UPDATES,
    ),
    ParamSpec(
        "grid_ranges",
        bool,
        False,
        description="true: the grid update also uses each detection's sensing-range limit "
        "and the silence of the neighbours that do not detect (false, the default: the "
        "amplitudes alone, the information the PCRLB counts)",
    ),
    ParamSpec(
        "cell_average",
        str,
        "per_sensor",
        description="how the grid update averages the amplitude likelihoods over a grid "
        "cell: per_sensor (each on its own, to first order; the default) or joint (their "
        "product, to second order: sensors at one place are averaged together)",
        choices=CELL_AVERAGES,
    ),
    ParamSpec(
        "iekf_iterations", int, 3, 1, 50, "relinearisations of the iterated EKF update (iekf)"
    ),
    ParamSpec(
        "field",
        list,
        [0.0, 0.0, 120.0, 120.0],
        description="field box [xmin, ymin, xmax, ymax] (m)",
        length=4,
        box=True,
    ),
    ParamSpec(
        "mobile", bool, True, description="false: nodes never move (the --static comparison)"
    ),
    ParamSpec(
        "policy",
        str,
        "paper",
        description="motion policy: paper (max J, idle and active nodes), static (nobody "
        "moves), greedy (detecting nodes head for the estimate), all-active (no idle "
        "nodes), fisher (the world's centralized Fisher-information planner)",
        choices=POLICIES,
    ),
    ParamSpec(
        "idle_return",
        bool,
        False,
        description="beyond the paper: idle nodes move back towards their deployment "
        "position (false, the default: idle nodes stay still, as in the paper)",
    ),
    ParamSpec(
        "target_kind",
        str,
        "point",
        description="point: a point target and amplitude sensors (Section III); source: an "
        "emission source and density sensors (Section IV)",
        choices=("point", "source"),
    ),
    ParamSpec(
        "range_sensor",
        bool,
        False,
        description="the nodes have range sensors: the world sends each a LaserScan every step "
        "(required when there are obstacles)",
    ),
    ParamSpec("safe_distance", float, 3.0, 0.01, 1e3, "safe distance delta_3 of eq. (19) (m)"),
    ParamSpec(
        "obstacle_margin",
        float,
        0.5,
        0.01,
        1e3,
        "hard clearance every node path keeps from every scan point (m)",
    ),
    ParamSpec(
        "obstacle_max_speed",
        float,
        0.0,
        0.0,
        1e3,
        "speed no obstacle exceeds (m/s): end points keep obstacle_margin + this * dt",
    ),
    ParamSpec("source_rate", float, 100.0, 1e-9, 1e12, "gas emitted by the source (mass/s)"),
    ParamSpec("diffusion", float, 1.0, 1e-9, 1e6, "diffusion parameter sigma of eq. (22) (m^2/s)"),
    ParamSpec("plume_cell", float, 2.0, 0.01, 1e4, "grid step dq of the density field (m)"),
    ParamSpec(
        "wind",
        list,
        [0.0, 0.0],
        description="beyond the paper: uniform wind [wx, wy] advecting the gas (m/s)",
        length=2,
    ),
    ParamSpec("model_puffs", int, 30, 1, 1000, "steps of emission in the node's plume model"),
    ParamSpec("source_particles", int, 5000, 10, 100000, "particles of a node's source filter"),
    ParamSpec(
        "quality_amplitude",
        float,
        10.0,
        1e-6,
        1e6,
        "amplitude a of the Section III sensing model with which the source's tracking "
        "quality (eq. 24) treats each point q as a point target",
    ),
    ParamSpec(
        "information_weight",
        float,
        0.0,
        0.0,
        1e6,
        "beyond the paper: weight in the source's tracking quality of the information a "
        "reading at the node's next position would give on its source hypotheses (0: eq. 24 "
        "alone)",
    ),
    ParamSpec(
        "neighbour_mix",
        float,
        0.0,
        0.0,
        0.5,
        "beyond the paper: prior share a node gives a neighbour's track that contradicts its "
        "own, so that the readings decide between them (source: particles kept near it; "
        "point target: the moments of the mixture; 0: none)",
    ),
    ParamSpec(
        "still_switch",
        float,
        0.0,
        0.0,
        0.5,
        "beyond the paper: the source filter's per-step probability that a hypothesis "
        "switches between a still source and a moving one (core/source.py, "
        "predict_particles; 0: the constant-velocity model alone)",
    ),
    ParamSpec(
        "wake_spread",
        float,
        0.0,
        0.0,
        10.0,
        "beyond the paper: active nodes also wake idle neighbours this many sd of the "
        "predicted target position's major axis beyond wake_radius (0: wake_radius alone)",
    ),
    ParamSpec(
        "model_rel_error",
        float,
        0.2,
        0.0,
        10.0,
        "relative model error of the node's plume model (adds (this * rho_hat)^2 to the "
        "measurement variance)",
    ),
    ParamSpec(
        "gas_threshold",
        float,
        0.5,
        0.0,
        1e12,
        "a node detects the gas when its density measurement reaches this",
    ),
    ParamSpec(
        "drop_probability",
        float,
        0.0,
        0.0,
        1.0,
        "lossy radio: each node drops each report it receives with this probability",
    ),
    ParamSpec("drop_seed", int, 0, 0, 2**31 - 1, "seed of the lossy radio's drops"),
)

SHARED_BY_NAME = {s.name: s for s in SHARED_PARAMETERS}


def is_box(values: list[float]) -> bool:
    """Whether [xmin, ymin, xmax, ymax] is a finite, non-empty box."""
    x0, y0, x1, y1 = values
    return all(math.isfinite(v) for v in values) and x0 < x1 and y0 < y1


# shared parameters that may differ between the world and its nodes: the world keeps wall
# time (`-p use_sim_time:=false`) while the nodes take its /clock
NOT_COMPARED_WITH_WORLD = frozenset({"use_sim_time"})


def parameter_differences(own: dict[str, Any], world: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(name, this node's value, the world's value) of every shared parameter that both
    have and that differ, in table order. Numbers compare exactly: both sides read them from
    the same scenario file, and any difference changes the run."""

    def plain(value: Any) -> Any:
        if isinstance(value, bool | str):
            return value
        if isinstance(value, int | float):
            return float(value)
        return tuple(float(v) for v in value)

    out = []
    for spec in SHARED_PARAMETERS:
        name = spec.name
        if name in NOT_COMPARED_WITH_WORLD or name not in own or name not in world:
            continue
        if plain(own[name]) != plain(world[name]):
            out.append((name, own[name], world[name]))
    return out


def void_shared_parameter(values: dict[str, Any]) -> tuple[str, str] | None:
    """(name, why) of a shared parameter that validated `values` leave without any effect,
    `why` naming both values and what is allowed; None if there is none. The scenario, the
    world node and the sensor node refuse it alike."""
    safe, margin = values["safe_distance"], values["obstacle_margin"]
    if values["range_sensor"] and safe <= margin:
        # a path keeps obstacle_margin from every scan point and its end obstacle_margin +
        # obstacle_max_speed dt, which an obstacle closes by at most obstacle_max_speed dt
        return "safe_distance", (
            f"{safe:g} m is not above obstacle_margin {margin:g} m: every node keeps "
            "obstacle_margin from every scan point, so no range it reads is below "
            "safe_distance, no virtual node appears and the obstacles' potential (eq. 19-21) "
            f"never acts; allowed: safe_distance above obstacle_margin {margin:g} m (the "
            "configs: 3 m beside 0.5 m), or a smaller obstacle_margin"
        )
    return None


def effective_policy(values: dict[str, Any]) -> str:
    """The motion policy of validated shared values: `static` when `mobile` is false."""
    return "static" if not values.get("mobile", True) else str(values.get("policy", "paper"))


def tracker_params(values: dict[str, Any]) -> TrackerParams:
    """The core's parameters from validated shared values."""
    names = TrackerParams.__dataclass_fields__.keys()
    kwargs = {k: values[k] for k in names if k in values}
    for key in ("field", "wind"):
        if key in kwargs:
            kwargs[key] = tuple(float(v) for v in kwargs[key])
    return TrackerParams(**kwargs)
