"""The explanation benchmark script runs end to end with its tiny CPU flags."""

from __future__ import annotations

import json

import pytest
from experiment_scripts import load_benchmark


@pytest.mark.slow
def test_explain_benchmark_tiny_on_point_mass(tmp_path):
    mod = load_benchmark("explain_throughput")
    out = tmp_path / "bench.json"
    res = mod.main(["--task", "point_mass", "--tiny", "--episode-length", "20", "--num-demos", "3",
                    "--fidelity-rollouts", "4", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["explain_env_step_sites"] == 5
    for k in ("explain_wall_s", "mc_env_steps_per_s", "raw_wrapped_env_steps_per_s",
              "mc_over_raw_wrapped", "fidelity"):
        assert k in saved, k
    assert 0.0 <= saved["fidelity"]["fraction_best_higher"] <= 1.0
    assert saved["mc_width"] == res["mc_width"] > 0
    assert (tmp_path / "bench_report" / "explanation.json").is_file()
