"""PPO and TD3 throughput on delayed ant (T=100, delay 20): ours vs Brax 0.14.2's PPO, TD3 vs our SAC.

Measures, in one process on one device (issue 7), in this order:
  (a) the floor: raw env stepping (uniform random actions under ``lax.scan``) of our wrapped env and
      of the bare Brax env at the PPO width ``--num-envs``;
  (b) our PPO at a Brax-like configuration (2048 envs, unroll 20, 32 minibatches, 4 update epochs,
      Brax's default network sizes): the jitted chunk of ``--iterations`` rollout+update
      iterations plus one evaluation, compile excluded (median of 3 calls after a warm-up): env
      steps/s without and with the chunk's evaluation (timed on its own), gradient steps/s,
      compile time;
  (c) Brax's ``ppo.train`` at the same configuration (num_envs, unroll_length, minibatches of
      ``batch_size = num_envs / num_minibatches`` trajectories, i.e. the same transitions per
      gradient step, num_updates_per_batch = update epochs, ``--iterations`` training steps per
      epoch, episode length 100, network sizes, observation normalisation, clipping, entropy
      cost) on the bare Brax env (Brax adds its own episode / auto-reset wrappers), evaluations
      off: its own ``training/sps`` of the epochs after the first (the first compiles). Brax's
      figure excludes evaluation, so it is compared with (b) without evaluation. Our env is
      delayed-reward wrapped while Brax's is dense: the physics per step is the same, and (a)
      shows the wrappers' cost. Errors of this part are recorded in the JSON, not raised;
  (d) our TD3 and our SAC at one configuration (256 envs, 8 gradient updates per env step, batch
      256, hidden (256, 256)): env steps/s and gradient updates/s of the jitted chunk (which
      includes the same evaluation for both, as in sac_throughput), and the ratio TD3 / SAC.
The JSON (``--out``) is rewritten after every part, so a timeout loses nothing measured. Prints a
markdown table. Absolute numbers vary between machines: read the ratios.

    python benchmarks/ppo_td3_throughput.py --out results/bench/ppo_td3_throughput.json
    python benchmarks/ppo_td3_throughput.py --tiny --task point_mass --out /tmp/ppo_td3.json  # CPU smoke
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sac_throughput import _peak_mem, _shim_device_put_replicated, _time, bench_raw_env  # noqa: E402

TINY = {"num_envs": 64, "unroll_length": 10, "num_minibatches": 4, "update_epochs": 2,
        "iterations": 2, "policy_hidden": [32, 32], "value_hidden": [64, 64],
        "off_num_envs": 16, "off_batch_size": 64, "off_grad_updates": 2, "off_steps_per_chunk": 10,
        "off_buffer_size": 4096, "off_hidden": [32, 32], "brax_epochs": 3, "raw_steps": 20,
        "eval_episodes": 4}
"""Sizes of ``--tiny`` (CPU smoke test); they override the flags of the same name."""


def bench_agent(agent, hp, results, name, env_steps_per_chunk, updates_per_chunk, repeats=3,
                time_eval=True):
    """Compile the jitted chunk of `agent` (donating its state), then time `repeats` calls after
    a warm-up call; with `time_eval`, the chunk's evaluation is also timed on its own (one more
    compile) for the figures excluding it."""
    from utility_jax.agents.algos import actor_params

    t = time.perf_counter()
    ts = jax.block_until_ready(jax.jit(agent.init)(jax.random.PRNGKey(0), hp))
    init_s = time.perf_counter() - t
    chunk = jax.jit(agent.chunk, donate_argnums=(0,))
    t = time.perf_counter()
    compiled = chunk.lower(ts, hp, None).compile()
    compile_s = time.perf_counter() - t
    ts, m = jax.block_until_ready(compiled(ts, hp, None))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        ts, m = jax.block_until_ready(compiled(ts, hp, None))
        times.append(time.perf_counter() - t)
    dt = float(np.median(times))
    eval_s = None
    if time_eval:
        eval_s, _ = _time(jax.jit(agent.evaluate), actor_params(agent, ts), jax.random.PRNGKey(1))
    results[name] = {
        "chunk_s": dt, "chunk_times_s": times, "eval_s": eval_s, "compile_chunk_s": compile_s,
        "init_incl_compile_s": init_s, "env_steps_per_chunk": env_steps_per_chunk,
        "grad_updates_per_chunk": updates_per_chunk,
        "env_steps_per_s": env_steps_per_chunk / dt,
        "env_steps_per_s_excl_eval": env_steps_per_chunk / max(dt - eval_s, 1e-9) if time_eval else None,
        "grad_updates_per_s": updates_per_chunk / dt,
        "eval_return": float(m["eval_return"]), "env_steps_done": int(m["env_steps"]),
        "peak_mem_bytes": _peak_mem(),
    }
    del ts


def bench_ppo(env, a, results):
    """(b): our PPO at the configuration of (c)."""
    from utility_jax.agents.ppo import PPO, PPOHParams

    cfg = ppo_config(a)
    ppo = PPO(cfg, env)
    upd = a.iterations * a.update_epochs * a.num_minibatches
    bench_agent(ppo, PPOHParams(), results, "ppo_ours", cfg.steps_per_env_chunk, upd)
    results["ppo_ours"]["minibatch_size"] = cfg.minibatch_size


def ppo_config(a):
    from utility_jax.agents.ppo import PPOConfig

    per_chunk = a.iterations * a.num_envs * a.unroll_length
    return PPOConfig(num_envs=a.num_envs, unroll_length=a.unroll_length,
                     num_minibatches=a.num_minibatches, update_epochs=a.update_epochs,
                     iterations_per_chunk=a.iterations, total_env_steps=per_chunk,
                     eval_episodes=a.eval_episodes, policy_hidden=tuple(a.policy_hidden),
                     value_hidden=tuple(a.value_hidden)).validate()


def bench_offpolicy(env, a, results):
    """(d): yields (name, run) for our TD3 and our SAC at one configuration."""
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.td3 import TD3, TD3Config, TD3HParams
    from utility_jax.agents.train import SAC, SACConfig

    n = a.off_num_envs
    sizes = dict(num_envs=n, batch_size=a.off_batch_size, grad_updates_per_step=a.off_grad_updates,
                 buffer_size=a.off_buffer_size, learning_starts=10 * n,
                 total_env_steps=10 * n + a.off_steps_per_chunk * n,
                 steps_per_chunk=a.off_steps_per_chunk, eval_episodes=a.eval_episodes,
                 hidden=tuple(a.off_hidden))
    env_steps = a.off_steps_per_chunk * n
    updates = a.off_steps_per_chunk * a.off_grad_updates
    for name, agent, hp in (("td3_ours", TD3(TD3Config(**sizes).validate(), env), TD3HParams()),
                            ("sac_ours", SAC(SACConfig(**sizes).validate(), env), SACHParams())):
        # Both chunks include the same evaluation (16 episodes of T steps), as in sac_throughput.
        yield name, functools.partial(bench_agent, agent, hp, results, name, env_steps, updates,
                                      time_eval=False)


def bench_brax_ppo(base_env, a, results):
    """(c): Brax 0.14.2's PPO at the configuration of (b); its training/sps after the 1st epoch."""
    if a.num_envs % a.num_minibatches:
        raise ValueError(f"Brax's PPO needs num_minibatches ({a.num_minibatches}) to divide num_envs "
                         f"({a.num_envs}) for the same minibatch size")
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    shimmed = _shim_device_put_replicated(getattr(brax_ppo, "_PMAP_AXIS_NAME", "i"))

    sps, walls = [], []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            walls.append(float(metrics["training/walltime"]))

    steps_per_epoch = a.iterations * a.num_envs * a.unroll_length
    factory = functools.partial(ppo_networks.make_ppo_networks,
                                policy_hidden_layer_sizes=tuple(a.policy_hidden),
                                value_hidden_layer_sizes=tuple(a.value_hidden))
    t = time.perf_counter()
    brax_ppo.train(
        environment=base_env, num_timesteps=steps_per_epoch * a.brax_epochs, episode_length=100,
        num_envs=a.num_envs, unroll_length=a.unroll_length,
        batch_size=a.num_envs // a.num_minibatches, num_minibatches=a.num_minibatches,
        num_updates_per_batch=a.update_epochs, num_evals=a.brax_epochs + 1,
        num_eval_envs=a.eval_episodes, normalize_observations=True, learning_rate=3e-4,
        entropy_cost=1e-2, discounting=0.99, clipping_epsilon=0.3, gae_lambda=0.95,
        max_grad_norm=1.0, reward_scaling=1.0, network_factory=factory, seed=0,
        run_evals=False, progress_fn=progress)
    total = time.perf_counter() - t
    med = float(np.median(sps[1:])) if len(sps) > 1 else None
    results["brax_ppo"] = {
        "training_sps_per_epoch": sps, "training_walltime": walls, "env_steps_per_epoch": steps_per_epoch,
        "env_steps_per_s": med, "first_epoch_sps": sps[0] if sps else None,
        # First epoch's time minus a compile-free epoch's: Brax's compile of its training epoch.
        "compile_estimate_s": (steps_per_epoch / sps[0] - steps_per_epoch / med) if med else None,
        "total_wall_s": total, "device_put_replicated_shim": shimmed, "peak_mem_bytes": _peak_mem()}


