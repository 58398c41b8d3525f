"""Fly the built-in truth plant in closed loop: the cascaded controller or MPC with any predictor.

A ``Course`` is one built-in flight's reference (its attitude excitation removed: the task is
tracking) with that flight's disturbances (gusts, wind, battery, recording noise); ``fly`` steps
the truth plant (``quadtcn.sim``: motor lag, drag, thrust mismatch ...) one sample interval at a
time under a policy and records a ``Trace``: truth and measured states, the commands sent and
the controller's compute time per call. ``to_flight`` turns a trace into a ``Flight`` to train
on (data aggregation: the model learns where its own controller flies). ``summarize`` and
``prediction_error`` score traces: position error against the reference, and a predictor's
error along the flights it flew.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import cascade, control, physics, sim
from .data import windowing
from .data.flight import Flight

CRASH_DISTANCE_M = 3.0  # a position error beyond this (or the ground, or NaN) ends the flight as a crash


class Course(dict):
    """One held-out flight's reference (arrays over samples, past its end by the horizon) and disturbances."""


def course(config: sim.SimConfig, index: int, samples: int, horizon: int) -> Course:
    """The reference (excitation removed) and disturbances sim.simulate_traced drew for flight ``index``."""
    n = int(round(config.seconds / config.dt))
    key = jax.random.split(jax.random.PRNGKey(config.seed), config.n_flights)[index]
    k_ref, k_dist = jax.random.split(key)
    ref = dict(cascade.draw_reference(k_ref, config, n), exc_amp=jnp.zeros((2, 2)))
    dist = sim.draw_disturbances(k_dist, config, n)
    center = jnp.asarray(config.volume_center_m)
    times = config.dt * jnp.arange(samples + horizon + 1)
    pos, vel, acc, yaw, _, _ = jax.vmap(lambda t: cascade.reference_at(ref, t, center))(times)
    return Course(ref=ref, dist=dist, pos=np.asarray(pos), vel=np.asarray(vel), acc=np.asarray(acc), yaw=np.asarray(yaw),
                  center=center)


@functools.lru_cache(maxsize=4)
def plant_program(config: sim.SimConfig):
    """(start(course) -> (carry, measured [12]), advance(carry, u [4], k, flight) -> (carry, measured)),
    the truth plant stepped one sample interval as sim.simulate_traced steps it."""
    nominal, truth, dt = physics.vehicle_params(sim.sim_vehicle(config)), sim.truth_params(config), config.dt
    field = functools.partial(sim.truth_field, config=config)
    decay = float(np.exp(-dt / config.gust_time_constant_s))
    resolution = sim.sim_vehicle(config).command_resolution

    def start(course):
        dist = course["dist"]
        u0 = cascade.thrust_to_command(nominal, jnp.full(4, nominal["mass"] * nominal["g"] / 4), resolution)
        state0 = jnp.concatenate([jnp.zeros(2), jnp.asarray(course["yaw"][0])[None], course["pos"][0], jnp.zeros(3),
                                  course["vel"][0]]).astype(jnp.float32)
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
    """What one flown course recorded (arrays over samples): truth [N, 12] and measured [N, 12]
    states, ref [N, 3] reference positions, commands [N, 4] (command k drove sample k-1 to k),
    times [calls] controller seconds per call, crashed (bool)."""


def crashed(state: np.ndarray, ref_pos: np.ndarray) -> bool:
    return (not np.isfinite(state).all()) or state[5] < 0.0 or np.linalg.norm(state[3:6] - ref_pos) > CRASH_DISTANCE_M


def fly(config: sim.SimConfig, course: Course, samples: int, policy) -> Trace:
    """Fly ``samples`` plant samples; policy(k, measured history, command history) -> (u [4], hold, seconds)
    is asked for a command at sample k (the state at k is the last measured) and holds it ``hold`` samples."""
    start, advance, _ = plant_program(config)
    carry, measured0, u0 = start(course)
    dist, lo_hi = course["dist"], sim.sim_vehicle(config).command_range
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
            crash = crashed(truth[-1], course["pos"][k])
            if crash or k >= samples:
                break
    return Trace(truth=np.stack(truth), ref=course["pos"][: len(truth)], commands=np.stack(commands),
                 measured=np.stack(measured),
                 times=np.asarray(times), crashed=crash)


def cascaded_policy(config: sim.SimConfig, course: Course):
    """The simulator's controller at every sample, its integrators carried in the closure."""
    _, _, step = plant_program(config)
    integrals = [(jnp.zeros(()), jnp.zeros(3))]

    def policy(k, measured, commands):
        begin = time.perf_counter()
        u, integrals[0] = step(jnp.asarray(measured[-1]), course["ref"], k * config.dt, integrals[0])
        u = np.asarray(u)
        return u, 1, time.perf_counter() - begin

    return policy


def mppi_policy(mppi: control.MPPI, variables, course: Course, past: int, hover: np.ndarray, key):
    """MPPI every ``mppi.config.hold`` samples on the last ``past`` measured states and commands."""
    state = [mppi.init(key)]
    horizon, hold = mppi.config.horizon, mppi.config.hold

    def policy(k, measured, commands):
        # before take-off the vehicle sat in its first state at the hover command
        pad = max(0, past - len(measured))
        past_s = np.stack([measured[0]] * pad + measured[-past:])
        past_u = np.stack([hover] * pad + commands[-past:])
        ahead = slice(k + 1, k + 1 + horizon)
        ref = control.reference_window(course["pos"][ahead], course["vel"][ahead], course["yaw"][ahead],
                                       course["acc"][ahead])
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
    batch = windowing.make_batch(np.stack(past_s), np.stack(past_u), np.stack(future_u))
    pred = jax.jit(jax.vmap(lambda v: model.predict(v, batch)))(variables).mean(axis=0)
    mse = np.mean((np.asarray(pred)[..., 3:6] - np.stack(target)) ** 2, axis=(0, 2))
    return {"prediction_mse_velocity": mse.tolist(), "prediction_windows": len(target)}




def to_flight(trace: Trace, name: str, dt: float) -> Flight:
    """The flight a trace recorded, as a user would log it: measured states and the commands sent."""
    m = np.asarray(trace["measured"], np.float32)
    return Flight(name=name, t=dt * np.arange(len(m)), euler=m[:, 0:3], pos=m[:, 3:6], body_rate=m[:, 6:9],
                  vel=m[:, 9:12], u=np.asarray(trace["commands"], np.float32), dt=dt)
