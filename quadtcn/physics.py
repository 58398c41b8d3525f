"""Differentiable rigid-body quadrotor model (paper eqs. 2-7), integrated with diffrax.

State (12): euler (roll, pitch, yaw) 0:3, pos 3:6, body_rate 6:9, vel 9:12 (``quadtcn.data.flight``).
World z points up; gravity is -g e_z. Everything here is pure JAX: jit, vmap and grad work,
float32 by default and float64 under ``jax.enable_x64``.
"""

from __future__ import annotations

import math
import numbers
from typing import Callable, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigError, DivergenceError
from .vehicles import GRAVITY, Vehicle

Params = dict[str, jax.Array]


# ----------------------------------------------------------------------------- kinematics
def rotation_matrix(euler: jax.Array) -> jax.Array:
    """[..., 3, 3] body-to-world R = Rz(yaw) Ry(pitch) Rx(roll) from [..., 3] euler (rad)."""
    cr, cp, cy = (jnp.cos(euler[..., i]) for i in range(3))
    sr, sp, sy = (jnp.sin(euler[..., i]) for i in range(3))
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def euler_rates(euler: jax.Array, body_rate: jax.Array) -> jax.Array:
    """[..., 3] d(roll, pitch, yaw)/dt from body rates: eta_dot = W^-1 omega (paper eq. 5).

    omega = W eta_dot with W = [[1, 0, -s_theta], [0, c_phi, s_phi c_theta], [0, -s_phi, c_phi c_theta]];
    the closed-form inverse below is singular at pitch = +-90 deg (gimbal lock).
    """
    roll, pitch = euler[..., 0], euler[..., 1]
    p, q, r = body_rate[..., 0], body_rate[..., 1], body_rate[..., 2]
    sr, cr = jnp.sin(roll), jnp.cos(roll)
    cp, tp = jnp.cos(pitch), jnp.tan(pitch)
    yaw_part = sr * q + cr * r
    return jnp.stack([p + tp * yaw_part, cr * q - sr * r, yaw_part / cp], axis=-1)


def body_rates(euler: jax.Array, euler_rate: jax.Array) -> jax.Array:
    """[..., 3] body rates omega = W(phi, theta) eta_dot, the inverse of ``euler_rates``."""
    roll, pitch = euler[..., 0], euler[..., 1]
    sr, cr, sp, cp = jnp.sin(roll), jnp.cos(roll), jnp.sin(pitch), jnp.cos(pitch)
    d_roll, d_pitch, d_yaw = euler_rate[..., 0], euler_rate[..., 1], euler_rate[..., 2]
    return jnp.stack([d_roll - sp * d_yaw, cr * d_pitch + sr * cp * d_yaw, -sr * d_pitch + cr * cp * d_yaw], axis=-1)


