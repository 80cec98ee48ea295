"""git_commit against git's own answer: the HEAD of a repository written here, and whether it is dirty."""

from __future__ import annotations

import subprocess
from pathlib import Path

from mipstereo.provenance import git_commit


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org", *args], cwd=repo,
                          capture_output=True, text=True, check=True).stdout.strip()


def test_commit_and_dirty_flag_of_a_repository(tmp_path):
    _git(tmp_path, "init", "-q")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-qm", "first")
    head = _git(tmp_path, "rev-parse", "HEAD")
    assert git_commit(where=tmp_path) == head
    assert git_commit(short=True, where=tmp_path) == _git(tmp_path, "rev-parse", "--short", "HEAD")
    (tmp_path / "untracked.txt").write_text("not part of the code\n")
    assert git_commit(where=tmp_path) == head  # untracked files do not make a checkout dirty
    (tmp_path / "a.txt").write_text("two\n")
    assert git_commit(where=tmp_path) == head + "-dirty"


def test_no_repository_gives_none(tmp_path):
    assert git_commit(where=tmp_path) is None
