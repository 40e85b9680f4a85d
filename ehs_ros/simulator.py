"""Offline sampled-data closed loop: the plant model, :func:`control_step`, zero-order hold.

At each sample k (t_k = k*tau) the plant is measured, the controller computes u_k, and the
plant is integrated over [t_k, t_k+1] with u_k held, by fixed-step RK4 substeps of at most
``max_substep_s``. The loop is compiled (numba, cached on disk); the ROS nodes call the same
kernels one sample at a time.

:func:`simulate_chain` runs a law on the uncertain triple integrator e''' = h + g*u
(exact zero-order-hold integration), the setting of the laws' theory and test oracles.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np

from .config import ConfigError
from .control import D_E, D_EDDOT, D_EDOT, D_YD, N_DIAG, ControllerSettings, control_step
from .differentiator import STATE_SIZE as RED_STATE_SIZE
from .laws import MEMORY_SIZE, get_law
from .model import N_MEASUREMENTS, PlantParameters, plant_advance, plant_measure, substeps_for

# Columns of the recorded time series.
COLUMNS = ("t", "y", "y_d", "e", "e_dot", "e_ddot", "u", "P1", "P2")
(K_T, K_Y, K_YD, K_E, K_EDOT, K_EDDOT, K_U, K_P1, K_P2) = range(len(COLUMNS))


# Not cache=True, as control_step (see there): a Dispatcher argument defeats numba's cache.
@nb.njit
def _closed_loop_chunk(law, law_p, memory, ctrl, ref, plant_p, red_state, x,
                       tau_ns, k_start, k_end, n_sub, decimate, out, row):
    """Run samples k_start..k_end-1; record every ``decimate``-th into out from ``row``."""
    meas = np.empty(N_MEASUREMENTS)
    diag = np.empty(N_DIAG)
    cache = np.empty(2)
    cache[0] = np.nan
    tau = tau_ns * 1e-9
    for k in range(k_start, k_end):
        t = float(k * tau_ns) * 1e-9
        plant_measure(t, x, plant_p, meas, cache)
        u = control_step(law, law_p, memory, t, meas, ref, plant_p, ctrl, red_state, tau, diag)
        if k % decimate == 0:
            out[row, K_T] = t
            out[row, K_Y] = x[0]
            out[row, K_YD] = diag[D_YD]
            out[row, K_E] = diag[D_E]
            out[row, K_EDOT] = diag[D_EDOT]
            out[row, K_EDDOT] = diag[D_EDDOT]
            out[row, K_U] = u
            out[row, K_P1] = x[2]
            out[row, K_P2] = x[3]
            row += 1
        plant_advance(t, float((k + 1) * tau_ns) * 1e-9, x, u, n_sub, plant_p, cache)
    return row


@dataclass(frozen=True)
class SimulationSettings:
    """One closed-loop run: controller settings, plant parameters and the horizon."""

    controller: ControllerSettings
    plant: PlantParameters = field(default_factory=PlantParameters)
    duration_s: float = 20.0
    max_substep_s: float = 1e-5
    decimate: int = 1                      # record every n-th sample

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ConfigError(f"duration_s={self.duration_s!r}: must be > 0 s")
        if not (isinstance(self.decimate, int) and self.decimate >= 1):
            raise ConfigError(f"decimate={self.decimate!r}: must be an integer >= 1")
        substeps_for(self.controller.tau_s, self.max_substep_s)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration_s / self.controller.tau_s))

    @property
    def n_substeps(self) -> int:
        return substeps_for(self.controller.tau_s, self.max_substep_s)


@dataclass
class SimulationResult:
    """Time series of a run (SI units) and how it was made."""

    settings: SimulationSettings
    data: np.ndarray                       # (n, len(COLUMNS))
    wall_time_s: float = 0.0

    def column(self, name: str) -> np.ndarray:
        return self.data[:, COLUMNS.index(name)]

    @property
    def t(self) -> np.ndarray: return self.data[:, K_T]
    @property
    def y(self) -> np.ndarray: return self.data[:, K_Y]
    @property
    def y_d(self) -> np.ndarray: return self.data[:, K_YD]
    @property
    def e(self) -> np.ndarray: return self.data[:, K_E]
    @property
    def e_dot(self) -> np.ndarray: return self.data[:, K_EDOT]
    @property
    def e_ddot(self) -> np.ndarray: return self.data[:, K_EDDOT]
    @property
    def u(self) -> np.ndarray: return self.data[:, K_U]
    @property
    def P1(self) -> np.ndarray: return self.data[:, K_P1]
    @property
    def P2(self) -> np.ndarray: return self.data[:, K_P2]

    def as_dict(self) -> dict[str, np.ndarray]:
        return {name: self.data[:, i] for i, name in enumerate(COLUMNS)}


def simulate(settings: SimulationSettings, progress: Any = None, chunks: int = 1) -> SimulationResult:
    """Run the closed loop. ``progress``: an object with ``update(n_samples)`` (e.g. tqdm),
    called after each of ``chunks`` pieces of the horizon."""
    ctrl_settings = settings.controller
    law = get_law(ctrl_settings.law)
    n_steps = settings.n_steps
    n_rec = (n_steps + settings.decimate - 1) // settings.decimate
    out = np.empty((n_rec, len(COLUMNS)))
    x = settings.plant.initial_state()
    memory = np.zeros(MEMORY_SIZE)
    red_state = np.zeros(RED_STATE_SIZE)
    args = (law.kernel, ctrl_settings.packed_law(), memory, ctrl_settings.packed_ctrl(),
            ctrl_settings.reference.packed(), settings.plant.packed(), red_state, x,
            ctrl_settings.tau_ns)
    bounds = np.linspace(0, n_steps, max(1, chunks) + 1).round().astype(np.int64)
    row = 0
    start = time.perf_counter()
    for k0, k1 in zip(bounds[:-1], bounds[1:]):
        row = _closed_loop_chunk(*args, int(k0), int(k1), settings.n_substeps, settings.decimate, out, row)
        if progress is not None:
            progress.update(int(k1 - k0))
    wall = time.perf_counter() - start
    return SimulationResult(settings=settings, data=out[:row], wall_time_s=wall)


def simulate_in_pieces(settings: SimulationSettings, piece_samples: int = 32768):
    """Run the closed loop of :func:`simulate` (the same compiled kernel, the same samples bit
    for bit) and yield its record ``piece_samples`` rows at a time, as arrays of shape
    (n, len(COLUMNS)) that are VIEWS of one reused buffer: consume each before asking for the
    next. Memory stays flat however long the run (for metrics computed in pieces, e.g.
    :class:`ehs_ros.metrics.RunningSummary`)."""
    if not (isinstance(piece_samples, int) and piece_samples >= 1):
        raise ConfigError(f"piece_samples={piece_samples!r}: must be an integer >= 1")
    ctrl_settings = settings.controller
    law = get_law(ctrl_settings.law)
    n_steps = settings.n_steps
    decimate = settings.decimate
    out = np.empty((piece_samples, len(COLUMNS)))
    x = settings.plant.initial_state()
    memory = np.zeros(MEMORY_SIZE)
    red_state = np.zeros(RED_STATE_SIZE)
    args = (law.kernel, ctrl_settings.packed_law(), memory, ctrl_settings.packed_ctrl(),
            ctrl_settings.reference.packed(), settings.plant.packed(), red_state, x,
            ctrl_settings.tau_ns)
    step = piece_samples * decimate
    for k0 in range(0, n_steps, step):
        k1 = min(n_steps, k0 + step)
        rows = _closed_loop_chunk(*args, k0, k1, settings.n_substeps, decimate, out, 0)
        yield out[:rows]


def warm_up(law_names: list[str] | None = None) -> None:
    """Compile (or load from the on-disk cache) the loop for the given laws."""
    from .laws import law_names as all_laws
    for name in law_names or all_laws():
        simulate(SimulationSettings(ControllerSettings(law=name, tau_s=1e-3), duration_s=2e-3))


# ============================================================= uncertain triple integrator
@nb.njit          # not cache=True: takes the law's Dispatcher (see _closed_loop_chunk)
def _chain_loop(law, law_p, memory, e0, tau, n_steps, h_amp, h_w, g_mid, g_amp, g_w, out):
    e = e0[0]
    ed = e0[1]
    edd = e0[2]
    for k in range(n_steps):
        t = k * tau
        u = law(e, ed, edd, law_p, memory, tau)
        out[k, 0] = t
        out[k, 1] = e
        out[k, 2] = ed
        out[k, 3] = edd
        out[k, 4] = u
        j = h_amp * math.sin(h_w * t) + (g_mid + g_amp * math.sin(g_w * t)) * u
        e += tau * ed + tau * tau / 2.0 * edd + tau ** 3 / 6.0 * j
        ed += tau * edd + tau * tau / 2.0 * j
        edd += tau * j


CHAIN_COLUMNS = ("t", "e", "e_dot", "e_ddot", "u")


def simulate_chain(law: str, gains: dict | None, e0: tuple[float, float, float], tau_s: float,
                   duration_s: float, h_amplitude: float = 0.0, h_frequency: float = 0.0,
                   g_mid: float | None = None, g_amplitude: float = 0.0, g_frequency: float = 0.0) -> np.ndarray:
    """Law on e''' = h(t) + g(t)*u with h = h_amplitude*sin(h_frequency*t) [m/s^3] and
    g = g_mid + g_amplitude*sin(g_frequency*t) [m/(s^3 V)], both held over each sample
    (exact ZOH integration). Default g_mid: alpha_r/alpha for optimal_reaching (the nominal
    chain of the test oracles), else 1. Returns rows of CHAIN_COLUMNS."""
    spec = get_law(law)
    resolved = spec.resolve(gains)
    if g_mid is None:
        g_mid = ((resolved["alpha"] * resolved["Km"] - resolved["C"]) / resolved["alpha"]
                 if law == "optimal_reaching" else 1.0)
    n = int(round(duration_s / tau_s))
    out = np.empty((n, len(CHAIN_COLUMNS)))
    _chain_loop(spec.kernel, spec.pack(resolved), np.zeros(MEMORY_SIZE), np.asarray(e0, dtype=float),
                float(tau_s), n, float(h_amplitude), float(h_frequency), float(g_mid), float(g_amplitude),
                float(g_frequency), out)
    return out
