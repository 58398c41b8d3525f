"""Motor-, AccelError- and Combined-Hybrid: TCN components inside the rigid-body model.

Each learned component is a causal TCN reading, at position j, ``[norm state_j, norm u_{j+1}]``
(16 channels), so its output at j drives the transition j -> j+1:
    motor        4 rotor-thrust corrections: T = motor_thrusts(u_{j+1}) + thrust_scale_hover * m g / 4 * net
    accel_error  6 additive accelerations (angular rad/s^2, linear m/s^2) in the state derivative
    combined     both, each component with half the parameter count.
The rigid body, its integration and the output scales are ``HybridConfig.physics`` (a
``common.PhysicsPrior``, shared with LSTM-Hybrid). ``physics.step`` integrates one sample interval. Prediction rolls forward freely with
``lax.scan``: the TCN cache is warmed on the past window and every step evaluates ONE position
(``quadtcn.tcn.TCN.step``) on the predicted state. Training runs one causal pass over the true
sequence and integrates from TRUE states: one step from each (the paper's teacher forcing, the
default) or segments of ``segment_steps``, or it backpropagates through the free rollout
(``HybridConfig.train_mode``). The heads start at zero,
so an untrained hybrid predicts exactly like the nominal physics model.
"""

from __future__ import annotations

import dataclasses
import functools
import jax
import jax.numpy as jnp

from .. import physics, tcn
from ..errors import ConfigError
from . import common, frames
from .base import Model

IN_DIM = 16
KINDS = ("motor", "accel_error", "combined")
TRAIN_MODES = ("single_step", "segments", "multi_step")
COMPONENT_OUT = {"motor": 4, "accel_error": 6}


@dataclasses.dataclass(frozen=True)
class HybridConfig:
    """Hyper-parameters shared by the three TCN hybrids."""

    # Each TCN component: its blocks (``len(tcn.widths)``), taps, dilations, batch norm, dropout,
    # skips. With ``target_params`` > 0 the blocks take one constant width chosen so the
    # components' parameters total ``target_params``, and the widths given only count the blocks
    # (kept as 1s, so configs that build the same networks are equal); with 0 they are
    # ``tcn.widths`` as given. Default: the parameter count and 8 blocks of the Table II End2End-TCN.
    tcn: tcn.TCNConfig = tcn.TCNConfig(widths=(1,) * 8)
    target_params: int = 1_166_794
    # How training predicts the F future steps (evaluation always rolls out freely from t0):
    #   "single_step": teacher forcing, one physics step from every TRUE state (the paper's way);
    #   "segments": the F steps cut into segments of ``segment_steps``, each integrated from its
    #       TRUE start state with the components' outputs of the teacher-forced pass: multiple
    #       shooting without continuity terms (KNODE's sample-and-grow, Rao et al.'s 10-step
    #       unroll). One step's error is mostly recording noise; over K steps a model error grows
    #       K-fold while the noise does not, at one parallel TCN pass and K batched physics steps.
    #       Not the default: on the built-in flights it halves AccelError- and Combined-Hybrid's
    #       0.45 s velocity error, but on real flights (NanoBench) the terms it learns from true
    #       states diverge in the free rollout (docs/results.md);
    #   "multi_step": backpropagation through the free rollout (the TCN sequential, F steps).
    train_mode: str = "single_step"
    # Steps per segment of "segments" (1 is "single_step"; F integrates the whole future from t0
    # with the teacher-forced components).
    segment_steps: int = 10
    # The rigid body the components correct, its integration and the scale of their outputs:
    # motor's thrust_scale_hover, accel_error's angular_accel_scale and linear_accel_scale.
    physics: common.PhysicsPrior = common.PhysicsPrior()
    # What the TCN components see: "world" (states as recorded; the paper) or "heading" (states in
    # the frame of the window's last position and heading, as End2EndConfig.frame; accel_error's
    # linear outputs are rotated back). The physics integrates in the world frame.
    frame: str = "world"

    def __post_init__(self):
        common.check_choice(self.frame, frames.FRAMES, "HybridConfig.frame")
        common.check_choice(self.train_mode, TRAIN_MODES, "HybridConfig.train_mode")
        common.check_type(self.tcn, tcn.TCNConfig, "HybridConfig.tcn")
        common.check_type(self.physics, common.PhysicsPrior, "HybridConfig.physics")
        if self.segment_steps < 1:
            raise ConfigError(f"HybridConfig.segment_steps: must be >= 1, got {self.segment_steps}")
        if self.target_params < 0:
            raise ConfigError(f"HybridConfig.target_params: must be >= 0 (0: tcn.widths as given), got {self.target_params}")
        if self.target_params:  # the widths are derived: only their count is the config's
            object.__setattr__(self, "tcn", dataclasses.replace(self.tcn, widths=(1,) * len(self.tcn.widths)))

    @classmethod
    def upgrade(cls, data: dict) -> dict:
        """A saved config as this version reads it: the TCN's fields, once kept flat here, nested in
        ``tcn``; explicit ``widths`` (``target_params`` then unused) or ``blocks`` of derived width;
        no ``segment_steps`` before the "segments" mode (unused by the modes those versions had)."""
        data = dict(data)
        if "train_mode" in data:
            data.setdefault("segment_steps", cls.segment_steps)
        blocks, widths = data.pop("blocks", None), data.get("widths")
        if widths:
            data["target_params"] = 0
        elif "widths" in data or blocks is not None:
            data["widths"] = (1,) * int(blocks or 8)  # only counts the blocks: their width is derived
        return common.nest_fields(data, "tcn", tcn.TCNConfig, uncopied=("bn_momentum", "bn_epsilon"))


