"""Every encoder through the one interface: identical crops score 1, the augmentations it claims
to ignore change little and never the nearest object, a codebook finds its own entries, and
missing or wrong weights are a clear error."""

import json

import numpy as np
import pytest
import torch

from aoc_core.perception import aae, classifier_training, encoders, training
from aoc_core.perception.codebook import Codebook
from aoc_core.sim import geometry, objects, render
from tests.helpers import colour_box


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    """Two boxes alike but for the front face, at 40 rotations, 64 px, with masks."""
    folder = tmp_path_factory.mktemp("boxes")
    a = colour_box(tex_px=64)
    b = colour_box(tex_px=64)
    layout = objects._box_layout((0.2, 0.12, 0.16), 64)
    x0, y0, w, h = layout["front"]
    b.texture[y0 : y0 + h, x0 : x0 + w] = (255, 255, 255)  # B's front is white, A's red
    out = {}
    for name, mesh in (("a", a), ("b", b)):
        path = objects.write_obj(mesh, folder / name)
        R = geometry.look_at_rotation(geometry.fibonacci_directions(40))
        out[name] = render.render_range(path, None, render.RenderSettings(size=64), R)
    return out


@pytest.fixture(scope="module", params=["mobilenet", "aae"])
def encoder(request, tmp_path_factory):
    if request.param == "mobilenet":
        return encoders.FeatureMapEncoder(encoders.resolve_mobilenet_weights(None))
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("aae") / "aae.pt"
    aae.save_weights(training.AAEModule(64, [8, 16, 16, 32], 16), path)  # untrained: the interface only
    return encoders.AAEEncoder(path, 64, [8, 16, 16, 32], 16)


def test_identical_crops_score_one(views, encoder):
    v = views["a"]
    q, t = encoder.encode(v["rgb"]), encoder.encode(v["rgb"], v["mask"])
    np.testing.assert_allclose(np.sum(q * t, axis=1), 1.0, atol=1e-5)
    assert q.shape == t.shape == (len(v["rgb"]), encoder.dim) and q.dtype == np.float32


def test_the_feature_encoder_runs_its_trunk_frozen_as_the_same_function(views):
    """encode runs the trunk traced and frozen (batch norms folded): the rows of the untraced
    trunk to float rounding, for a batch of any size, the same bits on every call."""
    enc = encoders.FeatureMapEncoder(encoders.resolve_mobilenet_weights(None))
    v = views["a"]
    assert enc.run is None
    frozen = enc.encode(v["rgb"][:5], v["mask"][:5])
    assert isinstance(enc.run, torch.jit.ScriptModule)
    assert np.array_equal(enc.encode(v["rgb"][:5], v["mask"][:5]), frozen)
    one = enc.encode(v["rgb"][:1], v["mask"][:1])
    enc.run = enc.net  # the untraced trunk
    eager = enc.encode(v["rgb"][:5], v["mask"][:5])
    assert np.abs(frozen - eager).max() < 1e-6 and np.abs(one - eager[:1]).max() < 1e-6


def test_the_feature_encoder_gives_the_same_bits_for_any_batch_and_pass(views, monkeypatch):
    """The trunk runs ``encoders.PASS`` crops at a time because small passes are faster; a crop's
    row must not depend on its neighbours in the batch, or the codebook would depend on it."""
    enc = encoders.FeatureMapEncoder(encoders.resolve_mobilenet_weights(None))
    v = views["a"]
    assert len(v["rgb"]) > 2 * encoders.PASS
    rows = enc.encode(v["rgb"], v["mask"])
    trunk = enc.trunk_map(v["rgb"]).numpy()
    for pass_ in (1, 3, len(v["rgb"])):
        monkeypatch.setattr(encoders, "PASS", pass_)
        for batch in (1, 7, 128):
            assert np.array_equal(enc.encode(v["rgb"], v["mask"], batch=batch), rows), (pass_, batch)
        assert np.array_equal(enc.trunk_map(v["rgb"]).numpy(), trunk)


@pytest.mark.slow
def test_the_feature_encoder_ignores_background_and_light_but_sees_the_front(views):
    enc = encoders.FeatureMapEncoder(encoders.resolve_mobilenet_weights(None))
    a, b = views["a"], views["b"]
    rng = np.random.default_rng(0)
    photo = rng.integers(0, 255, (len(a["rgb"]), 64, 64, 3), dtype=np.uint8)
    shown = a["rgb"].astype(np.float32) * 0.7 + 20  # darker, other brightness
    query = np.where(a["mask"][..., None], shown, photo).clip(0, 255).astype(np.uint8)  # on a busy background
    ta, tb = enc.encode(a["rgb"], a["mask"]), enc.encode(b["rgb"], b["mask"])
    q = enc.encode(query)
    front = a["rgb"][..., 0].astype(int) - a["rgb"][..., 2] > 100  # red pixels: the front face is in view
    sees_front = (front & a["mask"]).sum((1, 2)) / a["mask"].sum((1, 2)) > 0.2
    assert sees_front.sum() >= 5 and (~sees_front).sum() >= 5
    sim_a, sim_b = np.sum(q * ta, 1), np.sum(q * tb, 1)
    assert np.all(sim_a[sees_front] > sim_b[sees_front])  # the augmented view stays closer to its own object
    assert np.all(sim_a > 0.6)
    same = np.sum(enc.encode(a["rgb"]) * tb, 1)  # A and B at the same pose, clean
    assert same[~sees_front].mean() - same[sees_front].mean() > 0.05  # views of the front tell them apart


