"""Closed loop: the built-in truth plant flies held-out references under MPPI with each predictor.

    python -m experiments.closed_loop [--budget quick|paper|test] [--models-from RUN_DIR] [--controllers a,b]

The truth plant of the built-in flights (motor lag, drag, thrust mismatch, gusts, recording noise;
``quadtcn.sim``) flies the references of the held-out test flights (their gusts and noise too,
the attitude excitation removed: the task is tracking). MPPI (``quadtcn.control``) runs at 50 Hz
in simulated time with each predictor (commands held two 100 Hz samples); the simulator's own
cascaded controller (nominal parameters, 100 Hz) is the baseline. Per controller results.json
holds ``controllers: {name: {position_rmse_m, max_error_m, saturated_fraction, crashes,
ms_per_step}}``; figures show the first flight's trajectories and the position errors.

Models come from a ``table1_comparison`` run (``--models-from RUN_DIR``: RUN_DIR/models/<name>;
the quick budget then flies in about 5 minutes on 2 cores) or are trained here on the budget
(End2End-TCN's quick training, table1's, is most of the time; physics needs no training).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from quadtcn import cascade, control, models, physics, saving, sim, windows
from quadtcn.errors import ConfigError

from . import common, configs
from .runner import run_model

MPPI_MODELS = ("physics", "physics_sysid", "end2end_tcn", "lstm_hybrid", "motor_hybrid", "accel_error_hybrid",
               "combined_hybrid")
CONTROLLERS = ("cascaded",) + MPPI_MODELS
DEFAULT = ("cascaded", "physics", "end2end_tcn")
UNTRAINED = ("physics",)
FITTED = ("physics_sysid", "lstm_hybrid", "motor_hybrid", "accel_error_hybrid", "combined_hybrid")
CRASH_DISTANCE_M = 3.0  # a position error beyond this (or the ground, or NaN) ends the flight as a crash


@dataclasses.dataclass(frozen=True)
class LoopBudget:
    flights: int | None  # held-out flights flown (None: all)
    seconds: float  # simulated seconds per flight
    samples: int  # MPPI candidates K


LOOP_BUDGETS = {"quick": LoopBudget(2, 10.0, 128), "paper": LoopBudget(None, 60.0, 1024),
                "test": LoopBudget(1, 0.4, 8)}


# ----------------------------------------------------------------------------- the truth plant
class Flight(dict):
    """One held-out flight's reference (arrays over samples, past its end by the horizon) and disturbances."""


def flight_inputs(config: sim.SimConfig, index: int, samples: int, horizon: int) -> Flight:
    """The reference (excitation removed) and disturbances sim.simulate_traced drew for flight ``index``."""
    n = int(round(config.seconds / config.dt))
    key = jax.random.split(jax.random.PRNGKey(config.seed), config.n_flights)[index]
    k_ref, k_dist = jax.random.split(key)
    ref = dict(cascade.draw_reference(k_ref, config, n), exc_amp=jnp.zeros((2, 2)))
    dist = sim.draw_disturbances(k_dist, config, n)
    center = jnp.asarray(config.volume_center_m)
    times = config.dt * jnp.arange(samples + horizon + 1)
    pos, vel, _, yaw, _, _ = jax.vmap(lambda t: cascade.reference_at(ref, t, center))(times)
    return Flight(ref=ref, dist=dist, pos=np.asarray(pos), vel=np.asarray(vel), yaw=np.asarray(yaw), center=center)


@functools.lru_cache(maxsize=4)
def plant_program(config: sim.SimConfig):
    """(start(flight) -> (carry, measured [12]), advance(carry, u [4], k, flight) -> (carry, measured)),
    the truth plant stepped one sample interval as sim.simulate_traced steps it."""
    nominal, truth, dt = physics.vehicle_params(sim.sim_vehicle(config)), sim.truth_params(config), config.dt
    field = functools.partial(sim.truth_field, config=config)
    decay = float(np.exp(-dt / config.gust_time_constant_s))
    resolution = sim.sim_vehicle(config).command_resolution

    def start(flight):
        dist = flight["dist"]
        u0 = cascade.thrust_to_command(nominal, jnp.full(4, nominal["mass"] * nominal["g"] / 4), resolution)
        state0 = jnp.concatenate([jnp.zeros(2), jnp.asarray(flight["yaw"][0])[None], flight["pos"][0], jnp.zeros(3),
                                  flight["vel"][0]]).astype(jnp.float32)
        rotor0 = dist.battery0 * (1 + jnp.asarray(config.motor_mismatch)) * physics.motor_thrusts(truth, u0)
        zeros3 = jnp.zeros(3)
        return (state0, rotor0, zeros3, zeros3), state0 + dist.noise[0], u0

    @jax.jit
    def advance(carry, u, k, noise, gust_noise, wind_mean, battery0):
        state, rotor, g1, g2 = carry
        g1, g2 = sim.gust_step((g1, g2), gust_noise, decay)
        args = sim.plant_args(config, truth, u, wind_mean, g2, battery0, (k - 1) * dt)
        state, rotor = physics.integrate_interval(field, (state, rotor), args, dt, substeps=config.substeps)
        return (state, rotor, g1, g2), state + noise

    @jax.jit
    def cascaded(measured, ref, t_prev, integrals):
        ref_t = cascade.reference_at(ref, t_prev, jnp.asarray(config.volume_center_m))
        return cascade.control(nominal, config, measured, ref_t, integrals, dt)

    return start, advance, cascaded


