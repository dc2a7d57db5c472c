"""The explanation stage on delayed ant (T=100, m=10): wall time, Monte-Carlo throughput, fidelity.

Measures, in one process on one device:
  (a) the agent: a trained SAC agent from a run directory (``--agent-run``, written by
      ``python -m utility_jax.run``), or a quick SAC agent trained here with ``--agent-steps``;
  (b) the whole explanation stage (``run_explanation``: demonstrations, ML-IRL, Monte-Carlo Q,
      regression, misleading level, cost, report), wall time with compilation included, and its
      parts;
  (c) the Monte-Carlo rollout program alone at the stage's width (N pairs x M rollouts, T steps,
      policy inference included), compile excluded: env steps/s, against raw stepping of the
      same width under ``lax.scan`` with uniform random actions, both of our wrapped env and of
      the bare Brax env (ratio = MC / raw);
  (d) fidelity: at each misleading pair of C, fresh paired Monte-Carlo returns (``--fidelity-
      rollouts`` each) of the best candidate a' vs the agent's a, then pi_hat: the fraction of the
      pairs where a' is better and the mean gap (with its standard error).
Prints a table and writes JSON (``--out``).

    python benchmarks/explain_throughput.py --out results/bench/explain_throughput.json
    python benchmarks/explain_throughput.py --task point_mass --tiny --out /tmp/explain.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _peak_mem() -> int | None:
    try:
        return int(jax.devices()[0].memory_stats().get("peak_bytes_in_use"))
    except Exception:
        return None


def _time(fn, *args, repeats: int = 2):
    """(compile+first call seconds, median seconds of `repeats` further calls, output)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return first, float(np.median(ts)), out


def load_agent_run(run_dir: Path, env):
    """(SAC, actor params of seed 0) from a ``python -m utility_jax.run`` run directory."""
    from utility_jax.agents.runner import seed_keys
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, SACConfig, sweep_hparams
    from utility_jax.checkpoint import latest_checkpoint, read_meta, restore_checkpoint

    saved = json.loads((run_dir / "config.json").read_text())
    agent = dict(saved["agent"])
    agent["hidden"] = tuple(agent["hidden"])
    sac = SAC(SACConfig(**agent), env)
    latest = latest_checkpoint(run_dir / "agent" / "checkpoints")
    if latest is None:
        raise SystemExit(f"no agent checkpoint under {run_dir}/agent/checkpoints")
    seeds = int(read_meta(latest)["seeds"])
    template = jax.eval_shape(jax.vmap(sac.init), seed_keys(0, seeds),
                              sweep_hparams(SACHParams(), seeds))
    ts = restore_checkpoint(latest, template)
    return sac, jax.tree_util.tree_map(lambda x: x[0], ts.params.actor)


def train_agent(env, steps: int, tiny: bool, seed: int):
    """A quick SAC agent on the delayed task (non-optimal by construction of the budget)."""
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, SACConfig

    if tiny:
        cfg = SACConfig(num_envs=8, batch_size=64, grad_updates_per_step=1, buffer_size=4096,
                        learning_starts=64, total_env_steps=64 + 8 * 20 * 2, steps_per_chunk=20,
                        eval_episodes=4, hidden=(32, 32))
    else:
        n, chunk, warm = 256, 50, 10_240
        per = n * chunk
        total = warm + max(1, round((steps - warm) / per)) * per
        cfg = SACConfig(num_envs=n, batch_size=256, grad_updates_per_step=4, buffer_size=500_000,
                        learning_starts=warm, total_env_steps=total, steps_per_chunk=chunk,
                        eval_episodes=16, hidden=(256, 256))
    sac = SAC(cfg, env)
    t = time.perf_counter()
    ts, m = jax.block_until_ready(jax.jit(sac.train)(jax.random.PRNGKey(seed), SACHParams()))
    return sac, ts.params.actor, {"agent_train_s": time.perf_counter() - t,
                                  "agent_env_steps": cfg.total_env_steps,
                                  "agent_eval_return": float(m["eval_return"][-1])}


