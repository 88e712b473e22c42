"""Lazy imports of optional dependencies, with an error that names the extra to install."""

from __future__ import annotations

import importlib
from types import ModuleType

_EXTRA_OF: dict[str, str] = {
    "av2": "av2",
    "h5py": "argoverse1",
    "lanelet2": "lanelet2",
    "matplotlib": "viz",
    "tensorboard": "tensorboard",
    "nbformat": "notebook",
    "nbclient": "notebook",
    "onnx": "export",
    "onnxscript": "export",
    "onnxruntime": "export",
}


class MissingExtraError(ImportError):
    """An optional dependency is missing; the message says which extra installs it."""


def require(module: str, purpose: str) -> ModuleType:
    """Import ``module`` or raise :class:`MissingExtraError` naming the ``gamdtp[extra]`` to install."""
    try:
        return importlib.import_module(module)
    except ImportError as error:
        top = module.split(".")[0]
        extra = _EXTRA_OF.get(top, top)
        raise MissingExtraError(
            f"{purpose} needs the optional dependency {top!r}: install it with "
            f"`pip install 'gamdtp[{extra}]'` ({error})"
        ) from error
