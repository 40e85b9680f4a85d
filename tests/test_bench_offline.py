"""bench/bench_offline.py --profile measures the product's control step: the kernel
Controller.step_arguments() binds (ehs_ros.law_loop.law_step, from numba's disk cache), not
the law-taking ehs_ros.control.control_step compiled again in the bench's process."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROFILE = """
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("bench_offline", sys.argv[1])
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
from ehs_ros.control import control_step
from ehs_ros.law_loop import law_step
settings = bench.scenario_settings("optimal_reaching", 1e-5, 0.01)
out = bench.profile(settings, n=2000)
step = law_step("optimal_reaching")
print(json.dumps({"profile": out, "control_step_signatures": len(control_step.signatures),
                  "law_step_signatures": len(step.signatures)}))
"""


def test_the_profile_times_the_products_control_step_not_a_compiled_copy() -> None:
    done = subprocess.run([sys.executable, "-c", _PROFILE, str(ROOT / "bench" / "bench_offline.py")], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    row = result["profile"]["control_step (reference, ideal source, law, clamp)"]
    assert row > 0
    # the plain control_step (the law as an argument) was never compiled in this process; the
    # profile called the per-law step of law_step (one signature: the node's argument types)
    assert result["control_step_signatures"] == 0
    assert result["law_step_signatures"] == 1
