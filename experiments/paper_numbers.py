"""The UTILITY paper's reported numbers, transcribed from /work/shared/paper/utility-paper.txt.

Our runs use Brax MJX physics, the paper used gym MuJoCo, so absolute returns are not comparable;
compare *relative* improvements over the SAC agent (:func:`relative_improvement_over_sac`).

What the text holds (line numbers are 1-based lines of utility-paper.txt):

* Numeric bodies exist only for **Table 3** (fidelity, delayed), **Table 7** (T=1000, delayed and
  dense) and **Table 8** (ablation, dense). They are transcribed cell by cell below.
* **Tables 1, 2, 4, 5, 6, 9, 10** and **Figure 2** have no numbers in the text (the extraction kept
  at most the caption; Tables 2 and 9 not even that). Their ``values`` are ``None`` and the entry
  says why; nothing is guessed. Where the prose names a table's columns, ``expected_columns`` gives
  them with the evidence (``expected_columns_basis``); that structure is inferred, not read.
* The paper has **no "SAC continued" column** anywhere: its reference for every improvement is the
  SAC agent itself ("SAC" column). Our "SAC continued" control has no paper counterpart.
* Every reported value is "mean ± std over five random seeds" (line 186); the estimator (ddof) is
  not stated.

Extraction artefacts repaired while transcribing (listed per table in ``ocr_repairs``):

* many cells read ``$a + b$`` instead of ``a ± b``; the same tables use ``±`` in neighbouring cells
  and a sum is meaningless, so ``+`` is read as ``±``;
* ``Delaved`` for ``Delayed``; Table 3's header ``SAC.``; Table 8's header ``UITLITY`` (the paper's
  own typo for UTILITY);
* Table 8 cells ``$\\overline{686}$.40 \\pm 51.24``, ``$\\sqrt{268.15} \\pm 42.66$`` and
  ``$\\sqrt{317.12 \\pm 34.59}$``: markup noise around the digits, read as 686.40 ± 51.24,
  268.15 ± 42.66 and 317.12 ± 34.59.

Schema of a table (``paper_table(name)`` returns a deep copy):

* ``caption`` (``None`` if absent from the text), ``source_lines``, ``setting`` (``"delayed"``,
  ``"dense"`` or ``"mixed"``), ``episode_length``, ``agent`` (baseline RL algorithm),
  ``reference_column`` (the paper's SAC/agent column), ``note``, ``claims`` (the prose's statements
  about the table, with line numbers), ``ocr_repairs``;
* ``columns``: the paper's columns in order (canonical keys, see ``COLUMN_LABELS``), or ``None``;
* ``rows``: row keys in order; ``row_info[row] = {"task", "setting", "episode_length"}``;
* ``values[row][column] = (mean, std)``, or ``values is None`` when the body is not in the text.

Row keys are our task names (``halfcheetah``, ``hopper``, ``walker2d``, ``ant``); Table 7 mixes two
settings, so its rows are ``delayed_<task>`` and ``dense_<task>``.
"""

from __future__ import annotations

import copy
from typing import Any

from utility_jax.report.stats import relative_improvement

__all__ = [
    "TASKS",
    "COLUMN_LABELS",
    "PAPER_TABLES",
    "PaperValuesUnavailable",
    "table_names",
    "paper_table",
    "relative_improvement_over_sac",
]

TASKS = ("halfcheetah", "hopper", "walker2d", "ant")

# Canonical column key -> the paper's header text.
COLUMN_LABELS = {
    "SAC": "SAC",
    "UTILITY": "UTILITY",
    "RICE": "RICE",
    "SIL": "SIL",
    "LIR": "LIR",
    "shaping only": "shaping only (ours)",
    "constraint only": "constraint only (ours)",
    "shaping without r - r_hat": "shaping without r - r̂",
    "RICE+constraint": "RICE+constraint",
}

_MAIN_COLUMNS = ("SAC", "UTILITY", "RICE", "SIL", "LIR")
_MAIN_COLUMNS_BASIS = (
    "Not in the text. Inferred: line 196 calls RICE 'the fourth column in Table 1' and LIR 'the last "
    "column in Table 1' (first column = task names); the methods are SAC, UTILITY, RICE, SIL, LIR "
    "(lines 168, 186) and Table 7 lists them in this order (lines 1117-1121)."
)
_ABLATION_COLUMNS = ("SAC", "UTILITY", "shaping only", "constraint only")
_ABLATION_COLUMNS_BASIS = (
    "Not in the text. Inferred: line 196 calls shaping only 'the fourth column' and constraint only "
    "'the last column' of Table 2, matching Table 8's header SAC / UTILITY / shaping only / "
    "constraint only (line 1129)."
)


