"""Checkpoint averaging: the mean of the weights of several checkpoints of one run (or of one config).

``gamdtp average a.ckpt b.ckpt c.ckpt --out averaged.ckpt`` writes a checkpoint whose every floating-point
weight and buffer is the arithmetic mean of the members' (computed in float64, stored in the members'
dtype):

.. math::
    \\bar\\theta = \\frac{1}{M} \\sum_{m=1}^{M} \\theta_m

the weight averaging of the last checkpoints of a run (the idea of stochastic weight averaging, applied
after the run to checkpoints it kept: ``benchmarks/compare.py``'s ``keep_last: N`` keeps the last ``N``
validations' checkpoints). The output validates, tests and predicts like any checkpoint
(``--ckpt_path averaged.ckpt``); it holds no optimiser or scheduler state, so ``fit`` does not resume from
it. The model has no batch-norm statistics to recompute (its normalisations are layer norms).

Members must hold the same weights (names, shapes, dtypes; integer buffers equal), be of the same model
class and agree on every data and network option (:meth:`gamdtp.model.ForecastingModule.option_kind`);
each is read with ``torch.load(weights_only=True)`` and must be finite. Anything else is one line naming
the checkpoint and what differs.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from datamodules.atomic import atomic_path
from gamdtp.checkpoint_format import stamp_checkpoint
from gamdtp.cli import UserError
from gamdtp.ensemble import read_checkpoint
from gamdtp.model import DATA, NETWORK, ForecastingModule, GAMDTPModule

TRAINING_STATE = ("optimizer_states", "lr_schedulers", "loops", "callbacks")


class AveragingError(UserError):
    """Checkpoints that cannot be averaged: the message names the checkpoint and what differs."""


def _module_class(hparams: dict[str, Any]) -> type[ForecastingModule]:
    """The gamdtp module class a checkpoint names (:class:`~gamdtp.model.GAMDTPModule` where it names none
    or one outside gamdtp)."""
    module, _, name = str(hparams.get("_class_path", "")).rpartition(".")
    if not module.startswith("gamdtp."):
        return GAMDTPModule
    found = getattr(importlib.import_module(module), name, None)
    return found if isinstance(found, type) and issubclass(found, ForecastingModule) else GAMDTPModule


def _check_options(first: dict[str, Any], other: dict[str, Any], paths: tuple[str, str]) -> None:
    """Refuse ``other``'s hyper-parameters where a data or network option differs from ``first``'s."""
    if first.get("_class_path") != other.get("_class_path"):
        raise AveragingError(
            f"checkpoint {paths[1]} is a {other.get('_class_path')}, {paths[0]} a {first.get('_class_path')}; "
            "average checkpoints of one model"
        )
    kind = _module_class(first).option_kind
    for key in sorted(set(first) | set(other)):
        if key.startswith("_") or kind(key) not in (DATA, NETWORK):
            continue
        if first.get(key) != other.get(key):
            raise AveragingError(
                f"checkpoint {paths[1]} was trained with {key}={other.get(key)!r}, {paths[0]} with "
                f"{key}={first.get(key)!r}; average checkpoints of one config"
            )


def _check_weights(first: dict[str, torch.Tensor], other: dict[str, torch.Tensor], paths: tuple[str, str]) -> None:
    """Refuse ``other``'s state dict unless it has ``first``'s names, shapes and dtypes and is finite."""
    if set(first) != set(other):
        missing, extra = sorted(set(first) - set(other)), sorted(set(other) - set(first))
        raise AveragingError(
            f"checkpoint {paths[1]} holds other weights than {paths[0]} (missing {missing[:3]}, extra {extra[:3]})"
        )
    for name, tensor in other.items():
        if tensor.shape != first[name].shape or tensor.dtype != first[name].dtype:
            raise AveragingError(
                f"checkpoint {paths[1]}: {name} is {tuple(tensor.shape)} {tensor.dtype}, in {paths[0]} "
                f"{tuple(first[name].shape)} {first[name].dtype}"
            )
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise AveragingError(f"checkpoint {paths[1]}: {name} holds non-finite values; leave this checkpoint out")
        if not tensor.is_floating_point() and not torch.equal(tensor, first[name]):
            raise AveragingError(f"checkpoint {paths[1]}: the integer buffer {name} differs from {paths[0]}'s")


def average_checkpoints(paths: Sequence[str | Path]) -> dict[str, Any]:
    """The averaged checkpoint of ``paths`` (module docstring): the last member's contents without its
    training state, its ``state_dict`` the members' mean, ``averaged_from`` the members' paths, stamped
    with this gamdtp's checkpoint format and version."""
    names = [str(path) for path in paths]
    if not names:
        raise AveragingError("no checkpoint to average; pass the paths of .ckpt files")
    members = [read_checkpoint(name, "checkpoint", AveragingError) for name in names]
    first = members[0]["state_dict"]
    _check_weights(first, first, (names[0], names[0]))
    for name, member in zip(names[1:], members[1:]):
        _check_options(members[0].get("hyper_parameters") or {}, member.get("hyper_parameters") or {}, (names[0], name))
        _check_weights(first, member["state_dict"], (names[0], name))
    averaged = {}
    for key, tensor in first.items():
        if tensor.is_floating_point():
            total = torch.stack([member["state_dict"][key].double() for member in members]).mean(0)
            averaged[key] = total.to(tensor.dtype)  # same shape as every member's
        else:
            averaged[key] = tensor.clone()
    checkpoint = {key: value for key, value in members[-1].items() if key not in TRAINING_STATE}
    checkpoint["state_dict"] = averaged
    checkpoint["averaged_from"] = names
    stamp_checkpoint(checkpoint)  # the members were migrated to the current format on reading
    return checkpoint


def write_checkpoint(checkpoint: dict[str, Any], path: str | Path) -> None:
    """Write ``checkpoint`` to ``path`` atomically (:func:`datamodules.atomic.atomic_path`: nothing half-written)."""
    with atomic_path(path, "averaged checkpoint", suffix=".ckpt") as temporary:
        torch.save(checkpoint, temporary)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gamdtp average",
        description="Average the weights of several checkpoints of one config into one checkpoint.",
    )
    parser.add_argument("checkpoints", nargs="+", help="the .ckpt files (e.g. a run's last validations' checkpoints)")
    parser.add_argument("--out", required=True, type=Path, help="the averaged checkpoint to write")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    write_checkpoint(average_checkpoints(args.checkpoints), args.out)
    print(f"wrote {args.out}: the mean of {len(args.checkpoints)} checkpoints")
    return 0
