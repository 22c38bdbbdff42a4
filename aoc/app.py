"""The application layer: where the project lies, how its Hydra config is composed, and how a
command-line tool starts and fails.

The library (``aoc_core``) never composes a config; stages, command-line tools, benchmarks and
tests come here for the one :func:`compose`, the one :func:`locate` and the one :func:`cli`.
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

ROOT = Path(__file__).resolve().parents[1]
PIPELINE = ROOT / "pipeline.yaml"
OmegaConf.register_new_resolver("aoc_root", lambda: str(ROOT), replace=True)

_COMPOSE = threading.Lock()
ARGS_ENV = "AOC_ARGS"  # make passes ARGS here, so that bash neither splits nor brace-expands it


def compose(group: str | None = None, preset: str | None = None, overrides: list[str] | tuple = ()) -> DictConfig:
    """The config ``conf/config.yaml`` with ``group``, ``preset`` and Hydra ``overrides``."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    head = ([f"group={group}"] if group else []) + ([f"preset={preset}"] if preset else [])
    with _COMPOSE:  # Hydra's global state takes one composition at a time
        GlobalHydra.instance().clear()
        try:
            with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
                return hydra_compose("config", overrides=[*head, *overrides])
        finally:
            GlobalHydra.instance().clear()


def locate(cfg: DictConfig, target: str = "all") -> dict[str, tuple[Path, bool]]:
    """For ``target`` and its upstream stages under ``cfg``: the artifact folder each would use and
    whether it is complete. Runs nothing."""
    from aoc_core.runner.pipeline import run_pipeline

    outcomes = run_pipeline(cfg, PIPELINE, target=target, dry_run=True, echo=lambda *a: None)
    return {o.stage: (o.path, o.status == "skipped") for o in outcomes}


def artifact_paths(
    group: str, preset: str, target: str, overrides: list[str] | None = None
) -> dict[str, tuple[Path, bool]]:
    """:func:`locate` for a config composed from ``group``, ``preset`` and ``overrides``."""
    return locate(compose(group, preset, overrides or []), target)


def split_overrides(text: str) -> list[str]:
    """Hydra overrides from one string, split at blanks outside brackets and quotes.

    ``"a=1 +b={1: x, 2: y} c='p q'"`` -> ``["a=1", "+b={1: x, 2: y}", "c='p q'"]``.
    """
    out, word, depth, quote = [], [], 0, None
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "{[(":
            depth += 1
        elif ch in "}])":
            depth = max(0, depth - 1)
        elif ch.isspace() and depth == 0:
            if word:
                out.append("".join(word))
                word = []
            continue
        word.append(ch)
    if quote or depth:
        raise ValueError(f"ARGS has an unclosed {'quote' if quote else 'bracket'}: {text!r}")
    if word:
        out.append("".join(word))
    return out


def cli(fn):
    """A Hydra entry point on ``conf/config.yaml`` that takes ``$AOC_ARGS`` as further overrides
    and ends every error a user can act on in one line on stderr (exit status 1)."""
    from aoc_core.runner.pipeline import UserError

    main = hydra.main(config_path="../conf", config_name="config", version_base="1.3")(_guarded(fn, UserError))

    @functools.wraps(fn)
    def run():
        signal.signal(signal.SIGTERM, _on_sigterm)  # scancel, docker stop: end as Ctrl-C does, cleaned up
        extra = os.environ.pop(ARGS_ENV, "")
        try:
            sys.argv += split_overrides(extra)
        except ValueError as e:
            _fail(e)
        _check_artifacts_writable(sys.argv[1:])
        main()

    return run


class Terminated(SystemExit):
    """SIGTERM arrived: raised in the main thread, so that every ``finally`` runs on the way out."""


def _on_sigterm(signum, frame):
    raise Terminated(143)


def _guarded(fn, errors):
    @functools.wraps(fn)
    def wrapped(cfg: DictConfig):
        try:
            return fn(cfg)
        except errors as e:
            _fail(e)
        except KeyboardInterrupt:
            print("interrupted: what was half-written is removed; rerun to go on", file=sys.stderr)
            sys.exit(130)
        except Terminated:
            print("terminated (SIGTERM): what was half-written is removed; rerun to go on", file=sys.stderr)
            sys.exit(143)

    return wrapped


def _fail(e) -> None:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(1)


def _check_artifacts_writable(argv: list[str]) -> None:
    """A read-only or unusable ARTIFACTS folder is said before Hydra starts."""
    import tempfile

    given = [a.split("=", 1)[1].strip("'\"") for a in argv if a.startswith("artifacts_dir=")]
    env = os.environ.get("AOC_ARTIFACTS_DIR")
    folder = Path(given[-1]) if given else Path(env) if env else ROOT / "artifacts"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        _fail(f"artifacts_dir: cannot write to {folder} ({e.strerror or e}); give ARTIFACTS=<a folder you can write>")


def active_classifier(group: str, preset: str = "cpu", overrides: tuple[str, ...] = (), **options):
    """The :class:`~aoc_core.active.inference.ActiveClassifier` of the artifacts that ``make classifier
    GROUP=<group> PRESET=<preset> ARGS='<overrides>'`` computed (found by their cache keys; nothing
    is run). ``options``: threshold, top_k, ... of the classifier."""
    from aoc_core.active.inference import ActiveClassifier

    paths = artifact_paths(group, preset, "classifier", list(overrides))
    missing = [s for s, (p, done) in paths.items() if not done]
    if missing:
        raise FileNotFoundError(
            f"no complete artifact of {missing} for group={group} preset={preset} {list(overrides)}; "
            f"run `make classifier GROUP={group} PRESET={preset}` first"
        )
    return ActiveClassifier.from_artifacts({s: p for s, (p, _) in paths.items()}, **options)
