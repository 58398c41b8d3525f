"""Shared fixtures: small synthetic flights."""

import atexit
import contextlib
import functools
import gc
import hashlib
import os
import sys
from pathlib import Path

# The tests' tiny configs spend most of their time compiling. XLA's CPU fusion emitters roughly
# double the backend's compile time (the other two passes take about a tenth more), and splitting
# each module's code generation over threads costs a third more backend time where every core
# already runs a test worker; set before jax starts its backend (subprocesses inherit it).
QUICK_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_cpu_enable_concurrency_optimized_scheduler=false "
                   "--xla_cpu_copy_insertion_use_region_analysis=false --xla_cpu_parallel_codegen_split_count=1")
if os.environ.get("QUADTCN_TEST_COMPILER") != "default":
    os.environ["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"), QUICK_XLA_FLAGS]))
# Python tracebacks in every MLIR op's location cost about a tenth of lowering and compiling.
os.environ.setdefault("JAX_INCLUDE_FULL_TRACEBACKS_IN_LOCATIONS", "false")
os.environ.setdefault("JAX_TRACEBACK_IN_LOCATIONS_LIMIT", "0")

# Tracing keeps hundreds of thousands of objects alive (jaxprs, the jit caches), and every full
# collection walks them all; Python's default thresholds run one every few hundred thousand
# allocations. Rarer collections still collect the cycles, at a fraction of the walks.
gc.set_threshold(10_000, 20, 100)

import numpy as np  # noqa: E402
import pytest

from quadtcn.data.flight import COLUMNS, Flight, from_table  # noqa: E402


def random_table(n: int = 200, dt: float = 0.01, seed: int = 0, t_start: float = 0.0) -> np.ndarray:
    """[n, 17] smooth random flight table in ``COLUMNS`` order (sums of sinusoids)."""
    rng = np.random.default_rng(seed)
    t = t_start + np.arange(n) * dt
    channels = len(COLUMNS) - 1
    freq = rng.uniform(0.1, 2.0, size=(3, channels))
    phase = rng.uniform(0, 2 * np.pi, size=(3, channels))
    amp = rng.uniform(0.1, 1.0, size=(3, channels))
    signal = (amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])).sum(axis=1)
    signal[:, -4:] = 100.0 + 30.0 * signal[:, -4:]  # motor commands around mid-range of 0..200
    return np.concatenate([t[:, None], signal], axis=1)


def build_flight(n: int = 200, dt: float = 0.01, seed: int = 0, name: str = "flight") -> Flight:
    """A valid, smooth random Flight of ``n`` samples at interval ``dt``."""
    return from_table(name, random_table(n, dt, seed))


def tiny_fit_data(past: int, future: int):
    """FitData of windows (past, future) from two short random flights: train on one, validate on
    the other, normalised by the training flight."""
    from quadtcn import fitting
    from quadtcn.data import windowing

    flights = [build_flight(n, 0.01, seed, f"f{seed}") for seed, n in enumerate((80, 90))]
    spec = windowing.WindowSpec(past, future)
    return fitting.FitData(windowing.make_windows(flights[:1], spec), windowing.make_windows(flights[1:], spec),
                           windowing.fit_normalization(flights[:1]))


# Real firmware logs from public repositories are not in this repository: the tests that read them
# find them in the folder QUADTCN_REAL_LOGS names (default ~/data/real_logs), one subfolder per
# format, and skip where a log is missing. tests/data/FORMAT/SOURCE.md says where each comes from.
REAL_LOGS_ENV = "QUADTCN_REAL_LOGS"
REAL_LOGS = {  # (format, name): the file's sha256; of a .npz, its arrays' (``_arrays_sha256``)
    ("ulog", "sample_appended_multiple.ulg"): "daf30f3224303e39d5c97701e048e84ba04480797e369502331f45ab2e99a2b7",
    ("ulog", "sample_px4_events.ulg"): "4b43a23a7b7f649004facba5c7835d800bbc8cc13e71cbc96678d971451e3d7e",
    ("dataflash", "test.BIN"): "a51f040b2ad7f55185c1da5705f226f51469b86562c4ff76d05c99e0e52c2bf4",
    ("dataflash", "backend_log_80k.bin"): "0e45308b9d9f8c9d7167bb10b11f3e98212d5d5c3b42ed811aaa9e356fb02656",
    ("dataflash", "log171_2MB.bin"): "8da97cb5d8eba885868be49da65576b331de06c2cc7a96b987c17bcb4a89e3fa",
    ("crazyflie", "tinympc_log00"): "481726832968243a9b072d4867559b4e536d825a27ea58249214b93155e062ea",
    ("crazyflie", "bitcraze_log06"): "4b806034de7dfee6a4a5a0d62ec337c9a87e8fb408bdd235aef9f5fb0fb078cc",
    ("crazyflie", "tinympc_log00.expected.npz"): "8efe7f8a677fc7f9fbf4819df3f09ca74bbb09d9a73cbf00fc7790dda5ea9d12",
    ("crazyflie", "bitcraze_log06.expected.npz"): "da3b42181fa1fc03d1500f7df347fdcad53d55f22723f41916d213fd83f03949",
}


def real_logs_dir() -> Path:
    """The folder of the real firmware logs: $QUADTCN_REAL_LOGS, else ~/data/real_logs."""
    return Path(os.path.expanduser(os.environ.get(REAL_LOGS_ENV) or "~/data/real_logs"))


