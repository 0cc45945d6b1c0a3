"""Text queries over VASD: per-Gaussian scores, the 3D bilateral filter, selections."""

from gaussdet.query.knn import NeighborIndex
from gaussdet.query.score import QueryConfig, QueryResult, score_query

__all__ = ["NeighborIndex", "QueryConfig", "QueryResult", "score_query"]
