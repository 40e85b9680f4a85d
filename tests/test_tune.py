"""``ehs-ros tune``: the criterion improves over the starting gains, the valve limit holds, and
the gains file works for reproduce and for the controller node's parameters.

Short problem: scenario 1, 0.3 s at tau = 1e-4 s (3,000 steps a run), 3 generations.
"""

from __future__ import annotations

import json

import pytest
import yaml

from ehs_ros import cli
from ehs_ros.campaign.engine import Engine, ResultCache
from ehs_ros.campaign.tune import TuneProblem, gains_of, params_yaml, tune, variables, vector_of
from ehs_ros.config import ConfigError
from ehs_ros.laws import gains_from_params_file, get_law
from ehs_ros.validation import check_period


@pytest.fixture(scope="module")
def engine():
    with Engine(workers=2) as e:              # tasks sized by work, as the tune command's
        yield e


@pytest.mark.parametrize("law", ["levant", "optimal_reaching"])
def test_tune_improves_the_criterion_and_respects_the_valve_limit(law, engine, tmp_path):
    problem = TuneProblem(law=law, scenario_id="1", duration_s=0.3, tau_s=1e-4, valve_limit_V=80.0,
                          start_gains={"alpha": 80.0})
    result = tune(problem, engine, ResultCache(tmp_path / "cache"), maxiter=3, popsize=3, seed=1)
    assert result.best.criterion_m < result.start.criterion_m
    assert result.best.criterion_m == pytest.approx(
        result.best.outcome["mean_abs_error_m"] + problem.weight * result.best.outcome["u_total_variation_per_s"],
        rel=1e-12)
    assert result.best.gains["alpha"] <= 80.0
    assert result.best.outcome["max_abs_u_V"] <= 80.0
    assert result.evaluations > 10
    # the same tuning again is served from the cache and gives the same gains
    again = tune(problem, engine, ResultCache(tmp_path / "cache"), maxiter=3, popsize=3, seed=1)
    assert again.best.gains == result.best.gains

    text = params_yaml(result, "ehs-ros tune test")
    path = tmp_path / "gains.yaml"
    path.write_text(text)
    assert yaml.safe_load(text)["controller"]["ros__parameters"]["law"] == law
    file_law, gains = gains_from_params_file(path)
    assert file_law == law and gains[law] == result.best.gains

    # the controller node's parameters: its defaults overlaid with the file give the tuned settings
    from ehs_ros.nodes.controller import default_gains, gain_parameter, settings_from_parameters
    values = {gain_parameter(lw, k): v for lw, g in default_gains().items() for k, v in g.items()}
    values.update({"law": "optimal_reaching", "reference.amplitude_m": 0.05,
                   "reference.frequency_rad_per_s": 0.6283185307179586, "reference.offset_m": 0.0,
                   "activation_delay_s": 0.0, "derivative_source": "ideal", "u_max_V": None,
                   "differentiator_lipschitz_m_per_s3": 330000.0})
    params = yaml.safe_load(text)["controller"]["ros__parameters"]
    for key, value in params.items():
        if isinstance(value, dict):
            values.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            assert key in values, key
            values[key] = value
    settings = settings_from_parameters(values, check_period(1e-4))
    assert settings.law == law and dict(settings.gains) == result.best.gains
    assert settings.output_limit() <= 80.0

    # reproduce with the file reproduces the tuned run's mean |e| bit for bit
    out = tmp_path / "rp"
    assert cli.main(["reproduce", "--scenario", "1", "--laws", law, "--duration", "0.3", "--tau", "1e-4",
                     "--params-file", str(path), "--no-figures", "--no-progress", "--out", str(out)]) == 0
    data = json.loads((out / "reproduce.json").read_text())
    assert data["scenario"]["1"][law]["mean_abs_error_m"] == result.best.outcome["mean_abs_error_m"]


@pytest.mark.parametrize("law", ["levant", "quasi_continuous", "optimal_reaching"])
def test_search_vector_round_trips_the_gains_and_stays_valid(law):
    bounds = variables(law, 100.0)
    start = get_law(law).resolve({})
    x = vector_of(law, start, bounds)
    assert gains_of(law, x, start) == pytest.approx(start, rel=1e-12)
    for corner in ([v.low for v in bounds], [v.high for v in bounds]):
        g = gains_of(law, corner, start)          # resolve() would raise on an invalid gain set
        assert g["alpha"] <= 100.0 + 1e-9


