"""Every error class reaches the user of ``ehs-ros`` as a message, never as a traceback.

    usage (argparse)                 its usage and one error line, exit 2
    configuration, bad input file    one line "ehs-ros CMD: error: ...", exit 2  (ConfigError)
    an input bag that cannot serve   the same: one line naming the bag and why, exit 2 (missing,
    (missing, garbage, truncated,    garbage, truncated, not a run: the command line must change)
    no diagnostics)
    run-time failure                 one line, exit 1  (RunError)
    Ctrl-C                           one line "interrupted", exit 130
    a bug (any other exception)      one line saying it may be a bug; the traceback only with
                                     --debug or EHS_DEBUG=1

Each command of the CLI is driven with bad input (``CASES`` must cover every command), in
process through ``ehs_ros.cli.main``; a few cases run ``ehs-ros`` as a real process, among them
the two of issue 9 (``ehs-ros run --scenario all``, a bag without diagnostics).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ehs_ros import cli
from ehs_ros.kernel_cache import COMPILING_LINE

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "samples" / "levant-s2"
needs_sample = pytest.mark.skipif(not SAMPLE.is_dir(), reason="bags/samples not generated (bags/make_samples.py)")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Bad inputs of every kind: missing, garbage, truncated and diagnostics-less bags, broken
    YAML files."""
    d = tmp_path_factory.mktemp("bad_inputs")
    garbage_bag = d / "garbage.mcap"
    garbage_bag.write_bytes(b"\x00not an mcap file\xff" * 64)
    (d / "garbage_dir").mkdir()
    shutil.copy(garbage_bag, d / "garbage_dir" / "garbage.mcap")
    paths = {"missing_bag": d / "no_such_bag", "garbage_bag": garbage_bag, "garbage_bag_dir": d / "garbage_dir",
             "missing_yaml": d / "no_such.yaml"}
    for name, text in {"unparsable_yaml": b"a: [1, 2\nb: {", "binary_yaml": b"\x89PNG\r\n\x1a\n\x00\x00",
                       "list_yaml": b"- 1\n- 2\n", "empty_yaml": b""}.items():
        paths[name] = d / f"{name}.yaml"
        paths[name].write_bytes(text)
    if SAMPLE.is_dir():
        truncated = d / "truncated"
        shutil.copytree(SAMPLE, truncated)
        (mcap,) = truncated.glob("*.mcap")
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
        paths["truncated_bag"] = truncated
        paths["no_diagnostics_bag"] = _without_diagnostics(SAMPLE, d / "no_diagnostics")
        paths["sample_bag"] = SAMPLE
        bad_metadata = d / "bad_metadata"
        shutil.copytree(SAMPLE, bad_metadata)
        (bad_metadata / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")   # PyYAML: a 4-line message
        paths["bad_metadata_bag"] = bad_metadata
    if Path("/proc/self").is_dir():
        paths["unwritable_dir"] = Path("/proc/ehs_ros_no_such_dir")       # cannot be created, even by root
    return paths


def _without_diagnostics(source: Path, target: Path) -> Path:
    """A copy of a recorded run without its controller diagnostics topic (rosbags)."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    with Reader(source) as reader, Writer(target, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        kept = {c.id: writer.add_connection(c.topic, c.msgtype, typestore=store)
                for c in reader.connections if not c.topic.endswith("/diagnostics")}
        for connection, stamp, raw in reader.messages():
            if connection.id in kept:
                writer.write(kept[connection.id], stamp, raw)
    return target


USAGE = "usage"
REPORT = "report: "   # the command's own report on stdout, nothing on stderr
NODE = "node: "       # replay's node checks its parameters itself: "replay: error: ..."
#: command -> (argv after the command, with {name} for an input of ``inputs``; exit code; a
#: piece of the message or USAGE for an argparse error). Every command needs cases here.
CASES: dict[str, list[tuple[list[str], int, str]]] = {
    "campaign": [
        (["{missing_yaml}"], 2, "no_such.yaml"),
        (["{unparsable_yaml}"], 2, "unparsable_yaml.yaml"),
        (["{list_yaml}"], 2, "list_yaml.yaml"),
        (["{empty_yaml}", "--workers", "two"], 2, USAGE),
    ],
    "check-realtime": [
        (["--rate", "-1"], 2, "--rate=-1.0 Hz: must be a number > 0"),
        (["--duration", "0"], 2, "--duration=0.0 s: must be a number > 0"),
        (["--priority", "120"], 2, "--priority=120: allowed 0 (normal scheduling) or 1..99"),
        (["--json", "{unwritable_dir}"], 2, "--json /proc/ehs_ros_no_such_dir: cannot"),
        (["--rate", "fast"], 2, USAGE),
    ],
    "compare": [
        (["{missing_bag}", "--no-progress"], 2, "does not exist"),
        (["{garbage_bag}", "--no-progress"], 2, "garbage.mcap"),
        (["{truncated_bag}", "--no-progress"], 2, "truncated"),
        (["{no_diagnostics_bag}", "--no-progress"], 2, "no controller diagnostics topic"),
        (["{no_diagnostics_bag}", "--tolerance", "-1"], 2, "tolerance"),
        (["{bad_metadata_bag}", "--no-progress"], 2, "not valid YAML (line 2, column 1)"),
        (["{sample_bag}", "--namespace", "bad//ns"], 2, "--namespace='bad//ns' is invalid"),
        (["{sample_bag}", "--out", "{unparsable_yaml}"], 2, "exists and is not a directory"),
        (["{sample_bag}", "--out", "{unwritable_dir}"], 2, "cannot create the directory"),
        ([], 2, USAGE),
    ],
    "evaluate": [
        (["{missing_bag}", "--law", "levant"], 2, "no_such_bag"),
        (["{garbage_bag}", "--law", "levant"], 2, "garbage.mcap"),
        (["{truncated_bag}", "--law", "levant"], 2, "truncated"),
        (["{no_diagnostics_bag}", "--law", "levant"], 2, "no controller diagnostics topic"),
        (["{no_diagnostics_bag}", "--law", "bang_bang"], 2, "unknown law 'bang_bang'"),
        (["{bad_metadata_bag}", "--law", "levant"], 2, "not valid YAML (line 2, column 1)"),
        (["{sample_bag}", "--law", "levant", "--out", "{unparsable_yaml}"], 2, "exists and is not a directory"),
        (["{sample_bag}", "--law", "levant", "--out", "{unwritable_dir}"], 2, "cannot create the directory"),
        (["{no_diagnostics_bag}"], 2, USAGE),
    ],
    "repair": [
        (["{missing_bag}"], 2, "does not exist"),
        (["{garbage_bag}", "--check"], 2, "is not a directory"),
        (["{garbage_bag_dir}", "--check"], 1, REPORT + "DAMAGED"),   # its report (stdout), exit 1
        (["{sample_bag}", "--output", "{unwritable_dir}"], 2, "--output /proc/ehs_ros_no_such_dir: cannot"),
        ([], 2, USAGE),
    ],
    "replay": [
        (["{missing_bag}", "--info"], 2, "no_such_bag"),
        (["{garbage_bag}", "--info"], 2, "garbage.mcap"),
        (["{truncated_bag}", "--rate", "-1"], 2, NODE + "parameter rate=-1.0: must be >= 0"),
        (["{truncated_bag}", "--rate", "fast"], 2, USAGE),
        (["{bad_metadata_bag}", "--info"], 2, "not valid YAML (line 2, column 1)"),
        (["{sample_bag}", "--topics", "/nope", "/nix"], 2, "--topics /nope /nix: none of them is in the bag"),
        (["{truncated_bag}", "--start-offset", "1e300"], 2,       # was: OverflowError, "unexpected error", rc 1
         NODE + "parameter start_offset_s=1e+300: must be in [0, 1e+09] [s]"),
        (["{truncated_bag}", "--delay", "1e300"], 2, NODE + "parameter delay_s=1e+300: must be in [0, 1e+09] [s]"),
    ],
    "reproduce": [
        (["--plant", "{unparsable_yaml}", "--no-progress"], 2, "unparsable_yaml.yaml"),
        (["--plant", "{binary_yaml}", "--no-progress"], 2, "not a UTF-8 text file"),
        (["--params-file", "{missing_yaml}", "--no-progress"], 2, "no_such.yaml"),
        (["--laws", "bang_bang"], 2, "unknown law 'bang_bang'"),
        (["--scenario", "7"], 2, "scenario '7' unknown"),
        (["--tau", "fast"], 2, USAGE),
    ],
    "run": [
        (["--scenario", "all"], 2, "this command runs one scenario"),
        (["--params-file", "{unparsable_yaml}"], 2, "unparsable_yaml.yaml"),
        (["--params-file", "{list_yaml}"], 2, "list_yaml.yaml"),
        (["--law", "bang_bang"], 2, "bang_bang"),
        (["--mode", "sometimes"], 2, USAGE),
        # the nodes' own checks, before any work (was: the node refused 1e12 Hz after the bag was made)
        (["--rate", "1e12"], 2, "--rate=1000000000000.0: must be a rate whose period 1/rate_hz is a whole number"),
        (["--duration", "1e12"], 2, "--duration=1000000000000.0: must be in (0, 1e+06] [s]"),
        (["--duration", "0"], 2, "--duration=0.0: must be in (0, 1e+06] [s]"),
    ],
    "sweep": [
        (["--scenario", "all"], 2, "this command runs one scenario"),
        (["--taus", "1e-3"], 2, "at least two distinct periods"),
        (["--duration", "long"], 2, USAGE),
    ],
    "tune": [
        (["bang_bang"], 2, "bang_bang"),
        (["levant", "--params-file", "{unparsable_yaml}"], 2, "unparsable_yaml.yaml"),
        (["levant", "--maxiter", "many"], 2, USAGE),
        (["levant", "--out", "{garbage_bag_dir}"], 2, "is a directory"),          # refused before the work
        (["levant", "--json", "{unwritable_dir}"], 2, "--json /proc/ehs_ros_no_such_dir: cannot write"),
        (["levant", "--valve-limit", "1e9"], 2, "--valve-limit=1000000000.0: must be in (0, 100] [V]"),
    ],
    "virtual-bench": [
        (["--map", "{unparsable_yaml}"], 2, "unparsable_yaml.yaml"),
        (["--map", "{missing_yaml}"], 2, "no_such.yaml"),
        (["--fault", "nonsense"], 2, "fault 'nonsense' unknown"),
        (["--port", "http"], 2, USAGE),
    ],
}


def _commands() -> list[str]:
    return [m.NAME for m in cli._command_modules()]


def test_every_command_has_bad_input_cases():
    missing = sorted(set(_commands()) - set(CASES))
    assert not missing, f"add bad-input cases for {missing} to CASES in {Path(__file__).name}"
    assert sorted(set(CASES) - set(_commands())) == []


def _argv(command: str, args: list[str], inputs: dict[str, Path]) -> list[str]:
    out = [command]
    for a in args:
        if a.startswith("{") and a.endswith("}"):
            key = a[1:-1]
            if key not in inputs:
                pytest.skip(f"{key}: bags/samples not generated (bags/make_samples.py)")
            a = str(inputs[key])
        out.append(a)
    return out


def check_error_output(err: str, command: str, code: int, expected: str, out: str = "") -> None:
    """The error output of one failed command: no traceback, and either argparse's usage with
    one error line, or exactly one line ``ehs-ros CMD: error: ...`` that holds ``expected``."""
    assert "Traceback" not in err + out, err + out
    lines = err.strip().splitlines()
    if expected.startswith(REPORT):
        assert not lines and expected[len(REPORT):] in out, (err, out)
        return
    if expected.startswith(NODE):
        assert lines == [f"{command}: error: {expected[len(NODE):]}"], err
        return
    if expected == USAGE:
        assert code == 2 and lines and lines[0].startswith("usage: ehs-ros"), err
        assert lines[-1].startswith(f"ehs-ros {command}: error: "), err
        return
    assert len(lines) == 1, err
    assert lines[0].startswith(f"ehs-ros {command}: error: "), err
    assert expected in lines[0], err


@pytest.mark.parametrize("command, args, code, expected",
                         [(c, a, k, e) for c, cases in CASES.items() for a, k, e in cases],
                         ids=[f"{c}:{' '.join(a) or '(none)'}" for c, cases in CASES.items() for a, _k, _e in cases])
def test_bad_input_gives_one_message_and_the_code_of_its_class(
        command, args, code, expected, inputs, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)                    # default outputs (out/, bags/) land here
    monkeypatch.delenv("EHS_DEBUG", raising=False)
    argv = _argv(command, args, inputs)
    if "--out" not in argv and command in ("compare", "evaluate", "reproduce", "sweep"):
        argv += ["--out", str(tmp_path / "out")]
    try:
        got = cli.main(argv)
    except SystemExit as exc:                      # argparse's usage errors
        got = exc.code
    captured = capsys.readouterr()
    assert got == code, (argv, captured.err)
    check_error_output(captured.err, command, code, expected, captured.out)


# -- the CLI's own handling of each class --------------------------------------------------------


class _Bug(Exception):
    pass


@pytest.mark.parametrize("raised, code, line", [
    (KeyboardInterrupt(), 130, "ehs-ros sweep: interrupted"),
    (_Bug("list index out of range"), 1,
     "ehs-ros sweep: unexpected error: _Bug: list index out of range (a bug? rerun with EHS_DEBUG=1 or "
     "--debug for the traceback)"),
])
def test_interrupt_and_bug_are_one_line_and_debug_adds_the_traceback(
        raised, code, line, monkeypatch, capsys) -> None:
    from ehs_ros.commands import sweep

    def failing(_args):
        raise raised

    monkeypatch.setattr(sweep, "run", failing)
    monkeypatch.delenv("EHS_DEBUG", raising=False)
    assert cli.main(["sweep"]) == code
    assert capsys.readouterr().err == line + "\n"
    for argv, env in ((["--debug", "sweep"], None), (["sweep"], "1")):
        if env:
            monkeypatch.setenv("EHS_DEBUG", env)
        assert cli.main(argv) == code
        err = capsys.readouterr().err
        assert err.startswith("Traceback") and err.endswith(line + "\n"), err
    monkeypatch.setenv("EHS_DEBUG", "0")           # 0 is off
    assert cli.main(["sweep"]) == code
    assert capsys.readouterr().err == line + "\n"


# -- as a real process -------------------------------------------------------------------------


def _ehs_ros(*args: str, env: dict[str, str] | None = None, cwd: Path | None = None,
             timeout: float = 300) -> subprocess.CompletedProcess:
    environment = {k: v for k, v in os.environ.items() if k != "EHS_DEBUG"}
    return subprocess.run([sys.executable, "-m", "ehs_ros.cli", *args], capture_output=True, text=True,
                          env={**environment, **(env or {})}, cwd=cwd, timeout=timeout, stdin=subprocess.DEVNULL)


def test_issue_9_run_with_scenario_all(tmp_path):
    proc = _ehs_ros("run", "--scenario", "all", cwd=tmp_path)
    assert proc.returncode == 2
    check_error_output(proc.stderr, "run", 2, "--scenario='all': this command runs one scenario; allowed: 1, 2")
    assert not (tmp_path / "bags").exists()        # refused before anything was made


def test_an_unknown_scenario_lists_only_what_the_command_allows(tmp_path):
    """run takes one scenario: its refusal of an unknown one does not offer 'all' (reproduce does)."""
    from ehs_ros.errors import ConfigError
    from ehs_ros.reproduction import load_scenarios, select_scenario, select_scenarios

    with pytest.raises(ConfigError) as one:
        select_scenario("7", load_scenarios())
    assert str(one.value) == "scenario '7' unknown; allowed: 1, 2"
    with pytest.raises(ConfigError) as many:
        select_scenarios("7", load_scenarios())
    assert str(many.value) == "scenario '7' unknown; allowed: 1, 2, all"
    proc = _ehs_ros("run", "--scenario", "7", cwd=tmp_path)
    check_error_output(proc.stderr, "run", 2, "scenario '7' unknown; allowed: 1, 2")
    assert proc.returncode == 2 and not (tmp_path / "bags").exists()


@needs_sample
@pytest.mark.parametrize("command, code", [("compare", 2), ("evaluate", 2)])
def test_issue_9_a_bag_without_diagnostics(command, code, inputs, tmp_path):
    bag = inputs["no_diagnostics_bag"]
    extra = ["--law", "levant"] if command == "evaluate" else ["--no-progress"]
    proc = _ehs_ros(command, str(bag), *extra, "--out", str(tmp_path / "out"))
    assert proc.returncode == code, proc.stderr
    check_error_output(proc.stderr, command, code, f"{bag}: not an ehs_ros run: no controller diagnostics topic")
    assert "open loop:" not in proc.stdout         # evaluate did no work on it


def test_a_bug_in_a_real_process_is_one_line_unless_debug():
    """A command that hits an unforeseen exception (here: a patched one) in a real process."""
    code = ("import sys; from ehs_ros import cli; from ehs_ros.commands import sweep; "
            "sweep.run = lambda args: [][0]; sys.exit(cli.main(sys.argv[1:]))")
    environment = {k: v for k, v in os.environ.items() if k != "EHS_DEBUG"}
    for argv, env, traceback in ((["sweep"], {}, False), (["--debug", "sweep"], {}, True),
                                 (["sweep"], {"EHS_DEBUG": "1"}, True)):
        proc = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                              env={**environment, **env}, timeout=300)
        assert proc.returncode == 1
        last = proc.stderr.strip().splitlines()[-1]
        assert last == ("ehs-ros sweep: unexpected error: IndexError: list index out of range "
                        "(a bug? rerun with EHS_DEBUG=1 or --debug for the traceback)"), proc.stderr
        assert ("Traceback" in proc.stderr) is traceback, proc.stderr
        assert len(proc.stderr.strip().splitlines()) > 1 if traceback else len(proc.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_ctrl_c_in_a_real_process_exits_130_with_one_line(tmp_path):
    """SIGINT while ``ehs-ros reproduce`` simulates (after its first run printed): 130, one
    line, no traceback."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "ehs_ros.cli", "reproduce", "--scenario", "1", "--laws",
         "pid,levant,quasi_continuous,optimal_reaching", "--duration", "4", "--no-figures", "--no-progress",
         "--out", str(tmp_path / "out")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        env={k: v for k, v in os.environ.items() if k != "EHS_DEBUG"},
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        first = proc.stdout.readline()             # printed once the first law's run is done
        assert first.startswith("scenario 1 pid"), first + proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 0:                       # it finished before the signal came: no verdict
        pytest.skip("reproduce finished before SIGINT arrived")
    assert proc.returncode == 130, err
    said = [line for line in err.strip().splitlines() if line != COMPILING_LINE]   # a first run says so
    assert said == ["ehs-ros reproduce: interrupted"], err


def test_a_ctrl_c_while_run_reads_its_bag_back_names_the_finalized_bag(tmp_path, capsys) -> None:
    from ehs_ros.commands.run import _interruptible_read_back

    def read_back() -> int:
        raise KeyboardInterrupt

    assert _interruptible_read_back(tmp_path / "bag", read_back) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "interrupted while reading the bag back" in err[0] and str(tmp_path / "bag") in err[0]
    assert _interruptible_read_back(tmp_path / "bag", lambda: 1) == 1      # the run's own code otherwise


@needs_sample
@pytest.mark.parametrize("command", ["compare", "evaluate"])
def test_a_disk_that_fills_while_writing_the_results_is_one_line_exit_1(command, tmp_path, monkeypatch,
                                                                        capsys) -> None:
    import errno

    from ehs_ros.study import comparison

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "out" / "table.md"))

    monkeypatch.setattr(comparison, "write_outputs", full)
    monkeypatch.delenv("EHS_DEBUG", raising=False)
    argv = [command, str(SAMPLE), "--out", str(tmp_path / "out"), "--no-figures"]
    argv += ["--law", "levant", "--open-loop-only"] if command == "evaluate" else ["--no-progress"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    check_error_output(err, command, 1, "cannot write the results: No space left on device")


def test_the_top_level_help_describes_the_tool_and_the_exit_codes(capsys) -> None:
    with pytest.raises(SystemExit) as exited:
        cli.main(["--help"])
    assert exited.value.code == 0
    out = capsys.readouterr().out
    assert "``" not in out and "sliding-mode" in out
    assert "Exit codes: 0 done, 1 a run-time failure, 2 a usage or configuration error" in " ".join(out.split())


def test_the_subcommands_one_line_helps_share_one_style(capsys, monkeypatch) -> None:
    """`ehs-ros --help` lists every command with one line in one style: lower case, an
    imperative, no final full stop, on one line of an 80-column terminal; `ehs-ros CMD --help`
    gives the longer description, as sentences."""
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    listed = [" ".join(line.split()) for line in capsys.readouterr().out.splitlines()]
    modules = list(cli._command_modules())
    assert len(modules) >= 10
    for module in modules:
        text = module.HELP
        assert text[0].islower() and not text.endswith("."), (module.NAME, text)
        assert text.split()[0] not in (module.NAME + "s", "the", "a"), (module.NAME, text)  # a verb, not a noun
        assert f"{module.NAME} {text}" in listed or text in listed, (module.NAME, text)   # one line, unwrapped
        description = module.DESCRIPTION
        assert description[0].isupper() and description.endswith("."), (module.NAME, description)

