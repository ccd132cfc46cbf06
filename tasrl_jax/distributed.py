"""Several devices and hosts: the one place for device logic (a mesh over the env/seed batch axis).

    parser = argparse.ArgumentParser(); add_device_arguments(parser)   # --devices, --coordinator, ...
    mesh = setup_devices(args)            # jax.distributed.initialize if asked, then the batch mesh
    batch = shard_leading(batch, mesh)    # place a batch pytree: leading axis split over the devices
    params = replicate(params, mesh)      # every device holds a full copy
    jax.jit(f)(params, batch)             # XLA's SPMD partitioner splits the batch, reduces over it

How it is used. The mesh has one axis, BATCH ("batch"), over `--devices N` devices (default: every
device of every process). Nothing is restructured for it: inputs and carries are placed with
`NamedSharding`s (batch leaves split along their env or seed axis, parameters, optimiser states and
replay buffers replicated), `constrain` (a `with_sharding_constraint`) pins the env batch where a scan
creates it, and XLA's SPMD partitioner does the rest: each device steps its slice of the envs, a
replicated replay buffer receives all transitions (an all-gather), and gradient steps on batches
sampled from it run replicated, so the gradient math is that of one device. A mesh of one device
(`--devices 1`, or a machine with one) makes every helper here the identity: the single-device code path.

Batches that do not divide evenly: a training batch (num_envs, or num_seeds when seeds are what is
split) raises DeviceError naming N and the batch size; an evaluation batch of episodes is padded up
to a multiple of N (`padded_size`) and the padding dropped from the results (`run_episodes(...,
mesh=mesh)` does both). Padding never changes the first n episodes: JAX's (default) partitionable
threefry makes `split(key, m)[:n] == split(key, n)` and the same for drawn arrays.

Several processes (hosts): `--coordinator host:port --num-processes P --process-id I` (or
JAX_COORDINATOR_ADDRESS, which JAX reads, with JAX_NUM_PROCESSES / JAX_PROCESS_ID, read here, or a
task of `srun` / `mpirun`, whose variables JAX reads; not tried here) calls `jax.distributed.initialize`
once; the mesh then spans every process's devices and each process runs the same program. Host copies
are taken with `fetch` (an all-gather across processes where an array is not all local); only process 0
writes files (`is_primary`), and `barrier` lets the others wait for it. The run folder must be one file
system every process sees.

An evaluation sweep (eval.py) on several devices:

    distributed.add_device_arguments(parser); mesh = distributed.setup_devices(args)
    # inside the jitted sweep (a vmap over rates / dynamics is fine: vmapped axes stay unconstrained)
    stats = run_episodes(env, policy_fn, key, episodes, params, mesh=mesh)   # episodes split, padded
    result = distributed.fetch(sweep(*distributed.replicate(inputs, mesh)))  # host copy, every process
    if distributed.is_primary(): write the tables and plots
"""

from __future__ import annotations

import argparse
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

BATCH = "batch"  # the mesh axis: envs (or seeds, or episodes) are split along it


class DeviceError(ValueError):
    """A device count or a batch that does not fit the devices; the message names both numbers."""


