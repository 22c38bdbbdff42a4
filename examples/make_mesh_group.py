"""Write the example mesh-file group in examples/mesh_group/ (run once; the files are committed).

Two juice cartons as OBJ + MTL + PNG with their difference masks: the layout a user's own
scanned or modelled objects should follow (see "Your own objects" in the README).
"""

from pathlib import Path

from PIL import Image

from aoc_core import objects

HERE = Path(__file__).resolve().parent / "mesh_group"

if __name__ == "__main__":
    meshes, masks = objects.make_group("foodbox", ["lemon", "strawberry"], seed=3, tex_px=512,
                                       size_m=(0.095, 0.095, 0.2), brand="JUICY")
    for name, mesh, mask in zip(["juice_lemon", "juice_strawberry"], meshes, masks):
        mesh.vertices = mesh.vertices * 1000.0  # shipped in millimetres, as many scanners write
        objects.write_obj(mesh, HERE / name)
        Image.fromarray(mask).save(HERE / name / "diff_mask.png")
