"""Vehicle descriptions: presets, TOML round trip, bad files, the physics they produce."""

import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from quadtcn import cli, models, physics, saving, vehicles, workflows
from quadtcn.errors import ConfigError, DataError
from quadtcn.vehicles import PELICAN


@pytest.mark.parametrize("name", sorted(vehicles.PRESETS))
def test_presets_round_trip_through_toml(name, tmp_path):
    vehicle = vehicles.preset(name)
    path = vehicles.write_vehicle(vehicle, tmp_path / f"{name}.toml")
    assert vehicles.read_vehicle(path) == vehicle
    assert vehicles.resolve(str(path)) == vehicle and vehicles.resolve(name) == vehicle
    assert vehicles.from_dict(vehicles.to_dict(vehicle)) == vehicle


def test_presets_hover_inside_their_command_range():
    for name in vehicles.PRESETS:
        v = vehicles.preset(name)
        hover = v.hover_command()
        assert v.command_range[0] < hover <= v.command_range[1], name
        np.testing.assert_allclose(4 * v.thrust(hover), v.mass_kg * vehicles.GRAVITY, rtol=1e-9)
    assert PELICAN.layout == "x" and vehicles.preset("crazyflie").layout == "x"
    plus = dataclasses.replace(PELICAN, rotor_angles_deg=(0.0, -90.0, 180.0, 90.0))
    assert plus.layout == "+"


def test_pelican_mixer_is_the_papers_geometry():
    """Rotors at (+a, +a), (+a, -a), (-a, -a), (-a, +a): roll (T1 - T2 - T3 + T4) a, pitch
    (-T1 - T2 + T3 + T4) a, yaw k (-T1 + T2 - T3 + T4)."""
    a, k = PELICAN.arm_length_m / math.sqrt(2), PELICAN.torque_per_thrust_m
    expected = np.array([[1, 1, 1, 1], [a, -a, -a, a], [-a, -a, a, a], [-k, k, -k, k]])
    np.testing.assert_allclose(PELICAN.mixer(), expected, atol=1e-12)
    np.testing.assert_allclose(physics.mixer(physics.vehicle_params(PELICAN)), expected, rtol=1e-6, atol=1e-7)


def test_centre_of_mass_offset_adds_torque_proportional_to_thrust():
    v = dataclasses.replace(PELICAN, com_offset_m=(0.01, -0.02))
    wrench = physics.mixer(physics.vehicle_params(v)) @ jnp.full(4, 2.0)
    # r x (0, 0, -T) about the CoM at r = (0.01, -0.02): roll -r_y T, pitch +r_x T
    np.testing.assert_allclose(wrench[1:3], [0.02 * 8.0, 0.01 * 8.0], rtol=1e-5)


def test_identifiable_ratios_do_not_change_when_mass_and_inertia_scale_together():
    heavy = dataclasses.replace(PELICAN, mass_kg=3.2, inertia_kg_m2=tuple(2 * i for i in PELICAN.inertia_kg_m2),
                                thrust_coeffs=tuple(2 * c for c in PELICAN.thrust_coeffs))
    for key, value in vehicles.identifiable(PELICAN).items():
        assert vehicles.identifiable(heavy)[key] == pytest.approx(value)


def test_commands_clip_to_the_vehicles_range():
    cf = vehicles.preset("crazyflie")
    params = physics.vehicle_params(cf)
    thrust = physics.motor_thrusts(params, jnp.array([-100.0, 0.0, 65535.0, 1e6]))
    np.testing.assert_allclose(thrust, [cf.thrust(0), cf.thrust(0), cf.thrust(65535), cf.thrust(65535)], rtol=1e-5)


def test_actuator_thrusts_delay_and_lag():
    params = physics.vehicle_params(PELICAN)
    u = jnp.concatenate([jnp.full((5, 4), 100.0), jnp.full((20, 4), 150.0)])
    steady = physics.motor_thrusts(params, u)
    np.testing.assert_allclose(physics.actuator_thrusts(params, u, 0.01), steady)
    delayed = physics.actuator_thrusts(params, u, 0.01, delay_s=0.02)
    np.testing.assert_allclose(delayed[2:], steady[:-2], rtol=1e-6)
    np.testing.assert_allclose(delayed[:2], steady[:2], rtol=1e-6)
    lagged = np.asarray(physics.actuator_thrusts(params, u, 0.01, tau_s=0.05))[:, 0]
    lo, hi = float(steady[0, 0]), float(steady[-1, 0])
    k = np.arange(20) + 1  # samples since the step
    np.testing.assert_allclose(lagged[5:], hi - (hi - lo) * np.exp(-0.01 * k / 0.05), rtol=1e-5)


