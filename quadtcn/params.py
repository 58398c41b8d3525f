"""Nominal AscTec Pelican parameters for the physics model (paper eqs. 2-7).

Every value says where it comes from. "estimated" marks a value chosen by us to be
physically plausible for a Pelican-class vehicle where no published number was at hand;
`physics_sysid` exists precisely to refine these from data.

Motor model: per motor T_i = a_i u_i^2 + b_i u_i + c_i (N) with u_i the Pelican's 0..200
command. It follows from the paper's T = C_T w^2 (eq. 2) and the dataset's rotor-speed map
rpm = 34.676 u + 1333.1 (Mohajerin & Waslander dataset notes): with w = s u + o in rad/s,
a = C_T s^2, b = 2 C_T s o, c = C_T o^2.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

GRAVITY = 9.81  # m/s^2, standard gravity (rounded).
# Rotor speed map from the WAVE Lab dataset notes: rpm = 34.676 * u + 1333.1.
RPM_PER_COMMAND = 34.676
RPM_OFFSET = 1333.1
COMMAND_MAX = 200.0  # Pelican motor command scale 0..200 (AscTec LL-processor interface).
RPM_TO_RAD_S = 2.0 * math.pi / 60.0

MASS_KG = 1.6  # Pelican airframe ~1.0 kg + battery + sensors; AscTec max take-off mass 1.65 kg. Estimated.
ARM_LENGTH_M = 0.21  # centre to rotor axis, AscTec Pelican spec sheet (~0.42 m motor to motor). Approximate.
INERTIA_KG_M2 = (0.0138, 0.0138, 0.0218)  # diagonal; estimated (order of published Pelican models).
# Thrust coefficient C_T (N / (rad/s)^2). Estimated: chosen so the vehicle hovers at u ~ 120
# (rotor ~5500 rpm, typical of the dataset's hover motor readings) with MASS_KG.
THRUST_COEFF = 1.186e-5
CQ_CT_M = 0.016  # C_Q / C_T, m; estimated (typical 10" propellers, 0.01-0.02 m).
K_T = 0.10  # 1/s linear translational drag; estimated (small, as in Mohajerin & Waslander 2019's model).
K_R = 0.003  # N m s rotational drag; estimated.


def thrust_curve(thrust_coeff: float) -> tuple[float, float, float]:
    """(a, b, c) of T = a u^2 + b u + c for one motor, from C_T and the rpm map."""
    s = RPM_PER_COMMAND * RPM_TO_RAD_S
    o = RPM_OFFSET * RPM_TO_RAD_S
    return thrust_coeff * s * s, 2.0 * thrust_coeff * s * o, thrust_coeff * o * o


def nominal_params(dtype=jnp.float32) -> dict[str, jax.Array]:
    """The nominal parameter pytree the physics model and hybrids consume.

    Keys (SI units): mass [], arm_length [], inertia [3] (diagonal, kg m^2),
    thrust_quad / thrust_lin / thrust_const [4] (N per u^2, u, 1), cq_ct [] (m),
    k_t [] (1/s), k_r [] (N m s), g [] (m/s^2).
    """
    a, b, c = thrust_curve(THRUST_COEFF)
    values = {
        "mass": MASS_KG,
        "arm_length": ARM_LENGTH_M,
        "inertia": INERTIA_KG_M2,
        "thrust_quad": (a,) * 4,
        "thrust_lin": (b,) * 4,
        "thrust_const": (c,) * 4,
        "cq_ct": CQ_CT_M,
        "k_t": K_T,
        "k_r": K_R,
        "g": GRAVITY,
    }
    return {k: jnp.asarray(v, dtype=dtype) for k, v in values.items()}


def hover_command(params: dict) -> jax.Array:
    """The equal command u on all motors whose total thrust balances m g (Pelican units).

    A scalar array (traceable under jit); ``float(hover_command(p))`` for a Python number.
    """
    a = jnp.sum(params["thrust_quad"])
    b = jnp.sum(params["thrust_lin"])
    c = jnp.sum(params["thrust_const"]) - params["mass"] * params["g"]
    return (-b + jnp.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
