"""Every ROS package and system Python library a package's code imports is declared in
its package.xml (rosdep installs what is declared; bloom packages it), and nothing is
declared that the code does not import."""

from __future__ import annotations

import ast
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[2] / "src"
PACKAGES = ("mstrack_msgs_py", "mstrack_node", "mstrack_world")
# Python modules and their rosdep keys
ROSDEP_KEYS = {
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "yaml": "python3-yaml",
    "matplotlib": "python3-matplotlib",
}
# imported, but with no rosdep key: installed from PyPI (requirements.txt), named in README
PIP_ONLY = {"rosbags", "foxglove"}


def _imported_modules(package: str) -> set[str]:
    """Top-level modules the package's code imports (at any depth in a file)."""
    names: set[str] = set()
    for path in (SRC / package / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module.split(".")[0])
    return names


def _ros_packages() -> set[str]:
    """Packages of the ament index (the ROS packages of this environment)."""
    from ament_index_python.packages import get_packages_with_prefixes

    return set(get_packages_with_prefixes())


def _declared(package: str) -> set[str]:
    root = ET.parse(SRC / package / "package.xml").getroot()
    return {e.text for e in root if e.tag in ("depend", "exec_depend", "build_export_depend")}


@pytest.mark.parametrize("package", PACKAGES)
def test_package_xml_declares_exactly_what_the_code_imports(package):
    imported = _imported_modules(package) - {package} - set(sys.stdlib_module_names)
    ros = imported & _ros_packages()
    wanted = ros | {ROSDEP_KEYS[m] for m in imported if m in ROSDEP_KEYS}
    unknown = imported - ros - set(ROSDEP_KEYS) - PIP_ONLY
    assert not unknown, f"{package} imports {sorted(unknown)}: no rosdep key known here"
    declared = _declared(package)
    assert wanted <= declared, f"{package}/package.xml lacks {sorted(wanted - declared)}"
    assert declared <= wanted, f"{package}/package.xml declares unused {sorted(declared - wanted)}"
