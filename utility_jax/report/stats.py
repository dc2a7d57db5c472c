"""Per-seed statistics for the paper-style results tables (numpy only, pure functions).

Every function takes the *final* evaluation returns of a method, one number per seed, and returns
plain Python floats / tuples / dicts (JSON-friendly). Conventions used throughout:

* ``std`` is the **sample** standard deviation (``ddof=1``) when there are at least two seeds and
  ``0.0`` for a single seed. The paper reports "mean and standard deviation computed using five
  random seeds" without saying which estimator; ``ddof=1`` is the unbiased-variance choice and is
  about 12% larger than the population std at n=5, i.e. the conservative one.
* Confidence intervals are **percentile bootstrap** intervals of the mean, deterministic given
  ``seed`` (``numpy.random.default_rng(seed)``). With 3-5 seeds they are narrow-ish and
  optimistic (percentile bootstrap under-covers at tiny n); read them as a descriptive spread of
  the mean, not as a calibrated test.
* Relative improvement in percent is ``100 * (mean(method) - mean(ref)) / |mean(ref)|``. Dividing
  by ``|mean(ref)|`` (not ``mean(ref)``) keeps the sign meaningful when the reference return is
  negative: positive always means "method is better". It is ``None`` when ``|mean(ref)|`` is at or
  below ``ref_eps`` (a percentage of ~0 is meaningless).

Non-finite inputs (NaN/inf, e.g. a diverged seed) raise ``ValueError`` rather than silently
propagating; drop or report such seeds explicitly upstream.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

__all__ = [
    "mean_std",
    "bootstrap_ci",
    "relative_improvement",
    "improvement",
    "summarise_cell",
    "format_cell",
    "markdown_table",
]

_MAX_BOOT_ELEMENTS = 2_000_000  # resample in blocks so n_boot * n never allocates more than this


def _as_1d(x: Any, name: str = "x") -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError(f"{name} is empty: need at least one per-seed value")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite values: {a.tolist()}")
    return a


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")


def mean_std(x: Any) -> tuple[float, float]:
    """Mean and standard deviation of per-seed values.

    Args:
      x: array-like of per-seed values (any shape; flattened).

    Returns:
      ``(mean, std)`` where ``std`` is the sample std (``ddof=1``) for ``n > 1`` and ``0.0`` for
      ``n == 1``.
    """
    a = _as_1d(x)
    std = float(np.std(a, ddof=1)) if a.size > 1 else 0.0
    return float(np.mean(a)), std


def _bootstrap_stat(
    samples: Sequence[np.ndarray],
    stat: Callable[..., np.ndarray],
    *,
    paired: bool,
    n_boot: int,
    seed: int,
) -> np.ndarray:
    """Bootstrap distribution of ``stat``: ``stat(*resampled)`` with each resample of shape (b, n).

    ``paired``: one index draw shared by all samples (they must have equal length), so pairs are
    resampled together; otherwise each sample is resampled independently.
    """
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    rng = np.random.default_rng(seed)
    n_max = max(s.size for s in samples)
    block = max(1, _MAX_BOOT_ELEMENTS // (n_max * len(samples)))
    out = []
    done = 0
    while done < n_boot:
        b = min(block, n_boot - done)
        if paired:
            idx = rng.integers(0, samples[0].size, size=(b, samples[0].size))
            res = [s[idx] for s in samples]
        else:
            res = [s[rng.integers(0, s.size, size=(b, s.size))] for s in samples]
        out.append(stat(*res))
        done += b
    return np.concatenate(out)


def _percentile_interval(dist: np.ndarray, level: float) -> tuple[float, float]:
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(dist, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_ci(
    x: Any, *, level: float = 0.95, n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of per-seed values.

    Resamples the seeds with replacement ``n_boot`` times and takes the ``(1-level)/2`` and
    ``1-(1-level)/2`` quantiles of the resampled means. Deterministic given ``seed``.

    Args:
      x: array-like of per-seed values.
      level: coverage level in (0, 1).
      n_boot: number of bootstrap resamples.
      seed: seed of ``numpy.random.default_rng``.

    Returns:
      ``(lo, hi)``. A single value, or a constant array, gives the degenerate interval ``(c, c)``
      exactly (no floating-point drift from averaging copies).
    """
    _check_level(level)
    a = _as_1d(x)
    if a.size == 1 or np.all(a == a[0]):
        return float(a[0]), float(a[0])
    dist = _bootstrap_stat([a], lambda r: r.mean(axis=1), paired=True, n_boot=n_boot, seed=seed)
    lo, hi = _percentile_interval(dist, level)
    # The bootstrap means lie in [min, max] mathematically; clip away rounding at the ends.
    return max(lo, float(a.min())), min(hi, float(a.max()))


