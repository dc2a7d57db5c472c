"""The PPO / TD3 throughput benchmark script runs end to end with its tiny CPU flags."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest


@pytest.mark.slow
def test_ppo_td3_benchmark_tiny_on_point_mass(tmp_path):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "ppo_td3_throughput.py"
    spec = importlib.util.spec_from_file_location("ppo_td3_throughput", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    res = mod.main(["--task", "point_mass", "--tiny", "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["completed_parts"] == ["raw_env", "ppo_ours", "td3_ours", "sac_ours"]
    for part in ("ppo_ours", "td3_ours", "sac_ours"):
        for k in ("env_steps_per_s", "grad_updates_per_s"):
            v = saved[part][k]
            assert math.isfinite(v) and v > 0, (part, k, v)
    assert math.isfinite(saved["ppo_ours"]["env_steps_per_s_excl_eval"])
    assert saved["ppo_ours"]["env_steps_per_chunk"] == 2 * 64 * 10  # tiny: iterations x envs x unroll
    for k in ("ratio_ppo_ours_vs_brax", "ratio_ppo_ours_vs_brax_incl_eval",
              "ratio_td3_vs_sac_env_steps", "ratio_td3_vs_sac_grad_updates",
              "ratio_ppo_ours_to_raw_wrapped_env"):
        assert k in saved, k
    assert saved["ratio_ppo_ours_vs_brax"] is None  # no Brax env for the probe task
    assert "no Brax env" in saved["brax_skipped"]
    assert saved["ratio_td3_vs_sac_env_steps"] > 0
    assert res["ratio_td3_vs_sac_env_steps"] == saved["ratio_td3_vs_sac_env_steps"]
    for k in ("device", "jax", "ppo_config", "offpolicy_config"):
        assert saved[k], k