def bench_mc(env, pf, actor, demos, cfg, results):
    """(c): the Monte-Carlo rollout program vs raw stepping at the same width."""
    from utility_jax.envs import make_task
    from utility_jax.explain.mc_q import mc_returns

    mc = cfg.mc
    T = demos.length
    n_pairs = mc.num_pairs
    m = demos.num_trajectories
    idx = jnp.arange(n_pairs) % (m * T)
    flat = jax.tree_util.tree_map(lambda x: x.reshape((m * T,) + x.shape[2:])[idx], demos.states)
    acts = jax.random.uniform(jax.random.PRNGKey(0), (n_pairs, env.action_size), minval=-1,
                              maxval=1)
    width = n_pairs * mc.num_rollouts
    run_mc = jax.jit(lambda a, k: mc_returns(env, pf, a, flat, acts, k, mc.num_rollouts,
                                             mc.discount, mc.reward, T, mc.rollout_batch))
    first, sec, _ = _time(run_mc, actor, jax.random.PRNGKey(1))
    results["mc_width"] = width
    results["mc_env_steps"] = width * T
    results["mc_compile_and_first_s"] = first
    results["mc_s"] = sec
    results["mc_env_steps_per_s"] = width * T / sec

    wide = jax.tree_util.tree_map(lambda x: jnp.repeat(x, mc.num_rollouts, axis=0), flat)

    def raw_scan(step_fn, state, key):
        def body(s, k):
            a = jax.random.uniform(k, (width, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(step_fn)(s, a), None
        s, _ = jax.lax.scan(body, state, jax.random.split(key, T))
        return s.obs.sum()

    raw = jax.jit(lambda s, k: raw_scan(env.step, s, k))
    first, sec, _ = _time(raw, wide, jax.random.PRNGKey(2))
    results["raw_wrapped_env_steps_per_s"] = width * T / sec
    try:
        bare = make_task(env.task, backend=env.backend_name, **env.task_kwargs)
        s0 = jax.jit(jax.vmap(bare.reset))(jax.random.split(jax.random.PRNGKey(3), width))
        rawb = jax.jit(lambda s, k: raw_scan(bare.step, s, k))
        first, sec, _ = _time(rawb, s0, jax.random.PRNGKey(4))
        results["raw_bare_env_steps_per_s"] = width * T / sec
    except Exception as e:  # noqa: BLE001 - the bare env is only a reference
        results["raw_bare_error"] = repr(e)
    results["mc_over_raw_wrapped"] = results["mc_env_steps_per_s"] / results[
        "raw_wrapped_env_steps_per_s"]
    if "raw_bare_env_steps_per_s" in results:
        results["mc_over_raw_bare"] = results["mc_env_steps_per_s"] / results[
            "raw_bare_env_steps_per_s"]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="ant")
    p.add_argument("--delay", type=int, default=20)
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--num-demos", type=int, default=10)
    p.add_argument("--agent-run", type=Path, default=None,
                   help="run directory of `python -m utility_jax.run` holding a trained agent")
    p.add_argument("--agent-steps", type=int, default=215_040,
                   help="env steps of the quick SAC agent trained when --agent-run is not given")
    p.add_argument("--fixed-agent", action="store_true",
                   help="explain the fixed deterministic black box a = 0.3 tanh(obs[:A]) instead of "
                        "a trained SAC agent (times the stage without the agent's training)")
    p.add_argument("--fidelity-rollouts", type=int, default=64)
    p.add_argument("--tiny", action="store_true", help="tiny sizes (CPU smoke test)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--bc-steps", type=int, default=None,
                   help="override the preset's behaviour-cloning warm start of pi_hat (steps)")
    p.add_argument("--irl-iterations", type=int, default=None,
                   help="override the preset's number of ML-IRL iterations (SAC chunks)")
    p.add_argument("--compile-workers", type=int, default=None,
                   help="threads compiling the stage's programs ahead of time (default: one per "
                        "core, at most 8; 0: one after the other, as before session 9)")
    p.add_argument("--out", type=Path, default=Path("results/bench/explain_throughput.json"))
    args = p.parse_args(argv)

    from utility_jax.envs import make_env
    from utility_jax.explain import explain_preset, run_explanation
    from utility_jax.explain.demos import black_box, sac_policy_fn
    from utility_jax.explain.mc_q import fidelity_check

    env = make_env(args.task, delay=args.delay, episode_length=args.episode_length)
    res: dict = {"task": args.task, "delay": args.delay, "episode_length": args.episode_length,
                 "num_demos": args.num_demos, "tiny": args.tiny,
                 "backend": jax.default_backend(), "device": jax.devices()[0].device_kind,
                 "jax": jax.__version__, "python": platform.python_version()}
    t_all = time.perf_counter()

    def write_partial() -> None:
        # After every part, so that a run stopped at its time limit keeps what it measured.
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=1))

    # (a) the agent
    if args.fixed_agent:
        A = env.action_size
        reps = -(-A // env.observation_size)
        res["agent"] = "fixed: 0.3 tanh(obs[:A])"
        agent = lambda obs, key: 0.3 * jnp.tanh(jnp.tile(obs, reps)[..., :A])
    elif args.agent_run is not None:
        sac, agent_actor = load_agent_run(args.agent_run, env)
        res["agent"] = str(args.agent_run)
        ev = jax.jit(sac.evaluate)(agent_actor, jax.random.PRNGKey(123))
        res["agent_eval_return"] = float(ev["eval_return"])
    else:
        sac, agent_actor, info = train_agent(env, args.agent_steps, args.tiny, args.seed)
        res.update(info)
    if not args.fixed_agent:
        agent = black_box(sac_policy_fn(sac.nets, deterministic=True), agent_actor)
    write_partial()

    # (b) the explanation stage, compile included
    cfg = explain_preset("tiny" if args.tiny else "gpu")
    cfg = dataclasses.replace(cfg, num_demos=args.num_demos, progress=True,
                              compile_workers=args.compile_workers)
    if args.bc_steps is not None:
        cfg = dataclasses.replace(cfg, irl=dataclasses.replace(cfg.irl, bc_steps=args.bc_steps))
    if args.irl_iterations is not None:
        cfg = dataclasses.replace(cfg, irl=cfg.irl.with_iterations(args.irl_iterations))
    res["bc_steps"] = cfg.irl.bc_steps
    res["irl_iterations"] = cfg.irl.sac.num_chunks
    from utility_jax.aot import default_workers

    res["compile_workers"] = default_workers() if cfg.compile_workers is None else cfg.compile_workers
    out_dir = args.out.parent / (args.out.stem + "_report")
    from utility_jax.envs import TraceCounter

    counted = TraceCounter(env)  # env-step sites the stage compiles (one per traced scan body)
    t = time.perf_counter()
    ex = run_explanation(counted, agent, cfg, out_dir, jax.random.PRNGKey(args.seed + 1))
    res["explain_wall_s"] = time.perf_counter() - t
    res["explain_env_step_sites"] = counted.step_traces
    res["explain_env_step_site_names"] = counted.step_sites
    res["explain_parts_s"] = {k: v for k, v in ex.metrics.items() if k.startswith("time_")}
    keep = ("agent_return", "pi_hat_return", "return_gap", "log_likelihood",
            "log_likelihood_uniform", "action_error", "action_error_zero", "q_r2_heldout",
            "q_r2_ceiling_heldout", "level_mean", "level_max", "level_topk_min", "cost_bandwidth",
            "cost_return_demos", "irl_env_steps", "mc_env_steps")
    res["explanation"] = {k: ex.metrics[k] for k in keep if k in ex.metrics}
    res["peak_mem_after_explain"] = _peak_mem()
    write_partial()

    # (c) Monte-Carlo throughput vs raw stepping at the same width
    from utility_jax.explain.demos import collect_demos
    from utility_jax.explain.irl import MLIRL

    pf = MLIRL(cfg.irl, env).policy_fn()
    # The stage's demonstrations again (its first key split; the agent is deterministic).
    demos_stage = jax.jit(lambda k: collect_demos(env, agent, k, cfg.num_demos))(
        jax.random.split(jax.random.PRNGKey(args.seed + 1), 7)[0])
    bench_mc(env, pf, ex.actor_params, demos_stage, cfg, res)
    res["peak_mem_after_mc"] = _peak_mem()
    write_partial()

    # (d) fidelity: fresh paired Monte-Carlo returns of a' vs a at each pair of C
    pr = ex.pairs
    t = time.perf_counter()
    fid = jax.jit(lambda a, d, k: fidelity_check(env, pf, a, d, pr.traj, pr.step, pr.action,
                                                 pr.best_action, pr.ok, k, args.fidelity_rollouts,
                                                 cfg.mc.discount, cfg.mc.reward))(
        ex.actor_params, demos_stage, jax.random.PRNGKey(args.seed + 99))
    fid = jax.device_get(fid)
    res["fidelity_s"] = time.perf_counter() - t
    res["fidelity"] = {
        "rollouts_per_action": args.fidelity_rollouts,
        "pairs": int(np.asarray(pr.ok).sum()),
        "fraction_best_higher": float(fid["fidelity_fraction"]),
        "mean_gap": float(fid["fidelity_gap_mean"]),
        "gap_se": float(fid["fidelity_gap_se"]),
        "predicted_gap_mean": float(np.mean(np.asarray(pr.q_best - pr.q_action))),
        "per_pair_mc_action": np.asarray(fid["q_mc_action"]).tolist(),
        "per_pair_mc_best": np.asarray(fid["q_mc_best"]).tolist(),
    }
    res["total_wall_s"] = time.perf_counter() - t_all

    rows = [
        ("agent return (demos)", f"{res['explanation'].get('agent_return', float('nan')):.2f}"),
        ("pi_hat return", f"{res['explanation'].get('pi_hat_return', float('nan')):.2f}"),
        ("pi_hat action error / zero-action", f"{res['explanation']['action_error']:.3f} / "
                                              f"{res['explanation']['action_error_zero']:.3f}"),
        ("Q_omega held-out R^2 (ceiling)", f"{res['explanation']['q_r2_heldout']:.3f} "
                                           f"({res['explanation']['q_r2_ceiling_heldout']:.3f})"),
        ("explanation stage wall s (compile incl.)", f"{res['explain_wall_s']:.1f}"),
        ("  env-step sites compiled", f"{res['explain_env_step_sites']}"),
        *[(f"  {k[5:]}", f"{v:.1f}") for k, v in res["explain_parts_s"].items()],
        ("MC width (rollouts) x T", f"{res['mc_width']} x {args.episode_length}"),
        ("MC env steps/s", f"{res['mc_env_steps_per_s']:.3g}"),
        ("raw wrapped env steps/s (same width)", f"{res['raw_wrapped_env_steps_per_s']:.3g}"),
        ("raw bare env steps/s (same width)",
         f"{res.get('raw_bare_env_steps_per_s', float('nan')):.3g}"),
        ("MC / raw wrapped", f"{res['mc_over_raw_wrapped']:.2f}"),
        ("fidelity: fraction a' better", f"{res['fidelity']['fraction_best_higher']:.2f} "
                                         f"of {res['fidelity']['pairs']}"),
        ("fidelity: mean MC gap (se) / predicted",
         f"{res['fidelity']['mean_gap']:.3f} ({res['fidelity']['gap_se']:.3f}) / "
         f"{res['fidelity']['predicted_gap_mean']:.3f}"),
        ("total wall s", f"{res['total_wall_s']:.1f}"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"\nexplain_throughput: {args.task} delay={args.delay} T={args.episode_length} "
          f"m={args.num_demos} on {res['device']} ({res['backend']})")
    for k, v in rows:
        print(f"  {k:<{w}}  {v}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {args.out} (report in {out_dir})")
    return res


if __name__ == "__main__":
    main()
