"""Seed sweeps sharded over the local devices of one host, with JAX's own sharding.

A sweep is a function vmapped over a leading seed axis (``jax.vmap(sac.train)``,
``jax.vmap(sac.chunk)``, ...). Sharding it needs no scheduler: a one-axis ``Mesh`` named ``seeds``
over N local devices, the batched inputs placed with ``NamedSharding(mesh, P('seeds'))`` (seed
block i on device i), and ``jax.jit`` with the same sharding on every output. XLA then runs S / N
seeds on each device; as the seeds do not interact there are no collectives, and each seed's
numbers are those of the unsharded sweep.

    mesh = seed_mesh(devices=None, seeds=8)            # all local devices that divide 8
    train = sweep_jit(sac.train, mesh)                 # jit(vmap(train)), seed-sharded
    ts, metrics = train(seed_keys(0, 8), sweep_hparams(hp, 8))

The seed count must be a multiple of the device count (``check_seeds`` says what to change).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SEED_AXIS = "seeds"
"""Name of the mesh axis that carries the seeds."""


def _divisors_up_to(n: int, limit: int) -> list[int]:
    return [d for d in range(1, min(n, limit) + 1) if n % d == 0]


def seed_mesh(devices: int | None = None, seeds: int | None = None) -> Mesh:
    """A one-axis mesh (axis ``'seeds'``) over the first `devices` local devices.

    ``devices=None`` is automatic: all local devices, or, when `seeds` is given, the largest device
    count <= jax.local_device_count() that divides `seeds` (so automatic never fails). An explicit
    count must be 1 <= devices <= jax.local_device_count(), and must divide `seeds` when that is
    given; otherwise a ValueError says what to pass instead.
    """
    local = jax.local_devices()
    if devices is None:
        n = len(local) if seeds is None else _divisors_up_to(seeds, len(local))[-1]
    else:
        n = int(devices)
        if n < 1:
            raise ValueError(f"--devices must be >= 1, got {devices}; omit it to use all "
                             f"{len(local)} local devices")
        if n > len(local):
            hint = (f"; on CPU, set XLA_FLAGS=--xla_force_host_platform_device_count={n} before "
                    "jax is imported to emulate that many devices"
                    if jax.default_backend() == "cpu" else "")
            raise ValueError(f"--devices {n} asks for more devices than the {len(local)} local "
                             f"{jax.default_backend()} device(s) JAX sees: pass --devices <= "
                             f"{len(local)}, or omit it to use all of them{hint}")
    mesh = Mesh(np.asarray(local[:n]), (SEED_AXIS,))
    if seeds is not None:
        check_seeds(seeds, mesh)
    return mesh


def check_seeds(seeds: int, mesh: Mesh) -> None:
    """Raise ValueError, suggesting a valid seed or device count, unless `seeds` is a positive
    multiple of the mesh's device count."""
    n = mesh.size
    if seeds >= 1 and seeds % n == 0:
        return
    up = max(n, -(-seeds // n) * n)
    down = (seeds // n) * n
    other = f" or {down}" if down >= n and down != up else ""
    fits = _divisors_up_to(seeds, n)[-1] if seeds >= 1 else 1
    raise ValueError(f"{seeds} seeds cannot be split evenly over {n} devices: use --seeds {up}"
                     f"{other} (a multiple of {n}), or --devices {fits} (the most devices that "
                     f"divide {seeds} seeds)")


def seed_sharding(mesh: Mesh) -> NamedSharding:
    """The sharding of a seed-batched array: leading axis split over the mesh, the rest whole."""
    return NamedSharding(mesh, P(SEED_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of an unbatched array: a full copy on every device of the mesh."""
    return NamedSharding(mesh, P())


def shard_seeds(tree: Any, mesh: Mesh, seeds: int | None = None) -> Any:
    """Place every leaf of `tree` with its leading (seed) axis split over `mesh`; scalars are
    replicated.

    Leaves already placed so are returned as they are (no copy). Every non-scalar leaf's leading
    dimension must be a multiple of the device count (ValueError otherwise). With `seeds`, leaves
    whose leading dimension is not `seeds` are taken as unbatched and replicated instead (for a
    context that mixes per-seed and shared arrays). Placement never changes values.
    """
    seeded, rep = seed_sharding(mesh), replicated(mesh)

    def place(x):
        x = x if isinstance(x, jax.Array) else jnp.asarray(x)
        if x.ndim == 0 or (seeds is not None and x.shape[0] != seeds):
            return jax.device_put(x, rep)
        check_seeds(x.shape[0], mesh)
        return jax.device_put(x, seeded)

    return jax.tree_util.tree_map(place, tree)


def placed_like(template: Any, mesh: Mesh | None, seeds: int | None = None) -> Any:
    """`template` (arrays or ``jax.eval_shape`` output) as ``ShapeDtypeStruct``s carrying the
    sharding ``shard_seeds(template, mesh, seeds)`` would give (``mesh=None``: the default device).

    A restore target: orbax then reads a checkpoint onto this placement whatever the device count
    it was saved with (without one it refuses checkpoints saved on another topology).
    """
    if mesh is None:
        one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=one),
                                      template)
    seeded, rep = seed_sharding(mesh), replicated(mesh)

    def spec(x):
        batched = len(x.shape) > 0 and (seeds is None or x.shape[0] == seeds)
        if batched:
            check_seeds(x.shape[0], mesh)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=seeded if batched else rep)

    return jax.tree_util.tree_map(spec, template)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Place every leaf of `tree` whole on every device of `mesh` (unbatched inputs of a sweep)."""
    rep = replicated(mesh)
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(x if isinstance(x, jax.Array) else jnp.asarray(x), rep), tree)


def sweep_jit(
    fn: Callable,
    mesh: Mesh,
    in_axes: int | None | Sequence[int | None] = 0,
    donate_argnums: int | tuple[int, ...] = (),
) -> Callable:
    """``jax.jit(jax.vmap(fn, in_axes))`` with the seed axis sharded over `mesh`.

    `in_axes` is 0 (batched) or None (unbatched, replicated) for all positional arguments at once
    or per argument. The returned function places its arguments (``shard_seeds`` / ``replicate``;
    a no-op for arguments already placed, e.g. the state returned by the previous call), then runs
    the jitted program whose outputs all carry ``seed_sharding(mesh)``, so a chunk's state can be
    fed back, donated, without resharding or recompiling. The jitted function itself is the
    attribute ``.jitted`` (for ``.lower(...).compile()``).
    """
    def sharding_of(ax):
        if ax is None:
            return replicated(mesh)
        if ax == 0:
            return seed_sharding(mesh)
        raise ValueError(f"sweep_jit shards the leading axis: in_axes entries must be 0 or None, "
                         f"got {ax!r}")

    per_arg = isinstance(in_axes, (tuple, list))
    in_shardings = tuple(map(sharding_of, in_axes)) if per_arg else sharding_of(in_axes)
    jitted = jax.jit(jax.vmap(fn, in_axes=tuple(in_axes) if per_arg else in_axes),
                     in_shardings=in_shardings, out_shardings=seed_sharding(mesh),
                     donate_argnums=donate_argnums)

    def call(*args):
        axes = in_axes if per_arg else (in_axes,) * len(args)
        if len(axes) != len(args):
            raise TypeError(f"sweep_jit: {len(args)} positional arguments for {len(axes)} in_axes")
        placed = [shard_seeds(a, mesh) if ax == 0 else replicate(a, mesh)
                  for a, ax in zip(args, axes, strict=True)]
        return jitted(*placed)

    call.jitted = jitted
    call.__doc__ = f"Seed-sharded sweep of {getattr(fn, '__qualname__', fn)!r} over {mesh.size} devices."
    return call


def devices_of(tree: Any) -> int:
    """The number of distinct devices holding the leaves of `tree` (1 for an unsharded sweep)."""
    return len({d for x in jax.tree_util.tree_leaves(tree) for d in x.sharding.device_set})