def real_log(fmt: str, name: str) -> Path:
    """The path of real log ``name`` of format ``fmt`` (a key of ``REAL_LOGS``) under
    ``real_logs_dir() / fmt``; the test skips where it is missing and fails where its sha256 differs."""
    expected = REAL_LOGS[fmt, name]
    folder = real_logs_dir() / fmt
    path = folder / name
    if not path.is_file():
        pytest.skip(f"real log {name} not found under {folder} (see tests/data/{fmt}/SOURCE.md)")
    got = _sha256(str(path), os.stat(path).st_mtime_ns)
    if got != expected:
        pytest.fail(f"real log {path} is not the file tests/data/{fmt}/SOURCE.md names: sha256 {got}, "
                    f"expected {expected}", pytrace=False)
    return path


@functools.cache
def _sha256(path: str, mtime_ns: int) -> str:
    if path.endswith(".npz"):
        return _arrays_sha256(path)
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _arrays_sha256(path: str) -> str:
    """sha256 of a .npz's arrays, not of its bytes (a zip holds each member's write time): each key
    in sorted order, ``KEY|SHAPE`` and a newline, then its values as little-endian float64."""
    digest = hashlib.sha256()
    with np.load(path) as arrays:
        for key in sorted(arrays.files):
            values = np.ascontiguousarray(arrays[key], dtype="<f8")
            digest.update(f"{key}|{values.shape}\n".encode())
            digest.update(values.tobytes())
    return digest.hexdigest()


def shared_sim_cache(tmp_path_factory) -> str:
    """A built-in-flights cache folder for the whole session: under pytest-xdist the workers' base
    folders share a parent, so one worker's flights serve the others (the cache writes atomically)."""
    base = tmp_path_factory.getbasetemp()
    return str((base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "sim-cache")


def pytest_collection_modifyitems(config, items):
    """Tests marked ``heavy`` (whole experiments, tens of seconds each) go first, then the modules
    that one worker runs whole (``xdist_group``: their module fixtures are made once), so that the
    two workers do not end with one of them still running a long unit while the other waits."""
    items.sort(key=lambda item: (item.get_closest_marker("heavy") is None,
                                 item.get_closest_marker("xdist_group") is None))  # stable: the rest keep their order


def pytest_configure(config):
    """One MLIR context for every lowering of the run (see ``_one_mlir_context``)."""
    _one_mlir_context()


def _one_mlir_context() -> None:
    """JAX makes a fresh MLIR context, every dialect loaded, for each program it lowers (a few
    milliseconds each, thousands of programs in a run, and each context's memory held as long as
    its lowering is cached); the tests lower everything into one. The programs are the same: a
    context only owns the types and attributes it interns. JAX's function is private, so a JAX
    without it leaves the run as it is."""
    from jax._src.interpreters import mlir

    make = getattr(mlir, "make_ir_context", None)
    if callable(make) and not hasattr(make, "cache_info"):
        mlir.make_ir_context = functools.cache(make)


def pytest_collection_finish(session):
    """The imported libraries and the collected tests live to the end: out of the collector's sight."""
    gc.collect()
    gc.freeze()


def pytest_sessionfinish(session):
    """pytest's last full collection would walk every object the run made, on each worker at the
    very end, where nothing else runs: what is left is freed when the process exits."""
    gc.freeze()


def pytest_unconfigure(config):
    """An xdist worker has sent every result by the time its interpreter exits; JAX's exit hook
    would then clear every cache and free every compiled program one by one, seconds of a
    worker's time at the very end of the run. The worker ends at once instead. (The exit hooks
    registered before this one, JAX's among them, are skipped; a run without workers exits as usual,
    with pytest's exit status.)"""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        atexit.register(_end_worker)


def _end_worker():
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


@pytest.fixture
def make_flight():
    """Factory fixture: ``make_flight(n=200, dt=0.01, seed=0, name="flight") -> Flight``."""
    return build_flight


@pytest.fixture
def flights(make_flight):
    """Three flights of different lengths at 100 Hz."""
    return [make_flight(n, 0.01, seed, f"f{seed}") for seed, n in enumerate((150, 230, 310))]


@pytest.fixture
def terminal_sigint():
    """SIGINT raising KeyboardInterrupt, as in a terminal, even when the test run was started in
    the background (where the shell leaves SIGINT ignored); the previous handler is put back."""
    import signal

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def production_settings():
    """The compiler settings users run, optimisation on, inside the block: the numerical-equivalence
    tests (vmapped members against separate runs, stepped against full evaluation, vmap against a
    loop, the unrolled solvers against diffrax) check the code as it ships, not as the quick
    settings compile it. (The XLA_FLAGS above are process-wide: ``QUADTCN_TEST_COMPILER=default``
    leaves them off for a whole run.) The setting is read when a program compiles, and jit's
    in-memory cache does not key on it: use it for programs not compiled before in the process."""
    import jax

    previous = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", False)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", previous)


@pytest.fixture
def production_compiles(quick_compiles):
    """``production_settings`` for one whole test."""
    with production_settings():
        yield


@pytest.fixture(scope="session", autouse=True)
def quick_compiles():
    """Compile with little optimisation (``jax_disable_most_optimizations``) in every test: the tests
    run tiny configs for a few steps, where compiling, not running, takes most of the time."""
    import jax

    previous = jax.config.read("jax_disable_most_optimizations")
    jax.config.update("jax_disable_most_optimizations", os.environ.get("QUADTCN_TEST_COMPILER") != "default")
    yield
    jax.config.update("jax_disable_most_optimizations", previous)
