"""Robustness campaigns (ehs_ros.campaign): spec validation, determinism across workers and the
cache, resumption, a killed worker, the results table and the HTML report.

The campaigns here are tiny (scenario 1, 0.2 s at tau = 1e-4 s: 2,000 control steps a run) so
that the Dask local cluster's start dominates; no assertion depends on timing.
"""

from __future__ import annotations

import base64
import html
import json
import os
import re
import signal

import numpy as np
import pytest

from ehs_ros import cli
from ehs_ros.campaign.engine import Engine, ResultCache
from ehs_ros.campaign.runner import core_fingerprint, run_config
from ehs_ros.campaign.spec import build_settings, parse_spec
from ehs_ros.campaign.study import STARTING_WORKERS, read_results, run_campaign, write_results
from ehs_ros.config import ConfigError
from ehs_ros.control import ControllerSettings, Reference
from ehs_ros.metrics import RunningSummary, summarize
from ehs_ros.simulator import SimulationSettings, simulate, simulate_in_pieces
from ehs_ros.validation import check_period

SMALL = {
    "name": "small", "seed": 7, "laws": ["levant", "optimal_reaching"], "scenario": 1, "tau_s": 1e-4,
    "duration_s": 0.2, "tolerance_m": 1e-3,
    "grid": {"levant.beta2": [10.0, 20.0]},
    "monte_carlo": {"samples": 3, "parameters": {
        "Be": {"distribution": "uniform", "relative": 0.3},
        "m": {"distribution": "normal", "relative_std": 0.1, "min": 100.0},
        "y0": {"distribution": "uniform", "low": -0.005, "high": 0.005}}},
    "criteria": {"converged_within_s": 0.1, "max_error_after_convergence_m": 1e-3, "no_end_stop": True,
                 "max_abs_u_V": 100.0},
}


def _spec(data=None):
    return parse_spec(dict(SMALL if data is None else data), "small.yaml", core_fingerprint())


def _physics(rows):
    return [{k: v for k, v in r.items() if k != "git_revision"} for r in rows]


@pytest.fixture(scope="module")
def two_worker_run(tmp_path_factory):
    spec = _spec()
    cache = ResultCache(tmp_path_factory.mktemp("cache2"))
    outcome = run_campaign(spec, cache, lambda: Engine(workers=2, batch=1), progress=False)
    return spec, cache, outcome


# ============================================================================ metrics in pieces
@pytest.mark.parametrize("seed", range(6))
def test_running_summary_equals_summarize_whole_and_in_pieces(seed):
    """Any split gives the whole-array numbers bit for bit (one sequential compensated
    accumulator), and they agree with plain numpy reductions to 1e-12 relative.
    Random errors around the tolerance, including a last-sample dip (not convergence)."""
    rng = np.random.default_rng(seed)
    n = 500
    t = np.arange(n) * 1e-3
    e = rng.choice([1e-5, 2e-3], size=n, p=[0.7, 0.3]) * rng.uniform(0.5, 1.0, n)
    if seed % 3 == 0:
        e[-1] = 1e-5
        e[-2] = 5e-3            # only the last sample inside: not converged
    if seed % 3 == 1:
        e[200:] = 1e-6          # converged at t = 0.2
    u = rng.uniform(-100, 100, n)
    edd = rng.normal(size=n)
    kwargs = dict(window_start_s=0.05, tolerance_m=1e-3, activation_s=0.03, tau_s=1e-3)
    whole = summarize(t, e, u, edd, **kwargs)
    rs = RunningSummary(**kwargs).add(t, e, u, edd).result()
    assert rs == whole
    for size in (1, 7, 64, 499):
        r = RunningSummary(**kwargs)
        for i in range(0, n, size):
            r.add(t[i:i + size], e[i:i + size], u[i:i + size], edd[i:i + size])
        got = r.result()
        assert got.keys() == whole.keys()
        assert got == whole, size
    w = t >= 0.05
    assert whole["mean_abs_error_m"] == pytest.approx(np.mean(np.abs(e[w])), rel=1e-12)
    assert whole["rms_error_m"] == pytest.approx(np.sqrt(np.mean(e[w] ** 2)), rel=1e-12)
    assert whole["var_u"] == pytest.approx(np.var(u[w]), rel=1e-12)
    assert whole["u_total_variation_per_s"] == pytest.approx(np.sum(np.abs(np.diff(u[w]))) / (t[w][-1] - t[w][0]),
                                                             rel=1e-12)


