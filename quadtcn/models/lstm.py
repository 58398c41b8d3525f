"""LSTM-Hybrid after Mohajerin & Waslander (2019, arXiv 1806.00526).

A small encoder maps the last ``context_steps`` normalised past states and commands to the LSTM's
initial (h, c); the LSTM then steps over the future, reading [norm predicted state_j, norm u_{j+1}],
and emits per-step rotor-thrust corrections (or additive accelerations) that drive the same
rigid-body ``physics.step`` as the TCN hybrids. Always trained through the multi-step rollout.
The output layer starts at zero, so an untrained model predicts like the nominal physics model.
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp

from .. import physics, tcn
from ..errors import ConfigError
from . import common, frames
from .base import Model
from .hybrid import actuation, base_thrusts, batched_step

IN_DIM = 16
OUTPUTS = {"thrust": 4, "accel_error": 6}


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    """LSTM-Hybrid hyper-parameters."""

    # LSTM hidden (and cell) size.
    hidden: int = 128
    # Past steps (states + commands) the initial-state encoder reads; shorter windows are zero-padded.
    context_steps: int = 10
    # Width of the encoder's hidden layer.
    encoder_hidden: int = 256
    # What the LSTM outputs per step: "thrust" (rotor-thrust corrections) or "accel_error".
    output: str = "thrust"
    # The rigid body the LSTM corrects, its integration and the scale of the outputs
    # (thrust_scale_hover for "thrust", angular_accel_scale and linear_accel_scale for "accel_error").
    physics: common.PhysicsPrior = common.PhysicsPrior()
    # What the encoder and the LSTM see: "world" (states as recorded; Mohajerin & Waslander) or
    # "heading" (states in the frame of the last position and heading, as End2EndConfig.frame;
    # accel_error's linear outputs are rotated back): the dynamics do not depend on position and
    # heading, so every heading in the data teaches the same correction. The physics integrates
    # in the world frame.
    frame: str = "world"

    def __post_init__(self):
        common.check_choice(self.output, tuple(OUTPUTS), "LSTMConfig.output")
        common.check_choice(self.frame, frames.FRAMES, "LSTMConfig.frame")
        common.check_prior(self, "LSTMConfig")
        if min(self.hidden, self.context_steps, self.encoder_hidden) < 1:
            raise ConfigError("LSTMConfig: hidden, context_steps and encoder_hidden must be >= 1")


def init_lstm_params(key, config: LSTMConfig) -> dict:
    """Encoder, LSTM cell and output layer parameters."""
    h = config.hidden
    cell = tcn.dense_spec(IN_DIM + h, 4 * h)
    # forget-gate bias 1 (Jozefowicz et al. 2015): remember by default
    cell["bias"] = jnp.zeros(4 * h).at[h:2 * h].set(1.0)
    return tcn.materialize(key, {
        "encoder_0": tcn.dense_spec(config.context_steps * IN_DIM, config.encoder_hidden),
        "encoder_1": tcn.dense_spec(config.encoder_hidden, 2 * h),
        "cell": cell,
        "out": tcn.dense_spec(h, OUTPUTS[config.output], zero=True),
    })


def lstm_cell(p: dict, carry, x):
    """One LSTM step: carry (h, c) [B, H] each, x [B, in] -> new carry."""
    h, c = carry
    gates = tcn.dense(p, jnp.concatenate([x, h], axis=-1))
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def initial_carry(p: dict, batch: dict, norm: dict, config: LSTMConfig, view=lambda states: states):
    """(h0, c0) [B, H] from the last context_steps normalised past states and commands; ``view``
    maps [B, T, 12] states to the frame the network sees."""
    x = common.step_inputs(view(batch["past_states"]), batch["past_commands"], norm)  # [B, P, 16]
    missing = config.context_steps - x.shape[1]
    if missing > 0:
        x = jnp.pad(x, ((0, 0), (missing, 0), (0, 0)))
    flat = x[:, -config.context_steps:].reshape(x.shape[0], -1)
    z = jnp.tanh(tcn.dense(p["encoder_0"], flat))
    h0, c0 = jnp.split(tcn.dense(p["encoder_1"], z), 2, axis=-1)
    return jnp.tanh(h0), c0


def make_model(config: LSTMConfig | None = None) -> Model:
    """The lstm_hybrid predictor."""
    config = config or LSTMConfig()
    component = "motor" if config.output == "thrust" else "accel_error"
    prior = config.physics

    def init(key, example_batch, *, norm=None):
        norm = common.as_norm(norm, example_batch)
        return common.make_variables(init_lstm_params(key, config), {},
                                     {"norm": norm, "physics": physics.vehicle_params(prior.vehicle)})

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng  # no batch norm, no dropout
        common.require_keys(batch, ("past_states", "past_commands", "future_commands", "last_state"), "lstm_hybrid")
        p, norm, phys = variables["params"], variables["consts"]["norm"], variables["consts"]["physics"]
        view, to_world, net_norm = frames.network_view(config.frame, jnp.asarray(batch["last_state"], jnp.float32), norm)

        def one_step(carry, inputs):
            (state, lstm_carry), (command, nominal) = carry, inputs
            x_t = common.step_inputs(view(state[:, None])[:, 0], command, net_norm)
            lstm_carry = lstm_cell(p["cell"], lstm_carry, x_t)
            thrusts, accel = actuation({component: tcn.dense(p["out"], lstm_carry[0])}, phys, nominal, prior)
            nxt = batched_step(phys, state, thrusts, to_world(accel), prior)
            return (nxt, lstm_carry), common.state_targets(nxt)

        carry = (batch["last_state"], initial_carry(p, batch, net_norm, config, view))
        inputs = tuple(jnp.swapaxes(a, 0, 1) for a in (batch["future_commands"], base_thrusts(phys, batch, prior, False)))
        _, preds = jax.lax.scan(one_step, carry, inputs)
        return jnp.swapaxes(preds, 0, 1), variables["batch_stats"]

    return Model("lstm_hybrid", config, init, apply)
