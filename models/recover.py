"""``monopair recover MODEL.onnx --out CKPT.pt``: a training checkpoint from an exported model.

Checkpoints live in ``runs/``, which is not committed: the shipped ONNX file is the only copy
of its weights that travels with the repository. This puts them back into a ``MonoPairNet``
so that a later stage can start from the shipped model (``init_from``).

The exporter folds every BatchNorm into the conv before it (W' = W gamma / sqrt(var + eps),
b' = beta + (b - mean) gamma / sqrt(var + eps)), so gamma and the running statistics cannot be
told apart any more. The conv gets W' back exactly; its BatchNorm is rebuilt around
statistics measured on ``frames`` (the conv's own output on training images: mean m, variance
v): running_mean = m, running_var = v, gamma = sqrt(v + eps), beta = b' + m. In eval mode that
is exactly W' x + b'; in training mode a batch's statistics are close to (m, v), so the
layers that train their BatchNorm start where the export left them. Without ``frames`` the
BatchNorms are the identity around b' (exact in eval mode only).

The recovered network is checked against the ONNX file with ONNX Runtime before it is kept.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .export import METADATA_PREFIX, DeployModel
from .network import MonoPairNet, NetworkConfig, normalize
from .runtime import OnnxModel


class RecoveryError(RuntimeError):
    """The ONNX file cannot be mapped back onto the network its metadata names."""


def _onnx_convs(proto) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """(weight, bias or None) of every Conv node, in graph order."""
    from onnx import numpy_helper

    folded_bn = [n.name for n in proto.graph.node if n.op_type == "BatchNormalization"]
    if folded_bn:
        raise RecoveryError(f"BatchNormalization nodes left in the graph: {folded_bn[:3]}")
    tensors = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer}
    convs = []
    for node in proto.graph.node:
        if node.op_type != "Conv":
            continue
        if node.input[1] not in tensors:
            raise RecoveryError(f"conv {node.name}: weight {node.input[1]} is not a constant")
        bias = tensors.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        convs.append((tensors[node.input[1]], bias))
    return convs


def _call_order(net: nn.Module, example: torch.Tensor) -> list[tuple[nn.Conv2d, nn.Module | None]]:
    """Every conv in the order the forward pass runs it, with the BatchNorm that reads its
    output (None when none does)."""
    calls: list[tuple[nn.Module, int, int]] = []
    hooks = [
        m.register_forward_hook(
            lambda m, inputs, output: calls.append((m, id(inputs[0]), id(output)))
        )
        for m in net.modules()
        if isinstance(m, nn.Conv2d | nn.BatchNorm2d)
    ]
    try:
        with torch.no_grad():
            net(example)
    finally:
        for hook in hooks:
            hook.remove()
    order: list[tuple[nn.Conv2d, nn.Module | None]] = []
    for k, (module, _, out_id) in enumerate(calls):
        if isinstance(module, nn.Conv2d):
            after = calls[k + 1] if k + 1 < len(calls) else None
            bn = after[0] if after and isinstance(after[0], nn.BatchNorm2d) else None
            order.append((module, bn if bn is not None and after[1] == out_id else None))
    return order


@torch.no_grad()
def _conv_output_moments(
    net: MonoPairNet, convs: list[nn.Conv2d], frames: torch.Tensor, batch_size: int = 8
) -> dict[nn.Conv2d, tuple[torch.Tensor, torch.Tensor]]:
    """Per-channel mean and variance of each conv's output over ``frames`` (the convs before a
    BatchNorm, whose own bias ``recover_network`` has zeroed)."""
    sums = {c: [0.0, 0.0, 0] for c in convs}

    def record(conv, inputs, output):
        x = output.double()
        acc = sums[conv]
        acc[0] = acc[0] + x.sum(dim=(0, 2, 3))
        acc[1] = acc[1] + (x * x).sum(dim=(0, 2, 3))
        acc[2] += x.shape[0] * x.shape[2] * x.shape[3]

    hooks = [c.register_forward_hook(record) for c in convs]
    try:
        for start in range(0, len(frames), batch_size):
            net(normalize(frames[start : start + batch_size], net.layout))
    finally:
        for hook in hooks:
            hook.remove()
    moments = {}
    for conv, (s, ss, n) in sums.items():
        mean = s / n
        moments[conv] = (mean.float(), (ss / n - mean * mean).clamp(min=0).float())
    return moments


@torch.no_grad()
def recover_network(model: OnnxModel, frames: torch.Tensor | None = None) -> MonoPairNet:
    """The ``MonoPairNet`` inside a loaded (validated) export; ``frames`` (N, 3, H, W uint8)
    measure the BatchNorm statistics (module doc)."""
    import onnx

    layout, meta = model.layout, model.info.metadata
    if "network" not in meta:
        raise RecoveryError(f"{model.info.path}: no {METADATA_PREFIX}network metadata")
    proto = onnx.load(model.info.path)
    net = MonoPairNet(layout, NetworkConfig.from_dict(json.loads(meta["network"])), False).eval()
    example = torch.zeros(1, 3, layout.input_height, layout.input_width)
    order = _call_order(net, example)
    weights = _onnx_convs(proto)
    if len(order) != len(weights):
        raise RecoveryError(
            f"{model.info.path}: {len(weights)} convs in the graph, {len(order)} in the network its "
            f"metadata names ({meta['network']})"
        )
    for k, ((conv, bn), (w, b)) in enumerate(zip(order, weights, strict=True)):
        if tuple(w.shape) != tuple(conv.weight.shape):
            raise RecoveryError(
                f"conv {k}: graph weight {w.shape} does not fit {tuple(conv.weight.shape)}"
            )
        conv.weight.copy_(torch.from_numpy(np.array(w)))
        bias = torch.zeros(conv.out_channels) if b is None else torch.from_numpy(np.array(b))
        if bn is None:
            if conv.bias is None and b is not None and np.any(b):
                raise RecoveryError(f"conv {k} has a bias in the graph but none in the network")
            if conv.bias is not None:
                conv.bias.copy_(bias)
            continue
        if conv.bias is not None:
            conv.bias.zero_()
        bn.running_mean.zero_()
        bn.running_var.fill_(1.0 - bn.eps)
        bn.weight.fill_(1.0)
        bn.bias.copy_(bias)
    if frames is not None:
        pairs = [(conv, bn) for conv, bn in order if bn is not None]
        moments = _conv_output_moments(net, [conv for conv, _ in pairs], frames)
        for conv, bn in pairs:
            mean, var = moments[conv]
            bn.running_mean.copy_(mean)
            bn.running_var.copy_(var)
            bn.weight.copy_(torch.sqrt(var + bn.eps))
            bn.bias.add_(mean)
    return net


def check_against_onnx(net: MonoPairNet, model: OnnxModel, atol: float = 1e-3) -> dict[str, float]:
    """Max |torch - ORT| per dense output on a random image; raises beyond ``atol`` x scale."""
    layout = net.layout
    image = torch.randint(0, 255, (1, 3, layout.input_height, layout.input_width))
    image = image.to(torch.uint8)
    names = [b.name for b in layout.branches]
    got = model.run(image.numpy())
    with torch.no_grad():
        want = DeployModel(net.eval(), model.info.flip_test)(image)
    errors = {}
    for name, w in zip(names, want, strict=False):
        errors[name] = float(np.max(np.abs(got[name].astype(np.float64) - w.double().numpy())))
        if errors[name] > atol * max(1.0, float(w.abs().max())):
            raise RecoveryError(
                f"recovered network disagrees with {model.info.path} on {name}: {errors[name]:.2e}"
            )
    return errors


def recover(
    path: str | Path, out: str | Path, frames: str | Path | None = None, limit: int = 64
) -> tuple[dict[str, float], int]:
    """Write a checkpoint (``models.train`` format, no optimizer state) with the weights of the
    export at ``path``, BatchNorm statistics from the first ``limit`` images under ``frames``
    (None: identity BatchNorms). Returns the max |torch - ORT| per output of the check and the
    number of frames used."""
    model = OnnxModel(path)  # validated: layout, hash, outputs
    images = None
    if frames is not None:
        from .dataset import load_real_frames

        letterboxed = load_real_frames(frames, model.layout, limit=limit, desc="load frames")
        images = torch.from_numpy(letterboxed).permute(0, 3, 1, 2).contiguous()
    net = recover_network(model, images)
    errors = check_against_onnx(net, model)
    meta = model.info.metadata
    data = json.loads(meta.get("training_data", "{}"))
    data["training_focal"] = model.info.training_focal
    data["recovered_from"] = {
        "model": Path(path).name,
        "sha256": model.info.sha256,
        "batchnorm_statistics_frames": 0 if images is None else len(images),
    }
    state = {
        "model": net.state_dict(),
        "epoch": int(meta.get("epochs", "0")) - 1,
        "layout": net.layout.to_json(),
        "layout_hash": net.layout.hash,
        "network": net.cfg.to_dict(),
        "train_config": {"variant": meta.get("variant", "monopair")},
        "data": data,
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(state, out)
    return errors, data["recovered_from"]["batchnorm_statistics_frames"]


def run(args: argparse.Namespace) -> int:
    errors, used = recover(args.model, args.out, args.frames, args.limit)
    worst = max(errors, key=errors.__getitem__)
    stats = f"BatchNorm statistics from {used} frames" if used else "identity BatchNorms"
    print(f"wrote {args.out}; {stats}; torch vs ORT max error {errors[worst]:.2e} ({worst})")
    return 0
