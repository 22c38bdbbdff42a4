"""Several groups at once: the group classifier (``make groups``) tells which group the object
belongs to, and that group's :class:`~aoc_core.active.inference.ActiveClassifier` does the rest."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aoc_core.active import nbv
from aoc_core.active.inference import ActiveClassifier, Decision, picture_digest
from aoc_core.data import artifacts, bop
from aoc_core.perception import classifier


class GroupedActiveClassifier:
    """Several groups: the group classifier (``make groups``) decides which group the object
    belongs to, from the evidence of every view since :meth:`reset` (the sum of its log
    posteriors); that group's ActiveClassifier then classifies or asks to move. :meth:`step`
    takes the same arguments.

    The group net sees one crop a view, however many groups: the square around the object's
    position that frames the largest object of all the groups (``crop``: its ``radius_m`` and
    ``crop_scale``, as the group net was trained; :mod:`aoc_core.perception.groups`)."""

    def __init__(self, group_net, members: dict[str, ActiveClassifier], crop: dict):
        self.group_net, self.members, self.groups = group_net, members, list(members)
        self.crop_radius, self.crop_scale = float(crop["radius_m"]), float(crop["crop_scale"])
        self.size = {m.size for m in members.values()}.pop()
        self._group_run = None  # group_net frozen by TorchScript on oneDNN, on the first view
        self.reset()

    @classmethod
    def from_artifacts(cls, group_classifier: Path, members: dict[str, ActiveClassifier]) -> GroupedActiveClassifier:
        names, net = classifier.load_model(group_classifier)
        if sorted(names) != sorted(members):
            raise ValueError(f"the group classifier in {group_classifier} tells {names} apart, not {sorted(members)}")
        return cls(net, {n: members[n] for n in names}, artifacts.model_info(group_classifier)["crop"])

    def fork(self) -> GroupedActiveClassifier:
        """A state of its own over the same networks and tables (see :meth:`ActiveClassifier.fork`)."""
        import copy

        other = copy.copy(self)
        other.members = {g: m.fork() for g, m in self.members.items()}
        other.reset()
        return other

    def reset(self) -> None:
        self._log_evidence = np.zeros(len(self.groups))
        self._seen: set[bytes] = set()  # the pictures whose group evidence is counted
        for m in self.members.values():
            m.reset()

    def group_box(self, K: np.ndarray, t_obj_cam: np.ndarray) -> np.ndarray:
        """The group net's crop of a view: the square of the largest bounding sphere at the object's position."""
        return bop.sphere_box(K, t_obj_cam, self.crop_radius, self.crop_scale)

    def group_probs(self, rgb: np.ndarray, K: np.ndarray, t_obj_cam: np.ndarray) -> np.ndarray:
        """Group posteriors of one view, from its one crop (:meth:`group_box`)."""
        crop = bop.crop_square(rgb, self.group_box(K, t_obj_cam), self.size)
        return self._group_posteriors(crop[None])[0]

    def _group_posteriors(self, crops: np.ndarray) -> np.ndarray:
        """:func:`~aoc_core.perception.classifier.predict` of the group net, through a copy frozen
        by TorchScript with its convolutions on oneDNN: the same function up to float rounding
        (about 1e-6 on the probabilities), half the time of the network as trained on one core."""
        import torch

        from aoc_core.perception import encoders

        with next(iter(self.members.values()))._threads():  # the members' threads
            if self._group_run is None:
                example = classifier.to_input(torch.zeros(len(crops), 3, self.size, self.size))
                self._group_run = encoders.freeze(self.group_net, example, onednn=True)
            return classifier.predict(self._group_run, crops)

    def step(
        self,
        rgb: np.ndarray,
        K: np.ndarray,
        R_w2c: np.ndarray,
        t_w2c: np.ndarray,
        object_position: np.ndarray,
        candidates: nbv.Candidates | None = None,
    ) -> Decision:
        digest = picture_digest(rgb)
        if digest not in self._seen:  # the same picture again is no new evidence of the group either
            self._seen.add(digest)
            p = self.group_probs(rgb, K, R_w2c @ object_position + t_w2c)
            self._log_evidence += np.log(np.clip(p, 1e-6, 1.0))
        q = np.exp(self._log_evidence - self._log_evidence.max())
        k = int(np.argmax(q))
        d = self.members[self.groups[k]].step(rgb, K, R_w2c, t_w2c, object_position, candidates)
        d.group, d.group_confidence = self.groups[k], float(q[k] / q.sum())
        return d
