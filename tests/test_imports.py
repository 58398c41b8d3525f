"""How the code imports: no circles, layers one way, the library silent, ``import quadtcn`` light.

Importing quadtcn must not start a JAX backend: users (and the multi-device tests) set device
options such as jax_num_cpu_devices after importing it.
"""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import build_flight

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("quadtcn", "experiments", "benchmarks")
EXPERIMENTS = "experiments"  # the programs above the library, beside it in the repository
# The library's layers, lowest first (ARCHITECTURE.md): a module imports its own layer's and lower
# layers' modules only. Each entry is a module or a package (every module under it).
LAYERS = (
    ("base", ("errors", "fileio", "recipes", "metrics", "distributed", "provenance")),
    ("data", ("data",)),
    ("physics and tcn", ("vehicles", "physics", "aero", "cascade", "sim", "plantfloor", "conv", "tcn")),
    ("models", ("models", "ensemble", "evaluate", "predictor", "control", "closedloop")),
    ("train", ("fitting", "train", "identify", "saving", "export")),
    ("workflows", ("runspec", "workflows")),
    ("cli", ("cli", "__main__")),
)
HEAVY = ("optax", "orbax", "orbax.checkpoint", "diffrax", "flax")
pytestmark = pytest.mark.xdist_group("imports")  # one worker: the light commands' interpreter starts once


def module_files(root: Path = ROOT, packages=PACKAGES) -> dict[str, Path]:
    """{dotted module name: file} of every module under ``packages`` (a package is its __init__.py)."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            parts = path.relative_to(root).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _longest_module(name: str, files) -> str | None:
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in files:
            return ".".join(parts[:n])
    return None


def imports_of(module: str, path: Path, files) -> set[str]:
    """The project modules ``module`` imports anywhere in its file (inside functions too: a lazy
    import is still a dependency of the design), by ``import``, ``from ... import`` (relative ones
    resolved) or ``importlib.import_module("literal")``.

    ``from pkg import name`` is an edge to ``pkg.name`` when that is a module, else to ``pkg``: so
    importing a package is an edge to its ``__init__`` only, and a lazy front door (``__getattr__``
    resolving names on first use) adds no edge from each submodule back to every other one. Importing
    ``a.b.c`` is also an edge to the packages ``a`` and ``a.b`` that ``module`` is not inside of.
    """
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(_longest_module(alias.name, files) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            stem = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                full = f"{stem}.{alias.name}"
                out.add(full if full in files else _longest_module(stem, files))
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.add(_longest_module(node.args[0].value, files))
    out.discard(None)
    # importing a.b.c first runs the packages a and a.b, except those ``module`` is inside (already running)
    parents = {".".join(t.split(".")[:n]) for t in out for n in range(1, t.count(".") + 1)}
    out |= {p for p in parents if p in files and not module.startswith(p + ".")}
    return out - {module}


def import_graph(files: dict[str, Path]) -> dict[str, set[str]]:
    """{module: the project modules it imports} (``imports_of``)."""
    return {module: imports_of(module, path, files) for module, path in files.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node):
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start)
            if found:
                return found
    return None


def test_no_import_cycles():
    graph = import_graph(module_files())
    assert {"quadtcn.cli", "quadtcn.workflows", "experiments.common", "benchmarks.common"} <= set(graph)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_library_never_imports_experiments_or_benchmarks():
    graph = import_graph(module_files())
    upward = {m: sorted(t for t in targets if _above_the_library(t)) for m, targets in graph.items()
              if not _above_the_library(m)}
    assert not {m: t for m, t in upward.items() if t}


def layer_of(module: str) -> int | None:
    """The index in ``LAYERS`` of a library module (None: the front door ``quadtcn``, above none)."""
    name = module.removeprefix("quadtcn.")
    for index, (_, members) in enumerate(LAYERS):
        if any(name == m or name.startswith(m + ".") for m in members):
            return index
    assert module == "quadtcn", f"{module} is in no layer of LAYERS"
    return None


def test_the_library_imports_its_layers_one_way():
    graph = import_graph(module_files(packages=("quadtcn",)))
    upward = {}
    for module, targets in graph.items():
        here = layer_of(module)
        above = sorted(t for t in targets if here is not None and (layer_of(t) or 0) > here)
        if above:
            upward[module] = [f"{t} ({LAYERS[layer_of(t)][0]})" for t in above]
    assert not upward, f"imports from a higher layer: {upward}"


def test_benchmarks_import_only_the_library():
    graph = import_graph(module_files())
    found = {m: sorted(t for t in targets if t.split(".")[0] == "experiments")
             for m, targets in graph.items() if m.startswith("benchmarks")}
    assert not {m: t for m, t in found.items() if t}


def _above_the_library(module: str) -> bool:
    return module == EXPERIMENTS or module.startswith(EXPERIMENTS + ".") or module.split(".")[0] == "benchmarks"


def test_the_graph_sees_lazy_relative_and_package_imports(tmp_path):
    """A circle through a lazy relative import is found; a lazy front door's package import is not one."""
    for name, text in {"pkg/__init__.py": "import importlib\ndef __getattr__(n):\n    return importlib.import_module('.a', __name__)\n",
                       "pkg/a.py": "from .sub import b\n",
                       "pkg/sub/__init__.py": "",
                       "pkg/sub/b.py": "import pkg\ndef f():\n    from ..c import g\n",
                       "pkg/c.py": "from pkg import a as _a\n"}.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    files = module_files(tmp_path, ("pkg",))
    graph = import_graph(files)
    assert graph["pkg.sub.b"] == {"pkg", "pkg.c"} and graph["pkg"] == set()
    assert graph["pkg.a"] == {"pkg.sub", "pkg.sub.b"}  # pkg.sub runs first; pkg (a's own package) already ran
    assert find_cycle(graph) == ["pkg.a", "pkg.sub.b", "pkg.c", "pkg.a"]
    (tmp_path / "pkg/c.py").write_text("from pkg import sub\n")
    assert find_cycle(import_graph(files)) is None


