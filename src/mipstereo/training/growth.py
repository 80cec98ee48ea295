"""Starting a network from another one's weights: growing it, or making it shallower.

A fine-tune of a DispNetC may widen the correlation range (``max_displacement``) or switch the
correlation skip on (``correlation_skip``); one of a StereoNet may add the fine cost volume to its
refinement (``fine_radius``). The weights the larger network adds start at zero, so before training
moves them it computes exactly the old disparities (``mipstereo train`` with ``model.init``, and
:mod:`mipstereo.training.interpolate`).

A StereoNet may also be made shallower (its ``depth``: fewer tower blocks, aggregation layers or
refinement blocks) for speed, by layer dropping: it keeps the weights of the first blocks of each stage and of each
stage's last layer, and drops the others. Unlike growth this changes the function, since a residual
block is not the identity; a fine-tune then recovers what it can.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mipstereo.models.stereonet import StereoNet, checked_depth

__all__ = ["add_correlation_skip", "add_fine_cost", "grown_state", "grows", "loads_into", "shallower_state", "shallows",
           "widen_correlation"]


def grows(start: nn.Module, network: nn.Module) -> bool:
    """Whether ``network`` is ``start`` grown: a dispnetc's wider correlation and/or correlation skip, or
    a stereonet's fine cost volume (and perhaps a shallower depth, :func:`shallows`)."""
    if start.name == "stereonet":
        return (start.fine_radius == 0 < network.fine_radius and _depth_fits(start, network)
                and _without(start.config, "depth", "fine_radius") == _without(network.config, "depth", "fine_radius"))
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


def shallows(start: nn.Module, network: nn.Module) -> bool:
    """Whether ``network`` is the stereonet ``start`` with no stage deeper and at least one shallower."""
    if start.name != "stereonet" or network.name != "stereonet":
        return False
    return (_without(start.config, "depth") == _without(network.config, "depth") and start.depth != network.depth
            and _depth_fits(start, network))


def _depth_fits(start: nn.Module, network: nn.Module) -> bool:
    """No stage of the stereonet ``network`` is deeper than ``start``'s."""
    return all(network.depth[stage] <= n for stage, n in start.depth.items())


def _without(config: dict, *keys: str) -> dict:
    return {k: v for k, v in config.items() if k not in keys}


def loads_into(start: nn.Module, network: nn.Module) -> bool:
    """Whether ``start``'s weights fit ``network``: the same architecture and config, a growth of it, or a
    shallower one."""
    return start.name == network.name and (start.config == network.config or grows(start, network)
                                           or shallows(start, network))


def shallower_state(state: dict[str, Tensor], start_depth: dict[str, int], depth: dict[str, int]
                    ) -> dict[str, Tensor]:
    """StereoNet weights for a shallower ``depth`` (per stage, each <= ``start_depth``'s): layer dropping.

    Both depths may name any subset of the stages (the rest are :data:`~mipstereo.models.stereonet.DEFAULT_DEPTH`'s).

    The tower keeps its first ``depth["tower"]`` residual blocks and its last convolution; the
    aggregation its first ``depth["aggregation"] - 1`` layers and its last (the score); each refinement
    its first blocks. Every other weight is kept as it is.
    """
    start_depth, depth = checked_depth(start_depth), checked_depth(depth)
    deeper = [stage for stage, n in depth.items() if n > start_depth[stage]]
    if deeper:
        raise ValueError(f"shallower_state: stage(s) {deeper} of {depth} are deeper than the start's {start_depth}")
    shallow = {}
    for key, value in state.items():
        new_key = _shallower_key(key, start_depth, depth)
        if new_key is not None:
            shallow[new_key] = value
    return shallow


def _shallower_key(key: str, old: dict[str, int], new: dict[str, int]) -> str | None:
    """``key`` of a StereoNet state_dict renamed for the shallower ``new`` depth; None if it is dropped."""
    parts = key.split(".")
    stem = StereoNet.tower_stem  # the strided convolutions, then the residual blocks, then a convolution
    if parts[0] == "features" and int(parts[1]) >= stem:
        index = int(parts[1]) - stem
        if index == old["tower"]:  # the last convolution
            return ".".join(["features", str(stem + new["tower"]), *parts[2:]])
        return key if index < new["tower"] else None
    if parts[0] == "aggregation":
        index = int(parts[1])
        if index == old["aggregation"] - 1:  # the score layer
            return ".".join(["aggregation", str(new["aggregation"] - 1), *parts[2:]])
        return key if index < new["aggregation"] - 1 else None
    if parts[0] in ("refine4", "refine2") and parts[1] == "blocks":
        return key if int(parts[2]) < new[parts[0]] else None
    return key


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
    """``start``'s weights laid out for ``network``: the same when the configs match, else grown and/or made
    shallower (see :func:`loads_into`, which the caller checks first)."""
    state = start.state_dict()
    if start.config == network.config:
        return state
    if start.name == "stereonet":
        if start.depth != network.depth:
            state = shallower_state(state, start.depth, network.depth)
        return add_fine_cost(state, network) if network.fine_radius and not start.fine_radius else state
    if start.config["max_displacement"] != network.config["max_displacement"]:
        state = widen_correlation(state, start.max_displacement, network.max_displacement)
    if network.config.get("correlation_skip") and not start.config.get("correlation_skip"):
        state = add_correlation_skip(state, network.correlation_channels)
    return state
