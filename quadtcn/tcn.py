"""Temporal convolutional network as Flax (linen) modules: residual blocks of causal dilated
convolutions, a trunk, an optional 1x1 head, and stepped and extended inference.

Channels-last throughout: a sequence is ``[batch, steps, channels]``.

Architecture (after Bai et al. 2018 and the End2End-TCN paper):
    block  = causal convs with dilations ``1, 2, 4, 8`` (kernel 5), ReLU between them, plus a residual
             connection (1x1 projection only where the width changes);
    blocks are joined by batch norm and ReLU (batch norm optional: the ablation's "plain" model);
    every ``skip_every``-th block also receives the input of the block ``skip_every - 1`` before it
    (the authors' extra skip connection); optional dropout after each block.
The task head (a 1x1 convolution to the outputs) is separate from the trunk.

Modules a user can compose into their own Flax model: ``TemporalBlock`` (one residual block),
``TCNTrunk`` (the blocks of a ``TCNConfig``), ``TCNNet`` (trunk plus head); their variables are the
``"params"`` and ``"batch_stats"`` collections (batch norm: ``use_running_average=not train``).
``TCN`` binds a ``TCNNet`` to its input width and offers the functional API the models use:
``init(key)``, ``apply(variables, x, train=, rng=) -> (y, new_batch_stats)``, ``warm``,
``init_cache``, ``step``, ``extend``.

Stepped inference (fast-WaveNet style): ``TCN.warm`` runs the full network over a window and keeps,
for every convolution, a time-major ring buffer of its last ``(kernel - 1) * dilation + 1`` inputs
(``quadtcn.conv``); ``TCN.step`` then evaluates one new position per call in O(layers) work (per
convolution one ``[batch, kernel * c_in] @ [kernel * c_in, c_out]`` matmul, rings updated in place
inside ``lax.scan``). ``TCN.extend`` evaluates n new positions in parallel after a cache (a shared
past, e.g. candidate futures in MPC). A cache is ``{"t": position, "rings": the "cache"
collection, "stats": the batch-norm statistics its positions use}``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import linen as nn

from .conv import DECODE_MODES, TORCH_INIT, CausalConv, causal_conv, ring_length  # noqa: F401  (re-exported)
from .errors import ConfigError

__all__ = ["TCNConfig", "TemporalBlock", "TCNTrunk", "TCNNet", "TCN", "CausalConv", "causal_conv",
           "receptive_field", "tree_size", "width_for_params"]


@dataclasses.dataclass(frozen=True)
class TCNConfig:
    """Shape of a TCN trunk (JSON-serialisable via ``dataclasses.asdict``)."""

    # Output channels of each block; the number of blocks is ``len(widths)``.
    widths: tuple[int, ...] = (32, 32)
    # Taps per causal convolution.
    kernel_size: int = 5
    # Dilation of each causal convolution inside a block (the block's depth is their count).
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    # Batch norm where blocks join; False gives the ablation's "plain" network.
    batch_norm: bool = True
    # Dropout rate after each block (full evaluation in train mode only; 0 disables).
    dropout: float = 0.0
    # Every skip_every-th block adds the input of block (i - skip_every + 1); 0 disables.
    skip_every: int = 2
    # Running-average momentum of batch norm statistics (flax convention: new = m * old + (1-m) * batch).
    bn_momentum: float = 0.99
    # Added to the variance in batch norm.
    bn_epsilon: float = 1e-5

    def __post_init__(self):
        object.__setattr__(self, "widths", tuple(int(w) for w in self.widths))
        object.__setattr__(self, "dilations", tuple(int(d) for d in self.dilations))
        if not self.widths or min(self.widths) < 1:
            raise ConfigError(f"TCNConfig.widths: need at least one block of positive width, got {self.widths}")
        if self.kernel_size < 1:
            raise ConfigError(f"TCNConfig.kernel_size: must be >= 1, got {self.kernel_size}")
        if not self.dilations or min(self.dilations) < 1:
            raise ConfigError(f"TCNConfig.dilations: need positive dilations, got {self.dilations}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"TCNConfig.dropout: must be in [0, 1), got {self.dropout}")
        if self.skip_every < 0:
            raise ConfigError(f"TCNConfig.skip_every: must be >= 0, got {self.skip_every}")


def receptive_field(config: TCNConfig) -> int:
    """Number of positions (the current one included) an output can see."""
    per_block = sum((config.kernel_size - 1) * d for d in config.dilations)
    return 1 + len(config.widths) * per_block


def skip_source(config: TCNConfig, i: int) -> int | None:
    """Index of the block whose input is added to block i's output, or None."""
    s = config.skip_every
    if s and (i + 1) % s == 0 and i - s + 1 >= 0 and s > 1:
        return i - s + 1
    return None


