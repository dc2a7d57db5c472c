"""Steady cost of UTILITY's improvement chunk per env step, as a ratio to SAC continued's (issue 5).

Issue 5's bar: the improvement phase's wall time <= 1.5x SAC continued's for the same env steps.
The pipeline measures it with compile included (`report.json`); this benchmark isolates the
steady part, compile excluded, in one short program: both methods at a preset's sizes on delayed
ant (T = 100), N seeds vmapped, same env steps per chunk. UTILITY gets the real r_hat network and
the real cost (K = 10 pairs) with random parameters, so its arithmetic is that of the pipeline;
SAC continued is the agent's SAC chunk (`pipeline.continued_config`). Each chunk's output is
blocked on; the first call of each (the compile) is timed apart.

    python benchmarks/improve_step_cost.py --preset gpu --seeds 3 --out results/bench/improve_step_cost.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _first_call_s(chunk, state, args) -> float:
    """Wall time of the first call (trace, compile and one run)."""
    t = time.perf_counter()
    _, m = chunk(state, *args)
    jax.block_until_ready(m)
    return time.perf_counter() - t


def _write(out: Path, res: dict, u_times: list, s_times: list, m, *, partial: bool) -> None:
    """Fill ``res`` with the timings so far (medians, ratios, env steps/s; ``partial`` while
    chunks are still to come) and write it to ``out``."""
    n, steps = res["seeds"], res["env_steps_per_chunk_per_seed"]
    res["partial"] = partial
    res["timed_chunks_done"] = len(u_times)
    res["utility_chunk_s"], res["sac_continued_chunk_s"] = list(u_times), list(s_times)
    if u_times:
        u_med, s_med = float(np.median(u_times)), float(np.median(s_times))
        res.update({
            "utility_chunk_median_s": u_med, "sac_continued_chunk_median_s": s_med,
            "utility_env_steps_per_s": n * steps / u_med,
            "sac_continued_env_steps_per_s": n * steps / s_med,
            "steady_ratio_utility_vs_sac_continued": u_med / s_med,
            "ratio_per_chunk": [u / s for u, s in zip(u_times, s_times, strict=True)],
            "utility_eval_return_last": np.asarray(m["eval_return"]).tolist(),
        })
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(out)


def main(argv=None) -> dict:
    """Run the measurement; returns the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="ant")
    p.add_argument("--preset", default="auto", choices=["auto", "gpu", "cpu", "tiny"],
                   help="sizes of the agent and improvement presets (auto: gpu if a GPU is seen)")
    p.add_argument("--seeds", type=int, default=3, help="seeds vmapped in each program")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks after the first (compile)")
    p.add_argument("--steps-per-chunk", type=int, default=None,
                   help="UTILITY iterations per chunk (default: the preset's)")
    p.add_argument("--out", type=Path, default=Path("results/bench/improve_step_cost.json"))
    args = p.parse_args(argv)
    if args.chunks < 1:
        p.error(f"--chunks must be at least 1 (the steady cost is a median of timed chunks), "
                f"got {args.chunks}")

    import dataclasses

    from utility_jax.agents.runner import seed_keys
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, sweep_hparams
    from utility_jax.envs import make_env
    from utility_jax.explain.cost import cost_fn, make_cost
    from utility_jax.explain.irl import RewardNet, RewardParams, RewardScale, scaled_reward_fn
    from utility_jax.improve import ImproveContext, ImproveHParams, Improver
    from utility_jax.pipeline import continued_config
    from utility_jax.presets import agent_preset, improve_preset, resolve_preset
    from utility_jax.report.metrics import git_commit

    t_start = time.perf_counter()
    preset = resolve_preset(args.preset)
    env = make_env(args.task, delay=20, episode_length=100)
    icfg = improve_preset(preset)
    if args.steps_per_chunk:
        s = icfg.sac
        per = args.steps_per_chunk * icfg.env_steps_per_iteration
        icfg = dataclasses.replace(icfg, sac=dataclasses.replace(
            s, steps_per_chunk=args.steps_per_chunk, total_env_steps=s.learning_starts + 4 * per))
    acfg = agent_preset("sac", preset)
    ccfg = continued_config(acfg, icfg)
    n = args.seeds
    keys = seed_keys(0, n)
    O, A = env.observation_size, env.action_size

    sac = SAC(ccfg, env)
    hp_sac = sweep_hparams(SACHParams(), n)
    # jitted once: the states are built again after the first calls (which donate them), and
    # a second jax.jit(jax.vmap(...)) would trace and compile the warm-up again (session 59: a
    # walker2d call spent its last 100 s there)
    s_init = jax.jit(jax.vmap(sac.init))
    ts = s_init(keys, hp_sac)

    # UTILITY's context: pi_hat = the agent's actor; a real r_hat net and a real cost (K = 10).
    net = RewardNet((64, 64), 10.0)
    kk = jax.random.split(jax.random.PRNGKey(5), 4)
    rp = RewardParams(net.init(kk[0], jnp.zeros((1, O)), jnp.zeros((1, A))), jnp.zeros(O),
                      jnp.ones(O))
    cost = make_cost(jax.random.normal(kk[1], (10, O)),
                     jax.random.uniform(kk[2], (10, A), minval=-1, maxval=1), jnp.ones(10),
                     jax.random.normal(kk[3], (1000, O)),
                     jax.random.uniform(kk[3], (1000, A), minval=-1, maxval=1), jnp.ones(1000))
    one = ImproveContext(None, (rp, RewardScale(jnp.float32(1.0), jnp.float32(0.0))), cost)
    ctx = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), one)
    ctx = ctx._replace(actor=jax.tree_util.tree_map(jnp.copy, ts.params.actor))
    imp = Improver(icfg, env, scaled_reward_fn(net), cost_fn)
    hps = sweep_hparams(ImproveHParams(budget=0.5), n)
    u_init = jax.jit(jax.vmap(imp.init))
    ist = u_init(keys, hps, ctx)

    u_chunk = jax.jit(jax.vmap(imp.chunk), donate_argnums=(0,))
    s_chunk = jax.jit(jax.vmap(lambda s, h: sac.chunk(s, h, None)), donate_argnums=(0,))
    u_steps = icfg.sac.steps_per_chunk * icfg.env_steps_per_iteration
    s_steps = ccfg.steps_per_chunk * ccfg.num_envs
    assert u_steps == s_steps, (u_steps, s_steps)

    res = {"task": args.task, "preset": preset, "seeds": n, "commit": git_commit(),
           "jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0].device_kind),
           "machine": platform.processor() or platform.machine(),
           "env_steps_per_chunk_per_seed": u_steps, "timed_chunks": args.chunks}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    u_times, s_times = [], []
    # Each phase is printed and recorded as it ends, so a call cut by its limit says where its
    # time went (session 58: a walker2d call ended before any line).
    res["setup_s"] = time.perf_counter() - t_start
    _write(args.out, res, u_times, s_times, None, partial=True)
    print(f"env, networks and initial states: {res['setup_s']:.1f} s", flush=True)
    # Alternate the two methods chunk by chunk after their compiles, so drift hits both alike.
    res["utility_first_call_s"] = u_first = _first_call_s(u_chunk, ist, (hps, ctx))
    _write(args.out, res, u_times, s_times, None, partial=True)
    print(f"first call (compile) of UTILITY's chunk: {u_first:.1f} s", flush=True)
    res["sac_continued_first_call_s"] = s_first = _first_call_s(s_chunk, ts, (hp_sac,))
    _write(args.out, res, u_times, s_times, None, partial=True)
    print(f"first call (compile) of SAC continued's chunk: {s_first:.1f} s", flush=True)
    t = time.perf_counter()
    ist, ts = u_init(keys, hps, ctx), s_init(keys, hp_sac)
    jax.block_until_ready((ist, ts))
    res["reinit_s"] = time.perf_counter() - t
    print(f"initial states again (compiled once): {res['reinit_s']:.1f} s", flush=True)
    for i in range(args.chunks):
        t = time.perf_counter()
        ist, m = u_chunk(ist, hps, ctx)
        jax.block_until_ready(m)
        u_times.append(time.perf_counter() - t)
        t = time.perf_counter()
        ts, m2 = s_chunk(ts, hp_sac)
        jax.block_until_ready(m2)
        s_times.append(time.perf_counter() - t)
        print(f"timed chunk {i + 1}/{args.chunks}: UTILITY {u_times[-1]:.3f} s, SAC continued "
              f"{s_times[-1]:.3f} s", flush=True)
        # a call cut by its time limit keeps the chunk pairs timed so far
        _write(args.out, res, u_times, s_times, m, partial=len(u_times) < args.chunks)
    u_med, s_med = res["utility_chunk_median_s"], res["sac_continued_chunk_median_s"]
    print(f"UTILITY vs SAC continued, {args.task} {preset} preset, {n} seeds, {u_steps} env steps "
          f"per chunk per seed, {res['device']} at {res['commit']}:")
    print(f"  {'':<22}{'first call (compile)':>22}{'steady chunk (median)':>24}{'env steps/s':>14}")
    print(f"  {'UTILITY':<22}{u_first:>22.2f}{u_med:>24.3f}{res['utility_env_steps_per_s']:>14.0f}")
    print(f"  {'SAC continued':<22}{s_first:>22.2f}{s_med:>24.3f}"
          f"{res['sac_continued_env_steps_per_s']:>14.0f}")
    print(f"  steady ratio UTILITY / SAC continued: "
          f"{res['steady_ratio_utility_vs_sac_continued']:.3f} (bar <= 1.5)")
    print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
