"""Checkpoint formats: which layout of a checkpoint this gamdtp reads, and the migrations from older ones.

Every checkpoint a :class:`~gamdtp.model.ForecastingModule` writes carries ``checkpoint["gamdtp_format"]``
(:data:`CHECKPOINT_FORMAT`, an integer) and ``checkpoint["gamdtp_version"]`` (the gamdtp that wrote it).
A checkpoint without the key was written before formats existed: its layout is format 1
(:data:`FIRST_FORMAT`). The format is the layout of everything a checkpoint holds that gamdtp reads back:
the ``state_dict``'s tensor names and shapes and the ``hyper_parameters``' option names and meanings.

Every way of reading a checkpoint passes through :func:`migrate_checkpoint`: the CLI's
:class:`gamdtp.checkpoint_io.CheckpointContents` (``fit`` / ``validate`` / ``test`` / ``predict
--ckpt_path``, before the model is built), ``ForecastingModule.load_from_checkpoint`` (``gamdtp export``,
``gamdtp plot``, user code), ``ForecastingModule.on_load_checkpoint`` (the trainer's restore) and
:func:`gamdtp.ensemble.read_checkpoint` (``--ensemble``, ``gamdtp average``). An older format is migrated
in memory, one :data:`MIGRATIONS` step at a time, to the current one (the file itself is never rewritten);
a newer or unknown one is one :class:`CheckpointFormatError` line naming both formats.

A change that renames, moves, splits or reshapes a tensor of the ``state_dict``, or renames an option or
changes what its value means, is a new format: bump :data:`CHECKPOINT_FORMAT` and add the migration from
the previous format to :data:`MIGRATIONS`. A new option needs no new format when its default reproduces
what older checkpoints compute (they have no value for it and get the default). The checkpoint of format
1 in ``tests/data/checkpoint_format1/`` must keep loading and reproduce its predictions
(``tests/test_checkpoint_format.py``): that test fails when a change needs a migration that is missing.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch
from lightning.fabric.utilities.cloud_io import get_filesystem

from gamdtp import __version__
from gamdtp.cli import UserError

FORMAT_KEY = "gamdtp_format"
"""The checkpoint key holding its format."""
VERSION_KEY = "gamdtp_version"
"""The checkpoint key holding the version of the gamdtp that wrote it (for messages only)."""
FIRST_FORMAT = 1
"""The format of a checkpoint without :data:`FORMAT_KEY` (written before formats existed)."""
CHECKPOINT_FORMAT = 1
"""The format this gamdtp writes, and the newest it reads."""

Migration = Callable[[dict[str, Any]], None]
"""Turns a checkpoint (the whole dict: ``state_dict``, ``hyper_parameters``, ``optimizer_states`` ...) of
one format into the next, in place."""
MIGRATIONS: dict[int, Migration] = {}
"""``MIGRATIONS[n]`` migrates a checkpoint of format ``n`` to format ``n + 1``; one entry for every format
from :data:`FIRST_FORMAT` to ``CHECKPOINT_FORMAT - 1``."""


class CheckpointFormatError(UserError):
    """A checkpoint of a format this gamdtp cannot read (newer, or not a format at all); the one-line
    message names the checkpoint, its format and the formats this gamdtp reads."""


def checkpoint_format(checkpoint: dict[str, Any], source: object) -> int:
    """The format of ``checkpoint`` (read from ``source``, named in messages).

    Raises:
        CheckpointFormatError: ``checkpoint`` is not a dict, or its format is newer than
            :data:`CHECKPOINT_FORMAT` or not a whole number from :data:`FIRST_FORMAT`.
    """
    if not isinstance(checkpoint, dict):
        raise CheckpointFormatError(
            f"checkpoint {source} is not a Lightning checkpoint (a {type(checkpoint).__name__})"
        )
    found = checkpoint.get(FORMAT_KEY, FIRST_FORMAT)
    if isinstance(found, bool) or not isinstance(found, int) or found < FIRST_FORMAT:
        raise CheckpointFormatError(
            f"checkpoint {source} has {FORMAT_KEY} {found!r}, not a gamdtp checkpoint format (a whole number from "
            f"{FIRST_FORMAT}; this gamdtp, version {__version__}, reads formats {FIRST_FORMAT} to "
            f"{CHECKPOINT_FORMAT}); it was not written by gamdtp or was edited"
        )
    if found > CHECKPOINT_FORMAT:
        writer = checkpoint.get(VERSION_KEY)
        written = f" (written by gamdtp {writer})" if isinstance(writer, str) else ""
        raise CheckpointFormatError(
            f"checkpoint {source} has format {found}{written}, this gamdtp (version {__version__}) reads formats up "
            f"to {CHECKPOINT_FORMAT}; upgrade gamdtp to load it"
        )
    return found


def migrate_checkpoint(checkpoint: dict[str, Any], source: object) -> bool:
    """Migrate ``checkpoint`` (read from ``source``) in place to :data:`CHECKPOINT_FORMAT`; whether it was
    of an older format. Raises :class:`CheckpointFormatError` as :func:`checkpoint_format` does."""
    found = checkpoint_format(checkpoint, source)
    for step in range(found, CHECKPOINT_FORMAT):
        MIGRATIONS[step](checkpoint)
    checkpoint[FORMAT_KEY] = CHECKPOINT_FORMAT
    return found < CHECKPOINT_FORMAT


def stamp_checkpoint(checkpoint: dict[str, Any]) -> None:
    """Record the format this gamdtp writes, and its version, in a checkpoint being saved."""
    checkpoint[FORMAT_KEY] = CHECKPOINT_FORMAT
    checkpoint[VERSION_KEY] = __version__


def load_checkpoint(path: str | os.PathLike[str], weights_only: bool = True) -> dict[str, Any]:
    """The checkpoint file ``path`` as it is stored (not migrated), on the CPU, memory-mapped where it can be
    (``weights_only``: ``torch.load``'s safe loader; a pickle of other objects raises
    ``pickle.UnpicklingError``)."""
    try:
        return torch.load(path, map_location="cpu", weights_only=weights_only, mmap=True)
    except RuntimeError:  # the legacy (non-zip) format cannot be memory-mapped
        return torch.load(path, map_location="cpu", weights_only=weights_only)


def current_format_source(source: str | os.PathLike[str] | IO[bytes], weights_only: bool = True) -> Any:
    """What to give Lightning's ``load_from_checkpoint`` to load ``source`` (a path, a URL or a file object)
    in the current format: a local file of the current format itself, else an in-memory copy of it migrated
    (so that renamed options are migrated before the module is built from them)."""
    local = isinstance(source, (str, os.PathLike)) and Path(source).is_file()
    if local:
        checkpoint = load_checkpoint(source, weights_only)
    elif isinstance(source, (str, os.PathLike)):
        with get_filesystem(source).open(str(source), "rb") as handle:
            checkpoint = torch.load(handle, map_location="cpu", weights_only=weights_only)
    else:
        checkpoint = torch.load(source, map_location="cpu", weights_only=weights_only)
    if not migrate_checkpoint(checkpoint, source) and local:
        return source
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    buffer.seek(0)
    return buffer
