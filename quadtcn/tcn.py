"""Temporal convolutional network: causal dilated convolutions, residual blocks, stepped inference.

Channels-last throughout: a sequence is ``[batch, steps, channels]``. Plain pytrees of parameters
(no module classes) so that the full (parallel) evaluation and the one-position-per-call stepped
evaluation share the same weights and the same code path.

Architecture (after Bai et al. 2018 and the End2End-TCN paper):
    block  = causal convs with dilations ``1, 2, 4, 8`` (kernel 5), ReLU between them, plus a residual
             connection (1x1 projection only where the width changes);
    blocks are joined by batch norm and ReLU (batch norm optional: the ablation's "plain" model);
    every ``skip_every``-th block also receives the input of the block ``skip_every - 1`` before it
    (the authors' extra skip connection); optional dropout after each block.
The task head (a 1x1 convolution to the outputs) is separate from the trunk.

Stepped inference (fast-WaveNet style): ``TCN.warm`` runs the full network over a window and keeps,
for every convolution, a time-major ring buffer of its last ``(kernel - 1) * dilation + 1`` inputs;
``TCN.step`` then evaluates one new position per call in O(layers) work: per convolution it writes
the new input into the ring, reads the ``kernel - 1`` earlier taps back from the updated ring and
does one ``[batch, kernel * c_in] @ [kernel * c_in, c_out]`` matmul. Writing before reading (the
extra slot keeps the oldest tap) makes every read depend on the write, so XLA updates the rings in
place inside ``lax.scan`` instead of copying every ring on every step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from jax import custom_batching

from .errors import ConfigError

Params = dict[str, Any]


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


def causal_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array, dilation: int, *,
                forward_mode: bool = False) -> jax.Array:
    """Causal dilated 1-D convolution.

    Args:
        x: [batch, steps, c_in].
        kernel: [k, c_in, c_out]; tap ``k-1`` multiplies the current position, tap ``j`` the
            position ``(k-1-j) * dilation`` steps back.
        bias: [c_out].
    Returns [batch, steps, c_out]; output at step t depends on x[:, :t+1] only (left padding
    ``(k-1) * dilation``).

    Under ``jax.vmap`` over ensemble members (batched kernels) every member runs its own plain
    convolution (forward and both gradients) instead of XLA's grouped convolution, which on CPU
    is several times slower per FLOP; a vmap over data only (shared kernel) folds into the batch.
    forward_mode=False (training): a ``custom_vjp`` whose backward pass is member-wise too, so
        reverse mode (``jax.grad``, under vmap too) is supported and forward mode is not.
    forward_mode=True (``TCN.apply`` in eval mode): a ``custom_jvp`` with the same member-wise
        forward pass and tangents by plain convolutions, so ``jax.jvp``, ``jacfwd``, ``jacrev``
        and ``hessian`` all work (gradients of a vmapped ensemble then use XLA's grouped
        convolution: correct, slower).
    """
    conv = _member_conv_jvp if forward_mode else _member_conv
    return conv(int(dilation))(x, kernel) + bias


def _plain_conv(x: jax.Array, kernel: jax.Array, dilation: int) -> jax.Array:
    pad = (kernel.shape[0] - 1) * dilation
    return jax.lax.conv_general_dilated(
        x, kernel, window_strides=(1,), padding=[(pad, 0)], rhs_dilation=(dilation,),
        dimension_numbers=("NWC", "WIO", "NWC"),
    )


def _per_member(fn):
    """``fn(x [batch, ...], kernel, *rest)`` whose vmap runs one unbatched call per member.

    Batched kernel (or other non-x argument): one call per member, outputs stacked. Only x
    batched: the vmapped axis is folded into x's batch axis (one call).
    """
    wrapped = custom_batching.custom_vmap(fn)

    @wrapped.def_vmap
    def rule(axis_size, in_batched, *args):
        if not any(in_batched[1:]):
            x = args[0]
            out = wrapped(x.reshape((-1,) + x.shape[2:]), *args[1:])
            out = jax.tree.map(lambda o: o.reshape((axis_size, -1) + o.shape[1:]), out)
        else:
            members = [wrapped(*[a[i] if b else a for a, b in zip(args, in_batched)]) for i in range(axis_size)]
            out = jax.tree.map(lambda *m: jnp.stack(m), *members)
        return out, jax.tree.map(lambda _: True, out)

    return wrapped


@functools.lru_cache(maxsize=None)
def _member_forward(dilation: int):
    """The causal convolution (no bias) of one dilation whose vmap over members runs one plain convolution each."""
    return _per_member(lambda x, kernel: _plain_conv(x, kernel, dilation))


@functools.lru_cache(maxsize=None)
def _member_conv(dilation: int):
    """The causal convolution (no bias) of one dilation with member-wise vmap in forward and backward."""
    forward = _member_forward(dilation)

    def grads(x, kernel, g):
        return jax.vjp(lambda x, kernel: _plain_conv(x, kernel, dilation), x, kernel)[1](g)

    backward = _per_member(grads)

    @jax.custom_vjp
    def conv(x, kernel):
        return forward(x, kernel)

    conv.defvjp(lambda x, kernel: (forward(x, kernel), (x, kernel)), lambda res, g: backward(*res, g))
    return conv


@functools.lru_cache(maxsize=None)
def _member_conv_jvp(dilation: int):
    """The causal convolution (no bias) with member-wise vmap in forward and plain-convolution
    tangents: linear in each argument, so the tangents transpose (reverse mode) and nest (higher order)."""
    forward = _member_forward(dilation)

    @jax.custom_jvp
    def conv(x, kernel):
        return forward(x, kernel)

    @conv.defjvp
    def conv_jvp(primals, tangents):
        (x, kernel), (dx, dkernel) = primals, tangents
        # the primal through ``conv`` itself, so a second derivative comes back to this rule
        return conv(x, kernel), _plain_conv(dx, kernel, dilation) + _plain_conv(x, dkernel, dilation)

    return conv


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Placeholder leaf: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (PyTorch's conv/linear default).

    Parameter trees are built with placeholders and filled by ``materialize`` from ONE random
    draw, which keeps the compiled initialiser small (one threefry call, not one per leaf).
    """

    shape: tuple[int, ...]
    fan_in: int


