"""The run directory's report: report.md, report.json and PNG plots of the whole pipeline."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from utility_jax.report.metrics import to_jsonable


def eval_curve(records: list[dict], key: str = "eval_return"):
    """(env_steps[C], values[S, C]) from per-(chunk, seed) metric records (seeds and chunks in
    ascending order; a record repeated by a resumed stage counts once, the last one)."""
    seeds = sorted({r["seed"] for r in records})
    chunks = sorted({r["chunk"] for r in records})
    by = {(r["seed"], r["chunk"]): r for r in records}
    x = np.array([by[(seeds[0], c)]["env_steps"] for c in chunks], float)
    y = np.array([[by[(s, c)].get(key, np.nan) for c in chunks] for s in seeds], float)
    return x, y


def plot_returns(path: Path, curves: dict[str, list[dict]], offsets: dict[str, float] | None = None):
    """Ground-truth evaluation return over env steps, mean ± std over seeds, one line per method.
    `offsets` shifts a method's x axis (the improvement methods start after the agent's steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, recs in curves.items():
        if not recs:
            continue
        x, y = eval_curve(recs)
        x = x + (offsets or {}).get(name, 0.0)
        m, s = y.mean(0), y.std(0)
        ax.plot(x, m, label=f"{name} ({y.shape[0]} seed{'s' if y.shape[0] > 1 else ''})")
        ax.fill_between(x, m - s, m + s, alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel("ground-truth return (deterministic eval)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_dual(path: Path, records: list[dict]):
    """lambda, J_c estimates and the budget over the improvement's chunks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    seeds = sorted({r["seed"] for r in records})
    budget = {r["seed"]: r["budget"] for r in records if "budget" in r}
    for key, ax in (("lambda", axes[0]), ("jc_mc", axes[1])):
        x, y = eval_curve(records, key)
        for i, row in enumerate(y):
            line, = ax.plot(x, row, alpha=0.8, label=f"seed {seeds[i]}")
            if key == "jc_mc" and seeds[i] in budget:
                # Each seed has its own budget b (from its own explanation): same colour, dashed.
                ax.axhline(budget[seeds[i]], color=line.get_color(), ls="--", lw=1,
                           label=f"b, seed {seeds[i]}")
        ax.set_xlabel("env steps")
        ax.set_ylabel({"lambda": "dual variable lambda", "jc_mc": "J_c (Monte-Carlo)"}[key])
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_shaping(path: Path, r: np.ndarray, r_hat: np.ndarray, r_theta: np.ndarray, title: str):
    """r, rescaled r_hat and the learned r_theta along one demonstration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.4))
    t = np.arange(len(r))
    ax.plot(t, r, label="r (env reward as the learner sees it)", lw=1.2)
    ax.plot(t, r_hat, label="r_hat (rescaled)", lw=1.0)
    ax.plot(t, r_theta, label="r_theta(r, r - r_hat)", lw=1.0)
    ax.set_xlabel("step of the demonstration")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _fmt(mean_std):
    return f"{mean_std[0]:.2f} ± {mean_std[1]:.2f}"


def explanation_table(per_seed: dict[str, list[float]]) -> list[str]:
    """Markdown lines of a table with one row per explanation metric: its value for every seed
    and the mean over seeds (``per_seed``: {metric: [seed 0, seed 1, ...]})."""
    n = len(next(iter(per_seed.values())))
    lines = ["| metric | " + " | ".join(f"seed {i}" for i in range(n)) + " | mean |",
             "|---" * (n + 2) + "|"]
    for k, vs in per_seed.items():
        lines.append(f"| {k} | " + " | ".join(f"{v:.4g}" for v in vs)
                     + f" | {sum(vs) / len(vs):.4g} |")
    return lines


def write_report(run_dir: Path, summary: dict[str, Any], figures: list[str]) -> Path:
    """report.json (everything in `summary`) and report.md (the headline table + figures)."""
    run_dir = Path(run_dir)
    (run_dir / "report.json").write_text(json.dumps(to_jsonable(summary), indent=1))
    res = summary.get("final_returns", {})
    lines = [f"# UTILITY run: {summary['task']}", "",
             f"- task {summary['task']}, delay {summary['delay']}, T={summary['episode_length']}, "
             f"preset {summary['preset']}, seeds {summary['seeds']}, device {summary.get('device')}",
             f"- improvement budget: {summary.get('improve_env_steps')} env steps per method",
             *([f"- agent and explanations from the bundle {fb['file']} (run {fb['source']}; "
                "the agent's and pi_hat's numbers are that run's)"]
               if (fb := summary.get("from_bundle")) else []),
             "", "| method | final ground-truth return (mean ± std over seeds) |", "|---|---|"]
    for name, ms in res.items():
        lines.append(f"| {name} | {_fmt(ms)} |")
    for name, ms in summary.get("reference_returns", {}).items():  # not a method: a yardstick
        lines.append(f"| *reference: {name}* | {_fmt(ms)} |")
    ex = summary.get("explanation", {})
    per_seed = summary.get("explanation_per_seed") or {}
    if ex or per_seed:
        lines += ["", "## Explanation", ""]
        if summary.get("demo_policy"):
            lines.append(f"- demonstrations: the agent's {summary['demo_policy']} policy")
        if per_seed:  # UTILITY's variants start from each seed's pi_hat: show every seed
            lines += [""] + explanation_table(per_seed)
        else:  # reports from before the per-seed numbers: seed 0's
            lines += ["(seed 0)", ""] + [f"- {k}: {v:.4g}" if isinstance(v, float)
                                         else f"- {k}: {v}" for k, v in ex.items()]
    for k in ("stage_wall_s", "wall_ratio_vs_sac_continued",
              "steady_wall_ratio_vs_sac_continued", "method_budgets"):
        if summary.get(k):
            lines += ["", f"- {k}: {summary[k]}"]
    lines += [""] + [f"![{f}]({f})" for f in figures] + [""]
    (run_dir / "report.md").write_text("\n".join(lines))
    return run_dir / "report.md"
