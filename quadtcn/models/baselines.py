"""Reference predictors: zero-order hold, nominal physics, and physics with identified parameters."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from .. import physics, vehicles
from . import common
from .base import Model

# Positive physical parameters identified as log-scale factors: value = nominal * exp(theta).
LOG_SCALED = ("mass", "arm_length", "inertia", "cq_ct", "k_t", "k_r")
# Thrust-curve coefficients identified as scaled offsets: value = nominal + theta * scale.
THRUST_TERMS = ("thrust_quad", "thrust_lin", "thrust_const")
# Bounds of the trainable identification parameters: a log-scale factor within [1/4, 4] of the
# start vehicle, a thrust offset within two hover thrusts per rotor; a fit outside them has failed.
LOG_SCALE_BOUND = math.log(4.0)
THRUST_OFFSET_BOUND = 2.0


@dataclasses.dataclass(frozen=True)
class HoldConfig:
    """Zero-order hold has no options."""


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Options of the physics-based predictors (nominal and system-identified)."""

    # The vehicle integrated (physics) or the start of the fit (physics_sysid), the sample interval
    # and its solver; the prior's correction scales go unused: nothing is corrected.
    physics: common.PhysicsPrior = common.PhysicsPrior()

    def __post_init__(self):
        common.check_type(self.physics, common.PhysicsPrior, "PhysicsConfig.physics")

    @classmethod
    def upgrade(cls, data: dict) -> dict:
        """A saved config as this version reads it: vehicle, dt_s, solver and substeps, once kept
        flat here, nested in ``physics``."""
        return common.nest_fields(data, "physics", common.PhysicsPrior,
                                  uncopied=("thrust_scale_hover", "angular_accel_scale", "linear_accel_scale"))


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
    """[B, F, 6] body_rate, vel of the physics rollout from each window's last state."""
    prior = config.physics
    thrusts = common.future_thrusts(physics_params, batch, prior.vehicle, prior.dt_s)
    one = lambda s, t: physics.rollout_thrusts(physics_params, s, t, prior.dt_s,  # noqa: E731
                                               solver=prior.solver, substeps=prior.substeps)
    return common.state_targets(jax.vmap(one)(batch["last_state"], thrusts))


def make_physics(config: PhysicsConfig | None = None) -> Model:
    """The nominal physics model (parameters fixed in consts)."""
    config = config or PhysicsConfig()

    def init(key, example_batch, *, norm=None):
        del key
        consts = {"norm": common.as_norm(norm, example_batch),
                  "physics": physics.vehicle_params(config.physics.vehicle)}
        return common.make_variables({}, {}, consts)

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng
        return batched_rollout(variables["consts"]["physics"], batch, config), variables["batch_stats"]

    return Model("physics", config, init, apply)


def thrust_scales(physics_params: dict, vehicle: vehicles.Vehicle) -> dict[str, jax.Array]:
    """Offset scale of each thrust term: a unit offset adds one hover thrust (m g / 4) at the
    command where the vehicle's range is widest from zero (so the scales suit any command unit)."""
    hover = physics_params["mass"] * physics_params["g"] / 4.0
    reference = max(abs(vehicle.command_range[0]), abs(vehicle.command_range[1]))
    return {"thrust_quad": hover / reference**2, "thrust_lin": hover / reference, "thrust_const": hover}


def identified_params(params: dict, consts: dict) -> dict[str, jax.Array]:
    """Physical parameters from the trainable log-scales and thrust offsets (g, the geometry and
    the command range stay fixed). Both are bounded (``LOG_SCALE_BOUND``, ``THRUST_OFFSET_BOUND``)
    so every value stays physical: masses, inertias, lengths and drags positive."""
    base, scales = consts["physics"], consts["thrust_scale"]
    out = dict(base)
    for key in LOG_SCALED:
        out[key] = base[key] * jnp.exp(jnp.clip(params["log_scale"][key], -LOG_SCALE_BOUND, LOG_SCALE_BOUND))
    for key in THRUST_TERMS:
        offset = jnp.clip(params["thrust_offset"][key], -THRUST_OFFSET_BOUND, THRUST_OFFSET_BOUND)
        out[key] = base[key] + offset * scales[key]
    return out


def make_physics_sysid(config: PhysicsConfig | None = None) -> Model:
    """Physics model whose parameters (all but g) are trainable, parameterised for Adam."""
    config = config or PhysicsConfig()

    def init(key, example_batch, *, norm=None):
        del key
        base = physics.vehicle_params(config.physics.vehicle)
        # A zero drag cannot grow by a log-scale: start the fit from a small one instead.
        base["k_t"] = jnp.maximum(base["k_t"], 0.01)
        base["k_r"] = jnp.maximum(base["k_r"], 0.01 * jnp.min(base["inertia"]))
        params = {"log_scale": {k: jnp.zeros_like(base[k]) for k in LOG_SCALED},
                  "thrust_offset": {k: jnp.zeros_like(base[k]) for k in THRUST_TERMS}}
        consts = {"norm": common.as_norm(norm, example_batch), "physics": base, "thrust_scale": thrust_scales(base, config.physics.vehicle)}
        return common.make_variables(params, {}, consts)

    def apply(variables, batch, *, train=False, rng=None):
        del train, rng
        phys = identified_params(variables["params"], variables["consts"])
        return batched_rollout(phys, batch, config), variables["batch_stats"]

    return Model("physics_sysid", config, init, apply)
