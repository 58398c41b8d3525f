"""The vmapped training loop: learning, member equivalence, resume, divergence, best-on-val, configs."""

import dataclasses
import os
import signal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from orbax.checkpoint._src.handlers.json_checkpoint_handler import JsonCheckpointHandler

from conftest import build_flight, production_settings
from quadtcn import ensemble, fileio, recipes, train
from quadtcn.data import windowing
from quadtcn.train import checkpoint, loop, selection
from quadtcn.errors import ConfigError, DataError, DivergenceError, Interrupted
from quadtcn.models import default_config, end2end, with_tcn
from quadtcn.tcn import TCNConfig
from quadtcn.models.base import Model

P, F = 6, 4
pytestmark = pytest.mark.usefixtures("quick_compiles")  # tiny models trained a few steps


# ----------------------------------------------------------------------------- stand-in model


class _Net(nn.Module):
    width: int
    future_steps: int
    dropout: float

    @nn.compact
    def __call__(self, x, train):
        h = nn.Dense(self.width, use_bias=False)(x)  # a bias before batch norm only feeds Adam float noise
        h = nn.BatchNorm(use_running_average=not train, momentum=0.8)(h)
        h = nn.Dropout(self.dropout, deterministic=not train)(nn.tanh(h))
        return nn.Dense(self.future_steps * 6)(h).reshape(x.shape[0], self.future_steps, 6)


@dataclasses.dataclass(frozen=True)
class TinyConfig:
    width: int = 16  # hidden units
    dropout: float = 0.1  # dropout rate after batch norm


def tiny_model(config: TinyConfig = TinyConfig()) -> Model:
    """A small MLP with batch norm and dropout, normalising with consts["norm"], SI output."""
    net = _Net(config.width, F, config.dropout)

    def features(batch, norm):
        states = (batch["past_states"] - norm["state_mean"]) / norm["state_std"]
        commands = (batch["inputs"][..., 12:] - norm["command_mean"]) / norm["command_std"]
        return jnp.concatenate([states.reshape(states.shape[0], -1), commands.reshape(commands.shape[0], -1)], axis=1)

    def init(key, batch, *, norm=None):
        norm = {k: jnp.asarray(v) for k, v in norm.items()}
        variables = net.init({"params": key}, features(batch, norm), False)
        return {"params": variables["params"], "batch_stats": variables["batch_stats"], "consts": {"norm": norm}}

    def apply(variables, batch, *, train=False, rng=None):
        norm = variables["consts"]["norm"]
        inner = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
        x = features(batch, norm)
        if train:
            out, updates = net.apply(inner, x, True, rngs={"dropout": rng}, mutable=["batch_stats"])
            stats = updates["batch_stats"]
        else:
            out, stats = net.apply(inner, x, False), variables["batch_stats"]
        return out * norm["target_std"] + norm["target_mean"], stats

    return Model("tiny", config, init, apply)


TINY = tiny_model()  # one Model object: fits reuse its compiled train step


# ----------------------------------------------------------------------------- data


def make_data(n_train=(120, 140), n_val=(90,), shuffled_val=False):
    train_flights = [build_flight(n, 0.01, 10 + i, f"train{i}") for i, n in enumerate(n_train)]
    val_flights = [build_flight(n, 0.01, 20 + i, f"val{i}") for i, n in enumerate(n_val)]
    spec = windowing.WindowSpec(P, F)
    val = windowing.make_windows(val_flights, spec)
    if shuffled_val:  # samples in random order: unpredictable, so fitting train makes val worse
        val = dataclasses.replace(val, states=np.random.default_rng(0).permutation(val.states))
    return train.FitData(windowing.make_windows(train_flights, spec), val, windowing.fit_normalization(train_flights))


@pytest.fixture(scope="module")
def data():
    return make_data()


# Every setting these tests depend on, stated (TrainConfig's defaults follow recipes.DEFAULT).
FAST = dict(batch_size=16, learning_rate=1e-2, weight_decay=1e-4, schedule="constant", loss="l1",
            max_steps_per_epoch=6, checkpoint_every=4, patience=None)


