#!/usr/bin/env python3
"""Accuracy of the plant's integrators (SimulationSettings.integrator) on the paper's metrics.

    .venv/bin/python bench/integrator_accuracy.py [--tau 1e-5] [--duration 20] [--ref-substeps 10]
                                                  [--laws levant,quasi_continuous,optimal_reaching,pid]
                                                  [--json out.json]

For both scenarios and each law (paper gains, derivative source ``ideal``, what ``reproduce``
runs), the reported metrics (ehs_ros.study.scoring.series_metrics: mean |e| over the paper's
window, RMS e, max |e|, the convergence time to 1e-4 m, sup |e| after convergence, var u,
TV(u)/s, RMS ë after convergence) of:

- the reference: RK4 with ``--ref-substeps`` substeps per control period;
- a check of the reference: RK4 with twice as many substeps;
- the candidates, one substep per period (the offline benchmark's setting): ``rk4`` (the
  default), ``rk3`` (Kutta) and ``rk2`` (Heun);

and, per candidate, each metric's relative deviation from the reference (the convergence
time's absolute one, in s), plus max |y - y_ref| and max |P1 - P1_ref| over the run. The
deviation of the default ``rk4`` is the yardstick: a sliding-mode loop follows a different,
equally valid trajectory after any change in the last bits (docs/lab/2026-12-15-speed-tables.md, the offline core), so a
candidate whose deviations are of the same size is as good as RK4 for these metrics.
Accuracy only: the numbers do not depend on the machine's load. Takes ~1 min.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ehs_ros.control import ControllerSettings  # noqa: E402
from ehs_ros.model import PlantParameters  # noqa: E402
from ehs_ros.simulator import SimulationSettings, simulate  # noqa: E402
from ehs_ros.study.running import run_metrics  # noqa: E402
from ehs_ros.study.scenarios import Scenario, load_scenarios  # noqa: E402
from ehs_ros.validation import check_period  # noqa: E402

METRICS = ("mean_abs_error_m", "rms_error_m", "max_abs_error_m", "convergence_time_s",
           "max_abs_error_after_convergence_m", "var_u", "u_total_variation_per_s",
           "rms_e_ddot_after_convergence_m_per_s2")
SHORT = {"mean_abs_error_m": "mean \\|e\\|", "rms_error_m": "RMS e", "max_abs_error_m": "max \\|e\\|",
         "convergence_time_s": "t_conv [s]", "max_abs_error_after_convergence_m": "sup \\|e\\| after conv.",
         "var_u": "var u", "u_total_variation_per_s": "TV(u)/s",
         "rms_e_ddot_after_convergence_m_per_s2": "RMS ë after conv."}
CANDIDATES = ("rk4", "rk3", "rk2")


def deviation(name: str, value: float | None, ref: float | None) -> str:
    if value is None or ref is None:
        return "same (none)" if value is None and ref is None else f"{value} vs {ref}"
    if name == "convergence_time_s":
        return f"{value - ref:+.1e} s" if value != ref else "0"
    if ref == 0.0:
        return "0" if value == 0.0 else f"{value:.2e} (ref 0)"
    return f"{(value - ref) / abs(ref):+.1e}"


def run(ctrl: ControllerSettings, plant: PlantParameters, scenario: Scenario, args: argparse.Namespace,
        integrator: str, substeps: int) -> tuple[dict, np.ndarray, np.ndarray]:
    """(metrics, y, P1) of one run with ``substeps`` steps of ``integrator`` per period."""
    settings = SimulationSettings(ctrl, plant=plant, duration_s=args.duration,
                                  max_substep_s=args.tau / substeps * (1 + 1e-9), integrator=integrator)
    assert settings.n_substeps == substeps, (settings.n_substeps, substeps)
    result = simulate(settings)
    return run_metrics(result, scenario, 1e-4), result.y.copy(), result.P1.copy()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tau", type=float, default=1e-5)
    parser.add_argument("--duration", type=float, default=20.0)
    parser.add_argument("--ref-substeps", type=int, default=10)
    parser.add_argument("--laws", default="levant,quasi_continuous,optimal_reaching,pid")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    period = check_period(args.tau)
    plant = PlantParameters.from_yaml("plant_table1.yaml")
    report: list[dict] = []
    print(f"tau = {args.tau:g} s, {args.duration:g} s, reference RK4 x{args.ref_substeps} substeps; "
          f"deviation of each metric from the reference (relative; t_conv absolute)\n")
    print("| scenario | law | metric | reference | RK4 x" + str(2 * args.ref_substeps) + " | "
          + " | ".join(f"{c} x1" for c in CANDIDATES) + " |")
    print("|---|---|---|---|---|" + "---|" * len(CANDIDATES))
    for sid, scenario in sorted(load_scenarios().items()):
        for law in args.laws.split(","):
            ctrl = ControllerSettings(law=law, period=period, derivative_source="ideal",
                                      reference=scenario.reference, activation_delay_s=scenario.activation_delay_s)

            ref, y_ref, p1_ref = run(ctrl, plant, scenario, args, "rk4", args.ref_substeps)
            rows = {f"rk4 x{2 * args.ref_substeps}": run(ctrl, plant, scenario, args, "rk4", 2 * args.ref_substeps)}
            rows.update({f"{c} x1": run(ctrl, plant, scenario, args, c, 1) for c in CANDIDATES})
            entry = {"scenario": sid, "law": law, "reference": {k: ref.get(k) for k in METRICS}, "runs": {}}
            for label, (m, y, p1) in rows.items():
                entry["runs"][label] = {"metrics": {k: m.get(k) for k in METRICS},
                                        "max_abs_dy_m": float(np.max(np.abs(y - y_ref))),
                                        "max_abs_dP1_Pa": float(np.max(np.abs(p1 - p1_ref)))}
            report.append(entry)
            for k in METRICS:
                r = ref.get(k)
                cells = [deviation(k, rows[label][0].get(k), r) for label in rows]
                shown = "never" if r is None else f"{r:.4g}"
                print(f"| {sid} | {law} | {SHORT[k]} | {shown} | " + " | ".join(cells) + " |")
            dy = [f"{entry['runs'][label]['max_abs_dy_m']:.1e} m" for label in rows]
            print(f"| {sid} | {law} | max \\|y - y_ref\\| | | " + " | ".join(dy) + " |")
            sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
