"""Test-wide ROS 2 environment, set before any test or child process starts.

Discovery stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and, unless the
caller chose a ROS_DOMAIN_ID (the Makefile does), the domain is 1 + (pytest's PID mod 100),
the same rule as the Makefile: 1..100 avoids the default domain 0 and the ids above 101
whose DDS ports run into Linux's ephemeral port range.

The ROS 2 wheels from PyPI do not set AMENT_PREFIX_PATH, so the venv (where `make .venv`
installs the packages' ament index markers and share/ files) is put in front of it.
"""

import os
import sys


def pytest_configure(config):
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if not os.environ.get("ROS_DOMAIN_ID"):
        os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 100)
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *prefixes])
