"""Low-level explanation: the misleading level of every demonstrated pair and the top-K set C.

Definition 1 of the paper (with Q^{pi_A}_r replaced by Q^{pi_hat}_r, section 3, and that by its
regression Q_omega, appendix B.2):

    l(s, a) = max_{a'} Q_omega(s, a') - Q_omega(s, a)   for every (s, a) in D.

The max over the continuous action box is taken over candidates: the demonstrated action a itself
(so l >= 0 exactly), ``policy_candidates`` samples of pi_hat(.|s), ``uniform_candidates`` uniform
samples of [-1, 1]^A, and ``ascent_starts`` of the best of these refined by ``ascent_steps`` steps of
normalised gradient ascent on a' (a' <- clip(a' + eta * g / |g|, -1, 1), g = grad_a' Q_omega),
keeping the best point ever visited. The arg max is returned as the best candidate a'.

C = the K pairs of D with the largest l (``top_k``, default 10: about one per demonstrated
trajectory for m = 10; invalid steps of D are never chosen), sorted by decreasing l.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from utility_jax.explain.demos import PolicyFn

QApply = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]
"""``q_apply(q_params, obs[..., O], action[..., A], feat[..., E]) -> Q[...]``."""


@dataclasses.dataclass(frozen=True)
class MisleadingConfig:
    """Static configuration of the misleading level and of C."""

    top_k: int = 10
    """K, the size of the misleading set C."""
    policy_candidates: int = 16
    """Candidate actions a' sampled from pi_hat(.|s) per pair."""
    uniform_candidates: int = 64
    """Candidate actions a' drawn uniformly from [-1, 1]^A per pair."""
    ascent_starts: int = 4
    """Best candidates per pair refined by gradient ascent on a' (0: no ascent)."""
    ascent_steps: int = 10
    """Normalised gradient-ascent steps per start."""
    pair_batch: int = 1024
    """Pairs whose candidates are scored at once (``lax.map``'s batch; 0: all at once). Q_omega's
    activations for a batch are pairs x candidates x hidden width x ensemble members: at T = 1000
    all 10,000 pairs of 10 demonstrations at once asked an H100 for 38.7 GiB for 5 seeds
    (session 67); in batches of 1,024 XLA's analysis of the program finds 7.5 GiB of
    temporaries, against 39.6 GiB (``benchmarks/misleading_memory.py``, dev CPU), and T = 100's
    1,000 pairs a seed run all at once, as before. Batches change no value, only the order of
    the work."""

    def validate(self) -> "MisleadingConfig":
        """Raise ValueError for an impossible configuration."""
        if self.top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {self.top_k}")
        if min(self.policy_candidates, self.uniform_candidates, self.ascent_starts,
               self.ascent_steps, self.pair_batch) < 0:
            raise ValueError("candidate counts must be >= 0")
        if self.ascent_starts > 1 + self.policy_candidates + self.uniform_candidates:
            raise ValueError("ascent_starts exceeds the number of candidates")
        return self


class MisleadingHParams(NamedTuple):
    """Sweepable scalars of the misleading level."""

    ascent_step_size: Any = 0.05
    """eta: length of each normalised gradient step on a' (action units)."""


class MisleadingLevels(NamedTuple):
    """l and its arg max for a flat batch of pairs ([N] leading axes)."""

    level: jax.Array
    """[N] l(s, a) >= 0."""
    best_action: jax.Array
    """[N, A] the best candidate a'."""
    q_action: jax.Array
    """[N] Q_omega(s, a)."""
    q_best: jax.Array
    """[N] Q_omega(s, a') = max over the candidates."""


class MisleadingPairs(NamedTuple):
    """The top-K misleading set C ([K] leading axes), most misleading first."""

    level: jax.Array
    """[K] l(s, a), non-increasing."""
    index: jax.Array
    """[K] int32 flat index j * T + t of the pair in D."""
    traj: jax.Array
    """[K] int32 trajectory j."""
    step: jax.Array
    """[K] int32 step t."""
    obs: jax.Array
    """[K, O] state (observation) s."""
    action: jax.Array
    """[K, A] the agent's action a."""
    best_action: jax.Array
    """[K, A] the best candidate action a'."""
    q_action: jax.Array
    """[K] Q_omega(s, a)."""
    q_best: jax.Array
    """[K] Q_omega(s, a')."""
    ok: jax.Array
    """[K] 1.0 for real pairs (0.0 only if D has fewer than K valid pairs)."""


