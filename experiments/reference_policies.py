"""Ground-truth returns of policies that learn nothing, as yardsticks for the agents' numbers.

For each task (T = 100 by default): the zero action (a = 0 every step), and actions
clip(sigma * N(0, I), -1, 1) for a few noise levels sigma (sigma = 1 is about the spread of a
fresh SAC policy). Each row: mean ± std of the return over episodes, mean episode length and the
return per step survived. Only the first episode of each env counts, as in the agents'
evaluation. Prints a markdown table and writes ``<out>/reference_policies.json``.

    python experiments/reference_policies.py --tasks ant halfcheetah hopper walker2d
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def rollout_stats(task: str, sigmas: list[float], episodes: int, episode_length: int, seed: int):
    """{sigma: {"return_mean", "return_std", "length_mean", "return_per_step"}}; sigma 0 is the
    zero action. One compiled rollout per task, the noise level a traced argument."""
    import jax
    import jax.numpy as jnp

    from utility_jax.agents.common import evaluate_policy
    from utility_jax.envs import make_env

    env = make_env(task, delay=0, episode_length=episode_length)

    @jax.jit
    def roll(key, sigma):
        # The agents' own evaluation protocol, with a noisy open-loop policy (sigma 0: a = 0).
        k_reset, k_act = jax.random.split(key)
        noise = lambda obs, k: jnp.clip(  # noqa: E731
            sigma * jax.random.normal(k, (obs.shape[0], env.action_size)), -1.0, 1.0)
        return evaluate_policy(env, noise, k_reset, episodes, act_key=k_act)

    out = {}
    for sigma in sigmas:
        ev = jax.device_get(roll(jax.random.PRNGKey(seed), jnp.float32(sigma)))
        n = episodes
        out[sigma] = {"return_mean": float(ev["eval_return"]),
                      # evaluate_policy's std is over the n episodes (ddof 0); the sample std here
                      "return_std": float(ev["eval_return_std"]) * (n / max(n - 1, 1)) ** 0.5,
                      "length_mean": float(ev["eval_length"]),
                      "return_per_step": float(ev["eval_return"] / ev["eval_length"])}
    return out


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=["ant", "halfcheetah", "hopper", "walker2d"])
    p.add_argument("--sigmas", nargs="+", type=float, default=[0.0, 0.3, 0.6, 1.0])
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/reference_policies"))
    a = p.parse_args(argv)
    import jax

    from utility_jax.report.metrics import git_commit

    res = {"episodes": a.episodes, "episode_length": a.episode_length, "seed": a.seed,
           "commit": git_commit(), "device": jax.devices()[0].device_kind, "tasks": {}}
    print("| task | policy | return (mean ± std over episodes) | episode length | return per step |")
    print("|---|---|---|---|---|")
    for task in a.tasks:
        t = time.perf_counter()
        stats = rollout_stats(task, a.sigmas, a.episodes, a.episode_length, a.seed)
        res["tasks"][task] = {str(k): v for k, v in stats.items()}
        res["tasks"][task]["wall_s"] = time.perf_counter() - t
        for sigma, s in stats.items():
            name = "zero action" if sigma == 0 else f"clip(N(0, {sigma:g}²))"
            print(f"| {task} | {name} | {s['return_mean']:.1f} ± {s['return_std']:.1f} | "
                  f"{s['length_mean']:.1f} | {s['return_per_step']:+.3f} |", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "reference_policies.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
