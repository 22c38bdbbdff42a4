"""Next best view, Franka Panda reachability, the ActiveClassifier and the active stage."""

import csv
import json
import os
import subprocess
import sys
import tempfile
import textwrap

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aoc import app, groups
from aoc_core.active import inference, nbv, policy
from aoc_core.perception import ambiguity
from aoc_core.sim import geometry, reachability
from tests.conftest import Runner


def test_next_best_view_goes_where_the_hypothesis_says_the_label_is():
    # one object whose only unambiguous side is its +Y face; hypothesis: object turned 90 deg about Z
    dirs = geometry.fibonacci_directions(200)
    amb = np.where(dirs[:, 1] > 0.9, 0.0, 1.0)
    R_wo = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # object +Y points along world -X
    cands = nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)  # azimuth 0 = +X ... 180 = -X
    exp = nbv.expected_ambiguity(np.array([0]), R_wo[None], cands.centres, np.zeros(3), [(dirs, amb)])
    best = int(np.argmin(exp))
    assert cands.azimuth_deg[best] == pytest.approx(180.0) and exp[best] == 0.0
    # two hypotheses disagreeing: mean averages them, max takes the worse
    R2 = Rotation.from_euler("z", -90, degrees=True).as_matrix()
    both = (np.array([0, 0]), np.stack([R_wo, R2]))
    mean = nbv.expected_ambiguity(*both, cands.centres, np.zeros(3), [(dirs, amb)], "mean")
    worst = nbv.expected_ambiguity(*both, cands.centres, np.zeros(3), [(dirs, amb)], "max")
    assert mean[4] == pytest.approx(0.5) and mean[0] == pytest.approx(0.5) and worst[4] == 1.0
    with pytest.raises(ValueError, match="mean' or 'max"):
        nbv.expected_ambiguity(*both, cands.centres, np.zeros(3), [(dirs, amb)], "median")


@pytest.mark.slow
def test_next_best_view_picks_the_front_of_the_mustard_from_its_back(tmp_path):
    """Real renders of mustard_ideal: label-view ambiguity from the difference mask (the ground
    truth), the true pose as the one hypothesis; from behind, NBV goes to the label."""
    from aoc_core.sim import render

    runner = Runner(tmp_path / "artifacts")
    cleanup = runner("cleanup", group="mustard_ideal")[-1].path
    dirs = geometry.fibonacci_directions(60)
    part = render.render_range(
        cleanup / "classic" / "mesh.obj",
        cleanup / "classic" / "diff_mask.png",
        render.RenderSettings(size=48),
        geometry.look_at_rotation(dirs),
    )
    amb = 1.0 - part["diff_fraction"] / part["diff_fraction"].max()
    front = dirs[np.argmin(amb)]  # where the label is, in the object's frame
    assert front[1] < -0.5  # the generated label faces -Y
    cands = nbv.sphere_candidates([0, 0, 0.1], 0.4, [0.0, 30.0], 16)
    R_wo = np.eye(3)  # the object stands unrotated at the origin
    back = np.argmax(cands.centres[:, 1])  # the camera behind the bottle (+Y side)
    exp = nbv.expected_ambiguity(np.array([0]), R_wo[None], cands.centres, np.array([0, 0, 0.1]), [(dirs, amb)])
    best = int(np.argmin(exp))
    d = cands.centres[best] - [0, 0, 0.1]
    assert exp[back] > 0.9 and exp[best] < 0.2 and d[1] / np.linalg.norm(d) < -0.6  # it looks at the front


def test_geometric_workspace_limits():
    c = nbv.sphere_candidates([0, 0, 0.1], 0.4, [10, 50, 85], 8)
    ok = nbv.geometric_workspace(c, (5, 60), (90, 270))
    assert set(c.elevation_deg[ok]) == {10, 50}
    assert ((c.azimuth_deg[ok] >= 90) & (c.azimuth_deg[ok] <= 270)).all() and ok.sum() == 2 * 5
    wrap = nbv.geometric_workspace(c, (0, 90), (300, 60))  # across 0 degrees
    assert set(c.azimuth_deg[wrap]) == {0.0, 45.0, 315.0}


class Toy:
    """The tables a policy reads (names, label-view ambiguities, codebooks), for two objects whose
    only unambiguous side is their +Y face."""

    def __init__(self):
        from aoc_core.perception.codebook import Codebook

        dirs = geometry.fibonacci_directions(200)
        self.names = ["a", "b"]
        self.labels = [(dirs, np.where(dirs[:, 1] > 0.9, 0.0, 1.0))] * 2
        R = geometry.look_at_rotation(dirs)
        self.codebooks = [
            Codebook(np.eye(len(R), 8, dtype=np.float32), R),
            Codebook(np.eye(len(R), 8, dtype=np.float32), R),
        ]
        self.temperature = 0.05
        self.top_k = 3

    def world_hypotheses(self, hyps, R_c2w):
        return np.array([self.names.index(h[0]) for h in hyps]), np.stack([R_c2w @ h[1] for h in hyps])

    def similarity_at(self, j, R_m2c, z):
        book = self.codebooks[j]
        return book.embeddings[book.nearest(R_m2c)] @ z

    def view(self, cands, i, probs, amb):
        R_w2c = cands.R_w2c[i]
        R_m2c = R_w2c  # the hypothesis: the object unrotated in the world
        return {
            "hypotheses": [("a", R_m2c, 0.9), ("b", R_m2c, 0.9)],
            "ambiguity": amb,
            "probs": np.asarray(probs, float),
            "R_c2w": R_w2c.T,
            "R_w2c": R_w2c,
            "centre": cands.centres[i],
            "target": np.zeros(3),
            "fix": np.eye(3),
            "z": np.zeros(8, np.float32),
        }


def test_paper_policy_stops_when_unambiguous_or_out_of_moves_and_never_revisits():
    toy, cands = Toy(), nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)  # azimuth 90 looks at +Y: the label
    pol = policy.PaperPolicy(threshold=0.5, max_moves=2)
    pol.reset()
    pol.update(toy, toy.view(cands, 0, [0.6, 0.4], 0.9))
    c = pol.decide(toy, cands, np.zeros(3))
    assert c.kind == "move" and cands.azimuth_deg[c.next_index] == pytest.approx(90.0) and c.score[c.next_index] == 0.0
    pol.update(toy, toy.view(cands, c.next_index, [0.1, 0.9], 0.1))
    c = pol.decide(toy, cands, np.zeros(3))
    assert c.kind == "classify" and np.allclose(c.probs, [0.1, 0.9])  # unambiguous: the last view's answer
    pol = policy.PaperPolicy(threshold=0.05, max_moves=1)  # the threshold is below every view: only the budget stops it
    pol.reset()
    pol.update(toy, toy.view(cands, 0, [0.6, 0.4], 0.9))
    assert pol.decide(toy, cands, np.zeros(3)).kind == "move"
    pol.update(toy, toy.view(cands, 3, [0.6, 0.4], 0.9))
    assert pol.decide(toy, cands, np.zeros(3)).kind == "classify"
    pol = policy.PaperPolicy(threshold=0.05, max_moves=5)
    pol.reset()
    pol.update(toy, toy.view(cands, 2, [0.6, 0.4], 0.9))  # the camera already looks at the label: nowhere better
    assert pol.decide(toy, cands, np.zeros(3)).kind == "classify"
    pol = policy.PaperPolicy(threshold=0.05, max_moves=5)
    pol.reset()
    pol.update(toy, toy.view(cands, 0, [0.6, 0.4], 0.9))
    pol.update(toy, toy.view(cands, 2, [0.6, 0.4], 0.9))  # the label pose is visited: never again
    c = pol.decide(toy, cands, np.zeros(3))
    assert c.kind == "classify"  # the current pose (the label) is the best candidate there is