def _fmt(x, spec=".0f"):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _ratio(x, y):
    return x / y if x and y else None


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--num-envs", type=int, default=2048, help="PPO envs (and raw-env width)")
    p.add_argument("--unroll-length", type=int, default=20)
    p.add_argument("--num-minibatches", type=int, default=32)
    p.add_argument("--update-epochs", type=int, default=4)
    p.add_argument("--iterations", type=int, default=10,
                   help="PPO iterations per timed chunk (and per Brax epoch)")
    p.add_argument("--policy-hidden", type=int, nargs="+", default=[32, 32, 32, 32])
    p.add_argument("--value-hidden", type=int, nargs="+", default=[256] * 5)
    p.add_argument("--off-num-envs", type=int, default=256, help="TD3 / SAC envs")
    p.add_argument("--off-batch-size", type=int, default=256)
    p.add_argument("--off-grad-updates", type=int, default=8)
    p.add_argument("--off-steps-per-chunk", type=int, default=100)
    p.add_argument("--off-buffer-size", type=int, default=1_000_000)
    p.add_argument("--off-hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--eval-episodes", type=int, default=16)
    p.add_argument("--brax-epochs", type=int, default=4, help="Brax epochs (the 1st compiles)")
    p.add_argument("--raw-steps", type=int, default=200)
    p.add_argument("--skip-brax", action="store_true")
    p.add_argument("--tiny", action="store_true", help="tiny sizes (CPU smoke test)")
    p.add_argument("--out", type=Path, default=Path("results/bench/ppo_td3_throughput.json"))
    a = p.parse_args(argv)
    if a.tiny:
        for k, v in TINY.items():
            setattr(a, k, v)

    from brax import envs as brax_envs

    from utility_jax.envs import make_env

    env = make_env(a.task, delay=20, episode_length=100)
    brax_skipped = "--skip-brax" if a.skip_brax else None
    try:
        base_env = brax_envs.get_environment(a.task, backend="mjx")
    except KeyError:  # a probe task (CPU smoke test): no Brax baseline
        base_env, a.skip_brax, brax_skipped = env.raw_env, True, f"no Brax env named {a.task!r}"
    res = {"task": a.task, "delay": 20, "episode_length": 100,
           "config": vars(a) | {"out": str(a.out)},
           "ppo_config": {"num_envs": a.num_envs, "unroll_length": a.unroll_length,
                          "num_minibatches": a.num_minibatches, "update_epochs": a.update_epochs,
                          "iterations_per_chunk": a.iterations,
                          "minibatch_transitions": a.num_envs * a.unroll_length // a.num_minibatches,
                          "brax_batch_size": a.num_envs // max(a.num_minibatches, 1),
                          "policy_hidden": a.policy_hidden, "value_hidden": a.value_hidden},
           "offpolicy_config": {"num_envs": a.off_num_envs, "batch_size": a.off_batch_size,
                                "grad_updates_per_step": a.off_grad_updates,
                                "steps_per_chunk": a.off_steps_per_chunk,
                                "buffer_size": a.off_buffer_size, "hidden": a.off_hidden},
           "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
           "jax": jax.__version__, "python": platform.python_version(), "brax_skipped": brax_skipped}
    try:
        import brax
        res["brax"] = brax.__version__
    except Exception:
        pass
    t0 = time.perf_counter()
    a.out.parent.mkdir(parents=True, exist_ok=True)

    def partial(stage):  # keep what was measured if a later part dies or times out
        res["completed_parts"] = res.get("completed_parts", []) + [stage]
        res["bench_wall_s"] = time.perf_counter() - t0
        summarise(res)
        a.out.write_text(json.dumps(res, indent=1))
        print(f"[bench] {stage} done at {time.perf_counter() - t0:.0f}s", flush=True)

    raw = {}
    res["raw_env"] = raw
    bench_raw_env(env, base_env, a.num_envs, raw, steps=a.raw_steps)
    raw["num_envs"] = a.num_envs
    partial("raw_env")
    bench_ppo(env, a, res)
    partial("ppo_ours")
    if not a.skip_brax:
        try:
            bench_brax_ppo(base_env, a, res)
        except Exception as e:  # report, don't lose the rest
            res["brax_ppo"] = {"error": f"{type(e).__name__}: {e}"}
        partial("brax_ppo")
    for name, run in bench_offpolicy(env, a, res):
        run()
        partial(name)
    res["bench_wall_s"] = time.perf_counter() - t0
    summarise(res)
    print_table(res)
    a.out.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")
    return res


