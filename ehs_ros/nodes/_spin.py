"""The one start/stop/spin harness of every node process (plant, controller, recorder, replay).

:func:`run_node` is each node's ``main``: it installs the SIGINT/SIGTERM handler, initializes
rclpy in a context of its own (without rclpy's signal handlers), builds the node object,
starts it, spins it until its ``stop`` future completes (a signal, the end of the run, a
fault), lets it finish (drain, final status acknowledged by the readers) and tears down.
After the teardown SIGINT/SIGTERM are ignored (only the interpreter's exit is left).
Exit codes: the node's ``exit_code`` (0 on a clean stop, 1 after a run-time failure); a
configuration error is one line on stderr and exit code 2; an unexpected exception while
spinning is one line on stderr and exit code 1 (the node still finishes: valve neutral, bag
closed).

The node object (``factory(context)``) has:

- ``node``: the rclpy node (any executor can ``add_node()`` it; the composed mode does);
- ``stop``: an rclpy Future; completing it ends the spin;
- ``exit_code`` (int) and ``executor_kind`` (``events`` or ``single_threaded``);
- ``start()``: after construction (e.g. the lifecycle autostart), may raise a ConfigError;
- ``after_stop(spin_once, signals)``: optional, once the spin ended (the recorder drains here,
  spinning with ``spin_once(timeout_s)``);
- ``finish()``: never raises; ``destroy()``.

Spinning is in slices (:data:`SPIN_SLICE_S`): rclpy's ``EventsExecutor.spin()`` neither
dispatches nor returns on SIGINT in this rclpy (7.1.x), and a Python signal handler only runs
between callbacks, so both executor kinds are driven through ``spin_until_future_complete``
with a short timeout, which does both.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any
from collections.abc import Callable, Sequence

from ..errors import EhsError, error_line, exit_code_of

SPIN_SLICE_S = 0.05
EXECUTORS = ("events", "single_threaded")


class StopSignals:
    """SIGINT/SIGTERM: counted, and every attached stop future is completed (with the
    signal's name). A signal that came before a future was attached completes it at once."""

    def __init__(self) -> None:
        self.count = 0
        self.signum: int | None = None
        self._futures: list[Any] = []
        self._previous: dict[int, Any] = {}

    def __call__(self, signum: int, _frame: object) -> None:
        self.count += 1
        if self.signum is None:
            self.signum = signum
        for future in self._futures:
            if not future.done():
                future.set_result(signal.Signals(signum).name)

    def attach(self, future: Any) -> None:
        self._futures.append(future)
        if self.signum is not None and not future.done():
            future.set_result(signal.Signals(self.signum).name)

    def install(self) -> None:
        """Handle SIGINT and SIGTERM (main thread only: elsewhere nothing is installed)."""
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def ignore_from_now(self) -> None:
        """Ignore SIGINT/SIGTERM from now on (where they were handled): the node has stopped
        safely and only the interpreter's exit is left (seconds with numba and DDS loaded; a
        launcher's SIGTERM then must not turn a clean exit into exit code -15)."""
        for sig in self._previous:
            signal.signal(sig, signal.SIG_IGN)
        self._previous = {}


def exit_on_signals_while_starting(node_name: str) -> None:
    """A node module run as its process's main program, before its imports (numba, rclpy: a
    few seconds): SIGINT/SIGTERM then end the process at once with one line and exit code 0,
    not a KeyboardInterrupt traceback from inside an import (nothing has started yet: no ROS
    node, no valve command, no bag). :func:`run_node` installs the real handling."""
    import os

    def leave(signum: int, _frame: object) -> None:
        os.write(2, f"{node_name}: stopped by {signal.Signals(signum).name} while starting (nothing had "
                    "started)\n".encode())
        os._exit(0)

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, leave)


def init_context(argv: Sequence[str] | None) -> Any:
    """A fresh rclpy context initialized with ``argv`` (ROS arguments after --ros-args),
    without rclpy's own signal handlers (:class:`StopSignals` handles them)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(args=list(sys.argv if argv is None else argv), context=context,
               signal_handler_options=SignalHandlerOptions.NO)
    return context


def make_executor(kind: str, context: Any = None) -> Any:
    """'events' (rclpy.experimental.EventsExecutor) or 'single_threaded'."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == "single_threaded":
        from rclpy.executors import SingleThreadedExecutor
        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor {kind!r} unknown; allowed: {', '.join(EXECUTORS)}")


def spin_once(executor: Any, timeout_s: float) -> None:
    """Run the callbacks that are ready for up to ``timeout_s``."""
    from rclpy.task import Future

    executor.spin_until_future_complete(Future(), timeout_sec=timeout_s)


def spin(executor: Any, node: Any, stop: Any) -> None:
    """Spin ``node`` on ``executor`` until the rclpy future ``stop`` is done, its context
    shuts down or SIGINT; the node is removed from the executor at the end."""
    from rclpy.executors import ExternalShutdownException

    executor.add_node(node)
    try:
        while node.context.ok() and not stop.done():
            executor.spin_until_future_complete(stop, timeout_sec=SPIN_SLICE_S)
    except (ExternalShutdownException, KeyboardInterrupt):
        pass
    finally:
        try:
            executor.remove_node(node)
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass


def run_node(node_name: str, factory: Callable[[Any], Any], argv: Sequence[str] | None, *,
             config_errors: tuple[type[BaseException], ...] = ()) -> int:
    """Run one node process (see the module docstring); the process exit code.

    An EhsError of ``factory`` or ``start()`` is one line on stderr, ``<node_name>: error: ...``
    (:func:`ehs_ros.errors.error_line`, the CLI's shape too), and its class's exit code
    (ConfigError: 2); ``config_errors``: other exceptions reported so, with exit code 2.
    """
    reported: tuple[type[BaseException], ...] = (EhsError, *config_errors)
    signals = StopSignals()
    signals.install()       # before rclpy loads (seconds): a SIGINT meanwhile stops the node, no traceback
    try:
        import rclpy

        try:
            context = init_context(argv)
        except Exception as exc:  # noqa: BLE001 - e.g. malformed --ros-args
            print(error_line(node_name, f"cannot initialize ROS: {exc}"), file=sys.stderr, flush=True)
            return 2
        obj = None
        executor = None
        try:
            try:
                obj = factory(context)
                signals.attach(obj.stop)
                obj.start()
            except reported as exc:
                print(error_line(node_name, exc), file=sys.stderr, flush=True)
                if obj is not None:
                    obj.finish()
                return exit_code_of(exc) if isinstance(exc, EhsError) else 2
            executor = make_executor(getattr(obj, "executor_kind", "events"), context)
            try:
                spin(executor, obj.node, obj.stop)
                after = getattr(obj, "after_stop", None)
                if after is not None and context.ok():
                    executor.add_node(obj.node)
                    after(lambda timeout_s: spin_once(executor, timeout_s), signals)
            except KeyboardInterrupt:
                pass
            except Exception as exc:  # noqa: BLE001 - one line; the node still finishes below
                print(error_line(node_name, f"while running: {type(exc).__name__}: {exc}"), file=sys.stderr,
                      flush=True)
                obj.exit_code = 1
            obj.finish()
            return int(obj.exit_code)
        except KeyboardInterrupt:
            return 0
        finally:
            if executor is not None:
                try:
                    executor.shutdown()
                except Exception:  # noqa: BLE001 - best effort at shutdown
                    pass
            if obj is not None:
                obj.destroy()
            rclpy.try_shutdown(context=context)
    finally:
        signals.ignore_from_now()
