"""The evaluation's counting on synthetic observations (no pipeline): three poses around one
object, the middle one shows the difference and its classifier answer is right, the two others are
ambiguous and wrong. What every policy reaches is known in advance."""

import numpy as np
import pytest

from aoc_core.active import evaluation, inference, nbv, policy

CENTRES = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0]])  # the camera centres; the object at the origin
AMB = np.array([0.9, 0.1, 0.9])  # the true ambiguity of each pose's view
PROBS = np.array([[0.4, 0.6], [0.9, 0.1], [0.3, 0.7]])  # the classifier's answer at each pose; the truth is 0


class Observed:
    """The classifier's decision half (``decide``, as a robot's step runs it) over views whose
    observations are given: pictures ``(1, 1, 3)`` whose value is the pose index."""

    names = ["a", "b"]
    labels = [(CENTRES, AMB), (CENTRES, AMB)]  # both objects' label views: ambiguous but for the middle pose
    memory = False
    tables = policy.Tables(names, labels, rows=[], R9=[], top_k=1, temperature=0.02)
    decide = inference.ActiveClassifier.decide

    def __init__(self, pol):
        self.policy = pol

    def reset(self):
        self.policy.reset()

    def observe(self, rgb, K, R_w2c, t_w2c, position, depth=None):
        return view(int(rgb[0, 0, 0]))


def view(i: int) -> dict:
    return {
        "probs": PROBS[i],
        "ambiguity": float(AMB[i]),
        "hypotheses": [("a", np.eye(3), 1.0)],
        "R_c2w": np.eye(3),
        "centre": CENTRES[i],
        "crop": np.zeros((4, 4, 3), np.uint8),
    }


def candidates() -> nbv.Candidates:
    return nbv.Candidates(np.tile(np.eye(3), (3, 1, 1)), -CENTRES, np.zeros(3), np.zeros(3))


def recorded() -> evaluation.Recorded:
    return evaluation.Recorded(1, [10, 11, 12], 0, [view(i) for i in range(3)], AMB, candidates(), np.zeros(3))


@pytest.fixture
def pols():
    return {"paper": policy.make("paper", threshold=0.5, max_moves=2)}


def test_offline_counts_every_start_and_budget(pols):
    clf = Observed(pols["paper"])
    out, rows = evaluation.offline(clf, pols, [recorded()], 0.5, [0.5, 0.95], 2, 2, seed=0)
    p = out["policies"]["paper"]
    assert out["starts"] == 3 and out["starts_reachable"] == 2  # from the middle pose no other view shows it
    assert p["nbv"] == pytest.approx([1 / 3, 1, 1])  # the ambiguous starts move to the middle pose
    assert p["best_view"] == pytest.approx([1 / 3, 1, 1])
    assert p["nbv_reachable"] == pytest.approx([0, 1, 1])  # the two starts that can find it find it
    assert p["random"][0] == pytest.approx(1 / 3) and p["random"][2] == 1.0  # a second random move finds it
    assert 1 / 3 <= p["random"][1] < 1  # a first random move finds it about half the time
    assert out["nbv"][1] == pytest.approx([1 / 3] * 3)  # a stop threshold of 0.95 never moves
    assert [r["path_im_ids"] for r in rows] == ["10 11", "11", "12 11"]
    assert [r["predicted"] for r in rows] == ["a", "a", "a"]


def test_online_trials_follow_the_capture_callback(pols):
    clf = Observed(pols["paper"])
    shots = []

    def capture(i, masks):
        shots.append(i)
        return {"rgb": np.full((1, 1, 3), i, np.uint8)}

    trials = [
        evaluation.Trial(k, 0, 0.0, start, candidates(), AMB, np.zeros(3), np.eye(3), k, capture, lambda: None)
        for k, start in enumerate([0, 1, 2, 0])
    ]
    out, rows, shown = evaluation.online(clf, pols, trials, "paper", 0.5, 2, detected=False)
    assert out["n_trials"] == 4 and out["online_accuracy"] == 1.0
    assert out["online_nomove_accuracy"] == 0.25  # only the trial that starts in the middle is right at once
    assert out["online_mean_moves"] == pytest.approx(3 / 4)
    assert out["online_reachable_unambiguous"] == 1.0
    assert out["policies"]["paper"]["accuracy_vs_moves"] == pytest.approx([0.25, 1, 1])
    assert {r["policy"] for r in rows} == {"paper", "random", "best"} and len(rows) == 12
    # the truly best next view: the pose of least true ambiguity first, with the chosen stop rule
    assert [r["path"] for r in rows if r["policy"] == "best"] == ["0 1", "1", "2 1", "0 1"]
    assert out["online_best_accuracy"] == 1.0
    assert len(shown) == 3  # the three trials that moved
    assert set(shots) == {0, 1, 2}  # every picture came from the callback
