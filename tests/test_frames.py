"""The heading frame: invariances and the round trip back to the world frame."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from quadtcn import models
from quadtcn.data import windowing
from quadtcn.models import frames


def _batch(make_flight, n=6):
    flight = make_flight(n=300, seed=4)
    win = windowing.make_windows([flight], windowing.WindowSpec(20, 12, stride=40))
    return windowing.gather(win, np.arange(min(n, len(win)))), windowing.fit_normalization([flight])


def _moved(batch, yaw, shift):
    """The same windows flown from another place with another heading (world rotated about z)."""
    def move(states):
        s = np.array(states, np.float64)
        s[..., 2] += yaw
        s[..., 3:6] = np.asarray(frames.rotate_xy(jnp.asarray(s[..., 3:6]), jnp.full(s.shape[0], yaw))) + shift
        s[..., 9:12] = np.asarray(frames.rotate_xy(jnp.asarray(s[..., 9:12]), jnp.full(s.shape[0], yaw)))
        return s.astype(np.float32)

    inputs = np.array(batch["inputs"])
    past = inputs.shape[1] - batch["future_commands"].shape[1]
    inputs[:, :past, :12] = move(inputs[:, :past, :12])
    return dict(batch, inputs=inputs, last_state=move(batch["last_state"][:, None])[:, 0],
                past_states=move(batch["past_states"]), future_states=move(batch["future_states"]))


def test_heading_frame_starts_at_the_origin_facing_x(make_flight):
    batch, _ = _batch(make_flight)
    h = frames.batch_to_heading(batch)
    np.testing.assert_allclose(h["last_state"][:, 2:6], 0.0, atol=1e-5)  # yaw, position
    speed = lambda v: np.linalg.norm(v, axis=-1)  # noqa: E731
    np.testing.assert_allclose(speed(h["last_state"][:, 9:12]), speed(batch["last_state"][:, 9:12]), rtol=1e-5)
    np.testing.assert_allclose(frames.wrap(jnp.array([3.5, -3.5, 0.2])), [3.5 - 2 * np.pi, 2 * np.pi - 3.5, 0.2], atol=1e-6)


def test_heading_model_is_invariant_to_where_and_which_way_it_flies(make_flight):
    batch, norm = _batch(make_flight)
    config = dataclasses.replace(models.default_config("end2end_tcn", size="tiny"), frame="heading")
    model = models.build("end2end_tcn", config)
    variables = model.init(jax.random.PRNGKey(0), batch, norm=norm)
    yaw = 2.0
    pred = np.asarray(model.predict(variables, batch))
    moved = np.asarray(model.predict(variables, _moved(batch, yaw, np.array([3.0, -1.0, 0.5]))))
    np.testing.assert_allclose(moved[..., :3], pred[..., :3], atol=2e-4)  # body rates: unchanged
    rotated = np.asarray(frames.rotate_xy(jnp.asarray(pred[..., 3:6]), jnp.full(pred.shape[0], yaw)))
    np.testing.assert_allclose(moved[..., 3:6], rotated, atol=2e-4)  # velocity: rotated with the world
    world = models.build("end2end_tcn", dataclasses.replace(config, frame="world"))
    moved_world = np.asarray(world.predict(variables, _moved(batch, yaw, np.array([3.0, -1.0, 0.5]))))
    assert np.abs(moved_world[..., :3] - np.asarray(world.predict(variables, batch))[..., :3]).max() > 1e-3


def _nonzero_heads(variables):
    """Every all-zero parameter (the hybrids' output heads start at zero) made random, so the
    networks change the prediction."""
    leaves, tree = jax.tree.flatten(variables["params"])
    rng = np.random.default_rng(7)  # numpy: an eager jax op per leaf shape would compile a program each
    leaves = [(0.3 * rng.normal(size=v.shape)).astype(v.dtype) if not np.any(np.asarray(v)) else v for v in leaves]
    return {**variables, "params": jax.tree.unflatten(tree, leaves)}


@pytest.mark.parametrize("name, overrides", [("lstm_hybrid", {"output": "thrust"}),
                                             ("lstm_hybrid", {"output": "accel_error"}),
                                             ("accel_error_hybrid", {}), ("combined_hybrid", {})])
def test_heading_hybrids_turn_with_the_world(make_flight, name, overrides):
    """Physics and networks together: a heading-frame hybrid flown elsewhere with another heading
    predicts the same body rates and a rotated velocity (the nominal model has no wind), in its
    free rollout and (TCN hybrids) in its teacher-forced training pass."""
    batch, norm = _batch(make_flight)
    config = dataclasses.replace(models.default_config(name, size="tiny"), frame="heading", **overrides)
    model = models.build(name, config)
    variables = _nonzero_heads(model.init(jax.random.PRNGKey(0), batch, norm=norm))
    yaw, shift = -2.5, np.array([-4.0, 2.0, 1.0])
    moved_batch = _moved(batch, yaw, shift)
    apply = jax.jit(model.apply, static_argnames="train")  # one program per mode serves both batches
    for train in (False, True):
        pred = np.asarray(apply(variables, batch, train=train)[0])
        moved = np.asarray(apply(variables, moved_batch, train=train)[0])
        np.testing.assert_allclose(moved[..., :3], pred[..., :3], atol=2e-4)
        rotated = np.asarray(frames.rotate_xy(jnp.asarray(pred[..., 3:6]), jnp.full(pred.shape[0], yaw)))
        np.testing.assert_allclose(moved[..., 3:6], rotated, atol=2e-4)
    world = jax.jit(models.build(name, dataclasses.replace(config, frame="world")).predict)
    moved_world = np.asarray(world(variables, moved_batch))
    assert np.abs(moved_world[..., :3] - np.asarray(world(variables, batch))[..., :3]).max() > 1e-3