def test_bad_tune_arguments_are_refused(capsys):
    assert cli.main(["tune", "pid", "--scenario", "1"]) == 2
    assert "pid" in capsys.readouterr().err
    assert cli.main(["tune", "levant", "--scenario", "7"]) == 2
    assert "scenario" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="valve limit"):       # the user's own start above the limit
        TuneProblem(law="levant", scenario_id="1", duration_s=0.3, tau_s=1e-4, valve_limit_V=50.0,
                    start_gains={"alpha": 100.0})


@pytest.mark.parametrize("law", ["levant", "optimal_reaching"])
def test_the_papers_alpha_above_the_valve_limit_starts_at_the_limit(law):
    """`tune optimal_reaching --valve-limit 80` (README) with the paper's alpha = 100 V: the start
    is the paper's gains with alpha at the limit (OR: C scaled, C/(alpha*Km) and alpha_r > 0 kept), said so."""
    from ehs_ros.reproduction import load_law_gains
    paper = load_law_gains([law])[law]
    problem = TuneProblem(law=law, scenario_id="1", duration_s=0.3, tau_s=1e-4, valve_limit_V=80.0)
    start = problem.start_gains
    assert start["alpha"] == pytest.approx(80.0, rel=1e-12) and paper["alpha"] == 100.0
    assert "valve limit" in problem.start_note and "80" in problem.start_note
    for name in paper:
        if name not in ("alpha", "C"):
            assert start[name] == pytest.approx(paper[name], rel=1e-12), name
    if law == "optimal_reaching":
        assert start["C"] / (start["alpha"] * start["Km"]) == pytest.approx(paper["C"] / (100.0 * paper["Km"]))
    at_limit = TuneProblem(law=law, scenario_id="1", duration_s=0.3, tau_s=1e-4, valve_limit_V=100.0)
    assert at_limit.start_gains == get_law(law).resolve(paper) and at_limit.start_note == ""


def test_the_tune_command_sizes_its_tasks_by_work_not_one_run_each(tmp_path, monkeypatch):
    """A generation's candidates go to the engine in tasks of several runs (like a campaign's),
    not one Dask task per run; the gains file is written."""
    from ehs_ros.campaign import engine as engine_module
    sizes: list[list[int]] = []
    real = engine_module.plan_batches

    def spy(costs, workers, batch=None, **kw):  # type: ignore[no-untyped-def]
        out = real(costs, workers, batch, **kw)
        sizes.append(out)
        return out

    monkeypatch.setattr(engine_module, "plan_batches", spy)
    out = tmp_path / "g.yaml"
    # the README's `tune optimal_reaching --scenario 1 --weight 0 --valve-limit 80`, shortened
    assert cli.main(["tune", "optimal_reaching", "--scenario", "1", "--weight", "0", "--valve-limit", "80",
                     "--duration", "0.3", "--tau", "1e-4", "--maxiter", "2", "--popsize", "3", "--workers", "1",
                     "--cache", str(tmp_path / "c"), "--out", str(out), "--no-progress"]) == 0
    text = out.read_text()
    assert "# Start: the paper's alpha = 100 V is above the valve limit" in text
    assert yaml.safe_load(text)["controller"]["ros__parameters"]["optimal_reaching"]["alpha"] <= 80.0
    generations = [s for s in sizes if sum(s) > 1]
    assert generations, sizes
    for s in generations:
        assert len(s) < sum(s), s            # fewer tasks than runs
        assert max(s) > 1, s


def test_tune_gives_the_same_gains_whatever_the_tasks_and_workers(engine, tmp_path):
    problem = TuneProblem(law="optimal_reaching", scenario_id="1", duration_s=0.3, tau_s=1e-4, valve_limit_V=80.0,
                          start_gains={"alpha": 80.0})
    results = [tune(problem, engine, ResultCache(tmp_path / "work-sized"), maxiter=3, popsize=3, seed=4)]
    with Engine(workers=1, batch=1) as single:
        results.append(tune(problem, single, ResultCache(tmp_path / "one-a-task"), maxiter=3, popsize=3, seed=4))
    a, b = results
    assert a.best.gains == b.best.gains and a.best.criterion_m == b.best.criterion_m
    assert a.best.outcome == b.best.outcome
    assert (a.evaluations, a.generations) == (b.evaluations, b.generations)
    other_seed = tune(problem, engine, ResultCache(tmp_path / "work-sized"), maxiter=3, popsize=3, seed=5)
    assert other_seed.best.gains != a.best.gains          # the seed matters: the test can fail
