"""Why does the SAC agent's return fall during its own training? A diagnostic sweep.

On delayed ant (delay 20, T = 100) the `cpu` agent preset's deterministic return rose to about 90
and then fell to about 30 on every seed (docs/RESULTS.md, session 5). This script trains the same
preset with several SAC variants side by side (the variants differ only in vmappable
hyper-parameters, so all variants x seeds run as one vmapped program per task setting) and
records, after every chunk, what the deterministic policy (with --stochastic-eval also the sampled
one) does on fresh episodes: the ground-truth return split into its parts (forward progress,
survival, control cost), the episode length (early termination = the ant flipped or jumped out of
the healthy height range) and the mean squared action, beside the learner's own metrics
(temperature, entropy, Q).

    python experiments/sac_decay_probe.py --delay 20 --out results/cpu/sac_decay/delayed.json
    python experiments/sac_decay_probe.py --delay 0 --out results/cpu/sac_decay/dense.json

The JSON is written after every chunk, so an interrupted run keeps what it measured.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.agents.runner import seed_keys
from utility_jax.agents.sac import SACHParams, policy_mode, policy_sample
from utility_jax.agents.train import SAC
from utility_jax.envs import make_env
from utility_jax.presets import AGENT_PRESETS

VARIANTS: dict[str, SACHParams] = {
    # The preset as the pipeline trains it: temperature learned from 1.0.
    "learned_alpha": SACHParams(),
    # Temperature learned, but starting low.
    "learned_alpha_from_0.1": SACHParams(init_alpha=0.1),
    # Fixed temperatures.
    "fixed_alpha_0.2": SACHParams(init_alpha=0.2, alpha_lr=0.0),
    "fixed_alpha_0.05": SACHParams(init_alpha=0.05, alpha_lr=0.0),
    # Rewards scaled down (a common cure for over-large soft Q targets).
    "learned_alpha_reward_x0.1": SACHParams(reward_scale=0.1),
}


def diagnostic_eval(sac: SAC, actor_params, key: jax.Array, episodes: int,
                    deterministic: bool = True) -> dict:
    """The policy (deterministic: tanh of the mean; else sampled) on `episodes` fresh episodes:
    return and its parts until the first episode end, the episode length and the mean squared
    action (one env)."""
    nets = sac.nets
    env = sac.env
    k_reset, k_act = jax.random.split(key)
    states = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

    def step(carry, k):
        state, alive, acc = carry
        if deterministic:
            action = policy_mode(nets, actor_params, state.obs)
        else:
            action, _ = policy_sample(nets, actor_params, state.obs, k)
        state = jax.vmap(env.step)(state, action)
        m = state.metrics
        parts = {
            "return": state.info["dense_reward"],
            "forward": m.get("reward_forward", jnp.zeros(episodes)),
            "survive": m.get("reward_survive", jnp.zeros(episodes)),
            "ctrl": m.get("reward_ctrl", jnp.zeros(episodes)),
            "length": jnp.ones(episodes),
            "action_sq": jnp.mean(jnp.square(action), axis=-1),
        }
        acc = {k: acc[k] + alive * v for k, v in parts.items()}
        alive = alive * (1.0 - state.done)
        return (state, alive, acc), None

    zeros = jnp.zeros(episodes)
    acc0 = {k: zeros for k in ("return", "forward", "survive", "ctrl", "length", "action_sq")}
    (_, _, acc), _ = jax.lax.scan(step, (states, zeros + 1.0, acc0),
                                  jax.random.split(k_act, env.episode_length))
    out = {k: v.mean() for k, v in acc.items()}
    out["action_sq"] = (acc["action_sq"] / acc["length"]).mean()
    out["return_std"] = acc["return"].std()
    out["terminated_frac"] = jnp.mean(acc["length"] < env.episode_length)
    return out


def main() -> None:
    """Parse arguments, run the variants x seeds sweep and write the JSON after every chunk."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--delay", type=int, default=20)
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seeds", type=int, default=2, help="seeds per variant")
    p.add_argument("--chunks", type=int, default=None,
                   help="chunks to train (default: the preset's number)")
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated subset of {', '.join(VARIANTS)}")
    p.add_argument("--eval-episodes", type=int, default=16)
    p.add_argument("--stochastic-eval", action="store_true",
                   help="also evaluate the sampled (stochastic) policy after every chunk")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args()

    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; choose from {', '.join(VARIANTS)}")
    cfg = AGENT_PRESETS[args.preset]
    chunks = cfg.num_chunks if args.chunks is None else args.chunks
    env = make_env(args.task, delay=args.delay, episode_length=args.episode_length)
    sac = SAC(cfg, env)

    hp = jax.tree_util.tree_map(
        lambda *xs: jnp.repeat(jnp.asarray(xs, jnp.float32), args.seeds),
        *[VARIANTS[v] for v in names])
    keys = jnp.tile(seed_keys(0, args.seeds), (len(names), 1))  # same seeds for every variant
    init = jax.jit(jax.vmap(sac.init))
    chunk = jax.jit(jax.vmap(sac.chunk), donate_argnums=(0,))
    diag = jax.jit(jax.vmap(lambda a, k: diagnostic_eval(sac, a, k, args.eval_episodes)))
    diag_sto = jax.jit(jax.vmap(lambda a, k: diagnostic_eval(sac, a, k, args.eval_episodes,
                                                             deterministic=False)))

    t0 = time.time()
    ts = init(keys, hp)
    record = {"task": args.task, "delay": args.delay, "episode_length": args.episode_length,
              "preset": args.preset, "config": {k: getattr(cfg, k) for k in (
                  "num_envs", "batch_size", "grad_updates_per_step", "hidden", "learning_starts")},
              "variants": names, "seeds": args.seeds, "device": str(jax.devices()[0]),
              "jax": jax.__version__, "chunks": []}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for c in range(chunks):
        ts, m = chunk(ts, hp)
        k_diag = jax.vmap(lambda k: jax.random.fold_in(k, 7))(ts.key)
        d = diag(ts.params.actor, k_diag)
        if args.stochastic_eval:
            d.update({"sto_" + k: v for k, v in diag_sto(ts.params.actor, k_diag).items()})
        row = {"chunk": c + 1, "env_steps": int(np.asarray(m["env_steps"])[0]),
               "wall_s": round(time.time() - t0, 1)}
        for k in ("alpha", "entropy", "q_mean", "critic_loss", "train_return"):
            row[k] = np.asarray(m[k]).reshape(len(names), args.seeds).tolist()
        for k, v in d.items():
            name = k if k.startswith("sto_") else "det_" + k
            row[name] = np.asarray(v).reshape(len(names), args.seeds).tolist()
        record["chunks"].append(row)
        args.out.write_text(json.dumps(record, indent=1))
        ret = np.asarray(d["return"]).reshape(len(names), args.seeds).mean(1)
        print(f"chunk {c + 1:3d} env {row['env_steps']:6d} {row['wall_s']:7.1f}s  "
              + "  ".join(f"{v}={r:6.1f}" for v, r in zip(names, ret, strict=True)),
              flush=True)


if __name__ == "__main__":
    main()
