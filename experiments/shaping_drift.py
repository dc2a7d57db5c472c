"""Does a shaped variant lose return in proportion to how far its shaping has drifted from r?

Reads the per-chunk metrics of the improvement runs that ``experiments/paper_tables.py`` kept
(a device call's ``runs.tgz``, or its unpacked folder) and pairs each shaped variant (UTILITY,
shaping only, shaping without r - r_hat) with *constraint only* of the same cell, seed and
chunk: both start from the same pi_hat on the same agent, so their difference in ground-truth
evaluation return, the *gap*, is what the learned shaping r_theta did (for UTILITY, the only
difference; shaping only and shaping without r - r_hat also drop the constraint). The *drift*
is the chunk's |mean of r_theta - r| per step over the inner SAC's batches (the metric
``shaping_minus_r``), or with ``--drift size`` the mean of |r_theta - r| (``shaping_abs_minus_r``,
recorded by runs of later commits).

For each task and for all cells together it reports the correlation of gap and drift after the
mean of each cell and chunk is taken out (so that the stage's own course over chunks, which
moves both, is not counted), with a 95% bootstrap CI that resamples seeds within each cell (the
three variants and four chunks of a seed are not independent); and the mean gap of the last
chunk's runs whose drift is below and above ``--threshold``.

    python experiments/shaping_drift.py results/gpu_h100_s43/runs.tgz \\
        results/gpu_h200_s44/runs.tgz results/gpu_h200_s45/runs.tgz \\
        --only delayed_hopper_s5 delayed_walker2d_s5 delayed_halfcheetah_s5 delayed_ant_s5 \\
        --out results/shaping_drift

writes ``shaping_drift.json``, ``shaping_drift.md`` and ``shaping_drift.png`` (gap against drift,
one panel per task) under ``--out``. A cell without a constraint-only run, or without any shaped
variant, is named in the JSON's ``skipped``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling scripts, when imported
from archive import resolve  # noqa: E402

SHAPED = ("utility", "shaping-only", "shaping-no-diff")
"""The variants whose reward is r_theta (``--methods`` names of paper_tables.py)."""

REFERENCE = "constraint-only"
"""The variant each shaped one is paired with: the same stage on r, with the constraint."""

SUBDIR = {"utility": "improve"}
"""Sub-folder of a method's run directory that holds its metrics, where it is not its name."""


def read_metrics(path: Path) -> dict[tuple[int, int], dict]:
    """{(seed, chunk): record} of one ``metrics.jsonl`` (the last record of a key wins, as when a
    resumed run rewrote a chunk)."""
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            out[(int(r["seed"]), int(r["chunk"]))] = r
    return out


def unpack_runs(src: Path, dest: Path, names: tuple[str, ...]) -> Path:
    """The folder of runs that ``src`` is: ``src`` itself, or for a runs.tgz the folder ``dest``
    into which its regular files named one of ``names`` are unpacked (only what is read: the
    lanes also hold links to the shared agent, which a safe extraction refuses). An archived
    ``src`` (``experiments/archive.py``) is read from its restored copy."""
    src = resolve(src)
    if not src.is_file():
        return src
    with tarfile.open(src) as tf:
        keep = [m for m in tf.getmembers() if m.isfile() and Path(m.name).name in names]
        tf.extractall(dest, members=keep, filter="data")
    return dest


def unpack_sources(sources: list[Path], tmp: Path, names: tuple[str, ...],
                   prog: str) -> list[Path]:
    """:func:`unpack_runs` of each source into a folder of its own under ``tmp``; a source that
    does not exist ends the script (``prog`` names it)."""
    roots = []
    for i, src in enumerate(sources):
        real = resolve(src)
        if not real.exists():
            raise SystemExit(f"{prog}: {src} does not exist")
        roots.append(unpack_runs(real, tmp / str(i), names))
    return roots


def find_cells(root: Path) -> dict[str, dict]:
    """{cell name: {"task", "methods": {method: metrics path}, "run_id"}} of the run directories
    under ``root`` (paper_tables.py's ``--work`` layout): each method in its lane
    ``<cell>+<method>``, except the one that ran first, in ``<cell>`` itself (in a run from a
    bundle, a variant)."""
    cells: dict[str, dict] = {}
    for config in sorted(root.rglob("config.json")):
        d = config.parent
        if "+" in d.name:
            cell, method = d.name.rsplit("+", 1)
            candidates = [method]
        else:
            cell, candidates = d.name, [*SHAPED, REFERENCE]
        for method in candidates:
            metrics = d / SUBDIR.get(method, method) / "metrics.jsonl"
            if metrics.is_file():
                task = json.loads(config.read_text())["task"]
                run_id = d / "paper_run_id"
                c = cells.setdefault(cell, {"task": task, "methods": {}, "run_id": (
                    run_id.read_text().strip() if run_id.is_file() else None)})
                c["methods"][method] = metrics
    return cells


MEASURES = {"offset": "shaping_minus_r", "size": "shaping_abs_minus_r"}
"""What ``--drift`` measures: the absolute mean offset |mean(r_theta - r)| (every run), or the
mean size mean|r_theta - r| (runs from the commit that added the metric on), which also sees a
shaping that reshapes r without moving its mean."""

