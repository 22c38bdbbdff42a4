"""The layers: the library never imports its stages or Hydra, no import cycle, and cache keys that
follow the code (derived from each stage's imports, never listed by hand)."""

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from aoc_core.runner.cachekey import code_files
from tests.conftest import ROOT

PACKAGES = ("aoc_core", "stages", "aoc", "bench", "tests")


def project_modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if f.stem == "__init__" else parts)] = f
    return out


def imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_the_library_imports_neither_its_stages_nor_hydra():
    for name, path in project_modules().items():
        if name.startswith("aoc_core"):
            bad = sorted(n for n in imports(path) if n.split(".")[0] in ("stages", "aoc", "bench", "tests", "hydra"))
            assert not bad, f"{name} imports {bad}"


def test_the_dag_stages_are_apart_from_the_command_line_tools():
    """``stages/`` holds exactly the stages of ``pipeline.yaml``, and none imports a tool of ``aoc/``."""
    import yaml

    dag = {spec["module"] for spec in yaml.safe_load((ROOT / "pipeline.yaml").read_text())["stages"].values()}
    mods = project_modules()
    assert {m for m in mods if m.startswith("stages.")} == dag
    for name in dag:
        bad = sorted(n for n in imports(mods[name]) if n.split(".")[0] == "aoc")
        assert not bad, f"{name} imports {bad}"


def test_no_import_cycle_among_project_modules():
    mods = project_modules()
    graph = {m: {n for n in imports(p) if n in mods and n != m} for m, p in mods.items()}
    assert any(graph.values())  # the graph is read at all
    state: dict[str, int] = {}

    def visit(m, trail):
        if state.get(m) == 1:
            raise AssertionError("import cycle: " + " -> ".join([*trail[trail.index(m) :], m]))
        if state.get(m) == 2:
            return
        state[m] = 1
        for n in sorted(graph[m]):
            visit(n, [*trail, m])
        state[m] = 2

    for m in graph:
        visit(m, [])


@pytest.mark.slow
def test_every_module_imports_alone_in_a_fresh_process():
    names = [n for n in project_modules() if not n.startswith("tests")]
    code = "import importlib, sys\nfor n in sys.argv[1:]:\n    importlib.import_module(n)\n"
    r = subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


def test_inference_imports_no_lightning_and_no_renderer():
    """A robot's classifier (a robot program, ``make serve``'s step processes) loads the networks
    only: Lightning and pyrender take seconds to import and are for training and rendering."""
    code = "import sys, aoc_core.active.inference\nprint(sorted({'pytorch_lightning', 'pyrender'} & set(sys.modules)))"
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr[-2000:]


def test_code_dependencies_are_derived_from_imports():
    validate = code_files("stages.validate")
    assert {"aoc_core.sim.render", "aoc_core.data.bop", "aoc_core.perception.classifier"} <= set(validate)
    assert "aoc_core.perception.detection" in code_files("stages.active") and "aoc_core.sim.scene" in code_files(
        "stages.active"
    )
    assert "aoc_core.perception.similarity" not in code_files("stages.render")


