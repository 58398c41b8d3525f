"""Sampling-based model predictive control (MPPI) with any quadtcn predictor.

Each control step samples K command sequences around the previous plan (shifted one control
interval), predicts each one's body rates and velocities with a model, scores them against a
reference and moves the plan to the softmax-weighted mean of the candidates (temperature lambda).
Everything is pure JAX: ``make_mppi(...).step`` is one jit-compiled program per control step.

The predictor is any function ``(variables, past_states [P, 12], past_commands [P, 4],
future_commands [K, F, 4]) -> (mean [K, F, 6], spread [K, F, 6] or None)`` (SI units: body rate
rad/s, velocity m/s): one past shared by K candidate futures. ``broadcast_past`` builds it from a
Model by copying the past to K windows and calling the model's batched predict; ``ensemble_past``
does the same for stacked ensemble variables and returns the member spread; ``shared_past``
computes End2End-TCN's past positions once per call instead of K times (same signature).

Attitude along a candidate is integrated from the predicted body rates with the exact Euler
kinematics (``physics.euler_rates``, forward Euler at the model's dt); position integrates the
predicted world-frame velocity from the current position.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import physics, vehicles
from .data import windowing
from .errors import ConfigError
from .models import end2end
from .models.base import Model, Variables

PredictFn = Callable[[Variables, jax.Array, jax.Array, jax.Array], tuple[jax.Array, "jax.Array | None"]]


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """MPPI settings. Costs are sums over the horizon of squared errors times their weights."""

    samples: int = 256  # K candidate command sequences per control step
    horizon: int = 90  # F model steps predicted per candidate (the model's trained future_steps)
    hold: int = 2  # model steps each planned command is held (control interval = hold * dt)
    # lambda of the softmax weights exp(-(cost - best) / lambda), as a fraction of the gap between the
    # best and the median candidate's cost: a scale-free setting for any cost weights and model
    temperature: float = 0.1
    noise_std: float = 0.01  # std of the sampled command perturbations, fraction of the command range
    # correlation of the perturbations of successive intervals (AR(1) coefficient, 0: white); smooth
    # perturbations explore the long horizon with far fewer candidates than independent ones
    noise_correlation: float = 0.97
    iterations: int = 1  # MPPI updates per control step (each re-samples around the new plan)
    position_weight: float = 10.0  # per m^2
    velocity_weight: float = 1.0  # per (m/s)^2
    attitude_weight: tuple[float, float, float] = (0.5, 0.5, 2.0)  # roll, pitch, yaw, per rad^2
    effort_weight: float = 0.1  # per (command offset from hover / range)^2
    smoothness_weight: float = 2.0  # per (command change between intervals / range)^2
    # gain of the offset-free estimate of the acceleration the model misses, per control step
    # (0: none); small, because one step's velocity difference is mostly recording noise. It reads
    # the last past state given to ``step`` as measured: a caller with a fixed past sets it to 0
    disturbance_gain: float = 0.05
    terminal_weight: float = 5.0  # extra multiple of the last step's position and velocity cost
    risk_weight: float = 1.0  # ensembles: cost of the member spread, times the tracking weights

    def __post_init__(self):
        ints = {"samples": self.samples, "horizon": self.horizon, "hold": self.hold, "iterations": self.iterations}
        for name, value in ints.items():
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"MPPIConfig.{name} must be a positive integer, got {value!r}")
        if not self.temperature > 0 or not self.noise_std > 0:
            raise ConfigError(f"MPPIConfig: temperature and noise_std must be > 0, got {self.temperature}, {self.noise_std}")
        if not 0.0 <= self.disturbance_gain <= 1.0:
            raise ConfigError(f"MPPIConfig.disturbance_gain must be in [0, 1], got {self.disturbance_gain}")
        if not 0.0 <= self.noise_correlation < 1.0:
            raise ConfigError(f"MPPIConfig.noise_correlation must be in [0, 1), got {self.noise_correlation}")
        if len(self.attitude_weight) != 3:
            raise ConfigError(f"MPPIConfig.attitude_weight needs 3 numbers, got {self.attitude_weight!r}")

    @property
    def intervals(self) -> int:
        """Planned commands (control intervals) covering the horizon."""
        return math.ceil(self.horizon / self.hold)


class Reference(NamedTuple):
    """What the vehicle should do at model steps t0+1 .. t0+F."""

    pos: jax.Array  # [F, 3] world position, m
    vel: jax.Array  # [F, 3] world velocity, m/s
    euler: jax.Array  # [F, 3] roll, pitch, yaw, rad (roll and pitch usually 0)


class MPPIState(NamedTuple):
    """What MPPI carries between control steps (a pytree)."""

    plan: jax.Array  # [H, 4] planned commands, one per control interval, the vehicle's unit
    key: jax.Array  # PRNG key of the next sampling
    disturbance: jax.Array  # [3] estimated world acceleration the model misses, m/s^2
    expected: jax.Array  # [3] the velocity (m/s) the plan predicted for the next step's state (NaN at first)


class StepInfo(NamedTuple):
    """Diagnostics of one control step."""

    best_cost: jax.Array  # [] lowest candidate cost
    plan_cost: jax.Array  # [] cost of the previous plan (the candidate with zero noise)
    effective_samples: jax.Array  # [] 1 / sum(w^2) of the softmax weights
    saturated: jax.Array  # [4] bool: the command sent sits at the range's end
    predicted: jax.Array  # [F, 6] the previous plan's predicted body rate, velocity


class MPPI(NamedTuple):
    """init(key) -> MPPIState; step(variables, state, past_states, past_commands, reference) ->
    (command [4], new state, StepInfo); jit-compiled."""

    config: MPPIConfig
    init: Callable[[jax.Array], MPPIState]
    step: Callable[..., tuple[jax.Array, MPPIState, StepInfo]]


def broadcast_past(model: Model) -> PredictFn:
    """The plain shared-past predictor: the past copied to K windows, one batched model call."""

    def predict(variables, past_states, past_commands, future_commands):
        k = future_commands.shape[0]
        batch = windowing.make_batch(jnp.broadcast_to(past_states, (k,) + past_states.shape),
                                   jnp.broadcast_to(past_commands, (k,) + past_commands.shape), future_commands)
        return model.predict(variables, batch), None

    return predict


def over_members(single: PredictFn) -> PredictFn:
    """A predictor over stacked ensemble variables (leading member axis) from a one-member one:
    (mean, std over members), the members vmapped."""

    def predict(stacked, past_states, past_commands, future_commands):
        preds = jax.vmap(lambda v: single(v, past_states, past_commands, future_commands)[0])(stacked)
        return jnp.mean(preds, axis=0), jnp.std(preds, axis=0)

    return predict


def ensemble_past(model: Model) -> PredictFn:
    """``broadcast_past`` over stacked ensemble variables (leading member axis): (mean, std over members)."""
    return over_members(broadcast_past(model))


def has_shared_past(model: Model) -> bool:
    """Whether ``shared_past`` computes ``model``'s past once (End2End-TCN) rather than per candidate."""
    return model.name == "end2end_tcn" and isinstance(model.config, end2end.End2EndConfig)


