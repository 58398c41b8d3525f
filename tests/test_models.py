"""Every predictor: shapes under jit and vmap, parameter counts, training, reference behaviour."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from quadtcn import physics as qparams
from quadtcn.vehicles import PELICAN
from quadtcn import physics
from quadtcn.errors import ConfigError, DataError
from quadtcn import fileio, vehicles
from quadtcn.tcn import TCNConfig
from quadtcn.models import MODEL_NAMES, PhysicsPrior, build, config_from_dict, config_to_dict, default_config, end2end, hybrid, param_count, untrained, vehicle_of, with_dt, with_physics, with_tcn, with_vehicle

TCN_FIELDS = {f.name for f in dataclasses.fields(TCNConfig)}
PRIOR_FIELDS = {f.name for f in dataclasses.fields(PhysicsPrior)}

# Unmodelled acceleration of the "true" vehicle (angular rad/s^2, linear m/s^2).
TRUE_ACCEL_ERROR = np.array([0.8, -0.5, 0.3, 0.6, -0.4, 0.3], np.float32)


def true_params():
    p = dict(qparams.vehicle_params(PELICAN))
    p["thrust_quad"] = p["thrust_quad"] * 0.95
    p["k_t"] = p["k_t"] * 3.0
    return p


def make_batch(batch: int = 4, past: int = 8, future: int = 6, seed: int = 0) -> dict:
    """Windows of a simulated vehicle that differs from the nominal model (thrust, drag, accel bias).

    Random small initial attitude, rates and velocity; commands near hover with slow sinusoids and noise.
    """
    rng = np.random.default_rng(seed)
    p = true_params()
    steps = past + future
    x0 = np.zeros((batch, 12), np.float32)
    x0[:, 0:3] = rng.normal(0, 0.05, (batch, 3))
    x0[:, 6:9] = rng.normal(0, 0.2, (batch, 3))
    x0[:, 9:12] = rng.normal(0, 0.3, (batch, 3))
    t = np.arange(steps)[None, :, None]
    u = float(qparams.hover_command(qparams.vehicle_params(PELICAN))) + 4 * np.sin(0.4 * t + rng.uniform(0, 6, (batch, 1, 4)))
    u = (u + rng.normal(0, 1.0, (batch, steps, 4))).astype(np.float32)

    def simulate(state, commands):
        def one(s, c):
            nxt = physics.step(p, s, physics.motor_thrusts(p, c), 0.01, accel_error=jnp.asarray(TRUE_ACCEL_ERROR))
            return nxt, nxt
        return jax.lax.scan(one, state, commands)[1]

    later = np.asarray(jax.jit(jax.vmap(simulate))(jnp.asarray(x0), jnp.asarray(u[:, 1:])))
    states = np.concatenate([x0[:, None], later], axis=1)
    inputs = np.concatenate([states, u], axis=2)
    inputs[:, past:, :12] = 0.0
    return {key: np.asarray(value, np.float32) for key, value in {
        "inputs": inputs, "past_states": states[:, :past], "past_commands": u[:, :past],
        "future_commands": u[:, past:], "last_state": states[:, past - 1], "future_states": states[:, past:],
        "targets": np.concatenate([states[:, past:, 6:9], states[:, past:, 9:12]], axis=2),
    }.items()}


@pytest.fixture(scope="module")
def batch():
    return make_batch()


def tiny(name, **overrides):
    """The "tiny" named size of ``name`` with field overrides; physics-based models integrate with
    Euler steps here (smaller programs; RK4 is checked against physics.rollout)."""
    config = default_config(name, "tiny")
    if vehicle_of(config) is not None:
        prior = {k: overrides.pop(k) for k in list(overrides) if k in PRIOR_FIELDS}
        config = with_physics(config, **{"solver": "euler", **prior})
    if hasattr(config, "tcn"):  # two convolutions per block keep the compiled programs small
        trunk = {k: overrides.pop(k) for k in list(overrides) if k in TCN_FIELDS}
        config = with_tcn(config, **{"dilations": (1, 2), "kernel_size": 3, **trunk})
    return dataclasses.replace(config, **overrides)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_vmapped_init_and_apply_shapes(name, batch):
    """jit(vmap over 2 seeds) of init + apply gives [2, B, F, 6] finite SI predictions."""
    model = build(name, tiny(name))

    @jax.jit
    def run(keys, batch):
        def one(key):
            variables = model.init(key, batch)
            pred, stats = model.apply(variables, batch)
            return pred, stats
        return jax.vmap(one)(keys)

    pred, _ = run(jax.random.split(jax.random.PRNGKey(0), 2), batch)
    assert pred.shape == (2,) + batch["targets"].shape
    assert np.isfinite(np.asarray(pred)).all()
    if name == "end2end_tcn":  # (the physics-based models start from the same nominal prior)
        assert not np.allclose(pred[0], pred[1])  # two seeds give two different members


@pytest.mark.parametrize("size", ["5", "8", "10", "12"])
def test_table2_parameter_counts(size):
    config = default_config("end2end_tcn", size)
    assert len(config.tcn.widths) == int(size)
    count = param_count("end2end_tcn", config)  # from the shapes: nothing allocated
    assert abs(count / end2end.PAPER_PARAMS[size] - 1) < 0.05


@pytest.mark.parametrize("name", ["motor_hybrid", "accel_error_hybrid", "combined_hybrid"])
def test_hybrid_budget_matches_end2end(name):
    e2e = param_count("end2end_tcn", default_config("end2end_tcn", "quick"))
    assert 50_000 < e2e < 120_000
    assert abs(param_count(name, default_config(name, "quick")) / e2e - 1) < 0.05


def fit(model, variables, batch, steps: int, lr: float):
    """Adam on the normalised L2 loss in train mode (as quadtcn.train does); returns (first, last) loss."""
    std = variables["consts"]["norm"]["target_std"]
    optimiser = optax.adam(lr)

    def loss_fn(params, batch_stats, key):
        v = {**variables, "params": params, "batch_stats": batch_stats}
        pred, new_stats = model.apply(v, batch, train=True, rng=key)
        return jnp.mean(((pred - batch["targets"]) / std) ** 2), new_stats

    @jax.jit
    def train(params, batch_stats):
        def one(carry, key):
            params, batch_stats, opt_state = carry
            (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch_stats, key)
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state), loss
        keys = jax.random.split(jax.random.PRNGKey(1), steps)
        return jax.lax.scan(one, (params, batch_stats, optimiser.init(params)), keys)

    _, losses = train(variables["params"], variables["batch_stats"])
    return float(losses[0]), float(losses[-1])


# Every trainable model once; the TCN hybrids' components are covered by combined (teacher forcing),
# motor (free multi-step rollout) and accel_error (teacher forcing, alone).
CASES = [
    ("physics_sysid", {}),
    ("end2end_tcn", {}),
    ("end2end_tcn", {"sg": True, "anchored": True, "batch_norm": False}),
    ("combined_hybrid", {}),
    ("accel_error_hybrid", {}),
    ("motor_hybrid", {"train_mode": "multi_step"}),  # batch norm statistics of the warm-up window
    ("lstm_hybrid", {}),
]


@pytest.mark.parametrize("name,overrides", CASES, ids=[f"{n}{'-' + '-'.join(o) if o else ''}" for n, o in CASES])
def test_loss_falls(name, overrides, batch):
    model = build(name, tiny(name, **overrides))
    variables = model.init(jax.random.PRNGKey(0), batch)
    lr = 3e-3 if name.endswith("hybrid") or name == "physics_sysid" else 1e-2
    first, last = fit(model, variables, batch, steps=40, lr=lr)
    assert np.isfinite(last)
    assert last < 0.7 * first, (first, last)


def test_hold_predicts_last_state(batch):
    model = build("hold")
    variables = model.init(jax.random.PRNGKey(0), batch)
    pred = np.asarray(model.predict(variables, batch))
    last = np.concatenate([batch["last_state"][:, 6:9], batch["last_state"][:, 9:12]], axis=1)
    np.testing.assert_array_equal(pred, np.repeat(last[:, None], batch["targets"].shape[1], axis=1))
    assert variables["params"] == {}


def test_physics_matches_rollout(batch):
    nominal = qparams.vehicle_params(PELICAN)
    expected = jax.jit(jax.vmap(lambda s, u: physics.rollout(nominal, s, u, 0.01)))(
        batch["last_state"], batch["future_commands"])
    expected = np.concatenate([expected[..., 6:9], expected[..., 9:12]], axis=-1)
    model = build("physics")
    pred = jax.jit(model.predict)(model.init(jax.random.PRNGKey(0), batch), batch)
    np.testing.assert_allclose(pred, expected, rtol=1e-5, atol=1e-6)


def nominal_prediction(batch, solver):
    model = build("physics", tiny("physics", solver=solver))
    return jax.jit(model.predict)(model.init(jax.random.PRNGKey(0), batch), batch)


def perturbed(variables):
    """``variables`` with every head moved off zero, so the learned components matter."""
    return {**variables, "params": jax.tree_util.tree_map(
        lambda a: (np.asarray(a) + 0.05 * np.sin(np.arange(a.size).reshape(a.shape))).astype(a.dtype),
        variables["params"])}  # in numpy: an eager jnp op per leaf shape would compile a program each


def test_hybrid_teacher_forcing_agrees_with_rollout_first_step(batch):
    fns = hybrid.hybrid_functions("combined", tiny("combined_hybrid", train_mode="single_step"))
    teacher, rollout = jax.jit(fns["teacher"]), jax.jit(fns["rollout"])
    variables = fns["init"](jax.random.PRNGKey(0), batch)
    nominal = nominal_prediction(batch, "euler")
    # untrained (zero heads): exactly the nominal physics model
    np.testing.assert_allclose(rollout(variables, batch)[0], nominal, rtol=1e-5, atol=1e-6)
    variables = perturbed(variables)
    one_step, _ = teacher(variables, batch)
    free, _ = rollout(variables, batch)
    np.testing.assert_allclose(one_step[:, 0], free[:, 0], rtol=1e-4, atol=1e-5)
    assert not np.allclose(one_step[:, 1:], free[:, 1:])  # later steps: predicted vs true states
    assert not np.allclose(free, nominal, atol=1e-5)


def test_segments_integrate_each_segment_from_its_true_start(batch):
    config = tiny("combined_hybrid")
    future = batch["targets"].shape[1]
    mode = lambda m, k=10: hybrid.hybrid_functions("combined", dataclasses.replace(config, train_mode=m, segment_steps=k))  # noqa: E731
    variables = mode("segments")["init"](jax.random.PRNGKey(0), batch)
    # untrained, one segment over the whole future: the nominal physics rolled out from t0
    whole, _ = jax.jit(mode("segments", future)["teacher"])(variables, batch)
    np.testing.assert_allclose(whole, nominal_prediction(batch, "euler"), rtol=1e-5, atol=1e-6)
    variables = perturbed(variables)
    one_step, _ = jax.jit(mode("single_step")["teacher"])(variables, batch)
    threes, _ = jax.jit(mode("segments", 3)["teacher"])(variables, batch)
    np.testing.assert_allclose(threes[:, ::3], one_step[:, ::3], rtol=1e-5, atol=1e-6)  # each segment's first step
    later = np.setdiff1d(np.arange(future), np.arange(0, future, 3))
    assert not np.allclose(threes[:, later], one_step[:, later])
    with pytest.raises(ConfigError, match="segment_steps"):
        hybrid.HybridConfig(segment_steps=0)


@pytest.mark.parametrize("name", ["end2end_tcn", "motor_hybrid"])
def test_prediction_ignores_future_truth_and_later_commands(name, batch):
    model = build(name, tiny(name))
    variables = model.init(jax.random.PRNGKey(0), batch)
    predict = jax.jit(model.predict)
    pred = predict(variables, batch)
    leaked = {**batch, "future_states": batch["future_states"] + 1.0, "targets": batch["targets"] + 1.0}
    np.testing.assert_array_equal(pred, predict(variables, leaked))
    later = batch["future_commands"].copy()
    later[:, 3:] += 20.0
    changed = dict(batch, future_commands=later)
    changed["inputs"] = batch["inputs"].copy()
    changed["inputs"][:, -later.shape[1]:, 12:] = later
    pred2 = np.asarray(predict(variables, changed))
    np.testing.assert_allclose(pred2[:, :3], pred[:, :3], rtol=1e-6, atol=1e-6)
    assert not np.allclose(pred2[:, 3:], pred[:, 3:])


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_config_json_round_trip(name):
    config = default_config(name, "tiny")
    data = json.loads(json.dumps(config_to_dict(config)))
    assert config_from_dict(name, data) == config
    assert build(name, data).config == config


@pytest.mark.parametrize("name", ["physics", "motor_hybrid", "lstm_hybrid", "end2end_tcn"])
def test_command_jacobians_forward_equals_reverse(batch, name):
    """d prediction / d future commands, as MPC needs it: jacfwd agrees with jacrev for every
    kind of model (End2End-TCN's eval-mode convolutions carry a custom JVP for this)."""
    model = build(name, tiny(name))
    variables = model.init(jax.random.PRNGKey(0), batch, norm=None)
    if name != "physics":  # heads start at zero: give them weights so the network matters
        variables = {**variables, "params": jax.tree.map(lambda v: v + 0.05, variables["params"])}
    one = {k: v[:1] for k, v in batch.items()}

    def predict(u):
        inputs = jnp.asarray(one["inputs"]).at[:, -u.shape[1]:, 12:].set(u)
        return model.predict(variables, dict(one, future_commands=u, inputs=inputs))

    u = jnp.asarray(one["future_commands"])
    forward, reverse = np.asarray(jax.jit(jax.jacfwd(predict))(u)), np.asarray(jax.jit(jax.jacrev(predict))(u))
    assert np.abs(forward).max() > 1e-4
    np.testing.assert_allclose(forward, reverse, rtol=1e-4, atol=1e-6)


def test_linear_head_reads_fixed_causal_features_and_starts_at_zero(batch):
    """End2EndConfig.linear_head: the features are the running sums, the lagged commands and the
    last state; an untrained head changes nothing; a trained one never reads later commands."""
    past, future = 9, 5
    x = np.asarray(jax.random.normal(jax.random.PRNGKey(4), (2, past + future, 16)))
    feats = np.asarray(end2end.linear_features(jnp.asarray(x), future))
    assert feats.shape == (2, future, end2end.LINEAR_FEATURES)
    u = x[:, past:, 12:16].astype(np.float64)
    np.testing.assert_allclose(feats[..., :8], np.cumsum(np.concatenate([u, u * u], -1), 1) / future, rtol=1e-5, atol=1e-6)
    k, lag = 2, 4  # the command lag steps before future step k sits at position past + k - lag
    np.testing.assert_array_equal(feats[:, k, 8 + 4 * lag:12 + 4 * lag], x[:, past + k - lag, 12:16])
    np.testing.assert_array_equal(feats[:, 3, -13:-1], x[:, past - 1, :12])
    np.testing.assert_array_equal(feats[..., -1], 1.0)
    short = np.asarray(end2end.linear_features(jnp.asarray(x[:, past - 3:]), future))  # P = 3 < LINEAR_LAGS
    np.testing.assert_array_equal(short[:, 0, 8 + 4 * 3:8 + 4 * 4], x[:, past - 3, 12:16])  # the oldest past command
    np.testing.assert_array_equal(short[:, 0, 8 + 4 * 4:], np.concatenate([np.zeros((2, 4 * 4)), x[:, past - 1, :12],
                                                                           np.ones((2, 1))], axis=1))

    plain = build("end2end_tcn", tiny("end2end_tcn", linear_head=False))
    model = build("end2end_tcn", tiny("end2end_tcn"))  # on by default
    variables = model.init(jax.random.PRNGKey(0), batch)
    assert variables["params"]["linear_head"].shape == (batch["future_commands"].shape[1], end2end.LINEAR_FEATURES, 6)
    predict = jax.jit(model.predict)  # three batches through one program
    np.testing.assert_allclose(predict(variables, batch),
                               plain.predict(plain.init(jax.random.PRNGKey(0), batch), batch), rtol=1e-6, atol=1e-6)
    head = jax.random.normal(jax.random.PRNGKey(5), variables["params"]["linear_head"].shape) * 0.1
    variables = {**variables, "params": {**variables["params"], "linear_head": head}}
    pred = np.asarray(predict(variables, batch))
    later = batch["future_commands"].copy()
    later[:, 3:] += 20.0
    changed = dict(batch, future_commands=later, inputs=batch["inputs"].copy())
    changed["inputs"][:, -later.shape[1]:, 12:] = later
    pred2 = np.asarray(predict(variables, changed))
    np.testing.assert_allclose(pred2[:, :3], pred[:, :3], rtol=1e-6, atol=1e-6)
    assert not np.allclose(pred2[:, 3:], pred[:, 3:])


def test_complete_configs_name_the_missing_field():
    """A saved config (complete=True) must give every field, nested ones included: a missing one is
    a one-line ConfigError naming it, never a silent default."""
    cases = [("end2end_tcn", ("linear_head",), "lacks End2EndConfig field.s. linear_head"),
             ("lstm_hybrid", ("frame",), "lacks LSTMConfig field.s. frame"),
             ("motor_hybrid", ("physics", "dt_s"), r"motor_hybrid config: physics: lacks PhysicsPrior field.s. dt_s"),
             ("physics", ("physics", "solver"), "lacks PhysicsPrior field.s. solver")]
    for name, path, message in cases:
        data = config_to_dict(default_config(name, "tiny"))
        assert config_from_dict(name, data, complete=True) == default_config(name, "tiny")
        holder = data
        for key in path[:-1]:
            holder = holder[key]
        del holder[path[-1]]
        assert config_from_dict(name, data) == default_config(name, "tiny")  # a hand-written dict may omit fields
        with pytest.raises(ConfigError, match=message) as error:
            config_from_dict(name, data, complete=True)
        assert "\n" not in str(error.value)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_vehicle_and_dt_helpers(name):
    """with_vehicle / with_dt set the rigid body wherever a config keeps it (the hybrids' shared
    PhysicsPrior, PhysicsConfig's own fields); saved as JSON and read back complete, it is the same
    config; a config without a rigid body refuses them."""
    config = default_config(name, "tiny")
    if vehicle_of(config) is None:
        assert default_config(name, "tiny", dt_s=0.02, vehicle="crazyflie") == config  # ignored
        with pytest.raises(ConfigError, match="integrates no rigid body"):
            with_vehicle(config, "crazyflie")
        return
    assert vehicle_of(config) == vehicles.PELICAN
    moved = with_dt(with_vehicle(config, "crazyflie"), 0.02)
    assert vehicle_of(moved) == vehicles.preset("crazyflie")
    assert moved == default_config(name, "tiny", dt_s=0.02, vehicle="crazyflie")
    prior = moved.physics if isinstance(getattr(moved, "physics", None), PhysicsPrior) else moved
    assert prior.dt_s == 0.02 and prior.solver == "rk4"
    data = json.loads(fileio.dumps(config_to_dict(moved)))
    assert config_from_dict(name, data, complete=True) == moved
    with pytest.raises(ConfigError, match="dt_s > 0"):
        with_dt(config, 0.0)
    with pytest.raises(ConfigError, match="unknown vehicle"):
        with_vehicle(config, "zeppelin")


def test_hybrids_share_one_physics_prior():
    for name in ("motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid"):
        config = default_config(name, "tiny")
        assert config.physics == PhysicsPrior()
        assert not {"vehicle", "dt_s", "solver", "thrust_scale_hover"} & set(config_to_dict(config))
        with pytest.raises(ConfigError, match="physics: expected a PhysicsPrior"):
            dataclasses.replace(config, physics={"dt_s": 0.01})
    with pytest.raises(ConfigError, match="PhysicsPrior.solver"):
        PhysicsPrior(solver="leapfrog")
    bad = config_to_dict(default_config("motor_hybrid", "tiny"))
    bad["physics"]["vehicle"]["mass_kg"] = -1.0
    with pytest.raises(ConfigError, match="motor_hybrid config: physics: vehicle"):
        config_from_dict("motor_hybrid", bad)


def test_registry_errors():
    with pytest.raises(ConfigError, match="end2end_tcn"):
        build("transformer")
    with pytest.raises(ConfigError, match="allowed"):
        config_from_dict("end2end_tcn", {"widths": [4], "colour": "red"})
    with pytest.raises(ConfigError, match="train_mode"):
        hybrid.HybridConfig(train_mode="both")
    with pytest.raises(ConfigError, match="sg_join"):
        end2end.End2EndConfig(tcn=TCNConfig(widths=(4, 4)), sg=True, sg_join=2)
    for retired in ("blend", "residual", "integrated"):
        with pytest.raises(ConfigError, match="anchor_form"):
            end2end.End2EndConfig(anchor_form=retired)
    # the names before the rename (in saved models) read as the forms they named
    assert end2end.End2EndConfig(anchor_form="learned").anchor_form == "ramp"
    assert end2end.End2EndConfig(anchor_form="learned_gain") == end2end.End2EndConfig()
    with pytest.raises(ConfigError, match="command_integrals"):
        config_from_dict("end2end_tcn", {"command_integrals": 2})
    with pytest.raises(ConfigError, match="size"):
        default_config("end2end_tcn", "huge")
    with pytest.raises(DataError, match="inputs"):
        build("end2end_tcn", tiny("end2end_tcn")).apply({}, {"future_commands": np.zeros((1, 2, 4))})


def test_configs_saved_flat_by_earlier_versions_read_as_composed():
    """Saved models and checkpoints from before the configs held a TCNConfig and a PhysicsPrior
    kept their fields flat (these dicts are such saves); they read as the same networks, with
    the fields those versions never set (batch-norm momentum, correction scales) at their defaults."""
    trunk = {"kernel_size": 5, "dilations": [1, 2, 4, 8], "batch_norm": True, "dropout": 0.0, "skip_every": 2}
    e2e = {"widths": [8, 8], **trunk, "sg": False, "sg_join": 0, "anchored": True, "anchor_form": "learned_gain",
           "anchor_ramp_steps": 10, "frame": "heading", "linear_head": True}
    assert config_from_dict("end2end_tcn", e2e, complete=True) == default_config("end2end_tcn", "tiny")
    prior = config_to_dict(PhysicsPrior(dt_s=0.02))
    motor = {"target_params": 3270, "blocks": 2, "widths": [], **trunk, "train_mode": "single_step",
             "physics": prior, "frame": "world"}
    read = config_from_dict("motor_hybrid", motor, complete=True)
    # configs of the same networks are equal; no segment_steps before the "segments" mode
    assert read == dataclasses.replace(with_dt(default_config("motor_hybrid", "tiny"), 0.02), train_mode="single_step")
    explicit = config_from_dict("motor_hybrid", {**motor, "widths": [3, 5]}, complete=True)
    assert hybrid.component_widths(explicit, "motor", "motor") == (3, 5)
    flat = {k: prior[k] for k in ("vehicle", "dt_s", "solver", "substeps")}
    assert config_from_dict("physics", flat, complete=True) == default_config("physics", dt_s=0.02)
    with pytest.raises(ConfigError, match="lacks PhysicsPrior field.s. substeps"):
        config_from_dict("physics", {k: v for k, v in flat.items() if k != "substeps"}, complete=True)


def test_untrained_models_are_set_up_in_one_place(batch):
    model, variables = untrained("physics", batch, dt_s=0.02, vehicle="crazyflie")
    assert model.config == default_config("physics", dt_s=0.02, vehicle="crazyflie")
    expected = build("physics", model.config)
    np.testing.assert_allclose(model.predict(variables, batch),
                               expected.predict(expected.init(jax.random.PRNGKey(0), batch), batch), rtol=1e-6)
    hold, held = untrained("hold", batch, dt_s=0.01)
    last = np.concatenate([batch["last_state"][:, 6:9], batch["last_state"][:, 9:12]], axis=1)
    np.testing.assert_allclose(hold.predict(held, batch), np.repeat(last[:, None], batch["targets"].shape[1], 1))
    with pytest.raises(ConfigError, match="has parameters to train"):
        untrained("end2end_tcn", batch, dt_s=0.01)
