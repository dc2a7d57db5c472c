"""Does UTILITY's return fall during the improvement stage because of its inner SAC's temperature
(or its outer step size)?

In the 3-seed `cpu` pipeline runs of session 6 UTILITY's deterministic return started high (pi_hat's
warm start, 70-100) and fell over the improvement chunks, as the SAC agent's does during its own
training (docs/RESULTS.md, session 6). The inner constrained SAC learns its temperature from 1.
This script loads the explanations of a finished run directory and runs UTILITY's improvement
stage again with several temperatures of the inner SAC: all seeds x variants as one vmapped
program, same budget rule as the run (b = budget_fraction * J_c of pi_hat).

    python experiments/improve_temperature_probe.py runs/ant-cpu-3s-det \\
        --out results/cpu/improve_alpha/det.json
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

from utility_jax.agents.sac import SACHParams
from utility_jax.envs import make_env
from utility_jax.explain import explain_preset, load_explanation
from utility_jax.explain.cost import cost_fn
from utility_jax.explain.irl import scaled_reward_fn
from utility_jax.improve import ImproveContext, ImproveHParams, Improver
from utility_jax.pipeline import _stack, reference_cost_return
from utility_jax.presets import improve_preset

VARIANTS: dict[str, dict] = {
    # name -> ImproveHParams fields (``sac`` is the inner SAC's SACHParams)
    "learned_alpha_from_1": {"sac": SACHParams()},  # what the pipeline uses
    "fixed_alpha_0.2": {"sac": SACHParams(init_alpha=0.2, alpha_lr=0.0)},
    "fixed_alpha_0.05": {"sac": SACHParams(init_alpha=0.05, alpha_lr=0.0)},
    # Smaller outer (theta) steps, inner temperature as the pipeline's.
    "theta_lr_1e-4": {"sac": SACHParams(), "theta_lr": 1e-4},
    "theta_lr_1e-5": {"sac": SACHParams(), "theta_lr": 1e-5},
}


def rebuilt_costs(a, saved, env, ecfg, loaded, seeds, frac, cfg):
    """Per batch entry: the cost rebuilt on the same C with ``--cost-action-scale`` and its
    budget b = frac * J_c(pi_hat) under that cost; plus what was measured, for the JSON."""
    from run_dir_tools import deterministic_agent

    from utility_jax.explain.cost import CostHParams, cost_return, make_cost
    from utility_jax.explain.demos import collect_demos

    agent = deterministic_agent(a.run_dir, env)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
    ccfg = dataclasses.replace(ecfg.cost, action_scale=a.cost_action_scale)
    per_seed, info = {}, {"rebuilt_cost": {}}
    for s, ex in loaded.items():
        dd = jax.jit(lambda k: collect_demos(env, agent, k, ecfg.num_demos, keep_states=False))(
            jax.random.PRNGKey(70_000 + s))
        cp = make_cost(ex.pairs.obs, ex.pairs.action, ex.pairs.ok, flat(dd.obs), flat(dd.action),
                       flat(dd.valid), ccfg, CostHParams())
        ph = jax.jit(lambda k, ex=ex: collect_demos(env, ex.pi_hat(), k, 32, keep_states=False))(
            jax.random.PRNGKey(80_000 + s))
        jc = float(cost_return(cp, ph.obs, ph.action, ph.step, cfg.sac.discount, ph.valid))
        per_seed[s] = (cp, frac * jc)
        info["rebuilt_cost"][str(s)] = {"bandwidth": float(cp.bandwidth), "jc_pi_hat": jc,
                                        "budget": frac * jc}
        print(f"seed {s}: cost with action_scale={a.cost_action_scale}: h {float(cp.bandwidth):.3f}, "
              f"J_c(pi_hat) {jc:.4f}, b {frac * jc:.4f}", flush=True)
    return [per_seed[s][0] for s in seeds], [per_seed[s][1] for s in seeds], info


def main() -> None:
    """Load the run's explanations, run every seed x variant and write the JSON."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--improve-variant", default="utility",
                   help="ImproveConfig.variant: utility, shaping_only, constraint_only, "
                        "shaping_no_diff (constraint_only keeps r_theta = r)")
    p.add_argument("--keys", type=int, default=1,
                   help="improvement keys per seed (PRNGKey(30000 + 1000 i + seed), i < keys): "
                        "every variant gets the same keys, so variants are compared paired")
    p.add_argument("--seed-indices", default=None,
                   help="comma-separated seeds of the run to use (0-based; default: all)")
    p.add_argument("--cost-action-scale", choices=("data", "space"), default=None,
                   help="rebuild each seed's cost on the same C with CostConfig.action_scale (from "
                        "fresh deterministic demonstrations of the run's agent, seed 0's actor) "
                        "and take b from J_c of 32 fresh pi_hat episodes under it")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()

    saved = json.loads((a.run_dir / "config.json").read_text())
    names = a.variants.split(",")
    env = make_env(saved["task"], delay=saved["delay"], episode_length=saved["episode_length"])
    ecfg = explain_preset(saved["preset"])
    idx = range(saved["seeds"]) if a.seed_indices is None else \
        [int(i) for i in a.seed_indices.split(",")]
    run_seeds = [saved.get("seed", 0) + i for i in idx]
    loaded = {s: load_explanation(a.run_dir / "explain" / f"seed{s}", env, ecfg) for s in run_seeds}
    # One "seed" of the batch = (explanation seed, key index); key index 0 is the old behaviour.
    pairs = [(s, i) for i in range(a.keys) for s in run_seeds]
    seeds = [s for s, _ in pairs]
    exs = [loaded[s] for s in seeds]
    cfg = dataclasses.replace(improve_preset(saved["preset"]), variant=a.improve_variant)
    improver = Improver(cfg, env, scaled_reward_fn(exs[0].reward_net), cost_fn)
    frac = saved.get("budget_fraction", 0.5)
    ref = saved.get("budget_reference", "pi_hat")
    budgets = [frac * reference_cost_return(e, ref) for e in exs]
    costs = [None] * len(exs)
    cost_info = {}
    if a.cost_action_scale:
        costs, budgets, cost_info = rebuilt_costs(a, saved, env, ecfg, loaded, seeds, frac, cfg)

    # Batch = variants x seeds (variant-major).
    n_v, n_s = len(names), len(exs)
    ctx = _stack([ImproveContext.from_explanation(e, costs[j]) for _ in names
                  for j, e in enumerate(exs)])
    hp = _stack([ImproveHParams(budget=budgets[j], **VARIANTS[v])
                for v in names for j in range(n_s)])
    hp = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), hp)
    keys = jnp.stack([jax.random.PRNGKey(30_000 + 1000 * i + s) for _ in names for s, i in pairs])
    t0 = time.time()
    # One program per key index (variants x explanation seeds), the same compiled program each
    # time: a single program of all of them at once (24 runs) wedged XLA's CPU runtime twice.
    train = jax.jit(jax.vmap(improver.train))
    n_run = len(run_seeds)
    order = np.arange(n_v * n_s).reshape(n_v, a.keys, n_run)  # batch index of (variant, key, seed)
    parts = []
    for i in range(a.keys):
        idx = order[:, i, :].reshape(-1)
        take = lambda t, idx=idx: jax.tree_util.tree_map(lambda x: x[idx], t)  # noqa: E731
        _, m_i = train(keys[idx], take(hp), take(ctx))
        parts.append((idx, jax.tree_util.tree_map(np.asarray, m_i)))
        print(f"key {i + 1}/{a.keys} done ({time.time() - t0:.0f} s)", flush=True)
    m = {}
    for k in parts[0][1]:
        full = np.zeros((n_v * n_s,) + parts[0][1][k].shape[1:], parts[0][1][k].dtype)
        for idx, m_i in parts:
            full[idx] = m_i[k]
        m[k] = full
    ret = np.asarray(m["eval_return"]).reshape(n_v, n_s, -1)
    wall = time.time() - t0
    res = {"run_dir": str(a.run_dir), "improve_variant": a.improve_variant, "seeds": seeds,
           "key_index": [i for _, i in pairs],
           "budgets": budgets, "cost_action_scale": a.cost_action_scale, **cost_info,
           "variants": {},
           "pi_hat_return": [e.metrics.get("pi_hat_return") for e in exs],
           "device": jax.devices()[0].device_kind, "jax": jax.__version__, "wall_s": wall}
    for i, v in enumerate(names):
        res["variants"][v] = {"eval_return_per_chunk": ret[i].tolist(),
                              "final": ret[i, :, -1].tolist(),
                              "final_mean": float(ret[i, :, -1].mean()),
                              "final_std": float(ret[i, :, -1].std())}
        for k in ("alpha", "entropy", "lambda", "shaping_minus_r"):
            if k in m:
                res["variants"][v][k + "_final"] = np.asarray(m[k]).reshape(n_v, n_s, -1)[
                    i, :, -1].tolist()
        if i > 0:  # paired difference with the first variant (same explanation and key)
            d = ret[i, :, -1] - ret[0, :, -1]
            res["variants"][v]["minus_first_mean"] = float(d.mean())
            res["variants"][v]["minus_first_se"] = float(d.std(ddof=1) / np.sqrt(len(d))) \
                if len(d) > 1 else None
            res["variants"][v]["wins_over_first"] = int((d > 0).sum())
        print(f"{v:22s} final {ret[i, :, -1].mean():6.1f} ± {ret[i, :, -1].std():5.1f}  per chunk "
              f"(seed mean) {np.round(ret[i].mean(0), 1).tolist()}", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out} ({wall:.0f} s)")


if __name__ == "__main__":
    main()
