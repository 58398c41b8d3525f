"""The heading frame: states seen from the last measured position and heading.

Quadrotor dynamics do not depend on where the vehicle is or which way it points (apart from
wind): rotating the world about z by the last yaw and moving its origin to the last position
leaves them unchanged. A network that sees windows in this frame does not have to learn the
rotation between heading and world velocity, and every heading in the data teaches it the same
thing. In the heading frame of a window (yaw0 = last yaw, p0 = last position):
    euler  (roll, pitch, wrap(yaw - yaw0))
    pos    Rz(-yaw0) (pos - p0)
    rates  unchanged (body frame)
    vel    Rz(-yaw0) vel
Predictions are rotated back with Rz(yaw0) (``velocity_to_world``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

FRAMES = ("world", "heading")

# Channels that are relative in the heading frame (mean 0 there): yaw, pos, vel x / y.
# (numpy, not jnp: importing quadtcn must not start a JAX backend)
_STATE_ZERO_MEAN = np.array([0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 1, 0], bool)
_TARGET_ZERO_MEAN = np.array([0, 0, 0, 1, 1, 0], bool)


def rotate_xy(v: jax.Array, yaw: jax.Array) -> jax.Array:
    """[B, T, 3] vectors rotated about z by ``yaw`` [B] (rad): Rz(yaw) v."""
    c, s = jnp.cos(yaw)[:, None], jnp.sin(yaw)[:, None]
    x, y = v[..., 0], v[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y, v[..., 2]], axis=-1)


def wrap(angle: jax.Array) -> jax.Array:
    """Angle in [-pi, pi)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def states_to_heading(states: jax.Array, last: jax.Array) -> jax.Array:
    """[B, T, 12] states in the heading frame of ``last`` [B, 12] (see module docstring)."""
    yaw0 = last[:, 2]
    euler = jnp.concatenate([states[..., 0:2], wrap(states[..., 2:3] - yaw0[:, None, None])], axis=-1)
    pos = rotate_xy(states[..., 3:6] - last[:, None, 3:6], -yaw0)
    return jnp.concatenate([euler, pos, states[..., 6:9], rotate_xy(states[..., 9:12], -yaw0)], axis=-1)


def batch_to_heading(batch: dict) -> dict:
    """The batch with ``inputs`` (state part) and ``last_state`` in the heading frame of the last state."""
    last = jnp.asarray(batch["last_state"], jnp.float32)
    inputs = jnp.asarray(batch["inputs"], jnp.float32)
    states = states_to_heading(inputs[..., :12], last)
    return dict(batch, inputs=jnp.concatenate([states, inputs[..., 12:]], axis=-1),
                last_state=states_to_heading(last[:, None], last)[:, 0])


def velocity_to_world(targets: jax.Array, last: jax.Array) -> jax.Array:
    """[B, F, 6] body rate, velocity predicted in the heading frame -> world frame."""
    return jnp.concatenate([targets[..., :3], rotate_xy(targets[..., 3:6], last[:, 2])], axis=-1)


def heading_norm(norm: dict) -> dict:
    """Normalisation statistics for heading-frame channels, from world-frame ones.

    Relative channels get mean 0; x and y share one scale (the rms of both world axes), since
    the heading rotation mixes them.
    """
    def adjust(mean, std, zero_mean, xy_pairs):
        power = std**2 + mean**2
        for i, j in xy_pairs:
            shared = jnp.sqrt((power[i] + power[j]) / 2)
            std = std.at[i].set(shared).at[j].set(shared)
        return jnp.where(zero_mean, 0.0, mean), std

    state_mean, state_std = adjust(norm["state_mean"], norm["state_std"], _STATE_ZERO_MEAN, ((3, 4), (9, 10)))
    target_mean, target_std = adjust(norm["target_mean"], norm["target_std"], _TARGET_ZERO_MEAN, ((3, 4),))
    return dict(norm, state_mean=state_mean, state_std=state_std, target_mean=target_mean, target_std=target_std)


def network_view(frame: str, last: jax.Array, norm: dict):
    """What a hybrid's network sees of windows ending at ``last`` [B, 12] (world frame):

    (view: [B, T, 12] world states -> states in ``frame``,
     to_world: an accel_error [B, 6] or [B, T, 6] (angular, linear) in ``frame`` or None -> world frame,
     the normalisation statistics of the states in ``frame``).
    The physics around the network stays in the world frame.
    """
    if frame == "world":
        return (lambda states: states), (lambda accel: accel), norm
    yaw0 = last[:, 2]

    def to_world(accel):
        if accel is None:
            return None
        seq = accel if accel.ndim == 3 else accel[:, None]
        seq = jnp.concatenate([seq[..., :3], rotate_xy(seq[..., 3:], yaw0)], axis=-1)
        return seq if accel.ndim == 3 else seq[:, 0]

    return (lambda states: states_to_heading(states, last)), to_world, heading_norm(norm)
