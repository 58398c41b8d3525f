"""One run spec and one prepare path: recipes make specs, the same spec prepares the same data, the
CLI's flags and the experiments' land in the same spec; one scoring path for every predictor."""

import dataclasses

import numpy as np
import pytest
from conftest import build_flight

import quadtcn
from quadtcn import cli, evaluate, identify, recipes, runspec
from quadtcn.data import readers, windowing
from experiments import common
from quadtcn.runspec import RunSpec, SplitSpec, prepare


@pytest.fixture(scope="module")
def csv_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("flights")
    readers.write_csv([build_flight(n=300, seed=i, name=f"f{i}") for i in range(6)], out)
    return str(out)


def test_a_recipe_makes_the_spec_of_its_split_window_size_and_training():
    test = recipes.RECIPES["test"]
    spec = RunSpec.from_recipe("test", seed=3, train={"steps": 7}, model="end2end_tcn")
    assert (spec.split.train_stride, spec.split.eval_stride) == (test.train_stride, test.test_stride)
    assert (spec.split.max_train_windows, spec.split.max_val_windows) == (test.max_train_windows, test.max_val_windows)
    assert (spec.sim.n_flights, spec.sim.seconds, spec.size) == (test.sim_flights, test.sim_seconds, test.end2end_size)
    assert spec.train == quadtcn.TrainConfig.from_recipe(test, seed=3, steps=7) and spec.seed == 3
    with pytest.raises(quadtcn.errors.ConfigError, match="unknown recipe"):
        RunSpec.from_recipe("fast")


def test_the_same_spec_prepares_the_same_split_windows_and_normalisation(csv_dir):
    spec = RunSpec(data=csv_dir, past=8, future=6, split=SplitSpec(seed=1, eval_stride=5), identify=False)
    first, again = prepare(spec), prepare(spec)
    assert first.split == again.split and first.identified is None and first.vehicle.name == "generic"
    for part in ("train", "val", "test"):
        np.testing.assert_array_equal(getattr(first, part).starts, getattr(again, part).starts)
    parts = [set(first.split.train), set(first.split.val), set(first.split.test)]
    assert all(parts) and not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    flights = {f.name: f for f in first.dataset.flights}
    expected = windowing.fit_normalization([flights[n] for n in first.split.train])  # train flights only
    for key, value in expected.items():
        np.testing.assert_array_equal(first.norm[key], value)
    other = prepare(dataclasses.replace(spec, split=SplitSpec(seed=2, eval_stride=5)))
    assert other.split != first.split  # the split seed, not the order of files, draws the split


def test_prepare_identifies_on_the_training_flights_when_asked(csv_dir):
    spec = RunSpec(data=csv_dir, past=8, future=6, split=SplitSpec(seed=1, eval_stride=5))
    prepared = prepare(spec)
    flights = {f.name: f for f in prepared.dataset.flights}
    alone = identify.least_squares([flights[n] for n in prepared.split.train], prepared.vehicle, prepared.dt)
    assert isinstance(prepared.identified, identify.Identified) and prepared.vehicle.name == "generic"
    assert prepared.identified.r2 == alone.r2 and prepared.identified.vehicle == alone.vehicle


def test_the_cli_and_the_experiments_translate_their_flags_into_one_spec():
    test = recipes.RECIPES["test"]
    args = cli._parser().parse_args(["train", "--model", "motor_hybrid", "--out", "o", "--recipe", "test",
                                     "--epochs", "2", "--stride", "30", "--size", "quick", "--seed", "4"])
    spec = cli.run_spec(args)
    assert spec.model == "motor_hybrid" and spec.size == "quick" and spec.identify  # a hybrid needs the fit
    assert (spec.train.epochs, spec.train.steps, spec.train.seed) == (2, None, 4)  # --epochs asks for passes
    assert (spec.split.train_stride, spec.split.eval_stride) == (30, max(30, test.test_stride))
    plain = cli.run_spec(cli._parser().parse_args(["train", "--model", "end2end_tcn", "--out", "o", "--recipe", "test"]))
    assert not plain.identify and plain.size == test.end2end_size and plain.train.steps == test.steps
    flags = common.parser("table1_comparison", "").parse_args(["--recipe", "test", "--seed", "4", "--split-seed", "2",
                                                               "--test-flights", "a,b", "--seeds", "3"])
    run = common.run_spec(flags)
    assert run.split.test_names == ("a", "b") and run.split.seed == run.sim.seed == 2
    assert run.train == RunSpec.from_recipe("test", seed=4).train and run.members == 3
    with pytest.raises(quadtcn.errors.ConfigError, match="command-excitation"):
        common.run_spec(common.parser("x", "").parse_args(["--data", "d", "--command-excitation", "0.1"]))


def _windows(n: int = 24, future: int = 5):
    flights = [build_flight(n=120, seed=i, name=f"f{i}") for i in range(2)]
    return windowing.make_windows(flights, windowing.WindowSpec(8, future, stride=9))


