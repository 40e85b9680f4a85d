"""Offline sampled-data closed loop: the plant model, :func:`control_step`, zero-order hold.

At each sample k (t_k = k*tau) the plant is measured, the controller computes u_k, and the
plant is integrated over [t_k, t_k+1] with u_k held, by fixed-step RK4 substeps of at most
``max_substep_s``. The loop is compiled (numba, cached on disk); the ROS nodes call the same
kernels one sample at a time.

:func:`simulate_chain` runs a law on the uncertain triple integrator e''' = h + g*u
(exact zero-order-hold integration), the setting of the laws' theory and test oracles.
"""

from __future__ import annotations

import ctypes
import math
import mmap
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numba as nb
import numpy as np

from .config import ConfigError
from .control import ControllerSettings, control_c, ctrl_constants, reference_constants
from .differentiator import STATE_SIZE as RED_STATE_SIZE
from .laws import MEMORY_SIZE, get_law
from .law_loop import law_loop
from .metrics import DEFAULT_CONVERGENCE_TOLERANCE_M, RunningSummary, accumulate_sample
from .model import INTEGRATORS, PlantParameters, advance_state, d1_at, net_force_c, plant_constants, substeps_for
from .validation import check_choice, check_int, check_number

# Columns of the recorded time series.
COLUMNS = ("t", "y", "y_d", "e", "e_dot", "e_ddot", "u", "P1", "P2")
(K_T, K_Y, K_YD, K_E, K_EDOT, K_EDDOT, K_U, K_P1, K_P2) = range(len(COLUMNS))
# Columns of the optional measurement record (simulate(measurements=True)): what the plant
# publishes beyond the series above, the true velocity and the net force on the mass.
MEAS_COLUMNS = ("y_dot", "F_net")
MEAS_Y_DOT, MEAS_F_NET = range(len(MEAS_COLUMNS))


# Not cache=True, as control_step (see there): a Dispatcher argument defeats numba's cache.
# The simulate* functions run it through ehs_ros.law_loop, which inlines it into one wrapper
# per law that numba does cache on disk.
# numba compiles one specialization per law (the law is a compile-time constant of the
# Dispatcher type: a direct call, no dispatch per step). The state lives in registers; the
# scalar kernels are those behind plant_advance / plant_measure / control_step (what the ROS
# nodes call), so a lockstep run gives the same bits. nogil: threads of one process (a Dask
# worker with --nthreads > 1) run loops in parallel on one compiled kernel.
@nb.njit(_nrt=False, nogil=True, error_model="numpy")
def _closed_loop_chunk(law, law_p, memory, ctrl, ref, plant_p, red_state, x, integrator,
                       tau_ns, k_start, k_end, n_sub, decimate, out, meas_out, row, acc, metric_p):
    """Run samples k_start..k_end-1; record every ``decimate``-th into out from ``row`` (out
    None: no record; meas_out, None or rows like out: the measured y_dot and F_net), and add
    every sample to the metrics accumulator ``acc`` (None: no metrics; metric_p = (window_start,
    tolerance, activation, steady_from, stroke_min, stroke_max), see
    ehs_ros.metrics.accumulate_sample). numba compiles the combinations
    used, each without the branches of the other (``is None`` is resolved at compile time)."""
    c = plant_constants(plant_p)
    rc = reference_constants(ref)
    cc = ctrl_constants(ctrl)
    tau = tau_ns * 1e-9
    y = x[0]
    v = x[1]
    p1 = x[2]
    p2 = x[3]
    t = float(k_start * tau_ns) * 1e-9
    d1 = d1_at(t, c)
    phase = k_start % decimate          # k % decimate, counted instead of divided
    for k in range(k_start, k_end):
        fnet = net_force_c(d1, v, p1, p2, c)
        u, e, e_dot, e_ddot, yd = control_c(law, law_p, memory, t, y, v, p1, p2, fnet, rc, c, cc,
                                            red_state, tau)
        if out is not None:
            if phase == 0:
                out[row, K_T] = t
                out[row, K_Y] = y
                out[row, K_YD] = yd
                out[row, K_E] = e
                out[row, K_EDOT] = e_dot
                out[row, K_EDDOT] = e_ddot
                out[row, K_U] = u
                out[row, K_P1] = p1
                out[row, K_P2] = p2
                if meas_out is not None:
                    meas_out[row, MEAS_Y_DOT] = v
                    meas_out[row, MEAS_F_NET] = fnet
                row += 1
            phase += 1
            if phase == decimate:
                phase = 0
        if acc is not None:
            accumulate_sample(acc, t, e, u, e_ddot, y, metric_p[0], metric_p[1], metric_p[2],
                              metric_p[3], metric_p[4], metric_p[5])
        t1 = float((k + 1) * tau_ns) * 1e-9
        y, v, p1, p2, d1 = advance_state(t, t1, y, v, p1, p2, u, n_sub, plant_p, d1, integrator)
        t = t1
    x[0] = y
    x[1] = v
    x[2] = p1
    x[3] = p2
    return row


