"""A hybrid starts as the identified physics it corrects and never ends below it on validation."""

import dataclasses

import jax
import numpy as np
import pytest

from quadtcn import identify, train, vehicles
from quadtcn.data import windowing
from quadtcn.models import build, default_config, with_physics, with_vehicle
from quadtcn.vehicles import PELICAN

from conftest import tiny_fit_data
from test_models import make_batch

HYBRIDS = ("motor_hybrid", "accel_error_hybrid", "combined_hybrid", "lstm_hybrid")
pytestmark = pytest.mark.xdist_group("prior")  # one worker: trained_sysid is made once


def euler(name, vehicle=PELICAN):
    """The tiny config of ``name`` integrating ``vehicle`` with Euler steps (small programs)."""
    return with_physics(with_vehicle(default_config(name, "tiny"), vehicle), solver="euler")


@pytest.fixture(scope="module")
def trained_sysid():
    """physics_sysid variables moved away from their start as a gradient fit moves them: every
    log-scale and every rotor's thrust offset differs, so a mean over the rotors would not do."""
    batch = make_batch(batch=3, past=6, future=5)
    model = build("physics_sysid", euler("physics_sysid"))
    variables = model.init(jax.random.PRNGKey(0), batch)
    # in numpy: an eager jnp op per leaf shape would compile a program each
    moved = jax.tree_util.tree_map(
        lambda a: (np.asarray(a) + 0.03 * np.cos(np.arange(a.size).reshape(a.shape) + a.ndim)).astype(a.dtype),
        variables["params"])
    return batch, model, {**variables, "params": moved}


def test_the_identified_vehicle_keeps_every_rotor_and_round_trips(trained_sysid, tmp_path):
    _, _, variables = trained_sysid
    vehicle = identify.vehicle_from_variables(PELICAN, variables)
    assert len(set(vehicle.rotor_thrust_coeffs)) == 4  # four different curves
    np.testing.assert_allclose(vehicle.thrust_coeffs, np.mean(vehicle.rotor_thrust_coeffs, axis=0))
    assert vehicles.read_vehicle(vehicles.write_vehicle(vehicle, tmp_path / "v.toml")) == vehicle
    with pytest.raises(Exception, match="rotor_thrust_coeffs needs four"):
        dataclasses.replace(vehicle, rotor_thrust_coeffs=((1.0, 2.0, 3.0),))


@pytest.mark.parametrize("name", HYBRIDS)
def test_an_untrained_hybrid_predicts_what_physics_sysid_predicts(trained_sysid, name):
    batch, sysid, variables = trained_sysid
    expected = np.asarray(jax.jit(sysid.predict)(variables, batch))
    model = build(name, euler(name, identify.vehicle_from_variables(PELICAN, variables)))
    pred = jax.jit(model.predict)(model.init(jax.random.PRNGKey(1), batch), batch)
    np.testing.assert_allclose(pred, expected, rtol=1e-5, atol=1e-6)
    nominal = build(name, euler(name))  # the start vehicle instead: a different prediction
    assert not np.allclose(jax.jit(nominal.predict)(nominal.init(jax.random.PRNGKey(1), batch), batch), expected,
                           rtol=1e-3, atol=1e-4)


def test_selection_scores_the_start_and_keeps_it_when_training_makes_validation_worse():
    data = tiny_fit_data(past=8, future=6)
    config = euler("motor_hybrid")
    # a learning rate far too high: the zero-initialised heads jump, the corrections are noise
    result = train.fit("motor_hybrid", config, data, train.TrainConfig(steps=4, validations=2, batch_size=8,
                                                                        learning_rate=1.0), seeds=[0, 1])
    # the start is scored with the tables' error: the untrained hybrid is its physics, so its free
    # 6-step rollout over every validation window, squared and scaled by the training std
    physics = build("physics", with_vehicle(euler("physics"), config.physics.vehicle))
    everything = windowing.gather(data.val, np.arange(len(data.val)))
    pred = jax.jit(physics.predict)(physics.init(jax.random.PRNGKey(0), everything), everything)
    expected = np.mean(((np.asarray(pred) - everything["targets"]) / data.norm["target_std"]) ** 2)
    np.testing.assert_allclose(result.initial_val_loss, [expected, expected], rtol=1e-4)
    # the premise: training only made it worse; then selection keeps each member's start
    assert all(min(h["val_loss_members"]) > max(result.initial_val_loss) for h in result.history)
    assert result.best_epoch == (0, 0)
    model = build("motor_hybrid", config)
    initial = model.init(jax.random.split(jax.random.PRNGKey(0))[0], windowing.gather(data.train, np.arange(2)),
                         norm=data.norm)
    kept = jax.tree_util.tree_map(lambda x: x[0], result.variables["params"])
    jax.tree_util.tree_map(np.testing.assert_array_equal, kept, initial["params"])
