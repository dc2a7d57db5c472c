"""Trace, lower and compile time of UTILITY's chunk program (the improvement stage's largest).

A small fixed configuration on delayed ant (8 envs, 4 iterations per chunk, 32x32 networks) and a
stand-in r_hat and cost, so that only the program's structure sets the time. Prints a table and
writes JSON; compare two commits on the same machine, back to back.

    python benchmarks/improve_chunk_compile.py --out results/bench/improve_chunk_compile.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp


def main(argv=None) -> dict:
    """Run the measurement; returns the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="ant")
    p.add_argument("--n-mid", type=int, default=2, help="N_bar, middle-loop steps per iteration")
    p.add_argument("--out", type=Path, default=Path("results/bench/improve_chunk_compile.json"))
    args = p.parse_args(argv)

    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, SACConfig
    from utility_jax.envs import make_env
    from utility_jax.improve.triple_loop import (
        ImproveConfig,
        ImproveContext,
        ImproveHParams,
        Improver,
    )
    from utility_jax.report.metrics import git_commit

    env = make_env(args.task, delay=20, episode_length=100)
    n = args.n_mid
    scfg = SACConfig(num_envs=8, batch_size=64, grad_updates_per_step=1, buffer_size=4096,
                     learning_starts=64, total_env_steps=64 + 8 * n * 4 * 2, steps_per_chunk=4,
                     eval_episodes=2, hidden=(32, 32))
    ts = jax.jit(SAC(scfg, env).init)(jax.random.PRNGKey(0), SACHParams())
    ctx = ImproveContext(ts.params.actor, jnp.float32(1.0), jnp.float32(1.0))
    imp = Improver(ImproveConfig(sac=scfg, variant="utility", n_mid=n, eval_critic_hidden=(32, 32)),
                   env, lambda q, o, a: -jnp.linalg.norm(o[..., :2], axis=-1) * q,
                   lambda q, o, a: (o[..., 0] < 0).astype(jnp.float32) * q)
    hp = ImproveHParams(budget=0.0, dual_lr=1.0)
    st = jax.jit(imp.init)(jax.random.PRNGKey(1), hp, ctx)
    t = time.perf_counter()
    traced = jax.jit(imp.chunk).trace(st, hp, ctx)
    t_trace = time.perf_counter() - t
    t = time.perf_counter()
    lowered = traced.lower()
    t_lower = time.perf_counter() - t
    t = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t
    _, m = compiled(st, hp, ctx)
    commit = git_commit()
    res = {"task": args.task, "n_mid": n, "commit": commit, "jax": jax.__version__,
           "backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
           "machine": platform.processor() or platform.machine(),
           "trace_s": t_trace, "lower_s": t_lower, "compile_s": t_compile,
           "chunk_eval_return": float(m["eval_return"]),
           "chunk_theta_grad_norm": float(m["theta_grad_norm"])}
    print(f"UTILITY chunk on {args.task} (n_mid={n}) at {commit}, {res['device']}:")
    for k in ("trace_s", "lower_s", "compile_s"):
        print(f"  {k:<10} {res[k]:7.2f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
