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
