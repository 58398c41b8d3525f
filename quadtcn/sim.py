"""Built-in synthetic flights: a closed-loop "truth" simulator that is NOT the nominal model.

The truth plant is the nominal rigid body (``quadtcn.physics``) with perturbed parameters plus
the effects real flights show and the nominal model lacks: first-order motor lag (slower down
than up), per-motor thrust mismatch, a centre-of-mass offset, battery decay and sag under load,
rotor inflow, blade flapping (rotor drag and its moment) (``quadtcn.aero``), quadratic body drag,
indoor drafts and gusts, recording noise and integer commands. A cascaded controller (position
-> attitude -> body rate) that knows only the nominal parameters flies random smooth references
inside a 5 x 5 x 5 m volume. The defaults are the Pelican class's; ``CLASSES`` holds others.

All flights come from one jit-compiled program: vmap over flights, lax.scan over samples.
Recorded command u_k is exactly what drove the plant from sample k-1 to sample k.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import aero, cascade, fileio, physics, vehicles
from .errors import ConfigError, DivergenceError
from .data.flight import Flight

# Bump when the generated data would change for the same config (invalidates caches).
# sim-3: the truth aerodynamics of quadtcn.aero (inflow, flapping moments, spin-down lag, battery sag).
GENERATOR_VERSION = "sim-3"


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Everything that shapes the synthetic dataset; magnitudes in SI units unless noted."""

    n_flights: int = 54  # number of flights (the Pelican dataset has 54)
    # The nominal vehicle the controller knows and the truth plant perturbs: a preset name
    # (quadtcn.vehicles.PRESETS) or a Vehicle. The effect magnitudes below are Pelican-sized.
    vehicle: "str | vehicles.Vehicle" = "pelican"
    seconds: float = 60.0  # duration of each flight, s
    dt: float = 0.01  # sample interval, s (100 Hz, as the dataset)
    seed: int = 0  # one seed determines every flight bit for bit
    substeps: int = 2  # RK4 steps of the truth plant per sample interval
    # --- flight envelope and references
    volume_half_extent_m: float = 2.5  # flights stay in a box of this half-size around volume_center_m
    volume_center_m: tuple[float, float, float] = (0.0, 0.0, 2.5)  # box centre (z up, ground at z = 0)
    reference_max_offset_m: float = 1.8  # per-axis bound of the reference's distance from the centre
    reference_max_speed_ms: float = 3.8  # peak reference speed of the most aggressive flights
    reference_freq_rad_s: tuple[float, float] = (0.2, 2.2)  # range of the references' sinusoid frequencies
    envelope_freq_rad_s: tuple[float, float] = (0.05, 0.2)  # slow envelope: stretches of hover near the centre
    yaw_max_amplitude_rad: float = 1.5  # yaw reference swing around its random start heading
    yaw_max_rate_rad_s: float = 1.0  # bound of the yaw reference's rate
    excitation_rad: float = 0.4  # amplitude of pseudo-random roll/pitch excitation on the attitude setpoint
    excitation_freq_rad_s: tuple[float, float] = (2.0, 9.0)  # its frequency range
    # --- controller (knows only the nominal parameters)
    max_tilt_rad: float = 0.6  # roll/pitch setpoint limit
    max_rate_rad_s: float = 3.5  # roll/pitch body-rate setpoint limit
    max_yaw_rate_rad_s: float = 2.0  # yaw body-rate setpoint limit
    pos_gain: tuple[float, float, float] = (2.0, 2.0, 4.0)  # position error -> accel, 1/s^2
    vel_gain: tuple[float, float, float] = (2.5, 2.5, 4.0)  # velocity error -> accel, 1/s
    z_integral_gain: float = 1.0  # altitude integral, 1/s^3 (absorbs battery decay)
    attitude_gain: tuple[float, float, float] = (7.0, 7.0, 3.0)  # angle error -> Euler rate, 1/s
    rate_gain: tuple[float, float, float] = (18.0, 18.0, 8.0)  # rate error -> angular accel, 1/s
    rate_integral_gain: tuple[float, float, float] = (20.0, 20.0, 5.0)  # rate integral, 1/s^2 (absorbs CoM torque)
    # --- truth effects beyond the nominal model
    motor_time_constant_s: float = 0.04  # first-order lag of each rotor's thrust as it spins up (0: none)
    motor_mismatch: tuple[float, float, float, float] = (0.02, -0.015, 0.02, -0.025)  # relative thrust error per motor
    mass_error: float = 0.02  # relative error of the nominal mass
    inertia_error: tuple[float, float, float] = (0.04, -0.03, 0.05)  # relative error of the nominal inertia
    yaw_torque_error: float = 0.10  # relative error of cq_ct
    rotational_drag_error: float = 0.5  # relative error of k_r
    body_drag_kg_m: float = 0.04  # quadratic drag: force = -c |v_air| v_air
    com_offset_m: tuple[float, float, float] = (0.0012, -0.0008, 0.0)  # centre of mass in the body frame
    battery_decay_per_min: float = 0.04  # relative thrust lost per minute of flight
    battery_start_max: float = 0.02  # each flight starts with thrust scaled by 1 + U(0, this)
    # inflow, blade flapping (with the rotor drag it causes), spin-down lag, battery sag (quadtcn.aero)
    aero: aero.Aero = aero.PRESETS["pelican"]
    # Indoor air (the paper's flights are indoor, in a 5 x 5 x 5 m volume): drafts and the room's
    # recirculated downwash, estimated (no published measurement for that room).
    wind_mean_max_ms: float = 0.1  # per-flight steady horizontal wind, magnitude up to this
    gust_std_ms: float = 0.1  # std of the smooth random gust velocity (each axis, vertical halved)
    gust_time_constant_s: float = 1.5  # gust correlation time (two cascaded first-order filters)
    # --- excitation at the motor commands: smooth random offsets on the controller's commands, as a
    # sampling MPC's candidates carry, so the data holds commands the cascade alone never sends
    command_excitation: float = 0.0  # std of the offsets, fraction of the command range (0: none)
    command_excitation_time_s: float = 0.5  # their correlation time, s (a first-order filter of white noise)
    # --- recording noise (std of additive Gaussian noise on the recorded states)
    noise_euler_rad: float = 0.002
    noise_pos_m: float = 0.002
    noise_rate_rad_s: float = 0.015
    noise_vel_ms: float = 0.01


