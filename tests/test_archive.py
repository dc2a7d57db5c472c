"""experiments/archive.py: archived result files come back bit-identical from git history."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tarfile

import pytest
from experiment_scripts import ROOT, load_experiment

archive = load_experiment("archive")


def _git(repo, *args):
    return subprocess.run(["git", "-C", str(repo), *args], check=True, capture_output=True,
                          text=True).stdout.strip()


@pytest.fixture
def repo(tmp_path):
    """A git repository with one committed runs.tgz and one committed text file."""
    r = tmp_path / "repo"
    (r / "results" / "cell").mkdir(parents=True)
    _git(r, "init", "-q")
    _git(r, "config", "user.email", "t@t")
    _git(r, "config", "user.name", "t")
    src = tmp_path / "metrics.jsonl"
    src.write_text(json.dumps({"seed": 0, "chunk": 0, "eval_return": 1.5}) + "\n")
    with tarfile.open(r / "results" / "cell" / "runs.tgz", "w:gz") as tf:
        tf.add(src, arcname="cell+sac/sac/metrics.jsonl")
    (r / "results" / "notes.txt").write_text("kept\n")
    _git(r, "add", ".")
    _git(r, "commit", "-qm", "results")
    return r


def test_move_then_resolve_restores_the_same_bytes(repo):
    path = repo / "results" / "cell" / "runs.tgz"
    data = path.read_bytes()
    entries = archive.move([path], repo)
    assert not path.exists()
    assert _git(repo, "ls-files", "results/cell/runs.tgz") == ""  # removed from the index too
    manifest = json.loads((repo / archive.MANIFEST).read_text())
    assert entries == manifest
    assert manifest["results/cell/runs.tgz"] == {
        "commit": _git(repo, "rev-parse", "HEAD"),
        "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    _git(repo, "commit", "-qm", "archive")

    got = archive.resolve(path, repo)
    assert got == repo / ".archive" / "results" / "cell" / "runs.tgz"
    assert got.read_bytes() == data
    got.write_bytes(b"corrupt")  # a damaged copy is written again from history
    assert archive.resolve(path, repo).read_bytes() == data


def test_resolve_leaves_existing_and_unknown_paths_alone(repo):
    kept = repo / "results" / "notes.txt"
    assert archive.resolve(kept, repo) == kept
    missing = repo / "results" / "nothing.tgz"
    assert archive.resolve(missing, repo) == missing
    assert not (repo / ".archive").exists()


def test_move_refuses_untracked_and_modified_files(repo):
    new = repo / "results" / "new.tgz"
    new.write_bytes(b"x")
    with pytest.raises(archive.ArchiveError, match="not tracked"):
        archive.move([new], repo)
    with pytest.raises(archive.ArchiveError, match="is a folder"):
        archive.move([repo / "results" / "cell"], repo)
    (repo / "results" / "notes.txt").write_text("changed\n")
    with pytest.raises(archive.ArchiveError, match="differs from HEAD"):
        archive.move([repo / "results" / "notes.txt"], repo)
    assert not (repo / archive.MANIFEST).exists()  # nothing half-archived


def test_restore_says_what_to_do_without_the_commit_or_with_a_wrong_hash(repo):
    manifest = {"results/gone.tgz": {"commit": "0" * 40, "sha256": "0" * 64, "bytes": 1},
                "results/notes.txt": {"commit": _git(repo, "rev-parse", "HEAD"),
                                      "sha256": "0" * 64, "bytes": 5}}
    (repo / archive.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(archive.ArchiveError, match="unshallow"):
        archive.restore("results/gone.tgz", repo)
    with pytest.raises(archive.ArchiveError, match="SHA-256"):
        archive.restore("results/notes.txt", repo)
    with pytest.raises(archive.ArchiveError, match="not in"):
        archive.restore("results/other.tgz", repo)


def test_an_analysis_script_reads_an_archived_runs_tgz_by_its_old_path(repo, tmp_path,
                                                                       monkeypatch):
    drift = load_experiment("shaping_drift")
    path = repo / "results" / "cell" / "runs.tgz"
    archive.move([path], repo)
    monkeypatch.setattr(sys.modules["archive"], "ROOT", repo)  # the module the script imported
    (root,) = drift.unpack_sources([path], tmp_path / "unpacked", ("metrics.jsonl",), "t")
    got = drift.read_metrics(root / "cell+sac" / "sac" / "metrics.jsonl")
    assert got[(0, 0)]["eval_return"] == 1.5


def test_the_projects_manifest_matches_its_commits():
    """Every file the project archived is in git history with the recorded hash and size."""
    if _git(ROOT, "rev-parse", "--is-shallow-repository") == "true":
        pytest.skip("a shallow clone has no history to check")
    manifest = archive.load_manifest(ROOT)
    for rel, entry in manifest.items():
        assert not (ROOT / rel).exists(), f"{rel} is archived but still in the tree"
        data = subprocess.run(["git", "-C", str(ROOT), "show", f"{entry['commit']}:{rel}"],
                              check=True, capture_output=True).stdout
        assert len(data) == entry["bytes"] and hashlib.sha256(data).hexdigest() == entry[
            "sha256"], rel
