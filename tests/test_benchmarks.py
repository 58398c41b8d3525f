"""The speed programs in benchmarks/: each main runs end to end on tiny settings and writes its JSON schema.

These check the programs and their output format, not the speed (see benchmarks/README.md).
"""

import json
import math

import jax
import numpy as np
import pytest

from benchmarks import common, forward_rate, jacobian_rate, rollout_rate, sim_rate, step_cost, tables, train_rate

TINY_WINDOW = ["--past", "8", "--future", "4"]
# tiny settings: compiling, not running, takes the time (the tests check the programs, not the speed)
pytestmark = pytest.mark.usefixtures("quick_compiles")


@pytest.fixture(autouse=True)
def _matmul_precision_restored():
    """Each program's main sets the process's matmul precision (``common.configure``), as a program
    may; here the worker goes on with other tests, whose compiled programs are keyed on the setting
    (left changed, every program compiled before would compile again, at other numerics)."""
    previous = jax.config.jax_default_matmul_precision
    yield
    jax.config.update("jax_default_matmul_precision", previous)


def positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def read(path):
    return json.loads(path.read_text())


def test_forward_rate_json(tmp_path, capsys):
    path = tmp_path / "forward.json"
    forward_rate.main(["--sizes", "tiny", "--calls", "5", "--batch", "3", "--matmul-n", "64", "--json", str(path),
                       *TINY_WINDOW])
    out = read(path)
    assert {"machine", "device", "matmul_gflops", "sizes"} <= set(out)
    assert out["device"].startswith("cpu") and positive(out["matmul_gflops"])
    (row,) = out["sizes"]
    assert {"name", "params", "flops_per_window", "batch1_hz_median", "batch1_p99_ms", "batch256_windows_per_s",
            "fraction_of_matmul"} <= set(row)
    assert row["name"] == "tiny" and row["params"] == forward_rate.param_count(
        "end2end_tcn", forward_rate.default_config("end2end_tcn", size="tiny"))
    # XLA counts at least the convolutions' multiply-adds over the taps inside the sequence (not the
    # causal zero padding): "tiny" is blocks of width 8, kernel 5, dilations 1, 2, 4, 8, on 12 positions
    valid = {d: sum(min(5, t // d + 1) for t in range(12)) for d in (1, 2, 4, 8)}
    macs = 16 * 8 * valid[1] + 8 * 8 * (valid[2] + valid[4] + valid[8]) + 8 * 8 * sum(valid.values())
    assert 2 * macs <= row["flops_per_window"] < 4 * macs
    assert all(positive(row[k]) for k in ("batch1_hz_median", "batch1_p99_ms", "batch256_windows_per_s",
                                           "fraction_of_matmul"))
    assert row["batch1_p99_ms"] >= 1e3 / row["batch1_hz_median"] - 1e-9  # p99 is not below the median
    # median of per-call ratios to the adjacent matmul: close to the ratio of the medians
    ratio_of_medians = row["batch256_gflops"] / row["matmul_gflops_adjacent"]
    assert 0.5 < row["fraction_of_matmul"] / ratio_of_medians < 2.0
    assert row["batch256_gflops"] == pytest.approx(row["batch256_windows_per_s"] * row["flops_per_window"] / 1e9)
    assert "| tiny |" in capsys.readouterr().out  # the markdown table
    # the README's tables are generated from this JSON: its command and commit head the section
    assert out["program"] == "forward_rate" and out["command"].startswith("python -m benchmarks.forward_rate --sizes tiny")
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{tables.START}\nold\n{tables.END}\nafter\n")
    assert tables.main([str(path), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("after\n") and "old" not in text
    assert "### forward_rate" in text and out["command"] in text and "| tiny |" in text
    # --compare: a file against itself is 1.00 on every rate
    assert tables.main([str(path), str(path), "--compare"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| forward_rate")]
    assert rows and all("| 1.00 |" in line for line in rows)


def test_rollout_rate_json(tmp_path, capsys):
    path = tmp_path / "rollout.json"
    rollout_rate.main(["--batches", "1,3", "--models", "motor_hybrid", "--sizes", "tiny", "--quick",
                       "--seconds", "0.05", "--json", str(path), *TINY_WINDOW])
    out = read(path)
    assert {"machine", "device", "rollouts"} <= set(out)
    rows = out["rollouts"]
    assert [(r["model"], r["batch"]) for r in rows] == [("physics", 1), ("physics", 3), ("motor_hybrid@tiny", 1),
                                                        ("motor_hybrid@tiny", 3)]
    assert all(positive(r["windows_per_s"]) for r in rows)
    assert "| motor_hybrid@tiny | 3 |" in capsys.readouterr().out


def test_jacobian_rate_json(tmp_path, capsys):
    path = tmp_path / "jacobian.json"
    jacobian_rate.main(["--models", "physics,end2end_tcn@tiny", "--quick", "--seconds", "0.05", "--json", str(path),
                        *TINY_WINDOW])
    rows = read(path)["jacobians"]
    assert [r["model"] for r in rows] == ["physics", "end2end_tcn@tiny"]
    assert all(positive(r[k]) for r in rows for k in ("predict_ms", "jacfwd_ms", "jacrev_ms"))
    assert all(0 <= r["jac_max_abs_diff"] < 1e-4 for r in rows)  # forward and reverse mode agree
    assert "| end2end_tcn@tiny |" in capsys.readouterr().out


def test_rollout_quick_skips_big_hybrid_batches_only():
    planned = rollout_rate.cases((1, 256, 4096), quick=True)
    assert ("physics", None, 4096) in planned
    assert not [c for c in planned if c[0] != "physics" and c[2] == 4096]
    assert {(c[0], c[1]) for c in planned if c[0] != "physics"} == {
        (n, s) for n in rollout_rate.HYBRIDS for s in ("quick", "5")}


def test_train_rate_json(tmp_path):
    path = tmp_path / "train.json"
    train_rate.main(["--size", "tiny", "--batch", "4", "--steps", "1", "--ensemble", "1,2", "--matmul-n", "64",
                     "--json", str(path), *TINY_WINDOW])
    out = read(path)
    assert {"machine", "matmul_gflops", "samples_per_s", "train_gflops", "ensemble"} <= set(out)
    assert [r["k"] for r in out["ensemble"]] == [1, 2]
    assert all(positive(r["wall_s"]) for r in out["ensemble"])
    assert positive(out["samples_per_s"]) and positive(out["train_gflops"]) and positive(out["fraction_of_matmul"])
    assert out["samples_per_s"] == pytest.approx(4 / out["ensemble"][0]["wall_s"])
    # the two-member step does about twice the arithmetic of the one-member step
    ratio = out["ensemble"][1]["step_flops"] / out["ensemble"][0]["step_flops"]
    assert 1.5 < ratio < 2.5


@pytest.mark.heavy
def test_step_cost_json(tmp_path, capsys):
    path = tmp_path / "cost.json"
    # one model, the flag's: End2End-TCN's train step is timed by test_train_rate_json
    step_cost.main(["--models", "motor_hybrid", "--steps", "1", "--batch", "2", "--size", "tiny",
                    "--hybrid-train-mode", "segments,multi_step", "--json", str(path), *TINY_WINDOW])
    out = read(path)
    assert out["size"] == "tiny"
    assert [(r["model"], r["mode"]) for r in out["rows"]] == [("motor_hybrid", "segments"), ("motor_hybrid", "multi_step")]
    assert all(positive(r["step_s"]) and r["ratio"] == pytest.approx(r["step_s"] / r["recipe_step_s"])
               for r in out["rows"])
    assert out["hybrid_train_modes"] == ["segments", "multi_step"] and "steps_within" not in out  # a subset: no budget
    assert "hybrids segments, multi_step" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        step_cost.main(["--models", "motor_hybrid", "--hybrid-train-mode", "both"])


def test_timing_helpers():
    times = common.time_calls(lambda: np.zeros(3), 7, warmup=1)
    assert times.shape == (7,) and (times >= 0).all()
    assert common.p99([1.0] * 99 + [100.0]) > common.median([1.0] * 99 + [100.0]) == 1.0
    batch = common.synthetic_batch(2, past=5, future=3)
    assert batch["inputs"].shape == (2, 8, 16) and (batch["inputs"][:, 5:, :12] == 0).all()
    assert (batch["last_state"] == batch["past_states"][:, -1]).all()
    table = common.markdown_table([{"a": 1.5, "b": None}], [("a", "A", ".1f"), ("b", "B", "d")])
    assert table.splitlines()[-1] == "| 1.5 | - |"


@pytest.mark.heavy
def test_mpc_rate_json(tmp_path, capsys):
    from benchmarks import mpc_rate

    path = tmp_path / "mpc.json"
    mpc_rate.main(["--models", "physics,end2end_tcn@tiny", "--ks", "4,8", "--quick", "--shared-past", "both",
                   "--matmul-n", "128", "--json", str(path), *TINY_WINDOW])
    out = read(path)
    assert "machine" in out
    rows = out["points"]
    assert [(r["model"], r["size"], r["k"], r["shared_past"]) for r in rows] == [
        ("physics", None, 4, False), ("physics", None, 8, False), ("end2end_tcn", "tiny", 4, False),
        ("end2end_tcn", "tiny", 8, False), ("end2end_tcn", "tiny", 4, True), ("end2end_tcn", "tiny", 8, True)]
    assert all(positive(r["steps_per_s"]) and r["p99_ms"] >= r["p50_ms"] > 0 for r in rows)
    # the bound: the predictor's work at the machine's matmul rate; more candidates, more work; none
    # for the physics rollout (a loop, whose body XLA's cost analysis counts once)
    assert positive(out["matmul_gflops"]) and all(positive(r["matmul_bound_steps_per_s"]) for r in rows[2:])
    assert all(r["predictor_gflop"] is None and r["matmul_bound_steps_per_s"] is None for r in rows[:2])
    assert all(positive(r["predictor_ms"]) for r in rows)
    assert rows[3]["predictor_gflop"] > rows[2]["predictor_gflop"] > 0
    assert len(out["notes"]) == 1 and out["notes"][0].startswith("physics")  # physics has no shared past
    assert "| end2end_tcn | tiny | 8 |" in capsys.readouterr().out


def test_conv_forms_json(tmp_path, capsys):
    from benchmarks import conv_forms

    path = tmp_path / "conv.json"
    conv_forms.main(["--quick", "--width", "3", "--kernel", "2", "--dilation", "2", "--matmul-n", "128", "--json", str(path),
                     *TINY_WINDOW])
    out = read(path)
    assert out["program"] == "conv_forms" and "xla_flags" in out and positive(out["matmul_gflops"])
    rows = out["rows"]  # every form at every shape (each checked equal to nwc's output inside the program)
    assert [(r["shape"], r["form"]) for r in rows] == [(s, f) for s in ("mpc", "batch256", "batch1") for f in conv_forms.FORMS]
    assert all(positive(r["gflops"]) and positive(r["fraction_of_matmul"]) for r in rows)
    assert "| mpc | nwc |" in capsys.readouterr().out


def test_sim_rate_json(tmp_path, capsys):
    path = tmp_path / "sim.json"
    sim_rate.main(["--flights", "2", "--seconds", "0.5", "--repeats", "1", "--json", str(path)])
    out = read(path)
    assert [row["plant"] for row in out["plants"]] == ["aero", "rigid"]
    assert all(positive(row["flight_seconds_per_s"]) and row["flights"] == 2 for row in out["plants"])
    assert out["aero_cost_ratio"] == pytest.approx(out["plants"][0]["median_s"] / out["plants"][1]["median_s"])
    assert "cost" in capsys.readouterr().out
