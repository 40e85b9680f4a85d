"""One loop per ROS namespace per domain: lock files per domain id and namespace, shared by
every process of this machine that starts a loop (``ehs-ros run``, the test harness's Listener).

``flock`` on ``<tmp>/ehs_ros-domain-locks/domain-<id>.lock``: a whole domain is taken with an
exclusive lock on it (the Listener; ``DomainLock.acquire(domain)``); a loop in one namespace
(``ehs-ros run --namespace``; ``DomainLock.acquire(domain, namespace)``) takes it shared, and
``domain-<id>@<namespace>.lock`` exclusive, so loops in different namespaces share a domain
and two loops never share a namespace. Taken before the domain is probed for other nodes, so
two processes racing for one domain (or namespace) never both pass; the kernel releases the
locks when the process ends, even on SIGKILL: a lock file left behind by a killed run holds
nothing (only its last holder's pid, for the messages). A process that passes the lock's file
descriptors to its children (``ehs-ros run`` to its nodes) keeps the lock held until the last
of them ends. The files are made writable by every user (one user's runs do not lock out
another's).

:func:`bound_domains` is the cheap first look at a domain before the probe of its graph: the
domains on which a DDS participant of this host has bound its UDP ports (the RTPS well-known
ports, the same for every DDS vendor), read from ``/proc/net/udp``. Plain Python, no ROS.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
from pathlib import Path

from .errors import ConfigError

LOCK_DIR_NAME = "ehs_ros-domain-locks"

#: RTPS well-known ports (DDS-RTPS 2.x, 9.6.1.1): domain d uses the UDP ports
#: PORT_BASE + DOMAIN_GAIN * d + [0, DOMAIN_GAIN) (discovery and user traffic, multicast and
#: per-participant unicast, PARTICIPANT_GAIN = 2 per participant id).
RTPS_PORT_BASE = 7400
RTPS_DOMAIN_GAIN = 250
#: The ports of domains above this reach into Linux's ephemeral range (32768..): ambiguous.
RTPS_MAX_UNAMBIGUOUS_DOMAIN = 100


class DomainLockError(ConfigError):
    """The lock directory or file cannot be created."""


def bound_domains(tables: tuple[str, ...] = ("/proc/net/udp", "/proc/net/udp6")) -> set[int]:
    """The ROS domain ids (0..RTPS_MAX_UNAMBIGUOUS_DOMAIN) on which some process of this host
    (of this network namespace) has bound an RTPS port: a DDS participant is there, whether or
    not discovery has shown its nodes yet. Empty when the tables cannot be read (not Linux)."""
    domains: set[int] = set()
    for table in tables:
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if len(fields) < 2 or ":" not in fields[1]:
                continue
            try:
                port = int(fields[1].rsplit(":", 1)[1], 16)
            except ValueError:
                continue
            domain = (port - RTPS_PORT_BASE) // RTPS_DOMAIN_GAIN
            if port >= RTPS_PORT_BASE and 0 <= domain <= RTPS_MAX_UNAMBIGUOUS_DOMAIN:
                domains.add(domain)
    return domains


def process_alive(pid: str) -> bool:
    """True if ``pid`` (as written in a lock file) names a running process of this host."""
    if not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True        # another user's process
    return True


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
        writable = True
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except PermissionError:
            # another user's file, not writable to us (made by an older version): flock needs
            # no write access, only the holder's pid is not recorded
            writable = False
            try:
                fd = os.open(path, os.O_RDONLY)
            except OSError as exc:
                raise DomainLockError(f"cannot open the domain lock {path}: {exc.strerror}") from None
        except OSError as exc:
            raise DomainLockError(f"cannot open the domain lock {path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return None
        if writable:
            try:
                if os.fstat(fd).st_uid == os.getuid():
                    os.fchmod(fd, 0o666)     # every user's runs lock the same files (no umask)
                if mode == fcntl.LOCK_EX:    # the holder's pid, for the message of a refused run
                    os.ftruncate(fd, 0)
                    os.write(fd, f"{os.getpid()}\n".encode())
            except OSError:
                pass                         # the lock holds all the same; only the pid is lost
        return cls(domain, fd, path)

    @classmethod
    def holder(cls, domain: int, namespace: str | None = None) -> str:
        """The pid written by the exclusive holder of the domain (or of its ``namespace``)."""
        name = f"domain-{domain}.lock" if namespace is None else cls._namespace_file(domain, namespace)
        try:
            return (cls.directory() / name).read_text().strip() or "?"
        except OSError:
            return "?"

    def fds(self) -> tuple[int, ...]:
        """The open lock file descriptors: passed to a child process (``pass_fds``), they keep
        the lock held until the child ends too."""
        return tuple(fd for fd in (self._fd, self._namespace_fd) if fd >= 0)

    def release(self) -> None:
        for attr in ("_namespace_fd", "_fd"):
            fd = getattr(self, attr)
            if fd >= 0:
                os.close(fd)   # closing drops the flock
                setattr(self, attr, -1)