def test_physics_model_integrates_the_configured_vehicle():
    cf = vehicles.preset("crazyflie")
    config = models.default_config("physics", dt_s=0.01, vehicle="crazyflie")
    assert config.physics.vehicle == cf
    model = models.build("physics", config)
    hover = cf.hover_command()
    batch = {"past_states": jnp.zeros((1, 3, 12)), "past_commands": jnp.full((1, 3, 4), hover),
             "future_commands": jnp.full((1, 10, 4), hover), "last_state": jnp.zeros((1, 12))}
    variables = model.init(None, {**batch, "targets": jnp.zeros((1, 10, 6))})
    np.testing.assert_allclose(model.predict(variables, batch), 0.0, atol=1e-4)  # hovers in place


def test_a_saved_physics_model_keeps_its_vehicle(tmp_path):
    from quadtcn import ensemble

    model = models.build("physics", models.default_config("physics", vehicle="crazyflie"))
    batch = {"past_states": jnp.zeros((1, 3, 12)), "past_commands": jnp.zeros((1, 3, 4)),
             "future_commands": jnp.zeros((1, 2, 4)), "last_state": jnp.zeros((1, 12)), "targets": jnp.zeros((1, 2, 6))}
    variables = ensemble.stack([model.init(None, batch)])
    parts = {"model_name": "physics", "config": models.config_to_dict(model.config), "variables": variables,
             "norm": variables["consts"]["norm"]}
    loaded = saving.load(saving.save(tmp_path / "m", parts))
    assert loaded.vehicle == vehicles.preset("crazyflie")
    workflows.check_vehicle_matches(loaded, vehicles.preset("crazyflie"), "m")
    with pytest.raises(DataError, match="made for crazyflie .* not pelican"):
        workflows.check_vehicle_matches(loaded, PELICAN, "m")


def write(tmp_path, text: str):
    path = tmp_path / "v.toml"
    path.write_text(text)
    return path


def good_text() -> str:
    return "\n".join(line for line in vehicles_toml().splitlines() if not line.startswith("#"))


def vehicles_toml() -> str:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        return vehicles.write_vehicle(PELICAN, Path(d) / "p.toml").read_text()


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace("mass_kg = 1.6", "mass_kg = -1.0"), "mass_kg must be positive"),
    (lambda t: t.replace("mass_kg = 1.6\n", ""), "missing field 'mass_kg'"),
    (lambda t: t.replace('command_unit = "asctec_0_200"', 'command_unit = "volts"'), "command_unit: unknown unit"),
    (lambda t: t.replace("rotor_angles_deg = [45.0, -45.0, -135.0, 135.0]", "rotor_angles_deg = [45.0, 45.0, 45.0, 45.0]"),
     "singular mixer"),
    (lambda t: t.replace("spin = [", "spin = [[1], "), "spin"),
    (lambda t: "wheels = 4\n" + t, "unknown field 'wheels'"),
    (lambda t: t.replace("mass_kg = 1.6", "mass_kg = "), "not valid TOML"),
])
def test_bad_vehicle_files_name_the_file_and_field(tmp_path, change, message):
    path = write(tmp_path, change(good_text()))
    with pytest.raises(ConfigError, match=message) as info:
        vehicles.read_vehicle(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_cli_bad_vehicle_is_one_line_and_exit_2(tmp_path, capsys):
    path = write(tmp_path, good_text().replace("mass_kg = 1.6", "mass_kg = 0.0"))
    for argv in (["train", "--model", "physics", "--out", str(tmp_path / "o"), "--vehicle", str(path)],
                 ["identify", "--out", str(tmp_path / "o.toml"), "--vehicle", str(path)],
                 ["identify", "--out", str(tmp_path / "o.toml"), "--vehicle", "hovercraft"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err
