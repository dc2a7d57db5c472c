"""experiments/shaping_drift.py: pairing, the within-chunk correlation and its seed bootstrap."""

from __future__ import annotations

import json
import os
import tarfile

import numpy as np
import pytest
from experiment_scripts import load_experiment

drift = load_experiment("shaping_drift")


def _write_cell(root, cell, task, methods, seeds=5, chunks=4, *, rng=None, gap_fn=None,
                size_fn=None):
    """paper_tables.py's layout: <cell>+<method>/<sub>/metrics.jsonl and config.json. The
    reference returns 100 + chunk; a shaped variant's gap and offset come from gap_fn, and its
    shaping_abs_minus_r from size_fn(seed, chunk) where given (older runs lack it)."""
    rng = rng or np.random.default_rng(0)
    for m in methods:
        d = root / f"{cell}+{m}"
        sub = d / drift.SUBDIR.get(m, m)
        sub.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"task": task}))
        lines = []
        for s in range(seeds):
            for c in range(chunks):
                if m == drift.REFERENCE:
                    ret, off = 100.0 + c, 0.0
                else:
                    off, gap = gap_fn(s, c, rng)
                    ret = 100.0 + c + gap
                rec = {"seed": s, "chunk": c, "eval_return": ret, "shaping_minus_r": off}
                if size_fn is not None:
                    rec["shaping_abs_minus_r"] = 0.0 if m == drift.REFERENCE else size_fn(s, c)
                lines.append(json.dumps(rec))
        (sub / "metrics.jsonl").write_text("\n".join(lines) + "\n")


def test_gap_is_paired_difference_and_cells_without_reference_are_skipped(tmp_path):
    _write_cell(tmp_path, "a", "hopper", ["constraint-only", "utility"],
                gap_fn=lambda s, c, r: (-(s + 1.0), -3.0 * s))
    _write_cell(tmp_path, "b", "ant", ["utility", "shaping-only"],
                gap_fn=lambda s, c, r: (1.0, 0.0))
    res = drift.analyse([tmp_path], threshold=2.5, n_boot=50)
    assert res["skipped"] == [{"cell": "b", "methods": ["shaping-only", "utility"]}]
    rows = res["rows"]
    assert len(rows) == 5 * 4 and {r["method"] for r in rows} == {"utility"}
    for r in rows:
        assert r["gap"] == pytest.approx(-3.0 * r["seed"])
        assert r["offset"] == -(r["seed"] + 1.0) and r["drift"] == r["seed"] + 1.0
    # gap = -3 (drift - 1): a perfect negative correlation, and the last chunk's split at 2.5
    g = res["groups"]["hopper"]
    assert g["corr_within_chunk"] == pytest.approx(-1.0)
    assert g["last_chunk"]["below"] == {"n": 2, "mean_gap": pytest.approx(-1.5)}
    # the offsets are -(seed + 1): seeds 2-4 at or below -2.5 (gaps -6, -9, -12), none above
    assert g["last_chunk"]["negative"] == {"n": 3, "mean_gap": pytest.approx(-9.0)}
    assert g["last_chunk"]["positive"] == {"n": 0, "mean_gap": None}
    assert g["mean_drift_last_chunk"] == pytest.approx(3.0)


def test_the_method_that_ran_first_in_the_run_directory_is_found(tmp_path):
    """A run from a bundle runs a variant first in <cell> itself, the others in lanes."""
    _write_cell(tmp_path, "c", "hopper", ["constraint-only", "utility"],
                gap_fn=lambda s, c, r: (1.0, -2.0))
    (tmp_path / "c+utility").rename(tmp_path / "c")
    cells = drift.find_cells(tmp_path)
    assert set(cells) == {"c"} and set(cells["c"]["methods"]) == {"constraint-only", "utility"}
    assert cells["c"]["methods"]["utility"] == tmp_path / "c" / "improve" / "metrics.jsonl"
    rows = drift.analyse([tmp_path], n_boot=20)["rows"]
    assert len(rows) == 20 and all(r["gap"] == pytest.approx(-2.0) for r in rows)