def relative_improvement(method_mean: float, reference_mean: float, *, ref_eps: float = 1e-8) -> float | None:
    """Relative improvement in percent, ``100 * (method_mean - reference_mean) / |reference_mean|``.

    Positive means the method is better than the reference, also for a negative reference.

    Returns:
      The percentage, or ``None`` when ``|reference_mean| <= ref_eps`` (undefined / meaningless).
    """
    m, r = float(method_mean), float(reference_mean)
    if not (math.isfinite(m) and math.isfinite(r)):
        raise ValueError(f"non-finite means: method={m}, reference={r}")
    if abs(r) <= ref_eps:
        return None
    return 100.0 * (m - r) / abs(r)


def improvement(
    method_final: Any,
    reference_final: Any,
    *,
    paired: bool = True,
    level: float = 0.95,
    n_boot: int = 10_000,
    seed: int = 0,
    ref_eps: float = 1e-8,
) -> dict[str, Any]:
    """Improvement of a method over a reference from per-seed final returns.

    Paired (default): ``method_final[i]`` and ``reference_final[i]`` come from the same seed (e.g.
    UTILITY seed i improves SAC-agent seed i), so the statistics are those of the per-seed
    differences ``d = method - reference``: ``mean_diff = mean(d)``, ``std_diff = std(d)``
    (``ddof=1``), ``se_diff = std_diff / sqrt(n)`` and a percentile bootstrap CI of ``mean(d)``
    resampling seeds (pairs) together.

    Unpaired: the two samples are independent (lengths may differ); ``mean_diff`` is the
    difference of means, ``std_diff`` is ``None`` (there are no per-seed differences), ``se_diff`` is
    ``sqrt(s_m^2/n_m + s_r^2/n_r)`` and the CI resamples each sample independently.

    The relative improvement ``rel_pct`` is :func:`relative_improvement` of the two means (same in
    both modes); ``rel_pct_ci`` is its bootstrap percentile CI from the same resamples (``None``
    when ``rel_pct`` is, or when some resampled reference mean is within ``ref_eps`` of 0).

    Returns:
      dict with ``n`` (paired) or ``n_method``/``n_reference``, ``paired``, ``mean_diff``,
      ``std_diff``, ``se_diff``, ``ci`` (``(lo, hi)``), ``level``, ``method_mean``,
      ``reference_mean``, ``rel_pct``, ``rel_pct_ci``.
    """
    _check_level(level)
    m = _as_1d(method_final, "method_final")
    r = _as_1d(reference_final, "reference_final")
    out: dict[str, Any] = {"paired": paired, "level": level}
    if paired:
        if m.size != r.size:
            raise ValueError(f"paired improvement needs equal seed counts, got {m.size} and {r.size}")
        d = m - r
        mean_diff, std_diff = mean_std(d)
        out.update(n=int(m.size), mean_diff=mean_diff, std_diff=std_diff,
                   se_diff=std_diff / math.sqrt(m.size), ci=bootstrap_ci(d, level=level, n_boot=n_boot,
                                                                          seed=seed))
    else:
        _, sm = mean_std(m)
        _, sr = mean_std(r)
        mean_diff = float(m.mean() - r.mean())
        if m.size == 1 and r.size == 1:
            ci = (mean_diff, mean_diff)
        else:
            dist = _bootstrap_stat([m, r], lambda a, b: a.mean(axis=1) - b.mean(axis=1), paired=False,
                                   n_boot=n_boot, seed=seed)
            ci = _percentile_interval(dist, level)
        out.update(n_method=int(m.size), n_reference=int(r.size), mean_diff=mean_diff, std_diff=None,
                   se_diff=math.sqrt(sm**2 / m.size + sr**2 / r.size), ci=ci)
    mm, rm = float(m.mean()), float(r.mean())
    rel = relative_improvement(mm, rm, ref_eps=ref_eps)
    rel_ci = None
    if rel is not None:
        if (paired and m.size == 1) or (not paired and m.size == 1 and r.size == 1):
            rel_ci = (rel, rel)
        else:
            def rel_stat(a: np.ndarray, b: np.ndarray) -> np.ndarray:
                am, bm = a.mean(axis=1), b.mean(axis=1)
                with np.errstate(divide="ignore", invalid="ignore"):
                    return np.where(np.abs(bm) > ref_eps, 100.0 * (am - bm) / np.abs(bm), np.nan)

            dist = _bootstrap_stat([m, r], rel_stat, paired=paired, n_boot=n_boot, seed=seed)
            if np.all(np.isfinite(dist)):
                rel_ci = _percentile_interval(dist, level)
    out.update(method_mean=mm, reference_mean=rm, rel_pct=rel, rel_pct_ci=rel_ci)
    return out


