"""Stage ``split``: the training views whose ambiguity is at most ``split.threshold``.

Every rendered view (``render`` stage) takes the ambiguity of the nearest label view of the
``rank`` stage (same object, nearest viewing direction; ambiguity does not depend on the
in-plane angle). Writes ``<object>/split.zarr`` (``index`` of the kept views in ``views.zarr``,
``ambiguity`` of every view) and the counts in the manifest. A threshold that leaves an object
with no views is an error: the classifier could not learn it. The rule is ``ambiguity <= threshold``,
and ambiguities are normalised per object so that its least ambiguous label view is at exactly 0
(``rank.normalize=linear``): ``split.threshold=0`` keeps just the views nearest those label views,
never none, and 1 keeps every view.
"""

import numpy as np

from aoc_core.data import artifacts
from aoc_core.perception import ambiguity
from aoc_core.sim import geometry

NAME = "split"
VERSION = 1
PARAMS = ["split"]
OUTPUTS = ["objects.json", "*/split.zarr"]  # what the runner checks before it publishes


def view_ambiguity(render_dir, rank_dir, name: str) -> np.ndarray:
    """The ambiguity of every rendered view of object ``name``, ``(N,)``."""
    n_dir = artifacts.params(render_dir)["render"]["n_directions"]
    views = artifacts.views(render_dir, name)
    rank = artifacts.rank(rank_dir, name)
    dirs = geometry.fibonacci_directions(n_dir)[views["direction_index"][:]]
    return ambiguity.view_ambiguity(rank["direction"][:], rank["ambiguity"][:], dirs)


def run(ctx) -> dict:
    t = float(ctx.cfg.split.threshold)
    listing = artifacts.objects(ctx.inputs["render"])
    names = [o["name"] for o in listing]
    ranks = {n: artifacts.rank(ctx.inputs["rank"], n) for n in names}
    searched = {n: g for n, g in ranks.items() if "raw_similarity" in g}  # a ranking of the user's own has none
    raw = {n: g["raw_similarity"][:] for n, g in searched.items()}
    same = ambiguity.look_alike(names, raw, {n: g["matched_object"][:] for n, g in searched.items()})
    if same:
        raise ValueError(
            f"objects {'; '.join(same)} look the same from every view (raw similarity spread below "
            f"{ambiguity.SPREAD_FLOOR:g}): no view tells them apart, so no classifier can; "
            "check their meshes and textures"
        )
    counts, empty = {}, []
    for obj in listing:
        amb = view_ambiguity(ctx.inputs["render"], ctx.inputs["rank"], obj["name"])
        keep = np.nonzero(amb <= t + 1e-9)[0]
        if len(keep) == 0:
            empty.append(f"{obj['name']} (least ambiguous view: {amb.min():.3f})")
        g = artifacts.split(ctx.out, obj["name"], "w")
        g.create_array("index", data=keep.astype(np.int64), chunks=(max(1, min(4096, len(keep))),))
        g.create_array("ambiguity", data=amb.astype(np.float32), chunks=(min(4096, len(amb)),))
        g.attrs.update({"threshold": t, "object": obj["name"]})
        counts[obj["name"]] = {"kept": int(len(keep)), "of": int(len(amb)), "fraction": round(len(keep) / len(amb), 4)}
    if empty:
        raise ValueError(f"split.threshold={t} leaves no training views for: {', '.join(empty)}; raise the threshold")
    artifacts.write_objects(ctx.out, listing)
    return {"threshold": t, "views": counts}