def shared_past(model: Model) -> PredictFn:
    """The predictor (signature of ``broadcast_past``) that evaluates the shared past once per call.

    End2End-TCN: its network's P past positions run once (batch 1, ``TCN.warm``) and the K candidate
    futures continue from them (``TCN.extend``, ``end2end.shared_past_apply``); the prediction equals
    ``broadcast_past``'s up to float rounding. Other models fall back to ``broadcast_past``: the
    physics, LSTM and hybrid rollouts read the past only through their initial state (and the
    hybrids' network over it), so there is little to share.
    """
    if not has_shared_past(model):
        return broadcast_past(model)
    fn = end2end.shared_past_apply(model.config)
    return lambda variables, *window: (fn(variables, *window), None)


def predictor_fn(model: Model, members: int, *, shared: bool = True) -> PredictFn:
    """The predictor of ``model``'s ``members`` (> 1: mean and member spread, vmapped over the
    stacked variables; 1: the one member, a member axis of 1 accepted and squeezed). shared:
    ``shared_past`` where the model supports it, else ``broadcast_past``."""
    single = shared_past(model) if shared else broadcast_past(model)
    if members > 1:
        return over_members(single)
    return lambda stacked, *args: single(jax.tree.map(lambda x: x[0], stacked), *args)


def command_bounds(vehicle: vehicles.Vehicle) -> tuple[float, float, float]:
    """(lowest, highest, hover) command of ``vehicle``, its unit."""
    lo, hi = vehicle.command_range
    return float(lo), float(hi), float(min(max(vehicle.hover_command(), lo), hi))


