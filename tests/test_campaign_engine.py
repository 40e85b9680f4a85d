"""The campaign engine's task sizing and the result cache's writes (no Dask cluster here).

Tasks are sized by work (plant substeps), shrinking towards the end of the campaign so the
workers finish together; the cache writes each run's entry atomically without an fsync per
file and makes them durable with one flush. What a cluster does with the tasks (same results
on 1 and 2 workers, resumption, a killed worker) is tested in test_campaign.py.
"""

from __future__ import annotations

import json
import os

import pytest

from ehs_ros.campaign import engine as engine_module
from ehs_ros.campaign.engine import GUIDED_FACTOR, TASK_COST, Engine, ResultCache, plan_batches, run_cost
from ehs_ros.config import ConfigError


def _config(duration_s=2.0, tau_s=1e-5, max_substep_s=1e-5):
    return {"duration_s": duration_s, "tau_s": tau_s, "max_substep_s": max_substep_s}


# ============================================================================ the work of a run
def test_run_cost_is_control_periods_times_plant_substeps():
    assert run_cost(_config()) == 200_000
    assert run_cost(_config(duration_s=0.2, tau_s=1e-4)) == 2_000 * 10          # 10 RK4 substeps a period
    assert run_cost(_config(duration_s=1.0, tau_s=1e-4, max_substep_s=3e-5)) == 10_000 * 4
    assert run_cost(_config(tau_s=1e-5, max_substep_s=1e-4)) == 200_000        # never fewer than 1 substep


@pytest.mark.parametrize("bad", [{}, {"duration_s": 1.0, "tau_s": 0.0, "max_substep_s": 1e-5},
                                 {"duration_s": "x", "tau_s": 1e-5, "max_substep_s": 1e-5},
                                 {"duration_s": float("inf"), "tau_s": 1e-5, "max_substep_s": 1e-5}])
def test_run_cost_of_an_unreadable_configuration_is_one(bad):
    """Such a run fails at once in the worker (its error is its outcome): it weighs nothing."""
    assert run_cost(bad) == 1


# ============================================================================ task sizes
def _check_plan(costs, workers, sizes, task_cost=TASK_COST):
    assert sum(sizes) == len(costs) and all(s >= 1 for s in sizes)
    i, remaining = 0, sum(costs)
    for s in sizes:
        work = sum(costs[i:i + s])
        limit = min(task_cost, remaining / (GUIDED_FACTOR * workers))
        assert s == 1 or work <= limit, (i, s, work, limit)          # never over the limit but for one run
        if i + s < len(costs):
            assert work + costs[i + s] > limit, (i, s)              # and filled up to it
        remaining -= work
        i += s


