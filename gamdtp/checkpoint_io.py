"""Checkpoints written like every other gamdtp file: atomically in their own folder, with one clear error.

Lightning's default ``TorchCheckpointIO`` writes a checkpoint into a temporary file in the system's
temporary folder and then moves it into place. Where that folder is on another file system (a local
``/tmp`` and a network checkpoint folder, as on most clusters) the move is a copy into the target, so a
full disk leaves a truncated file under the checkpoint's final name (measured with a simulated full
disk: a 1000-byte ``epoch=0-step=3.ckpt``; the copy truncates an existing ``last.ckpt`` the same
way), and the error is a traceback.
:class:`AtomicCheckpointIO` writes the temporary file next to the checkpoint
(:func:`datamodules.atomic.atomic_path`: ``fsync``, ``os.replace``): the earlier checkpoint stays intact
until the new one is complete, and a folder that cannot be written raises
:class:`~datamodules.atomic.UnwritableFolderError` naming it. ``gamdtp fit`` installs it unless the config
gives a checkpoint plugin of its own; remote paths (``s3://`` ...) keep Lightning's writer. A checkpoint whose
weights are not all finite (a training that diverged) is never written: :class:`NonFiniteWeightsError`, the file
already there left as it was.

Reading, for ``--ckpt_path``: :class:`CheckpointContents` (a checkpoint's model class, hyper-parameters and
tensor shapes, read safely; weights that are NaN or inf are refused by the file's name),
:func:`reconcile_model_options` (whose value each model option takes when the
checkpoint and the config differ) and :func:`check_state_dict` (a checkpoint that does not fit the
configured model is one line saying what differs, before anything else runs).
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.fabric.utilities.types import _PATH

from datamodules.atomic import atomic_path
from gamdtp.checkpoint_format import load_checkpoint, migrate_checkpoint
from gamdtp.cli import UserError

WHAT = "the checkpoint"


class NonFiniteWeightsError(UserError):
    """A checkpoint whose weights are not all finite: not written (exit status 1), or refused as input (2)."""


def nonfinite_weights(state_dict: Mapping[str, Any]) -> tuple[int, list[str]]:
    """How many values of the floating-point tensors of ``state_dict`` are NaN or inf, and the names of the tensors
    that hold them (``(0, [])`` for finite weights)."""
    tensors = {
        name: value
        for name, value in state_dict.items()
        if isinstance(value, torch.Tensor) and (value.is_floating_point() or value.is_complex())
    }
    if not tensors:
        return 0, []
    finite = torch.stack([torch.isfinite(value).all() for value in tensors.values()]).cpu()  # one sync
    names = [name for name, ok in zip(tensors, finite.tolist()) if not ok]
    return sum(int(tensors[name].numel() - torch.isfinite(tensors[name]).sum()) for name in names), names


def _nonfinite(checkpoint: Mapping[str, Any]) -> str | None:
    """``"<count> of its weights are NaN or inf (in <n> tensors, e.g. <name>)"``, or ``None`` for finite weights."""
    count, names = nonfinite_weights(checkpoint.get("state_dict") or {})
    return f"{count} of its weights are NaN or inf (in {len(names)} tensors, e.g. {names[0]})" if names else None


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose local saves are atomic in the checkpoint's own folder, and which never writes
    weights that are not finite (:class:`NonFiniteWeightsError`; the file already at ``path`` is kept)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        text = str(path)
        found = _nonfinite(checkpoint)
        if found is not None:
            kept = "the file already there is kept as it was" if Path(text).is_file() else "no file was written"
            raise NonFiniteWeightsError(
                f"checkpoint {text} not written: {found}, the training diverged; {kept}; lower model.init_args.lr",
                status=1,
            )
        if "://" in text and not text.startswith("file://"):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options (got {storage_options!r})")
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)  # serialised first: a failing write then raises the OSError itself
        with atomic_path(Path(text.removeprefix("file://")), WHAT) as temporary, open(temporary, "wb") as handle:
            handle.write(buffer.getbuffer())


class CheckpointMismatchError(UserError):
    """A checkpoint that does not fit the configured model (another dataset, other steps or sizes); the
    one-line message says what differs and how to fix it."""


@dataclass(frozen=True)
class CheckpointContents:
    """What the CLI reads from a checkpoint before loading it: its model class, hyper-parameters and the
    shape of every tensor of its ``state_dict``."""

    path: Path
    class_path: str | None
    hparams: dict[str, Any]
    shapes: dict[str, tuple[int, ...]]

    @classmethod
    def read(cls, path: str | Path) -> CheckpointContents:
        """Read ``path`` with the safe loader (``weights_only=True``, memory-mapped where it can be).

        An older checkpoint format is migrated to the current one (:mod:`gamdtp.checkpoint_format`).

        Raises:
            CheckpointFormatError: a checkpoint of a newer or unknown format.
            NonFiniteWeightsError: weights that are NaN or inf (their predictions would be NaN).
        """
        checkpoint = load_checkpoint(path)
        migrate_checkpoint(checkpoint, path)
        found = _nonfinite(checkpoint)
        if found is not None:
            raise NonFiniteWeightsError(
                f"checkpoint {path} is refused: {found}, the training that wrote it diverged and every prediction "
                "would be NaN; pass one written before it diverged (gamdtp fit names the last good one when it stops)"
            )
        hparams = dict(checkpoint.get("hyper_parameters") or {})
        hparams.pop("_instantiator", None)
        class_path = hparams.pop("_class_path", None)
        shapes = {name: tuple(value.shape) for name, value in (checkpoint.get("state_dict") or {}).items()}
        return cls(Path(path), class_path, hparams, shapes)

    def run_config(self) -> Path | None:
        """The ``config.yaml`` of the run that wrote the checkpoint (``<run>/checkpoints/x.ckpt``), if any."""
        config = self.path.parent.parent / "config.yaml"
        return config if self.path.parent.name == "checkpoints" and config.is_file() else None

    def fix(self) -> str:
        """What to do about a mismatch: run with the config the checkpoint was trained with."""
        config = self.run_config()
        where = f" (its run's: --config {config})" if config is not None else " (see the hparams.yaml of its run)"
        return f"pass the config it was trained with{where}"


@dataclass(frozen=True)
class ReconciledOptions:
    """The model options of a run from a checkpoint (:func:`reconcile_model_options`)."""

    values: dict[str, Any]
    """The options to build the model with."""
    warnings: list[str]
    """One line per group of config values that are not used."""


def _values(pairs: list[tuple[str, Any, Any]]) -> str:
    return ", ".join(f"{key} {used!r} (config: {unused!r})" for key, used, unused in pairs)


def reconcile_model_options(
    checkpoint: CheckpointContents, module_class: type, config: dict[str, Any], command: str
) -> ReconciledOptions:
    """The model options for ``gamdtp <command> --ckpt_path``: each of the configured ``config`` options
    (the parsed ``model.init_args``) from the checkpoint or from the config, by its kind
    (:meth:`gamdtp.model.ForecastingModule.option_kind`): ``"evaluation"`` and ``"runtime"`` options the
    config's; ``"network"`` and ``"training"`` options the checkpoint's, with a warning where the config
    differs (training options in ``fit`` only: the other commands do not read them); ``"data"`` options must
    agree.

    Raises:
        CheckpointMismatchError: the checkpoint is of another model class, holds options the class does not
            take, or was trained for other data (dataset, steps): the message lists what differs.
    """
    from gamdtp.model import FROM_CONFIG

    name = f"{module_class.__module__}.{module_class.__qualname__}"
    if checkpoint.class_path is not None and checkpoint.class_path != name:
        raise CheckpointMismatchError(
            f"checkpoint {checkpoint.path} holds a {checkpoint.class_path}, the config names {name}; {checkpoint.fix()}"
        )
    unknown = sorted(set(checkpoint.hparams) - set(config))
    if unknown:
        raise CheckpointMismatchError(
            f"checkpoint {checkpoint.path} has model options that {name} does not take: {', '.join(unknown)}; it was "
            "written by another version of gamdtp"
        )
    values, differences = dict(config), {"data": [], "network": [], "training": []}
    for key, stored in checkpoint.hparams.items():
        kind = module_class.option_kind(key)
        if kind in FROM_CONFIG:
            continue
        values[key] = stored
        if stored != config[key]:
            differences[kind].append((key, stored, config[key]))
    if differences["data"]:
        data = differences["data"] + differences["network"]
        raise CheckpointMismatchError(
            f"checkpoint {checkpoint.path} was trained for another setup: {_values(data)}; {checkpoint.fix()}"
        )
    warnings = []
    if differences["network"]:
        warnings.append(
            f"checkpoint {checkpoint.path}: the model is built with the checkpoint's network options where the config "
            f"differs: {_values(differences['network'])}"
        )
    if differences["training"] and command == "fit":
        warnings.append(
            f"checkpoint {checkpoint.path}: the resumed run continues with the checkpoint's training options where "
            f"the config differs: {_values(differences['training'])}"
        )
    return ReconciledOptions(values, warnings)


def check_state_dict(checkpoint: CheckpointContents, module: torch.nn.Module) -> None:
    """Raise :class:`CheckpointMismatchError` unless ``module``'s ``state_dict`` has exactly the checkpoint's
    tensors with the checkpoint's shapes (the check before Lightning loads it, with its many-line error)."""
    shapes = {name: tuple(value.shape) for name, value in module.state_dict().items()}
    differ = [name for name in shapes if name in checkpoint.shapes and shapes[name] != checkpoint.shapes[name]]
    missing = [name for name in shapes if name not in checkpoint.shapes]
    unexpected = [name for name in checkpoint.shapes if name not in shapes]
    if not (differ or missing or unexpected):
        return
    found = []
    if differ:
        first = differ[0]
        found.append(
            f"{len(differ)} tensors differ in shape (e.g. {first}: {list(checkpoint.shapes[first])} in the checkpoint, "
            f"{list(shapes[first])} in the model)"
        )
    if missing:
        found.append(f"{len(missing)} of the model's tensors are not in it (e.g. {missing[0]})")
    if unexpected:
        found.append(f"{len(unexpected)} of its tensors are not in the model (e.g. {unexpected[0]})")
    raise CheckpointMismatchError(
        f"checkpoint {checkpoint.path} does not fit the configured model: {'; '.join(found)}; {checkpoint.fix()}"
    )
