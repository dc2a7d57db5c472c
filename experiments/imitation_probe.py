"""How well ML-IRL's pi_hat imitates an agent, for variants of the ML-IRL budget (issue 4).

Loads seed 0 of a trained SAC agent from a ``python -m utility_jax.run`` run directory (or seed
``--agent-seed`` of the agent actors that a bundle carries, ``--bundle``: ``utility_jax.portable``;
SAC, PPO or TD3, the algorithm its run trained),
collects m demonstrations with it (deterministic black box), then for each variant runs only
ML-IRL (no
Monte-Carlo stage) and records the imitation metrics of ``MLIRL.imitation_metrics``: pi_hat's
deterministic return, the log-likelihood of D (uniform: -A log 2) and the action error (zero
action for reference). Variants: number of ML-IRL iterations, behaviour-cloning warm start, reward
steps per iteration. Writes JSON after every variant; a rerun with the same ``--out``, agent run,
seed and demonstrations skips the variants that file already holds (a probe cut short by a
device call's limit goes on in the next call).

    python experiments/imitation_probe.py --agent-run runs/ant-cpu-3seeds --preset cpu \\
        --variants base it120 bc1000 bc1000_it120 --out results/cpu/imitation/ant.json
    python experiments/imitation_probe.py \\
        --bundle results/bundles/bundle_delayed_walker2d_s5_irl120_episode.tgz --agent-seed 3 \\
        --preset gpu --variants it120 lr1e-4_it120 --out results/cpu/imitation/walker2d_s3.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

VARIANTS = {
    "base": {},
    "learned_alpha": {"alpha_learned": True},
    "it120": {"iterations": 120},
    "it200": {"iterations": 200},
    "bc1000": {"bc_steps": 1000},
    "bc1000_it120": {"bc_steps": 1000, "iterations": 120},
    "rs5": {"reward_steps": 5},
    "rs5_it120": {"reward_steps": 5, "iterations": 120},
    # Fixed temperature (alpha_lr = 0): the soft-optimal policy of ML-IRL's likelihood, instead of
    # SAC's entropy target, which drives pi_hat towards determinism whatever r_hat says.
    "alpha1": {"alpha": 1.0},
    "alpha03": {"alpha": 0.3},
    "alpha01": {"alpha": 0.1},
    "bc1000_alpha03": {"bc_steps": 1000, "alpha": 0.3},
    # The likelihood's per-episode objective (IRLConfig.objective, session 54), which sees
    # r_hat's level where episodes terminate.
    "episode": {"objective": "episode"},
    "episode_it120": {"objective": "episode", "iterations": 120},
    # The reward network's Adam step (IRLHParams.reward_lr, 1e-3; the ML-IRL reference code's
    # MuJoCo configs: 1e-4), along which the separation of D and the learner grows (session 56).
    "lr1e-4_it120": {"reward_lr": 1e-4, "iterations": 120},
    "lr3e-4_it120": {"reward_lr": 3e-4, "iterations": 120},
    # Both steps that lifted pi_hat on delayed ant's PPO agent (session 62, CPU): a cooler
    # fixed temperature and the smaller reward step over the longer budget.
    "lr1e-4_alpha03_it120": {"reward_lr": 1e-4, "alpha": 0.3, "iterations": 120},
    # A temperature near where the agents' own SAC climbed on halfcheetah (below 0.05 from
    # 419,840 env steps, session 63), over the longer budget.
    "alpha01_it120": {"alpha": 0.1, "iterations": 120},
    "alpha003_it120": {"alpha": 0.03, "iterations": 120},
    "alpha003": {"alpha": 0.03},
    # r_hat = 0 at the start (IRLHParams.reward_init_scale = 0): at 1e-4 the random init's
    # ranking of the learner above D took 57-74 iterations to undo on three GPU seeds (session 57).
    "lr1e-4_zero_it120": {"reward_lr": 1e-4, "reward_init_scale": 0.0, "iterations": 120},
}
"""name -> overrides of IRLConfig (``iterations`` = SAC chunks of ML-IRL; ``alpha``: a fixed SAC
temperature, i.e. ``init_alpha = alpha`` and ``alpha_lr = 0``; ``alpha_learned``: the learned
temperature of the old default, from 0.1 with ``alpha_lr = 1e-3``; ``objective``: IRLConfig's;
``reward_lr``, ``reward_init_scale``: IRLHParams's).
``base`` is the default at the results file's ``commit``: the learned temperature before
d59b5d3, alpha = 1 from it on."""


CURVE_KEYS = ("pi_hat_return_stochastic", "pi_hat_alive_fraction", "demo_alive_fraction",
              "train_reward", "irl_objective")
"""ML-IRL's per-iteration metrics kept in each variant's ``curve``: the learner's stochastic
return, its and the demonstrations' alive fractions, the mean r_hat of its SAC batches (the
level it trains on) and the likelihood objective; ``fell_at`` / ``recovered`` are
``imitation_budget.falls`` of the first."""


def irl_config(base, v: dict):
    """``base`` (an IRLConfig) with the overrides of variant ``v``."""
    cfg = base.with_iterations(v["iterations"]) if "iterations" in v else base
    for k in ("bc_steps", "reward_steps", "objective"):
        if k in v:
            cfg = dataclasses.replace(cfg, **{k: v[k]})
    return cfg


def main(argv=None) -> dict:
    """Command-line entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--agent-run", type=Path, help="a run directory with agent checkpoints")
    src.add_argument("--bundle", type=Path, help="a bundle with the agent's actors")
    p.add_argument("--agent-seed", type=int, default=None,
                   help="with --bundle: which of its run's seeds demonstrates (its first)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "gpu", "tiny"])
    p.add_argument("--num-demos", type=int, default=10)
    p.add_argument("--variants", nargs="+", default=["base", "it120", "bc1000", "bc1000_it120"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stochastic-demos", action="store_true",
                   help="demonstrate the agent's stochastic policy (as the pipeline does)")
    p.add_argument("--out", type=Path, default=Path("results/cpu/imitation/imitation.json"))
    a = p.parse_args(argv)
    unknown = [v for v in a.variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")

    import sys
    here = Path(__file__).resolve().parent
    sys.path[:0] = [str(here.parent / "benchmarks"), str(here)]
    from explain_throughput import load_agent_run
    from imitation_budget import falls

    from utility_jax.agents.algos import policy_fn
    from utility_jax.envs import make_env
    from utility_jax.explain import explain_preset
    from utility_jax.explain.demos import black_box, collect_demos
    from utility_jax.explain.irl import MLIRL, IRLHParams
    from utility_jax.report.metrics import git_commit

    if a.bundle is not None:
        from utility_jax.portable import BundleError, bundle_actors

        try:
            env, base_agent, actors, saved = bundle_actors(a.bundle)
        except BundleError as e:
            raise SystemExit(f"imitation_probe: {e}") from None
        first = int(saved.get("seed", 0))
        agent_seed = first if a.agent_seed is None else a.agent_seed
        if not first <= agent_seed < first + int(saved["seeds"]):
            raise SystemExit(f"imitation_probe: --agent-seed {agent_seed} is not one of the "
                             f"bundle's seeds {first}..{first + int(saved['seeds']) - 1}")
        actor = jax.tree_util.tree_map(lambda x: x[agent_seed - first], actors)
    else:
        if a.agent_seed is not None:
            raise SystemExit("imitation_probe: --agent-seed goes with --bundle (a run "
                             "directory's seed 0 demonstrates)")
        saved = json.loads((a.agent_run / "config.json").read_text())
        env = make_env(saved["task"], delay=saved["delay"], episode_length=saved["episode_length"])
        base_agent, actor = load_agent_run(a.agent_run, env)
        agent_seed = 0
    agent = black_box(policy_fn(base_agent, deterministic=not a.stochastic_demos), actor)
    k_demo, k_irl, k_eval = jax.random.split(jax.random.PRNGKey(a.seed), 3)
    demos = jax.jit(lambda k: collect_demos(env, agent, k, a.num_demos))(k_demo)
    base = explain_preset(a.preset).irl
    res = {"agent_run": str(a.agent_run or a.bundle), "agent_seed": agent_seed,
           "task": saved["task"], "delay": saved["delay"],
           "episode_length": saved["episode_length"], "num_demos": a.num_demos,
           "preset": a.preset, "seed": a.seed, "commit": git_commit(),
           "stochastic_demos": a.stochastic_demos,
           "agent_algo": saved.get("agent_algo", "sac"),
           "device": jax.devices()[0].device_kind, "variants": {}}
    same = ("agent_run", "agent_seed", "task", "num_demos", "preset", "seed", "stochastic_demos")
    if a.out.exists():
        old = json.loads(a.out.read_text())
        if all(old.get(k) == res[k] for k in same):
            res["variants"] = old.get("variants", {})
            for v in res["variants"].values():  # files before session 57: the file's commit
                v.setdefault("commit", old.get("commit"))
    for name in a.variants:
        if name in res["variants"]:
            print(f"[imitation] {name}: already in {a.out}, skipped", flush=True)
            continue
        cfg = irl_config(base, VARIANTS[name])
        irl = MLIRL(cfg, env)
        # ML-IRL is one jitted program per variant: say what runs, so a log cut off inside it
        # (a device call's limit) still tells which variant was under way.
        print(f"[imitation] {name}: ML-IRL of {irl.num_iterations} iterations, "
              f"{int(cfg.sac.total_env_steps)} env steps ...", flush=True)
        t = time.perf_counter()
        hp = IRLHParams()
        if VARIANTS[name].get("alpha_learned"):  # the pre-session-5 default, whatever it is now
            hp = hp._replace(sac=hp.sac._replace(init_alpha=0.1, alpha_lr=1e-3))
        hp = hp._replace(**{f: VARIANTS[name][f] for f in ("reward_lr", "reward_init_scale")
                            if f in VARIANTS[name]})
        if "alpha" in VARIANTS[name]:
            hp = hp._replace(sac=hp.sac._replace(init_alpha=VARIANTS[name]["alpha"], alpha_lr=0.0))
        st, curve = jax.jit(irl.train)(k_irl, demos, hp)
        m = jax.jit(irl.imitation_metrics)(st, demos, k_eval)
        m = {k: float(v) for k, v in jax.device_get(m).items()}
        m["wall_s"] = time.perf_counter() - t
        m["iterations"] = irl.num_iterations
        m["irl_env_steps"] = int(cfg.sac.total_env_steps)
        m["bc_steps"], m["reward_steps"] = cfg.bc_steps, cfg.reward_steps
        m["commit"] = res["commit"]  # the file's ``commit`` is that of its last rerun
        m["objective"], m["reward_lr"] = cfg.objective, float(hp.reward_lr)
        m["reward_init_scale"] = float(hp.reward_init_scale)
        m["pi_hat_alive_fraction_last"] = float(curve["pi_hat_alive_fraction"][-1])
        m["objective_last"] = float(curve["irl_objective"][-1])
        m["alpha_final"] = float(jax.numpy.exp(st.sac.params.log_alpha))
        m["curve"] = {k: [float(x) for x in jax.device_get(curve[k])]
                      for k in CURVE_KEYS if k in curve}
        m["fell_at"], m["recovered"] = falls(np.asarray(m["curve"]["pi_hat_return_stochastic"]))
        res["variants"][name] = m
        print(f"[imitation] {name}: pi_hat {m['pi_hat_return']:.2f} (agent {m['agent_return']:.2f}),"
              f" log-lik {m['log_likelihood']:.2f} (uniform {m['log_likelihood_uniform']:.2f}),"
              f" action error {m['action_error']:.3f} (zero {m['action_error_zero']:.3f}),"
              f" {m['wall_s']:.0f}s", flush=True)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