def run(data, seeds=(0,), **overrides):
    options = dict(FAST, epochs=2)
    fit_kwargs = {k: overrides.pop(k) for k in ("out_dir", "resume", "callback", "init_variables") if k in overrides}
    options.update(overrides)
    return train.fit(TINY, None, data, train.TrainConfig(**options), seeds, progress=False, **fit_kwargs)


def assert_trees_close(a, b, atol=1e-6):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=atol)


# ----------------------------------------------------------------------------- tests


def test_loss_falls(data):
    result = run(data, epochs=6, max_steps_per_epoch=None)
    losses = [h["train_loss"] for h in result.history]
    assert len(losses) == 6 and result.history[-1]["step"] == 6 * (len(data.train) // 16)
    assert losses[-1] < 0.6 * losses[0]
    assert all(h["val_loss"] is not None and h["samples_per_s"] > 0 for h in result.history)
    assert result.variables["params"]["Dense_0"]["kernel"].shape[0] == 1  # K = 1 leading axis


def test_step_program_is_the_step_fit_runs(data):
    """Three steps of the public step program reach the parameters of a 3-step fit (no validation)."""
    options = train.TrainConfig(**dict(FAST, epochs=1, max_steps_per_epoch=3))
    fitted = train.fit(TINY, None, data._replace(val=None), options, (0, 1), progress=False)
    example = windowing.gather(data.train, np.arange(16))
    program = train.step_program(TINY, None, options, (0, 1), example, data.norm, total_steps=3)
    state = program.state
    for idx in list(windowing.iterate_batches(data.train, 16, seed=0, epoch=0))[:3]:
        state, loss = program.step(state, windowing.gather(data.train, idx), program.target_std, program.weights)
    assert loss.shape == (2,) and int(state["step"]) == 3
    assert_trees_close(state["params"], fitted.variables["params"])
    assert not np.allclose(jax.tree.leaves(state["params"])[0], jax.tree.leaves(program.state["params"])[0])


def test_progress_bar_on_a_terminal_one_line_per_epoch_off_it(data, capfd, monkeypatch):
    run(data)
    assert capfd.readouterr() == ("", "")  # progress=False: nothing printed, no logging noise
    options = train.TrainConfig(**dict(FAST, epochs=2))
    train.fit(TINY, None, data, options, (0,), progress=True)
    out, err = capfd.readouterr()  # stderr is a file here: a bar would flood it line by line
    lines = err.splitlines()
    assert out == "" and len(lines) == 2 and "\r" not in err, err
    assert lines[0].startswith("epoch 1/2: step 6, loss ") and lines[1].startswith("epoch 2/2: step 12, loss ")
    assert all(", val " in line and line.endswith(" samples/s") for line in lines)
    monkeypatch.setattr(loop, "_stderr_is_terminal", lambda: True)
    train.fit(TINY, None, data, options, (0,), progress=True)
    err = capfd.readouterr().err
    assert "epoch 2/2" in err and "val=" in err and "samples_s=" in err and "epoch 2/2: step" not in err


def test_vmapped_members_equal_separate_runs(data):
    together = run(data, seeds=(3, 7))
    for k, seed in enumerate((3, 7)):
        alone = run(data, seeds=(seed,))
        assert_trees_close(ensemble.member(together.variables, k), ensemble.member(alone.variables, 0), atol=1e-5)
        np.testing.assert_allclose(
            [h["train_loss_members"][k] for h in together.history], [h["train_loss"] for h in alone.history], rtol=1e-5
        )
    # each member carries its own batch statistics (different inits see the same batches differently)
    stats = together.variables["batch_stats"]["BatchNorm_0"]["mean"]
    assert not np.allclose(stats[0], stats[1])


def interrupted_run(data, out_dir, at_step: int, **options) -> None:
    """A run of members (0, 1) into ``out_dir`` stopped by KeyboardInterrupt at ``at_step``."""

    def interrupt(info):
        if info["step"] == at_step:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(data, seeds=(0, 1), out_dir=out_dir, callback=interrupt, **options)


def test_resume_equals_uninterrupted(data, tmp_path, monkeypatch):
    options = dict(epochs=3, checkpoint_every=4)
    reference = run(data, seeds=(0, 1), **options)
    interrupted_run(data, tmp_path, 10, **options)
    manager = ocp.CheckpointManager(tmp_path / train.CHECKPOINT_DIR)
    assert manager.latest_step() == 8  # the step-10 interrupt lost steps 9 and 10
    assert not [p for p in (tmp_path / train.CHECKPOINT_DIR).iterdir() if "tmp" in p.name]  # only committed steps
    with pytest.raises(ConfigError, match="resume=True"):
        run(data, seeds=(0, 1), out_dir=tmp_path, **options)
    with pytest.raises(ConfigError, match="different seeds"):
        run(data, seeds=(0, 2), out_dir=tmp_path, resume=True, **options)
    def crash(*args, **kwargs):
        raise OSError("disk gone")

    with monkeypatch.context() as patch:  # a crash in the middle of writing the step-12 checkpoint
        patch.setattr(JsonCheckpointHandler, "async_save", crash)
        with pytest.raises(OSError, match="disk gone"):
            run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)
    leftovers = [p.name for p in (tmp_path / train.CHECKPOINT_DIR).iterdir()]
    assert "12" not in leftovers and any(name.startswith("12.orbax-checkpoint-tmp") for name in leftovers), leftovers
    assert ocp.CheckpointManager(tmp_path / train.CHECKPOINT_DIR).latest_step() == 8  # step 12 never committed
    resumed = run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)
    assert_trees_close(resumed.variables, reference.variables, atol=1e-6)
    strip = lambda history: [{k: v for k, v in h.items() if k != "samples_per_s"} for h in history]
    assert strip(resumed.history) == strip(reference.history)
    assert resumed.best_epoch == reference.best_epoch
    again = run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)  # finished: nothing left to do
    assert_trees_close(again.variables, reference.variables, atol=0)