def _rows(setting: str, episode_length: int, tasks: tuple[str, ...] = TASKS, prefix: str = "") -> dict:
    return {f"{prefix}{t}": {"task": t, "setting": setting, "episode_length": episode_length} for t in tasks}


def _table(**kw: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "caption": None, "source_lines": {}, "setting": None, "episode_length": None, "agent": "SAC",
        "reference_column": "SAC", "columns": None, "expected_columns": None, "expected_columns_basis": None,
        "rows": None, "row_info": None, "values": None, "note": "", "claims": [], "ocr_repairs": [],
    }
    unknown = set(kw) - set(base)
    if unknown:
        raise KeyError(f"unknown table fields: {sorted(unknown)}")
    base.update(kw)
    if base["row_info"] is not None and base["rows"] is None:
        base["rows"] = tuple(base["row_info"])
    return base


_MISSING_BODY = "The table body (all numbers) is missing from the text extraction; values are None."

PAPER_TABLES: dict[str, dict[str, Any]] = {
    # ---- Table 1: main results, delayed MuJoCo, SAC agent -------------------------------------------
    # Caption at line 170 ("Table 1: Experiment results."), body absent. Referenced at lines 188, 196.
    "table1": _table(
        caption="Table 1: Experiment results.",
        source_lines={"caption": 170, "references": [188, 196]},
        setting="delayed", episode_length=100,
        expected_columns=_MAIN_COLUMNS, expected_columns_basis=_MAIN_COLUMNS_BASIS,
        row_info=_rows("delayed", 100),
        note=_MISSING_BODY + " Tasks: delayed HalfCheetah/Hopper/Walker2d/Ant, reward accumulated over 20 "
        "steps, T=100 (lines 184, 1090). Table 3's SAC column (same setting) is probably the same SAC "
        "agent, but the text does not say so; it is not copied here.",
        claims=[(188, "UTILITY has the highest cumulative reward among all the algorithms."),
                (196, "shaping only (Table 2) > LIR (Table 1); constraint only (Table 2) > RICE (Table 1).")],
    ),
    # ---- Table 2: ablation, delayed --------------------------------------------------------------------
    # No caption and no body in the text; referenced at lines 190 and 196.
    "table2": _table(
        caption=None,
        source_lines={"references": [190, 196]},
        setting="delayed", episode_length=100,
        expected_columns=_ABLATION_COLUMNS, expected_columns_basis=_ABLATION_COLUMNS_BASIS,
        row_info=_rows("delayed", 100),
        note="Neither caption nor body is in the text (ablation study of shaping only / constraint only "
        "on the delayed tasks, lines 190-196); values are None.",
        claims=[(190, "both 'shaping only' and 'constraint only' improve SAC; shaping only has the larger "
                      "impact."),
                (196, "shaping only > LIR (Table 1); constraint only > RICE (Table 1).")],
    ),
    # ---- Table 3: fidelity, delayed --------------------------------------------------------------------
    # Caption line 200; header line 202; rows lines 203-206 (tab-separated in the text).
    "table3": _table(
        caption="Table 3: Fidelity comparison.",
        source_lines={"caption": 200, "header": 202, "rows": [203, 206], "references": [198]},
        setting="delayed", episode_length=100,
        columns=("SAC", "shaping only", "shaping without r - r_hat", "constraint only", "RICE+constraint"),
        row_info=_rows("delayed", 100),
        values={
            "halfcheetah": {"SAC": (383.45, 45.50), "shaping only": (695.63, 33.66),
                            "shaping without r - r_hat": (611.08, 39.44), "constraint only": (422.15, 22.86),
                            "RICE+constraint": (369.14, 19.40)},
            "hopper": {"SAC": (192.90, 27.18), "shaping only": (289.10, 18.41),
                       "shaping without r - r_hat": (255.18, 16.57), "constraint only": (210.12, 15.77),
                       "RICE+constraint": (181.45, 12.11)},
            "walker2d": {"SAC": (134.91, 20.80), "shaping only": (211.37, 18.64),
                         "shaping without r - r_hat": (191.15, 11.26), "constraint only": (175.66, 15.27),
                         "RICE+constraint": (140.26, 11.53)},
            "ant": {"SAC": (68.11, 12.52), "shaping only": (88.18, 8.66),
                    "shaping without r - r_hat": (77.11, 5.52), "constraint only": (75.16, 6.58),
                    "RICE+constraint": (63.11, 4.28)},
        },
        note="Transcribed in full. Header in the text: 'SAC. | shaping only (ours) | shaping without "
        "$r - \\hat{r}$ | constraint only (ours) | RICE+constraint'. There is no UTILITY column.",
        claims=[(198, "both the high-level and low-level explanations of UTILITY have high fidelity "
                      "(shaping only > shaping without r - r_hat; constraint only > RICE+constraint).")],
        ocr_repairs=["'+' read as '±' in 14 of 20 cells (e.g. '$383.45 + 45.50$')",
                     "'Delaved Walker2d', 'Delaved Ant' -> Delayed", "header 'SAC.' -> SAC"],
    ),
    # ---- Tables 4-5: PPO / TD3 as the baseline algorithm ------------------------------------------------
    # Captions lines 1096 and 1098, bodies absent; claim at line 1100.
    "table4": _table(
        caption="Table 4: Using PPO as the baseline RL algorithm.",
        source_lines={"caption": 1096, "references": [1100]},
        agent="PPO", reference_column="PPO",
        note=_MISSING_BODY + " Columns, tasks and setting are not stated (presumably delayed MuJoCo with "
        "a PPO column in place of SAC, but that is not in the text).",
        claims=[(1100, "UTILITY significantly outperforms the baselines when the baseline RL algorithm is "
                       "PPO.")],
    ),
    "table5": _table(
        caption="Table 5: Using TD3 as the baseline RL algorithm.",
        source_lines={"caption": 1098, "references": [1100]},
        agent="TD3", reference_column="TD3",
        note=_MISSING_BODY + " Columns, tasks and setting are not stated (presumably delayed MuJoCo with "
        "a TD3 column in place of SAC, but that is not in the text).",
        claims=[(1100, "UTILITY significantly outperforms the baselines when the baseline RL algorithm is "
                       "TD3.")],
    ),
    # ---- Table 6: main results, dense reward ------------------------------------------------------------
    # Caption line 1106, body absent; claim line 1108; column references at line 1141.
    "table6": _table(
        caption="Table 6: Experiment results (original MuJoCo environment with dense reward).",
        source_lines={"caption": 1106, "references": [1108, 1141, 1143]},
        setting="dense", episode_length=100,
        expected_columns=_MAIN_COLUMNS,
        expected_columns_basis="Not in the text. Inferred as for Table 1: line 1141 calls RICE 'the fourth "
        "column in Table 6' and LIR 'the last column in Table 6'.",
        row_info=_rows("dense", 100),
        note=_MISSING_BODY + " T=100 is assumed from the main setting (line 184); Table 8's SAC and "
        "UTILITY columns are probably the same runs, but the text does not say so.",
        claims=[(1108, "UTILITY achieves the highest reward and largely improves SAC."),
                (1141, "shaping only (Table 8) > LIR (Table 6); "
                       "constraint only (Table 8) > RICE (Table 6).")],
    ),
    # ---- Table 7: episode length 1000, delayed and dense ------------------------------------------------
    # Caption line 1114; header line 1116 (tasks as columns); method rows lines 1117-1121. Transposed here
    # to rows = tasks, columns = methods.
    "table7": _table(
        caption="Table 7: Results when the episode length is 1, 000.",
        source_lines={"caption": 1114, "header": 1116, "rows": [1117, 1121], "references": [1123]},
        setting="mixed", episode_length=1000,
        columns=_MAIN_COLUMNS,
        row_info={**_rows("delayed", 1000, prefix="delayed_"), **_rows("dense", 1000, prefix="dense_")},
        values={
            "delayed_halfcheetah": {"SAC": (3019.18, 88.69), "UTILITY": (4872.10, 86.39),
                                    "RICE": (3138.44, 35.66), "SIL": (3528.53, 56.03),
                                    "LIR": (3921.61, 142.06)},
            "delayed_hopper": {"SAC": (1975.28, 66.10), "UTILITY": (3562.99, 74.44), "RICE": (2196.82, 64.29),
                               "SIL": (2549.98, 85.43), "LIR": (2842.19, 71.02)},
            "delayed_walker2d": {"SAC": (1827.43, 108.19), "UTILITY": (3262.52, 79.01),
                                 "RICE": (1996.53, 50.82), "SIL": (2393.75, 56.56), "LIR": (2511.26, 38.51)},
            "delayed_ant": {"SAC": (3652.85, 59.70), "UTILITY": (4929.14, 74.26), "RICE": (3742.18, 49.45),
                            "SIL": (3940.95, 60.10), "LIR": (4020.29, 61.02)},
            "dense_halfcheetah": {"SAC": (5021.39, 102.15), "UTILITY": (5806.28, 69.01),
                                  "RICE": (5127.77, 42.72), "SIL": (5429.58, 74.95), "LIR": (5420.92, 59.29)},
            "dense_hopper": {"SAC": (3592.29, 88.62), "UTILITY": (4217.83, 75.62), "RICE": (3719.42, 63.17),
                             "SIL": (3692.48, 35.84), "LIR": (3792.40, 101.93)},
            "dense_walker2d": {"SAC": (3344.21, 95.58), "UTILITY": (3829.16, 73.07), "RICE": (3396.28, 50.27),
                               "SIL": (3462.94, 44.82), "LIR": (3502.94, 24.64)},
            "dense_ant": {"SAC": (5922.10, 128.19), "UTILITY": (6500.73, 96.18), "RICE": (5998.26, 62.16),
                          "SIL": (6102.58, 57.29), "LIR": (6204.56, 39.12)},
        },
        note="Transcribed in full. The text's header is 'Delaved HalfCheetah | Delaved Hopper | Delayed "
        "Walker | Delayed Ant | HalfCheetah | Hopper | Walker | Ant' ('Walker' = walker2d; the undelayed "
        "four are the dense originals).",
        claims=[(1123, "UTILITY outperforms the baselines when the episode length is 1,000.")],
        ocr_repairs=["'+' read as '±' in 13 of 40 cells (e.g. '$4872.10 + 86.39$')",
                     "'Delaved' -> Delayed"],
    ),
    # ---- Table 8: ablation, dense -----------------------------------------------------------------------
    # Header line 1129, rows lines 1130-1133, caption line 1135 (after the body); references 1137, 1141.
    "table8": _table(
        caption="Table 8: Ablation study for dense reward.",
        source_lines={"caption": 1135, "header": 1129, "rows": [1130, 1133], "references": [1137, 1141]},
        setting="dense", episode_length=100,
        columns=_ABLATION_COLUMNS,
        row_info=_rows("dense", 100),
        values={
            "halfcheetah": {"SAC": (686.40, 51.24), "UTILITY": (824.42, 42.18),
                            "shaping only": (764.25, 48.11), "constraint only": (701.19, 47.43)},
            "hopper": {"SAC": (238.14, 29.94), "UTILITY": (348.16, 26.32), "shaping only": (311.78, 34.24),
                       "constraint only": (268.15, 42.66)},
            "walker2d": {"SAC": (182.21, 24.14), "UTILITY": (269.14, 25.08), "shaping only": (242.18, 29.62),
                         "constraint only": (196.77, 22.19)},
            "ant": {"SAC": (299.79, 26.53), "UTILITY": (421.63, 25.16), "shaping only": (396.05, 29.18),
                    "constraint only": (317.12, 34.59)},
        },
        note="Transcribed in full. Header in the text: 'SAC. | UITLITY | shaping only | constraint only'. "
        "T=100 is assumed (main setting, line 184; the magnitudes match T=100, not Table 7's T=1000).",
        claims=[(1137, "both the learned shaping reward and the constraint improve the performance; the "
                       "shaping reward has the larger impact."),
                (1137, "shaping only > LIR (Table 6); constraint only > RICE (Table 6).")],
        ocr_repairs=["halfcheetah SAC '$\\overline{686}$.40 \\pm 51.24' -> 686.40 ± 51.24",
                     "hopper constraint only '$\\sqrt{268.15} \\pm 42.66$' -> 268.15 ± 42.66",
                     "ant constraint only '$\\sqrt{317.12 \\pm 34.59}$' -> 317.12 ± 34.59",
                     "header 'SAC.' -> SAC, 'UITLITY' -> UTILITY"],
    ),
    # ---- Table 9: fidelity, dense -----------------------------------------------------------------------
    # No caption and no body; referenced at line 1143 (F.5).
    "table9": _table(
        caption=None,
        source_lines={"references": [1143]},
        setting="dense", episode_length=100,
        expected_columns=("SAC", "shaping only", "shaping without r - r_hat", "constraint only",
                          "RICE+constraint"),
        expected_columns_basis="Not in the text. Assumed to mirror Table 3 (the dense counterpart, "
        "line 198: 'results for dense reward in Appendix F.5'); line 1143 names RICE+constraint, SAC, "
        "shaping only and shaping without r - r_hat.",
        row_info=_rows("dense", 100),
        note="Neither caption nor body is in the text; values are None.",
        claims=[(1143, "both explanations have higher fidelity; RICE+constraint is even worse than SAC; "
                       "shaping only > shaping without r - r_hat.")],
    ),
    # ---- Table 10: computation time ---------------------------------------------------------------------
    # Caption line 1151, body absent; claim line 1153. Hardware: i9 12900k + RTX 3080 (line 1149).
    "table10": _table(
        caption="Table 10: Computation time.",
        source_lines={"caption": 1151, "references": [1153], "hardware": 1149},
        reference_column=None,
        note=_MISSING_BODY + " Units, methods and tasks are not stated. Hardware: Intel Core i9 12900k, "
        "NVIDIA RTX 3080 (line 1149); UTILITY used warm starts with inner iterations 1 and middle "
        "iterations 2 (line 1149).",
        claims=[(1153, "the computation time of UTILITY is comparable to the baselines due to the warm "
                       "start trick.")],
    ),
    # ---- Figure 2: improvement curves (delayed) ---------------------------------------------------------
    # Caption line 174; only axis-label fragments survive (lines 176-180); prose line 186.
    "figure2": _table(
        caption="Figure 2: Improvement curve.",
        source_lines={"caption": 174, "fragments": [176, 180], "references": [186]},
        setting="delayed", episode_length=100,
        expected_columns=_MAIN_COLUMNS,
        expected_columns_basis="Line 186: curves of SAC, UTILITY, RICE, SIL and LIR.",
        row_info=_rows("delayed", 100),
        note="A plot; no numeric data in the text. x-axis: environment interaction steps in units of "
        "1e4 (fragments '(x10⁴', '5 (x10⁴)'); y-axis: cumulative reward; solid line mean and shaded std "
        "over five seeds (line 186). Panels: (a) Delayed HalfCheetah (b) Delayed Hopper (c) Delayed "
        "Walker (d) Delayed Ant.",
        claims=[(186, "UTILITY improves SAC by a large margin; RICE, SIL and LIR improve SAC to some "
                      "extent; UTILITY achieves the highest cumulative reward.")],
    ),
}


