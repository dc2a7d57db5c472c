"""Baseline SAC learning curves (the non-optimal agent UTILITY improves), N vmapped seeds.

For each setting (delayed reward, delay=20; dense, delay=0) on a task with T=100, trains SAC as
one compiled program (``jax.vmap(SAC.train)`` over seeds) and records the deterministic
ground-truth evaluation return after every chunk. Writes ``<out>/sac_<task>_<setting>.json`` and a
PNG of the curves; settings whose JSON already exists are skipped (resumable across calls), and
their plateau statistics are printed, so running it on a results folder re-plots and summarises.

    python experiments/baseline_curves.py --task ant --seeds 5 --env-steps 2000000 --out results/baseline
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from utility_jax.report.stats import mean_std


def tail_stats(eval_return, env_steps, frac: float = 0.25) -> dict:
    """Plateau statistics of a ``[seed][chunk]`` curve over its last ``frac`` of chunks.

    ``tail_mean``/``tail_std``: the mean over seeds of each seed's tail-average return, and the
    sample std (ddof = 1) across seeds. ``tail_slope_per_1m``: least-squares slope of the
    seed-mean curve over the tail, in return per million env steps; near zero on a plateau.
    """
    y = np.asarray(eval_return, dtype=float)
    x = np.asarray(env_steps, dtype=float)
    if y.shape[1] < 2:
        raise ValueError(f"need at least 2 chunks for tail statistics, got {y.shape[1]}")
    k = min(max(2, int(round(frac * y.shape[1]))), y.shape[1])
    tail_mean, tail_std = mean_std(y[:, -k:].mean(axis=1))  # over seeds of per-seed tail means
    slope = np.polyfit(x[-k:], y.mean(axis=0)[-k:], 1)[0]
    return {"tail_chunks": k, "tail_from_env_steps": int(x[-k]), "tail_mean": tail_mean,
            "tail_std": tail_std, "tail_slope_per_1m": float(slope * 1e6)}


def run_setting(task, delay, seeds, env_steps, preset, out: Path) -> dict:
    from utility_jax.agents.sac import SACHParams
    from utility_jax.agents.train import SAC, sweep_hparams
    from utility_jax.envs import make_env
    from utility_jax.presets import AGENT_PRESETS
    from utility_jax.report.metrics import git_commit

    base = AGENT_PRESETS[preset]
    per_chunk = base.steps_per_env_chunk
    n_chunks = max(1, round((env_steps - base.learning_starts) / per_chunk))
    cfg = dataclasses.replace(base, total_env_steps=base.learning_starts + n_chunks * per_chunk)
    env = make_env(task, delay=delay, episode_length=100)
    sac = SAC(cfg, env)
    keys = jnp.stack([jax.random.PRNGKey(i) for i in range(seeds)])
    hps = sweep_hparams(SACHParams(), seeds)
    init = jax.jit(jax.vmap(sac.init))
    chunk = jax.jit(jax.vmap(sac.chunk), donate_argnums=(0,))
    ts = jax.block_until_ready(init(keys, hps))
    t = time.perf_counter()
    compiled = chunk.lower(ts, hps, None).compile()
    t_compile = time.perf_counter() - t
    name = f"sac_{task}_{'dense' if delay == 0 else f'delay{delay}'}"
    out.mkdir(parents=True, exist_ok=True)
    hist: list[dict] = []
    t = time.perf_counter()
    res: dict = {}
    for i in range(cfg.num_chunks):  # one jitted, vmapped chunk per host iteration
        ts, mi = compiled(ts, hps, None)
        hist.append(jax.device_get(mi))
        wall = time.perf_counter() - t
        m = {k: np.stack([h[k] for h in hist], axis=1) for k in hist[0]}  # [seed][chunk]
        final = m["eval_return"][:, -1]
        res = {
            "task": task, "delay": delay, "episode_length": 100, "seeds": list(range(seeds)),
            "config": dataclasses.asdict(cfg), "preset": preset, "commit": git_commit(),
            "device": jax.devices()[0].device_kind, "jax": jax.__version__,
            "compile_s": t_compile, "wall_s": wall, "chunks_done": i + 1,
            "complete": i + 1 == cfg.num_chunks,
            "env_steps_per_s_total": seeds * (i + 1) * per_chunk / wall,
            "env_steps": m["env_steps"][0].tolist(),
            "eval_return": m["eval_return"].tolist(),          # [seed][chunk]
            "train_return": m["train_return"].tolist(),
            "alpha": m["alpha"].tolist(),
            "eval_length": m["eval_length"].tolist(),         # [seed][chunk] mean episode length
            "final_eval_mean": float(final.mean()),
            "final_eval_std": float(final.std(ddof=1)) if seeds > 1 else 0.0,  # sample std
            "final_eval_length_mean": float(m["eval_length"][:, -1].mean()),
            "best_eval_mean": float(m["eval_return"].mean(0).max()),
        }
        if i >= 1:
            res.update(tail_stats(m["eval_return"], m["env_steps"][0]))
        (out / f"{name}.partial.json").write_text(json.dumps(res, indent=1))
        print(f"[{name}] chunk {i + 1}/{cfg.num_chunks} env steps {res['env_steps'][-1]} "
              f"eval {final.mean():.1f} ± {res['final_eval_std']:.1f}, episode length "
              f"{res['final_eval_length_mean']:.0f} ({wall:.0f}s)", flush=True)
    (out / f"{name}.partial.json").unlink(missing_ok=True)
    (out / f"{name}.json").write_text(json.dumps(res, indent=1))
    return res


def summary(res: dict) -> str:
    """One line: the final return and, with two chunks or more, the plateau statistics."""
    line = f"final {res['final_eval_mean']:.1f} ± {res['final_eval_std']:.1f}"
    if len(res["env_steps"]) < 2:
        return line
    t = tail_stats(res["eval_return"], res["env_steps"])
    return (f"{line}, last {t['tail_chunks']} chunks {t['tail_mean']:.1f} ± {t['tail_std']:.1f}"
            f" (slope {t['tail_slope_per_1m']:.1f} per 1M steps)")


def curve_files(out: Path, task: str) -> list[Path]:
    """The curve JSON files to plot: each setting's complete ``.json``, or, where a call was cut
    short and left only its ``.partial.json`` (written after every chunk), that partial curve."""
    done = sorted(out.glob(f"sac_{task}_*.json"))
    complete = {f.name for f in done if not f.name.endswith(".partial.json")}
    return [f for f in done if not f.name.endswith(".partial.json")
            or f.name.replace(".partial.json", ".json") not in complete]


def plot(out: Path, task: str):
    """Draw every curve of ``curve_files`` (mean ± sample std over seeds) into one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for f in curve_files(out, task):
        r = json.loads(f.read_text())
        x = np.asarray(r["env_steps"])
        y = np.asarray(r["eval_return"])
        label = "dense" if r["delay"] == 0 else f"delayed ({r['delay']})"
        if not r.get("complete", True):
            label += f", cut at {r['chunks_done']} chunks"
        sd = y.std(0, ddof=1) if y.shape[0] > 1 else np.zeros(y.shape[1])  # as in the JSON
        ax.plot(x, y.mean(0), label=f"{label}, {len(r['seeds'])} seeds")
        ax.fill_between(x, y.mean(0) - sd, y.mean(0) + sd, alpha=0.25)
    ax.set_xlabel("env steps")
    ax.set_ylabel("ground-truth return (T=100, deterministic eval)")
    ax.set_title(f"SAC on {task} (MJX), mean ± sample std over seeds")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"sac_{task}_curves.png", dpi=120)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--task", default="ant")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--env-steps", type=int, default=2_000_000, help="per seed")
    p.add_argument("--preset", default="gpu")
    p.add_argument("--settings", nargs="+", type=int, default=[20, 0], help="delays; 0 = dense")
    p.add_argument("--out", type=Path, default=Path("results/baseline"))
    a = p.parse_args()
    for delay in a.settings:
        name = f"sac_{a.task}_{'dense' if delay == 0 else f'delay{delay}'}.json"
        if (a.out / name).exists():  # done: report its plateau statistics, then re-plot below
            print(f"skip {name} (exists): {summary(json.loads((a.out / name).read_text()))}")
            continue
        r = run_setting(a.task, delay, a.seeds, a.env_steps, a.preset, a.out)
        print(f"{name}: {summary(r)}, best mean "
              f"{r['best_eval_mean']:.1f}, compile {r['compile_s']:.0f}s, run {r['wall_s']:.0f}s, "
              f"{r['env_steps_per_s_total']:.0f} env steps/s total", flush=True)
    try:
        plot(a.out, a.task)
    except ImportError as e:  # e.g. no matplotlib on the GPU machine: plot later
        print(f"no plot: {e}")


if __name__ == "__main__":
    main()
