"""MPPI (quadtcn.control) on toy predictors with known optima; the closed-loop experiment end to end."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import build_flight, shared_sim_cache
from experiments import closed_loop, readme_block, report
from quadtcn import control, ensemble, models, vehicles
from quadtcn.data import windowing
from quadtcn.models.base import Model

DT, F, P = 0.01, 10, 4
VEHICLE = vehicles.PELICAN
LO, HI, HOVER = control.command_bounds(VEHICLE)
GAIN = 0.05  # toy: vertical velocity (m/s) per command unit above hover


def toy_model(gain=GAIN) -> Model:
    """Body rates 0; velocity z = gain * (mean command - hover) at once, x and y 0."""

    def init(key, batch, *, norm=None):
        return {"params": {"gain": jnp.float32(gain)}, "batch_stats": {}, "consts": {}}

    def apply(variables, batch, *, train=False, rng=None):
        u = jnp.mean(batch["future_commands"], axis=-1)
        vz = variables["params"]["gain"] * (u - HOVER)
        zeros = jnp.zeros_like(vz)
        return jnp.stack([zeros, zeros, zeros, zeros, zeros, vz], axis=-1), {}

    return Model("toy", None, init, apply)


def hover_past():
    state = jnp.zeros(12).at[5].set(2.0)
    return jnp.tile(state, (P, 1)), jnp.full((P, 4), HOVER)


def climb_reference(speed):
    t = DT * jnp.arange(1, F + 1)
    pos = jnp.stack([jnp.zeros(F), jnp.zeros(F), 2.0 + speed * t], axis=-1)
    vel = jnp.tile(jnp.array([0.0, 0.0, speed]), (F, 1))
    return control.reference_window(pos, vel, jnp.zeros(F))


OPEN_LOOP = dict(disturbance_gain=0.0)  # the tests' past never changes: nothing for the estimate to read


def run_steps(mppi, variables, reference, steps):
    state = mppi.init(jax.random.PRNGKey(0))
    past_s, past_u = hover_past()
    for _ in range(steps):
        u, state, info = mppi.step(variables, state, past_s, past_u, reference)
    return np.asarray(u), state, info


def test_mppi_finds_the_command_that_tracks_a_climb():
    config = control.MPPIConfig(samples=128, horizon=F, hold=2, effort_weight=0.0, smoothness_weight=0.0, **OPEN_LOOP)
    model = toy_model()
    mppi = control.make_mppi(control.broadcast_past(model), config, VEHICLE, DT)
    variables = model.init(None, None)
    optimum = HOVER + 0.5 / GAIN
    u, state, info = run_steps(mppi, variables, climb_reference(0.5), 25)
    assert state.plan.shape == (config.intervals, 4)
    assert abs(u.mean() - optimum) < 0.25 * abs(optimum - HOVER)  # started at hover, ended near the optimum
    assert float(info.effective_samples) >= 1.0 and float(info.best_cost) <= float(info.plan_cost) + 1e-9
    # no climb asked: stays at hover
    u0, _, _ = run_steps(mppi, variables, climb_reference(0.0), 25)
    assert abs(u0.mean() - HOVER) < abs(u.mean() - HOVER)


def test_commands_stay_in_the_vehicle_range():
    config = control.MPPIConfig(samples=64, horizon=F, noise_std=0.3, effort_weight=0.0, smoothness_weight=0.0,
                                **OPEN_LOOP)
    model = toy_model()
    mppi = control.make_mppi(control.broadcast_past(model), config, VEHICLE, DT)
    u, state, info = run_steps(mppi, model.init(None, None), climb_reference(50.0), 30)  # beyond any command
    assert (u <= HI).all() and (u >= LO).all() and np.asarray(state.plan).max() <= HI
    assert u.mean() > HOVER + 0.7 * (HI - HOVER)  # pushed towards the top of the range
    np.testing.assert_array_equal(np.asarray(info.saturated), u >= HI - 1e-6 * (HI - LO))


def test_risk_aware_cost_avoids_where_the_ensemble_disagrees():
    """Two members agree at hover and disagree above it (gains 0 and 2 GAIN, mean GAIN): the spread
    term pulls the climb command back towards hover."""
    model = toy_model()
    stacked = ensemble.stack([model.init(None, None)] * 2)
    stacked["params"]["gain"] = jnp.array([0.0, 2 * GAIN])
    commands = {}
    for risk in (0.0, 20.0):
        config = control.MPPIConfig(samples=128, horizon=F, effort_weight=0.0, smoothness_weight=0.0,
                                    risk_weight=risk, **OPEN_LOOP)
        mppi = control.make_mppi(control.predictor_fn(model, 2), config, VEHICLE, DT)
        commands[risk] = run_steps(mppi, stacked, climb_reference(0.5), 25)[0].mean()
    assert HOVER < commands[20.0] < commands[0.0] - 0.1 * (commands[0.0] - HOVER)


def test_integrate_path_position_and_yaw():
    pred = jnp.zeros((2, F, 6)).at[..., 3].set(1.0).at[..., 2].set(0.5)  # 1 m/s along x, yaw rate 0.5 rad/s
    last = jnp.zeros(12).at[3:6].set(jnp.array([1.0, 2.0, 3.0]))
    euler, pos = control.integrate_path(pred, last, DT)
    t = DT * np.arange(1, F + 1)
    np.testing.assert_allclose(pos[1, :, 0], 1.0 + t, rtol=1e-5)
    np.testing.assert_allclose(pos[0, :, 1:], np.tile([2.0, 3.0], (F, 1)))
    np.testing.assert_allclose(euler[0, :, 2], 0.5 * t, rtol=1e-5)
    np.testing.assert_allclose(euler[..., :2], 0.0, atol=1e-7)


def test_broadcast_past_equals_one_window_per_candidate(quick_compiles):
    flights = [build_flight(60, DT, 0, "f0")]
    spec = windowing.WindowSpec(P, F)
    w = windowing.make_windows(flights, spec)
    batch = windowing.gather(w, np.arange(3))
    model = models.build("end2end_tcn", models.default_config("end2end_tcn", size="tiny"))
    variables = model.init(jax.random.PRNGKey(0), batch, norm=windowing.fit_normalization(flights))
    past_s, past_u = batch["past_states"][0], batch["past_commands"][0]
    futures = jnp.asarray(batch["future_commands"])
    mean, spread = control.broadcast_past(model)(variables, past_s, past_u, futures)
    assert spread is None and mean.shape == (3, F, 6)
    predict = jax.jit(model.predict)
    for k in range(3):
        one = windowing.make_batch(past_s, past_u, futures[k])
        np.testing.assert_allclose(mean[k], predict(variables, one)[0], atol=1e-5)


def random_variables(variables, seed=0):
    """``variables`` with every parameter and batch-norm statistic randomised (the linear head and
    anchor gates away from their zero start, running variances positive)."""
    leaves, tree = jax.tree.flatten({"params": variables["params"], "batch_stats": variables["batch_stats"]})
    rng = np.random.default_rng(seed)  # numpy: an eager jax op per leaf shape would compile a program each
    noisy = [(np.asarray(x) + 0.3 * rng.normal(size=x.shape)).astype(x.dtype) for x in leaves]
    out = jax.tree.unflatten(tree, noisy)
    out["batch_stats"] = jax.tree.map(np.abs, out["batch_stats"])  # means may be negative; abs keeps var > 0
    return dict(variables, **out)


def random_window(k=8, seed=1):
    r = np.random.default_rng(seed)
    past_s = r.normal(size=(P, 12)).astype(np.float32)
    past_s[:, 2] = 2.5 + 0.1 * r.normal(size=P)  # a heading far from 0: the heading frame rotates
    past_u = (HOVER + 0.1 * (HI - LO) * r.normal(size=(P, 4))).astype(np.float32)
    futures = (HOVER + 0.1 * (HI - LO) * r.normal(size=(k, F, 4))).astype(np.float32)
    return jnp.asarray(past_s), jnp.asarray(past_u), jnp.asarray(futures)


@pytest.mark.parametrize("sg", [False, True])
def test_shared_past_equals_the_batched_prediction(sg, quick_compiles):
    config = dataclasses.replace(models.default_config("end2end_tcn", size="tiny"), sg=sg, sg_join=1 if sg else 0)
    model = models.build("end2end_tcn", config)
    flights = [build_flight(40, DT, 0, "f0")]
    batch = windowing.gather(windowing.make_windows(flights, windowing.WindowSpec(P, F)), np.arange(2))
    variables = random_variables(model.init(jax.random.PRNGKey(0), batch, norm=windowing.fit_normalization(flights)))
    window = random_window()
    assert control.has_shared_past(model)
    plain, none = jax.jit(control.broadcast_past(model))(variables, *window)
    shared, spread = jax.jit(control.shared_past(model))(variables, *window)
    assert none is None and spread is None and shared.shape == (8, F, 6)
    assert float(jnp.std(plain[:, :, 3:])) > 1e-2  # the candidates' predictions differ: a real comparison
    np.testing.assert_allclose(shared, plain, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(plain))))
    if not sg:  # the members' vmap and the MPPI step wrap either form alike: checked once, on the split one
        return
    # ensembles: members vmapped, same mean and spread
    stacked = ensemble.stack([variables, random_variables(variables, seed=3)])
    plain2 = jax.jit(control.predictor_fn(model, 2, shared=False))(stacked, *window)
    shared2 = jax.jit(control.predictor_fn(model, 2))(stacked, *window)
    for a, b in zip(shared2, plain2):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.max(jnp.abs(b))))
    # one MPPI step: the same command either way
    mppi_config = control.MPPIConfig(samples=8, horizon=F, hold=2)
    commands = []
    for predict in (control.broadcast_past(model), control.shared_past(model)):
        mppi = control.make_mppi(predict, mppi_config, VEHICLE, DT)
        u, _, _ = mppi.step(variables, mppi.init(jax.random.PRNGKey(2)), window[0], window[1], climb_reference(0.5))
        commands.append(np.asarray(u))
    # the costs agree to float rounding, which MPPI's exponential weights amplify about tenfold (how
    # the compiler orders the sums moves the fifth digit of the command, a bug moves the first)
    np.testing.assert_allclose(commands[1], commands[0], rtol=1e-4)
    toy = toy_model()  # other models fall back to the copied past
    assert not control.has_shared_past(toy)
    toy_variables = toy.init(None, None)
    np.testing.assert_array_equal(control.shared_past(toy)(toy_variables, *window)[0],
                                  control.broadcast_past(toy)(toy_variables, *window)[0])


def test_config_is_checked():
    with pytest.raises(control.ConfigError, match="samples"):
        control.MPPIConfig(samples=0)
    assert control.MPPIConfig(horizon=9, hold=2).intervals == 5
    with pytest.raises(control.ConfigError, match="noise_correlation"):
        control.MPPIConfig(noise_correlation=1.0)


def test_correlated_noise_has_unit_variance_and_the_asked_correlation():
    m = np.asarray(control.noise_filter(6, 0.8), np.float64)
    cov = m @ m.T  # covariance of the filtered sequence for white input
    np.testing.assert_allclose(np.diag(cov), 1.0, rtol=1e-5)
    np.testing.assert_allclose([cov[i, i + 1] for i in range(5)], 0.8, rtol=1e-5)
    np.testing.assert_allclose(cov[0, 3], 0.8**3, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(control.noise_filter(4, 0.0)), np.eye(4))


@pytest.mark.heavy
def test_closed_loop_experiment(tmp_path, tmp_path_factory, monkeypatch, quick_compiles):
    # the test budget's built-in flights, shared with tests/test_experiments.py's cache in one session
    monkeypatch.setenv("QUADTCN_CACHE", shared_sim_cache(tmp_path_factory))
    out = tmp_path / "cl"
    # the smallest run that still flies every controller: K = 4, 0.2 s (10 MPPI steps), P = 4, F = 6
    assert closed_loop.main(["--recipe", "test", "--out", str(out), "--no-progress", "--past", "4",
                             "--future", "6", "--seconds", "0.2", "--samples", "4", "--aggregate", "1",
                             "--controllers", "cascaded,physics,end2end_tcn,end2end_ensemble,end2end_ensemble_risk"]) == 0
    record = json.loads((out / "results.json").read_text())
    assert record["experiment"] == "closed_loop" and "provenance" in record and "dataset" in record
    assert set(record["controllers"]) == {"cascaded", "mppi_physics", "mppi_end2end_tcn", "mppi_end2end_ensemble",
                                          "mppi_end2end_ensemble_risk"}
    # one aggregation round: the flown training courses joined the training windows and the refit
    # started from round 0's model; the End2End-TCN row is the refitted one's
    rounds = record["aggregation"]
    assert [r["round"] for r in rounds] == [0, 1] and rounds[1]["flights_added"] >= 1
    assert rounds[1]["train_windows"] > rounds[0]["train_windows"] and rounds[1]["refit_steps"] > 0
    assert rounds[1]["entry"] == record["controllers"]["mppi_end2end_tcn"]
    assert (out / "models" / "end2end_tcn_round1").is_dir()
    assert json.loads((out / "models" / "end2end_ensemble" / "model" / "model.json").read_text())["members"] == 3
    # End2End-TCN is the ensemble's member 0 (one training for both); flown again from the saved run
    # with an MPPI setting overridden, it takes member 0 again and the setting reaches the record
    again = tmp_path / "again"
    assert closed_loop.main(["--recipe", "test", "--out", str(again), "--no-progress", "--past", "4", "--future", "6",
                             "--seconds", "0.2", "--samples", "4", "--controllers", "end2end_tcn",
                             "--models-from", str(out), "--mppi", "noise_std=0.05", "--mppi", "disturbance_gain=0"]) == 0
    second = json.loads((again / "results.json").read_text())
    assert second["closed_loop"]["mppi"]["noise_std"] == 0.05 and second["closed_loop"]["mppi"]["disturbance_gain"] == 0
    assert second["controllers"]["mppi_end2end_tcn"]["test_mse_velocity"] == rounds[0]["entry"]["test_mse_velocity"]
    # a table1_comparison run with --seeds 3 saves End2End-TCN as 3 members: its row flies member 0, the
    # ensemble's rows all three
    table1 = tmp_path / "t1"
    shutil.copytree(out / "models" / "end2end_ensemble", table1 / "models" / "end2end_tcn")
    third = tmp_path / "third"
    assert closed_loop.main(["--recipe", "test", "--out", str(third), "--no-progress", "--past", "4", "--future", "6",
                             "--seconds", "0.2", "--samples", "4", "--controllers", "end2end_tcn,end2end_ensemble",
                             "--models-from", str(table1)]) == 0
    rows = json.loads((third / "results.json").read_text())["controllers"]
    assert rows["mppi_end2end_tcn"]["test_mse_velocity"] == rounds[0]["entry"]["test_mse_velocity"]
    assert rows["mppi_end2end_ensemble"]["test_mse_velocity"] == record["controllers"]["mppi_end2end_ensemble"][
        "test_mse_velocity"]
    with pytest.raises(Exception, match="--mppi"):
        closed_loop.main(["--recipe", "test", "--out", str(tmp_path / "bad"), "--mppi", "samples=3"])
    for entry in record["controllers"].values():
        assert {"position_rmse_m", "max_error_m", "saturated_fraction", "crashes", "ms_per_step"} <= set(entry)
        assert entry["max_error_m"] >= entry["position_rmse_m"] >= 0 and 0 <= entry["saturated_fraction"] <= 1
        assert entry["ms_per_step"] > 0 and entry["samples"] > 1
    for name in ("mppi_physics", "mppi_end2end_tcn", "mppi_end2end_ensemble"):  # along the flown flights, per step ahead
        for key in ("prediction_mse_velocity", "test_mse_velocity"):
            mse = record["controllers"][name][key]
            assert len(mse) == record["future_steps"] and all(np.isfinite(mse)) and min(mse) >= 0
    # the baseline flies its own reference closely (it generated the training flights)
    assert record["controllers"]["cascaded"]["crashes"] == 0
    assert record["controllers"]["cascaded"]["position_rmse_m"] < 0.5
    assert (out / "closed_loop.png").stat().st_size > 0 and (out / "models" / "end2end_ensemble").is_dir()
    # docs/results.md's closed-loop table comes from this results.json
    assert report.main([str(out), "--out", str(tmp_path / "results.md")]) == 0
    text = (tmp_path / "results.md").read_text()
    assert "| controller | position RMSE (m)" in text and "| mppi_end2end_tcn |" in text and "| round |" in text
    assert record["provenance"]["command"] in text
    # the README's closed-loop block is generated from the run, between its markers
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{readme_block.LOOP_BEGIN}\nold\n{readme_block.LOOP_END}\nafter\n")
    assert report.main([str(out), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "old" not in text and text.startswith("intro\n") and text.endswith("after\n")
    assert "| mppi_end2end_ensemble_risk |" in text and "compute per control step on" in text


def test_for_predictor_takes_horizon_dt_and_vehicle_from_the_saved_model(tmp_path):
    from quadtcn import saving, train

    flights = [build_flight(60, DT, 0, "f0")]
    batch = windowing.gather(windowing.make_windows(flights, windowing.WindowSpec(P, F)), np.arange(2))
    config = models.default_config("physics", dt_s=DT)
    model = models.build("physics", config)
    norm = windowing.fit_normalization(flights)
    stacked = ensemble.stack([model.init(jax.random.PRNGKey(0), batch, norm=norm)])
    parts = dict(model_name="physics", config=config, variables=stacked, norm=norm, seeds=(0,),
                 train_config=train.TrainConfig(epochs=1), window={"past_steps": P, "future_steps": F, "dt": DT})
    predictor = saving.load(saving.save(tmp_path / "physics", parts))
    mppi, variables = control.for_predictor(predictor, samples=8)
    assert (mppi.config.horizon, mppi.config.samples) == (F, 8)
    u, state, info = run_steps(mppi, variables, climb_reference(0.0), 2)
    assert u.shape == (4,) and np.isfinite(u).all() and info.predicted.shape == (F, 6)


def test_reference_tilt_points_the_thrust_along_the_reference_acceleration():
    g, a = 9.81, 2.0
    acc = np.array([[0.0, 0.0, 0.0], [a, 0.0, 0.0], [0.0, a, 0.0], [a, 0.0, 0.0]])
    yaw = np.array([0.0, 0.0, 0.0, np.pi / 2])  # last: heading +y, so forward acceleration x is to its right
    ref = control.reference_window(np.zeros((4, 3)), np.zeros((4, 3)), yaw, acc)
    expected = np.array([[0, 0], [0, np.arctan(a / g)], [-np.arctan(a / g), 0], [np.arctan(a / g), 0]])
    np.testing.assert_allclose(np.asarray(ref.euler)[:, :2], expected, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ref.euler)[:, 2], yaw, atol=1e-7)
    flat = control.reference_window(np.zeros((4, 3)), np.zeros((4, 3)), yaw)
    assert not np.asarray(flat.euler)[:, :2].any()


def test_a_flown_course_becomes_a_flight_to_train_on():
    from quadtcn import closedloop, sim

    config = sim.SimConfig(n_flights=2, seconds=2.0)
    course = closedloop.course(config, 1, 60, 10)
    trace = closedloop.fly(config, course, 60, closedloop.cascaded_policy(config, course))
    assert not trace["crashed"] and trace["truth"].shape == (61, 12) and trace["commands"].shape == (61, 4)
    flight = closedloop.to_flight(trace, "flown", config.dt)
    np.testing.assert_array_equal(flight.states, trace["measured"])
    np.testing.assert_array_equal(flight.u, trace["commands"])
    assert len(flight) == 61 and flight.dt == config.dt
    # the same course under the cascade again: the same flight (disturbances are the course's)
    again = closedloop.fly(config, course, 60, closedloop.cascaded_policy(config, course))
    np.testing.assert_array_equal(again["measured"], trace["measured"])


def integrator_model(accel_gain) -> Model:
    """Toy: vertical acceleration accel_gain * (mean command - hover), integrated from the last velocity."""

    def init(key, batch, *, norm=None):
        return {"params": {}, "batch_stats": {}, "consts": {}}

    def apply(variables, batch, *, train=False, rng=None):
        accel = accel_gain * (jnp.mean(batch["future_commands"], axis=-1) - HOVER)
        vz = batch["last_state"][:, 11:12] + DT * jnp.cumsum(accel, axis=-1)
        zeros = jnp.zeros_like(vz)
        return jnp.stack([zeros, zeros, zeros, zeros, zeros, vz], axis=-1), {}

    return Model("integrator", None, init, apply)


def test_offset_free_estimate_removes_what_the_model_misses():
    # the plant adds an acceleration the model does not know; with the disturbance estimate MPPI
    # learns it from the measured velocities and holds the asked speed, without it drifts off
    accel_gain, bias, speed, hold = 0.5, 2.0, 0.5, 2
    config = control.MPPIConfig(samples=64, horizon=F, hold=hold, effort_weight=0.0, smoothness_weight=0.0,
                                position_weight=0.0, terminal_weight=0.0)
    model = integrator_model(accel_gain)

    def fly(gain):
        mppi = control.make_mppi(control.broadcast_past(model), dataclasses.replace(config, disturbance_gain=gain),
                                 VEHICLE, DT)
        state, (past_s, past_u) = mppi.init(jax.random.PRNGKey(0)), hover_past()
        velocity = speed
        for _ in range(150):
            past_s = past_s.at[-1, 11].set(velocity)
            u, state, _ = mppi.step({}, state, past_s, past_u, climb_reference(speed))
            velocity += hold * DT * (accel_gain * (float(np.mean(u)) - HOVER) + bias)
        return velocity, state

    velocity, state = fly(0.3)
    assert abs(velocity - speed) < 0.02 and float(state.disturbance[2]) == pytest.approx(bias, rel=0.1)
    unaware, _ = fly(0.0)
    assert abs(unaware - speed) > 3 * abs(velocity - speed)
    with pytest.raises(Exception, match="disturbance_gain"):
        control.MPPIConfig(disturbance_gain=1.5)