class PaperValuesUnavailable(LookupError):
    """The requested paper numbers are not in the paper text (see the table's ``note``)."""


def table_names() -> list[str]:
    """Names of all recorded tables/figures (``table1`` ... ``table10``, ``figure2``)."""
    return list(PAPER_TABLES)


def paper_table(name: str) -> dict[str, Any]:
    """A deep copy of one recorded table (schema in the module docstring).

    Accepts ``"table3"``, ``"Table 3"``, ``"3"`` or ``3`` for tables and ``"figure2"``/``"Figure 2"``.
    Raises ``KeyError`` for an unknown name. ``values`` is ``None`` when the text has no numbers.
    """
    key = str(name).strip().lower().replace(" ", "")
    if key.isdigit():
        key = f"table{key}"
    if key not in PAPER_TABLES:
        raise KeyError(f"unknown paper table {name!r}; known: {table_names()}")
    return copy.deepcopy(PAPER_TABLES[key])


def relative_improvement_over_sac(name: str) -> dict[str, dict[str, float | None]]:
    """The paper's own relative improvement of each column over its SAC (agent) column, in percent.

    ``out[row][column] = 100 * (mean(column) - mean(SAC)) / |mean(SAC)|`` (the same formula as
    :func:`utility_jax.report.stats.relative_improvement`) for every non-reference column, from the
    paper's reported means (the per-seed values are not published, so there is no CI).

    Raises ``PaperValuesUnavailable`` when the table has no numbers in the text or no reference column.
    """
    t = paper_table(name)
    if t["values"] is None:
        raise PaperValuesUnavailable(f"{name}: {t['note']}")
    ref = t["reference_column"]
    if ref is None or ref not in (t["columns"] or ()):
        raise PaperValuesUnavailable(f"{name}: no reference (SAC) column")
    out: dict[str, dict[str, float | None]] = {}
    for row in t["rows"]:
        cells = t["values"][row]
        sac_mean = cells[ref][0]
        out[row] = {c: relative_improvement(cells[c][0], sac_mean) for c in t["columns"] if c != ref}
    return out


if __name__ == "__main__":  # print the available tables with the paper's relative improvements
    from utility_jax.report.stats import markdown_table

    for n in table_names():
        tab = PAPER_TABLES[n]
        if tab["values"] is None:
            print(f"## {n}: {tab['caption']}\n{tab['note']}\n")
            continue
        print(f"## {n}: {tab['caption']}\n")
        print(markdown_table(tab["values"], tab["columns"], show_ci=False))
        rel = relative_improvement_over_sac(n)
        cols = [c for c in tab["columns"] if c != tab["reference_column"]]
        print("| task | " + " | ".join(f"{c} vs SAC" for c in cols) + " |")
        print("| " + " | ".join(["---"] * (len(cols) + 1)) + " |")
        for r, d in rel.items():
            print(f"| {r} | " + " | ".join(f"{d[c]:+.1f}%" for c in cols) + " |")
        print()
