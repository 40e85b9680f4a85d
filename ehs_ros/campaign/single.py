"""Re-running one run of a campaign alone, with its full-rate record kept.

``ehs-ros campaign SPEC --only HASH`` (the command the report gives for a worst case that
``ehs-ros run`` cannot express) re-simulates that run in this process with
:func:`ehs_ros.simulator.simulate` (the same kernel as the campaign: the metrics equal the
campaign's row) and writes into its directory ``bag/`` (every sample as a bag of the ROS
loop's topics, :func:`ehs_ros.simulation_bag.write_simulation_bag`: ``ehs-ros evaluate`` and
``ehs_ros.runs.read_run`` read it like a recorded run), ``series.npz`` (every sample, columns
of :data:`ehs_ros.simulator.COLUMNS`), ``metrics.json`` (config + outcome) and ``run.png``.
"""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ConfigError
from ..reproduction import load_law_gains
from ..model import PlantParameters
from ..simulation_bag import write_simulation_bag
from ..simulator import COLUMNS, simulate
from .runner import run_config
from .spec import CampaignSpec, Run, build_settings


BAG_NAME = "bag"


def run_command(spec_path: str | Path, run: Run, nominal_plant_file: str = "plant_table1.yaml",
                out_dir: str | Path | None = None) -> str:
    """The one command that re-runs ``run`` alone and records it: ``ehs-ros run ...`` when its
    parameters are options of that command (nominal plant, the default gains, no extra output
    clamp, the default substep, a rate whose period is tau), else ``ehs-ros campaign --only``
    (with ``--out out_dir`` when given: the campaign's own --out, so the re-run lands beside its
    report, in ``<out_dir>/only-<hash>/``)."""
    c = run.config
    mappable = False
    try:
        nominal = PlantParameters.from_yaml(nominal_plant_file).as_dict()
        default_gains = load_law_gains([c["law"]])[c["law"]]
        rate = 1.0 / c["tau_s"]
        mappable = (c["plant"] == nominal and dict(c["gains"]) == default_gains and c["u_max_V"] is None
                    and c["max_substep_s"] == 1e-5 and round(1e9 / rate) == round(c["tau_s"] * 1e9))
    except (ConfigError, ZeroDivisionError):
        mappable = False
    if mappable:
        return " ".join(["ehs-ros", "run", "--law", c["law"], "--scenario", str(c["scenario"]),
                         "--duration", repr(c["duration_s"]), "--rate", repr(rate),
                         "--derivative-source", c["derivative_source"], "--tolerance", repr(c["tolerance_m"])])
    out = [] if out_dir is None else ["--out", shlex.quote(str(out_dir))]
    return " ".join(["ehs-ros", "campaign", shlex.quote(str(spec_path)), *out, "--only", run.hash])


def rerun_one(spec: CampaignSpec, run: Run, out_dir: Path) -> Path:
    """Re-simulate ``run`` keeping every sample (a bag, series.npz, metrics.json, run.png);
    returns the output directory. A bag left by an earlier re-run is replaced (``ehs-ros campaign
    --only`` refuses an existing directory without ``--force``)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = build_settings(run.config)
    result = simulate(settings, measurements=True)
    bag = out_dir / BAG_NAME
    if bag.exists():
        shutil.rmtree(bag)
    write_simulation_bag(bag, result, custom_data={"campaign.run_hash": run.hash,
                                                   "campaign.spec": str(spec.source)})
    np.savez_compressed(out_dir / "series.npz", columns=np.array(COLUMNS), data=result.data)
    outcome = run_config(run.config)
    (out_dir / "metrics.json").write_text(json.dumps({"hash": run.hash, "config": run.config,
                                                      "outcome": outcome}, indent=2) + "\n", encoding="utf-8")
    _figure(result, run, out_dir / "run.png")
    return out_dir


def _figure(result: Any, run: Run, path: Path) -> None:
    from matplotlib.figure import Figure
    fig = Figure(figsize=(9, 7), layout="constrained")
    axes = fig.subplots(3, 1, sharex=True)
    step = max(1, result.t.size // 20000)
    t = result.t[::step]
    axes[0].plot(t, result.y[::step], label="y")
    axes[0].plot(t, result.y_d[::step], "--", label="y_d")
    axes[0].set_ylabel("position [m]")
    axes[0].legend(loc="upper right")
    e = np.abs(result.e[::step])
    axes[1].semilogy(t, np.where(e > 0, e, np.nan))
    axes[1].set_ylabel("|e| [m]")
    axes[2].plot(t, result.u[::step], linewidth=0.5)
    axes[2].set_ylabel("u [V]")
    axes[2].set_xlabel("t [s]")
    c = run.config
    fig.suptitle(f"{run.hash}: {c['law']}, scenario {c['scenario']}, tau {c['tau_s']:g} s, "
                 f"{c['derivative_source']}")
    fig.savefig(path, dpi=100)
