"""Cache keys: what a stage's artifact is keyed on besides its inputs' keys.

- the code: every project module the stage imports, directly or through others, found by reading
  the sources (:func:`code_files`), so a key follows the code and is never listed by hand; a module
  counts by its syntax tree, so comments and formatting never rerun a stage;
- the parameters: the resolved config subtrees the stage declares (:func:`declared_params`);
- :func:`why_changed` says, DVC-style, what differs from the stage's most recent artifact.
"""

from __future__ import annotations

import ast
import functools
import threading
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from aoc_core.data import store


def _module_file(name: str, roots: dict[str, Path]) -> Path | None:
    """The source file of project module ``name`` (``a.b`` -> ``<root of a>/b.py``), or None."""
    top, *rest = name.split(".")
    base = roots[top].joinpath(*rest)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


_PARSE = threading.Lock()  # CPython 3.11's parser is not safe in two threads at once (SystemError)


@functools.lru_cache(maxsize=1024)
def _parse_cached(path: str, mtime_ns: int, size: int) -> ast.Module:
    return ast.parse(Path(path).read_text(), path)


def syntax_tree(path: Path) -> ast.Module:
    """The parsed source of ``path``, parsed once per version of the file, one thread at a time."""
    st = Path(path).stat()
    with _PARSE:
        return _parse_cached(str(path), st.st_mtime_ns, st.st_size)


def code_files(module_name: str) -> dict[str, Path]:
    """Every project module that ``module_name`` imports, directly or through others (imports
    inside functions included), read from the source without importing it: the stage's own
    package, ``stages`` and ``aoc_core``. Derived, never listed by hand, so a stage's key follows its code."""
    import importlib.util

    roots = {}
    for top in {module_name.split(".")[0], "stages", "aoc_core"}:
        spec = importlib.util.find_spec(top)
        roots[top] = Path(next(iter(spec.submodule_search_locations)))
    found, todo = {}, [module_name]
    while todo:
        name = todo.pop()
        if name in found:
            continue
        path = _module_file(name, roots)
        if path is None:
            continue  # a name imported from a module (``from aoc_core.perception.aae import Augment``)
        found[name] = path
        for node in ast.walk(syntax_tree(path)):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            todo += [n for n in names if n.split(".")[0] in roots]
    return dict(sorted(found.items()))


def code_digest(module) -> str:
    """Hash of the syntax of a module (or its dotted name) and of every project module it imports
    (docstrings count; comments, blank lines and line breaks do not)."""
    name = module if isinstance(module, str) else module.__name__
    trees = {n: syntax_tree(p) for n, p in code_files(name).items()}
    with _PARSE:  # the trees are shared between threads
        return store.digest({n: ast.dump(t) for n, t in trees.items()})


def declared_params(cfg: DictConfig, paths: list[str]) -> dict:
    """The resolved config subtrees at dotted ``paths``, nested as in the config."""
    out: dict = {}
    missing = object()
    for p in paths:
        value = OmegaConf.select(cfg, p, default=missing)
        if value is missing:
            raise ValueError(f"config has no {p!r}")
        if OmegaConf.is_config(value):
            value = OmegaConf.to_container(value, resolve=True)
        node = out
        *head, last = p.split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = value
    return out


def _flatten(d, prefix=""):
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def why_changed(material: dict, folder: Path) -> str:
    """Say what differs from the most recent complete artifact of this stage (DVC's 'changed')."""
    earlier = [m.parent for m in folder.glob("*/" + store.MANIFEST)] if folder.is_dir() else []
    earlier = [p for p in earlier if store.is_complete(p)]
    if not earlier:
        return "no earlier run"
    last = store.read_manifest(max(earlier, key=lambda p: (p / store.MANIFEST).stat().st_mtime)).get("key_material", {})
    reasons = []
    if last.get("version") != material["version"]:
        reasons.append(f"stage version {last.get('version')} -> {material['version']}")
    old, new = _flatten(last.get("params", {})), _flatten(material["params"])
    changed = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    if changed:
        shown = ", ".join(f"{k}: {old.get(k)} -> {new.get(k)}" for k in changed[:3])
        reasons.append("params changed: " + shown + (f" (+{len(changed) - 3} more)" if len(changed) > 3 else ""))
    changed_inputs = sorted(k for k in material["inputs"] if last.get("inputs", {}).get(k) != material["inputs"][k])
    if changed_inputs:
        reasons.append("inputs changed: " + ", ".join(changed_inputs))
    if last.get("code") != material["code"]:
        reasons.append("code changed")
    return "; ".join(reasons) or "no complete artifact with this key"