def test_ctrl_c_checkpoints_the_step_and_resumes_exactly(data, tmp_path, terminal_sigint):
    options = dict(epochs=3, checkpoint_every=4)
    reference = run(data, seeds=(0, 1), **options)
    before = signal.getsignal(signal.SIGINT)

    def ctrl_c(info):  # a real SIGINT, as from Ctrl-C, arriving during step 10
        if info["step"] == 10:
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(Interrupted, match=r"stopped by SIGINT at step 10 of 18; checkpoint saved in .*--resume"):
        run(data, seeds=(0, 1), out_dir=tmp_path, callback=ctrl_c, **options)
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back
    assert ocp.CheckpointManager(tmp_path / train.CHECKPOINT_DIR).latest_step() == 10  # not 8: nothing lost
    resumed = run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)
    assert_trees_close(resumed.variables, reference.variables, atol=1e-6)
    with pytest.raises(Interrupted, match="at step 3 of 18; nothing saved"):
        run(data, seeds=(0, 1), callback=lambda info: info["step"] == 3 and os.kill(os.getpid(), signal.SIGTERM),
            **options)


def test_two_runs_cannot_share_an_out_dir(data, tmp_path):
    import fcntl  # POSIX, as the lock itself

    with open(tmp_path / train.LOCK_FILE, "a") as other_run:  # as another process training there would
        fcntl.flock(other_run, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ConfigError, match="another training run is using"):
            run(data, out_dir=tmp_path, epochs=1)
        assert not (tmp_path / train.CHECKPOINT_DIR).exists()  # refused before touching checkpoints
    assert run(data, out_dir=tmp_path, epochs=1).history  # free again once the other run ends


def first_nan_step(train_windows, batch_size, steps_per_epoch, epochs, seed=0):
    """1-based step whose batch first contains a NaN, or None."""
    for epoch in range(epochs):
        batches = windowing.iterate_batches(train_windows, batch_size, seed=seed, epoch=epoch)
        for i, idx in zip(range(steps_per_epoch), batches):
            if np.isnan(windowing.gather(train_windows, idx)["inputs"]).any():
                return epoch * steps_per_epoch + i + 1
    return None


