"""Rollouts that stop once every episode has ended, against the full-length scan (session 65).

At T = 1000 hopper's episodes end after about 120 steps, yet a ``lax.scan`` over T steps every
env T times. Since session 65 the evaluation (``evaluate_policy``: every chunk of every stage),
ML-IRL's fresh pi_hat episodes (``collect_demos`` without snapshots: every ML-IRL iteration) and
the Monte-Carlo rollouts stop at the last episode's end (``utility_jax.envs.rollout``). This
times, in one process, the early-stopping evaluation and pi_hat-episode programs against their
full-length scans (the same code traced with ``SCAN_UP_TO`` raised to T: the loops before
session 65), vmapped over ``--seeds`` seeds of ``--episodes`` episodes each, for each policy of
``--policies``: ``zero`` (a = 0, hopper's 149-step episodes), ``random`` (uniform actions) and
``halfzero`` (a = 0 in half the episodes, uniform in the rest). Each figure is the median of
``--repeats`` runs after one compile-and-run; ``speedup`` is the scan's time over the early
stop's, both measured here, and ``compile_extra_s`` about what the early stop's compile costs
more (each first call less its median). At T <= ``utility_jax.envs.rollout.SCAN_UP_TO`` (200)
the code keeps the scan, and so it does on tasks whose episodes cannot end early
(``episodes_can_end`` False, in the JSON: halfcheetah, point_mass; since session 66); the
``stop`` rows there time the early stop it does not use.

    python benchmarks/rollout_early_stop.py --task hopper --episode-length 1000 \
        --out results/bench/rollout_early_stop_hopper_cpu.json
    python benchmarks/rollout_early_stop.py --task point_mass --episode-length 300 --seeds 2 \
        --episodes 4 --repeats 1 --out /tmp/r.json     # never ends early: the loop's own cost

Prints a table and writes JSON (after each row, so that a run cut short keeps its rows).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

POLICIES = ("zero", "random", "halfzero")
"""The policies timed (see the module docstring)."""


def make_policy(name: str, action_size: int):
    """``policy(obs[B, O], key) -> action[B, A]`` of one of ``POLICIES``."""
    def uniform(obs, k):
        return jax.random.uniform(k, obs.shape[:-1] + (action_size,), minval=-1.0, maxval=1.0)

    if name == "zero":
        return lambda obs, k: jnp.zeros(obs.shape[:-1] + (action_size,))
    if name == "random":
        return uniform
    if name == "halfzero":
        def half(obs, k):
            keep = (jnp.arange(obs.shape[0]) % 2 == 1)[:, None]
            return jnp.where(keep, uniform(obs, k), 0.0)
        return half
    raise SystemExit(f"unknown policy {name!r}; choose among {', '.join(POLICIES)}")


def evaluation(env, policy, key, episodes: int):
    """``evaluate_policy`` with a key per step: (return, mean length, check value)."""
    from utility_jax.agents.common import evaluate_policy

    k_reset, k_act = jax.random.split(key)
    ev = evaluate_policy(env, policy, k_reset, episodes, act_key=k_act)
    return ev["eval_return"], ev["eval_length"], ev["eval_length"]


def episodes_without_snapshots(env, policy, key, episodes: int):
    """ML-IRL's fresh episodes, ``collect_demos(..., keep_states=False)``: (mean return, mean
    length, the valid rows' observation sum as a check value)."""
    from utility_jax.explain.demos import collect_demos

    d = collect_demos(env, policy, key, episodes, keep_states=False)
    return d.returns().mean(), d.valid.sum(1).mean(), jnp.sum(d.obs * d.valid[..., None])


PROGRAMS = {"evaluation": evaluation, "pi_hat episodes": episodes_without_snapshots}
"""The programs timed, each traced twice: as the full scan and with the early stop."""


@contextlib.contextmanager
def loops(kind: str, length: int, env):
    """While tracing inside it, the code's rollout loops of ``length`` steps of ``env`` are
    ``"scan"`` (all steps, the code before session 65: ``rollout.SCAN_UP_TO`` raised to
    ``length``) or ``"stop"`` (the early stop, ``SCAN_UP_TO`` lowered below ``length``, and
    forced on a task whose episodes cannot end early, which the code runs as a scan since
    session 66: the row then times the loop's own cost)."""
    from utility_jax.envs import rollout

    old = rollout.SCAN_UP_TO
    rollout.SCAN_UP_TO = length if kind == "scan" else min(old, length - 1)
    can_end = env.episodes_can_end
    if kind == "stop":
        env.episodes_can_end = True  # the instance's value over TaskEnv's cached property
    try:
        yield
    finally:
        rollout.SCAN_UP_TO = old
        env.episodes_can_end = can_end


