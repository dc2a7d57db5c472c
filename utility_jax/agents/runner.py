"""Host loop over jitted chunks: progress, metrics.jsonl, evaluation and whole-state checkpoints.

The loop runs ``S`` seeds at once: the train state carries a leading seed axis and the chunk
function is ``jax.vmap(SAC.chunk)`` compiled once (donating the state). Between chunks it writes one
metrics line per seed and, every ``checkpoint_every`` chunks, an orbax checkpoint of the whole
state (networks, targets, temperature, optimiser states, buffer, env states, keys). A run that was
stopped resumes from its newest checkpoint and continues bit-identically. With a ``mesh``
(``utility_jax.sharding.seed_mesh``) the seed axis of the state, hparams and context is sharded
over the mesh's devices; without one everything lives on the default device, as before.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

from utility_jax.agents.sac import SACHParams
from utility_jax.agents.train import SAC, TrainState, sweep_hparams
from utility_jax.aot import AheadOfTime
from utility_jax.checkpoint import latest_checkpoint, read_meta, restore_checkpoint, save_checkpoint
from utility_jax.report.metrics import append_jsonl, truncate_jsonl


def seed_keys(seed: int, n: int) -> jax.Array:
    """The n per-seed root keys of a sweep starting at `seed` (seed i uses PRNGKey(seed + i))."""
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(n)])


def compile_sweep(sac: SAC, mesh=None):
    """Jitted (init, chunk) of SAC over a leading seed axis; chunk donates its state argument.

    With a `mesh` both are ``sweep_jit``-ed: the seed axis is sharded over the mesh's devices.
    """
    if mesh is not None:
        from utility_jax.sharding import sweep_jit

        return sweep_jit(sac.init, mesh), sweep_jit(sac.chunk, mesh, donate_argnums=(0,))
    init = jax.jit(jax.vmap(sac.init))
    chunk = jax.jit(jax.vmap(sac.chunk), donate_argnums=(0,))
    return init, chunk


def run_sac(
    sac: SAC,
    out_dir: Path,
    *,
    seed: int = 0,
    seeds: int = 1,
    hp: SACHParams = SACHParams(),
    reward_params: Any = None,
    checkpoint_every: int = 1,
    stop_after_chunks: int | None = None,
    progress: bool = True,
    desc: str = "sac",
    mesh=None,
) -> tuple[TrainState, list[dict], dict]:
    """Train `seeds` vmapped SAC runs, resuming from out_dir/checkpoints when one exists.

    Returns (batched final state, metric records of this call, timing info). With
    `stop_after_chunks` the loop stops (after checkpointing) once that many chunks are done in
    total, which simulates an interruption. With a `mesh` the seeds are sharded over its devices.
    """
    rps = None if reward_params is None else jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x, (seeds,) + jnp.shape(x)), reward_params)
    init, chunk = compile_sweep(sac, mesh)
    return run_chunks(lambda k, h, c: init(k, h), chunk, sac.cfg.num_chunks, out_dir, seed=seed,
                      seeds=seeds, hps=sweep_hparams(hp, seeds), context=rps,
                      checkpoint_every=checkpoint_every, stop_after_chunks=stop_after_chunks,
                      progress=progress, desc=desc, mesh=mesh)


def run_chunks(
    init,
    chunk,
    num_chunks: int,
    out_dir: Path,
    *,
    seed: int,
    seeds: int,
    hps: Any,
    context: Any = None,
    checkpoint_every: int = 1,
    stop_after_chunks: int | None = None,
    progress: bool = True,
    desc: str = "stage",
    mesh=None,
):
    """Generic resumable host loop over jitted, seed-batched chunks.

    `init(keys[S], hps, context) -> state` and `chunk(state, hps, context) -> (state, metrics)`
    are already vmapped over seeds and jitted (chunk donating its state); `metrics` is a dict of
    [S] arrays and must hold `eval_return` and `env_steps`. Writes out_dir/metrics.jsonl (one
    line per chunk and seed) and out_dir/checkpoints; resumes from the newest checkpoint.
    With a `mesh`, the state, hps and context are placed with their seed axis sharded over its
    devices (context leaves without a leading seed axis replicated); jit `chunk` with
    ``utility_jax.sharding.sweep_jit`` so its outputs keep that sharding.
    """
    out_dir = Path(out_dir)
    ckpt_dir = out_dir / "checkpoints"
    metrics_path = out_dir / "metrics.jsonl"
    keys = seed_keys(seed, seeds)
    if mesh is not None:
        from utility_jax.sharding import check_seeds, shard_seeds

        check_seeds(seeds, mesh)
        hps, context = shard_seeds(hps, mesh), shard_seeds(context, mesh, seeds=seeds)

    t0 = time.perf_counter()
    last = num_chunks if stop_after_chunks is None else min(num_chunks, stop_after_chunks)
    # Ahead of time (utility_jax.aot): the chunk is traced on the state's shapes and compiles in
    # a thread while init compiles and runs (init's warm-up rollouts are an env-step program of
    # their own); the same executables jit would build, so the same results. On an error or an
    # interruption the compiles not yet started are dropped.
    aot = AheadOfTime(2) if mesh is None and hasattr(chunk, "trace") else None
    with aot if aot is not None else contextlib.nullcontext():
        latest = latest_checkpoint(ckpt_dir)
        if latest is not None:
            meta = read_meta(latest)
            if meta.get("seeds") != seeds or meta.get("seed") != seed:
                from utility_jax.errors import CheckpointError
                raise CheckpointError(
                    f"checkpoint {latest} was written with seed={meta.get('seed')} seeds="
                    f"{meta.get('seeds')}, not seed={seed} seeds={seeds}: resume with the same "
                    "seeds")
            from utility_jax.sharding import placed_like

            # Placed templates let orbax restore a checkpoint saved on another number of devices.
            template = placed_like(jax.eval_shape(init, keys, hps, context), mesh)
            done = int(meta["chunks_done"])
            if aot is not None and done < last:
                chunk = aot.submit(chunk, template, hps, context, name=f"{desc} chunk")
            ts = restore_checkpoint(latest, template)
            truncate_jsonl(metrics_path, lambda r: r.get("chunk", 0) < done)
        else:
            if aot is not None:
                if hasattr(init, "trace"):
                    init = aot.submit(init, keys, hps, context, name=f"{desc} init")
                    shapes = init.out_info
                else:
                    shapes = jax.eval_shape(init, keys, hps, context)
                chunk = aot.submit(chunk, shapes, hps, context, name=f"{desc} chunk")
            ts = init(keys, hps, context)
            done = 0
            metrics_path.unlink(missing_ok=True)
        # Commit fresh and restored states alike to the device, so the chunk compiles once for
        # both.
        ts = jax.block_until_ready(jax.device_put(ts, jax.devices()[0]) if mesh is None
                                   else shard_seeds(ts, mesh))
        t_init = time.perf_counter() - t0

        records: list[dict] = []
        t_first, t_save = None, 0.0
        t_loop = time.perf_counter()
        bar = tqdm(range(done, last), total=num_chunks, initial=done, desc=desc, disable=not progress,
                   dynamic_ncols=True)
        for c in bar:
            tc = time.perf_counter()
            ts, m = chunk(ts, hps, context)
            m = jax.device_get(m)
            if t_first is None:
                t_first = time.perf_counter() - tc
            recs = [{"chunk": c, "seed": seed + i, **{k: float(v[i]) for k, v in m.items()}}
                    for i in range(seeds)]
            append_jsonl(metrics_path, recs)
            records.extend(recs)
            ev = [r["eval_return"] for r in recs]
            bar.set_postfix(env_steps=int(recs[0]["env_steps"]),
                            eval_return=f"{sum(ev) / len(ev):.1f}")
            if (c + 1) % checkpoint_every == 0 or c + 1 == last:
                ts_save = time.perf_counter()
                save_checkpoint(ckpt_dir, c + 1, ts, {"chunks_done": c + 1, "seed": seed,
                                                       "seeds": seeds})
                t_save += time.perf_counter() - ts_save
        bar.close()
    # loop_s: every chunk of this process with its metrics and checkpoint saves (save_s of it).
    timing = {"init_s": t_init, "first_chunk_s": t_first,
              "loop_s": time.perf_counter() - t_loop, "chunks_run": last - done,
              "save_s": t_save}
    if aot is not None:
        timing["aot_fallbacks"] = aot.fallbacks
    return ts, records, timing
