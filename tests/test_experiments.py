"""Every experiment end to end on the tiny "test" budget; results.json against the schema."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import shared_sim_cache

import quadtcn
from quadtcn import recipes
from quadtcn.cli import run_main
from experiments import (baselines, common, configs, figures, plant_residuals, report, table1_comparison,
                                 table2_scaling, table3_ablation)

DATASET_KEYS = {"source", "dt", "train_flights", "val_flights", "test_flights", "n_train_windows", "n_test_windows", "test_stride"}
# Table I end to end: one model per code path (motor_hybrid and accel_error_hybrid are
# combined_hybrid's two halves, trained by the same code).
TABLE1_MODELS = ("end2end_tcn", "combined_hybrid", "lstm_hybrid", "physics", "physics_sysid", "hold")
pytestmark = pytest.mark.usefixtures("quick_compiles")
MODEL_KEYS = {"params", "train_seconds", "mse_velocity", "mse_body_rate", "p50_velocity", "p90_velocity",
              "p50_body_rate", "p90_body_rate"}


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("QUADTCN_CACHE", shared_sim_cache(tmp_path_factory))


def _check_schema(out, experiment, models):
    record = json.loads((out / "results.json").read_text())
    assert record["experiment"] == experiment
    assert {"created", "dataset", "past_steps", "future_steps", "models"} <= set(record)
    assert DATASET_KEYS <= set(record["dataset"])
    assert set(record["models"]) == set(models)
    split = record["dataset"]
    assert not set(split["train_flights"]) & set(split["test_flights"])
    for entry in record["models"].values():
        assert MODEL_KEYS <= set(entry)
        assert len(entry["mse_velocity"]) == record["future_steps"] == len(entry["mse_body_rate"])
        assert all(np.isfinite(entry["mse_velocity"])) and all(v >= 0 for v in entry["mse_body_rate"])
    assert (out / "table.md").read_text().startswith("|")
    return record


def test_reference(tmp_path):
    out = tmp_path / "ref"
    assert baselines.main(["--recipe", "test", "--out", str(out), "--no-progress"]) == 0
    _check_schema(out, "baselines", baselines.MODELS)


def test_plant_residuals_on_two_plants_side_by_side_in_the_report(tmp_path, capsys):
    runs = []
    for plant in ("pelican", "crazyflie"):
        out = tmp_path / plant
        assert plant_residuals.main(["--recipe", "test", "--plant", plant, "--out", str(out), "--no-progress"]) == 0
        record = _check_schema(out, "plant_residuals", ("physics_sysid", "hold"))
        stats = record["residuals"]
        assert record["vehicle"]["name"] == plant
        assert ("vehicle=crazyflie" in record["dataset"]["source"]) == (plant == "crazyflie")
        for name in ("body_rate", "velocity"):
            assert stats[f"rms_{name}"] > 0 and sum(stats[f"band_fraction_{name}"]) == pytest.approx(1.0)
            assert len(stats[f"sysid_over_hold_{name}"]) == 2 and min(stats[f"sysid_over_gust_blind_{name}"]) > 0
        runs.append(str(out))
    page = tmp_path / "results.md"
    assert report.main([*runs, "--out", str(page)]) == 0
    text = page.read_text()
    assert text.count("## Built-in plants beside real flights") == 1
    assert all(f"`{r}` | {p} |" in text for r, p in zip(runs, ("pelican", "crazyflie")))
    with pytest.raises(quadtcn.errors.ConfigError, match="--plant shapes the built-in flights"):
        plant_residuals.main(["--recipe", "test", "--plant", "crazyflie", "--data", str(tmp_path)])


@pytest.mark.heavy
def test_table1_every_code_path_figures_and_saved_models(tmp_path):
    out = tmp_path / "t1"
    assert set(TABLE1_MODELS) < set(table1_comparison.MODELS)
    assert table1_comparison.main(["--recipe", "test", "--out", str(out), "--no-progress", "--seeds", "2",
                                   "--future", "0.3s", "--hybrid-frame", "heading", "--models", ",".join(TABLE1_MODELS)]) == 0
    record = _check_schema(out, "table1_comparison", TABLE1_MODELS)
    assert record["future_steps"] == 30
    e2e = record["models"]["end2end_tcn"]
    assert e2e["train_steps"] > 0 and record["models"]["hold"]["train_steps"] == 0
    assert "train_steps" in (out / "table.md").read_text().splitlines()[0]
    assert len(e2e["coverage_2sigma"]["velocity"]) == 30 and "spread_scale" in e2e
    floor = record["predictability_floor"]
    assert len(floor["mse_velocity"]) == 30 and len(floor["mse_body_rate"]) == 30
    # the truth plant beats every model, and cannot beat the recording noise
    for q in ("velocity", "body_rate"):
        assert np.mean(floor[f"mse_{q}"]) < min(np.mean(m[f"mse_{q}"]) for m in record["models"].values())
        assert min(floor[f"mse_{q}"]) > 0.5 * record["noise_floor"][f"mse_{q}"]
    # hiding the current gust costs the plant accuracy: gusts push, and through blade flapping they twist
    blind = record["gust_blind_floor"]
    for q in ("velocity", "body_rate"):
        assert np.mean(blind[f"mse_{q}"]) > np.mean(floor[f"mse_{q}"])
    assert "Predictability floor" in (out / "table.md").read_text() and "Gust-blind" in (out / "table.md").read_text()
    for fig in ("fig5_error_vs_horizon.png", "fig6_body_rate_error_distribution.png", "fig7_sample_predictions.png",
                "fig_p90_features.png", "fig_coverage.png", "fig_error_by_regime.png"):
        assert (out / fig).stat().st_size > 1000
    assert "features" in json.loads((out / "p90_features.json").read_text())
    predictor = quadtcn.load(out / "models" / "end2end_tcn")
    assert predictor.members == 2
    assert quadtcn.load(out / "models" / "lstm_hybrid").config.frame == "heading"
    assert quadtcn.load(out / "models" / "combined_hybrid").config.frame == "heading"
    # figures regenerate from the run directory alone, only those asked for
    for fig in ("fig5_error_vs_horizon.png", "fig_coverage.png"):
        (out / fig).unlink()
    assert figures.main(["--run", str(out), "--only", "fig5"]) == 0
    assert (out / "fig5_error_vs_horizon.png").stat().st_size > 1000 and not (out / "fig_coverage.png").exists()
    with pytest.raises(quadtcn.errors.ConfigError, match="matches 3 figures"):
        figures.main(["--run", str(out), "--only", "fig_"])
    # the report is generated from results.json: provenance, the vehicle, the hold checks, the rank
    prov = record["provenance"]
    assert prov["git_commit"] is not None and prov["cores"] >= 1 and prov["wall_seconds"] > 0
    assert record["vehicle"]["name"] == "pelican" and record["identified_vehicle"]["identified"]
    assert report.main([str(out), "--out", str(tmp_path / "results.md")]) == 0
    text = (tmp_path / "results.md").read_text()
    assert "| hold | 1 | 1 | 1 | 1 | 1 | yes |" in text and "end2end_tcn rank" in text
    assert table1_comparison.MODELS[0] in text and prov["command"] in text
    assert (out / "fig5_error_vs_horizon.png").exists()


def test_provenance_names_the_commit_a_run_started_from(tmp_path):
    from quadtcn import provenance

    now = provenance.git_state()
    same = provenance.record(None, now)
    assert (same["git_commit"], same["git_dirty"]) == now and "git_changed_during_run" not in same
    moved = provenance.record(None, ("0123456789abcdef", False))  # a commit made while the run trained
    assert moved["git_commit"] == "0123456789abcdef" and moved["git_dirty"] is False
    assert moved["git_changed_during_run"].startswith(now[0][:10])
    run = tmp_path / "run"
    run.mkdir()
    hold = {"mse_velocity": [0.1], "mse_body_rate": [0.2], "params": 0, "train_seconds": 0.0}
    record = {"experiment": "table1_comparison", "provenance": moved, "models": {"hold": hold},
              "dataset": {"source": "x", "test_flights": ["f"], "dt": 0.01}}
    (run / "results.json").write_text(json.dumps(record))
    assert "the checkout changed during the run" in report.run_section(run)


def test_quick_budget_gives_every_model_the_same_steps_within_its_training_time():
    quick = recipes.RECIPES["quick"]
    spec = common.run_spec(common.parser("table1_comparison", "").parse_args(["--recipe", "quick"]))
    setup = SimpleNamespace(recipe=quick, dt=0.01, vehicle_for=lambda name: None, run=spec)
    steps = {name: configs.for_model(name, setup)[1].steps for name in recipes.STEP_SECONDS}
    assert set(steps.values()) == {quick.steps}  # equal steps and batch: the same training windows
    assert quick.steps * sum(recipes.STEP_SECONDS.values()) <= recipes.QUICK_TRAIN_SECONDS
    assert (quick.steps + 100) * sum(recipes.STEP_SECONDS.values()) > recipes.QUICK_TRAIN_SECONDS  # no slack left
    assert recipes.steps_within(10.0, {"a": 0.5, "b": 0.5}, multiple=5) == 10
    assert recipes.steps_within(0.1, {"a": 1.0}) == 100  # never below one multiple
    args = common.parser("table1_comparison", "").parse_args(["--recipe", "quick", "--steps", "7"])
    spec = common.run_spec(args)
    setup = SimpleNamespace(recipe=quick, dt=0.01, vehicle_for=lambda name: None, run=spec)
    assert configs.for_model("motor_hybrid", setup)[1].steps == 7  # --steps reaches every model
    assert spec.train == quadtcn.TrainConfig.from_recipe(quick, seed=0, steps=7)


@pytest.mark.heavy
def test_table2_scaling(tmp_path, capsys):
    out = tmp_path / "t2"
    # every size runs the same code, so the smallest; the paper's sizes grow as its Table II
    assert table2_scaling.main(["--recipe", "test", "--out", str(out), "--no-progress", "--future", "0.2s",
                                "--sizes", "5"]) == 0
    record = _check_schema(out, "table2_scaling", ["end2end_tcn_5"])
    row = record["models"]["end2end_tcn_5"]
    assert row["layers"] == 5 and row["forward_hz_batch1_full_size"] > 0
    assert row["params_full_size"] == quadtcn.models.param_count("end2end_tcn", quadtcn.default_config("end2end_tcn", "5"))
    assert row["params_trained"] < row["params_full_size"]  # the test budget divides the widths
    params = [quadtcn.models.param_count("end2end_tcn", quadtcn.default_config("end2end_tcn", s)) for s in table2_scaling.SIZES]
    assert params == sorted(params) and len(set(params)) == 4
    assert run_main(table2_scaling.main, ["--recipe", "test", "--out", str(out), "--sizes", "5,7"]) == 2
    assert "--sizes: unknown 7" in capsys.readouterr().err


def test_table3_ablation(tmp_path):
    out = tmp_path / "t3"
    # every row trains through the same code: the paper's first (no batch norm, L2) and quadtcn's
    # default (heading frame, anchor, linear head, L1); every row's configs are checked below
    rows = ("plain", "bn_l1_anchored_heading_linear")
    assert table3_ablation.main(["--recipe", "test", "--out", str(out), "--no-progress", "--future", "0.2s",
                                 "--rows", ",".join(rows)]) == 0
    _check_schema(out, "table3_ablation", rows)


def test_table3_every_row_makes_a_model_and_a_train_config():
    """Each row's changes give an End2End-TCN that initialises and predicts [B, F, 6], and a valid TrainConfig;
    no two rows train the same thing (model_config and train_config as table3_ablation.main builds them)."""
    import dataclasses

    import jax

    from quadtcn import models
    from quadtcn.data import windowing
    from conftest import build_flight

    test = recipes.RECIPES["test"]
    base_model, base_train = configs.model_config("end2end_tcn", test, 0.01), quadtcn.TrainConfig.from_recipe(test, seed=0)
    flight = build_flight(60)
    batch = windowing.gather(windowing.make_windows([flight], windowing.WindowSpec(16, 8, stride=10)), np.arange(3))
    norm = windowing.fit_normalization([flight])
    made = set()
    for row, change in table3_ablation.ROWS.items():
        config = table3_ablation.changed(base_model, {**table3_ablation.PAPER_MODEL, **change["model"]})
        train_config = dataclasses.replace(base_train, **change["train"])
        model = models.build("end2end_tcn", config)  # traced, not compiled: the two trained rows ran the rest
        variables = jax.eval_shape(lambda key, b, m=model: m.init(key, b, norm=norm), jax.random.PRNGKey(0), batch)
        assert jax.eval_shape(model.predict, variables, batch).shape == (3, 8, 6), row
        made.add((config, train_config))
    assert len(made) == len(table3_ablation.ROWS)


def test_bad_data_is_one_line_and_exit_2(tmp_path, capsys):
    code = run_main(table1_comparison.main, ["--data", str(tmp_path / "missing"), "--recipe", "test"])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and "missing" in err


def test_unknown_model_is_rejected(tmp_path, capsys):
    code = run_main(table1_comparison.main, ["--models", "end2end_tcn,transformer", "--recipe", "test",
                                             "--out", str(tmp_path)])
    assert code == 2 and "transformer" in capsys.readouterr().err


def test_table1_on_a_folder_of_logs_at_a_rate_asked_for(tmp_path):
    """A folder of Crazyflie micro-SD logs (about 101 Hz, a jittering clock) through --rate 50: the
    horizons follow the rate, 0.64 s / 0.90 s are P = 32, F = 45."""
    import write_crazyflie
    from quadtcn import sim

    test = recipes.RECIPES["test"]  # the flights the other tests cached
    flights = sim.builtin_flights(sim.SimConfig(n_flights=test.sim_flights, seconds=test.sim_seconds)).flights
    (tmp_path / "logs").mkdir()
    for i, flight in enumerate(flights):  # the Pelican's commands 0..200 as the deck's PWM 0..65535
        write_crazyflie.write_log(tmp_path / "logs" / f"log{i:02d}", flight, seed=i, command_scale=65535 / 200)
    out = tmp_path / "t1_50hz"
    assert table1_comparison.main(["--data", str(tmp_path / "logs"), "--rate", "50", "--recipe", "test",
                                   "--out", str(out), "--no-progress", "--models", "end2end_tcn,physics,hold"]) == 0
    record = _check_schema(out, "table1_comparison", ("end2end_tcn", "physics", "hold"))
    assert (record["past_steps"], record["future_steps"]) == (32, 45)
    assert record["dataset"]["dt"] == pytest.approx(0.02)


def test_figures_from_a_missing_run_is_a_clear_error(tmp_path, capsys):
    assert run_main(figures.main, ["--run", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err
    assert "results.json" in err and "nothing" in err


def test_figures_are_named_by_unique_prefixes():
    from experiments import table1_figures

    assert table1_figures.select(None) == table1_figures.FIGURES
    assert table1_figures.select("fig7, coverage,fig7") == ("fig7_sample_predictions", "fig_coverage")
    with pytest.raises(quadtcn.errors.ConfigError, match="'nope' names no figure"):
        table1_figures.select("fig5,nope")
    with pytest.raises(quadtcn.errors.ConfigError, match="names no figure"):
        table1_figures.select(",")


def test_a_builtin_pelican_run_is_set_beside_the_papers_real_flights():
    flat = {"mse_velocity": [0.5] * 90, "mse_body_rate": [0.25] * 90}
    record = {"dataset": {"dt": 0.01, "source": "builtin:sim(n_flights=54)"}, "vehicle": {"name": "pelican"},
              "models": {"physics": flat, "end2end_tcn": flat, "hold": flat}}
    lines = report.paper_lines(record)
    assert lines[-4].startswith("| physics | built-in (this run) | 0.5 | 0.25 | 0.5 | 0.25 |")
    assert lines[-3] == "| physics | real Pelican (the paper's Table I) | 0.0892 | 0.0981 | 0.938 | 1.08 |"
    assert report.paper_lines({**record, "vehicle": {"name": "crazyflie"}}) == []
    assert report.paper_lines({**record, "dataset": {"dt": 0.01, "source": "/data/logs"}}) == []
