"""Does UTILITY's stage re-run its agent's own high-temperature phase?

Every variant that starts from pi_hat (UTILITY, shaping only, constraint only, shaping without
r - r_hat, RICE+constraint) runs an inner SAC whose temperature is learned from ``init_alpha``
(1 by default), as the agent's own SAC was from scratch. This script sets each variant's
per-chunk evaluation return and temperature beside the agent's training curve at the same
number of env steps (both curves are on the grid learning_starts + k x chunk), and says when the
agent's temperature first fell below ``--alpha-below`` and what the agent scored there: if the
stage's whole budget ends before that point, the stage has been given only the part of SAC's
course that the agent itself spent below its final return.

Reads the run directories that ``experiments/paper_tables.py`` kept (a device call's
``runs.tgz``, or its unpacked folder), as ``experiments/shaping_drift.py`` does:

    python experiments/temperature_phase.py results/gpu_h100_s43/runs.tgz \\
        results/gpu_h200_s44/runs.tgz results/gpu_h200_s45/runs.tgz \\
        results/gpu_h200_s59/runs_dense_ant.tgz --out results/temperature_phase

writes ``temperature_phase.json`` and ``temperature_phase.md`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling scripts, when imported
from shaping_drift import find_cells, read_metrics, unpack_sources  # noqa: E402

FROM_PI_HAT = ("utility", "shaping-only", "constraint-only", "shaping-no-diff",
               "rice-constraint")
"""The --methods names of the variants whose inner SAC starts from pi_hat."""


def chunk_means(metrics: dict[tuple[int, int], dict]) -> list[dict]:
    """Per chunk, in order: env steps and the seed means of eval_return and alpha."""
    by_chunk: dict[int, list[dict]] = {}
    for (_, c), r in sorted(metrics.items()):
        by_chunk.setdefault(c, []).append(r)
    return [{"chunk": c, "env_steps": int(rs[0]["env_steps"]), "seeds": len(rs),
             "eval_return": float(np.mean([r["eval_return"] for r in rs])),
             "alpha": float(np.mean([r["alpha"] for r in rs]))}
            for c, rs in sorted(by_chunk.items())]


def agent_metrics(cell_dir: Path) -> Path | None:
    """The agent's metrics.jsonl of a cell: in the cell's own folder, else in any lane."""
    own = cell_dir / "agent" / "metrics.jsonl"
    if own.is_file():
        return own
    lanes = sorted(cell_dir.parent.glob(f"{cell_dir.name}+*/agent/metrics.jsonl"))
    return lanes[0] if lanes else None


def cell_rows(agent: list[dict], variants: dict[str, list[dict]], alpha_below: float) -> dict:
    """The agent's and each variant's curves on the variants' env-step grid, and the agent's
    first chunk with alpha below ``alpha_below``."""
    by_steps = {a["env_steps"]: a for a in agent}
    cooled = next((a for a in agent if a["alpha"] < alpha_below), None)
    rows = []
    for m, curve in variants.items():
        for v in curve:
            a = by_steps.get(v["env_steps"])
            rows.append({"method": m, **v,
                         "agent_eval_return": None if a is None else a["eval_return"],
                         "agent_alpha": None if a is None else a["alpha"]})
    return {"agent_final": agent[-1], "agent_cooled": cooled, "rows": rows}


def analyse(roots: list[Path], alpha_below: float = 0.05) -> dict:
    """{cell: cell_rows(...)} of every cell under ``roots`` with a pi_hat variant and an agent
    curve (a cell in several roots: the last root's copy)."""
    cells = {}
    for root in roots:
        for name, cell in find_cells(root).items():
            variants = {m: chunk_means(read_metrics(p)) for m, p in cell["methods"].items()
                        if m in FROM_PI_HAT}
            lane = next(iter(cell["methods"].values())).parents[1]
            agent_path = agent_metrics(lane.parent / name)
            if variants and agent_path is not None:
                agent = chunk_means(read_metrics(agent_path))
                cells[name] = {"task": cell["task"], **cell_rows(agent, variants, alpha_below)}
    if not cells:
        raise SystemExit(f"temperature_phase: no cell with a variant from pi_hat and the agent's "
                         f"metrics under {[str(r) for r in roots]}; give paper_tables.py run "
                         "folders or a device call's runs.tgz")
    return {"alpha_below": alpha_below, "cells": cells}


def _f(x, digits=1) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def markdown(result: dict) -> str:
    """One table per cell: each variant's chunk beside the agent's curve at those env steps."""
    lines = []
    for name, c in result["cells"].items():
        fin, cool = c["agent_final"], c["agent_cooled"]
        cooled = ("never" if cool is None else
                  f"at {cool['env_steps']:,} env steps (return {_f(cool['eval_return'])})")
        lines += [f"### {name}", "",
                  f"agent's final: return {_f(fin['eval_return'])}, alpha {_f(fin['alpha'], 3)} "
                  f"at {fin['env_steps']:,} env steps; its alpha first below "
                  f"{result['alpha_below']}: {cooled}", "",
                  "| variant | env steps | return | alpha | agent's return there | agent's alpha "
                  "there |", "|---|---|---|---|---|---|"]
        for r in c["rows"]:
            lines.append(f"| {r['method']} | {r['env_steps']:,} | {_f(r['eval_return'])} | "
                         f"{_f(r['alpha'], 3)} | {_f(r['agent_eval_return'])} | "
                         f"{_f(r['agent_alpha'], 3)} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    """CLI entry point: analyse, then write the JSON and the tables."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="runs.tgz files of device calls, or folders of paper_tables.py runs")
    p.add_argument("--alpha-below", type=float, default=0.05,
                   help="the temperature below which the agent counts as cooled")
    p.add_argument("--out", type=Path, default=Path("results/temperature_phase"))
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        roots = unpack_sources(args.runs, Path(tmp), ("metrics.jsonl", "config.json"),
                               "temperature_phase")
        result = analyse(roots, args.alpha_below)
    result["sources"] = [str(s) for s in args.runs]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "temperature_phase.json").write_text(json.dumps(result, indent=1))
    (args.out / "temperature_phase.md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
