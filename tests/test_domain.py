"""Domain-adversarial training (models.domain): the reversed gradient, BatchNorm left alone by
the real frames, and a training run that logs, checkpoints and resumes its discriminator."""

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.dataset import Augment  # noqa: E402
from models.domain import (  # noqa: E402
    DomainDiscriminator,
    batchnorm_frozen,
    domain_loss,
    ramp,
    real_batch,
    reverse_gradient,
)


def test_reverse_gradient_is_identity_forward_and_minus_c_times_the_gradient_back():
    x = torch.randn(3, 4, requires_grad=True)
    y = reverse_gradient(x, 0.3)
    assert torch.equal(y, x)
    (y * torch.arange(4.0)).sum().backward()
    assert torch.allclose(x.grad, -0.3 * torch.arange(4.0).expand(3, 4))


def test_the_network_gets_the_discriminators_gradient_reversed():
    """What the discriminator learns to tell apart, the features are pushed to hide: their
    gradient is the plain loss's gradient times -coefficient, the discriminator's is unchanged."""
    torch.manual_seed(0)
    disc = DomainDiscriminator(8)
    rendered = torch.randn(2, 8, 16, 32, requires_grad=True)
    real = torch.randn(2, 8, 16, 32, requires_grad=True)
    loss, accuracy = domain_loss(disc, rendered, real, 0.5)
    loss.backward()
    reversed_grads = [rendered.grad.clone(), real.grad.clone()]
    disc_grads = [p.grad.clone() for p in disc.parameters()]
    assert 0.0 <= float(accuracy) <= 1.0
    rendered.grad = real.grad = None
    disc.zero_grad()
    plain = [disc(f) for f in (rendered, real)]
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    plain_loss = (
        bce(plain[0], torch.zeros_like(plain[0])) + bce(plain[1], torch.ones_like(plain[1]))
    ) / 2
    assert torch.allclose(plain_loss, loss)
    plain_loss.backward()
    assert torch.allclose(reversed_grads[0], -0.5 * rendered.grad, atol=1e-9)
    assert torch.allclose(reversed_grads[1], -0.5 * real.grad, atol=1e-9)
    for got, want in zip(disc_grads, (p.grad for p in disc.parameters()), strict=True):
        assert torch.allclose(got, want)


def test_a_discriminator_that_separates_the_domains_scores_full_accuracy():
    disc = DomainDiscriminator(1)
    with torch.no_grad():
        for p in disc.parameters():
            p.zero_()
        disc.net[0].weight[:, 0, 1, 1] = 1.0  # passes the feature's sign through every layer
        disc.net[2].weight[:, :, 1, 1] = torch.eye(64)
        disc.net[4].weight[0, :, 0, 0] = 1.0
    rendered, real = -torch.ones(1, 1, 8, 8), torch.ones(1, 1, 8, 8)
    _, accuracy = domain_loss(disc, rendered, real, 1.0)
    assert float(accuracy) == 1.0
    _, accuracy = domain_loss(disc, real, rendered, 1.0)
    assert float(accuracy) == 0.0


def test_ramp_goes_from_zero_to_one():
    assert ramp(0.0) == 0.0
    assert 0.7 < ramp(0.2) < 0.8
    assert ramp(1.0) == pytest.approx(1.0, abs=1e-4)


def test_real_frames_leave_batchnorm_statistics_and_modes_alone():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4)).train()
    frozen = torch.nn.BatchNorm2d(4).eval()
    net.append(frozen)
    before = {k: v.clone() for k, v in net.state_dict().items()}
    with batchnorm_frozen(net):
        net(torch.randn(2, 3, 8, 8) * 5 + 3)
    for key, value in net.state_dict().items():
        assert torch.equal(value, before[key]), key
    assert net[1].training and not frozen.training  # each as it was
    net(torch.randn(2, 3, 8, 8) * 5 + 3)  # outside the block a batch moves them
    assert not torch.equal(net[1].running_mean, before["1.running_mean"])


