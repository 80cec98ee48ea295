"""Where a result came from: the git commit of the code that produced it."""

from __future__ import annotations

import subprocess
from pathlib import Path

_HERE = Path(__file__).resolve().parent


def _git(*args: str, where: Path) -> subprocess.CompletedProcess | None:
    try:
        return subprocess.run(["git", *args], cwd=where, capture_output=True, text=True, timeout=10, check=False)
    except (OSError, subprocess.SubprocessError):
        return None


def git_commit(short: bool = False, where: Path = _HERE) -> str | None:
    """The commit of the git checkout ``where`` lies in (default: mipstereo's own; abbreviated with
    ``short``), with ``-dirty`` appended when tracked files differ from it (as ``git describe --dirty``),
    so a figure from uncommitted code says so; None when it is not a git checkout (an installed wheel)
    or git is missing."""
    head = _git("rev-parse", *(["--short"] if short else []), "HEAD", where=where)
    if head is None or head.returncode != 0 or not head.stdout.strip():
        return None
    changed = _git("diff", "--quiet", "HEAD", "--", where=where)
    return head.stdout.strip() + ("-dirty" if changed is not None and changed.returncode == 1 else "")
