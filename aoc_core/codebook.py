"""Codebooks: an encoder's template embeddings of one object's clean views with their rotations.

The orientation estimate of a view is the codebook entry with the highest cosine similarity
(Sundermeyer et al.); the top-k entries are the orientation hypotheses of the active loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Codebook:
    embeddings: np.ndarray  # (N, D) float32 template rows (:mod:`aoc_core.encoders`)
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
        (:mod:`aoc_core.encoders`)."""
        return self.topk(encoder.encode(crops), k)
