"""Sensor plausibility: frozen sensors and spiked readings (ROS-free, I/O-free).

:class:`PlausibilityChecker` looks at each new device reading of the measured signals and
names the implausible ones; the Modbus backend puts the names in ``Sample.faults`` and counts
them in ``status()`` (the safety supervisor decides what to do about them).

- frozen: the raw registers of a signal have not changed for ``frozen_after_s`` although
  readings keep coming. A live transducer behind an ADC always flickers by a count or two, so
  a bit-identical value for that long means a stuck sensor, a frozen PLC copy or a broken
  input card. (A piston resting on an end stop has a constant position: give position a
  longer time or 0 = off.)
- spike: reading k departs from both neighbours k-1 and k+1, in the same direction, by more
  than ``spike_threshold + max_rate * period`` (SI; the most the signal can physically change
  in one poll period, plus a margin), while the neighbours agree within it: an isolated
  outlier, named one reading late (at k+1). Checked only on three readings at the nominal
  spacing (gaps <= 1.5 periods): across a gap nobody knows what happened.
- jump: consecutive readings differ by more than ``spike_threshold + max_rate * dt``, dt the
  longest they can be apart (the previous request to this reply): faster than the signal
  can change, named at once.

The defaults are physical bounds of the Table-1 cylinder: |y_dot| <= ~2 m/s (full valve flow
into the rod chamber), |dP/dt| <= beta_e/V_min * Q_max ~ 6e9 Pa/s. A valve chattering at
+-100 V moves the pressures by several MPa per 2 ms poll, so a pressure glitch smaller than
~13 MPa at 500 Hz cannot be told from the hydraulics; velocity is not checked by default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Mapping, Sequence

from ..config import ConfigError


@dataclass(frozen=True)
class Limits:
    """Per-signal plausibility limits; 0 (or None) switches a check off."""

    frozen_after_s: float = 0.0
    spike_threshold: float = 0.0
    max_rate: float = 0.0


#: Defaults for the Table-1 bench (overridable in the map's ``plausibility`` section).
DEFAULT_LIMITS = {
    "position": Limits(frozen_after_s=0.0, spike_threshold=0.002, max_rate=3.0),         # m, m/s
    "velocity": Limits(frozen_after_s=0.0, spike_threshold=0.0, max_rate=0.0),           # off
    "pressure_a": Limits(frozen_after_s=0.25, spike_threshold=1.0e6, max_rate=6.0e9),    # Pa, Pa/s
    "pressure_b": Limits(frozen_after_s=0.25, spike_threshold=1.0e6, max_rate=6.0e9),
}


def parse_limits(where: str, data: Mapping) -> dict[str, Limits]:
    """The map's ``plausibility`` section: {signal: {frozen_after_s, spike_threshold, max_rate}}."""
    out = dict(DEFAULT_LIMITS)
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: plausibility must be a mapping of signal: limits")
    for signal, entry in data.items():
        if signal not in DEFAULT_LIMITS:
            raise ConfigError(f"{where}: plausibility.{signal}: unknown signal; allowed: {', '.join(DEFAULT_LIMITS)}")
        if not isinstance(entry, Mapping):
            raise ConfigError(f"{where}: plausibility.{signal}: must be a mapping")
        values = {}
        for key, value in entry.items():
            if key not in Limits.__dataclass_fields__:
                raise ConfigError(f"{where}: plausibility.{signal}: unknown key {key!r}; allowed: "
                                  f"{', '.join(Limits.__dataclass_fields__)}")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"{where}: plausibility.{signal}.{key}={value!r}: must be a number >= 0 (0 = off)")
            values[key] = float(value)
        out[signal] = Limits(**{**DEFAULT_LIMITS[signal].__dict__, **values})
    return out


class PlausibilityChecker:
    """Feed it every reading (:meth:`check`); it returns the faults seen in that reading."""

    def __init__(self, limits: Mapping[str, Limits] | None = None, period_s: float = 2e-3):
        self.limits = dict(DEFAULT_LIMITS if limits is None else limits)
        self.period_ns = int(period_s * 1e9)
        self._raw: dict[str, tuple] = {}
        self._since: dict[str, int] = {}
        self._hist: dict[str, list[tuple[int, float]]] = {}
        self._prev_start_ns: int | None = None
        self.counts: dict[str, int] = {}

    def reset(self) -> None:
        """Forget the history (after a reconnect the readings restart)."""
        self._prev_start_ns = None
        self._raw.clear()
        self._since.clear()
        self._hist.clear()

    def check(self, t_ns: int, values: Mapping[str, float], raw: Mapping[str, Sequence[int]],
              span_ns: tuple[int, int] | None = None) -> tuple[str, ...]:
        """t_ns: reading time; values: SI per signal (NaN = invalid); raw: the registers;
        span_ns: (request sent, reply received) around the reading, if known: the jump test then
        allows for the longest time the two readings can be apart (previous request to this
        reply), so a slow reply does not make a real motion look too fast."""
        faults: list[str] = []
        start_ns, end_ns = span_ns if span_ns is not None else (t_ns, t_ns)
        prev_start_ns, self._prev_start_ns = self._prev_start_ns, start_ns
        for name, value in values.items():
            lim = self.limits.get(name)
            if lim is None:
                continue
            regs = tuple(raw.get(name, ()))
            if lim.frozen_after_s > 0:
                if self._raw.get(name) != regs:
                    self._raw[name] = regs
                    self._since[name] = t_ns
                elif t_ns - self._since[name] > lim.frozen_after_s * 1e9:
                    faults.append(f"{name} frozen")
            if not math.isfinite(value):
                self._hist.pop(name, None)
                continue
            if lim.spike_threshold <= 0 and lim.max_rate <= 0:
                continue
            hist = self._hist.setdefault(name, [])
            if hist:
                t_prev, v_prev = hist[-1]
                dt = (end_ns - min(t_prev, prev_start_ns if prev_start_ns is not None else t_prev)) * 1e-9
                if lim.max_rate > 0 and dt > 0 and abs(value - v_prev) > lim.max_rate * dt + lim.spike_threshold:
                    faults.append(f"{name} jump")
                if 2 * (t_ns - t_prev) > 3 * self.period_ns:      # a gap: no outlier test across it
                    hist.clear()
            hist.append((t_ns, value))
            if len(hist) > 3:
                del hist[0]
            if len(hist) == 3:
                a, b, c = (v for _, v in hist)
                th = lim.spike_threshold + lim.max_rate * self.period_ns * 1e-9
                if abs(c - a) <= th and ((b - a > th and b - c > th) or (a - b > th and c - b > th)):
                    faults.append(f"{name} spike")
        for fault in faults:
            self.counts[fault] = self.counts.get(fault, 0) + 1
        return tuple(faults)
