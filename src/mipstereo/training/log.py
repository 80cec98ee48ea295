"""The training log: log.csv (one row per step and per validation, rewritten from a resumed run's rows,
then appended and flushed per row) and, optionally, TensorBoard events."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from mipstereo.atomic import atomic_write_text
from mipstereo.fusion import FusionParameters

__all__ = ["LOG_COLUMNS", "TrainingLog", "hyper_columns"]

LOG_COLUMNS = ("step", "stage", "prior", "data", "loss", "lr", "gp_lr", "magnitude", "lengthscale", "noise_var",
               "d1_all", "epe", "seconds")


def hyper_columns(params: FusionParameters | None) -> dict[str, str]:
    """The latent level's hyperparameters as log columns."""
    if params is None:
        return {"magnitude": "", "lengthscale": "", "noise_var": ""}
    d = params.priors[params.latent_name].to_dict()
    if d["kernel"] == "product":
        mags, lens = ([repr(f[k]) for f in d["factors"]] for k in ("magnitude", "lengthscale"))
        return {"magnitude": ";".join(mags), "lengthscale": ";".join(lens), "noise_var": repr(d["noise_var"])}
    return {"magnitude": repr(d["magnitude"]), "lengthscale": repr(d["lengthscale"]), "noise_var": repr(d["noise_var"])}


class TrainingLog:
    """log.csv (rank 0): rewritten from the resumed rows at start, then appended and flushed per row."""

    def __init__(self, path: Path, rows: list[dict[str, str]], tensorboard_dir: Path | None):
        self.path, self.rows = path, list(rows)
        text = io.StringIO()
        writer = csv.DictWriter(text, LOG_COLUMNS)
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_text(path, text.getvalue())
        self._stream = path.open("a", newline="")
        self._writer = csv.DictWriter(self._stream, LOG_COLUMNS)
        self._board = _tensorboard(tensorboard_dir)

    def add(self, **values: Any) -> None:
        row = {k: _cell(values.get(k)) for k in LOG_COLUMNS}
        self.rows.append(row)
        self._writer.writerow(row)
        self._stream.flush()
        if self._board is not None:
            tag = f"{values['stage']}/{values['prior']}" + (f"/{values['data']}" if values.get("data") else "")
            for key in ("loss", "d1_all", "epe", "lr"):
                if isinstance(values.get(key), float):
                    self._board.add_scalar(f"{key}/{tag}", values[key], int(values["step"]))

    def close(self) -> None:
        self._stream.close()
        if self._board is not None:
            self._board.close()


def _cell(value: Any) -> str:
    """CSV text: floats in full precision (repr round-trips), None as empty."""
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


def _tensorboard(folder: Path | None):
    if folder is None:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional (pip install mipstereo[tensorboard])
        import warnings

        warnings.warn("tensorboard = true but the tensorboard package is not installed; writing log.csv only",
                      RuntimeWarning, stacklevel=3)
        return None
    return SummaryWriter(str(folder))
