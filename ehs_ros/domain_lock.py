"""One loop per ROS namespace per domain: lock files per domain id and namespace, shared by
every process of this machine that starts a loop (``ehs-ros run``, the test harness's Listener).

``flock`` on ``<tmp>/ehs_ros-domain-locks/domain-<id>.lock``: a whole domain is taken with an
exclusive lock on it (the Listener; ``DomainLock.acquire(domain)``); a loop in one namespace
(``ehs-ros run --namespace``; ``DomainLock.acquire(domain, namespace)``) takes it shared, and
``domain-<id>@<namespace>.lock`` exclusive, so loops in different namespaces share a domain
and two loops never share a namespace. Taken before the domain is probed for other nodes, so
two processes racing for one domain (or namespace) never both pass; the kernel releases the
locks when the process ends, even on SIGKILL. Plain Python, no ROS.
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
    """A lock on one ROS domain id, or on one namespace of it, among the loops of this machine
    (see the module's docstring; the kernel releases it when the process ends, even on
    SIGKILL)."""

    def __init__(self, domain: int, fd: int, path: Path, namespace: str | None = None,
                 namespace_fd: int = -1) -> None:
        self.domain = domain
        self.namespace = namespace
        self._fd = fd
        self._namespace_fd = namespace_fd
        self.path = path

    @staticmethod
    def directory() -> Path:
        return Path(tempfile.gettempdir()) / LOCK_DIR_NAME

    @staticmethod
    def _namespace_file(domain: int, namespace: str) -> str:
        # '.' is not allowed in a ROS namespace: the file name is unique per namespace
        return f"domain-{domain}@{namespace.replace('/', '.')}.lock"

    @classmethod
    def acquire(cls, domain: int, namespace: str | None = None) -> DomainLock | None:
        """The lock, or None if another process holds it: ``namespace`` None takes the whole
        domain (refused while any loop holds a namespace of it); a namespace (absolute, e.g.
        ``/rig1`` or ``/``) takes that namespace only (refused while the whole domain or that
        namespace is held)."""
        lock = cls._open(domain, f"domain-{domain}.lock", fcntl.LOCK_SH if namespace else fcntl.LOCK_EX)
        if lock is None or namespace is None:
            return lock
        ns_lock = cls._open(domain, cls._namespace_file(domain, namespace), fcntl.LOCK_EX)
        if ns_lock is None:
            lock.release()
            return None
        lock.namespace = namespace
        lock._namespace_fd, ns_lock._fd = ns_lock._fd, -1
        return lock

    @classmethod
    def _open(cls, domain: int, file_name: str, mode: int) -> DomainLock | None:
        directory = cls.directory()
        try:
            directory.mkdir(mode=0o1777, exist_ok=True)
            if directory.stat().st_uid == os.getuid():
                directory.chmod(0o1777)   # every user's runs share the domains
        except OSError as exc:
            raise DomainLockError(f"cannot create the domain lock directory {directory}: {exc.strerror}") from None
        path = directory / file_name
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise DomainLockError(f"cannot open the domain lock {path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return None
        if mode == fcntl.LOCK_EX:    # the holder's pid, for the message of a refused run
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        return cls(domain, fd, path)

    @classmethod
    def holder(cls, domain: int, namespace: str | None = None) -> str:
        """The pid written by the exclusive holder of the domain (or of its ``namespace``)."""
        name = f"domain-{domain}.lock" if namespace is None else cls._namespace_file(domain, namespace)
        try:
            return (cls.directory() / name).read_text().strip() or "?"
        except OSError:
            return "?"

    def release(self) -> None:
        for attr in ("_namespace_fd", "_fd"):
            fd = getattr(self, attr)
            if fd >= 0:
                os.close(fd)   # closing drops the flock
                setattr(self, attr, -1)
