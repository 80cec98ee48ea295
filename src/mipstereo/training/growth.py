"""Growing a trained network into a larger one that starts as the same function.

A fine-tune of a DispNetC may widen the correlation range (``max_displacement``) or switch the
correlation skip on (``correlation_skip``); one of a StereoNet may add the fine cost volume to its
refinement (``fine_radius``). The weights the larger network adds start at zero, so before training
moves them it computes exactly the old disparities (``mipstereo train`` with ``model.init``, and
:mod:`mipstereo.training.interpolate`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["add_correlation_skip", "add_fine_cost", "grown_state", "grows", "loads_into", "widen_correlation"]


def grows(start: nn.Module, network: nn.Module) -> bool:
    """Whether ``network`` is ``start`` grown: a dispnetc's wider correlation and/or correlation skip, or
    a stereonet's fine cost volume."""
    if start.name == "stereonet":
        old, new = dict(start.config), dict(network.config)
        return old.pop("fine_radius", 0) == 0 and new.pop("fine_radius", 0) > 0 and old == new
    if start.name != "dispnetc":
        return False
    grown = ("max_displacement", "correlation_skip")
    same = {k: v for k, v in start.config.items() if k not in grown}
    old, new = start.config, network.config
    widens = new["max_displacement"] > old["max_displacement"]
    return same == {k: v for k, v in new.items() if k not in grown} and (
        new["max_displacement"] >= old["max_displacement"]
        and new.get("correlation_skip", False) >= old.get("correlation_skip", False)
        and not (widens and old.get("correlation_skip", False)))


def loads_into(start: nn.Module, network: nn.Module) -> bool:
    """Whether ``start``'s weights fit ``network``: the same architecture and config, or a growth of it."""
    return start.name == network.name and (start.config == network.config or grows(start, network))


def widen_correlation(state: dict[str, Tensor], old: int, new: int) -> dict[str, Tensor]:
    """DispNetC weights for a wider correlation range (max displacement ``old`` -> ``new`` px at 1/4 res).

    ``conv3a`` reads [redir channels, correlation channels -d..d]; the channels of the displacements
    the old network had keep their weights, the new ones start at zero, so the widened network computes
    exactly the old function until training moves them. (A network with the correlation skip is not
    widened here: its ``iconv2`` reads the volume too.)
    """
    weight = state["conv3a.0.weight"]
    redir = weight.shape[1] - (2 * old + 1)
    out = torch.zeros(weight.shape[0], redir + 2 * new + 1, *weight.shape[2:], dtype=weight.dtype)
    out[:, :redir] = weight[:, :redir]
    out[:, redir + new - old: redir + new + old + 1] = weight[:, redir:]
    return {**state, "conv3a.0.weight": out}


def add_correlation_skip(state: dict[str, Tensor], correlation_channels: int) -> dict[str, Tensor]:
    """DispNetC weights with the correlation skip switched on: ``iconv2`` reads ``correlation_channels``
    more input channels (after ``conv2``), whose weights start at zero, so the grown network computes
    exactly the old function until training moves them."""
    weight = state["iconv2.0.weight"]
    extra = weight.new_zeros(weight.shape[0], correlation_channels, *weight.shape[2:])
    return {**state, "iconv2.0.weight": torch.cat([weight, extra], dim=1)}


def add_fine_cost(state: dict[str, Tensor], network: nn.Module) -> dict[str, Tensor]:
    """StereoNet weights with the fine cost volume added (``network``: the grown stereonet).

    The refinement at 1/4 reads ``network.fine_channels`` more input channels (after the guide's),
    whose weights start at zero, so the grown network computes the old function (up to float rounding:
    the convolution sums more channels) until training moves them. The projection ``match4`` keeps
    ``network``'s random initialisation: at zero no gradient would reach it or those weights.
    """
    weight = state["refine4.head.0.weight"]
    extra = weight.new_zeros(weight.shape[0], network.fine_channels, *weight.shape[2:])
    projection = {k: v.clone() for k, v in network.state_dict().items() if k.startswith("match4.")}
    return {**state, **projection, "refine4.head.0.weight": torch.cat([weight, extra], dim=1)}


def grown_state(start: nn.Module, network: nn.Module) -> dict[str, Tensor]:
    """``start``'s weights laid out for ``network``: the same when the configs match, else grown (see
    :func:`loads_into`, which the caller checks first)."""
    state = start.state_dict()
    if start.config == network.config:
        return state
    if start.name == "stereonet":
        return add_fine_cost(state, network)
    if start.config["max_displacement"] != network.config["max_displacement"]:
        state = widen_correlation(state, start.max_displacement, network.max_displacement)
    if network.config.get("correlation_skip") and not start.config.get("correlation_skip"):
        state = add_correlation_skip(state, network.correlation_channels)
    return state
