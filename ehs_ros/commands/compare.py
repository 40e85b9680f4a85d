"""``ehs-ros compare``: recorded runs side by side — metrics beside the paper's, overlaid
figures on a common time axis, the run-to-run difference and one self-contained report.html."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .. import preflight, topics
from ..config import ConfigError
from ..errors import RunError
from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M

NAME = "compare"
HELP = "compare recorded runs: metrics beside the paper's, figures"
DESCRIPTION = ("Compare recorded runs (bags or directories of bags): a metrics table (text, CSV, JSON, Markdown) "
               "beside the paper's numbers, overlaid figures and a self-contained report.html.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bags", nargs="+", metavar="BAG_OR_DIR", type=Path,
                        help="rosbag2 bag directories or storage files (.mcap, .db3), or directories holding bags")
    parser.add_argument("--out", type=Path, default=Path("out/compare"),
                        help="output directory for report.html, table.md/.csv, compare.json and the figures "
                             "(default out/compare)")
    parser.add_argument("--namespace", default=None,
                        help="topic prefix of the loop's topics in the bags (e.g. /rig1; default: found)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_CONVERGENCE_TOLERANCE_M,
                        help=f"convergence tolerance on |e| [m] (default {DEFAULT_CONVERGENCE_TOLERANCE_M:g})")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures (report.html without them)")
    preflight.add_force_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def is_bag(path: Path) -> bool:
    """A rosbag2 directory (metadata.yaml or storage files inside) or a storage file."""
    if path.is_file():
        return path.suffix in (".mcap", ".db3")
    return path.is_dir() and ((path / "metadata.yaml").is_file()
                              or any(p.suffix in (".mcap", ".db3") for p in path.iterdir()))


def expand(paths: list[Path]) -> list[Path]:
    """Each argument as a bag, or the bags directly inside a directory that is not one."""
    out: list[Path] = []
    for p in paths:
        if not p.exists():
            out.append(p)                     # reported as left out, with the reason
        elif is_bag(p):
            out.append(p)
        elif p.is_dir():
            inside = sorted(q for q in p.iterdir() if q.is_dir() and is_bag(q))
            out.extend(inside or [p])
        else:
            out.append(p)
    seen: set[Path] = set()
    unique = []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


def load_runs(bags: list[Path], namespace: str | None, progress: bool):
    """(RunSeries list, Skipped list): every readable run, every other bag with its reason."""
    from ..runs import RunReadError, read_run
    from ..study import comparison as cmp
    from ..study.scenarios import load_scenarios

    scenarios = load_scenarios()
    runs, skipped = [], []
    labels: set[str] = set()
    for bag in bags:
        try:
            recorded = read_run(bag, namespace=namespace, progress=None if progress else False)
            label = bag.name if bag.name not in labels else f"{bag.parent.name}/{bag.name}"
            while label in labels:
                label += "'"
            labels.add(label)
            series = cmp.from_recorded(recorded, scenarios, label=label)
        except (RunReadError, cmp.NotComparable) as exc:
            reason = str(exc)
            prefix = f"{bag}: "
            skipped.append(cmp.Skipped(str(bag), reason[len(prefix):] if reason.startswith(prefix) else reason))
            continue
        runs.append(series)
    return runs, skipped


def run(args: argparse.Namespace) -> int:
    from ..study import comparison as cmp
    from ..study.scenarios import check_tolerance, load_paper_results

    tolerance = check_tolerance(args.tolerance)
    if args.namespace is not None:
        args.namespace = topics.check_namespace(args.namespace, "--namespace")
    preflight.output_dir(args.out, "--out", files=cmp.OUTPUT_FILES, force=args.force)   # before reading any bag
    started = time.perf_counter()
    bags = expand(list(args.bags))
    runs, skipped = load_runs(bags, args.namespace, not args.no_progress)
    if not runs:                          # one line that names every bag and its reason
        raise ConfigError(f"no comparable run among {len(bags)} bag(s): " +
                          "; ".join(f"{s.source}: {s.reason}" for s in skipped))
    for s in skipped:
        print(f"ehs-ros compare: left out {s.source}: {s.reason}", file=sys.stderr)
    for r in runs:
        r.compute_metrics(tolerance)
    comparison = cmp.compare(runs, load_paper_results(), skipped, tolerance)
    command = " ".join(["ehs-ros", NAME, *(sys.argv[2:] if sys.argv[1:2] == [NAME] else [])])
    try:
        paths = cmp.write_outputs(comparison, args.out, f"ehs-ros compare: {len(runs)} run(s)",
                                  figures=not args.no_figures, command=command)
    except OSError as exc:
        raise RunError(f"--out {args.out}: cannot write the results: {exc.strerror or exc}"
                       f"{f' ({exc.filename})' if exc.filename else ''}") from None
    print(cmp.print_summary(comparison))
    print(f"wrote {paths['html']}, {paths['markdown']}, {paths['csv']}, {paths['json']}"
          f" in {time.perf_counter() - started:.2f} s")
    return 0
