"""MonoPair losses (paper sections 3.2-3.5): focal loss on the heatmap, L1 on 2D size and
offset and dimensions, MultiBin on orientation, and the uncertainty-aware L1
(eq. 5-6: sqrt(2)/sigma * |y - y~| + log sigma) on depth, 3D offset and pair distance."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

VARIANTS = ("baseline", "sigma", "monopair")  # the paper's ablation rows (Table 2)


@dataclass(frozen=True)
class LossWeights:
    heatmap: float = 1.0
    box_size: float = 0.1
    offset_2d: float = 1.0
    depth: float = 1.0
    offset_3d: float = 1.0
    dimensions: float = 1.0
    orientation: float = 1.0
    pair: float = 1.0


def focal_loss(
    logits: torch.Tensor, target: torch.Tensor, ignore: torch.Tensor | None = None
) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (alpha=2, beta=4)."""
    pred = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg_weight = (1 - target).pow(4) * (1 - pos)
    if ignore is not None:
        neg_weight = neg_weight * (1 - ignore[:, None])
    pos_loss = torch.log(pred) * (1 - pred).pow(2) * pos
    neg_loss = torch.log(1 - pred) * pred.pow(2) * neg_weight
    return -(pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1)


def gather(feature: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(B, C, H, W) maps at flat indices (B, K) -> (B, K, C)."""
    B, C = feature.shape[:2]
    flat = feature.float().reshape(B, C, -1)
    return flat.gather(2, index[:, None, :].expand(B, C, index.shape[1])).transpose(1, 2)


def masked_l1(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask[..., None]
    return (torch.abs(pred - target) * m).sum() / (m.sum() * pred.shape[-1]).clamp(min=1)


def uncertainty_l1(
    pred: torch.Tensor, target: torch.Tensor, log_sigma: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Eq. 6: sqrt(2)/sigma * |y - y~| + log sigma, averaged over masked entries."""
    m = mask[..., None]
    per = math.sqrt(2.0) * torch.exp(-log_sigma) * torch.abs(pred - target) + log_sigma
    return (per * m).sum() / (m.sum() * pred.shape[-1]).clamp(min=1)


def multibin_loss(
    rot: torch.Tensor, bins: torch.Tensor, res: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """MultiBin: cross-entropy per bin, L1 on (sin, cos) of the residual for bins in use."""
    m = mask.reshape(-1) > 0
    rot, bins, res = rot.reshape(-1, 8)[m], bins.reshape(-1, 2)[m], res.reshape(-1, 2)[m]
    if rot.shape[0] == 0:
        return rot.sum() * 0.0
    loss = F.cross_entropy(rot[:, 0:2], bins[:, 0]) + F.cross_entropy(rot[:, 4:6], bins[:, 1])
    for b, (s, c) in enumerate(((2, 3), (6, 7))):
        on = bins[:, b] > 0
        if on.any():
            loss = (
                loss
                + F.l1_loss(rot[on, s], torch.sin(res[on, b]))
                + F.l1_loss(rot[on, c], torch.cos(res[on, b]))
            )
    return loss


def monopair_loss(
    raw: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    variant: str = "monopair",
    w: LossWeights = LossWeights(),
) -> dict[str, torch.Tensor]:
    """All loss terms (and their weighted ``total``) for raw network outputs and targets."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
    idx, mask, mask3 = batch["index"], batch["mask"], batch["mask_3d"]
    terms = {"heatmap": focal_loss(raw["heatmap"], batch["heatmap"], batch.get("heatmap_ignore"))}
    terms["box_size"] = masked_l1(gather(raw["box_size"], idx), batch["box_size"], mask)
    terms["offset_2d"] = masked_l1(gather(raw["offset_2d"], idx), batch["offset_2d"], mask)
    depth = torch.exp(-gather(raw["depth"], idx))  # z = 1/sigmoid(x) - 1 = exp(-x)
    off3d = gather(raw["offset_3d"], idx)
    if variant == "baseline":
        terms["depth"] = masked_l1(depth, batch["depth"], mask3)
        terms["offset_3d"] = masked_l1(off3d, batch["offset_3d"], mask3)
    else:
        terms["depth"] = uncertainty_l1(
            depth, batch["depth"], gather(raw["sigma_depth"], idx), mask3
        )
        terms["offset_3d"] = uncertainty_l1(
            off3d, batch["offset_3d"], gather(raw["sigma_offset_3d"], idx), mask3
        )
    terms["dimensions"] = masked_l1(gather(raw["dimensions"], idx), batch["dimensions"], mask3)
    terms["orientation"] = multibin_loss(
        gather(raw["orientation"], idx), batch["rot_bin"], batch["rot_res"], mask3
    )
    if variant == "monopair":
        pidx, pmask = batch["pair_index"], batch["pair_mask"]
        terms["pair"] = uncertainty_l1(
            gather(raw["pair_distance"], pidx),
            batch["pair_distance"],
            gather(raw["sigma_pair"], pidx),
            pmask,
        )
    weights = {k: getattr(w, k) for k in terms}
    terms["total"] = sum(weights[k] * v for k, v in terms.items())  # type: ignore[assignment]
    return terms
