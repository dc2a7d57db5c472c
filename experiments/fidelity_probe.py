"""Do the misleading pairs survive a Monte-Carlo check, and which Q_omega makes them survive?

Session 8's GPU benchmark found that at the top-K pairs of C the best candidate a' beat the
agent's a by fresh Monte-Carlo returns in only 5 of 10 cases, with a mean gap of 0.4 ± 1.4 where
Q_omega predicted 28.6 (held-out R^2 0.32, noise ceiling 0.69). The level
l = max_a' Q_omega(s, a') - Q_omega(s, a) maximises over ~80 candidate actions and so picks up
Q_omega's regression error (a winner's curse). This probe reopens a finished run's explanation
(one seed), rebuilds the stage's demonstrations, pi_hat episodes and Monte-Carlo regression set
with the stage's own keys (the probe reports whether `no-early-stop` reproduces the saved C;
float rounding of separately compiled programs can change it),
and compares ways of fitting Q_omega and of choosing a':

    no-early-stop    the fit before session 8 (one net, weight decay 1e-5, all q_steps steps)
    wd1e-3           weight decay 1e-3
    steps/4          a quarter of the Adam steps
    ens5             5 nets (other init / minibatch keys), a' and l from their mean
    ens5-lcb         the same 5 nets, l from mean - 1 std over the nets (pessimistic)
    early-stop       the default since session 8: 15% of the training states validate, the best
                     of every `eval_every` steps is kept (MCQConfig.validation_fraction)
    early-stop-ens5  5 early-stopped nets, mean
    M16-*            4x the Monte-Carlo rollouts per (s, a) (only with --m16; 4x the rollout time)

For each variant: held-out R^2, then C's top K (and the top 3K for more pairs) checked by
`fidelity_check` with fresh keys: the share of pairs where a' is better and the mean gap (se),
next to the predicted gap.

    python experiments/fidelity_probe.py runs/ant-cpu-s7 --out results/cpu/fidelity/s0.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.explain import explain_preset
from utility_jax.explain.demos import (
    collect_demos,
    flatten_pairs,
    mode_and_sample_episodes,
    sac_policy_fn,
    take_trajectories,
)
from utility_jax.explain.mc_q import (
    MCQHParams,
    QNet,
    build_regression_set,
    fidelity_check,
    fit_q,
    q_features,
)
from utility_jax.explain.misleading import misleading_level, top_k_pairs

sys.path.insert(0, str(Path(__file__).resolve().parent))
from run_dir_tools import deterministic_agent, load_seed_explanation  # noqa: E402


def ensemble_apply(net: QNet, beta: float):
    """q_apply over stacked QParams: mean - beta * std of the members' predictions."""

    def apply(qs, o, a, f):
        preds = jax.vmap(lambda q: net.apply(q, o, a, f))(qs)
        return jnp.mean(preds, 0) - beta * jnp.std(preds, 0)

    return apply