@dataclass(frozen=True)
class SimulationSettings:
    """One closed-loop run: controller settings, plant parameters and the horizon."""

    controller: ControllerSettings
    plant: PlantParameters = field(default_factory=PlantParameters)
    duration_s: float = 20.0
    max_substep_s: float = 1e-5
    decimate: int = 1                      # record every n-th sample
    # The plant's integrator (ehs_ros.model.INTEGRATORS): "rk4" (the default, what every
    # published number and the ROS nodes use), or the cheaper options "rk3" (Kutta) and "rk2"
    # (Heun); see docs/lab/2026-12-15-speed-tables.md, 'Cheaper integrators', for their accuracy.
    integrator: str = "rk4"

    def __post_init__(self) -> None:
        check_number("duration_s", self.duration_s, minimum=0.0, min_open=True, unit="s")
        check_int("decimate", self.decimate, minimum=1)
        check_choice("integrator", self.integrator, INTEGRATORS)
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
    measurements: np.ndarray | None = None  # (n, len(MEAS_COLUMNS)) with measurements=True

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


def _loop_arguments(settings: SimulationSettings) -> tuple[Any, tuple]:
    """The loop for the law of ``settings`` (_closed_loop_chunk specialized for it, from numba's
    disk cache: ehs_ros.law_loop) and its leading arguments for a fresh run: the packed vectors,
    new law memory, differentiator state, initial plant state, integrator and period [ns]."""
    c = settings.controller
    return law_loop(c.law), (c.packed_law(), np.zeros(MEMORY_SIZE), c.packed_ctrl(),
                             c.reference.packed(), settings.plant.packed(), np.zeros(RED_STATE_SIZE),
                             settings.plant.initial_state(), INTEGRATORS[settings.integrator], c.tau_ns)


# Below this size numpy's own allocation is used (numpy asks for transparent huge pages only
# from 4 MiB on, and small arrays come from malloc's recycled memory anyway).
_SMALL_RECORD_BYTES = 1 << 22
# madvise(2) advice of Linux >= 5.14 (not in Python's mmap module before 3.13): fault every page
# of the range in for writing now, in one call, instead of one page fault per 4 KiB later.
_MADV_POPULATE_WRITE = getattr(mmap, "MADV_POPULATE_WRITE", 23)
# A large record is faulted in by a second thread in pieces of about this size while the loop
# fills the pieces before (see _RecordPages).
_PAGE_PIECE_BYTES = 4 << 20


def _mapped_record(rows: int, columns: int) -> tuple[np.ndarray, mmap.mmap | None]:
    """An uninitialized float64 array (rows, columns) and, when it is large, the anonymous
    mapping behind it, advised ``MADV_NOHUGEPAGE`` and not yet faulted in (see record_array)."""
    n_bytes = rows * columns * 8
    if n_bytes < _SMALL_RECORD_BYTES:
        return np.empty((rows, columns)), None
    buffer = mmap.mmap(-1, n_bytes)                  # anonymous, private to this process
    if hasattr(mmap, "MADV_NOHUGEPAGE"):
        buffer.madvise(mmap.MADV_NOHUGEPAGE)
    # The array keeps the mapping alive; it is unmapped when the last view of it goes.
    array = np.frombuffer(buffer, dtype=np.float64, count=rows * columns).reshape(rows, columns)
    return array, buffer


def _populate(buffer: mmap.mmap, start: int, stop: int) -> bool:
    """Fault bytes [start, stop) of ``buffer`` in for writing (MADV_POPULATE_WRITE, widened to
    whole pages); False where the kernel does not know the advice (Linux < 5.14)."""
    start -= start % mmap.PAGESIZE
    try:
        buffer.madvise(_MADV_POPULATE_WRITE, start, min(stop, len(buffer)) - start)
    except OSError:
        return False
    return True


