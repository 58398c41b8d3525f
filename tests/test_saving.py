"""Saved models: save/load round trip, metadata, atomic directories; ensemble mean and spread."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import quadtcn
from conftest import tiny_fit_data
from quadtcn import ensemble, fileio, models, saving, train
from quadtcn.data import windowing
from quadtcn.errors import ConfigError, DataError
from quadtcn.models import end2end
from quadtcn.models.base import Model

P, F = 6, 4


@pytest.fixture(scope="module")
def data():
    return tiny_fit_data(P, F)


def constant_model() -> Model:
    """Predicts params["b"] at every horizon and output: a known ensemble."""

    def init(key, batch, *, norm=None):
        return {"params": {"b": jax.random.normal(key, ())}, "batch_stats": {}, "consts": {}}

    def apply(variables, batch, *, train=False, rng=None):
        return jnp.broadcast_to(variables["params"]["b"], batch["targets"].shape), {}

    return Model("constant", None, init, apply)


def constant_variables(b: float) -> dict:
    return {"params": {"b": jnp.float32(b)}, "batch_stats": {}, "consts": {}}


def test_ensemble_mean_and_spread_known_case(data):
    batch = windowing.gather(data.val, np.arange(5))
    stacked = ensemble.stack([constant_variables(b) for b in (1.0, 3.0, 5.0)])
    assert ensemble.num_members(stacked) == 3 and float(ensemble.member(stacked, 1)["params"]["b"]) == 3.0
    mean, std = ensemble.ensemble_predict(constant_model(), stacked, batch)
    assert mean.shape == std.shape == (5, F, 6)
    np.testing.assert_allclose(mean, 3.0)
    np.testing.assert_allclose(std, np.sqrt(8.0 / 3.0), rtol=1e-6)  # population std of 1, 3, 5
    _, single_std = ensemble.ensemble_predict(constant_model(), ensemble.stack([ensemble.member(stacked, 0)]), batch)
    np.testing.assert_array_equal(single_std, 0.0)
    with pytest.raises(ConfigError, match="out of range"):
        ensemble.member(stacked, 3)
    each = ensemble.member_predictions(constant_model(), stacked, batch)  # every member, after the batch axis
    assert each.shape == (5, 3, F, 6)
    np.testing.assert_allclose(each[:, :, 0, 0], np.tile([1.0, 3.0, 5.0], (5, 1)))


def test_save_load_predicts_identically(data, tmp_path):
    config = end2end.sized_config("tiny")
    model = models.build("end2end_tcn", config)
    example = windowing.gather(data.train, np.arange(8))
    members = [model.init(jax.random.PRNGKey(seed), example, norm=data.norm) for seed in (0, 1)]
    stacked = ensemble.stack(members)
    split = windowing.Split(train=("f0",), val=("f1",), test=())
    parts = dict(model_name="end2end_tcn", config=config, variables=stacked, norm=data.norm, seeds=(0, 1),
                 train_config=train.TrainConfig(epochs=3), window={"past_steps": P, "future_steps": F, "dt": 0.01})
    path = saving.save(tmp_path / "e2e", parts, split=split, extra={"note": "test"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e2e"]  # no temporary directory left behind
    predictor = quadtcn.saving.load(path)
    assert predictor.config == config and predictor.members == 2 and predictor.model.name == "end2end_tcn"
    assert_same_tree(predictor.variables, stacked)
    batch = windowing.gather(data.val, np.arange(7))
    apply = jax.jit(model.apply)
    expected = np.stack([np.asarray(apply(m, batch)[0]) for m in members])
    np.testing.assert_allclose(predictor.predict(batch), expected.mean(axis=0), rtol=1e-5, atol=1e-6)
    mean, std = predictor.predict_with_spread(batch)
    np.testing.assert_allclose(std, expected.std(axis=0), rtol=1e-4, atol=1e-6)
    meta = json.loads((path / saving.MODEL_FILE).read_text())
    assert meta["split"] == {"train": ["f0"], "val": ["f1"], "test": []} and meta["seeds"] == [0, 1]
    assert (meta["past_steps"], meta["future_steps"], meta["dt"]) == (P, F, 0.01)
    assert meta["quadtcn_version"] == quadtcn.__version__ and meta["extra"] == {"note": "test"}
    assert train.TrainConfig.from_dict(meta["train_config"]) == train.TrainConfig(epochs=3)
    np.testing.assert_array_equal(predictor.norm["target_std"], data.norm["target_std"])
    # live data: the batch from make_batch predicts the same, a jacobian in the commands runs,
    # and a window of another length is refused with the saved geometry named
    live = windowing.make_batch(batch["past_states"], batch["past_commands"], batch["future_commands"])
    np.testing.assert_allclose(predictor.predict(live), predictor.predict(batch), rtol=1e-6, atol=1e-7)
    xs, us = batch["past_states"][0], batch["past_commands"][0]
    jac = jax.jacfwd(lambda u: predictor.predict(windowing.make_batch(xs, us, u)))(batch["future_commands"][0])
    assert jac.shape == (1, F, 6, F, 4) and np.abs(np.asarray(jac)).max() > 0
    with pytest.raises(DataError, match=r"batch future_commands has shape \(1, 5, 4\), expected \[B, 4, 4\]: "
                                        r"the model was trained with past_steps=6, future_steps=4"):
        predictor.predict(windowing.make_batch(xs, us, np.zeros((F + 1, 4))))
    with pytest.raises(DataError, match=r"batch inputs has shape \(7, 9, 16\), expected \[B, 10, 16\]"):
        predictor.predict({"inputs": batch["inputs"][:, 1:], "future_commands": batch["future_commands"],
                           "last_state": batch["last_state"]})
    # one window without its batch axis: named as such, not as a P/F mismatch
    with pytest.raises(DataError, match=r"batch past_states has shape \(6, 12\), expected \[B, 6, 12\] "
                                        r"\(one window needs a leading batch axis"):
        predictor.predict({k: v[0] for k, v in batch.items()})
    # a model.json from before a config field existed must not silently pick up its new default
    del meta["config"]["frame"]
    (path / saving.MODEL_FILE).write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="lacks End2EndConfig field.s. frame"):
        quadtcn.saving.load(path)


def test_fit_result_of_parameterless_model_round_trips(data, tmp_path):
    result = train.fit("hold", None, data, train.TrainConfig(), seeds=(4,), progress=False)
    path = saving.save(tmp_path / "hold", result)
    predictor = saving.load(path)
    assert predictor.variables["params"] == {} and predictor.metadata["past_steps"] == P
    batch = windowing.gather(data.val, np.arange(3))
    np.testing.assert_array_equal(predictor.predict(batch), np.repeat(
        np.concatenate([batch["last_state"][:, 6:9], batch["last_state"][:, 9:12]], axis=1)[:, None], F, axis=1))


def test_overwrite_custom_model_and_bad_directories(data, tmp_path):
    parts = dict(model_name="constant", config=None, norm=data.norm,
                 variables=ensemble.stack([constant_variables(2.0)]))
    path = saving.save(tmp_path / "m", parts)
    with pytest.raises(ConfigError, match="already exists"):
        saving.save(path, parts)
    parts["variables"] = ensemble.stack([constant_variables(7.0)])
    saving.save(path, parts, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    predictor = saving.load(path, model=constant_model())
    np.testing.assert_allclose(predictor.predict(windowing.gather(data.val, np.arange(2))), 7.0)
    with pytest.raises(DataError, match="model.json not found"):
        saving.load(tmp_path)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / saving.MODEL_FILE).write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        saving.load(tmp_path / "bad")
    with pytest.raises(ConfigError, match="lack"):
        saving.save(tmp_path / "x", {"model_name": "hold"})


def assert_same_tree(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _tiny_saved(data, path):
    config = end2end.sized_config("tiny")
    model = models.build("end2end_tcn", config)
    variables = ensemble.stack([model.init(jax.random.PRNGKey(0), windowing.gather(data.train, np.arange(4)), norm=data.norm)])
    return saving.save(path, dict(model_name="end2end_tcn", config=config, variables=variables, norm=data.norm,
                                  window={"past_steps": P, "future_steps": F, "dt": 0.01}))


def test_a_truncated_parameter_file_is_one_line_from_load_and_the_cli(data, tmp_path, capsys):
    from quadtcn import cli

    path = _tiny_saved(data, tmp_path / "m")
    meta = json.loads((path / saving.MODEL_FILE).read_text())
    files = sorted(p.relative_to(path).as_posix() for p in (path / saving.VARIABLES_DIR).rglob("*") if p.is_file())
    assert meta["format_version"] == saving.FORMAT_VERSION == 2 and sorted(meta["checksums"]) == files
    largest = max((path / name for name in files), key=lambda p: p.stat().st_size)
    largest.write_bytes(largest.read_bytes()[: largest.stat().st_size // 2])
    with pytest.raises(DataError) as info:
        saving.load(path)
    assert str(info.value) == f"load: {largest}: checksum mismatch, the file is damaged; retrain or restore it"
    assert cli.main(["evaluate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: load:") and "checksum mismatch" in err and "\n" not in err
    largest.unlink()
    with pytest.raises(DataError, match=f"load: {largest}: missing"):
        saving.load(path)


def test_a_damaged_model_with_matching_checksums_is_one_line(data, tmp_path):
    """Files damaged before their checksums were recorded: orbax's failure, in one line."""
    path = _tiny_saved(data, tmp_path / "m")
    for file in (path / saving.VARIABLES_DIR).rglob("*"):
        if file.is_file() and file.stat().st_size > 0 and file.suffix != ".json":
            file.write_bytes(b"\x00damaged" * 8)
    meta = json.loads((path / saving.MODEL_FILE).read_text())
    meta["checksums"] = fileio.tree_checksums(path, exclude=(saving.MODEL_FILE,))
    fileio.write_json(path / saving.MODEL_FILE, meta)
    with pytest.raises(DataError, match="damaged or incomplete") as info:
        saving.load(path)
    assert "\n" not in str(info.value)