def summarise_cell(
    values: Any,
    agent: Any,
    continued: Any | None = None,
    *,
    paired: bool = True,
    n_boot: int = 10_000,
    seed: int = 0,
) -> dict[str, Any]:
    """Summary of one (task, method) cell of a results table from per-seed final returns.

    Args:
      values: the method's per-seed final returns (e.g. UTILITY).
      agent: the SAC agent's per-seed final returns (the policy being improved; the paper's "SAC"
        column).
      continued: per-seed final returns of the "SAC continued" control (the agent trained on for the
        same extra env steps), or ``None`` when not run.
      paired: whether seed i of ``values`` improves seed i of ``agent``/``continued`` (see
        :func:`improvement`).
      n_boot, seed: bootstrap settings shared by every interval in the cell.

    Returns:
      dict with ``mean``, ``std`` (``ddof=1``), ``ci95`` (bootstrap CI of the mean), ``n``,
      ``vs_agent`` (:func:`improvement` over ``agent``) and ``vs_continued`` (over ``continued``,
      ``None`` when ``continued`` is ``None``).
    """
    a = _as_1d(values, "values")
    mean, std = mean_std(a)
    kw = dict(paired=paired, level=0.95, n_boot=n_boot, seed=seed)
    return {
        "mean": mean,
        "std": std,
        "ci95": bootstrap_ci(a, level=0.95, n_boot=n_boot, seed=seed),
        "n": int(a.size),
        "vs_agent": improvement(a, agent, **kw),
        "vs_continued": None if continued is None else improvement(a, continued, **kw),
    }


def _cell_parts(cell: Any) -> tuple[float, float, tuple[float, float] | None, float | None] | None:
    """(mean, std, ci or None, rel_pct vs agent or None) of a table cell, or None if it is empty."""
    if cell is None:
        return None
    if isinstance(cell, Mapping):
        if cell.get("mean") is None:
            return None
        ci = cell.get("ci95", cell.get("ci"))
        vs = cell.get("vs_agent")
        rel = vs.get("rel_pct") if isinstance(vs, Mapping) else None
        std = cell.get("std")
        return float(cell["mean"]), float("nan") if std is None else float(std), ci, rel
    if isinstance(cell, tuple) and len(cell) == 2 and all(np.ndim(c) == 0 for c in cell):
        return float(cell[0]), float(cell[1]), None, None
    mean, std = mean_std(cell)  # raw per-seed values
    return mean, std, None, None