def test_belief_policy_fuses_views_and_moves_to_where_the_label_shows():
    toy, cands = Toy(), nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)
    pol = policy.BeliefPolicy(confidence=0.9, max_moves=3)
    pol.reset()
    pol.update(toy, toy.view(cands, 0, [0.6, 0.4], 0.9))
    c = pol.decide(toy, cands, np.zeros(3))
    assert c.probs.sum() == pytest.approx(1.0) and c.probs.max() < 0.9
    assert c.kind == "move" and cands.azimuth_deg[c.next_index] == pytest.approx(90.0)  # the view that tells them apart
    pol.update(toy, toy.view(cands, c.next_index, [0.02, 0.98], 0.0))  # there the classifier is sure
    c = pol.decide(toy, cands, np.zeros(3))
    assert c.kind == "classify" and c.probs[1] > 0.95  # both views' evidence: past the confidence
    # the same evidence in the other order gives the same belief
    again = policy.BeliefPolicy(confidence=0.9)
    again.reset()
    again.update(toy, toy.view(cands, 2, [0.02, 0.98], 0.0))
    again.update(toy, toy.view(cands, 0, [0.6, 0.4], 0.9))
    assert np.allclose(again.probs_of(toy), c.probs)
    # a random next view never revisits and keeps the stop rule
    rnd = policy.RandomPolicy(policy.BeliefPolicy(confidence=0.999, max_moves=7, min_gain=0.0), seed=3)
    rnd.reset()
    visited = [0]
    for _ in range(7):
        rnd.update(toy, toy.view(cands, visited[-1], [0.5, 0.5], 0.9))
        c = rnd.decide(toy, cands, np.zeros(3))
        if c.kind == "classify":
            break
        visited.append(c.next_index)
    assert len(set(visited)) == len(visited)
    # given next views: the first unvisited of the order, the base's stop rule
    given = policy.GivenNextView(
        policy.BeliefPolicy(confidence=0.999, max_moves=7, min_gain=0.0), np.array([0, 5, 3, 1, 2, 4, 6, 7])
    )
    given.reset()
    visited = [0]
    for _ in range(3):
        given.update(toy, toy.view(cands, visited[-1], [0.5, 0.5], 0.9))
        visited.append(given.decide(toy, cands, np.zeros(3)).next_index)
    assert visited == [0, 5, 3, 1]


def test_panda_reaches_in_front_of_it_not_behind_its_base_or_under_the_table():
    from aoc_core.sim.scene import look_at_w2c

    panda = reachability.Panda(object_box=([0, 0, 0.13], [0.1, 0.1, 0.13]))  # base at x = -0.6, the object at 0
    target = np.array([0.0, 0.0, 0.13])
    front = look_at_w2c(
        target
        + 0.4
        * np.array(
            [
                np.cos(np.radians(40)) * np.cos(np.radians(225)),
                np.cos(np.radians(40)) * np.sin(np.radians(225)),
                np.sin(np.radians(40)),
            ]
        ),
        target,
    )
    assert panda.reach(*front).ok  # between the robot and the object, 40 deg above the table
    behind = panda.reach(*look_at_w2c(np.array([-1.6, 0.0, 0.3]), target))  # a metre behind the base
    assert not behind.ok and behind.reason == "ik"
    under = panda.reach(*look_at_w2c(np.array([-0.2, 0.1, -0.05]), target))  # below the table top
    assert not under.ok
    panda.close()


def test_panda_reaches_what_its_own_kinematics_reach_and_not_beyond():
    panda = reachability.Panda(restarts=3)
    q = np.array([0.3, 0.2, -0.1, -2.0, 0.1, 2.2, 0.7])
    T = panda.camera_pose(q)
    R_w2c = T[:3, :3].T
    r = panda.reach(R_w2c, -R_w2c @ T[:3, 3])
    assert r.ok and r.pos_err_m < 0.01 and r.rot_err_deg < 3.0 and r.reason == "ok"
    far = panda.reach(R_w2c, -R_w2c @ (T[:3, 3] + [3.0, 0, 0]))
    assert not far.ok and far.reason == "ik"
    low = panda.reach(R_w2c, -R_w2c @ np.array([T[0, 3], T[1, 3], -0.05]))  # the camera under the table top
    assert not low.ok
    panda.close()


def test_a_camera_turned_about_its_optical_axis_reaches_more_along_the_same_line_of_sight():
    box = ([0, 0, 0.13], [0.1, 0.04, 0.13])
    c = nbv.sphere_candidates([0, 0, 0.13], 0.4, [70.0], 16)  # high above the object, all around it
    results = {}
    for rolls in (1, 8):
        panda = reachability.Panda(object_box=box)
        results[rolls] = [panda.reach_any_roll(R, t, rolls) for R, t in zip(c.R_w2c, c.t_w2c)]
        for (r, R2, t2, roll), R, t in zip(results[rolls], c.R_w2c, c.t_w2c):
            assert np.allclose(-R2.T @ t2, -R.T @ t) and np.allclose(R2[2], R[2])  # same centre, same optical axis
            if rolls > 1:  # turned only where the turned pose is reached
                assert roll == 0.0 or r.ok
            if r.ok:  # the arm's joints really put the camera at that pose
                T = panda.camera_pose(r.q)
                assert np.linalg.norm(T[:3, 3] - (-R2.T @ t2)) < 0.01
                assert np.degrees(Rotation.from_matrix(T[:3, :3].T @ R2.T).magnitude()) < 3.0
        panda.close()
    assert all(roll == 0.0 for *_, roll in results[1])  # one angle: upright only
    assert any(roll != 0.0 for *_, roll in results[8])  # and with eight, some poses are reached turned
    assert sum(r[0].ok for r in results[8]) > sum(r[0].ok for r in results[1]) > 0


@pytest.fixture(scope="module")
def tiny_active(shared):
    return shared, {o.stage: o for o in shared("active")}


def test_active_classifier_classifies_or_asks_to_move(tiny_active):
    from aoc_core.data import bop

    runner, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    f = sc.frame(sc.im_ids[0])
    position = f.object_position()
    cands = nbv.Candidates.from_scene(sc)
    never = inference.ActiveClassifier.from_artifacts(paths, threshold=1.0)
    d = never.step(f.rgb, f.K, f.R_w2c, f.t_w2c, position, cands)
    assert d.kind == "classify" and d.label == never.names[int(np.argmax(d.probs))]
    assert d.confidence == pytest.approx(float(d.probs.max())) and d.probs.sum() == pytest.approx(1.0)
    assert len(d.hypotheses) == 2 * 3  # top-3 of each object's codebook
    ambiguities = np.concatenate([amb for _, amb in never.labels])
    assert ambiguities.min() <= d.ambiguity <= ambiguities.max()  # an average of label views' ambiguities
    assert all(np.allclose(h[1] @ h[1].T, np.eye(3), atol=1e-6) for h in d.hypotheses)
    always = inference.ActiveClassifier.from_artifacts(paths, threshold=0.0)
    d = always.step(f.rgb, f.K, f.R_w2c, f.t_w2c, position, cands)
    if d.kind == "move":
        assert d.next_index != 0 and np.allclose(d.next_R_w2c, cands.R_w2c[d.next_index])
        assert d.expected_ambiguity.shape == (len(cands),) and d.expected_ambiguity.argmin() == d.next_index
    else:  # the current pose is the best candidate
        centre = -f.R_w2c.T @ f.t_w2c
        assert np.linalg.norm(cands.centres[d.expected_ambiguity.argmin()] - centre) < 1e-3


def test_calibration_error_and_likelihood_of_known_answers():
    assert policy.calibration([0.8] * 10, [True] * 8 + [False] * 2)["ece"] == pytest.approx(0.0)
    sure = policy.calibration([1.0] * 4, [True, False, True, False])
    assert sure["ece"] == pytest.approx(0.5) and sure["nll"] == pytest.approx(-np.log(1e-6) / 2)
    mixed = policy.calibration([0.9, 0.6], [True, False])  # bins 9 and 6, one view each
    assert mixed["ece"] == pytest.approx((0.1 + 0.6) / 2) and mixed["nll"] == pytest.approx(
        -(np.log(0.9) + np.log(0.4)) / 2
    )


