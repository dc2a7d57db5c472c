"""Multi-device scaling of a sharded SAC seed sweep (one host).

For every seed count S (``--seeds``, default 8 16 32) and device count N in {1, 2, 4, 8} that JAX
sees locally (and that divides S), the jitted, vmapped SAC chunk is sharded over N devices
(``utility_jax.sharding.sweep_jit``: S / N seeds per device) and timed: compile excluded (timed
separately), one warm-up call, then the median of ``--repeats`` calls. Reports total env steps/s
(S * steps_per_chunk * num_envs / chunk time) and the scaling efficiency at equal seeds,
throughput(N) / (N * throughput(1)). Prints a markdown table and writes JSON (``--out``), rewritten
after every measurement so a run cut short keeps what it measured.

    python benchmarks/scaling.py                                   # delayed ant T=100, gpu preset
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \
        python benchmarks/scaling.py --tiny --out /tmp/scaling.json   # CPU smoke test

Forced CPU host devices share the same cores, so a CPU smoke test says nothing about scaling.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import jax
import numpy as np


def _peak_mem(devices) -> list[int | None]:
    out = []
    for d in devices:
        try:
            out.append(int(d.memory_stats().get("peak_bytes_in_use")))
        except Exception:
            out.append(None)
    return out


def measure(sac, seeds: int, devices: int, repeats: int) -> dict:
    """Time one sharded chunk of a `seeds`-seed sweep over `devices` devices (fresh state)."""
    from utility_jax.agents.runner import seed_keys
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import sweep_hparams
    from utility_jax.sharding import devices_of, seed_mesh, shard_seeds, sweep_jit

    mesh = seed_mesh(devices, seeds=seeds)
    hps = shard_seeds(sweep_hparams(SACHParams(), seeds), mesh)
    t = time.perf_counter()
    ts = jax.block_until_ready(sweep_jit(sac.init, mesh)(seed_keys(0, seeds), hps))
    init_s = time.perf_counter() - t
    chunk = sweep_jit(sac.chunk, mesh, donate_argnums=(0,))
    t = time.perf_counter()
    compiled = chunk.jitted.lower(ts, hps, None).compile()
    compile_s = time.perf_counter() - t
    ts, _ = jax.block_until_ready(compiled(ts, hps, None))  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        ts, m = jax.block_until_ready(compiled(ts, hps, None))
        times.append(time.perf_counter() - t)
    dt = float(np.median(times))
    cfg = sac.cfg
    res = {"seeds": seeds, "devices": devices, "chunk_s": dt, "chunk_s_all": times,
           "compile_s": compile_s, "init_s": init_s,
           "env_steps_per_s": seeds * cfg.steps_per_chunk * cfg.num_envs / dt,
           "grad_updates_per_s": seeds * cfg.steps_per_chunk * cfg.grad_updates_per_step / dt,
           "state_devices": devices_of(ts), "peak_mem_bytes": _peak_mem(mesh.devices.flat),
           "eval_return_mean": float(np.mean(jax.device_get(m["eval_return"])))}
    del ts
    return res


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--delay", type=int, default=20)
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--preset", default="gpu", help="agent preset (see utility_jax.presets)")
    p.add_argument("--tiny", action="store_true",
                   help="CPU smoke test: point_mass, tiny preset, T=10 (overrides --task/--preset)")
    p.add_argument("--seeds", type=int, nargs="+", default=[8, 16, 32])
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8],
                   help="device counts to try (those above jax.local_device_count() are skipped)")
    p.add_argument("--steps-per-chunk", type=int, default=None,
                   help="override the preset's train steps per chunk (shorter timed calls)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("results/bench/scaling.json"))
    a = p.parse_args()
    if a.tiny:
        a.task, a.preset, a.delay, a.episode_length = "point_mass", "tiny", 5, 10

    from utility_jax.agents.train import SAC
    from utility_jax.envs import make_env
    from utility_jax.presets import AGENT_PRESETS

    cfg = AGENT_PRESETS[a.preset]
    if a.steps_per_chunk is not None:
        cfg = dataclasses.replace(cfg, steps_per_chunk=a.steps_per_chunk,
                                  total_env_steps=cfg.learning_starts + a.steps_per_chunk * cfg.num_envs)
    sac = SAC(cfg.validate(), make_env(a.task, delay=a.delay, episode_length=a.episode_length))
    local = jax.local_device_count()
    counts = sorted(n for n in set(a.devices) if n <= local)
    res = {"task": a.task, "delay": a.delay, "episode_length": a.episode_length, "preset": a.preset,
           "sac_config": dataclasses.asdict(cfg), "config": vars(a) | {"out": str(a.out)},
           "local_devices": local, "device_counts": counts,
           "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
           "jax": jax.__version__, "python": platform.python_version(), "runs": []}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    def write():
        res["bench_wall_s"] = time.perf_counter() - t0
        a.out.write_text(json.dumps(res, indent=1))

    for s in a.seeds:
        for n in counts:
            if s % n:
                print(f"[scaling] skip {s} seeds on {n} devices (not divisible)", flush=True)
                continue
            try:
                r = measure(sac, s, n, a.repeats)
            except Exception as e:  # e.g. out of memory: record it, keep the rest
                r = {"seeds": s, "devices": n, "error": f"{type(e).__name__}: {str(e)[:500]}"}
            base = next((b for b in res["runs"] if b["seeds"] == s and b["devices"] == 1
                         and "error" not in b), None)
            if base is not None and "error" not in r:
                r["speedup_vs_1"] = r["env_steps_per_s"] / base["env_steps_per_s"]
                r["efficiency"] = r["speedup_vs_1"] / n
            res["runs"].append(r)
            write()
            print(f"[scaling] {s} seeds x {n} devices: "
                  + (r["error"] if "error" in r else f"{r['env_steps_per_s']:.0f} env steps/s, "
                     f"chunk {r['chunk_s']:.3f}s, compile {r['compile_s']:.1f}s"), flush=True)

    print(f"\n{res['device']} x {local} ({res['backend']}), {a.task} T={a.episode_length} "
          f"delay={a.delay}, preset {a.preset}: {cfg.num_envs} envs x {cfg.steps_per_chunk} steps "
          f"x G={cfg.grad_updates_per_step} per seed and chunk\n")
    print("| seeds | devices | seeds/device | chunk (s) | env steps/s | grad updates/s | speedup "
          "| efficiency |\n|---|---|---|---|---|---|---|---|")
    for r in res["runs"]:
        if "error" in r:
            print(f"| {r['seeds']} | {r['devices']} | | error: {r['error'][:60]} | | | | |")
            continue
        sp, ef = r.get("speedup_vs_1"), r.get("efficiency")
        print(f"| {r['seeds']} | {r['devices']} | {r['seeds'] // r['devices']} | {r['chunk_s']:.3f} "
              f"| {r['env_steps_per_s']:.0f} | {r['grad_updates_per_s']:.0f} "
              f"| {'n/a' if sp is None else f'{sp:.2f}x'} | {'n/a' if ef is None else f'{ef:.2f}'} |")
    write()
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
