"""Two ML-IRL variants on the same agents, paired seed by seed (e.g. the per-step objective
against the per-episode one).

A cell run with ``--irl-objective episode`` (``experiments/device/irl_budget.sh``) writes a
bundle with its agents' actors; a run from that bundle with other ML-IRL options
(``--irl-objective step``, ``--irl-reward-lr 1e-4``: ``experiments/device/from_bundle.sh``)
explains the same agents again (docs/explain.md, "Terminations"). This script reads two such
runs' explanations (a device call's ``runs.tgz``, or a folder of kept runs: the folders without
``+``) and pairs them per seed: pi_hat's deterministic return, its fit to D (log-likelihood,
action error), whether ML-IRL's learner fell (``imitation_budget.falls``), the lowest level of
the r_hat it trained on and when, the last level, the learner's lowest alive fraction after the
first quarter of ML-IRL, and, at the iteration before the first fall (the last one where none),
the reward objective J (the separation mean_D r_hat - mean_pi r_hat, the same in both
normalisations while both sides' episodes last T), its largest value up to there, and the level
plus alpha times the learner's entropy: pi_hat's reward per step of living, against the
absorbing state's 0. A run's variant (`variant`) is its objective and, where not the default,
its reward network's Adam step; the reference is the run at the defaults (``"step"``) where one
is given.

    python experiments/irl_objective_pair.py results/gpu_h100_s56/irl_objective/runs.tgz \\
        results/gpu_h100_s56/step_from_bundle/runs_step.tgz --out results/irl_objective/pair

writes ``pair.json``, ``pair.md`` and ``pair.png`` (per seed: the learner's stochastic return,
the r_hat level, the alive fraction and J over ML-IRL's iterations, one line per variant) under
``--out``. The two runs must have the same agents (the same agent evaluations per seed) and
different variants; anything else is refused with the reason.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from imitation_budget import _jsonl, agent_curves, falls, find_runs, unpacked  # noqa: E402

DEFAULT_REWARD_LR = 1e-3
"""IRLHParams.reward_lr's default: a run at it is labelled by its objective alone."""

CURVES = (("pi_hat_return_stochastic", "learner's stochastic return"),
          ("train_reward", "r_hat level (mean of SAC batches)"),
          ("pi_hat_alive_fraction", "learner's alive fraction"),
          ("irl_objective", "J = mean_D r_hat - mean_pi r_hat"))
"""(irl_metrics key, figure row title) of the curves kept per seed."""


