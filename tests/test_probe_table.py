"""experiments/probe_table.py: every probe record paired with its agent's SAC continued."""

from __future__ import annotations

import json
import os
import tarfile

import numpy as np
import pytest
from experiment_scripts import load_experiment

probe = load_experiment("probe_table")


def _method(final, curve):
    return {"label": "x", "final_per_seed": final, "wall_s": 1.0,
            "curve": {"env_steps": [10, 20], "eval_per_seed": curve}}


def _records(path):
    """An agent run with SAC continued and constraint only, and a run from its bundle with
    UTILITY at --theta-lr 1e-4 (paired with the first run's SAC continued by agent_run)."""
    base = {"device": "GPU", "concurrent": 2, **{k: None for k in probe.PROBE_OPTIONS}}
    runs = [
        {**base, "run": "cell-0123abcd", "methods": {
            "sac": _method([10.0, 20.0, 30.0], [[1, 10], [2, 20], [3, 30]])}},
        {**base, "run": "cell-0123abcd", "methods": {
            "constraint-only": _method([11.0, 19.0, 33.0], [[5, 11], [6, 19], [7, 33]])}},
        {**base, "run": "probe-89abcdef", "agent_run": "cell-0123abcd", "theta_lr": 1e-4,
         "methods": {"utility": _method([4.0, 26.0, 27.0], [[0, 4], [1, 26], [2, 27]])}},
    ]
    path.write_text(json.dumps({"task": "hopper", "setting": "delayed", "runs": runs}))
    return path


def _metrics(d, rows):
    d.mkdir(parents=True)
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _chunk(seed, chunk, alpha, entropy, length, shaping=0.0):
    return {"seed": seed, "chunk": chunk, "alpha": alpha, "entropy": entropy,
            "eval_length": length, "eval_return": 1.0, "shaping_minus_r": shaping}


def test_rows_pair_each_record_with_its_agents_sac_continued(tmp_path):
    rows = probe.probe_rows(_records(tmp_path / "delayed_hopper.json"))
    assert [(r["method"], r["options"]) for r in rows] == [
        ("constraint-only", "defaults"), ("utility", "--theta-lr 0.0001")]
    co, ut = rows
    assert co["vs_continued"] == pytest.approx(1.0)  # (1 - 1 + 3) / 3
    assert ut["vs_continued"] == pytest.approx((-6 + 6 - 3) / 3)
    assert ut["agent_run"] == "cell-0123abcd" and ut["continued_mean"] == pytest.approx(20.0)
    lo, hi = ut["vs_continued_ci"]
    assert -6 <= lo <= ut["vs_continued"] <= hi <= 6
    assert ut["curve_mean"] == pytest.approx([1.0, 19.0])
    assert ut["mean"] == pytest.approx(19.0) and ut["std"] == pytest.approx(np.std(
        [4, 26, 27], ddof=1))


def test_word_valued_options_are_labelled_as_typed():
    """--improve-init-alpha agent and --irl-objective episode are words, not numbers."""
    none = {k: None for k in probe.PROBE_OPTIONS}
    assert probe.option_label(none) == "defaults"
    assert probe.option_label({**none, "improve_init_alpha": "agent", "irl_reward_lr": 1e-4,
                               "irl_objective": "episode"}) == (
        "--improve-init-alpha agent --irl-objective episode --irl-reward-lr 0.0001")


def test_a_record_without_its_agents_sac_continued_is_refused(tmp_path):
    path = _records(tmp_path / "delayed_hopper.json")
    data = json.loads(path.read_text())
    data["runs"] = data["runs"][1:]
    path.write_text(json.dumps(data))
    with pytest.raises(SystemExit, match="no SAC continued of agent run cell-0123abcd"):
        probe.probe_rows(path)


def test_stage_metrics_come_from_the_lane_or_the_run_directory_of_a_tarball(tmp_path):
    src = tmp_path / "pw"
    # constraint only ran in the lane cell+constraint-only; UTILITY first, in probe itself
    _metrics(src / "cell+constraint-only" / "constraint-only", [
        _chunk(0, 0, 0.8, 1.8, 30), _chunk(1, 0, 0.7, 1.5, 40),
        _chunk(0, 1, 0.5, 0.2, 90), _chunk(1, 1, 0.4, 0.1, 100)])
    _metrics(src / "probe" / "improve", [
        _chunk(0, 0, 0.1, -0.5, 20, -3.0), _chunk(0, 1, 0.1, -1.0, 10, -2.0)])
    os.symlink("/nonexistent/agent", src / "cell+constraint-only" / "agent")
    tgz = tmp_path / "runs.tgz"
    with tarfile.open(tgz, "w:gz") as tar:  # with the lane's absolute link, as on the device
        tar.add(src, arcname=".")
    out = tmp_path / "out"
    probe.main([str(_write_dir(tmp_path)), "--task", "hopper", "--runs", str(tgz),
                "--out", str(out)])
    got = {r["method"]: r["stage"] for r in json.loads((out / "probes.json").read_text())["rows"]}
    assert got["constraint-only"] == {"alpha_first": [0.7, 0.8], "entropy_first": [1.5, 1.8],
                                      "eval_length_last": 95.0}
    assert got["utility"]["shaping_minus_r_last"] == pytest.approx(-2.0)
    assert got["utility"]["eval_length_last"] == pytest.approx(10.0)
    assert (out / "probes.png").stat().st_size > 1000
    md = (out / "probes.md").read_text()
    assert "| UTILITY | --theta-lr 0.0001 | GPU | 4.0 / 26.0 / 27.0 |" in md
    assert "0.7 to 0.8" in md and "-2.00" in md


def _write_dir(tmp_path):
    d = tmp_path / "probes"
    d.mkdir()
    _records(d / "delayed_hopper.json")
    return d


def test_missing_inputs_say_what_to_give(tmp_path):
    with pytest.raises(SystemExit, match="no .*delayed_ant.json"):
        probe.main([str(_write_dir(tmp_path)), "--task", "ant", "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="no .*none.tgz"):
        probe.main([str(tmp_path / "probes"), "--task", "hopper", "--runs",
                    str(tmp_path / "none.tgz"), "--out", str(tmp_path / "o")])
