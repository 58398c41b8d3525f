"""Causal dilated TCN: causality, receptive field, residual projections, stepped == full inference."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import linen as nn

from quadtcn import tcn
from quadtcn.errors import ConfigError

CONFIGS = [
    tcn.TCNConfig(widths=(4, 7, 7), kernel_size=2, dilations=(1, 2, 4), skip_every=2),
    tcn.TCNConfig(widths=(5, 5, 8, 8), kernel_size=3, dilations=(1, 3), batch_norm=False, skip_every=0),
]
IN_DIM = 3
pytestmark = pytest.mark.usefixtures("quick_compiles")  # tiny nets: compiling, not running, takes the time


def randomized_variables(net: tcn.TCN, seed: int = 0):
    """Initialised variables with non-trivial batch-norm running statistics."""

    @jax.jit
    def make(key):
        variables = net.init(key)
        leaves, tree = jax.tree_util.tree_flatten(variables["batch_stats"])
        keys = jax.random.split(jax.random.fold_in(key, 1), max(len(leaves), 1))
        leaves = [a + 0.3 * jax.random.uniform(k, a.shape) for a, k in zip(leaves, keys)]
        return {"params": variables["params"], "batch_stats": jax.tree_util.tree_unflatten(tree, leaves)}

    return make(jax.random.PRNGKey(seed))


def inputs(steps: int, batch: int = 2, seed: int = 1):
    return jax.random.normal(jax.random.PRNGKey(seed), (batch, steps, IN_DIM))


@pytest.mark.parametrize("config", CONFIGS)
def test_causal_and_receptive_field_matches_impulse_probe(config):
    net = tcn.TCN(config, IN_DIM, 2)
    variables = randomized_variables(net)
    field = tcn.receptive_field(config)
    steps = field + 12
    k = field + 4  # a position with a full receptive field and later positions after it
    x = inputs(steps, batch=4)
    apply = jax.jit(net.apply)
    # output at step k does not change when inputs after k change
    changed = x.at[:, k + 1:].set(jax.random.normal(jax.random.PRNGKey(7), x[:, k + 1:].shape) * 5)
    y, y2 = apply(variables, x)[0], apply(variables, changed)[0]
    np.testing.assert_array_equal(np.asarray(y[:, : k + 1]), np.asarray(y2[:, : k + 1]))
    assert not np.allclose(y[:, k + 1:], y2[:, k + 1:])
    # impulse probe: sensitivity of output k to every input position (summed over batch, channels)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(net.apply(variables, x)[0][:, k])))(x)
    sensitive = np.nonzero(np.abs(np.asarray(grad)).sum(axis=(0, 2)) > 0)[0]
    assert sensitive.max() == k
    assert k - sensitive.min() + 1 == field
    assert len(sensitive) == field  # every position inside the field matters


def test_receptive_field_formula():
    assert tcn.receptive_field(tcn.TCNConfig(widths=(8,) * 5)) == 1 + 5 * 4 * (1 + 2 + 4 + 8)


@pytest.mark.parametrize("config", CONFIGS)
def test_stepped_equals_full_evaluation(config):
    net = tcn.TCN(config, IN_DIM, 2)
    variables = randomized_variables(net)
    x = inputs(25)
    full, _ = jax.jit(net.apply)(variables, x)
    cache = net.init_cache(variables, x.shape[0])
    step = jax.jit(net.step)
    outs = []
    for t in range(x.shape[1]):
        y, cache = step(variables, cache, x[:, t])
        outs.append(y)
    np.testing.assert_allclose(np.stack(outs, axis=1), full, atol=2e-5)
    # warm on a prefix (shorter and longer than the largest ring buffer), then step the rest
    for split in (3, 17):
        warm_out, _, cache = jax.jit(net.warm)(variables, x[:, :split])
        np.testing.assert_allclose(warm_out, full[:, :split], atol=2e-5)
        outs = []
        for t in range(split, x.shape[1]):
            y, cache = step(variables, cache, x[:, t])
            outs.append(y)
        np.testing.assert_allclose(np.stack(outs, axis=1), full[:, split:], atol=2e-5)


def test_residual_projection_only_where_width_changes():
    config = tcn.TCNConfig(widths=(3, 6, 6, 8), kernel_size=2, dilations=(1,), skip_every=2)
    params = jax.eval_shape(tcn.TCN(config, IN_DIM).init, jax.random.PRNGKey(0))["params"]["trunk"]
    assert ["proj" in params[f"block_{i}"] for i in range(4)] == [False, True, False, True]
    # extra skips on blocks 1 and 3, projected because their sources (block 0 / 2 inputs: 3, 6) differ
    assert ["skip" in params[f"block_{i}"] for i in range(4)] == [False, True, False, True]
    same = jax.eval_shape(tcn.TCN(dataclasses.replace(config, widths=(3, 3, 3, 3)), IN_DIM).init,
                          jax.random.PRNGKey(0))
    assert not any("proj" in b or "skip" in b for b in same["params"]["trunk"].values())


def test_train_mode_updates_batch_stats_and_dropout_needs_rng():
    config = tcn.TCNConfig(widths=(4, 4), kernel_size=2, dilations=(1, 2), dropout=0.5)
    net = tcn.TCN(config, IN_DIM, 2)
    variables = jax.jit(net.init)(jax.random.PRNGKey(0))
    x = inputs(12) * 3 + 1
    _, same = jax.jit(net.apply)(variables, x)
    assert jax.tree_util.tree_all(jax.tree_util.tree_map(jnp.array_equal, same, variables["batch_stats"]))
    train = jax.jit(lambda v, x, k: net.apply(v, x, train=True, rng=k))
    y1, moved = train(variables, x, jax.random.PRNGKey(1))
    y2, _ = train(variables, x, jax.random.PRNGKey(2))
    assert not np.allclose(moved["trunk"]["block_0"]["bn"]["mean"], 0.0)
    assert not np.allclose(y1, y2)
    with pytest.raises(ConfigError, match="rng"):
        net.apply(variables, x, train=True)


def test_layers_right_before_batch_norm_have_no_bias_and_every_parameter_trains():
    """Batch norm cancels a bias added just before it (each block's last convolution, its
    projection and skip): with batch norm those layers have none, and every remaining parameter
    gets a training gradient; without batch norm they have biases."""
    config = tcn.TCNConfig(widths=(4, 6, 6, 5), kernel_size=2, dilations=(1, 2), skip_every=2)
    net = tcn.TCN(config, IN_DIM, 2)
    variables = jax.jit(net.init)(jax.random.PRNGKey(0))
    x = inputs(12) * 3 + 1

    def pre_norm_layers(params):
        return {f"{b}/{name}": layer for b, block in params["trunk"].items() for name, layer in block.items()
                if name in ("conv_1", "proj", "skip")}

    layers = pre_norm_layers(variables["params"])
    assert len(layers) == 4 + 3 + 2  # last conv of 4 blocks, 3 width changes (3-4, 4-6, 6-5), skips into blocks 1 and 3
    assert all("bias" not in layer and "kernel" in layer for layer in layers.values())
    assert all("bias" in block["conv_0"] for block in variables["params"]["trunk"].values())

    def loss(params):
        return jnp.sum(jnp.sin(net.apply({**variables, "params": params}, x, train=True)[0]))

    grads = jax.jit(jax.grad(loss))(variables["params"])
    for path, g in jax.tree_util.tree_flatten_with_path(grads)[0]:
        assert np.abs(np.asarray(g)).max() > 0, jax.tree_util.keystr(path)
    plain = tcn.TCN(dataclasses.replace(config, batch_norm=False), IN_DIM, 2)
    plain_layers = pre_norm_layers(jax.eval_shape(plain.init, jax.random.PRNGKey(0))["params"])
    assert len(plain_layers) == len(layers) and all("bias" in layer for layer in plain_layers.values())


@pytest.mark.parametrize("config", CONFIGS)
def test_extend_equals_full_evaluation_of_the_continued_sequence(config):
    """extend after a shared (batch-1) past equals the last n positions of the full evaluation
    of past + x_new, chains with further extends and steps, and from an empty cache equals apply."""
    net = tcn.TCN(config, IN_DIM, 2)
    variables = randomized_variables(net)
    apply, extend, step = jax.jit(net.apply), jax.jit(net.extend), jax.jit(net.step)
    futures = inputs(14, batch=3, seed=5)
    for split in (3, 17):  # pasts shorter and longer than the largest ring buffer
        past = inputs(split, batch=1, seed=2)
        full = apply(variables, jnp.concatenate([jnp.broadcast_to(past, (3,) + past.shape[1:]), futures], axis=1))[0]
        _, _, cache = jax.jit(net.warm)(variables, past)
        y, cache = extend(variables, cache, futures[:, :6])
        np.testing.assert_allclose(y, full[:, split:split + 6], atol=2e-5)
        assert int(cache["t"]) == split + 6
        y, cache = extend(variables, cache, futures[:, 6:11])
        np.testing.assert_allclose(y, full[:, split + 6:split + 11], atol=2e-5)
        for t in range(11, 14):
            y, cache = step(variables, cache, futures[:, t])
            np.testing.assert_allclose(y, full[:, split + t], atol=2e-5)
    y, _ = extend(variables, net.init_cache(variables, 1), futures)
    np.testing.assert_allclose(y, apply(variables, futures)[0], atol=2e-5)
    # forward and reverse mode through the new positions (what MPC over candidate futures needs)
    cost = lambda z: jnp.sum(jnp.tanh(net.extend(variables, cache, z)[0]))  # noqa: E731
    z = futures[:, :4]
    forward = jax.jit(jax.jacfwd(cost))(z)
    assert np.abs(np.asarray(forward)).max() > 0
    np.testing.assert_allclose(forward, jax.jit(jax.grad(cost))(z), rtol=1e-4, atol=1e-6)


def test_block_and_trunk_compose_into_a_user_flax_model_that_trains():
    """TemporalBlock and TCNTrunk inside a user's nn.Module: Adam steps lower the loss and move
    the batch-norm statistics of both."""

    class UserModel(nn.Module):
        @nn.compact
        def __call__(self, x, train: bool = False):
            h = nn.Dense(5)(x)
            h = tcn.TemporalBlock(6, kernel_size=2, dilations=(1, 2), name="block")(h, train=train)
            h = tcn.TCNTrunk(tcn.TCNConfig(widths=(6, 4), kernel_size=3, dilations=(1,)), name="trunk")(h, train=train)
            return nn.Dense(1)(h[:, -1])

    model = UserModel()
    x = inputs(10, batch=16)
    target = jnp.sum(x[:, -3:, :1], axis=(1, 2))[:, None]
    variables = model.init(jax.random.PRNGKey(0), x)
    optimizer = optax.adam(1e-2)

    def loss(params, stats):
        y, updates = model.apply({"params": params, "batch_stats": stats}, x, train=True, mutable=["batch_stats"])
        return jnp.mean((y - target) ** 2), updates["batch_stats"]

    @jax.jit
    def train_step(params, stats, opt_state):
        (value, stats), grads = jax.value_and_grad(loss, has_aux=True)(params, stats)
        updates, opt_state = optimizer.update(grads, opt_state)
        return optax.apply_updates(params, updates), stats, opt_state, value

    params, stats = variables["params"], variables["batch_stats"]
    opt_state = optimizer.init(params)
    first = None
    for _ in range(20):
        params, stats, opt_state, value = train_step(params, stats, opt_state)
        first = value if first is None else first
    assert float(loss(params, stats)[0]) < 0.7 * float(first)
    for name in ("block", "trunk"):
        moved = jax.tree.map(lambda a, b: bool(np.any(a != b)), stats[name], variables["batch_stats"][name])
        assert all(jax.tree_util.tree_leaves(moved)), name


def test_width_for_params_hits_target():
    make = lambda w: tcn.TCN(tcn.TCNConfig(widths=(w,) * 3), 16, 6)  # noqa: E731
    width = tcn.width_for_params(50_000, make)
    assert abs(make(width).param_count() - 50_000) <= abs(make(width + 1).param_count() - 50_000)
    assert abs(make(width).param_count() - 50_000) <= abs(make(width - 1).param_count() - 50_000)


@pytest.mark.parametrize("config, out_dim", [
    (CONFIGS[1], 5), (CONFIGS[0], None),
    (tcn.TCNConfig(widths=(3, 5, 5, 4), kernel_size=3, dilations=(1, 2), skip_every=2, batch_norm=False), 2),
    (tcn.TCNConfig(widths=(6, 4, 6), kernel_size=1, dilations=(1,), skip_every=3), 3)])
def test_param_count_matches_allocation(config, out_dim):
    net = tcn.TCN(config, IN_DIM, out_dim)
    assert net.param_count() == tcn.tree_size(jax.eval_shape(net.init, jax.random.PRNGKey(0))["params"])


def test_eval_network_has_forward_mode_and_second_derivatives():
    """Eval mode (forward_mode convolutions): jacfwd == jacrev, the Hessian matches finite
    differences of the gradient, the outputs equal train-mode convolutions', and a vmap over
    members equals the members one by one."""
    net = tcn.TCN(tcn.TCNConfig(widths=(3, 4), kernel_size=2, dilations=(1, 2), skip_every=2), IN_DIM, 2)
    with jax.enable_x64(True):
        variables = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), randomized_variables(net))
        x = jax.random.normal(jax.random.PRNGKey(3), (1, 8, IN_DIM), jnp.float64)
        out = lambda x: net.apply(variables, x)[0]  # noqa: E731
        forward, reverse = jax.jit(jax.jacfwd(out))(x), jax.jit(jax.jacrev(out))(x)
        assert np.abs(np.asarray(forward)).max() > 1e-3
        np.testing.assert_allclose(np.asarray(forward), np.asarray(reverse), rtol=1e-10, atol=1e-12)
        cost = lambda x: jnp.sum(jnp.tanh(out(x)) ** 2)  # noqa: E731
        hessian = np.asarray(jax.jit(jax.hessian(cost))(x)).reshape(x.size, x.size)
        np.testing.assert_allclose(hessian, hessian.T, atol=1e-10)
        bump = jnp.zeros_like(x).at[0, 5, 1].set(1e-5)
        grad = jax.jit(jax.grad(cost))
        fd = (grad(x + bump) - grad(x - bump)) / 2e-5
        np.testing.assert_allclose(hessian[:, 5 * IN_DIM + 1], np.asarray(fd).ravel(), rtol=1e-5, atol=1e-8)
        kernel = variables["params"]["trunk"]["block_0"]["conv_1"]["kernel"]
        z = jax.random.normal(jax.random.PRNGKey(4), (2, 8, kernel.shape[1]), jnp.float64)
        bias = jnp.zeros(kernel.shape[2])
        np.testing.assert_array_equal(tcn.causal_conv(z, kernel, bias, 2, forward_mode=True),
                                      tcn.causal_conv(z, kernel, bias, 2))
        kernels = jnp.stack([kernel, -2.0 * kernel])
        members = jax.vmap(lambda k: tcn.causal_conv(z, k, bias, 2, forward_mode=True))(kernels)
        for i in range(2):
            np.testing.assert_allclose(members[i], tcn.causal_conv(z, kernels[i], bias, 2), rtol=1e-12)


@pytest.mark.parametrize("bad", [dict(widths=()), dict(kernel_size=0), dict(dilations=(0,)), dict(dropout=1.0)])
def test_bad_config_raises(bad):
    with pytest.raises(ConfigError):
        tcn.TCNConfig(**bad)


def test_causal_conv_is_shifted_correlation():
    x = jnp.arange(6.0).reshape(1, 6, 1)
    kernel = jnp.array([1.0, 10.0]).reshape(2, 1, 1)  # tap 0: 2 steps back (dilation 2), tap 1: current
    y = tcn.causal_conv(x, kernel, jnp.zeros(1), 2)[0, :, 0]
    np.testing.assert_allclose(y, [0, 10, 20 + 0, 30 + 1, 40 + 2, 50 + 3])
