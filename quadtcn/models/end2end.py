"""End2End-TCN: one causal TCN over the augmented sequence, the last F positions are the prediction.

Input (paper, Methodology): x~_k = [state_k, u_k] for past positions and [0, u_k] for future ones,
normalised per channel (future state slots are zero in normalised units). The ``sg`` variant
(ablation "SG") feeds only past states and commands to the first block and joins the future
commands at an intermediate block.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ..data import windowing
from ..tcn import TCN, TCNConfig
from ..errors import ConfigError
from . import common, frames
from .base import Model

IN_DIM = 16
OUT_DIM = 6
ANCHOR_FORMS = ("ramp", "ramp_gain")
# names the anchor forms had before (in saved models' configs), read as the current ones
ANCHOR_FORMS_RENAMED = {"learned": "ramp", "learned_gain": "ramp_gain"}


@dataclasses.dataclass(frozen=True)
class End2EndConfig:
    """End2End-TCN hyper-parameters."""

    # The TCN trunk: block widths (Table II's "layers" = blocks), taps, dilations, batch norm
    # between blocks (False: the ablation's "plain"), dropout (the ablation's "Drop"), skips.
    tcn: TCNConfig = TCNConfig(widths=(86,) * 8)
    # Shortened gradient path: future commands join at block ``sg_join`` instead of the input.
    sg: bool = False
    # Block index where future commands join when sg (0 = the middle block, len(widths) // 2).
    sg_join: int = 0
    # Anchor the first steps on the last measured state (normalised units), r_k = min(1, k / anchor_ramp_steps):
    #   pred_k = last + r_k * (net_k - b_k * last), b = sigmoid(params) per horizon step and output,
    #   starting at 0.5: b = 1 lets the network predict the state itself, b = 0 the change from the
    #   last state, and training picks between the two per step and output.
    # Step 1 then moves only 1/anchor_ramp_steps of the network's output away from the last state:
    # the first steps stay close to the measured state instead of the network having to learn to
    # reproduce it from normalised inputs.
    anchored: bool = True
    # "ramp": the fixed ramp r_k above. "ramp_gain": r_k * exp(g_k) in place of r_k, g per
    # horizon step and output, starting at 0 (the ramp): the network's output head is the same at
    # every position, so a fixed ramp asks it for a corner at step anchor_ramp_steps; a learned
    # gain lets the head stay smooth.
    anchor_form: str = "ramp_gain"
    # Steps over which the prediction blends from the last state to the network's output (>= 1).
    anchor_ramp_steps: int = 10
    # "world": the network sees states as recorded (the paper); "heading": in the frame of the last
    # position and heading (quadtcn.models.frames), its velocity output rotated back to the world
    # frame. The dynamics do not depend on position and heading, so in the heading frame the network
    # need not learn the rotation between heading and world velocity.
    frame: str = "heading"
    # A linear path beside the TCN: per horizon step k, a learned linear map (zero at start) of
    # fixed features of the window (``linear_features``: running sums of the future commands and of
    # their squares up to k, the last LINEAR_LAGS commands up to k, the last state, a constant) added
    # to the network's output before anchoring. Velocity integrates thrust (quadratic in the
    # command) and body rates integrate torques, so much of the response is close to linear in
    # these features; the TCN then learns what is not. F x LINEAR_FEATURES x 6 more parameters.
    linear_head: bool = True

    def __post_init__(self):
        object.__setattr__(self, "anchor_form", ANCHOR_FORMS_RENAMED.get(self.anchor_form, self.anchor_form))
        common.check_choice(self.anchor_form, ANCHOR_FORMS, "End2EndConfig.anchor_form")
        common.check_choice(self.frame, frames.FRAMES, "End2EndConfig.frame")
        if self.anchor_ramp_steps < 1:
            raise ConfigError(f"End2EndConfig.anchor_ramp_steps: must be >= 1, got {self.anchor_ramp_steps}")
        common.check_type(self.tcn, TCNConfig, "End2EndConfig.tcn")
        if self.sg:
            join, blocks = self.join_block, len(self.tcn.widths)
            if not 1 <= join < blocks:
                raise ConfigError(f"End2EndConfig.sg_join: must be in 1..{blocks - 1} for {blocks} blocks, got {join}")

    @property
    def join_block(self) -> int:
        return self.sg_join or len(self.tcn.widths) // 2

    @classmethod
    def upgrade(cls, data: dict) -> dict:
        """A saved config as this version reads it: the TCN's fields, once kept flat here, nested in ``tcn``."""
        return common.nest_fields(data, "tcn", TCNConfig, uncopied=("bn_momentum", "bn_epsilon"))


