"""Sharded stages give the artifact of one unsharded run, bit for bit, on any launcher."""

import subprocess
import sys

import numpy as np
import pytest

from aoc_core.data import store
from tests.conftest import ROOT, Runner
from tests.helpers import copy_of_shared


def arrays(folder, name, store_name):
    g = store.open_zarr(folder / name / store_name)
    return {k: g[k][:] for k in g.array_keys()}


def same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_shards_in_process_assemble_to_the_single_run(shared, tmp_path):
    ref = {o.stage: o for o in shared("codebook")}  # the unsharded runs, built in one process
    sharded = copy_of_shared(shared, tmp_path / "sharded", ["objects", "cleanup"])
    for stage, store_name in (("render", "views.zarr"), ("codebook", "codebook.zarr")):
        if stage == "codebook":
            sharded("encoder")
        for i in (2, 0, 1):  # any order; each a job of its own
            out = sharded(stage, shard=(i, 3))[-1]
            assert out.status == "ran" and out.reason == f"shard {i} of 3"
        assert sharded(stage, shard=(1, 3))[-1].status == "skipped"  # a rerun job finds its part
        done = sharded(stage)[-1]
        assert "assembled from 3 shards" in done.reason and done.key == ref[stage].key
        assert not (done.path.parent / f"{done.key}.parts").exists()
        for name in ("strawberry", "blueberry"):
            same(arrays(ref[stage].path, name, store_name), arrays(done.path, name, store_name))
    assert store.read_manifest(done.path)["summary"] == store.read_manifest(ref["codebook"].path)["summary"]


@pytest.mark.slow
def test_shard_needs_complete_upstream_and_a_shardable_stage(tmp_path):
    r = Runner(tmp_path / "a")
    with pytest.raises(ValueError, match=r"stage 'objects' is not complete; .* run `make objects` first"):
        r("render", shard=(0, 2))
    r("cleanup")
    with pytest.raises(ValueError, match="stage 'cleanup' cannot be sharded"):
        r("cleanup", "cleanup.max_faces=3000", shard=(0, 2))
    with pytest.raises(ValueError, match=r"shard.index must be in \[0, shard.count\)"):
        r("render", shard=(2, 2))


@pytest.mark.slow
def test_rank_shards_through_submitit_local_executor(shared, tmp_path):
    art = tmp_path / "artifacts"
    r = copy_of_shared(shared, art, ["objects", "cleanup", "render", "encoder", "codebook"])
    common = ["preset=tiny", f"artifacts_dir={art}", "progress=false"]
    jobs = subprocess.run(
        [
            sys.executable,
            "-m",
            "aoc.run",
            "-m",
            "target=rank",
            "shard.count=2",
            "shard.index=0,1",
            "hydra/launcher=submitit_local",
            *common,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert jobs.returncode == 0, jobs.stderr[-2000:]
    assembled = r("rank")[-1]
    assert "assembled from 2 shards" in assembled.reason
    single = shared("rank")[-1]  # the same key computed in one process
    assert single.key == assembled.key
    for n in ("strawberry", "blueberry"):
        same(arrays(assembled.path, n, "rank.zarr"), arrays(single.path, n, "rank.zarr"))
