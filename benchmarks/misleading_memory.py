"""Device memory of the misleading level at T = 1000's sizes, by how many pairs are scored at
once (``MisleadingConfig.pair_batch``, session 67).

The misleading level scores every demonstrated pair's candidate actions (the action, 16 pi_hat
samples, 64 uniform, then 4 refined by gradient ascent) with Q_omega, an ensemble of MLPs. At
T = 1000 ten demonstrations are 10,000 pairs a seed, and all of them at once for 5 seeds asked
an H100 for a 38.68 GiB buffer (session 67's device call, out of memory). This builds the
stage's program shape for shape (``misleading_level`` vmapped over the seeds, Q_omega of the
gpu preset: 2 x 256 units, 5 members; hopper's 11 observations, 3 actions, 3 state features)
for each ``--pair-batches`` value and reports: the largest array of the lowered program (from
its StableHLO types, any backend), XLA's memory analysis of the compiled program (temporaries;
the dev CPU's XLA reports none, a GPU's does) and, with ``--run``, the median run time. The
reference row is ``pair_batch`` 0 (all pairs at once, the code before session 67); ratios are
against it, in the same run.

    python benchmarks/misleading_memory.py --out results/bench/misleading_memory_cpu.json
    python benchmarks/misleading_memory.py --run --out /tmp/m.json      # on a GPU

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.agents.networks import MLP
from utility_jax.explain.mc_q import QNet, QParams
from utility_jax.explain.misleading import MisleadingConfig, misleading_level
from utility_jax.report.metrics import write_json

DTYPE_BYTES = {"f32": 4, "i32": 4, "ui32": 4, "f16": 2, "bf16": 2, "i1": 1, "f64": 8, "i64": 8}


def largest_array_bytes(stablehlo: str) -> tuple[int, str]:
    """The largest ranked tensor type in a StableHLO text: (bytes, its type)."""
    best = (0, "")
    for dims, dt in re.findall(r"tensor<((?:\d+x)+)([a-z]+\d+)>", stablehlo):
        n = int(np.prod([int(d) for d in dims.rstrip("x").split("x")]))
        b = n * DTYPE_BYTES.get(dt, 4)
        if b > best[0]:
            best = (b, f"{dims}{dt}")
    return best


def build(pairs: int, seeds: int, obs_dim: int, act_dim: int, feat_dim: int,
          hidden: tuple[int, ...], members: int, pair_batch: int,
          actor_hidden: tuple[int, ...] = (256, 256)):
    """The jitted seeds-vmapped misleading level and its arguments (random, fixed keys)."""
    net = QNet(hidden, members)
    x_dim = obs_dim + act_dim + feat_dim
    keys = jax.random.split(jax.random.PRNGKey(0), members)
    member = jax.vmap(lambda k: net.module.init(k, jnp.zeros((1, x_dim))))(keys)
    q = QParams(member, jnp.zeros((members, x_dim)), jnp.ones((members, x_dim)),
                jnp.zeros(members), jnp.ones(members))
    q = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (seeds,) + x.shape), q)
    actor = MLP(actor_hidden, 2 * act_dim)
    a_params = actor.init(jax.random.PRNGKey(1), jnp.zeros((1, obs_dim)))
    a_params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (seeds,) + x.shape),
                                      a_params)

    def policy(p, o, k):
        mean, _ = jnp.split(actor.apply(p, o), 2, axis=-1)
        return jnp.tanh(mean + 0.3 * jax.random.normal(k, mean.shape))

    cfg = MisleadingConfig(pair_batch=pair_batch)
    ks = jax.random.split(jax.random.PRNGKey(2), 4)
    obs = jax.random.normal(ks[0], (seeds, pairs, obs_dim))
    act = jax.random.uniform(ks[1], (seeds, pairs, act_dim), minval=-1.0, maxval=1.0)
    feat = jax.random.uniform(ks[2], (seeds, pairs, feat_dim))
    key = jax.random.split(ks[3], seeds)
    fn = jax.jit(jax.vmap(lambda qp, o, a, f, k, pp: misleading_level(
        net.apply, qp, o, a, f, k, policy, pp, cfg).level))
    return fn, (q, obs, act, feat, key, a_params)


def main(argv: list[str] | None = None) -> dict:
    """Parse the options, measure each pair batch, print the table, write the JSON (returned)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=10_000, help="pairs a seed (m x T)")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--pair-batches", type=int, nargs="+", default=[0, 512, 1024, 2048])
    ap.add_argument("--obs-dim", type=int, default=11)
    ap.add_argument("--action-dim", type=int, default=3)
    ap.add_argument("--feat-dim", type=int, default=3)
    ap.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--actor-hidden", type=int, nargs="+", default=[256, 256],
                    help="pi_hat's widths (its 16 samples a pair are drawn before the batches)")
    ap.add_argument("--compile", action="store_true",
                    help="compile each program (XLA's memory analysis); implied by --run")
    ap.add_argument("--run", action="store_true", help="also run each program (median of 3)")
    ap.add_argument("--out", type=Path, default=Path("results/bench/misleading_memory.json"))
    a = ap.parse_args(argv)
    rows = []
    gib = 2.0**30
    for pb in a.pair_batches:
        fn, args = build(a.pairs, a.seeds, a.obs_dim, a.action_dim, a.feat_dim,
                         tuple(a.hidden), a.members, pb, tuple(a.actor_hidden))
        lowered = fn.lower(*args)
        big, big_type = largest_array_bytes(lowered.as_text())
        row = {"pair_batch": pb, "largest_array_gib": big / gib, "largest_array_type": big_type}
        if a.compile or a.run:
            t = time.perf_counter()
            exe = lowered.compile()
            row["compile_s"] = time.perf_counter() - t
            m = exe.memory_analysis()
            row["temp_gib"] = None if m is None else m.temp_size_in_bytes / gib
        if a.run:
            jax.block_until_ready(exe(*args))
            times = []
            for _ in range(3):
                t = time.perf_counter()
                jax.block_until_ready(exe(*args))
                times.append(time.perf_counter() - t)
            row["run_s"] = float(np.median(times))
        rows.append(row)
        print(json.dumps(row), flush=True)
    ref = next((r for r in rows if r["pair_batch"] == 0), None)
    print(f"\n{a.seeds} seeds x {a.pairs} pairs, Q_omega {a.hidden} x {a.members} members, "
          f"{jax.devices()[0].device_kind}")
    print("| pair_batch | largest array (GiB) | vs all at once | XLA temporaries (GiB) | run (s) |")
    print("|---|---|---|---|---|")
    for r in rows:
        ratio = (f"{r['largest_array_gib'] / ref['largest_array_gib']:.3f}x" if ref else "")
        temp = r.get("temp_gib")
        print(f"| {r['pair_batch']} | {r['largest_array_gib']:.2f} | {ratio} | "
              f"{'' if temp is None else f'{temp:.2f}'} | {r.get('run_s', '')} |")
    res = {"benchmark": "misleading_memory", "pairs": a.pairs, "seeds": a.seeds,
           "hidden": a.hidden, "members": a.members, "device": jax.devices()[0].device_kind,
           "backend": jax.default_backend(), "jax": jax.__version__, "host": platform.node(),
           "rows": rows}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(a.out, res)
    print(f"wrote {a.out}")
    return res


if __name__ == "__main__":
    main()
