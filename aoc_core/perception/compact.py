"""Compact codebooks: a group's template rows expressed in fewer dimensions.

A codebook row is the encoder's embedding of one clean view (2,048 float32 values at the cpu
preset, 8 KiB; 7,200 rows an object). What the step does with the rows is dot products with the
embedding of the current view. The rows of one group span far fewer directions than they have
values, so the principal directions of the group's own rows (uncentred: the subspace where a dot
product loses the least) keep nearly all of every similarity in a fraction of the bytes. Nothing
is trained: the basis is an eigendecomposition of the rows' second moment, fitted when the
classifier is loaded (``active.codebook_dims``). The rows may also be held as float16, or as int8
with one float32 scale a row (``active.codebook_dtype``): a quarter of the bytes, each value off by
at most half its row's step. ``make bench-codebook`` measures what it costs.

Rounded rows swap near-equal entries: two neighbouring orientations often differ by 1e-4 in
similarity, int8 rounding moves a similarity by about 2e-5. So the search in rounded rows only
shortlists; the shortlist is scored again with the rows as written (float32), kept in a file
rather than in memory (:class:`FileRows`: a few rows read a step, from the page cache).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import numpy as np

from aoc_core.perception.codebook import Codebook


@dataclass
class CompactCodebook(Codebook):
    """A codebook whose ``embeddings (N, d)`` are the rows in the basis ``projection (D, d)`` (None:
    the encoder's own axes), perhaps in float16, or in int8 times ``scale (N,)``; a query of the
    encoder's ``D`` values is projected on the basis first (:meth:`project`) and stays float32."""

    projection: np.ndarray | None = None
    scale: np.ndarray | None = None  # int8 rows: row i is embeddings[i] * scale[i]

    def project(self, z: np.ndarray) -> np.ndarray:
        """Query embeddings ``(B, D)`` in the rows' space ``(B, d)``."""
        z = np.asarray(z, np.float32)
        return z if self.projection is None else z @ self.projection

    def topk(self, z: np.ndarray, k: int = 1):
        if self.scale is None:
            return super().topk(self.project(z), k)
        return Codebook(self.embeddings.astype(np.float32) * self.scale[:, None], self.R).topk(self.project(z), k)


DTYPES = ("float32", "float16", "int8")


class FileRows:
    """Float32 rows ``(N, D)`` held in a temporary file instead of memory: ``rows[idx]`` reads
    those rows alone. The file has no name (it is gone with the process, however it ends); the
    kernel's page cache keeps what was read, outside the process's resident memory and free to
    evict."""

    def __init__(self, rows: np.ndarray, folder: str | None = None):
        rows = np.ascontiguousarray(rows, np.float32)
        self.shape, self.dtype = rows.shape, rows.dtype
        self._row_bytes = rows.shape[1] * rows.itemsize
        try:
            self._file = tempfile.TemporaryFile(prefix="aoc-rows-", dir=folder)
            self._file.write(memoryview(rows.reshape(-1)).cast("B"))
            self._file.flush()
        except OSError as e:
            raise OSError(
                f"could not keep the codebook's rows ({rows.nbytes / 1e6:.0f} MB) in a temporary file in "
                f"{folder or tempfile.gettempdir()}: {e.strerror or e}. Free space there, set TMPDIR to "
                "another folder, or give codebook_refine=0 (the rounded rows' similarities)"
            ) from None
        self._fd = self._file.fileno()

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx) -> np.ndarray:
        """The rows ``idx`` (indices, in any order, repeats allowed) as a new ``(len(idx), D)`` array."""
        idx = np.asarray(idx, np.int64).reshape(-1)
        if len(idx) and (idx.min() < 0 or idx.max() >= self.shape[0]):
            raise IndexError(f"rows {idx.min()}..{idx.max()} of {self.shape[0]}")
        out = np.empty((len(idx), self.shape[1]), np.float32)
        for k, i in enumerate(idx):
            if os.preadv(self._fd, [out[k]], int(i) * self._row_bytes) != self._row_bytes:
                raise OSError(f"the codebook rows' temporary file ended before row {i}")
        return out


def quantize(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rows (N, d)`` as int8 and one float32 scale a row: the largest magnitude of a row maps to
    127, and every value is rounded to the nearest step."""
    rows = np.asarray(rows, np.float32)
    top = np.abs(rows).max(axis=1)
    scale = np.where(top > 0, top / 127.0, 1.0).astype(np.float32)  # an all-zero row stays zero
    return np.rint(rows / scale[:, None]).astype(np.int8), scale


def nbytes(book: Codebook) -> int:
    """The bytes of a codebook's rows as held, an int8 codebook's scales included."""
    scale = getattr(book, "scale", None)
    return book.embeddings.nbytes + (0 if scale is None else scale.nbytes)


def dot(rows: np.ndarray, scale: np.ndarray | None, z: np.ndarray) -> np.ndarray:
    """The similarities of ``rows (M, d)`` (float32, float16, or int8 times ``scale (M,)``) to a
    query ``z (d,)`` float32."""
    if scale is None:
        return rows @ z
    return (rows.astype(np.float32) @ z) * scale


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
    as ``dtype`` (float32, float16 or int8): ``D / dims`` (twice that in float16, four times in
    int8) times fewer bytes a row, the same entries and rotations. ``dims`` None: every one of the
    encoder's values. ``dims`` None and float32: ``books`` as they are."""
    if dtype not in DTYPES:
        raise ValueError(f"codebook_dtype must be one of {', '.join(DTYPES)}, not {dtype!r}")
    width = books[0].embeddings.shape[1]
    if (dims is None or dims == width) and dtype == "float32":
        return books
    if any(isinstance(b, CompactCodebook) for b in books):
        raise ValueError("these codebooks are compact already")
    P = None if dims is None or dims == width else principal_basis(books, int(dims))
    out = []
    for b in books:
        rows = np.ascontiguousarray(b.embeddings if P is None else b.embeddings @ P, np.float32)
        values, scale = quantize(rows) if dtype == "int8" else (rows.astype(dtype), None)
        out.append(CompactCodebook(values, b.R, P, scale))
    return out


def project(books: list[Codebook], z: np.ndarray) -> np.ndarray:
    """Query embeddings ``(B, D)`` in the space of ``books``' rows (unchanged for full codebooks)."""
    first = books[0]
    return first.project(z) if isinstance(first, CompactCodebook) else np.asarray(z, np.float32)
