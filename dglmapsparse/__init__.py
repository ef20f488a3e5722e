"""dglmapsparse: long-term visual map sparsification with a heterogeneous GNN (DGL)."""

__version__ = "0.1.0"
