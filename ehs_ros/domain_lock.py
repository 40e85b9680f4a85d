"""One loop per ROS domain: an exclusive lock file per domain id, shared by every process of
this machine that starts a loop (``ehs-ros run``, the test harness's Listener).

``flock`` on ``<tmp>/ehs_ros-domain-locks/domain-<id>.lock``: taken before the domain is
probed for other nodes, so two processes racing for one domain never both pass; the kernel
releases it when the process ends, even on SIGKILL. Plain Python, no ROS.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

from .errors import ConfigError

LOCK_DIR_NAME = "ehs_ros-domain-locks"


class DomainLockError(ConfigError):
    """The lock directory or file cannot be created."""


class DomainLock:
    """An exclusive lock on one ROS domain id among the ``ehs-ros run`` of this machine
    (flock on ``<tmp>/ehs_ros-domain-locks/domain-<id>.lock``; the kernel releases it when
    the process ends, even on SIGKILL)."""

    def __init__(self, domain: int, fd: int, path: Path) -> None:
        self.domain = domain
        self._fd = fd
        self.path = path

    @staticmethod
    def directory() -> Path:
        return Path(tempfile.gettempdir()) / LOCK_DIR_NAME

    @classmethod
    def acquire(cls, domain: int) -> "DomainLock | None":
        """The lock, or None if another process holds it."""
        directory = cls.directory()
        try:
            directory.mkdir(mode=0o1777, exist_ok=True)
            if directory.stat().st_uid == os.getuid():
                directory.chmod(0o1777)   # every user's runs share the domains
        except OSError as exc:
            raise DomainLockError(f"cannot create the domain lock directory {directory}: {exc.strerror}") from None
        path = directory / f"domain-{domain}.lock"
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise DomainLockError(f"cannot open the domain lock {path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        return cls(domain, fd, path)

    @classmethod
    def holder(cls, domain: int) -> str:
        try:
            return (cls.directory() / f"domain-{domain}.lock").read_text().strip() or "?"
        except OSError:
            return "?"

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)   # closing drops the flock
            self._fd = -1