def format_cell(cell: Any, *, digits: int = 2, show_ci: bool = True, show_rel: bool = False,
                missing: str = "—", sep: str = "<br>") -> str:
    """Markdown text of one cell: ``'mean ± std'``, then optional lines ``'[lo, hi]'`` and ``'+x.x%'``.

    ``cell`` may be a :func:`summarise_cell` dict (or any mapping with ``mean``/``std`` and optional
    ``ci95``/``ci``), a ``(mean, std)`` *tuple* (e.g. a paper value), raw per-seed values (a list or
    array, even of length 2), or ``None``
    (rendered as ``missing``). Extra lines are joined with ``sep`` (``<br>`` renders as a line break
    inside a markdown table cell). ``show_rel`` adds the relative improvement over the agent when
    the cell carries a ``vs_agent`` entry.
    """
    parts = _cell_parts(cell)
    if parts is None:
        return missing
    mean, std, ci, rel = parts
    lines = [f"{mean:.{digits}f} ± {std:.{digits}f}"]
    if show_ci and ci is not None:
        lines.append(f"[{float(ci[0]):.{digits}f}, {float(ci[1]):.{digits}f}]")
    if show_rel and rel is not None:
        lines.append(f"{rel:+.1f}% vs agent")
    return sep.join(lines)


def markdown_table(
    rows: Mapping[str, Mapping[str, Any]],
    columns: Sequence[str],
    *,
    row_header: str = "task",
    column_labels: Mapping[str, str] | None = None,
    row_labels: Mapping[str, str] | None = None,
    digits: int = 2,
    show_ci: bool = True,
    show_rel: bool = False,
    paper: Mapping[str, Mapping[str, Any]] | None = None,
    paper_columns: Sequence[str] | None = None,
    paper_layout: str = "columns",
    paper_suffix: str = " (paper)",
    missing: str = "—",
) -> str:
    """Render a results table as GitHub markdown.

    Args:
      rows: ``{row (task): {column: cell}}``; cells as accepted by :func:`format_cell`. Row order is
        the mapping's order.
      columns: the column keys to render, in order (e.g. ``["SAC agent", "SAC continued",
        "UTILITY"]``); a missing cell renders as ``missing``.
      row_header: the first header cell.
      column_labels / row_labels: display names (default: the keys themselves).
      digits, show_ci, show_rel: see :func:`format_cell`.
      paper: optional paper reference values ``{row: {paper column: (mean, std) | None}}`` (e.g.
        ``paper_table("table3")["values"]``); rows of ``rows`` absent from it render as ``missing``.
      paper_columns: which paper columns to show (default: ``columns`` when ``paper_layout ==
        "rows"``, else every column of the first paper row).
      paper_layout: ``"columns"`` appends one column per paper column, headed ``label + paper_suffix``;
        ``"rows"`` adds, after each row, a row ``label + paper_suffix`` with the paper's value of
        each column in ``paper_columns`` (which must then be a subset of ``columns``).
      missing: text of an empty cell.

    Returns:
      The table text, one line per row, ending with a newline.
    """
    if paper_layout not in ("columns", "rows"):
        raise ValueError(f"paper_layout must be 'columns' or 'rows', got {paper_layout!r}")
    clab = dict(column_labels or {})
    rlab = dict(row_labels or {})
    fmt = dict(digits=digits, show_ci=show_ci, show_rel=show_rel, missing=missing)
    paper_fmt = dict(fmt, show_ci=False, show_rel=False)
    if paper is not None and paper_columns is None:
        if paper_layout == "rows":
            paper_columns = list(columns)
        else:
            first = next(iter(paper.values()), {})
            paper_columns = list(first or {})
    paper_columns = list(paper_columns or [])
    if paper is not None and paper_layout == "rows":
        extra = [c for c in paper_columns if c not in columns]
        if extra:
            raise ValueError(f"paper_layout='rows' needs paper_columns within columns; extra: {extra}")

    header = [row_header] + [clab.get(c, c) for c in columns]
    if paper is not None and paper_layout == "columns":
        header += [clab.get(c, c) + paper_suffix for c in paper_columns]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(cells) + " |"

    out = [line(header), line(["---"] * len(header))]
    for key, cells in rows.items():
        label = rlab.get(key, key)
        row = [label] + [format_cell((cells or {}).get(c), **fmt) for c in columns]
        prow = (paper or {}).get(key) or {}
        if paper is not None and paper_layout == "columns":
            row += [format_cell(prow.get(c), **paper_fmt) for c in paper_columns]
        out.append(line(row))
        if paper is not None and paper_layout == "rows":
            out.append(line([label + paper_suffix]
                            + [format_cell(prow.get(c), **paper_fmt) if c in paper_columns else missing
                               for c in columns]))
    return "\n".join(out) + "\n"
