"""Archived result files: moved out of the working tree, kept in git history, restored on demand.

A device call carries the whole working tree, at most 64 MiB with the wheels (docs/RESULTS.md,
"Pending device calls"), and every cell adds its bundle and runs. Result files that no device
call reads (the runs.tgz of older cells, which only the dev CPU's analysis scripts read) are
therefore *archived*: ``move`` records each file's commit, SHA-256 and size in
``results/ARCHIVE.json`` and removes it from the tree (``git rm``; commit the change). The file
stays in git history, and :func:`resolve` brings it back: the analysis scripts
(``shaping_drift.py``, ``temperature_phase.py``, ``probe_table.py``, ``imitation_budget.py``,
``irl_objective_pair.py``) pass each source path through it, so their documented commands keep
working, the path named as before. A restored file goes to ``.archive/<path>`` (ignored by git,
so it is neither committed again nor carried to the device), checked against its SHA-256.

    python experiments/archive.py move results/gpu_h100_s43/runs.tgz ...   # then git commit
    python experiments/archive.py list
    python experiments/archive.py restore [PATH ...]      # into .archive/ (all when none named)

A clone without the history (``git clone --depth 1``) cannot restore: :class:`ArchiveError`
says to run ``git fetch --unshallow``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The repository's root (this script lives in ``experiments/``)."""

MANIFEST = Path("results") / "ARCHIVE.json"
"""The manifest, relative to the repository's root: {path: {"commit", "sha256", "bytes"}}."""

CACHE = Path(".archive")
"""Where restored files go, relative to the repository's root (listed in ``.gitignore``)."""


class ArchiveError(RuntimeError):
    """An archived file could not be moved or restored; the message says what to do."""


def _git(repo: Path, *args: str, binary: bool = False):
    out = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, check=False)
    if out.returncode:
        raise ArchiveError(f"git {' '.join(args)} failed in {repo}: "
                           f"{out.stderr.decode(errors='replace').strip()}")
    return out.stdout if binary else out.stdout.decode().strip()


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def load_manifest(repo: Path | None = None) -> dict[str, dict]:
    """The manifest's entries ({} when there is none yet); ``repo`` defaults to :data:`ROOT`."""
    path = (repo or ROOT) / MANIFEST
    if not path.exists():
        return {}
    return json.loads(path.read_text())


def _relative(path: Path, repo: Path) -> str | None:
    """``path`` relative to ``repo`` as a POSIX string, or None when it lies outside it."""
    full = path if path.is_absolute() else Path.cwd() / path
    try:
        return full.resolve().relative_to(repo.resolve()).as_posix()
    except ValueError:
        return None


def move(paths: list[Path], repo: Path | None = None) -> dict[str, dict]:
    """Archive ``paths``: each must be tracked and unchanged since HEAD; records HEAD's commit,
    the SHA-256 and the size of each in the manifest, then ``git rm`` each (left to commit).
    Returns the new entries. :class:`ArchiveError` for a folder, a file outside the
    repository, or one untracked or modified."""
    repo = repo or ROOT
    manifest = load_manifest(repo)
    head = _git(repo, "rev-parse", "HEAD")
    entries = {}
    for p in paths:
        rel = _relative(p, repo)
        if rel is None:
            raise ArchiveError(f"{p} is outside the repository {repo}")
        if (repo / rel).is_dir():
            raise ArchiveError(f"{rel} is a folder: name the files in it to archive")
        if not _git(repo, "ls-files", "--", rel):
            raise ArchiveError(f"{rel} is not tracked by git: commit it before archiving it")
        if _git(repo, "status", "--porcelain", "--", rel):
            raise ArchiveError(f"{rel} differs from HEAD: commit it before archiving it")
        data = _git(repo, "show", f"{head}:{rel}", binary=True)
        entries[rel] = {"commit": head, "sha256": _sha256(data), "bytes": len(data)}
    manifest.update(entries)
    (repo / MANIFEST).write_text(json.dumps(dict(sorted(manifest.items())), indent=1) + "\n")
    _git(repo, "rm", "-q", "--", *entries)
    _git(repo, "add", "--", MANIFEST.as_posix())
    return entries


def restore(rel: str, repo: Path | None = None) -> Path:
    """The archived file ``rel`` (a path relative to the repository's root, as in the manifest)
    under ``.archive/``, written from its commit if it is not there already, checked against its
    SHA-256. :class:`ArchiveError` when ``rel`` is not archived, its commit is missing (a shallow
    clone) or the content does not match."""
    repo = repo or ROOT
    entry = load_manifest(repo).get(rel)
    if entry is None:
        raise ArchiveError(f"{rel} is not in {MANIFEST}")
    dest = repo / CACHE / rel
    if dest.is_file() and _sha256(dest.read_bytes()) == entry["sha256"]:
        return dest
    try:
        data = _git(repo, "show", f"{entry['commit']}:{rel}", binary=True)
    except ArchiveError as e:
        raise ArchiveError(f"{rel} is archived at commit {entry['commit']}, which this clone "
                           f"lacks (`git fetch --unshallow` fetches the history): {e}") from e
    if _sha256(data) != entry["sha256"]:
        raise ArchiveError(f"{rel} at commit {entry['commit']} does not match its SHA-256 in "
                           f"{MANIFEST}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(dest.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(dest)
    return dest


def resolve(path: Path, repo: Path | None = None) -> Path:
    """``path`` itself when it exists; else, when it names an archived file, that file restored
    under ``.archive/`` (a note on stderr); else ``path`` unchanged, for the caller's own error."""
    repo = repo or ROOT
    path = Path(path)
    if path.exists():
        return path
    rel = _relative(path, repo)
    if rel is None or rel not in load_manifest(repo):
        return path
    dest = restore(rel, repo)
    print(f"[archive] {rel}: archived, read from {dest.relative_to(repo)}", file=sys.stderr)
    return dest


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: ``move``, ``list`` or ``restore``."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    m = sub.add_parser("move", help="archive tracked files (then commit)")
    m.add_argument("paths", nargs="+", type=Path)
    sub.add_parser("list", help="the archived files")
    r = sub.add_parser("restore", help="restore archived files into .archive/")
    r.add_argument("paths", nargs="*", type=Path, help="default: every archived file")
    args = p.parse_args(argv)
    try:
        if args.command == "move":
            entries = move(args.paths)
            total = sum(e["bytes"] for e in entries.values())
            print(f"archived {len(entries)} file(s), {total / 1e6:.2f} MB: commit the change")
        elif args.command == "list":
            for rel, e in load_manifest().items():
                print(f"{rel}\t{e['bytes'] / 1e6:.2f} MB\tcommit {e['commit'][:10]}")
        else:
            rels = ([_relative(x, ROOT) or str(x) for x in args.paths] if args.paths
                    else list(load_manifest()))
            for rel in rels:
                print(restore(rel).relative_to(ROOT))
    except ArchiveError as e:
        print(f"archive.py: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
