"""One line for a YAML file that does not parse: the file, line and column, and what the parser expected."""

from __future__ import annotations

from pathlib import Path

__all__ = ["yaml_error_line"]


def yaml_error_line(path: str | Path, error: Exception, line_offset: int = 0) -> str:
    """E.g. "calib.yaml: not valid YAML at line 3, column 5: mapping values are not allowed here".

    PyYAML's own message runs to four or five lines (context, the string's name, a caret drawing);
    this keeps the problem and where it is. ``line_offset`` is added to the parser's line numbers.
    """
    mark = getattr(error, "problem_mark", None) or getattr(error, "context_mark", None)
    problem = getattr(error, "problem", None) or str(error).splitlines()[0]
    context = getattr(error, "context", None)
    where = f" at line {mark.line + 1 + line_offset}, column {mark.column + 1}" if mark is not None else ""
    what = f"{problem} ({context})" if context else problem
    return f"{path}: not valid YAML{where}: {' '.join(what.split())}"
