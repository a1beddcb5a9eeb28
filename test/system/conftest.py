import pytest
from helpers_processes import kill_leftovers, orphan_shm_segments


@pytest.fixture
def run_dir(tmp_path):
    """An output folder whose path marks every process of the run; none survives the test."""
    out = tmp_path / "run"
    before = orphan_shm_segments()
    yield out
    leftovers = kill_leftovers(str(tmp_path))
    assert not leftovers, f"processes of the run were still alive after the test: {leftovers}"
    left = orphan_shm_segments() - before
    assert not left, f"Fast DDS shared-memory segments of dead processes left: {sorted(left)}"
