"""Next best view: candidate camera poses around the object and their expected ambiguity.

An orientation hypothesis is (object j, object-to-world rotation ``R_wo``). Under it, a camera at
world position ``c`` looking at the object centre ``p`` sees the label view of object j whose
direction is nearest to ``R_wo^T (c - p) / |c - p|``; the rank stage gave each label view its
ambiguity. A candidate's expected ambiguity aggregates that over the hypotheses (``mean`` as in
the paper, or ``max`` as in the reference code); the next view is the candidate that minimises it
(plus an optional motion cost; :mod:`aoc_core.active.policy` decides).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from aoc_core.sim import scene


@dataclass
class Candidates:
    """Camera poses looking at the object: world-to-camera ``R (N, 3, 3)``, ``t (N, 3)``."""

    R_w2c: np.ndarray
    t_w2c: np.ndarray
    elevation_deg: np.ndarray
    azimuth_deg: np.ndarray

    @functools.cached_property
    def centres(self) -> np.ndarray:
        """``(N, 3)`` camera centres in the world, computed once (a policy reads them at every decision)."""
        return -np.einsum("nji,nj->ni", self.R_w2c, self.t_w2c)

    def subset(self, keep: np.ndarray) -> Candidates:
        return Candidates(self.R_w2c[keep], self.t_w2c[keep], self.elevation_deg[keep], self.azimuth_deg[keep])

    def __len__(self) -> int:
        return len(self.R_w2c)

    @classmethod
    def from_scene(cls, sc, ids=None) -> Candidates:
        """The recorded camera poses of a :class:`aoc_core.data.bop.BopScene` (all, or images ``ids``);
        elevation and azimuth are unknown there (zeros)."""
        ids = sc.im_ids if ids is None else ids
        return cls(
            np.stack([sc.camera[i]["R_w2c"] for i in ids]),
            np.stack([sc.camera[i]["t_w2c"] for i in ids]),
            np.zeros(len(ids)),
            np.zeros(len(ids)),
        )


def sphere_candidates(center, radius: float, elevations_deg, n_azimuths: int) -> Candidates:
    """Camera poses on circles of constant elevation around ``center`` (the recordings' layout)."""
    R, t, el, az = scene.circle_poses(np.asarray(center, float), radius, elevations_deg, n_azimuths)
    return Candidates(R, t, el, az)


def geometric_workspace(c: Candidates, elevation_deg=(0.0, 90.0), azimuth_deg=(0.0, 360.0)) -> np.ndarray:
    """Reachability without a robot model: candidates inside elevation and azimuth limits."""
    az = c.azimuth_deg % 360.0
    lo, hi = azimuth_deg[0] % 360.0, azimuth_deg[1] % 360.0
    in_az = (
        np.ones(len(c), bool)
        if azimuth_deg[1] - azimuth_deg[0] >= 360.0
        else ((az >= lo) & (az <= hi) if lo <= hi else (az >= lo) | (az <= hi))
    )
    return in_az & (c.elevation_deg >= elevation_deg[0]) & (c.elevation_deg <= elevation_deg[1])


def hypothesis_ambiguity(hyp_objects, hyp_R_wo, v: np.ndarray, labels: list) -> np.ndarray:
    """``(H, N)``: the ambiguity of the view along each unit world direction ``v (N, 3)`` under each
    hypothesis (object ``hyp_objects[h]`` turned by ``hyp_R_wo[h]``), the label view nearest to
    ``R^T v``. One product a object for all its hypotheses: each slice is the product
    :func:`~aoc_core.perception.ambiguity.view_ambiguity` gets for one hypothesis, so the result
    is the same to the bit."""
    objs, R = np.asarray(hyp_objects, int), np.asarray(hyp_R_wo, float)
    out = np.empty((len(objs), len(v)))
    for j in np.unique(objs):
        sel = np.flatnonzero(objs == j)
        directions, ambiguity = labels[j]
        d = np.matmul(v, R[sel])  # (h, N, 3): R^T v for each row, under each of the object's hypotheses
        out[sel] = ambiguity[np.argmax(d @ directions.T, axis=-1)]
    return out


def expected_ambiguity(
    hyp_objects: np.ndarray,
    hyp_R_wo: np.ndarray,
    centres: np.ndarray,
    target: np.ndarray,
    labels: list[tuple[np.ndarray, np.ndarray]],
    aggregate: str = "mean",
) -> np.ndarray:
    """Per candidate centre ``(N, 3)``: the ambiguity of its view aggregated over hypotheses.

    ``hyp_objects (H,)`` object indices, ``hyp_R_wo (H, 3, 3)`` object-to-world rotations;
    ``labels[j] = (directions (L, 3), ambiguity (L,))`` of object j.
    """
    v = centres - target
    per = hypothesis_ambiguity(hyp_objects, hyp_R_wo, v / np.linalg.norm(v, axis=1, keepdims=True), labels)
    if aggregate == "mean":
        return per.mean(0)
    if aggregate == "max":
        return per.max(0)
    raise ValueError(f"nbv aggregate must be 'mean' or 'max', got {aggregate!r}")
