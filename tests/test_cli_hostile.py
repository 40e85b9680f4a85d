"""Hostile input, the fast and deterministic part of the pass (the full pass, every option of
every subcommand as a real process: bench/hostile_cli.py): one error line naming the value,
the usage exit code 2, never a traceback or an "unexpected error". Everything here is refused
before any work (in process, through ehs_ros.cli.main)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ehs_ros import cli
from ehs_ros import reproduction as rp

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "samples" / "levant-s2"
NUMBERS = ["nan", "inf", "-inf", "-1"]

# (argv, a text of the one error line); {tmp}: the test's directory, {deep}: a YAML 5000 levels deep
CASES: list[tuple[list[str], str]] = [
    # a NUL byte: no shell passes one, a program calling main() can (was: ValueError, rc 1)
    *[([*argv], "must hold no NUL byte") for argv in (
        ["compare", "a\0b", "--out", "{tmp}/o"], ["evaluate", "a\0", "--law", "levant"], ["repair", "a\0"],
        ["replay", "a\0b", "--info"], ["reproduce", "--out", "x\0"], ["sweep", "--json", "a\0"],
        ["tune", "levant", "--out", "a\0"], ["run", "--namespace", "a\0"], ["campaign", "a\0"],
        ["check-realtime", "--json", "a\0"], ["virtual-bench", "--map", "a\0"])],
    # a YAML nested thousands deep (was: RecursionError, "unexpected error")
    (["campaign", "{deep}", "--dry-run", "--out", "{tmp}/o"], "nested too deeply"),
    (["reproduce", "--params-file", "{deep}", "--out", "{tmp}/o", "--no-progress"], "nested too deeply"),
    (["run", "--params-file", "{deep}", "--out", "{tmp}/bag"], "nested too deeply"),
    # numbers: NaN, inf, negative, beyond the physical bounds
    *[(["run", opt, v, "--out", "{tmp}/bag"], opt) for opt in ("--rate", "--duration", "--tolerance", "--timeout")
      for v in NUMBERS],
    (["run", "--rate", "1e300"], "--rate=1e+300"), (["run", "--duration", "1e300"], "--duration=1e+300"),
    (["run", "--rate", "-0"], "--rate=-0.0"),
    *[(["reproduce", opt, v, "--out", "{tmp}/o", "--no-progress"], opt.lstrip("-"))
      for opt in ("--tau", "--duration", "--tolerance", "--max-substep") for v in NUMBERS],
    (["reproduce", "--tau", "1e300", "--out", "{tmp}/o"], "--tau=1e+300: must be a whole number of nanoseconds"),
    (["reproduce", "--duration", "1e300", "--out", "{tmp}/o"], "duration"),     # was: OverflowError, rc 1
    (["reproduce", "--decimate", "9" * 25, "--out", "{tmp}/o"],
     "--decimate=" + "9" * 25 + ": must be an integer in [1, "),
    *[(["sweep", "--duration", v, "--out", "{tmp}/o", "--no-progress"], "duration") for v in NUMBERS],
    *[(["sweep", "--window-start", v, "--out", "{tmp}/o", "--no-progress"], "window start") for v in NUMBERS[:2]],
    *[(["sweep", "--fit-max-error", v, "--out", "{tmp}/o", "--no-progress"], "fit-max-error") for v in ("nan", "-1")],
    *[(["tune", "levant", opt, v, "--out", "{tmp}/g.yaml"], opt.lstrip("-")) for opt in
      ("--valve-limit", "--weight", "--tau", "--duration") for v in NUMBERS],
    (["tune", "levant", "--valve-limit", "1e300", "--out", "{tmp}/g.yaml"], "must be in (0, 100] [V]"),
    *[(["check-realtime", "--rate", v], "--rate") for v in [*NUMBERS, "1e300"]],
    *[(["compare", str(SAMPLE), "--tolerance", v, "--out", "{tmp}/o"], "tolerance") for v in NUMBERS],
    *[(["evaluate", str(SAMPLE), "--law", "levant", "--tolerance", v, "--out", "{tmp}/o"], "tolerance")
      for v in NUMBERS],
    (["replay", str(SAMPLE), "--node-name", "a" * 300], "must be a ROS node name"),   # was: RCLError, rc 1
    (["replay", str(SAMPLE), "--node-name", "9lives"], "must be a ROS node name"),
    *[(["tune", "levant", opt, v, "--out", "{tmp}/g.yaml"], opt) for opt, v in (   # were: ValueError, OverflowError
        ("--seed", "-1"), ("--seed", "9" * 26), ("--popsize", "9" * 26), ("--maxiter", "0"), ("--workers", "9" * 26))],
    (["tune", "levant", "--duration", "1e300", "--out", "{tmp}/g.yaml"], "RK4 substeps in all"),   # ran forever
    (["virtual-bench", "--watchdog", "1e300"], "--watchdog=1e+300: must be a finite number in [0, 1e+09]"),
    (["virtual-bench", "--seed", "-1"], "--seed=-1: must be an integer in [0, 2**32 - 1]"),
    # path traversal and names
    (["campaign", "{spec_traversal}", "--dry-run"], "must be a plain name"),
    (["compare", str(SAMPLE), "--out", "{tmp}/a_file"], "exists and is not a directory"),
    (["tune", "levant", "--out", "{tmp}"], "is a directory"),
]


@pytest.fixture
def hostile_files(tmp_path: Path) -> dict[str, str]:
    deep = tmp_path / "deep.yaml"
    deep.write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    spec = tmp_path / "traversal.yaml"
    spec.write_text('name: "../../../escape"\nlaws: levant\n')
    (tmp_path / "a_file").write_text("x\n")
    return {"{tmp}": str(tmp_path), "{deep}": str(deep), "{spec_traversal}": str(spec)}


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*_args, **_kwargs):
        raise AssertionError("the work started before the inputs were checked")
    for name in ("run_law", "sweep_law", "sweep_chain"):
        monkeypatch.setattr(rp, name, forbidden)
    from ehs_ros.campaign import tune
    monkeypatch.setattr(tune, "tune", forbidden)


@pytest.mark.parametrize("argv, expected", CASES, ids=[" ".join(a)[:80].replace("\0", "<NUL>") for a, _ in CASES])
def test_hostile_input_gives_one_line_and_exit_2(argv, expected, hostile_files, tmp_path, monkeypatch, capsys,
                                                 no_work):
    if str(SAMPLE) in argv and not SAMPLE.is_dir():
        pytest.skip("bags/samples not generated (bags/make_samples.py)")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("EHS_DEBUG", raising=False)
    for key, value in hostile_files.items():
        argv = [a.replace(key, value) for a in argv]
    try:
        code = cli.main(argv)
    except SystemExit as exc:                   # argparse's usage error
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, (argv, err)
    assert "Traceback" not in err and "unexpected error" not in err, err
    lines = err.strip().splitlines()
    if lines[0].startswith("usage: "):
        lines = lines[-1:]
    assert len(lines) == 1 and lines[0].startswith(f"ehs-ros {argv[0]}: error: "), err
    assert expected in lines[0], (expected, lines[0])
    assert not Path("/tmp/escape").exists() or Path("/tmp/escape").stat().st_mtime < 0
