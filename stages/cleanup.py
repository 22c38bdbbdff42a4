"""Stage ``cleanup``: every source mesh through pymeshlab, in metres, centred on its bbox."""

import shutil

from aoc_core.data import artifacts
from aoc_core.sim import meshes

NAME = "cleanup"
VERSION = 1
PARAMS = ["cleanup"]
OUTPUTS = ["objects.json", artifacts.MESHES, "*/mesh.obj"]  # what the runner checks before it publishes
OPTIONAL = ["*/*"]  # each object's folder: its mesh and whatever the mesh references (MTL, textures, diff mask)


def run(ctx) -> dict:
    src = ctx.inputs["objects"]
    listing = artifacts.objects(src)
    counts = {}
    for obj in listing:
        name = obj["name"]
        counts[name] = meshes.clean_mesh(
            artifacts.mesh_file(src, name),
            ctx.out / name,
            units=obj["units"],
            merge_fraction=ctx.cfg.cleanup.merge_fraction,
            min_component_fraction=ctx.cfg.cleanup.min_component_fraction,
            max_faces=ctx.cfg.cleanup.max_faces,
        )
        if obj["diff_mask"]:
            shutil.copyfile(artifacts.diff_mask_file(src, name), artifacts.diff_mask_file(ctx.out, name))
    artifacts.write_objects(ctx.out, listing)
    artifacts.write(ctx.out, artifacts.MESHES, counts)
    return {"meshes": counts}
