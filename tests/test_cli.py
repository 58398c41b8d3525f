"""The quadtcn command: simulate, inspect, errors with exit status 2, the experiment alias."""

import argparse
import json
import os
import signal

import numpy as np
import pytest

import quadtcn
from quadtcn import cli, recipes
from quadtcn.data import readers

# tiny models trained a few steps; one worker runs the module, so its module fixture is made once
pytestmark = [pytest.mark.usefixtures("quick_compiles"), pytest.mark.xdist_group("cli")]


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "flights"
    # the test budget's flight count and length: the simulator compiled for it serves here too
    assert cli.main(["simulate", "--out", str(out), "--flights", "6", "--seconds", "8", "--seed", "1"]) == 0
    return out


def train_args(data, out) -> list[str]:
    """A tiny End2End-TCN trained 4 steps on ``data`` into ``out``, the flags over the test recipe."""
    return ["train", "--model", "end2end_tcn", "--size", "tiny", "--data", str(data), "--out", str(out),
            "--past", "16", "--future", "0.2s", "--recipe", "test", "--epochs", "1", "--batch-size", "8",
            "--stride", "20", "--no-progress"]


def test_simulate_writes_a_csv_folder_the_reader_reads(sim_dir):
    result = readers.load_flights(sim_dir)
    assert [f.name for f in result.flights] == [f"sim_{i:02d}" for i in range(6)]
    assert result.dt == pytest.approx(0.01)
    assert len(result.flights[0]) == 800


def test_inspect_lists_flights_and_ranges(sim_dir, capsys):
    assert cli.main(["inspect", str(sim_dir)]) == 0
    out = capsys.readouterr().out
    assert "6 flights at 100 Hz" in out and "sim_01: 800 samples, 8.00 s" in out
    assert "vx:" in out and "u4:" in out


def test_inspect_names_the_corrupted_file(sim_dir, tmp_path, capsys):
    folder = tmp_path / "mixed"
    folder.mkdir()
    for f in sim_dir.iterdir():
        (folder / f.name).write_text(f.read_text())
    lines = (folder / "sim_01.csv").read_text().splitlines()
    cells = lines[5].split(",")
    cells[3] = "garbage"
    lines[5] = ",".join(cells)
    (folder / "sim_01.csv").write_text("\n".join(lines) + "\n")
    assert cli.main(["inspect", str(folder)]) == 2
    out = capsys.readouterr().out
    assert "5 flights" in out
    problem = [line for line in out.splitlines() if line.startswith("problem:")]
    assert len(problem) == 1 and "sim_01.csv" in problem[0] and "garbage" in problem[0] and "line 6" in problem[0]


