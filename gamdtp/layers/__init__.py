"""Primitives of the GAMDTP network: graph attention, the GAM layer, Mamba2 and neighbour search."""

from gamdtp.layers.graph_attention import GraphAttention
from gamdtp.layers.neighbors import knn, knn_graph, radius, radius_graph

__all__ = ["GraphAttention", "knn", "knn_graph", "radius", "radius_graph"]
