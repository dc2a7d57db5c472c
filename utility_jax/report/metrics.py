"""Metrics files of a run directory: JSON lines, one record per chunk (and per seed)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np


def to_jsonable(x: Any) -> Any:
    """Convert numpy/jax scalars and arrays (recursively) into plain JSON types."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return np.asarray(x).tolist()
    return x


def append_jsonl(path: Path, records: Iterable[dict]) -> None:
    """Append records to a JSON-lines file (created if missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        for r in records:
            f.write(json.dumps(to_jsonable(r)) + "\n")


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` (made JSON-able) to ``path`` whole: to a temporary file, then renamed, so a
    kill mid-write leaves the previous file (or none), never half of one."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(to_jsonable(obj), indent=1))
    tmp.replace(path)


def read_jsonl(path: Path) -> list[dict]:
    """All records of a JSON-lines file ([] if it does not exist); a torn last line is dropped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return out


def truncate_jsonl(path: Path, keep: Callable[[dict], bool] | None = None) -> None:
    """Rewrite a JSON-lines file keeping only records for which keep(record) is true."""
    recs = [r for r in read_jsonl(path) if keep is None or keep(r)]
    Path(path).write_text("".join(json.dumps(r) + "\n" for r in recs))


def git_commit(cwd: str | Path | None = None) -> str:
    """The short commit hash of the checkout at ``cwd`` (default: the current directory), with
    ``+dirty`` when its tracked files differ from that commit (``"unknown"`` outside a git
    checkout), for the provenance of results files. The device machine runs a copy of the
    working tree whose HEAD can be older than the code it holds: there the suffix says so."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True, cwd=cwd).stdout.strip()
        dirty = subprocess.run(["git", "diff", "--quiet", "HEAD", "--"], capture_output=True,
                               cwd=cwd).returncode == 1
    except Exception:  # noqa: BLE001 - no git, or not a checkout
        return "unknown"
    return head + ("+dirty" if dirty else "")
