"""Mesh files: checking what a user gives us, and cleaning meshes up with pymeshlab.

Every mesh that reaches the renderer passed through :func:`check_mesh_file` (readable, has faces,
has UVs and a texture inside its own folder) and :func:`clean_mesh` (merged vertices, no
duplicate or zero-area faces, no unreferenced vertices or small floating pieces, metres, centred
on its bounding box, UVs and texture kept).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from aoc_core.data import artifacts

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf")
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}
# what a household object measures along its longest side; outside it the units are wrong (and a
# 100 m box would make every crop of it gigabytes)
EXTENT_M = (0.005, 3.0)


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file and the problem."""


def _ply_textures(path: Path) -> list[Path]:
    """The texture files a PLY header names (``comment TextureFile <name>``)."""
    refs = []
    with open(path, "rb") as f:
        for raw in f:
            line = raw.decode("latin-1").strip()
            if line.lower().startswith("comment texturefile"):
                refs.append(path.parent / line.split(None, 2)[2].strip())
            if line == "end_header" or len(refs) > 16:
                break
    return refs


def referenced_files(path: Path) -> list[Path]:
    """Files a mesh names: an OBJ's MTL libraries and the texture maps inside them, a PLY's
    texture files."""
    if path.suffix.lower() == ".ply":
        return _ply_textures(path)
    if path.suffix.lower() != ".obj":
        return []
    refs = []
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("mtllib "):
            mtl = path.parent / line.split(None, 1)[1].strip()
            refs.append(mtl)
            if mtl.is_file():
                for mline in mtl.read_text(errors="replace").splitlines():
                    parts = mline.strip().split()
                    if parts and parts[0].startswith("map_"):
                        refs.append(mtl.parent / parts[-1])
    return refs


def check_mesh_file(path: Path, allow_external_textures: bool = False):
    """Load a textured mesh file with trimesh, or raise :class:`MeshError` saying what is wrong."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file not found")
    if path.stat().st_size == 0:
        raise MeshError(f"{path}: mesh file is empty")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(f"{path}: unsupported mesh format {path.suffix!r}; use one of {MESH_SUFFIXES}")
    folder = path.parent.resolve()
    refs = referenced_files(path)
    for ref in refs:
        if not allow_external_textures and os.path.commonpath([folder, ref.resolve()]) != str(folder):
            raise MeshError(
                f"{path}: refers to {ref}, outside the mesh's folder; move it beside the "
                "mesh or set allow_external_textures=true in the group config"
            )
        if not ref.is_file():
            raise MeshError(f"{path}: refers to {ref}, which does not exist")
        if ref.suffix.lower() != ".mtl":
            _check_texture_size(path, ref)  # by its header, before anything decodes it
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds of errors on bad files
        raise MeshError(f"{path}: cannot be read as a mesh ({type(e).__name__}: {e})") from e
    if len(getattr(mesh, "faces", [])) == 0:
        raise MeshError(f"{path}: mesh has no faces (a point cloud cannot be rendered)")
    bad = int((~np.isfinite(np.asarray(mesh.vertices, float))).any(axis=1).sum())
    if bad:  # the cleanup would drop the faces that use them without a word: refuse the file instead
        raise MeshError(f"{path}: {bad} vertices have coordinates that are not a number (nan or inf); fix the file")
    uv = getattr(mesh.visual, "uv", None)
    image = getattr(getattr(mesh.visual, "material", None), "image", None)
    if uv is None or len(uv) != len(mesh.vertices):
        raise MeshError(f"{path}: mesh has no UV coordinates; a textured mesh is needed")
    maps = [r for r in refs if r.suffix.lower() != ".mtl"]
    if path.suffix.lower() == ".ply" and not maps:
        raise MeshError(
            f"{path}: PLY mesh names no texture file (a 'comment TextureFile <image>' header line "
            "is needed for a textured PLY)"
        )
    if maps and (path.suffix.lower() == ".ply" or image is None and allow_external_textures):
        # trimesh only looks beside the mesh, and puts a grey placeholder where a PLY's texture is missing
        from PIL import Image

        try:
            mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.open(maps[0]))
        except OSError as e:
            raise MeshError(f"{path}: its texture {maps[0]} is not a readable image ({e})") from e
        image = mesh.visual.material.image
    if image is None:
        raise MeshError(f"{path}: mesh has UVs but no texture image")
    return mesh


MAX_TEXTURE_PX = 16384  # a side; larger images are refused by PIL as decompression bombs, or fill memory


def _check_texture_size(mesh_path: Path, image_path: Path) -> None:
    """A texture's header says how large it is: refuse a huge one by its size, before it is read."""
    from PIL import Image

    try:
        with Image.open(image_path) as im:
            w, h = im.size
    except Image.DecompressionBombError as e:
        raise MeshError(
            f"{mesh_path}: its texture {image_path} is too large to read ({e}); at most {MAX_TEXTURE_PX} px a "
            "side is read (resize it)"
        ) from e
    except Exception as e:  # noqa: BLE001 - unreadable images are named below, with their own cause
        raise MeshError(f"{mesh_path}: its texture {image_path} is not a readable image ({e})") from e
    if max(w, h) > MAX_TEXTURE_PX:
        raise MeshError(
            f"{mesh_path}: its texture {image_path} is too large to read ({w} x {h} px); at most "
            f"{MAX_TEXTURE_PX} px a side is read (resize it)"
        )


