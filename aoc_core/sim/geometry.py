"""Viewing geometry: the Fibonacci sphere grid, look-at and in-plane rotations.

One rotation convention is used everywhere in the project, the one BOP uses:

* ``R`` is **object-to-camera** (``cam_R_m2c``): a point ``x`` in object coordinates is at
  ``R @ x + t`` in camera coordinates.
* Camera axes are **OpenCV** axes: +x right, +y down, +z forward (along the optical axis).
* Rendered views put the object centre on the optical axis, ``t = (0, 0, distance)``.

A viewing *direction* ``v`` is the unit vector from the object centre to the camera, in object
coordinates. The camera's +z axis is then ``-v`` and its +y ("down") axis is as close to the
object's -Z as possible, so upright objects appear upright.

An in-plane angle ``theta`` turns the camera about its optical axis: ``R' = Rz(theta) @ R``. In the
image (x right, y down) this turns the picture by ``theta`` from +x towards +y, i.e. **clockwise**
as one looks at it; a 90 degree step equals ``np.rot90(image, k=-1)``.
"""

from __future__ import annotations

import numpy as np

_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


def fibonacci_directions(n: int) -> np.ndarray:
    """Quasi-uniform unit vectors on the sphere, ``(n, 3)``.

    The spherical Fibonacci lattice: z evenly spaced in (-1, 1) at cell centres, azimuth advancing
    by the golden angle. Every point covers the same area to within a few percent.
    """
    if n < 1:
        raise ValueError(f"need at least one direction, got n={n}")
    i = np.arange(n, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = _GOLDEN_ANGLE * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def look_at_rotation(direction: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Object-to-camera rotations for cameras on ``direction`` looking at the origin.

    ``direction``: ``(3,)`` or ``(N, 3)``, need not be normalised. Returns ``(3, 3)`` or ``(N, 3, 3)``.
    Where ``direction`` is (anti)parallel to ``up``, the object's +Y is used as "up" instead.
    """
    d = np.asarray(direction, dtype=np.float64)
    single = d.ndim == 1
    d = np.atleast_2d(d)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    z = -d  # the camera looks back at the object centre
    up = np.broadcast_to(np.asarray(up, dtype=np.float64), z.shape).copy()
    degenerate = np.abs(np.einsum("ij,ij->i", z, up)) > 1.0 - 1e-9
    up[degenerate] = (0.0, 1.0, 0.0)
    x = np.cross(z, up)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)  # points "down", away from up
    R = np.stack([x, y, z], axis=1)  # rows are the camera axes in object coordinates
    return R[0] if single else R


def inplane_rotation(theta: np.ndarray) -> np.ndarray:
    """Rotation(s) about the camera's optical axis by ``theta`` radians, ``(3, 3)`` or ``(N, 3, 3)``."""
    t = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(t), np.sin(t)
    zero, one = np.zeros_like(t), np.ones_like(t)
    return np.stack([np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)], -2)


def view_grid(n_directions: int, n_inplane: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rendering grid: every Fibonacci direction times ``n_inplane`` evenly spaced angles.

    Returns ``R (N, 3, 3)``, ``direction_index (N,)`` and ``inplane_index (N,)`` with
    ``N = n_directions * n_inplane``; view ``i`` has direction ``i // n_inplane``.
    """
    if n_inplane < 1:
        raise ValueError(f"need at least one in-plane step, got n_inplane={n_inplane}")
    base = look_at_rotation(fibonacci_directions(n_directions))
    theta = 2.0 * np.pi * np.arange(n_inplane) / n_inplane
    R = np.einsum("kab,nbc->nkac", inplane_rotation(theta), base).reshape(-1, 3, 3)
    direction_index = np.repeat(np.arange(n_directions), n_inplane)
    inplane_index = np.tile(np.arange(n_inplane), n_directions)
    return R, direction_index, inplane_index


def camera_position(R: np.ndarray, distance: float) -> np.ndarray:
    """Camera centre(s) in object coordinates for views ``R`` at ``distance``: ``-R^T t``."""
    R = np.asarray(R, dtype=np.float64)
    return -distance * R[..., 2, :]


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angle of ``Ra^T Rb`` in degrees, elementwise over leading dimensions."""
    M = np.einsum("...ji,...jk->...ik", Ra, Rb)
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def projected_square(
    K: np.ndarray, R_m2c: np.ndarray, t_m2c: np.ndarray, points: np.ndarray, crop_scale: float
) -> tuple[np.ndarray, float]:
    """The corner ``(x0, y0)`` and the side of the square around the projection of the model
    ``points (N, 3)`` under the pose, ``crop_scale`` times its longer side (pixel-edge
    coordinates): the crop of every training render and of every known-pose crop."""
    lo, hi = projected_bounds(K, R_m2c, t_m2c, points)
    side = crop_scale * float((hi - lo).max())
    return (lo + hi) / 2 - side / 2, side


def projected_bounds(K, R_m2c, t_m2c, points) -> tuple[np.ndarray, np.ndarray]:
    """The lowest and highest pixel-edge coordinates of the projected ``points (N, 3)``."""
    p = points @ R_m2c.T + t_m2c
    uv = p[:, :2] / p[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2] + 0.5
    return uv.min(0), uv.max(0)