class TemporalBlock(nn.Module):
    """One residual block: [batch, steps, c_in] (and an optional extra skip input) -> [batch, steps, features].

    ``len(dilations)`` causal convolutions (ReLU between them) plus the input (1x1 ``proj`` where
    c_in != features) plus ``skip`` (1x1 ``skip`` where its width differs), then batch norm
    (``batch_stats`` collection), ReLU and dropout (train only; needs the ``"dropout"`` rng).
    ``decode``/``t``: stepped inference (``quadtcn.conv.CausalConv``); with "record" in train mode
    the block also stores the batch statistics it normalised with (``"window_stats"`` collection).
    """

    features: int
    kernel_size: int = 5
    dilations: tuple[int, ...] = (1, 2, 4, 8)
    batch_norm: bool = True
    dropout: float = 0.0
    bn_momentum: float = 0.99
    bn_epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array, skip: jax.Array | None = None, *, train: bool = False,
                 decode: str | None = None, t=None) -> jax.Array:
        # Training batch norm subtracts the batch mean, which cancels any bias added right before
        # it (the last convolution's, the projection's, the skip's): its true gradient is zero, but
        # in float32 it is rounding noise that Adam scales up to full-size steps (the biases would
        # random-walk, and vmapped members drift from the same seeds trained alone). So those
        # layers have no bias when batch norm follows; exact, since such a bias would stay zero.
        pre_norm_bias = not self.batch_norm
        z = x
        for j, d in enumerate(self.dilations):
            if j:
                z = nn.relu(z)
            last = j == len(self.dilations) - 1
            z = CausalConv(self.features, self.kernel_size, d, use_bias=pre_norm_bias or not last,
                           name=f"conv_{j}")(z, forward_mode=not train, decode=decode, t=t)

        def matched(v, name):
            if v.shape[-1] == self.features:
                return v
            return nn.Dense(self.features, use_bias=pre_norm_bias, kernel_init=TORCH_INIT, name=name)(v)

        out = z + matched(x, "proj")
        if skip is not None:
            out = out + matched(skip, "skip")
        if self.batch_norm:
            if decode == "record" and train:  # the statistics the window's positions are normalised with
                self.put_variable("window_stats", "bn", {"mean": jnp.mean(out, axis=(0, 1)),
                                                         "var": jnp.var(out, axis=(0, 1))})
            # two-pass variance (use_fast_variance=False): E[x^2] - E[x]^2 loses digits when |mean| >> std
            out = nn.BatchNorm(use_running_average=not train, momentum=self.bn_momentum, epsilon=self.bn_epsilon,
                               use_fast_variance=False, name="bn")(out)
        out = nn.relu(out)
        if self.dropout > 0:
            out = nn.Dropout(self.dropout, deterministic=not train)(out)
        return out


