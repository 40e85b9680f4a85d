"""``ehs-ros reproduce``: the paper's section-4 scenarios, our numbers beside the paper's."""

from __future__ import annotations

import argparse
from html import escape as html_escape
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from .. import reproduction as rp
from ..config import ConfigError
from ..kernel_cache import watch_compiles
from ..laws import get_law
from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M
from .. import preflight
from ..model import PlantParameters
from ..study.scoring import not_comparable_with_paper, why_no_value
from ..validation import STUDY_SAMPLING_PERIOD_S
from ._timing import compile_note, total_line

NAME = "reproduce"
HELP = "reproduce the paper's scenarios 1 and 2 offline"
DESCRIPTION = ("Run the paper's scenarios 1 and 2 with the 3-SMC laws (optionally pid) offline and write a table "
               "beside the paper's numbers, figures like its Figs 4-11 and JSON.")

# A run is worth a progress bar when it takes more than about a second (~1e6 RK4 substeps).
PROGRESS_MIN_SUBSTEPS = 1_000_000


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="all", help="scenario id from scenarios.yaml: 1, 2 or all (default all)")
    parser.add_argument("--tau", type=float, default=STUDY_SAMPLING_PERIOD_S,
                        help=f"control period [s] (default {STUDY_SAMPLING_PERIOD_S:g}; see docs/results.md)")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated time [s] (default: the scenario's, 20 s)")
    parser.add_argument("--laws", default=",".join(rp.DEFAULT_LAWS),
                        help="comma list of laws (default levant,quasi_continuous,optimal_reaching; pid is the "
                             "conventional baseline)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_CONVERGENCE_TOLERANCE_M,
                        help=f"convergence tolerance on |e| [m] (default {DEFAULT_CONVERGENCE_TOLERANCE_M:g})")
    parser.add_argument("--out", type=Path, default=Path("out/reproduce"),
                        help="output directory for table.md and the PNG figures (default out/reproduce)")
    parser.add_argument("--json", type=Path, default=None, help="JSON results path (default <out>/reproduce.json)")
    parser.add_argument("--decimate", type=int, default=None,
                        help="samples per figure point (each point keeps the min and max of its samples); "
                             f"default: about {rp.DEFAULT_FIGURE_POINTS} points per run. Metrics always use "
                             "every sample")
    parser.add_argument("--max-substep", type=float, default=rp.DEFAULT_MAX_SUBSTEP_S,
                        help=f"largest RK4 substep of the plant [s] (default {rp.DEFAULT_MAX_SUBSTEP_S:g})")
    parser.add_argument("--params-file", type=Path, default=None,
                        help="gains from a controller params YAML (e.g. the output of ehs-ros tune) over "
                             "msgs_config/controllers.yaml")
    parser.add_argument("--plant", default="plant_table1.yaml",
                        help="plant parameter YAML (path or name in msgs_config/; default plant_table1.yaml)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    preflight.add_force_argument(parser)


def progress_factory(enabled: bool, substeps_per_sample: int):
    """A tqdm bar for runs longer than about a second (None otherwise)."""
    def make(total: int, label: str) -> Any:
        if not enabled or total * substeps_per_sample < PROGRESS_MIN_SUBSTEPS:
            return None
        from tqdm import tqdm
        return tqdm(total=total, desc=label, unit="sample", unit_scale=True, leave=False, disable=None,
                    file=sys.stderr)
    return make


def machine_description() -> str:
    return (f"{platform.machine()} {platform.system()} {platform.release()}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}")


def table_notes(runs: dict[str, list[rp.LawRun]], paper: dict[str, Any]) -> list[str]:
    """The lines under the table: each row set beside the paper's numbers that is not comparable
    with them (another duration or τ), and why each metric without a value ("—") has none."""
    notes = []
    for sid, law_runs in runs.items():
        numbers = paper.get(sid)
        for run in law_runs:
            if numbers is not None and run.law in numbers.mean_abs_error_m:
                reason = not_comparable_with_paper(run.metrics, run.scenario.duration_s, STUDY_SAMPLING_PERIOD_S)
                if reason:
                    notes.append(f"scenario {sid} {run.law}: not comparable with the paper's numbers: {reason}")
            elif numbers is not None:
                notes.append(f"scenario {sid} {run.law}: — : the paper reports no {run.law} run")
            notes += [f"scenario {sid} {run.law}: — : {why}" for why in why_no_value(run.metrics, run.law)]
    return notes


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|").replace("*", "\\*")


def run(args: argparse.Namespace) -> int:
    # Every input is checked here, before the first simulation (ConfigError: one line, exit 2).
    scenarios = rp.select_scenarios(args.scenario, rp.load_scenarios())
    laws = rp.parse_laws(args.laws)
    period = rp.check_period(args.tau, tau_name="--tau")
    tau = period.tau_s
    tolerance = rp.check_tolerance(args.tolerance)
    if args.decimate is not None and not 1 <= args.decimate <= 2**31:     # more: numpy's indices overflow
        raise ConfigError(f"--decimate={args.decimate!r}: must be an integer in [1, 2**31] samples per figure point")
    n_sub = preflight.check_substeps_per_period(tau, args.max_substep)
    steps = []
    for scenario in scenarios:
        duration = scenario.check_duration(scenario.duration_s if args.duration is None else args.duration)
        if tau > duration:
            raise ConfigError(f"--tau={tau!r} s: must not exceed the duration {duration!r} s")
        preflight.check_window_has_samples(
            max(scenario.metrics_window_start_s, scenario.activation_delay_s), duration, tau,
            f"scenario {scenario.id}, duration {duration:g} s")
        steps.append(int(round(duration / tau)))
    preflight.check_work(sum(steps) * len(laws) * n_sub,
                         f"{len(scenarios)} scenario(s) x {len(laws)} law(s) at tau={tau:g} s with "
                         f"{n_sub} RK4 substep(s) per period", largest_run_samples=max(steps))
    plant = PlantParameters.from_yaml(args.plant)
    gains = rp.load_law_gains(laws)
    if args.params_file is not None:
        from ..laws import gains_from_params_file
        for law, values in gains_from_params_file(args.params_file)[1].items():
            if law in gains:
                gains[law] = get_law(law).resolve({**gains[law], **values})
    paper = rp.load_paper_results()
    preflight.output_dir(args.out, "--out", files=("table.md", "table.csv", "report.html"), force=args.force)
    preflight.output_file(args.out / "table.md", "--out", force=args.force)
    json_path = preflight.output_file(args.json or args.out / "reproduce.json", "--json", force=args.force)
    factory = progress_factory(not args.no_progress, n_sub)

    started = time.perf_counter()
    runs: dict[str, list[rp.LawRun]] = {}
    figures: list[Path] = []
    with watch_compiles() as compiles:
        for scenario in scenarios:
            runs[scenario.id] = []
            for law in laws:
                compiled_before = compiles.seconds
                run_ = rp.run_law(scenario, law, period, duration_s=args.duration, tolerance_m=tolerance,
                                  gains=gains[law], plant=plant, max_substep_s=args.max_substep,
                                  figure_bucket=args.decimate, progress_factory=factory)
                m = run_.metrics
                compile_s = compiles.seconds - compiled_before
                print(f"scenario {scenario.id} {law:<17} {m['n_samples']} samples in "
                      f"{max(0.0, run_.wall_time_s - compile_s):6.2f} s{compile_note(compile_s)}: "
                      f"mean|e| = {m['mean_abs_error_m']:.4g} m, "
                      f"t_conv = {rp._fmt(m['convergence_time_s'], '.4g')} s", flush=True)
                runs[scenario.id].append(run_)
    elapsed = time.perf_counter() - started
    simulations_s = max(0.0, sum(r.wall_time_s for rs in runs.values() for r in rs) - compiles.seconds)

    rows = rp.comparison_rows(runs, paper)
    notes = table_notes(runs, paper)
    print()
    print(rp.text_table(rows) + "".join(f"  {note}\n" for note in notes))
    claims = rp.claims_markdown(runs, paper)
    print(claims)
    args.out.mkdir(parents=True, exist_ok=True)
    command = " ".join(["ehs-ros", NAME, *(sys.argv[2:] if sys.argv[1:2] == [NAME] else [])])
    table_md = (f"# ehs-ros reproduce\n\nCommand: `{command}`  \nMachine: {machine_description()}  \n"
                f"Wall time of the runs: {elapsed:.1f} s (simulations {simulations_s:.1f} s, "
                f"compiling the kernels {compiles.seconds:.1f} s)\n\n"
                f"## Ours beside the paper's\n\n{rp.markdown_table(rows)}"
                + "".join(f"\n{_md_escape(note)}\n" for note in notes)
                + f"\n## Headline claims\n\n{claims}")
    # The results first (nothing computed is lost if a figure fails), then the figures.
    preflight.write_results(json_path, json.dumps(rp.reproduction_json(runs, paper), indent=2,
                                                  allow_nan=False) + "\n", "JSON results")
    preflight.write_results(args.out / "table.md", table_md, "table")
    preflight.write_results(args.out / "table.csv", rp.csv_table(rows), "CSV table")
    if not args.no_figures:
        from .. import figures as figs          # matplotlib only when drawing
        for scenario in scenarios:
            figures += figs.scenario_figures(scenario, runs[scenario.id], args.out, paper.get(scenario.id))
    html = args.out / "report.html"
    preflight.write_results(html, rp.html_report("ehs-ros reproduce", [
        rp.Section("Ours beside the paper's", rp.html_table(rows, rp.REPRODUCE_COLUMNS)
                   + "".join(f"<p>{html_escape(note)}</p>" for note in notes)),
        rp.Section("Figures", "".join(rp.html_figure(f) for f in figures))], subtitle=command), "HTML report")
    print(f"wrote {args.out / 'table.md'}, {json_path}, {html}"
          + (f" and {len(figures)} figures in {args.out}" if figures else ""))
    print(total_line(compiles.seconds, simulations=simulations_s))
    return 0