def test_score_takes_one_predictor_or_its_members_alike():
    test = _windows()
    rng = np.random.default_rng(0)
    shift = rng.normal(size=(3, 6)).astype(np.float32)  # member k predicts the target plus shift[k]
    members = lambda batch: batch["targets"][:, None] + shift[None, :, None]  # noqa: E731
    one = evaluate.score(lambda batch: members(batch)[:, 0], test, batch_size=7)
    alone = evaluate.score(lambda batch: members(batch)[:, :1], test, batch_size=7)  # one member: the same entry
    assert one.entry == alone.entry and one.std is None
    np.testing.assert_allclose(one.entry["mse_velocity"], np.mean(shift[0, 3:] ** 2), rtol=1e-5)
    three = evaluate.score(members, test, batch_size=7)
    np.testing.assert_allclose(three.pred - three.target, np.broadcast_to(shift.mean(0), three.pred.shape), atol=1e-5)
    np.testing.assert_allclose(three.entry["members_mse_body_rate"][2], np.mean(shift[2, :3] ** 2), rtol=1e-5)
    np.testing.assert_allclose(three.std, np.broadcast_to(shift.std(0), three.pred.shape), rtol=1e-5)
    assert "spread_scale" not in three.entry  # no validation windows: the members' spread as it is
    calibrated = evaluate.score(members, test, val=_windows(), batch_size=7)
    scale = np.asarray(calibrated.entry["spread_scale"])
    np.testing.assert_allclose(calibrated.std, three.std * scale[None], rtol=1e-6)
    assert "raw_coverage_2sigma" in calibrated.entry


def test_few_flights_hold_back_every_training_flights_tail_for_validation(csv_dir):
    spec = RunSpec(data=csv_dir, past=8, future=6, split=SplitSpec(seed=1, eval_stride=5), identify=False)
    prepared = prepare(spec)
    flights = {f.name: f for f in prepared.dataset.flights}
    tails = [n for n in prepared.split.val if n.endswith(":tail")]
    assert sorted(t.removesuffix(":tail") for t in tails) == sorted(prepared.split.train)
    for name in prepared.split.train:  # 300 samples each: the last 20 % held back
        head, tail = flights[name], flights[name + ":tail"]
        assert (len(head), len(tail)) == (240, 60) and tail.t[0] > head.t[-1]
    # the training windows and the normalisation see the heads only
    assert prepared.train.offsets[-1] == 240 * len(prepared.split.train)
    expected = windowing.fit_normalization([flights[n] for n in prepared.split.train])
    assert all(np.array_equal(prepared.norm[k], v) for k, v in expected.items())
    assert set(prepared.val.names) == set(prepared.split.val) and any("held back" in n for n in prepared.notes)
    whole = prepare(dataclasses.replace(spec, split=SplitSpec(seed=1, eval_stride=5, tails_below=0)))
    assert whole.split.train == prepared.split.train and not any(n.endswith(":tail") for n in whole.split.val)
    assert whole.train.offsets[-1] == 300 * len(whole.split.train)
    with pytest.raises(quadtcn.errors.ConfigError, match="tail_fraction"):
        SplitSpec(tail_fraction=1.0)


def test_set_changes_any_field_of_the_spec_and_names_a_wrong_one():
    spec = RunSpec.from_recipe("test")
    changed = runspec.with_settings(spec, ["train.learning_rate=1e-3", "train.select=best", "split.tails_below=0",
                                           "split.tail_fraction=0", "members=2", "past=0.5s"])
    assert (changed.train.learning_rate, changed.train.select, changed.members, changed.past) == (1e-3, "best", 2, "0.5s")
    assert (changed.split.tails_below, changed.split.tail_fraction) == (0, 0.0)
    assert changed.train.epochs == spec.train.epochs and changed.sim == spec.sim  # the rest as it was
    with pytest.raises(quadtcn.errors.ConfigError, match="TrainConfig has no field 'lr'.*learning_rate"):
        runspec.with_settings(spec, ["train.lr=1e-3"])
    with pytest.raises(quadtcn.errors.ConfigError, match="select"):  # a value the config refuses
        runspec.with_settings(spec, ["train.select=sometimes"])
    with pytest.raises(quadtcn.errors.ConfigError, match="PATH=VALUE"):
        runspec.with_settings(spec, ["train.learning_rate"])


def test_the_cli_and_the_experiments_take_set_alike():
    experiment = common.parser("table1_comparison", "").parse_args(["--recipe", "test", "--set", "train.select=best"])
    train_args = cli._parser().parse_args(["train", "--model", "end2end_tcn", "--data", "d", "--out", "o",
                                           "--set", "train.select=best"])
    assert common.run_spec(experiment).train.select == "best"
    assert cli.run_spec(train_args).train.select == "best"
    assert cli.main(["train", "--model", "end2end_tcn", "--data", "d", "--out", "o", "--set", "train.lr=1"]) == 2