def summarise(res):
    """The ratios (None where a part is missing)."""
    ppo = res.get("ppo_ours", {})
    brax = res.get("brax_ppo", {}).get("env_steps_per_s")
    raw = res.get("raw_env", {})
    td3, sac = res.get("td3_ours", {}), res.get("sac_ours", {})
    res["ratio_ppo_ours_vs_brax"] = _ratio(ppo.get("env_steps_per_s_excl_eval"), brax)
    res["ratio_ppo_ours_vs_brax_incl_eval"] = _ratio(ppo.get("env_steps_per_s"), brax)
    res["ratio_ppo_ours_to_raw_wrapped_env"] = _ratio(
        ppo.get("env_steps_per_s_excl_eval"), raw.get("raw_env_wrapped", {}).get("env_steps_per_s"))
    res["ratio_brax_ppo_to_raw_bare_env"] = _ratio(
        brax, raw.get("raw_env_bare_brax", {}).get("env_steps_per_s"))
    res["ratio_td3_vs_sac_env_steps"] = _ratio(td3.get("env_steps_per_s"), sac.get("env_steps_per_s"))
    res["ratio_td3_vs_sac_grad_updates"] = _ratio(td3.get("grad_updates_per_s"),
                                                  sac.get("grad_updates_per_s"))


