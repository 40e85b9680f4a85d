#!/usr/bin/env python3
"""Speed of ``ehs-ros compare`` on three 20 s runs at 1 kHz (issue 7 target: <= 5 s).

    PYTHONPATH=. .venv/bin/python bench/bench_compare.py [--bags DIR] [--runs 5] [--json out.json]

The three bags are recorded once by ``ehs-ros run`` (lockstep, 1 kHz, scenario 2, 20 s; the
three 3-SMC laws) into ``--bags`` (default out/bench_compare/bags; reused when present), so
they are what the recorder writes: ~20,000 samples and ~140,000 messages each.

Timed, in this process after one warm-up (imports and matplotlib's font cache are not
counted): the whole command (``cli.main(["compare", ...])``: read the three bags, health
check, metrics, differences, six figures, report.html, CSV/JSON/Markdown), and its parts —
``verify_bag`` (the health check: every chunk CRC-checked), ``read_run`` (health check
included), the figures. Medians of ``--runs`` wall times, with the process CPU time and the
load average (the machine is shared: read them together). Nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
LAWS = ("levant", "quasi_continuous", "optimal_reaching")


def record_bags(directory: Path) -> list[Path]:
    bags = []
    for law in LAWS:
        bag = directory / f"{law}-20s"
        if not (bag / "metadata.yaml").is_file():
            directory.mkdir(parents=True, exist_ok=True)
            print(f"recording {bag} (ehs-ros run, 20 s lockstep) ...", flush=True)
            subprocess.run([sys.executable, "-m", "ehs_ros.cli", "run", "--law", law, "--duration", "20",
                            "--out", str(bag), "--no-figure"], check=True, cwd=ROOT,
                           stdout=subprocess.DEVNULL)
        bags.append(bag)
    return bags


def timed(fn, runs: int) -> tuple[float, float, float]:
    """(median wall, min wall, median CPU) [s] of ``runs`` calls."""
    walls, cpus = [], []
    for _ in range(runs):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), min(walls), statistics.median(cpus)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bags", type=Path, default=ROOT / "out" / "bench_compare" / "bags")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    from ehs_ros import cli
    from ehs_ros.bag.verify import verify_bag
    from ehs_ros.runs import read_run
    from ehs_ros.study import comparison as cmp
    from ehs_ros.study.scenarios import load_paper_results, load_scenarios

    bags = record_bags(args.bags)
    messages = 0
    for bag in bags:
        run = read_run(bag)
        messages += sum(run.message_counts.values())
        print(f"{bag.name}: {run.message_counts['diagnostics']} samples")
    out = Path(tempfile.mkdtemp(prefix="bench_compare_"))

    def whole() -> None:
        with open(os.devnull, "w") as null:
            stdout, sys.stdout = sys.stdout, null
            try:
                assert cli.main(["compare", *map(str, bags), "--out", str(out), "--no-progress", "--force"]) == 0
            finally:
                sys.stdout = stdout

    def verify() -> None:
        for bag in bags:
            verify_bag(bag)

    def read() -> None:
        for bag in bags:
            read_run(bag)

    scenarios = load_scenarios()
    series = [cmp.from_recorded(read_run(b), scenarios) for b in bags]
    comparison = cmp.compare(series, load_paper_results())

    def figures() -> None:
        from ehs_ros import figures as figs
        figs.compare_figures(comparison.runs, comparison.differences, out)

    whole()                                        # warm-up: imports, font cache
    results = {}
    for name, fn in (("compare (whole command)", whole), ("verify_bag x3 (health check)", verify),
                     ("read_run x3 (health check included)", read), ("figures (6 PNG)", figures)):
        load = os.getloadavg()[0]
        med, best, cpu = timed(fn, args.runs)
        results[name] = {"median_s": med, "min_s": best, "cpu_median_s": cpu, "load_1min": load}
        print(f"{name:<38} median {med:6.2f} s  min {best:6.2f} s  CPU {cpu:6.2f} s   load {load:.1f}")
    print(f"target: compare of three 20 s runs at 1 kHz <= 5 s ({messages} messages of the loop's topics read)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
