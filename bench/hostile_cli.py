"""The hostile-input pass: every ``ehs-ros`` subcommand with hostile arguments, as real processes.

Every option of every subcommand (read from the CLI's own parser, so a new option is covered
without editing this file) gets hostile values of its kind, one at a time on a command line that
is otherwise valid and quick: NaN, +-inf, -0, 1e300, negative, empty, huge integers, unknown
choices, path traversal, a missing or unwritable place, a directory where a file is expected, a
file where a directory is expected, truncated / binary / empty YAML, a NUL byte in a YAML value.
Each case is one ``python -m ehs_ros.cli ...`` process; it must end with

- exit 2 (usage or configuration) and one error line on stderr (argparse's usage and its one line
  count as one error), or
- exit 0 or 1 if the value is acceptable after all (the work ran), or was killed at the time-out
  (the work started: a hostile value that is a valid one),

and never with a ``Traceback`` or an ``unexpected error`` line (counted as BAD).

    .venv/bin/python bench/hostile_cli.py [--jobs 2] [--timeout 40] [--only run,replay] [--json out.json]

A NUL byte cannot be passed in a command line (execve refuses it); tests/test_cli_hostile.py
passes it in process. Run as root, a file cannot be made unreadable: that case is then skipped.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "bags" / "samples" / "levant-s2"

FLOATS = ["nan", "inf", "-0", "1e300", "-1", ""]
INTS = ["-1", "99999999999999999999999999", ""]
STRS = ["", "../../../../etc/passwd", "a" * 5000]


def fixtures(d: Path) -> dict[str, str]:
    """Hostile files; names map to paths."""
    f: dict[str, str] = {}
    (d / "a_dir").mkdir()
    f["dir"] = str(d / "a_dir")
    f["missing"] = str(d / "no_such_file.yaml")
    f["bad_parent"] = "/proc/ehs_ros_no_such_dir/x"
    f["traversal"] = "../../../../../../tmp/ehs_hostile_escape"
    for name, data in {"truncated": b"laws: [levant, opt\nscenario: {", "binary": b"\x89PNG\r\n\x1a\n\x00\xff" * 8,
                       "empty": b"", "list": b"- 1\n- 2\n", "huge_int": b"laws: levant\nseed: " + b"9" * 400 + b"\n",
                       "nul_value": b'name: "a\\0b"\nlaws: levant\n',
                       "traversal_name": b'name: "../../../escape"\nlaws: levant\n',
                       "slash_name": b"name: a/b\nlaws: levant\n", "dotdot_name": b'name: ".."\nlaws: levant\n',
                       "nan_duration": b"laws: levant\nduration_s: .nan\n", "inf_tau": b"laws: levant\ntau_s: .inf\n",
                       "deep": b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n",
                       "alias_bomb": b"a: &a [x, x]\nb: &b [*a, *a]\nc: &c [*b, *b]\nlaws: levant\n"}.items():
        path = d / f"{name}.yaml"
        path.write_bytes(data)
        f[name] = str(path)
    (d / "existing.txt").write_text("a user's file\n")
    f["existing"] = str(d / "existing.txt")
    good = d / "good_spec.yaml"
    good.write_text("name: hostile\nlaws: levant\nscenario: 1\ntau_s: 1e-4\nduration_s: 0.3\n")
    f["spec"] = str(good)
    if SAMPLE.is_dir():
        shutil.copytree(SAMPLE, d / "bag")
        f["bag"] = str(d / "bag")
        truncated = d / "truncated_bag"
        shutil.copytree(SAMPLE, truncated)
        (mcap,) = truncated.glob("*.mcap")
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])
        f["truncated_bag"] = str(truncated)
    return f


def bases(f: dict[str, str], out: str) -> dict[str, list[str]]:
    """An otherwise valid, quick command line per subcommand ({out}: a new directory per case)."""
    bag = f.get("bag", f["missing"])
    return {
        "campaign": [f["spec"], "--dry-run", "--out", out, "--no-progress"],
        "check-realtime": ["--duration", "0.2"],
        "compare": [bag, "--out", out, "--no-figures", "--no-progress"],
        "evaluate": [bag, "--law", "levant", "--out", out, "--no-figures"],
        "repair": [bag, "--check"],
        "replay": [bag, "--quiet", "--rate", "0"],
        "reproduce": ["--scenario", "1", "--laws", "pid", "--duration", "0.6", "--tau", "1e-4", "--no-figures",
                      "--no-progress", "--out", out],
        "run": ["--duration", "0.6", "--no-figure", "--out", f"{out}/bag"],
        "sweep": ["--laws", "pid", "--duration", "0.2", "--window-start", "0.1", "--taus", "1e-3,2e-3",
                  "--no-chain", "--no-figures", "--no-progress", "--out", out],
        "tune": ["levant", "--scenario", "1", "--duration", "0.3", "--tau", "1e-4", "--maxiter", "1",
                 "--popsize", "2", "--workers", "1", "--no-progress", "--out", f"{out}/g.yaml", "--cache", f"{out}/c"],
        "virtual-bench": ["--duration", "0.5", "--port", "0", "--control-port", "0"],
    }


def values_for(action: argparse.Action, f: dict[str, str]) -> list[str]:
    kind = getattr(action.type, "__name__", None)
    if action.choices is not None:
        return ["", "nonsense", "NONE"]
    if kind == "float":
        return FLOATS
    if kind == "int":
        return INTS
    if kind == "Path" or action.dest in ("plant", "map", "qos_profile_overrides_path", "bag"):
        return [f[k] for k in ("dir", "missing", "bad_parent", "traversal", "existing", "truncated")] + [""]
    return STRS


def cases(only: set[str] | None, f: dict[str, str], tmp: Path) -> list[tuple[str, list[str]]]:
    from ehs_ros.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out: list[tuple[str, list[str]]] = []
    n = 0
    for name, sp in sub.choices.items():
        if only and name not in only:
            continue
        for action in sp._actions:
            if isinstance(action, argparse._HelpAction) or action.nargs == 0:
                continue
            for value in values_for(action, f):
                n += 1
                base = bases(f, str(tmp / f"out{n}"))[name]
                if action.option_strings:
                    argv = [name, *base, action.option_strings[-1], value]
                else:                       # a positional: replace the base's first argument
                    argv = [name, value, *base[1:]]
                out.append((name, argv))
        for key in ("truncated", "binary", "empty", "list", "huge_int", "nul_value", "traversal_name", "slash_name",
                    "dotdot_name", "nan_duration", "inf_tau", "deep", "alias_bomb"):
            n += 1
            base = bases(f, str(tmp / f"out{n}"))[name]
            if name == "campaign":
                out.append((name, [name, f[key], *base[1:]]))
            elif name in ("reproduce", "tune", "run"):
                out.append((name, [name, *base, "--params-file", f[key]]))
        if name in ("compare", "evaluate", "replay", "repair") and "truncated_bag" in f:
            n += 1
            base = bases(f, str(tmp / f"out{n}"))[name]
            out.append((name, [name, f["truncated_bag"], *base[1:]]))
    return out


def classify(rc: int | None, err: str, out: str) -> str:
    if "Traceback" in err + out or "unexpected error" in err:
        return "BAD"
    if rc is None:
        return "timeout"
    if rc == 2:
        lines = [x for x in err.strip().splitlines() if x.strip()]
        last = lines[-1] if lines else ""
        if lines and lines[0].startswith("usage: ehs-ros") and last.startswith("ehs-ros ") and ": error: " in last:
            return "ok"
        errors = [x for x in lines if ": error: " in x]
        return "ok" if len(errors) == 1 else "BAD"
    return "ok" if rc in (0, 1, 130) else "BAD"


def run_case(argv: list[str], timeout: float, env: dict[str, str],
             cwd: Path) -> tuple[int | None, str, str, float]:
    """One case as a real process, in ``cwd`` (a scratch folder: a command's default outputs,
    e.g. compare's report into '.', must not land in the work tree)."""
    started = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "ehs_ros.cli", *argv], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True,
                            cwd=cwd)
    try:
        out, err = proc.communicate(timeout=timeout)
        rc: int | None = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        out, err = proc.communicate()
        rc = None
    return rc, out, err, time.monotonic() - started


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=40.0)
    ap.add_argument("--only", default="", help="comma list of subcommands")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ehs_hostile_"))
    f = fixtures(tmp)
    todo = cases(set(filter(None, args.only.split(","))) or None, f, tmp)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", EHS_DEBUG="0",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    print(f"{len(todo)} cases, {args.jobs} at a time, time-out {args.timeout:g} s; load {os.getloadavg()}",
          flush=True)
    results = []
    with ThreadPoolExecutor(args.jobs) as pool:
        for (name, argv), (rc, out, err, wall) in zip(todo, pool.map(lambda c: run_case(c[1], args.timeout, env, tmp),
                                                                     todo)):
            verdict = classify(rc, err, out)
            results.append({"command": name, "argv": argv, "rc": rc, "verdict": verdict, "wall_s": round(wall, 2),
                            "stderr_tail": err.strip().splitlines()[-1:] if err.strip() else []})
            print(f"{verdict:<7} rc={rc} {wall:5.1f}s {' '.join(argv)[:160]!r}", flush=True)
            if verdict == "BAD":
                print(f"     {err.strip()[-600:]}", flush=True)
    by = collections.defaultdict(collections.Counter)
    for r in results:
        by[r["command"]]["timeout" if r["rc"] is None else f"rc {r['rc']}"] += 1
        by[r["command"]]["BAD"] += r["verdict"] == "BAD"
    print(f"\n{'subcommand':<15} cases  exit codes")
    for name in sorted(by):
        counts = by[name]
        total = sum(v for k, v in counts.items() if k != "BAD")
        codes = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()) if k != "BAD")
        print(f"{name:<15} {total:>5}  {codes}; BAD {counts['BAD']}")
    bad = sum(r["verdict"] == "BAD" for r in results)
    # A '../' path given as an option (--cache, --out) is the user's own choice and is honoured; a name
    # read from a file (a campaign's name) must never lead outside its directory (it is refused).
    honoured = Path("/tmp/ehs_hostile_escape").exists()
    shutil.rmtree("/tmp/ehs_hostile_escape", ignore_errors=True)
    print(f"\n{len(results)} cases, {bad} BAD (a traceback, 'unexpected error' or not one error line); "
          f"an explicit ../ option path honoured: {honoured}; load after {os.getloadavg()}")
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
