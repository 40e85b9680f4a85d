"""The README is the user's manual: its commands must exist and parse, its Python example must
run, and every command-line entry point must be documented in it. The reference pages it links
(docs/*.md, not the dated measurements of docs/lab/) are held to the same rules for their commands.

Only what can be checked without running the commands (that is the other tests' job): each
``bash scripts/run ...`` / ``ehs-ros ...`` line of a ``sh`` block goes through the real
``ehs-ros`` argument parser, so a renamed or removed option fails here.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import tomllib
from pathlib import Path

import pytest

from ehs_ros.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
DOC_PAGES = {f"docs/{p.name}": p.read_text(encoding="utf-8") for p in sorted((ROOT / "docs").glob("*.md"))}
MANUAL = {"README.md": README, **DOC_PAGES}


def _blocks(language: str, text: str = README) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", text, re.S | re.M)


def _readme_commands(text: str = README) -> list[str]:
    """The ehs-ros command lines of a page's sh blocks (the README's by default), without comments."""
    lines = []
    for block in _blocks("sh", text):
        for line in block.splitlines():
            line = line.split(" # ", 1)[0].split("  #", 1)[0].strip()
            if line.startswith(("bash scripts/run ", "ehs-ros ")):
                lines.append(line)
    return lines


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_the_readme_has_commands_of_every_kind():
    commands = _readme_commands()
    assert len(commands) >= 20, commands
    assert commands[0] == "bash scripts/run run", "the quick start's main job comes first"


def test_the_readme_links_its_reference_pages():
    unlinked = [page for page in DOC_PAGES if page not in README]
    assert not unlinked, f"docs pages the README does not link: {unlinked}"


@pytest.mark.parametrize("line", sorted({line for text in MANUAL.values() for line in _readme_commands(text)}))
def test_each_readme_command_parses(line):
    words = shlex.split(line)
    argv = words[2:] if words[0] == "bash" else words[1:]
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            pytest.fail(f"README command does not parse: {line}\n{stderr.getvalue()} (exit {exc.code})")


def test_every_subcommand_is_documented():
    missing = [name for name in _subcommands()
               if not re.search(rf"(scripts/run|ehs-ros) {re.escape(name)}\b", README)]
    assert not missing, f"ehs-ros subcommands the README never shows: {missing}"


def test_every_console_script_is_documented():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    missing = [name for name in scripts if name not in README]
    assert not missing, f"console scripts of pyproject.toml the README does not name: {missing}"


def test_every_benchmark_is_listed():
    """bench/README.md is the index of the benchmark scripts (the README points there)."""
    names = sorted(p.name for p in (ROOT / "bench").glob("*.py") if not p.name.startswith("_"))
    bench_readme = (ROOT / "bench" / "README.md").read_text(encoding="utf-8")
    assert [n for n in names if f"`{n}`" not in bench_readme] == [], "benchmarks bench/README.md does not list"
    assert "bench/README.md" in README


def test_the_python_example_runs():
    (example,) = [b for b in _blocks("python") if "simulate(" in b]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(example, "README.md", "exec"), {})
    printed = out.getvalue()
    assert "mean_abs_error_m" in printed and "convergence_time_s" in printed, printed


@pytest.mark.parametrize("page", list(MANUAL))
def test_inline_commands_name_existing_options(page):
    """`ehs-ros run --mode realtime`, `reproduce --params-file`: each option an inline command of
    the README (or of a docs page) names is one of that subcommand's."""
    subcommands = _subcommands()
    names = "|".join(map(re.escape, subcommands))
    unknown = set()
    for match in re.finditer(rf"`(?:ehs-ros |bash scripts/run )?({names})((?: [^`\n]*)?)`", MANUAL[page]):
        command, rest = match.group(1), match.group(2)
        options = {o for action in subcommands[command]._actions for o in action.option_strings}
        unknown |= {(command, option) for option in re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", rest)
                    if option not in options}
    assert not unknown, f"options the README gives to a subcommand that does not have them: {sorted(unknown)}"


def test_every_relative_link_of_the_manual_resolves():
    """README, docs/*.md and docs/lab/*.md link each other and the tree: no link points nowhere."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs" / "lab").glob("*.md"))]
    broken = [(page.relative_to(ROOT).as_posix(), target) for page in pages
              for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text(encoding="utf-8"))
              if "://" not in target and not (page.parent / target).exists()]
    assert not broken, f"links to nothing: {broken}"
