"""Sensor plausibility: frozen sensors and spiked readings (ROS-free, I/O-free).

:class:`PlausibilityChecker` looks at each new device reading of the measured signals and
names the implausible ones; the Modbus backend puts the names in ``Sample.faults`` and counts
them in ``status()`` (the safety supervisor decides what to do about them).

- frozen: the raw registers of a signal have not changed for ``frozen_after_s`` although
  readings keep coming. A live transducer behind an ADC always flickers by a count or two, so
  a bit-identical value for that long means a stuck sensor, a frozen PLC copy or a broken
  input card. (A piston resting on an end stop has a constant position: give position a
  longer time or 0 = off.)
- spike: reading k departs from both neighbours k-1 and k+1 by more than
  ``spike_threshold`` (SI), in the same direction, while the neighbours agree with each other
  within it: an isolated outlier, named one reading late (at k+1). Also a jump faster than
  ``max_rate`` (SI/s) between consecutive readings is named at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

from ..config import ConfigError


@dataclass(frozen=True)
class Limits:
    """Per-signal plausibility limits; 0 (or None) switches a check off."""

    frozen_after_s: float = 0.0
    spike_threshold: float = 0.0
    max_rate: float = 0.0


#: Defaults for the Table-1 bench (overridable in the map's ``plausibility`` section).
DEFAULT_LIMITS = {
    "position": Limits(frozen_after_s=0.0, spike_threshold=0.005, max_rate=5.0),         # m, m/s
    "velocity": Limits(frozen_after_s=0.0, spike_threshold=0.5, max_rate=0.0),           # m/s
    "pressure_a": Limits(frozen_after_s=0.25, spike_threshold=2.0e6, max_rate=0.0),      # Pa
    "pressure_b": Limits(frozen_after_s=0.25, spike_threshold=2.0e6, max_rate=0.0),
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

    def __init__(self, limits: Mapping[str, Limits] | None = None):
        self.limits = dict(DEFAULT_LIMITS if limits is None else limits)
        self._raw: dict[str, tuple] = {}
        self._since: dict[str, int] = {}
        self._hist: dict[str, list[tuple[int, float]]] = {}
        self.counts: dict[str, int] = {}

    def reset(self) -> None:
        """Forget the history (after a reconnect the readings restart)."""
        self._raw.clear()
        self._since.clear()
        self._hist.clear()

    def check(self, t_ns: int, values: Mapping[str, float], raw: Mapping[str, Sequence[int]]) -> tuple[str, ...]:
        """t_ns: reading time; values: SI per signal (NaN = invalid); raw: the registers."""
        faults: list[str] = []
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
            hist = self._hist.setdefault(name, [])
            if hist and lim.max_rate > 0:
                t_prev, v_prev = hist[-1]
                dt = (t_ns - t_prev) * 1e-9
                if dt > 0 and abs(value - v_prev) > lim.max_rate * dt + lim.spike_threshold:
                    faults.append(f"{name} jump")
            hist.append((t_ns, value))
            if len(hist) > 3:
                del hist[0]
            if lim.spike_threshold > 0 and len(hist) == 3:
                a, b, c = (v for _, v in hist)
                th = lim.spike_threshold
                if abs(c - a) <= th and ((b - a > th and b - c > th) or (a - b > th and c - b > th)):
                    faults.append(f"{name} spike")
        for fault in faults:
            self.counts[fault] = self.counts.get(fault, 0) + 1
        return tuple(faults)