def misleading_level(q_apply: QApply, q_params, obs: jax.Array, action: jax.Array,
                     feat: jax.Array, key: jax.Array, policy_fn: PolicyFn, policy_params,
                     cfg: MisleadingConfig = MisleadingConfig(),
                     hp: MisleadingHParams = MisleadingHParams()) -> MisleadingLevels:
    """l(s, a) for a flat batch of pairs obs [N, O], action [N, A] with Q_omega's state features
    feat [N, E] (module docstring)."""
    cfg.validate()
    n, A = action.shape
    k_pol, k_uni = jax.random.split(key)
    cands = [action[:, None]]
    if cfg.policy_candidates:
        rep = jnp.repeat(obs, cfg.policy_candidates, axis=0)
        pa = policy_fn(policy_params, rep, k_pol).reshape(n, cfg.policy_candidates, A)
        cands.append(pa)
    if cfg.uniform_candidates:
        cands.append(jax.random.uniform(k_uni, (n, cfg.uniform_candidates, A), minval=-1.0,
                                        maxval=1.0))
    cands = jnp.clip(jnp.concatenate(cands, axis=1), -1.0, 1.0)  # [N, C, A]

    def score(xs):  # one batch of pairs: obs [B, O], feat [B, E], candidates [B, C, A]
        o_b, f_b, c_b = xs
        b = o_b.shape[0]

        def q_of(a):  # a: [B, C', A] -> [B, C']
            c = a.shape[1]
            o = jnp.broadcast_to(o_b[:, None], (b, c, o_b.shape[-1]))
            f = jnp.broadcast_to(f_b[:, None], (b, c, f_b.shape[-1]))
            return q_apply(q_params, o, a, f)

        q_c = q_of(c_b)
        q_a = q_c[:, 0]
        best_q = jnp.max(q_c, axis=1)
        best_a = jnp.take_along_axis(c_b, jnp.argmax(q_c, axis=1)[:, None, None], axis=1)[:, 0]

        if cfg.ascent_starts > 0 and cfg.ascent_steps > 0:
            _, top = jax.lax.top_k(q_c, cfg.ascent_starts)
            start = jnp.take_along_axis(c_b, top[..., None], axis=1)  # [B, S, A]
            grad_q = jax.grad(lambda a: jnp.sum(q_of(a)))

            def body(carry, _):
                a, qb, ab = carry
                g = grad_q(a)
                g = g / (jnp.linalg.norm(g, axis=-1, keepdims=True) + 1e-12)
                a = jnp.clip(a + hp.ascent_step_size * g, -1.0, 1.0)
                q = q_of(a)
                qm = jnp.max(q, axis=1)
                am = jnp.take_along_axis(a, jnp.argmax(q, axis=1)[:, None, None], axis=1)[:, 0]
                better = qm > qb
                return (a, jnp.where(better, qm, qb), jnp.where(better[:, None], am, ab)), None

            (_, best_q, best_a), _ = jax.lax.scan(body, (start, best_q, best_a), None,
                                                  length=cfg.ascent_steps)
        return q_a, best_q, best_a

    def score_one(x):  # one pair, scored as a batch of one (lax.map vmaps it over a batch)
        return tuple(y[0] for y in score(tuple(z[None] for z in x)))

    if cfg.pair_batch and n > cfg.pair_batch:
        # Each pair's candidates and ascent are its own, so batches of pairs change no value.
        q_a, best_q, best_a = jax.lax.map(score_one, (obs, feat, cands),
                                          batch_size=cfg.pair_batch)
    else:
        q_a, best_q, best_a = score((obs, feat, cands))
    # >= 0 by construction: a itself is a candidate and the ascent only keeps improvements.
    return MisleadingLevels(level=best_q - q_a, best_action=best_a,
                            q_action=q_a, q_best=best_q)


def top_k_pairs(levels: MisleadingLevels, obs: jax.Array, action: jax.Array, valid: jax.Array,
                length: int, k: int) -> MisleadingPairs:
    """C: the ``k`` valid pairs with the largest l, sorted by decreasing l (flat inputs [m * T];
    ``length`` = T maps a flat index to (trajectory, step))."""
    score = jnp.where(valid > 0, levels.level, -jnp.inf)
    vals, idx = jax.lax.top_k(score, k)
    ok = jnp.isfinite(vals).astype(jnp.float32)
    idx = idx.astype(jnp.int32)
    return MisleadingPairs(
        level=jnp.where(ok > 0, vals, 0.0), index=idx, traj=idx // length, step=idx % length,
        obs=obs[idx], action=action[idx], best_action=levels.best_action[idx],
        q_action=levels.q_action[idx], q_best=levels.q_best[idx], ok=ok)
