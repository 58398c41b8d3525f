"""Identification from scratch: flights simulated from a known vehicle that is not the Pelican."""

import dataclasses

import numpy as np
import pytest

from quadtcn import aero, identify, sim, train, vehicles
from quadtcn.data import windowing
from quadtcn.errors import DataError

# A 250-class quadrotor with ESC pulse-width commands: nothing like the Pelican's 0..200 map.
QUAD250 = dataclasses.replace(
    vehicles.PELICAN, name="quad250", mass_kg=0.9, inertia_kg_m2=(0.006, 0.007, 0.011), arm_length_m=0.17,
    command_unit="pwm_us", command_range=(1000.0, 2000.0), thrust_coeffs=(1.2e-5, -0.02, 8.5),
    torque_per_thrust_m=0.012)
# a few gradient steps: compiling takes the time; one worker runs the module, so its module fixture is made once
pytestmark = [pytest.mark.usefixtures("quick_compiles"), pytest.mark.xdist_group("identify")]


@pytest.fixture(scope="module")
def simulated():
    """(flights, the truth vehicle): the simulator perturbs mass, inertia and yaw torque of QUAD250.

    Without the plant's aerodynamics (quadtcn.aero), which the rigid-body structure cannot hold: the
    ratios it does hold are then defined exactly and must come back."""
    config = sim.SimConfig(n_flights=6, seconds=20.0, vehicle=QUAD250, seed=3, aero=aero.NONE)
    p = sim.truth_params(config)
    truth = dataclasses.replace(QUAD250, mass_kg=float(p["mass"]), inertia_kg_m2=tuple(map(float, p["inertia"])),
                                torque_per_thrust_m=float(p["cq_ct"]))
    return sim.simulate_flights(config).flights, truth


def flown_commands(flights) -> np.ndarray:
    u = np.concatenate([f.u for f in flights]).ravel()
    return np.percentile(u, [5, 25, 50, 75, 95])


def test_least_squares_from_generic_recovers_the_identifiable_ratios(simulated):
    flights, truth = simulated
    fit = identify.least_squares(flights, vehicles.preset("generic"), 0.01)
    got, want = fit.vehicle, truth
    u = flown_commands(flights)
    thrust_error = got.thrust(u) / got.mass_kg / (want.thrust(u) / want.mass_kg) - 1
    assert np.abs(thrust_error).max() < 0.05
    torque_error = np.divide(vehicles.identifiable(got)["torque_per_inertia"],
                             vehicles.identifiable(want)["torque_per_inertia"]) - 1
    assert np.abs(torque_error).max() < 0.15
    # a generic start knows neither the motor order nor the spin: both come from the data
    assert got.rotor_angles_deg == QUAD250.rotor_angles_deg and got.spin == QUAD250.spin
    # the simulator's 40 ms motor lag (a mean delay of 40 ms) is found, and its centre-of-mass offset
    assert 0.02 <= fit.delay_steps * 0.01 + fit.tau_s <= 0.06
    np.testing.assert_allclose(got.com_offset_m, sim.SimConfig().com_offset_m[:2], atol=5e-4)
    assert got.command_range[0] >= 1000.0 and got.command_unit == "unknown"
    assert "mass" in got.identified and got.mass_kg == vehicles.preset("generic").mass_kg


def test_generic_finds_a_permuted_motor_order(simulated):
    flights, _ = simulated
    order = [2, 0, 3, 1]
    permuted = [dataclasses.replace(f, u=f.u[:, order]) for f in flights]
    got = identify.least_squares(permuted, vehicles.preset("generic"), 0.01).vehicle
    assert got.rotor_angles_deg == tuple(QUAD250.rotor_angles_deg[i] for i in order)
    assert got.spin == tuple(QUAD250.spin[i] for i in order)


