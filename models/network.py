"""The MonoPair network (torch): a backbone to a stride-4, 64-channel feature map and one
head per branch of the layout (paper section 4.1). Train-time only; serving uses ONNX.

Backbones:
- ``dla34``: the paper's modified DLA-34 with DLA-up (IDA-up), plain 3x3 convolutions where
  CenterNet uses deformable ones so it exports to plain ONNX; heads 3x3x256 + 1x1.
- ``lite``: a CPU-first ResNet-style encoder with a top-down FPN to stride 4 (see the model
  card for the measurements behind its widths).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from .layout import Layout

HEATMAP_PRIOR = -2.19  # CenterNet's heatmap bias: sigmoid(-2.19) = 0.1
MEAN_DIMS = (1.53, 1.63, 3.88)  # Car mean (h, w, l) in metres: the dims bias
DEPTH_PRIOR = -math.log(20.0)  # depth = exp(-x): 20 m


@dataclass(frozen=True)
class NetworkConfig:
    backbone: str = "lite"  # "lite" | "dla34"
    widths: tuple[int, ...] = (24, 48, 96, 160)  # lite: stride 4, 8, 16, 32
    blocks: tuple[int, ...] = (1, 2, 2, 2)
    feature_channels: int = 64
    head_channels: int = 64

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict) -> NetworkConfig:
        raw = dict(raw)
        for key in ("widths", "blocks"):
            raw[key] = tuple(raw[key])
        return cls(**raw)


def conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(cin, cout, 3, stride)
        self.conv2 = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout))
        self.skip = (
            nn.Identity()
            if stride == 1 and cin == cout
            else nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.conv2(self.conv1(x)) + self.skip(x), inplace=True)


class LiteBackbone(nn.Module):
    """ResNet-style encoder (strides 4-32) and a top-down FPN back to stride 4."""

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        w = cfg.widths
        self.stem = nn.Sequential(
            conv_bn_relu(3, w[0] // 2 * 1, 3, 2), conv_bn_relu(w[0] // 2, w[0], 3, 2)
        )
        stages, cin = [], w[0]
        for i, (cout, n) in enumerate(zip(w, cfg.blocks, strict=True)):
            layers = [BasicBlock(cin, cout, 1 if i == 0 else 2)]
            layers += [BasicBlock(cout, cout) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            cin = cout
        self.stages = nn.ModuleList(stages)
        c = cfg.feature_channels
        self.lateral = nn.ModuleList(nn.Conv2d(ch, c, 1) for ch in w)
        self.smooth = nn.ModuleList(conv_bn_relu(c, c) for _ in w[:-1])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        feats = []
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        y = self.lateral[-1](feats[-1])
        for level in range(len(feats) - 2, -1, -1):
            y = F.interpolate(y, size=feats[level].shape[-2:], mode="nearest") + self.lateral[
                level
            ](feats[level])
            y = self.smooth[level](y)
        return y


# --- DLA-34 (Yu et al.) with DLA-up, as in CenterNet, deformable convs replaced ------------


class _Root(nn.Module):
    def __init__(self, cin: int, cout: int, residual: bool) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.residual = residual

    def forward(self, *xs: torch.Tensor) -> torch.Tensor:
        y = self.conv(torch.cat(xs, 1))
        return F.relu(y + xs[0] if self.residual else y, inplace=True)


class _Tree(nn.Module):
    def __init__(
        self, levels: int, cin: int, cout: int, stride: int, level_root: bool, root_dim: int = 0
    ) -> None:
        super().__init__()
        root_dim = root_dim or 2 * cout
        if level_root:
            root_dim += cin
        if levels == 1:
            self.tree1: nn.Module = BasicBlock(cin, cout, stride)
            self.tree2: nn.Module = BasicBlock(cout, cout, 1)
            self.root: nn.Module | None = _Root(root_dim, cout, residual=False)
        else:
            self.tree1 = _Tree(levels - 1, cin, cout, stride, False, 0)
            self.tree2 = _Tree(levels - 1, cout, cout, 1, False, root_dim + cout)
            self.root = None
        self.level_root, self.levels = level_root, levels
        self.downsample = nn.MaxPool2d(stride, stride) if stride > 1 else nn.Identity()
        self.project = (
            nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
            if cin != cout
            else nn.Identity()
        )

    def forward(self, x: torch.Tensor, children: list[torch.Tensor] | None = None) -> torch.Tensor:
        children = [] if children is None else children
        bottom = self.downsample(x)
        if self.level_root:
            children.append(bottom)
        x1 = self.tree1(x)
        if self.levels == 1:
            x2 = self.tree2(x1)
            assert self.root is not None
            return self.root(x2, x1, *children)
        children.append(x1)
        return self.tree2(x1, children=children)


class DLA34Backbone(nn.Module):
    """DLA-34 encoder + DLA-up/IDA-up decoder to a stride-4 feature map."""

    channels = (16, 32, 64, 128, 256, 512)

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        c = self.channels
        self.base = conv_bn_relu(3, c[0], 7, 1)
        self.level0 = conv_bn_relu(c[0], c[0], 3, 1)
        self.level1 = conv_bn_relu(c[0], c[1], 3, 2)
        self.level2 = _Tree(1, c[1], c[2], 2, level_root=False)
        self.level3 = _Tree(2, c[2], c[3], 2, level_root=True)
        self.level4 = _Tree(2, c[3], c[4], 2, level_root=True)
        self.level5 = _Tree(1, c[4], c[5], 2, level_root=True)
        # DLA-up over levels 2..5 (strides 4..32), then IDA-up to stride 4.
        self.up_proj = nn.ModuleList(
            conv_bn_relu(c[i], c[2 + 0] if i == 2 else c[i - 1], 3) for i in range(3, 6)
        )
        self.up_node = nn.ModuleList(conv_bn_relu(c[i - 1], c[i - 1], 3) for i in range(3, 6))
        self.out = conv_bn_relu(c[2], cfg.feature_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.level1(self.level0(self.base(x)))
        feats = [self.level2(x)]
        feats.append(self.level3(feats[-1]))
        feats.append(self.level4(feats[-1]))
        feats.append(self.level5(feats[-1]))
        y = feats[-1]
        for k in range(len(feats) - 1, 0, -1):  # aggregate deep -> shallow (IDA)
            up = F.interpolate(
                self.up_proj[k - 1](y),
                size=feats[k - 1].shape[-2:],
                mode="bilinear",
                align_corners=False,
            )
            y = self.up_node[k - 1](up + feats[k - 1])
        return self.out(y)


def _head(cin: int, mid: int, cout: int, bias: float) -> nn.Sequential:
    last = nn.Conv2d(mid, cout, 1)
    nn.init.constant_(last.bias, bias)
    if bias != HEATMAP_PRIOR:
        nn.init.normal_(last.weight, std=1e-3)
    return nn.Sequential(nn.Conv2d(cin, mid, 3, padding=1), nn.ReLU(inplace=True), last)


class MonoPairNet(nn.Module):
    """Backbone + one head per layout branch; ``forward`` returns raw (pre-activation) maps."""

    def __init__(self, layout: Layout, cfg: NetworkConfig = NetworkConfig()) -> None:
        super().__init__()
        self.layout, self.cfg = layout, cfg
        backbones = {"lite": LiteBackbone, "dla34": DLA34Backbone}
        if cfg.backbone not in backbones:
            raise ValueError(f"unknown backbone {cfg.backbone!r}; choose from {sorted(backbones)}")
        self.backbone = backbones[cfg.backbone](cfg)
        heads = {}
        for branch in layout.branches:
            bias = {"heatmap": HEATMAP_PRIOR, "depth": DEPTH_PRIOR}.get(branch.name, 0.0)
            heads[branch.name] = _head(
                cfg.feature_channels, cfg.head_channels, branch.channels, bias
            )
        nn.init.constant_(heads["dimensions"][-1].bias, 0.0)
        with torch.no_grad():
            heads["dimensions"][-1].bias.copy_(torch.tensor(MEAN_DIMS))
        self.heads = nn.ModuleDict(heads)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        feature = self.backbone(image)
        return {name: head(feature) for name, head in self.heads.items()}


def normalize(images: torch.Tensor, layout: Layout) -> torch.Tensor:
    """uint8 (or 0-255 float) RGB NCHW -> the normalised float input the backbone expects."""
    mean = torch.tensor(layout.mean, device=images.device).view(1, 3, 1, 1) * 255.0
    std = torch.tensor(layout.std, device=images.device).view(1, 3, 1, 1) * 255.0
    return (images.float() - mean) / std


def activate(raw: dict[str, torch.Tensor], layout: Layout) -> dict[str, torch.Tensor]:
    """Apply each branch's activation (as the exported graph does)."""
    out = {}
    for branch in layout.branches:
        x = raw[branch.name]
        if branch.activation == "sigmoid":
            x = torch.sigmoid(x)
        elif branch.activation == "inverse_sigmoid_depth":
            x = 1.0 / torch.sigmoid(x) - 1.0  # paper: z = 1/sigmoid(x) - 1 (= exp(-x))
        elif branch.activation == "exp":
            x = torch.exp(x)
        out[branch.name] = x
    return out