@pytest.mark.parametrize("workers", [1, 2, 3, 16])
def test_tasks_are_about_a_second_of_work_and_shrink_to_single_runs_at_the_end(workers):
    costs = [200_000] * 1000                                  # the benchmark campaign: 1,000 x 2 s at 1e-5
    sizes = plan_batches(costs, workers)
    _check_plan(costs, workers, sizes)
    assert max(sizes) == min(TASK_COST // 200_000, 1000 // (GUIDED_FACTOR * workers))   # ~1 s of a core: 50 runs
    assert len(sizes) < (40 if workers <= 2 else 250)         # not 250 tasks of 4
    tail = sizes[sizes.index(max(sizes)):]
    assert tail == sorted(tail, reverse=True)                 # once shrinking, never growing again
    assert sizes[-1] == 1 and sizes.count(1) >= 2             # the workers end on single runs


@pytest.mark.parametrize("seed", range(5))
def test_tasks_of_runs_of_mixed_work_respect_the_guided_limit(seed):
    import random
    rng = random.Random(seed)
    costs = [rng.choice([1, 2_000, 200_000, 2_000_000, 30_000_000]) for _ in range(rng.randint(1, 400))]
    for workers in (1, 2, 5):
        sizes = plan_batches(costs, workers)
        _check_plan(costs, workers, sizes)
    big = [30_000_000, 1, 1, 30_000_000]                      # a run over TASK_COST is a task of its own
    assert plan_batches(big, 2) == [1, 2, 1]


def test_a_given_batch_is_that_many_runs_a_task():
    assert plan_batches([5] * 10, 2, batch=4) == [4, 4, 2]
    assert plan_batches([5] * 3, 2, batch=1) == [1, 1, 1]
    assert plan_batches([], 2) == [] and plan_batches([], 2, batch=3) == []


@pytest.mark.parametrize("batch", [0, -1, 2.5, True, "4"])
def test_a_bad_batch_is_refused_naming_it(batch):
    with pytest.raises(ConfigError, match="--batch"):
        Engine(workers=1, batch=batch)


# ============================================================================ cache writes
def _entry(i):
    return {"config": {"i": i}, "outcome": {"mean_abs_error_m": 1e-4 * i, "error": None}, "git_revision": "x"}


def test_cache_entries_are_written_without_fsync_and_made_durable_by_one_flush(tmp_path, monkeypatch):
    fsyncs, syncs = [], []
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (fsyncs.append(fd), real_fsync(fd))[1])
    monkeypatch.setattr(engine_module, "_syncfs", lambda fd: syncs.append(fd))
    cache = ResultCache(tmp_path / "cache")
    cache.flush()
    assert syncs == []                                        # nothing written: nothing to flush
    keys = [f"{i:02x}" + "ab" * 11 for i in range(20)]
    for i, key in enumerate(keys):
        cache.put(key, _entry(i))
    assert fsyncs == []                                       # no fsync per entry
    cache.flush()
    cache.flush()
    assert len(syncs) == 1                                    # one flush for all of them
    for i, key in enumerate(keys):                            # each entry complete, readable, no temporaries
        assert cache.get(key) == dict(_entry(i), hash=key)
    assert sorted(p.name for p in cache.dir.rglob("*") if p.is_file()) == sorted(f"{k}.json" for k in keys)


def test_flush_really_syncs_the_cache_file_system(tmp_path):
    cache = ResultCache(tmp_path / "cache")
    cache.put("cd" * 12, _entry(1))
    cache.flush()                                             # syncfs (or sync): must not raise
    assert json.loads(cache.path("cd" * 12).read_text())["hash"] == "cd" * 12


def test_an_entry_cut_short_by_a_crash_is_not_a_result(tmp_path):
    """Without an fsync a power loss can leave an empty or truncated entry: it is rerun."""
    cache = ResultCache(tmp_path / "cache")
    key = "ef" * 12
    cache.put(key, _entry(3))
    whole = cache.path(key).read_text()
    for torn in ("", whole[: len(whole) // 2], whole.replace(key, "00" * 12)):
        cache.path(key).write_text(torn)
        assert cache.get(key) is None and key not in cache


def test_a_cache_directory_removed_meanwhile_is_made_again(tmp_path, monkeypatch):
    """put() tries the write first and makes <hash[:2]>/ only when it is missing: removed
    under a running campaign, it is made again; the cache's path is absolute (a later chdir
    changes nothing)."""
    import shutil
    monkeypatch.chdir(tmp_path)
    cache = ResultCache("cache")
    assert cache.dir.is_absolute() and cache.dir == tmp_path / "cache"
    key = "a1" * 12
    cache.put(key, _entry(1))
    shutil.rmtree(cache.path(key).parent)
    monkeypatch.chdir("/")
    cache.put(key, _entry(2))
    assert cache.get(key) == dict(_entry(2), hash=key)
    assert [p.name for p in cache.path(key).parent.iterdir()] == [f"{key}.json"]


def test_a_cache_directory_that_cannot_be_made_is_refused_naming_it(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(ConfigError, match=r"cache directory '.*file/cache': cannot create it"):
        ResultCache(blocker / "cache")
