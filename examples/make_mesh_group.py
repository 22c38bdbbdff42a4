"""Write the example mesh-file group in examples/mesh_group/ (run once; the files are committed).

Two juice cartons as OBJ + MTL + PNG with their difference masks: the layout a user's own
scanned or modelled objects should follow (see "Your own objects" in the README).
"""

from pathlib import Path

from PIL import Image

from aoc_core.sim import objects

HERE = Path(__file__).resolve().parent / "mesh_group"

if __name__ == "__main__":
    meshes, masks = objects.make_group(
        "foodbox", ["lemon", "strawberry"], seed=3, tex_px=512, size_m=(0.095, 0.095, 0.2), brand="JUICY"
    )
    for name, mesh, mask in zip(["juice_lemon", "juice_strawberry"], meshes, masks):
        mesh.vertices = mesh.vertices * 1000.0  # shipped in millimetres, as many scanners write
        objects.write_obj(mesh, HERE / name)
        Image.fromarray(mask).save(HERE / name / "diff_mask.png")
    # Two mustard bottles scanned separately: the second mesh's frame is turned 35 degrees about its
    # vertical axis and shifted, so the two meshes do not share a frame (the ranking cannot take the
    # other object "at the same rotation" as the answer).
    import numpy as np
    from scipy.spatial.transform import Rotation

    bottles, bottle_masks = objects.make_group("mustard", ["classic", "hot"], seed=0, tex_px=512, brand="MUSTARD")
    turn = Rotation.from_euler("z", 35, degrees=True).as_matrix()
    for name, mesh, mask, R, t in zip(
        ["mustard_classic", "mustard_hot"],
        bottles,
        bottle_masks,
        [np.eye(3), turn],
        [np.zeros(3), np.array([0.03, -0.02, 0.01])],
    ):
        mesh.vertices = (mesh.vertices @ R.T + t) * 1000.0
        objects.write_obj(mesh, HERE.parent / "rescanned" / name)
        Image.fromarray(mask).save(HERE.parent / "rescanned" / name / "diff_mask.png")
