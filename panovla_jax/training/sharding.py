"""Device mesh and sharding rules: data parallel over `data`, parameters sharded over `fsdp`.

The batch's leading axis is split over both mesh axes. A parameter (or optimizer moment) of at
least `min_fsdp_bytes` is split over `fsdp` along its largest axis that the fsdp size divides;
smaller ones are replicated, since sharding them costs more in collectives than it saves.
"""

from __future__ import annotations

import math

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"
FSDP_AXIS = "fsdp"
BATCH_AXES = (DATA_AXIS, FSDP_AXIS)


def make_mesh(fsdp_devices: int = 1, devices=None) -> Mesh:
    """A (data, fsdp) mesh over all devices (or `devices`), fsdp innermost."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp_devices < 1 or n % fsdp_devices:
        raise ValueError(f"fsdp_devices={fsdp_devices} must divide the number of devices ({n})")
    grid = np.array(devices).reshape(n // fsdp_devices, fsdp_devices)
    return Mesh(grid, (DATA_AXIS, FSDP_AXIS))


def fsdp_spec(
    shape: tuple[int, ...], itemsize: int, fsdp_size: int, min_fsdp_bytes: int = 4 * 2**20
) -> PartitionSpec:
    """PartitionSpec for one array under the FSDP rule above."""
    if fsdp_size == 1 or math.prod(shape) * itemsize < min_fsdp_bytes:
        return PartitionSpec()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % fsdp_size == 0:
            spec = [None] * len(shape)
            spec[axis] = FSDP_AXIS
            return PartitionSpec(*spec)
    return PartitionSpec()


def tree_shardings(mesh: Mesh, tree, min_fsdp_bytes: int = 4 * 2**20) -> object:
    """NamedShardings for every array leaf of `tree` (arrays or ShapeDtypeStructs)."""
    fsdp_size = mesh.shape[FSDP_AXIS]

    def one(leaf):
        if not hasattr(leaf, "shape"):
            return NamedSharding(mesh, PartitionSpec())
        spec = fsdp_spec(
            tuple(leaf.shape), np.dtype(leaf.dtype).itemsize, fsdp_size, min_fsdp_bytes
        )
        return NamedSharding(mesh, spec)

    return jax.tree.map(one, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis over every device."""
    return NamedSharding(mesh, PartitionSpec(BATCH_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch_divisible(global_batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(
            f"global batch {global_batch} is not divisible by the {n} devices of the mesh"
        )


def to_global_batch(local_batch, mesh: Mesh):
    """This host's share of a batch (numpy tree) → global jax.Arrays sharded over the mesh."""
    sharding = batch_sharding(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local_batch
    )