def materialize(key: jax.Array, tree):
    """Replace every ``Uniform`` leaf of ``tree`` by random values drawn from ``key``."""
    is_spec = lambda x: isinstance(x, Uniform)  # noqa: E731
    leaves, treedef = jax.tree_util.tree_flatten(tree, is_leaf=is_spec)
    specs = [leaf for leaf in leaves if is_spec(leaf)]
    total = sum(math.prod(s.shape) for s in specs)
    draw = jax.random.uniform(key, (max(total, 1),), jnp.float32, -1.0, 1.0)
    out, offset = [], 0
    for leaf in leaves:
        if is_spec(leaf):
            size = math.prod(leaf.shape)
            out.append(draw[offset:offset + size].reshape(leaf.shape) / math.sqrt(leaf.fan_in))
            offset += size
        else:
            out.append(leaf)
    return jax.tree_util.tree_unflatten(treedef, out)


def dense_spec(c_in: int, c_out: int, *, zero: bool = False) -> Params:
    """Parameter spec of a 1x1 convolution (position-wise dense layer): kernel [c_in, c_out], bias [c_out]."""
    kernel = jnp.zeros((c_in, c_out)) if zero else Uniform((c_in, c_out), c_in)
    return {"kernel": kernel, "bias": jnp.zeros((c_out,))}


def init_dense(key: jax.Array, c_in: int, c_out: int, *, zero: bool = False) -> Params:
    """A 1x1 convolution's parameters."""
    return materialize(key, dense_spec(c_in, c_out, zero=zero))


def dense(p: Params, x: jax.Array) -> jax.Array:
    """[..., c_in] -> [..., c_out]."""
    return x @ p["kernel"] + p["bias"]


def _skip_source(config: TCNConfig, i: int) -> int | None:
    """Index of the block whose input is added to block i's output, or None."""
    s = config.skip_every
    if s and (i + 1) % s == 0 and i - s + 1 >= 0 and s > 1:
        return i - s + 1
    return None


