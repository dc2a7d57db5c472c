"""The cost c(s, a) on the misleading set C and the estimator of J_c(pi) (paper section 4.1).

    c(s, a) = c_max * k_max(s, a)  if k_max(s, a) >= cutoff,  else 0,
    k_max(s, a) = max_{(s_k, a_k) in C} exp(-d((s, a), (s_k, a_k))^2 / (2 h^2)),

so c = c_max at every pair of C, c in [cutoff * c_max, c_max] within distance
h * sqrt(2 ln(1 / cutoff)) of C (2.15 h for the default cutoff 0.1), and c = 0 elsewhere.

**Distance.** (s, a) is normalised per dimension with the mean and std of the demonstrated pairs;
d^2 = mean over the state dims of dz^2 + mean over the action dims of dz^2, so the state block and
the action block count equally however many dims each has (otherwise, with 27 observation dims and 8
action dims for ant, c would barely depend on the action and penalise states rather than pairs).

**Bandwidth rule.** Let rho be the median, over the pairs of C, of the distance to their n-th
nearest other demonstrated pair (n = ``bandwidth_neighbours``, default 10). Then
h = ``bandwidth_scale`` * rho / sqrt(2 ln(1 / cutoff)), floored at ``min_bandwidth`` (default 0.05,
for agents that repeat the same pair, e.g. while standing still): with scale 1 the support of a
typical bump ends exactly at its n-th neighbour, so each bump covers about n demonstrated pairs (on
trajectories: the adjacent steps around the pair), not D at large.

**J_c.** J_c(pi) = E[sum_t gamma^t c(s_t, a_t)] is estimated from on-policy steps by
:func:`cost_return`: sum of gamma^t c over the steps divided by the number of episode starts among
them (t = the step's time index in its episode). On whole episodes from reset this is the plain
Monte-Carlo mean; on a stream of steps of auto-resetting envs it is the ratio estimator.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """Static configuration of the cost."""

    bandwidth_neighbours: int = 10
    """n of the bandwidth rule: a bump's support reaches a typical pair's n-th neighbour in D."""
    action_scale: str = "data"
    """How the action dims are normalised: "data" (by D's per-dim std, the default) or "space"
    (by 1/sqrt(3), the std of a uniform action on [-1, 1]). With "data" a deterministic agent
    whose actions barely vary (std ~0.01 on ant at `cpu` scale) gives the cost a support so
    narrow in action space that pi_hat never reaches it (experiments/cost_reach_probe.py)."""


class CostHParams(NamedTuple):
    """Sweepable scalars of the cost."""

    c_max: Any = 1.0
    """Cost at the pairs of C."""
    bandwidth_scale: Any = 1.0
    """Multiplies the bandwidth of the rule (module docstring)."""
    min_bandwidth: Any = 0.05
    """Floor of h (normalised units)."""
    cutoff: Any = 0.1
    """Kernel values below this give c = 0."""


class CostParams(NamedTuple):
    """Everything c(s, a) needs (a pytree of arrays: data for a ``reward_fn``)."""

    centers: jax.Array
    """[K, O + A] the normalised pairs of C."""
    center_ok: jax.Array
    """[K] 1.0 for real pairs of C."""
    mean: jax.Array
    """[O + A] normalisation mean (from D)."""
    std: jax.Array
    """[O + A] normalisation std (from D)."""
    weight: jax.Array
    """[O + A] per-dim weight of d^2: 1/O on the state dims, 1/A on the action dims."""
    bandwidth: jax.Array
    """h."""
    c_max: jax.Array
    cutoff: jax.Array


def _sq_dist(za: jax.Array, zb: jax.Array, weight: jax.Array) -> jax.Array:
    """Weighted squared distances [Na, Nb] between rows of za [Na, D] and zb [Nb, D] (exact)."""
    return jnp.sum(weight * jnp.square(za[:, None, :] - zb[None, :, :]), axis=-1)


def _sq_dist_large(za: jax.Array, zb: jax.Array, weight: jax.Array) -> jax.Array:
    """Weighted squared distances [Na, Nb] between rows of za [Na, D] and zb [Nb, D] (expanded as
    |a|^2 + |b|^2 - 2 a.b, so no [Na, Nb, D] intermediate; clamped at 0)."""
    aa = jnp.sum(weight * za * za, axis=-1)
    bb = jnp.sum(weight * zb * zb, axis=-1)
    ab = (za * weight) @ zb.T
    return jnp.maximum(aa[:, None] + bb[None, :] - 2.0 * ab, 0.0)


def neighbour_distance(centers: jax.Array, center_ok: jax.Array, z: jax.Array, valid: jax.Array,
                        weight: jax.Array, n: int) -> jax.Array:
    """Median over the valid centers [K, D] of the distance to their n-th nearest valid row of
    z [N, D] other than themselves (the closest row, the center itself, is skipped)."""
    d2 = _sq_dist_large(centers, z, weight)
    d2 = jnp.where(valid[None, :] > 0, d2, jnp.inf)
    n = max(1, min(int(n), z.shape[0] - 1))
    nth = jnp.sqrt(jnp.sort(d2, axis=1)[:, n])
    ok = (center_ok > 0) & jnp.isfinite(nth)
    srt = jnp.sort(jnp.where(ok, nth, jnp.inf))
    cnt = jnp.sum(ok)
    return jnp.where(cnt > 0, srt[jnp.maximum((cnt - 1) // 2, 0)], 1.0)


def make_cost(pairs_obs: jax.Array, pairs_action: jax.Array, pairs_ok: jax.Array,
              data_obs: jax.Array, data_action: jax.Array, data_valid: jax.Array,
              cfg: CostConfig = CostConfig(), hp: CostHParams = CostHParams()) -> CostParams:
    """CostParams for the misleading pairs (pairs_*: [K, ...]) with the normalisation and the
    bandwidth taken from the demonstrated pairs (data_*: [N, ...]; the action dims by
    ``cfg.action_scale``)."""
    if cfg.action_scale not in ("data", "space"):
        raise ValueError(f"CostConfig.action_scale must be 'data' or 'space', got "
                         f"{cfg.action_scale!r}")
    O, A = data_obs.shape[-1], data_action.shape[-1]
    x = jnp.concatenate([data_obs, data_action], axis=-1)
    w = data_valid / jnp.maximum(data_valid.sum(), 1.0)
    mean = jnp.sum(w[:, None] * x, axis=0)
    std = jnp.sqrt(jnp.sum(w[:, None] * jnp.square(x - mean), axis=0))
    std = jnp.maximum(std, 1e-6 + 1e-3 * jnp.mean(std))
    if cfg.action_scale == "space":
        std = std.at[O:].set(jnp.asarray(1.0 / np.sqrt(3.0), std.dtype))
    weight = jnp.concatenate([jnp.full((O,), 1.0 / O), jnp.full((A,), 1.0 / A)])
    z = (x - mean) / std
    centers = (jnp.concatenate([pairs_obs, pairs_action], axis=-1) - mean) / std
    rho = neighbour_distance(centers, pairs_ok, z, data_valid, weight, cfg.bandwidth_neighbours)
    radius_per_h = jnp.sqrt(2.0 * jnp.log(1.0 / jnp.asarray(hp.cutoff, jnp.float32)))
    h = jnp.maximum(hp.bandwidth_scale * rho / radius_per_h, hp.min_bandwidth)
    return CostParams(centers=centers, center_ok=jnp.asarray(pairs_ok, jnp.float32), mean=mean,
                      std=std, weight=weight, bandwidth=jnp.asarray(h, jnp.float32),
                      c_max=jnp.asarray(hp.c_max, jnp.float32),
                      cutoff=jnp.asarray(hp.cutoff, jnp.float32))


def kernel_max(params: CostParams, obs: jax.Array, action: jax.Array) -> jax.Array:
    """max over C of the RBF kernel value, for obs [B, O], action [B, A] -> [B]."""
    z = (jnp.concatenate([obs, action], axis=-1) - params.mean) / params.std
    d2 = _sq_dist(z, params.centers, params.weight)
    k = jnp.exp(-d2 / (2.0 * jnp.square(params.bandwidth)))
    return jnp.max(jnp.where(params.center_ok[None, :] > 0, k, 0.0), axis=-1)


def cost_fn(params: CostParams, obs: jax.Array, action: jax.Array) -> jax.Array:
    """c(s, a) for obs [B, O], action [B, A] -> [B]: c_max * kernel, cut to 0 below ``cutoff``."""
    k = kernel_max(params, obs, action)
    return jnp.where(k >= params.cutoff, params.c_max * k, 0.0)


def cost_return(params: CostParams, obs: jax.Array, action: jax.Array, step_index: jax.Array,
                discount: float, valid: jax.Array | None = None) -> jax.Array:
    """Estimate of J_c(pi) = E[sum_t gamma^t c(s_t, a_t)] from on-policy steps (any leading shape):
    sum of valid gamma^t c divided by the number of valid steps with t = 0 (module docstring)."""
    lead = step_index.shape
    o = obs.reshape((-1, obs.shape[-1]))
    a = action.reshape((-1, action.shape[-1]))
    c = cost_fn(params, o, a).reshape(lead)
    v = jnp.ones(lead) if valid is None else valid
    disc = jnp.power(jnp.asarray(discount, jnp.float32), step_index.astype(jnp.float32))
    starts = jnp.sum(v * (step_index == 0))
    return jnp.sum(v * disc * c) / jnp.maximum(starts, 1.0)
