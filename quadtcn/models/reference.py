"""Reference predictors: zero-order hold, nominal physics, and physics with identified parameters."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .. import params as nominal
from .. import physics
from ..errors import ConfigError
from . import common
from .base import Model

# Positive physical parameters identified as log-scale factors: value = nominal * exp(theta).
LOG_SCALED = ("mass", "arm_length", "inertia", "cq_ct", "k_t", "k_r")
# Thrust-curve coefficients identified as scaled offsets: value = nominal + theta * scale.
THRUST_TERMS = ("thrust_quad", "thrust_lin", "thrust_const")
# Command at which a unit offset of every thrust term changes the thrust by one hover thrust.
REFERENCE_COMMAND = 100.0


@dataclasses.dataclass(frozen=True)
class HoldConfig:
    """Zero-order hold has no options."""


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Options of the physics-based predictors (nominal and system-identified)."""

    # Sample interval integrated per step, s (the paper's data: 100 Hz).
    dt_s: float = 0.01
    # diffrax solver for one interval (see quadtcn.physics.SOLVERS).
    solver: str = "rk4"
    # Fixed solver steps per interval.
    substeps: int = 1

    def __post_init__(self):
        common.check_choice(self.solver, tuple(physics.SOLVERS), "PhysicsConfig.solver")
        if self.substeps < 1 or self.dt_s <= 0:
            raise ConfigError(f"PhysicsConfig: substeps must be >= 1 and dt_s > 0, got {self.substeps}, {self.dt_s}")


def make_hold(config: HoldConfig | None = None) -> Model:
    """Predict the last measured body_rate and vel for every future step."""
    config = config or HoldConfig()

    def init(key, example_batch, *, norm=None):
        del key
        return common.make_variables({}, {}, {"norm": common.as_norm(norm, example_batch)})

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng
        last = common.state_targets(batch["last_state"])
        horizon = batch["future_commands"].shape[1]
        return jnp.repeat(last[:, None, :], horizon, axis=1), variables["batch_stats"]

    return Model("hold", config, init, apply)


def batched_rollout(physics_params: dict, batch: dict, config: PhysicsConfig) -> jax.Array:
    """[B, F, 6] body_rate, vel of physics.rollout from each window's last state."""
    one = lambda s, u: physics.rollout(physics_params, s, u, config.dt_s,  # noqa: E731
                                       solver=config.solver, substeps=config.substeps)
    return common.state_targets(jax.vmap(one)(batch["last_state"], batch["future_commands"]))


def make_physics(config: PhysicsConfig | None = None) -> Model:
    """The nominal physics model (parameters fixed in consts)."""
    config = config or PhysicsConfig()

    def init(key, example_batch, *, norm=None):
        del key
        consts = {"norm": common.as_norm(norm, example_batch),
                  "physics": common.physics_consts(nominal.nominal_params())}
        return common.make_variables({}, {}, consts)

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng
        return batched_rollout(variables["consts"]["physics"], batch, config), variables["batch_stats"]

    return Model("physics", config, init, apply)


def thrust_scales(physics_params: dict) -> dict[str, jax.Array]:
    """Offset scale of each thrust term: a unit offset adds one hover thrust (m g / 4) at u = 100."""
    hover = physics_params["mass"] * physics_params["g"] / 4.0
    return {"thrust_quad": hover / REFERENCE_COMMAND**2, "thrust_lin": hover / REFERENCE_COMMAND,
            "thrust_const": hover}


def identified_params(params: dict, consts: dict) -> dict[str, jax.Array]:
    """Physical parameters from the trainable log-scales and thrust offsets (g stays nominal)."""
    base, scales = consts["physics"], consts["thrust_scale"]
    out = dict(base)
    for key in LOG_SCALED:
        out[key] = base[key] * jnp.exp(params["log_scale"][key])
    for key in THRUST_TERMS:
        out[key] = base[key] + params["thrust_offset"][key] * scales[key]
    return out


def make_physics_sysid(config: PhysicsConfig | None = None) -> Model:
    """Physics model whose parameters (all but g) are trainable, parameterised for Adam."""
    config = config or PhysicsConfig()

    def init(key, example_batch, *, norm=None):
        del key
        base = common.physics_consts(nominal.nominal_params())
        params = {"log_scale": {k: jnp.zeros_like(base[k]) for k in LOG_SCALED},
                  "thrust_offset": {k: jnp.zeros_like(base[k]) for k in THRUST_TERMS}}
        consts = {"norm": common.as_norm(norm, example_batch), "physics": base, "thrust_scale": thrust_scales(base)}
        return common.make_variables(params, {}, consts)

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng
        phys = identified_params(variables["params"], variables["consts"])
        return batched_rollout(phys, batch, config), variables["batch_stats"]

    return Model("physics_sysid", config, init, apply)
