"""``ehs-ros sweep``: steady-state accuracy of each law against the control period tau."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .. import reproduction as rp
from .. import preflight
from ..config import ConfigError
from ..model import PlantParameters
from ..kernel_cache import watch_compiles
from ._timing import compile_note, total_line
from .reproduce import machine_description

NAME = "sweep"
HELP = "sweep the control period: tracking accuracy against tau"
DESCRIPTION = ("Accuracy against the control period: steady-state sup|e| and mean|e| per law and tau, fitted "
               "log-log slopes, and the optimal-reaching law on its nominal triple integrator (theory: slope 3).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--taus", default=",".join(f"{t:g}" for t in rp.DEFAULT_SWEEP_TAUS_S),
                        help="comma list of control periods [s] (default 1e-6,2e-6,5e-6,...,1e-3)")
    parser.add_argument("--scenario", default="1", help="scenario id from scenarios.yaml (default 1)")
    parser.add_argument("--laws", default=",".join(rp.DEFAULT_LAWS), help="comma list of laws")
    parser.add_argument("--duration", type=float, default=rp.DEFAULT_SWEEP_DURATION_S,
                        help=f"simulated time per run [s] (default {rp.DEFAULT_SWEEP_DURATION_S:g})")
    parser.add_argument("--window-start", type=float, default=rp.DEFAULT_SWEEP_WINDOW_START_S,
                        help="steady state = t >= this [s] (default "
                             f"{rp.DEFAULT_SWEEP_WINDOW_START_S:g})")
    parser.add_argument("--fit-max-error", type=float, default=rp.DEFAULT_FIT_MAX_ERROR_M,
                        help="fit the slope only on points with sup|e| <= this [m] (default "
                             f"{rp.DEFAULT_FIT_MAX_ERROR_M:g}; 0 = all points)")
    parser.add_argument("--max-substep", type=float, default=rp.DEFAULT_MAX_SUBSTEP_S,
                        help=f"largest RK4 substep of the plant [s] (default {rp.DEFAULT_MAX_SUBSTEP_S:g})")
    parser.add_argument("--no-chain", action="store_true", help="skip the nominal-chain sweep")
    parser.add_argument("--out", type=Path, default=Path("out/sweep"), help="output directory (default out/sweep)")
    parser.add_argument("--json", type=Path, default=None, help="JSON results path (default <out>/sweep.json)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figure")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    preflight.add_force_argument(parser)


def run(args: argparse.Namespace) -> int:
    scenario = rp.select_scenario(args.scenario, rp.load_scenarios())
    laws = rp.parse_laws(args.laws)
    periods = rp.parse_taus(args.taus)
    taus = [p.tau_s for p in periods]
    rp.check_sweep_window(args.duration, args.window_start, scenario.activation_delay_s)
    if not args.fit_max_error >= 0.0:
        raise ConfigError(f"--fit-max-error={args.fit_max_error!r} m: must be >= 0 (0 = fit all points)")
    fit_max = args.fit_max_error or None
    if max(taus) > args.duration:
        raise ConfigError(f"--taus: tau={max(taus)!r} s exceeds the duration {args.duration!r} s")
    substeps = [preflight.check_substeps_per_period(t, args.max_substep) for t in taus]
    preflight.check_window_has_samples(args.window_start, args.duration, max(taus),
                                       f"--window-start={args.window_start:g} s")
    steps = [int(round(args.duration / t)) for t in taus]
    preflight.check_work(sum(n * k for n, k in zip(steps, substeps)) * len(laws),
                         f"{len(taus)} periods x {len(laws)} law(s), {args.duration:g} s each "
                         f"(smallest tau {min(taus):g} s)", largest_run_samples=max(steps))
    plant = PlantParameters.from_yaml()
    gains = rp.load_law_gains(laws)
    paper = rp.load_paper_results().get(scenario.id)
    preflight.output_dir(args.out, "--out", files=("report.html",), force=args.force)
    for name in ("table.md", "sweep.png"):
        preflight.output_file(args.out / name, "--out", force=args.force)
    json_path = preflight.output_file(args.json or args.out / "sweep.json", "--json", force=args.force)

    total = sum(int(round(args.duration / t)) for t in taus) * len(laws)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=total, desc="sweep", unit="sample", unit_scale=True, leave=False, disable=None,
                   file=sys.stderr)
    started = time.perf_counter()
    sweeps = []
    with watch_compiles() as compiles:
        try:
            for law in laws:
                t0, compiled_before = time.perf_counter(), compiles.seconds
                sweep = rp.sweep_law(scenario, law, periods, duration_s=args.duration,
                                     window_start_s=args.window_start, gains=gains[law], plant=plant,
                                     max_substep_s=args.max_substep, fit_max_error_m=fit_max,
                                     on_run=bar.update if bar is not None else None)
                slope = "—" if sweep.fit is None else f"{sweep.fit.slope:.2f}"
                compile_s = compiles.seconds - compiled_before
                print(f"{law:<17} {len(taus)} periods in {time.perf_counter() - t0 - compile_s:6.1f} s"
                      f"{compile_note(compile_s)}: slope {slope}", flush=True)
                sweeps.append(sweep)
        finally:
            if bar is not None:
                bar.close()
        chain = None
        if not args.no_chain:
            chain = rp.sweep_chain(periods, gains=rp.load_law_gains(["optimal_reaching"])["optimal_reaching"])
            print(f"{'OR nominal chain':<17} slope {'—' if chain.fit is None else f'{chain.fit.slope:.2f}'}")
    elapsed = time.perf_counter() - started

    table = rp.sweep_markdown(sweeps + ([chain] if chain else []))
    print()
    print(table)
    command = " ".join(["ehs-ros", NAME, *(sys.argv[2:] if sys.argv[1:2] == [NAME] else [])])
    payload = rp.finite_or_none({
        "scenario": scenario.id, "duration_s": args.duration, "window_start_s": args.window_start,
        "fit_max_error_m": fit_max, "taus_s": taus, "max_substep_s": args.max_substep,
        "laws": {s.law: s.as_dict() for s in sweeps},
        "nominal_chain": None if chain is None else chain.as_dict(),
        "wall_time_s": elapsed, "machine": machine_description()})
    # The results first (nothing computed is lost if the figure fails), then the figure.
    preflight.write_results(json_path, json.dumps(payload, indent=2, allow_nan=False) + "\n",
                            "JSON results")
    preflight.write_results(
        args.out / "table.md",
        f"# ehs-ros sweep\n\nCommand: `{command}`  \nMachine: {machine_description()}  \n"
        f"Scenario {scenario.id}, {args.duration:g} s per run, steady state t >= {args.window_start:g} s; "
        f"wall time of the runs {elapsed:.1f} s (compiling the kernels {compiles.seconds:.1f} s)\n\n{table}",
        "table")
    figure = None
    if not args.no_figures:
        from .. import figures as figs
        figure = figs.sweep_figure(sweeps, args.out / "sweep.png", chain=chain,
                                   paper_mean_m=dict(paper.mean_abs_error_m) if paper else None)
    html = args.out / "report.html"
    preflight.write_results(html, rp.html_report("ehs-ros sweep", [
        rp.Section("Accuracy against the control period", rp.markdown_block(table)),
        *([rp.Section("Figure", rp.html_figure(figure))] if figure else [])], subtitle=command), "HTML report")
    print(f"wrote {args.out / 'table.md'}, {json_path}, {html}" + (f", {figure}" if figure else ""))
    print(total_line(compiles.seconds, runs=elapsed - compiles.seconds))
    return 0