class TCNTrunk(nn.Module):
    """The blocks of ``config``: [batch, steps, c_in] -> [batch, steps, config.widths[-1]].

    Submodules ``block_0`` .. ``block_{n-1}`` (``TemporalBlock``); ``decode``/``t`` as there.
    """

    config: TCNConfig

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool = False, decode: str | None = None, t=None) -> jax.Array:
        if decode not in DECODE_MODES:
            raise ConfigError(f"TCNTrunk: decode must be one of {DECODE_MODES}, got {decode!r}")
        c = self.config
        h, inputs = x, []
        for i, width in enumerate(c.widths):
            inputs.append(h)
            src = skip_source(c, i)
            block = TemporalBlock(width, c.kernel_size, c.dilations, c.batch_norm, c.dropout, c.bn_momentum,
                                  c.bn_epsilon, name=f"block_{i}")
            h = block(h, None if src is None else inputs[src], train=train, decode=decode, t=t)
        return h


class TCNNet(nn.Module):
    """``TCNTrunk`` (submodule ``trunk``) plus, when out_dim is set, a 1x1 ``head`` to out_dim channels."""

    config: TCNConfig
    # Output channels of the head; None: the trunk's features are the output.
    out_dim: int | None = None
    # Start the head at zero (a hybrid then starts as its physics prior).
    zero_head: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool = False, decode: str | None = None, t=None) -> jax.Array:
        h = TCNTrunk(self.config, name="trunk")(x, train=train, decode=decode, t=t)
        if self.out_dim is None:
            return h
        init = nn.initializers.zeros if self.zero_head else TORCH_INIT
        return nn.Dense(self.out_dim, kernel_init=init, name="head")(h)


