"""Figure 2 of the paper: improvement curves (ground-truth return over the improvement's env steps,
mean ± std over seeds), one panel per task, from the runs that ``experiments/paper_tables.py``
accumulated under ``results/paper``.

    python experiments/figure2_curves.py --setting delayed   # -> results/paper/figure2_delayed.png
    python experiments/figure2_curves.py --setting dense --tasks ant hopper
    python experiments/figure2_curves.py --setting delayed --tag ablation \
        --methods sac utility shaping-only constraint-only shaping-no-diff rice-constraint

Each method's curve is taken from the last run of that task that recorded it (the run's ``curve``:
its deterministic evaluation after every improvement chunk, per seed; x = the method's own env
steps since it started, so SAC continued and the methods starting from pi_hat share the axis).
The paper's Figure 2 shows Table 1's methods, so those are the default (``--methods``); the
ablation and fidelity variants of Tables 2-3 go to their own figure (``--tag`` names its file).
The SAC agent's final return in that run is drawn as a dashed line, and the zero-action policy
(a = 0 every step, a yardstick: an agent below it has learned worse than standing still) as a
dotted one: from the run's own evaluation where it recorded one, else from
``experiments/reference_policies.py``'s JSON (``--reference``; its label then says so). A task or
method without a recorded curve is left out and named in the JSON's ``missing``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

PAPER_TASKS = ("halfcheetah", "hopper", "walker2d", "ant")
"""Panel order of the paper's Figure 2: (a) HalfCheetah (b) Hopper (c) Walker (d) Ant."""

TABLE1_METHODS = ("sac", "utility", "rice", "sil", "lir")
"""The methods of the paper's Figure 2 and Table 1 (``--methods`` names, SAC continued first)."""


def task_curves(data: dict, methods: tuple[str, ...] | None = None) -> dict:
    """{label: {"env_steps": [C], "mean": [C], "std": [C], "seeds": S, "agent_mean": float}} from
    one ``<setting>_<task>.json`` of paper_tables: the last run that recorded each method's curve,
    for the ``--methods`` names in ``methods`` (None: every method), in that order.
    The std is the sample std over seeds (ddof=1; 0 for one seed), as in the tables."""
    out: dict = {}
    order = {m: i for i, m in enumerate(methods)} if methods is not None else None
    for run in data["runs"]:
        agent = float(np.mean(run["agent"]))
        for key, m in run["methods"].items():
            c = m.get("curve")
            if not c or (order is not None and key not in order):
                continue
            y = np.asarray(c["eval_per_seed"], float)
            out[m["label"]] = {
                "env_steps": list(map(float, c["env_steps"])), "mean": y.mean(0).tolist(),
                "std": (y.std(0, ddof=1) if y.shape[0] > 1 else np.zeros(y.shape[1])).tolist(),
                "seeds": int(y.shape[0]), "agent_mean": agent, "commit": run.get("commit"),
                "method": key}
    if order is not None:
        out = dict(sorted(out.items(), key=lambda kv: order[kv[1]["method"]]))
    return out


def reference_zero_action(path: Path | None, task: str, episode_length: int) -> float | None:
    """The zero-action return of ``task`` from ``experiments/reference_policies.py``'s JSON, or
    None when the file is missing, lacks the task, or was made at another episode length."""
    if path is None or not path.exists():
        return None
    d = json.loads(path.read_text())
    row = d.get("tasks", {}).get(task, {}).get("0.0")
    if row is None or d.get("episode_length") != episode_length:
        return None
    return float(row["return_mean"])


def agent_label(data: dict) -> str:
    """The agent line's label of one ``<setting>_<task>.json``: "SAC agent", or for Tables 4-5's
    cells "PPO agent" / "TD3 agent" (their ``agent_algo``)."""
    return f"{str(data.get('agent_algo') or 'sac').upper()} agent"


def panel_title(setting: str, task: str, curves: dict) -> str:
    """A panel's title with its seed count ("delayed hopper, 5 seeds"; "3-5 seeds" when the
    methods' runs differ). The count goes here, not in the legend: the one legend is drawn in
    the last panel, whose runs may have another count than the others'."""
    counts = sorted({c["seeds"] for c in curves.values()})
    n = str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
    return f"{setting} {task}, {n} seed{'' if n == '1' else 's'}"


def method_colors(panels: dict) -> dict:
    """One colour per method across all panels ({label: "C<i>"}, in order of first appearance):
    a method missing from one panel (a cut cell) leaves the others' colours as they are, and
    the agent's algorithm continued ("SAC / PPO / TD3 continued") shares one colour."""
    def key(label: str) -> str:
        return "continued" if label.endswith(" continued") else label

    order: list[str] = []
    for curves in panels.values():
        order += [key(lb) for lb in curves if key(lb) not in order]
    return {lb: f"C{order.index(key(lb)) % 10}" for curves in panels.values() for lb in curves}