def _library_calls(path: Path):
    """(line, what) for each print(...) call and each use of argparse in a file."""
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
            yield node.lineno, "print("
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
            if any(n.split(".")[0] == "argparse" for n in names):
                yield node.lineno, "import argparse"
        elif isinstance(node, ast.Name) and node.id == "argparse":
            yield node.lineno, "argparse"


def test_the_library_neither_prints_nor_reads_argparse():
    library = [p for m, p in module_files().items() if not _above_the_library(m) and m != "quadtcn.cli"]
    found = [f"{p.relative_to(ROOT)}:{line}: {what}" for p in library for line, what in _library_calls(p)]
    assert not found, found
    assert list(_library_calls(ROOT / "quadtcn" / "cli.py"))  # the check sees what the CLI does


LIGHT = """
import contextlib, io, json, sys
import quadtcn
from quadtcn import cli
outputs = []
for argv in json.loads(sys.argv[1]):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        try:
            code = cli.main(argv)
        except SystemExit as exit:
            code = exit.code
    assert code == 0, (argv, code)
    outputs.append(out.getvalue())
heavy = [m for m in HEAVY if m in sys.modules]
assert not heavy, heavy
assert callable(quadtcn.load_flights) and quadtcn.WindowSpec(4, 2).future_steps == 2
print(json.dumps(outputs))
""".replace("HEAVY", repr(HEAVY))
LIGHT_COMMANDS = {"help": ["--help"], "train help": ["train", "--help"], "inspect": ["inspect", "CSV"]}


