"""Data-parallel training: 4 forced CPU devices and 2 processes on 127.0.0.1 against one device.

The main pytest process has one CPU device (JAX is initialised once per process), so the sharded
runs happen in subprocesses that run this file as a script:
    python tests/test_distributed.py devices OUT_DIR             # 4 forced host devices
    python tests/test_distributed.py process OUT_DIR PORT ID     # one of 2 processes, 2 devices each
Each writes the final variables and losses of its fits to OUT_DIR/<name>.npz; the tests compare
them with single-device fits of the same global batches run here.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from conftest import QUICK_XLA_FLAGS
from quadtcn import distributed, train
from quadtcn.errors import ConfigError

HERE = Path(__file__).resolve().parent
# Every sharded fit: batch 16 (4 or 2 rows per device), 2 epochs of 6 steps, checkpoints every 4.
# L2, not L1: an L1 bias gradient is a mean of signs that can be exactly 0, and Adam's first step
# turns the float noise of a differently ordered sum (~1e-10) into a full learning-rate step.
OPTIONS = dict(batch_size=16, learning_rate=1e-2, schedule="constant", max_steps_per_epoch=6, checkpoint_every=4,
               patience=None, epochs=2, loss="l2")
BATCH_SEEDS, MEMBER_SEEDS = (0, 1), (0, 1, 2, 3)
INTERRUPT_AT = 5  # the interrupted 4-device run stops after this step (last checkpoint: step 4)
TIMEOUT_S = 120  # a hung subprocess fails the test instead of blocking CI
# Tiny fits: compiling, not running, takes the time; the workers compile the same way (see _main).
# One worker runs the whole module (its subprocesses start once), and first (they take the longest).
pytestmark = [pytest.mark.usefixtures("quick_compiles"), pytest.mark.xdist_group("distributed"), pytest.mark.heavy]


class Interrupt(Exception):
    pass


def fit(data, seeds, **kwargs):
    from test_train import TINY  # the stand-in model (dense, batch norm, dropout)

    return train.fit(TINY, None, data, train.TrainConfig(**OPTIONS), seeds, progress=False, **kwargs)


def flat(result) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(result.variables)[0]
    out = {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}
    out["train_loss"] = np.asarray([h["train_loss_members"] for h in result.history])
    out["val_loss"] = np.asarray([h["val_loss_members"] for h in result.history])
    return out


def assert_close(sharded: dict, single: dict, rtol=1e-4, atol=1e-5):
    assert sorted(sharded) == sorted(single)
    for key in single:
        np.testing.assert_allclose(sharded[key], single[key], rtol=rtol, atol=atol, err_msg=key)


# ----------------------------------------------------------------------------- subprocess side


def _devices_worker(out: Path) -> None:
    """4 devices: batch-sharded and member-sharded fits, and a batch-sharded run cut at a step."""
    from test_train import make_data

    assert jax.device_count() == 4, jax.devices()
    data = make_data()
    np.savez(out / "batch.npz", **flat(fit(data, BATCH_SEEDS, data_parallel="auto")))
    np.savez(out / "members.npz", **flat(fit(data, MEMBER_SEEDS, shard="members")))

    def stop(info):
        if info["step"] == INTERRUPT_AT:
            raise Interrupt

    try:
        fit(data, BATCH_SEEDS, out_dir=out / "run", callback=stop)
    except Interrupt:
        pass


def _process_worker(out: Path, port: int, process_id: int) -> None:
    """One of two processes (2 devices each): a batch-sharded fit over all 4 with a shared out_dir,
    and a member-sharded one (validation reads replicated losses on both processes)."""
    from test_train import make_data

    info = distributed.initialize_from_env_or_args(f"127.0.0.1:{port}", 2, process_id, timeout_s=60)
    assert (info.process_id, info.num_processes, info.global_devices) == (process_id, 2, 4), info
    result = fit(make_data(), BATCH_SEEDS, out_dir=out / "run")
    np.savez(out / f"process{process_id}.npz", **flat(result))
    np.savez(out / f"members{process_id}.npz", **flat(fit(make_data(), MEMBER_SEEDS, shard="members")))
    jax.distributed.shutdown()


def _main(argv: list[str]) -> None:
    mode, out = argv[0], Path(argv[1])
    jax.config.update("jax_num_cpu_devices", 4 if mode == "devices" else 2)
    jax.config.update("jax_disable_most_optimizations", True)  # as the quick_compiles fixture on the pytest side
    if mode == "devices":
        _devices_worker(out)
    else:
        _process_worker(out, int(argv[2]), int(argv[3]))


# ----------------------------------------------------------------------------- pytest side


def _spawn(*args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent), os.environ.get("PYTHONPATH", "")]))
    env["XLA_FLAGS"] = QUICK_XLA_FLAGS  # the test session's compile flags, not a device count a user may have set
    return subprocess.Popen([sys.executable, str(Path(__file__).resolve()), *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(procs: list[subprocess.Popen]) -> None:
    outputs = [proc.communicate(timeout=TIMEOUT_S)[0] for proc in procs]
    for proc, text in zip(procs, outputs):
        assert proc.returncode == 0, text[-3000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def data():
    from test_train import make_data

    return make_data()


@pytest.fixture(scope="module")
def workers(tmp_path_factory):
    """Start the 4-device worker and the 2 processes at once (they run while the single-device
    references are computed here); kill whatever still runs at the end."""
    devices_out, processes_out = tmp_path_factory.mktemp("devices"), tmp_path_factory.mktemp("processes")
    port = _free_port()
    procs = {"devices": ([_spawn("devices", devices_out)], devices_out),
             "processes": ([_spawn("process", processes_out, port, i) for i in (0, 1)], processes_out)}
    try:
        yield procs
    finally:
        for group, _ in procs.values():
            for proc in group:
                if proc.poll() is None:
                    proc.kill()
                    proc.communicate()


@pytest.fixture(scope="module")
def single(workers, data):
    """Single-device fits of the same global batches (this process has one device)."""
    assert jax.device_count() == 1
    return flat(fit(data, BATCH_SEEDS))


@pytest.fixture(scope="module")
def four_devices(workers, single):
    procs, out = workers["devices"]
    _wait(procs)
    return out


@pytest.fixture(scope="module")
def two_processes(workers, single):
    procs, out = workers["processes"]
    _wait(procs)
    return out


def test_batch_sharded_equals_single_device(four_devices, single):
    sharded = dict(np.load(four_devices / "batch.npz"))
    assert_close(sharded, single)
    assert not np.array_equal(sharded["train_loss"][0], sharded["train_loss"][-1])  # it trained


def _first_two(members: dict) -> dict:
    """Members 0 and 1 of a 4-member result (variables [K, ...]; losses [epochs, K])."""
    return {key: value[:2] if key.startswith("[") else value[:, :2] for key, value in members.items()}


def test_member_sharded_equals_single_device(four_devices, single):
    """One member per device; members are independent, so members 0, 1 of the 4 equal the 2 of
    the single-device reference (same data order, same seeds)."""
    sharded = dict(np.load(four_devices / "members.npz"))
    assert_close(_first_two(sharded), single)
    assert not np.allclose(sharded["['params']['Dense_0']['kernel']"][2], single["['params']['Dense_0']['kernel']"][0])


def test_checkpoint_from_four_devices_resumes_on_one(four_devices, single, data):
    run_dir = four_devices / "run"
    assert sorted(p.name for p in (run_dir / train.CHECKPOINT_DIR).iterdir()) == ["4"]
    resumed = fit(data, BATCH_SEEDS, out_dir=run_dir, resume=True)
    assert resumed.history[-1]["step"] == 12
    assert_close(flat(resumed), single)


def test_two_processes_agree_and_match_single_device(two_processes, single, data):
    first, second = (dict(np.load(two_processes / f"process{i}.npz")) for i in (0, 1))
    for key in first:
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    assert_close(first, single)
    members = [dict(np.load(two_processes / f"members{i}.npz")) for i in (0, 1)]
    for key in members[0]:
        np.testing.assert_array_equal(members[0][key], members[1][key], err_msg=key)
    assert_close(_first_two(members[0]), single)
    # one checkpoint per step, written jointly; restored here onto one device it is the final state
    steps = sorted(int(p.name) for p in (two_processes / "run" / train.CHECKPOINT_DIR).iterdir())
    assert steps == [8, 12]
    restored = fit(data, BATCH_SEEDS, out_dir=two_processes / "run", resume=True)
    for key in first:
        np.testing.assert_array_equal(flat(restored)[key], first[key], err_msg=key)


def test_placement_checks():
    assert distributed.make_placement("auto", "batch", members=2, batch_sizes=(16,)) is None  # one device
    placement = distributed.make_placement("on", "members", members=3)
    assert placement.mesh.shape == {distributed.AXIS: 1}
    assert distributed.process_batch_slice(distributed.batch_sharding(placement), 7) == slice(0, 7)
    devices = jax.devices() * 4  # stands in for a 4-device mesh when only checking sizes
    with pytest.raises(ConfigError, match="batch size 10 does not split over 4 devices"):
        distributed.make_placement("on", "batch", members=1, batch_sizes=(16, 10), devices=devices)
    with pytest.raises(ConfigError, match="3 members do not split over 4 devices"):
        distributed.make_placement("on", "members", members=3, devices=devices)
    with pytest.raises(ConfigError, match="allowed: auto, on, off"):
        distributed.make_placement("yes", "batch", members=1)
    with pytest.raises(ConfigError, match="allowed: batch, members"):
        distributed.make_placement("on", "rows", members=1)


def test_initialize_single_process_and_bad_environment():
    info = distributed.initialize_from_env_or_args(environ={})
    assert (info.process_id, info.num_processes, info.global_devices) == (0, 1, 1)
    assert distributed.initialize_from_env_or_args(num_processes=1).num_processes == 1
    with pytest.raises(ConfigError, match="JAX_PROCESS_ID must be an integer"):
        distributed.initialize_from_env_or_args(environ={"JAX_PROCESS_ID": "one"})
    with pytest.raises(ConfigError, match="num_processes, process_id not set"):
        distributed.initialize_from_env_or_args(environ={"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1234"})
    with pytest.raises(ConfigError, match=r"process_id 2 must be in \[0, num_processes=2\)"):
        distributed.initialize_from_env_or_args("127.0.0.1:1234", 2, 2)


if __name__ == "__main__":
    _main(sys.argv[1:])