def _libc_madvise() -> Any:
    """libc's madvise through ctypes (a ctypes call releases the GIL, Python's mmap.madvise
    does not), or None where there is no such function."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def record_array(rows: int, columns: int) -> np.ndarray:
    """An uninitialized float64 array (rows, columns) for a run's record, in memory that is NOT
    advised for transparent huge pages (``MADV_NOHUGEPAGE``) when it is large.

    numpy advises every allocation of 4 MiB or more for huge pages. On this project's VM (and
    any guest with virtio-balloon free page reporting, ``page_reporting_order`` 9) the kernel
    hands the host every free 2 MiB block after ~2 s, so a fresh huge page is a fresh host
    page: the first touch of the 144 MB record of a 2,000,000-step run cost ~0.3 s of kernel
    time (the first runs of a process, or a run after a pause; later runs reuse the huge pages
    the previous record just freed, ~0.02 s). In 4 KiB pages, which come from the kernel's
    recently freed pages, the same first touch costs ~0.03-0.07 s every time. The pages are
    faulted in by one ``MADV_POPULATE_WRITE`` (Linux >= 5.14), not one fault per 4 KiB inside
    the loop. The values written are the same; only where the memory comes from changes.
    (:func:`simulate` faults its record in on a second thread instead, see _RecordPages.)"""
    array, buffer = _mapped_record(rows, columns)
    if buffer is not None:
        _populate(buffer, 0, len(buffer))            # Linux < 5.14: the pages come on first touch
    return array


class _RecordPages:
    """Faults the pages of a run's record(s) in on a second thread, piece by piece, while the
    compiled loop (nogil) fills the pieces before: the kernel's cost of the fresh 4 KiB pages
    (a quarter of a 2,000,000-step run's time, docs/lab/2026-12-15-performance.md) leaves
    the run's wall time when a second core is free, and costs what it did before when none is.

    ``bounds`` are row bounds 0 = b0 < b1 < ... < bn (the record's rows); :meth:`wait` (i)
    returns once rows [0, b_i) of every record are faulted in, so the loop never writes into a
    page that is not (nor faults one in itself). The madvise calls go through ctypes, which
    releases the GIL (the main thread needs it between the loop's pieces). Where the kernel
    does not know MADV_POPULATE_WRITE (Linux < 5.14) every piece is marked done at once and
    the loop's writes fault the pages in, as before. The record's values do not depend on
    any of this, only when its pages are provided."""

    def __init__(self, arrays: list[np.ndarray], bounds: list[int]):
        # (address, bytes, bytes per row) of each record; the arrays keep their mappings alive.
        self._arrays = arrays
        self._spans = [(a.__array_interface__["data"][0], a.nbytes, a.shape[1] * 8) for a in arrays]
        self._bounds = bounds
        self._done = 0                               # pieces faulted in
        self._cond = threading.Condition()
        self._stop = False
        self._madvise = _libc_madvise()
        self._thread = threading.Thread(target=self._run, name="ehs-record-pages", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        ok = self._madvise is not None
        page = mmap.PAGESIZE
        for i in range(1, len(self._bounds)):
            if ok and not self._stop:
                for address, n_bytes, row_bytes in self._spans:
                    lo = self._bounds[i - 1] * row_bytes
                    lo -= lo % page                  # the mapping starts on a page
                    hi = min(n_bytes, self._bounds[i] * row_bytes)
                    if ok and hi > lo and self._madvise(address + lo, hi - lo, _MADV_POPULATE_WRITE) != 0:
                        ok = False                   # EINVAL: no such advice here
            with self._cond:
                self._done = len(self._bounds) - 1 if not ok else i
                self._cond.notify_all()
            if not ok:
                break

    def wait(self, i: int) -> None:
        with self._cond:
            while self._done < i:
                self._cond.wait()

    def close(self) -> None:
        """Stop faulting in (the loop ended or failed) and wait for the thread."""
        self._stop = True
        self._thread.join()


def _page_bounds(n_rec: int, row_bytes: int) -> list[int]:
    """Row bounds of the pieces _RecordPages faults in: 0, ..., n_rec, ~_PAGE_PIECE_BYTES each."""
    step = max(1, _PAGE_PIECE_BYTES // row_bytes)
    return list(range(0, n_rec, step)) + [n_rec]


def simulate(settings: SimulationSettings, progress: Any = None, chunks: int = 1,
             measurements: bool = False) -> SimulationResult:
    """Run the closed loop. ``progress``: an object with ``update(n_samples)`` (e.g. tqdm),
    called after each of ``chunks`` pieces of the horizon. ``measurements``: also record the
    true y_dot and F_net (``result.measurements``, columns MEAS_COLUMNS; what a bag needs).

    A large record is faulted in on a second thread while the loop runs (_RecordPages); the
    loop is called piece by piece behind it (the same samples bit for bit as in one call)."""
    n_steps = settings.n_steps
    decimate = settings.decimate
    n_rec = (n_steps + decimate - 1) // decimate
    start = time.perf_counter()          # the record's allocation (its pages) is part of the run
    out, buffer = _mapped_record(n_rec, len(COLUMNS))
    meas_out, meas_buffer = _mapped_record(n_rec, len(MEAS_COLUMNS)) if measurements else (None, None)
    mapped = [a for a, b in ((out, buffer), (meas_out, meas_buffer)) if a is not None and b is not None]
    loop, args = _loop_arguments(settings)
    # Sample bounds: the progress chunks, and where a record's pages are faulted in, the
    # pieces of _RecordPages (sample k is recorded in row k // decimate when k % decimate == 0).
    bounds = set(np.linspace(0, n_steps, max(1, chunks) + 1).round().astype(np.int64).tolist())
    progress_at = set(bounds)
    pages = None
    row_bounds: list[int] = []
    if mapped:
        row_bounds = _page_bounds(n_rec, len(COLUMNS) * 8)
        bounds.update(min(n_steps, r * decimate) for r in row_bounds)
        pages = _RecordPages(mapped, row_bounds)
    edges = sorted(bounds)
    row = 0
    piece = 0
    done = 0
    try:
        for k0, k1 in zip(edges[:-1], edges[1:]):
            if pages is not None:
                # Rows [row, last row of this span] must be faulted in: wait for their piece.
                last_row = (k1 - 1) // decimate
                while row_bounds[piece] <= last_row:
                    piece += 1
                pages.wait(piece)
            row = loop(*args, k0, k1, settings.n_substeps, decimate, out, meas_out, row, None, None)
            if progress is not None and k1 in progress_at:
                progress.update(k1 - done)
                done = k1
    finally:
        if pages is not None:
            pages.close()
    wall = time.perf_counter() - start
    return SimulationResult(settings=settings, data=out[:row], wall_time_s=wall,
                            measurements=None if meas_out is None else meas_out[:row])


def simulate_in_pieces(settings: SimulationSettings, piece_samples: int = 32768):
    """Run the closed loop of :func:`simulate` (the same compiled kernel, the same samples bit
    for bit) and yield its record ``piece_samples`` rows at a time, as arrays of shape
    (n, len(COLUMNS)) that are VIEWS of one reused buffer: consume each before asking for the
    next. Memory stays flat however long the run."""
    if not (isinstance(piece_samples, int) and piece_samples >= 1):
        raise ConfigError(f"piece_samples={piece_samples!r}: must be an integer >= 1")
    n_steps = settings.n_steps
    decimate = settings.decimate
    out = np.empty((piece_samples, len(COLUMNS)))
    loop, args = _loop_arguments(settings)
    step = piece_samples * decimate
    for k0 in range(0, n_steps, step):
        k1 = min(n_steps, k0 + step)
        rows = loop(*args, k0, k1, settings.n_substeps, decimate, out, None, 0, None, None)
        yield out[:rows]


def simulate_metrics(settings: SimulationSettings, *, window_start_s: float = 0.0,
                     tolerance_m: float = DEFAULT_CONVERGENCE_TOLERANCE_M, activation_s: float = 0.0,
                     steady_from_s: float = math.inf, chunk_samples: int = 1 << 20,
                     progress: Any = None) -> RunningSummary:
    """Run the closed loop of :func:`simulate` (the same samples bit for bit) keeping no
    record: every sample is added to a :class:`~ehs_ros.metrics.RunningSummary` inside the
    compiled loop (memory flat, no series), ``chunk_samples`` samples per kernel call
    (``progress.update(n)`` after each). Its ``result()`` equals :func:`ehs_ros.metrics.summarize`
    on simulate()'s arrays bit for bit; its ``extras()`` give max |u|, end-stop samples
    (y at or beyond the plant's stroke bounds) and sup |e| for t >= steady_from_s."""
    if not (isinstance(chunk_samples, int) and chunk_samples >= 1):
        raise ConfigError(f"chunk_samples={chunk_samples!r}: must be an integer >= 1")
    plant = settings.plant
    summary = RunningSummary(window_start_s=window_start_s, tolerance_m=tolerance_m,
                             tau_s=settings.controller.tau_s, activation_s=activation_s,
                             steady_from_s=steady_from_s, stroke_min_m=plant.stroke_min_m,
                             stroke_max_m=plant.stroke_max_m)
    metric_p = (summary.window_start_s, summary.tolerance_m, summary.activation_s, summary.steady_from_s,
                summary.stroke_min_m, summary.stroke_max_m)
    loop, args = _loop_arguments(settings)
    n_steps = settings.n_steps
    for k0 in range(0, n_steps, chunk_samples):
        k1 = min(n_steps, k0 + chunk_samples)
        loop(*args, k0, k1, settings.n_substeps, 1, None, None, 0, summary.acc, metric_p)
        if progress is not None:
            progress.update(k1 - k0)
    return summary


def warm_up(law_names: list[str] | None = None) -> None:
    """Compile (or load from the on-disk cache) the loop for the given laws."""
    from .laws import law_names as all_laws
    for name in law_names or all_laws():
        settings = SimulationSettings(ControllerSettings(law=name), duration_s=2e-3)
        simulate(settings)
        simulate_metrics(settings)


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
