"""Finding the object on a table in an RGB-D frame, with no training.

The table is the dominant plane of the depth image (RANSAC on a subsample of the back-projected
pixels, refined by least squares on its inliers); what stands above it by more than
``min_height_m`` and less than ``max_height_m`` is clustered into connected regions of the image
(holes in the depth between such pixels count as theirs);
the region nearest the image centre (by default; a robot looks at what it wants to classify) is
the object. The result is its box in pixels and its position in the camera frame: above the mean
of the region's points dropped onto the table, at half its height (the visible surface's mean is
nearer the camera than the centre by up to half the object's depth).

    found = tabletop.detect(depth_m, K)              # depth (H, W) in metres, 0 = no measurement
    found.box, found.position_cam                    # (x0, y0, x1, y1), (3,) metres
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Found:
    box: np.ndarray  # (x0, y0, x1, y1) pixels
    position_cam: np.ndarray  # (3,) metres, the object's centre in the camera frame
    mask: np.ndarray  # (H, W) bool, the object's region
    plane: np.ndarray  # (4,) the table: n . x + d = 0, n unit, pointing at the camera
    candidates: int  # regions that stood on the table


def back_project(depth: np.ndarray, K: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points ``(N, 3)`` of the valid pixels (every ``stride``-th), and their pixel
    indices ``(N, 2)`` as (row, col)."""
    points, rows, cols, _ = _valid_points(depth, K, stride)
    return points, np.stack([rows, cols], 1)


def _valid_points(depth: np.ndarray, K: np.ndarray, stride: int = 1):
    """:func:`back_project`'s points, their rows and columns, and the ``(H / stride, W / stride)``
    mask of the valid pixels (the points are its True pixels in row-major order)."""
    z = depth[::stride, ::stride]
    ok = np.isfinite(z) & (z > 0)
    rows, cols = np.nonzero(ok)
    rows, cols, z = rows * stride, cols * stride, z[ok].astype(np.float64)
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], 1), rows, cols, ok


def fit_plane(
    points: np.ndarray,
    rng: np.random.Generator,
    iterations: int = 200,
    tol_m: float = 0.01,
    up: np.ndarray | None = None,
    max_tilt_deg: float = 25.0,
) -> np.ndarray:
    """The plane ``(n, d)`` with the most points within ``tol_m`` (RANSAC), refined by least squares
    on those points; ``n`` points towards the camera (the origin). ``up``: the world's up in the
    camera frame, when known; then only planes within ``max_tilt_deg`` of level count (an object
    close to the camera can show a larger plane than the table)."""
    if len(points) < 3:
        raise ValueError("too few depth measurements to find the table")
    best, best_count = None, -1
    drawn = [rng.choice(len(points), 3, replace=False) for _ in range(iterations)]
    triples = points[np.array(drawn, int).reshape(-1, 3)]  # (iterations, 3, 3)
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])  # each as np.cross of one
    for p, n in zip(triples, normals):
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        if up is not None and abs(n @ up) < np.cos(np.radians(max_tilt_deg)):
            continue
        count = int((np.abs(points @ n - n @ p[0]) < tol_m).sum())
        if count > best_count:
            best, best_count = np.append(n, -n @ p[0]), count
    if best is None:
        raise ValueError("no table plane in the depth image")
    inliers = points[np.abs(points @ best[:3] + best[3]) < tol_m]
    centre = inliers.mean(0)
    n = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]  # the direction of least spread
    plane = np.append(n, -n @ centre)
    return plane if plane[3] > 0 else -plane  # n . 0 + d > 0: the camera is on the positive side


def detect(
    depth: np.ndarray,
    K: np.ndarray,
    min_height_m: float = 0.01,
    max_height_m: float = 0.5,
    min_pixels: int = 200,
    stride: int = 4,
    seed: int = 0,
    choose: str = "centre",
    up: np.ndarray | None = None,
    iterations: int = 200,
    gap_px: int = 8,
) -> Found | None:
    """The object on the table in ``depth (H, W)`` metres with intrinsics ``K``, or None when
    nothing of at least ``min_pixels`` pixels stands on it. ``choose``: ``centre`` (the region
    nearest the image centre) or ``largest``; ``up``: the world's up in the camera frame
    (``R_w2c @ (0, 0, 1)``) when the camera pose is known. Pixels with no measurement (0 or not
    finite: a depth camera's holes, speckle, a band it missed) count as the object where they lie
    within ``gap_px`` pixels between measured pixels above the table, so that holes neither erase
    it nor split it in two; they never add a point to its position."""
    from scipy import ndimage

    depth = np.asarray(depth, np.float32)
    pts, _ = back_project(depth, K, stride)
    try:
        plane = fit_plane(
            pts, np.random.default_rng(seed), iterations, up=None if up is None else np.asarray(up, float)
        )
    except ValueError:  # too few measurements, or no level plane among them: no table in view
        return None
    full, _, _, measured = _valid_points(depth, K)
    height = full @ plane[:3] + plane[3]
    above = np.zeros(depth.shape, bool)
    above[measured] = (height > min_height_m) & (height < max_height_m)
    missing = ~measured
    if gap_px > 0 and missing.any() and above.any():
        # a pixel with no measurement between pixels above the table is part of what stands there;
        # the closing changes nothing farther than gap_px from them, so it runs on their box alone
        rows, cols = np.flatnonzero(above.any(1)), np.flatnonzero(above.any(0))
        m = 2 * gap_px + 2
        r0, r1 = max(rows[0] - m, 0), min(rows[-1] + m + 1, depth.shape[0])
        c0, c1 = max(cols[0] - m, 0), min(cols[-1] + m + 1, depth.shape[1])
        closed = ndimage.binary_closing(above[r0:r1, c0:c1], np.ones((3, 3), bool), iterations=gap_px)
        above[r0:r1, c0:c1] |= missing[r0:r1, c0:c1] & closed
    above = ndimage.binary_opening(above, np.ones((3, 3), bool))
    labels, n = ndimage.label(above)
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]  # pixels of each region
    ids = [i + 1 for i in range(n) if sizes[i] >= min_pixels]
    if not ids:
        return None
    centre = np.array([depth.shape[0] / 2, depth.shape[1] / 2])
    if choose not in ("centre", "largest"):
        raise ValueError(f"choose must be 'centre' or 'largest', got {choose!r}")
    if len(ids) == 1:
        pick = ids[0]
    elif choose == "largest":
        pick = max(ids, key=lambda i: sizes[i - 1])
    elif choose == "centre":
        com = ndimage.center_of_mass(above, labels, ids)
        pick = ids[int(np.argmin([np.linalg.norm(np.array(c) - centre) for c in com]))]
    mask = labels == pick
    rows, cols = np.nonzero(mask)
    box = np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], float)
    sel = mask[measured]
    obj, h = full[sel], height[sel]
    n = plane[:3]
    foot = obj - np.outer(h, n)  # the region's points dropped onto the table
    position = foot.mean(0) + n * np.percentile(h, 98) / 2  # half way up the object, above its footprint
    return Found(box, position, mask, plane, len(ids))
