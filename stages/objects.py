"""Stage ``objects``: the group's source meshes, generated or read from the user's files.

Writes ``<object>/mesh.obj`` (+ MTL, ``texture.png``), ``<object>/diff_mask.png`` where known,
and ``objects.json`` listing the objects in label order.
"""

from pathlib import Path

from PIL import Image

from aoc_core.data import artifacts, store
from aoc_core.sim import meshes, objects

NAME = "objects"
VERSION = 1
PARAMS = ["group", "objects", "seed"]
OUTPUTS = ["objects.json", "*/mesh.obj"]  # what the runner checks before it publishes
OPTIONAL = ["*/*"]  # each object's folder: its mesh and whatever the mesh references (MTL, textures, diff mask)


def _files(obj) -> list[Path]:
    mesh = Path(obj["mesh"])
    found = [mesh, *meshes.referenced_files(mesh)] if mesh.is_file() else [mesh]
    return found + ([Path(obj["diff_mask"])] if obj.get("diff_mask") else [])


def key_material(params: dict) -> dict:
    """File groups are keyed by the content of their files, not by where they lie."""
    group = params["group"]
    if group.get("source") != "files":
        return params
    objs = []
    for obj in group["objects"]:
        digests = [store.file_digest(p) if p.is_file() else f"missing:{p}" for p in _files(obj)]
        objs.append({k: v for k, v in obj.items() if k not in ("mesh", "diff_mask")} | {"files": digests})
    return params | {"group": group | {"objects": objs}}


def difference_mask(path: Path, name: str, texture_size: tuple[int, int]) -> Image.Image:
    """The user's difference mask of object ``name`` as a grey image the size of its texture."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: difference mask of object {name!r} not found")
    try:
        image = Image.open(path)
        image.load()
    except OSError as e:
        raise ValueError(f"{path}: difference mask of object {name!r} is not a readable image ({e})") from e
    if image.size != texture_size:
        raise ValueError(
            f"{path}: difference mask of object {name!r} is {image.size[0]}x{image.size[1]} px, its "
            f"texture {texture_size[0]}x{texture_size[1]}: the mask is drawn over the texture, so the "
            "sizes must match"
        )
    return image.convert("L")


def run(ctx) -> dict:
    group = ctx.cfg.group
    listing = []
    if group.source == "procedural":
        variants = list(group.variants)
        extra = dict(group.get("params") or {})
        made, masks = objects.make_group(
            group.generator, variants, seed=ctx.cfg.seed, tex_px=ctx.cfg.objects.tex_px, **extra
        )
        for name, mesh, mask in zip(variants, made, masks):
            objects.write_obj(mesh, ctx.out / name)
            Image.fromarray(mask).save(artifacts.diff_mask_file(ctx.out, name))
            listing.append({"name": name, "units": "m", "diff_mask": True})
    else:  # "files" (the schema allows no other source)
        allow = bool(group.get("allow_external_textures", False))
        for obj in group.objects:
            mesh = meshes.check_mesh_file(Path(obj.mesh), allow_external_textures=allow)
            meshes.export_textured(mesh, ctx.out / obj.name)
            if obj.get("diff_mask"):
                texture_size = mesh.visual.material.image.size
                difference_mask(Path(obj.diff_mask), obj.name, texture_size).save(
                    artifacts.diff_mask_file(ctx.out, obj.name)
                )
            listing.append(
                {"name": obj.name, "units": obj.get("units", "auto"), "diff_mask": bool(obj.get("diff_mask"))}
            )
    if len({o["name"] for o in listing}) != len(listing) or len(listing) < 2:
        raise ValueError(f"group {group.name!r}: needs two or more objects with distinct names")
    artifacts.write_objects(ctx.out, listing)
    return {"objects": [o["name"] for o in listing]}
