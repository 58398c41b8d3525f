"""Export: the jax.export artifact and the ONNX file reproduce the saved model's predictions."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from conftest import tiny_fit_data
from quadtcn import cli, ensemble, export, models, saving, train
from quadtcn.data import windowing

P, F, B = 6, 4, 3


@pytest.fixture(scope="module")
def data():
    return tiny_fit_data(P, F)


def saved(tmp_path, data, name: str, members: int = 1, tcn=None, **config_overrides):
    config = dataclasses.replace(models.default_config(name, size="tiny"), **config_overrides)
    config = models.with_tcn(config, **tcn) if tcn else config
    model = models.build(name, config)
    example = windowing.gather(data.train, np.arange(4))
    stacked = ensemble.stack([model.init(jax.random.PRNGKey(s), example, norm=data.norm) for s in range(members)])
    parts = dict(model_name=name, config=config, variables=stacked, norm=data.norm, seeds=tuple(range(members)),
                 train_config=train.TrainConfig(epochs=1), window={"past_steps": P, "future_steps": F, "dt": 0.01})
    return saving.save(tmp_path / name, parts)


def arrays(data):
    batch = windowing.gather(data.val, np.arange(B))
    return batch, [np.asarray(batch[k]) for k in export.INPUT_NAMES]


@pytest.mark.heavy
def test_end2end_round_trips_through_jax_export_and_onnx(tmp_path, data):
    path = saved(tmp_path, data, "end2end_tcn", members=2)
    result = export.export(path, tmp_path / "out", batch=B)
    batch, inputs = arrays(data)
    want_mean, want_std = saving.load(path).predict_with_spread(batch)
    assert float(np.max(want_std)) > 0  # two different members: the spread output is exercised
    mean, std = export.load_jax(tmp_path / "out")(*inputs)
    np.testing.assert_allclose(mean, want_mean, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(std, want_std, atol=1e-5, rtol=1e-5)
    assert result.onnx_error is None and result.onnx_path.is_file()
    onnx_mean, onnx_std = export.run_onnx(tmp_path / "out", *inputs)
    np.testing.assert_allclose(onnx_mean, want_mean, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(onnx_std, want_std, atol=1e-5, rtol=1e-5)
    meta = json.loads((tmp_path / "out" / export.META_FILE).read_text())
    assert [(i["name"], i["shape"]) for i in meta["inputs"]] == [("past_states", [B, P, 12]), ("past_commands", [B, P, 4]),
                                                                 ("future_commands", [B, F, 4])]
    assert [o["shape"] for o in meta["outputs"]] == [[B, F, 6], [B, F, 6]] and "rad/s" in meta["outputs"][0]["units"]
    assert meta["onnx"] == export.ONNX_FILE and meta["members"] == 2


def test_physics_exports_and_wrong_shapes_are_refused(tmp_path, data):
    path = saved(tmp_path, data, "physics")
    result = export.export(path, tmp_path / "out", batch=B, onnx=False)
    batch, inputs = arrays(data)
    mean, _ = export.load_jax(tmp_path / "out")(*inputs)
    np.testing.assert_allclose(mean, saving.load(path).predict(batch), atol=1e-5, rtol=1e-5)
    assert result.onnx_path is None and result.metadata["onnx"] is None
    with pytest.raises(Exception):  # the shapes are fixed: batch 1 does not fit an export for B = 3
        export.load_jax(tmp_path / "out")(*(x[:1] for x in inputs))


def test_tcn_hybrid_gets_the_jax_artifact_and_a_reason_for_no_onnx(tmp_path, data):
    path = saved(tmp_path, data, "motor_hybrid", tcn=dict(widths=(1,), dilations=(1,), kernel_size=2))
    result = export.export(path, tmp_path / "out", batch=B)
    batch, inputs = arrays(data)
    mean, _ = export.load_jax(tmp_path / "out")(*inputs)
    np.testing.assert_allclose(mean, saving.load(path).predict(batch), atol=1e-5, rtol=1e-5)
    assert result.onnx_path is None and not (tmp_path / "out" / export.ONNX_FILE).exists()
    assert result.onnx_error == export.NOT_ONNX_REASON
    assert json.loads((tmp_path / "out" / export.META_FILE).read_text())["onnx_error"] == export.NOT_ONNX_REASON


def test_cli_export(tmp_path, data, capsys):
    path = saved(tmp_path, data, "end2end_tcn")
    assert cli.main(["export", str(path), "--out", str(tmp_path / "cli"), "--batch", "2", "--no-onnx"]) == 0
    assert "predict.jax_export" in capsys.readouterr().out
    meta = json.loads((tmp_path / "cli" / export.META_FILE).read_text())
    assert meta["batch"] == 2 and (meta["past_steps"], meta["future_steps"]) == (P, F)
    assert cli.main(["export", str(path), "--out", str(tmp_path / "bad"), "--future", str(F + 1)]) == 2
    assert "F=4" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["export", "--help"])
    assert "FIXED shapes" in capsys.readouterr().out
