"""The controller's step bound once: the law resolved into its compiled code, not at every call.

:meth:`ehs_ros.control.Controller.step` calls the numba dispatcher of
:func:`ehs_ros.control.control_step` for its law (ehs_ros.law_loop.law_step). The dispatcher
types all ten arguments and looks the compiled version up again at every call (much more
while the law's kernel was an argument: typing a Dispatcher argument is the slow part).
:func:`bound_step` does that once: it resolves
(loading from numba's disk cache or compiling if needed) the machine code of that dispatcher for
the controller's argument types and returns ``step(t, meas) -> u``, a closure calling that code
with the controller's arrays bound. It is the same ``control_step`` (the offline simulator's), with
the same arguments, so the result and the controller's state (law memory, differentiator,
diagnostics) are bit-identical to ``Controller.step``.

The binding follows the controller: after :meth:`~ehs_ros.control.Controller.switch` (new
settings, a new law memory) the next call binds again; while ``controller.hold`` (anti-windup)
the law memory is restored after each call, as ``Controller.step`` does. ``meas`` must be a C-contiguous float64
vector (the nodes' measurement buffer, checked once per buffer); anything else falls back to
``Controller.step``.
"""

from __future__ import annotations

import json

from typing import Any
from collections.abc import Callable

import numpy as np

from ..control import Controller

Step = Callable[[float, np.ndarray], float]


def compiled_entry(dispatcher: Any, args: tuple[Any, ...]) -> Callable[..., Any] | None:
    """The compiled entry point of numba ``dispatcher`` for the types of ``args`` (compiled now
    if it is not yet), or None if numba does not give one (the caller keeps the dispatcher)."""
    try:
        from numba import typeof

        signature = tuple(typeof(a) for a in args)
        overload = dispatcher.overloads.get(signature)
        entry: Callable[..., Any] = overload.entry_point if overload is not None else dispatcher.compile(signature)
        return entry
    except Exception:  # noqa: BLE001 - an internal of numba changed: the dispatcher still works
        return None


def bound_step(controller: Controller) -> Step:
    """``step(t, meas) -> u`` equal to ``controller.step`` (see the module docstring)."""
    fallback = controller.step
    bound: list[Any] = [None, None]            # [memory the binding was made for, the bound step]

    def bind() -> Step:
        kernel, law_p, memory, ref, plant_p, ctrl, red_state, tau, diag = controller.step_arguments()
        entry = compiled_entry(kernel, (law_p, memory, 0.0, np.zeros(5), ref, plant_p, ctrl, red_state, tau, diag))
        if entry is None:
            fn: Step = controller.step
        else:
            def fn(t: float, meas: np.ndarray) -> float:
                u: float = entry(law_p, memory, t, meas, ref, plant_p, ctrl, red_state, tau, diag)
                return u
        bound[0], bound[1] = memory, fn
        return fn

    bind()

    checked: list[Any] = [None]                 # the last measurement buffer found usable

    def step(t: float, meas: np.ndarray) -> float:
        if controller.memory is not bound[0]:            # switched: new settings, new law memory
            bind()
        if meas is not checked[0]:
            # The compiled code would reinterpret an int or strided array's memory: check the
            # buffer once (the nodes pass the same one at every step).
            if type(meas) is not np.ndarray or meas.dtype != np.float64 or meas.ndim != 1 \
                    or not meas.flags.c_contiguous:
                return fallback(t, meas)
            checked[0] = meas
        if controller.hold:                              # anti-windup: the law memory is held
            memory = controller.memory
            held = memory.copy()
            u: float = bound[1](float(t), meas)
            memory[:] = held
            return u
        u = bound[1](float(t), meas)
        return u

    return step


class ValveFollows:
    """Whether the plant's valve follows the controller, from the plant's JSON messages: each
    safety event and each ``plant_status`` carries its supervisor's ``valve_follows`` with the
    supervisor's event count (an event's ``seq``, the status's ``supervisor.events``); the
    message with the highest count wins, as the two topics may arrive in either order.
    Without any (a plant without a supervisor's word): True, the controller as before."""

    def __init__(self) -> None:
        self.follows = True
        self.seq = -1

    def on_message(self, text: str) -> bool | None:
        """Take one message (JSON text); the new value if it changed, else None."""
        try:
            data = json.loads(text)
        except ValueError:
            return None
        if not isinstance(data, dict):
            return None
        if "supervisor" in data:                        # plant_status
            sup = data["supervisor"]
            if not isinstance(sup, dict):
                return None
            follows, seq = sup.get("valve_follows"), sup.get("events")
        else:                                           # a safety event
            follows, seq = data.get("valve_follows"), data.get("seq")
        if not isinstance(follows, bool) or not isinstance(seq, int) or isinstance(seq, bool) or seq < self.seq:
            return None
        self.seq = seq
        if follows == self.follows:
            return None
        self.follows = follows
        return follows