def _keys(tree: Path, artifacts: Path) -> dict[str, str]:
    r = subprocess.run(
        [sys.executable, "-m", "aoc.run", "target=all", "dry_run=true", "preset=tiny", f"artifacts_dir={artifacts}"],
        cwd=tree,
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    found = dict(re.findall(r"^\[(\w+)\s*\].*/([0-9a-f]{16})$", r.stdout, re.M))
    assert len(found) == 13, r.stdout
    return found


@pytest.mark.slow
def test_editing_a_module_changes_the_keys_of_the_stages_that_use_it_and_no_other(tmp_path):
    tree = tmp_path / "tree"
    for part in ("aoc_core", "stages", "aoc", "conf", "pipeline.yaml"):
        src = ROOT / part
        (
            shutil.copytree(src, tree / part, ignore=shutil.ignore_patterns("__pycache__"))
            if src.is_dir()
            else shutil.copy(src, tree / part)
        )
    before = _keys(tree, tmp_path / "a")
    with open(tree / "aoc_core" / "perception" / "similarity.py", "a") as f:
        f.write("\n# a comment and a blank line change no key\n\n")
    assert _keys(tree, tmp_path / "a") == before
    with open(tree / "aoc_core" / "perception" / "similarity.py", "a") as f:
        f.write("\n_AN_EDIT = 1\n")
    after = _keys(tree, tmp_path / "a")
    changed = sorted(s for s in before if before[s] != after[s])
    assert changed == ["compare"]
    with open(tree / "aoc_core" / "data" / "bop.py", "a") as f:
        f.write("\n_AN_EDIT = 1\n")
    again = _keys(tree, tmp_path / "a")
    changed = {s for s in after if after[s] != again[s]}
    users = {s for s in again if "aoc_core.data.bop" in code_files(f"stages.{s}")}
    assert changed >= users and {"validate", "record", "active"} <= changed and "render" not in changed
    with open(tree / "aoc_core" / "perception" / "encoders.py", "a") as f:
        f.write("\n_AN_EDIT = 1\n")
    last = _keys(tree, tmp_path / "a")
    changed = {s for s in again if again[s] != last[s]}
    assert {"encoder", "codebook", "rank", "active"} <= changed and not changed & {"render", "record", "cleanup"}


def _joined_file_names(path: Path) -> list[tuple[int, str]]:
    """Where ``path`` joins an artifact's file name onto a path (``folder / "views.zarr"``)."""
    from aoc_core.data.artifacts import FILE_NAMES

    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            right = node.right
            if isinstance(right, ast.Constant) and right.value in FILE_NAMES:
                found.append((node.lineno, right.value))
    return found


def test_only_the_artifact_readers_know_where_an_artifacts_files_lie(tmp_path):
    """Stages, tools, benchmarks and the robot API ask :mod:`aoc_core.data.artifacts`; none joins a file
    name of another stage's artifact itself."""
    mods = project_modules()
    offenders = {
        name: hits
        for name, path in mods.items()
        if not name.startswith("tests") and name != "aoc_core.data.artifacts" and (hits := _joined_file_names(path))
    }
    assert not offenders, offenders
    planted = tmp_path / "planted.py"  # the rule sees a join when there is one
    planted.write_text('from pathlib import Path\nx = Path("a") / "b" / "views.zarr"\n')
    assert _joined_file_names(planted) == [(2, "views.zarr")]


def test_no_stage_tool_or_benchmark_imports_a_stage():
    mods = project_modules()
    for name, path in mods.items():
        if name.startswith(("stages.", "aoc.", "bench.")):
            bad = sorted(n for n in imports(path) if n.split(".")[0] == "stages" and n != name)
            assert not bad, f"{name} imports {bad}"


STAGE_LINES = 150  # a stage is wiring: read its inputs, call the library, write its outputs


def test_every_stage_module_is_short_enough_to_read_in_one_sitting():
    long = {n: len(p.read_text().splitlines()) for n, p in project_modules().items() if n.startswith("stages.")}
    assert max(long.values()) > 20  # the stages are read at all
    assert not {n: k for n, k in long.items() if k > STAGE_LINES}, long


def _inputs_read(path: Path) -> set[str] | None:
    """The stages whose artifact a stage module reads (``ctx.inputs["name"]``); None when it hands
    ``ctx.inputs`` on whole."""
    names, whole = set(), False
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Subscript) and ast.unparse(node.value) == "ctx.inputs":
            if isinstance(node.slice, ast.Constant):
                names.add(node.slice.value)
        elif isinstance(node, ast.Call):
            whole |= any(ast.unparse(a) == "ctx.inputs" for a in node.args)
    return None if whole else names


def test_every_stage_reads_exactly_the_artifacts_its_dag_entry_declares():
    import yaml

    dag = yaml.safe_load((ROOT / "pipeline.yaml").read_text())["stages"]
    mods = project_modules()
    for stage, spec in dag.items():
        read = _inputs_read(mods[spec["module"]])
        declared = set(spec["deps"])
        if read is None:  # the whole set goes on (the active stage's classifier): what it reads is a subset
            continue
        assert read == declared, f"{stage} reads {sorted(read)} but pipeline.yaml declares {sorted(declared)}"
