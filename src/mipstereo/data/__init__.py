"""Stereo sequences: the in-memory type and the loaders that produce it."""

from mipstereo.data.sequence import Calibration, GyroStream, LazyFrames, Poses, Sequence

__all__ = ["Calibration", "GyroStream", "LazyFrames", "Poses", "Sequence"]
