"""Table rows that compare checkouts of mipstereo run alternately on one machine.

A benchmark run as ``PYTHONPATH=CHECKOUT/src python benchmarks/SCRIPT.py`` times whichever
mipstereo it imports; its row starts with that checkout's folder and commit, so the rows of
several checkouts, printed one after another, form one table under a single header.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

import torch

import mipstereo

try:
    from mipstereo.provenance import git_commit
except ImportError:  # a checkout from before mipstereo.provenance: its row names its folder only
    def git_commit(short: bool = False) -> str | None:
        return None


def machine_line(threads: int, what: str) -> str:
    """``# host cpu, N CPUs, torch V (T threads); what``: the line above the table."""
    return (f"# {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"torch {torch.__version__} ({threads} threads); {what}")


def header(threads: int, what: str, columns: list[str]) -> str:
    """The machine line and the header of a table whose rows :func:`row` prints (right-aligned figures)."""
    return (machine_line(threads, what) + "\n| code | commit | " + " | ".join(columns) + " |\n|---|---|"
            + "---:|" * len(columns))


def row(cells: list[str]) -> str:
    """One table row: the imported checkout's folder and commit, then ``cells``."""
    return f"{code_cells()} " + " | ".join(cells) + " |"


def code_cells() -> str:
    """``| folder | commit |``: the first two cells of a row, naming the checkout that was imported."""
    return f"| {Path(mipstereo.__file__).resolve().parents[2]} | {git_commit(short=True)} |"
