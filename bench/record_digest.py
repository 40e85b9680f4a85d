#!/usr/bin/env python3
"""Bit-identity check of the offline core: SHA-256 of every record, measurement and metric of a
fixed set of runs, to compare two versions of the kernels.

    .venv/bin/python bench/record_digest.py --save before.json      # on the code before
    .venv/bin/python bench/record_digest.py --compare before.json   # on the code after

The runs: scenarios 1 and 2 x the four laws x the ``ideal`` source at tau = 1e-5 s (3 s) and
1e-3 s (20 s, 100 RK4 substeps a period), the ``model`` and ``differentiator`` sources at
1e-4 s (5 s, 10 substeps), and a plant with a d2 disturbance, a load force and given initial
pressures (tau 1e-5 s, 2 s), and bench_offline.py's 20 s scenario-1 run. Each run digests
``simulate(measurements=True)``'s record and measurements and the metrics of
``simulate_metrics`` (result and extras, as JSON). Exit 1 when ``--compare`` finds a
difference. A check of the code, not a benchmark or a test; it takes
about a minute.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from ehs_ros.control import ControllerSettings  # noqa: E402
from ehs_ros.laws import law_names  # noqa: E402
from ehs_ros.model import PlantParameters  # noqa: E402
from ehs_ros.simulator import SimulationSettings, simulate, simulate_metrics  # noqa: E402
from ehs_ros.study.scenarios import load_scenarios  # noqa: E402
from ehs_ros.validation import check_period  # noqa: E402


def cases() -> list[tuple[str, SimulationSettings]]:
    scenarios = load_scenarios()
    table1 = PlantParameters.from_yaml("plant_table1.yaml")
    disturbed = table1.replace(d2_amplitude_N_per_s=2.0e5, d2_frequency_rad_per_s=7.0, load_force_N=1500.0,
                               P1_0_Pa=6.0e6, P2_0_Pa=8.5e6)
    out = []
    for sid in ("1", "2"):
        sc = scenarios[sid]
        for law in law_names():
            for source, tau, duration in (("ideal", 1e-5, 3.0), ("ideal", 1e-3, 20.0), ("model", 1e-4, 5.0),
                                          ("differentiator", 1e-4, 5.0)):
                ctrl = ControllerSettings(law=law, period=check_period(tau), derivative_source=source,
                                          reference=sc.reference, activation_delay_s=sc.activation_delay_s)
                out.append((f"s{sid}-{law}-{source}-{tau:g}",
                            SimulationSettings(ctrl, plant=table1, duration_s=duration, max_substep_s=1e-5)))
        for law in law_names():
            ctrl = ControllerSettings(law=law, period=check_period(1e-5), reference=sc.reference,
                                      activation_delay_s=sc.activation_delay_s)
            out.append((f"s{sid}-{law}-d2-load", SimulationSettings(ctrl, plant=disturbed, duration_s=2.0)))
    sc = scenarios["1"]                     # bench_offline's run: 2,000,000 steps at 1e-5 s
    ctrl = ControllerSettings(law="optimal_reaching", period=check_period(1e-5), reference=sc.reference,
                              activation_delay_s=sc.activation_delay_s)
    out.append(("s1-optimal_reaching-ideal-1e-05-20s", SimulationSettings(ctrl, plant=table1, duration_s=20.0)))
    return out


def digest(settings: SimulationSettings) -> dict[str, str]:
    result = simulate(settings, measurements=True)
    summary = simulate_metrics(settings, window_start_s=0.05, steady_from_s=0.5)
    metrics = json.dumps({"result": summary.result(), "extras": summary.extras()}, sort_keys=True, default=repr)
    return {"record": hashlib.sha256(result.data.tobytes()).hexdigest(),
            "measurements": hashlib.sha256(result.measurements.tobytes()).hexdigest(),
            "metrics": hashlib.sha256(metrics.encode()).hexdigest()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", type=Path, help="write the digests to this JSON file")
    group.add_argument("--compare", type=Path, help="compare with the digests in this JSON file")
    args = parser.parse_args(argv)
    digests = {name: digest(settings) for name, settings in cases()}
    if args.save:
        args.save.write_text(json.dumps(digests, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        print(f"{len(digests)} runs digested into {args.save}")
        return 0
    before = json.loads(args.compare.read_text(encoding="utf-8"))
    differ = [f"{name}: {part}" for name in sorted(set(before) | set(digests))
              for part in ("record", "measurements", "metrics")
              if before.get(name, {}).get(part) != digests.get(name, {}).get(part)]
    for line in differ:
        print(f"DIFFERS {line}")
    print(f"{len(digests)} runs x 3 digests compared with {args.compare}: "
          f"{'all equal bit for bit' if not differ else f'{len(differ)} differ'}")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