# Named sizes. "5" .. "12" follow Table II (blocks, parameter count within 5 %:
# 298,346 / 1,166,794 / 4,640,266 / 18,517,706); "quick" (~80 k) and "tiny" are for CPU runs and tests.
SIZE_WIDTHS = {
    "tiny": (8, 8),
    "quick": (28,) * 5,
    "5": (55,) * 5,
    "8": (86,) * 8,
    "10": (154,) * 10,
    "12": (280,) * 12,
}
PAPER_PARAMS = {"5": 298_346, "8": 1_166_794, "10": 4_640_266, "12": 18_517_706}


def sized_config(size: str = "8", **overrides) -> End2EndConfig:
    """The End2EndConfig of a named size (``SIZE_WIDTHS``) with field overrides (``common.with_tcn``
    changes its trunk)."""
    if size not in SIZE_WIDTHS:
        raise ConfigError(f"unknown end2end_tcn size '{size}'; allowed: {', '.join(SIZE_WIDTHS)}")
    return End2EndConfig(**{"tcn": TCNConfig(widths=SIZE_WIDTHS[size]), **overrides})


def networks(config: End2EndConfig) -> tuple[TCN, ...]:
    """The TCN stages: one full network, or (before join, after join) when sg."""
    trunk = config.tcn
    if not config.sg:
        return (TCN(trunk, IN_DIM, OUT_DIM),)
    j = config.join_block
    first = TCN(dataclasses.replace(trunk, widths=trunk.widths[:j]), IN_DIM)
    second = TCN(dataclasses.replace(trunk, widths=trunk.widths[j:]), trunk.widths[j - 1] + 4, OUT_DIM)
    return first, second


LINEAR_LAGS = 8  # commands up to step k the linear head reads
LINEAR_FEATURES = 8 + 4 * LINEAR_LAGS + 12 + 1


def linear_features(x: jax.Array, horizon: int) -> jax.Array:
    """[B, F, LINEAR_FEATURES] from the normalised augmented sequence ``x`` [B, P+F, 16]: per
    future step k, the sums over future steps <= k of the commands and of their squares (divided
    by F), the commands at steps k, k-1, .. k-LINEAR_LAGS+1 (past ones where k is small; zero,
    the mean, before a past shorter than LINEAR_LAGS), the last state, and 1."""
    past = x.shape[1] - horizon
    commands = x[..., 12:IN_DIM]
    future = commands[:, past:]
    sums = jnp.cumsum(jnp.concatenate([future, future * future], axis=-1), axis=1) / horizon
    padded = jnp.pad(commands, ((0, 0), (LINEAR_LAGS, 0), (0, 0)))  # zeros (the mean) before a short past
    start = LINEAR_LAGS + past
    lags = [padded[:, start - i:start + horizon - i] for i in range(LINEAR_LAGS)]
    last = jnp.broadcast_to(x[:, past - 1:past, :12], (x.shape[0], horizon, 12))
    ones = jnp.ones((x.shape[0], horizon, 1), x.dtype)
    return jnp.concatenate([sums, *lags, last, ones], axis=-1)


