"""The built-in flights' reference trajectories and the cascaded controller that flies them.

A flight's reference is three sinusoids per axis under a slow envelope, inside the simulator's
volume; the controller (position -> attitude -> body rate, with integrators) knows only the
nominal vehicle. ``config`` is a ``quadtcn.sim.SimConfig`` (its reference and gain fields);
``params`` are ``physics.vehicle_params`` of the nominal vehicle. Pure JAX, traceable: the
simulator scans it over samples and ``experiments.closed_loop`` uses it as the baseline.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import physics, vehicles


# ----------------------------------------------------------------------------- references
def draw_reference(key: jax.Array, config, n_samples: int) -> dict[str, jax.Array]:
    """Random coefficients of one flight's smooth reference (3 sinusoids per axis, slow envelope).

    A per-flight aggressiveness in [0.25, 1] (skewed towards gentle flights) scales the reference so
    its peak speed over the flight is aggressiveness * reference_max_speed_ms, never leaving the
    position bound; the yaw swing and the attitude excitation scale with it too.
    """
    keys = jax.random.split(key, 11)
    lo, hi = config.reference_freq_rad_s
    aggressiveness = 0.25 + 0.75 * jax.random.uniform(keys[0]) ** 1.5
    amp = jax.random.uniform(keys[2], (3, 3), minval=0.1, maxval=1.0)
    yaw_freq = jax.random.uniform(keys[3], (2,), minval=0.1, maxval=1.0)
    yaw_amp = jax.random.uniform(keys[4], (2,), minval=0.2, maxval=1.0)
    yaw_amp = yaw_amp * config.yaw_max_amplitude_rad * aggressiveness / yaw_amp.sum()
    elo, ehi = config.excitation_freq_rad_s
    exc_amp = config.excitation_rad * aggressiveness * jax.random.uniform(keys[6], (2, 2), minval=0.25, maxval=0.5)
    ref = {
        "freq": jax.random.uniform(keys[1], (3, 3), minval=lo, maxval=hi),
        "amp": amp * config.reference_max_offset_m / amp.sum(axis=1, keepdims=True),
        "phase": jax.random.uniform(keys[7], (3, 3), maxval=2 * jnp.pi),
        "env_freq": jax.random.uniform(keys[8], (), minval=config.envelope_freq_rad_s[0], maxval=config.envelope_freq_rad_s[1]),
        "env_phase": jax.random.uniform(keys[9], (), maxval=2 * jnp.pi),
        "yaw0": jax.random.uniform(keys[10], (), minval=-0.5, maxval=0.5),
        "yaw_freq": yaw_freq,
        "yaw_amp": yaw_amp * jnp.minimum(1.0, config.yaw_max_rate_rad_s / jnp.sum(yaw_amp * yaw_freq)),
        "exc_freq": jax.random.uniform(keys[5], (2, 2), minval=elo, maxval=ehi),
        "exc_amp": exc_amp,
    }
    # Position and velocity are linear in the amplitudes: rescale to the wanted peak speed.
    times = config.dt * jnp.arange(n_samples)
    vel = jax.vmap(lambda t: reference_at(ref, t, jnp.zeros(3))[1])(times)
    peak = jnp.max(jnp.linalg.norm(vel, axis=-1))
    ref["amp"] = ref["amp"] * jnp.minimum(1.0, aggressiveness * config.reference_max_speed_ms / peak)
    return ref


def reference_at(ref: dict, t: jax.Array, center: jax.Array) -> tuple[jax.Array, ...]:
    """(pos [3], vel [3], acc [3], yaw, yaw_rate, tilt excitation [2]) of the reference at time t."""
    arg = ref["freq"] * t + ref["phase"]
    s = jnp.sum(ref["amp"] * jnp.sin(arg), axis=1)
    ds = jnp.sum(ref["amp"] * ref["freq"] * jnp.cos(arg), axis=1)
    dds = -jnp.sum(ref["amp"] * ref["freq"] ** 2 * jnp.sin(arg), axis=1)
    w, env_arg = ref["env_freq"], ref["env_freq"] * t + ref["env_phase"]
    # Envelope e = (1 - cos)/2 in [0, 1]: the reference breathes between hover at the centre and full swing.
    e, de, dde = 0.5 * (1 - jnp.cos(env_arg)), 0.5 * w * jnp.sin(env_arg), 0.5 * w * w * jnp.cos(env_arg)
    pos = center + e * s
    vel = de * s + e * ds
    acc = dde * s + 2 * de * ds + e * dds
    yaw_arg = ref["yaw_freq"] * t
    yaw = ref["yaw0"] + jnp.sum(ref["yaw_amp"] * jnp.sin(yaw_arg))
    yaw_rate = jnp.sum(ref["yaw_amp"] * ref["yaw_freq"] * jnp.cos(yaw_arg))
    excitation = jnp.sum(ref["exc_amp"] * jnp.sin(ref["exc_freq"] * t), axis=1)
    return pos, vel, acc, yaw, yaw_rate, excitation


# ----------------------------------------------------------------------------- controller
def wrap_angle(angle: jax.Array) -> jax.Array:
    """Angle wrapped to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def thrust_to_command(params: dict, thrust: jax.Array, resolution: float = 1.0) -> jax.Array:
    """[4] commands in range whose nominal thrust is closest to thrust [4] (N), rounded to ``resolution``."""
    a, b, c = params["thrust_quad"], params["thrust_lin"], params["thrust_const"]
    root = jnp.sqrt(jnp.maximum(b * b - 4 * a * (c - thrust), 0.0))
    u = jnp.where(jnp.abs(a) > 1e-30, (-b + root) / (2 * a + 1e-30), (thrust - c) / b)
    if resolution > 0:
        u = jnp.round(u / resolution) * resolution
    return jnp.clip(u, params["u_min"], params["u_max"])