def component_names(kind: str) -> tuple[str, ...]:
    common.check_choice(kind, KINDS, "hybrid kind")
    return ("motor", "accel_error") if kind == "combined" else (kind,)


@functools.lru_cache(maxsize=128)
def component_widths(config: HybridConfig, kind: str, name: str) -> tuple[int, ...]:
    """Block widths of one component: explicit, or a constant width fitting its share of the parameter count."""
    blocks = len(config.tcn.widths)
    if not config.target_params:
        return config.tcn.widths
    names = component_names(kind)
    make = lambda n, w: tcn.TCN(dataclasses.replace(config.tcn, widths=(w,) * blocks), IN_DIM, COMPONENT_OUT[n])  # noqa: E731
    if name == names[0]:
        share = config.target_params // len(names)
    else:  # the second component takes what the first left, so the total lands on the target
        first = component_widths(config, kind, names[0])
        share = config.target_params - make(names[0], first[0]).param_count()
    width = tcn.width_for_params(share, lambda w: make(name, w))
    return (width,) * blocks


def networks(config: HybridConfig, kind: str) -> dict[str, tcn.TCN]:
    return {name: tcn.TCN(dataclasses.replace(config.tcn, widths=component_widths(config, kind, name)), IN_DIM,
                          COMPONENT_OUT[name], zero_head=True)
            for name in component_names(kind)}


def batched_step(physics_params: dict, states, thrusts, accel_error, prior: common.PhysicsPrior) -> jax.Array:
    """physics.step over any leading dimensions: states [..., 12], thrusts [..., 4], accel [..., 6] or None."""
    lead = states.shape[:-1]
    flat = lambda a: None if a is None else a.reshape((-1, a.shape[-1]))  # noqa: E731
    one = lambda s, t, a: physics.step(physics_params, s, t, prior.dt_s, accel_error=a,  # noqa: E731
                                       solver=prior.solver, substeps=prior.substeps)
    nxt = jax.vmap(one)(flat(states), flat(thrusts), flat(accel_error))
    return nxt.reshape(lead + (12,))


def base_thrusts(physics_params: dict, batch: dict, prior: common.PhysicsPrior, teacher: bool) -> jax.Array:
    """Rotor thrusts (N) of the nominal actuators: [B, P+F-1, 4] along ``common.teacher_sequence``
    (teacher) or [B, F, 4] over the future intervals."""
    if not teacher:
        return common.future_thrusts(physics_params, batch, prior.vehicle, prior.dt_s)
    return common.command_thrusts(physics_params, batch, prior.vehicle, prior.dt_s)[:, 1:]


def actuation(outputs: dict, physics_params: dict, thrusts, prior: common.PhysicsPrior):
    """(rotor thrusts [..., 4] N, accel_error [..., 6] or None): the nominal thrusts [..., 4]
    corrected by the components' outputs."""
    if "motor" in outputs:
        hover = physics_params["mass"] * physics_params["g"] / 4.0
        thrusts = thrusts + prior.thrust_scale_hover * hover * outputs["motor"]
    accel = None
    if "accel_error" in outputs:
        scale = jnp.array([prior.angular_accel_scale] * 3 + [prior.linear_accel_scale] * 3)
        accel = outputs["accel_error"] * scale
    return thrusts, accel