LABELS = {"offset": "|mean(r_theta - r)|", "size": "mean|r_theta - r|"}
"""How the table and the figure name each measure."""


def paired_rows(cell: dict, measure: str = "offset") -> list[dict]:
    """One row per (shaped variant, seed, chunk) that constraint only also ran: its gap (the
    variant's evaluation return minus constraint only's), offset (shaping_minus_r, signed) and
    drift (``measure``: the offset's absolute value, or shaping_abs_minus_r)."""
    ref = read_metrics(cell["methods"][REFERENCE])
    rows = []
    for m in SHAPED:
        if m not in cell["methods"]:
            continue
        for key, r in sorted(read_metrics(cell["methods"][m]).items()):
            if key in ref:
                if measure == "size" and MEASURES["size"] not in r:
                    raise SystemExit(
                        f"shaping_drift: {cell['methods'][m]} has no {MEASURES['size']} (a run "
                        "from before the metric was added); use --drift offset")
                drift = (abs(float(r["shaping_minus_r"])) if measure == "offset"
                         else float(r[MEASURES["size"]]))
                rows.append({"method": m, "seed": key[0], "chunk": key[1],
                             "gap": float(r["eval_return"]) - float(ref[key]["eval_return"]),
                             "drift": drift,
                             "offset": float(r["shaping_minus_r"]),
                             "return": float(r["eval_return"])})
    return rows


def within_chunk_corr(rows: list[dict]) -> float:
    """Pearson correlation of gap and drift after subtracting each (cell, chunk) group's means;
    NaN when either is constant."""
    g, d = [], []
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["cell"], r["chunk"]), []).append(r)
    for v in groups.values():
        gv = np.array([r["gap"] for r in v])
        dv = np.array([r["drift"] for r in v])
        g.extend(gv - gv.mean())
        d.extend(dv - dv.mean())
    g, d = np.asarray(g), np.asarray(d)
    if len(g) < 3 or g.std() == 0 or d.std() == 0:
        return float("nan")
    return float(np.corrcoef(g, d)[0, 1])


def seed_bootstrap_ci(rows: list[dict], *, n_boot: int = 2000, level: float = 0.95,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile CI of :func:`within_chunk_corr` over resamples that draw, in each cell, as many
    seeds as it has, with replacement, and keep all rows of each drawn seed."""
    rng = np.random.default_rng(seed)
    by_seed: dict = {}
    for r in rows:
        by_seed.setdefault(r["cell"], {}).setdefault(r["seed"], []).append(r)
    stats = []
    for _ in range(n_boot):
        sample = []
        for seeds in by_seed.values():
            keys = list(seeds)
            for k in rng.choice(len(keys), len(keys)):
                sample.extend(seeds[keys[k]])
        c = within_chunk_corr(sample)
        if np.isfinite(c):
            stats.append(c)
    if not stats:
        return float("nan"), float("nan")
    lo, hi = np.percentile(stats, [100 * (1 - level) / 2, 100 * (1 + level) / 2])
    return float(lo), float(hi)


def _last_chunk_rows(rows: list[dict]) -> list[dict]:
    """The rows of each cell's last chunk."""
    last = {}
    for r in rows:
        last[r["cell"]] = max(last.get(r["cell"], -1), r["chunk"])
    return [r for r in rows if r["chunk"] == last[r["cell"]]]


def last_chunk_split(rows: list[dict], threshold: float) -> dict:
    """Mean gap (and count) of the rows of each cell's last chunk with drift below / at or above
    ``threshold`` ("below", "above"), and with the signed offset r_theta - r at or below
    -``threshold`` / at or above +``threshold`` ("negative", "positive")."""
    last = _last_chunk_rows(rows)
    out = {}
    for name, keep in (("below", lambda r: r["drift"] < threshold),
                       ("above", lambda r: r["drift"] >= threshold),
                       ("negative", lambda r: r["offset"] <= -threshold),
                       ("positive", lambda r: r["offset"] >= threshold)):
        gaps = [r["gap"] for r in last if keep(r)]
        out[name] = {"n": len(gaps), "mean_gap": float(np.mean(gaps)) if gaps else None}
    return out


def summarise(rows: list[dict], threshold: float, n_boot: int) -> dict:
    """The statistics of one group of rows (a task, or all)."""
    lo, hi = seed_bootstrap_ci(rows, n_boot=n_boot)
    return {"rows": len(rows), "cells": sorted({r["cell"] for r in rows}),
            "seeds": len({(r["cell"], r["seed"]) for r in rows}),
            "corr_within_chunk": within_chunk_corr(rows), "corr_ci95": [lo, hi],
            "last_chunk": last_chunk_split(rows, threshold),
            "mean_drift_last_chunk": float(np.mean([r["drift"] for r in _last_chunk_rows(rows)]))}


def _fmt(x) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:+.1f}"


