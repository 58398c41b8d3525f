"""Vehicle descriptions: what the physics model knows about a quadrotor, and the presets.

A ``Vehicle`` is a frozen dataclass that round-trips through a TOML file (``read_vehicle`` /
``write_vehicle``) and becomes the physics parameter pytree with ``physics_params``. Per rotor i
the steady thrust is T_i = a u_i^2 + b u_i + c (N) for a command u_i in the vehicle's own unit
and range, and its reaction torque about body z is spin_i * torque_per_thrust * T_i (N m).

From motion alone only ratios are identifiable: thrust per unit mass (T(u) / m) and torque per
unit inertia (arm * m / I_xx ...); ``identifiable`` returns those, and ``quadtcn.identify``
fits them, keeping the start vehicle's mass and arm length.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from . import fileio
from .errors import ConfigError

GRAVITY = 9.81  # m/s^2, standard gravity (rounded).
# What a command number means; the thrust map's coefficients are per unit of it.
COMMAND_UNITS = {
    "asctec_0_200": "AscTec LL-processor motor command, 0..200",
    "pwm_us": "PWM pulse width, microseconds (ESC input, typically 1000..2000)",
    "pwm_16bit": "PWM duty cycle as a 16-bit number, 0..65535 (Crazyflie)",
    "normalized": "normalised command, 0..1",
    "rotor_rad_s": "rotor speed, rad/s",
    "unknown": "unknown: identification takes the range from the training commands",
}
FIELDS_DOC = {
    "name": "preset or file name",
    "mass_kg": "take-off mass, kg",
    "inertia_kg_m2": "diagonal inertia (Ixx, Iyy, Izz), kg m^2",
    "arm_length_m": "centre to rotor axis, m",
    "rotor_angles_deg": "azimuth of rotors 1..4 from body +x towards +y (left), deg (X: 45, -45, -135, 135)",
    "spin": "sign of each rotor's reaction torque about body +z (+1: the rotor turns clockwise seen from above)",
    "command_unit": f"one of {', '.join(COMMAND_UNITS)}",
    "command_range": "(lowest, highest) command the motors accept; commands are clipped to it",
    "command_resolution": "command quantisation step (0: continuous); the simulator rounds to it",
    "thrust_coeffs": "(a, b, c) of one rotor's thrust T = a u^2 + b u + c, N",
    "rotor_thrust_coeffs": "(a, b, c) of each rotor 1..4 when they differ (identified vehicles; their mean is "
                           "thrust_coeffs); empty: every rotor has thrust_coeffs",
    "torque_per_thrust_m": "reaction torque per newton of thrust (C_Q / C_T), m",
    "motor_tau_s": "first-order time constant from command to thrust, s (0: instantaneous)",
    "motor_delay_s": "dead time from a logged command to its thrust, s (0: none)",
    "linear_drag_per_s": "translational drag accel per m/s of velocity, 1/s",
    "rotational_drag_n_m_s": "rotational drag torque per rad/s, N m s",
    "com_offset_m": "centre of mass (x, y) in the body frame relative to the rotor-plane centre, m",
    "identified": "what identification fitted (empty for presets)",
}


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """One quadrotor (fields and units in ``FIELDS_DOC``)."""

    name: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_length_m: float
    rotor_angles_deg: tuple[float, float, float, float]
    spin: tuple[float, float, float, float]
    command_unit: str
    command_range: tuple[float, float]
    thrust_coeffs: tuple[float, float, float]
    torque_per_thrust_m: float
    command_resolution: float = 0.0
    motor_tau_s: float = 0.0
    motor_delay_s: float = 0.0
    linear_drag_per_s: float = 0.0
    rotational_drag_n_m_s: float = 0.0
    com_offset_m: tuple[float, float] = (0.0, 0.0)
    rotor_thrust_coeffs: tuple[tuple[float, float, float], ...] = ()
    identified: str = ""

    def __post_init__(self):
        for name, size in (("inertia_kg_m2", 3), ("rotor_angles_deg", 4), ("spin", 4), ("command_range", 2),
                           ("thrust_coeffs", 3), ("com_offset_m", 2)):
            value = getattr(self, name)
            try:
                if not isinstance(value, (tuple, list)) or len(value) != size:
                    raise TypeError
                object.__setattr__(self, name, tuple(float(v) for v in value))
            except (TypeError, ValueError):
                raise ConfigError(f"vehicle {self.name}: {name} needs {size} numbers, got {value!r}") from None
        object.__setattr__(self, "rotor_thrust_coeffs", _rotor_coeffs(self))
        for name in ("mass_kg", "arm_length_m", "torque_per_thrust_m", "command_resolution", "motor_tau_s",
                     "motor_delay_s", "linear_drag_per_s", "rotational_drag_n_m_s"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError):
                raise ConfigError(f"vehicle {self.name}: {name} needs a number, got {getattr(self, name)!r}") from None
        check_vehicle(self)

    @property
    def layout(self) -> str:
        """"x" or "+" when the rotors sit on those standard azimuths, else "custom"."""
        rest = sorted(round(a % 90.0, 6) % 90.0 for a in self.rotor_angles_deg)
        if all(abs(r - 45.0) < 1e-6 for r in rest):
            return "x"
        return "+" if all(r < 1e-6 or r > 90 - 1e-6 for r in rest) else "custom"

    def mixer(self) -> np.ndarray:
        """[4, 4] rotor thrusts -> (total thrust N, roll, pitch, yaw torque N m) about the centre of mass."""
        angles = np.radians(self.rotor_angles_deg)
        arm, (cx, cy) = self.arm_length_m, self.com_offset_m
        return np.stack([np.ones(4), arm * np.sin(angles) - cy, -arm * np.cos(angles) + cx,
                         self.torque_per_thrust_m * np.asarray(self.spin)])

    def thrust(self, u) -> np.ndarray:
        """Steady thrust (N) of one rotor at commands ``u`` (any shape), clipped to the range."""
        a, b, c = self.thrust_coeffs
        u = np.clip(np.asarray(u, np.float64), *self.command_range)
        return np.maximum(a * u * u + b * u + c, 0.0)

    def hover_command(self) -> float:
        """The equal command on all rotors whose thrust balances m g."""
        a, b, c = self.thrust_coeffs
        c = c - self.mass_kg * GRAVITY / 4.0
        if abs(a) < 1e-30:
            return -c / b
        return (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)


def _rotor_coeffs(v: Vehicle) -> tuple[tuple[float, float, float], ...]:
    """``rotor_thrust_coeffs`` as tuples of floats: none, or four (a, b, c)."""
    value = v.rotor_thrust_coeffs
    try:
        rows = tuple(tuple(float(c) for c in row) for row in value)
        if len(rows) not in (0, 4) or any(len(row) != 3 for row in rows):
            raise TypeError
    except (TypeError, ValueError):
        raise ConfigError(f"vehicle {v.name}: rotor_thrust_coeffs needs four (a, b, c) or none, got {value!r}") from None
    return rows


def check_vehicle(v: Vehicle, where: str | None = None) -> None:
    """ConfigError naming the field when a value is not physical."""
    where = where or f"vehicle {v.name}"
    if v.command_unit not in COMMAND_UNITS:
        raise ConfigError(f"{where}: command_unit: unknown unit {v.command_unit!r}; allowed: {', '.join(COMMAND_UNITS)}")
    positive = {"mass_kg": v.mass_kg, "arm_length_m": v.arm_length_m, "inertia_kg_m2": min(v.inertia_kg_m2)}
    for name, value in positive.items():
        if not value > 0 or not math.isfinite(value):
            raise ConfigError(f"{where}: {name} must be positive, got {getattr(v, name)!r}")
    for name in ("motor_tau_s", "motor_delay_s", "linear_drag_per_s", "rotational_drag_n_m_s", "command_resolution"):
        value = getattr(v, name)
        if not value >= 0 or not math.isfinite(value):
            raise ConfigError(f"{where}: {name} must be >= 0, got {value!r}")
    if not v.command_range[0] < v.command_range[1]:
        raise ConfigError(f"{where}: command_range must be (low, high) with low < high, got {v.command_range}")
    if not np.isfinite(v.thrust_coeffs).all() or v.thrust(v.command_range[1]) <= v.thrust(v.command_range[0]):
        raise ConfigError(f"{where}: thrust_coeffs {v.thrust_coeffs} give no more thrust at the top of the "
                          f"command range than at the bottom")
    if any(s not in (-1.0, 1.0) for s in v.spin):
        raise ConfigError(f"{where}: spin must be +1 or -1 per rotor, got {v.spin}")
    if abs(np.linalg.det(v.mixer())) < 1e-12 * max(v.arm_length_m, 1e-9) ** 2 * max(v.torque_per_thrust_m, 1e-12):
        raise ConfigError(f"{where}: singular mixer: rotor_angles_deg {v.rotor_angles_deg} with spin {v.spin} "
                          f"cannot produce every torque (or torque_per_thrust_m is 0)")


def identifiable(v: Vehicle) -> dict[str, tuple[float, ...]]:
    """The ratios motion data determines.

    thrust_per_mass: (a, b, c) / m, m/s^2 per command^2, per command, per 1 (one rotor);
    torque_per_inertia: (arm m / Ixx, arm m / Iyy, torque_per_thrust m / Izz), rad/s^2 per
    (m/s^2 of one rotor's thrust per mass), the gain from a rotor's thrust per mass to angular accel.
    """
    m = v.mass_kg
    return {"thrust_per_mass": tuple(c / m for c in v.thrust_coeffs),
            "torque_per_inertia": (v.arm_length_m * m / v.inertia_kg_m2[0], v.arm_length_m * m / v.inertia_kg_m2[1],
                                   v.torque_per_thrust_m * m / v.inertia_kg_m2[2])}


# ----------------------------------------------------------------------------- presets
def _pelican() -> Vehicle:
    # Rotor map rpm = 34.676 u + 1333.1 (WAVE Lab Pelican dataset notes); T = C_T w^2 (paper eq. 2)
    # with w = s u + o rad/s gives a = C_T s^2, b = 2 C_T s o, c = C_T o^2.
    s, o = 34.676 * 2 * math.pi / 60, 1333.1 * 2 * math.pi / 60
    c_t = 1.186e-5  # N/(rad/s)^2; estimated so the vehicle hovers at u ~ 120 (~5500 rpm, the dataset's hover)
    return Vehicle(
        name="pelican",
        mass_kg=1.6,  # airframe ~1.0 kg + battery + sensors; AscTec max take-off mass 1.65 kg (estimated)
        inertia_kg_m2=(0.0138, 0.0138, 0.0218),  # estimated, the order of published Pelican models
        arm_length_m=0.21,  # AscTec Pelican spec sheet, ~0.42 m motor to motor
        rotor_angles_deg=(45.0, -45.0, -135.0, 135.0),  # X layout, the paper's eq. 4 rotor order
        spin=(-1.0, 1.0, -1.0, 1.0),  # rotors 1 and 3 turn the same way (paper eq. 4's yaw row)
        command_unit="asctec_0_200",
        command_range=(0.0, 200.0),  # AscTec LL-processor interface
        command_resolution=1.0,  # integer commands
        thrust_coeffs=(c_t * s * s, 2 * c_t * s * o, c_t * o * o),
        torque_per_thrust_m=0.016,  # C_Q / C_T; estimated, typical 10" propellers (0.01-0.02 m)
        linear_drag_per_s=0.10,  # estimated; small, as in Mohajerin & Waslander 2019's model
        rotational_drag_n_m_s=0.003,  # estimated
    )


def _crazyflie() -> Vehicle:
    # Foerster, "System Identification of the Crazyflie 2.0 Nano Quadrocopter", ETH Zurich 2015:
    # mass, inertia, the PWM -> thrust polynomial and the thrust -> torque slope.
    return Vehicle(
        name="crazyflie",
        mass_kg=0.027,  # Foerster 2015 (Crazyflie 2.0 with battery; markers add a few grams)
        inertia_kg_m2=(1.395e-5, 1.436e-5, 2.173e-5),  # Foerster 2015
        arm_length_m=0.046,  # Bitcraze: 92 mm motor to motor on the diagonal
        # Bitcraze motor order: M1 front right, M2 back right, M3 back left, M4 front left.
        rotor_angles_deg=(-45.0, -135.0, 135.0, 45.0),
        spin=(-1.0, 1.0, -1.0, 1.0),  # M1, M3 counter-clockwise; M2, M4 clockwise (Bitcraze propeller guide)
        command_unit="pwm_16bit",
        command_range=(0.0, 65535.0),
        command_resolution=1.0,
        thrust_coeffs=(2.130295e-11, 1.032633e-6, 5.484560e-4),  # Foerster 2015, N per PWM^2, PWM, 1
        torque_per_thrust_m=0.005964552,  # Foerster 2015, torque = 0.005964552 T + 1.563383e-5 N m
        motor_tau_s=0.0,  # not published: identification fits it
        linear_drag_per_s=0.0,  # Foerster's rotor drag is per rotor speed; identification fits a linear one
        rotational_drag_n_m_s=0.0,
    )


def _generic() -> Vehicle:
    # A starting guess with no claim to any real vehicle: identification replaces the thrust and
    # torque maps and, with command_unit "unknown", the command range (from the training commands).
    return Vehicle(
        name="generic",
        mass_kg=1.0,
        inertia_kg_m2=(0.01, 0.01, 0.02),
        arm_length_m=0.2,
        rotor_angles_deg=(45.0, -45.0, -135.0, 135.0),
        spin=(-1.0, 1.0, -1.0, 1.0),
        command_unit="unknown",
        command_range=(0.0, 1.0),
        thrust_coeffs=(GRAVITY / 4.0, 0.0, 0.0),  # hovers at u = 1 with 1 kg
        torque_per_thrust_m=0.015,
    )


PRESETS = {"pelican": _pelican, "crazyflie": _crazyflie, "generic": _generic}
PELICAN = _pelican()


def preset(name: str) -> Vehicle:
    if name not in PRESETS:
        raise ConfigError(f"unknown vehicle preset {name!r}; allowed: {', '.join(PRESETS)} or a .toml file")
    return PRESETS[name]()


def resolve(vehicle: "str | Path | Vehicle | dict | None") -> Vehicle:
    """A Vehicle from a preset name, a TOML file path, a dict (``to_dict``) or a Vehicle; None = Pelican."""
    if vehicle is None:
        return PELICAN
    if isinstance(vehicle, Vehicle):
        return vehicle
    if isinstance(vehicle, dict):
        return from_dict(vehicle, where="vehicle")
    text = str(vehicle)
    if text in PRESETS:
        return preset(text)
    if text.endswith(".toml") or Path(text).exists():
        return read_vehicle(text)
    raise ConfigError(f"unknown vehicle {text!r}: not a preset ({', '.join(PRESETS)}) nor a .toml file")


# ----------------------------------------------------------------------------- dict and TOML
def to_dict(v: Vehicle) -> dict:
    """JSON/TOML-ready dict (tuples become lists)."""
    listed = lambda x: [listed(y) for y in x] if isinstance(x, (tuple, list)) else x  # noqa: E731
    return {k: listed(x) for k, x in dataclasses.asdict(v).items()}


def from_dict(data: dict, *, where: str = "vehicle") -> Vehicle:
    """A Vehicle from ``to_dict`` output; ConfigError naming ``where`` and the field at fault."""
    names = [f.name for f in dataclasses.fields(Vehicle)]
    required = [f.name for f in dataclasses.fields(Vehicle) if f.default is dataclasses.MISSING]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{where}: unknown field {unknown[0]!r}; fields: {', '.join(names)}")
    missing = [n for n in required if n not in data]
    if missing:
        raise ConfigError(f"{where}: missing field {missing[0]!r} ({FIELDS_DOC[missing[0]]})")
    try:
        vehicle = Vehicle(**{k: tuple(x) if isinstance(x, list) else x for k, x in data.items()})
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: {err}") from None
    except ConfigError as err:
        raise ConfigError(f"{where}: {str(err).split(': ', 1)[-1]}") from None
    return vehicle


def read_vehicle(path) -> Vehicle:
    """A Vehicle from a TOML file (``write_vehicle``'s layout: one key per field at top level)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such vehicle file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    data.pop("identifiable", None)  # written for the reader's information; derived, not read back
    data.setdefault("name", path.stem)
    return from_dict(data, where=str(path))


def write_vehicle(v: Vehicle, path) -> Path:
    """Write ``v`` as TOML, every field with its unit as a comment, plus the identifiable ratios.

    Hand-written: the standard library reads TOML but does not write it, and the layout is flat.
    """
    lines = ["# quadtcn vehicle description; fields: see quadtcn.vehicles.FIELDS_DOC"]
    for key, value in to_dict(v).items():
        lines.append(f"# {FIELDS_DOC[key]}")
        lines.append(f"{key} = {_toml_value(value)}")
    lines.append("\n# Derived (not read back): the ratios motion data identifies; see vehicles.identifiable")
    lines.append("[identifiable]")
    lines += [f"{k} = {_toml_value(list(x))}" for k, x in identifiable(v).items()]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.write_text(path, "\n".join(lines) + "\n")
    return path


def _toml_value(value) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", " ") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(x) for x in value) + "]"
    return repr(float(value))
