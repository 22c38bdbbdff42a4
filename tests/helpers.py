"""Small real meshes written to disk for the tests."""

from pathlib import Path

import numpy as np

from aoc_core.sim import objects

FACE_COLOURS = {  # saturated, so lighting changes brightness but never which one is closest
    "front": (255, 0, 0),
    "right": (0, 255, 0),
    "back": (0, 0, 255),
    "left": (255, 255, 0),
    "top": (255, 0, 255),
    "bottom": (0, 255, 255),
}
FACE_DIRECTIONS = {
    "front": (0, -1, 0),
    "right": (1, 0, 0),
    "back": (0, 1, 0),
    "left": (-1, 0, 0),
    "top": (0, 0, 1),
    "bottom": (0, 0, -1),
}


def colour_box(size=(0.2, 0.12, 0.16), tex_px=128) -> objects.TexturedMesh:
    """A box whose six faces are six plain colours (front = -Y, right = +X, top = +Z ...)."""
    layout = objects._box_layout(size, tex_px)
    v, f, uv = objects._box_mesh(size, layout, tex_px)
    tex = np.full((tex_px, tex_px, 3), 128, np.uint8)
    for name, (x0, y0, w, h) in layout.items():
        tex[y0 : y0 + h, x0 : x0 + w] = FACE_COLOURS[name]
    return objects.TexturedMesh(v, f, uv, tex)


def write_dirty_obj(folder: Path, scale: float = 1000.0) -> Path:
    """A textured box in millimetres with the defects cleanup must remove.

    Unmerged corners (24 vertices for 8 positions), one duplicated face, one zero-area face,
    one unreferenced vertex and a small floating triangle far from the box.
    """
    box = colour_box(tex_px=64)
    v = box.vertices * scale
    faces = [tuple(f) for f in box.faces]
    uv = list(box.uv)
    verts = list(v)
    faces.append(faces[0])  # duplicate face
    verts.append(verts[0])  # zero-area face: three corners at one spot
    verts.append(verts[0])
    uv += [uv[0], uv[0]]
    faces.append((0, len(verts) - 2, len(verts) - 1))
    verts.append(np.array([5.0, 5.0, 5.0]) * scale)  # unreferenced
    uv.append(uv[0])
    base = len(verts)  # a floating speck 2 mm across, 0.4 m away
    verts += [
        np.array([0.4, 0.0, 0.0]) * scale,
        np.array([0.402, 0.0, 0.0]) * scale,
        np.array([0.4, 0.002, 0.0]) * scale,
    ]
    uv += [uv[0]] * 3
    faces.append((base, base + 1, base + 2))
    mesh = objects.TexturedMesh(np.array(verts), np.array(faces), np.array(uv), box.texture)
    return objects.write_obj(mesh, folder)


def copy_of_shared(shared, dest: Path, stages, *overrides: str, group: str = "foodboxes"):
    """A runner on ``dest`` holding the shared tiny pipeline's artifacts of ``stages`` (the keys
    of its config with ``overrides``), for a test that builds on them: it trains or searches only
    what it is about, and its counts of folders are its own."""
    import shutil

    from tests.conftest import Runner

    for o in shared("all", *overrides, group=group, dry_run=True):
        if o.stage in stages:
            assert o.status == "skipped", f"the shared pipeline has no {o.stage} artifact"
            shutil.copytree(o.path, dest / o.path.relative_to(shared.artifacts))
    return Runner(dest)
