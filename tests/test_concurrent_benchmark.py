"""benchmarks/concurrent_processes.py: the overlap of N processes at once against one alone."""

from __future__ import annotations

import json

import pytest
from experiment_scripts import load_benchmark


def _bench():
    return load_benchmark("concurrent_processes")


def test_overlap_is_n_times_the_lone_wall_over_the_batch_wall_and_a_late_batch_is_skipped(
        tmp_path, monkeypatch):
    mod = _bench()
    walls = {1: 10.0, 4: 20.0, 8: 100.0}
    seen = []

    def fake_batch(n, argv, root):
        seen.append((n, argv))
        log = root / f"n{n}_0" / "log.txt"
        log.parent.mkdir(parents=True)
        log.write_text("[utility_jax] task=hopper delay=20 T=100 preset=gpu (gpu: NVIDIA H200) "
                       "seeds=5 on 1 device(s) -> x\n")
        return {"jobs": n, "wall_s": walls[n], "process_wall_s": [walls[n]] * n,
                "exit_codes": [0] * n}

    clock = iter([0.0, 10.0, 30.0])  # the start, then the budget checks before batches 2 and 3
    monkeypatch.setattr(mod, "batch", fake_batch)
    monkeypatch.setattr(mod.time, "perf_counter", lambda: next(clock))
    out = tmp_path / "conc.json"
    mod.main(["--jobs", "1", "4", "8", "--budget-s", "60", "--out", str(out)])
    res = json.loads(out.read_text())
    # 30 s left before the 8-process batch, under twice the 4-process batch's 20 s: skipped.
    assert [b["jobs"] for b in res["batches"]] == [1, 4] and [n for n, _ in seen] == [1, 4]
    assert res["batches"][0]["overlap"] == 1.0 and res["batches"][1]["overlap"] == 2.0
    assert res["device"] == "gpu: NVIDIA H200"
    argv = seen[0][1]
    assert "--agent-only" in argv and argv[argv.index("--total-env-steps") + 1] == "61440"


def test_jobs_must_start_with_the_lone_reference():
    with pytest.raises(SystemExit):
        _bench().main(["--jobs", "4", "8"])