def _block_in_widths(config: TCNConfig, in_dim: int) -> list[int]:
    return [in_dim] + list(config.widths[:-1])


def trunk_spec(config: TCNConfig, in_dim: int) -> tuple[Params, Params]:
    """(params spec with ``Uniform`` placeholders, batch_stats) of a trunk reading ``in_dim`` channels."""
    params, stats = {}, {}
    ins = _block_in_widths(config, in_dim)
    for i, (c_in, width) in enumerate(zip(ins, config.widths)):
        block = {}
        c = c_in
        for j in range(len(config.dilations)):
            block[f"conv_{j}"] = {"kernel": Uniform((config.kernel_size, c, width), config.kernel_size * c),
                                  "bias": jnp.zeros((width,))}
            c = width
        if c_in != width:
            block["proj"] = dense_spec(c_in, width)
        src = _skip_source(config, i)
        if src is not None and ins[src] != width:
            block["skip"] = dense_spec(ins[src], width)
        if config.batch_norm:
            block["bn"] = {"scale": jnp.ones((width,)), "bias": jnp.zeros((width,))}
            stats[f"block_{i}"] = {"mean": jnp.zeros((width,)), "var": jnp.ones((width,))}
        params[f"block_{i}"] = block
    return params, stats


def init_trunk(key: jax.Array, config: TCNConfig, in_dim: int) -> tuple[Params, Params]:
    """(params, batch_stats) of a TCN trunk reading ``in_dim`` channels."""
    spec, stats = trunk_spec(config, in_dim)
    return materialize(key, spec), stats


def _forward(config: TCNConfig, params: Params, x: jax.Array, conv, norm, post) -> jax.Array:
    """The trunk's computation with pluggable convolution, normalisation and post-block ops.

    conv(name, p, z, dilation) -> z'; norm(name, p, z) -> z'; post(i, z) -> z'.
    """
    h = x
    block_inputs = []
    for i in range(len(config.widths)):
        bp = params[f"block_{i}"]
        block_inputs.append(h)
        z = h
        for j, d in enumerate(config.dilations):
            if j:
                z = jax.nn.relu(z)
            z = conv(f"block_{i}/conv_{j}", bp[f"conv_{j}"], z, d)
        out = z + (dense(bp["proj"], h) if "proj" in bp else h)
        src = _skip_source(config, i)
        if src is not None:
            out = out + (dense(bp["skip"], block_inputs[src]) if "skip" in bp else block_inputs[src])
        if config.batch_norm:
            out = norm(f"block_{i}", bp["bn"], out)
        h = post(i, jax.nn.relu(out))
    return h


def _bn(p: Params, z: jax.Array, mean: jax.Array, var: jax.Array, eps: float) -> jax.Array:
    return (z - mean) * jax.lax.rsqrt(var + eps) * p["scale"] + p["bias"]


def apply_trunk(config: TCNConfig, params: Params, batch_stats: Params, x: jax.Array, *,
                train: bool = False, rng: jax.Array | None = None, record: bool = False):
    """Full causal evaluation of the trunk.

    Args:
        x: [batch, steps, in_dim].
        train: batch norm uses (and updates running averages from) batch statistics; dropout on.
        rng: dropout key (needed only when train and config.dropout > 0).
        record: also return a stepped-inference cache positioned after the last step.
    Returns (h [batch, steps, widths[-1]], new_batch_stats) or, with record,
    (h, new_batch_stats, cache).
    """
    new_stats, used_stats, buffers = {}, {}, {}
    steps = x.shape[1]

    def conv(name, p, z, d):
        if record:
            buffers[name] = _tail_buffer(z, ring_length(config, d), steps)
        return causal_conv(z, p["kernel"], p["bias"], d, forward_mode=not train)

    def norm(name, p, z):
        if train:
            mean = jnp.mean(z, axis=(0, 1))
            var = jnp.var(z, axis=(0, 1))
            old, m = batch_stats[name], config.bn_momentum
            new_stats[name] = {"mean": m * old["mean"] + (1 - m) * jax.lax.stop_gradient(mean),
                               "var": m * old["var"] + (1 - m) * jax.lax.stop_gradient(var)}
        else:
            mean, var = batch_stats[name]["mean"], batch_stats[name]["var"]
            new_stats[name] = batch_stats[name]
        used_stats[name] = {"mean": mean, "var": var}
        return _bn(p, z, mean, var, config.bn_epsilon)

    drop_keys = None
    if train and config.dropout > 0:
        if rng is None:
            raise ConfigError("TCN dropout in train mode needs an rng key (apply(..., train=True, rng=key))")
        drop_keys = jax.random.split(rng, len(config.widths))

    def post(i, z):
        if drop_keys is None:
            return z
        keep = jax.random.bernoulli(drop_keys[i], 1.0 - config.dropout, z.shape)
        return jnp.where(keep, z / (1.0 - config.dropout), 0.0)

    if train and config.batch_norm:
        params = _stop_pre_norm_bias_gradients(config, params)
    h = _forward(config, params, x, conv, norm, post)
    if not record:
        return h, new_stats
    cache = {"t": jnp.asarray(steps, jnp.int32), "buffers": buffers, "stats": used_stats}
    return h, new_stats, cache