def position_loop(params, config, measured, ref_t, z_int, dt):
    """(total thrust N, desired specific force [3] world, new z integral) from the position error."""
    euler, pos, vel = measured[0:3], measured[3:6], measured[9:12]
    ref_pos, ref_vel, ref_acc = ref_t[0:3]
    pos_err = ref_pos - pos
    z_int = jnp.clip(z_int + pos_err[2] * dt, -1.0, 1.0)
    acc = ref_acc + jnp.asarray(config.pos_gain) * pos_err + jnp.asarray(config.vel_gain) * (ref_vel - vel)
    f_z = jnp.maximum(acc[2] + config.z_integral_gain * z_int + params["g"], 0.3 * params["g"])
    # Clip the horizontal part so the force stays inside the tilt limit.
    limit = f_z * jnp.tan(config.max_tilt_rad)
    horizontal = acc[0:2] * jnp.minimum(1.0, limit / (jnp.linalg.norm(acc[0:2]) + 1e-9))
    force = jnp.concatenate([horizontal, f_z[None]])
    body_z = physics.rotation_matrix(euler)[:, 2]
    return params["mass"] * jnp.maximum(jnp.dot(force, body_z), 0.0), force, z_int


def attitude_loop(config, euler, force, ref_t):
    """[3] body-rate setpoint tilting the thrust along force [3], yaw to the reference, plus excitation."""
    ref_yaw, ref_yaw_rate, excitation = ref_t[3:6]
    roll_d, pitch_d = physics.thrust_tilt(force, ref_yaw)
    tilt_d = jnp.clip(jnp.stack([roll_d, pitch_d]) + excitation, -config.max_tilt_rad, config.max_tilt_rad)
    angle_err = jnp.concatenate([tilt_d - euler[0:2], wrap_angle(ref_yaw - euler[2])[None]])
    euler_rate_d = jnp.asarray(config.attitude_gain) * angle_err + jnp.array([0.0, 0.0, 1.0]) * ref_yaw_rate
    rate_limit = jnp.array([config.max_rate_rad_s, config.max_rate_rad_s, config.max_yaw_rate_rad_s])
    return jnp.clip(physics.body_rates(euler, euler_rate_d), -rate_limit, rate_limit)


def rate_loop(params, config, omega, omega_d, rate_int, dt):
    """(body torque [3] N m, new rate integral [3]): PI on the rate error plus the gyroscopic term."""
    rate_err = omega_d - omega
    rate_int = jnp.clip(rate_int + rate_err * dt, -0.5, 0.5)
    inertia = params["inertia"]
    ang_acc = jnp.asarray(config.rate_gain) * rate_err + jnp.asarray(config.rate_integral_gain) * rate_int
    torque = inertia * ang_acc + jnp.cross(omega, inertia * omega) + params["k_r"] * omega
    return torque, rate_int


def control(params, config, measured, ref_t, integrals, dt):
    """Cascaded controller: (integer commands [4], new integrals) from the measured state [12]."""
    z_int, rate_int = integrals
    thrust_total, force, z_int = position_loop(params, config, measured, ref_t, z_int, dt)
    omega_d = attitude_loop(config, measured[0:3], force, ref_t)
    torque, rate_int = rate_loop(params, config, measured[6:9], omega_d, rate_int, dt)
    thrusts = jnp.linalg.solve(physics.mixer(params), jnp.concatenate([thrust_total[None], torque]))
    return thrust_to_command(params, thrusts, vehicles.resolve(config.vehicle).command_resolution), (z_int, rate_int)