def test_inspect_rate_resamples_and_a_bad_rate_is_exit_2(sim_dir, capsys):
    assert cli.main(["inspect", str(sim_dir), "--rate", "50"]) == 0
    out = capsys.readouterr().out
    assert "6 flights at 50 Hz" in out and "resampled to 50 Hz (given) from rows at 100 Hz" in out
    assert cli.main(["inspect", str(sim_dir), "--rate", "-5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "sample rate must be a positive number of Hz, got -5" in err


def test_missing_path_is_one_line_and_exit_2(tmp_path, capsys):
    assert cli.main(["inspect", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "nope" in err


def test_experiment_says_where_the_experiments_are(capsys):
    assert cli.main(["experiment", "table1_comparison", "--seeds", "3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "python -m experiments.table1_comparison" in err


def test_train_then_evaluate(sim_dir, tmp_path, capsys, monkeypatch):
    from quadtcn import evaluate

    bars = []  # the progress argument of every predict_windows call: --no-progress must reach it
    real_predict_windows = evaluate.predict_windows
    monkeypatch.setattr(evaluate, "predict_windows",
                        lambda *a, progress=None, **k: bars.append(progress) or real_predict_windows(*a, **k))
    out = tmp_path / "run"
    args = train_args(sim_dir, out)
    assert cli.main(args) == 0
    trained = json.loads((out / "evaluation.json").read_text())  # scored on the test windows beside hold
    assert "| hold |" in capsys.readouterr().out and trained["n_windows"] > 0
    assert trained["ratio_to_hold"]["vel 0.20 s"] == pytest.approx(trained["mse_velocity"][19] / trained["hold"]["mse_velocity"][19])
    bars.clear()
    saved_config = json.loads((out / "model" / "model.json").read_text())["train_config"]
    test = recipes.RECIPES["test"]
    assert (saved_config["epochs"], saved_config["batch_size"]) == (1, 8)  # the flags override the recipe ...
    assert saved_config["learning_rate"] == test.learning_rate  # ... which gives the rest
    assert saved_config["max_steps_per_epoch"] == test.max_steps_per_epoch and saved_config["loss"] == test.loss
    capsys.readouterr()
    report = tmp_path / "eval" / "errors.json"
    assert cli.main(["evaluate", str(out / "model"), "--data", str(sim_dir), "--stride", "50", "--json", str(report)]) == 0
    table = capsys.readouterr().out
    assert "| end2end_tcn |" in table and "vel 0.01 s" in table
    record = json.loads(report.read_text())
    assert record["model"] == "end2end_tcn" and record["future_steps"] == 20 and record["past_steps"] == 16
    assert len(record["mse_velocity"]) == 20 and len(record["mse_body_rate"]) == 20
    assert record["n_windows"] > 0 and record["flights"] == [f"sim_{i:02d}" for i in range(6)]
    assert table.splitlines()[0].count("0.20 s") == 2  # 0.45 s and 0.90 s are past F = 20: one column pair
    # hold-last-state beside it, on the same windows, and the ratio a user reads the model by
    assert "| hold |" in table and "end2end_tcn / hold (MSE ratio" in table
    hold, ratio = record["hold"], record["ratio_to_hold"]
    assert len(hold["mse_velocity"]) == 20 and set(ratio) == {"vel 0.01 s", "rate 0.01 s", "vel 0.20 s", "rate 0.20 s"}
    assert ratio["vel 0.20 s"] == pytest.approx(record["mse_velocity"][19] / hold["mse_velocity"][19])
    assert hold["mse_velocity"][0] < hold["mse_velocity"][19]  # holding drifts from the truth along the horizon
    # predict: the same windows' predictions, each placed in its flight, reproducing evaluate's errors
    preds = tmp_path / "preds.npz"
    assert cli.main(["predict", str(out / "model"), "--data", str(sim_dir), "--stride", "50", "--out", str(preds),
                     "--no-progress"]) == 0
    assert callable(bars[0]) and bars[1:] == [None, None]  # evaluate with a bar (its hold without), predict without
    saved = np.load(preds)
    assert saved["pred"].shape == (record["n_windows"], 20, 6) and list(saved["columns"]) == ["p", "q", "r", "vx", "vy", "vz"]
    np.testing.assert_allclose(((saved["pred"] - saved["target"])[..., 3:] ** 2).mean(axis=(0, 2)),
                               record["mse_velocity"], rtol=1e-4)
    flight = readers.load_flights(sim_dir).flights[1]
    n = int(np.flatnonzero(saved["flight"] == flight.name)[0])
    row = int(saved["t0_row"][n])
    assert saved["t0"][n] == pytest.approx(flight.t[row])
    np.testing.assert_allclose(saved["target"][n, :, :3], flight.body_rate[row + 1:row + 21], rtol=1e-6)
    # a finished run resumes to the same end without retraining
    assert cli.main(args + ["--resume"]) == 0


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = cli._parser()
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_every_subcommand_takes_no_progress():
    """Every subcommand but the experiment alias (whose experiments take it themselves) has --no-progress."""
    required = {"simulate": ["--out", "o"], "inspect": ["p"], "train": ["--model", "m", "--out", "o"],
                "evaluate": ["d"], "predict": ["d", "--out", "o"], "identify": ["--out", "o"],
                "export": ["d", "--out", "o"]}
    assert set(_subcommands()) == {*required, "experiment"}
    for name, argv in required.items():
        assert cli._parser().parse_args([name, *argv, "--no-progress"]).no_progress, name
        assert not cli._parser().parse_args([name, *argv]).no_progress, name


def test_train_takes_its_defaults_from_the_recipe():
    args = cli._parser().parse_args(["train", "--model", "m", "--out", "o"])
    assert args.recipe == recipes.DEFAULT.name and (args.epochs, args.batch_size, args.learning_rate, args.stride) == (None,) * 4
    assert cli._parser().parse_args(["train", "--model", "m", "--out", "o", "--recipe", "paper"]).recipe == "paper"
    help_text = _subcommands()["train"].format_help()
    for name, recipe in recipes.RECIPES.items():
        assert f"{name} {recipe.epochs}" in " ".join(help_text.split())


def test_a_dataset_too_short_for_the_window_names_its_flights(sim_dir, tmp_path, capsys):
    """Every flight too short: each named with its samples, and the window; too few long ones: which are usable."""
    base = ["train", "--model", "hold", "--data", str(sim_dir), "--out", str(tmp_path / "run")]
    assert cli.main(base + ["--past", "600", "--future", "300"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert "600 past + 300 future = 900 samples" in err and all(f"sim_0{i} (800)" in err for i in range(6))
    folder = tmp_path / "mixed"
    folder.mkdir()
    for name in ("sim_00.csv", "sim_01.csv"):
        (folder / name).write_text((sim_dir / name).read_text())
    short = (sim_dir / "sim_02.csv").read_text().splitlines()
    (folder / "sim_02.csv").write_text("\n".join(short[:101]) + "\n")  # header and 100 rows
    assert cli.main(["train", "--model", "hold", "--data", str(folder), "--out", str(tmp_path / "run2")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot fill train, val and test" in err and "sim_00, sim_01" in err
    assert "sim_02: left out, 100 samples is shorter than one window (64 past + 90 future = 154)" in err


def test_ctrl_c_in_train_is_one_line_and_exit_130(sim_dir, tmp_path, capsys, monkeypatch, terminal_sigint):
    from quadtcn import train

    real_fit = train.fit

    def fit_then_ctrl_c(*args, **kwargs):  # a SIGINT during the second step, as from Ctrl-C
        kwargs["callback"] = lambda info: info["step"] == 2 and os.kill(os.getpid(), signal.SIGINT)
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(train, "fit", fit_then_ctrl_c)
    out = tmp_path / "run"
    args = train_args(sim_dir, out)  # test_train_then_evaluate's run (4 steps): its compiled programs serve here
    assert cli.main(args) == 130
    err = capsys.readouterr().err
    assert err.startswith("interrupted: training stopped by SIGINT at step 2 of ") and err.count("\n") == 1
    assert "--resume" in err and not (out / "model").exists()
    monkeypatch.setattr(train, "fit", real_fit)
    assert cli.main(args + ["--resume"]) == 0 and (out / "model" / "model.json").exists()


@pytest.mark.heavy
def test_a_hybrid_trained_alone_corrects_physics_sysid_trained_as_it_is(sim_dir, tmp_path):
    """The one prior rule (``workflows.hybrid_prior``): without a Table I row to take, ``quadtcn
    train`` first trains physics_sysid into out/prior with the run's training, and the hybrid
    integrates its member 0."""
    from quadtcn import identify, saving

    out = tmp_path / "hybrid"
    args = [a if a != "end2end_tcn" else "motor_hybrid" for a in train_args(sim_dir, out)]
    assert cli.main(args) == 0
    prior = saving.load(out / "prior")
    assert prior.metadata["model_name"] == "physics_sysid"
    assert prior.metadata["train_config"] == saving.load(out).metadata["train_config"]  # trained as the run trains
    expected = identify.vehicle_from_variables(prior.config.physics.vehicle, prior.variables, member=0)
    assert saving.load(out).vehicle == expected


# ---------------------------------------------------------------- inspect on logs of streams


def _crazyflie_log(path, **options):
    """A 3 s Crazyflie micro-SD log written by the tests' writer (``write_crazyflie``)."""
    import write_crazyflie
    from logflight import log_flight
    from quadtcn.data.flight import from_table

    flight = log_flight(seconds=3.0)
    if options.pop("position_zero", False):
        table = flight.table()
        table[:, 4:7] = 0.0
        flight = from_table(flight.name, table)
    write_crazyflie.write_log(path, flight, **options)
    return path


@pytest.mark.parametrize("options, lacking", [
    (dict(omit=tuple(f"motor.m{i}" for i in range(1, 5))), "no motor outputs: none of motor.m1..m4"),
    (dict(command_scale=0.0), "no flight: motors never above idle (every command <= 0"),
    (dict(position_zero=True), "no flight: position never valid (0 at every sample"),
])
def test_inspect_lists_a_log_without_a_flight_and_exits_0(tmp_path, capsys, options, lacking):
    log = _crazyflie_log(tmp_path / "log00", **options)
    assert cli.main(["inspect", str(log)]) == 0
    out = capsys.readouterr().out
    assert "  stream fixedFrequency (stateEstimate.qx, " in out and "  attitude  <- fixedFrequency: " in out
    assert lacking in out
    # train refuses it with one line
    assert cli.main(train_args(log, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(log) in err


def test_inspect_says_when_the_slowest_stream_is_far_below_the_rate(tmp_path, capsys):
    log = _crazyflie_log(tmp_path / "log00")
    assert cli.main(["inspect", str(log), "--rate", "1000"]) == 0
    out = capsys.readouterr().out
    assert "flight: every channel found; motors above idle over" in out
    assert "Hz, resampled to 1000 Hz: 90% of its grid samples are interpolated" in out
    assert cli.main(["inspect", str(log)]) == 0
    assert "interpolated" not in capsys.readouterr().out.split("left out or cut")[0]


def test_inspect_real_crazyflie_logs_exit_0(tmp_path, capsys):
    """A folder of the two real Crazyflie logs (tests/data/crazyflie/SOURCE.md)."""
    import shutil

    from conftest import real_log

    folder = tmp_path / "crazyflie"
    folder.mkdir()
    for name in ("tinympc_log00", "bitcraze_log06"):
        shutil.copy(real_log("crazyflie", name), folder / name)
    assert cli.main(["inspect", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "tinympc_log00 (crazyflie):" in out and "bitcraze_log06 (crazyflie):" in out
    assert "  body_rate <- estGyroscope: gyro.x,gyro.y,gyro.z: 7930 samples" in out
    assert "no motor outputs" in out and "no flight: no stream for position, velocity, commands" in out


def _bench_log(path, omit):
    """A 3 s PX4 ULog (``write_ulog``) or ArduPilot DataFlash log (``write_dataflash``) without the
    topics / messages ``omit``."""
    from logflight import log_flight

    flight = log_flight(seconds=3.0)
    if path.suffix == ".ulg":
        pytest.importorskip("pyulog")
        import write_ulog

        return write_ulog.write_ulog(flight, path, omit=omit)
    pytest.importorskip("pymavlink")
    import write_dataflash

    types = tuple(t for t in ("ATT", "XKF1", "IMU", "RCOU") if t not in omit)
    return write_dataflash.write_bin(flight, path, types=types)


@pytest.mark.parametrize("name, omit, lacking, stream", [
    ("bench.ulg", ("actuator_outputs",), "no motor outputs: no topic actuator_motors or actuator_outputs",
     "  stream vehicle_attitude: "),
    ("bench.ulg", ("vehicle_local_position",), "no position: no topic vehicle_local_position",
     "  stream actuator_outputs: "),
    ("bench.bin", ("RCOU",), "no motor outputs: no RCOU messages", "  stream XKF1[1]: "),
    ("bench.bin", ("XKF1",), "no position: no XKF1 or NKF1 messages", "  stream RCOU: "),
], ids=["ulog no motors", "ulog no position", "dataflash no motors", "dataflash no position"])
def test_inspect_lists_a_ulog_or_dataflash_log_without_a_channel_and_exits_0(tmp_path, capsys, name, omit,
                                                                             lacking, stream):
    log = _bench_log(tmp_path / name, omit)
    assert cli.main(["inspect", str(log)]) == 0
    out = capsys.readouterr().out
    assert stream in out and lacking in out
    assert "no flight: no stream for " in out and "(the notes above say what was looked for)" in out
    # train refuses it with one line naming the file
    assert cli.main(train_args(log, tmp_path / "run")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(log) in err and "no stream for" in err


def test_inspect_real_ulog_logs_exit_0(capsys):
    """tests/data/ulog/SOURCE.md: a PX4 v1.8 bench log (position never valid, motors disarmed) and a v1.14 flight."""
    pytest.importorskip("pyulog")
    from conftest import real_log

    for log in ("sample_appended_multiple.ulg", "sample_px4_events.ulg"):
        assert cli.main(["inspect", str(real_log("ulog", log))]) == 0, log
    out = capsys.readouterr().out
    assert "  stream vehicle_attitude: 306 samples" in out
    assert "no flight: position never valid (95 samples, none finite)" in out
    assert "flight: every channel found; motors above idle over" in out


def test_a_saved_ensemble_keeps_its_spread_calibration_and_evaluate_uses_it(sim_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(train_args(sim_dir, out) + ["--seeds", "2"]) == 0
    predictor = quadtcn.load(out / "model")
    scale = predictor.spread_scale  # fitted on the validation windows when it was saved
    assert scale.shape == (20, 6) and np.all(scale > 0) and not np.allclose(scale, 1.0)
    batch = quadtcn.gather(quadtcn.make_windows(readers.load_flights(sim_dir).flights[:1],
                                                quadtcn.WindowSpec(16, 20)), np.arange(4))
    members = np.asarray(predictor.predict_members(batch))
    _, std = predictor.predict_with_spread(batch)
    np.testing.assert_allclose(std, members.std(axis=1) * scale, rtol=1e-4, atol=1e-7)
    report = tmp_path / "errors.json"
    assert cli.main(["evaluate", str(out / "model"), "--data", str(sim_dir), "--stride", "50", "--json", str(report)]) == 0
    record = json.loads(report.read_text())
    np.testing.assert_allclose(record["spread_scale"], scale, rtol=1e-6)
    assert record["coverage_2sigma"] != record["raw_coverage_2sigma"]  # scored with the calibrated spread
