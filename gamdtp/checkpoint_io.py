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
gives a checkpoint plugin of its own; remote paths (``s3://`` ...) keep Lightning's writer.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.fabric.utilities.types import _PATH

from datamodules.atomic import atomic_path

WHAT = "the checkpoint"


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` whose local saves are atomic in the checkpoint's own folder."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: _PATH, storage_options: Any | None = None) -> None:
        text = str(path)
        if "://" in text and not text.startswith("file://"):
            super().save_checkpoint(checkpoint, path, storage_options)
            return
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options (got {storage_options!r})")
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)  # serialised first: a failing write then raises the OSError itself
        with atomic_path(Path(text.removeprefix("file://")), WHAT) as temporary, open(temporary, "wb") as handle:
            handle.write(buffer.getbuffer())
