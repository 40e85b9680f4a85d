"""The one line said while numba compiles, and the compile time counted apart (kernel_cache)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numba as nb

from ehs_ros.commands._timing import compile_note, process_age_s, total_line
from ehs_ros.kernel_cache import COMPILING_LINE, watch_compiles


def test_a_compile_is_announced_once_and_counted_once_with_its_nested_compiles():
    @nb.njit
    def inner(x):
        return x * 2.0

    @nb.njit
    def outer(x):
        return inner(x) + 1.0

    said: list[str] = []
    with watch_compiles(announce=said.append) as watch:
        assert outer(1.0) == 3.0            # compiles outer, and inner inside it
        outer(2.0)                          # compiled already: nothing
    assert said == [COMPILING_LINE]
    assert watch.compiles == 1
    assert watch.seconds > 0.0


def test_nothing_is_said_when_nothing_compiles():
    @nb.njit
    def f(x):
        return x + 1

    f(1)
    said: list[str] = []
    with watch_compiles(announce=said.append) as watch:
        f(2)
    assert said == [] and watch.compiles == 0 and watch.seconds == 0.0


def test_a_load_from_the_disk_cache_is_not_a_compile(tmp_path: Path):
    """First process: compiles and says so; second process: loads the disk cache, silent."""
    module = tmp_path / "kernels_mod.py"
    module.write_text(textwrap.dedent("""
        import numba as nb

        @nb.njit(cache=True)
        def twice(x):
            return 2.0 * x
    """))
    script = ("import sys; sys.path.insert(0, sys.argv[1]); from ehs_ros.kernel_cache import watch_compiles\n"
              "with watch_compiles() as w:\n    import kernels_mod; kernels_mod.twice(1.0)\n"
              "print(w.compiles)")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    runs = [subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True,
                           env=env, check=True) for _ in range(2)]
    assert runs[0].stdout.split() == ["1"] and COMPILING_LINE in runs[0].stderr
    assert runs[1].stdout.split() == ["0"] and COMPILING_LINE not in runs[1].stderr


def test_the_timing_lines_say_what_they_count():
    assert compile_note(0.0) == ""
    assert compile_note(23.04) == " + 23.0 s compiling the kernels (first run only)"
    age = process_age_s()
    assert age is None or age >= 0.0
    line = total_line(1.5, simulations=0.25)
    assert line.startswith("total wall time ")
    assert "(simulations 0.2 s; compiling the kernels 1.5 s)" in line or "(simulations 0.3 s" in line
    assert ("the whole command" if age is not None else "after Python's start-up") in line
    assert "compiling the kernels in the workers 2.0 s" in total_line(2.0, " in the workers", campaign=3.0)


def test_run_finds_the_nodes_compile_in_their_logs(tmp_path: Path):
    from ehs_ros.commands.run import nodes_compile_seconds
    from ehs_ros.nodes._managed import COMPILED_LOG

    (tmp_path / "composed.log").write_text(f"[INFO] [1.0] [controller]: {COMPILING_LINE}\n"
                                           f"[INFO] [2.0] [controller]: {COMPILED_LOG} 9.0 s\n"
                                           f"[INFO] [3.0] [plant]: {COMPILED_LOG} 12.5 s\n")
    (tmp_path / "recorder.log").write_text("[INFO] [1.0] [recorder]: registered /plant/joint_state\n")
    logs = {"composed": tmp_path / "composed.log", "recorder": tmp_path / "recorder.log",
            "gone": tmp_path / "missing.log"}
    assert nodes_compile_seconds(logs) == {"composed": 21.5}
