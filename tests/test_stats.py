"""Statistics of the results tables (utility_jax.report.stats) and the paper's transcribed numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from experiment_scripts import load_experiment

from utility_jax.report.stats import (
    bootstrap_ci,
    format_cell,
    improvement,
    markdown_table,
    mean_std,
    relative_improvement,
    summarise_cell,
)

pn = load_experiment("paper_numbers")


# ---- mean_std / bootstrap_ci -----------------------------------------------------------------------------

def test_mean_std_uses_sample_std():
    m, s = mean_std([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    assert s == pytest.approx(math.sqrt(5.0 / 3.0))  # ddof=1
    assert mean_std([7.0]) == (7.0, 0.0)


@pytest.mark.parametrize("bad", [[], [1.0, float("nan")], [float("inf")]])
def test_rejects_empty_and_non_finite(bad):
    with pytest.raises(ValueError):
        mean_std(bad)
    with pytest.raises(ValueError):
        bootstrap_ci(bad)


def test_bootstrap_ci_contains_mean_and_respects_level():
    rng = np.random.default_rng(123)
    for n in (3, 5, 20, 200):
        for _ in range(5):
            x = rng.normal(10.0, 3.0, size=n)
            lo, hi = bootstrap_ci(x, n_boot=2000, seed=1)
            assert lo < x.mean() < hi
            lo90, hi90 = bootstrap_ci(x, level=0.9, n_boot=2000, seed=1)
            assert lo <= lo90 <= hi90 <= hi  # same resamples, narrower level
            assert x.min() <= lo and hi <= x.max()


def test_bootstrap_ci_shrinks_with_more_samples():
    rng = np.random.default_rng(7)
    for _ in range(5):
        w_small = np.subtract(*bootstrap_ci(rng.normal(size=10), n_boot=2000)[::-1])
        w_large = np.subtract(*bootstrap_ci(rng.normal(size=1000), n_boot=2000)[::-1])
        # the width scales like 1/sqrt(n): expect a ~10x ratio, require 3x
        assert 0 < w_large < w_small / 3


def test_bootstrap_ci_deterministic_given_seed():
    x = np.random.default_rng(0).normal(size=8)
    assert bootstrap_ci(x, seed=5) == bootstrap_ci(x, seed=5)
    assert bootstrap_ci(x, seed=5) != bootstrap_ci(x, seed=6)


def test_bootstrap_ci_degenerate_cases():
    assert bootstrap_ci([0.1] * 5) == (0.1, 0.1)  # exact: no drift from averaging copies
    assert bootstrap_ci([-3.25]) == (-3.25, -3.25)
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 2.0], level=1.0)


# ---- improvement ------------------------------------------------------------------------------------------

def test_paired_improvement_is_mean_of_differences():
    rng = np.random.default_rng(3)
    ref = rng.normal(100.0, 30.0, size=5)  # large seed-to-seed spread shared by both
    method = ref + rng.normal(12.0, 2.0, size=5)
    imp = improvement(method, ref, n_boot=4000)
    d = method - ref
    assert imp["paired"] and imp["n"] == 5
    assert imp["mean_diff"] == pytest.approx(d.mean())
    assert imp["mean_diff"] == pytest.approx(method.mean() - ref.mean())
    assert imp["std_diff"] == pytest.approx(d.std(ddof=1))
    assert imp["se_diff"] == pytest.approx(d.std(ddof=1) / math.sqrt(5))
    assert imp["ci"] == bootstrap_ci(d, n_boot=4000)
    assert imp["ci"][0] > 0  # the shared seed noise cancels
    unpaired = improvement(method, ref, paired=False, n_boot=4000)
    assert unpaired["mean_diff"] == pytest.approx(imp["mean_diff"])
    assert unpaired["std_diff"] is None
    assert unpaired["ci"][1] - unpaired["ci"][0] > 3 * (imp["ci"][1] - imp["ci"][0])
    assert unpaired["ci"][0] < 0 < unpaired["ci"][1]  # unpaired cannot see through the seed noise


def test_paired_requires_equal_seed_counts_unpaired_does_not():
    with pytest.raises(ValueError):
        improvement([1.0, 2.0, 3.0], [1.0, 2.0])
    out = improvement([1.0, 2.0, 3.0], [1.0, 2.0], paired=False)
    assert out["n_method"] == 3 and out["n_reference"] == 2
    assert out["mean_diff"] == pytest.approx(0.5)


def test_relative_improvement_hand_examples():
    assert relative_improvement(120.0, 100.0) == pytest.approx(20.0)
    assert relative_improvement(80.0, 100.0) == pytest.approx(-20.0)
    assert relative_improvement(-50.0, -100.0) == pytest.approx(50.0)  # less negative is better
    assert relative_improvement(-150.0, -100.0) == pytest.approx(-50.0)
    assert relative_improvement(5.0, 0.0) is None
    assert relative_improvement(5.0, 1e-12) is None
    imp = improvement([110.0, 120.0, 130.0], [90.0, 100.0, 110.0])
    assert imp["rel_pct"] == pytest.approx(20.0)
    assert imp["method_mean"] == pytest.approx(120.0) and imp["reference_mean"] == pytest.approx(100.0)
    # constant +20 per seed: every paired resample gives exactly the same difference
    assert imp["ci"] == (20.0, 20.0)
    lo, hi = imp["rel_pct_ci"]
    assert lo <= 20.0 <= hi and lo > 0
    assert improvement([1.0, 2.0], [-1.0, 1.0])["rel_pct"] is None  # mean(ref) = 0
    assert improvement([1.0, 2.0], [-1.0, 1.0])["rel_pct_ci"] is None


# ---- summarise_cell ---------------------------------------------------------------------------------------

def test_summarise_cell():
    agent = [100.0, 110.0, 90.0]
    cont = [105.0, 112.0, 95.0]
    vals = [130.0, 140.0, 120.0]
    cell = summarise_cell(vals, agent, cont, n_boot=2000)
    assert cell["n"] == 3
    assert (cell["mean"], cell["std"]) == mean_std(vals)
    assert cell["ci95"] == bootstrap_ci(vals, n_boot=2000)
    assert cell["vs_agent"]["mean_diff"] == pytest.approx(30.0)
    assert cell["vs_agent"]["rel_pct"] == pytest.approx(30.0)
    assert cell["vs_continued"]["mean_diff"] == pytest.approx(130.0 - 104.0)
    assert cell["vs_continued"]["rel_pct"] == pytest.approx(100.0 * 26.0 / 104.0)
    assert summarise_cell(vals, agent)["vs_continued"] is None


# ---- markdown ---------------------------------------------------------------------------------------------

def test_format_cell_variants():
    assert format_cell((1.0, 0.5)) == "1.00 ± 0.50"
    assert format_cell({"mean": 2.0, "std": 0.25, "ci95": (1.5, 2.5)}) == "2.00 ± 0.25<br>[1.50, 2.50]"
    assert format_cell({"mean": 2.0, "std": 0.25, "ci95": (1.5, 2.5)}, show_ci=False) == "2.00 ± 0.25"
    assert format_cell([1.0, 3.0]) == f"2.00 ± {math.sqrt(2.0):.2f}"  # a list is per-seed values
    assert format_cell(None) == "—"
    assert format_cell((-1234.5678, 9.87654), digits=1) == "-1234.6 ± 9.9"
    cell = summarise_cell([130.0, 140.0, 120.0], [100.0, 110.0, 90.0], n_boot=500)
    assert format_cell(cell, show_ci=False, show_rel=True) == "130.00 ± 10.00<br>+30.0% vs agent"


def test_markdown_table_renders_expected_cells():
    rows = {
        "ant": {"SAC agent": (1.0, 0.5), "SAC continued": (1.25, 0.5),
                "UTILITY": {"mean": 2.0, "std": 0.25, "ci95": (1.5, 2.5)}},
        "hopper": {"SAC agent": (3.0, 1.0)},
    }
    cols = ["SAC agent", "SAC continued", "UTILITY"]
    lines = markdown_table(rows, cols).splitlines()
    assert lines == [
        "| task | SAC agent | SAC continued | UTILITY |",
        "| --- | --- | --- | --- |",
        "| ant | 1.00 ± 0.50 | 1.25 ± 0.50 | 2.00 ± 0.25<br>[1.50, 2.50] |",
        "| hopper | 3.00 ± 1.00 | — | — |",
    ]
    no_ci = markdown_table(rows, cols, show_ci=False).splitlines()
    assert no_ci[2] == "| ant | 1.00 ± 0.50 | 1.25 ± 0.50 | 2.00 ± 0.25 |"


def test_markdown_table_paper_column_and_row_layouts():
    rows = {"ant": {"SAC agent": (1.0, 0.5), "UTILITY": (2.0, 0.25)}}
    paper = {"ant": {"SAC": (68.11, 12.52), "UTILITY": None}}
    cols = markdown_table(rows, ["SAC agent", "UTILITY"], paper=paper, paper_columns=["SAC", "UTILITY"])
    assert cols.splitlines()[0] == "| task | SAC agent | UTILITY | SAC (paper) | UTILITY (paper) |"
    assert cols.splitlines()[2] == "| ant | 1.00 ± 0.50 | 2.00 ± 0.25 | 68.11 ± 12.52 | — |"
    paper_rows = {"ant": {"SAC agent": (68.11, 12.52)}}
    rws = markdown_table(rows, ["SAC agent", "UTILITY"], paper=paper_rows, paper_layout="rows").splitlines()
    assert rws[2:] == ["| ant | 1.00 ± 0.50 | 2.00 ± 0.25 |", "| ant (paper) | 68.11 ± 12.52 | — |"]
    with pytest.raises(ValueError):
        markdown_table(rows, ["UTILITY"], paper=paper, paper_columns=["SAC"], paper_layout="rows")
    t8 = pn.paper_table("table8")
    out = markdown_table(t8["values"], t8["columns"], show_ci=False)
    assert "| halfcheetah | 686.40 ± 51.24 | 824.42 ± 42.18 | 764.25 ± 48.11 | 701.19 ± 47.43 |" in out


# ---- paper numbers ----------------------------------------------------------------------------------------

EXPECTED = {"table1", "table2", "table3", "table4", "table5", "table6", "table7", "table8", "table9",
            "table10", "figure2"}


def test_paper_tables_are_all_recorded_with_notes():
    assert set(pn.table_names()) == EXPECTED
    for name in EXPECTED:
        t = pn.paper_table(name)
        assert t["note"], name
        assert t["source_lines"], name
        if t["values"] is None:
            with pytest.raises(pn.PaperValuesUnavailable):
                pn.relative_improvement_over_sac(name)


def test_paper_tables_with_values_are_complete_and_finite():
    with_values = [n for n in pn.table_names() if pn.paper_table(n)["values"] is not None]
    assert sorted(with_values) == ["table3", "table7", "table8"]  # all the text has
    for name in with_values:
        t = pn.paper_table(name)
        assert tuple(t["values"]) == t["rows"]
        settings = {info["setting"] for info in t["row_info"].values()}
        for setting in settings:  # the four tasks, in every setting the table covers
            tasks = {i["task"] for i in t["row_info"].values() if i["setting"] == setting}
            assert tasks == set(pn.TASKS), (name, setting)
        for row, cells in t["values"].items():
            assert tuple(cells) == t["columns"], (name, row)
            for col, (m, s) in cells.items():
                assert math.isfinite(m) and math.isfinite(s) and s > 0, (name, row, col)
        assert t["reference_column"] in t["columns"]


def test_paper_table_lookup_and_copy():
    t = pn.paper_table("Table 3")
    assert t == pn.paper_table(3) == pn.paper_table("table3")
    t["values"]["ant"]["SAC"] = (0.0, 0.0)
    assert pn.paper_table("table3")["values"]["ant"]["SAC"] == (68.11, 12.52)
    with pytest.raises(KeyError):
        pn.paper_table("table11")


def test_table1_claim_checked_only_if_transcribed():
    t1 = pn.paper_table("table1")
    if t1["values"] is None:  # the body is not in the text: it must say so, not guess
        assert "missing" in t1["note"]
        assert t1["expected_columns"] == ("SAC", "UTILITY", "RICE", "SIL", "LIR")
        assert set(t1["rows"]) == set(pn.TASKS)
    else:
        for row, cells in t1["values"].items():
            assert cells["UTILITY"][0] > cells["SAC"][0], row


def test_paper_claims_hold_in_transcribed_values():
    t7 = pn.paper_table("table7")  # "UTILITY outperforms the baselines when the episode length is 1,000"
    for row, cells in t7["values"].items():
        others = [m for c, (m, _) in cells.items() if c != "UTILITY"]
        assert cells["UTILITY"][0] > max(others), row
    t8 = pn.paper_table("table8")  # both components help; shaping has the larger impact
    for row, c in t8["values"].items():
        assert c["UTILITY"][0] > c["shaping only"][0] > c["constraint only"][0] > c["SAC"][0], row
    t3 = pn.paper_table("table3")  # fidelity: ours beats the swapped-in explanations and SAC
    for row, c in t3["values"].items():
        assert c["shaping only"][0] > c["shaping without r - r_hat"][0], row
        assert c["constraint only"][0] > c["RICE+constraint"][0], row
        assert min(c["shaping only"][0], c["constraint only"][0]) > c["SAC"][0], row


def test_relative_improvement_over_sac_values():
    rel7 = pn.relative_improvement_over_sac("table7")
    assert set(rel7) == set(pn.paper_table("table7")["rows"])
    assert set(rel7["dense_ant"]) == {"UTILITY", "RICE", "SIL", "LIR"}
    assert rel7["delayed_halfcheetah"]["UTILITY"] == pytest.approx(100 * (4872.10 - 3019.18) / 3019.18)
    rel3 = pn.relative_improvement_over_sac("table3")
    assert rel3["ant"]["shaping only"] == pytest.approx(100 * (88.18 - 68.11) / 68.11)
    assert rel3["halfcheetah"]["RICE+constraint"] < 0  # RICE+constraint below SAC there
    rel8 = pn.relative_improvement_over_sac("table8")
    assert all(v["UTILITY"] > 0 for v in rel8.values())
