"""Identification of a vehicle from flight logs, from scratch: least squares, then a gradient fit.

Stage 1 (``least_squares``) needs no good guess. Differentiated velocities and body rates give
the specific force and angular acceleration of every sample; with the thrust map
T(u) = a u^2 + b u + c linear in (a, b, c):
    body z:     (R^T (dv/dt + g e_z))_z  = sum_i t_i - k_t (R^T v)_z,   t_i = T(u_i) / m
    body x, y:  (R^T (dv/dt + g e_z))_xy = -k_t (R^T v)_xy
    roll:       dp/dt = G_x sum_i sin_i t_i + e_x sum_i t_i + c_x q r - d_x p     (pitch, yaw alike)
are ordinary least squares in thrust per unit mass (a, b, c) / m, the drag k_t and the torque
gains per unit inertia G = arm m / I (yaw: C_Q/C_T m / I_zz). The motor dead time and lag are
chosen on a grid by the fit's residual. A start vehicle whose ``command_unit`` is "unknown" (the
``generic`` preset) also gets its command range from the data and its rotor order and spin from
the fit. Only these ratios are identifiable from motion: the start vehicle's mass and arm length
are kept and the inertia follows from the gains.

Stage 2 (``refine``) is the gradient fit through the diffrax rollout (``physics_sysid`` trained
on the multi-step loss with bounded log-scale parameters, ``quadtcn.models.baselines``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import NamedTuple

import numpy as np

from .data.columns import euler_to_matrix
from .errors import DataError
from .data.flight import Flight
from .vehicles import GRAVITY, Vehicle

# Candidate motor dead times (samples) and first-order lags (s) tried by stage 1.
DELAY_STEPS = tuple(range(0, 9))
LAG_TAUS_S = (0.0, 0.02, 0.04, 0.06, 0.1)
# (delay samples, lag s) at which a generic start's rotor order is chosen; the order is clear at any
# plausible motor dynamics, and choosing it once keeps the grid below to 3 fits per point.
LAYOUT_DYNAMICS = (2, 0.04)
# Every SUBSAMPLE-th sample enters the fits: neighbours at 100 Hz carry little new information.
SUBSAMPLE = 2
# Samples trimmed at each end of a flight (filter warm-up and edge effects of the derivative).
EDGE = 10
# Savitzky-Golay window (samples, odd) and order of the derivatives.
SMOOTH_WINDOW, SMOOTH_ORDER = 9, 2


class Identified(NamedTuple):
    """Stage 1's result: the vehicle and how well each equation fits (R^2 on the training flights)."""

    vehicle: Vehicle
    r2: dict[str, float]
    delay_steps: int
    tau_s: float
    samples: int


class _Signals(NamedTuple):
    """Per-sample regression data, all flights concatenated (edges trimmed)."""

    force: np.ndarray  # [N, 3] body-frame specific force + drag-free part, m/s^2
    vel_body: np.ndarray  # [N, 3] body-frame velocity, m/s
    alpha: np.ndarray  # [N, 3] angular acceleration, rad/s^2
    omega: np.ndarray  # [N, 3] body rates, rad/s
    basis: np.ndarray  # [N, 4, 3] per rotor (u^2, u, 1) after the motor dynamics


def least_squares(flights: list[Flight], start: Vehicle, dt: float) -> Identified:
    """Stage 1 on ``flights`` (training flights only), starting from ``start`` (mass, arm kept)."""
    _check_flights(flights)
    unknown = start.command_unit == "unknown"
    command_range = _observed_range(flights) if unknown else start.command_range
    static = [_static_signals(f, command_range, dt) for f in flights if len(f) > 2 * EDGE + SMOOTH_WINDOW]
    layout = (start.rotor_angles_deg, start.spin)
    if unknown:  # the motor order, from the fit at a typical small-quadrotor delay and lag
        signals = _signals(static, dt, *LAYOUT_DYNAMICS)
        thrust, _, _ = _fit_thrust(signals, command_range)
        layout = min(_layouts(start), key=lambda lay: _layout_loss(_fit_torques(signals, thrust, *lay)))
    shape = None if unknown else np.asarray(start.thrust_coeffs) / start.mass_kg
    best = None
    for delay, tau in itertools.product(DELAY_STEPS, LAG_TAUS_S):
        signals = _signals(static, dt, delay, tau)
        thrust, r2_z, scaled = _fit_thrust(signals, command_range, shape)
        torque = _fit_torques(signals, thrust, *layout)
        loss = (1 - r2_z) + torque["loss"]
        if best is None or loss < best[0]:
            best = (loss, delay, tau, thrust, torque, r2_z, len(signals.force), scaled)
    _, delay, tau, thrust, torque, r2_z, samples, scaled = best
    vehicle = _to_vehicle(start, thrust, torque, command_range, delay * dt, tau)
    if scaled:
        vehicle = dataclasses.replace(vehicle, identified=vehicle.identified + (
            f"; the free thrust map gave no more thrust at the top of the command range than at the bottom, so {start.name}'s map was scaled"))
    r2 = {"vertical": r2_z, **{f"{axis}": torque["r2"][i] for i, axis in enumerate(("roll", "pitch", "yaw"))}}
    return Identified(vehicle, r2, delay, tau, samples)