@pytest.fixture(scope="module")
def light(tmp_path_factory) -> dict[str, str]:
    """{command: its stdout} of the light commands, run one after another in one fresh interpreter
    (which then holds none of the heavy libraries): one start for all of them."""
    from quadtcn.data import readers

    csv = tmp_path_factory.mktemp("light") / "csv"
    readers.write_csv([build_flight(120, 0.01, seed, f"f{seed}") for seed in range(2)], csv)
    commands = [[str(csv) if a == "CSV" else a for a in argv] for argv in LIGHT_COMMANDS.values()]
    result = subprocess.run([sys.executable, "-c", LIGHT, json.dumps(commands)], capture_output=True, text=True,
                            timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]
    return dict(zip(LIGHT_COMMANDS, json.loads(result.stdout.splitlines()[-1])))


def test_import_quadtcn_is_light_and_the_front_door_resolves(light):
    assert set(light) == set(LIGHT_COMMANDS)  # the interpreter that ran them loaded no heavy library


# After every import below, a device option still takes effect: nothing started the backend.
BACKEND = """
import experiments.table1_comparison, experiments.table3_ablation, experiments.floors
import jax
jax.config.update("jax_num_cpu_devices", 2)
assert len(jax.devices()) == 2, jax.devices()
"""


def test_every_module_resolves_from_the_front_door_and_the_backend_stays_unstarted():
    """``quadtcn.models``, ``quadtcn.train`` ... on a fresh interpreter, with nothing imported first;
    then, with the experiments imported too, jax still takes a device option (one interpreter for
    both checks: each needs a fresh one, and the second holds after the first)."""
    names = sorted({m.split(".")[1] for m in module_files() if m.count(".") >= 1 and m.startswith("quadtcn.")
                    and not m.split(".")[1].startswith("_")})
    assert {"models", "train", "metrics", "data"} <= set(names)
    # every module is listed and, importing a light one and the four, resolves on first use
    code = (f"import quadtcn; names = {names!r}; assert set(names) <= set(dir(quadtcn)), set(names) - set(dir(quadtcn)); "
            "quadtcn.models, quadtcn.train, quadtcn.metrics, quadtcn.data.readers, quadtcn.data.streams.resample; "
            "assert callable(quadtcn.gather) and callable(quadtcn.fit_normalization)\n"
            "quadtcn.models.frames, quadtcn.sim, quadtcn.cli" + BACKEND)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]


LOG_LIBRARIES = ("pyulog", "pymavlink", "rosbags")


def test_reading_a_csv_loads_no_log_library(tmp_path):
    """The log formats' libraries are optional extras: only a log of their format imports them."""
    from quadtcn.data import readers

    readers.write_csv([build_flight(50)], tmp_path)
    code = (f"import sys, quadtcn, quadtcn.data.formats, quadtcn.data.streams; quadtcn.load_flights({str(tmp_path)!r}); "
            f"loaded = [m for m in {LOG_LIBRARIES!r} if m in sys.modules]; assert not loaded, loaded")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-2000:]


def test_help_is_light(light):
    assert "simulate" in light["help"] and "--recipe" in light["train help"]



def test_python_m_quadtcn_is_the_command(monkeypatch, capsys):
    import runpy

    monkeypatch.setattr(sys, "argv", ["quadtcn", "train", "--help"])
    with pytest.raises(SystemExit) as stop:
        runpy.run_module("quadtcn", run_name="__main__")
    assert stop.value.code == 0 and "--recipe" in capsys.readouterr().out


def test_inspect_is_light(light):
    assert "2 flights at 100 Hz" in light["inspect"] and "f1: 120 samples" in light["inspect"]


def test_the_wheel_installs_the_library_only():
    """The experiments are programs beside the library (``experiments/``, run from a checkout):
    the wheel's packages are ``quadtcn`` and its subpackages, no ``experiments`` or ``benchmarks``."""
    import tomllib

    from setuptools import find_packages

    include = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    found = find_packages(str(ROOT), include=include)
    assert "quadtcn.train" in found and all(p == "quadtcn" or p.startswith("quadtcn.") for p in found)
    assert (ROOT / "experiments" / "table1_comparison.py").exists()
