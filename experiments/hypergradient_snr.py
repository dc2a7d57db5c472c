"""Is UTILITY's outer step signal or noise? The signal-to-noise ratio of the hypergradient.

At `cpu` scale theta's step looked like a random walk (session 6: the shaping offset
r_theta - r drifted by up to +-18 per step at theta_lr 1e-3, and smaller theta steps did no
worse). This script measures the estimator. It loads a finished run's explanation (one seed),
runs UTILITY's improvement stage as the pipeline does, and at several points of it (after
0, 1, ... chunks) runs `--replicas` copies of the next chunk from that same state, each with its
own key, recording every iteration's g_theta (`Improver.iteration_with_gradient`). The replicas
share the state (parameters, buffer, env states and the running Lam traces of the episodes in
progress); their histories part from the first iteration on, and after a chunk (50 iterations x
2 steps = one 100-step episode per env at `cpu` scale) no episode of the chunk's start is left.

From N estimates g_i of one gradient (flattened over theta):

    noise       sigma^2 = sum_i ||g_i - g_bar||^2 / (N - 1)     (one estimate's variance, total)
    signal      ||E g||^2 ~= ||g_bar||^2 - sigma^2 / N          (unbiased)
    SNR         ||E g||^2 / sigma^2 of one estimate (1 / SNR estimates give SNR 1)
    cosine      mean cos(g_i, g_j), i != j

applied to (a) the first iteration's g across replicas (shared history: only the newest two
steps differ), (b) the last iteration's g across replicas (histories apart), (c) each
replica's mean g over the chunk, and (d) theta's displacement over the chunk. (d) is what the
outer loop does: if the replicas move theta in unrelated directions, the outer step is noise.
Also: cos of (c)'s mean between consecutive points, and within each replica ||mean_t g_t|| /
mean_t ||g_t|| (1: a steady direction; ~1/sqrt(iterations): a random walk); and g's component
along a constant shift of r_theta (the output bias: E[sum_k gamma^k (Lam^r_k - kappa Lam^c_k)] /
alpha up to the 1/T of the mean), whose sign says whether the step raises or lowers the shaping
everywhere.

    python experiments/hypergradient_snr.py runs/ant-cpu-s7 \\
        --out results/cpu/hypergradient_snr/utility_s0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.explain.cost import cost_fn
from utility_jax.explain.irl import scaled_reward_fn
from utility_jax.improve import ImproveContext, ImproveHParams, Improver
from utility_jax.pipeline import reference_cost_return
from utility_jax.presets import improve_preset


def flat(tree) -> np.ndarray:
    """All leaves of a (batched) pytree as one (batch, n) array."""
    leaves = jax.tree_util.tree_leaves(tree)
    return np.concatenate([np.asarray(x).reshape(x.shape[0], -1) for x in leaves], axis=1)


def snr_stats(g: np.ndarray) -> dict:
    """Signal, noise, SNR and mean pairwise cosine of N estimates g (N, n) of one gradient."""
    n = g.shape[0]
    g_bar = g.mean(0)
    sigma2 = float(((g - g_bar) ** 2).sum(1).sum() / (n - 1))
    mean_sq = float((g_bar ** 2).sum())
    signal2 = mean_sq - sigma2 / n
    unit = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-30)
    cos = unit @ unit.T
    pair = float((cos.sum() - np.trace(cos)) / (n * (n - 1)))
    snr = signal2 / sigma2 if sigma2 > 0 else float("inf")
    return {"n": n, "mean_norm": float(np.sqrt(mean_sq)), "noise_norm": float(np.sqrt(sigma2)),
            "single_norm_mean": float(np.linalg.norm(g, axis=1).mean()),
            "signal_sq": signal2, "noise_sq": sigma2, "snr_single": snr,
            "estimates_for_snr_1": (1.0 / snr) if snr > 0 else None,
            "mean_pairwise_cosine": pair}


def shift_component(tree) -> np.ndarray:
    """The output-layer bias of a (batched) gradient or move of the shaping net, shape
    (batch...): r_theta = r + MLP_theta, so d r_theta / d bias = 1 at every step, and this is
    g's component along a constant shift of r_theta (its sign: whether the estimate raises or
    lowers the shaping everywhere; on hopper a lower one makes ending the episode pay)."""
    out = tree["params"][max(tree["params"], key=lambda k: int(k.split("_")[-1]))]
    return np.asarray(out["bias"])[..., 0]


def shift_stats(x: np.ndarray) -> dict:
    """Mean, sample std and the fraction of positive values of N scalar estimates."""
    return {"mean": float(x.mean()), "std": float(x.std(ddof=1)) if x.size > 1 else 0.0,
            "positive_fraction": float((x > 0).mean())}


def main() -> None:
    """Run the improvement stage of one seed and measure g_theta's SNR at several points."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dir", type=Path,
                   help="a finished run directory, or a bundle (utility_jax.portable, .tgz)")
    p.add_argument("--seed-index", type=int, default=0, help="which seed of the run (0-based)")
    p.add_argument("--points", default="0,1,3,6",
                   help="measure after these many improvement chunks (comma-separated)")
    p.add_argument("--replicas", type=int, default=16, help="replicas of the chunk per point")
    p.add_argument("--variant", default="utility", help="ImproveConfig.variant (must be shaped)")
    p.add_argument("--num-envs", type=int, default=None,
                   help="override the preset's parallel envs (the on-policy steps per estimate "
                        "are n_mid x num_envs); the warm-up is rounded up to a multiple of it")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()

    from run_dir_tools import load_seed_explanation

    saved, env, seed, ex = load_seed_explanation(a.run_dir, a.seed_index)
    cfg = dataclasses.replace(improve_preset(saved["preset"]), variant=a.variant)
    if a.num_envs:
        n, s = a.num_envs, cfg.sac
        starts = n * -(-s.learning_starts // n)
        per_chunk = s.steps_per_chunk * cfg.n_mid * n
        cfg = dataclasses.replace(cfg, sac=dataclasses.replace(
            s, num_envs=n, learning_starts=starts,
            total_env_steps=starts + cfg.num_chunks * per_chunk)).validate()
    improver = Improver(cfg, env, scaled_reward_fn(ex.reward_net), cost_fn)
    budget = saved.get("budget_fraction", 0.5) * reference_cost_return(
        ex, saved.get("budget_reference", "pi_hat"))
    hp = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), ImproveHParams(budget=budget))
    ctx = ImproveContext.from_explanation(ex)
    points = sorted(int(x) for x in a.points.split(","))
    if points[-1] > cfg.num_chunks:
        raise SystemExit(f"--points go up to {cfg.num_chunks} chunks (the preset's stage)")

    init = jax.jit(improver.init)
    chunk = jax.jit(improver.chunk)

    @jax.jit
    def replicas(st, keys):
        def one(k):
            def body(s, _):
                s, _, g = improver.iteration_with_gradient(s, hp, ctx)
                return s, g
            end, gs = jax.lax.scan(body, st._replace(key=k), None, length=cfg.sac.steps_per_chunk)
            move = jax.tree_util.tree_map(lambda a, b: a - b, end.theta, st.theta)
            return gs, move
        return jax.vmap(one)(keys)

    t0 = time.time()
    st = init(jax.random.PRNGKey(40_000 + seed), hp, ctx)
    rows, prev_mean, done, m = [], None, 0, None
    for c in points:
        while done < c:
            st, m = chunk(st, hp, ctx)
            done += 1
        keys = jax.random.split(jax.random.PRNGKey(50_000 + c), a.replicas)
        gs, move = replicas(st, keys)
        gs = jax.tree_util.tree_map(np.asarray, gs)  # leaves (replicas, iterations, ...)
        n_rep, n_it = a.replicas, cfg.sac.steps_per_chunk
        g_t = np.concatenate([x.reshape(n_rep, n_it, -1)
                              for x in jax.tree_util.tree_leaves(gs)], axis=2)  # (N, L, n)
        g_mean = g_t.mean(1)
        shift = shift_component(gs)                       # (N, L): the constant-shift part
        within = np.linalg.norm(g_mean, axis=1) / np.linalg.norm(g_t, axis=2).mean(1)
        row = {"chunk": c, "env_steps": int(st.env_steps), "lambda": float(st.lam),
               "alpha": float(jnp.exp(st.sac.log_alpha)),
               "first_iteration": snr_stats(g_t[:, 0]), "last_iteration": snr_stats(g_t[:, -1]),
               "chunk_mean": snr_stats(g_mean), "theta_move": snr_stats(flat(move)),
               "within_replica_steadiness": float(within.mean()),
               "random_walk_steadiness": float(1 / np.sqrt(cfg.sac.steps_per_chunk)),
               "shift_first_iteration": shift_stats(shift[:, 0]),
               "shift_chunk_mean": shift_stats(shift.mean(1)),
               "shift_move": shift_stats(shift_component(move))}
        if m is not None:
            row["eval_return"] = float(m["eval_return"])
        centre = g_mean.mean(0)
        if prev_mean is not None:
            row["cosine_with_previous_point"] = float(
                centre @ prev_mean / max(np.linalg.norm(centre) * np.linalg.norm(prev_mean), 1e-30))
        prev_mean = centre
        rows.append(row)
        print(f"chunk {c:3d}: SNR first it {row['first_iteration']['snr_single']:.3g}  last it "
              f"{row['last_iteration']['snr_single']:.3g}  chunk mean "
              f"{row['chunk_mean']['snr_single']:.3g}  theta move cos "
              f"{row['theta_move']['mean_pairwise_cosine']:.3f}  steadiness {within.mean():.3f} "
              f"(walk {row['random_walk_steadiness']:.3f})  cos(prev point) "
              f"{row.get('cosine_with_previous_point', float('nan')):.3f}  shift: chunk-mean g "
              f"{row['shift_chunk_mean']['mean']:+.3g} (positive in "
              f"{row['shift_chunk_mean']['positive_fraction']:.0%}), move "
              f"{row['shift_move']['mean']:+.3g}", flush=True)
    steps_per_estimate = cfg.n_mid * cfg.sac.num_envs
    res = {"run_dir": str(a.run_dir), "seed": seed, "variant": a.variant, "budget": budget,
           "num_envs": cfg.sac.num_envs,
           "replicas": a.replicas, "on_policy_steps_per_estimate": steps_per_estimate,
           "iterations_per_chunk": cfg.sac.steps_per_chunk, "theta_lr": float(hp.theta_lr),
           "theta_size": int(sum(x.size for x in jax.tree_util.tree_leaves(st.theta))),
           "points": rows, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
           "wall_s": time.time() - t0}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out} ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
