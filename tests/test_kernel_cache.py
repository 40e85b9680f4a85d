"""numba's disk cache of the package's kernels follows a change in ANY kernel source
(ehs_ros.kernel_cache), not only in the file that defines the cached kernel."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import ehs_ros
from ehs_ros import kernel_cache

PACKAGE = Path(ehs_ros.__file__).resolve().parent

# valve_flows (model.py, cache=True) calls valve_flows_c -> valve_roots_c -> numerics.sqrt2.
_CHILD = r"""
import json
import numpy as np
import ehs_ros
from ehs_ros.model import PlantParameters, valve_flows
q1, q2 = valve_flows(2.0, 6e6, 4e6, PlantParameters().packed())
print(json.dumps({"package": ehs_ros.__file__, "q": [q1.hex(), q2.hex()],
                  "hits": sum(valve_flows.stats.cache_hits.values()),
                  "misses": sum(valve_flows.stats.cache_misses.values())}))
"""

# Appended to the copy's numerics.py: sqrt2 now doubles its first root (model.py unchanged).
_CHANGE = '''

import math as _math
import numba as _nb


@_nb.njit(inline="always")
def sqrt2(a, b):
    return 2.0 * _math.sqrt(a), _math.sqrt(b)
'''


def _run(root: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), NUMBA_CACHE_DIR=str(root / "numba-cache"))
    out = subprocess.run([sys.executable, "-c", _CHILD], env=env, cwd=root, capture_output=True, text=True,
                         timeout=600, check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(result["package"]).resolve().is_relative_to(root)        # the copy, not the worktree
    return result


@pytest.mark.slow
def test_a_change_in_numerics_alone_recompiles_the_cached_model_kernel(tmp_path):
    shutil.copytree(PACKAGE, tmp_path / "ehs_ros", ignore=shutil.ignore_patterns("__pycache__"))
    cold = _run(tmp_path)
    assert (cold["hits"], cold["misses"]) == (0, 1)
    warm = _run(tmp_path)
    assert (warm["hits"], warm["misses"]) == (1, 0) and warm["q"] == cold["q"]    # the guard keeps the cache
    numerics = tmp_path / "ehs_ros" / "numerics.py"
    numerics.write_text(numerics.read_text() + _CHANGE)
    changed = _run(tmp_path)
    assert (changed["hits"], changed["misses"]) == (0, 1)                          # not the stale entry
    q1, q2 = (float.fromhex(x) for x in cold["q"])
    assert [float.fromhex(x) for x in changed["q"]] == [2.0 * q1, q2]             # the new numerics' result
    again = _run(tmp_path)
    assert (again["hits"], again["misses"]) == (1, 0) and again["q"] == changed["q"]


def _defines_kernels(text: str) -> bool:
    return re.search(r"@(nb\.njit|numba\.njit|njit|nb\.jit|intrinsic|overload)\b|\bnb\.njit\(", text) is not None


def test_every_module_that_defines_kernels_is_in_the_fingerprint():
    listed = {f.resolve() for f in kernel_cache.source_files()}
    defining = {f.resolve() for f in PACKAGE.rglob("*.py") if _defines_kernels(f.read_text())}
    assert defining, "the pattern finds no kernel"
    assert defining <= listed, sorted(str(f.relative_to(PACKAGE)) for f in defining - listed)


_COVERAGE = r"""
import importlib, json, sys
importlib.import_module(sys.argv[1])
from numba.core.dispatcher import Dispatcher
from ehs_ros import kernel_cache
kernels = {f"{m.__name__}.{k}": v for m in list(sys.modules.values()) if m.__name__.startswith("ehs_ros")
           for k, v in vars(m).items() if isinstance(v, Dispatcher)}
print(json.dumps({"kernels": len(kernels), "unguarded": sorted(k for k, d in kernels.items()
                                                              if not kernel_cache.guarded(d))}))
"""


@pytest.mark.parametrize("module", ["ehs_ros.metrics", "ehs_ros.laws._common", "ehs_ros.laws.pid",
                                    "ehs_ros.differentiator", "ehs_ros.model", "ehs_ros.simulator"])
def test_every_cached_kernel_is_guarded_whatever_module_is_imported_first(module):
    out = subprocess.run([sys.executable, "-c", _COVERAGE, module], capture_output=True, text=True, timeout=300,
                         check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["kernels"] > 0 and result["unguarded"] == []


def test_the_fingerprint_follows_any_kernel_source(tmp_path):
    files = kernel_cache.source_files()
    copies = []
    for i, f in enumerate(files):
        copies.append(tmp_path / f"{i}.py")
        copies[-1].write_bytes(f.read_bytes())
    before = kernel_cache.hash_files(copies)
    assert kernel_cache.hash_files(copies) == before
    for copy in copies:
        data = copy.read_bytes()
        copy.write_bytes(data + b"\n")
        assert kernel_cache.hash_files(copies) != before, copy
        copy.write_bytes(data)
    assert kernel_cache.sources_fingerprint() == kernel_cache.hash_files(files)


def test_functions_outside_the_package_keep_numbas_own_locators(tmp_path):
    source = tmp_path / "elsewhere.py"
    source.write_text("def f():\n    return 1\n")
    namespace: dict = {}
    exec(compile(source.read_text(), str(source), "exec"), namespace)
    assert kernel_cache.FingerprintedLocator.from_function(namespace["f"], str(source)) is None
    assert kernel_cache.in_package(str(PACKAGE / "model.py"))
    assert not kernel_cache.in_package(str(source))