def integrate_path(pred: jax.Array, last_state: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """(euler [..., F, 3] rad, pos [..., F, 3] m) along predictions pred [..., F, 6] from last_state [12].

    Position: cumulative sum of the predicted world velocity times dt. Attitude: forward Euler of
    ``physics.euler_rates`` of the predicted body rates (exact kinematics, not a small-angle one).
    """
    pos = last_state[3:6] + jnp.cumsum(pred[..., 3:6] * dt, axis=-2)

    def one(euler, rate):
        euler = euler + dt * physics.euler_rates(euler, rate)
        return euler, euler

    rates = jnp.moveaxis(pred[..., 0:3], -2, 0)
    euler0 = jnp.broadcast_to(last_state[0:3], rates.shape[1:])
    _, euler = jax.lax.scan(one, euler0, rates)
    return jnp.moveaxis(euler, 0, -2), pos


def tracking_cost(config: MPPIConfig, pred: jax.Array, last_state: jax.Array, reference: Reference,
                  dt: float) -> jax.Array:
    """[K] position, velocity and attitude tracking cost of predictions pred [K, F, 6]."""
    euler, pos = integrate_path(pred, last_state, dt)
    horizon = pred.shape[-2]
    step_weight = jnp.ones(horizon).at[-1].add(config.terminal_weight) / horizon
    pos_err = jnp.sum((pos - reference.pos) ** 2, axis=-1)
    vel_err = jnp.sum((pred[..., 3:6] - reference.vel) ** 2, axis=-1)
    angle = euler - reference.euler
    angle = angle.at[..., 2].set(jnp.arctan2(jnp.sin(angle[..., 2]), jnp.cos(angle[..., 2])))
    att_err = jnp.sum(jnp.asarray(config.attitude_weight) * angle**2, axis=-1)
    per_step = config.position_weight * pos_err + config.velocity_weight * vel_err + att_err
    return jnp.sum(per_step * step_weight, axis=-1)


def spread_cost(config: MPPIConfig, spread: jax.Array) -> jax.Array:
    """[K] risk term: the ensemble's velocity and body-rate spread [K, F, 6], weighted as the
    velocity and attitude errors it stands for."""
    weights = jnp.concatenate([jnp.asarray(config.attitude_weight), jnp.full(3, config.velocity_weight)])
    return config.risk_weight * jnp.mean(jnp.sum(weights * spread**2, axis=-1), axis=-1)


def command_cost(config: MPPIConfig, plans: jax.Array, previous: jax.Array, bounds) -> jax.Array:
    """[K] effort (offset from hover) and smoothness (change between intervals, starting from the
    last command sent, previous [4]) of plans [K, H, 4], both in fractions of the command range."""
    lo, hi, hover = bounds
    scale = hi - lo
    effort = jnp.mean(jnp.sum(((plans - hover) / scale) ** 2, axis=-1), axis=-1)
    steps = jnp.diff(jnp.concatenate([jnp.broadcast_to(previous, plans[:, :1].shape), plans], axis=1), axis=1)
    smooth = jnp.mean(jnp.sum((steps / scale) ** 2, axis=-1), axis=-1)
    return config.effort_weight * effort + config.smoothness_weight * smooth


def expand(plans: jax.Array, hold: int, horizon: int) -> jax.Array:
    """[K, F, 4] model-step commands: each planned command [K, H, 4] held ``hold`` steps."""
    return jnp.repeat(plans, hold, axis=1)[:, :horizon]


def noise_filter(intervals: int, rho: float) -> jax.Array:
    """[H, H] lower-triangular map from white noise to a stationary AR(1) sequence (coefficient rho,
    unit variance at every interval)."""
    i, j = jnp.arange(intervals)[:, None], jnp.arange(intervals)[None, :]
    weights = jnp.where(i >= j, rho ** jnp.maximum(i - j, 0).astype(jnp.float32), 0.0)
    # the first interval starts the sequence at unit variance; later ones add sqrt(1 - rho^2) innovations
    scale = jnp.where(j == 0, 1.0, jnp.sqrt(1.0 - rho**2))
    return (weights * scale).astype(jnp.float32)


def make_mppi(predict: PredictFn, config: MPPIConfig, vehicle: vehicles.Vehicle, dt: float) -> MPPI:
    """MPPI over ``predict`` (see the module docstring) for a vehicle's command range; dt is the
    model's sample interval (s). ``step`` is jit-compiled; pass the model's variables to it (not
    closed over, so a retrained model reuses the compiled program)."""
    if not dt > 0:
        raise ConfigError(f"make_mppi: dt must be > 0 s, got {dt}")
    bounds = command_bounds(vehicle)
    lo, hi, hover = bounds
    sigma = config.noise_std * (hi - lo)
    mix = noise_filter(config.intervals, config.noise_correlation)

    def init(key: jax.Array) -> MPPIState:
        nan3 = jnp.full(3, jnp.nan, jnp.float32)
        return MPPIState(jnp.full((config.intervals, 4), hover, jnp.float32), key, jnp.zeros(3, jnp.float32), nan3)

    ramp = dt * jnp.arange(1, config.horizon + 1, dtype=jnp.float32)[:, None]  # [F, 1] s
    next_step = min(config.hold, config.horizon) - 1  # index of the state the next control step starts from

    def costs(variables, plans, past_states, past_commands, reference, disturbance):
        mean, spread = predict(variables, past_states, past_commands, expand(plans, config.hold, config.horizon))
        mean = mean.at[..., 3:6].add(ramp * disturbance)  # the missed acceleration, integrated
        cost = tracking_cost(config, mean, past_states[-1], reference, dt)
        if spread is not None:
            cost = cost + spread_cost(config, spread)
        cost = cost + command_cost(config, plans, past_commands[-1], bounds)
        return jnp.where(jnp.isfinite(cost), cost, jnp.inf), mean

    def update(plan, key, variables, *inputs):
        noise = sigma * jnp.einsum("ij,kjc->kic", mix, jax.random.normal(key, (config.samples,) + plan.shape))
        noise = noise.at[0].set(0.0)  # candidate 0 is the plan itself
        plans = jnp.clip(plan + noise, lo, hi)
        cost, mean = costs(variables, plans, *inputs)
        best = jnp.min(cost)
        gap = jnp.nanmedian(jnp.where(jnp.isfinite(cost), cost, jnp.nan)) - best  # diverged candidates left out
        weights = jax.nn.softmax(-(cost - best) / (config.temperature * gap + 1e-12))
        new_plan = jnp.einsum("k,khc->hc", weights, plans)
        # the new plan's next velocity: the weighted candidates' (exact to first order in the small noise)
        ahead = jnp.where(jnp.isfinite(cost)[:, None], mean[:, next_step, 3:6], 0.0)
        info = (best, cost[0], 1.0 / jnp.sum(weights**2), mean[0], jnp.einsum("k,kc->c", weights, ahead))
        return new_plan, info

    @jax.jit
    def step(variables, state: MPPIState, past_states, past_commands, reference: Reference):
        key, *keys = jax.random.split(state.key, config.iterations + 1)
        # offset-free MPC: the velocity the last plan expected here against the one measured, as an
        # acceleration the model misses (wind, battery, its own bias), integrated with a small gain
        residual = (past_states[-1, 9:12] - state.expected) / (config.hold * dt)
        disturbance = jnp.where(jnp.all(jnp.isfinite(residual)),
                                state.disturbance + config.disturbance_gain * residual, state.disturbance)
        inputs = (past_states, past_commands, reference, disturbance)
        plan, infos = state.plan, []
        for k in keys:
            plan, info = update(plan, k, variables, *inputs)
            infos.append(info)
        expected = infos[-1][4]
        command = jnp.clip(plan[0], lo, hi)
        shifted = jnp.concatenate([plan[1:], plan[-1:]], axis=0)
        _, plan_cost, _, predicted, _ = infos[0]
        saturated = (command <= lo + 1e-6 * (hi - lo)) | (command >= hi - 1e-6 * (hi - lo))
        info = StepInfo(infos[-1][0], plan_cost, infos[-1][2], saturated, predicted)
        return command, MPPIState(shifted, key, disturbance, expected), info

    return MPPI(config, init, step)


def reference_window(pos: jax.Array, vel: jax.Array, yaw: jax.Array, acc: jax.Array | None = None,
                     g: float = 9.81) -> Reference:
    """A Reference from [F, 3] positions, [F, 3] velocities, [F] yaw and optionally [F, 3] world
    accelerations (m/s^2). Roll and pitch: the tilt that points the thrust along acc + g (the
    rigid body's differential flatness), or 0 without acc."""
    yaw = jnp.asarray(yaw, jnp.float32)
    if acc is None:
        roll = pitch = jnp.zeros_like(yaw)
    else:
        roll, pitch = physics.thrust_tilt(jnp.asarray(acc, jnp.float32) + jnp.array([0.0, 0.0, g], jnp.float32), yaw)
    euler = jnp.stack([roll, pitch, yaw], axis=-1)
    return Reference(jnp.asarray(pos, jnp.float32), jnp.asarray(vel, jnp.float32), euler)


def for_predictor(predictor: Any, config: MPPIConfig | None = None, *, vehicle: vehicles.Vehicle | None = None,
                  shared_past: bool = True, **overrides) -> tuple[MPPI, Variables]:
    """(MPPI, variables for its ``step``) for a loaded ``quadtcn.saving.Predictor``.

    The horizon is the model's future_steps and dt its sample interval (model.json); the vehicle is
    the model's (or ``vehicle``); an ensemble gets the risk-aware cost. shared_past: compute the past
    once per step where the model supports it (``shared_past``; same commands up to rounding).
    ``overrides`` replace fields of ``config`` (default ``MPPIConfig()``).
    """
    meta = predictor.metadata
    vehicle = vehicle or predictor.vehicle
    if vehicle is None:
        raise ConfigError(f"control.for_predictor: {predictor.model.name} was saved without a vehicle; pass vehicle=")
    if meta.get("future_steps") is None or meta.get("dt") is None:
        raise ConfigError(f"control.for_predictor: {predictor.model.name}'s model.json has no future_steps or dt")
    config = dataclasses.replace(config or MPPIConfig(), horizon=int(meta["future_steps"]), **overrides)
    fn = predictor_fn(predictor.model, predictor.members, shared=shared_past)
    return make_mppi(fn, config, vehicle, float(meta["dt"])), predictor.variables
