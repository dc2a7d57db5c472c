"""experiments/temperature_phase.py: a variant's chunks beside its agent's curve at the same env
steps, the agent's first cooled chunk, and the refusal of folders without such a cell."""

from __future__ import annotations

import json

import pytest
from experiment_scripts import load_experiment

phase = load_experiment("temperature_phase")


def _metrics(path, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def _cell(root, name="dense_ant_s5", seeds=2):
    """paper_tables.py's layout: the agent in <cell>/agent, constraint only in its lane, UTILITY
    in <cell>+utility/improve. The agent's curve has 6 chunks on the grid 10 + 5k; the
    variants' 2 chunks sit on its first two points; the agent's alpha halves each chunk."""
    (root / name).mkdir(parents=True)
    (root / name / "config.json").write_text(json.dumps({"task": "ant"}))
    _metrics(root / name / "agent" / "metrics.jsonl",
             [{"seed": s, "chunk": c, "env_steps": 10 + 5 * c, "eval_return": 10.0 * c + s,
               "alpha": 0.8 / 2 ** c} for c in range(6) for s in range(seeds)])
    for m, sub in (("constraint-only", "constraint-only"), ("utility", "improve")):
        lane = root / f"{name}+{m}"
        lane.mkdir()
        (lane / "config.json").write_text(json.dumps({"task": "ant"}))
        _metrics(lane / sub / "metrics.jsonl",
                 [{"seed": s, "chunk": c, "env_steps": 10 + 5 * c, "eval_return": -1.0 * c + s,
                   "alpha": 0.5} for c in range(2) for s in range(seeds)])


def test_variant_chunks_are_paired_with_the_agent_at_the_same_env_steps(tmp_path):
    _cell(tmp_path)
    res = phase.analyse([tmp_path], alpha_below=0.06)
    c = res["cells"]["dense_ant_s5"]
    # alpha 0.8 / 2^c first below 0.06 at chunk 4 (0.05), env steps 30, return 40.5 (seed mean)
    assert c["agent_cooled"]["env_steps"] == 30
    assert c["agent_cooled"]["eval_return"] == pytest.approx(40.5)
    assert c["agent_final"]["env_steps"] == 35
    rows = {(r["method"], r["env_steps"]): r for r in c["rows"]}
    assert set(rows) == {(m, s) for m in ("constraint-only", "utility") for s in (10, 15)}
    r = rows[("utility", 15)]
    assert (r["eval_return"], r["alpha"]) == (pytest.approx(-0.5), pytest.approx(0.5))
    assert (r["agent_eval_return"], r["agent_alpha"]) == (pytest.approx(10.5), 0.4)
    assert "| utility | 15 | -0.5 | 0.500 | 10.5 | 0.400 |" in phase.markdown(res)


def test_a_cell_whose_agent_never_cools_says_so_and_folders_without_a_cell_are_refused(tmp_path):
    _cell(tmp_path / "runs")
    res = phase.analyse([tmp_path / "runs"], alpha_below=0.001)
    assert res["cells"]["dense_ant_s5"]["agent_cooled"] is None
    assert "first below 0.001: never" in phase.markdown(res)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no cell with a variant from pi_hat"):
        phase.analyse([tmp_path / "empty"])


def test_main_writes_json_and_tables_and_refuses_a_missing_source(tmp_path):
    _cell(tmp_path / "runs")
    res = phase.main([str(tmp_path / "runs"), "--out", str(tmp_path / "out")])
    assert json.loads((tmp_path / "out" / "temperature_phase.json").read_text()) == \
        json.loads(json.dumps(res))
    assert "### dense_ant_s5" in (tmp_path / "out" / "temperature_phase.md").read_text()
    with pytest.raises(SystemExit, match="does not exist"):
        phase.main([str(tmp_path / "nowhere")])