def normalized_inputs(batch: dict, norm: dict) -> jax.Array:
    """[B, P+F, 16] normalised augmented sequence, future state slots exactly zero."""
    inputs = jnp.asarray(batch["inputs"], jnp.float32)
    horizon = batch["future_commands"].shape[1]
    past = inputs.shape[1] - horizon
    states = common.normalize_states(inputs[..., :12], norm)
    is_past = (jnp.arange(inputs.shape[1]) < past)[None, :, None]
    states = jnp.where(is_past, states, 0.0)
    return jnp.concatenate([states, common.normalize_commands(inputs[..., 12:], norm)], axis=-1)


def anchor_ramp(horizon: int, ramp_steps: int, dtype=jnp.float32) -> jax.Array:
    """[F] weight of the network's output against the last state: min(1, k / ramp_steps), k = 1 .. F."""
    return jnp.minimum(1.0, jnp.arange(1, horizon + 1, dtype=dtype) / ramp_steps)


def anchor(config: End2EndConfig, net: jax.Array, last: jax.Array, params: dict) -> jax.Array:
    """[B, F, 6] anchored prediction from the network output ``net`` [B, F, 6] and the last state
    ``last`` [B, 6], both in normalised units (see ``End2EndConfig.anchor_form``)."""
    last = last[:, None, :]
    delta = net - jax.nn.sigmoid(params["anchor_logit"])[None] * last
    gain = anchor_ramp(net.shape[1], config.anchor_ramp_steps, net.dtype)[:, None]
    if config.anchor_form == "ramp_gain":
        gain = gain * jnp.exp(params["anchor_log_gain"])
    return last + gain[None] * delta


def _stage_variables(variables: dict, i: int) -> dict:
    return {"params": variables["params"][f"stage_{i}"], "batch_stats": variables["batch_stats"][f"stage_{i}"]}


def _prepare(config: End2EndConfig, variables: dict, batch: dict):
    """(x [B, P+F, 16] normalised network input, norm in the network's frame, the batch in that
    frame, the world-frame last state [B, 12])."""
    common.require_keys(batch, ("inputs", "future_commands", "last_state"), "end2end_tcn")
    norm, world_last = variables["consts"]["norm"], jnp.asarray(batch["last_state"], jnp.float32)
    if config.frame == "heading":
        batch, norm = frames.batch_to_heading(batch), frames.heading_norm(norm)
    return normalized_inputs(batch, norm), norm, batch, world_last


def _sg_inputs(x: jax.Array, horizon: int):
    """(first network's input: future positions zeroed, future commands [B, P+F, 4]: past positions zeroed)."""
    is_future = (jnp.arange(x.shape[1]) >= x.shape[1] - horizon)[None, :, None]
    return jnp.where(is_future, 0.0, x), jnp.where(is_future, x[..., 12:], 0.0)


def _networks_full(config, nets, variables, x, horizon, *, train, rng):
    """([B, F, 6] network output at the future positions, new batch stats): every position evaluated."""
    rngs = jax.random.split(rng, len(nets)) if rng is not None else [None] * len(nets)
    stage = lambda i, h: nets[i].apply(_stage_variables(variables, i), h, train=train, rng=rngs[i])  # noqa: E731
    if config.sg:
        first_in, future_commands = _sg_inputs(x, horizon)
        h, stats0 = stage(0, first_in)
        out, stats1 = stage(1, jnp.concatenate([h, future_commands], axis=-1))
        return out[:, -horizon:], {"stage_0": stats0, "stage_1": stats1}
    out, stats0 = stage(0, x)
    return out[:, -horizon:], {"stage_0": stats0}


def _networks_shared(config, nets, variables, x, horizon):
    """[B, F, 6] network output at the future positions, eval mode, for rows sharing one past
    (x[:, :P] equal in every row): the past positions once (batch 1, ``TCN.warm``), the future
    ones per row after them (``TCN.extend``)."""
    past = x.shape[1] - horizon
    if config.sg:
        # the first network sees no future command, so all of it is shared
        first_in, future_commands = _sg_inputs(x, horizon)
        h, _ = nets[0].apply(_stage_variables(variables, 0), first_in[:1])
        x = jnp.concatenate([jnp.broadcast_to(h, (x.shape[0],) + h.shape[1:]), future_commands], axis=-1)
    last = len(nets) - 1
    _, _, cache = nets[last].warm(_stage_variables(variables, last), x[:1, :past])
    return nets[last].extend(_stage_variables(variables, last), cache, x[:, past:])[0]


