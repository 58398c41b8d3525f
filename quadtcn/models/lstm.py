"""LSTM-Hybrid after Mohajerin & Waslander (2019, arXiv 1806.00526).

A small encoder maps the last ``context_steps`` normalised past states and commands to the LSTM's
initial (c, h); Flax's LSTM cell (``nn.OptimizedLSTMCell``) then steps over the future, reading
[norm predicted state_j, norm u_{j+1}], and emits per-step rotor-thrust corrections (or additive
accelerations) that drive the same rigid-body ``physics.step`` as the TCN hybrids. Always trained
through the multi-step rollout. The output layer starts at zero, so an untrained model predicts
like the nominal physics model.
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp
from flax import linen as nn

from .. import physics
from ..conv import TORCH_INIT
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
        common.check_type(self.physics, common.PhysicsPrior, "LSTMConfig.physics")
        if min(self.hidden, self.context_steps, self.encoder_hidden) < 1:
            raise ConfigError("LSTMConfig: hidden, context_steps and encoder_hidden must be >= 1")


class LSTMNetwork(nn.Module):
    """Encoder (past -> initial carry), Flax's LSTM cell and the zero-initialised output layer.

    Submodules ``encoder_0``, ``encoder_1`` (``nn.Dense``, PyTorch-like init), ``cell``
    (``nn.OptimizedLSTMCell``: per step one matmul for the four gates' input weights and one for
    their recurrent weights), ``out`` (``nn.Dense``, zeros: an untrained model predicts like the
    nominal physics). ``__call__`` (init) runs all.
    """

    hidden: int
    encoder_hidden: int
    outputs: int

    def setup(self):
        self.encoder_0 = nn.Dense(self.encoder_hidden, kernel_init=TORCH_INIT)
        self.encoder_1 = nn.Dense(2 * self.hidden, kernel_init=TORCH_INIT)
        # U(+-1/sqrt(16 + H)) on every gate weight: PyTorch-like over the joint [x, h] input of the
        # gates, the initialisation LSTM-Hybrid's settings were chosen with (Flax's cell splits the
        # weights into input [16, H] and recurrent [H, H] kernels, hence the two scales)
        joint = IN_DIM + self.hidden
        self.cell = nn.OptimizedLSTMCell(
            self.hidden,
            kernel_init=nn.initializers.variance_scaling(IN_DIM / (3.0 * joint), "fan_in", "uniform"),
            recurrent_kernel_init=nn.initializers.variance_scaling(self.hidden / (3.0 * joint), "fan_in", "uniform"))
        self.out = nn.Dense(self.outputs, kernel_init=nn.initializers.zeros)

    def initial(self, flat: jax.Array):
        """Carry (c0, h0) [B, H] each (Flax's order) from the flattened context [B, context_steps * 16]."""
        h0, c0 = jnp.split(self.encoder_1(jnp.tanh(self.encoder_0(flat))), 2, axis=-1)
        return c0, jnp.tanh(h0)

    def step(self, carry, x: jax.Array):
        """One LSTM step: carry (c, h), x [B, 16] -> (new carry, output [B, outputs])."""
        carry, h = self.cell(carry, x)
        return carry, self.out(h)

    def __call__(self, flat: jax.Array, x: jax.Array):
        return self.step(self.initial(flat), x)


def network(config: LSTMConfig) -> LSTMNetwork:
    return LSTMNetwork(config.hidden, config.encoder_hidden, OUTPUTS[config.output])


def init_lstm_params(key, config: LSTMConfig) -> dict:
    """Encoder, LSTM cell and output layer parameters (``LSTMNetwork``'s)."""
    example = (jnp.zeros((1, config.context_steps * IN_DIM)), jnp.zeros((1, IN_DIM)))
    params = network(config).init(key, *example)["params"]
    # forget-gate bias 1 (Jozefowicz et al. 2015): remember by default (the cell's bias lives in
    # its recurrent gate layers, "hf" for the forget gate)
    cell = dict(params["cell"])
    cell["hf"] = {**cell["hf"], "bias": jnp.ones_like(cell["hf"]["bias"])}
    return {**params, "cell": cell}


def initial_carry(p: dict, batch: dict, norm: dict, config: LSTMConfig, view=lambda states: states):
    """(c0, h0) [B, H] from the last context_steps normalised past states and commands; ``view``
    maps [B, T, 12] states to the frame the network sees."""
    x = common.step_inputs(view(batch["past_states"]), batch["past_commands"], norm)  # [B, P, 16]
    missing = config.context_steps - x.shape[1]
    if missing > 0:
        x = jnp.pad(x, ((0, 0), (missing, 0), (0, 0)))
    flat = x[:, -config.context_steps:].reshape(x.shape[0], -1)
    return network(config).apply({"params": p}, flat, method=LSTMNetwork.initial)


def make_model(config: LSTMConfig | None = None) -> Model:
    """The lstm_hybrid predictor."""
    config = config or LSTMConfig()
    component = "motor" if config.output == "thrust" else "accel_error"
    prior = config.physics
    net = network(config)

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
            lstm_carry, out = net.apply({"params": p}, lstm_carry, x_t, method=LSTMNetwork.step)
            thrusts, accel = actuation({component: out}, phys, nominal, prior)
            nxt = batched_step(phys, state, thrusts, to_world(accel), prior)
            return (nxt, lstm_carry), common.state_targets(nxt)

        carry = (batch["last_state"], initial_carry(p, batch, net_norm, config, view))
        inputs = tuple(jnp.swapaxes(a, 0, 1) for a in (batch["future_commands"], base_thrusts(phys, batch, prior, False)))
        _, preds = jax.lax.scan(one_step, carry, inputs)
        return jnp.swapaxes(preds, 0, 1), variables["batch_stats"]

    return Model("lstm_hybrid", config, init, apply)
