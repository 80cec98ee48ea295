"""How much of the sequence each frame's posterior sees: :class:`Method`, the one definition of the
posterior's modes (``mipstereo.fusion.Mode`` is this enum)."""

from __future__ import annotations

from mipstereo.options import Option

__all__ = ["Method", "METHODS"]


class Method(Option):
    """How much of the sequence each frame's posterior sees (a member is its spelling: ``Method("filter")``)."""

    SMOOTHER = "smoother"  # every frame (RTS smoother)
    FILTER = "filter"  # the frames up to it: causal, streams (Kalman filter)
    FIXED_LAG = "fixed-lag"  # up to ``lag`` frames after it
    DENSE = "dense"  # every frame, by the O(N³) dense solve: the reference of "smoother"

    @property
    def causal(self) -> bool:
        """Frame t's output depends only on frames <= t."""
        return self is Method.FILTER


METHODS = tuple(m.value for m in Method)