def figure2(results: Path, setting: str, tasks: list[str], out: Path,
            reference: Path | None = None, methods: tuple[str, ...] | None = TABLE1_METHODS,
            tag: str = "") -> dict:
    """Collect every task's curves of ``methods`` (None: all), plot the panels to
    ``<out>/figure2_<setting>[_<tag>].png`` and write the plotted numbers to the same name's
    ``.json``; returns that JSON's content.
    ``reference``: reference_policies.py's JSON, for runs that recorded no zero-action return."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels, missing, zero_lines, agent_labels = {}, [], {}, {}
    for task in tasks:
        f = results / f"{setting}_{task}.json"
        data = json.loads(f.read_text()) if f.exists() else {}
        curves = task_curves(data, methods) if data else {}
        if not curves:
            missing.append(task)
            continue
        panels[task] = curves
        agent_labels[task] = agent_label(data)
        own = next((float(np.mean(r["zero_action"])) for r in reversed(data["runs"])
                    if r.get("zero_action")), None)  # the last run that recorded it
        if own is not None:
            zero_lines[task] = {"value": own, "source": "this run's evaluation episodes"}
        else:
            z = reference_zero_action(reference, task, data.get("episode_length", 100))
            if z is not None:
                zero_lines[task] = {"value": z, "source": str(reference)}
    if not panels:
        raise SystemExit(f"no recorded curves for setting {setting!r} under {results} (tasks "
                         f"{', '.join(tasks)}; methods {', '.join(methods or ['any'])}): run "
                         "experiments/paper_tables.py first")
    titles = {task: panel_title(setting, task, curves) for task, curves in panels.items()}
    colors = method_colors(panels)
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (task, curves) in zip(axes[0], panels.items(), strict=True):
        for label, c in curves.items():
            x = np.asarray(c["env_steps"]) / 1e4
            m, s = np.asarray(c["mean"]), np.asarray(c["std"])
            ax.plot(x, m, marker="o", ms=3, label=label, color=colors[label])
            ax.fill_between(x, m - s, m + s, alpha=0.18, color=colors[label])
        agent = next(iter(curves.values()))["agent_mean"]
        ax.axhline(agent, color="k", ls="--", lw=1, label=agent_labels[task])
        if task in zero_lines:
            own = zero_lines[task]["source"].startswith("this run")
            ax.axhline(zero_lines[task]["value"], color="gray", ls=":", lw=1.2,
                       label="zero action" + ("" if own else " (reference_policies)"))
        ax.set_title(titles[task])
        ax.set_xlabel("improvement env steps (x1e4)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("ground-truth return (mean ± std over seeds)")
    # One legend in the last panel, or one in each where the panels' labels differ (Tables 4-5's
    # cells: "PPO continued" and "TD3 continued", their own agents).
    labels = {tuple(ax.get_legend_handles_labels()[1]) for ax in axes[0]}
    for ax in axes[0] if len(labels) > 1 else axes[0][-1:]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    out.mkdir(parents=True, exist_ok=True)
    stem = f"figure2_{setting}" + (f"_{tag}" if tag else "")
    fig.savefig(out / f"{stem}.png", dpi=120)
    plt.close(fig)
    summary = {"setting": setting, "methods": list(methods) if methods is not None else None,
               "panels": panels, "titles": titles, "zero_action": zero_lines,
               "agent_labels": agent_labels, "colors": colors,
               "missing": missing}
    (out / f"{stem}.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--setting", default="delayed", help="delayed, dense, delayed1000, dense1000")
    p.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    p.add_argument("--results", type=Path, default=Path("results/paper"),
                   help="folder of paper_tables' <setting>_<task>.json files")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: --results)")
    p.add_argument("--reference", type=Path,
                   default=Path("results/reference_policies/reference_policies.json"),
                   help="reference_policies.py's JSON: the zero-action line for runs without one")
    p.add_argument("--methods", nargs="+", default=list(TABLE1_METHODS),
                   help="the --methods names to plot, in legend order (default: Table 1's)")
    p.add_argument("--tag", default="",
                   help="suffix of the figure's file names (figure2_<setting>_<tag>.png)")
    a = p.parse_args(argv)
    from utility_jax.pipeline import check_methods

    s = figure2(a.results, a.setting, a.tasks, a.out or a.results, a.reference,
                tuple(check_methods(a.methods)), a.tag)
    print(f"[figure2] {a.setting}: panels {', '.join(s['panels'])}"
          + (f"; no curves for {', '.join(s['missing'])}" if s["missing"] else ""))
    return s


if __name__ == "__main__":
    main()
