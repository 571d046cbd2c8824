"""How the evaluation scores a query against stacks of dictionaries: eq. 9, or its trimmed mean.

Apart from `sparseshape.evaluation.tasks` on purpose: the cache keys descriptors by the source of the modules that
compute them (`sparseshape.evaluation.cache`), and a change to how queries are scored must re-score, never
re-describe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparseshape.covariance import covariance_distances, log_covariance, partial_distances
from sparseshape.ranking import trimmed_mean
from sparseshape.similarity import distance, reconstruction_errors, score_many

# The key of a query's covariance row among its rows (`Scoring.partial_rows`); never a stack's name.
COVARIANCE = "covariance"


@dataclass(frozen=True, eq=False)
class Scoring:
    """Stacks of dictionaries every query is scored against, by name: the run's own ("ours") and the sweep's.

    ``trim < 1`` (`sparseshape.ranking.Ranking.trim`) scores partial queries by the trimmed mean of their
    descriptors' errors; complete shapes are always scored by the plain mean. With ``covariances`` (the database
    shapes' `sparseshape.covariance.log_covariance`, one row each), a query also gets its row of covariance
    distances, ``"covariance"`` (a global descriptor a ranking may fuse, `sparseshape.ranking.Ranking`); with
    ``version_covariances`` too (their partial versions', NaN rows where none), to the nearer of the two
    (`sparseshape.covariance.partial_distances`).
    """

    stacks: dict[str, np.ndarray]  # name -> (n_shapes, n_times, n_atoms) float32
    sparsity: dict[str, int]
    coding: str
    trim: float = 1.0
    covariances: np.ndarray | None = None
    version_covariances: np.ndarray | None = None

    def partial_rows(self, descriptors: np.ndarray) -> dict[str, np.ndarray]:
        """One partial query's distance row to every stack (and to the covariances, when given)."""
        rows = {
            name: score_rows(stack, descriptors, self.sparsity[name], self.coding, self.trim)
            for name, stack in self.stacks.items()
        }
        if self.covariances is not None:
            query = log_covariance(descriptors)
            if self.version_covariances is None:
                rows[COVARIANCE] = covariance_distances(query, self.covariances)
            else:
                rows[COVARIANCE] = partial_distances(query, self.covariances, self.version_covariances)
        return rows


def score_task(stack: np.ndarray, descriptor_sets: list[np.ndarray], sparsity: int, coding: str) -> np.ndarray:
    """Rows of eq. 9 distances: one per descriptor set, one column per dictionary of `stack`."""
    return np.stack([score_rows(stack, d, sparsity, coding) for d in descriptor_sets])


def score_rows(
    stack: np.ndarray, descriptors: np.ndarray, sparsity: int, coding: str, trim: float = 1.0
) -> np.ndarray:
    """Distance of one query to every dictionary of `stack`: one `score_many` pass (greedy, plain mean), or one
    pass per dictionary (exact coding, or a trimmed mean)."""
    if trim < 1:
        exact = coding == "exact"
        return np.array(
            [trimmed_mean(reconstruction_errors(D, descriptors, sparsity, exact=exact), trim) for D in stack]
        )
    if coding == "exact":
        return np.array([distance(D, descriptors, sparsity, exact=True) for D in stack], dtype=np.float64)
    return score_many(stack, descriptors, sparsity)