def test_nan_batch_stops_naming_step(data, tmp_path):
    for row in range(0, len(data.train.states), 7):  # a poisoned row first met after a checkpoint
        states = data.train.states.copy()
        states[row] = np.nan
        poisoned = data._replace(train=dataclasses.replace(data.train, states=states))
        expected = first_nan_step(poisoned.train, 16, 6, 3)
        if expected is not None and expected > 4:
            break
    assert expected is not None and expected > 4
    with pytest.raises(DivergenceError, match=rf"at step {expected} .*member 0") as info:
        run(poisoned, epochs=3, out_dir=tmp_path, checkpoint_every=2)
    assert f"last good checkpoint at step {2 * ((expected - 1) // 2)}" in str(info.value)
    manager = ocp.CheckpointManager(tmp_path / train.CHECKPOINT_DIR)
    assert manager.latest_step() == 2 * ((expected - 1) // 2)


def test_best_on_validation_kept_and_early_stopping():
    misleading = make_data(shuffled_val=True)
    result = run(misleading, seeds=(0, 1), epochs=10, patience=2)
    val = np.array([h["val_loss_members"] for h in result.history])  # [epochs, K]
    assert result.best_epoch == tuple(int(e) + 1 for e in val.argmin(axis=0))
    assert result.stopped_early and len(result.history) == max(result.best_epoch) + 2 < 10
    for best in set(result.best_epoch):  # the kept variables are those after epoch `best`
        shorter = run(misleading, seeds=(0, 1), epochs=best)
        for k in np.flatnonzero(np.array(result.best_epoch) == best):
            assert_trees_close(ensemble.member(result.variables, k), ensemble.member(shorter.variables, k), atol=1e-5)


def test_model_without_params_is_returned_untrained(data):
    result = train.fit("hold", None, data, train.TrainConfig(epochs=3), seeds=(0, 1), progress=False)
    assert result.history == [] and result.train_seconds == 0.0 and result.variables["params"] == {}
    assert result.variables["consts"]["norm"]["target_std"].shape == (2, 6)


REAL_TCN = with_tcn(end2end.sized_config("tiny"), dropout=0.1)
REAL_OPTIONS = train.TrainConfig(**dict(FAST, epochs=2, max_steps_per_epoch=3, checkpoint_every=2))


def assert_params_match(a, b, learning_rate: float):
    """Equal to float rounding, except where Adam met a gradient that is rounding noise itself.

    A vmapped and a lone matmul round differently; Adam divides by the gradient's magnitude, so a
    near-zero gradient's rounding can move one parameter by a fraction of a step (up to lr). Members
    that mixed data or state would differ everywhere by whole steps; so: at most 1 % of the entries
    off by more than 1e-6, and none by a tenth of a step.
    """
    assert jax.tree.structure(a) == jax.tree.structure(b)
    diff = np.concatenate([np.abs(np.asarray(x) - np.asarray(y)).ravel() for x, y in zip(jax.tree.leaves(a),
                                                                                          jax.tree.leaves(b))])
    assert np.mean(diff > 1e-6) < 0.01 and diff.max() < 0.1 * learning_rate


@pytest.mark.heavy
def test_real_tcn_vmapped_members_equal_separate_runs(data):
    """End2End-TCN (batch norm, dropout) trained as a vmapped pair equals each seed trained alone,
    batch statistics included: nothing but float rounding differs (the biases batch norm cancels
    get no gradient, so Adam cannot blow their rounding noise up). The dropout masks are integer
    hashes of fold_in(member key, step), which no compiler setting changes; the float arithmetic
    is checked as users compile it below."""
    fit = lambda seeds: train.fit("end2end_tcn", REAL_TCN, data, REAL_OPTIONS, seeds, progress=False)  # noqa: E731
    together = fit((0, 1))
    for k in (0, 1):
        member = ensemble.member(together.variables, k)
        alone = ensemble.member(fit((k,)).variables, 0)
        assert_params_match(member["params"], alone["params"], REAL_OPTIONS.learning_rate)
        assert_trees_close(member["batch_stats"], alone["batch_stats"], atol=1e-6)


@pytest.mark.heavy
def test_real_tcn_vmapped_step_equals_separate_steps_as_users_compile_it(data):
    """fit's compiled train step for End2End-TCN with batch norm, compiled with optimisation on:
    a vmapped pair of members stepped on the same batches equals each member stepped alone. The
    states are made under the quick settings (their init runs op by op, each op compiled on its
    own); only the steps are compiled as users compile them. Without dropout: with optimisation
    on, XLA spends about 7 s more per program on the mask generator's loops, and the masks are
    integers (checked above)."""
    config = with_tcn(REAL_TCN, dropout=0.0)
    order = windowing.iterate_batches(data.train, 16, seed=0, epoch=0)
    batches = [windowing.gather(data.train, idx) for _, idx in zip(range(4), order)]
    programs = {seeds: train.step_program("end2end_tcn", config, REAL_OPTIONS, seeds, batches[0], data.norm, 12)
                for seeds in ((0, 1), (0,), (1,))}
    final = {}
    with production_settings():
        for seeds, program in programs.items():
            state = program.state
            for batch in batches:
                state, _ = program.step(state, batch, program.target_std, program.weights)
            final[seeds] = {"params": state["params"], "batch_stats": state["batch_stats"]}
    for k in (0, 1):
        member, alone = ensemble.member(final[(0, 1)], k), ensemble.member(final[(k,)], 0)
        assert_params_match(member["params"], alone["params"], REAL_OPTIONS.learning_rate)
        assert_trees_close(member["batch_stats"], alone["batch_stats"], atol=1e-6)
    moved = jax.tree.map(lambda a, b: not np.allclose(a, b), final[(0, 1)]["params"], programs[(0, 1)].state["params"])
    assert all(jax.tree.leaves(moved))  # the steps trained every parameter


def test_real_tcn_with_dropout_resumes_exactly(data, tmp_path):
    config, options = REAL_TCN, REAL_OPTIONS
    fit = lambda **kw: train.fit("end2end_tcn", config, data, options, (0, 1), progress=False, **kw)  # noqa: E731
    reference = fit()

    def interrupt(info):
        if info["step"] == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit(out_dir=tmp_path, callback=interrupt)
    resumed = fit(out_dir=tmp_path, resume=True)
    assert_trees_close(resumed.variables, reference.variables, atol=1e-6)
    assert np.all(np.isfinite([h["train_loss"] for h in resumed.history]))
    assert resumed.model_name == "end2end_tcn" and resumed.config == config


@pytest.mark.parametrize(
    "field, value, allowed",
    [("schedule", "linear", "constant, cosine, warmup_cosine"), ("loss", "huber", "l1, l2, wl2"),
     ("horizon_weighting", "exp", "uniform, linear")],
)
def test_unknown_option_names_allowed(field, value, allowed):
    with pytest.raises(ConfigError, match=allowed):
        train.TrainConfig(**{field: value})


def test_config_round_trip_and_checks():
    config = train.TrainConfig(loss="wl2", output_weights=(1, 1, 1, 2, 2, 2), horizon_weighting="linear",
                               schedule="warmup_cosine")
    assert train.TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ConfigError, match="output_weights"):
        train.TrainConfig(output_weights=(1.0, 1.0))
    with pytest.raises(ConfigError, match="apply to loss 'wl2' only, not 'l1'"):
        train.TrainConfig(loss="l1", output_weights=(1, 1, 1, 2, 2, 2))
    with pytest.raises(ConfigError, match="not 'l2'"):
        train.TrainConfig(loss="l2", horizon_weighting="linear")
    with pytest.raises(ConfigError, match="unknown field"):
        train.TrainConfig.from_dict({"epoch": 3})
    with pytest.raises(ConfigError, match="batch_size"):
        train.TrainConfig(batch_size=0)


