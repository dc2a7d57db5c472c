"""ML-IRL's per-iteration curves of every variant in an ``imitation_probe.py`` results file.

Each variant of ``experiments/imitation_probe.py`` (from session 55 on) keeps ML-IRL's curve: the
learner's stochastic return, its and the demonstrations' alive fractions, the mean r_hat of its
SAC batches (the level it trains on) and the likelihood objective. This script puts the variants
side by side: a table (final pi_hat, log-likelihood, the first fall, the lowest r_hat level and
the iteration where it was reached, the last level) and one figure panel per curve.

    python experiments/imitation_curves.py results/imitation/imitation_walker2d.json \\
        --out results/imitation/walker2d_curves

writes ``curves.md`` and ``curves.png`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PANELS = (("pi_hat_return_stochastic", "learner's stochastic return"),
          ("train_reward", "r_hat level (mean of SAC batches)"),
          ("pi_hat_alive_fraction", "learner's alive fraction"),
          ("irl_objective", "likelihood objective"))
"""(curve key, panel title) of the figure, in order."""


def summary_rows(results: dict) -> list[dict]:
    """One row per variant that has a curve: its final metrics and the curve's landmarks.
    ValueError when no variant has one (a file written before session 55)."""
    rows = []
    for name, v in results["variants"].items():
        curve = v.get("curve")
        if not curve:
            continue
        level = np.asarray(curve["train_reward"], dtype=float)
        rows.append({
            "variant": name, "objective": v.get("objective", "step"),
            "reward_lr": v.get("reward_lr", 1e-3),  # files before session 56: 1e-3
            "iterations": v["iterations"], "agent": v["agent_return"],
            "pi_hat": v["pi_hat_return"], "pi_hat_std": v["pi_hat_return_std"],
            "log_likelihood": v["log_likelihood"], "action_error": v["action_error"],
            "fell_at": v.get("fell_at"), "level_min": float(level.min()),
            "level_min_at": int(level.argmin()) + 1, "level_last": float(level[-1]),
            "alive_min": float(np.min(curve["pi_hat_alive_fraction"][len(level) // 4:])),
        })
    if not rows:
        raise ValueError("no variant in this file has ML-IRL's curve: rerun it with "
                         "experiments/imitation_probe.py from session 55 on")
    return rows


def markdown(results: dict, rows: list[dict]) -> str:
    """The table of ``summary_rows`` with the file's provenance."""
    head = (f"{results['task']}, delay {results['delay']}, T = {results['episode_length']}, "
            f"preset {results['preset']}, agent seed {results.get('agent_seed', 0)}, key seed "
            f"{results['seed']}, {results['num_demos']} "
            f"demonstrations, {results['device']}, commit {results['commit']}\n\n")
    lines = ["| variant | objective | reward lr | iterations | agent (D) | pi_hat | log-lik "
             "| action error | first fall | lowest r_hat level (iteration) | last level "
             "| lowest alive fraction after the first quarter |",
             "|---" * 12 + "|"]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['objective']} | {r['reward_lr']:g} | {r['iterations']} "
            f"| {r['agent']:.1f} "
            f"| {r['pi_hat']:.1f} ± {r['pi_hat_std']:.1f} | {r['log_likelihood']:.2f} "
            f"| {r['action_error']:.3f} | {r['fell_at'] or 'none'} "
            f"| {r['level_min']:.2f} ({r['level_min_at']}) | {r['level_last']:.2f} "
            f"| {r['alive_min']:.2f} |")
    return head + "\n".join(lines) + "\n"


def plot(results: dict, path: Path) -> None:
    """One panel per curve of ``PANELS``, one line per variant."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.2 * len(PANELS), 3.2))
    for ax, (key, title) in zip(axes, PANELS, strict=True):
        for name, v in results["variants"].items():
            ys = v.get("curve", {}).get(key)
            if ys:
                ax.plot(np.arange(1, len(ys) + 1), ys, label=name, lw=1.2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("ML-IRL iteration")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{results['task']}: ML-IRL variants on agent seed "
                 f"{results.get('agent_seed', 0)}'s demonstrations (key seed {results['seed']}, "
                 f"{results['device']})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> list[dict]:
    """Command-line entry (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("results", type=Path, help="an imitation_probe.py JSON file")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    results = json.loads(a.results.read_text())
    rows = summary_rows(results)
    a.out.mkdir(parents=True, exist_ok=True)
    md = markdown(results, rows)
    (a.out / "curves.md").write_text(md)
    plot(results, a.out / "curves.png")
    print(md)
    return rows


if __name__ == "__main__":
    main()
