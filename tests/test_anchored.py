"""Anchored End2End-TCN outputs: the first steps start from the last measured state."""

import dataclasses

import jax
import numpy as np
import optax
import pytest

from quadtcn import models
from quadtcn.data import windowing
from quadtcn.errors import ConfigError
from quadtcn.data.flight import Flight
from quadtcn.models.end2end import anchor_ramp


def _constant_flight(n=80, dt=0.01):
    state = np.array([0.05, -0.02, 0.3, 1.0, 2.0, 1.5, 0.1, -0.2, 0.05, 0.4, -0.3, 0.1])
    tile = lambda v: np.tile(v, (n, 1))  # noqa: E731
    return Flight("still", np.arange(n) * dt, tile(state[0:3]), tile(state[3:6]), tile(state[6:9]),
                  tile(state[9:12]), tile(np.full(4, 120.0)), dt)


def _model(anchored, ramp=10, form="ramp"):
    config = dataclasses.replace(models.default_config("end2end_tcn", size="tiny"), anchored=anchored, frame="world",
                                 anchor_ramp_steps=ramp, anchor_form=form)
    return models.build("end2end_tcn", config)


@pytest.fixture
def constant_batch(make_flight):
    win = windowing.make_windows([_constant_flight()], windowing.WindowSpec(16, 10))
    norm = windowing.fit_normalization([make_flight(n=200, seed=2)])  # the constant state is off the mean
    return windowing.gather(win, np.arange(len(win))), norm


def test_ramp_weights():
    np.testing.assert_allclose(anchor_ramp(6, 4), [0.25, 0.5, 0.75, 1, 1, 1])
    with pytest.raises(ConfigError, match="anchor_ramp_steps"):
        _model(True, ramp=0)


def _with_gate(variables, logit):
    """The anchored variables with every anchor gate b = sigmoid(logit)."""
    gate = np.full_like(np.asarray(variables["params"]["anchor_logit"]), logit)
    return {**variables, "params": {**variables["params"], "anchor_logit": gate}}


def test_first_step_moves_one_ramp_step_from_the_last_state(constant_batch):
    """Gate b = 1: the network predicts the state, the ramp blends from the last state to it
    (step 1 moves 1/ramp of the way, from step ``ramp`` on the prediction is the network's own)."""
    batch, norm = constant_batch
    anchored, free = _model(True, ramp=5), _model(False)
    variables = _with_gate(anchored.init(jax.random.PRNGKey(0), batch, norm=norm), 30.0)
    pred = np.asarray(anchored.predict(variables, batch))
    free_pred = np.asarray(free.predict(variables, batch))  # the same weights, unanchored
    last = batch["targets"][:, :1]
    np.testing.assert_allclose(pred[:, :1] - last, (free_pred[:, :1] - last) / 5, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(pred[:, 4:], free_pred[:, 4:], rtol=1e-6, atol=1e-6)
    assert np.abs(free_pred - batch["targets"]).max() > 1e-2  # the untrained net is not already right


def test_closed_gate_predicts_the_change_from_the_last_state(constant_batch):
    """Gate b = 0: the network's output (normalised) is the ramped change from the last state."""
    batch, norm = constant_batch
    anchored, free = _model(True, ramp=4), _model(False)
    variables = _with_gate(anchored.init(jax.random.PRNGKey(3), batch, norm=norm), -30.0)
    mean, std = norm["target_mean"], norm["target_std"]
    last = (batch["targets"][:, :1] - mean) / std  # constant flight: the last state equals every target
    net = (np.asarray(free.predict(variables, batch)) - mean) / std
    ramp = np.minimum(1.0, np.arange(1, 11) / 4)[None, :, None]
    pred = (np.asarray(anchored.predict(variables, batch)) - mean) / std
    np.testing.assert_allclose(pred, last + ramp * net, rtol=1e-4, atol=1e-4)


def test_learned_gain_starts_at_the_ramp_and_scales_each_step(constant_batch):
    batch, norm = constant_batch
    learned, gain = _model(True, ramp=4, form="ramp"), _model(True, ramp=4, form="ramp_gain")
    variables = gain.init(jax.random.PRNGKey(2), batch, norm=norm)
    assert variables["params"]["anchor_log_gain"].shape == (10, 6)
    plain = {**variables, "params": {k: v for k, v in variables["params"].items() if k != "anchor_log_gain"}}
    last = batch["targets"][:, :1]
    step_from_last = np.asarray(learned.predict(plain, batch)) - last
    np.testing.assert_allclose(np.asarray(gain.predict(variables, batch)) - last, step_from_last, rtol=1e-5, atol=1e-6)
    log_gain = np.zeros((10, 6), np.float32)
    log_gain[7] = np.log(3.0)  # triple the 8th step's move away from the last state, nothing else
    bent = {**variables, "params": {**variables["params"], "anchor_log_gain": log_gain}}
    expected = step_from_last.copy()
    expected[:, 7] *= 3.0
    np.testing.assert_allclose(np.asarray(gain.predict(bent, batch)) - last, expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("form", ["ramp", "ramp_gain"])
def test_constant_flight_predicts_itself_after_training(constant_batch, form):
    batch, norm = constant_batch
    model = _model(True, ramp=5, form=form)
    variables = model.init(jax.random.PRNGKey(1), batch, norm=norm)
    tx = optax.adam(3e-3)
    opt = tx.init(variables["params"])

    @jax.jit
    def step(params, opt, stats):
        def loss(p):
            pred, new = model.apply({**variables, "params": p, "batch_stats": stats}, batch, train=True)
            return jax.numpy.mean(((pred - batch["targets"]) / norm["target_std"]) ** 2), new
        (value, new), grads = jax.value_and_grad(loss, has_aux=True)(params)
        updates, opt = tx.update(grads, opt)
        return optax.apply_updates(params, updates), opt, new, value

    params, stats = variables["params"], variables["batch_stats"]
    first = None
    for _ in range(150):
        params, opt, stats, value = step(params, opt, stats)
        first = value if first is None else first
    pred = np.asarray(model.apply({**variables, "params": params, "batch_stats": stats}, batch, train=True)[0])
    assert float(value) < 0.05 * float(first)
    np.testing.assert_allclose(pred, batch["targets"], atol=0.05)