# The effects' magnitudes of SimConfig's defaults are the Pelican class's (1.6 kg, 10-inch rotors). A
# Crazyflie-class plant: its aerodynamics (quadtcn.aero), a motion-capture room like NanoBench's (about
# 1 m around the centre at up to ~1.5 m/s), Vicon-grade recording noise, and drag scaled to 27 g.
CLASSES = {
    "crazyflie": dict(vehicle="crazyflie", aero=aero.PRESETS["crazyflie"], volume_half_extent_m=1.2,
                      volume_center_m=(0.0, 0.0, 1.3), reference_max_offset_m=0.9, reference_max_speed_ms=1.6,
                      motor_time_constant_s=0.045,  # Bitcraze: a full step takes ~180 ms, about tau 45 ms
                      body_drag_kg_m=6e-4,  # 1/2 rho C_D A with C_D A ~ 1e-3 m^2
                      com_offset_m=(0.0004, -0.0003, 0.0), battery_decay_per_min=0.06,  # a 7-minute pack
                      wind_mean_max_ms=0.05, gust_std_ms=0.05, noise_euler_rad=0.001, noise_pos_m=0.0005,
                      # white noise of std s puts ~118 s (1/s^2) of one-step residual above 15 Hz at 100 Hz;
                      # NanoBench's residual there is 2.6 rad/s^2 and 0.15 m/s^2 (docs/results.md)
                      noise_rate_rad_s=0.019, noise_vel_ms=0.001),
}