def quantise(u: np.ndarray, resolution: float) -> np.ndarray:
    return np.round(u / resolution) * resolution if resolution > 0 else u


class Trace(dict):
    """What one flown flight recorded: truth positions, reference positions, commands, controller times."""


def crashed(state: np.ndarray, ref_pos: np.ndarray) -> bool:
    return (not np.isfinite(state).all()) or state[5] < 0.0 or np.linalg.norm(state[3:6] - ref_pos) > CRASH_DISTANCE_M


def fly(config: sim.SimConfig, flight: Flight, samples: int, policy) -> Trace:
    """Fly ``samples`` plant samples; policy(k, measured history, command history) -> (u [4], hold, seconds)
    is asked for a command at sample k (the state at k is the last measured) and holds it ``hold`` samples."""
    start, advance, _ = plant_program(config)
    carry, measured0, u0 = start(flight)
    dist, lo_hi = flight["dist"], sim.sim_vehicle(config).command_range
    resolution = sim.sim_vehicle(config).command_resolution
    measured, commands = [np.asarray(measured0)], [np.asarray(u0)]
    truth, times, k, crash = [np.asarray(carry[0])], [], 0, False
    while k < samples and not crash:
        u, hold, seconds = policy(k, measured, commands)
        times.append(seconds)
        u = quantise(np.clip(np.asarray(u, np.float32), *lo_hi), resolution)
        for _ in range(hold):
            k += 1
            carry, meas = advance(carry, jnp.asarray(u), k, dist.noise[k], dist.gust_input[k], dist.wind_mean,
                                  dist.battery0)
            measured.append(np.asarray(meas))
            commands.append(u)
            truth.append(np.asarray(carry[0]))
            crash = crashed(truth[-1], flight["pos"][k])
            if crash or k >= samples:
                break
    return Trace(truth=np.stack(truth), ref=flight["pos"][: len(truth)], commands=np.stack(commands),
                 measured=np.stack(measured),
                 times=np.asarray(times), crashed=crash)


def cascaded_policy(config: sim.SimConfig, flight: Flight):
    """The simulator's controller at every sample, its integrators carried in the closure."""
    _, _, step = plant_program(config)
    integrals = [(jnp.zeros(()), jnp.zeros(3))]

    def policy(k, measured, commands):
        begin = time.perf_counter()
        u, integrals[0] = step(jnp.asarray(measured[-1]), flight["ref"], k * config.dt, integrals[0])
        u = np.asarray(u)
        return u, 1, time.perf_counter() - begin

    return policy


def mppi_policy(mppi: control.MPPI, variables, flight: Flight, past: int, hover: np.ndarray, key):
    """MPPI every ``mppi.config.hold`` samples on the last ``past`` measured states and commands."""
    state = [mppi.init(key)]
    horizon, hold = mppi.config.horizon, mppi.config.hold

    def policy(k, measured, commands):
        # before take-off the vehicle sat in its first state at the hover command
        pad = max(0, past - len(measured))
        past_s = np.stack([measured[0]] * pad + measured[-past:])
        past_u = np.stack([hover] * pad + commands[-past:])
        ref = control.reference_window(flight["pos"][k + 1:k + 1 + horizon], flight["vel"][k + 1:k + 1 + horizon],
                                       flight["yaw"][k + 1:k + 1 + horizon])
        begin = time.perf_counter()
        u, state[0], _ = mppi.step(variables, state[0], jnp.asarray(past_s), jnp.asarray(past_u), ref)
        u = np.asarray(u)
        return u, hold, time.perf_counter() - begin

    return policy


