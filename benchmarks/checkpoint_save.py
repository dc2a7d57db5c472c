"""Checkpoint save time of a replay buffer against how full it is (Table 10's steady ratio).

Every chunk of a stage ends with an orbax checkpoint of its whole state, replay buffer included
(``utility_jax.checkpoint.save_checkpoint``). Orbax compresses what it writes, so a buffer that is
mostly still zeros saves much faster than a full one of the same shape. SAC continued starts from
the agent's full buffer; the UTILITY variants start with an empty one and fill about a fifth of it
within the gpu preset's budget (215,040 of 1,000,000 rows). This measures the save time of
buffers of the gpu preset's shape (``--seeds`` x ``--capacity`` rows of ``Transition``s of the
task's observation and action sizes) filled to each fraction, with random rows, as the ratio to
the full buffer's (median of ``--repeats`` saves; the first save, which warms orbax up, is
dropped).

    python benchmarks/checkpoint_save.py --out results/bench/checkpoint_save_cpu.json
    python benchmarks/checkpoint_save.py --capacity 20000 --repeats 2 --out /tmp/ckpt.json

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def filled_buffer(seeds: int, capacity: int, obs: int, act: int, fraction: float,
                  rng: np.random.Generator):
    """A ``seeds``-stacked buffer of ``Transition`` rows whose first ``fraction`` is random data
    and the rest zeros (the layout ``buffer_init`` + ``buffer_insert`` leave)."""
    from utility_jax.agents.replay import ReplayBuffer, Transition

    n = int(round(fraction * capacity))

    def field(width: int):
        x = np.zeros((seeds, capacity, width) if width else (seeds, capacity), np.float32)
        x[:, :n] = rng.standard_normal(x[:, :n].shape, dtype=np.float32)
        return jnp.asarray(x)

    data = Transition(obs=field(obs), action=field(act), reward=field(0), next_obs=field(obs),
                      discount=field(0))
    return ReplayBuffer(data, jnp.full((seeds,), n % capacity, jnp.int32),
                        jnp.full((seeds,), n, jnp.int32))


def time_saves(state, repeats: int) -> tuple[float, int]:
    """Median wall time of ``repeats`` saves of ``state`` (after one warm-up save) and the bytes
    one checkpoint takes on disk."""
    from utility_jax.checkpoint import save_checkpoint

    root = Path(tempfile.mkdtemp(prefix="ckpt_bench_"))
    try:
        times, path = [], None
        for i in range(repeats + 1):
            t = time.perf_counter()
            path = save_checkpoint(root, i, state, {"bench": True}, keep=1)
            if i:
                times.append(time.perf_counter() - t)
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        return float(np.median(times)), int(size)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main(argv: list[str] | None = None) -> dict:
    """CLI entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ant", help="whose observation and action sizes to use")
    p.add_argument("--seeds", type=int, default=3, help="vmapped seeds stacked in the state")
    p.add_argument("--capacity", type=int, default=1_000_000, help="buffer rows per seed")
    p.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.05, 0.215, 0.5, 1.0],
                   help="fill fractions to time (1.0 is the reference)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("results/bench/checkpoint_save.json"))
    a = p.parse_args(argv)
    if 1.0 not in a.fractions:
        raise SystemExit("--fractions must include 1.0, the full buffer the ratios refer to")
    from utility_jax.envs import make_env

    env = make_env(a.task)
    obs, act = int(env.observation_size), int(env.action_size)
    rng = np.random.default_rng(0)
    rows = []
    for f in a.fractions:
        state = filled_buffer(a.seeds, a.capacity, obs, act, f, rng)
        s, size = time_saves(state, a.repeats)
        rows.append({"fraction": f, "save_s": s, "disk_mb": size / 1e6,
                     "memory_mb": sum(x.nbytes for x in jax.tree_util.tree_leaves(state)) / 1e6})
        del state
    full = next(r for r in rows if r["fraction"] == 1.0)
    for r in rows:
        r["ratio_to_full"] = r["save_s"] / full["save_s"]
    res = {"task": a.task, "obs_size": obs, "action_size": act, "seeds": a.seeds,
           "capacity": a.capacity, "repeats": a.repeats, "rows": rows,
           "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "host": platform.node(), "jax": jax.__version__}
    print(f"checkpoint save of a {a.seeds} x {a.capacity:,}-row buffer ({a.task}: obs {obs}, "
          f"action {act}; {full['memory_mb']:.0f} MB in memory), {res['backend']}")
    print("| filled | save (s, median) | / full | on disk (MB) |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['fraction']:.1%} | {r['save_s']:.3f} | {r['ratio_to_full']:.2f}x | "
              f"{r['disk_mb']:.1f} |")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
