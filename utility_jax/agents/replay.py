"""Ring replay buffer of explicit size, stored as a pytree of preallocated arrays."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Transition(NamedTuple):
    """One environment transition as stored in the buffer (batched: leading axis = rows)."""

    obs: jax.Array
    """Observation s_t the action was taken in."""
    action: jax.Array
    """Action a_t in [-1, 1]^A."""
    reward: jax.Array
    """Ground-truth env reward paid at this step (delayed on delayed tasks); reward_fn reshapes it."""
    next_obs: jax.Array
    """True next observation s_{t+1} (before any auto-reset)."""
    discount: jax.Array
    """1 - terminated: 0 only at true terminations; time-limit truncations are bootstrapped."""


class ReplayBuffer(NamedTuple):
    """Ring buffer: `data` holds `capacity` rows; `pos` is the next write row, `size` the fill."""

    data: Any
    """Pytree of arrays with leading axis `capacity`."""
    pos: jax.Array
    """int32 scalar: next row to write."""
    size: jax.Array
    """int32 scalar: number of valid rows (<= capacity)."""

    @property
    def capacity(self) -> int:
        """Number of rows the buffer holds (static)."""
        return jax.tree_util.tree_leaves(self.data)[0].shape[0]


def buffer_init(capacity: int, example: Any) -> ReplayBuffer:
    """An empty buffer of `capacity` rows shaped like one unbatched `example` row."""
    if capacity < 1:
        raise ValueError(f"replay buffer capacity must be >= 1, got {capacity}")
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def buffer_insert(buffer: ReplayBuffer, rows: Any) -> ReplayBuffer:
    """Write a batch of rows (leading axis n <= capacity) at the ring position, overwriting oldest."""
    n = jax.tree_util.tree_leaves(rows)[0].shape[0]
    cap = buffer.capacity
    if n > cap:
        raise ValueError(f"cannot insert {n} rows into a buffer of capacity {cap}")
    idx = (buffer.pos + jnp.arange(n, dtype=jnp.int32)) % cap
    data = jax.tree_util.tree_map(lambda d, x: d.at[idx].set(x.astype(d.dtype)), buffer.data, rows)
    return ReplayBuffer(data, (buffer.pos + n) % cap, jnp.minimum(buffer.size + n, cap))


def buffer_recent(buffer: ReplayBuffer, n: int) -> tuple[Any, jax.Array]:
    """The ``n`` most recently written rows, oldest first, and their validity [n] (1.0 for rows
    that were written, 0.0 for the part of the window before the buffer's first row)."""
    cap = buffer.capacity
    if n > cap:
        raise ValueError(f"cannot read {n} rows from a buffer of capacity {cap}")
    ar = jnp.arange(n, dtype=jnp.int32)
    idx = (buffer.pos - n + ar) % cap
    valid = (ar >= n - buffer.size).astype(jnp.float32)
    return jax.tree_util.tree_map(lambda d: d[idx], buffer.data), valid


def buffer_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Any:
    """Uniformly sample `batch_size` rows (with replacement) from the filled part of the buffer."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda d: d[idx], buffer.data)