def summarize(traces: list[Trace], range_: tuple[float, float]) -> dict:
    """results.json entry of one controller over its flights."""
    err = np.concatenate([np.linalg.norm(t["truth"][:, 3:6] - t["ref"], axis=1) for t in traces])
    err = np.where(np.isfinite(err), err, CRASH_DISTANCE_M)
    u = np.concatenate([t["commands"][1:] for t in traces])
    span = range_[1] - range_[0]
    saturated = (u <= range_[0] + 1e-6 * span) | (u >= range_[1] - 1e-6 * span)
    times = np.concatenate([t["times"][1:] if len(t["times"]) > 1 else t["times"] for t in traces])
    return {"position_rmse_m": float(np.sqrt(np.mean(err**2))), "max_error_m": float(np.max(err)),
            "saturated_fraction": float(np.mean(saturated)), "crashes": int(sum(t["crashed"] for t in traces)),
            "ms_per_step": float(1e3 * np.median(times)), "ms_per_step_p99": float(1e3 * np.percentile(times, 99)),
            "flights": len(traces), "samples": int(len(err))}


def prediction_error(model, variables, traces: list[Trace], past: int, future: int, hover: np.ndarray,
                     stride: int = 10) -> dict | None:
    """The predictor's velocity MSE per step ahead ([F], (m/s)^2) along the flights it flew: windows every
    ``stride`` samples, the recorded past and the commands actually sent, against the true velocity."""
    past_s, past_u, future_u, target = [], [], [], []
    for t in traces:
        n = len(t["truth"])
        for t0 in range(0, n - future, stride):
            pad = max(0, past - 1 - t0)
            past_s.append(np.concatenate([np.repeat(t["measured"][:1], pad, 0), t["measured"][max(0, t0 - past + 1):t0 + 1]]))
            past_u.append(np.concatenate([np.tile(hover, (pad, 1)), t["commands"][max(0, t0 - past + 1):t0 + 1]]))
            future_u.append(t["commands"][t0 + 1:t0 + 1 + future])
            target.append(t["truth"][t0 + 1:t0 + 1 + future, 9:12])
    if not target:
        return None
    batch = windows.make_batch(np.stack(past_s), np.stack(past_u), np.stack(future_u))
    pred = jax.jit(jax.vmap(lambda v: model.predict(v, batch)))(variables).mean(axis=0)
    mse = np.mean((np.asarray(pred)[..., 3:6] - np.stack(target)) ** 2, axis=(0, 2))
    return {"prediction_mse_velocity": mse.tolist(), "prediction_windows": len(target)}


# ----------------------------------------------------------------------------- predictors
def predictor_for(setup: common.Setup, name: str, models_from: Path | None):
    """(model, stacked variables, members) of ``name``: loaded, trained, or (physics) initialised."""
    if models_from is not None and (models_from / "models" / name).is_dir():
        loaded = saving.load(models_from / "models" / name)
        return loaded.model, loaded.variables, loaded.members
    if name in UNTRAINED:
        model = models.build(name, configs.model_config(name, setup.budget, setup.dt, setup.vehicle_for(name)))
        example = windows.gather(setup.test, np.arange(2))
        variables = model.init(jax.random.PRNGKey(setup.args.seed), example, norm=setup.norm)
        return model, jax.tree.map(lambda x: jnp.asarray(x)[None], variables), 1
    if models_from is not None:
        raise ConfigError(f"closed_loop: {models_from / 'models' / name} not found (train it with table1_comparison)")
    config, train_config = configs.for_model(name, setup)
    run_model(setup, name, config, train_config)
    loaded = saving.load(setup.out_dir / "models" / name)
    return loaded.model, loaded.variables, loaded.members


