"""Mesh checking and pymeshlab cleanup on real files."""

import numpy as np
import pytest
import trimesh

from aoc_core.sim import meshes
from aoc_core.sim.objects import write_obj
from tests.helpers import colour_box, write_dirty_obj


def test_cleanup_removes_defects_converts_units_and_centres(tmp_path):
    src = write_dirty_obj(tmp_path / "dirty", scale=1000.0)
    report = meshes.clean_mesh(src, tmp_path / "clean", units="auto")
    assert report["units"] == "mm" and report["scale_to_m"] == 0.001
    assert report["before"] == {"vertices": 30, "faces": 15}
    assert report["after"] == {"vertices": 8, "faces": 12}  # a closed box: 8 corners, 12 triangles
    np.testing.assert_allclose(report["extent_m"], [0.2, 0.12, 0.16], atol=1e-6)
    out = meshes.check_mesh_file(tmp_path / "clean" / "mesh.obj")  # UVs and texture survived
    np.testing.assert_allclose((out.vertices.min(0) + out.vertices.max(0)) / 2, 0.0, atol=1e-7)
    assert (tmp_path / "clean" / "texture.png").read_bytes() == (tmp_path / "dirty" / "texture.png").read_bytes()
    assert out.visual.uv.min() >= 0.0 and out.visual.uv.max() <= 1.0


@pytest.mark.parametrize("extent, units", [(0.25, "m"), (25.0, "cm"), (250.0, "mm")])
def test_unit_detection(extent, units):
    assert meshes.detect_units(extent) == units


def test_explicit_units_and_bad_units(tmp_path):
    src = write_dirty_obj(tmp_path / "dirty", scale=100.0)
    assert meshes.clean_mesh(src, tmp_path / "a", units="cm")["extent_m"][0] == pytest.approx(0.2, abs=1e-6)
    with pytest.raises(meshes.MeshError, match="unknown units 'inch'"):
        meshes.clean_mesh(src, tmp_path / "b", units="inch")


def test_missing_and_empty_files(tmp_path):
    with pytest.raises(meshes.MeshError, match="nope.obj: mesh file not found"):
        meshes.check_mesh_file(tmp_path / "nope.obj")
    (tmp_path / "empty.obj").write_text("")
    with pytest.raises(meshes.MeshError, match="empty.obj: mesh file is empty"):
        meshes.check_mesh_file(tmp_path / "empty.obj")
    (tmp_path / "thing.stl2").write_text("solid")
    with pytest.raises(meshes.MeshError, match="unsupported mesh format"):
        meshes.check_mesh_file(tmp_path / "thing.stl2")


def test_mesh_without_faces(tmp_path):
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(meshes.MeshError, match="points.obj: mesh has no faces"):
        meshes.check_mesh_file(tmp_path / "points.obj")


def test_mesh_without_uvs_or_texture(tmp_path):
    trimesh.creation.box().export(tmp_path / "plain.obj")
    with pytest.raises(meshes.MeshError, match="plain.obj: mesh has no UV coordinates"):
        meshes.check_mesh_file(tmp_path / "plain.obj")


def test_texture_outside_the_mesh_folder(tmp_path):
    path = write_obj(colour_box(tex_px=32), tmp_path / "obj")
    (tmp_path / "obj" / "texture.png").rename(tmp_path / "texture.png")
    (tmp_path / "obj" / "mesh.mtl").write_text("newmtl material0\nmap_Kd ../texture.png\n")
    with pytest.raises(meshes.MeshError, match="outside the mesh's folder"):
        meshes.check_mesh_file(path)
    assert meshes.check_mesh_file(path, allow_external_textures=True).visual.material.image is not None


def test_texture_file_missing(tmp_path):
    path = write_obj(colour_box(tex_px=32), tmp_path / "obj")
    (tmp_path / "obj" / "texture.png").unlink()
    with pytest.raises(meshes.MeshError, match="texture.png, which does not exist"):
        meshes.check_mesh_file(path)