def _stop_pre_norm_bias_gradients(config: TCNConfig, params: Params) -> Params:
    """``params`` with no gradient through the biases added right before batch norm (each block's
    last convolution, its projection and its skip connection).

    Training batch norm subtracts the batch mean, which cancels those biases: their true gradient
    is zero, but in float32 it is rounding noise, and Adam scales noise up to full-size steps (they
    random-walk, and vmapped members drift ~1e-3 from the same seeds trained alone). Initialised at
    zero and with a zero gradient, they stay zero under AdamW.
    """
    last = f"conv_{len(config.dilations) - 1}"
    out = {}
    for name, block in params.items():
        block = dict(block)
        for part in (last, "proj", "skip"):
            if part in block:
                block[part] = dict(block[part], bias=jax.lax.stop_gradient(block[part]["bias"]))
        out[name] = block
    return out


def ring_length(config: TCNConfig, dilation: int) -> int:
    """Slots of a stepped-inference ring: the ``(k-1) * d`` past taps plus the current input (0 if k == 1)."""
    return (config.kernel_size - 1) * dilation + 1 if config.kernel_size > 1 else 0


def _tail_buffer(z: jax.Array, length: int, steps: int) -> jax.Array:
    """Time-major ring buffer [length, batch, c] of the last ``length`` positions of z [batch, steps, c].

    Zeros before the start; the input of time s lives in slot ``s % length``.
    """
    if length == 0:
        return jnp.zeros((0, z.shape[0], z.shape[2]), z.dtype)
    tail = jnp.pad(z, ((0, 0), (length, 0), (0, 0)))[:, -length:]
    return jnp.swapaxes(jnp.roll(tail, steps % length, axis=1), 0, 1)


def init_cache(config: TCNConfig, params: Params, batch_stats: Params, batch_size: int) -> Params:
    """An empty stepped-inference cache (zeros == the full evaluation's left padding), eval-mode stats."""
    buffers = {}
    for i in range(len(config.widths)):
        bp = params[f"block_{i}"]
        for j, d in enumerate(config.dilations):
            c_in = bp[f"conv_{j}"]["kernel"].shape[1]
            buffers[f"block_{i}/conv_{j}"] = jnp.zeros((ring_length(config, d), batch_size, c_in))
    stats = {k: {"mean": v["mean"], "var": v["var"]} for k, v in batch_stats.items()}
    return {"t": jnp.asarray(0, jnp.int32), "buffers": buffers, "stats": stats}


