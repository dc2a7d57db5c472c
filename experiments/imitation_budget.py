"""Is pi_hat as good as SAC gets with ML-IRL's budget? pi_hat against the agent's own curve.

ML-IRL's policy step is an inner SAC that runs on through its iterations (gpu preset: 64 envs,
4 updates per vector step, 6,400 warm-up steps, then 3,200 env steps per iteration for 40
iterations: 134,400 env steps and 8,000 updates in all). The agent's SAC (256 envs, 8 updates per
vector step) was evaluated after every chunk on the same task, so its curve says what SAC reaches
with the ground-truth reward after as many env steps, or as many gradient updates, as ML-IRL's
inner SAC had with its learned reward. Where pi_hat ends near that point of the curve and far
below the agent's final return, the imitation is limited by its RL budget, not by r_hat.

Reads the run folders that ``experiments/paper_tables.py`` kept (a device call's ``runs.tgz``,
or its unpacked folder): per run (folders without ``+``, which are the cell's own), its
config.json, agent/metrics.jsonl and each seed's explain/seed<i>/explanation.json and
irl_metrics.jsonl.

    python experiments/imitation_budget.py results/gpu_h100_s43/runs.tgz \\
        results/gpu_h200_s44/runs.tgz results/gpu_h200_s45/runs.tgz \\
        --records results/paper results/theta_lr results/critic_warmup \\
        --out results/imitation_budget

writes ``imitation_budget.json``, ``imitation_budget.md`` and ``imitation_budget.png`` (one
panel per run: the agent's curve, pi_hat at ML-IRL's budget, the finals) under ``--out``. A
run without the agent's curve or the explanations is named in the JSON's ``skipped``.

Per seed it also says whether ML-IRL's pi_hat fell (`falls`: its stochastic return dropped below
a quarter of its best so far, as when the walker's episodes end at once) and the level of the
r_hat that pi_hat's learner trained on (``train_reward``: the mean r_hat per step of its SAC
batches, drawn from its replay buffer) at iteration 40 and at the end: the per-step objective
leaves that level free, and where it is well below zero living costs pi_hat reward
(docs/explain.md, "Terminations").
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling scripts, when imported
from archive import resolve  # noqa: E402
from shaping_drift import unpack_runs  # noqa: E402

READ = ("config.json", "metrics.jsonl", "explanation.json", "irl_metrics.jsonl", "paper_run_id")
"""The files read from an archive (the run folders also hold links and checkpoints)."""


def agent_updates(env_steps: float, num_envs: int, updates_per_step: int,
                  learning_starts: int) -> float:
    """Gradient updates that a SAC of this config has made after ``env_steps`` env steps (every
    vector step after the warm-up is followed by ``updates_per_step`` updates)."""
    return max(env_steps - learning_starts, 0.0) / num_envs * updates_per_step


def env_steps_for_updates(updates: float, num_envs: int, updates_per_step: int,
                          learning_starts: int) -> float:
    """The inverse of `agent_updates`: env steps after which a SAC has made ``updates``."""
    return learning_starts + updates * num_envs / updates_per_step


FALL_FRACTION = 0.25
"""A stochastic return below this fraction of the best so far is a fall, once that best is
positive, at least half of the curve's maximum, and above the first iteration's return by more
than that return's size (so the noise of the first iterations, before pi_hat has learned
anything, is not one, nor a learner that never climbed above its first return)."""


def falls(returns: np.ndarray) -> tuple[int | None, bool]:
    """(the 1-based ML-IRL iteration of the first fall, None if none; whether the last return is
    back to at least 1 - `FALL_FRACTION` of the best before that fall)."""
    returns = np.asarray(returns, dtype=float)
    top, best = float(returns.max(initial=0.0)), -np.inf
    first = float(returns[0]) if returns.size else 0.0
    for i, x in enumerate(returns):
        climbed = best - first > abs(first)
        if best > 0 and best >= 0.5 * top and climbed and x < FALL_FRACTION * best:
            return i + 1, bool(returns[-1] >= (1 - FALL_FRACTION) * best)
        best = max(best, x)
    return None, False


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def agent_curves(path: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """seed -> (env steps, evaluation return) of the agent's chunks (agent/metrics.jsonl)."""
    per: dict[int, list[tuple[float, float]]] = {}
    for r in _jsonl(path):
        if "eval_return" in r:
            per.setdefault(int(r["seed"]), []).append((float(r["env_steps"]),
                                                       float(r["eval_return"])))
    return {s: tuple(np.array(v).T[i] for i in range(2))
            for s, v in ((s, sorted(v)) for s, v in per.items())}