def test_an_older_format_says_how_to_retrain(data, tmp_path):
    path = _tiny_saved(data, tmp_path / "m")
    meta = json.loads((path / saving.MODEL_FILE).read_text())
    meta["format_version"] = 1
    del meta["checksums"]
    fileio.write_json(path / saving.MODEL_FILE, meta)
    with pytest.raises(DataError, match="format_version 1, older than this quadtcn's 2 .*retrain it") as info:
        saving.load(path)
    assert "\n" not in str(info.value)


def test_saving_loads_no_training_code():
    code = "import sys, quadtcn.saving; print(sorted(m for m in ('quadtcn.train', 'optax') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=dict(os.environ, PYTHONPATH=str(Path(quadtcn.__file__).parents[1])))
    assert out.stdout.strip() == "[]", out.stderr[-2000:]


def test_fit_result_gives_a_predictor(data):
    result = train.fit("end2end_tcn", end2end.sized_config("tiny"), data,
                       train.TrainConfig(epochs=1, batch_size=8, max_steps_per_epoch=1), [0], progress=False)
    predictor = result.predictor()
    batch = windowing.gather(data.val, np.arange(3))
    assert isinstance(predictor, quadtcn.Predictor) and predictor.members == 1
    np.testing.assert_allclose(predictor.predict(batch),
                               models.build("end2end_tcn", result.config).predict(ensemble.member(result.variables, 0), batch),
                               rtol=1e-5, atol=1e-6)