def class_config(vehicle: str, **changes) -> "SimConfig":
    """The SimConfig of a vehicle class: "pelican" (the defaults) or a name of ``CLASSES``, with ``changes``."""
    if vehicle != "pelican" and vehicle not in CLASSES:
        raise ConfigError(f"no built-in plant for vehicle {vehicle!r} (choose from pelican, {', '.join(CLASSES)})")
    return dataclasses.replace(SimConfig(), **{**CLASSES.get(vehicle, {}), **changes})


class PlantTrace(NamedTuple):
    """What the truth plant hides from the recording, per sample ([N, ...] one flight, [n, N, ...] all)."""

    rotor_thrust: jax.Array  # [N, 4] rotor thrusts (motor-lag states), N
    gust1: jax.Array  # [N, 3] first gust filter state, m/s
    gust2: jax.Array  # [N, 3] second gust filter state (the gust is sqrt(2) * gust2), m/s
    wind_mean: jax.Array  # [3] steady wind, m/s
    battery0: jax.Array  # [] thrust scale at take-off

    def flight(self, index: int) -> "PlantTrace":
        """One flight's trace from the all-flights one (leading flight axis)."""
        return PlantTrace(*(np.asarray(a)[index] for a in self))


class SimResult(NamedTuple):
    """flights: what a user records (noisy states); truth: noise-free states, same u; plant: hidden states."""

    flights: list[Flight]
    truth: list[Flight]
    plant: PlantTrace  # numpy arrays with a leading flight axis


# ----------------------------------------------------------------------------- truth plant
def sim_vehicle(config: SimConfig) -> vehicles.Vehicle:
    """The nominal vehicle of a simulation."""
    return vehicles.resolve(config.vehicle)


def truth_params(config: SimConfig) -> dict:
    """The truth vehicle: nominal parameters perturbed by the config's errors."""
    p = physics.vehicle_params(sim_vehicle(config))
    return dict(
        p,
        mass=p["mass"] * (1 + config.mass_error),
        inertia=p["inertia"] * (1 + jnp.asarray(config.inertia_error)),
        cq_ct=p["cq_ct"] * (1 + config.yaw_torque_error),
        k_r=p["k_r"] * (1 + config.rotational_drag_error),
    )


def truth_field(t, y, args, config: SimConfig):
    """Truth plant vector field over (state [12], rotors' still-air thrusts [4]); args constant per sample.

    The rotor state is each rotor's thrust in still air at its current speed; the motors lag
    towards the commanded one (``aero.motor_rate``), and the thrust the rotor gives is that at its
    hub's inflow (``aero.inflow_thrust``), tilted by blade flapping (``aero.flapping_wrench``).
    """
    del t
    state, rotor = y
    params, u, wind, battery = args
    fx = config.aero
    hover = params["mass"] * params["g"]
    rot = physics.rotation_matrix(state[0:3])
    omega, air = state[6:9], state[9:12] - wind
    geometry = aero.rotor_geometry(params)
    hubs = aero.hub_velocities(rot.T @ air, omega, geometry)
    thrust = aero.inflow_thrust(rotor, hubs[:, 2], jnp.linalg.norm(hubs[:, :2], axis=1), fx, hover / 4)
    steady = (battery * aero.sag_scale(jnp.sum(thrust), hover, fx) * (1 + jnp.asarray(config.motor_mismatch))
              * physics.motor_thrusts(params, u))
    if config.motor_time_constant_s > 0:
        d_rotor = aero.motor_rate(steady, rotor, config.motor_time_constant_s, fx.spin_down_time_constant_s)
    else:  # no lag: rotors reach their steady thrust at once
        thrust, d_rotor = steady, jnp.zeros_like(steady)
    flap_force, flap_moment = aero.flapping_wrench(thrust, hubs, geometry, fx)
    thrust_total = jnp.sum(thrust)
    r = jnp.asarray(config.com_offset_m)
    # Thrust acts at the rotor plane centre; about the CoM it adds -r x (0, 0, T).
    torque = (physics.mixer(params)[1:] @ thrust + jnp.stack([-r[1], r[0], 0.0]) * thrust_total + flap_moment)
    deriv = physics.rigid_body_derivative(state, thrust_total, torque, params)
    body_drag = -config.body_drag_kg_m / params["mass"] * jnp.sqrt(jnp.sum(air * air) + 1e-12) * air
    # The nominal linear drag acts on ground speed; in truth it acts on airspeed.
    extra = rot @ flap_force / params["mass"] + body_drag + params["k_t"] * wind
    return deriv.at[9:12].add(extra), d_rotor


