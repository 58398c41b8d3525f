"""Anchored End2End-TCN outputs: predictions start from the last measured state."""

import dataclasses

import jax
import numpy as np

from quadtcn import models, windows
from quadtcn.flight import Flight


def _constant_flight(n=80, dt=0.01):
    state = np.array([0.05, -0.02, 0.3, 1.0, 2.0, 1.5, 0.1, -0.2, 0.05, 0.4, -0.3, 0.1])
    tile = lambda v: np.tile(v, (n, 1))  # noqa: E731
    return Flight("still", np.arange(n) * dt, tile(state[0:3]), tile(state[3:6]), tile(state[6:9]),
                  tile(state[9:12]), tile(np.full(4, 120.0)), dt)


def _model(anchored):
    config = dataclasses.replace(models.default_config("end2end_tcn", size="tiny"), anchored=anchored)
    return models.build("end2end_tcn", config)


def test_constant_flight_predicts_itself(make_flight):
    flight = _constant_flight()
    win = windows.make_windows([flight], windows.WindowSpec(16, 10))
    batch = windows.gather(win, np.arange(len(win)))
    norm = windows.fit_normalization([make_flight(n=200, seed=2)])  # the constant state is off the mean
    model = _model(anchored=True)
    variables = model.init(jax.random.PRNGKey(0), batch, norm=norm)
    pred = np.asarray(model.predict(variables, batch))
    np.testing.assert_allclose(pred, batch["targets"], atol=1e-5)
    # The unanchored network starts from an absolute guess and does not.
    free = _model(anchored=False)
    free_pred = np.asarray(free.predict(free.init(jax.random.PRNGKey(0), batch, norm=norm), batch))
    assert np.abs(free_pred - batch["targets"]).max() > 1e-2


def test_anchored_first_step_tracks_the_last_state(make_flight):
    """With any weights, the step-1 prediction moves from the last state by only 1/F of the net output."""
    flight = make_flight(n=200, seed=4)
    win = windows.make_windows([flight], windows.WindowSpec(16, 10))
    batch = windows.gather(win, np.arange(8))
    norm = windows.fit_normalization([flight])
    model = _model(anchored=True)
    variables = model.init(jax.random.PRNGKey(1), batch, norm=norm)
    head = variables["params"]["stage_0"]
    noisy = jax.tree_util.tree_map(lambda x: x + 0.5, head)
    variables = {**variables, "params": {"stage_0": noisy}}
    pred = np.asarray(model.predict(variables, batch))
    last = np.concatenate([batch["last_state"][:, 6:9], batch["last_state"][:, 9:12]], axis=1)
    step1 = np.abs(pred[:, 0] - last)
    step_last = np.abs(pred[:, -1] - last)
    assert (step1.mean(axis=0) * 5 < step_last.mean(axis=0)).all()
