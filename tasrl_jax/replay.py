"""A fixed-size replay buffer that lives on the device as a pytree (a ring buffer).

    buffer = replay_init(dummy_transition, capacity)     # any pytree; leaves get a leading capacity axis
    buffer = replay_add(buffer, batch)                   # batch: the same pytree with a leading axis n
    sample = replay_sample(buffer, key, batch_size)      # uniform over the written slots only

Everything is pure and jittable (vmap it for several seeds). Writes wrap around: once full, the oldest
transitions are overwritten first. Sampling draws indices in [0, size), and `size` counts written
slots, so a partly filled buffer never returns its zero-initialised slots; the caller must not sample
an empty buffer (training fills it with warm-up steps first).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    """data: the stored pytree, every leaf (capacity, ...); position: () int32, the next slot to write;
    size: () int32, how many slots hold data (≤ capacity)."""

    data: Any
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]


def replay_init(dummy: Any, capacity: int) -> ReplayBuffer:
    """An empty buffer for transitions shaped like the pytree `dummy` (one transition, no batch axis)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")
    leaves = jax.tree.leaves(dummy)
    if not leaves:
        raise ValueError("replay_init needs a dummy transition with at least one array leaf")
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), dummy)
    return ReplayBuffer(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def replay_add(buffer: ReplayBuffer, batch: Any) -> ReplayBuffer:
    """Write the n transitions of `batch` (leading axis n ≤ capacity) at position, position+1, … mod
    capacity."""
    capacity = buffer.capacity
    sizes = {jnp.shape(leaf)[0] for leaf in jax.tree.leaves(batch)}
    if len(sizes) != 1:
        raise ValueError(f"every leaf of a replay batch needs the same leading size, got {sorted(sizes)}")
    n = sizes.pop()
    if n > capacity:
        raise ValueError(f"cannot add {n} transitions at once to a buffer of capacity {capacity}")
    indices = (buffer.position + jnp.arange(n, dtype=jnp.int32)) % capacity
    data = jax.tree.map(lambda stored, new: stored.at[indices].set(new.astype(stored.dtype)), buffer.data, batch)
    return ReplayBuffer(
        data=data,
        position=(buffer.position + n) % capacity,
        size=jnp.minimum(buffer.size + n, capacity),
    )


def replay_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Any:
    """`batch_size` transitions drawn uniformly with replacement from the written slots."""
    indices = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda stored: stored[indices], buffer.data)


def replay_add_masked(buffer: ReplayBuffer, batch: Any, mask: jax.Array) -> ReplayBuffer:
    """Write only the transitions of `batch` (leading axis n) where `mask` (n,) is True, in order.

    For rollouts with a static shape whose finished steps must not be stored. The valid ones are
    packed (by their rank among the valid) into consecutive slots; when more than `capacity` are
    valid, only the last `capacity` of them are kept, as a ring buffer would after writing them all.
    """
    capacity = buffer.capacity
    mask = jnp.asarray(mask, bool)
    count = jnp.sum(mask, dtype=jnp.int32)
    rank = jnp.cumsum(mask, dtype=jnp.int32) - 1
    keep = mask & (rank >= count - capacity)
    # Slots past the end are dropped by the scatter: that is how masked-out rows vanish.
    indices = jnp.where(keep, (buffer.position + rank) % capacity, capacity)
    data = jax.tree.map(
        lambda stored, new: stored.at[indices].set(new.astype(stored.dtype), mode="drop"), buffer.data, batch
    )
    return ReplayBuffer(
        data=data,
        position=(buffer.position + count) % capacity,
        size=jnp.minimum(buffer.size + count, capacity),
    )