def markdown(result: dict) -> str:
    """The table of ``shaping_drift.md``."""
    lines = ["Gap = shaped variant's evaluation return - constraint only's (same cell, seed,",
             f"chunk); drift = {LABELS[result['drift']]} per step; t = {result['threshold']}.", "",
             "| task | seeds | rows | corr(gap, drift) within chunk [95% CI] | last chunk: "
             "mean gap (n), drift < t | drift >= t | offset <= -t | offset >= +t "
             "| last chunk's mean drift |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, s in result["groups"].items():
        lo, hi = s["corr_ci95"]
        split = " | ".join(f"{_fmt(v['mean_gap'])} ({v['n']})" for v in s["last_chunk"].values())
        lines.append(f"| {name} | {s['seeds']} | {s['rows']} | {s['corr_within_chunk']:+.2f} "
                     f"[{lo:+.2f}, {hi:+.2f}] | {split} | {s['mean_drift_last_chunk']:.2f} |")
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path, measure: str = "offset") -> None:
    """Gap against drift, one panel per task, a marker per variant, colour by chunk."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows})
    top = max(max(r["chunk"] for r in rows), 1)
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.6 * len(tasks) + 1, 3.4), squeeze=False,
                             layout="constrained")
    markers = {"utility": "o", "shaping-only": "s", "shaping-no-diff": "^"}
    for ax, task in zip(axes[0], tasks, strict=True):
        for m, mk in markers.items():
            rs = [r for r in rows if r["task"] == task and r["method"] == m]
            if rs:
                sc = ax.scatter([r["drift"] for r in rs], [r["gap"] for r in rs], marker=mk,
                                c=[r["chunk"] for r in rs], cmap="viridis", vmin=0, vmax=top,
                                s=22, label=m)
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_title(task)
        ax.set_xlabel(f"drift {LABELS[measure]} per step")
    axes[0][0].set_ylabel("return - constraint only's")
    axes[0][0].legend(fontsize=7)
    fig.colorbar(sc, ax=axes[0].tolist(), label="chunk", ticks=range(top + 1), shrink=0.9)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def analyse(roots: list[Path], *, only: list[str] | None = None, threshold: float = 1.0,
            measure: str = "offset", n_boot: int = 2000) -> dict:
    """The whole analysis of the run folders ``roots`` (``only``: keep these cell names;
    ``measure``: a key of :data:`MEASURES`)."""
    if measure not in MEASURES:
        raise ValueError(f"measure must be one of {sorted(MEASURES)}, not {measure!r}")
    rows, skipped, tasks = [], [], set()
    # A run in several roots (each runs.tgz of a warm machine holds the earlier calls' runs
    # too) counts once: the last root's copy, the latest state of its runs. Cells of the same
    # name from other runs (paper_run_id) are kept apart.
    cells = {(name, cell["run_id"]): cell for root in roots
             for name, cell in find_cells(root).items()}
    names = [name for name, _ in cells]
    for (name, run_id), cell in cells.items():
        if names.count(name) > 1:
            name = f"{name}@{run_id}"
        if only is not None and name not in only:
            continue
        if REFERENCE not in cell["methods"] or not set(SHAPED) & set(cell["methods"]):
            skipped.append({"cell": name, "methods": sorted(cell["methods"])})
            continue
        for r in paired_rows(cell, measure):
            rows.append({**r, "cell": name, "task": cell["task"]})
        tasks.add(cell["task"])
    if not rows:
        raise SystemExit("shaping_drift: no cell with constraint only and a shaped variant in "
                         f"{[str(r) for r in roots]} (only={only}); give paper_tables.py run "
                         "folders or a device call's runs.tgz")
    groups = {t: summarise([r for r in rows if r["task"] == t], threshold, n_boot)
              for t in sorted(tasks)}
    if len(groups) > 1:
        groups["all"] = summarise(rows, threshold, n_boot)
        # UTILITY against constraint only differs in the shaping alone
        for m in SHAPED:
            rs = [r for r in rows if r["method"] == m]
            if rs:
                groups[f"all: {m}"] = summarise(rs, threshold, n_boot)
    return {"threshold": threshold, "drift": measure, "groups": groups, "skipped": skipped,
            "rows": rows}


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point: analyse, then write the JSON, the table and the figure."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="runs.tgz files of device calls, or folders of paper_tables.py runs")
    p.add_argument("--only", nargs="+", default=None, help="cell names to keep (default: all)")
    p.add_argument("--threshold", type=float, default=1.0,
                   help="drift (per step) that splits the last chunk's runs")
    p.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--drift", choices=sorted(MEASURES), default="offset",
                   help="offset: |mean(r_theta - r)|; size: mean|r_theta - r| (newer runs)")
    p.add_argument("--out", type=Path, default=Path("results/shaping_drift"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        roots = unpack_sources(args.runs, Path(tmp), ("metrics.jsonl", "config.json"),
                               "shaping_drift")
        result = analyse(roots, only=args.only, threshold=args.threshold, n_boot=args.n_boot,
                         measure=args.drift)
    result["sources"] = [str(s) for s in args.runs]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "shaping_drift.json").write_text(json.dumps(result, indent=1))
    (args.out / "shaping_drift.md").write_text(markdown(result))
    plot(result["rows"], args.out / "shaping_drift.png", args.drift)
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