def step_trunk(config: TCNConfig, params: Params, cache: Params, x_t: jax.Array):
    """Evaluate ONE new position.

    Args:
        cache: from ``init_cache`` or ``apply_trunk(..., record=True)``; batch norm uses the
            statistics stored in it (running averages, or the warm-up window's batch statistics).
        x_t: [batch, in_dim], the input at position ``cache["t"]``.
    Returns (h_t [batch, widths[-1]], new cache).
    """
    t = cache["t"]
    new_buffers = {}
    k = config.kernel_size

    def conv(name, p, z, d):
        cur = z[:, 0]
        kernel = p["kernel"]
        if k == 1:  # no past taps: the (empty) ring passes through unchanged
            new_buffers[name] = cache["buffers"][name]
            return (cur @ kernel[0] + p["bias"])[:, None]
        length = ring_length(config, d)
        # write first, then read: the reads depend on the update, so XLA keeps the ring in place
        buf = jax.lax.dynamic_update_index_in_dim(cache["buffers"][name], cur, jnp.mod(t, length), axis=0)
        new_buffers[name] = buf
        # tap j reads time t - (k-1-j)*d, stored in slot (t - (k-1-j)*d) % length
        rows = [jax.lax.dynamic_index_in_dim(buf, jnp.mod(t - (k - 1 - j) * d, length), axis=0, keepdims=False)
                for j in range(k - 1)]
        taps = jnp.concatenate(rows + [cur], axis=-1)  # [batch, k * c_in]
        y = taps @ kernel.reshape(k * kernel.shape[1], kernel.shape[2]) + p["bias"]
        return y[:, None]

    def norm(name, p, z):
        s = cache["stats"][name]
        return _bn(p, z, s["mean"], s["var"], config.bn_epsilon)

    h = _forward(config, params, x_t[:, None], conv, norm, lambda i, z: z)
    return h[:, 0], {"t": t + 1, "buffers": new_buffers, "stats": cache["stats"]}


@dataclasses.dataclass(frozen=True)
class TCN:
    """A TCN trunk plus an optional task head bound to one config.

    Variables: {"params": {"trunk": ..., "head": ...}, "batch_stats": {"trunk": ...}}.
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

    def init(self, key: jax.Array) -> dict:
        trunk, stats = trunk_spec(self.config, self.in_dim)
        params = {"trunk": trunk}
        if self.out_dim is not None:
            params["head"] = dense_spec(self.features, self.out_dim, zero=self.zero_head)
        return {"params": materialize(key, params), "batch_stats": {"trunk": stats}}

    def _head(self, params, h):
        return dense(params["head"], h) if self.out_dim is not None else h

    def apply(self, variables: dict, x: jax.Array, *, train: bool = False, rng=None):
        """x [batch, steps, in_dim] -> (y [batch, steps, out], new_batch_stats)."""
        p = variables["params"]
        h, stats = apply_trunk(self.config, p["trunk"], variables["batch_stats"]["trunk"], x,
                               train=train, rng=rng)
        return self._head(p, h), {"trunk": stats}

    def warm(self, variables: dict, x: jax.Array, *, train: bool = False, rng=None):
        """Full evaluation over a window that also returns the cache to step on from.

        Returns (y [batch, steps, out], new_batch_stats, cache). In train mode batch norm uses the
        window's batch statistics, and the cache keeps them for the steps that follow (stepped
        positions get no dropout).
        """
        p = variables["params"]
        h, stats, cache = apply_trunk(self.config, p["trunk"], variables["batch_stats"]["trunk"], x,
                                      train=train, rng=rng, record=True)
        return self._head(p, h), {"trunk": stats}, cache

    def init_cache(self, variables: dict, batch_size: int) -> dict:
        """Empty cache positioned at step 0 (eval-mode statistics)."""
        return init_cache(self.config, variables["params"]["trunk"], variables["batch_stats"]["trunk"],
                          batch_size)

    def step(self, variables: dict, cache: dict, x_t: jax.Array):
        """x_t [batch, in_dim] -> (y_t [batch, out], cache)."""
        p = variables["params"]
        h, cache = step_trunk(self.config, p["trunk"], cache, x_t)
        return self._head(p, h), cache

    def param_count(self) -> int:
        """Trainable parameters, counted without allocating them."""
        shapes = jax.eval_shape(self.init, jax.random.PRNGKey(0))
        return count_params(shapes["params"])


def count_params(tree) -> int:
    """Total number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(leaf.shape) for leaf in jax.tree_util.tree_leaves(tree)))


def width_for_budget(target_params: int, make_tcn, *, lo: int = 1, hi: int = 4096) -> int:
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