def main(argv=None) -> dict:
    """Command-line entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--seed-index", type=int, default=0)
    p.add_argument("--rollouts", type=int, default=64, help="fidelity rollouts per action")
    p.add_argument("--m16", action="store_true", help="also the 4x Monte-Carlo regression set")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)

    saved, env, seed, ex = load_seed_explanation(a.run_dir, a.seed_index)
    cfg = explain_preset(saved["preset"])
    agent = deterministic_agent(a.run_dir, env)
    if saved.get("demo_policy", "stochastic") != "deterministic":
        raise SystemExit("this probe rebuilds deterministic demonstrations; the run used "
                         f"{saved.get('demo_policy')!r}")
    # The stage's keys (explain/stage.py: split of PRNGKey(20_000 + seed) into 7).
    k_demo, _, k_eval, k_mc, k_q, k_mis, _ = jax.random.split(jax.random.PRNGKey(20_000 + seed), 7)
    k_fid = jax.random.PRNGKey(777_000 + seed)  # fresh: not the stage's fidelity key
    pf = sac_policy_fn(ex.sac_nets)
    pf_mode = sac_policy_fn(ex.sac_nets, deterministic=True)
    actor = ex.actor_params
    t0 = time.perf_counter()
    demos = jax.jit(lambda k: collect_demos(env, agent, k, cfg.num_demos))(k_demo)
    T = int(demos.obs.shape[-2])
    E, R, M_d = cfg.irl.sac.eval_episodes, cfg.mc.rollout_episodes, cfg.num_demos
    # The stage's one pi_hat rollout program (explain/stage.py): E mode, then R + m sampled.
    ph = jax.jit(lambda k: mode_and_sample_episodes(env, pf, pf_mode, actor, k, E, R + M_d, T))(
        k_eval)
    ph_mc = take_trajectories(ph, E, E + R)
    print(f"[fidelity] demos and pi_hat episodes: {time.perf_counter() - t0:.0f}s", flush=True)

    fl = flatten_pairs(demos)
    feat = q_features(env, demos.states, cfg.mc).reshape(cfg.num_demos * T, -1)
    net = QNet(tuple(cfg.mc.q_hidden))

    @jax.jit
    def select(qs, beta):
        """Levels and top 3K pairs under the ensemble qs (leading member axis)."""
        lv = misleading_level(ensemble_apply(net, beta), qs, fl["obs"], fl["action"], feat, k_mis,
                              pf, actor, cfg.misleading)
        return top_k_pairs(lv, fl["obs"], fl["action"], fl["valid"], T, 3 * cfg.misleading.top_k)

    @jax.jit
    def check(pairs):
        return fidelity_check(env, pf, actor, demos, pairs.traj, pairs.step, pairs.action,
                              pairs.best_action, pairs.ok, k_fid, a.rollouts, cfg.mc.discount,
                              cfg.mc.reward, cfg.mc.rollout_batch)

    K = cfg.misleading.top_k
    results: dict = {"run_dir": str(a.run_dir), "seed": seed, "top_k": K,
                     "fidelity_rollouts": a.rollouts, "variants": {}}

    def evaluate(name, data, mcfg, fits, beta=0.0):
        t = time.perf_counter()
        qs_m = [jax.jit(lambda d, k, h, mcfg=mcfg: fit_q(d, k, mcfg, h))(data, k, h)
                for k, h in fits]
        qs = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[q for q, _ in qs_m])
        r2 = [float(m["q_r2_heldout"]) for _, m in qs_m]
        pairs = select(qs, beta)
        fid = jax.device_get(check(pairs))
        gap = np.asarray(fid["q_mc_best"]) - np.asarray(fid["q_mc_action"])
        pred = np.asarray(pairs.level)
        rec = {"q_r2_heldout": r2, "q_r2_train": [float(m["q_r2_train"]) for _, m in qs_m],
               "q_r2_ceiling_heldout": float(qs_m[0][1]["q_r2_ceiling_heldout"]),
               "pairs": [[int(i), int(j)] for i, j in zip(pairs.traj, pairs.step, strict=True)]}
        for n in (K, 3 * K):
            g = gap[:n]
            rec[f"top{n}"] = {"fraction_best_higher": float(np.mean(g > 0)),
                              "mean_gap": float(g.mean()),
                              "gap_se": float(g.std(ddof=1) / np.sqrt(n)),
                              "predicted_gap_mean": float(pred[:n].mean())}
        rec["wall_s"] = time.perf_counter() - t
        results["variants"][name] = rec
        t10, t30 = rec[f"top{K}"], rec[f"top{3 * K}"]
        print(f"[fidelity] {name:9s} R^2 {np.mean(r2):+.3f}  top{K}: {t10['fraction_best_higher']:.2f}"
              f" gap {t10['mean_gap']:+.2f} ({t10['gap_se']:.2f}) pred {t10['predicted_gap_mean']:.1f}"
              f"  top{3 * K}: {t30['fraction_best_higher']:.2f} gap {t30['mean_gap']:+.2f} "
              f"({t30['gap_se']:.2f}) pred {t30['predicted_gap_mean']:.1f}  {rec['wall_s']:.0f}s",
              flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(results, indent=1))
        return rec

    t = time.perf_counter()
    data = jax.jit(lambda k: build_regression_set(env, pf, actor, demos, k, cfg.mc, pol=ph_mc))(k_mc)
    data = jax.block_until_ready(data)
    print(f"[fidelity] regression set ({cfg.mc.num_pairs} pairs x {cfg.mc.num_rollouts}): "
          f"{time.perf_counter() - t:.0f}s", flush=True)
    hp = MCQHParams()
    ens_keys = [k_q] + list(jax.random.split(jax.random.PRNGKey(555 + seed), 4))
    # Members are fitted one by one here (q_ensemble=1) and combined by `ensemble_apply`.
    one = dataclasses.replace(cfg.mc, q_ensemble=1)
    no_es = dataclasses.replace(one, validation_fraction=0.0)
    es = one if one.validation_fraction > 0 else dataclasses.replace(one, validation_fraction=0.15)
    rec = evaluate("no-early-stop", data, no_es, [(k_q, hp)])
    saved_pairs = [[int(i), int(j)] for i, j in zip(ex.pairs.traj, ex.pairs.step, strict=True)]
    results["no_early_stop_reproduces_saved_C"] = rec["pairs"][:K] == saved_pairs
    print(f"[fidelity] C without early stopping equals the saved C: "
          f"{results['no_early_stop_reproduces_saved_C']}")
    evaluate("wd1e-3", data, no_es, [(k_q, hp._replace(q_weight_decay=1e-3))])
    evaluate("steps/4", data, dataclasses.replace(no_es, q_steps=no_es.q_steps // 4), [(k_q, hp)])
    evaluate("ens5", data, no_es, [(k, hp) for k in ens_keys])
    evaluate("ens5-lcb", data, no_es, [(k, hp) for k in ens_keys], beta=1.0)
    evaluate("early-stop", data, es, [(k_q, hp)])
    evaluate("early-stop-ens5", data, es, [(k, hp) for k in ens_keys])
    if a.m16:
        m16 = dataclasses.replace(es, num_rollouts=4 * es.num_rollouts)
        t = time.perf_counter()
        d16 = jax.block_until_ready(jax.jit(lambda k: build_regression_set(
            env, pf, actor, demos, k, m16, pol=ph_mc))(k_mc))
        print(f"[fidelity] M x4 regression set: {time.perf_counter() - t:.0f}s", flush=True)
        evaluate("M16-no-early-stop", d16, dataclasses.replace(m16, validation_fraction=0.0),
                 [(k_q, hp)])
        evaluate("M16-early-stop", d16, m16, [(k_q, hp)])
    return results


if __name__ == "__main__":
    main()
