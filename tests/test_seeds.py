"""Members as seeds: mean and spread, resolved differences, the hybrids against their prior, the README block."""

import json

import pytest

from experiments import readme_block, report, run_record, seeds
from quadtcn.errors import DataError

F = 90  # the check horizons 0.45 s and 0.90 s are steps 44 and 89 at 100 Hz


def entry(per_member, steps=100):
    """A results.json model entry whose members all have flat errors ``per_member`` (vel = rate)."""
    members = [[float(v)] * F for v in per_member]
    mean = sum(per_member) / len(per_member)
    out = {"mse_velocity": [mean] * F, "mse_body_rate": [mean] * F, "train_steps": steps}
    if len(per_member) > 1:
        out.update(members_mse_velocity=members, members_mse_body_rate=members)
    return out


def record(models):
    return {"models": models, "dataset": {"dt": 0.01}}


def test_a_difference_resolves_only_beyond_twice_the_spread():
    a, b, c = seeds.Stat(1.0, 0.1, 3), seeds.Stat(1.3, 0.1, 3), seeds.Stat(1.1, 0.05, 3)
    assert seeds.resolved(a, b) and not seeds.resolved(a, c)
    assert not seeds.resolved(a, seeds.Stat(9.0, None, 1))  # one trained draw resolves nothing
    assert seeds.resolved(seeds.Stat(1.0, 0.0, 1), seeds.Stat(2.0, 0.0, 1))  # two deterministic rows


def test_stat_is_the_mean_and_sample_spread_over_members():
    s = seeds.stat(entry([1.0, 2.0, 3.0]), "velocity", 44)
    assert (s.mean, s.spread, s.n) == (2.0, pytest.approx(1.0), 3)
    assert seeds.stat(entry([5.0], steps=0), "velocity", 44) == (5.0, 0.0, 1)  # untrained: no spread
    assert seeds.stat(entry([5.0]), "velocity", 44).spread is None  # trained once: unknown spread


def test_rank_line_names_the_rows_the_seeds_do_not_separate():
    run = record({"end2end_tcn": entry([1.0, 1.1, 0.9]), "lstm_hybrid": entry([1.05, 1.0, 1.1]),
                  "hold": entry([5.0], steps=0)})
    line = seeds.rank_line(run)
    assert line.count("1 of 3 (unresolved against lstm_hybrid)") == 4  # both quantities, both horizons
    run["models"]["lstm_hybrid"] = entry([3.0, 3.1, 2.9])
    assert seeds.rank_line(run).count("1 of 3 (resolved against every other row)") == 4
    run["models"]["end2end_tcn"] = entry([1.0])  # trained once
    assert seeds.rank_line(run).count("1 of 3 (one seed: no difference resolved)") == 4


def test_prior_lines_and_findings_flag_a_hybrid_above_its_prior():
    run = record({"physics_sysid": entry([1.0, 1.0]), "motor_hybrid": entry([0.9, 1.0]),
                  "combined_hybrid": entry([1.2, 1.1]), "end2end_tcn": entry([0.5, 0.6]), "hold": entry([2.0], steps=0)})
    lines = seeds.prior_lines(run)
    assert "**1.15**" in lines[-1] and "**" not in lines[-2]
    text = "\n".join(run_record.findings(run))
    assert "combined_hybrid vel 0.45 s (1.15x)" in text and "motor_hybrid" not in text.split("Hybrids above")[1]
    assert "Every trained model finite and within 10x hold" in text
    run["models"]["end2end_tcn"] = entry([0.5, 30.0])  # one member above 10x hold, the mean not
    assert "above 10x hold at some step: end2end_tcn" in "\n".join(run_record.findings(run))


def test_readme_block_is_replaced_between_its_markers(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    models = {"physics_sysid": entry([1.0, 1.0]), "motor_hybrid": entry([0.9, 1.0]), "hold": entry([2.0], steps=0)}
    (run / "results.json").write_text(json.dumps({**record(models), "provenance": {"command": "t1 --seeds 2"}}))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{readme_block.README_BEGIN}\nstale text\n{readme_block.README_END}\noutro\n")
    assert report.main([str(run), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert text.startswith("intro\n") and text.endswith("outro\n") and "stale" not in text
    assert "`t1 --seeds 2`" in text and "| motor_hybrid | 2 |" in text
    readme.write_text("no markers")
    with pytest.raises(DataError, match="no generated block"):
        report.main([str(run), "--readme", str(readme)])


def test_compare_marks_what_the_seeds_separate():
    a = record({"motor_hybrid": entry([1.0, 1.1, 0.9]), "lstm_hybrid": entry([1.0, 1.1])})
    b = record({"motor_hybrid": entry([0.5, 0.55, 0.45]), "lstm_hybrid": entry([0.95, 1.05]), "hold": entry([1.0])})
    lines = seeds.compare_lines(a, b, "A", "B")
    assert lines[2].startswith("| motor_hybrid | 0.5 (resolved)") and "resolved" not in lines[3]
    assert len(lines) == 4  # only the models both runs have


def test_a_horizon_shorter_than_both_checks_is_one_column_per_quantity():
    short = {"models": {"m": {"mse_velocity": [1.0] * 30, "mse_body_rate": [1.0] * 30}}, "dataset": {"dt": 0.01}}
    assert [label for *_, label in seeds.checks(short)] == ["vel 0.30 s", "rate 0.30 s"]
    assert [label for *_, label in seeds.checks(record({"m": entry([1.0])}))] == [
        "vel 0.45 s", "rate 0.45 s", "vel 0.90 s", "rate 0.90 s"]
