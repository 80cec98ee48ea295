"""The interim ``mipstereo demo``: says what it is, fuses generated latents, and the GP helps."""

from __future__ import annotations

import argparse
import re

import pytest

from mipstereo.commands import demo


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    demo.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_demo_says_it_is_interim_and_the_smoother_beats_the_filter_beats_nothing(capsys):
    assert demo.run(_args("--frames", "60", "--dims", "16")) == 0
    out = capsys.readouterr().out
    assert "GENERATED latent codes" in out and "not built yet" in out
    rmse = {}
    for label in ("none", "filter", "smoother"):
        row = next(line for line in out.splitlines() if line.startswith(f"| {label}"))
        rmse[label] = float(re.split(r"\s*\|\s*", row)[2])
    assert rmse["smoother"] < rmse["filter"] < rmse["none"]


def test_demo_rejects_bad_arguments():
    with pytest.raises(ValueError, match="--frames"):
        demo.run(_args("--frames", "1"))
    with pytest.raises(ValueError, match="--rate-hz"):
        demo.run(_args("--rate-hz", "0"))
