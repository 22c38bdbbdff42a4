"""The active evaluation in work units for the process pool (:mod:`aoc_core.runner.workers`):
one recorded scene (offline) or a few online trials, each computed from plain data (artifact
folders and config mappings) in whichever process runs it. A unit's result depends on the unit
alone, and every step runs on one torch thread, so the figures are the same for any number of
workers.

A *spec* holds what every unit needs: ``inputs`` (stage -> artifact folder), the ``active`` and
``record`` configs as mappings, ``trusted_below`` (the classifier's training threshold), ``seed``
and ``gl_platform``.
"""

from __future__ import annotations

import json
from pathlib import Path

from aoc_core.active import evaluation, inference, nbv, policy
from aoc_core.data import artifacts
from aoc_core.sim import render, scene

_CACHE: dict = {}  # per process: the classifier, the policies and the meshes of a spec, built once


def _cached(kind: str, spec: dict, make):
    key = (kind, json.dumps(spec, sort_keys=True, default=str))
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def classifier(spec: dict) -> inference.ActiveClassifier:
    """The ActiveClassifier a robot program gets for this config (and ``make serve`` serves)."""
    return _cached(
        "classifier",
        spec,
        lambda: inference.ActiveClassifier.from_artifacts(
            {k: Path(v) for k, v in spec["inputs"].items()},
            verify=False,  # the runner checked every input before the stage began
            **inference.options_from_config(spec["active"], spec["trusted_below"]),
        ),
    )


def policies(spec: dict) -> dict:
    """Every policy under the config's options, by name (``paper`` first)."""
    opts = inference.policy_options(spec["active"], spec["trusted_below"])
    return _cached("policies", spec, lambda: {n: policy.make(n, **opts) for n in policy.POLICIES})


# ---------------------------------------------------------------------------- offline
def offline_units(spec: dict, scenes: dict, reachable: dict) -> list[dict]:
    """One unit per recorded scene of the ``test_active`` split (``scenes``: its index), with the
    reachable poses (``reachable[(scene, im_id)]``) of that scene."""
    return [
        {
            "spec": spec,
            "scene": int(sid),
            "object": info["object"],
            "views": len(info["images"]),
            "reachable": sorted(evaluation.reachable_ids(reachable, sid)),
        }
        for sid, info in scenes.items()
    ]


def offline_unit(unit: dict) -> dict | None:
    """The counts of one recorded scene (:func:`aoc_core.active.evaluation.offline_scene`); None
    when fewer than two of its poses are reachable."""
    spec, a = unit["spec"], unit["spec"]["active"]
    render.choose_gl_platform(spec["gl_platform"])
    clf, pols = classifier(spec), policies(spec)
    root = artifacts.bop_root(Path(spec["inputs"]["record"]))
    rec = evaluation.observe_scene(clf, root, "test_active", unit["scene"], unit["object"], set(unit["reachable"]))
    if rec is None:
        return None
    off = a["offline"]
    args = a["threshold"], off["thresholds"], a["max_moves"], off["random_runs"], spec["seed"]
    return evaluation.offline_scene(clf, pols, rec, *args)


# ---------------------------------------------------------------------------- online
def online_units(spec: dict, chunk: int = 8) -> list[dict]:
    """The ``active.online.trials`` trials in units of ``chunk`` consecutive trials."""
    n = spec["active"]["online"]["trials"]
    return [{"spec": spec, "indices": list(range(s, min(s + chunk, n)))} for s in range(0, n, chunk)]


def online_unit(unit: dict) -> list[dict]:
    """The results of the unit's trials (:func:`aoc_core.active.evaluation.online_trial`), in order."""
    spec, a = unit["spec"], unit["spec"]["active"]
    render.choose_gl_platform(spec["gl_platform"])
    clf, pols = classifier(spec), policies(spec)  # the encoder loads before the first render
    cam = scene.camera_from(spec["record"]["camera"])
    trials = evaluation.simulated_trials(
        a["online"]["trials"], clf.names, clf.labels, lambda n: _model(spec, n), _reach(spec, clf.names), cam,
        spec["record"], spec["seed"], indices=unit["indices"],
    )  # fmt: skip
    args = a["policy"], a["threshold"], a["max_moves"], a["online"]["detected"]
    return [evaluation.online_trial(clf, pols, t, *args) for t in trials]


def _reach(spec: dict, names: list) -> dict:
    """Each object's reachable candidates around the origin (the reachability stage's)."""
    out = {}
    for n in names:
        g = artifacts.reach(Path(spec["inputs"]["reachability"]), n)
        c = nbv.Candidates(g["R_w2c"][:], g["t_w2c"][:], g["elevation_deg"][:], g["azimuth_deg"][:])
        out[n] = c.subset(g["reachable"][:])
    return out


def _model(spec: dict, name: str):
    inputs, mesh = spec["inputs"], spec["record"]["mesh"]
    return _cached(
        f"model:{name}",
        {"objects": inputs["objects"], "cleanup": inputs["cleanup"], "mesh": mesh},
        lambda: scene.source_model(Path(inputs["objects"]), Path(inputs["cleanup"]), name, mesh),
    )