def test_wl2_weights_and_schedules(data):
    wl2 = train.TrainConfig(loss="wl2", output_weights=(0, 0, 0, 1, 1, 1), horizon_weighting="linear")
    weights = train.loss_weights(wl2, 4)
    assert weights.shape == (4, 6) and np.isclose(weights.mean(), 1.0)
    assert np.all(weights[:, :3] == 0) and np.all(np.diff(weights[:, 3]) > 0)
    pred, target = jnp.zeros((2, 4, 6)), jnp.ones((2, 4, 6))
    std = jnp.full((6,), 2.0)
    np.testing.assert_allclose(train.per_window_loss(pred, target, std, "l1", weights), 0.5)
    np.testing.assert_allclose(train.per_window_loss(pred, target, std, "wl2", weights), 0.25, rtol=1e-6)
    schedule = train.make_schedule(train.TrainConfig(learning_rate=1e-3, schedule="warmup_cosine",
                                                     warmup_fraction=0.1), 100)
    assert schedule(0) == 0 and np.isclose(schedule(10), 1e-3) and schedule(100) < 1e-6
    result = run(data, loss="wl2", schedule="cosine", grad_clip=1.0, epochs=1, output_weights=(1, 1, 1, 3, 3, 3))
    assert np.isfinite(result.history[0]["train_loss"])


