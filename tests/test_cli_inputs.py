"""Inputs are checked before the work, and every error reaches the user as one line with the
right exit code (2: usage/configuration, 1: run-time failure), never as a traceback.

Each case runs the CLI (``ehs_ros.cli.main``) with the simulation replaced by a function that
fails the test if it is called: a check that came after the work would show up as that call."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from ehs_ros import cli, config, errors
from ehs_ros import reproduction as rp
from ehs_ros.commands import reproduce as reproduce_command

FAST_REPRODUCE = ["reproduce", "--scenario", "1", "--laws", "pid", "--duration", "0.6",
                  "--no-figures", "--no-progress"]
FAST_SWEEP = ["sweep", "--laws", "pid", "--duration", "0.2", "--window-start", "0.1",
              "--taus", "1e-3,2e-3", "--no-chain", "--no-figures", "--no-progress"]


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*_args, **_kwargs):
        raise AssertionError("the simulation started before the inputs were checked")
    for name in ("run_law", "sweep_law", "sweep_chain"):
        monkeypatch.setattr(rp, name, forbidden)


def one_error_line(capsys: pytest.CaptureFixture, command: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ehs-ros {command}: error: "), err
    return lines[0]


@pytest.fixture
def plant_files(tmp_path: Path) -> dict[str, Path]:
    files = {
        "empty": b"",
        "binary": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00",
        "duplicate": b"inherit: table1\nm_kg: 300.0\nm_kg: 400.0\n",
        "missing": b"m_kg: 300.0\n",
    }
    out = {}
    for name, content in files.items():
        out[name] = tmp_path / f"{name}.yaml"
        out[name].write_bytes(content)
    return out


def reproduce_cases(tmp_path: Path, plant_files: dict[str, Path]) -> list[tuple[list[str], str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    return [
        (["--max-substep", "nan"], r"--max-substep=nan: must be a finite number > 0 \[s\]"),
        (["--max-substep", "inf"], r"--max-substep=inf: must be a finite number > 0 \[s\]"),
        (["--max-substep", "1e-13"], r"100000000 RK4 substeps per control period; at most 1000000"),
        (["--duration", "1e9"], r"1e\+14 RK4 substeps in all; at most 1e\+10 .*would take about 386 days"),
        (["--duration", "nan"], r"duration=nan: must be a finite number > 0 \[s\]"),
        (["--out", str(a_file)], r"--out .*a_file: exists and is not a directory"),
        (["--out", str(a_file / "sub")], r"cannot be created, .*a_file is not a directory"),
        (["--json", str(tmp_path)], r"--json .*: is a directory; give a file path"),
        (["--json", str(a_file / "r.json")], r"--json .*r.json: cannot be created, .*a_file is not a directory"),
        (["--scenario", "2", "--duration", "0.56", "--tau", "0.1"],
         r"metrics window t >= 0.55 s holds no sample .*last sample is at 0.5 s"),
        (["--scenario", "2", "--duration", "0.5"], r"must be > 0.55 s"),
        (["--tau", "1.0"], r"--tau=1.0 s: must not exceed the duration 0.6 s"),
        (["--plant", str(plant_files["empty"])], r"empty.yaml: empty plant file"),
        (["--plant", str(plant_files["binary"])], r"binary.yaml: not a UTF-8 text file"),
        (["--plant", str(plant_files["duplicate"])], r"duplicate key 'm_kg' at line 3"),
        (["--plant", str(plant_files["missing"])], r"missing keys Ps_Pa, .*inherit: table1"),
    ]


def test_reproduce_refuses_bad_inputs_before_simulating(
        tmp_path: Path, plant_files, no_work, capsys: pytest.CaptureFixture) -> None:
    for extra, pattern in reproduce_cases(tmp_path, plant_files):
        code = cli.main([*FAST_REPRODUCE, "--out", str(tmp_path / "out"), *extra])
        line = one_error_line(capsys, "reproduce")
        assert code == 2, (extra, line)
        assert re.search(pattern, line), (extra, line)


def test_sweep_refuses_bad_inputs_before_simulating(
        tmp_path: Path, no_work, capsys: pytest.CaptureFixture) -> None:
    import re
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        (["--max-substep", "nan"], r"--max-substep=nan: must be a finite number > 0 \[s\]"),
        (["--max-substep", "1e-12"], r"RK4 substeps per control period; at most 1000000"),
        (["--duration", "0.003", "--window-start", "0.0025"],
         r"--window-start=0.0025 s: the metrics window t >= 0.0025 s holds no sample"),
        (["--duration", "2e6", "--window-start", "1"], r"RK4 substeps in all; at most 1e\+10"),
        (["--window-start", "0.3"], r"steady-state window start=0.3: must be in"),
        (["--fit-max-error", "nan"], r"--fit-max-error=nan"),
        (["--out", str(a_file)], r"--out .*a_file: exists and is not a directory"),
        (["--json", str(tmp_path)], r"--json .*: is a directory"),
    ]
    for extra, pattern in cases:
        code = cli.main([*FAST_SWEEP, "--out", str(tmp_path / "out"), *extra])
        line = one_error_line(capsys, "sweep")
        assert code == 2 and re.search(pattern, line), (extra, line)


def test_an_output_path_that_works_is_created_up_front(tmp_path: Path, capsys) -> None:
    out = tmp_path / "deep" / "er" / "out"
    json_path = tmp_path / "elsewhere" / "r.json"
    code = cli.main([*FAST_REPRODUCE, "--out", str(out), "--json", str(json_path)])
    capsys.readouterr()
    assert code == 0 and (out / "table.md").is_file() and json_path.is_file()
    assert not list(out.glob(".ehs-write-check-*"))


def test_repair_usage_errors_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "bag").mkdir()
    (tmp_path / "bag" / "bag_0.mcap").write_bytes(b"")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    for argv, pattern in [
        ([str(tmp_path / "missing")], "does not exist"),
        ([str(tmp_path / "bag"), "--output", str(tmp_path / "full")], "not empty"),
        ([str(tmp_path / "bag"), "--output", str(tmp_path / "full" / "x")], "not a directory"),
        ([str(tmp_path / "bag"), "--check", "--output", str(tmp_path / "o")], "--check writes nothing"),
    ]:
        assert cli.main(["repair", *argv]) == 2
        assert pattern in one_error_line(capsys, "repair")


# -- one error base ---------------------------------------------------------------------------


def test_config_error_is_one_class_everywhere() -> None:
    assert config.ConfigError is errors.ConfigError
    assert issubclass(errors.ConfigError, errors.EhsError) and issubclass(errors.ConfigError, ValueError)
    assert issubclass(errors.RunError, errors.EhsError)
    from ehs_ros.bag.errors import BagConfigError, BagError, RepairError
    from ehs_ros.runs import RunReadError
    assert issubclass(BagConfigError, errors.ConfigError) and issubclass(BagError, errors.EhsError)
    assert issubclass(RepairError, errors.RunError) and issubclass(RunReadError, errors.RunError)
    assert issubclass(RunReadError, ValueError)  # as before


@pytest.mark.parametrize("raised, code, text", [
    (errors.ConfigError("--x=1: must be 2"), 2, "ehs-ros reproduce: error: --x=1: must be 2"),
    (errors.RunError("the plant died"), 1, "ehs-ros reproduce: error: the plant died"),
    (ZeroDivisionError("division by zero"), 1,
     "ehs-ros reproduce: unexpected error: ZeroDivisionError: division by zero (a bug? rerun "
     "with EHS_DEBUG=1 or --debug for the traceback)"),
])
def test_the_cli_turns_every_error_into_one_line_and_its_exit_code(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture, raised, code, text) -> None:
    def failing(_args):
        raise raised
    monkeypatch.setattr(reproduce_command, "run", failing)
    monkeypatch.delenv("EHS_DEBUG", raising=False)
    assert cli.main(["reproduce"]) == code
    err = capsys.readouterr().err
    assert err == text + "\n"
    monkeypatch.setenv("EHS_DEBUG", "1")
    assert cli.main(["reproduce"]) == code
    err = capsys.readouterr().err
    assert "Traceback" in err and err.endswith(text + "\n")


def test_a_real_process_prints_no_traceback() -> None:
    proc = subprocess.run([sys.executable, "-m", "ehs_ros.cli", *FAST_REPRODUCE, "--max-substep", "nan"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "ehs-ros reproduce: error: --max-substep=nan: must be a finite number > 0 [s]"


def test_results_are_not_lost_when_the_disk_fills_during_the_run(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """The output checks pass, then writing the JSON fails (ENOSPC): the results are saved in
    the temporary directory and the one-line error (exit 1) says where; no figure is drawn
    before the results are safe."""
    import errno
    import json
    import tempfile

    from ehs_ros import preflight
    real_write = preflight.write_text_atomic

    def full_write(target, text, **kwargs):
        if Path(target).name == "reproduce.json":
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
        return real_write(target, text, **kwargs)

    monkeypatch.setattr(preflight, "write_text_atomic", full_write)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "rescue"))
    (tmp_path / "rescue").mkdir()
    code = cli.main([*FAST_REPRODUCE[:-2], "--no-progress", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "cannot write the JSON results to" in err and "No space left on device" in err
    assert "they were saved to" in err
    monkeypatch.undo()
    (rescued,) = (tmp_path / "rescue").glob("ehs-ros-reproduce-*.json")
    assert json.loads(rescued.read_text())["scenario"]["1"]["pid"]["mean_abs_error_m"] > 0
    assert not list((tmp_path / "out").glob("*.png"))  # figures come after the results
    assert preflight.write_results(tmp_path / "ok.json", "{}", "x").read_text() == "{}"


SAMPLE_BAG = Path(__file__).resolve().parents[1] / "bags" / "samples" / "levant-s2"


def _overwrite_cases() -> list[tuple[list[str], str]]:
    """(command line, the existing file it would overwrite): every output option of every command.
    {f} is an existing file, {d} a directory holding the file the command writes first."""
    return [
        (["tune", "levant", "--out", "{f}"], "{f}"),          # `tune --out README.md` overwrote it, rc 0
        (["tune", "levant", "--json", "{f}"], "{f}"),
        ([*FAST_REPRODUCE, "--json", "{f}", "--out", "{d}"], "{f}"),
        ([*FAST_REPRODUCE, "--out", "{d}"], "{d}/table.md"),
        ([*FAST_SWEEP, "--json", "{f}", "--out", "{d}"], "{f}"),
        ([*FAST_SWEEP, "--out", "{d}"], "{d}/table.md"),
        (["run", "--json", "{f}", "--out", "{d}/bag", "--no-figure"], "{f}"),
        (["run", "--out", "{d}/table.md"], "{d}/table.md"),          # a bag directory: never replaced
        (["compare", str(SAMPLE_BAG), "--out", "{d}"], "{d}/table.md"),
        (["evaluate", str(SAMPLE_BAG), "--law", "levant", "--out", "{d}"], "{d}/table.md"),
        (["campaign", str(Path(config.config_dir()) / "campaign.example.yaml"), "--out", "{d}"],
         "{d}/campaign.json"),
    ]


@pytest.mark.parametrize("argv, existing", _overwrite_cases(), ids=[" ".join(a[:2]) + " " + e
                                                                      for a, e in _overwrite_cases()])
def test_no_command_overwrites_an_existing_file_without_force(argv, existing, tmp_path, monkeypatch, capsys,
                                                              no_work) -> None:
    if ("compare" in argv or "evaluate" in argv) and not SAMPLE_BAG.is_dir():
        pytest.skip("bags/samples not generated (bags/make_samples.py)")
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "d"
    d.mkdir()
    f = tmp_path / "README.md"
    fill = {"{f}": str(f), "{d}": str(d)}
    target = Path(existing.replace("{f}", str(f)).replace("{d}", str(d)))
    target.write_text("the user's own file\n")
    argv = [a.replace("{f}", fill["{f}"]).replace("{d}", fill["{d}"]) for a in argv]
    assert cli.main(argv) == 2
    line = one_error_line(capsys, argv[0])
    assert f"{target}: already exists; give a" in line, line
    if argv[0] != "run" or "--json" in argv:
        assert line.endswith("give another path, or --force to overwrite"), line
    assert target.read_text() == "the user's own file\n"
    assert sorted(p.name for p in d.iterdir()) in ([], [target.name]), "nothing written before the refusal"


def test_with_force_an_existing_output_is_replaced(tmp_path, capsys) -> None:
    target = tmp_path / "r.json"
    target.write_text("old\n")
    argv = [*FAST_REPRODUCE, "--json", str(target), "--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2 and "--force to overwrite" in capsys.readouterr().err
    assert cli.main([*argv, "--force"]) == 0
    assert target.read_text().startswith("{") and not list(tmp_path.glob(".r.json*"))   # atomic: no temporary
