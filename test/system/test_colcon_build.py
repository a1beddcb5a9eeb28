"""`colcon build` of a copy of src/ produces a usable ROS 2 install layout.

Runs the venv's colcon (from PyPI, with colcon-ros) with no ROS 2 install sourced: for
ament_python packages colcon-ros only needs catkin_pkg to read package.xml, and setuptools
to run setup.py, so no further flags are needed.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

REPO = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
PACKAGES = ("mstrack_msgs_py", "mstrack_node", "mstrack_world")
EXECUTABLES = (
    ("mstrack_node", "sensor_node"),
    ("mstrack_world", "world_node"),
    ("mstrack_world", "mstrack"),
)
# What a sourced ROS 2 install or an earlier colcon workspace would leave in the environment.
ROS_VARIABLES = (
    "ROS_DISTRO",
    "ROS_VERSION",
    "ROS_PYTHON_VERSION",
    "AMENT_PREFIX_PATH",
    "COLCON_PREFIX_PATH",
    "CMAKE_PREFIX_PATH",
    "COLCON_DEFAULTS_FILE",
    "PYTHONPATH",
)


def test_colcon_build_installs_executables_and_ament_index(tmp_path):
    colcon = VENV_BIN / "colcon"
    assert colcon.is_file(), f"{colcon} is missing; run `make .venv`"

    workspace = tmp_path / "ws"
    shutil.copytree(
        REPO / "src",
        workspace / "src",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "build", "*.egg-info"),
    )

    env = {k: v for k, v in os.environ.items() if k not in ROS_VARIABLES}
    env["PATH"] = os.pathsep.join([str(VENV_BIN), env.get("PATH", "")])
    # Keep the user's ~/.colcon (defaults such as --symlink-install, mixins) out of it.
    env["COLCON_HOME"] = str(tmp_path / "colcon_home")

    result = subprocess.run(
        [str(colcon), "build", "--base-paths", "src"],
        cwd=workspace,
        env=env,
        stdin=subprocess.DEVNULL,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, (
        f"colcon build failed ({result.returncode})\n"
        f"--- stdout ---\n{result.stdout}\n--- stderr ---\n{result.stderr}"
    )

    install = workspace / "install"
    for package, executable in EXECUTABLES:
        path = install / package / "lib" / package / executable
        assert path.is_file(), f"{path} was not installed"
        assert os.access(path, os.X_OK), f"{path} is not executable"

    for package in PACKAGES:
        marker = install / package / "share" / "ament_index" / "resource_index" / "packages"
        assert (marker / package).is_file(), f"ament index marker for {package} is missing"
        assert (install / package / "share" / package / "package.xml").is_file()
