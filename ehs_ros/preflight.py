"""Checks made before the work starts: output paths that can be written, work that can finish.

Outputs follow one rule (:func:`refuse_existing`): no command overwrites an existing file unless
``--force`` is given (:func:`add_force_argument`); the results are then written atomically.

A command calls these right after parsing its options, so a bad ``--out`` or ``--json``, an
empty metrics window or a run that would never finish is refused in one line (ConfigError,
exit 2) before minutes of simulation, not after them. Each message names the option, the bad
value and what is allowed.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ._atomic import write_text_atomic
from .errors import ConfigError, RunError
from .model import substeps_for
from .validation import check_number

# A command refuses more RK4 substeps than this in total: at the ~2-4 million substeps per
# second the offline simulator reaches on one core, 1e10 is already one to two hours.
MAX_TOTAL_SUBSTEPS = 10_000_000_000
MAX_SUBSTEPS_PER_PERIOD = 1_000_000   # more per control period is a typo, not a plan
SUBSTEPS_PER_S_ESTIMATE = 3.0e6       # for the message only: how long the refused work would take
BYTES_PER_SAMPLE = 9 * 8              # one recorded row of the simulator (9 float64 columns)
MEMORY_FRACTION = 0.5                 # of the machine's RAM that one run's samples may take


def _describe(error: OSError) -> str:
    return error.strerror or str(error)


def _creatable_dir(path: Path, option: str, shown: Path | None = None) -> None:
    """Make ``path`` (and its parents) a directory, or say why it cannot be one."""
    shown = shown or path
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{option} {shown}: " + ("exists and is not a directory" if shown == path
                          else f"cannot be created, {path} is not a directory"))
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"{option} {shown}: cannot be created, {parent} is not a directory")
            break
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"{option} {shown}: cannot create the directory {path}: "
                          f"{_describe(exc)}") from None


def _probe(directory: Path, option: str, shown: Path) -> None:
    """Create and remove a file in ``directory`` (what os.access cannot tell for root or NFS)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".ehs-write-check-", dir=directory)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ConfigError(f"{option} {shown}: cannot write in {directory}: {_describe(exc)}") from None


FORCE_HELP = "overwrite output files that exist already (without it, a command refuses to overwrite any file)"


def add_force_argument(parser: argparse.ArgumentParser) -> None:
    """The ``--force`` option of every command that writes files (one name, one meaning)."""
    parser.add_argument("--force", action="store_true", help=FORCE_HELP)


def refuse_existing(path: str | Path, option: str, force: bool) -> None:
    """The one rule for outputs: no command overwrites an existing file unless ``--force`` is
    given. ``path`` existing (a file, a link, anything) is refused, naming it, before the work."""
    path = Path(path)
    if not force and (path.exists() or path.is_symlink()):
        raise ConfigError(f"{option} {path}: already exists; give another path, or --force to overwrite")


def output_dir(path: str | Path, option: str, shown: str | Path | None = None, *, files: Sequence[str] = (),
               force: bool = False) -> Path:
    """``path`` as a directory the command can write into (created now if missing); the
    messages name ``shown`` (default ``path``: e.g. the directory to be made inside it).
    ``files``: the names the command will write into it; one that exists is refused
    (:func:`refuse_existing`) unless ``force``."""
    path = Path(path)
    _creatable_dir(path, option, None if shown is None else Path(shown))
    for name in files:
        refuse_existing(path / name, option, force)
    _probe(path, option, Path(shown) if shown is not None else path)
    return path


def contained(base: str | Path, *parts: str, option: str) -> Path:
    """``base/parts...`` after resolving (``..``, symbolic links), refused unless it is inside
    ``base`` (resolved): the one check that a path built from a user's name stays under its
    output directory. Every writer of a user-named path takes its path from here."""
    root = Path(base).resolve()
    try:
        target = root.joinpath(*parts).resolve()
    except ValueError as exc:              # an embedded NUL byte
        raise ConfigError(f"{option} {Path(base).joinpath(*parts)!s}: {exc}") from None
    if target != root and root not in target.parents:
        raise ConfigError(f"{option} {Path(base).joinpath(*parts)!s}: resolves to {target}, outside {root}; "
                          "a name must stay inside its output directory")
    return target


