"""Causal dilated 1-D convolution: a function with member-wise batching rules, and its Flax layer.

Channels-last: a sequence is ``[batch, steps, channels]``; a kernel is ``[k, c_in, c_out]`` (tap
``k-1`` multiplies the current position, tap ``j`` the position ``(k-1-j) * dilation`` steps back).

``CausalConv`` (a ``flax.linen`` module) declares the kernel and bias with ``self.param`` and
calls ``causal_conv``. Besides the full evaluation it keeps a stepped-inference ring buffer in
the ``"cache"`` collection (``decode``): "record" stores the last ``(k-1) * d + 1`` inputs of a
full evaluation, "step" evaluates one new position from the ring, "extend" evaluates n new
positions in parallel with the ring's past as left context. Rings are time-major
``[length, batch, c_in]``; the input of time s lives in slot ``s % length``.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax.linen.dtypes import promote_dtype
from jax import custom_batching

# U(-1/sqrt(fan_in), 1/sqrt(fan_in)), PyTorch's conv/linear default; fan_in = k * c_in for a kernel.
TORCH_INIT = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
DECODE_MODES = (None, "record", "step", "extend")


def causal_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, dilation: int, *,
                forward_mode: bool = False, history: jax.Array | None = None) -> jax.Array:
    """Causal dilated 1-D convolution.

    Args:
        x: [batch, steps, c_in].
        kernel: [k, c_in, c_out]; tap ``k-1`` multiplies the current position, tap ``j`` the
            position ``(k-1-j) * dilation`` steps back.
        bias: [c_out], or None for none.
        history: [batch, (k-1) * dilation, c_in], the positions before x; None: zeros (left
            padding ``(k-1) * dilation``).
    Returns [batch, steps, c_out]; output at step t depends on x[:, :t+1] (and history) only.

    Under ``jax.vmap`` over ensemble members (batched kernels) every member runs its own plain
    convolution (forward and both gradients) instead of XLA's grouped convolution, which on CPU
    is several times slower per FLOP; a vmap over data only (shared kernel) folds into the batch.
    forward_mode=False (training): a ``custom_vjp`` whose backward pass is member-wise too, so
        reverse mode (``jax.grad``, under vmap too) is supported and forward mode is not.
    forward_mode=True (eval mode): a ``custom_jvp`` with the same member-wise forward pass and
        tangents by plain convolutions, so ``jax.jvp``, ``jacfwd``, ``jacrev`` and ``hessian``
        all work (gradients of a vmapped ensemble then use XLA's grouped convolution: correct, slower).
    """
    padded = history is None
    if not padded:
        x = jnp.concatenate([history.astype(x.dtype), x], axis=1)
    conv = _member_conv_jvp if forward_mode else _member_conv
    y = conv(int(dilation), padded)(x, kernel)
    return y if bias is None else y + bias


def _plain_conv(x: jax.Array, kernel: jax.Array, dilation: int, padded: bool) -> jax.Array:
    pad = (kernel.shape[0] - 1) * dilation if padded else 0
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
def _member_forward(dilation: int, padded: bool):
    """The causal convolution (no bias) of one dilation whose vmap over members runs one plain convolution each."""
    return _per_member(lambda x, kernel: _plain_conv(x, kernel, dilation, padded))


@functools.lru_cache(maxsize=None)
def _member_conv(dilation: int, padded: bool):
    """The causal convolution (no bias) of one dilation with member-wise vmap in forward and backward."""
    forward = _member_forward(dilation, padded)

    def grads(x, kernel, g):
        return jax.vjp(lambda x, kernel: _plain_conv(x, kernel, dilation, padded), x, kernel)[1](g)

    backward = _per_member(grads)

    @jax.custom_vjp
    def conv(x, kernel):
        return forward(x, kernel)

    conv.defvjp(lambda x, kernel: (forward(x, kernel), (x, kernel)), lambda res, g: backward(*res, g))
    return conv


@functools.lru_cache(maxsize=None)
def _member_conv_jvp(dilation: int, padded: bool):
    """The causal convolution (no bias) with member-wise vmap in forward and plain-convolution
    tangents: linear in each argument, so the tangents transpose (reverse mode) and nest (higher order)."""
    forward = _member_forward(dilation, padded)

    @jax.custom_jvp
    def conv(x, kernel):
        return forward(x, kernel)

    @conv.defjvp
    def conv_jvp(primals, tangents):
        (x, kernel), (dx, dkernel) = primals, tangents
        # the primal through ``conv`` itself, so a second derivative comes back to this rule
        return conv(x, kernel), (_plain_conv(dx, kernel, dilation, padded)
                                 + _plain_conv(x, dkernel, dilation, padded))

    return conv


def ring_length(kernel_size: int, dilation: int) -> int:
    """Slots of a stepped-inference ring: the ``(k-1) * d`` past taps plus the current input (0 if k == 1)."""
    return (kernel_size - 1) * dilation + 1 if kernel_size > 1 else 0


def tail_ring(z: jax.Array, length: int, steps) -> jax.Array:
    """Ring [length, batch, c] of the last ``length`` positions of z [batch, n, c], whose last
    position is time ``steps - 1`` (an int or a traced scalar). Zeros before time 0."""
    if length == 0:
        return jnp.zeros((0, z.shape[0], z.shape[2]), z.dtype)
    tail = jnp.pad(z, ((0, 0), (length, 0), (0, 0)))[:, -length:]
    return jnp.swapaxes(jnp.roll(tail, jnp.mod(steps, length), axis=1), 0, 1)


def step_conv(x_t: jax.Array, ring: jax.Array, kernel: jax.Array, bias, t, dilation: int):
    """ONE position: x_t [batch, c_in] at time t, ring [length, batch, c_in] holding times < t.

    Returns (y_t [batch, c_out], ring now holding x_t). Writes first, then reads: the reads depend
    on the update, so XLA keeps the ring in place inside ``lax.scan`` instead of copying it.
    """
    k = kernel.shape[0]
    if k == 1:  # no past taps: the (empty) ring passes through unchanged
        y = x_t @ kernel[0]
    else:
        length = ring.shape[0]
        ring = jax.lax.dynamic_update_index_in_dim(ring, x_t.astype(ring.dtype), jnp.mod(t, length), axis=0)
        # tap j reads time t - (k-1-j)*d, stored in slot (t - (k-1-j)*d) % length
        rows = [jax.lax.dynamic_index_in_dim(ring, jnp.mod(t - (k - 1 - j) * dilation, length), axis=0,
                                             keepdims=False) for j in range(k - 1)]
        taps = jnp.concatenate(rows + [x_t], axis=-1)  # [batch, k * c_in]
        y = taps @ kernel.reshape(k * kernel.shape[1], kernel.shape[2])
    return (y if bias is None else y + bias), ring


def extend_conv(x: jax.Array, ring: jax.Array, kernel: jax.Array, bias, t, dilation: int):
    """n positions in parallel: x [batch, n, c_in] at times t .. t+n-1, ring [length, batch or 1,
    c_in] holding times < t (a batch-1 ring is shared by every row of x).

    Returns (y [batch, n, c_out], ring [length, batch, c_in] holding times < t+n).
    """
    past = (kernel.shape[0] - 1) * dilation
    ring = jnp.broadcast_to(ring, (ring.shape[0], x.shape[0], ring.shape[2]))
    if past == 0:
        return causal_conv(x, kernel, bias, dilation, forward_mode=True), ring
    slots = jnp.mod(t - past + jnp.arange(past), past + 1)
    history = jnp.swapaxes(jnp.take(ring, slots, axis=0, mode="clip"), 0, 1)  # [batch, past, c_in], times t-past .. t-1
    y = causal_conv(x, kernel, bias, dilation, forward_mode=True, history=history)
    return y, tail_ring(jnp.concatenate([history.astype(x.dtype), x], axis=1), past + 1, t + x.shape[1])


class CausalConv(nn.Module):
    """Causal dilated convolution layer: [batch, steps, c_in] -> [batch, steps, features].

    Params: ``kernel`` [kernel_size, c_in, features] (PyTorch-like uniform init), ``bias``
    [features] (zeros) when use_bias. ``decode`` (see the module docstring) reads and writes the
    ``"cache"`` collection's ``ring``; ``t`` is the time of x's first position there.
    """

    features: int
    kernel_size: int = 5
    dilation: int = 1
    use_bias: bool = True
    kernel_init: nn.initializers.Initializer = TORCH_INIT
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, *, forward_mode: bool = False, decode: str | None = None, t=None):
        shape = (self.kernel_size, x.shape[-1], self.features)
        kernel = self.param("kernel", self.kernel_init, shape, self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype) if self.use_bias else None
        x, kernel, bias = promote_dtype(x, kernel, bias)  # as nn.Dense: compute in the wider of input and params
        if decode in (None, "record"):
            if decode == "record":
                self.put_variable("cache", "ring", tail_ring(x, ring_length(self.kernel_size, self.dilation),
                                                             x.shape[1]))
            return causal_conv(x, kernel, bias, self.dilation, forward_mode=forward_mode)
        ring = self.get_variable("cache", "ring")
        if decode == "step":
            y, ring = step_conv(x[:, 0], ring, kernel, bias, t, self.dilation)
            y = y[:, None]
        else:
            y, ring = extend_conv(x, ring, kernel, bias, t, self.dilation)
        self.put_variable("cache", "ring", ring)
        return y
