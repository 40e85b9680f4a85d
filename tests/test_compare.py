"""`ehs-ros compare` and read_run on bags this project's recorder did not write.

Bags are made in the tests with rosbags' Writer (ehs_ros.study.synthetic): rosbag2 v8 and v9,
MCAP and sqlite3, split into several files, under a namespace, without metadata.yaml, with a
known e(t) and u(t), so the metrics have closed forms computed here independently of
ehs_ros.metrics."""

from __future__ import annotations

import base64
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from ehs_ros import cli
from ehs_ros.runs import RunReadError, read_run
from ehs_ros.study.synthetic import write_series_bag

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TAU = 1e-3
N = 2001                                   # samples k = 0..2000, t = k*TAU
E0, T_DECAY = 0.01, 0.2                    # e(t) = E0*exp(-t/T_DECAY) [m]
U_AMP = 5.0                                # u alternates +U_AMP, -U_AMP each sample [V]
SCENARIO2 = {"amplitude_m": 0.05, "frequency_rad_per_s": 0.2 * math.pi, "offset_m": 0.02}


def _series(n: int = N, tau: float = TAU, e0: float = E0) -> dict[str, np.ndarray]:
    t = np.arange(n) * tau
    y_d = 0.05 * np.sin(0.2 * math.pi * t) + 0.02
    e = e0 * np.exp(-t / T_DECAY)
    u = np.where(np.arange(n) % 2 == 0, U_AMP, -U_AMP)
    return {"t": t, "e": e, "u": u, "y_d": y_d, "y": y_d + e, "e_dot": -e / T_DECAY, "e_ddot": e / T_DECAY ** 2,
            "P1": np.full(n, 4.7e6), "P2": np.full(n, 9.3e6)}


def _controller(law: str = "levant", tau: float = TAU) -> dict:
    return {"law": law, "tau_s": tau, "reference": SCENARIO2, "activation_delay_s": 0.5, "mode": "lockstep",
            "derivative_source": "ideal", "gains": {"alpha": 100.0}, "parameters_file": "plant_table1.yaml"}


def _bag(path: Path, law: str = "levant", **kwargs) -> Path:
    series = kwargs.pop("series", None) or _series()
    return write_series_bag(path, series, _controller(law, kwargs.pop("tau", TAU)),
                            {"mode": "lockstep", "parameters_file": "plant_table1.yaml"}, **kwargs)


def _compare(tmp_path: Path, *bags: Path, extra: tuple[str, ...] = ()) -> tuple[int, dict, Path]:
    out = tmp_path / "out"
    code = cli.main(["compare", *map(str, bags), "--out", str(out), "--no-progress", *extra])
    data = json.loads((out / "compare.json").read_text()) if (out / "compare.json").exists() else {}
    return code, data, out