def run_records(records_dirs: list[Path], run_id: str | None) -> dict[str, dict]:
    """method -> the paper_tables record of run ``run_id`` (its latest) in ``records_dirs``."""
    from utility_jax.portable import run_records as records_of

    if run_id is None:
        return {}
    return {m: r for d in records_dirs for r in records_of(d, run_id) for m in r["methods"]}


def run_row(run_dir: Path, records_dirs: list[Path] = ()) -> dict:
    """One run's numbers: per seed, pi_hat's deterministic return (explanation stage), the
    inner SAC's last stochastic return and its slope over the last 10 ML-IRL iterations, and
    the agent's evaluation return interpolated at ML-IRL's env steps and at its updates, and at
    the end. With the run's paper_tables records in ``records_dirs``: also the agent's curve at
    ML-IRL's env steps plus the improvement stage's, and the final returns of constraint only
    (from pi_hat, reward r) and SAC continued (from the agent). Raises FileNotFoundError when a
    part is missing."""
    cfg = json.loads((run_dir / "config.json").read_text())
    id_file = run_dir / "paper_run_id"
    run_id = id_file.read_text().strip() if id_file.is_file() else None
    recs = run_records(list(records_dirs), run_id)
    a = cfg["agent"]
    curves = agent_curves(run_dir / "agent" / "metrics.jsonl")
    seeds = []
    for seed in sorted(curves):
        d = run_dir / "explain" / f"seed{seed}"
        ex = json.loads((d / "explanation.json").read_text())
        irl = _jsonl(d / "irl_metrics.jsonl")
        s = ex["config"]["explain"]["irl"]["sac"]
        irl_steps = float(ex["metrics"]["irl_env_steps"])
        irl_updates = agent_updates(irl_steps, s["num_envs"], s["grad_updates_per_step"],
                                    s["learning_starts"])
        at_updates = env_steps_for_updates(irl_updates, a["num_envs"],
                                           a["grad_updates_per_step"], a["learning_starts"])
        steps, ret = curves[seed]
        stoch = np.array([r["pi_hat_return_stochastic"] for r in irl])
        tail = stoch[-10:]
        fell, recovered = falls(stoch)
        level = [r["train_reward"] for r in irl if "train_reward" in r]
        seeds.append({
            "irl_fell_at": fell, "irl_recovered": recovered,
            "r_hat_level_it40": float(level[min(39, len(level) - 1)]) if level else None,
            "r_hat_level_last": float(level[-1]) if level else None,
            "seed": seed, "pi_hat": float(ex["metrics"]["pi_hat_return"]),
            "irl_stochastic_final": float(stoch[-1]),
            "irl_tail_slope": float(np.polyfit(np.arange(tail.size), tail, 1)[0])
            if tail.size > 1 else 0.0,
            "irl_iterations": len(irl), "irl_env_steps": irl_steps, "irl_updates": irl_updates,
            "agent_env_steps_same_updates": at_updates,
            "agent_at_irl_env_steps": float(np.interp(irl_steps, steps, ret)),
            "agent_at_irl_updates": float(np.interp(at_updates, steps, ret)),
            "agent_final": float(ret[-1]), "agent_first_eval_steps": float(steps[0])})
        for m, key in (("constraint-only", "constraint_only_final"),
                       ("sac", "sac_continued_final")):
            if m in recs:
                finals = recs[m]["methods"][m]["final_per_seed"]
                seeds[-1][key] = float(finals[seed - int(cfg.get("seed", 0))])
                improve = float(recs[m]["improve_env_steps"])
                seeds[-1]["agent_at_irl_plus_improve_env_steps"] = float(
                    np.interp(irl_steps + improve, steps, ret))
                seeds[-1]["irl_plus_improve_env_steps"] = irl_steps + improve
    return {"run": run_dir.name, "task": cfg["task"], "delay": cfg["delay"],
            "episode_length": cfg["episode_length"], "seeds": seeds,
            "curves": {str(s): {"env_steps": curves[s][0].tolist(),
                                "eval_return": curves[s][1].tolist()} for s in sorted(curves)}}


