"""Data-parallel training across devices and hosts, on ``jax.sharding`` and ``jax.distributed``.

    info = initialize_from_env_or_args()          # before any JAX computation; no-op on one process
    result = train.fit(..., data_parallel="auto", shard="batch")

``fit`` lays its state and batches out on a one-axis ``Mesh`` of every device (all processes):
    shard="batch"    the global batch [B, ...] is split over the devices; params, optimiser state
                     and batch statistics are replicated. One jit program over the global batch:
                     gradients and batch-norm statistics are those of the whole batch, so the
                     result equals single-device training up to float reassociation.
    shard="members"  the vmapped member axis K of the state is split over the devices (one or
                     more members per device); every device sees the whole batch.
In a multi-process run every process gathers only the rows of the global batch that its own
devices hold (``process_batch_slice``) and ``jax.make_array_from_process_local_data`` joins them.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .errors import ConfigError

AXIS = "devices"  # the one mesh axis name
DATA_PARALLEL = ("auto", "on", "off")
SHARDS = ("batch", "members")
# The environment read by ``initialize_from_env_or_args`` (JAX itself reads JAX_COORDINATOR_ADDRESS;
# SLURM and Open MPI variables are detected by ``jax.distributed.initialize``).
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


class ProcessInfo(NamedTuple):
    """Where this process stands after ``initialize_from_env_or_args``."""

    process_id: int  # jax.process_index()
    num_processes: int  # jax.process_count()
    coordinator_address: str | None  # host:port of process 0; None for a single process
    local_devices: int  # devices this process drives
    global_devices: int  # devices of all processes


class Placement(NamedTuple):
    """How ``fit`` lays out a run: the device mesh and what is split over it (``SHARDS``)."""

    mesh: Mesh
    shard: str


# ----------------------------------------------------------------------------- processes


def _env_int(environ: Mapping[str, str], name: str) -> int | None:
    text = environ.get(name)
    if text is None or text == "":
        return None
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"environment variable {name} must be an integer, got {text!r}") from None


def _slurm_multi_task(environ: Mapping[str, str]) -> bool:
    return "SLURM_JOB_ID" in environ and (_env_int(environ, "SLURM_NTASKS") or 1) > 1


def initialize_from_env_or_args(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids: Sequence[int] | None = None,
    environ: Mapping[str, str] | None = None,
    timeout_s: int = 300,
) -> ProcessInfo:
    """Start ``jax.distributed`` when this is one process of several; call it before any JAX work.

    Arguments override the environment (``JAX_COORDINATOR_ADDRESS`` host:port of process 0,
    ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``). With none of them set, a SLURM step of more than
    one task is detected by JAX itself (``srun``: SLURM_NTASKS, SLURM_PROCID, node list); otherwise
    the run is a single process and nothing is initialised. Calling it again is a no-op.

    Raises ConfigError for an incomplete setting (e.g. a process id without a process count) or
    when JAX has already run a computation in this process.
    """
    environ = os.environ if environ is None else environ
    if not jax.distributed.is_initialized():
        address = coordinator_address or environ.get(ENV_COORDINATOR) or None
        count = num_processes if num_processes is not None else _env_int(environ, ENV_NUM_PROCESSES)
        rank = process_id if process_id is not None else _env_int(environ, ENV_PROCESS_ID)
        given = {"coordinator_address": address, "num_processes": count, "process_id": rank}
        if count is not None and count < 1:
            raise ConfigError(f"distributed: num_processes must be >= 1, got {count}")
        if count is not None and rank is not None and not 0 <= rank < count:
            raise ConfigError(f"distributed: process_id {rank} must be in [0, num_processes={count})")
        if count == 1:
            pass  # explicitly a single process
        elif any(v is not None for v in given.values()):
            missing = [name for name, v in given.items() if v is None]
            if missing and not _slurm_multi_task(environ):
                raise ConfigError(f"distributed: {', '.join(missing)} not set (flag or {ENV_COORDINATOR}, "
                                  f"{ENV_NUM_PROCESSES}, {ENV_PROCESS_ID})")
            _start(address, count, rank, local_device_ids, timeout_s)
        elif _slurm_multi_task(environ):
            _start(None, None, None, local_device_ids, timeout_s)
    return process_info()


def _start(address, count, rank, local_device_ids, timeout_s: int) -> None:
    # CPU collectives (psum across processes) need an implementation; gloo ships with jaxlib.
    if jax.config.jax_cpu_collectives_implementation in (None, "", "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(address, count, rank, local_device_ids=local_device_ids,
                                   initialization_timeout=timeout_s)
    except RuntimeError as error:  # e.g. "must be called before any JAX computations are executed"
        raise ConfigError(f"distributed: jax.distributed.initialize failed: {str(error).splitlines()[0]}") from None


def process_info() -> ProcessInfo:
    """This process's index, the process count, the coordinator and the device counts."""
    try:
        from jax._src import distributed as _state  # the coordinator address is kept only there

        address = getattr(_state.global_state, "coordinator_address", None)
    except ImportError:
        address = None
    return ProcessInfo(jax.process_index(), jax.process_count(), address, jax.local_device_count(), jax.device_count())


