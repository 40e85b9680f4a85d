"""The simulated cylinder: the core model (:mod:`ehs_ros.model`) behind the backend interface.

Between two calls the state is integrated with :func:`~ehs_ros.model.plant_advance`
(classical RK4, substeps of at most ``max_substep_s``, command held) and measured with
:func:`~ehs_ros.model.plant_measure`, sharing one disturbance memo, exactly as the offline
simulator's loop does. A lockstep sequence ``sample(t_k)``, ``apply(t_k, u_k)``,
``sample(t_k+1)``, ... therefore makes the same kernel calls, with the same arguments and in
the same order, as :func:`ehs_ros.simulator.simulate`, and gives bit-identical states.

It measures everything, F_net included (``provides_net_force``), takes no options, and its
life cycle only loads the kernels (configure); see :mod:`ehs_ros.backends`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model import N_MEASUREMENTS, new_cache, plant_advance, plant_measure, substeps_for
from . import BackendConfig, PlantBackend


class SimBackend(PlantBackend):
    """Numerical plant; time advances only when sampled or commanded at a later time."""

    name = "sim"
    steppable = True
    provides_net_force = True

    def __init__(self, config: BackendConfig):
        self.validate_options(config.options)       # none: an option given is refused by name
        self.config = config
        self._p = config.plant.packed()
        self._x = config.plant.initial_state()
        self._cache = new_cache()
        self._t_ns = 0
        self._u = 0.0
        self._max_substep_s = config.max_substep_s
        # The simulator's substep count for one control period, from the period as given.
        self._period_ns = config.period.tau_ns
        self._period_substeps = substeps_for(config.period.tau_s, config.max_substep_s)
        #: Bench status conditions to report (meaning -> detail), set by a test to exercise the
        #: supervisor's rules for a bench's fault, e-stop or not-ready bit (none by default).
        self.conditions: dict[str, str] = {}

    # ------------------------------------------------------------------ interface
    def sample(self, t_ns: int, out: np.ndarray) -> None:
        self._advance_to(t_ns)
        plant_measure(float(t_ns) * 1e-9, self._x, self._p, out, self._cache)

    def apply(self, t_ns: int, u_V: float) -> None:
        u = float(u_V)
        if not math.isfinite(u):
            raise ValueError(f"valve command u={u_V!r} V at t={t_ns} ns: must be finite")
        self._advance_to(t_ns)
        self._u = u

    def take_conditions(self) -> dict[str, str]:
        return self.conditions

    def neutral(self, t_ns: int | None = None) -> None:
        try:
            if t_ns is not None and t_ns > self._t_ns:
                self._advance_to(t_ns)
        except Exception:  # noqa: BLE001 - neutral must not raise; hold u = 0 from here
            pass
        self._u = 0.0

    def on_configure(self) -> None:
        """Load the numba kernels (from the on-disk cache) on scratch copies of the state.

        The simulation needs no other life-cycle step: ``sample``/``apply``/``neutral`` also
        work unconfigured, exactly as before the life cycle existed (lockstep bit identity)."""
        x = self._x.copy()
        cache = new_cache()
        plant_advance(0.0, 1e-6, x, 0.0, 1, self._p, cache)
        plant_measure(1e-6, x, self._p, np.empty(N_MEASUREMENTS), cache)

    def describe(self) -> dict[str, Any]:
        return {"backend": self.name, "integrator": "rk4", "max_substep_s": self._max_substep_s,
                "substeps_per_period": self._period_substeps}

    # ------------------------------------------------------------------ introspection
    @property
    def time_ns(self) -> int:
        """Time the state is at [ns since start]."""
        return self._t_ns

    @property
    def command_V(self) -> float:
        """The valve voltage currently held [V]."""
        return self._u

    @property
    def state(self) -> np.ndarray:
        """Copy of [y m, y_dot m/s, P1 Pa, P2 Pa]."""
        return self._x.copy()

    # ------------------------------------------------------------------ integration
    def _advance_to(self, t_ns: int) -> None:
        span = t_ns - self._t_ns
        if span == 0:
            return
        if span < 0:
            raise ValueError(f"time went backwards: t={t_ns} ns is before the state time {self._t_ns} ns")
        n = self._period_substeps if span == self._period_ns else substeps_for(span * 1e-9, self._max_substep_s)
        plant_advance(float(self._t_ns) * 1e-9, float(t_ns) * 1e-9, self._x, self._u, n, self._p, self._cache)
        self._t_ns = t_ns
