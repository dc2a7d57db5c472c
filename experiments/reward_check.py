"""Does r_hat track r? The explanation's learned reward checked against the true reward on the
agent's demonstrations and on pi_hat's own episodes, per seed of a bundle (issue 4 / issue 8:
why pi_hat fails on halfcheetah).

For each seed of the bundle: 10 fresh episodes of the agent's deterministic policy (D) and 10 of
pi_hat's (deterministic), made here from the bundle's actors and explanations; on their valid
steps, the Pearson correlation of r_hat (on r's scale, `Explanation.r_hat_scaled`) with the dense
true reward r (the task's per-step reward before any delay), on D, on pi_hat's episodes and on
both pooled; each side's mean r and mean r_hat per step; and whether r_hat ranks D above pi_hat
as r does (the likelihood's gradient drives the learner towards what r_hat rates higher).

    python experiments/reward_check.py results/bundles/bundle_dense_halfcheetah_s5.tgz \\
        --out results/cpu/reward_check/dense_halfcheetah.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def reward_stats(r_d, rh_d, r_p, rh_p) -> dict:
    """Statistics of r_hat against r on the valid steps of D (``r_d``, ``rh_d``: 1-d arrays) and
    of pi_hat's episodes (``r_p``, ``rh_p``): Pearson correlations on each side and pooled
    (None where a side's r or r_hat is constant), each side's means, and the sign agreement of
    the two gaps mean(D) - mean(pi_hat) under r and under r_hat."""
    def corr(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        if a.size < 2 or np.std(a) == 0 or np.std(b) == 0:
            return None
        return float(np.corrcoef(a, b)[0, 1])

    gap_r = float(np.mean(r_d) - np.mean(r_p))
    gap_rh = float(np.mean(rh_d) - np.mean(rh_p))
    return {"corr_demos": corr(r_d, rh_d), "corr_pi_hat": corr(r_p, rh_p),
            "corr_pooled": corr(np.concatenate([r_d, r_p]), np.concatenate([rh_d, rh_p])),
            "r_demos": float(np.mean(r_d)), "r_hat_demos": float(np.mean(rh_d)),
            "r_pi_hat": float(np.mean(r_p)), "r_hat_pi_hat": float(np.mean(rh_p)),
            "gap_r": gap_r, "gap_r_hat": gap_rh, "ranks_like_r": bool(gap_r * gap_rh > 0)}


def main(argv=None) -> dict:
    """Command-line entry (see the module docstring); returns the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("bundle", type=Path, help="a bundle of an explained run, with actors")
    p.add_argument("--episodes", type=int, default=10, help="episodes of each policy per seed")
    p.add_argument("--seed", type=int, default=0, help="key of the episodes")
    p.add_argument("--out", type=Path, default=Path("results/cpu/reward_check/reward_check.json"))
    a = p.parse_args(argv)

    import jax

    from utility_jax.agents.algos import policy_fn
    from utility_jax.explain import explain_preset
    from utility_jax.explain.demos import black_box, collect_demos
    from utility_jax.explain.stage import load_explanation
    from utility_jax.portable import BundleError, bundle_actors, import_bundle
    from utility_jax.report.metrics import git_commit

    try:
        env, agent_net, actors, cfg = bundle_actors(a.bundle)
    except BundleError as e:
        raise SystemExit(f"reward_check: {e}") from None
    first, seeds = int(cfg.get("seed", 0)), int(cfg["seeds"])
    ecfg = explain_preset(cfg["preset"])
    res = {"bundle": str(a.bundle), "task": cfg["task"], "delay": cfg["delay"],
           "episode_length": cfg["episode_length"], "episodes": a.episodes, "seed": a.seed,
           "commit": git_commit(), "seeds": {}}

    def rollouts(actor, ex, k_d, k_p):
        """[(valid, r, r_hat on r's scale)] on D's episodes (the agent's deterministic policy)
        and on pi_hat's (deterministic): one program for every seed (actor and explanation
        are its arguments)."""
        agent = black_box(policy_fn(agent_net, deterministic=True), actor)
        out = []
        for pol, k in ((agent, k_d), (ex.pi_hat(deterministic=True), k_p)):
            d = collect_demos(env, pol, k, a.episodes, keep_states=False)
            out.append((d.valid, d.dense_reward, ex.r_hat_scaled(d.obs, d.action)))
        return out

    roll = jax.jit(rollouts)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            import_bundle(a.bundle, Path(tmp), cfg)
        except BundleError as e:
            raise SystemExit(f"reward_check: {e}") from None
        for i in range(seeds):
            ex = load_explanation(Path(tmp) / "explain" / f"seed{first + i}", env, ecfg)
            actor = jax.tree_util.tree_map(lambda x, i=i: x[i], actors)
            k_d, k_p = jax.random.split(jax.random.PRNGKey(a.seed + i))
            # metrics are a static field that differs per seed: dropped, so nothing retraces
            sides = []
            for valid, r, rh in jax.device_get(roll(actor, ex.replace(metrics={}), k_d, k_p)):
                valid = np.asarray(valid, bool).ravel()
                sides += [np.asarray(r).ravel()[valid], np.asarray(rh).ravel()[valid]]
            st = reward_stats(*sides)
            st["return_demos"] = float(np.sum(sides[0]) / a.episodes)
            st["return_pi_hat"] = float(np.sum(sides[2]) / a.episodes)
            res["seeds"][str(first + i)] = st
            print(f"[reward_check] seed {first + i}: corr(r_hat, r) D {st['corr_demos']:.3f}, "
                  f"pi_hat {st['corr_pi_hat']:.3f}, pooled {st['corr_pooled']:.3f}; "
                  f"mean r D {st['r_demos']:.2f} pi_hat {st['r_pi_hat']:.2f}, r_hat D "
                  f"{st['r_hat_demos']:.2f} pi_hat {st['r_hat_pi_hat']:.2f}", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")
    return res


if __name__ == "__main__":
    main()
