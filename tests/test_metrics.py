import math

import numpy as np
import pytest

from quadtcn import metrics
from quadtcn.errors import ConfigError


def _pair(n=50, f=7, seed=0):
    rng = np.random.default_rng(seed)
    target = rng.normal(size=(n, f, 6))
    return target + rng.normal(scale=0.1, size=target.shape), target


def test_mse_per_step_matches_definition():
    pred, target = _pair()
    mse = metrics.mse_per_step(pred, target)
    k = 3
    expected_vel = np.mean((pred[:, k, 3:6] - target[:, k, 3:6]) ** 2)
    expected_rate = np.mean((pred[:, k, 0:3] - target[:, k, 0:3]) ** 2)
    assert mse["velocity"].shape == (7,)
    assert mse["velocity"][k] == pytest.approx(expected_vel)
    assert mse["body_rate"][k] == pytest.approx(expected_rate)


def test_percentiles_and_rmse():
    pred, target = _pair()
    pct = metrics.window_percentiles(pred, target)
    assert pct["p50_velocity"] <= pct["p90_velocity"] <= pct["p99_velocity"]
    rmse = metrics.rmse_per_axis(pred, target)
    assert len(rmse["velocity"]) == 3
    assert rmse["velocity"][0] == pytest.approx(np.sqrt(np.mean((pred[:, -1, 3] - target[:, -1, 3]) ** 2)))


def test_coverage_of_known_gaussian_is_95_percent():
    rng = np.random.default_rng(1)
    mean = np.zeros((20000, 2, 6))
    std = np.full_like(mean, 0.5)
    target = rng.normal(scale=0.5, size=mean.shape)
    cov = metrics.coverage(mean, std, target)
    assert np.allclose(cov["velocity"], 0.9545, atol=0.01)
    # an overconfident spread covers far less
    assert (metrics.coverage(mean, std / 4, target)["body_rate"] < 0.5).all()


def test_gaussian_nll_of_known_distribution():
    rng = np.random.default_rng(2)
    sigma = 0.3
    mean = np.zeros((40000, 1, 6))
    target = rng.normal(scale=sigma, size=mean.shape)
    nll = metrics.gaussian_nll(mean, np.full_like(mean, sigma), target)
    expected = 0.5 * math.log(2 * math.pi * sigma**2) + 0.5
    assert nll["velocity"][0] == pytest.approx(expected, abs=0.02)
    # the wrong spread is penalised
    assert metrics.gaussian_nll(mean, np.full_like(mean, 3 * sigma), target)["velocity"][0] > expected + 0.3


def test_calibration_recovers_the_true_scale():
    rng = np.random.default_rng(3)
    true_sigma = np.linspace(0.1, 1.0, 5)[None, :, None] * np.ones((1, 5, 6))
    mean = np.zeros((30000, 5, 6))
    target = rng.normal(size=mean.shape) * true_sigma
    raw_std = 0.25 * true_sigma  # 4x overconfident
    scale = metrics.fit_spread_scale(mean, np.broadcast_to(raw_std, mean.shape), target)
    assert scale.shape == (5, 6)
    assert np.allclose(scale, 4.0, rtol=0.03)
    cov = metrics.coverage(mean, np.broadcast_to(raw_std, mean.shape) * scale, target)
    assert np.allclose(cov["velocity"], 0.9545, atol=0.01)


def test_horizon_steps_and_table_bold_best():
    assert metrics.horizon_steps(0.01, (0.01, 0.45, 0.90), 90) == [0, 44, 89]
    steps = metrics.horizon_steps(0.02, (0.01, 0.45, 0.90), 45)
    assert steps[0] == 0 and steps[2] == 44 and abs((steps[1] + 1) * 0.02 - 0.45) <= 0.01 + 1e-9
    assert metrics.horizon_steps(0.01, (0.01, 0.45, 0.90), 30) == [0, 29, 29]  # past F: clipped
    assert metrics.horizon_steps(0.01, (0.01, 0.45, 0.90), 30, distinct=True) == [0, 29]
    f = 90
    models = {
        "a": {"mse_velocity": [1.0] * f, "mse_body_rate": [0.5] * f, "params": 10, "train_seconds": 1.0},
        "b": {"mse_velocity": [2.0] * f, "mse_body_rate": [0.1] * f, "params": 20, "train_seconds": 2.0},
    }
    table = metrics.markdown_table(models, dt=0.01)
    rows = table.splitlines()
    assert rows[0].startswith("| model | vel 0.01 s | rate 0.01 s")
    assert "**1**" in rows[2] and "**0.1**" in rows[3]
    assert "**2**" not in table


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ConfigError, match=r"\[windows, F, 6\]"):
        metrics.mse_per_step(np.zeros((2, 3, 6)), np.zeros((2, 4, 6)))
    with pytest.raises(ConfigError, match="allowed"):
        metrics.squared_error(np.zeros((2, 3, 6)), np.zeros((2, 3, 6)), "speed")


def test_detail_table_lists_axes_percentiles_and_coverage():
    pred, target = _pair()
    from quadtcn.evaluate import summarize

    entry = summarize(pred, target, np.full_like(pred, 0.1))
    table = metrics.detail_table({"m": entry, "no_spread": summarize(pred, target)})
    rows = table.splitlines()
    assert "RMSE vx" in rows[0] and "p99 rate" in rows[0]
    assert rows[2].startswith("| m |") and "%" in rows[2]
    assert rows[3].rstrip().endswith("| - |")
