"""Steady cost of each improvement method's chunk per env step, as a ratio to SAC continued's
(issue 5's bar for UTILITY; Table 10 of the paper for every method, issue 8).

Issue 5's bar: the improvement phase's wall time <= 1.5x SAC continued's for the same env steps.
The pipeline measures it with compile included (`report.json`), and a paper cell whose methods
ran at once on one GPU (`--jobs`) cannot time them at all; this benchmark isolates the steady
part, compile excluded, in one short program: each method at a preset's sizes on a delayed task
(delay 20, T = 100), N seeds vmapped, the same env steps per chunk. UTILITY gets the real r_hat
network and the real cost (K = 10 pairs) with random parameters, so its arithmetic is that of the
pipeline; SAC continued is the agent's SAC chunk (`pipeline.continued_config`); RICE, SIL and LIR
(`--methods`) fine-tune the same fresh SAC state with their gpu-preset configurations, as
`pipeline._run_baseline` does. Each method's init (RICE's: its mask network and critical states,
the explanation it spends before improving) and first chunk (the compile) are timed apart, the
init again once compiled; then the timed chunks run method after method, so drift hits all alike.

    python benchmarks/improve_step_cost.py --preset gpu --seeds 3 --out results/bench/improve_step_cost.json
    python benchmarks/improve_step_cost.py --task hopper --methods rice sil lir --out ...
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

METHOD_LABELS = {"utility": "UTILITY", "sac": "SAC continued", "rice": "RICE", "sil": "SIL",
                 "lir": "LIR"}
"""The methods this benchmark times, in table order (``sac``, the reference, is always timed)."""

LEGACY_KEYS = {"utility": "utility", "sac": "sac_continued"}
"""Prefixes of the top-level keys that records before the per-method table carried (session 62
and earlier), still written for these two methods."""


class Timed:
    """One method under the benchmark: ``init()`` builds its batched state (jitted once),
    ``chunk(state) -> (state, metrics)`` runs one improvement chunk (jitted, state donated);
    ``state`` is its current state. (A plain class: the benchmark is loaded as a file by the
    tests, outside ``sys.modules``, where a dataclass cannot be built.)"""

    def __init__(self, name: str, init: Callable[[], Any],
                 chunk: Callable[[Any], tuple[Any, dict]]):
        self.name, self.init, self.chunk, self.state = name, init, chunk, None


def _timed_s(fn: Callable, *args) -> tuple[float, Any]:
    """(wall time of ``fn(*args)`` blocked on, its output)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t, out


def _write(out: Path, res: dict, times: dict[str, list], last: dict[str, Any], *,
           partial: bool) -> None:
    """Fill ``res`` with the timings so far (``times[method]``: its timed chunks; ``last``: its
    latest chunk metrics), per method under ``res["methods"]`` (medians, env steps/s, the steady
    ratio to SAC continued's median), and write it to ``out`` atomically; ``partial`` while
    chunks are still to come."""
    n, steps = res["seeds"], res["env_steps_per_chunk_per_seed"]
    res["partial"] = partial
    res["timed_chunks_done"] = min((len(t) for t in times.values()), default=0)
    per = res.setdefault("methods", {})
    ref = times.get("sac", [])
    ref_med = float(np.median(ref)) if ref else None
    for name, ts in times.items():
        rec = per.setdefault(name, {"label": METHOD_LABELS[name]})
        rec["chunk_s"] = list(ts)
        if not ts:
            continue
        med = float(np.median(ts))
        rec.update({"chunk_median_s": med, "env_steps_per_s": n * steps / med})
        if ref_med is not None:
            rec["steady_ratio_vs_sac_continued"] = med / ref_med
            k = min(len(ts), len(ref))
            rec["ratio_per_chunk"] = [a / b for a, b in zip(ts[:k], ref[:k], strict=True)]
        if name in last:
            rec["eval_return_last"] = np.asarray(last[name]["eval_return"]).tolist()
    # the keys of records before the per-method table, for UTILITY and SAC continued
    for name, prefix in LEGACY_KEYS.items():
        if name in times:
            res[f"{prefix}_chunk_s"] = list(times[name])
            if times[name]:
                res[f"{prefix}_chunk_median_s"] = per[name]["chunk_median_s"]
                res[f"{prefix}_env_steps_per_s"] = per[name]["env_steps_per_s"]
    if times.get("utility") and ref:
        u = per["utility"]
        res["steady_ratio_utility_vs_sac_continued"] = u["steady_ratio_vs_sac_continued"]
        res["ratio_per_chunk"] = u["ratio_per_chunk"]
        if "utility" in last:
            res["utility_eval_return_last"] = u["eval_return_last"]
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(res, indent=1))
    tmp.replace(out)


