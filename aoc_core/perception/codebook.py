"""Codebooks: an encoder's template embeddings of one object's clean views with their rotations.

The orientation estimate of a view is the codebook entry with the highest cosine similarity
(Sundermeyer et al.); the top-k entries are the orientation hypotheses of the active loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Codebook:
    embeddings: np.ndarray  # (N, D) float32 template rows (:mod:`aoc_core.perception.encoders`)
    R: np.ndarray  # (N, 3, 3) object-to-camera rotations of the entries

    def __post_init__(self):
        if len(self.embeddings) != len(self.R):
            raise ValueError(f"codebook has {len(self.embeddings)} embeddings but {len(self.R)} rotations")

    def topk(self, z: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For query embeddings ``z (B, D)``: rotations ``(B, k, 3, 3)``, similarities ``(B, k)``
        and entry indices ``(B, k)``, best first."""
        sims = np.asarray(z, np.float32) @ self.embeddings.T  # (B, N)
        k = min(k, sims.shape[1])
        idx = np.argpartition(-sims, k - 1, axis=1)[:, :k]
        part = np.take_along_axis(sims, idx, axis=1)
        order = np.argsort(-part, axis=1, kind="stable")
        idx = np.take_along_axis(idx, order, axis=1)
        return self.R[idx], np.take_along_axis(sims, idx, axis=1), idx

    def nearest(self, R: np.ndarray) -> np.ndarray:
        """Index of the entry whose rotation is closest to each of ``R (M, 3, 3)`` (largest trace of
        ``R_entry^T R``, i.e. the smallest angle)."""
        return np.argmax(np.einsum("nij,mij->mn", self.R, np.asarray(R, self.R.dtype)), axis=1)

    def estimate(self, crops: np.ndarray, encoder, k: int = 1):
        """Orientation hypotheses for image crops ``(B, S, S, 3) uint8`` through ``encoder``
        (:mod:`aoc_core.perception.encoders`)."""
        return self.topk(encoder.encode(crops), k)


TEMPERATURES = np.geomspace(1e-3, 1.0, 121)  # the grid the temperature is fitted on


def fit_temperature(sims: np.ndarray, truth: np.ndarray, grid=TEMPERATURES) -> dict:
    """The temperature ``T`` that makes ``softmax(sims / T)`` over objects the most likely
    explanation of the truth: ``sims (B, J)`` a query's best similarity in each object's codebook,
    ``truth (B,)`` its object. Returns ``temperature``, the ``nll`` at it and the top-1 ``accuracy``."""
    sims, truth = np.asarray(sims, np.float64), np.asarray(truth)
    if not len(sims):
        raise ValueError("no queries to calibrate the temperature on (codebook.n_heldout is 0)")

    def nll(T):
        x = sims / T
        x = x - x.max(1, keepdims=True)
        return float(np.mean(np.log(np.exp(x).sum(1)) - x[np.arange(len(x)), truth]))

    losses = [nll(T) for T in grid]
    best = int(np.argmin(losses))
    return {
        "temperature": float(grid[best]),
        "nll": losses[best],
        "accuracy": float(np.mean(sims.argmax(1) == truth)),
        "queries": int(len(sims)),
    }
