"""Where the object is in the image, for the crop of :class:`aoc_core.active.inference.ActiveClassifier`.

A detector is any callable ``rgb (H, W, 3) uint8 -> box (x0, y0, x1, y1) in pixels, or None``
(nothing found). Without one, the ActiveClassifier crops from the object's known position. With
:func:`faster_rcnn`, torchvision's Faster R-CNN finds it, with weights a user trained on their
own objects (read from a file path; nothing is downloaded).

    detect = faster_rcnn("my_detector.pt", score_threshold=0.6)
    clf = aoc.app.active_classifier("foodboxes", detector=detect)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

Detector = Callable[[np.ndarray], "np.ndarray | None"]

ARCHS = {"resnet50_fpn": "fasterrcnn_resnet50_fpn", "mobilenet_v3_large_fpn": "fasterrcnn_mobilenet_v3_large_fpn"}
_HEAD = "roi_heads.box_predictor.cls_score.weight"


class NoObjectFound(LookupError):
    """The detector found nothing to crop in the image."""


def faster_rcnn(
    weights: str | Path, arch: str = "resnet50_fpn", score_threshold: float = 0.5, labels: Sequence[int] | None = None
) -> Detector:
    """A detector from a torchvision Faster R-CNN state dict at ``weights`` (its number of classes
    is read from the file). It returns the box of the highest-scoring detection at or above
    ``score_threshold`` whose label is in ``labels`` (any label when None), or None."""
    import torch
    import torchvision

    path = Path(weights).expanduser()
    if arch not in ARCHS:
        raise ValueError(f"unknown detector arch {arch!r}; use one of {sorted(ARCHS)}")
    if not path.is_file():
        raise FileNotFoundError(f"detector weights not found: {path}")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and _HEAD not in state:
        state = state["state_dict"]
    if not isinstance(state, dict) or _HEAD not in state:
        raise ValueError(f"{path} is not a torchvision Faster R-CNN state dict (it has no {_HEAD!r})")
    model = getattr(torchvision.models.detection, ARCHS[arch])(
        weights=None, weights_backbone=None, num_classes=int(state[_HEAD].shape[0])
    )
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"{path} does not fit torchvision's {ARCHS[arch]}: {str(e).splitlines()[0]}") from None
    model.eval()
    wanted = None if labels is None else torch.as_tensor(list(labels))

    def detect(rgb: np.ndarray) -> np.ndarray | None:
        x = torch.from_numpy(np.array(rgb, np.float32)).permute(2, 0, 1) / 255.0
        with torch.no_grad():
            out = model([x])[0]
        keep = out["scores"] >= score_threshold
        if wanted is not None:
            keep &= torch.isin(out["labels"], wanted)
        if not bool(keep.any()):
            return None
        best = int(torch.argmax(torch.where(keep, out["scores"], torch.tensor(-1.0))))
        return out["boxes"][best].numpy().astype(np.float64)

    detect.model = model  # for users who want the raw detections
    return detect
