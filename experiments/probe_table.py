"""One table of every probe of UTILITY's variants on one agent, each paired with its SAC continued.

A probe folder (``paper_tables.py --out results/PROBE``, e.g. ``results/improve_alpha``) holds
several runs of the same variants on one agent, with different improvement options
(``paper_tables.PROBE_OPTIONS``: ``--theta-lr``, ``--critic-warmup-updates``,
``--improve-init-alpha``, ``--irl-iterations``, ``--irl-objective``), some of them started from the
agent's bundle (their records' ``agent_run`` names the run whose agent they share). ``tables.md``
there shows only the latest record of each method; this script lists them all: per record, the
per-seed finals, mean ± sample std, the paired difference from SAC continued on the same agent (its
bootstrap 95% CI resamples seeds), and the seed-mean evaluation after each chunk. With ``--runs``
(the device calls' ``runs*.tgz``, or unpacked folders) it adds, from each run's ``metrics.jsonl``,
the inner temperature and policy entropy after the first chunk, the last chunk's episode length
and, for the shaped variants, the last chunk's mean r_theta - r.

    python experiments/probe_table.py results/improve_alpha --task hopper \\
        --runs results/gpu_h100_s53/improve_alpha/runs.tgz \\
        results/gpu_h200_s53/bundle_probes/runs_*.tgz --out results/improve_alpha/probes

writes ``probes.json``, ``probes.md`` and ``probes.png`` (the seed-mean curves) under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling scripts, when imported
from paper_tables import PROBE_OPTIONS  # noqa: E402
from shaping_drift import read_metrics, unpack_runs  # noqa: E402

from utility_jax.pipeline import method_dir, method_label  # noqa: E402
from utility_jax.report.stats import improvement, mean_std  # noqa: E402

OPTION_FLAGS = {k: "--" + k.replace("_", "-") for k in PROBE_OPTIONS}
"""How each probe option is written in a row's label (its ``utility_jax.run`` flag)."""


def _flag_value(v) -> str:
    """A flag's value as typed: numbers in short form (1e-04, 0.04), words as they are."""
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def option_label(record: dict) -> str:
    """The record's probe options as ``utility_jax.run`` flags, or ``defaults``."""
    given = [f"{flag} {_flag_value(record[k])}" for k, flag in OPTION_FLAGS.items()
             if record.get(k) is not None]
    return " ".join(given) or "defaults"


def run_name(record: dict) -> str:
    """The run directory's name: the record's run id without its ``-<8 hex>`` suffix."""
    return re.sub(r"-[0-9a-f]{8}$", "", record["run"])


def probe_rows(results: Path) -> list[dict]:
    """One row per (record, method other than SAC continued) of a paper_tables.py results file,
    each paired with the SAC continued of the agent it started from. SystemExit when a record's
    agent has no SAC continued in the file (the pairing would be missing)."""
    data = json.loads(results.read_text())
    continued = {r["run"]: r["methods"]["sac"] for r in data["runs"] if "sac" in r["methods"]}
    rows = []
    for rec in data["runs"]:
        agent_run = rec.get("agent_run") or rec["run"]
        for method, m in rec["methods"].items():
            if method == "sac":
                continue
            if agent_run not in continued:
                raise SystemExit(f"probe_table: {results} has no SAC continued of agent run "
                                 f"{agent_run} (record {rec['run']}): merge the bundle's records "
                                 "with paper_tables.py --bundle-records first")
            final = np.asarray(m["final_per_seed"], float)
            ref = np.asarray(continued[agent_run]["final_per_seed"], float)
            diff = improvement(final, ref)
            curve = np.asarray(m["curve"]["eval_per_seed"], float)  # (seeds, chunks)
            mean, std = mean_std(final)
            rows.append({
                "method": method, "label": method_label(method), "options": option_label(rec),
                "run": rec["run"], "agent_run": agent_run, "device": rec.get("device"),
                "concurrent": rec.get("concurrent"), "final_per_seed": final.tolist(),
                "mean": mean, "std": std, "vs_continued": diff["mean_diff"],
                "vs_continued_ci": list(diff["ci"]), "continued_mean": diff["reference_mean"],
                "curve_mean": curve.mean(axis=0).tolist(),
                "pi_hat_mean": _pi_hat_mean(rec),
                "env_steps": list(m["curve"]["env_steps"]),
            })
    return rows


def _pi_hat_mean(record: dict) -> float | None:
    """The seed mean of pi_hat's return (where the variants start), when the record has it."""
    per_seed = (record.get("explanation_per_seed") or {}).get("pi_hat_return")
    return float(np.mean(per_seed)) if per_seed else None


