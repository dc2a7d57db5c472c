"""SAC throughput on delayed ant (T=100): ours vs Brax 0.14.2's SAC vs the raw floor.

Measures, in one process on one device:
  (a) our SAC: env steps/s and gradient updates/s of the jitted chunk (compile excluded);
  (b) Brax's ``sac.train`` at the same num_envs / batch / grad updates per step: its own
      ``training/sps`` of the epochs after the first (the first includes compilation);
  (c) the floor (DESIGN section 7): raw env stepping of our wrapped env and of the bare Brax env at
      num_envs, plus G SAC gradient updates in one ``lax.scan``; floor = env step + that scan (one
      update dispatched on its own is also timed, but G of those pay G host dispatches);
  (d) 1, 5 and 20 vmapped seeds (time per chunk relative to one seed);
  (e) compile time of the chunk; (f) peak device memory after each part (cumulative).
Prints a table and writes JSON (``--out``). Absolute numbers vary between machines: read ratios.

    python benchmarks/sac_throughput.py --out results/bench/sac_throughput.json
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


def _peak_mem() -> int | None:
    try:
        return int(jax.devices()[0].memory_stats().get("peak_bytes_in_use"))
    except Exception:
        return None


def _time(fn, *args, repeats: int = 3):
    """Median wall time of fn(*args) (blocked), after one warm-up call."""
    out = jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), out


def bench_ours(env, cfg, results):
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC

    sac = SAC(cfg, env)
    hp = SACHParams()
    # Single seed, unbatched chunk: compile time separately from run time.
    init = jax.jit(sac.init)
    ts = jax.block_until_ready(init(jax.random.PRNGKey(0), hp))
    chunk = jax.jit(sac.chunk, donate_argnums=(0,))
    t = time.perf_counter()
    compiled = chunk.lower(ts, hp, None).compile()
    results["compile_chunk_s"] = time.perf_counter() - t
    ts, _ = jax.block_until_ready(compiled(ts, hp, None))  # warm-up
    times = []
    for _ in range(3):
        t = time.perf_counter()
        ts, m = jax.block_until_ready(compiled(ts, hp, None))
        times.append(time.perf_counter() - t)
    dt = float(np.median(times))
    steps = cfg.steps_per_chunk
    results["ours"] = {
        "chunk_s": dt, "train_step_ms": 1e3 * dt / steps,
        "env_steps_per_s": steps * cfg.num_envs / dt,
        "grad_updates_per_s": steps * cfg.grad_updates_per_step / dt,
        "peak_mem_bytes": _peak_mem(),
    }
    # Evaluation share of the chunk (the chunk includes one deterministic eval).
    ev = jax.jit(sac.evaluate)
    results["ours"]["eval_s"], _ = _time(ev, ts.params.actor, jax.random.PRNGKey(1))
    # Isolated gradient update on a batch from the filled buffer.
    from utility_jax.agents.replay import buffer_sample
    from utility_jax.agents.sac import sac_update

    nets = sac.nets
    batch = buffer_sample(ts.buffer, jax.random.PRNGKey(2), cfg.batch_size)

    def one_update(params, opt, key):
        p, o, _ = sac_update(nets, params, opt, batch, key, hp)
        return p, o

    upd = jax.jit(one_update)
    results["isolated_update_s"], _ = _time(upd, ts.params, ts.opt, jax.random.PRNGKey(3),
                                            repeats=20)

    def g_updates(params, opt, key):  # G updates in one scan: the same launch pattern as the loop
        def body(c, k):
            return one_update(*c, k), None
        return jax.lax.scan(body, (params, opt), jax.random.split(key, cfg.grad_updates_per_step))[0]

    results["G_updates_scan_s"], _ = _time(jax.jit(g_updates), ts.params, ts.opt,
                                           jax.random.PRNGKey(4), repeats=10)
    del ts


def bench_sweep(env, cfg, seeds_list, results, on_done=None):
    """Time per chunk of 1..N vmapped seeds (each with its own compiled program); ``on_done(s)``
    is called after each seed count (to save partial results)."""
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, sweep_hparams

    sac = SAC(cfg, env)
    hp = SACHParams()
    steps = cfg.steps_per_chunk
    sweep = {}
    results["seed_sweep"] = sweep
    for s in seeds_list:
        vinit = jax.jit(jax.vmap(sac.init))
        hps = sweep_hparams(hp, s)
        keys = jnp.stack([jax.random.PRNGKey(i) for i in range(s)])
        vts = jax.block_until_ready(vinit(keys, hps))
        vchunk = jax.jit(jax.vmap(sac.chunk), donate_argnums=(0,))
        t = time.perf_counter()
        vts, _ = jax.block_until_ready(vchunk(vts, hps, None))
        first = time.perf_counter() - t
        ts_ = []
        for _ in range(2):
            t = time.perf_counter()
            vts, _ = jax.block_until_ready(vchunk(vts, hps, None))
            ts_.append(time.perf_counter() - t)
        d = float(np.median(ts_))
        sweep[str(s)] = {"chunk_s": d, "first_call_s": first,
                         "env_steps_per_s_total": s * steps * cfg.num_envs / d,
                         "peak_mem_bytes": _peak_mem()}
        del vts
        if on_done is not None:
            on_done(f"seed_sweep_{s}")
    for s in sweep:
        sweep[s]["time_ratio_vs_1"] = sweep[s]["chunk_s"] / sweep[str(seeds_list[0])]["chunk_s"]
    results["seed_sweep"] = sweep


def bench_raw_env(env, base_env, num_envs, results, steps=200):
    def rollout(step_fn, reset_fn, key):
        states = jax.vmap(reset_fn)(jax.random.split(key, num_envs))

        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1, maxval=1)
            return jax.vmap(step_fn)(s, a), None
        s, _ = jax.lax.scan(body, states, jax.random.split(key, steps))
        return s.obs

    for name, e in (("raw_env_wrapped", env), ("raw_env_bare_brax", base_env)):
        f = jax.jit(lambda k, e=e: rollout(e.step, e.reset, k))
        dt, _ = _time(f, jax.random.PRNGKey(0))
        # Subtract the reset (timed separately) so the figure is per step.
        r = jax.jit(lambda k, e=e: jax.vmap(e.reset)(jax.random.split(k, num_envs)).obs)
        dr, _ = _time(r, jax.random.PRNGKey(0))
        per = max(dt - dr, 1e-9) / steps
        results[name] = {"step_s": per, "env_steps_per_s": num_envs / per}


def _shim_device_put_replicated(axis_name: str):
    """Brax 0.14.2 calls jax.device_put_replicated, removed from current JAX. The shim stacks the
    copies and passes them through an identity ``jax.pmap`` over Brax's axis name, so they carry
    exactly the sharding of the outputs of Brax's pmapped training epoch. (With a ``device_put``
    to one device, or a pmap over another axis name, the second epoch gets inputs of another
    sharding than the first: it recompiles, and its training/sps includes the compile.)"""
    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        stacked = jax.tree_util.tree_map(lambda v: jnp.stack([jnp.asarray(v)] * len(devices)), x)
        return jax.pmap(lambda t: t, axis_name=axis_name, devices=list(devices))(stacked)
    jax.device_put_replicated = device_put_replicated
    return True


def bench_brax_sac(base_env, cfg, results, epochs=4):
    """Brax 0.14.2 SAC at the same configuration, with a shim for the removed
    jax.device_put_replicated (see ``_shim_device_put_replicated``)."""
    from brax.training.agents.sac import train as brax_sac

    _shim_device_put_replicated(getattr(brax_sac, "_PMAP_AXIS_NAME", "i"))

    sps = []
    walls = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            walls.append(float(metrics["training/walltime"]))

    steps_per_epoch = cfg.steps_per_chunk * cfg.num_envs
    t = time.perf_counter()
    brax_sac.train(
        environment=base_env, num_timesteps=cfg.learning_starts + steps_per_epoch * epochs,
        episode_length=100, num_envs=cfg.num_envs, batch_size=cfg.batch_size,
        grad_updates_per_step=cfg.grad_updates_per_step, min_replay_size=cfg.learning_starts,
        max_replay_size=cfg.buffer_size, num_evals=epochs + 1, num_eval_envs=16,
        learning_rate=3e-4, discounting=0.99, progress_fn=progress)
    total = time.perf_counter() - t
    results["brax_sac"] = {"training_sps_per_epoch": sps,
                           "env_steps_per_s": float(np.median(sps[1:])) if len(sps) > 1 else None,
                           "first_epoch_sps": sps[0] if sps else None, "total_wall_s": total,
                           "peak_mem_bytes": _peak_mem()}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--grad-updates", type=int, default=8)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--steps-per-chunk", type=int, default=100)
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 5, 20])
    p.add_argument("--skip-brax", action="store_true")
    p.add_argument("--out", type=Path, default=Path("results/bench/sac_throughput.json"))
    a = p.parse_args()

    from brax import envs as brax_envs

    from utility_jax.agents.train import SACConfig
    from utility_jax.envs import make_env

    env = make_env(a.task, delay=20, episode_length=100)
    try:
        base_env = brax_envs.get_environment(a.task, backend="mjx")
    except KeyError:  # a probe task (CPU smoke test): no Brax baseline
        base_env, a.skip_brax = env.raw_env, True
    cfg = SACConfig(num_envs=a.num_envs, batch_size=a.batch_size,
                    grad_updates_per_step=a.grad_updates, buffer_size=a.buffer_size,
                    learning_starts=10 * a.num_envs,
                    total_env_steps=10 * a.num_envs + a.steps_per_chunk * a.num_envs,
                    steps_per_chunk=a.steps_per_chunk, eval_episodes=16)
    res = {"task": a.task, "delay": 20, "episode_length": 100, "config": vars(a) | {"out": str(a.out)},
           "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
           "jax": jax.__version__, "python": platform.python_version()}
    t0 = time.perf_counter()
    a.out.parent.mkdir(parents=True, exist_ok=True)

    def partial(stage):  # keep what was measured if a later part dies or times out
        res["completed_parts"] = res.get("completed_parts", []) + [stage]
        a.out.write_text(json.dumps(res, indent=1))
        print(f"[bench] {stage} done at {time.perf_counter() - t0:.0f}s", flush=True)

    bench_raw_env(env, base_env, a.num_envs, res)
    res["peak_mem_after_raw_env"] = _peak_mem()
    partial("raw_env")
    bench_ours(env, cfg, res)
    partial("ours")
    if not a.skip_brax:
        try:
            bench_brax_sac(base_env, cfg, res)
        except Exception as e:  # report, don't lose the rest
            res["brax_sac"] = {"error": f"{type(e).__name__}: {e}"}
        partial("brax_sac")
    bench_sweep(env, cfg, a.seeds, res, on_done=partial)
    partial("seed_sweep")
    res["bench_wall_s"] = time.perf_counter() - t0

    ours = res["ours"]
    # Floor: one raw env step + G updates in one lax.scan (the loop's launch pattern). G separately
    # dispatched updates (isolated_update_s, each its own jitted call) also pay G host dispatches,
    # which the train loop does not: that sum is kept as floor_dispatched_train_step_s.
    floor = res["raw_env_wrapped"]["step_s"] + res["G_updates_scan_s"]
    res["floor_train_step_s"] = floor
    res["floor_dispatched_train_step_s"] = (res["raw_env_wrapped"]["step_s"]
                                            + a.grad_updates * res["isolated_update_s"])
    res["ratio_train_step_to_floor"] = (ours["train_step_ms"] / 1e3) / floor
    # The chunk also runs one evaluation; the loop-only ratio excludes it.
    loop_step = (ours["chunk_s"] - ours["eval_s"]) / a.steps_per_chunk
    res["ratio_train_step_to_floor_excl_eval"] = loop_step / floor
    b = res.get("brax_sac", {}).get("env_steps_per_s")
    res["speedup_vs_brax"] = ours["env_steps_per_s"] / b if b else None
    s1 = res["seed_sweep"].get("1", {}).get("chunk_s")
    s5 = res["seed_sweep"].get("5", {}).get("chunk_s")
    res["cost_5_seeds_vs_1"] = s5 / s1 if s1 and s5 else None

    rows = [
        ("device", res["device"]),
        ("raw env steps/s (our wrapped env)", f"{res['raw_env_wrapped']['env_steps_per_s']:.0f}"),
        ("raw env steps/s (bare Brax env)", f"{res['raw_env_bare_brax']['env_steps_per_s']:.0f}"),
        ("isolated grad update, own dispatch (ms)", f"{1e3 * res['isolated_update_s']:.3f}"),
        (f"{a.grad_updates} grad updates in one scan (ms)", f"{1e3 * res['G_updates_scan_s']:.3f}"),
        ("floor train step: env step + scan (ms)", f"{1e3 * floor:.3f}"),
        ("our train step (ms)", f"{ours['train_step_ms']:.3f}"),
        ("ratio to floor (incl. / excl. eval)",
         f"{res['ratio_train_step_to_floor']:.2f} / {res['ratio_train_step_to_floor_excl_eval']:.2f}"),
        ("our env steps/s", f"{ours['env_steps_per_s']:.0f}"),
        ("our grad updates/s", f"{ours['grad_updates_per_s']:.0f}"),
        ("Brax SAC env steps/s (epochs after 1st)", f"{b:.0f}" if b else str(res.get("brax_sac"))),
        ("speedup vs Brax SAC", f"{res['speedup_vs_brax']:.2f}x" if b else "n/a"),
        ("compile of chunk (s)", f"{res['compile_chunk_s']:.1f}"),
    ] + [(f"{s} seeds: chunk time vs 1 seed", f"{v['time_ratio_vs_1']:.2f}x "
          f"({v['env_steps_per_s_total']:.0f} env steps/s total)")
         for s, v in res["seed_sweep"].items()] + [
        ("peak device memory (GB, cumulative)",
         f"{(res['seed_sweep'][str(a.seeds[-1])]['peak_mem_bytes'] or 0) / 1e9:.2f}"),
    ]
    w = max(len(r[0]) for r in rows)
    print("\n| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k:<{w}} | {v} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