def _methods(args, env, preset: str, n: int) -> tuple[list[Timed], int]:
    """The Timed methods of ``args.methods`` (SAC continued first) and the env steps of one
    chunk per seed, the same for every method (asserted)."""
    from utility_jax.agents.runner import seed_keys
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, sweep_hparams
    from utility_jax.explain.cost import cost_fn, make_cost
    from utility_jax.explain.irl import RewardNet, RewardParams, RewardScale, scaled_reward_fn
    from utility_jax.improve import ImproveContext, ImproveHParams, Improver
    from utility_jax.pipeline import continued_config
    from utility_jax.presets import agent_preset, improve_preset

    icfg = improve_preset(preset)
    if args.steps_per_chunk:
        s = icfg.sac
        per = args.steps_per_chunk * icfg.env_steps_per_iteration
        icfg = dataclasses.replace(icfg, sac=dataclasses.replace(
            s, steps_per_chunk=args.steps_per_chunk, total_env_steps=s.learning_starts + 4 * per))
    ccfg = continued_config(agent_preset("sac", preset), icfg)
    keys = seed_keys(0, n)
    O, A = env.observation_size, env.action_size
    sac = SAC(ccfg, env)
    hp_sac = sweep_hparams(SACHParams(), n)
    # jitted once: the states are built again after the first calls (which donate them), and
    # a second jax.jit(jax.vmap(...)) would trace and compile the warm-up again (session 59: a
    # walker2d call spent its last 100 s there)
    s_init = jax.jit(jax.vmap(sac.init))
    s_chunk = jax.jit(jax.vmap(lambda s, h: sac.chunk(s, h, None)), donate_argnums=(0,))
    steps = ccfg.steps_per_chunk * ccfg.num_envs
    out = [Timed("sac", lambda: s_init(keys, hp_sac), lambda st: s_chunk(st, hp_sac))]
    # the agent's state: UTILITY's pi_hat is its actor, the baselines fine-tune it (built by the
    # same compiled init). Each method gets copies: jit may forward an unchanged input to its
    # output, and a donating chunk would then delete the agent's own buffers.
    agent = s_init(keys, hp_sac) if set(args.methods) - {"sac"} else None

    def agent_copy():
        return jax.tree_util.tree_map(jnp.copy, agent)
    if "utility" in args.methods:
        # UTILITY's context: pi_hat = the agent's actor; a real r_hat net and a real cost (K = 10)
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
        ctx = ctx._replace(actor=agent_copy().params.actor)
        imp = Improver(icfg, env, scaled_reward_fn(net), cost_fn)
        hps = sweep_hparams(ImproveHParams(budget=0.5), n)
        u_init = jax.jit(jax.vmap(imp.init))
        u_chunk = jax.jit(jax.vmap(imp.chunk), donate_argnums=(0,))
        u_steps = icfg.sac.steps_per_chunk * icfg.env_steps_per_iteration
        assert u_steps == steps, (u_steps, steps)
        out.append(Timed("utility", lambda: u_init(keys, hps, ctx),
                         lambda st: u_chunk(st, hps, ctx)))
    baselines = [m for m in args.methods if m in ("rice", "sil", "lir")]
    if baselines:
        from utility_jax.baselines import BudgetConfig, make_improver, method_config

        budget = BudgetConfig(env_steps=ccfg.num_chunks * ccfg.steps_per_env_chunk, sac=ccfg)
        assert budget.steps_per_env_chunk == steps, (budget.steps_per_env_chunk, steps)
        bkeys = seed_keys(1, n)
        for name in baselines:
            b = make_improver(name, env, budget, method_config(name, preset, budget.algo))
            mhp, bhp = b.default_hparams(), sweep_hparams(b.agent_hparams(), n)
            b_init = jax.jit(jax.vmap(lambda k, h, a, b=b, mhp=mhp: b.init(a, k, h, mhp)[0]))
            b_chunk = jax.jit(jax.vmap(lambda st, h, b=b, mhp=mhp: b.chunk(st, h, mhp)),
                              donate_argnums=(0,))
            out.append(Timed(name,
                             lambda b_init=b_init, bhp=bhp: b_init(bkeys, bhp, agent_copy()),
                             lambda st, b_chunk=b_chunk, bhp=bhp: b_chunk(st, bhp)))
    order = list(METHOD_LABELS)
    return sorted(out, key=lambda m: order.index(m.name)), steps


