"""A node process stopped while it starts: launch stopping a loop whose recorder failed at
once sends the plant SIGINT while it may still be loading rclpy. It stops cleanly (exit 0),
with no KeyboardInterrupt traceback (the harness's signal handler is installed first)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ehs_ros.nodes._harness import ROOT, node_environment, random_domain_id

pytestmark = [pytest.mark.ros]

# SIGINT delivered exactly while `import rclpy` runs (an import hook sends it), then the node's main.
PROGRAM = """
import importlib.abc, os, signal, sys
from ehs_ros.nodes import {node} as entry
assert "rclpy" not in sys.modules, "the node module loads rclpy itself: the test needs another moment"

class SigintOnRclpy(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name == "rclpy":
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, SigintOnRclpy())
sys.exit(entry.main(["{node}", "--ros-args", "-p", "autostart:=false"]))
"""


@pytest.mark.timeout(300)
@pytest.mark.parametrize("node", ["plant", "controller"])
def test_a_sigint_while_rclpy_loads_stops_the_node_cleanly(node):
    done = subprocess.run([sys.executable, "-c", PROGRAM.format(node=node)], cwd=str(ROOT),
                          env=node_environment(random_domain_id()), capture_output=True, text=True, timeout=240)
    output = done.stdout + done.stderr
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output
    assert done.returncode == 0, output
