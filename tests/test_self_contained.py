"""The repository is self-contained: no tracked file cites a path outside it.

A clone has neither the development machine's directories nor the material the project was
started from, so docs, code and tests must point only at files inside the repository (the
model and the laws are described in docs/laws.md).
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Outside-the-repository references: the sibling shared/ folder and this machine's absolute
# work, home and root directories.
# Assembled from pieces so that this file does not itself carry the paths it looks for.
_SIBLING = r"\.\./" + "shared/"
_MACHINE = r"(?<![\w.])/" + "work/(?:main|shared|wt)\\b|/" + "root/"
FORBIDDEN = re.compile(_SIBLING + "|" + _MACHINE)
TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".cfg", ".txt", ".xml", ".sh", ""}


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):   # not a git checkout: scan the tree
        return [p for p in ROOT.rglob("*") if p.is_file() and ".venv" not in p.parts and ".git" not in p.parts]
    return [ROOT / line for line in out.splitlines() if line]


def test_no_file_cites_a_path_outside_the_repository():
    offenders = []
    for path in _tracked_files():
        if path.suffix not in TEXT_SUFFIXES or path == Path(__file__).resolve() or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
        for number, line in enumerate(text.splitlines(), 1):
            if FORBIDDEN.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:120]}")
    assert not offenders, "paths outside the repository:\n" + "\n".join(offenders)


def test_the_laws_reference_exists():
    text = (ROOT / "docs" / "laws.md").read_text(encoding="utf-8")
    for heading in ("The plant", "Levant's nested 3-SMC", "quasi-continuous", "optimal-reaching",
                    "robust exact differentiator", "test oracles"):
        assert heading in text