def _truncate_largest(directory) -> str:
    """Cut the largest file below ``directory`` to half its length (a crash mid-write, a full disk);
    returns its path."""
    path = max((p for p in directory.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return str(path)


def test_resume_falls_back_from_a_truncated_checkpoint_and_says_so(data, tmp_path):
    options = dict(epochs=3, checkpoint_every=4)
    reference = run(data, seeds=(0, 1), **options)
    interrupted_run(data, tmp_path, 10, **options)
    checkpoints = tmp_path / train.CHECKPOINT_DIR
    assert sorted(p.name for p in checkpoints.iterdir()) == ["4", "8"]
    assert all((checkpoints / step / train.CHECKSUM_FILE).is_file() for step in ("4", "8"))
    truncated = _truncate_largest(checkpoints / "8" / "state")
    resumed = run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)  # from step 4
    assert_trees_close(resumed.variables, reference.variables, atol=1e-6)
    assert len(resumed.notes) == 1 and "\n" not in resumed.notes[0], resumed.notes
    assert f"checkpoint step 8 in {checkpoints} is damaged ({truncated}: checksum mismatch" in resumed.notes[0]
    assert resumed.notes[0].endswith("resumed from step 4")
    assert run(data, seeds=(0, 1), **options).notes == ()  # nothing passed over: no notes


def test_resume_with_no_good_checkpoint_is_one_line(data, tmp_path):
    options = dict(epochs=3, checkpoint_every=4)
    interrupted_run(data, tmp_path, 10, **options)
    checkpoints = tmp_path / train.CHECKPOINT_DIR
    _truncate_largest(checkpoints / "8" / "state")
    (checkpoints / "4" / train.CHECKSUM_FILE).unlink()  # as if killed between orbax's commit and the checksums
    with pytest.raises(DataError, match=r"resume: no good checkpoint in .*step 8: .*checksum mismatch.*; "
                                        r"step 4: .*checksums.json missing") as info:
        run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)
    assert "\n" not in str(info.value)


def _damage(directory):
    """Overwrite every file below ``directory`` with bytes no reader accepts (a bad disk, a crash)."""
    for path in directory.rglob("*"):
        if path.is_file():
            path.write_bytes(b"\x00garbage" * 4)


def test_resume_passes_over_a_checkpoint_orbax_cannot_read(data, tmp_path):
    """Checksums that match files orbax cannot decode (damaged before they were recorded): the
    checkpoint is passed over too."""
    options = dict(epochs=3, checkpoint_every=4)
    reference = run(data, seeds=(0, 1), **options)
    interrupted_run(data, tmp_path, 10, **options)
    step_dir = tmp_path / train.CHECKPOINT_DIR / "8"
    _damage(step_dir / "state")
    checksums = fileio.tree_checksums(step_dir, exclude=(train.CHECKSUM_FILE,))
    fileio.write_json(step_dir / train.CHECKSUM_FILE, checksums)
    resumed = run(data, seeds=(0, 1), out_dir=tmp_path, resume=True, **options)  # from step 4
    assert_trees_close(resumed.variables, reference.variables, atol=1e-6)
    assert len(resumed.notes) == 1 and "step 8" in resumed.notes[0] and "unreadable" in resumed.notes[0]