def test_simulate_in_pieces_is_simulate_bit_for_bit():
    s = SimulationSettings(ControllerSettings(law="quasi_continuous", period=check_period(1e-4),
                                              reference=Reference(offset_m=0.01),
                                              activation_delay_s=0.05), duration_s=0.3, decimate=3)
    whole = simulate(s).data
    pieces = np.concatenate([p.copy() for p in simulate_in_pieces(s, 97)])
    assert np.array_equal(whole, pieces)


def test_a_run_outcome_equals_the_core_metrics_of_simulate():
    spec = _spec()
    run = spec.runs[6]                      # optimal reaching: converges within the 0.2 s
    outcome = run_config(run.config, chunk_samples=300)
    r = simulate(build_settings(run.config))
    c = run.config
    m = summarize(r.t, r.e, r.u, r.e_ddot, window_start_s=c["window_start_s"], tolerance_m=c["tolerance_m"],
                  activation_s=c["activation_delay_s"])
    assert m["convergence_time_s"] is not None
    for k in ("mean_abs_error_m", "max_abs_error_m", "convergence_time_s", "var_u", "u_total_variation_per_s",
              "max_abs_error_after_convergence_m", "rms_e_ddot_after_convergence_m_per_s2"):
        assert outcome[k] == m[k], k           # the same accumulator, in the loop or on arrays
    assert outcome["max_abs_u_V"] == np.max(np.abs(r.u))
    steady = r.t >= c["steady_state_from_s"]
    assert outcome["max_abs_error_steady_m"] == np.max(np.abs(r.e[steady]))
    assert outcome["error"] is None


# ============================================================================ the spec
def test_spec_expands_grid_times_monte_carlo_with_reproducible_draws():
    spec = _spec()
    # levant: 2 beta2 values, optimal_reaching: 1 point; 3 draws each
    assert len(spec.runs) == 9
    assert [r.config["law"] for r in spec.runs] == ["levant"] * 6 + ["optimal_reaching"] * 3
    assert sorted({r.config["gains"]["beta2"] for r in spec.runs[:6]}) == [10.0, 20.0]
    draws = [r.config["plant"]["beta_e_Pa"] for r in spec.runs if r.grid_point == 0]
    assert len(set(draws)) == 3 and all(4.9e8 <= d <= 9.1e8 for d in draws)
    # the same draws on every grid point (common random numbers), the same on a second parse
    assert [r.config["plant"] for r in spec.runs if r.grid_point == 2] == [
        r.config["plant"] for r in spec.runs if r.grid_point == 0]
    assert [r.hash for r in _spec().runs] == [r.hash for r in spec.runs]
    # extending the sample count keeps the earlier runs (and so their cache entries)
    bigger = dict(SMALL, monte_carlo=dict(SMALL["monte_carlo"], samples=5))
    assert {r.hash for r in spec.runs} <= {r.hash for r in _spec(bigger).runs}


@pytest.mark.parametrize("change, key", [
    ({"lawz": ["levant"]}, "'lawz'"),
    ({"laws": ["levant", "bang_bang"]}, "bang_bang"),
    ({"tau_s": -1e-4}, "tau_s"),
    ({"scenario": 9}, "scenario"),
    ({"derivative_source": "oracle"}, "derivative_source"),
    ({"grid": {"levant.beta7": [1.0]}}, "grid.levant.beta7"),
    ({"grid": {"Bee": [1.0]}}, "grid.Bee"),
    ({"grid": {"levant.alpha": [-5.0]}}, "alpha"),
    ({"monte_carlo": {"samples": 0, "parameters": {"Be": {"distribution": "uniform", "relative": 0.1}}}},
     "monte_carlo.samples"),
    ({"monte_carlo": {"samples": 2, "parameters": {"Be": {"distribution": "gauss", "std": 1.0}}}},
     "monte_carlo.parameters.Be.distribution"),
    ({"monte_carlo": {"samples": 2, "parameters": {"Be": {"distribution": "uniform", "relative": 0.1,
                                                          "sigma": 2}}}}, "'sigma'"),
    ({"monte_carlo": {"samples": 20, "parameters": {"m": {"distribution": "normal", "std": 1e6}}}}, "m_kg"),
    ({"criteria": {"converged_within": 0.1}}, "'converged_within'"),
    ({"criteria": {"no_end_stop": "yes"}}, "criteria.no_end_stop"),
    ({"report": {"metric": "speed"}}, "report.metric"),
    ({"seed": None}, "seed"),
    ({"duration_s": 0.0}, "duration_s"),
])
def test_invalid_spec_is_refused_naming_the_key(change, key):
    data = dict(SMALL, **change)
    if "lawz" in change:
        data["laws"] = SMALL["laws"]
    with pytest.raises(ConfigError) as info:
        _spec(data)
    assert key in str(info.value), str(info.value)


