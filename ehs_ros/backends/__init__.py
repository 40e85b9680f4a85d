"""Plant backends: what the plant node samples and commands.

A backend turns "sample the sensors at time t" and "command the valve voltage u from time t"
into either the simulated cylinder (:mod:`ehs_ros.backends.sim`, the core model) or, later,
a real bench over a fieldbus (pressure and position sensors in, valve voltage out). The plant
node only talks to :class:`PlantBackend`, so a new backend is one new module here plus an
entry in :data:`BACKENDS`.

Times are integer nanoseconds since the start of the run (t = 0 at the first sample), so a
time carried in a ROS header stamp maps to the same float everywhere
(:func:`ehs_ros.control.sample_time`).
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping

import numpy as np

from ..config import ConfigError
from ..model import N_MEASUREMENTS, PlantParameters

# name -> "module:Class"; imported on demand so a hardware backend's driver is only needed
# when it is selected.
BACKENDS: dict[str, str] = {
    "sim": "ehs_ros.backends.sim:SimBackend",
}


@dataclass(frozen=True)
class BackendConfig:
    """What every backend is built from.

    plant: the plant parameters (the model of the sim backend; for a real bench the nominal
    values, e.g. the stroke limits a safety check may use). period_s / period_ns: the control
    period (lockstep step, or real-time sample period) [s] / [ns]. max_substep_s: largest
    integration step of a simulating backend [s]. options: backend-specific settings (e.g. a
    fieldbus device and channel map), validated by the backend.
    """

    plant: PlantParameters
    period_s: float
    period_ns: int
    max_substep_s: float = 1e-5
    options: Mapping[str, Any] = field(default_factory=dict)


class PlantBackend(ABC):
    """The cylinder as the plant node sees it.

    Contract: ``sample`` and ``apply`` are called with non-decreasing times; a command holds
    until the next ``apply`` (zero-order hold); ``neutral`` puts the valve in its safe state
    (u = 0 V) and must not raise. Not thread-safe: the node serializes calls.
    """

    name: ClassVar[str]
    #: True if time advances only when the node asks (simulation), so lockstep is possible;
    #: a real bench is False (time passes by itself; real-time mode only).
    steppable: ClassVar[bool]

    @abstractmethod
    def sample(self, t_ns: int, out: np.ndarray) -> None:
        """Measure at time t_ns: write [y m, y_dot m/s, P1 Pa, P2 Pa, F_net N] into ``out``
        (indices ``ehs_ros.model.M_*``)."""

    @abstractmethod
    def apply(self, t_ns: int, u_V: float) -> None:
        """Command valve voltage u [V] from time t_ns on. A non-finite u is refused
        (ValueError) and leaves the previous command in place."""

    @abstractmethod
    def neutral(self, t_ns: int | None = None) -> None:
        """Valve to neutral (u = 0 V) from t_ns (None: now). Never raises."""

    def prepare(self) -> None:
        """One-time slow work before the loop starts (load compiled kernels, open and check
        the device). Default: nothing."""

    def describe(self) -> dict[str, Any]:
        """JSON-ready description for the plant settings topic."""
        return {"backend": self.name}

    def close(self) -> None:
        """Release the hardware (after a neutral command); nothing for the simulator."""
        self.neutral()


def backend_names() -> list[str]:
    return sorted(BACKENDS)


def backend_class(name: str) -> type[PlantBackend]:
    """The class registered under ``name``; unknown names are refused with the known ones."""
    try:
        target = BACKENDS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown plant backend {name!r}; allowed: {', '.join(backend_names())}") from None
    module_name, _, class_name = target.partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def create_backend(name: str, config: BackendConfig) -> PlantBackend:
    """Instantiate the backend ``name`` from ``config``."""
    return backend_class(name)(config)


def measurement_buffer() -> np.ndarray:
    """A preallocated measurement vector [y, y_dot, P1, P2, F_net]."""
    return np.zeros(N_MEASUREMENTS)
