"""The realtime plant's command path: which command may reach the valve, and when.

Plain Python, no ROS. Times are integer ns of the system clock, the time base of the plant's
realtime stamps. A command answers a sample the plant published: its stamp must be one the
plant has already published (a later stamp is not an answer, it is refused and counted), newer
than the last applied command's (keep-last-1) and not older than the supervisor's stale
timeout; then the :class:`~ehs_ros.loop.supervisor.Supervisor` (pairing, saturation, slew
limit, arming, the pairing token) decides the voltage. The watchdog (no fresh command within the stale timeout:
neutral) is the supervisor's :meth:`~ehs_ros.loop.supervisor.Supervisor.watchdog`, which the
node calls on every tick.
"""

from __future__ import annotations

from typing import Any

from .supervisor import Supervisor


class RealtimeCommands:
    """See the module docstring."""

    def __init__(self, supervisor: Supervisor):
        self.supervisor = supervisor
        self.last_published_ns: int | None = None
        self.future_stamps = 0
        self.received = 0

    def published(self, stamp_ns: int) -> None:
        """The plant published a sample stamped ``stamp_ns``."""
        self.last_published_ns = stamp_ns

    def on_command(self, now_ns: int, token: float | None, stamp_ns: int, u_V: float,
                   publishers: int = 1) -> float | None:
        """The voltage to apply now, or None (refused, stale, superseded, unpaired). ``token``:
        the command's pairing token (None: none); ``publishers``: the command reader's matched
        publisher count."""
        self.received += 1
        if self.last_published_ns is None or stamp_ns > self.last_published_ns:
            self.future_stamps += 1
            self.supervisor.counters["refused_unknown_stamp"] += 1
            return None
        return self.supervisor.command(now_ns, token, u_V, stamp_ns=stamp_ns, publishers=publishers)

    def describe(self) -> dict[str, Any]:
        c = self.supervisor.counters
        return {"commands_received": self.received, "refused_unknown_stamp": self.future_stamps,
                "dropped_stale": c["dropped_stale"], "dropped_not_newer": c["dropped_not_newer"],
                "watchdog_neutral": c["watchdog_neutral"],
                "applied_command_age_max_s": self.supervisor.status()["applied_command_age_max_s"]}
