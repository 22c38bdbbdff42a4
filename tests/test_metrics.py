"""The typed metrics schemas: a stage's file reads into its object, and a file that lacks a field
is refused with the file and the field named."""

import pytest

from aoc_core.data import metrics, store

VALIDATE = {
    "classes": ["a", "b"],
    "buckets": [{"bucket": "lt_0.5", "n": 3, "accuracy": 2 / 3, "confusion": [[1, 1], [0, 1]]}],
    "accuracy": {"lt_0.5": 2 / 3},
    "n": {"lt_0.5": 3},
    "one_class_fraction": 0.6,
    "detector": None,
    "written_by_a_later_version": 1,
}


def test_a_validate_file_reads_into_its_schema():
    m = metrics.Validate.from_dict(VALIDATE)
    assert m.buckets[0].accuracy == pytest.approx(2 / 3) and m.buckets[0].n == 3
    assert m.one_class_fraction == 0.6 and m.classes == ["a", "b"]


def test_a_missing_field_names_the_file_and_the_field(tmp_path):
    broken = {k: v for k, v in VALIDATE.items() if k != "one_class_fraction"}
    store.write_json(tmp_path / metrics.FILE, broken)
    with pytest.raises(metrics.MetricsError, match=r"metrics.json: no one_class_fraction; .*rerun the stage"):
        metrics.Validate.from_dict(broken, str(tmp_path / metrics.FILE))
    bad_bucket = VALIDATE | {"buckets": [{"bucket": "all", "n": 1}]}
    with pytest.raises(metrics.MetricsError, match=r"buckets\[0\]: no accuracy, confusion"):
        metrics.Validate.from_dict(bad_bucket)


def test_active_policies_are_typed_runs():
    run = {"online_accuracy": 0.9, "mean_moves": 1.0, "ece": 0.02, "nll": 0.3, "accuracy_vs_moves": [0.5, 0.9]}
    offline = {
        "thresholds": [0.4],
        "extra_moves": [0, 1],
        "starts": 10,
        "nbv": [[0.5, 0.8]],
        "random": [[0.5, 0.6]],
        "starts_reachable": 6,
        "policies": {"belief": {"nbv": [0.5, 0.8], "random": [0.5, 0.6]}},
    }
    d = {
        "policy": "belief",
        "threshold": 0.4,
        "n_trials": 10,
        "online_accuracy": 0.9,
        "online_mean_moves": 1.0,
        "online_random_accuracy": 0.8,
        "online_nomove_accuracy": 0.6,
        "online_fused_accuracy": 0.7,
        "offline_nbv_success": [0.5, 0.8],
        "offline_random_success": [0.5, 0.6],
        "offline_best_view_success": [0.5, 0.9],
        "offline_reachable": {"starts": 6},
        "offline": offline,
        "policies": {"belief": run},
    }
    m = metrics.Active.from_dict(d)
    assert m.policies["belief"].ece == 0.02 and m.offline.starts_reachable == 6
    with pytest.raises(metrics.MetricsError, match="policies.belief: no ece"):
        metrics.Active.from_dict(d | {"policies": {"belief": {k: v for k, v in run.items() if k != "ece"}}})
    with pytest.raises(metrics.MetricsError, match="stage 'render' writes no metrics file"):
        metrics.read("render", ".")
