"""The guard that CI runs: the tiny pipeline's figures against a committed reference file."""

import json
import shutil

from aoc import reference
from aoc.app import locate
from aoc_core.data import store
from tests.conftest import make_cfg


def test_diff_names_moved_new_and_vanished_figures_and_keeps_equal_ones():
    ref = {"g/rank/a": 0.5, "g/rank/b": 3, "g/rank/c": "belief", "g/rank/gone": 1.0, "g/rank/tiny": 0.1}
    now = {"g/rank/a": 0.52, "g/rank/b": 3, "g/rank/c": "paper", "g/rank/new": 2.0, "g/rank/tiny": 0.1 + 1e-9}
    rows = {name: change for name, _, _, change in reference.diff(ref, now, tolerance=1e-6)}
    assert rows == {"g/rank/a": "+0.02", "g/rank/c": "differs", "g/rank/gone": "gone", "g/rank/new": "new"}
    assert reference.diff(ref, ref) == []
    assert reference.diff({"n": 3}, {"n": 4}, tolerance=10) != []  # counts must be equal whatever the tolerance


def test_flatten_names_every_leaf_by_its_path():
    flat = reference.flatten({"accuracy": {"lt_0.5": 0.9}, "offline": {"nbv": [0.1, 0.2]}, "rows": [{"n": 2}]})
    assert flat == {"accuracy.lt_0.5": 0.9, "offline.nbv[0]": 0.1, "offline.nbv[1]": 0.2, "rows[0].n": 2}


def test_a_planted_regression_fails_the_guard_with_a_diff_table(shared, tmp_path, capsys):
    """The guard passes on the figures it was written from, then fails once one figure of a copy of
    the artifacts moves (a validate accuracy, its manifest kept consistent, as a changed stage would
    leave it), and its table names that figure with both values."""
    ref = tmp_path / "reference.json"
    args = ["--no-build", "--groups", "foodboxes", "--reference", str(ref)]
    assert reference.main([*args, "--artifacts", str(shared.artifacts), "--write"]) == 0
    assert len(json.loads(ref.read_text())["figures"]) > 100
    assert reference.main([*args, "--artifacts", str(shared.artifacts)]) == 0
    copy = tmp_path / "artifacts"  # the current config's artifacts only: other tests may be writing beside them
    for stage, (src, done) in locate(make_cfg(shared.artifacts), "all").items():
        assert done, stage
        shutil.copytree(src, copy / "foodboxes" / stage / src.name, symlinks=True)
    folder = next((copy / "foodboxes" / "validate").iterdir())
    m = json.loads((folder / "metrics.json").read_text())
    before = m["accuracy"]["all"]
    m["accuracy"]["all"] = before - 0.25 if before >= 0.25 else before + 0.25
    store.write_json(folder / "metrics.json", m)
    manifest = store.read_manifest(folder)
    manifest["files"] = store.file_table(folder)
    store.write_json(folder / store.MANIFEST, manifest)
    capsys.readouterr()
    assert reference.main([*args, "--artifacts", str(copy)]) == 1
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("foodboxes/validate/accuracy.all "))
    assert f"{before:.6g}" in line and ("-0.25" in line or "+0.25" in line)
    assert "make reference" in out


def test_on_another_kind_of_cpu_an_active_figure_may_move_by_one_trial_and_no_other_figure(shared, tmp_path):
    """A reference written on another kind of CPU: an active figure moved by one of its online
    trials passes, a validate figure moved as little fails; on the CPU the reference names, the
    active figure's move fails too."""
    ref = tmp_path / "reference.json"
    args = ["--no-build", "--groups", "foodboxes", "--reference", str(ref), "--artifacts", str(shared.artifacts)]
    assert reference.main([*args, "--write"]) == 0
    doc = json.loads(ref.read_text())
    assert doc["machine"] == reference.machine()
    figures = doc["figures"]
    trials = figures["foodboxes/active/n_trials"]
    active = next(k for k, v in figures.items() if k.startswith("foodboxes/active/online_") and isinstance(v, float))
    validate = next(k for k, v in figures.items() if k.startswith("foodboxes/validate/") and isinstance(v, float))

    def guard(machine: str, moved: str, by: float) -> int:
        ref.write_text(json.dumps(doc | {"machine": machine, "figures": figures | {moved: figures[moved] + by}}))
        return reference.main(args)

    assert guard("another CPU", active, 1 / trials) == 0
    assert guard("another CPU", active, 0.5 * reference.OTHER_CPU) == 0
    assert guard("another CPU", active, 2 / trials) == 1
    assert guard("another CPU", validate, 0.5 * reference.OTHER_CPU) == 1
    assert guard(reference.machine(), active, 1 / trials) == 1