# ----------------------------------------------------------------------------- one flight
class Disturbances(NamedTuple):
    """One flight's random disturbances."""

    noise: jax.Array  # [N, 12] recording noise
    gust_input: jax.Array  # [N, 3] white noise driving the gust filters, m/s
    wind_mean: jax.Array  # [3] steady horizontal wind, m/s
    battery0: jax.Array  # [] thrust scale at take-off


def draw_disturbances(key: jax.Array, config: SimConfig, n: int) -> Disturbances:
    """Recording noise, gust input, steady wind and battery state of one flight."""
    k_noise, k_gust, k_wind, k_batt = jax.random.split(key, 4)
    noise_std = jnp.repeat(
        jnp.array([config.noise_euler_rad, config.noise_pos_m, config.noise_rate_rad_s, config.noise_vel_ms]), 3
    )
    wind_dir = jax.random.uniform(k_wind, (2,), maxval=jnp.array([2 * jnp.pi, 1.0]))
    return Disturbances(
        noise=jax.random.normal(k_noise, (n, 12)) * noise_std,
        gust_input=jax.random.normal(k_gust, (n, 3)) * jnp.array([1.0, 1.0, 0.5]) * config.gust_std_ms,
        wind_mean=config.wind_mean_max_ms * wind_dir[1] * jnp.array([jnp.cos(wind_dir[0]), jnp.sin(wind_dir[0]), 0.0]),
        battery0=1 + config.battery_start_max * jax.random.uniform(k_batt),
    )


def command_excitation(config: SimConfig, key: jax.Array, n: int):
    """(u [4], k) -> u plus flight sample k's excitation, rounded and clipped as the vehicle's
    commands are; None when ``config.command_excitation`` is 0 (the flights then stay bit for bit
    those made before the option existed: its draws come from a key of their own).

    The offsets are white noise through a first-order filter of time constant
    ``command_excitation_time_s``, scaled to ``command_excitation`` times the command range and
    independent per motor (the cascade's own commands move the four together).
    """
    if config.command_excitation == 0:
        return None
    vehicle = sim_vehicle(config)
    lo, hi = vehicle.command_range
    rho = float(np.exp(-config.dt / config.command_excitation_time_s))
    white = jax.random.normal(key, (n, 4))

    def step(x, w):
        x = rho * x + np.sqrt(1 - rho**2) * w
        return x, x

    _, offsets = jax.lax.scan(step, white[0], white[1:])
    offsets = jnp.concatenate([white[:1], offsets]) * config.command_excitation * (hi - lo)
    resolution = vehicle.command_resolution

    def excite(u, k):
        u = u + offsets[k]
        if resolution > 0:
            u = jnp.round(u / resolution) * resolution
        return jnp.clip(u, lo, hi)

    return excite


def gust_step(gust: tuple[jax.Array, jax.Array], noise, decay) -> tuple[jax.Array, jax.Array]:
    """One sample of the two cascaded first-order gust filters driven by ``noise`` [3], m/s."""
    g1 = decay * gust[0] + jnp.sqrt(1 - decay**2) * noise
    return g1, decay * gust[1] + (1 - decay) * g1


def plant_args(config: SimConfig, truth: dict, u, wind_mean, gust2, battery0, t_prev) -> tuple:
    """``truth_field``'s args for the interval starting at ``t_prev`` (s): the wind is the mean plus
    sqrt(2) * gust2 (sqrt 2 restores the std the second filter halves); thrust decays with the battery."""
    battery = battery0 * (1 - config.battery_decay_per_min * t_prev / 60.0)
    return truth, u, wind_mean + jnp.sqrt(2.0) * gust2, battery