def output_file(path: str | Path, option: str, *, force: bool = False) -> Path:
    """``path`` as a file the command can create (its directory is created now); an existing
    file is refused unless ``force`` (:func:`refuse_existing`), then it will be replaced."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path}: is a directory; give a file path, e.g. "
                          f"{path / 'results.json'}")
    if str(path).endswith(os.sep):
        raise ConfigError(f"{option} {path}: ends with '{os.sep}'; give a file path")
    refuse_existing(path, option, force)
    _creatable_dir(path.parent, option, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{option} {path}: exists and is not writable")
    _probe(path.parent, option, path)
    return path


def check_substeps_per_period(tau_s: float, max_substep_s: float, option: str = "--max-substep") -> int:
    """RK4 substeps per control period (model.substeps_for), refused above MAX_SUBSTEPS_PER_PERIOD."""
    check_number(option, max_substep_s, minimum=0.0, min_open=True, unit="s")
    n = substeps_for(tau_s, max_substep_s)
    if n > MAX_SUBSTEPS_PER_PERIOD:
        raise ConfigError(
            f"{option}={max_substep_s!r} s with tau={tau_s!r} s: {n} RK4 substeps per control "
            f"period; at most {MAX_SUBSTEPS_PER_PERIOD} are allowed (each period would cost "
            f"{_duration_text(n / SUBSTEPS_PER_S_ESTIMATE)}, the run would not finish); give at least "
            f"tau/{MAX_SUBSTEPS_PER_PERIOD} = {tau_s / MAX_SUBSTEPS_PER_PERIOD:.3g} s")
    return n


def _duration_text(seconds: float) -> str:
    for unit, size in (("days", 86400.0), ("hours", 3600.0), ("minutes", 60.0)):
        if seconds >= size:
            return f"about {seconds / size:.3g} {unit}"
    return f"about {seconds:.3g} s"


def check_work(total_substeps: float, what: str, *, largest_run_samples: float = 0.0) -> None:
    """Refuse work that would never finish (more than MAX_TOTAL_SUBSTEPS RK4 substeps) or whose
    largest run would not fit in memory (its samples over MEMORY_FRACTION of the RAM).

    ``what`` describes the work in the options' words, e.g. "--duration=1e9 s at tau=1e-5 s".
    """
    if not math.isfinite(total_substeps) or total_substeps > MAX_TOTAL_SUBSTEPS:
        raise ConfigError(
            f"{what}: {total_substeps:.3g} RK4 substeps in all; at most {MAX_TOTAL_SUBSTEPS:.0e} "
            f"are allowed (at ~{SUBSTEPS_PER_S_ESTIMATE:.0e} substeps/s it would take "
            f"{_duration_text(total_substeps / SUBSTEPS_PER_S_ESTIMATE)}); shorten the duration "
            "or use a larger tau or --max-substep")
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    needed = largest_run_samples * BYTES_PER_SAMPLE
    if needed > MEMORY_FRACTION * ram:
        raise ConfigError(
            f"{what}: one run records {largest_run_samples:.3g} samples ({needed / 1e9:.3g} GB); "
            f"at most {MEMORY_FRACTION * ram / 1e9:.3g} GB (half this machine's RAM) are allowed; "
            "shorten the duration or use a larger tau")


#: A recorded message of a per-step topic takes about this much of a bag [B], its MCAP record,
#: chunk and index overhead included: 152 B on average on a lockstep run of 3001 samples (six
#: per-step topics, 910 B per sample), rounded up so that the estimate errs on the large side.
BAG_BYTES_PER_STEP_MESSAGE = 200
#: Kept free besides the bag (its metadata.yaml rewrites, the logs, the figure) [B].
DISK_RESERVE_BYTES = 64 * 2**20


def check_disk_space(directory: str | Path, rate_hz: float, duration_s: float, per_step_topics: int,
                     what: str) -> int:
    """Refuse a run whose bag will not fit: ``rate_hz * duration_s`` samples, each one message
    on each of ``per_step_topics`` topics of BAG_BYTES_PER_STEP_MESSAGE, plus DISK_RESERVE_BYTES,
    against the free space of ``directory``'s file system (and the file-size limit RLIMIT_FSIZE
    of this process, which its children inherit). Returns the estimate [B]."""
    import resource

    needed = rate_hz * duration_s * per_step_topics * BAG_BYTES_PER_STEP_MESSAGE
    try:
        stat = os.statvfs(directory)
    except OSError:
        return int(needed)
    free = stat.f_bavail * stat.f_frsize
    if needed + DISK_RESERVE_BYTES > free:
        raise ConfigError(f"{what}: the bag needs about {needed / 1e9:.3g} GB ({rate_hz * duration_s:.3g} samples x "
                          f"{per_step_topics} topics x ~{BAG_BYTES_PER_STEP_MESSAGE} B) and {directory} has "
                          f"{free / 1e9:.3g} GB free; shorten the duration, lower the rate or free disk space")
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and needed > limit:
        raise ConfigError(f"{what}: the bag needs about {needed / 1e6:.3g} MB and the file-size limit (ulimit -f) "
                          f"is {limit / 1e6:.3g} MB; shorten the duration or raise the limit")
    return int(needed)


def check_window_has_samples(window_start_s: float, duration_s: float, tau_s: float,
                             what: str) -> None:
    """Refuse a metrics window t >= window_start_s that holds no sample (samples at k*tau,
    k = 0 .. round(duration/tau) - 1)."""
    n_steps = int(round(duration_s / tau_s))
    last = (n_steps - 1) * tau_s
    if n_steps < 1 or last < window_start_s:
        raise ConfigError(
            f"{what}: the metrics window t >= {window_start_s:g} s holds no sample (with "
            f"tau={tau_s:g} s and duration {duration_s:g} s the last sample is at {last:g} s); "
            "give a longer duration or a smaller tau")


def write_results(path: Path, text: str, what: str) -> Path:
    """Write the results of finished work to ``path`` atomically (temporary file + rename).

    If that fails after all (a disk filled during the run), the results are not lost: they
    go to a file in the system's temporary directory, and RunError (exit 1) says where.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return write_text_atomic(path, text, mode=0o644)
    except OSError as exc:
        fd, rescue = tempfile.mkstemp(prefix=f"ehs-ros-{path.stem}-", suffix=path.suffix)
        with os.fdopen(fd, "w", encoding="utf-8") as stream:
            stream.write(text)
        raise RunError(f"cannot write the {what} to {path}: {_describe(exc)}; they were saved to "
                       f"{rescue} instead") from None