def main(argv=None) -> dict:
    """Run the measurement; returns the JSON record."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="ant")
    p.add_argument("--preset", default="auto", choices=["auto", "gpu", "cpu", "tiny"],
                   help="sizes of the agent, improvement and method presets (auto: gpu if a GPU "
                        "is seen)")
    p.add_argument("--seeds", type=int, default=3, help="seeds vmapped in each program")
    p.add_argument("--chunks", type=int, default=3, help="timed chunks after the first (compile)")
    p.add_argument("--methods", nargs="+", default=["utility"],
                   help=f"methods timed against SAC continued (always timed), of "
                        f"{', '.join(m for m in METHOD_LABELS if m != 'sac')}")
    p.add_argument("--steps-per-chunk", type=int, default=None,
                   help="UTILITY iterations per chunk (default: the preset's)")
    p.add_argument("--out", type=Path, default=Path("results/bench/improve_step_cost.json"))
    args = p.parse_args(argv)
    if args.chunks < 1:
        p.error(f"--chunks must be at least 1 (the steady cost is a median of timed chunks), "
                f"got {args.chunks}")
    unknown = sorted(set(args.methods) - set(METHOD_LABELS))
    if unknown:
        p.error(f"unknown method(s) {', '.join(unknown)}; choose from "
                f"{', '.join(m for m in METHOD_LABELS if m != 'sac')}")

    from utility_jax.envs import make_env
    from utility_jax.presets import resolve_preset
    from utility_jax.report.metrics import git_commit

    t_start = time.perf_counter()
    preset = resolve_preset(args.preset)
    env = make_env(args.task, delay=20, episode_length=100)
    n = args.seeds
    methods, steps = _methods(args, env, preset, n)
    res = {"task": args.task, "preset": preset, "seeds": n, "commit": git_commit(),
           "jax": jax.__version__, "backend": jax.default_backend(),
           "device": str(jax.devices()[0].device_kind),
           "machine": platform.processor() or platform.machine(),
           "env_steps_per_chunk_per_seed": steps, "timed_chunks": args.chunks,
           "method_order": [m.name for m in methods]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    times: dict[str, list] = {m.name: [] for m in methods}
    last: dict[str, Any] = {}
    # Each phase is printed and recorded as it ends, so a call cut by its limit says where its
    # time went (session 58: a walker2d call ended before any line).
    res["setup_s"] = time.perf_counter() - t_start
    _write(args.out, res, times, last, partial=True)
    print(f"env, networks and initial states: {res['setup_s']:.1f} s", flush=True)
    for m in methods:
        rec = res["methods"][m.name]
        rec["init_first_s"], state = _timed_s(m.init)
        rec["first_call_s"], _ = _timed_s(m.chunk, state)  # donates ``state``
        if m.name in LEGACY_KEYS:
            res[f"{LEGACY_KEYS[m.name]}_first_call_s"] = rec["first_call_s"]
        _write(args.out, res, times, last, partial=True)
        print(f"{METHOD_LABELS[m.name]}: init {rec['init_first_s']:.1f} s (compile included), "
              f"first chunk (compile) {rec['first_call_s']:.1f} s", flush=True)
    t = time.perf_counter()
    for m in methods:
        res["methods"][m.name]["init_s"], m.state = _timed_s(m.init)
    res["reinit_s"] = time.perf_counter() - t
    _write(args.out, res, times, last, partial=True)
    print(f"initial states again (compiled once): {res['reinit_s']:.1f} s "
          + ", ".join(f"{METHOD_LABELS[m.name]} {res['methods'][m.name]['init_s']:.2f} s"
                      for m in methods), flush=True)
    for i in range(args.chunks):
        for m in methods:
            dt, (m.state, last[m.name]) = _timed_s(m.chunk, m.state)
            times[m.name].append(dt)
        print(f"timed chunk {i + 1}/{args.chunks}: "
              + ", ".join(f"{METHOD_LABELS[m.name]} {times[m.name][-1]:.3f} s" for m in methods),
              flush=True)
        # a call cut by its time limit keeps the chunks timed so far
        _write(args.out, res, times, last, partial=i + 1 < args.chunks)
    print(f"each method vs SAC continued, {args.task} {preset} preset, {n} seeds, {steps} env "
          f"steps per chunk per seed, {res['device']} at {res['commit']}:")
    print(f"  {'':<16}{'init (steady)':>14}{'first chunk (compile)':>23}"
          f"{'steady chunk (median)':>23}{'env steps/s':>13}{'steady ratio':>14}")
    for m in methods:
        r = res["methods"][m.name]
        print(f"  {METHOD_LABELS[m.name]:<16}{r['init_s']:>14.2f}{r['first_call_s']:>23.2f}"
              f"{r['chunk_median_s']:>23.3f}{r['env_steps_per_s']:>13.0f}"
              f"{r['steady_ratio_vs_sac_continued']:>13.3f}x")
    if "steady_ratio_utility_vs_sac_continued" in res:
        print(f"  steady ratio UTILITY / SAC continued: "
              f"{res['steady_ratio_utility_vs_sac_continued']:.3f} (bar <= 1.5)")
    print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