# ----------------------------------------------------------------------------- meshes, shardings


def check_options(data_parallel: str, shard: str) -> None:
    """ConfigError naming the allowed values for an unknown ``data_parallel`` or ``shard``."""
    if data_parallel not in DATA_PARALLEL:
        raise ConfigError(f"fit: data_parallel: unknown {data_parallel!r} (allowed: {', '.join(DATA_PARALLEL)})")
    if shard not in SHARDS:
        raise ConfigError(f"fit: shard: unknown {shard!r} (allowed: {', '.join(SHARDS)})")


def make_placement(data_parallel: str, shard: str, *, members: int, batch_sizes: Sequence[int] = (),
                   devices: Sequence[jax.Device] | None = None) -> Placement | None:
    """The layout of a run, or None for plain single-device execution.

    data_parallel: "auto" (shard when there is more than one device), "on" (always, even on one
    device) or "off" (one device; not allowed in a multi-process run). ``members`` is K and
    ``batch_sizes`` every batch size the run uses (train, eval): each must split evenly over the
    devices for shard="batch", K must for shard="members".
    """
    check_options(data_parallel, shard)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        raise ConfigError("fit: devices is empty")
    if data_parallel == "off" or (data_parallel == "auto" and len(devices) == 1):
        if jax.process_count() > 1:
            raise ConfigError(f"fit: data_parallel={data_parallel!r} in a run of {jax.process_count()} processes; "
                              "use 'auto' or 'on'")
        return None
    n = len(devices)
    if shard == "batch":
        for size in batch_sizes:
            if size % n:
                raise ConfigError(f"fit: batch size {size} does not split over {n} devices (shard='batch'); "
                                  f"use a multiple of {n}")
    elif members % n:
        raise ConfigError(f"fit: {members} members do not split over {n} devices (shard='members'); "
                          f"use a multiple of {n} seeds")
    return Placement(Mesh(np.asarray(devices), (AXIS,)), shard)


def replicated(placement: Placement) -> NamedSharding:
    """Every device holds the whole array."""
    return NamedSharding(placement.mesh, PartitionSpec())


def member_sharding(placement: Placement) -> NamedSharding:
    """The sharding of a stacked [K, ...] state leaf: split over K for shard="members", else replicated."""
    if placement.shard == "members":
        return NamedSharding(placement.mesh, PartitionSpec(AXIS))
    return replicated(placement)


def batch_sharding(placement: Placement) -> NamedSharding:
    """The sharding of a [B, ...] batch leaf: split over B for shard="batch", else replicated."""
    if placement.shard == "batch":
        return NamedSharding(placement.mesh, PartitionSpec(AXIS))
    return replicated(placement)


def put(tree: Any, shardings: Any) -> Any:
    """Host or single-device values (the same on every process) as global arrays.

    ``shardings`` is one sharding or a pytree prefix of ``tree`` with a sharding at each leaf.
    """

    def one(sharding, subtree):
        def leaf(x):
            host = np.asarray(x)
            return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

        return jax.tree.map(leaf, subtree)

    if isinstance(shardings, jax.sharding.Sharding):
        return one(shardings, tree)
    return jax.tree.map(one, shardings, tree, is_leaf=lambda x: isinstance(x, jax.sharding.Sharding))


def reshard(tree: Any, shardings: Any) -> Any:
    """Global arrays moved to ``shardings`` (a jit identity: works across processes)."""
    return jax.jit(lambda x: x, out_shardings=shardings)(tree)


def process_batch_slice(sharding: jax.sharding.Sharding, global_rows: int) -> slice:
    """The rows of a [global_rows, ...] array that this process's devices hold under ``sharding``.

    One process, or a replicated sharding: every row. The rows must be contiguous, which they are
    for a one-axis mesh over ``jax.devices()`` (devices ordered by process).
    """
    spans = {index[0].indices(global_rows)[:2]
             for index in sharding.addressable_devices_indices_map((global_rows,)).values()}
    begin, end = min(s for s, _ in spans), max(e for _, e in spans)
    if sum(e - s for s, e in spans) != end - begin:
        raise ConfigError(f"distributed: process {jax.process_index()} holds non-contiguous batch rows {sorted(spans)}")
    return slice(begin, end)


def global_batch(rows: Callable[[slice], Any], global_rows: int, sharding: jax.sharding.Sharding) -> Any:
    """A pytree of global [global_rows, ...] arrays from ``rows(slice)``, which builds (gathers) only
    this process's rows as host arrays."""
    local = rows(process_batch_slice(sharding, global_rows))
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, x, (global_rows,) + np.shape(x)[1:]), local)
