"""Taking a ROS domain for a loop (ehs_ros.domain_lock, ehs-ros run's domain search) on a busy
machine: lock files left by killed processes hold nothing, a lock passed to a child lasts as
long as the child, the cheap look at the RTPS ports, a search over every domain that passes
over the taken ones without a probe, a probe that reads its answer among the DDS library's
own output, and one clear line (exit 1) when no domain is free. ROS-free except the last
test, which SIGKILLs a real ``ehs-ros run``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ehs_ros import cli
from ehs_ros.commands import run as run_command
from ehs_ros.domain_lock import (RTPS_DOMAIN_GAIN, RTPS_MAX_UNAMBIGUOUS_DOMAIN, RTPS_PORT_BASE, DomainLock,
                                 bound_domains, process_alive)
from ehs_ros.nodes._harness import random_domain_id

ROOT = Path(__file__).resolve().parents[1]


def _private_id() -> int:
    """A domain id no run uses (only the lock file matters)."""
    return 100 + random_domain_id() * 1000 + random_domain_id()


_HOLD = """
import sys, time
from ehs_ros.domain_lock import DomainLock
lock = DomainLock.acquire(int(sys.argv[1]), sys.argv[2] or None)
print("held" if lock is not None else "refused", flush=True)
time.sleep(600)
"""


def _holder(domain: int, namespace: str = "") -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(domain), namespace], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
    return proc


def test_a_lock_left_by_a_killed_process_holds_nothing() -> None:
    domain = _private_id()
    proc = _holder(domain, "/rig1")
    try:
        assert DomainLock.acquire(domain, "/rig1") is None
        assert DomainLock.holder(domain, "/rig1") == str(proc.pid)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    stale = DomainLock.directory() / f"domain-{domain}@.rig1.lock"
    assert stale.exists()                                     # the file is left behind ...
    assert not process_alive(DomainLock.holder(domain, "/rig1"))
    again = DomainLock.acquire(domain, "/rig1")               # ... and holds nothing
    assert again is not None
    again.release()


def test_a_lock_passed_to_a_child_is_held_until_the_child_ends_and_every_user_can_open_it() -> None:
    domain = _private_id()
    lock = DomainLock.acquire(domain, "/")
    assert lock is not None
    for path in DomainLock.directory().glob(f"domain-{domain}*.lock"):
        assert path.stat().st_mode & 0o666 == 0o666, path     # whatever the umask
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], pass_fds=lock.fds())
    try:
        lock.release()                                        # this process lets go (or is killed) ...
        assert DomainLock.acquire(domain, "/") is None        # ... the child still holds it
        child.send_signal(signal.SIGKILL)
        child.wait()
        again = DomainLock.acquire(domain, "/")
        assert again is not None
        again.release()
    finally:
        child.kill()
        child.wait()


def test_the_refusal_says_when_the_holder_has_exited_and_its_nodes_are_still_stopping(tmp_path: Path) -> None:
    domain = _private_id()
    lock = DomainLock.acquire(domain, "/")
    assert lock is not None
    try:
        # the holder's pid as a killed ehs-ros run leaves it: a process that no longer exists
        dead = subprocess.Popen([sys.executable, "-c", "pass"])
        dead.wait()
        (DomainLock.directory() / f"domain-{domain}@..lock").write_text(f"{dead.pid}\n")
        with pytest.raises(run_command.ConfigError, match="has exited .*retry in a few seconds"):
            run_command._take_domain(domain, "/")
    finally:
        lock.release()


def test_bound_domains_reads_the_rtps_ports_of_the_udp_tables(tmp_path: Path) -> None:
    table = tmp_path / "udp"
    header = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
    rows = [(0x0100007F, RTPS_PORT_BASE + 10),                         # domain 0, participant 0
            (0, RTPS_PORT_BASE + RTPS_DOMAIN_GAIN * 42 + 11 + 2 * 3),  # domain 42, participant 3
            (0, RTPS_PORT_BASE + RTPS_DOMAIN_GAIN * 100),              # domain 100 (multicast)
            (0, 7000), (0, 53), (0, 40000)]                            # not RTPS / ephemeral range
    table.write_text(header + "".join(f"   {i}: {addr:08X}:{port:04X} 00000000:0000 07 0\n"
                                      for i, (addr, port) in enumerate(rows)))
    assert bound_domains((str(table), str(tmp_path / "missing"))) == {0, 42, 100}


def test_bound_domains_sees_a_socket_bound_on_a_domains_port() -> None:
    free = sorted(set(range(1, RTPS_MAX_UNAMBIGUOUS_DOMAIN + 1)) - bound_domains())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for domain in free:
        try:
            sock.bind(("127.0.0.1", RTPS_PORT_BASE + RTPS_DOMAIN_GAIN * domain + 10))
            break
        except OSError:
            continue
    else:
        pytest.skip("every domain's port is bound")
    try:
        assert domain in bound_domains()
    finally:
        sock.close()


def test_the_probe_reads_its_answer_among_the_dds_librarys_own_lines() -> None:
    noisy = ("2026-12-15 02:30:00.123 [RTPS_TRANSPORT_SHM Error] Failed init_port fastrtps_port7411: "
             "open_and_lock_file failed -> Function open_port_internal\n"
             f"{run_command._PROBE_MARK}[\"/rig1/plant\"]\n")
    assert run_command._probe_answer(noisy) == ["/rig1/plant"]
    assert run_command._probe_answer(f"{run_command._PROBE_MARK}[]\n") == []
    assert run_command._probe_answer("[]\n") is None                # no marked line: no answer
    assert run_command._probe_answer("Segmentation fault\n") is None


def test_the_search_passes_over_bound_and_locked_domains_without_probing(monkeypatch: pytest.MonkeyPatch) -> None:
    """All but two domains have DDS ports bound, one of the two is locked by another
    process: the search probes the last one only, even though 8 random tries would rarely
    find it."""
    held = _holder_domain = None
    free, locked = 37, 73
    monkeypatch.setattr(run_command, "bound_domains", lambda: set(range(0, 101)) - {free, locked})
    probed: list[int] = []

    def probe(domain: int, *_a: object, **_k: object) -> tuple[list[str] | None, str]:
        probed.append(domain)
        return [], ""

    monkeypatch.setattr(run_command, "_probe", probe)
    held = _holder(locked)
    try:
        _holder_domain = DomainLock.acquire(locked)
        assert _holder_domain is None                           # taken by the other process
        lock = run_command._take_domain(None)
        try:
            assert lock.domain == free and probed == [free]
        finally:
            lock.release()
    finally:
        held.kill()
        held.wait()


def test_no_free_domain_is_one_line_naming_why_and_what_to_do(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setattr(run_command, "bound_domains", lambda: set(range(1, 91)))
    # a lock directory of its own: a run or test elsewhere on the machine holding a domain
    # lock would change the counts below
    monkeypatch.setattr(DomainLock, "directory", staticmethod(lambda: tmp_path / "locks"))
    calls: list[int] = []

    def probe(domain: int, *_a: object, **_k: object) -> tuple[list[str] | None, str]:
        calls.append(domain)
        if len(calls) % 2:
            return None, "the probe did not finish within 120 s (machine overloaded?)"
        return ["/other/plant"], ""

    monkeypatch.setattr(run_command, "_probe", probe)
    code = cli.main(["run", "--duration", "1", "--out", str(tmp_path / "bag"), "--no-figure"])
    err = capsys.readouterr().err
    assert code == 1, err
    (line,) = err.strip().splitlines()
    assert "no free ROS domain" in line and "--domain-id" in line and "--namespace" in line, line
    assert "90 with DDS participants" in line and "5 showing nodes" in line and "5 probe(s) failed" in line, line
    assert "overloaded" in line, line
    assert len(calls) == 10 and len(set(calls)) == 10                  # each domain once, 91..100
    assert not (tmp_path / "bag").exists()


@pytest.mark.ros
@pytest.mark.slow
def test_a_killed_run_leaves_no_node_behind_and_its_domain_is_free_again(tmp_path: Path) -> None:
    """kill -9 of ehs-ros run while the lifecycle manager waits for the plant: every node
    process it started ends on its own (the manager at once; none is left on the domain),
    the namespace stays locked while they stop, and a run takes the domain again after."""
    lock = run_command._take_domain(None)
    domain = lock.domain
    lock.release()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    run = subprocess.Popen([sys.executable, "-m", "ehs_ros.cli", "run", "--mode", "realtime", "--duration", "60",
                            "--domain-id", str(domain), "--no-figure", "--out", str(tmp_path / "bag")],
                           env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp_path)
    children: dict[int, str] = {}
    managers: list[int] = []
    try:
        deadline = time.monotonic() + 180
        log = tmp_path / "bag.logs" / "recorder.log"
        while time.monotonic() < deadline and not (log.exists() and "recording" in log.read_text(errors="replace")):
            assert run.poll() is None, "the run ended before its recorder started"
            time.sleep(0.2)
        ps = subprocess.run(["ps", "-ww", "-o", "pid=,args=", "--ppid", str(run.pid)], capture_output=True, text=True)
        children = {int(line.split()[0]): line for line in ps.stdout.strip().splitlines()}
        managers = [pid for pid, line in children.items() if "lifecycle_client" in line]
        assert len(managers) == 1 and len(children) >= 2, children   # the manager and the recorder at least
    finally:
        run.send_signal(signal.SIGKILL)
        run.wait()
    nodes = [pid for pid in children if pid not in managers]
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and any(process_alive(str(pid)) for pid in nodes):
        time.sleep(0.2)
    # the manager (killed with its parent) is gone by the time the nodes have stopped: it
    # would otherwise finish the request it was waiting on first (up to a minute on the domain)
    alive = [pid for pid in children if process_alive(str(pid))]
    for pid in alive:                                               # never leave a process behind
        os.kill(pid, signal.SIGKILL)
    assert not alive, f"still running once the nodes had stopped: {[children[pid] for pid in alive]}"
    again = run_command._take_domain(domain, "/")                   # lock free, no node left on the domain
    again.release()
