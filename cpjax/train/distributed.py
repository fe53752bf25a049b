"""Several processes (hosts) in one run, through JAX's own `jax.distributed`.

Every process runs the same command with its own `--process-id`; process 0's address is the
coordinator. After `initialize`, `jax.devices()` lists every process's devices, the training
mesh spans them all, and arrays built by `global_array` live on all of them. Each process
makes (or reads) the same demos from the same seed, every process computes the same global
batch indices inside the jitted step and feeds its own devices' slice; only process 0 writes
metrics, checkpoints and results.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P


def initialize(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join the run coordinated at `coordinator` ("host:port", process 0's address).

    On CPU backends the cross-process collectives go through gloo (JAX's CPU default has
    none). Raises ValueError on a malformed address or ids.
    """
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--coordinator must be HOST:PORT, got {coordinator!r}")
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in 0..{num_processes - 1} for --num-processes {num_processes}, "
                         f"got {process_id}")
    if "cpu" in (jax.config.jax_platforms or "cpu").split(","):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)


def is_writer() -> bool:
    """Whether this process writes files (process 0)."""
    return jax.process_index() == 0


def global_array(x, sharding: jax.sharding.Sharding) -> jax.Array:
    """A host value (the same on every process) as one array over the sharding's devices,
    possibly spanning processes: each process supplies the pieces its own devices hold."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def local_value(x):
    """A replicated (possibly multi-process) array as a host NumPy value, from this process's
    own copy; other leaves pass through np.asarray."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(x.addressable_data(0))
    return np.asarray(x)


def make_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh "data" over `devices` (default: every device of every process)."""
    return jax.sharding.Mesh(np.array(jax.devices() if devices is None else devices), ("data",))


def batch_sharding(mesh) -> NamedSharding:
    """A leading batch (or environment) axis split over the mesh's devices."""
    return NamedSharding(mesh, P("data"))


def replicate(tree, mesh):
    """Every leaf, whole, on every device of `mesh` (which may span processes)."""
    sharding = NamedSharding(mesh, P())
    return jax.tree.map(lambda x: global_array(x, sharding), tree)
