"""experiments/paper_tables.py: one cell is run once, recorded with its agent, skipped when done,
and rendered with the statistics."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("paper_tables", ROOT / "experiments" / "paper_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_cell_is_recorded_skipped_when_done_and_rendered(tmp_path, capsys):
    pt = _load()
    out, work = tmp_path / "paper", tmp_path / "work"
    argv = ["--task", "point_mass", "--setting", "delayed", "--methods", "sac", "constraint-only",
            "--seeds", "2", "--preset", "tiny", "--out", str(out), "--work", str(work), "--",
            "--no-progress", "--episode-length", "10", "--delay", "5"]
    pt.main(argv)
    data = json.loads((out / "delayed_point_mass.json").read_text())
    (run,) = data["runs"]
    assert set(run["methods"]) == {"sac", "constraint-only"}
    assert len(run["agent"]) == 2 and all(len(v["final_per_seed"]) == 2
                                          for v in run["methods"].values())
    assert run["commit"] and "--methods sac constraint-only" in run["command"]
    assert not work.exists()  # run directories are removed unless --keep
    pt.main(argv)  # both methods recorded: nothing runs, nothing is appended
    assert len(json.loads((out / "delayed_point_mass.json").read_text())["runs"]) == 1
    capsys.readouterr()
    pt.main(["--render", "--out", str(out)])
    md = capsys.readouterr().out
    row = next(ln for ln in md.splitlines() if ln.startswith("| point_mass") and "Table 2" not in ln)
    assert "±" in row and "vs agent" in row
    assert "### Table 10" in md and (out / "tables.md").exists()


def test_cell_shows_paired_differences_and_drops_a_percentage_of_an_agent_at_zero():
    pt = _load()
    from utility_jax.report.stats import summarise_cell

    strong = {"final": [60.0, 70.0, 80.0], "agent": [40.0, 50.0, 45.0], "continued": [41., 52., 40.]}
    txt = pt.cell_text(strong)
    s = summarise_cell(strong["final"], strong["agent"], strong["continued"])
    assert f"{s['vs_agent']['mean_diff']:+.1f} [{s['vs_agent']['ci'][0]:+.1f}" in txt
    assert "vs continued" in txt and f"({s['vs_agent']['rel_pct']:+.0f}%)" in txt
    lo, hi = s["ci95"]
    assert txt.startswith(f"70.0 ± 10.0 [{lo:.1f}, {hi:.1f}]")
    # An agent whose mean is within one std of 0: the difference stays, the percentage goes.
    weak = {"final": [27.2, -63.5, -31.2], "agent": [-6.9, 0.5, 0.0], "continued": None}
    txt = pt.cell_text(weak)
    assert "vs agent" in txt and "%" not in txt and "vs continued" not in txt
    assert pt.cell_text(weak, is_agent=True).count("[") == 1
