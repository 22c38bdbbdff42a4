"""The rules for what a robot hands the classifier: checked once, up front, in one line each.

:class:`~aoc_core.active.inference.ActiveClassifier` checks every argument of ``step`` and every option
with these functions, and a server in front of it can use the same ones. Each raises
``ValueError("<argument>: must be <what>, got <what it got>")``.
"""

from __future__ import annotations

import numpy as np

MIN_SIDE = 16  # pixels: a smaller image holds no crop the encoder can read
MIN_OBJECT_PX = 4  # an object fewer pixels across holds nothing to classify
ROTATION_TOLERANCE = 1e-3  # max |R R^T - I|: a pose from a robot's forward kinematics is far closer


def _shape(x) -> str:
    a = np.asarray(x)
    return f"{a.dtype} array of shape {a.shape}"


def image(rgb, name: str = "rgb") -> np.ndarray:
    """``(H, W, 3) uint8`` RGB, at least :data:`MIN_SIDE` pixels a side."""
    if not isinstance(rgb, np.ndarray):
        raise ValueError(f"{name}: must be a numpy array (H, W, 3) of uint8, got {type(rgb).__name__}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        hint = " (channels first? use rgb.transpose(1, 2, 0))" if rgb.ndim == 3 and rgb.shape[0] == 3 else ""
        hint = hint or (" (RGBA? use rgb[..., :3])" if rgb.ndim == 3 and rgb.shape[2] == 4 else "")
        raise ValueError(f"{name}: must be (H, W, 3) RGB, got {_shape(rgb)}{hint}")
    if rgb.dtype != np.uint8:
        hint = " (floats in 0..1? use (rgb * 255).round().astype(np.uint8))" if rgb.dtype.kind == "f" else ""
        raise ValueError(f"{name}: must be uint8 (0..255), got {rgb.dtype}{hint}")
    if min(rgb.shape[:2]) < MIN_SIDE:
        raise ValueError(
            f"{name}: must be at least {MIN_SIDE} x {MIN_SIDE} pixels, got {rgb.shape[1]} x {rgb.shape[0]}"
        )
    return rgb


def finite(x, shape: tuple, name: str, what: str) -> np.ndarray:
    try:
        a = np.asarray(x, float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be {what}, got {type(x).__name__}") from None
    if a.shape != shape:
        raise ValueError(f"{name}: must be {what}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: must be {what} of finite numbers, got {a.tolist()}")
    return a


def intrinsics(K) -> np.ndarray:
    """A 3 x 3 camera matrix with positive focal lengths and last row (0, 0, 1)."""
    K = finite(K, (3, 3), "K", "a 3 x 3 camera matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError(f"K: must have fx, fy > 0 and last row (0, 0, 1), got {K.tolist()}")
    return K


def rotation(R, name: str = "R_w2c") -> np.ndarray:
    """A 3 x 3 rotation matrix (orthonormal, determinant +1)."""
    R = finite(R, (3, 3), name, "a 3 x 3 rotation matrix")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise ValueError(
            f"{name}: must be a rotation (R R^T = I, det +1), got |R R^T - I| = {err:.3g}, det {np.linalg.det(R):.3g}"
        )
    return R


def depth_image(depth, rgb: np.ndarray) -> np.ndarray | None:
    """None, or an ``(H, W)`` depth image in metres of the rgb's size."""
    if depth is None:
        return None
    d = np.asarray(depth)
    if d.shape != rgb.shape[:2]:
        raise ValueError(f"depth: must be (H, W) = {rgb.shape[:2]} like rgb, got shape {d.shape}")
    if d.dtype.kind not in "fiu":
        raise ValueError(f"depth: must hold numbers (metres), got {d.dtype}")
    return d.astype(np.float32, copy=False)


def object_in_view(t_obj_cam: np.ndarray, K: np.ndarray, shape: tuple, radius: float) -> None:
    """The object's centre ``t_obj_cam (3,)`` (camera frame, m) lies in front of the camera, outside
    the object's bounding sphere of ``radius``, and projects into the image of ``shape (H, W)``."""
    z = float(t_obj_cam[2])
    if z <= radius:
        where = "behind the camera" if z <= 0 else "closer to the camera than the object's own radius"
        raise ValueError(
            f"object_position: must be more than {radius:.3f} m in front of the camera, "
            f"got {z:.4f} m ({where}); check the pose and the position's frame"
        )
    across = 2 * K[0, 0] * radius / z
    if across < MIN_OBJECT_PX:
        raise ValueError(
            f"object_position: must be near enough to be seen, got {z:.1f} m away, where the object "
            f"would be {across:.2g} px across (at least {MIN_OBJECT_PX}); check the position's units"
        )
    u, v = (K[:2, :2] @ t_obj_cam[:2]) / z + K[:2, 2]
    h, w = shape
    if not (0 <= u < w and 0 <= v < h):
        raise ValueError(
            f"object_position: must project into the {w} x {h} image, got pixel ({u:.0f}, {v:.0f}); "
            "check the pose and the position's frame"
        )


def box(b, shape: tuple) -> np.ndarray | None:
    """None, or a detector box ``(x0, y0, x1, y1)`` with x1 > x0 and y1 > y0 that meets the image."""
    if b is None:
        return None
    b = finite(b, (4,), "box", "(x0, y0, x1, y1) pixels")
    h, w = shape
    if b[2] <= b[0] or b[3] <= b[1] or b[2] <= 0 or b[3] <= 0 or b[0] >= w or b[1] >= h:
        raise ValueError(f"box: must have x1 > x0, y1 > y0 and meet the {w} x {h} image, got {b.tolist()}")
    return b


def number(
    value, name: str, lo: float | None = None, hi: float | None = None, integer: bool = False, open_lo: bool = False
):
    """``value`` as a number within [lo, hi] (``open_lo``: above lo), or a one-line error."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if ok and integer:
        ok = float(value).is_integer()
    if ok:
        ok = (
            np.isfinite(value)
            and (lo is None or (value > lo if open_lo else value >= lo))
            and (hi is None or value <= hi)
        )
    if not ok:
        kind = "an integer" if integer else "a number"
        bounds = (f" > {lo:g}" if open_lo else f" >= {lo:g}") if lo is not None else ""
        bounds += f" and <= {hi:g}" if hi is not None else ""
        raise ValueError(f"{name}: must be {kind}{bounds}, got {value!r}")
    return int(value) if integer else float(value)


def choice(value, name: str, allowed) -> str:
    if value not in allowed:
        raise ValueError(f"{name}: must be one of {sorted(allowed)}, got {value!r}")
    return value