def test_a_run_in_several_roots_counts_once_and_namesakes_stay_apart(tmp_path):
    """Each runs.tgz of a warm machine holds the earlier calls' runs again; another run of the
    same cell name (its own paper_run_id) is another cell."""
    roots = [tmp_path / "call1", tmp_path / "call2", tmp_path / "other"]
    for root, run_id, gap in zip(roots, ["r-1", "r-1", "r-2"], [-1.0, -2.0, -5.0], strict=True):
        _write_cell(root, "c", "hopper", ["constraint-only", "utility"],
                    gap_fn=lambda s, c, r, g=gap: (1.0, g))
        for d in root.iterdir():
            (d / "paper_run_id").write_text(run_id)
    rows = drift.analyse(roots, n_boot=20)["rows"]
    assert sorted({(r["cell"], r["gap"]) for r in rows}) == [("c@r-1", -2.0), ("c@r-2", -5.0)]
    assert len(rows) == 2 * 20


def test_chunk_confound_is_removed_and_a_planted_relation_is_found(tmp_path):
    # cell "confound": drift and gap both grow with the chunk, independent within a chunk
    _write_cell(tmp_path, "confound", "ant", ["constraint-only", "utility", "shaping-only"],
                seeds=8, rng=np.random.default_rng(1),
                gap_fn=lambda s, c, r: (3.0 * c + r.uniform(0, 1), -20.0 * c + r.normal(0, 1)))
    res = drift.analyse([tmp_path], n_boot=300)
    rows = res["rows"]
    raw = np.corrcoef([r["gap"] for r in rows], [r["drift"] for r in rows])[0, 1]
    g = res["groups"]["ant"]
    assert raw < -0.9
    lo, hi = g["corr_ci95"]
    assert abs(g["corr_within_chunk"]) < 0.4 and lo < 0 < hi

    # cell "planted": gap = -10 drift + noise within every chunk
    planted = tmp_path / "planted"
    _write_cell(planted, "planted", "hopper", ["constraint-only", "utility"], seeds=6,
                rng=np.random.default_rng(2),
                gap_fn=lambda s, c, r: ((d := r.uniform(0, 5)), -10.0 * d + r.normal(0, 2)))
    g = drift.analyse([planted], n_boot=300)["groups"]["hopper"]
    assert g["corr_within_chunk"] < -0.9 and g["corr_ci95"][1] < -0.8


def test_cli_reads_a_tgz_with_links_and_refuses_a_missing_path(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    _write_cell(runs, "c", "walker2d", ["constraint-only", "shaping-no-diff"],
                gap_fn=lambda s, c, r: (r.uniform(-2, 2), r.normal()))
    os.symlink("/nonexistent/agent", runs / "c+shaping-no-diff" / "explain")
    tgz = tmp_path / "runs.tgz"
    with tarfile.open(tgz, "w:gz") as tf:
        tf.add(runs, arcname=".")
    out = tmp_path / "out"
    res = drift.main([str(tgz), "--n-boot", "20", "--out", str(out)])
    assert len(res["rows"]) == 20
    for f in ("shaping_drift.json", "shaping_drift.md", "shaping_drift.png"):
        assert (out / f).stat().st_size > 0
    assert "| walker2d | 5 | 20 |" in (out / "shaping_drift.md").read_text()
    with pytest.raises(SystemExit, match="does not exist"):
        drift.main([str(tmp_path / "missing.tgz"), "--out", str(out)])
    with pytest.raises(SystemExit, match="no cell with constraint only"):
        drift.main([str(tgz), "--only", "other", "--out", str(out)])


def test_drift_size_reads_the_mean_size_and_refuses_runs_without_it(tmp_path):
    # offsets near 0 hide a shaping whose size grows with the seed; the size measure sees it
    new, old = tmp_path / "new", tmp_path / "old"
    _write_cell(new, "n", "ant", ["constraint-only", "utility"],
                gap_fn=lambda s, c, r: (0.01 * (-1) ** s, -5.0 * s),
                size_fn=lambda s, c: 1.0 + s)
    by_offset = drift.analyse([new], n_boot=20)["groups"]["ant"]
    by_size = drift.analyse([new], n_boot=20, measure="size")
    assert by_size["drift"] == "size"
    assert [r["drift"] for r in by_size["rows"] if r["chunk"] == 0] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert by_size["groups"]["ant"]["corr_within_chunk"] == pytest.approx(-1.0)
    assert np.isnan(by_offset["corr_within_chunk"])  # |offset| is 0.01 on every row
    _write_cell(old, "o", "ant", ["constraint-only", "utility"],
                gap_fn=lambda s, c, r: (1.0, 0.0))
    with pytest.raises(SystemExit, match="no shaping_abs_minus_r.*--drift offset"):
        drift.main([str(old), "--drift", "size", "--out", str(tmp_path / "out")])
    with pytest.raises(ValueError, match="measure must be one of"):
        drift.analyse([new], measure="spread")