def print_table(res):
    ppo, td3, sac = res["ppo_ours"], res["td3_ours"], res["sac_ours"]
    brax = res.get("brax_ppo", {})
    raw = res["raw_env"]
    pc, oc = res["ppo_config"], res["offpolicy_config"]
    bsps = brax.get("env_steps_per_s")
    if bsps:
        brax_cell = _fmt(bsps)
    elif "error" in brax:
        brax_cell = f"error: {brax['error'][:120]}"
    else:
        brax_cell = f"skipped ({res.get('brax_skipped')})"
    ratio = res["ratio_ppo_ours_vs_brax"]
    rows = [
        ("device / jax", f"{res['device']} / {res['jax']}"),
        ("PPO config", f"{pc['num_envs']} envs x unroll {pc['unroll_length']}, {pc['num_minibatches']} "
                       f"minibatches of {pc['minibatch_transitions']}, {pc['update_epochs']} epochs"),
        (f"raw env steps/s at {raw['num_envs']} envs (our wrapped / bare)",
         f"{_fmt(raw['raw_env_wrapped']['env_steps_per_s'])} / "
         f"{_fmt(raw['raw_env_bare_brax']['env_steps_per_s'])}"),
        ("our PPO env steps/s (excl. / incl. eval)",
         f"{_fmt(ppo['env_steps_per_s_excl_eval'])} / {_fmt(ppo['env_steps_per_s'])}"),
        ("our PPO gradient steps/s", _fmt(ppo["grad_updates_per_s"])),
        ("our PPO compile of chunk (s)", _fmt(ppo["compile_chunk_s"], ".1f")),
        ("Brax PPO env steps/s (training/sps after 1st epoch)", brax_cell),
        ("Brax PPO compile estimate (s)", _fmt(brax.get("compile_estimate_s"), ".1f")),
        ("ours / Brax PPO", f"{ratio:.2f}x" if ratio else "n/a"),
        ("our PPO / raw wrapped env", _fmt(res["ratio_ppo_ours_to_raw_wrapped_env"], ".2f")),
        ("Brax PPO / raw bare env", _fmt(res["ratio_brax_ppo_to_raw_bare_env"], ".2f")),
        ("off-policy config", f"{oc['num_envs']} envs, G={oc['grad_updates_per_step']}, batch "
                              f"{oc['batch_size']}, hidden {tuple(oc['hidden'])}"),
        ("TD3 env steps/s / grad updates/s",
         f"{_fmt(td3['env_steps_per_s'])} / {_fmt(td3['grad_updates_per_s'])}"),
        ("SAC env steps/s / grad updates/s",
         f"{_fmt(sac['env_steps_per_s'])} / {_fmt(sac['grad_updates_per_s'])}"),
        ("TD3 / SAC", f"{res['ratio_td3_vs_sac_env_steps']:.2f}x"),
        ("compile of chunk TD3 / SAC (s)",
         f"{td3['compile_chunk_s']:.1f} / {sac['compile_chunk_s']:.1f}"),
        ("benchmark wall time (s)", f"{res['bench_wall_s']:.0f}"),
    ]
    w = max(len(r[0]) for r in rows)
    print("\n| measure | value |\n|---|---|")
    for k, v in rows:
        print(f"| {k:<{w}} | {v} |")


if __name__ == "__main__":
    main()