def simulate_one(key: jax.Array, config: SimConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(noisy states [N, 12], truth states [N, 12], commands [N, 4]) of one flight.

    Sample 0 is a steady start on the reference with the hover command; then each step the
    controller reads the recorded state k-1, sends u_k, and the plant integrates k-1 -> k.
    """
    return simulate_traced(key, config)[:3]


def simulate_traced(key: jax.Array, config: SimConfig) -> tuple[jax.Array, jax.Array, jax.Array, PlantTrace]:
    """``simulate_one`` plus the plant's hidden states (``PlantTrace``)."""
    n, dt = int(round(config.seconds / config.dt)), config.dt
    nominal, truth = physics.vehicle_params(sim_vehicle(config)), truth_params(config)
    k_ref, k_dist = jax.random.split(key)
    ref = cascade.draw_reference(k_ref, config, n)
    dist = draw_disturbances(k_dist, config, n)
    center = jnp.asarray(config.volume_center_m)
    decay = jnp.exp(-dt / config.gust_time_constant_s)
    field = functools.partial(truth_field, config=config)

    excite = command_excitation(config, jax.random.fold_in(key, 1), n)

    def one_sample(carry, inputs):
        state, rotor, measured, integrals, gust = carry
        k, meas_noise, gust_noise = inputs
        t_prev = (k - 1) * dt
        u, integrals = cascade.control(nominal, config, measured, cascade.reference_at(ref, t_prev, center), integrals, dt)
        if excite is not None:
            u = excite(u, k)
        g1, g2 = gust_step(gust, gust_noise, decay)
        args = plant_args(config, truth, u, dist.wind_mean, g2, dist.battery0, t_prev)
        state, rotor = physics.integrate_interval(field, (state, rotor), args, dt, substeps=config.substeps)
        measured = state + meas_noise
        return (state, rotor, measured, integrals, (g1, g2)), (measured, state, u, (rotor, g1, g2))

    pos0, vel0, _, yaw0, _, _ = cascade.reference_at(ref, 0.0, center)
    u0 = cascade.thrust_to_command(nominal, jnp.full(4, nominal["mass"] * nominal["g"] / 4), sim_vehicle(config).command_resolution)
    state0 = jnp.concatenate([jnp.zeros(2), yaw0[None], pos0, jnp.zeros(3), vel0])
    rotor0 = dist.battery0 * (1 + jnp.asarray(config.motor_mismatch)) * physics.motor_thrusts(truth, u0)
    zeros3 = jnp.zeros(3)
    carry0 = (state0, rotor0, state0 + dist.noise[0], (jnp.zeros(()), zeros3), (zeros3, zeros3))
    inputs = (jnp.arange(1, n), dist.noise[1:], dist.gust_input[1:])
    _, (noisy, clean, commands, hidden) = jax.lax.scan(one_sample, carry0, inputs)
    first = lambda x0, xs: jnp.concatenate([x0[None], xs])  # noqa: E731
    trace = PlantTrace(first(rotor0, hidden[0]), first(zeros3, hidden[1]), first(zeros3, hidden[2]),
                       dist.wind_mean, dist.battery0)
    return first(state0 + dist.noise[0], noisy), first(state0, clean), first(u0, commands), trace


def check_config(config: SimConfig) -> None:
    """Raise ConfigError for settings the simulator cannot run."""
    if config.n_flights < 1:
        raise ConfigError(f"SimConfig.n_flights must be >= 1, got {config.n_flights}")
    if not config.dt > 0 or config.seconds < 2 * config.dt:
        raise ConfigError(f"SimConfig: need dt > 0 and seconds >= 2 dt, got dt={config.dt}, seconds={config.seconds}")
    if not isinstance(config.substeps, int) or config.substeps < 1:
        raise ConfigError(f"SimConfig.substeps must be a positive integer, got {config.substeps!r}")
    if not 0 <= config.command_excitation < 1 or not config.command_excitation_time_s > 0:
        raise ConfigError(f"SimConfig: need 0 <= command_excitation < 1 and command_excitation_time_s > 0, got "
                          f"{config.command_excitation} and {config.command_excitation_time_s}")
    if config.motor_time_constant_s < 0 or not config.gust_time_constant_s > 0:
        raise ConfigError(
            f"SimConfig: need motor_time_constant_s >= 0 and gust_time_constant_s > 0, got "
            f"{config.motor_time_constant_s} and {config.gust_time_constant_s}"
        )


@functools.lru_cache(maxsize=8)
def compiled_simulator(config: SimConfig):
    """The jitted, flight-vmapped simulator for a config (seed ignored: keys are its input)."""
    return jax.jit(jax.vmap(lambda key: simulate_traced(key, config)))


def generate_arrays(config: SimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, PlantTrace]:
    """(noisy [n, N, 12], truth [n, N, 12], u [n, N, 4], plant) float64 arrays for all flights, one program."""
    check_config(config)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.n_flights)
    noisy, clean, commands, plant = compiled_simulator(dataclasses.replace(config, seed=0))(keys)
    found = physics.first_divergence(np.asarray(clean))
    if found is not None:
        raise DivergenceError(
            f"simulator (seed {config.seed}): flight sim_{found[0]:02d} diverged at sample {found[1]} "
            f"(t = {found[1] * config.dt:.2f} s); check the effect magnitudes and substeps"
        )
    as64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    return as64(noisy), as64(clean), as64(commands), PlantTrace(*map(as64, plant))


