"""Domain-adversarial training (DANN, Ganin & Lempitsky 2015) against unlabelled real frames.

A small patch discriminator tells, at each cell of the stride-4 feature map the heads read,
whether the frame was rendered or real; its gradient reaches the network reversed, so the
network learns features the discriminator cannot tell apart. Training only: the
discriminator is not part of the exported model. Real frames go through the network with its
BatchNorms in inference mode (their running statistics, as served), so the real batch neither
moves those statistics nor is normalised by its own (``adapt-bn``'s re-estimate lost AP).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import nn

from .dataset import Augment, photometric_jitter


class _ReverseGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, coefficient: float) -> torch.Tensor:
        ctx.coefficient = coefficient
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor, None]:
        return -ctx.coefficient * grad, None


def reverse_gradient(x: torch.Tensor, coefficient: float = 1.0) -> torch.Tensor:
    """Identity forward; the gradient times ``-coefficient`` backward."""
    return _ReverseGradient.apply(x, coefficient)


class DomainDiscriminator(nn.Module):
    """Rendered-vs-real logits per stride-16 patch of a (N, C, H, W) stride-4 feature map."""

    def __init__(self, channels: int, width: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, width, 3, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(width, width, 3, 2, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(width, 1, 1),
        )

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.net(feature)


def ramp(progress: float) -> float:
    """DANN's schedule of the reversed gradient's strength: 0 at the start, -> 1 (2/(1+e^-10p) - 1)."""
    return 2.0 / (1.0 + np.exp(-10.0 * progress)) - 1.0


def domain_loss(
    discriminator: DomainDiscriminator,
    rendered: torch.Tensor,
    real: torch.Tensor,
    coefficient: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Binary cross-entropy of the discriminator (fp32, outside any autocast's dtype) on both
    feature maps (rendered 0, real 1), through a gradient reversal of ``coefficient``; and its
    accuracy (a float tensor)."""
    logits = [discriminator(reverse_gradient(f.float(), coefficient)) for f in (rendered, real)]
    targets = [torch.zeros_like(logits[0]), torch.ones_like(logits[1])]
    bce = F.binary_cross_entropy_with_logits
    loss = 0.5 * (bce(logits[0], targets[0]) + bce(logits[1], targets[1]))
    with torch.no_grad():
        right = torch.cat([(logits[0] < 0).flatten(), (logits[1] > 0).flatten()])
    return loss, right.float().mean()


@contextmanager
def batchnorm_frozen(net: nn.Module) -> Iterator[None]:
    """Every BatchNorm of ``net`` in inference mode inside the block, as it was after."""
    norms = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    modes = [m.training for m in norms]
    for m in norms:
        m.eval()
    try:
        yield
    finally:
        for m, mode in zip(norms, modes, strict=True):
            m.train(mode)


def real_batch(
    real: NDArray[np.uint8], count: int, rng: np.random.Generator, augment: Augment
) -> torch.Tensor:
    """``count`` random real frames as a uint8 NCHW tensor, flipped and photometrically
    jittered with the probabilities the rendered frames get."""
    images = []
    for i in rng.integers(len(real), size=count):
        image = real[int(i)]
        if rng.random() < augment.photometric:
            image = photometric_jitter(image, rng)
        if rng.random() < augment.flip:
            image = image[:, ::-1]
        images.append(np.ascontiguousarray(image.transpose(2, 0, 1)))
    return torch.from_numpy(np.stack(images))
