"""Control-law registry.

A law is a numba kernel ``kernel(e, e_dot, e_ddot, params, memory, tau) -> u`` with
e [m], e_dot [m/s], e_ddot [m/s^2], a packed float64 parameter vector, a float64 ``memory``
array the law may use for internal state (only the baseline ``pid`` does; the 3-SMC laws are
pure functions of (e, e_dot, e_ddot) and ignore it), and the control period tau [s].
It returns the valve voltage u [V], finite for every finite input.

Anti-windup: ``memory`` is all the state a law may keep, and the controller holds it (restores
it after each step) while the valve does not follow (:attr:`ehs_ros.control.Controller.hold`),
so a law with an integrator does not wind up against a neutral valve. Each law's module says
what its memory holds: ``pid`` its integral; the 3-SMC laws nothing (a pure function of the
current errors cannot wind up).

Every module in this package registers its law with :func:`register` on import, so a new
law is one new file here. Compile a kernel with ``@nb.njit(cache=True, _nrt=False)`` like the
others (it must not allocate; see ehs_ros.model on why NRT is off in the hot loop).
"""

from __future__ import annotations

import importlib
import math
import pkgutil
from dataclasses import dataclass, field
from typing import Any
from collections.abc import Callable, Mapping

import numpy as np

from .. import kernel_cache  # noqa: F401 - numba's disk-cache guard, before the first kernel
from ..config import ConfigError

MEMORY_SIZE = 4


@dataclass(frozen=True)
class LawParameter:
    """One gain of a law: name, default, unit and the allowed range (open/closed bounds)."""

    name: str
    default: float
    unit: str
    doc: str
    minimum: float = -math.inf
    minimum_inclusive: bool = True

    def check(self, law: str, value: Any) -> float:
        from ..validation import check_number

        bounded = self.minimum > -math.inf
        return check_number(f"law {law!r}: parameter {self.name}", value,
                            minimum=self.minimum if bounded else None, min_open=not self.minimum_inclusive,
                            unit=self.unit)


@dataclass(frozen=True)
class LawSpec:
    """A registered control law."""

    name: str
    kernel: Any                        # numba dispatcher
    parameters: tuple[LawParameter, ...]
    summary: str
    cross_check: Callable[[dict[str, float]], None] | None = None
    output_bound: Callable[[dict[str, float]], float] = field(default=lambda g: g["alpha"])

    def defaults(self) -> dict[str, float]:
        return {p.name: p.default for p in self.parameters}

    def resolve(self, values: Mapping[str, Any] | None = None) -> dict[str, float]:
        """Defaults overlaid with ``values``, each checked; unknown names are refused."""
        values = dict(values or {})
        names = [p.name for p in self.parameters]
        for key in values:
            if key not in names:
                raise ConfigError(f"law {self.name!r}: unknown parameter {key!r}; allowed: {', '.join(names)}")
        resolved = {p.name: p.check(self.name, values.get(p.name, p.default)) for p in self.parameters}
        if self.cross_check is not None:
            self.cross_check(resolved)
        return resolved

    def pack(self, values: Mapping[str, Any] | None = None) -> np.ndarray:
        """Checked parameters as the float64 vector the kernel takes (declaration order)."""
        resolved = self.resolve(values)
        return np.array([resolved[p.name] for p in self.parameters], dtype=np.float64)

    def evaluate(self, e: float, e_dot: float, e_ddot: float, values: Mapping[str, Any] | None = None,
                 memory: np.ndarray | None = None, tau: float = 0.0) -> float:
        """Convenience call of the kernel from Python."""
        if memory is None:
            memory = np.zeros(MEMORY_SIZE)
        return float(self.kernel(float(e), float(e_dot), float(e_ddot), self.pack(values), memory, float(tau)))


_REGISTRY: dict[str, LawSpec] = {}


def register(spec: LawSpec) -> LawSpec:
    if spec.name in _REGISTRY:
        raise ValueError(f"law {spec.name!r} registered twice")
    _REGISTRY[spec.name] = spec
    return spec


def _load_all() -> None:
    for info in pkgutil.iter_modules(__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")


def law_names() -> list[str]:
    return sorted(_REGISTRY)


def get_law(name: str) -> LawSpec:
    """The law registered under ``name``; an unknown name is refused with the known names."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ConfigError(f"unknown law {name!r}; known laws: {', '.join(law_names())}") from None


def gains_from_params_file(path: str | Any, node: str = "controller") -> tuple[str | None, dict[str, dict[str, float]]]:
    """(law, {law: gains}) from a ROS 2 parameters file of the controller node
    (``controller: ros__parameters: {law: ..., <law>: {<gain>: value}}``, nested or dotted
    ``<law>.<gain>`` keys), the format of msgs_config/controller.params.yaml and of
    ``ehs-ros tune``'s output. Only the gains given are returned (each checked by its law)."""
    from ..config import load_mapping

    data = load_mapping(path)
    try:
        params = data[node]["ros__parameters"]
    except (KeyError, TypeError):
        raise ConfigError(f"{path}: not a ROS 2 parameters file of the {node} node "
                          f"(expected {node}: ros__parameters: ...)") from None
    if not isinstance(params, dict):
        raise ConfigError(f"{path}: {node}.ros__parameters must be a mapping")
    flat: dict[str, Any] = {}
    for key, value in params.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                flat[f"{key}.{sub}"] = v
        else:
            flat[str(key)] = value
    gains: dict[str, dict[str, float]] = {}
    for key, value in flat.items():
        prefix, _, gain = key.partition(".")
        if prefix in _REGISTRY and gain:
            gains.setdefault(prefix, {})[gain] = value
    for name, values in gains.items():
        gains[name] = {k: v for k, v in _REGISTRY[name].resolve(values).items() if k in values}
    law = flat.get("law")
    if law is not None:
        get_law(str(law))
    return (None if law is None else str(law)), gains


_load_all()
