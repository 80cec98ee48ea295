"""Prior files: GP hyperparameters per prior kind as a small JSON file (``mipstereo fit-prior`` writes them).

Format (version 1)::

    {
      "format": "mipstereo-prior",
      "version": 1,
      "priors": {"gyro": {"kernel": "matern32", "magnitude": 0.8, "lengthscale": 0.4, "noise_var": 0.3}},
      "metadata": {"sequence": "...", "model": "...", "log_marginal_likelihood": {...}}
    }

Each entry of ``priors`` is a :meth:`GPPrior.to_dict` and must pass :meth:`GPPrior.from_dict`. Files
are written atomically (temporary file in the same folder, then ``os.replace``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from mipstereo.atomic import atomic_write_text

from .kernels import GPPrior

__all__ = ["PRIOR_FORMAT", "PRIOR_VERSION", "load_prior_file", "save_prior_file"]

PRIOR_FORMAT = "mipstereo-prior"
PRIOR_VERSION = 1


def _check_priors(priors: Any, where: str) -> dict[str, dict]:
    if not isinstance(priors, dict) or not priors:
        raise ValueError(
            f"{where}: 'priors' must be a non-empty object of prior name -> hyperparameters, got {priors!r}"
        )
    checked = {}
    for name, values in priors.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"{where}: prior names must be non-empty strings, got {name!r}")
        try:
            checked[name] = GPPrior.from_dict(values).to_dict()
        except (TypeError, ValueError, KeyError) as error:
            raise ValueError(
                f"{where}: prior {name!r} is not valid GP hyperparameters ({error}): {values!r}"
            ) from None
    return checked


def load_prior_file(path: str | os.PathLike[str]) -> dict[str, dict]:
    """Read a prior file: prior name -> ``GPPrior.to_dict()`` (validated). Errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"prior file not found: {path}")
    try:
        content = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as error:
        raise ValueError(
            f"{path}: not valid JSON (line {error.lineno}, column {error.colno}: {error.msg})"
        ) from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (expected a JSON prior file)") from None
    if not isinstance(content, dict) or content.get("format") != PRIOR_FORMAT:
        found = content.get("format") if isinstance(content, dict) else type(content).__name__
        raise ValueError(f"{path}: not a mipstereo prior file (format {found!r}, expected {PRIOR_FORMAT!r})")
    if content.get("version") != PRIOR_VERSION:
        raise ValueError(
            f"{path}: prior file version {content.get('version')!r} is not supported "
            f"(this mipstereo reads version {PRIOR_VERSION})"
        )
    return _check_priors(content.get("priors"), str(path))


def save_prior_file(
    path: str | os.PathLike[str], priors: dict[str, dict], metadata: dict[str, Any] | None = None
) -> Path:
    """Write ``priors`` (name -> ``GPPrior.to_dict()``) and JSON-serialisable ``metadata`` atomically."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write prior file {path}: folder {path.parent} does not exist")
    content = {
        "format": PRIOR_FORMAT,
        "version": PRIOR_VERSION,
        "priors": _check_priors(priors, str(path)),
        "metadata": dict(metadata or {}),
    }
    try:
        text = json.dumps(content, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as error:
        raise ValueError(
            f"{path}: metadata must be JSON-serialisable with finite numbers ({error})"
        ) from None
    atomic_write_text(path, text, durable=True)
    return path
