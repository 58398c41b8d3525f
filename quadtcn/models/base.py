"""The one model interface every predictor shares.

A batch is a plain dict of arrays in SI units (see ``quadtcn.data.windowing.gather``):
    inputs           [B, P+F, 16]  augmented sequence: states (12) and commands (4); future state slots 0
    past_states      [B, P, 12]    euler, pos, body_rate, vel at t0-P+1 .. t0
    past_commands    [B, P, 4]     commands at t0-P+1 .. t0
    future_commands  [B, F, 4]     commands at t0+1 .. t0+F
    last_state       [B, 12]       state at t0 (== past_states[:, -1])
    future_states    [B, F, 12]    true states at t0+1 .. t0+F (training only; teacher forcing)
    targets          [B, F, 6]     true body_rate, vel at t0+1 .. t0+F
Command u_k drives the transition from state k-1 to state k (the paper's f(x_{t0-1}, u_{t0}) = x_{t0}),
so the state at t0+1 follows from last_state and future_commands[:, 0]; the simulator records
commands with this convention.

Variables are a plain dict pytree:
    {"params": trainable, "batch_stats": updated by batch norm in train mode,
     "consts": fixed (normalisation statistics under "norm", fixed physics parameters ...)}
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax

Batch = dict[str, jax.Array]
Variables = dict[str, Any]


class Model(NamedTuple):
    """A predictor as a pair of pure functions bound to one frozen config.

    init(key, example_batch, *, norm=None) -> variables
    apply(variables, batch, *, train=False, rng=None) -> (pred [B, F, 6] SI, new_batch_stats)
    """

    name: str
    config: Any
    init: Callable[..., Variables]
    apply: Callable[..., tuple[jax.Array, Any]]

    def predict(self, variables: Variables, batch: Batch, train: bool = False) -> jax.Array:
        """[B, F, 6] predicted body_rate (rad/s) and vel (m/s) at t0+1 .. t0+F."""
        return self.apply(variables, batch, train=train)[0]
