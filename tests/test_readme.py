"""The README's Python quickstart runs as written, on a tiny config."""

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_sim_cache

from quadtcn import recipes, sim
from quadtcn.data import readers

README = Path(__file__).resolve().parents[1] / "README.md"


def quickstart() -> str:
    text = README.read_text()
    section = text.split("## Quickstart", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "README.md: no python block under '## Quickstart'"
    return match.group(1)


# Both snippets read the same folder of logs: written once, on the worker that runs both.
pytestmark = pytest.mark.xdist_group("readme")


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A folder of six 8 s simulated flights as CSV files (the user's "my_logs"): the test budget's
    built-in flights, read from the session's flight cache when an experiment test made them first."""
    test = recipes.recipe("test")
    config = sim.SimConfig(n_flights=test.sim_flights, seconds=test.sim_seconds, seed=0)
    folder = tmp_path_factory.mktemp("readme") / "my_logs"
    readers.write_csv(sim.builtin_flights(config, cache_dir=shared_sim_cache(tmp_path_factory)).flights, folder)
    return folder


@pytest.mark.heavy
def test_readme_quickstart_runs_as_written(tmp_path, monkeypatch, logs):
    code = quickstart()
    assert len(code.strip().splitlines()) <= 8 and "from quadtcn" not in code  # quadtcn alone, 8 lines
    # the only edits: a tiny dataset, the tiny size and a few steps (the calls stay as written)
    for old, new in (('size="quick"', 'size="tiny"'), ("epochs=5", "epochs=1, max_steps_per_epoch=2")):
        assert old in code, f"README quickstart no longer contains {old!r}; update this test"
        code = code.replace(old, new)
    shutil.copytree(logs, tmp_path / "my_logs")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, str(README), "exec"), scope)
    pred = np.asarray(scope["pred"])
    assert pred.shape[1:] == (90, 6) and np.isfinite(pred).all()
    assert (tmp_path / "run" / "model" / "model.json").exists()
    # the reloaded model predicts what the in-memory one did
    again = scope["predictor"].predict(scope["quadtcn"].gather(scope["test"], np.arange(8)))
    np.testing.assert_allclose(np.asarray(again), pred, rtol=1e-5, atol=1e-6)


@pytest.mark.heavy
def test_readme_run_spec_snippet_runs_as_written(tmp_path, monkeypatch, logs):
    section = README.read_text().split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    assert len(blocks) == 2, "README.md: the quickstart and the run-spec block under '## Quickstart'"
    code = blocks[1]
    assert '"quick"' in code, "README run-spec block no longer names the quick recipe; update this test"
    code = code.replace('"quick"', '"test"')  # the only edit: the recipe of seconds
    shutil.copytree(logs, tmp_path / "my_logs")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile("import quadtcn\n" + code, str(README), "exec"), scope)
    entry, prepared = scope["run"].entry, scope["prepared"]
    assert len(entry["mse_velocity"]) == prepared.window.future_steps == 90 and np.isfinite(entry["mse_velocity"]).all()
    assert (tmp_path / "run" / "model" / "model.json").exists() and (tmp_path / "run" / "checkpoints").is_dir()
    assert (tmp_path / "run" / "evaluation.json").is_file()