def time_program(fn, keys, repeats: int) -> tuple[float, float, tuple]:
    """(compile-and-first-run seconds, median seconds of ``repeats`` further runs, outputs)."""
    t = time.perf_counter()
    out = jax.block_until_ready(fn(keys))
    first = time.perf_counter() - t
    times = []
    for i in range(repeats):
        k = jax.vmap(lambda kk, i=i: jax.random.fold_in(kk, i + 1))(keys)
        t = time.perf_counter()
        jax.block_until_ready(fn(k))
        times.append(time.perf_counter() - t)
    return first, float(np.median(times)), jax.device_get(out)


def main(argv: list[str] | None = None) -> dict:
    """CLI entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="hopper")
    p.add_argument("--episode-length", type=int, default=1000, help="T")
    p.add_argument("--delay", type=int, default=20)
    p.add_argument("--seeds", type=int, default=5, help="vmapped seeds (the gpu cells' 5)")
    p.add_argument("--episodes", type=int, default=16,
                   help="episodes per seed (ML-IRL's policy_episodes, 16)")
    p.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("results/bench/rollout_early_stop.json"))
    a = p.parse_args(argv)
    if a.repeats < 1 or a.seeds < 1 or a.episodes < 1:
        raise SystemExit("--repeats, --seeds and --episodes must be >= 1")
    from utility_jax.envs import make_env, rollout

    env = make_env(a.task, delay=a.delay, episode_length=a.episode_length)
    keys = jax.random.split(jax.random.PRNGKey(0), a.seeds)
    rows: list[dict] = []
    res = {"task": a.task, "episode_length": a.episode_length, "delay": a.delay,
           "episodes_can_end": env.episodes_can_end,
           "scan_up_to": rollout.SCAN_UP_TO, "seeds": a.seeds, "episodes": a.episodes,
           "repeats": a.repeats, "rows": rows,
           "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "host": platform.node(), "jax": jax.__version__}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    for pol_name in a.policies:
        policy = make_policy(pol_name, int(env.action_size))
        for prog, f in PROGRAMS.items():
            row = {"policy": pol_name, "program": prog}
            for label in ("scan", "stop"):
                fn = jax.jit(jax.vmap(lambda k, f=f, p=policy: f(env, p, k, a.episodes)))
                with loops(label, a.episode_length, env):  # traced at the first call
                    first, med, out = time_program(fn, keys, a.repeats)
                row[f"{label}_first_s"], row[f"{label}_s"] = first, med
                row[f"{label}_return"] = float(np.mean(out[0]))
                row[f"{label}_check"] = float(np.sum(out[2]))
                row["mean_length"] = float(np.mean(out[1]))
            row["speedup"] = row["scan_s"] / row["stop_s"]
            # Compile time, about: the first call less a later one.
            row["compile_extra_s"] = ((row["stop_first_s"] - row["stop_s"])
                                      - (row["scan_first_s"] - row["scan_s"]))
            # The same episodes: the two must agree (up to float rounding).
            row["same_return"] = bool(np.isclose(row["scan_return"], row["stop_return"],
                                                 rtol=1e-4, atol=1e-3))
            rows.append(row)
            a.out.write_text(json.dumps(res, indent=1))  # each row as it ends: a cut run keeps it
            print(f"[rollout_early_stop] {pol_name} {prog}: scan {row['scan_s']:.3f} s, "
                  f"stop {row['stop_s']:.3f} s ({row['speedup']:.2f}x)", flush=True)
    print(f"\n{a.task}, T = {a.episode_length}, {a.seeds} seeds x {a.episodes} episodes, "
          f"{res['backend']} ({res['device']}); median of {a.repeats}")
    print("| policy | program | mean episode length | scan (s) | early stop (s) | speed-up | "
          "compile, early stop less scan (s) | same return |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['policy']} | {r['program']} | {r['mean_length']:.0f} | {r['scan_s']:.3f} | "
              f"{r['stop_s']:.3f} | {r['speedup']:.2f}x | {r['compile_extra_s']:+.1f} | "
              f"{r['same_return']} |")
    return res


if __name__ == "__main__":
    main()
