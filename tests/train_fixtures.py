"""Tiny training data and configs for the training tests: stereo pairs with an exactly known disparity.

Each sequence is a blurred random texture seen by a camera that pans (the left image slides over the
texture) with poses (rotation and translation) from which the folder loader derives a gyro stream;
the right image is the left one shifted by the sequence's disparity, so the ground truth is exact.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from mipstereo.data import folder
from mipstereo.data.sequence import Calibration, Poses, Sequence

SIZE = (64, 64)  # the smallest DispNetC input (a multiple of 64)


def shifted_sequence(seed: int, n: int = 8, size: tuple[int, int] = SIZE, disparity: int | None = None) -> Sequence:
    """right[:, x] = left[:, x + d] exactly (integer d px, constant per frame, varying over frames)."""
    rng = np.random.default_rng(seed)
    h, w = size
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (h, w + 4 * n + 32, 3)).astype(np.float32), (0, 0), 1.2)
    texture = np.clip((texture - texture.mean()) * 3 + 128, 0, 255).astype(np.uint8)
    left, right, gt = [], [], []
    for i in range(n):
        d = disparity if disparity is not None else 2 + (seed + i) % 5
        x = np.arange(w) + 2 * i
        left.append(texture[:, x])
        right.append(texture[:, x + d])
        gt.append(np.full((h, w), float(d), np.float32))
    times = np.arange(n) / 10.0
    rotations = Rotation.from_rotvec(np.outer(times, [0.02, 0.4, 0.05])).as_matrix()
    positions = np.outer(times, [0.3, 0.0, 0.1])
    calib = Calibration(fx=60.0, fy=60.0, cx=w / 2, cy=h / 2, baseline_m=0.1, width=w, height=h)
    return Sequence(np.stack(left), np.stack(right), times, calib, disparity=np.stack(gt),
                    poses=Poses(positions, rotations), name=f"shifted-{seed}")


def write_sequences(root: Path, seeds: tuple[int, ...] = (0, 1), n: int = 8) -> Path:
    """Sequence folders root/seq<seed> (poses.csv, no imu.csv: the loader derives the gyro)."""
    for seed in seeds:
        folder.save(shifted_sequence(seed, n), root / f"seq{seed}")
    return root


def toml_config(out: Path, data: Path, validation: Path | None = None, **sections: dict) -> str:
    """A tiny two-stage config on folder data; ``sections`` override keys per table ({"stage1": {...}})."""
    tables = {
        "": {"seed": 5, "out": str(out), "threads": 1, "checkpoint_every": 2, "progress": False},
        "model": {"width": 0.125, "max_displacement": 4},
        "data": {"source": "folders", "folders": [str(data)], "crop_size": list(SIZE)},
        "stage1": {"steps": 2, "batch_size": 2, "warmup_steps": 1, "lr": 1e-3},
        "stage2": {"steps": 5, "batch_size": 2, "warmup_steps": 1, "max_gap": 3,
                   "priors": ["none", "time", "gyro", "time*gyro", "pose"], "gp_lr": 0.05,
                   "levels": ["latent"], "compensate": "none", "noise": "fixed"},  # the paper's fusion
        "validation": {"every": 4, "frames": 4, "sequences": 1 if validation else 0,
                       "folders": [str(validation)] if validation else []},
    }
    for name, values in sections.items():
        tables[name].update(values)
    lines = []
    for name, values in tables.items():
        if name:
            lines.append(f"[{name}]")
        lines.extend(f"{key} = {_toml(value)}" for key, value in values.items())
    return "\n".join(lines) + "\n"


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``python -m mipstereo ARGS`` and fail with its output if it fails."""
    result = subprocess.run([sys.executable, "-m", "mipstereo", *args], capture_output=True, text=True,
                            timeout=timeout, check=False)
    assert result.returncode == 0, f"mipstereo {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return result


def read_log(path: Path) -> list[dict[str, str]]:
    import csv

    with path.open(newline="") as stream:
        return list(csv.DictReader(stream))
