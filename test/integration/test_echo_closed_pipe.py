"""Integration: `mstrack echo TOPIC | head` closing early ends echo quietly with 141, as
`mstrack bag info B | head` does (test_cli_input.py), also when the pipe breaks inside the
subscription's callback."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

# a talker on its own context in a thread, then `mstrack echo` with stdout a pipe whose
# reader has gone: the first message printed breaks it
CHILD = """
import os, sys, threading
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import String
r, w = os.pipe(); os.close(r); os.dup2(w, 1)
context = Context()
rclpy.init(context=context)
talker = rclpy.create_node("closed_pipe_talker", context=context)
pub = talker.create_publisher(String, "/mstrack_test/closed_pipe", 10)
talker.create_timer(0.05, lambda: pub.publish(String(data="x")))
executor = SingleThreadedExecutor(context=context)
executor.add_node(talker)
threading.Thread(target=executor.spin, daemon=True).start()
from mstrack_world.cli import main
code = main(["echo", "/mstrack_test/closed_pipe", "--count", "5", "--timeout", "30"])
os._exit(code)  # the talker's thread is not what is tested
"""


def test_echo_into_a_closed_pipe_ends_quietly_with_141():
    res = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=90)
    assert res.returncode == 141, res.stderr
    assert "BrokenPipe" not in res.stderr and "Broken pipe" not in res.stderr, res.stderr
    assert "Exception in" not in res.stderr and "Traceback" not in res.stderr, res.stderr