def test_active_stage_writes_the_metrics_and_trial_log(tiny_active):
    runner, out = tiny_active
    m = json.loads((out["active"].path / "metrics.json").read_text())
    for key in ("online_nomove_accuracy", "online_fused_accuracy"):  # a share of the 4 trials
        assert m[key] * m["n_trials"] == pytest.approx(round(m[key] * m["n_trials"]))
    assert m["online_nomove_accuracy"] == m["policies"]["nomove"]["online_accuracy"]
    for key in ("offline_nbv_success", "offline_random_success", "offline_best_view_success"):
        assert len(m[key]) == 4 and all(0.0 <= v <= 1.0 for v in m[key])
    for name, curves in m["offline"]["policies"].items():  # before any move the best view's answer is the policy's own
        assert curves["best_view"][0] == curves["nbv"][0], name
        for k in ("nbv", "random", "best_view"):
            assert len(curves[k + "_reachable"]) == 4 and all(0.0 <= v <= 1.0 for v in curves[k + "_reachable"])
    assert (
        set(m["offline_reachable"]) == {"nbv", "random", "best_view", "starts"}
        and 0 <= m["offline_reachable"]["starts"] <= m["offline"]["starts"]
    )
    assert m["n_trials"] == 4
    rows = list(csv.DictReader(open(out["active"].path / "trials.csv")))
    assert len(rows) == 20 and {r["policy"] for r in rows} == {"paper", "belief", "random", "best", "detected"}
    for r in rows:
        path = [int(x) for x in r["path"].split()]
        assert len(path) == int(r["moves"]) + 1 <= 4 and len(set(path)) == len(path)  # no pose visited twice
        assert len(r["ambiguities"].split()) == len(path)
        amb = [float(x) for x in r["ambiguities"].split()]
        if r["policy"] == "paper":  # the paper's stop rule
            assert all(a >= 0.4 for a in amb[:-1])  # it moved only away from ambiguous views
        true = [float(x) for x in r["true_ambiguities"].split()]
        best = float(r["best_reachable_true_ambiguity"])
        assert (
            len(true) == len(path) and 0.0 <= best <= min(true) + 1e-3 <= 1.001
        )  # the best reachable one is a ceiling
    trials = [r for r in rows if r["policy"] == m["policy"]]
    assert m["online_mean_moves"] == pytest.approx(np.mean([int(r["moves"]) for r in trials]))
    randoms = [r["correct"] == "True" for r in rows if r["policy"] == "random"]
    assert m["online_random_accuracy"] == pytest.approx(np.mean(randoms))
    reached = [float(r["best_reachable_true_ambiguity"]) < 0.4 for r in trials]
    assert m["online_reachable_unambiguous"] == np.mean(reached)
    right = [r["correct"] == "True" for r, ok in zip(trials, reached) if ok]
    assert (m["online_accuracy_reachable"] == np.mean(right)) if right else np.isnan(m["online_accuracy_reachable"])
    for t in range(4):  # every policy starts from the same pose and sees the same first picture
        same = [r for r in rows if int(r["trial"]) == t]
        assert len({r["start"] for r in same}) == 1
        assert (
            len({r["ambiguities"].split()[0] for r in same if r["policy"] != "detected"}) == 1
        )  # detected: its own crop
    for name, per in m["policies"].items():  # accuracy after b moves; its last value is the final one
        assert len(per["accuracy_vs_moves"]) == 4 and per["accuracy_vs_moves"][-1] == pytest.approx(
            per["online_accuracy"]
        )
        if name != "nomove":
            mine = [r for r in rows if r["policy"] == name]
            logged = policy.calibration([float(r["confidence"]) for r in mine], [r["correct"] == "True" for r in mine])
            assert per["ece"] == pytest.approx(logged["ece"], abs=1e-5) and per["nll"] == pytest.approx(
                logged["nll"], abs=1e-5
            )
            assert per["online_accuracy"] == pytest.approx(np.mean([r["correct"] == "True" for r in mine]))
            assert per["mean_moves"] == pytest.approx(np.mean([int(r["moves"]) for r in mine]))
    assert m["online_accuracy"] == m["policies"][m["policy"]]["online_accuracy"]
    reach = json.loads((out["reachability"].path / "manifest.json").read_text())["summary"]
    assert 0 < reach["strawberry"]["reachable"] < reach["strawberry"]["candidates"] == 12
    assert (out["active"].path / "offline.png").stat().st_size > 0 and (
        out["reachability"].path / "reach.png"
    ).is_file()


def test_the_tabletop_detector_finds_the_object_in_the_depth_image(tiny_active):
    """On the recorded frames (a distractor box on the table in the tiny preset): the region found
    is the object's visible mask, and step() without the object's position uses it."""
    from PIL import Image

    from aoc_core.data import bop
    from aoc_core.perception import tabletop

    runner, out = tiny_active
    ious, errors = [], []
    for split in ("test_active", "test_classification"):
        for sc in bop.scenes(out["record"].path / "bop" / split):
            for i in sc.im_ids:
                f = sc.frame(i, depth=True)
                found = tabletop.detect(f.depth, f.K, up=f.R_w2c @ np.array([0.0, 0.0, 1.0]))
                visible = np.asarray(Image.open(sc.mask_path(i, 0))) > 0
                ious.append((found.mask & visible).sum() / (found.mask | visible).sum())
                errors.append(np.linalg.norm(found.position_cam - f.gt[0].t_m2c))
    assert np.median(ious) > 0.9 and np.min(ious) > 0.5 and np.median(errors) < 0.05
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    f = sc.frame(sc.im_ids[0], depth=True)
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    clf = inference.ActiveClassifier.from_artifacts(paths)
    d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, None, nbv.Candidates.from_scene(sc), depth=f.depth)
    assert d.kind in ("classify", "move") and d.probs.sum() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="or a depth image"):
        clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, None)
    clf.reset()  # the same pose again would be a repeat, answered without a look at the depth
    with pytest.raises(inference.NoObjectFound):
        clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, None, depth=np.zeros_like(f.depth))  # no measurement at all
    m = json.loads((out["active"].path / "metrics.json").read_text())
    assert m["online_detected_accuracy"] == m["policies"]["detected"]["online_accuracy"]


def test_the_tabletop_detector_survives_holes_and_finds_nothing_on_an_empty_table(tiny_active):
    """A recorded depth image with missing measurements (0, as a depth camera leaves them: blocks
    anywhere, the object included; a fifth of the pixels one by one; a band across the object)
    still gives the object's whole region and its position; the depth of the
    same table without the object gives None."""
    from PIL import Image

    from aoc_core.data import bop
    from aoc_core.perception import tabletop

    _, out = tiny_active
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    i = sc.im_ids[0]
    f = sc.frame(i, depth=True)
    up = f.R_w2c @ np.array([0.0, 0.0, 1.0])
    whole = tabletop.detect(f.depth, f.K, up=up)
    holed = f.depth.copy()
    for y, x in np.random.default_rng(0).integers(0, holed.shape, (20, 2)):
        holed[y : y + 8, x : x + 8] = 0.0  # blocks anywhere, the object included
    assert (holed[whole.mask] == 0).any() and (holed[~whole.mask] == 0).any()
    iou = lambda m: (m & whole.mask).sum() / (m | whole.mask).sum()  # noqa: E731
    found = tabletop.detect(holed, f.K, up=up)
    assert found is not None and iou(found.mask) > 0.6
    speckled = np.where(
        np.random.default_rng(1).random(f.depth.shape) < 0.2, 0.0, f.depth
    )  # a fifth of the pixels, one by one
    found = tabletop.detect(speckled, f.K, up=up)
    assert found is not None and iou(found.mask) > 0.8
    rows = np.flatnonzero(whole.mask.any(1))
    banded = f.depth.copy()
    middle = (rows[0] + rows[-1]) // 2
    banded[middle - 5 : middle + 5] = 0.0  # a band across the whole image, through the object's middle
    found = tabletop.detect(banded, f.K, up=up)
    assert found is not None and iou(found.mask) > 0.8  # one region, not the half nearer the image centre
    assert np.linalg.norm(found.position_cam - whole.position_cam) < 0.02
    # the empty table: every pixel's ray met with the table's plane (its height: the median of the
    # recorded table pixels in the world), from the same camera
    visible = np.asarray(Image.open(sc.mask_path(i, 0))) > 0
    points, _ = tabletop.back_project(np.where(visible, 0.0, f.depth), f.K)
    height, centre = np.median((f.R_w2c.T @ (points.T - f.t_w2c[:, None]))[2]), -f.R_w2c.T @ f.t_w2c
    rays, _ = tabletop.back_project(np.ones_like(f.depth), f.K)  # every pixel's ray, at camera z = 1
    t = (height - centre[2]) / (f.R_w2c.T @ rays.T)[2]
    table = np.where(t > 0, t, 0.0).reshape(f.depth.shape).astype(np.float32)  # depth = t: each ray's camera z is 1
    assert tabletop.detect(table, f.K, up=up) is None