# ----------------------------------------------------------------------------- regression data
def _check_flights(flights: list[Flight]) -> None:
    if not flights:
        raise DataError("identify: no training flights")
    short = [f.name for f in flights if len(f) <= 2 * EDGE + SMOOTH_WINDOW]
    if len(short) == len(flights):
        raise DataError(f"identify: every flight is shorter than {2 * EDGE + SMOOTH_WINDOW + 1} samples "
                        f"(first: {short[0]})")


def _observed_range(flights: list[Flight]) -> tuple[float, float]:
    commands = np.concatenate([f.u for f in flights])
    lo, hi = float(commands.min()), float(commands.max())
    if not hi > lo:
        raise DataError(f"identify: every command is {lo}: nothing to identify a thrust map from")
    return lo, hi


def _signals(static: list[tuple], dt: float, delay: int, tau: float) -> _Signals:
    """Regression data of every flight for one motor delay (samples) and lag (s)."""
    parts = []
    for force, vel_body, alpha, omega, basis in static:
        basis = _actuated(basis, delay, tau, dt)
        # The derivative at sample k spans the intervals driven by u_k and u_{k+1}.
        basis = 0.5 * (basis + np.concatenate([basis[1:], basis[-1:]]))
        keep = slice(EDGE + delay, len(force) - EDGE, SUBSAMPLE)
        parts.append((force[keep], vel_body[keep], alpha[keep], omega[keep], basis[keep]))
    return _Signals(*(np.concatenate(arrays) for arrays in zip(*parts)))


def _static_signals(f: Flight, command_range, dt):
    """(specific force, body velocity, angular accel, body rates, (u^2, u, 1) basis) of one flight."""
    from scipy.signal import savgol_filter  # imported here: a second to import, and most runs never identify

    rot = euler_to_matrix(f.euler)
    dv = savgol_filter(f.vel, SMOOTH_WINDOW, SMOOTH_ORDER, deriv=1, delta=dt, axis=0)
    alpha = savgol_filter(f.body_rate, SMOOTH_WINDOW, SMOOTH_ORDER, deriv=1, delta=dt, axis=0)
    gravity = np.array([0.0, 0.0, GRAVITY])
    force = np.einsum("nji,nj->ni", rot, dv + gravity)  # R^T (dv/dt + g e_z)
    vel_body = np.einsum("nji,nj->ni", rot, f.vel)
    u = np.clip(f.u, *command_range)
    return force, vel_body, alpha, f.body_rate, np.stack([u * u, u, np.ones_like(u)], axis=-1)  # basis [N, 4, 3]


def _actuated(basis: np.ndarray, delay: int, tau: float, dt: float) -> np.ndarray:
    """The (u^2, u, 1) basis [N, 4, 3] delayed by ``delay`` samples and lag-filtered (linear in the
    basis, so the thrust map's coefficients stay linear least squares)."""
    if delay:
        basis = np.concatenate([np.repeat(basis[:1], delay, axis=0), basis[:-delay]])
    if tau <= 0:
        return basis
    alpha = math.exp(-dt / tau)
    # y_k = alpha y_{k-1} + (1 - alpha) x_k from y_0 = x_0 (a steady start, as physics.actuator_thrusts)
    from scipy.signal import lfilter

    return lfilter([1.0 - alpha], [1.0, -alpha], basis, axis=0, zi=alpha * basis[:1])[0]