def thrust_tilt(force: jax.Array, yaw: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(roll, pitch) [...], rad, that point the body z axis along the world force [..., 3] at
    heading yaw [...] (rad): the tilt a rigid body needs for that specific force (its flatness)."""
    cy, sy = jnp.cos(yaw), jnp.sin(yaw)
    fx, fy = cy * force[..., 0] + sy * force[..., 1], -sy * force[..., 0] + cy * force[..., 1]
    roll = jnp.arcsin(jnp.clip(-fy / jnp.linalg.norm(force, axis=-1), -1.0, 1.0))
    return roll, jnp.arctan2(fx, force[..., 2])


# ----------------------------------------------------------------------------- actuation
def vehicle_params(vehicle: Vehicle, dtype=jnp.float32) -> Params:
    """The parameter pytree the physics model and hybrids consume, from a ``Vehicle``.

    Keys (SI units): mass [], arm_length [], inertia [3] (diagonal, kg m^2),
    thrust_quad / thrust_lin / thrust_const [4] (N per u^2, u, 1; per rotor when the vehicle has
    ``rotor_thrust_coeffs``), cq_ct [] (m),
    k_t [] (1/s), k_r [] (N m s), g [] (m/s^2); geometry rotor_sin / rotor_cos / spin [4];
    the command range u_min, u_max []. Identification trains some of these; the geometry and
    range are fixed.
    """
    a, b, c = np.asarray(vehicle.rotor_thrust_coeffs or (vehicle.thrust_coeffs,) * 4, np.float64).T
    angles = np.radians(vehicle.rotor_angles_deg)
    values = {
        "mass": vehicle.mass_kg, "arm_length": vehicle.arm_length_m, "inertia": vehicle.inertia_kg_m2,
        "thrust_quad": a, "thrust_lin": b, "thrust_const": c,
        "cq_ct": vehicle.torque_per_thrust_m, "k_t": vehicle.linear_drag_per_s,
        "k_r": vehicle.rotational_drag_n_m_s, "g": GRAVITY,
        "rotor_sin": np.sin(angles), "rotor_cos": np.cos(angles), "spin": vehicle.spin,
        "u_min": vehicle.command_range[0], "u_max": vehicle.command_range[1],
        "com_x": vehicle.com_offset_m[0], "com_y": vehicle.com_offset_m[1],
    }
    return {k: jnp.asarray(v, dtype=dtype) for k, v in values.items()}


def hover_command(params: Params) -> jax.Array:
    """The equal command u on all motors whose total thrust balances m g (the vehicle's unit).

    A scalar array (traceable under jit); ``float(hover_command(p))`` for a Python number.
    """
    a = jnp.sum(params["thrust_quad"])
    b = jnp.sum(params["thrust_lin"])
    c = jnp.sum(params["thrust_const"]) - params["mass"] * params["g"]
    return (-b + jnp.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)


def motor_thrusts(params: Params, u: jax.Array) -> jax.Array:
    """[..., 4] rotor thrusts (N) from [..., 4] commands: T_i = a_i u_i^2 + b_i u_i + c_i.

    Commands are clipped to the vehicle's command range (the motor controllers saturate there)
    and the thrust to >= 0, so a learned or extrapolated command never pulls the vehicle down.
    """
    u = jnp.clip(u, params["u_min"], params["u_max"])
    thrust = params["thrust_quad"] * u * u + params["thrust_lin"] * u + params["thrust_const"]
    return jnp.maximum(thrust, 0.0)


def actuator_thrusts(params: Params, commands: jax.Array, dt: float, *, tau_s: float = 0.0,
                     delay_s: float = 0.0) -> jax.Array:
    """[..., T, 4] rotor thrusts (N) over a command sequence [..., T, 4] with motor dynamics.

    Thrust k acts over the interval that command k drives (base.py's convention). A dead time
    ``delay_s`` shifts the commands back by delay_s / dt samples (linear interpolation between
    samples, the first command held before the start); a first-order lag ``tau_s`` then filters
    the steady thrusts, starting at the first one. Neither depends on the state, so the whole
    sequence is computed before the rollout; ``tau_s`` and ``delay_s`` are static (Python floats),
    so a vehicle without motor dynamics pays nothing.
    """
    steady = motor_thrusts(params, commands)
    if delay_s > 0:
        steady = _delayed(steady, delay_s / dt)
    if tau_s <= 0:
        return steady
    alpha = math.exp(-dt / tau_s)

    def lag(state, thrust):
        state = alpha * state + (1.0 - alpha) * thrust
        return state, state

    seq = jnp.moveaxis(steady, -2, 0)
    _, out = jax.lax.scan(lag, seq[0], seq)
    return jnp.moveaxis(out, 0, -2)


def _delayed(values: jax.Array, shift: float) -> jax.Array:
    """values[..., k - shift, :] along axis -2 by linear interpolation, holding values[..., 0, :] before it."""
    whole, frac = int(math.floor(shift)), shift - math.floor(shift)
    n = values.shape[-2]
    index = np.clip(np.arange(n) - whole, 0, n - 1)
    before = np.clip(np.arange(n) - whole - 1, 0, n - 1)
    return (1.0 - frac) * values[..., index, :] + frac * values[..., before, :]


def mixer(params: Params) -> jax.Array:
    """[4, 4] map from rotor thrusts (N) to (T_total N, tau_roll, tau_pitch, tau_yaw N m).

    Rotor i sits at arm (cos, sin) of its azimuth in body x-y; about a centre of mass at
    (com_x, com_y) its roll torque is (y - com_y) times the thrust, pitch -(x - com_x), yaw
    spin_i * cq_ct. The Pelican's X layout has rotors at
    (+a, +a), (+a, -a), (-a, -a), (-a, +a), a = d / sqrt 2, rotors 1 and 3 spinning the same
    way. The paper's eq. 4 prints the roll row as (T1 - T2 + T3 - T4), which makes it minus the
    yaw row times a constant (a singular mixer: roll and yaw could not be told apart); the
    geometry the paper describes, with its pitch and yaw rows, gives (T1 - T2 - T3 + T4).
    """
    arm, k = params["arm_length"], params["cq_ct"]
    return jnp.stack([jnp.ones_like(params["spin"]), arm * params["rotor_sin"] - params["com_y"],
                      -arm * params["rotor_cos"] + params["com_x"], k * params["spin"]])


# ----------------------------------------------------------------------------- dynamics
def rigid_body_derivative(
    state: jax.Array, thrust_total: jax.Array, torque: jax.Array, params: Params
) -> jax.Array:
    """[..., 12] state derivative for total thrust [...] (N) and body torque [..., 3] (N m)."""
    euler, omega, vel = state[..., 0:3], state[..., 6:9], state[..., 9:12]
    # R f_T with f_T = (0, 0, T) body is T times R's third column (XLA drops the unused entries).
    body_z = rotation_matrix(euler)[..., :, 2]
    gravity = jnp.zeros(3, dtype=state.dtype).at[2].set(params["g"])
    d_vel = body_z * (thrust_total / params["mass"])[..., None] - gravity - params["k_t"] * vel
    inertia = params["inertia"]
    d_omega = (torque - jnp.cross(omega, inertia * omega) - params["k_r"] * omega) / inertia
    return jnp.concatenate([euler_rates(euler, omega), vel, d_omega, d_vel], axis=-1)


def state_derivative(
    state: jax.Array, thrusts: jax.Array, params: Params, accel_error: jax.Array | None = None
) -> jax.Array:
    """[12] dx/dt of the nominal model (paper eqs. 5-7) for rotor thrusts [4] (N).

    accel_error: optional [6] additive (angular accel rad/s^2 (3), linear accel m/s^2 (3)),
    the learned term of the AccelError-Hybrid. Leading batch dimensions broadcast.
    """
    wrench = jnp.einsum("ij,...j->...i", mixer(params), thrusts)
    deriv = rigid_body_derivative(state, wrench[..., 0], wrench[..., 1:4], params)
    if accel_error is None:
        return deriv
    zeros = jnp.zeros_like(accel_error[..., :3])
    return deriv + jnp.concatenate([zeros, zeros, accel_error[..., :3], accel_error[..., 3:6]], axis=-1)


def vector_field(t, y: jax.Array, args) -> jax.Array:
    """diffrax vector field; args = (params, thrusts [4], accel_error [6] or None), constant in t."""
    del t
    params, thrusts, accel_error = args
    return state_derivative(y, thrusts, params, accel_error)


# ----------------------------------------------------------------------------- integration
class FixedStepRK(diffrax.AbstractSolver):
    """An explicit Runge-Kutta method with its stages written out straight-line.

    diffrax's own ERKs evaluate stages inside a while loop, which costs ~3x the arithmetic
    when one small step sits inside ``lax.scan`` (as in a rollout); this solver unrolls them
    so XLA fuses the whole step. Fixed steps only (no error estimate); it plugs into
    ``diffrax.diffeqsolve`` like any solver.
    """

    a_lower: tuple[tuple[float, ...], ...] = eqx.field(static=True)  # rows 2.. of the Butcher matrix
    b_sol: tuple[float, ...] = eqx.field(static=True)  # weights
    c: tuple[float, ...] = eqx.field(static=True)  # nodes of stages 2..
    method_order: int = eqx.field(static=True)

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.LocalLinearInterpolation

    def order(self, terms):
        del terms
        return self.method_order

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        control = terms.contr(t0, t1)
        h = t1 - t0
        stages = [terms.vf_prod(t0, y0, args, control)]
        for c_i, a_i in zip(self.c, self.a_lower):
            y_i = _combine(y0, a_i, stages)
            stages.append(terms.vf_prod(t0 + c_i * h, y_i, args, control))
        y1 = _combine(y0, self.b_sol, stages)
        return y1, None, dict(y0=y0, y1=y1), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)


def _combine(y0, weights, stages):
    """y0 + sum_j w_j k_j over pytrees, skipping zero weights."""
    out = y0
    for w, k in zip(weights, stages):
        if w != 0.0:
            out = jax.tree.map(lambda o, kk: o + w * kk, out, k)
    return out


SOLVERS: dict[str, Callable[[], diffrax.AbstractSolver]] = {
    "euler": diffrax.Euler,
    "midpoint": lambda: FixedStepRK(a_lower=((0.5,),), b_sol=(0.0, 1.0), c=(0.5,), method_order=2),
    "heun": lambda: FixedStepRK(a_lower=((1.0,),), b_sol=(0.5, 0.5), c=(1.0,), method_order=2),
    "ralston": lambda: FixedStepRK(a_lower=((2 / 3,),), b_sol=(0.25, 0.75), c=(2 / 3,), method_order=2),
    "rk4": lambda: FixedStepRK(
        a_lower=((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), b_sol=(1 / 6, 1 / 3, 1 / 3, 1 / 6), c=(0.5, 0.5, 1.0), method_order=4
    ),
    # diffrax's adaptive-capable ERKs, here on fixed steps (slower: stages run in a loop).
    "bosh3": diffrax.Bosh3,
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
}


def get_solver(name: str) -> diffrax.AbstractSolver:
    """The diffrax solver for a name in ``SOLVERS``; ConfigError otherwise."""
    if name not in SOLVERS:
        raise ConfigError(f"unknown solver '{name}'; allowed: {', '.join(SOLVERS)}")
    return SOLVERS[name]()


def integrate_interval(field, y0, args, dt: float, *, solver: str = "rk4", substeps: int = 1):
    """y(dt) for dy/dt = field(t, y, args) from y(0) = y0 (any pytree): `substeps` fixed steps.

    One cheap ``diffeqsolve`` per sample interval: constant step dt/substeps, save at t1 only,
    max_steps = substeps, no error checking (``throw=False``: a fixed-step solve cannot fail,
    and non-finite states are reported by ``check_finite_rollout``). ``DirectAdjoint``: the solve
    supports reverse mode (``jax.grad``, ``jax.jacrev``), forward mode (``jax.jvp``, ``jax.jacfwd``)
    and second derivatives (``jax.hessian``), which MPC linearisations need; diffrax's default
    adjoint allows reverse mode only. For these few fixed steps it costs no more (measured: the
    same forward rate and gradient time at batch 256 / 4096).
    """
    if not isinstance(substeps, numbers.Integral) or substeps < 1:
        raise ConfigError(f"substeps must be a positive integer, got {substeps!r}")
    substeps = int(substeps)
    solution = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        get_solver(solver),
        0.0,
        dt,
        dt / substeps,
        y0,
        args=args,
        saveat=diffrax.SaveAt(t1=True),
        stepsize_controller=diffrax.ConstantStepSize(),
        max_steps=substeps,
        throw=False,
        adjoint=diffrax.DirectAdjoint(),
    )
    return jax.tree.map(lambda y: y[-1], solution.ys)


def step(
    params: Params,
    state: jax.Array,
    thrusts: jax.Array,
    dt: float,
    *,
    accel_error: jax.Array | None = None,
    solver: str = "rk4",
    substeps: int = 1,
) -> jax.Array:
    """[12] state one sample interval dt (s) later, thrusts [4] (N) and accel_error held constant.

    The result is kept inside ``STATE_LOW``..``STATE_HIGH`` (``guard``).
    """
    return guard(integrate_interval(vector_field, state, (params, thrusts, accel_error), dt, solver=solver,
                                    substeps=substeps))


# A diverging prediction (a wrong identified torque, an untrained hybrid) would reach the Euler
# singularity at pitch +-90 deg and then inf/NaN, which poisons a whole batch's gradient; flights
# stay far inside these bounds, so clipping there changes no sensible prediction.
STATE_HIGH = np.array([np.inf, 1.45, np.inf] + [np.inf] * 3 + [60.0] * 3 + [60.0] * 3, np.float32)
STATE_LOW = -STATE_HIGH


def guard(state: jax.Array) -> jax.Array:
    """[..., 12] state clipped to pitch +-1.45 rad, body rates +-60 rad/s, velocities +-60 m/s."""
    return jnp.clip(state, STATE_LOW, STATE_HIGH)


def rollout(
    params: Params,
    last_state: jax.Array,
    future_commands: jax.Array,
    dt: float,
    *,
    solver: str = "rk4",
    substeps: int = 1,
) -> jax.Array:
    """[F, 12] states at t0+1 .. t0+F from last_state [12] (t0) and future_commands [F, 4].

    future_commands[k] is held over the interval from t0+k to t0+k+1 (base.py's convention), its
    thrust reached at once (``rollout_thrusts`` takes ``actuator_thrusts`` for motor dynamics).
    vmap for batches; differentiable w.r.t. params and last_state.
    """
    return rollout_thrusts(params, last_state, motor_thrusts(params, future_commands), dt, solver=solver,
                           substeps=substeps)


def rollout_thrusts(params: Params, last_state: jax.Array, thrusts: jax.Array, dt: float, *,
                    solver: str = "rk4", substeps: int = 1) -> jax.Array:
    """[F, 12] states at t0+1 .. t0+F from last_state [12] and rotor thrusts [F, 4] (N) per interval."""

    def one_interval(state, thrust):
        nxt = step(params, state, thrust, dt, solver=solver, substeps=substeps)
        return nxt, nxt

    _, states = jax.lax.scan(one_interval, last_state, thrusts)
    return states


# ----------------------------------------------------------------------------- divergence
def first_divergence(states) -> tuple[int, int] | None:
    """(window, step) of the first non-finite value in [B, F, C] (or [F, C]) states, else None.

    window is the first window in batch order holding one; step its first bad step (0-based,
    i.e. the state at t0+step+1).
    """
    values = np.asarray(states)
    if values.ndim == 2:
        values = values[None]
    bad = ~np.isfinite(values).reshape(values.shape[0], values.shape[1], -1).all(axis=-1)
    if not bad.any():
        return None
    window = int(np.argmax(bad.any(axis=1)))
    return window, int(np.argmax(bad[window]))


def check_finite_rollout(states, where: str) -> None:
    """Raise DivergenceError naming window and step if [B, F, C] states hold NaN or inf."""
    found = first_divergence(states)
    if found is not None:
        window, k = found
        raise DivergenceError(f"{where}: rollout diverged at window {window}, step {k} (t0+{k + 1})")