def export_textured(mesh, folder: Path, name: str = "mesh") -> Path:
    """Write any textured trimesh as ``name.obj`` + MTL + ``texture.png`` in ``folder``."""
    from aoc_core.sim.objects import TexturedMesh, write_obj

    image = np.asarray(mesh.visual.material.image.convert("RGB"))
    tm = TexturedMesh(
        np.asarray(mesh.vertices, np.float64),
        np.asarray(mesh.faces, np.int64),
        np.asarray(mesh.visual.uv, np.float64),
        image,
    )
    return write_obj(tm, folder, name)


def detect_units(extent_max: float) -> str:
    """Guess units from the longest bbox side of a household object (3 cm to 1.5 m).

    < 2 -> metres, < 150 -> centimetres, else millimetres. Ambiguous for very small or very
    large objects: give ``units`` explicitly then.
    """
    return "m" if extent_max < 2.0 else "cm" if extent_max < 150.0 else "mm"


def _counts(ms) -> dict:
    m = ms.current_mesh()
    return {"vertices": int(m.vertex_number()), "faces": int(m.face_number())}


def clean_mesh(
    src: Path,
    dst_folder: Path,
    units: str = "auto",
    merge_fraction: float = 1e-5,
    min_component_fraction: float = 0.02,
    max_faces: int | None = None,
) -> dict:
    """Clean ``src`` (an OBJ with texture) into ``dst_folder/mesh.obj``; return counts and scale.

    ``merge_fraction`` and ``min_component_fraction`` are fractions of the bbox diagonal: vertices
    closer than the first are merged, connected pieces smaller than the second are removed.
    ``max_faces``: decimate (quadric edge collapse, UVs kept) to at most this many faces; the
    software renderer's speed is roughly proportional to the face count.
    """
    import pymeshlab as ml

    ms = ml.MeshSet()
    ms.load_new_mesh(str(src))
    before = _counts(ms)
    m = ms.current_mesh()
    if not m.has_wedge_tex_coord():
        raise MeshError(f"{src}: no per-corner UV coordinates after loading")
    extent = np.asarray(m.bounding_box().max()) - np.asarray(m.bounding_box().min())
    units = detect_units(float(extent.max())) if units == "auto" else units
    if units not in UNIT_SCALE:
        raise MeshError(f"{src}: unknown units {units!r}; use one of {sorted(UNIT_SCALE)} or 'auto'")
    ms.meshing_merge_close_vertices(threshold=ml.PercentageValue(100 * merge_fraction))
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_connected_component_by_diameter(mincomponentdiag=ml.PercentageValue(100 * min_component_fraction))
    ms.meshing_remove_unreferenced_vertices()
    if ms.current_mesh().face_number() == 0:
        raise MeshError(f"{src}: nothing left after cleanup (every piece was below the size limit)")
    if max_faces and ms.current_mesh().face_number() > max_faces:
        ms.meshing_decimation_quadric_edge_collapse_with_texture(targetfacenum=int(max_faces), preserveboundary=True)
    scale = UNIT_SCALE[units]
    ms.compute_matrix_from_scaling_or_normalization(axisx=scale, axisy=scale, axisz=scale, uniformflag=True)
    ms.compute_matrix_from_translation(traslmethod="Center on Layer BBox", freeze=True)
    after = _counts(ms)
    bbox = ms.current_mesh().bounding_box()
    extent_m = np.asarray(bbox.max()) - np.asarray(bbox.min())
    if not EXTENT_M[0] <= extent_m.max() <= EXTENT_M[1]:
        raise MeshError(
            f"{src}: the object measures {' x '.join(f'{x:.4g}' for x in extent_m)} m with units {units!r}; "
            f"a household object measures {EXTENT_M[0]} to {EXTENT_M[1]} m along its longest side: check `units`"
        )
    dst_folder.mkdir(parents=True, exist_ok=True)
    texture_names = list(ms.current_mesh().textures().keys())
    ms.save_current_mesh(
        str(dst_folder / artifacts.MESH),
        save_vertex_color=False,
        save_vertex_normal=False,
        save_textures=False,
        save_wedge_texcoord=True,
        save_wedge_normal=False,
    )
    for name in texture_names:  # copy the original image files byte for byte
        shutil.copyfile(Path(src).parent / name, dst_folder / name)
    return {
        "before": before,
        "after": after,
        "units": units,
        "scale_to_m": scale,
        "extent_m": [float(x) for x in np.asarray(bbox.max()) - np.asarray(bbox.min())],
    }