@pytest.mark.parametrize("name", ["paper", "belief"])
def test_the_stage_decides_as_a_loop_of_step_calls_does(tiny_active, name):
    """The offline replay's paths and answers are those of a robot program calling step() on the
    recorded pictures, moving where each decision says, until it classifies."""
    from aoc_core.data import bop, store

    runner, out = tiny_active
    folder = out["active"].path
    rows = [r for r in csv.DictReader(open(folder / "offline.csv")) if r["policy"] == name]
    assert rows
    a = json.loads((folder / "manifest.json").read_text())["params"]["active"]
    clf = app.active_classifier(
        "foodboxes",
        preset="tiny",
        overrides=(f"artifacts_dir={runner.artifacts}",),
        policy=name,
        top_k=a["top_k"],
        threshold=a["threshold"],
        confidence=a["confidence"],
        min_gain=a["min_gain"],
        classifier_weight=a["classifier_weight"],
        max_moves=a["max_moves"],
        motion_cost=a["motion_cost"],
        trusted_below=json.loads((folder / "manifest.json").read_text())["params"]["split"]["threshold"],
    )
    reach = store.open_zarr(out["reachability"].path / "recorded.zarr")
    ok = {(int(s), int(i)) for s, i, r in zip(reach["scene"][:], reach["im_id"][:], reach["reachable"][:]) if r}
    for r in rows:
        sc = bop.BopScene(bop.scene_folder(out["record"].path / "bop", "test_active", r["scene"]))
        ids = [i for i in sc.im_ids if (int(r["scene"]), i) in ok]
        cands = nbv.Candidates.from_scene(sc, ids)
        position = sc.frame(ids[0]).object_position()
        clf.reset()
        path = [int(r["start_im_id"])]
        while True:
            f = sc.frame(path[-1])
            d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, position, cands)
            if d.kind == "classify":
                break
            path.append(ids[d.next_index])
        assert " ".join(map(str, path)) == r["path_im_ids"] and d.label == r["predicted"]
        assert d.confidence == pytest.approx(float(r["confidence"]), abs=1e-5)


def test_from_config_finds_the_artifacts_by_their_keys(tiny_active):
    runner, out = tiny_active
    overrides = (f"artifacts_dir={runner.artifacts}",)
    clf = app.active_classifier("foodboxes", preset="tiny", overrides=overrides, threshold=0.3)
    assert clf.names == ["strawberry", "blueberry"] and clf.policy.threshold == 0.3
    split = app.compose("foodboxes", "tiny", list(overrides)).split.threshold
    assert (
        app.active_classifier("foodboxes", preset="tiny", overrides=overrides, policy="belief").policy.trusted_below
        == split
    )
    with pytest.raises(FileNotFoundError, match="run `make classifier GROUP=foodboxes PRESET=tiny` first"):
        app.active_classifier("foodboxes", preset="tiny", overrides=(*overrides, "classifier.lr=0.5"))