def to_flights(states: np.ndarray, commands: np.ndarray, dt: float) -> list[Flight]:
    """Flights 'sim_00'.. from [n, N, 12] states and [n, N, 4] commands."""
    t = dt * np.arange(states.shape[1], dtype=np.float64)
    return [
        Flight(
            name=f"sim_{i:02d}",
            t=t.copy(),
            euler=s[:, 0:3].copy(),
            pos=s[:, 3:6].copy(),
            body_rate=s[:, 6:9].copy(),
            vel=s[:, 9:12].copy(),
            u=u.copy(),
            dt=float(dt),
        )
        for i, (s, u) in enumerate(zip(states, commands))
    ]


def simulate_flights(config: SimConfig = SimConfig()) -> SimResult:
    """Generate the synthetic dataset (no cache): noisy flights, their noise-free truth, hidden states."""
    return _result(config, *generate_arrays(config))


def _result(config: SimConfig, noisy, clean, commands, plant: PlantTrace) -> SimResult:
    return SimResult(to_flights(noisy, commands, config.dt), to_flights(clean, commands, config.dt), plant)


# ----------------------------------------------------------------------------- cache
def config_key(config: SimConfig) -> str:
    """Short hash of the config and the generator version: the cache file's identity."""
    text = json.dumps(dataclasses.asdict(config), sort_keys=True) + GENERATOR_VERSION
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def default_cache_dir() -> Path:
    """$QUADTCN_CACHE, else ~/.cache/quadtcn."""
    return Path(os.environ.get("QUADTCN_CACHE") or Path.home() / ".cache" / "quadtcn")


def builtin_flights(config: SimConfig = SimConfig(), *, cache_dir: str | os.PathLike | None = None) -> SimResult:
    """The synthetic dataset, generated once per config and then loaded from an npz cache."""
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = directory / f"sim_{config_key(config)}.npz"
    try:
        with np.load(path) as data:
            arrays = (data["noisy"], data["truth"], data["u"], PlantTrace(*(data[f] for f in PlantTrace._fields)))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):  # absent or unreadable: regenerate
        arrays = generate_arrays(config)
        write_cache(path, noisy=arrays[0], truth=arrays[1], u=arrays[2], **arrays[3]._asdict())
    return _result(config, *arrays)


def write_cache(path: Path, **arrays: np.ndarray) -> None:
    """Write an npz atomically (temp file in the same folder, then os.replace)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write(path, lambda handle: np.savez(handle, **arrays))
