"""GAMDTP: Graph Attention Mamba network for Dynamic Trajectory Prediction.

The public API is imported lazily so that ``import gamdtp`` (and the ``gamdtp`` command) stays fast.
"""

from __future__ import annotations

from gamdtp._lazy import lazy_exports

__version__ = "0.1.0.dev0"

_EXPORTS: dict[str, str] = {
    "GAMLayer": "gamdtp.layers",
    "GraphAttention": "gamdtp.layers",
    "Mamba2": "gamdtp.layers",
    "ssd_scan": "gamdtp.layers",
    "radius": "gamdtp.layers",
    "radius_graph": "gamdtp.layers",
    "knn": "gamdtp.layers",
    "knn_graph": "gamdtp.layers",
    "neighbourhood_sequences": "gamdtp.layers",
    "sequences_from_ids": "gamdtp.layers",
    "StreamingPredictor": "gamdtp.streaming",
}

__all__ = ["__version__", *_EXPORTS]

__getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
