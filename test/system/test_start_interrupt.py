"""System: a Ctrl-C that lands while a program is still importing its modules (a second or
more on a busy machine, before its own signal handling is in place) ends it with one line
and its exit code, not a traceback through numpy, scipy or rclpy. The interrupt is raised
deterministically at the import of one of the program's modules."""

from __future__ import annotations

import subprocess
import sys

import pytest

# program, the module run as `python -m`, a module it imports while starting, exit code
PROGRAMS = [
    ("mstrack", "mstrack_world.cli", "yaml", 130),
    ("sensor_node", "mstrack_node.sensor_node", "numpy", 0),
    ("world_node", "mstrack_world.world_node", "numpy", 0),
    ("recorder", "mstrack_world.recorder", "rclpy", 0),
    ("foxglove_bridge", "mstrack_world.foxglove_bridge", "foxglove", 0),
]

INTERRUPT_AT_IMPORT = """
import runpy, sys
class InterruptAt:
    def find_spec(self, name, path=None, target=None):
        if name == {trigger!r}:
            raise KeyboardInterrupt
sys.meta_path.insert(0, InterruptAt())
sys.argv = [{module!r}, *{argv!r}]
runpy.run_module({module!r}, run_name="__main__", alter_sys=True)
"""


# the interrupt inside a module another program imports (the sensor node's, whose own
# guard is nested in the importer's): the program that was starting is named
NESTED = [
    ("world_node", "mstrack_world.world_node", "mstrack_node.radio", 0),
    ("recorder", "mstrack_world.recorder", "mstrack_node.radio", 0),
]


# a real SIGINT whose KeyboardInterrupt compiled import code turns into another error, as
# numpy's C extension does when it lands while it imports datetime (seen when `mstrack run`
# stopped sensor processes still starting: an ImportError traceback and exit code 1)
SIGINT_AS_IMPORT_ERROR = """
import os, runpy, signal, sys, time
class ImportErrorAt:
    def find_spec(self, name, path=None, target=None):
        if name == {trigger!r}:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
            except KeyboardInterrupt:
                raise ImportError('PyCapsule_Import could not import module "datetime"') from None
sys.meta_path.insert(0, ImportErrorAt())
sys.argv = [{module!r}, *{argv!r}]
runpy.run_module({module!r}, run_name="__main__", alter_sys=True)
"""


# a real SIGTERM at the import of `trigger` (`argv`: the program's command line): Python
# leaves SIGTERM to the system, which killed the program (exit code -15) where a Ctrl-C
# ended it with one line
SIGTERM_AT_IMPORT = """
import os, runpy, signal, sys, time
class TerminateAt:
    def find_spec(self, name, path=None, target=None):
        if name == {trigger!r}:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
sys.meta_path.insert(0, TerminateAt())
sys.argv = [{module!r}, *{argv!r}]
runpy.run_module({module!r}, run_name="__main__", alter_sys=True)
"""


@pytest.mark.parametrize(("program", "module", "trigger", "code"), PROGRAMS + NESTED)
@pytest.mark.parametrize("how", [INTERRUPT_AT_IMPORT, SIGINT_AS_IMPORT_ERROR, SIGTERM_AT_IMPORT])
def test_a_ctrl_c_while_starting_ends_with_one_line(program, module, trigger, code, how):
    script = how.format(trigger=trigger, module=module, argv=[])
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert "Traceback" not in done.stderr, done.stderr
    assert done.stderr.strip() == f"{program}: interrupted while starting"
    assert done.returncode == code


def test_a_stop_signal_while_mstrack_run_imports_after_its_start_ends_it_with_one_line(tmp_path):
    """`mstrack run` imports the recorder's module (for its parser), and with it the bag
    module, after its own start and before the launcher's signal handling is in place. A
    SIGTERM or a Ctrl-C there ends it with `mstrack: interrupted` and 130 (a run stopped by
    either exits 130 too): the SIGTERM killed it (-15), and the Ctrl-C met the recorder
    module's own guard, which said `recorder: interrupted while starting` and exited 0."""
    out = tmp_path / "out"
    argv = ["run", "config/point_target.yaml", "--nodes", "4", "--bag", "--out", str(out)]
    for how in (SIGTERM_AT_IMPORT, INTERRUPT_AT_IMPORT):
        script = how.format(trigger="mstrack_world.bag", module="mstrack_world.cli", argv=argv)
        done = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
        )
        assert "Traceback" not in done.stderr, done.stderr
        assert done.stderr.strip() == "mstrack: interrupted", done.stderr
        assert done.returncode == 130
        assert not (out / "logs").exists(), "no process was started"