def _mean_std(xs: list[float]) -> tuple[float, float]:
    x = np.asarray(xs, dtype=float)
    return float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0


PER_SEED_ONLY = ("seed", "irl_fell_at", "irl_recovered", "r_hat_level_it40", "r_hat_level_last")
"""Per-seed fields that `summarise` leaves out (listed per seed by `render`)."""


def summarise(row: dict) -> dict:
    """Seed mean and sample std of each per-seed number of `run_row`."""
    keys = [k for k in row["seeds"][0] if k not in PER_SEED_ONLY]
    return {k: _mean_std([s[k] for s in row["seeds"]]) for k in keys}


def render(rows: list[dict]) -> str:
    """Markdown tables: the imitation against the agent's curve at ML-IRL's budget, and (for runs
    with records) the end of the improvement stage against the curve at the summed budget."""
    def f(m, k):
        return f"{m[k][0]:.1f} ± {m[k][1]:.1f}" if k in m else "—"

    lines = ["| run | seeds | agent final | agent at ML-IRL's env steps | agent at ML-IRL's "
             "updates (its env steps) | pi_hat | ML-IRL's last stochastic return (slope per "
             "iteration, last 10) |", "|---" * 7 + "|"]
    for r in rows:
        m = r["summary"]
        lines.append(
            f"| {r['run']} | {len(r['seeds'])} | {f(m, 'agent_final')} | "
            f"{f(m, 'agent_at_irl_env_steps')} ({m['irl_env_steps'][0]:,.0f}) | "
            f"{f(m, 'agent_at_irl_updates')} ({m['agent_env_steps_same_updates'][0]:,.0f}) | "
            f"{f(m, 'pi_hat')} | {f(m, 'irl_stochastic_final')} "
            f"({m['irl_tail_slope'][0]:+.2f}) |")
    with_recs = [r for r in rows if "agent_at_irl_plus_improve_env_steps" in r["summary"]]
    if with_recs:
        lines += ["", "| run | agent at ML-IRL + improvement env steps | constraint only final "
                  "| SAC continued final | agent final |", "|---" * 5 + "|"]
        for r in with_recs:
            m = r["summary"]
            lines.append(
                f"| {r['run']} | {f(m, 'agent_at_irl_plus_improve_env_steps')} "
                f"({m['irl_plus_improve_env_steps'][0]:,.0f}) | "
                f"{f(m, 'constraint_only_final')} | {f(m, 'sac_continued_final')} | "
                f"{f(m, 'agent_final')} |")
    lines += ["", "| run | seed | agent final | pi_hat | ML-IRL's last stochastic return | "
              "fell at iteration (back by the end?) | r_hat the learner trained on, "
              "iteration 40 / last |", "|---" * 7 + "|"]
    for r in rows:
        for s in r["seeds"]:
            fell = ("—" if s["irl_fell_at"] is None else
                    f"{s['irl_fell_at']} ({'yes' if s['irl_recovered'] else 'no'})")
            lvl = ("—" if s["r_hat_level_it40"] is None else
                   f"{s['r_hat_level_it40']:.2f} / {s['r_hat_level_last']:.2f}")
            lines.append(f"| {r['run']} | {s['seed']} | {s['agent_final']:.1f} | "
                         f"{s['pi_hat']:.1f} | {s['irl_stochastic_final']:.1f} | {fell} | "
                         f"{lvl} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    """One panel per run: the agent's seed-mean evaluation curve (band: ± one sample std over
    seeds, on the evaluation steps the seeds share), pi_hat's seed mean at ML-IRL's env steps and
    at its updates (as the agent's env steps), and constraint only's final at ML-IRL's plus the
    improvement's env steps, with SAC continued's at the agent's steps plus the improvement's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(rows)
    cols = min(n, 4)
    fig, axes = plt.subplots((n + cols - 1) // cols, cols, figsize=(4.2 * cols,
                             3.4 * ((n + cols - 1) // cols)), squeeze=False)
    for ax, r in zip(axes.flat, rows, strict=False):  # the grid may have empty panels
        curves = list(r["curves"].values())
        steps = np.array(curves[0]["env_steps"])
        rets = np.array([c["eval_return"][:len(steps)] for c in curves
                         if len(c["eval_return"]) >= len(steps)])
        mean, std = rets.mean(0), rets.std(0, ddof=1) if len(rets) > 1 else 0 * rets[0]
        ax.plot(steps / 1e6, mean, color="C0", label="agent's SAC (seed mean)")
        ax.fill_between(steps / 1e6, mean - std, mean + std, color="C0", alpha=0.2)
        m = r["summary"]
        ph = m["pi_hat"][0]
        ax.plot([m["irl_env_steps"][0] / 1e6, m["agent_env_steps_same_updates"][0] / 1e6],
                [ph, ph], "o-", color="C3", label="pi_hat at ML-IRL's env steps / updates")
        if "constraint_only_final" in m:
            ax.plot(m["irl_plus_improve_env_steps"][0] / 1e6, m["constraint_only_final"][0], "s",
                    color="C2", label="constraint only, final")
        if "sac_continued_final" in m:
            extra = m["irl_plus_improve_env_steps"][0] - m["irl_env_steps"][0]
            ax.plot((steps[-1] + extra) / 1e6, m["sac_continued_final"][0], "^", color="C1",
                    label="SAC continued, final")
        ax.set_title(f"{r['run']} ({len(r['seeds'])} seeds)", fontsize=9)
        ax.set_xlabel("env steps per seed (M)")
        ax.set_ylabel("ground-truth return")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def find_runs(root: Path) -> list[Path]:
    """The run folders under ``root`` (those with a config.json, not a method's copy)."""
    return sorted(p.parent for p in root.rglob("config.json")
                  if "+" not in p.parent.name and (p.parent / "agent").is_dir())


def unpacked(sources: list[Path], tmp: Path, script: str):
    """(source, folder) per source: a folder as it is, a runs.tgz with its files of `READ`
    unpacked under ``tmp`` (an archived one from its restored copy, ``experiments/archive.py``).
    SystemExit naming ``script`` for a source that does not exist."""
    for i, src in enumerate(sources):
        real = resolve(src)
        if not real.exists():
            raise SystemExit(f"{script}: {src} does not exist")
        yield src, unpack_runs(real, tmp / str(i), READ)


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point: read the runs, write the JSON and the table, print the table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="runs.tgz files of device calls, or folders of paper_tables.py runs")
    p.add_argument("--records", type=Path, nargs="*", default=[],
                   help="folders of paper_tables results files (e.g. results/paper): adds the "
                        "improvement stage's budget and the runs' constraint only and SAC "
                        "continued finals")
    p.add_argument("--out", type=Path, default=Path("results/imitation_budget"))
    args = p.parse_args(argv)
    rows, skipped = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for src, root in unpacked(args.runs, Path(tmp), "imitation_budget"):
            for run_dir in find_runs(root):
                try:
                    row = run_row(run_dir, args.records)
                except (FileNotFoundError, KeyError) as e:
                    skipped.append({"source": str(src), "run": run_dir.name,
                                    "why": f"{type(e).__name__}: {e}"})
                    continue
                if not row["seeds"]:
                    skipped.append({"source": str(src), "run": run_dir.name,
                                    "why": "no agent evaluations"})
                    continue
                rows.append({"source": str(src), **row, "summary": summarise(row)})
    md = render(rows)
    print(md)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"runs": rows, "skipped": skipped}
    (args.out / "imitation_budget.json").write_text(json.dumps(result, indent=1))
    (args.out / "imitation_budget.md").write_text(md)
    if rows:
        plot(rows, args.out / "imitation_budget.png")
    return result


if __name__ == "__main__":
    main()