def plot(task: str, rows: list[dict], path: Path) -> None:
    """Seed-mean evaluation against env steps, one panel per variant, a line per option set,
    from pi_hat's return at 0; SAC continued's final dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(1, len(methods), figsize=(4.6 * len(methods), 3.6), squeeze=False,
                             sharey=True, layout="constrained")
    colours = {o: f"C{i}" for i, o in enumerate(dict.fromkeys(r["options"] for r in rows))}
    for ax, method in zip(axes[0], methods, strict=True):
        for r in (r for r in rows if r["method"] == method):
            x, y = list(r["env_steps"]), list(r["curve_mean"])
            if r["pi_hat_mean"] is not None:
                x, y = [0, *x], [r["pi_hat_mean"], *y]
            ax.plot(x, y, marker="o", ms=3, label=r["options"], color=colours[r["options"]])
        for ref in sorted({r["continued_mean"] for r in rows}):
            ax.axhline(ref, color="grey", ls="--", lw=0.9)
        ax.set_title(f"{task}: {method_label(method)}")
        ax.set_xlabel("env steps of the stage")
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("return, seed mean (dashed: SAC continued)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _metrics_files(sources: list[Path], tmp: Path) -> list[Path]:
    """Every ``metrics.jsonl`` under the given folders and tarballs (unpacked into ``tmp``)."""
    found = []
    for i, src in enumerate(sources):
        found.extend(sorted(unpack_runs(src, tmp / str(i), ("metrics.jsonl",)).rglob(
            "metrics.jsonl")))
    return found


def stage_metrics(row: dict, files: list[Path]) -> dict | None:
    """The row's run metrics: inner alpha and entropy ranges over seeds after the first chunk,
    the last chunk's mean episode length and mean shaping_minus_r (shaped variants); None when no
    metrics file of the run is among ``files``. A method's run directory is ``NAME+METHOD``
    (paper_tables.py's lanes) or ``NAME`` (the method that ran first)."""
    name, sub = run_name(row), method_dir(row["method"])
    for cand in (f"{name}+{row['method']}", name):
        hits = [f for f in files if f.parent.name == sub and f.parent.parent.name == cand]
        if hits:
            break
    else:
        return None
    recs = read_metrics(hits[0])
    chunks = sorted({c for _, c in recs})
    first = [r for (_, c), r in recs.items() if c == chunks[0]]
    last = [r for (_, c), r in recs.items() if c == chunks[-1]]
    out = {"alpha_first": [min(r["alpha"] for r in first), max(r["alpha"] for r in first)],
           "entropy_first": [min(r["entropy"] for r in first),
                             max(r["entropy"] for r in first)],
           "eval_length_last": float(np.mean([r["eval_length"] for r in last]))}
    if "shaping_minus_r" in last[0] and row["method"] != "constraint-only":
        out["shaping_minus_r_last"] = float(np.mean([r["shaping_minus_r"] for r in last]))
    return out


def _range(stage: dict, key: str) -> str:
    """``lo to hi`` of a [min, max] stage metric, or a dash when the run's metrics are absent."""
    return f"{stage[key][0]:.3g} to {stage[key][1]:.3g}" if key in stage else "—"


def render(task: str, rows: list[dict]) -> str:
    """The markdown of ``probes.md``."""
    n = max(len(r["curve_mean"]) for r in rows)
    head = ("| variant | options | device | per seed | mean ± std | vs SAC continued [95% CI] | "
            + " | ".join(f"chunk {i + 1}" for i in range(n))
            + " | alpha after chunk 1 | entropy after chunk 1 | last length | last r_theta - r |")
    lines = [f"### Every probe on one {task} agent (final = last chunk's evaluation)", "",
             head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        s = r.get("stage") or {}
        cells = [r["label"], r["options"], (r["device"] or "—").replace("NVIDIA ", ""),
                 " / ".join(f"{v:.1f}" for v in r["final_per_seed"]),
                 f"{r['mean']:.1f} ± {r['std']:.1f}",
                 f"{r['vs_continued']:+.1f} [{r['vs_continued_ci'][0]:+.1f}, "
                 f"{r['vs_continued_ci'][1]:+.1f}]",
                 *[f"{v:.1f}" for v in r["curve_mean"]], *["—"] * (n - len(r["curve_mean"])),
                 _range(s, "alpha_first"), _range(s, "entropy_first"),
                 f"{s['eval_length_last']:.1f}" if "eval_length_last" in s else "—",
                 f"{s['shaping_minus_r_last']:+.2f}" if "shaping_minus_r_last" in s else "—"]
        lines.append("| " + " | ".join(cells) + " |")
    cont = sorted({(r["agent_run"], round(r["continued_mean"], 1)) for r in rows})
    lines += ["", "SAC continued on the same agent: "
              + "; ".join(f"{m} ({a})" for a, m in cont) + ".", "Entropy in nats; length in "
              "steps."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    """CLI: see the module docstring."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("probe_dir", type=Path, help="a paper_tables.py --out folder of probes")
    p.add_argument("--task", required=True, help="the cell's task, e.g. hopper")
    p.add_argument("--setting", default="delayed", help="the cell's setting (delayed)")
    p.add_argument("--runs", type=Path, nargs="*", default=[],
                   help="runs*.tgz of the device calls (or unpacked folders), for the stage "
                        "metrics")
    p.add_argument("--out", type=Path, required=True, help="folder for probes.json / probes.md")
    a = p.parse_args(argv)
    results = a.probe_dir / f"{a.setting}_{a.task}.json"
    if not results.is_file():
        raise SystemExit(f"probe_table: no {results}: give the folder that paper_tables.py "
                         "--merge wrote, and its --task / --setting")
    missing = [s for s in a.runs if not s.exists()]
    if missing:
        raise SystemExit(f"probe_table: no {missing[0]}")
    rows = probe_rows(results)
    with tempfile.TemporaryDirectory() as tmp:
        files = _metrics_files(a.runs, Path(tmp))
        for r in rows:
            r["stage"] = stage_metrics(r, files)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "probes.json").write_text(json.dumps({"source": str(results), "rows": rows},
                                                  indent=1))
    plot(a.task, rows, a.out / "probes.png")
    text = render(a.task, rows)
    (a.out / "probes.md").write_text(text)
    print(text, end="")


if __name__ == "__main__":
    main()