# ----------------------------------------------------------------------------- fits
def _lstsq(a: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    r2 = 1.0 - float(np.mean((a @ coef - y) ** 2) / max(np.var(y), 1e-12))
    return coef, r2


def _fit_thrust(s: _Signals, command_range, shape: np.ndarray | None = None) -> tuple[np.ndarray, float, bool]:
    """(a, b, c) / m and k_t from the body-z and body-xy specific force, R^2 of the z rows, and
    whether the start's shape was scaled.

    Where the commands explain little of the vertical force (few flights, or a noisy command
    channel), the free quadratic can give no more thrust at the top of the command range than at
    the bottom, which no vehicle may (``vehicles.check_vehicle``). Given the
    start vehicle's (a, b, c) / m ``shape`` [3], the fit then keeps that shape and finds only its
    scale: one well-posed number instead of a map no motor has.
    """
    total = s.basis.sum(axis=1)  # [N, 3]
    coef, r2 = _thrust_lstsq(s, total)
    if shape is None or _rises(coef[:3], command_range):
        return coef, r2, False
    scale, r2 = _thrust_lstsq(s, total @ shape[:, None])
    return np.concatenate([scale[0] * shape, scale[1:]]), r2, True


def _thrust_lstsq(s: _Signals, thrust_columns: np.ndarray) -> tuple[np.ndarray, float]:
    """Least squares of the body-z rows (thrust columns [N, k] and drag) and body-xy rows (drag only)."""
    z_rows = np.concatenate([thrust_columns, -s.vel_body[:, 2:3]], axis=1)
    k = thrust_columns.shape[1]
    xy_rows = np.concatenate([np.zeros((2 * len(z_rows), k)), -s.vel_body[:, :2].T.reshape(-1, 1)], axis=1)
    coef, _ = _lstsq(np.concatenate([z_rows, xy_rows]), np.concatenate([s.force[:, 2], s.force[:, :2].T.reshape(-1)]))
    r2 = 1.0 - float(np.mean((z_rows @ coef - s.force[:, 2]) ** 2) / max(np.var(s.force[:, 2]), 1e-12))
    return coef, r2


def _rises(abc: np.ndarray, command_range) -> bool:
    """Whether T(u) = a u^2 + b u + c gives more thrust at the top of the command range than at the
    bottom (what ``vehicles.check_vehicle`` asks of every vehicle)."""
    lo, hi = command_range
    return abc[0] * (hi * hi - lo * lo) + abc[1] * (hi - lo) > 0


def _fit_torques(s: _Signals, thrust: np.ndarray, angles, spin) -> dict:
    """Torque gains, centre-of-mass terms, gyroscopic and drag coefficients for one rotor layout."""
    t = s.basis @ thrust[:3]  # [N, 4] thrust per unit mass of each rotor
    rad = np.radians(angles)
    total = t.sum(axis=1)
    p, q, r = s.omega.T
    lever = {"roll": t @ np.sin(rad), "pitch": -(t @ np.cos(rad)), "yaw": t @ np.asarray(spin)}
    columns = {"roll": [lever["roll"], total, q * r, -p], "pitch": [lever["pitch"], total, p * r, -q],
               "yaw": [lever["yaw"], np.ones_like(total), p * q, -r]}
    out = {"gain": [], "com": [], "drag": [], "r2": []}
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        coef, r2 = _lstsq(np.stack(columns[axis], axis=1), s.alpha[:, i])
        out["gain"].append(coef[0])
        out["com"].append(coef[1])
        out["drag"].append(coef[3])
        out["r2"].append(r2)
    out.update(angles=tuple(angles), spin=tuple(spin), loss=float(sum(1 - r for r in out["r2"])))
    return out


def _layout_loss(fit: dict) -> float:
    """A layout's torque residual; a mirrored layout fits as well with negative gains, so those lose."""
    return fit["loss"] if min(fit["gain"][:2]) > 0 else math.inf


def _layouts(start: Vehicle):
    """Every assignment of the start's rotor azimuths to rotors 1..4, with both diagonal spin
    patterns: a generic start knows the layout type, not the motor order."""
    for order in itertools.permutations(start.rotor_angles_deg):
        diagonal = np.cos(np.radians(np.subtract(order, order[0]))) < -0.5  # the rotor opposite rotor 1
        first = tuple(-1.0 if (k == 0 or diagonal[k]) else 1.0 for k in range(4))
        yield order, first
        yield order, tuple(-x for x in first)


def _to_vehicle(start: Vehicle, thrust, torque, command_range, delay_s, tau) -> Vehicle:
    """Physical parameters from the identified ratios, keeping the start's mass and arm length."""
    m, arm = start.mass_kg, start.arm_length_m
    gains, spin = list(torque["gain"]), torque["spin"]
    if gains[2] < 0:  # the data says the rotors turn the other way round
        gains[2], spin = -gains[2], tuple(-x for x in spin)
    if min(gains[0], gains[1]) <= 0:
        raise DataError(f"identify: the roll/pitch torque of rotors at {torque['angles']} deg has the wrong sign "
                        f"(gains {gains[0]:.3g}, {gains[1]:.3g}): the start vehicle's rotor order does not match "
                        f"the logs' motor order; start from a vehicle with command_unit 'unknown' to fit it")
    ixx, iyy = arm * m / gains[0], arm * m / gains[1]
    izz = start.inertia_kg_m2[2] / (0.5 * (start.inertia_kg_m2[0] + start.inertia_kg_m2[1])) * 0.5 * (ixx + iyy)
    inertia = (ixx, iyy, izz)
    drag = max(float(np.mean([d * i for d, i in zip(torque["drag"], inertia)])), 0.0)
    com = (torque["com"][1] * iyy / m, -torque["com"][0] * ixx / m)
    return dataclasses.replace(
        start, name=f"{start.name}-identified", inertia_kg_m2=inertia, rotor_angles_deg=torque["angles"], spin=spin,
        command_range=tuple(command_range), thrust_coeffs=tuple(float(c) * m for c in thrust[:3]),
        rotor_thrust_coeffs=(),
        torque_per_thrust_m=gains[2] * izz / m, linear_drag_per_s=max(float(thrust[3]), 0.0),
        rotational_drag_n_m_s=drag, com_offset_m=com, motor_delay_s=delay_s, motor_tau_s=tau,
        identified=("least squares: thrust per unit mass, torque per unit inertia, drag, centre of mass, motor "
                    f"delay and lag; mass {m:g} kg and arm {arm:g} m kept from {start.name} (not identifiable)"),
    )


# ----------------------------------------------------------------------------- stage 2
def refine(start: Vehicle, data, *, dt: float, steps: int = 300, batch_size: int = 64, learning_rate: float = 3e-3,
           seed: int = 0, out_dir=None, progress: bool = False):
    """Stage 2: ``physics_sysid`` from ``start`` trained on the multi-step L1 loss through the
    diffrax rollout; returns (vehicle, FitResult). ``data`` is a ``train.FitData``; ``progress``
    shows the training bar.

    The model keeps a thrust curve per rotor; the vehicle carries them (``rotor_thrust_coeffs``) and
    their mean (``thrust_coeffs``), so it integrates exactly as the trained model does.
    """
    from . import models, train
    from .models.common import PhysicsPrior
    from .models.baselines import PhysicsConfig

    config = PhysicsConfig(PhysicsPrior(vehicle=start, dt_s=dt))
    train_config = train.TrainConfig(steps=steps, batch_size=batch_size, learning_rate=learning_rate,
                                     schedule="cosine", loss="l1", patience=None, seed=seed)
    result = train.fit(models.build("physics_sysid", config), None, data, train_config, [seed], out_dir=out_dir,
                       progress=progress)
    return vehicle_from_variables(start, result.variables, member=0), result


def vehicle_from_variables(start: Vehicle, variables: dict, member: int | None = None) -> Vehicle:
    """The Vehicle a trained ``physics_sysid`` model holds (``member`` of stacked ensemble variables)."""
    from .models.baselines import THRUST_TERMS, identified_params

    pick = (lambda x: np.asarray(x)[member]) if member is not None else np.asarray
    params = {k: pick(v) for k, v in variables["params"]["log_scale"].items()}
    offsets = {k: pick(v) for k, v in variables["params"]["thrust_offset"].items()}
    consts = {k: {kk: pick(vv) for kk, vv in v.items()} for k, v in variables["consts"].items() if k != "norm"}
    p = {k: np.asarray(v, np.float64) for k, v in identified_params({"log_scale": params, "thrust_offset": offsets},
                                                                     consts).items()}
    return dataclasses.replace(
        start, mass_kg=float(p["mass"]), arm_length_m=float(p["arm_length"]),
        inertia_kg_m2=tuple(float(x) for x in p["inertia"]),
        thrust_coeffs=tuple(float(np.mean(p[k])) for k in THRUST_TERMS),
        rotor_thrust_coeffs=tuple(tuple(float(p[k][i]) for k in THRUST_TERMS) for i in range(4)),
        torque_per_thrust_m=float(p["cq_ct"]), linear_drag_per_s=float(p["k_t"]),
        rotational_drag_n_m_s=float(p["k_r"]),
        identified=(start.identified + "; " if start.identified else "") + "refined by the gradient fit through the "
                   "rollout (multi-step L1)",
    )
