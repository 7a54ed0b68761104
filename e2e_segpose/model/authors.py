"""Loading the authors' released checkpoints (``occluded-linemod.pth``, ``ycb-video.pth``).

Their file is the ``state_dict`` of a Darknet cfg interpreter: keys
``models.<block>.<conv|bn|deconv><n>.<param>``, where ``<block>`` is the index of the block in
``arch-*.cfg`` (shortcut, route and outlayer blocks count but hold nothing) and ``<n>`` runs
over convolutions (``conv1``..``conv90``, their BN ``bn1``..``bn90``) and separately over
transposed convolutions (``deconv1``..``deconv4``, their BN again ``bn1``..``bn4``).
:meth:`SegPoseNet.darknet_blocks` lists this network in the same cfg order, which gives the
key of every tensor. The regression head's channel order (N confidences, N x, N y) is the
one :class:`SegPoseNet` uses, so weights copy over unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch

from e2e_segpose.model.blocks import ConvUnit
from e2e_segpose.model.checkpoint import CHECKPOINT_FORMAT, check_state_dict, expected_shapes, read_weights_only
from e2e_segpose.model.network import SegPoseNet

__all__ = ["AUTHORS_NUM_KEYPOINTS", "authors_key_map", "load_authors_checkpoint"]

AUTHORS_NUM_KEYPOINTS = 8
"""The released models predict the 8 bounding-box corners."""


def _unit_keys(unit: ConvUnit, block: int, number: int) -> dict[str, str]:
    """``{local state-dict key of unit: authors' key}`` for the unit at cfg ``block``, numbered ``number``."""
    conv_name = f"{'deconv' if unit.transposed else 'conv'}{number}"
    names = {"conv": conv_name, "bn": f"bn{number}"}
    keys = {}
    for local in unit.state_dict():
        part, _, param = local.partition(".")
        keys[local] = f"models.{block}.{names[part]}.{param}"
    return keys


def authors_key_map(model: SegPoseNet) -> dict[str, str]:
    """``{our state-dict key: the authors' key}`` for every tensor of ``model``, in cfg order."""
    prefixes = {id(module): name for name, module in model.named_modules()}
    counters = {False: 0, True: 0}  # convolutions, transposed convolutions
    mapping: dict[str, str] = {}
    for block, entry in enumerate(model.darknet_blocks()):
        if isinstance(entry, str):
            continue
        counters[entry.transposed] += 1
        prefix = prefixes[id(entry)]
        for local, authors in _unit_keys(entry, block, counters[entry.transposed]).items():
            mapping[f"{prefix}.{local}"] = authors
    return mapping


def _as_state_dict(path_or_state_dict: Any) -> tuple[Mapping[str, Any], str]:
    """The authors' state dict and a name for it in messages."""
    if isinstance(path_or_state_dict, (str, os.PathLike)):
        state = read_weights_only(path_or_state_dict)
        source = str(path_or_state_dict)
    elif isinstance(path_or_state_dict, Mapping):
        state, source = path_or_state_dict, "authors' state dict"
    else:
        raise ValueError(
            f"path_or_state_dict must be a file path or a state dict, got {type(path_or_state_dict).__name__}"
        )
    if not isinstance(state, Mapping):
        raise ValueError(f"{source} does not hold a state dict (got {type(state).__name__})")
    if state.get("format") == CHECKPOINT_FORMAT:
        raise ValueError(f"{source} is an e2e-segpose checkpoint, not the authors' release: use load_checkpoint")
    return state, source


def _check_num_objects(state: Mapping[str, Any], seg_key: str, num_objects: int, source: str) -> None:
    """Name the class count when the segmentation head does not have ``num_objects + 1`` outputs."""
    weight = state.get(seg_key)
    if isinstance(weight, torch.Tensor) and weight.ndim == 4 and weight.shape[0] != num_objects + 1:
        raise ValueError(
            f"{source}: num_objects={num_objects} does not match the checkpoint: {seg_key!r} has "
            f"{weight.shape[0]} classes, i.e. {weight.shape[0] - 1} objects plus background"
        )


def load_authors_checkpoint(path_or_state_dict: str | os.PathLike | Mapping[str, Any], num_objects: int) -> SegPoseNet:
    """A darknet53 :class:`SegPoseNet` holding the authors' released weights, in eval mode.

    Args:
        path_or_state_dict: the released ``.pth`` file (8 objects for ``occluded-linemod.pth``,
            21 for ``ycb-video.pth``) or the state dict it holds.
        num_objects: ``K`` of the checkpoint.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the checkpoint does not fit the authors' architecture with ``num_objects``
            objects (the message names the first missing, unexpected or mis-shaped key).
    """
    model = SegPoseNet(num_objects, AUTHORS_NUM_KEYPOINTS, "darknet53")
    state, source = _as_state_dict(path_or_state_dict)
    key_map = authors_key_map(model)
    _check_num_objects(state, key_map["seg_stream.out.conv.weight"], num_objects, source)
    shapes = {key_map[key]: shape for key, shape in expected_shapes(model).items()}
    check_state_dict(state, shapes, source)
    model.load_state_dict({ours: state[authors] for ours, authors in key_map.items()})
    return model.eval()