def test_known_error_gives_the_known_metrics(tmp_path):
    """Scenario 2's window is t >= 0.55 s: samples 550..2000 (1451 of them)."""
    bag = _bag(tmp_path / "known")
    code, data, out = _compare(tmp_path, bag)
    assert code == 0
    (run,) = data["runs"]
    m = run["metrics"]
    q = math.exp(-TAU / T_DECAY)
    n_win = N - 550
    mean_abs = E0 * (q ** 550 - q ** N) / (1.0 - q) / n_win              # geometric series
    assert m["mean_abs_error_m"] == pytest.approx(mean_abs, rel=1e-9)
    # |e| < 1e-4 m from t > T*ln(E0/1e-4) = 0.92103 s: the first sample after is 0.922 s
    assert m["convergence_time_s"] == pytest.approx(0.922, abs=1e-12)
    mean_u = U_AMP / n_win                                                # 726 of +5 V, 725 of -5 V
    assert m["var_u"] == pytest.approx(U_AMP ** 2 - mean_u ** 2, rel=1e-12)
    assert m["u_total_variation_per_s"] == pytest.approx(2 * U_AMP / TAU, rel=1e-9)
    assert m["samples"] == N
    # The run matches the paper's scenario 2: the paper's Levant numbers stand beside ours.
    assert run["settings"]["scenario"] == "2"
    assert run["paper"] == {"mean_abs_error_m": 6.3077e-4, "convergence_time_s": 1.33}
    md = (out / "table.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| known |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "levant" and cells[3] == "2" and cells[4] == "1e-03"
    assert cells[6] == format(mean_abs, ".3g") and cells[7] == "0.000631" and cells[8] == "0.922"
    csv = (out / "table.csv").read_text().splitlines()
    header = csv[0].split(",")
    values = dict(zip(header, csv[1].split(",")))
    assert float(values["mean_abs_error_m"]) == pytest.approx(mean_abs, rel=1e-12)
    assert float(values["paper_mean_abs_error_m"]) == 6.3077e-4


@pytest.mark.parametrize("version, storage, parts, namespace, compression", [
    (9, "mcap", 1, "", None), (8, "mcap", 1, "", None), (9, "sqlite3", 1, "", None), (8, "sqlite3", 1, "", None),
    (9, "mcap", 3, "", None), (8, "sqlite3", 2, "/rig1", None), (9, "mcap", 2, "/rig1", None),
    (9, "mcap", 2, "", "file"), (8, "sqlite3", 1, "", "file"), (9, "mcap", 1, "", "message"),
])
def test_third_party_bags_read_and_compare(tmp_path, version, storage, parts, namespace, compression):
    series = _series()
    bag = _bag(tmp_path / f"v{version}_{storage}_{parts}", series=series, version=version, storage=storage,
               split_parts=parts, namespace=namespace, compression=compression)
    files = sorted(p.name for p in bag.iterdir() if p.suffix in (".mcap", ".db3", ".zstd"))
    assert len(files) == parts
    assert all(f.endswith(".zstd") for f in files) == (compression == "file")
    run = read_run(bag)                                   # namespace found by itself
    assert run.namespace == (namespace or "/")
    np.testing.assert_array_equal(run.diagnostics["e_m"], series["e"])
    np.testing.assert_array_equal(run.diagnostics["u_V"], series["u"])
    np.testing.assert_array_equal(run.joint_state["y_m"], series["y"])
    np.testing.assert_array_equal(run.valve_voltage["u_V"], series["u"])
    np.testing.assert_array_equal(run.chamber_pressure["P2_Pa"], series["P2"])
    assert run.joint_state["stamp_ns"][-1] == (N - 1) * 1_000_000
    assert run.controller_settings["law"] == "levant"
    if namespace:
        assert read_run(bag, namespace=namespace).namespace == namespace
        with pytest.raises(RunReadError, match="no loop in namespace '/rig2'; loops found in: /rig1"):
            read_run(bag, namespace="/rig2")
    code, data, _ = _compare(tmp_path, bag)
    assert code == 0 and data["runs"][0]["metrics"]["samples"] == N


def test_directory_without_metadata_and_a_single_storage_file(tmp_path):
    bag = _bag(tmp_path / "split", split_parts=2)
    (bag / "metadata.yaml").unlink()
    run = read_run(bag)
    assert run.message_counts["diagnostics"] == N
    single = _bag(tmp_path / "single")
    (mcap,) = single.glob("*.mcap")
    assert read_run(mcap).message_counts["joint_state"] == N


def test_message_counts_hold_every_per_step_topic() -> None:
    """Chamber pressures and the clock too (a bag of the former absolute names: /ehs/... and /clock)."""
    run = read_run(Path(__file__).resolve().parents[1] / "bags" / "samples" / "levant-s2")
    assert run.message_counts == {"diagnostics": 3001, "joint_state": 3001, "valve_voltage": 3001,
                                  "chamber_pressure_a": 3001, "chamber_pressure_b": 3001, "clock": 3001,
                                  "controller_settings": 1, "plant_settings": 1}


def _foreign_bag(path: Path) -> Path:
    """Another robot's bag: a turtle's velocity commands, nothing of the loop."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    Twist, Vector3 = ts.types["geometry_msgs/msg/Twist"], ts.types["geometry_msgs/msg/Vector3"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/turtle1/cmd_vel", "geometry_msgs/msg/Twist", typestore=ts)
        for k in range(10):
            msg = Twist(linear=Vector3(x=1.0, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.1 * k))
            writer.write(conn, 1_000 + k, ts.serialize_cdr(msg, Twist.__msgtype__))
    return path


def test_unusable_runs_are_named_with_the_reason_and_the_rest_compared(tmp_path, capsys):
    good = _bag(tmp_path / "good")
    other = _bag(tmp_path / "other", law="optimal_reaching")
    turtle = _foreign_bag(tmp_path / "turtle")
    truncated = _bag(tmp_path / "halved")
    (mcap,) = truncated.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    missing = tmp_path / "nowhere"
    code, data, out = _compare(tmp_path, good, turtle, truncated, missing, other)
    assert code == 0
    assert [r["run"] for r in data["runs"]] == ["good", "other"]
    reasons = {Path(s["source"]).name: s["reason"] for s in data["skipped"]}
    assert set(reasons) == {"turtle", "halved", "nowhere"}
    assert "not an ehs_ros run" in reasons["turtle"] and "/turtle1/cmd_vel" in reasons["turtle"]
    assert mcap.name in reasons["halved"] and re.search("damaged|truncated", reasons["halved"], re.IGNORECASE)
    assert "does not exist" in reasons["nowhere"]
    err = capsys.readouterr().err
    assert "left out" in err and "turtle" in err
    html = (out / "report.html").read_text()
    assert "Left out" in html and "/turtle1/cmd_vel" in html
    # Nothing comparable at all: one clear line, exit 2.
    code = cli.main(["compare", str(turtle), str(missing), "--out", str(tmp_path / "none"), "--no-progress"])
    assert code == 2
    assert "no comparable run" in capsys.readouterr().err


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_truncated_bag_error_names_the_file(tmp_path, storage):
    bag = _bag(tmp_path / "cut", storage=storage)
    (file,) = [p for p in bag.iterdir() if p.suffix in (".mcap", ".db3")]
    file.write_bytes(file.read_bytes()[:5000])
    with pytest.raises(RunReadError) as info:
        read_run(bag)
    message = str(info.value)
    assert str(bag) in message and file.name in message
    assert re.search("damaged|truncated|corrupt", message, re.IGNORECASE)
    assert "\n" not in message


def test_runs_of_different_rates_and_lengths_share_a_time_axis(tmp_path):
    """A 1 kHz run of 2 s against a 500 Hz run of 1.5 s of the same smooth e(t): the
    difference is taken on the 500 Hz samples of the overlap, where it is zero up to the
    interpolation of nothing (the 500 Hz samples are 1 kHz samples)."""
    fast = _bag(tmp_path / "fast")
    slow = _bag(tmp_path / "slow", series=_series(n=751, tau=2e-3), tau=2e-3)
    shifted = _bag(tmp_path / "shifted", series=_series(e0=2 * E0))
    code, data, out = _compare(tmp_path, fast, slow, shifted)
    assert code == 0
    diffs = {d["run"]: d for d in data["differences"]}
    assert diffs["slow"]["points"] == 751 and diffs["slow"]["period_s"] == pytest.approx(2e-3)
    assert diffs["slow"]["max_abs_e_diff_m"] == pytest.approx(0.0, abs=1e-15)
    assert diffs["shifted"]["points"] == N
    assert diffs["shifted"]["max_abs_e_diff_m"] == pytest.approx(E0, rel=1e-12)      # at t = 0
    assert diffs["shifted"]["max_abs_u_diff_V"] == 0.0


def test_report_html_is_self_contained_with_the_table_and_every_figure(tmp_path):
    a = _bag(tmp_path / "lev")
    b = _bag(tmp_path / "orr", law="optimal_reaching", series=_series(e0=0.5 * E0))
    code, data, out = _compare(tmp_path, a, b)
    assert code == 0
    html = (out / "report.html").read_text()
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == ["compare_derivatives.png", "compare_difference.png", "compare_e.png", "compare_output.png",
                    "compare_pressures.png", "compare_u.png"]
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)
    assert sorted(name for name, _ in images) == pngs
    for name, blob in images:
        assert base64.b64decode(blob) == (out / name).read_bytes()
    # nothing fetched from elsewhere: no external sources, links or scripts
    assert not re.search(r'(src|href)="(?!data:)', html) and "<script" not in html
    table = html[html.index('<table class="metrics">'):html.index("</table>")]
    for label in ("lev", "orr"):
        assert f"<td>{label}</td>" in table
    assert "0.000631" in table and "8.07e-11" in table                   # the paper beside ours
    for setting in ("levant", "optimal_reaching", "plant_table1.yaml", "ideal", "lockstep", "tau_s"):
        assert setting in html


def test_figures_are_drawn(tmp_path):
    import matplotlib.image as mpimg

    code, _, out = _compare(tmp_path, _bag(tmp_path / "a"), _bag(tmp_path / "b", series=_series(e0=2 * E0)))
    assert code == 0
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == PNG_MAGIC
        image = mpimg.imread(png)
        assert image.shape[1] > 800 and float(np.std(image[..., :3])) > 0.01, png.name


def test_directory_of_bags_is_expanded(tmp_path):
    shelf = tmp_path / "shelf"
    shelf.mkdir()
    _bag(shelf / "one")
    _bag(shelf / "two", law="quasi_continuous")
    (shelf / "notes.txt").write_text("not a bag")
    code, data, _ = _compare(tmp_path, shelf, extra=("--no-figures",))
    assert code == 0
    assert [r["run"] for r in data["runs"]] == ["one", "two"]


def test_settings_from_custom_data_when_the_settings_topics_are_missing(tmp_path):
    custom = {"controller.law": "pid", "controller.tau_s": "0.001", "controller.reference": json.dumps(SCENARIO2),
              "controller.activation_delay_s": "0.5"}
    bag = write_series_bag(tmp_path / "nosettings", _series(), None, None, custom_data=custom)
    run = read_run(bag)
    assert run.message_counts["controller_settings"] == 0
    assert run.controller_settings["law"] == "pid" and run.tau_s == 1e-3
    code, data, _ = _compare(tmp_path, bag, extra=("--no-figures",))
    assert data["runs"][0]["settings"]["scenario"] == "2"


def test_recorded_bags_compare(tmp_path):
    """The committed sample bags (recorded by ehs-ros run) compare, each matched to scenario 2."""
    samples = Path(__file__).resolve().parents[1] / "bags" / "samples"
    if not samples.is_dir():
        pytest.skip("bags/samples not generated")
    code, data, out = _compare(tmp_path, samples)
    assert code == 0
    assert sorted(r["settings"]["law"] for r in data["runs"]) == ["levant", "optimal_reaching", "quasi_continuous"]
    assert all(r["settings"]["scenario"] == "2" and r["paper"] is not None for r in data["runs"])
    assert all(r["metrics"]["samples"] == 3001 for r in data["runs"])


def test_bad_options(tmp_path, capsys):
    bag = _bag(tmp_path / "x")
    assert cli.main(["compare", str(bag), "--tolerance", "0", "--out", str(tmp_path / "o")]) == 2
    assert "tolerance" in capsys.readouterr().err
    shutil.rmtree(tmp_path / "o", ignore_errors=True)


def test_reproduce_and_sweep_write_the_shared_html_report(tmp_path):
    """One report layer: reproduce and sweep write report.html (table, embedded figures) and
    CSV/JSON through ehs_ros.study.report, like compare."""
    out = tmp_path / "rep"
    assert cli.main(["reproduce", "--scenario", "2", "--duration", "0.6", "--tau", "1e-4", "--laws",
                     "optimal_reaching", "--out", str(out), "--no-progress"]) == 0
    html = (out / "report.html").read_text()
    assert '<table class="metrics">' in html and "8.07e-11" in html
    assert html.count("data:image/png;base64,") == len(list(out.glob("*.png"))) == 5
    assert (out / "table.csv").read_text().startswith("scenario,law,tau_s,solver,mean_abs_error_m,")
    out = tmp_path / "sw"
    assert cli.main(["sweep", "--taus", "5e-5,1e-4", "--duration", "0.6", "--window-start", "0.3", "--laws",
                     "optimal_reaching", "--no-chain", "--out", str(out), "--no-progress"]) == 0
    html = (out / "report.html").read_text()
    assert '<td class="num">1e-04</td>' in html and html.count("data:image/png;base64,") == 1


def test_long_reads_show_a_progress_bar(tmp_path, monkeypatch, capsys):
    from ehs_ros import runs

    bag = _bag(tmp_path / "long")
    monkeypatch.setattr(runs, "PROGRESS_MIN_MESSAGES", 1000)       # 2001 samples = ~10k messages
    read_run(bag, progress=True)
    err = capsys.readouterr().err
    assert "reading long" in err and "msg" in err
    read_run(bag, progress=False)
    assert capsys.readouterr().err == ""


def test_readers_order_by_the_header_stamp_not_by_log_time(tmp_path):
    """rosbag2's log_time is the receive time: messages of a busy loop may be received (and
    stored) out of stamp order. The series come out in stamp order all the same."""
    import random

    from ehs_ros.bag import BagWriter, TopicMetadata
    from ehs_ros.bag.reader import open_bag

    source = _bag(tmp_path / "source")
    with open_bag(source) as bag:
        messages = list(bag.messages())
        types = {name: info.type for name, info in bag.topics.items()}
        custom = dict(bag.custom_data)
    rng = random.Random(7)
    shuffled = messages[:]
    rng.shuffle(shuffled)
    start = messages[0].log_time_ns
    with BagWriter(tmp_path / "shuffled") as writer:
        writer.set_custom_data(custom)
        handles = {name: writer.add_topic(TopicMetadata(name, type_)) for name, type_ in types.items()}
        for i, m in enumerate(shuffled):        # log times in the shuffled order
            writer.write(handles[m.topic], m.data, start + i * 1000, start + i * 1000)
    a, b = read_run(source), read_run(tmp_path / "shuffled")
    from ehs_ros.bag.cdr import header_stamp_ns

    with open_bag(tmp_path / "shuffled") as bag:     # stored in log-time order: not stamp order
        stamps = [header_stamp_ns(m.data) for m in bag.messages(topics=["plant/joint_state"])]
    assert stamps != sorted(stamps)
    for series in ("diagnostics", "joint_state", "valve_voltage"):
        for column, values in getattr(a, series).items():
            if column != "received_s":
                np.testing.assert_array_equal(getattr(b, series)[column], values, err_msg=f"{series}.{column}")
    assert b.metrics(window_start_s=0.0)["mean_abs_error_m"] == a.metrics(window_start_s=0.0)["mean_abs_error_m"]