# --- command line --------------------------------------------------------------------------------
def add_device_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add --devices, --coordinator, --num-processes and --process-id to `parser`."""
    group = parser.add_argument_group("devices")
    group.add_argument("--devices", type=int, default=None, metavar="N",
                       help="devices the env/seed batch is split over (default: all devices of all processes)")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="several processes: address of process 0 (jax.distributed.initialize)")
    group.add_argument("--num-processes", type=int, default=None, metavar="P", help="several processes: how many")
    group.add_argument("--process-id", type=int, default=None, metavar="I", help="several processes: this one's index")
    return parser


def setup_devices(args: argparse.Namespace) -> Mesh:
    """Initialise several processes if the arguments (or JAX's variables) ask for it; the batch mesh."""
    initialize(getattr(args, "coordinator", None), getattr(args, "num_processes", None),
               getattr(args, "process_id", None))
    return make_batch_mesh(getattr(args, "devices", None))


# --- processes -------------------------------------------------------------------------------------
_initialized = False


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """`jax.distributed.initialize` once, when a coordinator is given (flag or JAX_COORDINATOR_ADDRESS);
    returns whether this process is part of a multi-process run. Must run before any computation."""
    global _initialized
    if _initialized:
        return True
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise DeviceError("--num-processes / --process-id need --coordinator HOST:PORT (the address of "
                              "process 0) or JAX_COORDINATOR_ADDRESS")
        if not _cluster_with_several_tasks():
            return False
        jax.distributed.initialize()  # JAX reads the cluster's variables (not tried here: no cluster)
        _initialized = True
        return True
    if num_processes is not None and process_id is not None and not 0 <= process_id < num_processes:
        raise DeviceError(f"--process-id {process_id} must lie in [0, --num-processes {num_processes})")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    _initialized = True
    return True


def _cluster_with_several_tasks() -> bool:
    """Started by `srun` or `mpirun` as one of several tasks (whose variables jax.distributed.initialize
    reads); an sbatch script's own process, outside srun, is not."""
    for variable in ("SLURM_STEP_NUM_TASKS", "OMPI_COMM_WORLD_SIZE"):
        value = os.environ.get(variable, "")
        if value.isdigit() and int(value) > 1:
            return True
    return False


def is_primary() -> bool:
    """Whether this process writes files (process 0; always true with one process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process reaches `name` (nothing with one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


# --- the mesh --------------------------------------------------------------------------------------
def make_batch_mesh(devices: int | None = None) -> Mesh:
    """A 1-D mesh (axis BATCH) over `devices` devices (default all); with several processes each
    contributes devices / process_count of its local devices."""
    available = jax.device_count()
    count = available if devices is None else int(devices)
    platform = jax.devices()[0].platform
    if count < 1 or count > available:
        raise DeviceError(f"--devices {count}: there are {available} {platform} device(s) "
                          f"({jax.process_count()} process(es)); choose 1 to {available}")
    processes = jax.process_count()
    if processes == 1:
        chosen = jax.devices()[:count]
    else:
        if count % processes:
            raise DeviceError(f"--devices {count} must be a multiple of the {processes} processes "
                              f"(each process gives the same number of its devices)")
        per_process = count // processes
        by_process: dict[int, list] = {}
        for device in jax.devices():
            by_process.setdefault(device.process_index, []).append(device)
        chosen = [d for p in sorted(by_process) for d in sorted(by_process[p], key=lambda d: d.id)[:per_process]]
    return Mesh(np.array(chosen), (BATCH,), axis_types=(AxisType.Auto,))


def mesh_size(mesh: Mesh | None) -> int:
    return 1 if mesh is None else int(mesh.size)


def is_sharded(mesh: Mesh | None) -> bool:
    """Whether `mesh` splits anything (more than one device)."""
    return mesh_size(mesh) > 1


def check_divisible(size: int, mesh: Mesh | None, what: str) -> None:
    """Raise DeviceError unless the batch `size` (named `what`, e.g. "num_envs") splits evenly."""
    n = mesh_size(mesh)
    if size % n:
        lower, upper = size - size % n, size + n - size % n
        raise DeviceError(f"{what}={size} does not divide evenly over --devices {n}: choose a multiple of {n} "
                          f"(e.g. {lower or upper} or {upper}) or another --devices")


def padded_size(size: int, mesh: Mesh | None) -> int:
    """The smallest multiple of the device count ≥ size (evaluation batches are padded to it)."""
    n = mesh_size(mesh)
    return -(-size // n) * n


# --- shardings -------------------------------------------------------------------------------------
def batch_spec(axis: int = 0) -> PartitionSpec:
    """PartitionSpec splitting dimension `axis` over BATCH (the others replicated)."""
    return PartitionSpec(*([None] * axis), BATCH)


def batch_sharding(mesh: Mesh, axis: int = 0) -> NamedSharding:
    return NamedSharding(mesh, batch_spec(axis))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def leading_shardings(tree: Any, mesh: Mesh, axis: int = 0) -> Any:
    """A pytree of NamedShardings for `tree` (arrays or ShapeDtypeStructs): dimension `axis` split,
    after checking it divides evenly; leaves with fewer dimensions are replicated."""
    def one(leaf):
        shape = np.shape(leaf)
        if len(shape) <= axis:
            return replicated_sharding(mesh)
        check_divisible(shape[axis], mesh, f"batch axis {axis} of an array {tuple(shape)}")
        return batch_sharding(mesh, axis)

    return jax.tree.map(one, tree)


def replicated_shardings(tree: Any, mesh: Mesh) -> Any:
    return jax.tree.map(lambda _: replicated_sharding(mesh), tree)


def place(tree: Any, shardings: Any) -> Any:
    """Put host or device arrays `tree` onto the devices with `shardings` (a matching pytree). With
    several processes every process must pass the same values (each keeps only its slices)."""
    if jax.process_count() == 1:
        return jax.device_put(tree, shardings)

    def one(leaf, sharding):
        host = np.asarray(fetch(leaf))
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(one, tree, shardings)


def shard_leading(tree: Any, mesh: Mesh | None, axis: int = 0) -> Any:
    """Place every leaf of `tree` split along dimension `axis` (the env / seed / episode batch) over
    the mesh; DeviceError if that dimension does not divide evenly. The identity for one device."""
    if not is_sharded(mesh):
        return tree
    return place(tree, leading_shardings(tree, mesh, axis))


def replicate(tree: Any, mesh: Mesh | None) -> Any:
    """Place a full copy of `tree` (parameters, optimiser states, keys) on every device of the mesh."""
    if not is_sharded(mesh):
        return tree
    return place(tree, replicated_shardings(tree, mesh))


def constrain(tree: Any, mesh: Mesh | None, axis: int | None = 0) -> Any:
    """Inside jit: ask XLA to keep dimension `axis` of every leaf split over the mesh (leaves with
    fewer dimensions untouched), or with axis=None a full copy on every device (an all-gather).
    Under vmap the vmapped dimension stays unconstrained. The identity for one device, so trainers
    call it unconditionally where they create an env batch."""
    if not is_sharded(mesh):
        return tree

    def one(leaf):
        if axis is None:
            return jax.lax.with_sharding_constraint(leaf, replicated_sharding(mesh))
        if np.ndim(leaf) <= axis:
            return leaf
        return jax.lax.with_sharding_constraint(leaf, batch_sharding(mesh, axis))

    return jax.tree.map(one, tree)


# --- host copies -----------------------------------------------------------------------------------
def fetch(tree: Any) -> Any:
    """NumPy copies of every leaf of `tree`, whole, on every process (an all-gather across processes
    for arrays split over several; every process must call it for the same arrays)."""
    def one(leaf):
        if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
            if leaf.is_fully_replicated:
                return np.asarray(leaf.addressable_data(0))
            from jax.experimental import multihost_utils

            return np.asarray(multihost_utils.process_allgather(leaf, tiled=True))
        return np.asarray(jax.device_get(leaf)) if isinstance(leaf, jax.Array) else leaf

    return jax.tree.map(one, tree)


def describe(mesh: Mesh | None) -> str:
    """A short line for logs: how many devices of which kind, over how many processes."""
    if mesh is None:
        return "1 device"
    platform = mesh.devices.flat[0].platform
    processes = len({d.process_index for d in mesh.devices.flat})
    return f"{mesh.size} {platform} device(s)" + (f" over {processes} processes" if processes > 1 else "")
