"""``ehs-ros evaluate``: what another law (or other gains) would have done with a recorded run —
open loop on the recorded measurements, and closed loop on the simulated plant from the bag's
initial state with the bag's settings, compared with the recording."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from .. import preflight, topics
from ..config import ConfigError
from ..errors import RunError
from ..metrics import DEFAULT_CONVERGENCE_TOLERANCE_M

NAME = "evaluate"
HELP = "try another law or gains on a recorded run"
DESCRIPTION = ("Run another law (or other gains) on a recorded run: open loop on its measurements beside the "
               "recorded commands, and closed loop on the simulated plant with the bag's settings, compared with "
               "the recording (report.html).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bag", type=Path, metavar="BAG", help="a recorded run (rosbag2 directory or storage file)")
    parser.add_argument("--law", required=True, help="the law to evaluate (a registered law name)")
    parser.add_argument("--gains", default=None,
                        help="gains as name=value pairs, comma separated (default: the recorded gains for the "
                             "recorded law, else msgs_config/controllers.yaml); given names override")
    parser.add_argument("--namespace", default=None, help="topic prefix of the loop's topics (default: found)")
    parser.add_argument("--out", type=Path, default=Path("out/evaluate"),
                        help="output directory (report.html, table.md/.csv, evaluate.json, figures)")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_CONVERGENCE_TOLERANCE_M,
                        help=f"convergence tolerance on |e| [m] (default {DEFAULT_CONVERGENCE_TOLERANCE_M:g})")
    parser.add_argument("--open-loop-only", action="store_true", help="skip the closed-loop simulation")
    parser.add_argument("--no-figures", action="store_true", help="skip the figures")
    preflight.add_force_argument(parser)


def parse_gains(text: str | None) -> dict[str, float]:
    """'alpha=100,Km=1000' -> {'alpha': 100.0, 'Km': 1000.0} (the law checks names and values)."""
    gains: dict[str, float] = {}
    if not text:
        return gains
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ConfigError(f"--gains item {item!r}: must be name=value")
        try:
            gains[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"--gains {name.strip()}={value!r}: not a number") from None
    return gains


def run(args: argparse.Namespace) -> int:
    from .. import figures as figs
    from ..laws import get_law
    from ..runs import RunReadError, read_run, safety_event_text
    from ..study import comparison as cmp
    from ..study import evaluation as ev
    from ..study.report import Section, html_figure, html_mapping, paragraph, write_json
    from ..study.scenarios import check_tolerance, load_law_gains, load_paper_results, load_scenarios

    tolerance = check_tolerance(args.tolerance)
    spec = get_law(args.law)
    overrides = parse_gains(args.gains)
    if args.namespace is not None:
        args.namespace = topics.check_namespace(args.namespace, "--namespace")
    preflight.output_dir(args.out, "--out", files=(*cmp.OUTPUT_FILES, "evaluate.json"), force=args.force)
    started = time.perf_counter()
    try:
        recorded_run = read_run(args.bag, namespace=args.namespace, progress=None)
    except RunReadError as exc:           # the bag given cannot serve: fix the command line, exit 2
        raise ConfigError(str(exc)) from None
    recorded = ev.recorded_controller_settings(recorded_run)
    base = dict(recorded.gains) if args.law == recorded.law else load_law_gains([args.law])[args.law]
    gains = spec.resolve({**base, **overrides})
    new = recorded.with_changes(law=args.law, gains=gains)
    new_label = f"{args.law} {', '.join(f'{k}={v:g}' for k, v in sorted(new.gains.items()))}"
    rec_label = f"{recorded.law} (recorded)"
    scenarios = load_scenarios()
    try:                                  # before any work: a bag that is no run is refused first
        rec_series = cmp.from_recorded(recorded_run, scenarios, label=rec_label)
    except cmp.NotComparable as exc:
        raise cmp.NotComparable(f"{args.bag}: {exc}") from None

    controller_plant, controller_plant_source = ev.recorded_controller_plant(recorded_run)
    ol = ev.open_loop(recorded_run, new, controller_plant)
    summary = ol.summary()
    same = args.law == recorded.law and dict(new.gains) == dict(recorded.gains)
    print(f"open loop: {new_label} on {summary['samples']} recorded samples of {args.bag}")
    print(f"  commands identical to the recorded ones: {summary['identical_commands']} of {summary['samples']}"
          f"{' (bit for bit)' if summary['bit_identical'] else ''}; max |Δu| = {summary['max_abs_u_diff_V']:.4g} V")
    if summary["gaps_in_recorded_samples"]:
        print(f"  note: the bag misses samples in {summary['gaps_in_recorded_samples']} place(s); a law with memory "
              "or the differentiator drifts from the recording there")
    runs = [rec_series]
    sim_plant_source = None
    if not args.open_loop_only:
        plant, sim_plant_source = ev.recorded_plant(recorded_run)
        result = ev.closed_loop(recorded_run, new, plant)
        runs.append(cmp.from_simulation(result, f"{new_label} (sim)", rec_series.scenario,
                                        {"plant": sim_plant_source}))
        print(f"closed loop: {new_label} on the simulated plant ({sim_plant_source}), "
              f"{result.t.size} samples in {result.wall_time_s:.2f} s")
    cut = recorded_run.valve_neutral_events()
    if cut:
        first = cut[0].get("t_s")
        until = f" before t = {first:.6g} s" if isinstance(first, (int, float)) else " before the first of them"
        print(f"  note: the recording was cut by the plant's safety supervisor: "
              f"{'; '.join(safety_event_text(e) for e in cut)}. The recorded run is not a complete run of "
              f"{recorded.law}; the simulated closed loop has no supervisor, so the two compare only{until}")
    comparison = cmp.compare(runs, load_paper_results(), [], tolerance)

    sections = []
    ol_rows = {"law evaluated": new_label, "recorded law": f"{recorded.law} {dict(recorded.gains)}",
               "same law and gains as recorded": same, **summary,
               "controller's plant model": controller_plant_source}
    try:                                  # a full disk or a vanished --out: one line, exit 1
        body = html_mapping(ol_rows)
        if not args.no_figures and ol.t.size:
            png = figs.open_loop_figure(ol.t, ol.u_recorded, ol.u_new, args.out / "open_loop_u.png", rec_label,
                                        new_label)
            body += html_figure(png, "Open loop: recorded command and the evaluated law's, sample by sample")
        body += paragraph("Open loop: the law runs on the recorded measurements (y, ẏ, force, pressures) with the "
                          "recorded time base; the plant does not react to its commands.")
        sections.append(Section("Open loop on the recorded measurements", body))
        command = " ".join(["ehs-ros", NAME, *(sys.argv[2:] if sys.argv[1:2] == [NAME] else [])])
        paths = cmp.write_outputs(comparison, args.out, f"ehs-ros evaluate: {new_label} on {args.bag.name}",
                                  figures=not args.no_figures, command=command, extra_sections=sections)
        payload: dict[str, Any] = {"bag": str(args.bag), "law": args.law, "gains": dict(new.gains),
                                   "open_loop": {**summary, "same_law_and_gains_as_recorded": same},
                                   "recorded_safety_events": recorded_run.safety_events,
                                   "cut_by_safety_supervisor": cut,
                                   "missed_ticks": recorded_run.missed_ticks,
                                   "closed_loop": None if args.open_loop_only else comparison.as_json()}
        write_json(args.out / "evaluate.json", payload)
    except OSError as exc:
        raise RunError(f"--out {args.out}: cannot write the results: {exc.strerror or exc}"
                       f"{f' ({exc.filename})' if exc.filename else ''}") from None
    print(cmp.print_summary(comparison))
    print(f"wrote {paths['html']}, {args.out / 'evaluate.json'} in {time.perf_counter() - started:.2f} s")
    return 0