def test_codebook_top1_of_its_own_entry_is_itself(views, encoder):
    v = views["a"]
    R = geometry.look_at_rotation(geometry.fibonacci_directions(40))
    book = Codebook(encoder.encode(v["rgb"], v["mask"]), R)
    _, sims, idx = book.topk(encoder.encode(v["rgb"]), k=2)
    assert np.array_equal(idx[:, 0], np.arange(len(R)))
    assert np.all(sims[:, 0] >= sims[:, 1])


def test_missing_or_wrong_weights_are_a_clear_error(tmp_path):
    with pytest.raises(encoders.EncoderError, match="encoder.weights: .* not found"):
        encoders.resolve_mobilenet_weights(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a state dict")
    with pytest.raises(encoders.EncoderError, match="not a readable torch state dict"):
        encoders.FeatureMapEncoder(bad)
    torch.save({"w": torch.zeros(3)}, tmp_path / "small.pt")
    with pytest.raises(encoders.EncoderError, match="does not hold MobileNetV2 features"):
        encoders.FeatureMapEncoder(tmp_path / "small.pt")
    (tmp_path / "enc").mkdir()
    (tmp_path / "enc" / "encoder.json").write_text(json.dumps({"kind": "sift"}))
    with pytest.raises(encoders.EncoderError, match="unknown encoder kind 'sift'"):
        encoders.load(tmp_path / "enc")


def test_encoder_stage_refuses_a_missing_weights_file(runner, tmp_path):
    from aoc_core.runner.pipeline import StageFailed

    with pytest.raises((StageFailed, encoders.EncoderError), match="encoder.weights: .* not found"):
        runner("encoder", f"encoder.weights={tmp_path / 'missing.pt'}")


@pytest.mark.slow
def test_the_mobilenet_classifier_learns_on_the_encoders_frozen_trunk_and_shares_its_pass(views, tmp_path):
    """classifier.arch=mobilenet: the frozen trunk is the encoder's own (one pass per view serves
    both); training moves the head only; the shared pass gives the classifier's own posteriors."""
    from aoc_core.perception import classifier

    enc = encoders.FeatureMapEncoder(encoders.resolve_mobilenet_weights(None))
    rgb = np.concatenate([views["a"]["rgb"], views["b"]["rgb"]])
    mask = np.concatenate([views["a"]["mask"], views["b"]["mask"]])
    labels = np.repeat([0, 1], len(views["a"]["rgb"]))
    torch.manual_seed(0)
    mobilenet = {"frozen": 7, "input_px": 128}
    module = classifier_training.ClassifierModule(2, lr=3e-3, size=64, arch="mobilenet", mobilenet=mobilenet)
    trunk0 = {k: v.clone() for k, v in module.model.trunk.state_dict().items()}
    head0 = {k: v.clone() for k, v in module.model.head.state_dict().items()}
    data = classifier.LabelledViews(rgb[:, None], mask[:, None], labels)
    classifier_training.train_classifier(
        module, data, tmp_path / "work", tmp_path, 40, 16, 0, 10**6, {"accelerator": "cpu"}, progress=False
    )
    assert all(torch.equal(trunk0[k], v) for k, v in module.model.trunk.state_dict().items())  # frozen, statistics too
    assert any(not torch.equal(head0[k], v) for k, v in module.model.head.state_dict().items())  # the head learned
    classifier.save(module, tmp_path, ["a", "b"], 64)
    names, net = classifier.load_model(tmp_path)
    assert names == ["a", "b"] and classifier.shares_trunk(net, enc)
    own = classifier.predict(net, rgb)
    shows = np.abs(views["a"]["rgb"].astype(int) - views["b"]["rgb"]).max(-1).mean((1, 2)) > 5  # the front in sight
    assert shows.sum() >= 8 and (own.argmax(1) == labels)[np.tile(shows, 2)].mean() >= 0.9
    shared = classifier.predict_trunk(net, enc.trunk_map(rgb))
    assert np.abs(shared - own).max() < 1e-3
    assert np.array_equal(enc.query_rows(enc.trunk_map(rgb[:3])), enc.encode(rgb[:3]))
    assert not classifier.shares_trunk(classifier.build("mobilenet", 2, frozen=6), enc)  # another trunk: not shared
