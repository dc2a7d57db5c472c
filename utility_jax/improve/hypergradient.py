"""The hypergradient of the upper level (Lemma 2) as a trajectory surrogate (DESIGN section 4).

Lemma 2: g = E_psi[(Q_grad - V_grad - C_pi (Q_c - V_c)) Q_r], C_pi = E_psi[(Q_grad - V_grad) Q_c] /
E_psi[(Q_c - V_c) Q_c]. With the identity E_psi[(Q_f - V_f) Q_g] = E[sum_k gamma^k f_k Lam^g_k],
Lam^g_k = sum_{t<=k} A_g(s_t, a_t), this is

    g = grad_theta E[ sum_k gamma^k r_theta(s_k, a_k) * sg(Lam^r_k - kappa Lam^c_k) ] / alpha,
    kappa = E[sum_k gamma^k c_k Lam^r_k] / E[sum_k gamma^k c_k Lam^c_k]  (0 when lambda = 0),

so Q_grad (one Q per parameter) is never fitted. The 1/alpha is the temperature of the soft
policy pi ∝ exp(Q / alpha). The on-policy steps come from running sums kept per env.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp


class SurrogateBatch(NamedTuple):
    """On-policy steps (any leading shape) with the theta-independent terms of the surrogate."""

    r: jax.Array
    """Ground-truth env reward r_k (the delayed one on delayed tasks)."""
    r_hat: jax.Array
    """Rescaled learned reward r_hat(s_k, a_k)."""
    cost: jax.Array
    """Cost c(s_k, a_k)."""
    disc: jax.Array
    """gamma^k, k the step index within the episode."""
    lam_r: jax.Array
    """Lam^r_k: running sum of the reward advantage A_r along the episode, step k included."""
    lam_c: jax.Array
    """Lam^c_k: running sum of the cost advantage A_c along the episode, step k included."""


def kappa_terms(batch: SurrogateBatch) -> tuple[jax.Array, jax.Array]:
    """Sample means of gamma^k c_k Lam^r_k (numerator) and gamma^k c_k Lam^c_k (denominator)."""
    ck = batch.disc * batch.cost
    return jnp.mean(ck * batch.lam_r), jnp.mean(ck * batch.lam_c)


def kappa_from_terms(num, den, lam, eps: float = 1e-8) -> jax.Array:
    """kappa = num / den while lambda > 0, else 0 (C_pi is used only when the constraint is
    active); 0 also when den is ~0 (no cost visited)."""
    safe = jnp.where(jnp.abs(den) > eps, den, 1.0)
    return jnp.where((lam > 0) & (jnp.abs(den) > eps), num / safe, 0.0)


def surrogate_hypergradient(
    reward_of_theta: Callable[[Any, jax.Array, jax.Array], jax.Array],
    theta: Any,
    batch: SurrogateBatch,
    kappa,
    alpha=1.0,
    baseline: str | None = None,
):
    """g_theta = grad_theta mean(gamma^k r_theta(r_k, r_hat_k) sg(Lam^r_k - kappa Lam^c_k)) / alpha.

    `reward_of_theta(theta, r, r_hat)` is the shaping reward. The mean over the steps estimates
    E[sum_k ...] / T for steps spread uniformly over episode times; the constant 1/T does not
    change the direction (and Adam removes it).

    `baseline="mean"` subtracts the batch mean from the weights gamma^k (Lam^r_k - kappa Lam^c_k)
    (not the paper's estimator). The surrogate then does not change when r_theta is shifted by
    a constant, so g_theta has no component along that shift: in an MDP without terminations the
    shift's true component is 0 (a constant added to every reward changes no soft-optimal
    policy); with terminations it is not, and the baseline drops it with the critics' errors in
    its estimate (docs/improve.md, "The constant shift").
    """
    weight = jax.lax.stop_gradient(batch.disc * (batch.lam_r - kappa * batch.lam_c))
    if baseline == "mean":
        weight = weight - jnp.mean(weight)
    elif baseline is not None:
        raise ValueError(f"unknown hypergradient baseline {baseline!r}; choose None or 'mean'")

    def surrogate(th):
        return jnp.mean(reward_of_theta(th, batch.r, batch.r_hat) * weight) / alpha

    return jax.grad(surrogate)(theta)
