"""benchmarks/misleading_memory.py: scoring pairs in batches shrinks the program's largest array
in proportion, and each row is written."""

from __future__ import annotations

import json

import pytest
from experiment_scripts import load_benchmark


def test_batches_shrink_the_largest_array_in_proportion(tmp_path):
    mod = load_benchmark("misleading_memory")
    out = tmp_path / "m.json"
    res = mod.main(["--pairs", "64", "--seeds", "2", "--pair-batches", "0", "16",
                    "--hidden", "32", "32", "--members", "2", "--actor-hidden", "4", "--run",
                    "--out", str(out)])
    rows = {r["pair_batch"]: r for r in json.loads(out.read_text())["rows"]}
    assert rows.keys() == {0, 16} and res["rows"][0]["pair_batch"] == 0
    # [seeds, members, pairs, 81 candidates, 32 units] float32: 64 pairs, then 16.
    assert rows[0]["largest_array_gib"] * 2**30 == pytest.approx(2 * 2 * 64 * 81 * 32 * 4)
    assert rows[16]["largest_array_gib"] == pytest.approx(rows[0]["largest_array_gib"] / 4)
    assert all(r["run_s"] > 0 and r["compile_s"] > 0 for r in rows.values())


def test_largest_array_reads_stablehlo_types():
    mod = load_benchmark("misleading_memory")
    text = "%0 = op : (tensor<2x3xf32>) -> tensor<4x5x6xbf16>\n %1 : tensor<10xi32>"
    assert mod.largest_array_bytes(text) == (4 * 5 * 6 * 2, "4x5x6xbf16")
