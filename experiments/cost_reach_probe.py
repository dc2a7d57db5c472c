"""How far from the misleading pairs does pi_hat go? Why the constraint never binds at `cpu` scale.

In every deterministic-demonstration run so far J_c(pi_hat) = 0 exactly (so b = 0) and UTILITY's
cost rate stays 0: the improving policy never steps where c > 0, lambda stays 0 and the
constraint does nothing (docs/improve.md). This script loads a finished run's explanation
(one seed), rolls out pi_hat (sampled and deterministic, `--episodes` fresh episodes each), and
measures every step's distance to C in the cost's own metric (explain/cost.py: per-dim
normalisation by D, state and action blocks weighted equally), in units of the bandwidth h:

    d_min / h        distance to the nearest pair of C; c > 0 needs d_min / h <= sqrt(2 ln(1/cutoff))
                     (2.15 for the default cutoff 0.1)
    state part       the state block's share of d^2 at that pair, and the state-only distance to
                     C's nearest state (is it the states or the actions that are far?)

It prints quantiles and the fraction of steps where c > 0 for the bandwidth as is and scaled by
2, 4, 8, 16 (what ``CostHParams.bandwidth_scale`` would give), and writes JSON. It then does the
same for a counterfactual cost with the action dims normalised by the action space's scale
(``CostConfig(action_scale="space")``: 1/sqrt(3), the std of a uniform action on [-1, 1]) instead of
D's, built on the same C from fresh deterministic demonstrations of the run's agent (seed 0's
actor, `--demos` episodes; the bandwidth rule re-applied).

    python experiments/cost_reach_probe.py runs/ant-cpu-s7 --out results/cpu/cost_reach/s0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.explain import explain_preset
from utility_jax.explain.cost import CostHParams, make_cost
from utility_jax.explain.demos import collect_demos

SCALES = (1, 2, 4, 8, 16)
QUANTILES = (0.0, 0.1, 0.5, 0.9)


def distances(cp, obs: jax.Array, action: jax.Array):
    """Per step: (d_min / h, state share of d^2 at the nearest pair, state-only d_min / h)."""
    z = (jnp.concatenate([obs, action], axis=-1) - cp.mean) / cp.std
    diff2 = cp.weight * jnp.square(z[:, None, :] - cp.centers[None, :, :])  # [N, K, O + A]
    n_obs = obs.shape[-1]
    d2_state = jnp.sum(diff2[..., :n_obs], -1)
    d2 = d2_state + jnp.sum(diff2[..., n_obs:], -1)
    bad = cp.center_ok[None, :] <= 0
    d2 = jnp.where(bad, jnp.inf, d2)
    near = jnp.argmin(d2, axis=1)
    d2_min = jnp.take_along_axis(d2, near[:, None], 1)[:, 0]
    share = jnp.take_along_axis(d2_state, near[:, None], 1)[:, 0] / jnp.maximum(d2_min, 1e-12)
    d2_state_min = jnp.min(jnp.where(bad, jnp.inf, d2_state), axis=1)
    h = cp.bandwidth
    return jnp.sqrt(d2_min) / h, share, jnp.sqrt(d2_state_min) / h


def summary(d_over_h: np.ndarray, share: np.ndarray, state_d: np.ndarray, radius: float) -> dict:
    """Quantiles and the fraction of steps inside the cost's support at each bandwidth scale."""
    q = lambda x: {f"q{int(p * 100)}": float(np.quantile(x, p)) for p in QUANTILES}  # noqa: E731
    return {"steps": int(d_over_h.size), "d_min_over_h": q(d_over_h),
            "state_share_of_d2": q(share), "state_only_d_min_over_h": q(state_d),
            "fraction_c_positive": {str(s): float(np.mean(d_over_h <= radius * s)) for s in SCALES}}


def main() -> None:
    """Roll out pi_hat, measure its distance to C, print and write the JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--seed-index", type=int, default=0, help="which seed of the run (0-based)")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--demos", type=int, default=10, help="fresh agent demos for the counterfactual")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()

    from run_dir_tools import deterministic_agent, load_seed_explanation

    saved, env, seed, ex = load_seed_explanation(a.run_dir, a.seed_index)
    cp = ex.cost_params
    radius = float(np.sqrt(2.0 * np.log(1.0 / float(cp.cutoff))))
    res = {"run_dir": str(a.run_dir), "seed": seed, "episodes": a.episodes,
           "bandwidth": float(cp.bandwidth), "support_radius_over_h": radius,
           "pairs_in_C": int(np.sum(np.asarray(cp.center_ok))),
           "cost_return_pi_hat": ex.metrics.get("cost_return_pi_hat"),
           "cost_return_demos": ex.metrics.get("cost_return_demos"), "policies": {}}
    # Counterfactual cost: same C, actions normalised by the action space's scale.
    agent = deterministic_agent(a.run_dir, env)
    dd = jax.jit(lambda k: collect_demos(env, agent, k, a.demos, keep_states=False))(
        jax.random.PRNGKey(70_000 + seed))
    flat = lambda x: x.reshape(-1, x.shape[-1])  # noqa: E731
    cp_space = make_cost(ex.pairs.obs, ex.pairs.action, ex.pairs.ok, flat(dd.obs), flat(dd.action),
                         dd.valid.reshape(-1),
                         dataclasses.replace(explain_preset(saved["preset"]).cost,
                                             action_scale="space"), CostHParams())
    res["counterfactual_bandwidth"] = float(cp_space.bandwidth)
    costs = {"data_std": cp, "action_space_std": cp_space}
    rollouts = {}
    for name, det in (("pi_hat_sampled", False), ("pi_hat_deterministic", True)):
        d = jax.jit(lambda k, det=det: collect_demos(env, ex.pi_hat(deterministic=det), k,
                                                     a.episodes, keep_states=False))(
            jax.random.PRNGKey(60_000 + seed))
        rollouts[name] = d
    rollouts["agent_fresh_demos"] = dd
    res["C_itself_d_min_over_h_max"] = float(jnp.max(
        jax.jit(lambda o, ac: distances(cp, o, ac))(ex.pairs.obs, ex.pairs.action)[0]))
    for cname, c in costs.items():
        dist = jax.jit(lambda o, ac, c=c: distances(c, o, ac))
        res["policies"][cname] = {}
        for name, d in rollouts.items():
            valid = np.asarray(d.valid).reshape(-1) > 0  # steps after a termination are padding
            out = [np.asarray(x)[valid] for x in dist(flat(d.obs), flat(d.action))]
            res["policies"][cname][name] = summary(*out, radius)
            s = res["policies"][cname][name]
            print(f"{cname:16s} {name:20s} d_min/h median {s['d_min_over_h']['q50']:.2f} (min "
                  f"{s['d_min_over_h']['q0']:.2f}; support {radius:.2f})  state share "
                  f"{s['state_share_of_d2']['q50']:.2f}  state-only d/h "
                  f"{s['state_only_d_min_over_h']['q50']:.2f}  c>0 at scale "
                  + " ".join(f"{k}:{v:.3f}" for k, v in s["fraction_c_positive"].items()), flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
