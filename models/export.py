"""``monopair export CKPT OUT.onnx``: the deployable graph.

uint8 RGB NCHW in; normalisation, every branch's activation and the heatmap peak extraction
(3x3 max-pool + top-K) inside the graph; outputs named after the layout's branches plus
``peak_scores`` / ``peak_indices``; the layout JSON, its hash and the training facts in the
ONNX metadata. The export is checked against torch with ONNX Runtime before it is kept.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from monopair import __version__

from .decode import PEAK_INDICES, PEAK_SCORES
from .layout import MIRROR_NEGATED, MIRROR_X_POSITION, Layout
from .network import MonoPairNet, activate, normalize
from .train import load_network

METADATA_PREFIX = "monopair."


def mirror_back(name: str, maps: torch.Tensor, layout: Layout) -> torch.Tensor:
    """Branch ``name``'s maps of the mirrored image as predictions for the image itself.

    Flipped back left-right, then (``models.layout``'s mirror rules): x positions within a
    cell x -> (W_in - 1) / d - (W_out - 1) - x (input pixel j mirrors to W_in - 1 - j); the
    MultiBin residual sines negated; the invariant branches as they are.
    """
    maps = maps.flip(-1)
    if name in MIRROR_X_POSITION:
        d = layout.down_ratio
        edge = (layout.input_width - 1) / d - (layout.output_width - 1)
        maps = torch.cat([edge - maps[:, :1], maps[:, 1:]], dim=1)
    if name in MIRROR_NEGATED:
        sign = torch.ones(maps.shape[1], dtype=maps.dtype)
        sign[list(MIRROR_NEGATED[name])] = -1.0
        maps = maps * sign.view(1, -1, 1, 1)
    return maps


class DeployModel(nn.Module):
    """MonoPairNet with normalisation, activations and peak extraction folded in.

    ``flip_test``: the network also sees the mirrored image (one batch of two), and every
    branch is the mean of the image's maps and the mirror's brought back by ``mirror_back``,
    before the peaks are taken.
    """

    def __init__(self, net: MonoPairNet, flip_test: bool = False) -> None:
        super().__init__()
        self.net, self.layout, self.flip_test = net, net.layout, flip_test

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        batch = torch.cat([image, image.flip(-1)]) if self.flip_test else image
        out = activate(self.net(normalize(batch, self.layout)), self.layout)
        if self.flip_test:
            out = {
                name: 0.5 * (maps[:1] + mirror_back(name, maps[1:], self.layout))
                for name, maps in out.items()
            }
        heat = out["heatmap"]
        peaks = heat * (F.max_pool2d(heat, 3, stride=1, padding=1) == heat).to(heat.dtype)
        scores, indices = torch.topk(peaks.flatten(1), self.layout.max_objects, dim=1)
        return (*(out[b.name] for b in self.layout.branches), scores, indices)


def output_names(layout: Layout) -> list[str]:
    return [b.name for b in layout.branches] + [PEAK_SCORES, PEAK_INDICES]


def metadata(layout: Layout, state: dict, flip_test: bool = False) -> dict[str, str]:
    data = state.get("data", {})
    cfg = state.get("train_config", {})
    return {
        f"{METADATA_PREFIX}{k}": v
        for k, v in {
            "layout": layout.to_json(),
            "layout_hash": layout.hash,
            "classes": json.dumps(list(layout.classes)),
            "input_size": json.dumps([layout.input_height, layout.input_width]),
            "down_ratio": str(layout.down_ratio),
            "network": json.dumps(state.get("network", {})),
            "variant": str(cfg.get("variant", "monopair")),
            "training_data": json.dumps(
                {k: data[k] for k in ("root", "split", "frames", "averaged_from") if k in data}
            ),
            "training_focal": str(data.get("training_focal", 0.0)),
            "epochs": str(state.get("epoch", -1) + 1),
            "flip_test": json.dumps(flip_test),
            "version": __version__,
        }.items()
    }


def export(
    checkpoint: str | Path,
    out: str | Path,
    opset: int = 17,
    atol: float = 1e-3,
    flip_test: bool = False,
) -> dict[str, float]:
    """Export a checkpoint to ONNX (``flip_test``: see ``DeployModel``); returns the max
    |ORT - torch| per output."""
    import onnx
    import onnxruntime as ort

    net, state = load_network(checkpoint)
    model = DeployModel(net, flip_test).eval()
    layout = net.layout
    example = torch.randint(
        0, 255, (1, 3, layout.input_height, layout.input_width), dtype=torch.uint8
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    names = output_names(layout)
    torch.onnx.export(
        model,
        (example,),
        str(out),
        input_names=["image"],
        output_names=names,
        opset_version=opset,
        dynamo=False,
    )
    proto = onnx.load(str(out))
    for key, value in metadata(layout, state, flip_test).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "monopair"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(out))

    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = session.run(names, {"image": example.numpy()})
    with torch.no_grad():
        want = [t.numpy() for t in model(example)]
    errors = {}
    outputs = dict(zip(names, got, strict=True))
    heat_torch = want[names.index("heatmap")].reshape(-1)
    for name, g, w in zip(names, got, want, strict=True):
        if name == PEAK_INDICES:
            continue  # ties may order (and pick) differently; checked through the scores
        if name == PEAK_SCORES:
            # ORT's peaks must carry torch's heatmap values at ORT's indices: a near-flat
            # heatmap (an untrained net) has ties whose max-pool winner may differ by 1 ulp,
            # and with fewer peaks than K the rest are zeros at any cells
            found = g.reshape(-1) > 0
            at_ort = heat_torch[outputs[PEAK_INDICES].reshape(-1)]
            w = np.where(found, at_ort, 0.0).reshape(g.shape)
        errors[name] = float(np.max(np.abs(g.astype(np.float64) - w.astype(np.float64))))
        scale = max(1.0, float(np.max(np.abs(w))))
        if errors[name] > atol * scale:
            out.unlink()
            raise RuntimeError(
                f"ONNX Runtime disagrees with torch on {name}: max error {errors[name]:.2e}"
            )
    return errors


def run(args: argparse.Namespace) -> int:
    errors = export(args.checkpoint, args.out, flip_test=args.flip_test)
    worst = max(errors, key=errors.__getitem__)
    print(f"wrote {args.out}; ORT vs torch max error {errors[worst]:.2e} ({worst})")
    return 0
