"""Primitives of the GAMDTP network: graph attention, the GAM layer, Mamba2 and neighbour search."""

from gamdtp.layers.gam import GAMLayer, SequenceLayout, neighbourhood_sequences, sequences_from_ids
from gamdtp.layers.graph_attention import GraphAttention
from gamdtp.layers.mamba2 import Mamba2
from gamdtp.layers.mlp import FeedForward
from gamdtp.layers.neighbors import knn, knn_graph, radius, radius_graph
from gamdtp.layers.ssd import ssd_scan

__all__ = [
    "FeedForward",
    "GAMLayer",
    "GraphAttention",
    "Mamba2",
    "knn",
    "knn_graph",
    "radius",
    "radius_graph",
    "SequenceLayout",
    "neighbourhood_sequences",
    "sequences_from_ids",
    "ssd_scan",
]