def test_a_start_with_the_wrong_motor_order_is_one_line(simulated):
    flights, _ = simulated
    mirrored = dataclasses.replace(QUAD250, rotor_angles_deg=(135.0, -135.0, -45.0, 45.0))
    with pytest.raises(DataError, match="rotor order") as info:
        identify.least_squares(flights, mirrored, 0.01)
    assert "\n" not in str(info.value)


def test_gradient_refinement_keeps_every_parameter_physical(simulated):
    flights, _ = simulated
    fit = identify.least_squares(flights, QUAD250, 0.01)
    spec = windowing.WindowSpec(16, 20, stride=10)
    data = train.FitData(windowing.make_windows(flights[:5], spec), windowing.make_windows(flights[5:], spec),
                         windowing.fit_normalization(flights[:5]))
    refined, result = identify.refine(fit.vehicle, data, dt=0.01, steps=3, batch_size=16)
    assert refined.mass_kg > 0 and min(refined.inertia_kg_m2) > 0 and refined.linear_drag_per_s > 0
    assert "gradient fit" in refined.identified and refined.command_range == fit.vehicle.command_range
    assert int(result.history[-1]["step"]) == 3


def test_too_little_data_is_one_line():
    with pytest.raises(DataError, match="no training flights"):
        identify.least_squares([], vehicles.PELICAN, 0.01)


@pytest.mark.heavy
def test_cli_identify_writes_a_vehicle_that_loads(simulated, tmp_path, capsys):
    from quadtcn import cli
    from quadtcn.data import readers

    flights, truth = simulated
    readers.write_csv(flights, tmp_path / "logs")
    out = tmp_path / "quad.toml"
    assert cli.main(["identify", "--data", str(tmp_path / "logs"), "--out", str(out), "--steps", "2",
                     "--past", "16", "--future", "20"]) == 0
    printed = capsys.readouterr().out
    assert "thrust_per_mass" in printed and "least squares: body rate MSE step 1" in printed
    assert "gradient fit:" in printed and f"wrote {out}" in printed
    vehicle = vehicles.read_vehicle(out)
    assert vehicle.command_unit == "unknown" and "gradient fit" in vehicle.identified
    # identified on the training flights only: the test flights' MSE is reported against hold
    assert vehicle.command_range[0] >= truth.command_range[0]


def _signals_with_vertical_force(u: np.ndarray, force_z: np.ndarray) -> identify._Signals:
    """Regression data of hover-like samples: one command ``u`` [N] on all four rotors, no motion but
    the vertical specific force ``force_z`` [N]."""
    n = len(u)
    basis = np.repeat(np.stack([u * u, u, np.ones_like(u)], axis=-1)[:, None, :], 4, axis=1)
    force = np.zeros((n, 3))
    force[:, 2] = force_z
    zeros = np.zeros((n, 3))
    return identify._Signals(force, zeros, zeros, zeros, basis)


def test_a_flat_free_thrust_map_falls_back_to_the_start_shape_scaled():
    u = np.random.default_rng(0).uniform(0.0, 1.0, 2000)
    shape = np.array([1.0, 0.1, 0.05])
    # a vertical force that rises with the command and then falls below its start: the free map falls
    falling = _signals_with_vertical_force(u, 4 * (u - 1.2 * u * u))
    free, _, free_scaled = identify._fit_thrust(falling, (0.0, 1.0))
    assert not free_scaled and not identify._rises(free[:3], (0.0, 1.0))
    coef, _, scaled = identify._fit_thrust(falling, (0.0, 1.0), shape)
    assert scaled and identify._rises(coef[:3], (0.0, 1.0))
    np.testing.assert_allclose(coef[:3] / coef[0], shape / shape[0], rtol=1e-9)
    # a force the free map explains keeps the free map, start shape or not
    rising = _signals_with_vertical_force(u, 3 * (0.5 * u * u + 0.4 * u + 0.1))
    coef, _, scaled = identify._fit_thrust(rising, (0.0, 1.0), shape)
    assert not scaled
    np.testing.assert_allclose(coef[:3], 3 * np.array([0.5, 0.4, 0.1]) / 4, rtol=1e-6)
