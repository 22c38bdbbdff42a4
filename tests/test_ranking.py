"""Codebooks and the ambiguity ranking on the real tiny pipeline (real renders, real training)."""

import json

import numpy as np
import pytest

from aoc_core.data import store
from aoc_core.perception import ambiguity
from aoc_core.perception.codebook import Codebook
from tests.conftest import ROOT, Runner
from tests.helpers import copy_of_shared

SEARCH = ("rank.steps=4", "rank.points=3", "rank.n_directions=8", "rank.chunk=3")


def test_codebook_topk_orders_and_finds_itself():
    rng = np.random.default_rng(0)
    emb = rng.normal(size=(50, 8)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    R = np.tile(np.eye(3), (50, 1, 1)) * np.arange(50)[:, None, None]
    book = Codebook(emb, R)
    Rk, sims, idx = book.topk(emb[[3, 17]], k=5)
    assert list(idx[:, 0]) == [3, 17] and np.allclose(sims[:, 0], 1.0)
    assert np.all(np.diff(sims, axis=1) <= 0) and Rk.shape == (2, 5, 3, 3)
    np.testing.assert_allclose(Rk[1, 0], R[17])


def test_schedule_and_normalisation():
    ref = ambiguity.REFERENCE_SCHEDULE
    assert ref.max_renders == 1080 and len(ref.offsets(0)) == 216
    assert np.isclose(np.abs(ref.offsets(2)).max(), 0.4 / 1.5**2)
    odd = ambiguity.Schedule(steps=8, points=3, radius=0.18, same_pose=True)
    assert len(odd.offsets(0)) == 26 and np.all(
        np.any(odd.offsets(3) != 0, axis=1)
    )  # the current pose is not re-rendered
    assert odd.max_renders == 8 * 26 + 1 <= ref.max_renders / 5
    s = np.array([0.2, 0.5, 0.9, 0.7])
    np.testing.assert_allclose(ambiguity.normalize(s, "linear"), [0, 3 / 7, 1, 5 / 7])
    np.testing.assert_allclose(ambiguity.normalize(s, "rank"), [0, 1 / 3, 1, 2 / 3])
    with pytest.raises(ValueError):
        ambiguity.normalize(s, "cubic")
    m = ambiguity.ground_truth_metrics(np.array([1.0, 0.9, 0.2, 0.1]), np.array([0.0, 0.05, 0.3, 0.5]))
    assert m["spearman_gt"] == pytest.approx(1.0)
    assert m["mean_ambiguity_nondiscriminative"] == pytest.approx(1.0)
    assert m["mean_ambiguity_discriminative"] == pytest.approx(0.15)


@pytest.fixture(scope="module")
def ranked(shared):
    return shared("rank", *SEARCH), shared


def test_rank_stage_outputs(ranked):
    out, _ = ranked
    assert [o.stage for o in out] == ["objects", "cleanup", "render", "encoder", "codebook", "rank"]
    folder = out[-1].path
    metrics = json.loads((folder / "metrics.json").read_text())
    for name in ("strawberry", "blueberry", "group_mean"):
        for key in (
            "spearman_gt",
            "mean_ambiguity_nondiscriminative",
            "mean_ambiguity_discriminative",
            "orientation_median_error_deg",
        ):
            assert key in metrics[name]
    g = store.open_zarr(folder / "strawberry" / "rank.zarr")
    n = 8
    assert g["raw_similarity"].shape == (n,) and g["matched_R"].shape == (n, 3, 3) and g["history"].shape == (n, 5)
    amb = g["ambiguity"][:]
    assert amb.min() == 0.0 and amb.max() == 1.0  # linear normalisation per object
    assert np.all(g["matched_object"][:] == 1)  # the only other object
    assert np.all(g["renders"][:] == 4 * 26 + 1)  # 3**3 offsets less the current pose; B at the view's own rotation
    for picture in ("pairs_strawberry.png", "pairs_blueberry.png", "ambiguity.png"):
        assert (folder / picture).stat().st_size > 1000
    enc = out[3].path
    assert json.loads((enc / "encoder.json").read_text())["kind"] == "mobilenet"  # the default encoder
    assert (enc / "mobilenet_v2_features.pt").stat().st_size > 1_000_000


def test_the_reported_best_match_is_real(ranked):
    """Re-render each label view's reported match and re-encode both: the similarity is the one
    the search reported, and the search ends no lower than its codebook start."""
    from aoc_core.perception import encoders
    from aoc_core.sim import render

    out, _ = ranked
    o = {x.stage: x.path for x in out}
    encoder = encoders.load(o["encoder"])
    settings = render.settings_of(o["render"])
    names = ["strawberry", "blueberry"]
    for name in names:
        g = store.open_zarr(o["rank"] / name / "rank.zarr")
        other = [names[k] for k in g["matched_object"][:]]
        assert set(other) == {n for n in names if n != name}
        match = [
            render.cached_renderer(o["cleanup"] / other[i] / "mesh.obj", None, settings).render(R)
            for i, R in enumerate(g["matched_R"][:])
        ]
        templates = encoder.encode(np.stack([v.rgb for v in match]), np.stack([v.mask for v in match]))
        sim = np.sum(encoder.encode(g["rgb"][:]) * templates, axis=1)
        np.testing.assert_allclose(sim, g["raw_similarity"][:], atol=2e-4)
        assert np.all(g["raw_similarity"][:] >= g["history"][:, 0] - 1e-6)


def test_same_result_for_one_and_two_workers(ranked, tmp_path):
    out, shared = ranked
    upstream = ("objects", "cleanup", "render", "encoder", "codebook")
    other = copy_of_shared(shared, tmp_path / "artifacts", upstream)("rank", *SEARCH, workers=2)
    assert other[-1].status == "ran" and other[-1].key == out[-1].key
    for name in ("strawberry", "blueberry"):
        a = store.open_zarr(out[-1].path / name / "rank.zarr")
        b = store.open_zarr(other[-1].path / name / "rank.zarr")
        for key in ("raw_similarity", "matched_R", "history", "ambiguity"):
            np.testing.assert_array_equal(a[key][:], b[key][:])


@pytest.mark.slow
def test_identical_objects_are_fully_ambiguous(tmp_path):
    mesh = str(ROOT / "examples" / "mesh_group" / "juice_lemon" / "mesh.obj")
    twins = {
        "name": "twins",
        "source": "files",
        "objects": [{"name": "left", "mesh": mesh, "units": "mm"}, {"name": "right", "mesh": mesh, "units": "mm"}],
    }
    runner = Runner(tmp_path / "artifacts")
    args = ("rank.steps=6", "rank.points=3", "rank.n_directions=6", "codebook.n_directions=60", "codebook.n_inplane=8")
    # the search alone, on the AAE's smooth similarity (the feature encoder's is peaked: a search
    # ends within a few degrees of the pose, not at similarity 1)
    searched = runner("rank", *args, "rank.same_pose_start=false", "encoder=aae", group_cfg=twins)[-1].path
    # the same pose competes for the start: the start is the answer, whatever the codebook's size
    same = runner("rank", "rank.steps=2", "rank.points=3", "rank.n_directions=3", group_cfg=twins)[-1].path
    for name in ("left", "right"):
        sim = store.open_zarr(searched / name / "rank.zarr")["raw_similarity"][:]
        assert sim.min() >= 0.999, sim
        g = store.open_zarr(same / name / "rank.zarr")
        # the twin at the view's own rotation renders the same image: the start is already the maximum
        np.testing.assert_allclose(g["raw_similarity"][:], 1.0, atol=1e-5)
        assert np.all(g["renders"][:] == 2 * 26 + 1)
