"""Reduction of full-rate time series to what the figures draw.

Min/max envelopes per bucket of samples (so that chattering is not aliased away, as plain
decimation would), the transient after activation, and a short full-rate window in steady
state; the full series need not be kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING
from collections.abc import Mapping, Sequence

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from ..simulator import SimulationResult

# Points per figure trace (each keeps the min and the max of its bucket of samples).
DEFAULT_FIGURE_POINTS = 3000
# Length of the full-rate window kept for the chattering figure [s], at least this many samples.
DETAIL_WINDOW_S = 2e-3
DETAIL_MIN_SAMPLES = 200
# Transient zoom after activation [s].
TRANSIENT_WINDOW_S = 1.2


def envelope(t: np.ndarray, x: np.ndarray, bucket: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t at each bucket's start, min, max) of x over consecutive buckets of ``bucket`` samples."""
    if bucket < 1:
        raise ValueError(f"bucket={bucket!r}: must be >= 1 sample")
    n = len(t)
    if n == 0:
        empty = np.empty(0)
        return empty, empty, empty
    starts = np.arange(0, n, bucket)
    return t[starts], np.minimum.reduceat(x, starts), np.maximum.reduceat(x, starts)


@dataclass
class Envelope:
    """Min/max per bucket of several signals over a time span (for plotting)."""

    t: np.ndarray
    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]
    samples_per_point: int

    @classmethod
    def of(cls, t: np.ndarray, signals: Mapping[str, np.ndarray], n_points: int | None = None,
           bucket: int | None = None) -> Envelope:
        if bucket is None:
            bucket = max(1, int(math.ceil(len(t) / max(1, n_points or DEFAULT_FIGURE_POINTS))))
        low, high = {}, {}
        tb = np.empty(0)
        for name, x in signals.items():
            tb, low[name], high[name] = envelope(t, x, bucket)
        return cls(t=tb, low=low, high=high, samples_per_point=bucket)

    def abs_max(self, name: str) -> np.ndarray:
        """max |x| per bucket (exact: the larger of |min| and |max|)."""
        return np.maximum(np.abs(self.low[name]), np.abs(self.high[name]))


@dataclass
class FigureTraces:
    """What the figures need of one run: envelopes of the whole run and of the transient
    after activation, and a short full-rate window in steady state (chattering)."""

    overview: Envelope
    transient: Envelope
    detail: dict[str, np.ndarray]


_TRACE_SIGNALS = ("y", "y_d", "e", "e_dot", "e_ddot", "u")


def reduce_series(series: Mapping[str, np.ndarray], activation_s: float, sample_period_s: float,
                  n_points: int = DEFAULT_FIGURE_POINTS, bucket: int | None = None,
                  signals: Sequence[str] = _TRACE_SIGNALS) -> FigureTraces:
    """Reduce full-rate series (``series["t"]`` and each of ``signals``) to :class:`FigureTraces`:
    envelopes of the whole run and of the transient after activation, and a full-rate window of
    at least ``DETAIL_MIN_SAMPLES`` samples of ``sample_period_s`` in steady state."""
    t = np.asarray(series["t"], dtype=float)
    present = {k: np.asarray(series[k], dtype=float) for k in signals if k in series}
    overview = Envelope.of(t, present, n_points=n_points, bucket=bucket)
    t0 = max(0.0, activation_s - 0.05)
    mask = (t >= t0) & (t <= activation_s + TRANSIENT_WINDOW_S)
    transient = Envelope.of(t[mask], {k: v[mask] for k, v in present.items()}, n_points=n_points)
    length = max(DETAIL_WINDOW_S, DETAIL_MIN_SAMPLES * sample_period_s)
    t_end = t[-1] if len(t) else 0.0
    start = min(max(activation_s + TRANSIENT_WINDOW_S, t_end / 2.0), max(0.0, t_end - length))
    dmask = (t >= start) & (t < start + length)
    detail = {k: np.asarray(series[k], dtype=float)[dmask].copy()
              for k in ("t", "e", "e_dot", "e_ddot", "u") if k in series}
    return FigureTraces(overview=overview, transient=transient, detail=detail)


def reduce_for_figures(result: SimulationResult, activation_s: float, n_points: int = DEFAULT_FIGURE_POINTS,
                       bucket: int | None = None) -> FigureTraces:
    """Reduce a full-rate simulated run to :class:`FigureTraces` (``bucket``: samples per overview point)."""
    s = result.settings
    return reduce_series(result.as_dict(), activation_s, s.controller.tau_s * s.decimate, n_points, bucket)