def test_where_prints_the_pictures_of_the_current_config(tiny_active):
    import subprocess
    import sys

    from tests.conftest import ROOT

    runner, out = tiny_active
    res = subprocess.run(
        [sys.executable, "-m", "aoc.where", str(runner.artifacts), "foodboxes", "tiny"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    assert (
        str(out["active"].path / "offline.png") in res.stdout
        and str(out["classifier"].path / "inputs.png") in res.stdout
    )
    assert str(runner("validate")[-1].path / "crops.png") in res.stdout
    empty = subprocess.run(
        [sys.executable, "-m", "aoc.where", str(runner.artifacts / "none"), "foodboxes", "tiny"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert empty.returncode == 0 and "validate: not run yet" in empty.stdout and "active: not run yet" in empty.stdout


def test_faster_rcnn_detector_loads_a_weights_file_and_feeds_the_crop(tiny_active, tmp_path):
    """The detector interface with torchvision's real Faster R-CNN. No trained detector ships
    (nothing can be downloaded), so its weights here are a random initialisation saved to a file:
    what is tested is the loading, the box it returns and the crop taken from a detector's box."""
    import torch
    import torchvision

    from aoc_core.data import bop
    from aoc_core.perception import detection

    runner, out = tiny_active
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    f = sc.frame(sc.im_ids[0])
    torch.manual_seed(0)
    net = torchvision.models.detection.fasterrcnn_mobilenet_v3_large_fpn(
        weights=None, weights_backbone=None, num_classes=3
    )
    torch.save(net.state_dict(), tmp_path / "det.pt")
    with pytest.raises(FileNotFoundError, match="detector weights not found"):
        detection.faster_rcnn(tmp_path / "nope.pt", "mobilenet_v3_large_fpn")
    torch.save({"fc.weight": torch.zeros(2, 3)}, tmp_path / "resnet.pt")
    with pytest.raises(ValueError, match="not a torchvision Faster R-CNN state dict"):
        detection.faster_rcnn(tmp_path / "resnet.pt")
    with pytest.raises(ValueError, match="does not fit torchvision's fasterrcnn_resnet50_fpn"):
        detection.faster_rcnn(tmp_path / "det.pt", "resnet50_fpn")
    detect = detection.faster_rcnn(tmp_path / "det.pt", "mobilenet_v3_large_fpn", score_threshold=0.0)
    raw = detect.model([torch.from_numpy(np.array(f.rgb, np.float32)).permute(2, 0, 1) / 255.0])[0]
    assert len(raw["scores"]) > 0  # a random head still proposes boxes at score_threshold 0
    box = detect(f.rgb)
    h, w = f.rgb.shape[:2]
    assert np.allclose(box, raw["boxes"][raw["scores"].argmax()].detach().numpy(), atol=1e-4)  # the best-scoring box
    assert 0 <= box[0] < box[2] <= w and 0 <= box[1] < box[3] <= h
    assert detection.faster_rcnn(tmp_path / "det.pt", "mobilenet_v3_large_fpn", score_threshold=1.01)(f.rgb) is None

    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    from PIL import Image

    mask = np.asarray(Image.open(sc.mask_path(f.im_id, 0))) > 0
    mask_box = bop.box_from_mask(mask, 1.0)  # a detector that is exactly right
    clf = inference.ActiveClassifier.from_artifacts(paths, detector=lambda rgb: mask_box)
    t_obj = f.R_w2c @ f.object_position() + f.t_w2c
    crop = clf.crop(f.rgb, f.K, t_obj)
    assert np.array_equal(crop, bop.crop_square(f.rgb, bop.square_box(mask_box, clf.crop_scale), clf.size))
    blind = inference.ActiveClassifier.from_artifacts(paths, detector=lambda rgb: None)
    with pytest.raises(detection.NoObjectFound, match="found no object"):
        blind.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position())


def test_grouped_active_classifier_picks_a_group_from_the_evidence_of_every_view(tiny_active):
    import subprocess
    import sys

    from aoc_core.data import bop
    from tests.conftest import ROOT

    runner, out = tiny_active
    overrides = (f"artifacts_dir={runner.artifacts}",)
    runner("classifier", group="bottles")
    unbuilt = (*overrides, "classifier.lr=0.5")  # a group classifier no test builds
    with pytest.raises(FileNotFoundError, match="run `make groups GROUPS=foodboxes,bottles PRESET=tiny` first"):
        groups.grouped_active_classifier(["foodboxes", "bottles"], preset="tiny", overrides=unbuilt)
    from filelock import FileLock

    cmd = [sys.executable, "-m", "aoc.groups", "preset=tiny", *overrides, "progress=false"]
    cmd.append("groups=[foodboxes,bottles]")
    with FileLock(str(runner.lock)):  # the group classifier's own test builds the same artifact
        res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    clf = groups.grouped_active_classifier(["foodboxes", "bottles"], preset="tiny", overrides=overrides, threshold=0.0)
    assert clf.groups == ["foodboxes", "bottles"] and clf.members["bottles"].names == ["lemon", "strawberry"]
    from aoc.serve import metadata_of
    from tests.conftest import make_cfg

    meta = metadata_of(make_cfg(runner.artifacts), clf, clf.groups)
    assert meta["crop_px"] == 32 and meta["classifier_crop_px"] == {"foodboxes": 32, "bottles": 32}
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    frames = [sc.frame(i) for i in sc.im_ids[:2]]
    cands = nbv.Candidates.from_scene(sc)
    views = [clf.group_probs(f.rgb, f.K, f.R_w2c @ f.object_position() + f.t_w2c) for f in frames]
    assert all(p.shape == (2,) and np.isclose(p.sum(), 1.0) for p in views)
    # one crop a view, whatever the groups: the square that frames the largest object of them all
    assert clf.crop_radius == pytest.approx(max(m.radius for m in clf.members.values()))
    f = frames[0]
    box = clf.group_box(f.K, f.R_w2c @ f.object_position() + f.t_w2c)
    assert np.allclose(
        box, bop.sphere_box(f.K, f.R_w2c @ f.object_position() + f.t_w2c, clf.crop_radius, clf.crop_scale)
    )
    from aoc_core.perception import classifier

    crops = np.random.default_rng(0).integers(0, 256, (2, clf.size, clf.size, 3), dtype=np.uint8)
    eager = classifier.predict(clf.group_net, crops)  # the group net as trained, against the frozen copy a step runs
    assert np.allclose(clf._group_posteriors(crops), eager, atol=1e-5) and not np.allclose(eager, 0.5)
    for f in frames:
        d = clf.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands)
    evidence = np.log(views[0]) + np.log(views[1])  # the group of both views together
    assert d.group == clf.groups[int(np.argmax(evidence))]
    assert d.group_confidence == pytest.approx(np.exp(evidence).max() / np.exp(evidence).sum(), rel=1e-5)
    assert d.label in clf.members[d.group].names
    clf.reset()
    d = clf.step(frames[1].rgb, frames[1].K, frames[1].R_w2c, frames[1].t_w2c, frames[1].object_position(), cands)
    assert d.group == clf.groups[int(np.argmax(views[1]))]  # reset forgets the first view
    calls = []
    from PIL import Image

    mask = np.asarray(Image.open(sc.mask_path(frames[0].im_id, 0))) > 0
    mask_box = bop.box_from_mask(mask, 1.0)
    shared = groups.grouped_active_classifier(
        ["foodboxes", "bottles"], preset="tiny", overrides=overrides, detector=lambda rgb: calls.append(1) or mask_box
    )
    d = shared.step(frames[0].rgb, frames[0].K, frames[0].R_w2c, frames[0].t_w2c, frames[0].object_position(), cands)
    assert len(calls) == 1 and d.group in shared.groups  # the group comes from the known position: one detector pass


def test_memory_keeps_the_hypothesis_that_explains_every_view():
    """A symmetric first view: codebook entries 0 and 4 (object turned 180 degrees) look the same.
    The second view, from 90 degrees further round, shows what only entry 0 predicts there."""
    from aoc_core.perception.codebook import Codebook

    Rz = lambda deg: Rotation.from_euler("z", deg, degrees=True).as_matrix()
    R = np.stack([Rz(45 * k) for k in range(8)])
    E = np.eye(8, dtype=np.float32)
    E[4] = E[0]  # the front and the back look alike
    book = Codebook(E, R)
    clf = inference.ActiveClassifier(
        ["a"], None, [book], [None], None, [np.ones((1, 3))], 32, 1.2, top_k=1, memory=True
    )
    clf._views = [(E[0], np.eye(3), np.eye(3))]
    clf._pool = [("a", R[0]), ("a", R[4])]
    first = clf.verified_hypotheses(np.eye(3))
    assert first[0][2] == pytest.approx(1.0)  # either hypothesis explains one view alone
    for hypothesis in ([("a", R[4]), ("a", R[0])], [("a", R[0]), ("a", R[4])]):  # whatever the pool's order
        clf._pool = hypothesis
        clf._views = [(E[0], np.eye(3), np.eye(3)), (E[2], Rz(90), np.eye(3))]  # the camera went 90 deg round
        [(name, R_m2c, score)] = clf.verified_hypotheses(Rz(90))
        assert np.allclose(R_m2c, R[2]) and score == pytest.approx(1.0)  # entry 0's hypothesis, seen from view 2
    assert np.allclose(book.nearest(Rz(44)[None] @ np.eye(3)), [1])  # the entry at 45 deg is the nearest to 44


def test_memory_of_one_view_is_the_view_alone(tiny_active):
    from aoc_core.data import bop

    runner, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    f = sc.frame(sc.im_ids[1])
    plain = inference.ActiveClassifier.from_artifacts(paths).observe(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position())
    mem = inference.ActiveClassifier.from_artifacts(paths, memory=True)
    first = mem.observe(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position())
    assert first["ambiguity"] == pytest.approx(plain["ambiguity"], abs=1e-6)
    for (n1, R1, s1), (n2, R2, s2) in zip(plain["hypotheses"], first["hypotheses"]):
        assert n1 == n2 and np.allclose(R1, R2, atol=1e-5) and s1 == pytest.approx(s2, abs=1e-5)
    g = sc.frame(sc.im_ids[2])
    second = mem.observe(g.rgb, g.K, g.R_w2c, g.t_w2c, g.object_position())
    assert len(mem._pool) == 2 * len(plain["hypotheses"]) and len(second["hypotheses"]) == len(plain["hypotheses"])
    mem.reset()
    assert mem._pool == [] and mem._views == []


def test_codebook_search_is_the_brute_force_answer_near_its_best(tiny_active):
    """The coarse-to-fine search returns, per object, entries best first with their true
    similarities, none beaten by an entry near the coarse pass's best; ``similarity_at`` is the
    similarity to the codebook's nearest entry (:meth:`Codebook.nearest`)."""
    from aoc_core.active.inference import COARSE_STEP, FINE_RADIUS, axis_correction
    from aoc_core.data import artifacts, bop

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    clf = inference.ActiveClassifier.from_artifacts(paths, top_k=2)
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    f = sc.frame(sc.im_ids[0])
    t_obj = f.R_w2c @ f.object_position() + f.t_w2c
    crop = clf.crop(f.rgb, f.K, t_obj)
    z = clf.step_encoder.encode(crop[None])
    hyps = clf.hypotheses(crop, t_obj, z)
    fix = axis_correction(t_obj)
    for j, book in enumerate(clf.codebooks):
        mine = [h for h in hyps if h[0] == clf.names[j]]
        sims = book.embeddings @ z[0]
        best = np.array([int(np.argmin([np.abs(fix.T @ h[1] - R).sum() for R in book.R])) for h in mine])
        assert np.allclose([h[2] for h in mine], sims[best], atol=1e-5) and (np.diff(sims[best]) <= 1e-7).all()
        c = clf.coarse[j][int(np.argmax(sims[clf.coarse[j]]))]  # the coarse pass's best: no entry near it scores higher
        d = book.R[:, 2, :]
        near = d @ d[c] >= np.cos(FINE_RADIUS * np.sqrt(4 * np.pi / len(np.unique(np.round(d, 4), axis=0))))
        assert sims[near].max() <= sims[best[0]] + 1e-6
        R = np.stack([h[1] for h in hyps])
        assert np.allclose(clf.similarity_at(j, R, z[0]), book.embeddings[book.nearest(R)] @ z[0])
        # the coarse entries are held once: the first rows, as written, which the rough pass multiplies in place
        written = artifacts.codebook(paths["codebook"], clf.names[j])
        coarse = np.flatnonzero(written["direction_index"][:] % COARSE_STEP == 0)
        assert np.array_equal(book.embeddings[: len(coarse)], written["embeddings"][:][coarse])
        assert np.array_equal(book.R[: len(coarse)], written["R"][:][coarse])
        assert clf._coarse_rows[j].data_ptr() == clf._rows[j].data_ptr()
    # the compiled copies a step runs: the same embedding and class probabilities
    from aoc_core.perception import classifier, encoders

    enc, (_, net) = encoders.load(paths["encoder"]), classifier.load_model(paths["classifier"])
    assert clf.shared and clf.step_encoder.run is not None and clf.step_encoder.run is not clf.encoder.run
    enc.run = enc.net  # the reference: the trunk as it was trained, not traced
    trunk = enc.trunk_map(crop[None])
    assert np.allclose(enc.query_rows(trunk), z, atol=1e-4)
    assert np.allclose(
        classifier.predict_trunk(net, trunk),
        classifier.predict_trunk(clf.step_net, clf.step_encoder.trunk_map(crop[None])),
        atol=1e-4,
    )
    again = inference.ActiveClassifier(
        clf.names, clf.encoder, clf.codebooks, clf.labels, clf.net, clf.hulls, clf.size, clf.crop_scale
    )
    assert again.shared  # what a classifier was given can build another


def test_hypotheses_command_measures_the_codebooks_on_the_recorded_frames(tiny_active):
    import subprocess
    import sys

    from aoc.hypotheses import measure
    from aoc_core.data import bop
    from tests.conftest import ROOT

    runner, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    root = out["record"].path / "bop"
    res = measure(inference.ActiveClassifier.from_artifacts(paths), root, ks=(1, 2), every=4)
    assert res["views"] == len(res["per_view"]) == sum(len(sc.im_ids[::4]) for sc in bop.scenes(root / "test_active"))
    for d in res[
        "objects"
    ].values():  # the best of more hypotheses is never worse; an axis turns by at most the rotation
        assert (
            d["median_best_of_1_deg"] == d["median_total_deg"]
            and d["median_best_of_2_deg"] <= d["median_best_of_1_deg"]
        )
        assert 0.0 <= d["median_axis_deg"] <= d["median_total_deg"] + 1e-6
        assert 0.5 < d["mean_box_iou"] <= 1.0 and 0.0 <= d["box_iou_below_0.8"] <= 1.0
    v = res["per_view"][-1]
    f = bop.BopScene(bop.scene_folder(root, "test_active", v["scene"])).frame(v["im_id"])
    for k in (1, 2):  # the estimate from k per object is what an ActiveClassifier with top_k=k says of that frame
        obs = inference.ActiveClassifier.from_artifacts(paths, top_k=k).observe(
            f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position()
        )
        assert v["estimated"][k] == pytest.approx(obs["ambiguity"])
    labels = inference.ActiveClassifier.from_artifacts(paths).labels[["strawberry", "blueberry"].index(v["object"])]
    true_view = bop.view_direction(f.gt[0].R_m2c, f.gt[0].t_m2c)
    assert v["true"] == pytest.approx(ambiguity.view_ambiguity(*labels, true_view))
    cmd = [
        sys.executable,
        "-m",
        "aoc.hypotheses",
        "group=foodboxes",
        "preset=tiny",
        f"artifacts_dir={runner.artifacts}",
        "progress=false",
        "hypotheses.ks=[1,2]",
        "hypotheses.every=6",
    ]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "recorded views" in res.stdout and "\nstrawberry |" in res.stdout and "\n2 |" in res.stdout
    assert "crop box IoU" in res.stdout
    res = subprocess.run(cmd + ["classifier.lr=0.5"], cwd=ROOT, capture_output=True, text=True)
    assert res.returncode == 1 and "no complete artifact of ['classifier']" in res.stderr


def test_belief_evidence_classifier_leaves_the_objects_to_the_classifier():
    """evidence=joint: the codebooks' likelihoods weigh the objects too; evidence=classifier: they only
    rank each object's orientations, and an unsure classifier leaves the objects even."""
    from aoc_core.perception.codebook import Codebook

    toy, cands = Toy(), nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)
    R = toy.codebooks[0].R
    toy.codebooks = [
        Codebook(np.ones((len(R), 8), np.float32) / np.sqrt(8), R),
        Codebook(np.zeros((len(R), 8), np.float32), R),
    ]
    view = toy.view(cands, 0, [0.5, 0.5], 0.9) | {
        "z": np.ones(8, np.float32) / np.sqrt(8)
    }  # a's codebook matches, b's does not
    probs = {}
    for evidence in ("joint", "classifier"):
        pol = policy.BeliefPolicy(evidence=evidence)
        pol.reset()
        pol.update(toy, view)
        probs[evidence] = pol.probs_of(toy)
    assert probs["joint"][0] > 0.99
    assert np.allclose(probs["classifier"], [0.5, 0.5])
    pol = policy.BeliefPolicy(evidence="classifier")
    pol.reset()
    pol.update(toy, toy.view(cands, 2, [0.1, 0.9], 0.0) | {"z": view["z"]})  # the label side: a discriminative view
    assert pol.probs_of(toy)[1] == pytest.approx(0.9, abs=1e-6)  # the classifier's word alone
    # evidence=weighted: the codebooks weigh the objects times 1 - the view's ambiguity
    for i, expected in ((0, 0.5), (2, probs["joint"][0])):  # azimuth 0: ambiguous (weight 0); 90: the label (weight 1)
        pol = policy.BeliefPolicy(evidence="weighted")
        pol.reset()
        pol.update(toy, toy.view(cands, i, [0.5, 0.5], 0.9) | {"z": view["z"]})
        assert pol.probs_of(toy)[0] == pytest.approx(expected, abs=1e-6)


def test_belief_plans_under_flattened_orientations_but_keeps_each_objects_share():
    """plan=tempered: each object's orientations to the power 1 / plan_temperature, its share of the
    posterior kept; mixture: half its orientation posterior, half its top_k equally; top_k: every
    object's top_k equally; posterior: the posterior itself (the same as tempered at 1)."""
    toy, cands = Toy(), nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)
    R, dirs = toy.codebooks[0].R, toy.labels[0][0]
    toy.labels = [(dirs, np.full(len(dirs), 0.3))] * 2  # every view: the classifier's word counts 0.7
    view = toy.view(cands, 0, [0.9, 0.1], 0.3) | {"z": toy.codebooks[0].embeddings[0]}  # entry 0 matches
    view["R_c2w"], view["R_w2c"] = np.eye(3), np.eye(3)
    view["hypotheses"] = [(n, R[i], 0.9) for n in ("a", "b") for i in (0, 5)]  # per object: entry 0, entry 5
    weights = {}
    for plan, t in (("posterior", 4.0), ("tempered", 1.0), ("tempered", 4.0), ("mixture", 4.0), ("top_k", 4.0)):
        pol = policy.BeliefPolicy(plan=plan, plan_temperature=t, trusted_below=1.0)
        pol.reset()
        pol.update(toy, view)
        weights[plan, t] = pol.planning_weights(toy)
    post = weights["posterior", 4.0]
    mass = np.array([post[:2].sum(), post[2:].sum()])
    assert mass[0] > 0.75 and post[0] / post[1] == pytest.approx(np.exp(1 / toy.temperature), rel=1e-6)
    np.testing.assert_allclose(weights["tempered", 1.0], post, rtol=1e-9)
    tempered = weights["tempered", 4.0]
    np.testing.assert_allclose([tempered[:2].sum(), tempered[2:].sum()], mass, rtol=1e-9)
    assert tempered[0] / tempered[1] == pytest.approx(np.exp(1 / toy.temperature / 4.0), rel=1e-6)
    mixture = weights["mixture", 4.0]
    np.testing.assert_allclose(mixture[:2], mass[0] * 0.5 * (post[:2] / mass[0] + 0.5), rtol=1e-9)
    np.testing.assert_allclose(weights["top_k", 4.0], 0.25)  # top_k 3 >= 2 hypotheses per object
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="plan_temperature"):
            policy.make("belief", plan="tempered", plan_temperature=bad)