# ----------------------------------------------------------------------------- figure
def figure(traces: dict[str, list[Trace]], entries: dict, dt: float, path: Path) -> Path:
    """Top view of the first flight, position error over time, each predictor's velocity MSE along its flights."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2), constrained_layout=True)
    first = next(iter(traces.values()))[0]
    axes[0].plot(first["ref"][:, 0], first["ref"][:, 1], "k--", lw=1.5, label="reference")
    for name, flown in traces.items():
        t = flown[0]
        axes[0].plot(t["truth"][:, 3], t["truth"][:, 4], lw=1.1, label=name)
        axes[1].plot(dt * np.arange(len(t["truth"])), np.linalg.norm(t["truth"][:, 3:6] - t["ref"], axis=1),
                     lw=1.1, label=name)
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title="first held-out flight, top view")
    axes[1].set(xlabel="time (s)", ylabel="position error (m)", yscale="log", title="tracking error", ylim=(1e-3, None))
    for name, entry in entries.items():
        mse = entry.get("prediction_mse_velocity")
        if mse:
            axes[2].plot(dt * np.arange(1, len(mse) + 1), mse, lw=1.1, label=name)
    axes[2].set(xlabel="time ahead (s)", ylabel="velocity MSE (m/s)$^2$", yscale="log",
                title="prediction error along the flown flights")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def table(entries: dict) -> str:
    lines = ["| controller | position RMSE (m) | max error (m) | saturated | crashes | ms per step |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, e in entries.items():
        lines.append(f"| {name} | {e['position_rmse_m']:.3f} | {e['max_error_m']:.3f} | "
                     f"{e['saturated_fraction']:.3f} | {e['crashes']} | {e['ms_per_step']:.2f} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main
def main(argv=None) -> int:
    p = common.parser("closed_loop", __doc__)
    p.add_argument("--controllers", help=f"comma-separated subset of: {', '.join(CONTROLLERS)} "
                   f"(default {','.join(DEFAULT)}); MPPI ones are named mppi_<model> in results.json")
    p.add_argument("--models-from", metavar="RUN_DIR", help="a table1_comparison output folder: use its RUN_DIR/models/<name>")
    p.add_argument("--samples", type=int, help="MPPI candidates K (default by budget: quick 128, paper 1024, test 8)")
    p.add_argument("--seconds", type=float, help="simulated seconds per flight (default by budget: quick 10, paper 60)")
    p.add_argument("--flights", type=int, help="held-out flights flown (default by budget: quick 2, paper all)")
    args = p.parse_args(argv)
    if args.data:
        raise ConfigError("closed_loop: the truth plant is the built-in simulator; train on it (drop --data)")
    names = common.parse_models(args.controllers, CONTROLLERS) if args.controllers else DEFAULT
    loop = LOOP_BUDGETS[args.budget]
    loop = dataclasses.replace(loop, **{k: v for k, v in (("samples", args.samples), ("seconds", args.seconds),
                                                            ("flights", args.flights)) if v is not None})
    models_from = Path(args.models_from) if args.models_from else None
    # only models trained here from the fitted vehicle need the least-squares fit
    setup = common.prepare(args, "closed_loop", fit_vehicle=models_from is None and bool(set(names) & set(FITTED)))
    config = setup.sim_config
    test = [int(n.split("_")[1]) for n in setup.split.test][: loop.flights]
    samples = min(int(round(loop.seconds / setup.dt)), int(round(config.seconds / config.dt)) - 1)
    spec, vehicle = setup.spec, sim.sim_vehicle(config)
    flights = [flight_inputs(config, i, samples, spec.future_steps) for i in test]
    hold = max(1, int(round(0.02 / setup.dt)))
    mppi_config = control.MPPIConfig(samples=loop.samples, horizon=spec.future_steps, hold=hold)
    hover = np.full(4, control.command_bounds(vehicle)[2], np.float32)
    traces, entries = {}, {}
    for name in names:
        if name == "cascaded":
            flown = [fly(config, f, samples, cascaded_policy(config, f)) for f in flights]
            label = "cascaded"
        else:
            model, variables, members = predictor_for(setup, name, models_from)
            mppi = control.make_mppi(control.predictor_fn(model, members), mppi_config, vehicle, setup.dt)
            flown = [fly(config, f, samples, mppi_policy(mppi, variables, f, spec.past_steps, hover,
                                                          jax.random.PRNGKey(args.seed + i)))
                     for i, f in enumerate(flights)]
            label = f"mppi_{name}"
        traces[label], entries[label] = flown, summarize(flown, vehicle.command_range)
        if name != "cascaded":
            entries[label].update(prediction_error(model, variables, flown, spec.past_steps, spec.future_steps, hover) or {})
        mse = entries[label].get("prediction_mse_velocity")
        print(f"{label}: position RMSE {entries[label]['position_rmse_m']:.3f} m, {entries[label]['crashes']} crashes, "
              f"{entries[label]['ms_per_step']:.1f} ms per control step"
              + (f"; its velocity MSE {mse[-1]:.4g} (m/s)^2 at {spec.future_steps * setup.dt:.2f} s along its flights" if mse else ""))
    record = common.results_record(setup, "closed_loop", {})
    del record["models"]
    record["controllers"] = entries
    record["closed_loop"] = {"flights": [f"sim_{i:02d}" for i in test], "seconds": samples * setup.dt,
                             "control_hz": 1.0 / (hold * setup.dt), "mppi": dataclasses.asdict(mppi_config),
                             "crash_distance_m": CRASH_DISTANCE_M}
    common.write_outputs(setup, record, table(entries))
    figure(traces, entries, setup.dt, setup.out_dir / "closed_loop.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