def test_defaults_come_from_the_recipe():
    default = train.TrainConfig()
    for field in ("epochs", "batch_size", "learning_rate", "weight_decay", "schedule", "loss", "patience",
                  "max_steps_per_epoch"):
        assert getattr(default, field) == getattr(recipes.DEFAULT, field), field
    quick = train.TrainConfig.from_recipe(recipes.DEFAULT)
    # a recipe's budget is in steps; TrainConfig() counts epochs (TrainConfig(epochs=3) means 3 passes)
    assert quick.steps == recipes.DEFAULT.steps and default.steps is None
    assert dataclasses.replace(quick, steps=None, eval_batch_size=None) == default
    test = train.TrainConfig.from_recipe("test", seed=3, epochs=2)
    assert (test.batch_size, test.steps) == (recipes.recipe("test").batch_size, recipes.recipe("test").steps)
    assert (test.seed, test.epochs) == (3, 2)


@pytest.mark.parametrize("n_train, steps, validations, expected", [
    (16 * 40, 12, 4, (4, 3)),      # a large set: periods of steps / validations batches, less than a pass
    (16 * 2, 12, 4, (6, 2)),       # a small one: periods of one pass, as many as the steps need
    (16 * 40, 10, 4, (4, 3)),      # rounded up to whole periods
])
def test_steps_become_validation_periods(n_train, steps, validations, expected):
    config = train.TrainConfig(steps=steps, validations=validations, batch_size=16).periods(n_train)
    assert (config.epochs, config.max_steps_per_epoch) == expected
    assert config.epochs * config.max_steps_per_epoch >= steps
    assert train.TrainConfig(epochs=3, batch_size=16).periods(n_train).epochs == 3  # no steps: unchanged
    with pytest.raises(ConfigError, match="unknown recipe 'fast'"):
        train.TrainConfig.from_recipe("fast")
    with pytest.raises(ConfigError, match="unknown field.s. epoch "):
        train.TrainConfig.from_recipe("quick", epoch=3)


def test_one_cache_serves_named_and_built_models():
    """A model name and config, or a built Model, map to one set of compiled steps, whatever the
    settings the steps do not depend on; a setting they do depend on builds new ones."""
    from quadtcn.train import step

    base = train.TrainConfig(**dict(FAST, epochs=2))
    named = step.compiled("end2end_tcn", REAL_TCN, base, 12)
    again = step.compiled("end2end_tcn", REAL_TCN, dataclasses.replace(base, epochs=7, seed=3, patience=2), 40)
    assert again is named and named.model.config == REAL_TCN  # constant schedule: the length does not matter
    assert step.compiled("end2end_tcn", REAL_TCN, dataclasses.replace(base, learning_rate=1e-3), 12) is not named
    assert step.compiled(TINY, None, base, 12).model is TINY
    with pytest.raises(ConfigError, match="already built; pass config=None"):
        step.compiled(TINY, TinyConfig(width=8), base, 12)


def test_warm_start_continues_from_the_given_variables(data):
    first = run(data, epochs=2)
    # a learning rate that moves nothing: the result is the warm start itself, not a fresh init
    kept = run(data, seeds=(5,), epochs=1, learning_rate=1e-12, init_variables=first.variables)
    assert_trees_close(kept.variables["params"], first.variables["params"])
    fresh = run(data, seeds=(5,), epochs=1, learning_rate=1e-12)
    assert not np.allclose(fresh.variables["params"]["Dense_0"]["kernel"], first.variables["params"]["Dense_0"]["kernel"])
    # training on from it starts where it ended: its first validation is the warm start's last best
    warm = run(data, epochs=1, init_variables=first.variables)
    assert warm.initial_val_loss[0] == pytest.approx(min(h["val_loss"] for h in first.history), rel=1e-4)
    with pytest.raises(ConfigError, match="init_variables hold"):
        run(data, seeds=(0, 1), epochs=1, init_variables=first.variables)  # one member given for two