def test_belief_trusts_the_classifier_only_on_views_like_its_training_views():
    """A view's classifier posteriors count times 1 - its ambiguity, and not at all past
    ``trusted_below`` (the classifier's training threshold): there its answer is a guess."""
    toy, cands = Toy(), nbv.sphere_candidates([0, 0, 0], 0.5, [0.0], 8)
    dirs = toy.labels[0][0]
    toy.labels = [(dirs, np.where(dirs[:, 1] > 0.9, 0.0, 0.7))] * 2  # every side but the label: ambiguity 0.7
    probs = {}
    for trusted in (0.5, 1.0):
        pol = policy.BeliefPolicy(trusted_below=trusted)
        pol.reset()
        pol.update(toy, toy.view(cands, 0, [0.1, 0.9], 0.7))  # azimuth 0: ambiguity 0.7
        probs[trusted] = pol.probs_of(toy)
    assert np.allclose(probs[0.5], [0.5, 0.5])  # past the threshold: the codebooks' (even) word alone
    assert probs[1.0][1] / probs[1.0][0] == pytest.approx(9.0**0.3, rel=1e-6)  # weighted by 1 - 0.7
    pol.update(toy, toy.view(cands, 2, [0.1, 0.9], 0.0))  # the label side: fully trusted
    assert pol.probs_of(toy)[1] / pol.probs_of(toy)[0] == pytest.approx(9.0**1.3, rel=1e-6)


def test_calibration_is_zero_when_confidence_is_accuracy_and_grows_when_overconfident():
    # 10 trials at confidence 0.8, 8 right: calibrated; the same answers at 0.99: off by 0.19
    right = [True] * 8 + [False] * 2
    assert policy.calibration([0.8] * 10, right)["ece"] == pytest.approx(0.0, abs=1e-12)
    over = policy.calibration([0.99] * 10, right)
    assert over["ece"] == pytest.approx(0.19)
    assert over["nll"] > policy.calibration([0.8] * 10, right)["nll"]
    assert np.isnan(policy.calibration([], [])["ece"])


def test_the_evaluation_gives_the_same_figures_for_one_and_two_workers(tiny_active, tmp_path):
    """The evaluation's scenes and trials run in any number of processes: the figures, the trial
    log and the offline log of two workers are those of one, to the bit."""
    import shutil

    shared, out = tiny_active
    art = tmp_path / "artifacts"
    shutil.copytree(shared.artifacts / "foodboxes", art / "foodboxes")
    two = {o.stage: o for o in Runner(art)("active", force="active", workers=2)}["active"]
    assert two.status == "ran" and two.key == out["active"].key
    two = two.path
    for name in ("metrics.json", "trials.csv", "offline.csv"):
        assert (two / name).read_bytes() == (out["active"].path / name).read_bytes(), name


