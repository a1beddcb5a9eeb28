"""Test-wide ROS 2 environment, set before any test or child process starts.

Discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and, unless the
caller chose a ROS_DOMAIN_ID, the domain is one in 1..100 that no DDS participant on this
machine is using (mstrack_world.domains), so concurrent test runs never hear each other.

The ROS 2 wheels from PyPI do not set AMENT_PREFIX_PATH, so the venv (where `make .venv`
installs the packages' ament index markers and share/ files) is put in front of it.

A SIGINT ignored by the test process (a background job of a non-interactive shell, as with
`nohup make test &`) would be ignored by every child too, and the Ctrl-C tests would send
theirs in vain: the tests get Python's own handler back, so that their children start with
the default and install theirs.
"""

import os
import signal
import sys
from pathlib import Path

# the tests' shared helpers (helpers_processes, helpers_in_process) live next to this file
sys.path.insert(0, str(Path(__file__).resolve().parent))


def pytest_configure(config):
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if not os.environ.get("ROS_DOMAIN_ID"):
        from mstrack_world.domains import free_domain_id

        os.environ["ROS_DOMAIN_ID"] = str(free_domain_id(os.getpid()))
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *prefixes])