def test_real_batch_flips_and_jitters_as_asked():
    real = np.random.default_rng(0).integers(0, 255, (3, 6, 10, 3), dtype=np.uint8)
    plain = real_batch(real, 5, np.random.default_rng(1), Augment(flip=0.0, photometric=0.0))
    assert plain.shape == (5, 3, 6, 10) and plain.dtype == torch.uint8
    frames = {bytes(f.numpy().transpose(1, 2, 0).tobytes()) for f in plain}
    assert frames <= {bytes(r.tobytes()) for r in real}
    flipped = real_batch(real, 5, np.random.default_rng(1), Augment(flip=1.0, photometric=0.0))
    assert torch.equal(flipped, plain.flip(-1))


@pytest.fixture(scope="module")
def domain_run(tmp_path_factory):
    """The smoke config on a few procedural frames, against two 'real' frames."""
    from monopair.cli import main

    root = tmp_path_factory.mktemp("domain")
    data, real = root / "data", root / "real"
    synth = ["synth", str(data), "--frames", "8", "--seed", "5", "--workers", "1"]
    assert main([*synth, "--val-fraction", "0.25"]) == 0
    real.mkdir()
    rng = np.random.default_rng(2)
    for i in range(2):
        image = rng.integers(0, 255, (120, 400, 3), dtype=np.uint8)
        assert cv2.imwrite(str(real / f"{i:06d}.jpg"), image)
    config = json.loads(Path("configs/smoke.json").read_text())
    config |= {"real_frames": str(real), "domain_adversarial": 0.1, "domain_frames": 2}
    (root / "c.json").write_text(json.dumps(config))
    run = root / "run"
    args = ["train", "--config", str(root / "c.json"), "--data", str(data), "--out", str(run)]
    assert main([*args, "--epochs", "2"]) == 0
    return root, args


def test_domain_training_logs_its_loss_and_checkpoints_its_discriminator(domain_run):
    root, _ = domain_run
    rows = list(csv.DictReader((root / "run" / "log.csv").open()))
    assert rows and all(0.0 < float(r["domain"]) < 5.0 for r in rows)
    assert all(0.0 <= float(r["domain_accuracy"]) <= 1.0 for r in rows)
    state = torch.load(root / "run" / "last.pt", map_location="cpu", weights_only=False)
    assert set(state["discriminator"]) == set(DomainDiscriminator(16).state_dict())
    assert not any(key.startswith("discriminator") for key in state["model"])  # not exported


def test_domain_training_resumes_with_its_discriminator(domain_run):
    from models.train import save_weights_only
    from monopair.cli import main

    root, args = domain_run
    before = torch.load(root / "run" / "last.pt", map_location="cpu", weights_only=False)
    assert main([*args, "--epochs", "3", "--resume"]) == 0
    after = torch.load(root / "run" / "last.pt", map_location="cpu", weights_only=False)
    assert after["epoch"] == before["epoch"] + 1
    changed = [
        not torch.equal(after["discriminator"][k], v) for k, v in before["discriminator"].items()
    ]
    assert any(changed)  # trained on, from the saved state
    save_weights_only(root / "run" / "last.pt", root / "weights.pt")
    light = torch.load(root / "weights.pt", map_location="cpu", weights_only=False)
    assert "discriminator" not in light and "optimizer" not in light


def test_resume_across_a_domain_adversarial_change_is_a_clear_error(domain_run, tmp_path, capsys):
    """A checkpoint resumes only under the config it was trained with, domain or not."""
    from monopair.cli import main

    root, args = domain_run
    run = tmp_path / "run"
    shutil.copytree(root / "run", run)
    config = json.loads((root / "c.json").read_text()) | {"domain_adversarial": 0.0}
    (tmp_path / "plain.json").write_text(json.dumps(config))
    plain = [*args[:2], str(tmp_path / "plain.json"), *args[3:-1], str(run)]
    before = (run / "last.pt").read_bytes()
    assert main([*plain, "--epochs", "4", "--resume"]) == 2
    assert "trained with domain_adversarial" in capsys.readouterr().err
    assert (run / "last.pt").read_bytes() == before  # nothing overwritten


def test_domain_training_without_real_frames_is_refused(tmp_path):
    from models.train import TrainConfig, train

    cfg = TrainConfig.from_file("configs/smoke.json")
    cfg.domain_adversarial = 0.1
    with pytest.raises(ValueError, match="real_frames"):
        train(cfg, tmp_path / "none", tmp_path / "run", progress=False)
