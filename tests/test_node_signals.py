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


# The node module run as the main program (python -m, as lib/ehs_ros/<node> and ehs-ros run do)
# and SIGINT delivered during its own imports (the first of numpy or rclpy: seconds in all).
MAIN_PROGRAM = """
import importlib.abc, os, runpy, signal, sys

class SigintOnImport(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name in ("numpy", "rclpy"):
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, SigintOnImport())
sys.argv = ["{node}", "--ros-args", "-p", "autostart:=false"]
runpy.run_module("ehs_ros.nodes.{node}", run_name="__main__", alter_sys=True)
"""


@pytest.mark.timeout(300)
@pytest.mark.parametrize("node", ["plant", "controller", "recorder", "composed"])  # replay imports rclpy in main
def test_a_sigint_during_the_node_modules_imports_ends_it_in_one_line(node):
    """launch stopping a loop whose recorder failed at once: the plant and the controller may
    still be importing numba (seconds); they end with one line, exit code 0, no traceback."""
    done = subprocess.run([sys.executable, "-c", MAIN_PROGRAM.format(node=node)], cwd=str(ROOT),
                          env=node_environment(random_domain_id()), capture_output=True, text=True, timeout=240)
    output = done.stdout + done.stderr
    assert "Traceback" not in output and "KeyboardInterrupt" not in output, output
    assert output.strip() == f"{node}: stopped by SIGINT while starting (nothing had started)", output
    assert done.returncode == 0, output
