"""What a campaign worker does with one run: the compiled closed loop, metrics in pieces.

:func:`run_config` builds the simulator settings from a run's JSON configuration, runs the
compiled loop of :func:`ehs_ros.simulator.simulate_in_pieces` (the same kernel as
``simulate``, bit for bit) and feeds each piece to :class:`ehs_ros.metrics.RunningSummary`
(the core's metrics, one implementation) plus the campaign's own outcomes: max |u|, the
number of samples at a stroke end, non-finite states. No full-rate series is kept: memory
stays flat whatever the duration. Everything here is deterministic: the same configuration
gives the same outcome bit for bit on any worker.
"""

from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path
from typing import Any
from collections.abc import Mapping, Sequence

import numpy as np

from ..config import ConfigError
from ..metrics import RunningSummary
from ..simulator import K_E, K_EDDOT, K_T, K_U, K_Y, simulate_in_pieces

PIECE_SAMPLES = 32768
METRIC_NAMES = ("mean_abs_error_m", "rms_error_m", "max_abs_error_m", "convergence_time_s",
                "convergence_after_activation_s", "max_abs_error_after_convergence_m", "var_u",
                "u_total_variation_per_s", "rms_e_ddot_after_convergence_m_per_s2", "max_abs_error_steady_m",
                "max_abs_u_V", "end_stop_samples")
# The core's sources: a change in any of them changes the cache key of every run.
_CORE_FILES = ("model.py", "control.py", "simulator.py", "metrics.py", "differentiator.py",
               "campaign/runner.py", "laws")


def core_fingerprint() -> str:
    """sha256 over the source of the model, laws, controller, simulator, metrics and this runner."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for name in _CORE_FILES:
        path = root / name
        files = sorted(path.glob("*.py")) if path.is_dir() else [path]
        for f in files:
            h.update(f.relative_to(root).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def run_config(config: Mapping[str, Any], piece_samples: int = PIECE_SAMPLES) -> dict[str, Any]:
    """The outcome of one run: the metrics (None where undefined) and ``error`` (None if it ran)."""
    from .spec import build_settings

    try:
        settings = build_settings(config)
    except ConfigError as exc:
        return {"error": str(exc)}
    plant = settings.plant
    summary = RunningSummary(window_start_s=config["window_start_s"], tolerance_m=config["tolerance_m"],
                             tau_s=config["tau_s"], activation_s=config["activation_delay_s"])
    steady_from = config["steady_state_from_s"]
    max_steady = -math.inf
    max_u = 0.0
    end_stop = 0
    finite = True
    for piece in simulate_in_pieces(settings, piece_samples):
        summary.add(piece[:, K_T], piece[:, K_E], piece[:, K_U], piece[:, K_EDDOT])
        u = piece[:, K_U]
        y = piece[:, K_Y]
        max_u = max(max_u, float(np.max(np.abs(u))))
        if piece[0, K_T] >= steady_from:
            max_steady = max(max_steady, float(np.max(np.abs(piece[:, K_E]))))
        else:
            steady = piece[:, K_T] >= steady_from
            if steady.any():
                max_steady = max(max_steady, float(np.max(np.abs(piece[steady, K_E]))))
        end_stop += int(np.count_nonzero((y <= plant.stroke_min_m) | (y >= plant.stroke_max_m)))
        if not (np.isfinite(u).all() and np.isfinite(y).all() and np.isfinite(piece[:, K_E]).all()):
            finite = False
            break
    out = summary.result()
    t_conv = out["convergence_time_s"]
    row = {k: out.get(k) for k in METRIC_NAMES if k in out}
    row["convergence_after_activation_s"] = None if t_conv is None else t_conv - config["activation_delay_s"]
    row["max_abs_error_steady_m"] = finite_or_none(max_steady)
    row["max_abs_u_V"] = max_u
    row["end_stop_samples"] = end_stop
    row["error"] = None if finite else "non-finite state or output"
    return {k: row.get(k) for k in (*METRIC_NAMES, "error")}


def run_batch(items: Sequence[tuple[str, Mapping[str, Any]]]) -> list[tuple[str, dict[str, Any], dict[str, float]]]:
    """The task a worker runs: [(hash, config)] -> [(hash, outcome, {wall_s, cpu_s})]; the
    timings are the worker's (wall and process CPU time of the run), kept out of the outcome."""
    results = []
    for key, config in items:
        start = time.perf_counter()
        cpu = time.process_time()
        outcome = run_config(config)
        results.append((key, outcome, {"wall_s": time.perf_counter() - start, "cpu_s": time.process_time() - cpu}))
    return results


def warm_up(laws: Sequence[str]) -> int:
    """Compile (once per process) the closed loop for ``laws``; returns the process id."""
    import os

    from ..simulator import warm_up as simulator_warm_up
    simulator_warm_up(list(laws))
    return os.getpid()


def finite_or_none(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