@dataclasses.dataclass(frozen=True)
class TCN:
    """A ``TCNNet`` bound to its input width, with a functional API.

    Variables: {"params": {"trunk": ..., "head": ...}, "batch_stats": {"trunk": ...}} (batch_stats
    is {} without batch norm).
    """

    config: TCNConfig
    # Input channels.
    in_dim: int
    # Output channels of the 1x1 head; None for a trunk without head (outputs are features).
    out_dim: int | None = None
    # Start the head at zero (a hybrid then starts as its physics prior).
    zero_head: bool = False

    @property
    def features(self) -> int:
        return self.config.widths[-1]

    @property
    def module(self) -> TCNNet:
        return TCNNet(self.config, self.out_dim, self.zero_head)

    def init(self, key: jax.Array) -> dict:
        variables = self.module.init({"params": key}, jnp.zeros((1, 1, self.in_dim), jnp.float32))
        return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}

    def _rngs(self, train: bool, rng) -> dict:
        if train and self.config.dropout > 0 and rng is None:
            raise ConfigError("TCN dropout in train mode needs an rng key (apply(..., train=True, rng=key))")
        return {"dropout": rng} if rng is not None else {}

    def apply(self, variables: dict, x: jax.Array, *, train: bool = False, rng=None):
        """x [batch, steps, in_dim] -> (y [batch, steps, out], new_batch_stats).

        train: batch norm uses (and updates running averages from) batch statistics; dropout on
        (rng: its key). Eval mode convolutions support forward-mode differentiation.
        """
        v = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        if not train:
            return self.module.apply(v, x), variables["batch_stats"]
        y, updates = self.module.apply(v, x, train=True, rngs=self._rngs(train, rng), mutable=["batch_stats"])
        return y, updates.get("batch_stats", {})

    def warm(self, variables: dict, x: jax.Array, *, train: bool = False, rng=None):
        """Full evaluation over a window that also returns the cache to step on from.

        Returns (y [batch, steps, out], new_batch_stats, cache). In train mode batch norm uses the
        window's batch statistics, and the cache keeps them for the steps that follow (stepped
        positions get no dropout).
        """
        v = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        mutable = ["cache", "window_stats"] + (["batch_stats"] if train else [])
        y, updates = self.module.apply(v, x, train=train, decode="record", rngs=self._rngs(train, rng),
                                       mutable=mutable)
        stats = updates.get("batch_stats", {}) if train else variables["batch_stats"]
        used = updates.get("window_stats", {}) if train else variables["batch_stats"]
        return y, stats, {"t": jnp.asarray(x.shape[1], jnp.int32), "rings": updates["cache"], "stats": used}

    def init_cache(self, variables: dict, batch_size: int) -> dict:
        """Empty cache positioned at step 0 (zero rings == the full evaluation's left padding;
        eval-mode statistics)."""
        dtype = jax.tree_util.tree_leaves(variables["params"])[0].dtype
        x = jax.ShapeDtypeStruct((batch_size, 1, self.in_dim), dtype)
        shapes = jax.eval_shape(lambda v, x: self.warm(v, x)[2]["rings"], variables, x)
        rings = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return {"t": jnp.asarray(0, jnp.int32), "rings": rings, "stats": variables["batch_stats"]}

    def _decode(self, variables: dict, cache: dict, x: jax.Array, mode: str):
        v = {"params": variables["params"], "batch_stats": cache["stats"], "cache": cache["rings"]}
        y, updates = self.module.apply(v, x, decode=mode, t=cache["t"], mutable=["cache"])
        return y, {"t": cache["t"] + x.shape[1], "rings": updates["cache"], "stats": cache["stats"]}

    def step(self, variables: dict, cache: dict, x_t: jax.Array):
        """Evaluate ONE new position: x_t [batch, in_dim] at position ``cache["t"]`` ->
        (y_t [batch, out], cache after it). Batch norm uses the statistics stored in the cache."""
        y, cache = self._decode(variables, cache, x_t[:, None], "step")
        return y[:, 0], cache

    def extend(self, variables: dict, cache: dict, x_new: jax.Array):
        """Evaluate n new positions in parallel after a cache (from ``warm``, ``init_cache``,
        ``step`` or ``extend``), in eval mode with the cache's statistics.

        x_new: [batch, n, in_dim] at positions ``cache["t"]`` .. ``cache["t"] + n - 1``; a cache of
        batch 1 is shared by every row. Returns (y [batch, n, out], cache after them), y equal to
        the last n positions of ``apply`` over the past and x_new concatenated.
        """
        return self._decode(variables, cache, x_new, "extend")

    def param_count(self) -> int:
        """Trainable parameters, counted from the shapes ``TemporalBlock`` declares (no tracing: the
        hybrids' width search counts dozens of candidate networks; a test checks it against init)."""
        c, total = self.config, 0
        widths_in = (self.in_dim,) + c.widths[:-1]
        bias = 0 if c.batch_norm else 1  # the layers right before batch norm have no bias
        for i, (c_in, w) in enumerate(zip(widths_in, c.widths)):
            convs = len(c.dilations)
            total += c.kernel_size * (c_in + (convs - 1) * w) * w + (convs - 1 + bias) * w
            src = skip_source(c, i)
            for width in (c_in,) + (() if src is None else (widths_in[src],)):
                total += (width + bias) * w if width != w else 0  # 1x1 proj / skip where widths differ
            total += 2 * w if c.batch_norm else 0  # batch norm scale and bias
        if self.out_dim is not None:
            total += (self.features + 1) * self.out_dim
        return total


def tree_size(tree) -> int:
    """Total number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


def width_for_params(target_params: int, make_tcn, *, lo: int = 1, hi: int = 4096) -> int:
    """The constant width whose parameter count is closest to ``target_params``.

    make_tcn(width) -> object with ``param_count()`` (or an int count); counts grow with width.
    """
    def count(w):
        c = make_tcn(w)
        return c if isinstance(c, int) else c.param_count()

    while lo < hi:  # smallest width with count >= target
        mid = (lo + hi) // 2
        if count(mid) < target_params:
            lo = mid + 1
        else:
            hi = mid
    best = lo
    if lo > 1 and abs(count(lo - 1) - target_params) <= abs(count(lo) - target_params):
        best = lo - 1
    return best