def _finish(config, variables, net_out, x, norm, batch, world_last):
    """[B, F, 6] SI prediction (world frame) from the network output at the future positions."""
    horizon = net_out.shape[1]
    pred = net_out
    if config.linear_head:
        pred = pred + jnp.einsum("bfd,fdo->bfo", linear_features(x, horizon), variables["params"]["linear_head"])
    if config.anchored:
        last = common.normalize_targets(common.state_targets(batch["last_state"]), norm)
        pred = anchor(config, pred, last, variables["params"])
    pred = common.denormalize_targets(pred, norm)
    if config.frame == "heading":
        pred = frames.velocity_to_world(pred, world_last)
    return pred


def make_model(config: End2EndConfig | None = None) -> Model:
    """The End2End-TCN predictor for ``config`` (default: Table II's 8-block size)."""
    config = config or End2EndConfig()
    nets = networks(config)

    def init(key, example_batch, *, norm=None):
        norm = common.as_norm(norm, example_batch)
        keys = jax.random.split(key, len(nets))
        parts = [net.init(k) for net, k in zip(nets, keys)]
        params = {f"stage_{i}": v["params"] for i, v in enumerate(parts)}
        gate_shape = (example_batch["future_commands"].shape[1], OUT_DIM)
        if config.anchored:
            params["anchor_logit"] = jnp.zeros(gate_shape, jnp.float32)
        if config.anchored and config.anchor_form == "ramp_gain":
            params["anchor_log_gain"] = jnp.zeros(gate_shape, jnp.float32)
        if config.linear_head:
            params["linear_head"] = jnp.zeros((gate_shape[0], LINEAR_FEATURES, OUT_DIM), jnp.float32)
        stats = {f"stage_{i}": v["batch_stats"] for i, v in enumerate(parts)}
        return common.make_variables(params, stats, {"norm": norm})

    def apply(variables, batch, *, train=False, rng=None):
        x, norm, framed, world_last = _prepare(config, variables, batch)
        horizon = batch["future_commands"].shape[1]
        out, new_stats = _networks_full(config, nets, variables, x, horizon, train=train, rng=rng)
        if not train:
            new_stats = variables["batch_stats"]
        return _finish(config, variables, out, x, norm, framed, world_last), new_stats

    return Model("end2end_tcn", config, init, apply)


def shared_past_apply(config: End2EndConfig | None = None):
    """``fn(variables, past_states [P, 12], past_commands [P, 4], future_commands [K, F, 4]) ->
    [K, F, 6]``: End2End-TCN's eval-mode prediction (body rate rad/s, world velocity m/s at
    t0+1 .. t0+F) of K candidate futures after ONE shared past (SI units, as ``make_model``).

    The network's past positions are evaluated once (batch 1) and the K futures continue their
    convolution caches (``tcn.TCN.extend``), so the past's work is not repeated K times; equal to
    ``make_model(config).predict`` of the K windows up to float rounding. Traceable (jit it).
    """
    config = config or End2EndConfig()
    nets = networks(config)

    def fn(variables, past_states, past_commands, future_commands):
        k = future_commands.shape[0]
        # the cheap elementwise parts (frame, normalisation, linear head, anchoring) run on the K
        # windows through the model's own code; only the networks' past positions are shared
        batch = windowing.make_batch(jnp.broadcast_to(past_states, (k,) + past_states.shape),
                                   jnp.broadcast_to(past_commands, (k,) + past_commands.shape), future_commands)
        x, norm, framed, world_last = _prepare(config, variables, batch)
        out = _networks_shared(config, nets, variables, x, future_commands.shape[1])
        return _finish(config, variables, out, x, norm, framed, world_last)

    return fn