def seed_row(explain_dir: Path) -> dict:
    """One seed's explanation: final metrics, the curves of `CURVES` and their landmarks."""
    ex = json.loads((explain_dir / "explanation.json").read_text())
    irl = _jsonl(explain_dir / "irl_metrics.jsonl")
    curves = {k: [float(r[k]) for r in irl] for k, _ in CURVES}
    level = np.asarray(curves["train_reward"])
    alive = np.asarray(curves["pi_hat_alive_fraction"])
    fell, recovered = falls(np.asarray(curves["pi_hat_return_stochastic"]))
    pre = (fell - 2) if fell is not None else len(irl) - 1
    before = irl[max(pre, 0)]
    m = ex["metrics"]
    return {"pi_hat": float(m["pi_hat_return"]), "agent_demos": float(m["agent_return"]),
            "log_likelihood": float(m["log_likelihood"]),
            "action_error": float(m["action_error"]), "fell_at": fell,
            "recovered": recovered, "level_min": float(level.min()),
            "level_min_at": int(level.argmin()) + 1, "level_last": float(level[-1]),
            "alive_min": float(alive[len(alive) // 4:].min()), "iterations": len(irl),
            "pre_fall_iteration": pre + 1,
            "pre_fall_objective": float(before["irl_objective"]),
            "pre_fall_objective_max": max(float(r["irl_objective"]) for r in irl[:pre + 1]),
            "pre_fall_living_reward": float(before["train_reward"]
                                            + before["alpha"] * before["entropy"]),
            "curves": curves}


def variant(explanation: dict) -> str:
    """The label of an explanation's ML-IRL options: its objective, and its reward network's
    Adam step and initial output scale where they are not the defaults (``"step"``, ``"step,
    reward lr 0.0001"``, ``"step, reward lr 0.0001, reward init x0"``)."""
    objective = explanation["config"]["explain"]["irl"].get("objective", "step")
    irl = explanation["config"].get("hparams", {}).get("irl", {})
    lr = float(irl.get("reward_lr", DEFAULT_REWARD_LR))
    scale = float(irl.get("reward_init_scale", 1.0))  # explanations before session 57: 1
    return ", ".join([objective] + ([f"reward lr {lr:g}"] if lr != DEFAULT_REWARD_LR else [])
                     + ([f"reward init x{scale:g}"] if scale != 1.0 else []))


def read_run(run_dir: Path) -> dict:
    """A run's ML-IRL variant (`variant`), its agents' evaluation curves (the pairing key) and
    its seeds' rows. ValueError when its seeds disagree on the variant."""
    agents = agent_curves(run_dir / "agent" / "metrics.jsonl")
    seeds, variants = {}, set()
    for seed in sorted(agents):
        d = run_dir / "explain" / f"seed{seed}"
        variants.add(variant(json.loads((d / "explanation.json").read_text())))
        seeds[seed] = seed_row(d)
    if len(variants) != 1:
        raise ValueError(f"{run_dir.name}: its seeds were explained with ML-IRL variants "
                         f"{sorted(variants)}")
    return {"run": run_dir.name, "variant": variants.pop(), "seeds": seeds,
            "agent": {s: v[1].tolist() for s, v in agents.items()}}


def pair(runs: list[dict]) -> dict:
    """The per-seed pairing of two runs of different ML-IRL variants on the same agents: the
    reference is the one at the defaults (``"step"``) where there is one, else the first run
    given. ValueError (saying why) for other than two runs, two of one variant, or other
    agents."""
    if len(runs) != 2 or runs[0]["variant"] == runs[1]["variant"]:
        raise ValueError("need two explained runs of different ML-IRL variants on the same "
                         f"agents, found {[(r['run'], r['variant']) for r in runs] or 'none'}")
    ref, other = sorted(runs, key=lambda r: r["variant"] != "step")
    if ref["agent"] != other["agent"]:
        raise ValueError(f"{ref['run']} and {other['run']} do not have the same agents (their "
                         "agent evaluations differ): run the second from the first one's bundle")
    from utility_jax.report.stats import bootstrap_ci

    seeds = sorted(ref["seeds"])
    diff = np.array([other["seeds"][s]["pi_hat"] - ref["seeds"][s]["pi_hat"] for s in seeds])
    lo, hi = bootstrap_ci(diff)
    summary = {}
    for r in (ref, other):
        pi = np.array([r["seeds"][s]["pi_hat"] for s in seeds])
        summary[r["variant"]] = {
            "run": r["run"], "pi_hat_mean": float(pi.mean()),
            "pi_hat_std": float(pi.std(ddof=1)) if pi.size > 1 else 0.0,
            "falls": sum(r["seeds"][s]["fell_at"] is not None for s in seeds),
            "fallen_at_end": sum(r["seeds"][s]["fell_at"] is not None
                                 and not r["seeds"][s]["recovered"] for s in seeds)}
    return {"seeds": seeds, "runs": [ref, other], "summary": summary,
            "pi_hat_difference": {"of": f"{other['variant']} - {ref['variant']}",
                                  "per_seed": diff.tolist(), "mean": float(diff.mean()),
                                  "ci95": [lo, hi]}}


def _fall(r: dict) -> str:
    if r["fell_at"] is None:
        return "—"
    return f"{r['fell_at']} ({'yes' if r['recovered'] else 'no'})"


def markdown(p: dict) -> str:
    """The paired table, one row per seed and variant, and the summary lines."""
    lines = ["| seed | agent final | ML-IRL variant | D's return | pi_hat | log-lik "
             "| action error "
             "| fell at iteration (back by the end?) | lowest r_hat level (iteration) "
             "| last level | lowest alive fraction after the first quarter "
             "| before the fall (or the end): iteration, J (largest so far), level + alpha H |",
             "|---" * 12 + "|"]
    for s in p["seeds"]:
        for run in p["runs"]:
            r = run["seeds"][s]
            lines.append(
                f"| {s} | {run['agent'][s][-1]:.1f} | {run['variant']} | {r['agent_demos']:.1f} "
                f"| {r['pi_hat']:.1f} | {r['log_likelihood']:.2f} | {r['action_error']:.3f} "
                f"| {_fall(r)} | {r['level_min']:.2f} ({r['level_min_at']}) "
                f"| {r['level_last']:.2f} | {r['alive_min']:.2f} "
                f"| {r['pre_fall_iteration']}, {r['pre_fall_objective']:.2f} "
                f"({r['pre_fall_objective_max']:.2f}), {r['pre_fall_living_reward']:.2f} |")
    d = p["pi_hat_difference"]
    out = ["\n".join(lines), ""]
    for v, m in p["summary"].items():
        out.append(f"- {v} ({m['run']}): pi_hat {m['pi_hat_mean']:.1f} ± {m['pi_hat_std']:.1f}; "
                   f"{m['falls']} of {len(p['seeds'])} seeds fell, {m['fallen_at_end']} not "
                   "back by the end")
    out.append(f"- pi_hat, {d['of']}: {d['mean']:+.1f} [{d['ci95'][0]:+.1f}, "
               f"{d['ci95'][1]:+.1f}] (bootstrap 95% CI over seeds)")
    return "\n".join(out) + "\n"


def plot(p: dict, path: Path) -> None:
    """Rows: the curves of `CURVES`; columns: seeds; one line per variant."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seeds = p["seeds"]
    fig, axes = plt.subplots(len(CURVES), len(seeds), figsize=(3.2 * len(seeds),
                             2.6 * len(CURVES)), squeeze=False)
    for j, s in enumerate(seeds):
        for i, (key, title) in enumerate(CURVES):
            ax = axes[i, j]
            for run in p["runs"]:
                ys = run["seeds"][s]["curves"][key]
                ax.plot(np.arange(1, len(ys) + 1), ys, label=run["variant"], lw=1.1)
            ax.set_title(f"seed {s}: {title}", fontsize=8)
            ax.grid(alpha=0.3)
            if i == len(CURVES) - 1:
                ax.set_xlabel("ML-IRL iteration")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    """Command-line entry (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", type=Path,
                    help="runs.tgz files of device calls, or folders of kept runs")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for _, root in unpacked(args.runs, Path(tmp), "irl_objective_pair"):
            for run_dir in find_runs(root):
                if (run_dir / "explain").is_dir():
                    runs.append(read_run(run_dir))
    try:
        p = pair(runs)
    except ValueError as e:
        raise SystemExit(f"irl_objective_pair: {e}") from None
    md = markdown(p)
    print(md)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pair.json").write_text(json.dumps(p, indent=1))
    (args.out / "pair.md").write_text(md)
    plot(p, args.out / "pair.png")
    return p


if __name__ == "__main__":
    main()
