"""Compact codebooks: a group's template rows expressed in fewer dimensions.

A codebook row is the encoder's embedding of one clean view (2,048 float32 values at the cpu
preset, 8 KiB; 7,200 rows an object). What the step does with the rows is dot products with the
embedding of the current view. The rows of one group span far fewer directions than they have
values, so the principal directions of the group's own rows (uncentred: the subspace where a dot
product loses the least) keep nearly all of every similarity in a fraction of the bytes. Nothing
is trained: the basis is an eigendecomposition of the rows' second moment, fitted when the
classifier is loaded (``active.codebook_dims``). ``make bench-codebook`` measures what it costs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aoc_core.perception.codebook import Codebook


@dataclass
class CompactCodebook(Codebook):
    """A codebook whose ``embeddings (N, d)`` are the rows in the basis ``projection (D, d)`` (None:
    the encoder's own axes), perhaps in float16; a query of the encoder's ``D`` values is projected
    on the basis first (:meth:`project`) and stays float32."""

    projection: np.ndarray | None = None

    def project(self, z: np.ndarray) -> np.ndarray:
        """Query embeddings ``(B, D)`` in the rows' space ``(B, d)``."""
        z = np.asarray(z, np.float32)
        return z if self.projection is None else z @ self.projection

    def topk(self, z: np.ndarray, k: int = 1):
        return super().topk(self.project(z), k)


def principal_basis(books: list[Codebook], dims: int) -> np.ndarray:
    """The ``(D, dims)`` orthonormal basis of the top eigenvectors of the second moment of every row
    of ``books``, each axis signed so that its largest entry is positive (the same basis whatever
    signs LAPACK returns)."""
    X = np.concatenate([b.embeddings for b in books])
    if not 1 <= dims <= X.shape[1]:
        raise ValueError(f"codebook_dims must be between 1 and the encoder's {X.shape[1]} values, not {dims}")
    _, V = np.linalg.eigh((X.T @ X).astype(np.float64))  # eigenvalues ascending
    V = V[:, ::-1][:, :dims]
    V = V * np.where(V[np.abs(V).argmax(0), np.arange(dims)] < 0, -1.0, 1.0)
    return np.ascontiguousarray(V, np.float32)


def compact(books: list[Codebook], dims: int | None, dtype: str = "float32") -> list[Codebook]:
    """The group's codebooks with their rows in the ``dims`` principal directions of all their rows
    (one basis for the group, so that similarities to different objects stay comparable) and stored
    as ``dtype`` (float32 or float16): ``D / dims`` (twice that in float16) times fewer bytes a
    row, the same entries and rotations. ``dims`` None: every one of the encoder's values. ``dims``
    None and float32: ``books`` as they are."""
    if dtype not in ("float32", "float16"):
        raise ValueError(f"codebook_dtype must be float32 or float16, not {dtype!r}")
    width = books[0].embeddings.shape[1]
    if (dims is None or dims == width) and dtype == "float32":
        return books
    if any(isinstance(b, CompactCodebook) for b in books):
        raise ValueError("these codebooks are compact already")
    P = None if dims is None or dims == width else principal_basis(books, int(dims))
    return [
        CompactCodebook(np.ascontiguousarray(b.embeddings if P is None else b.embeddings @ P, dtype), b.R, P)
        for b in books
    ]


def project(books: list[Codebook], z: np.ndarray) -> np.ndarray:
    """Query embeddings ``(B, D)`` in the space of ``books``' rows (unchanged for full codebooks)."""
    first = books[0]
    return first.project(z) if isinstance(first, CompactCodebook) else np.asarray(z, np.float32)
