"""``monopair adapt-bn CKPT --real DIR --out CKPT``: re-estimate BatchNorm statistics on
unlabelled real frames (AdaBN, Li et al. 2016), weights untouched.

Every BatchNorm layer's running mean and variance are reset and recomputed as the plain
average over the real frames (letterboxed like training frames), so the features the heads
see on real photographs are normalised as rendered ones were in training. Whether it helps
is measured, not assumed (``bench.accuracy``; the model card has the numbers).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from torch import nn

from .dataset import load_real_frames
from .network import MonoPairNet, normalize
from .train import load_network


@torch.no_grad()
def adapt_batchnorm(net: MonoPairNet, frames: torch.Tensor, batch_size: int = 16) -> int:
    """Recompute every BatchNorm's statistics over ``frames`` (N, 3, H, W uint8); returns the
    number of layers adapted. The network is left in eval mode."""
    layers = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    net.eval()
    for bn in layers:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average over all batches
        bn.train()
    for start in range(0, len(frames), batch_size):
        net(normalize(frames[start : start + batch_size], net.layout))
    for bn in layers:
        bn.momentum = 0.1
        bn.eval()
    return len(layers)


def run(args: argparse.Namespace) -> int:
    net, state = load_network(args.checkpoint)
    real = load_real_frames(args.real, net.layout)
    frames = torch.from_numpy(real).permute(0, 3, 1, 2).contiguous()
    adapted = adapt_batchnorm(net, frames)
    state["model"] = net.state_dict()
    state["adaptation"] = {"method": "adabn", "real_frames": str(args.real), "frames": len(real)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, out)
    print(f"re-estimated {adapted} BatchNorm layers on {len(real)} real frames -> {out}")
    return 0