def test_a_checkpoint_from_before_a_renamed_option_still_resumes(tmp_path):
    """Checkpoints record the model config; one written as anchor_form="learned_gain" (the old name of
    "ramp_gain") matches the same run today, and a config that really differs is still refused."""
    from quadtcn.models import build
    from quadtcn.train import checkpoint

    model = build("end2end_tcn", end2end.End2EndConfig(tcn=TCNConfig(widths=(4,), dilations=(1,))))
    ident = checkpoint.identity(model, train.TrainConfig(steps=2), [0], 1, 10)
    old = dict(ident, config=dict(ident["config"], anchor_form="learned_gain"))
    mgr = ocp.CheckpointManager(tmp_path)
    checkpoint._check_identity(old, ident, 1, mgr)
    with pytest.raises(ConfigError, match="different config"):
        checkpoint._check_identity(dict(ident, config=dict(ident["config"], anchor_form="ramp")), ident, 1, mgr)
    # a hybrid's checkpoint from before the configs held a TCNConfig: its fields flat, "blocks" for the count
    hybrid = build("motor_hybrid", with_tcn(default_config("motor_hybrid", "tiny"), dilations=(1,)))
    now = checkpoint.identity(hybrid, train.TrainConfig(steps=2), [0], 1, 10)
    trunk = {k: v for k, v in now["config"]["tcn"].items() if k not in ("widths", "bn_momentum", "bn_epsilon")}
    flat = {**{k: v for k, v in now["config"].items() if k != "tcn"}, **trunk, "blocks": 2, "widths": []}
    checkpoint._check_identity(dict(now, config=flat), now, 1, mgr)
    with pytest.raises(ConfigError, match="different config"):
        checkpoint._check_identity(dict(now, config=dict(flat, blocks=3)), now, 1, mgr)


def test_consistent_gain_asks_for_a_gain_over_the_flights_not_on_one():
    start = np.ones(5)
    assert selection.consistent_gain(start, np.full(5, 0.5))[0]
    assert not selection.consistent_gain(start, np.array([0.2, 1.1, 1.05, 0.95, 1.1]))[0]  # one lucky flight
    assert selection.consistent_gain(np.ones(1), np.array([0.9]))[0]  # one flight: no spread, any gain
    assert not selection.consistent_gain(np.ones(1), np.array([1.1]))[0]


def test_a_member_whose_gain_is_one_flights_keeps_its_start():
    """keep_start_unless_consistent on programs whose per-flight error is a parameter: member 0
    gains on every validation flight and keeps its best, member 1 gains on one and reverts."""
    val = make_data(n_val=(40, 40, 40)).val

    class Steps:  # the loop's eval and load: the error of flight g is params["w"][k, g] per window
        load = staticmethod(lambda rows, n: rows(slice(None)))

        @staticmethod
        def eval(variables, batch, mask):
            return variables["params"]["w"] * jnp.sum(mask, axis=0)

    start = {"params": {"w": jnp.ones((2, 3))}, "batch_stats": {}, "consts": {}}
    best = jnp.array([[0.5, 0.6, 0.5], [0.1, 1.2, 1.2]])
    state = {"best": {"params": {"w": best}, "batch_stats": {}}, "consts": {}}
    run = checkpoint.Run.fresh(2)._replace(best_epoch=[3, 3])
    config = train.TrainConfig(batch_size=16)
    state, run, notes = selection.keep_start_unless_consistent(state, run, start, val, Steps, config, None)
    np.testing.assert_array_equal(state["best"]["params"]["w"], np.array([[0.5, 0.6, 0.5], [1, 1, 1]], np.float32))
    assert run.best_epoch == [3, 0] and len(notes) == 1 and notes[0].startswith("member 1: kept its start")