def test_a_compact_codebook_keeps_the_similarities_its_basis_spans():
    """Rows that span few directions lose nothing in that many; a query is projected on the basis
    first; fewer dimensions than the rows span lose what the dropped ones held, no more."""
    from aoc_core.perception.codebook import Codebook
    from aoc_core.perception.compact import CompactCodebook, compact, nbytes, principal_basis, project

    rng = np.random.default_rng(0)
    span = np.linalg.qr(rng.standard_normal((64, 6)))[0]  # 6 orthonormal directions in 64 values
    weights = rng.standard_normal((2, 40, 6)) * np.array([8, 4, 2, 1, 0.5, 0.1])
    R = Rotation.random(40, random_state=1).as_matrix()
    books = [Codebook((w @ span.T).astype(np.float32), R) for w in weights]
    z = rng.standard_normal((5, 64)).astype(np.float32)
    small = compact(books, 6)
    assert all(isinstance(b, CompactCodebook) and b.embeddings.shape == (40, 6) for b in small)
    for full, c in zip(books, small):
        assert np.allclose(project(small, z) @ c.embeddings.T, z @ full.embeddings.T, atol=1e-4)
        assert (c.topk(z, 3)[2] == full.topk(z, 3)[2]).all()  # the same entries, from the encoder's rows
    P = principal_basis(books, 6)
    assert np.allclose(P.T @ P, np.eye(6), atol=1e-5) and (P[np.abs(P).argmax(0), range(6)] > 0).all()
    assert np.allclose(P, principal_basis(books[::-1], 6), atol=1e-4)  # the same axes, whatever the order of the rows
    two = compact(books, 2)  # the two strongest directions: the rest of the rows' energy is lost
    lost = [np.abs(project(two, z) @ c.embeddings.T - z @ b.embeddings.T).max() for b, c in zip(books, two)]
    residual = [np.linalg.norm(b.embeddings - c.embeddings @ P[:, :2].T, axis=1).max() for b, c in zip(books, two)]
    assert all(0 < e <= r * np.linalg.norm(z, axis=1).max() for e, r in zip(lost, residual))
    assert compact(books, None) is books and compact(books, 64) is books
    for half in (compact(books, None, "float16"), compact(books, 6, "float16")):  # half the bytes again
        assert all(c.embeddings.dtype == np.float16 for c in half)
        for b, c in zip(books, half):
            sims = project(half, z) @ c.embeddings.T
            assert sims.dtype == np.float32 and np.allclose(sims, z @ b.embeddings.T, atol=2e-2 * np.abs(sims).max())
    for quarter in (compact(books, None, "int8"), compact(books, 6, "int8")):  # a quarter of the bytes
        for b, c in zip(books, quarter):
            assert c.embeddings.dtype == np.int8 and nbytes(c) == c.embeddings.nbytes + 4 * len(c.R)
            rows = b.embeddings if c.projection is None else b.embeddings @ c.projection
            step = np.abs(rows).max(1) / 127  # each value is off by at most half its row's step
            assert np.abs(c.embeddings * c.scale[:, None] - rows).max(1).max() <= 0.5001 * step.max()
            sims = project(quarter, z) @ (c.embeddings * c.scale[:, None]).T
            err = np.abs(sims - project(quarter, z) @ rows.T)
            assert (err <= 0.5001 * step * np.abs(project(quarter, z)).sum(1, keepdims=True)).all()
            assert (c.topk(z, 1)[2] == b.topk(z, 1)[2]).all()
    with pytest.raises(ValueError, match="float32, float16, int8"):
        compact(books, 6, "int4")
    with pytest.raises(ValueError, match="between 1 and"):
        compact(books, 65)
    with pytest.raises(ValueError, match="compact already"):
        compact(small, 3)


def test_file_rows_read_back_the_rows_as_written_and_leave_no_file():
    """The rows a shortlist is scored with live in a nameless file: any rows, in any order, come back
    as written; a bad index is refused; the folder holds nothing, during or after."""
    from aoc_core.perception.compact import FileRows

    rows = np.random.default_rng(0).standard_normal((300, 64)).astype(np.float32)
    with tempfile.TemporaryDirectory() as folder:
        held = FileRows(rows, folder)
        assert not os.listdir(folder)  # unlinked at once: gone however the process ends
        idx = np.array([299, 0, 7, 7, 150])
        assert held[idx].dtype == np.float32 and (held[idx] == rows[idx]).all()
        assert held[np.array([], int)].shape == (0, 64) and len(held) == 300
        with pytest.raises(IndexError, match="of 300"):
            held[np.array([300])]
        del held
        assert not os.listdir(folder)


def test_a_full_disk_while_the_rows_are_written_is_one_clear_error():
    """A disk that takes no more (a file-size limit, as a full disk answers) while the rows are put
    in their file: one error that says what and where, what to do, and no file left behind."""
    code = textwrap.dedent(
        """
        import resource, signal, sys
        import numpy as np
        from aoc_core.perception.compact import FileRows
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))
        try:
            FileRows(np.zeros((1000, 2048), np.float32), sys.argv[1])
        except OSError as e:
            print(e)
            sys.exit(3)
        """
    )
    with tempfile.TemporaryDirectory() as folder:
        run = subprocess.run([sys.executable, "-c", code, folder], capture_output=True, text=True, timeout=120)
        assert run.returncode == 3, run.stderr
        assert "could not keep the codebook's rows (8 MB)" in run.stdout and folder in run.stdout
        assert "File too large" in run.stdout and "codebook_refine=0" in run.stdout
        assert not os.listdir(folder)


def test_int8_rows_whose_shortlist_the_rows_as_written_score_step_as_the_rows_as_written(tiny_active):
    """int8 rows (a quarter of the bytes in memory) only shortlist; the rows as written, read from
    their file, rank the shortlist and score every hypothesis: the same decisions, hypotheses and
    confidences as the rows as written. Without the shortlist scored again (codebook_refine=0) the
    similarities are the rounded rows' own."""
    from aoc_core.data import bop

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    full = inference.ActiveClassifier.from_artifacts(paths, policy="belief")
    quarter = inference.ActiveClassifier.from_artifacts(paths, policy="belief", codebook_dtype="int8")
    rounded = inference.ActiveClassifier.from_artifacts(
        paths, policy="belief", codebook_dtype="int8", codebook_refine=0
    )
    assert (full.refine, quarter.refine, rounded.refine) == (0, inference.REFINE, 0)
    assert quarter.codebooks[0].embeddings.nbytes * 4 == full.codebooks[0].embeddings.nbytes
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    cands = nbv.Candidates.from_scene(sc)
    moved = 0
    for clf in (full, quarter, rounded):
        clf.reset()
    for i in sc.im_ids[:6]:
        f = sc.frame(i)
        a, b, c = (k.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands) for k in (full, quarter, rounded))
        assert (a.kind, a.label, a.next_index, a.confidence) == (b.kind, b.label, b.next_index, b.confidence)
        assert a.ambiguity == b.ambiguity and (a.probs == b.probs).all()
        assert [(h[0], h[2]) for h in a.hypotheses] == [(h[0], h[2]) for h in b.hypotheses]
        assert all(np.array_equal(g[1], h[1]) for g, h in zip(a.hypotheses, b.hypotheses))
        moved += sum(abs(g[2] - h[2]) > 0 for g, h in zip(a.hypotheses, c.hypotheses))
    assert moved > 0  # the rounded rows' own similarities are not the rows' as written
    with pytest.raises(ValueError, match="codebook_refine"):
        inference.ActiveClassifier.from_artifacts(paths, codebook_dtype="int8", codebook_refine=-1)


