"""The AAE: loss, shapes, real Lightning training, weights and resuming."""

import numpy as np
import pytest
import torch

from aoc_core.data import store
from aoc_core.perception import aae, training


def test_bootstrapped_loss_takes_the_largest_errors_of_each_image():
    target = torch.zeros(2, 3, 4, 4)
    out = torch.zeros(2, 3, 4, 4)
    out[0, :, 0, :] = 1.0  # image 0: 4 pixels with error 3 (summed over channels)
    out[1, 0, 1, 1] = 0.1  # image 1: one pixel with error 0.01
    # ratio 4 -> top 4 of 16 pixels per image: image 0 -> 3, image 1 -> (0.01 + 0 + 0 + 0) / 4
    loss = aae.bootstrapped_l2(out, target, ratio=4, per_image=True)
    assert loss.item() == pytest.approx((3.0 + 0.01 / 4) / 2)
    # over the whole batch the top 8 of 32 errors: the 4 threes, the 0.01 and three zeros
    batch = aae.bootstrapped_l2(out, target, ratio=4, per_image=False)
    assert batch.item() == pytest.approx((4 * 3.0 + 0.01) / 8)
    assert aae.bootstrapped_l2(out, target, ratio=1).item() == pytest.approx((12 / 16 + 0.01 / 16) / 2)


def test_autoencoder_shapes():
    m = training.AAEModule(32, [8, 16, 16, 32], 12)
    x = torch.rand(3, 3, 32, 32)
    assert m.encoder(x).shape == (3, 12)
    y = m(x)
    assert y.shape == x.shape and y.min() >= 0 and y.max() <= 1


def _data(n=16, size=32, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 255, (n, 1, size, size, 3), dtype=np.uint8)
    mask = np.zeros((n, 1, size, size), bool)
    mask[:, :, 8:24, 8:24] = True
    return aae.ViewPairs(rgb, mask, rgb[:, 0])


AUG = {
    "shift": 0.05,
    "scale": [1.0, 1.2],
    "brightness": 0.3,
    "contrast": 0.4,
    "saturation": 0.3,
    "hue": 0.03,
    "blur_sigma": 1.2,
    "noise_std": 0.03,
    "invert_p": 0.0,
    "erase_area": [0.05, 0.15],
    "erase_count": 3,
}


def test_augmentation_changes_inputs_and_keeps_the_object():
    bg = np.zeros((4, 32, 32, 3), np.uint8)
    aug = aae.Augment(bg, AUG | {"shift": 0.0, "scale": [1.0, 1.0], "erase_count": 0, "noise_std": 0.0})
    rgb = torch.ones(8, 3, 32, 32)
    mask = torch.zeros(8, 32, 32, dtype=torch.bool)
    mask[:, 8:24, 8:24] = True
    torch.manual_seed(0)
    x = aug(rgb, mask)
    assert x.shape == rgb.shape
    # the black background replaced the white render outside the mask (colour jitter may lift it)
    assert x[:, :, :4, :4].mean() < 0.4 and x[:, :, 12:20, 12:20].mean() > 0.6
    assert len({tuple(x[i, :, 16, 16].tolist()) for i in range(8)}) > 1  # re-drawn per sample


def test_real_training_writes_weights_and_resumes(tmp_path):
    data = _data()

    def module():
        torch.manual_seed(0)
        return training.AAEModule(32, [8, 16, 16, 32], 12, augment=AUG, backgrounds=np.zeros((2, 32, 32, 3), np.uint8))

    first = training.train_aae(
        module(),
        data,
        tmp_path / "work",
        tmp_path / "out",
        max_steps=4,
        batch_size=4,
        seed=0,
        checkpoint_every=2,
        trainer_kwargs={"accelerator": "cpu"},
        progress=False,
    )
    assert first["steps"] == 4 and first["resumed_from_step"] == 0 and np.isfinite(first["final_loss"])
    assert (tmp_path / "work" / "checkpoints" / "last.ckpt").is_file()
    assert list((tmp_path / "out" / "logs").rglob("metrics.csv"))
    # a later run with more steps finds the checkpoint and carries on from step 4
    m = module()
    second = training.train_aae(
        m,
        data,
        tmp_path / "work",
        tmp_path / "out2",
        max_steps=6,
        batch_size=4,
        seed=0,
        checkpoint_every=2,
        trainer_kwargs={"accelerator": "cpu"},
        progress=False,
    )
    assert second["resumed_from_step"] == 4 and second["steps"] == 6
    assert sum(second["steps_at_threads"].values()) == 2  # the steps this fit ran, on however many threads
    aae.save_weights(m, tmp_path / "aae.pt")
    state = torch.load(tmp_path / "aae.pt", weights_only=True)
    assert all(k.startswith(("encoder.", "decoder.")) for k in state)
    enc = aae.load_encoder(tmp_path / "aae.pt", 32, [8, 16, 16, 32], 12)
    z = aae.encode(enc, data.targets[:5])
    assert z.shape == (5, 12)
    np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(z, aae.encode(m.encoder, data.targets[:5]), rtol=1e-5, atol=1e-6)


def test_ddp_training_on_two_cpu_processes(runner):
    """Lightning's trainer settings come from config: DDP over 2 CPU processes (gloo) trains the
    same stage and writes the same kind of artifact."""
    out = runner(
        "encoder", "encoder=aae", "trainer.accelerator=cpu", "trainer.devices=2", "trainer.strategy=ddp_spawn"
    )[-1]
    manifest = store.read_manifest(out.path)
    assert out.status == "ran"
    logged = [l.split(",") for l in (out.path / "logs" / "version_0" / "metrics.csv").read_text().splitlines()[1:]]
    assert max(int(row[1]) for row in logged) == 3  # rank 0 logged the 4 steps
    assert manifest["trainer"]["devices"] == 2 and manifest["trainer"]["strategy"] == "ddp_spawn"
    trained = torch.load(out.path / "aae.pt", weights_only=True)
    torch.manual_seed(0)  # the stage's initial weights (seed 0, tiny sizes)
    init = training.AAEModule(32, [8, 16, 16, 32], 16).state_dict()
    assert not torch.equal(trained["encoder.fc.weight"], init["encoder.fc.weight"])  # the workers' training came back
    assert (
        runner("encoder", "encoder=aae", dry_run=True)[-1].key == out.key
    )  # where and how it trains is not part of the key