@pytest.mark.parametrize("name", ["../../../escape", "a/b", "a\\b", "..", ".", "x\x00y", "tab\tname", ""])
def test_a_campaign_name_that_is_not_one_plain_path_component_is_refused(name, tmp_path, monkeypatch, capsys):
    """The name makes out/campaign/<name>: '../../../escape' wrote outside out/ (issue 18)."""
    work = tmp_path / "a" / "b" / "c"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    (work / "spec.yaml").write_text(json.dumps({"name": name, "laws": ["levant"]}))   # JSON is YAML
    assert cli.main(["campaign", "spec.yaml", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"spec.yaml: name={name!r}: must be a plain name" in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b", "c", "spec.yaml"]


def test_a_path_built_from_a_name_must_stay_inside_its_directory(tmp_path):
    from ehs_ros import preflight

    assert preflight.contained(tmp_path, "x", option="name") == (tmp_path / "x").resolve()
    (tmp_path / "link").symlink_to(tmp_path.parent)                  # a link out is refused too
    for parts in (("..", "x"), ("link", "x"), ("a\x00",)):
        with pytest.raises(ConfigError, match="^name "):
            preflight.contained(tmp_path, *parts, option="name")


def test_invalid_spec_via_the_cli_exits_2_before_anything_runs(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("laws: [levant]\nmonte_carlo: {samples: 2, parameters: {Ps: {distribution: uniform}}}\n"
                    "seed: 1\n")
    out = tmp_path / "out"
    assert cli.main(["campaign", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "monte_carlo.parameters.Ps" in err and err.count("\n") == 1
    assert not (out / "cache").exists()


# ============================================================================ engine, cache
def test_one_and_two_workers_and_the_cache_give_identical_results(two_worker_run, tmp_path):
    spec, cache2, outcome2 = two_worker_run
    assert outcome2.computed == 9 and outcome2.missing == 0
    # one worker with tasks sized by work (the default: several runs a task), two with one run a task
    one = run_campaign(spec, ResultCache(tmp_path / "cache1"), lambda: Engine(workers=1), progress=False)
    assert one.computed == 9
    assert _physics(one.rows) == _physics(outcome2.rows)
    again = run_campaign(spec, cache2, lambda: pytest.fail("the engine must not start"), progress=False)
    assert again.computed == 0 and again.cached == 9
    assert again.rows == outcome2.rows
    # rows are in the spec's order with the full parameter set and the revision
    assert [r["hash"] for r in outcome2.rows] == [r.hash for r in spec.runs]
    row = outcome2.rows[0]
    for col in ("law", "scenario", "tau_s", "derivative_source", "gain.levant.beta2", "plant.beta_e_Pa",
                "plant.m_kg", "plant.y0_m", "mean_abs_error_m", "convergence_time_s", "passed", "git_revision"):
        assert col in row, col
    assert row["git_revision"]


def test_results_table_parquet_and_csv_round_trip(two_worker_run, tmp_path):
    _, _, outcome = two_worker_run
    for fmt in ("parquet", "csv"):
        path = write_results(outcome.rows, tmp_path / "results", fmt)
        assert path.suffix == f".{fmt}"
        back = read_results(path)
        assert len(back) == len(outcome.rows)
        for a, b in zip(back, outcome.rows):
            for k, v in b.items():
                if isinstance(v, float) or v is not None and k not in ("scenario",):
                    assert a[k] == v, (fmt, k)


def test_identifier_columns_read_back_as_text_whatever_they_look_like(tmp_path):
    """A git revision such as 3e2270693976 (or a hash of digits) is not a number."""
    rows = [{"hash": "12345678", "git_revision": "3e2270693976", "mean_abs_error_m": 1.5e-4},
            {"hash": "00ff", "git_revision": "1e5", "mean_abs_error_m": None}]
    back = read_results(write_results(rows, tmp_path / "ids", "csv"))
    assert [(r["hash"], r["git_revision"]) for r in back] == [("12345678", "3e2270693976"), ("00ff", "1e5")]
    assert back[0]["mean_abs_error_m"] == 1.5e-4 and back[1]["mean_abs_error_m"] is None


def test_interrupted_campaign_resumes_with_only_the_missing_runs(tmp_path):
    spec = _spec()
    cache = ResultCache(tmp_path / "cache")
    seen = []

    def interrupt_after_three(key):
        seen.append(key)
        if len(seen) == 3:
            raise KeyboardInterrupt

    flushed = []
    real_flush = cache.flush
    cache.flush = lambda: (flushed.append(len(seen)), real_flush())[1]   # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        run_campaign(spec, cache, lambda: Engine(workers=2, batch=1), progress=False, on_result=interrupt_after_three)
    assert all(k in cache for k in seen)
    assert flushed == [3]            # the entries written before the interrupt were made durable
    # a torn entry (a crash mid-write before the rename would leave only a temp file; a
    # truncated file must not count either)
    victim = next(r.hash for r in spec.runs if r.hash not in seen)
    cache.path(victim).parent.mkdir(parents=True, exist_ok=True)
    cache.path(victim).write_text('{"hash": "' + victim + '", "outco')
    resumed = run_campaign(spec, cache, lambda: Engine(workers=2, batch=1), progress=False)
    assert resumed.cached == 3 and resumed.computed == 6 and resumed.missing == 0


def _worker_settings():
    import dask
    return (os.environ.get("NUMBA_NUM_THREADS"), dask.config.get("distributed.worker.profile.enabled"),
            dask.config.get("distributed.worker.memory.monitor-interval"))


def test_workers_compile_the_loop_once_not_per_task(tmp_path):
    """After the warm-up every worker holds one compiled loop per law, and running the tasks
    (several per worker, both laws; sized by work) compiles nothing more; the workers run
    single-threaded, without Dask's profiler, and the client's Dask settings are restored after."""
    import dask
    from dask.distributed import get_task_stream

    from ehs_ros.campaign.engine import plan_batches, run_cost
    from ehs_ros.campaign.runner import compiled_loops
    spec = _spec()
    items = [(r.hash, r.config) for r in spec.runs]
    results = {}
    before = dask.config.get("distributed.worker.profile.enabled")
    with Engine(workers=2) as engine:
        engine.warm_up({c["law"] for _, c in items})
        after_warm_up = engine.client.run(compiled_loops)
        with get_task_stream(engine.client) as stream:
            tasks: list[int] = []
            engine.map(items, lambda key, outcome, timing: results.setdefault(key, outcome), tasks.append)
        after_tasks = engine.client.run(compiled_loops)
        settings = engine.client.run(_worker_settings)
    assert dask.config.get("distributed.worker.profile.enabled") == before
    assert len(results) == len(items) == 9
    sizes = plan_batches([run_cost(c) for _, c in items], 2)
    assert len(stream.data) == len(sizes) and 2 < len(sizes) < 9     # some tasks of several runs
    assert sorted(tasks) == sorted(sizes)                          # on_task: each task's runs once
    assert list(after_warm_up.values()) == [2, 2]          # levant and optimal_reaching
    assert after_tasks == after_warm_up
    assert set(settings.values()) == {("1", False, "1s")}


@pytest.mark.parametrize("batch", [1, None], ids=["one-run-tasks", "tasks-sized-by-work"])
def test_killed_worker_loses_no_finished_result_and_its_tasks_rerun(two_worker_run, tmp_path, batch):
    """SIGKILL of a worker once two runs are stored: what was stored stays as it was, the
    killed worker's task in progress runs again, the results equal the reference's."""
    spec, _, reference = two_worker_run
    cache = ResultCache(tmp_path / "cache")
    killed = {}
    engine = Engine(workers=2, batch=batch, in_flight_per_worker=8)
    finished_before_kill = {}

    def kill_one(key):
        if not killed and len(list(cache.dir.rglob("*.json"))) >= 2:
            for k in list(cache.dir.rglob("*.json")):
                finished_before_kill[k] = k.read_bytes()
            pids = engine.worker_pids()
            addr, pid = sorted(pids.items())[0]
            os.kill(pid, signal.SIGKILL)
            killed[addr] = pid

    outcome = run_campaign(spec, cache, lambda: engine, progress=False, on_result=kill_one)
    assert killed, "no worker was killed"
    assert outcome.missing == 0
    assert _physics(outcome.rows) == _physics(reference.rows)
    for path, content in finished_before_kill.items():
        assert path.read_bytes() == content


# ============================================================================ CLI and report
def test_cli_writes_results_report_and_reruns_one_run_alone(tmp_path, two_worker_run, capsys):
    import yaml
    spec_path = tmp_path / "small.yaml"
    spec_path.write_text(yaml.safe_dump(SMALL))
    out = tmp_path / "out"
    assert cli.main(["campaign", str(spec_path), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    summary = json.loads((out / "campaign.json").read_text())
    assert summary["complete"] and summary["runs"] == 9
    rows = read_results(out / "results.parquet")
    assert _physics(rows) == _physics(two_worker_run[2].rows)
    text = (out / "report.html").read_text()
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', text)
    assert [a for a, _ in images] == ["success rate per law", "metric distributions", "sensitivity"]
    for _, data in images:
        assert base64.b64decode(data)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "src=\"http" not in text and "<script" not in text        # self-contained
    commands = re.findall(r"<tr class=\"command\"><td colspan=\"8\">[^<]*<code>(ehs-ros [^<]+)</code></td>", text)
    assert len(commands) == min(10, 9) and all("--only" in c for c in commands)   # MC plants: not `run`
    # the report's command, as printed, re-runs one of them alone (beside the report: its --out
    # is the campaign's) and keeps every sample
    import shlex
    argv = shlex.split(html.unescape(commands[0]))
    assert argv[:2] == ["ehs-ros", "campaign"] and argv[argv.index("--out") + 1] == str(out)
    target = argv[argv.index("--only") + 1]
    assert cli.main(argv[1:]) == 0
    rerun = json.loads((out / f"only-{target}" / "metrics.json").read_text())
    row = next(r for r in rows if r["hash"] == target)
    assert rerun["outcome"]["mean_abs_error_m"] == row["mean_abs_error_m"]
    series = np.load(out / f"only-{target}" / "series.npz")
    assert series["data"].shape[0] == 2000
    # ... and records a bag of the loop's topics that read_run reads sample for sample
    from ehs_ros.runs import read_run
    from ehs_ros.simulator import K_E, K_U
    bag = read_run(out / f"only-{target}" / "bag")
    assert bag.message_counts["diagnostics"] == bag.message_counts["joint_state"] == 2000
    np.testing.assert_array_equal(bag.diagnostics["e_m"], series["data"][:, K_E])
    np.testing.assert_array_equal(bag.valve_voltage["u_V"], series["data"][:, K_U])
    assert bag.custom_data["campaign.run_hash"] == target
    assert bag.plant_settings["parameters"] == rerun["config"]["plant"]
    # a second re-run is refused (its directory exists), and with --force replaces the bag
    capsys.readouterr()
    assert cli.main(["campaign", str(spec_path), "--out", str(out), "--only", target]) == 2
    assert f"only-{target}: already exists; give another path, or --force to overwrite" in capsys.readouterr().err
    assert cli.main(["campaign", str(spec_path), "--out", str(out), "--only", target, "--force"]) == 0
    assert read_run(out / f"only-{target}" / "bag").message_counts["diagnostics"] == 2000


def test_worst_case_on_the_nominal_plant_gets_an_ehs_ros_run_command():
    from ehs_ros.campaign.single import run_command
    spec = _spec({"laws": ["levant"], "scenario": 2, "tau_s": 1e-3, "duration_s": 1.0})
    cmd = run_command("s.yaml", spec.runs[0])
    assert cmd == ("ehs-ros run --law levant --scenario 2 --duration 1.0 --rate 1000.0 "
                   "--derivative-source ideal --tolerance 0.0001")


@pytest.mark.parametrize("n_params", [1, 3])
def test_sensitivity_title_fits_in_its_figure(n_params):
    """With one uncertain parameter the figure is 3.2 in wide: its title once ran off both edges."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from ehs_ros.campaign.report import SENSITIVITY_METRICS, sensitivity_plot
    params = ["Be", "m", "Ps"][:n_params]
    rng = np.random.default_rng(0)
    rows = [{"law": law, **{f"plant.{p}": float(rng.uniform(1, 2)) for p in params},
             **{m: float(rng.uniform(0, 1)) for m in SENSITIVITY_METRICS}}
            for law in ("levant", "optimal_reaching") for _ in range(5)]
    fig = sensitivity_plot(rows, params)
    FigureCanvasAgg(fig)
    fig.draw_without_rendering()
    box = fig._suptitle.get_window_extent()
    assert box.x0 >= 0 and box.x1 <= fig.bbox.width, (box, fig.bbox)


def test_the_progress_bar_times_the_runs_not_the_cluster_start(tmp_path, monkeypatch):
    """The bar exists from the start (it says the workers are starting), its clock, rate and
    ETA restart once the workers are warm, and it counts each task's runs at once: the first
    ETA once counted the cluster's start and a whole task's time per run (22 min shown for a
    10 s campaign)."""
    import tqdm as tqdm_module

    events: list[str] = []

    class Bar:
        def __init__(self, total, initial=0, **kw):  # type: ignore[no-untyped-def]
            events.append(f"bar total={total} initial={initial} postfix={kw.get('postfix')}")

        def reset(self, total=None):  # type: ignore[no-untyped-def]
            events.append(f"reset total={total}")

        def set_postfix_str(self, text, refresh=True):  # type: ignore[no-untyped-def]
            events.append(f"postfix {text!r}")

        def update(self, n=1):  # type: ignore[no-untyped-def]
            events.append(f"update {n}")

        def close(self):  # type: ignore[no-untyped-def]
            events.append("close")

    class FakeEngine:
        def __enter__(self):  # type: ignore[no-untyped-def]
            events.append("cluster start")
            return self

        def __exit__(self, *exc):  # type: ignore[no-untyped-def]
            events.append("cluster close")

        def warm_up(self, laws):  # type: ignore[no-untyped-def]
            events.append("warm-up")

        def map(self, items, on_result, on_task=None):  # type: ignore[no-untyped-def]
            for key, config in items:       # one task of every run
                on_result(key, run_config(config), {"wall_s": 0.0, "cpu_s": 0.0})
            on_task(len(items))

    monkeypatch.setattr(tqdm_module, "tqdm", Bar)
    spec = _spec({**SMALL, "laws": ["pid"], "grid": {}, "monte_carlo": {"samples": 3, "parameters": {
        "Be": {"distribution": "uniform", "relative": 0.3}}}})
    cache = ResultCache(tmp_path / "cache")
    run_campaign(spec, cache, FakeEngine, progress=True, runs=spec.runs[:1])     # one in the cache
    events.clear()
    run_campaign(spec, cache, FakeEngine, progress=True)
    assert events[:5] == [f"bar total=3 initial=1 postfix={STARTING_WORKERS}", "cluster start", "warm-up",
                          "reset total=3", "postfix ''"]
    assert events[5:] == ["update 1", "update 2", "cluster close", "close"]    # the cached, then a task's runs


def test_a_warm_up_that_compiled_says_so_and_is_counted_apart(tmp_path, capsys):
    """The workers' compile (a first run) is one line and the outcome's compile_s; a warm-up
    that only loaded the loop from numba's cache says nothing."""
    class FakeEngine:
        def __init__(self, compile_s):  # type: ignore[no-untyped-def]
            self.compile_s = compile_s

        def __enter__(self):  # type: ignore[no-untyped-def]
            return self

        def __exit__(self, *exc):  # type: ignore[no-untyped-def]
            pass

        def warm_up(self, laws):  # type: ignore[no-untyped-def]
            return self.compile_s

        def map(self, items, on_result, on_task=None):  # type: ignore[no-untyped-def]
            for key, config in items:
                on_result(key, run_config(config), {"wall_s": 0.0, "cpu_s": 0.0})

    spec = _spec({**SMALL, "laws": ["pid"], "grid": {}})
    outcome = run_campaign(spec, ResultCache(tmp_path / "a"), lambda: FakeEngine(12.5), progress=False)
    assert outcome.compile_s == 12.5
    assert "compiling the kernels, first run only: 12.5 s in the workers" in capsys.readouterr().err
    outcome = run_campaign(spec, ResultCache(tmp_path / "b"), lambda: FakeEngine(0.0), progress=False)
    assert outcome.compile_s == 0.0 and "compiling" not in capsys.readouterr().err