def test_hypotheses_spread_apart_keep_the_best_and_lie_that_far_from_each_other(tiny_active):
    """``spread_deg``: each object's first hypothesis is the best one, as without it; the others are
    the best entries at least that far (rotation) from those before, from a fine pass that also
    searched around them."""
    from aoc_core.data import bop

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    near = inference.ActiveClassifier.from_artifacts(paths, policy="belief")
    apart = inference.ActiveClassifier.from_artifacts(paths, policy="belief", spread_deg=60.0)
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    spread_seen = 0
    for i in sc.im_ids[:4]:
        f = sc.frame(i)
        t_obj = f.R_w2c @ f.object_position() + f.t_w2c
        crop = near.crop(f.rgb, f.K, t_obj)
        a, b = near.hypotheses(crop, t_obj), apart.hypotheses(crop, t_obj)
        for n in near.names:
            ha, hb = [h for h in a if h[0] == n], [h for h in b if h[0] == n]
            assert hb[0][2] >= ha[0][2] - 1e-6  # the best, or a better one found around the other seeds
            angles = [geometry.rotation_angle_deg(x[1], y[1]) for k, x in enumerate(hb) for y in hb[k + 1 :]]
            assert all(d >= 60.0 - 1e-3 for d in angles)
            spread_seen += max(angles, default=0) > max(
                (geometry.rotation_angle_deg(x[1], y[1]) for k, x in enumerate(ha) for y in ha[k + 1 :]), default=0
            )
    assert spread_seen > 0  # without it, the hypotheses lie closer together
    with pytest.raises(ValueError, match="spread_deg"):
        inference.ActiveClassifier.from_artifacts(paths, spread_deg=200.0)


def test_the_box_after_the_fine_pass_lies_nearer_the_training_crop(tiny_active):
    """``box_pass``: the final crop's box is the hull's under the first crop's best hypothesis, of
    the coarse pass alone or after the fine pass. On the recorded frames the fine pass's box is
    nearer the training crop's (the hull's box under the true pose), and the crop is that box."""
    from aoc_core.data import artifacts, bop
    from aoc_core.perception.validation import box_iou

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    clfs = {m: inference.ActiveClassifier.from_artifacts(paths, box_pass=m) for m in ("coarse", "fine")}
    assert inference.ActiveClassifier.from_artifacts(paths).box_pass == "coarse"
    root = artifacts.bop_root(out["record"].path)
    name = {o["obj_id"]: o["name"] for o in artifacts.objects(root)}
    near, c = {m: [] for m in clfs}, clfs["fine"]
    for sc in bop.scenes(root / "test_active"):
        for i in sc.im_ids:
            f = sc.frame(i)
            a = f.gt[0]
            truth = bop.box_from_pose(f.K, a.R_m2c, a.t_m2c, c.hulls[c.names.index(name[a.obj_id])], c.crop_scale)
            for m, clf in clfs.items():
                crop = clf.crop(f.rgb, f.K, a.t_m2c)
                assert np.array_equal(crop, bop.crop_square(f.rgb, clf.last_box, clf.size))
                near[m].append(box_iou(clf.last_box, truth))
    assert np.mean(near["fine"]) > np.mean(near["coarse"])
    assert min(near["fine"]) > 0.5
    with pytest.raises(ValueError, match="box_pass"):
        inference.ActiveClassifier.from_artifacts(paths, box_pass="exact")


def test_a_compact_codebook_that_spans_the_rows_steps_as_the_full_one(tiny_active):
    """With as many dimensions as the group's codebooks have rows, the compact rows hold every
    similarity: the same decisions, hypotheses and ambiguities, in fewer bytes."""
    from aoc_core.data import bop

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    full = inference.ActiveClassifier.from_artifacts(paths, policy="belief")
    rows, width = sum(len(b.R) for b in full.codebooks), full.codebooks[0].embeddings.shape[1]
    assert rows < width  # the tiny codebooks: fewer rows than values a row
    small = inference.ActiveClassifier.from_artifacts(paths, policy="belief", codebook_dims=rows)
    assert small.codebooks[0].embeddings.nbytes * width == full.codebooks[0].embeddings.nbytes * rows
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    cands = nbv.Candidates.from_scene(sc)
    for clf in (full, small):
        clf.reset()
    for i in sc.im_ids[:4]:
        f = sc.frame(i)
        a, b = (c.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands) for c in (full, small))
        assert (a.kind, a.label, a.next_index) == (b.kind, b.label, b.next_index)
        assert a.ambiguity == pytest.approx(b.ambiguity, abs=1e-4)
        assert np.allclose([h[2] for h in a.hypotheses], [h[2] for h in b.hypotheses], atol=1e-4)
        assert np.allclose(a.expected_gain, b.expected_gain, atol=1e-3) if a.expected_gain is not None else True
    half = inference.ActiveClassifier.from_artifacts(
        paths, policy="belief", codebook_dims=rows, codebook_dtype="float16"
    )
    assert half.codebooks[0].embeddings.nbytes * 2 == small.codebooks[0].embeddings.nbytes
    full.reset()
    for i in sc.im_ids[:4]:  # float16 rows: the searches in float16, the similarities still float32
        f = sc.frame(i)
        a, b = (c.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands) for c in (full, half))
        assert (a.kind, a.label) == (b.kind, b.label) and a.ambiguity == pytest.approx(b.ambiguity, abs=0.02)
        assert np.allclose(sorted(h[2] for h in a.hypotheses), sorted(h[2] for h in b.hypotheses), atol=2e-3)
    quarter = inference.ActiveClassifier.from_artifacts(paths, policy="belief", codebook_dtype="int8")
    assert quarter.codebooks[0].embeddings.nbytes * 4 == full.codebooks[0].embeddings.nbytes
    full.reset()
    for i in sc.im_ids[:4]:  # int8 rows times their scales: the similarities float32, to a step of 1/127
        f = sc.frame(i)
        a, b = (c.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands) for c in (full, quarter))
        assert (a.kind, a.label) == (b.kind, b.label) and a.ambiguity == pytest.approx(b.ambiguity, abs=0.02)
        assert np.allclose(sorted(h[2] for h in a.hypotheses), sorted(h[2] for h in b.hypotheses), atol=5e-3)
    fewer = inference.ActiveClassifier.from_artifacts(paths, policy="belief", codebook_dims=8)
    f = sc.frame(sc.im_ids[0])
    assert fewer.step(f.rgb, f.K, f.R_w2c, f.t_w2c, f.object_position(), cands).kind in ("classify", "move")
    with pytest.raises(ValueError, match="codebook_dims"):
        inference.ActiveClassifier.from_artifacts(paths, codebook_dims=0)


def test_steps_taken_together_decide_as_each_alone_and_a_bad_one_fails_alone(tiny_active):
    """step_together (what the server does with robots that wait together): one pass of the networks
    for all, each step's decision that of its classifier stepping alone, to the bit; a step with a
    bad pose gets its own error, and a repeated view its last answer."""
    from aoc_core.data import bop

    _, out = tiny_active
    paths = {k: out[k].path for k in ("cleanup", "render", "encoder", "codebook", "rank", "classifier")}
    base = inference.ActiveClassifier.from_artifacts(paths, policy="belief")
    sc = bop.scenes(out["record"].path / "bop" / "test_active")[0]
    cands = nbv.Candidates.from_scene(sc)
    frames = [sc.frame(i) for i in sc.im_ids[:6]]

    def args(f, R=None):
        return (f.rgb, f.K, f.R_w2c if R is None else R, f.t_w2c, f.object_position(), cands, None, None)

    alone, together = [base.fork() for _ in range(3)], [base.fork() for _ in range(3)]
    passes = []
    trunk = base.step_encoder.trunk_map
    base.step_encoder.trunk_map = lambda crops: passes.append(len(crops)) or trunk(crops)
    for rnd in range(2):  # two views of each robot's object: the second decides on both
        got = inference.step_together([(c, args(frames[3 * rnd + k])) for k, c in enumerate(together)])
        for k, c in enumerate(alone):
            want = c.step(*args(frames[3 * rnd + k])[:6])
            d = got[k]
            assert (d.kind, d.label, d.next_index) == (want.kind, want.label, want.next_index)
            np.testing.assert_array_equal(d.probs, want.probs)
            assert d.ambiguity == want.ambiguity and d.expected_gain.tolist() == want.expected_gain.tolist()
            assert [(n, R.tolist(), s) for n, R, s in d.hypotheses] == [
                (n, R.tolist(), s) for n, R, s in want.hypotheses
            ]
    assert passes[:2] == [3, 3]  # three robots' first crops in one pass, then their final crops in one
    bad = frames[0].R_w2c.copy()
    bad[0, 0] = np.nan
    fresh = base.fork()
    got = inference.step_together(
        [(fresh, args(frames[1], bad)), (together[0], args(frames[3])), (together[1], args(frames[0]))]
    )
    assert isinstance(got[0], ValueError) and "R_w2c" in str(got[0])
    assert got[1].repeated and got[1].label == together[0]._last.label  # frames[3] was its last view
    assert not isinstance(got[2], Exception) and not got[2].repeated
    with pytest.raises(ValueError, match="one step per classifier"):
        inference.step_together([(fresh, args(frames[0])), (fresh, args(frames[1]))])
