import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from helpers_processes import kill_leftovers  # noqa: E402


@pytest.fixture
def run_dir(tmp_path):
    """An output folder whose path marks every process of the run; none survives the test."""
    out = tmp_path / "run"
    yield out
    leftovers = kill_leftovers(str(tmp_path))
    assert not leftovers, f"processes of the run were still alive after the test: {leftovers}"
