"""A run that would not fit on the disk is refused before it starts; a disk that fills (or a
file-size limit hit) during the run stops it cleanly: the valve neutral, the bag closed as far
as it can be, the loss counted exactly (what the bag's files really hold), one honest line,
no rclpy stack frames and no "complete" (issue 18).
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from ehs_ros import cli, preflight

ROOT = Path(__file__).resolve().parents[1]


class _Statvfs:
    def __init__(self, free_bytes: int) -> None:
        self.f_frsize = 4096
        self.f_bavail = free_bytes // 4096


def test_a_run_whose_bag_will_not_fit_is_refused_before_it_starts(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(os, "statvfs", lambda _path: _Statvfs(500 * 2**20))      # 500 MiB free
    # 1000 Hz x 1000 s x 6 per-step topics x 200 B = 1.2 GB
    assert cli.main(["run", "--duration", "1000", "--out", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert err.startswith("ehs-ros run: error: --duration=1000 s at --rate=1000 Hz: the bag needs about 1.2 GB"), err
    assert "0.524 GB free" in err
    assert not (tmp_path / "bag").exists() and not list(tmp_path.iterdir())     # nothing made
    # what fits passes (the estimate, in bytes)
    assert preflight.check_disk_space(tmp_path, 1000.0, 10.0, 6, "x") == 12_000_000


def test_a_file_size_limit_below_the_bag_is_refused_before_it_starts(tmp_path, monkeypatch):
    monkeypatch.setattr(resource, "getrlimit", lambda _kind: (1_000_000, resource.RLIM_INFINITY))
    with pytest.raises(preflight.ConfigError, match=r"^x: the bag needs about 12 MB and the file-size limit "
                                                    r"\(ulimit -f\) is 1 MB"):
        preflight.check_disk_space(tmp_path, 1000.0, 10.0, 6, "x")


def _recorder_pid(parent: int, deadline: float) -> int | None:
    while time.monotonic() < deadline:
        for pid in subprocess.run(["ps", "-o", "pid=", "--ppid", str(parent)], capture_output=True,
                                  text=True).stdout.split():
            try:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if b"ehs_ros.nodes.recorder" in cmdline or b"ehs-recorder" in cmdline:
                return int(pid)
        time.sleep(0.1)
    return None


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_file_size_limit_hit_during_the_run_stops_it_cleanly_and_counts_the_loss(tmp_path):
    """The recorder's file-size limit is lowered (prlimit) once it records, as a disk that
    fills during the run: the run passed its check before (the limit came later)."""
    from ehs_ros.bag.verify import scan_file
    from ehs_ros.nodes._harness import random_domain_id

    bag = tmp_path / "bag"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    proc = subprocess.Popen([sys.executable, "-m", "ehs_ros.cli", "run", "--duration", "30", "--no-composed",
                             "--no-figure", "--out", str(bag), "--domain-id", str(random_domain_id())],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pid = _recorder_pid(proc.pid, time.monotonic() + 120.0)
        assert pid is not None, "no recorder process"
        log = tmp_path / "bag.logs" / "recorder.log"
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and "recording" not in (log.read_text() if log.exists() else ""):
            time.sleep(0.1)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (1_000_000, 1_000_000))
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=60)
    logs = {p.stem: p.read_text() for p in (tmp_path / "bag.logs").glob("*.log")}
    everything = out + err + "".join(logs.values())
    assert proc.returncode == 1, (out, err)
    for text in ("Traceback", 'File "', "Exception in", "bag complete"):
        assert text not in everything, (text, everything)
    recorder = logs["recorder"]
    assert "recorder: error: cannot write the bag (File too large [EFBIG]) after " in recorder, recorder
    readable = sum(scan_file(f).health.messages for f in sorted(bag.glob("*.mcap")))   # an independent count
    (line,) = [x for x in recorder.splitlines() if "the bag could not be closed" in x]
    assert f"(File too large [EFBIG]): {readable} of " in line and " messages taken are readable, " in line, line
    assert "recorder: WARNING: BAG INCOMPLETE" in recorder
    assert "valve neutral" in logs["plant"], logs["plant"]
    record = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["custom_data"]
    completeness = json.loads(record["ehs_ros.completeness"])
    assert completeness["complete"] is False
    assert any("could not be written whole" in p for p in completeness["problems"])
    assert "ehs-ros run: error: recorder stopped during the run" in err
