"""utility_jax.report.metrics.git_commit: the commit of a results file says when the code that
wrote it differs from that commit (the device machine's copy of the working tree)."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from utility_jax.report.metrics import git_commit

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _git(d, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=d,
                   check=True, capture_output=True)


def test_commit_is_marked_dirty_exactly_when_tracked_files_differ(tmp_path):
    assert git_commit(tmp_path) == "unknown"  # not a checkout
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    _git(tmp_path, "add", "a.py")
    _git(tmp_path, "commit", "-qm", "a")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=tmp_path, text=True,
                          capture_output=True, check=True).stdout.strip()
    assert git_commit(tmp_path) == head
    (tmp_path / "untracked.json").write_text("{}")  # results written beside the code: clean
    assert git_commit(tmp_path) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == head + "+dirty"
