"""experiments/baseline_curves.py: the plateau statistics recover a known tail mean, spread and
slope, and refuse a curve too short to have a tail; the script writes a complete curve JSON and
skips a setting that is done."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from experiment_scripts import load_experiment


def test_tail_stats_recover_slope_mean_and_seed_spread():
    bc = load_experiment("baseline_curves")
    steps = np.arange(1, 41) * 50_000                        # 40 chunks, 50k env steps each
    offsets = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])          # seed-to-seed spread, std = 1.58
    ramp = 30.0 * steps / 1e6                                # 30 return per 1M env steps
    curves = ramp[None, :] + offsets[:, None]
    t = bc.tail_stats(curves, steps)
    assert t["tail_chunks"] == 10 and t["tail_from_env_steps"] == int(steps[-10])
    np.testing.assert_allclose(t["tail_slope_per_1m"], 30.0, rtol=1e-6)
    np.testing.assert_allclose(t["tail_mean"], ramp[-10:].mean(), rtol=1e-9)
    np.testing.assert_allclose(t["tail_std"], offsets.std(ddof=1), rtol=1e-9)
    flat = bc.tail_stats(np.ones((3, 8)) * 5.0, steps[:8])   # a plateau: zero slope, zero spread
    assert abs(flat["tail_slope_per_1m"]) < 1e-9 and flat["tail_std"] == 0.0


def test_tail_stats_need_two_chunks():
    bc = load_experiment("baseline_curves")
    with pytest.raises(ValueError, match="at least 2 chunks"):
        bc.tail_stats(np.zeros((5, 1)), np.array([61440]))


def test_script_writes_curves_with_tail_stats_and_skips_when_done(tmp_path, monkeypatch, capsys):
    """The script the GPU call runs: 2 vmapped seeds x 3 chunks on the point mass (tiny preset)
    give a complete JSON with per-seed curves and plateau statistics; a second call skips it."""
    bc = load_experiment("baseline_curves")
    argv = ["baseline_curves.py", "--task", "point_mass", "--preset", "tiny", "--seeds", "2",
            "--env-steps", "68", "--settings", "0", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv)
    bc.main()
    r = json.loads((tmp_path / "sac_point_mass_dense.json").read_text())
    assert r["complete"] and r["chunks_done"] == 3 and r["seeds"] == [0, 1]
    assert np.asarray(r["eval_return"]).shape == (2, 3) and len(r["env_steps"]) == 3
    t = bc.tail_stats(r["eval_return"], r["env_steps"])
    assert {k: r[k] for k in t} == t
    assert not list(tmp_path.glob("*.partial.json"))
    capsys.readouterr()
    bc.main()
    assert "skip sac_point_mass_dense.json (exists): final" in capsys.readouterr().out


def test_plot_takes_a_partial_curve_only_where_no_complete_one_exists(tmp_path):
    """A call cut short leaves only ``.partial.json``: it is plotted, unless the same setting also
    has a complete ``.json`` (then the partial is a stale leftover and is not drawn)."""
    bc = load_experiment("baseline_curves")
    for name in ["sac_ant_dense.json", "sac_ant_dense.partial.json",
                 "sac_ant_delay20.partial.json", "sac_hopper_dense.json"]:
        (tmp_path / name).write_text("{}")
    names = [f.name for f in bc.curve_files(tmp_path, "ant")]
    assert names == ["sac_ant_delay20.partial.json", "sac_ant_dense.json"]