def segment_steps(physics_params: dict, states, thrusts, accel, prior: common.PhysicsPrior, k: int) -> jax.Array:
    """[B, F, 12] states reached by integrating segments of ``k`` steps, each from the true state
    at its start: states [B, F, 12] (true x_j), thrusts [B, F, 4] and accel [B, F, 6] or None drive
    j -> j+1. Row j is k steps or fewer from its segment's start (k = 1: all from true states)."""
    if k == 1:
        return batched_step(physics_params, states, thrusts, accel, prior)
    b, f = states.shape[:2]
    n = -(-f // k)  # segments; the last one is padded with its edge values and cut off again
    pad = lambda a: None if a is None else jnp.pad(a, ((0, 0), (0, n * k - f), (0, 0)), mode="edge")  # noqa: E731
    cut = lambda a: None if a is None else jnp.swapaxes(pad(a).reshape(b, n, k, -1), 0, 2)  # [k, n, B, .]  # noqa: E731

    def one(state, drive):
        nxt = batched_step(physics_params, state, drive[0], drive[1], prior)
        return nxt, nxt

    starts = jnp.swapaxes(pad(states)[:, ::k], 0, 1)  # [n, B, 12]: the true state where each segment starts
    _, reached = jax.lax.scan(one, starts, (cut(thrusts), cut(accel)))  # [k, n, B, 12]
    return jnp.swapaxes(reached, 0, 2).reshape(b, n * k, 12)[:, :f]


def hybrid_functions(kind: str, config: HybridConfig) -> dict:
    """init, teacher-forced and free-rollout functions of one hybrid (make_model wraps them)."""
    nets = networks(config, kind)
    prior = config.physics
    sub = lambda variables, name: {"params": variables["params"][name],  # noqa: E731
                                   "batch_stats": variables["batch_stats"][name]}

    def init(key, example_batch, *, norm=None):
        norm = common.as_norm(norm, example_batch)
        keys = jax.random.split(key, len(nets))
        parts = {name: net.init(k) for (name, net), k in zip(nets.items(), keys)}
        return common.make_variables({n: v["params"] for n, v in parts.items()},
                                     {n: v["batch_stats"] for n, v in parts.items()},
                                     {"norm": norm, "physics": physics.vehicle_params(prior.vehicle)})

    def teacher(variables, batch, *, train=False, rng=None):
        """Predictions from the TRUE states, one step or ``segment_steps`` (train_mode "segments")
        from each: [B, F, 6] SI, new batch stats."""
        common.require_keys(batch, ("past_states", "past_commands", "future_commands", "future_states"), kind)
        norm, phys = variables["consts"]["norm"], variables["consts"]["physics"]
        states, commands = common.teacher_sequence(batch)
        start = batch["past_states"].shape[1] - 1
        view, to_world, net_norm = frames.network_view(config.frame, states[:, start], norm)
        x = common.step_inputs(view(states), commands, net_norm)
        rngs = dict(zip(nets, jax.random.split(rng, len(nets)))) if rng is not None else {}
        outputs, new_stats = {}, {}
        for name, net in nets.items():
            out, new_stats[name] = net.apply(sub(variables, name), x, train=train, rng=rngs.get(name))
            outputs[name] = out[:, start:]
        thrusts, accel = actuation(outputs, phys, base_thrusts(phys, batch, prior, True)[:, start:], prior)
        steps = config.segment_steps if config.train_mode == "segments" else 1
        nxt = segment_steps(phys, states[:, start:], thrusts, to_world(accel), prior, steps)
        return common.state_targets(nxt), new_stats

    def rollout(variables, batch, *, train=False, rng=None):
        """Free F-step rollout from last_state: [B, F, 6] SI, new batch stats (from the warm-up)."""
        common.require_keys(batch, ("past_states", "past_commands", "future_commands", "last_state"), kind)
        norm, phys = variables["consts"]["norm"], variables["consts"]["physics"]
        past_states, past_commands = batch["past_states"], batch["past_commands"]
        view, to_world, net_norm = frames.network_view(config.frame, jnp.asarray(batch["last_state"], jnp.float32), norm)
        caches, new_stats = {}, {}
        rngs = dict(zip(nets, jax.random.split(rng, len(nets)))) if rng is not None else {}
        for name, net in nets.items():
            v = sub(variables, name)
            if past_states.shape[1] > 1:
                x_past = common.step_inputs(view(past_states[:, :-1]), past_commands[:, 1:], net_norm)
                _, new_stats[name], caches[name] = net.warm(v, x_past, train=train, rng=rngs.get(name))
            else:
                caches[name], new_stats[name] = net.init_cache(v, past_states.shape[0]), v["batch_stats"]

        def one_step(carry, inputs):
            (state, caches), (command, nominal) = carry, inputs
            x_t = common.step_inputs(view(state[:, None])[:, 0], command, net_norm)
            outputs, new_caches = {}, {}
            for name, net in nets.items():
                outputs[name], new_caches[name] = net.step(sub(variables, name), caches[name], x_t)
            thrusts, accel = actuation(outputs, phys, nominal, prior)
            nxt = batched_step(phys, state, thrusts, to_world(accel), prior)
            return (nxt, new_caches), common.state_targets(nxt)

        inputs = tuple(jnp.swapaxes(a, 0, 1) for a in (batch["future_commands"], base_thrusts(phys, batch, prior, False)))
        _, preds = jax.lax.scan(one_step, (batch["last_state"], caches), inputs)
        return jnp.swapaxes(preds, 0, 1), new_stats

    return {"init": init, "teacher": teacher, "rollout": rollout}


def make_model(kind: str, config: HybridConfig | None = None) -> Model:
    """The ``{kind}_hybrid`` predictor; kind in ``KINDS``."""
    config = config or HybridConfig()
    fns = hybrid_functions(kind, config)

    def apply(variables, batch, *, train=False, rng=None):
        if train and config.train_mode != "multi_step":
            return fns["teacher"](variables, batch, train=True, rng=rng)
        pred, new_stats = fns["rollout"](variables, batch, train=train, rng=rng)
        return pred, (new_stats if train else variables["batch_stats"])

    return Model(f"{kind}_hybrid", config, fns["init"], apply)
