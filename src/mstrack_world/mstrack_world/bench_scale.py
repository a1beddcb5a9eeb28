"""Many-node measurement for `make bench`: `mstrack run` with N sensor nodes on a grid that
fits the field, timed from the start of the launcher to its exit.

    python -m mstrack_world.bench_scale --nodes 100 --steps 300 --nodes-per-process 1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

CONFIG = "config/point_target.yaml"  # relative to the repository root, where make runs


def grid_overrides(nodes: int) -> list[str]:
    """--set arguments that place `nodes` on a square grid from (10, 10) to at most
    (110, 110) of the 120 m field, spaced at most 25 m (connected within r_c = 30 m)."""
    cols = max(1, math.ceil(math.sqrt(nodes)))
    spacing = 25.0 if cols <= 5 else 100.0 / (cols - 1)
    return [
        "--set", f"nodes={nodes}",
        "--set", f"layout_columns={cols}",
        "--set", f"layout_spacing={spacing:.6g}",
    ]  # fmt: skip


def measure_many_nodes(
    nodes: int,
    steps: int,
    nodes_per_process: int | None = None,
    transport: str = "auto",
    config: str | Path = CONFIG,
    out_dir: str | Path | None = None,
    step_deadline_s: float = 10.0,
) -> dict[str, Any]:
    """Run `mstrack run` with `nodes` sensor nodes for `steps` steps and return the figures:
    nodes, steps, nodes_per_process, transport, processes, exit_code, complete,
    failed_nodes, total_wall_s (launcher start to exit, start-up included), wall_s and
    steps_per_s (the stepping alone, from summary.json), coverage, connected, load_1min
    (the machine's load average when the run ended)."""
    from mstrack_world.launcher import plan_processes

    per, chosen = plan_processes(nodes, nodes_per_process, transport)
    with tempfile.TemporaryDirectory(prefix="mstrack-bench-") as tmp:
        out = Path(out_dir) if out_dir is not None else Path(tmp) / "run"
        cmd = [
            sys.executable, "-m", "mstrack_world.cli", "run", str(config),
            "--steps", str(steps), *grid_overrides(nodes),
            "--set", f"step_deadline_s={step_deadline_s}", "--set", "startup_timeout_s=600",
            "--nodes-per-process", str(per), "--transport", chosen,
            "--out", str(out), "--quiet",
        ]  # fmt: skip
        start = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        total = time.perf_counter() - start
        summary_path = out / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    return {
        "nodes": nodes,
        "steps": steps,
        "nodes_per_process": per,
        "transport": chosen,
        "processes": 1 + -(-nodes // per),
        "exit_code": res.returncode,
        "complete": summary.get("complete", False),
        "failed_nodes": summary.get("failed_nodes"),
        "total_wall_s": round(total, 2),
        "wall_s": summary.get("wall_s"),
        "steps_per_s": summary.get("steps_per_s"),
        "coverage": summary.get("coverage"),
        "connected": summary.get("connected"),
        "load_1min": round(os.getloadavg()[0], 2),
        "stderr_tail": res.stderr.strip().splitlines()[-3:] if res.returncode else [],
    }


def main(argv: list[str] | None = None) -> int:
    """Command line: print the figures of one configuration as JSON."""
    p = argparse.ArgumentParser(
        prog="bench_scale", description=__doc__.split("\n\n")[0].replace("\n", " ")
    )
    p.add_argument("--nodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--nodes-per-process", type=int, default=None)
    p.add_argument("--transport", default="auto")
    args = p.parse_args(argv)
    figures = measure_many_nodes(args.nodes, args.steps, args.nodes_per_process, args.transport)
    print(json.dumps(figures, indent=2))
    return 0 if figures["complete"] else 1


if __name__ == "__main__":
    sys.exit(main())
