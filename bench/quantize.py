"""Faster variants of an exported MonoPair model: fused heads (fp32) and static int8 (QDQ).

    python -m bench.quantize --model models/weights/monopair_lite.onnx \
        --data data/kitti_synth_v2 --out-fused F.onnx --out-int8 Q.onnx

1. ``fuse_heads``: the 11 branch heads (paper Figure 1) all read the same feature map with a
   3x3 conv + ReLU + 1x1 conv each. They become one 3x3 conv with all heads' filters stacked,
   one ReLU, one block-diagonal 1x1 conv and a Split back into the branch outputs, so the
   runtime does one large GEMM instead of eleven thin ones. Exact up to summation order.
2. ``quantize_int8``: static QDQ quantization (uint8 activations, int8 per-channel weights),
   activation ranges calibrated on letterboxed rendered train frames, of the fused graph.
   The heads' last layer reads int8 but writes float (an integer GEMM with float output),
   and the activations and the in-graph peak extraction after it stay fp32: depth, sizes
   and offsets are regressions whose 8-bit output steps would be visible in the 3D boxes,
   and a quantised heatmap would make ties for the 3x3 max-pool.
3. ``factor_fused_heads`` (``--head-rank R``, before int8): the fused 3x3 conv, most of the
   network's multiply-adds, becomes a 3x3 conv to R channels and a 1x1 back, keeping the
   top R principal components of its output on the calibration frames. Not exact: whether
   it is good enough is measured like int8 (docs/performance.md).

Both outputs keep the input's names, metadata and layout, so ``OnnxModel`` loads them like
the fp32 export. Whether int8 is good enough is decided by ``bench.accuracy`` (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import re
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import onnx
from numpy.typing import NDArray
from onnx import helper, numpy_helper

from models.layout import Layout
from models.preprocess import letterbox_affine, to_network_input
from models.runtime import OnnxModel
from models.tone import ToneMatch

TOP_LEVEL = re.compile(r"/[^/]+")  # node names of DeployModel's own ops (/Add_3, /Slice)
FUSED = "/heads_fused"  # fuse_heads' node and tensor prefix


@dataclass(frozen=True)
class HeadChain:
    """One branch head: ``conv`` (kxk) -> ``relu`` -> ``last`` (1x1), all reading ``source``."""

    source: str
    conv: onnx.NodeProto
    relu: onnx.NodeProto
    last: onnx.NodeProto


def _attrs(node: onnx.NodeProto) -> dict[str, Any]:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _is_pointwise(node: onnx.NodeProto) -> bool:
    a = _attrs(node)
    return (
        node.op_type == "Conv"
        and list(a.get("kernel_shape", [])) == [1, 1]
        and int(a.get("group", 1)) == 1
        and list(a.get("strides", [1, 1])) == [1, 1]
        and list(a.get("pads", [0, 0, 0, 0])) == [0, 0, 0, 0]
        and list(a.get("dilations", [1, 1])) == [1, 1]
    )


def constant_tensors(graph: onnx.GraphProto) -> dict[str, NDArray]:
    """Initializers, plus outputs of Identity nodes on them (the exporter's de-duplication of
    equal parameters) and of Constant nodes, by tensor name."""
    values = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for node in graph.node:
        if node.op_type == "Identity" and node.input[0] in values:
            values[node.output[0]] = values[node.input[0]]
        elif node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
            values[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
    return values


def find_head_chains(graph: onnx.GraphProto) -> list[HeadChain]:
    """The largest group of conv -> ReLU -> 1x1 conv chains sharing one input tensor and the
    same first-conv attributes (the branch heads); empty if there are fewer than two."""
    weights = set(constant_tensors(graph))
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    outputs = {o.name for o in graph.output}
    groups: dict[tuple[str, str], list[HeadChain]] = {}
    for conv in graph.node:
        if conv.op_type != "Conv" or any(n not in weights for n in conv.input[1:]):
            continue
        after = consumers.get(conv.output[0], [])
        if len(after) != 1 or after[0].op_type != "Relu" or conv.output[0] in outputs:
            continue
        relu = after[0]
        last = consumers.get(relu.output[0], [])
        if len(last) != 1 or not _is_pointwise(last[0]) or relu.output[0] in outputs:
            continue
        if any(n not in weights for n in last[0].input[1:]):
            continue
        key = (conv.input[0], repr(sorted(_attrs(conv).items())))
        groups.setdefault(key, []).append(HeadChain(conv.input[0], conv, relu, last[0]))
    best = max(groups.values(), key=len, default=[])
    return best if len(best) >= 2 else []


def fuse_heads(model: onnx.ModelProto, pointwise_as_matmul: bool = False) -> onnx.ModelProto:
    """A copy of ``model`` with its branch heads fused (see the module docstring).

    ``pointwise_as_matmul`` writes the block-diagonal 1x1 conv as a MatMul over channels-last
    pixels (Transpose, MatMul, Add, Transpose): the int8 graph then runs it as an integer GEMM
    with float output straight on the quantised ReLU output, with no dequantised copy and no
    layout reorder of the 352-channel map. Raises ``ValueError`` when the graph has no group
    of at least two head chains."""
    fused = onnx.ModelProto()
    fused.CopyFrom(model)
    graph = fused.graph
    chains = find_head_chains(graph)
    if not chains:
        raise ValueError("no group of conv -> ReLU -> 1x1 conv heads sharing an input found")
    init = constant_tensors(graph)

    def weight_and_bias(node: onnx.NodeProto) -> tuple[NDArray, NDArray]:
        w = init[node.input[1]]
        b = init[node.input[2]] if len(node.input) > 2 and node.input[2] else np.zeros(w.shape[0])
        return w, b.astype(w.dtype)

    firsts = [weight_and_bias(c.conv) for c in chains]
    lasts = [weight_and_bias(c.last) for c in chains]
    w3 = np.concatenate([w for w, _ in firsts])
    b3 = np.concatenate([b for _, b in firsts])
    mids = [w.shape[0] for w, _ in firsts]
    outs = [w.shape[0] for w, _ in lasts]
    w1 = np.zeros((sum(outs), sum(mids), 1, 1), dtype=w3.dtype)  # block-diagonal 1x1
    r = c = 0
    for (w, _), n_out, n_mid in zip(lasts, outs, mids, strict=True):
        w1[r : r + n_out, c : c + n_mid] = w
        r, c = r + n_out, c + n_mid
    b1 = np.concatenate([b for _, b in lasts])

    prefix = FUSED
    names = {
        "w3": f"{prefix}/conv.weight",
        "b3": f"{prefix}/conv.bias",
        "w1": f"{prefix}/last.weight",
        "b1": f"{prefix}/last.bias",
        "split": f"{prefix}/split_sizes",
    }
    new_inits = [
        numpy_helper.from_array(w3, names["w3"]),
        numpy_helper.from_array(b3, names["b3"]),
        numpy_helper.from_array(np.array(outs, dtype=np.int64), names["split"]),
    ]
    if pointwise_as_matmul:
        new_inits += [
            numpy_helper.from_array(np.ascontiguousarray(w1[:, :, 0, 0].T), names["w1"]),
            numpy_helper.from_array(b1, names["b1"]),
        ]
        pointwise = [
            *_channels_last_matmul(f"{prefix}/relu_output", names["w1"], ""),
            helper.make_node(
                "Add",
                [f"{prefix}/last_matmul", names["b1"]],
                [f"{prefix}/last_nhwc"],
                name=f"{prefix}/last_bias",
            ),
            helper.make_node(
                "Transpose",
                [f"{prefix}/last_nhwc"],
                [f"{prefix}/last_output"],
                name=f"{prefix}/to_nchw",
                perm=[0, 3, 1, 2],
            ),
        ]
    else:
        new_inits += [
            numpy_helper.from_array(w1, names["w1"]),
            numpy_helper.from_array(b1, names["b1"]),
        ]
        pointwise = [
            helper.make_node(
                "Conv",
                [f"{prefix}/relu_output", names["w1"], names["b1"]],
                [f"{prefix}/last_output"],
                name=f"{prefix}/last",
                kernel_shape=[1, 1],
            )
        ]
    conv_attrs = _attrs(chains[0].conv)
    new_nodes = [
        helper.make_node(
            "Conv",
            [chains[0].source, names["w3"], names["b3"]],
            [f"{prefix}/conv_output"],
            name=f"{prefix}/conv",
            **conv_attrs,
        ),
        helper.make_node(
            "Relu", [f"{prefix}/conv_output"], [f"{prefix}/relu_output"], name=f"{prefix}/relu"
        ),
        *pointwise,
        helper.make_node(
            "Split",
            [f"{prefix}/last_output", names["split"]],
            [c.last.output[0] for c in chains],
            name=f"{prefix}/split",
            axis=1,
        ),
    ]
    removed = {id(n) for c in chains for n in (c.conv, c.relu, c.last)}
    position = min(i for i, n in enumerate(graph.node) if id(n) in removed)
    kept = [n for n in graph.node if id(n) not in removed]
    nodes = kept[:position] + new_nodes + kept[position:]
    del graph.node[:]
    graph.node.extend(nodes)
    while True:  # drop the Identity nodes that only fed the removed heads
        used = {name for n in graph.node for name in n.input} | {o.name for o in graph.output}
        dead = [n for n in graph.node if n.op_type == "Identity" and n.output[0] not in used]
        if not dead:
            break
        for n in dead:
            graph.node.remove(n)
    survivors = [i for i in graph.initializer if i.name in used]
    del graph.initializer[:]
    graph.initializer.extend(survivors + new_inits)
    stale = {c.conv.output[0] for c in chains} | {c.relu.output[0] for c in chains}
    value_info = [v for v in graph.value_info if v.name not in stale]
    del graph.value_info[:]
    graph.value_info.extend(value_info)
    onnx.checker.check_model(fused)
    return fused


@dataclass(frozen=True)
class ConvStatistics:
    """Per-channel mean and covariance of a conv's output over calibration pixels."""

    mean: NDArray[np.float64]  # (C,)
    covariance: NDArray[np.float64]  # (C, C)
    pixels: int


def fused_conv_statistics(
    fused: onnx.ModelProto, batches: Iterable[NDArray[np.uint8]]
) -> ConvStatistics:
    """``ConvStatistics`` of the fused heads' kxk conv output (before its ReLU), over every
    pixel and batch entry (the flip test's mirror too) of ``batches``."""
    import onnxruntime as ort

    probe = onnx.ModelProto()
    probe.CopyFrom(fused)
    output = f"{FUSED}/conv_output"
    probe.graph.output.append(helper.make_tensor_value_info(output, onnx.TensorProto.FLOAT, None))
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    input_name = session.get_inputs()[0].name
    total = second = None
    pixels = 0
    for batch in batches:
        (y,) = session.run([output], {input_name: batch})
        y = np.moveaxis(y, 1, 0).reshape(y.shape[1], -1).astype(np.float64)
        total = y.sum(1) if total is None else total + y.sum(1)
        second = y @ y.T if second is None else second + y @ y.T
        pixels += y.shape[1]
    if total is None or second is None:
        raise ValueError("no calibration batches for the heads' statistics")
    mean = total / pixels
    return ConvStatistics(mean, second / pixels - np.outer(mean, mean), pixels)


def head_channels(fused: onnx.ModelProto, layout: Layout) -> dict[str, NDArray[np.int64]]:
    """The fused heads' conv output channels of each branch: the rows its columns of the
    block-diagonal last layer read (``fuse_heads(pointwise_as_matmul=True)``)."""
    values = constant_tensors(fused.graph)
    last, sizes = values.get(f"{FUSED}/last.weight"), values.get(f"{FUSED}/split_sizes")
    if last is None or sizes is None or last.ndim != 2:
        raise ValueError("no fused heads with a MatMul last layer: fuse_heads first")
    if [int(n) for n in sizes] != [b.channels for b in layout.branches]:
        raise ValueError(f"the heads' outputs {list(sizes)} are not the layout's branches")
    ends = np.cumsum(sizes)
    return {
        branch.name: np.flatnonzero(np.any(last[:, end - size : end] != 0, axis=1))
        for branch, size, end in zip(layout.branches, sizes, ends, strict=True)
    }


def factor_fused_heads(
    fused: onnx.ModelProto,
    rank: int,
    statistics: ConvStatistics,
    exact_channels: Sequence[int] = (),
    seed: int = 0,
) -> tuple[onnx.ModelProto, float]:
    """A copy of ``fused`` whose heads' kxk conv (C outputs) is a kxk conv to ``rank``
    channels followed by a 1x1 conv back to C, and the share of the output variance kept.

    The pair keeps the top ``rank`` principal components of the conv's output on the
    statistics' pixels, the best rank-``rank`` approximation in the mean-square sense:
    y' = mean + E P^T (y - mean). The components are whitened and then mixed by a fixed
    random rotation, so that each of the ``rank`` channels has unit variance and carries a
    share of every component: int8's per-tensor activation scales and per-channel weight
    scales then see even ranges (unwhitened, the small components drown in the largest's
    quantisation step). Exact at ``rank`` = C. Cost per pixel: k^2 Cin rank + rank C
    against k^2 Cin C.

    ``exact_channels`` (e.g. ``head_channels``' of the heatmap and depth) stay one kxk conv
    of their own, with their ReLU and their rows of the last layer; only the other channels
    are factored (C above is then their number), on a second path whose last-layer output
    is added to the first's before the bias."""
    model = onnx.ModelProto()
    model.CopyFrom(fused)
    graph = model.graph
    conv = next((n for n in graph.node if n.name == f"{FUSED}/conv"), None)
    if conv is None:
        raise ValueError("no fused heads in the graph: fuse_heads first")
    init = {i.name: i for i in graph.initializer}
    weight = numpy_helper.to_array(init[conv.input[1]]).astype(np.float64)
    bias = numpy_helper.to_array(init[conv.input[2]]).astype(np.float64)
    if statistics.mean.shape != (weight.shape[0],):
        raise ValueError(
            f"statistics of {len(statistics.mean)} channels for a {weight.shape[0]}-channel conv"
        )
    exact = np.unique(np.asarray(exact_channels, dtype=np.int64))
    if exact.size and (exact[0] < 0 or exact[-1] >= weight.shape[0]):
        raise ValueError(f"exact channels outside 0..{weight.shape[0] - 1}")
    factored = np.setdiff1d(np.arange(weight.shape[0]), exact)
    channels = factored.size
    if not 1 <= rank <= channels:
        raise ValueError(f"head rank {rank} outside 1..{channels} (the factored channels)")
    mean = statistics.mean[factored]
    variances, vectors = np.linalg.eigh(statistics.covariance[np.ix_(factored, factored)])
    order = np.argsort(variances)[::-1][:rank]
    basis = vectors[:, order]  # (C, rank), orthonormal
    spread = np.sqrt(np.maximum(variances[order], max(variances.max(), 1e-30) * 1e-12))
    rotation, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((rank, rank)))
    project = (basis / spread) @ rotation  # (C, rank): P
    expand = (basis * spread) @ rotation  # (C, rank): E, E P^T = basis basis^T
    reduce_weight = np.einsum("cr,cikl->rikl", project, weight[factored])
    reduce_bias = project.T @ (bias[factored] - mean)
    kept = float(np.clip(variances[order].sum() / max(variances.sum(), 1e-30), 0.0, 1.0))

    names = {
        "rw": f"{FUSED}/reduce.weight",
        "rb": f"{FUSED}/reduce.bias",
        "ew": f"{FUSED}/expand.weight",
        "eb": f"{FUSED}/expand.bias",
    }
    arrays = {
        "rw": reduce_weight,
        "rb": reduce_bias,
        "ew": expand[:, :, None, None],
        "eb": mean,
    }
    graph.initializer.extend(
        numpy_helper.from_array(arrays[k].astype(np.float32), names[k]) for k in names
    )
    position = list(graph.node).index(conv)
    reduce = helper.make_node(
        "Conv",
        [conv.input[0], names["rw"], names["rb"]],
        [f"{FUSED}/reduce_output"],
        name=f"{FUSED}/reduce",
        **_attrs(conv),
    )
    if not exact.size:  # the pair replaces the conv, in front of the same ReLU
        for name in conv.input[1:]:
            graph.initializer.remove(init[name])
        graph.node.remove(conv)
        _insert(graph, position, [reduce, _expand_node(names, list(conv.output))])
    else:
        _split_heads(graph, conv, init, weight, bias, exact, factored)
        _insert(graph, position, [reduce, _expand_node(names, [f"{FUSED}/fac_output"])])
    onnx.checker.check_model(model)
    return model, kept


def _insert(graph: onnx.GraphProto, position: int, nodes: Sequence[onnx.NodeProto]) -> None:
    for node in reversed(nodes):
        graph.node.insert(position, node)


def _expand_node(names: dict[str, str], outputs: list[str]) -> onnx.NodeProto:
    return helper.make_node(
        "Conv",
        [f"{FUSED}/reduce_output", names["ew"], names["eb"]],
        outputs,
        name=f"{FUSED}/expand",
        kernel_shape=[1, 1],
    )


def _split_heads(
    graph: onnx.GraphProto,
    conv: onnx.NodeProto,
    init: dict[str, onnx.TensorProto],
    weight: NDArray[np.float64],
    bias: NDArray[np.float64],
    exact: NDArray[np.int64],
    factored: NDArray[np.int64],
) -> None:
    """``factor_fused_heads``' two paths: the fused conv and the last layer keep only the
    ``exact`` channels, and the factored path's ReLU, layout change and last-layer rows
    (its output ``/heads_fused/fac_output``, made by the caller) are added before the bias."""
    nodes = {n.name: n for n in graph.node}
    last, bias_add = nodes.get(f"{FUSED}/last"), nodes.get(f"{FUSED}/last_bias")
    if last is None or bias_add is None or last.op_type != "MatMul":
        raise ValueError(
            "exact channels need the MatMul last layer: fuse_heads(pointwise_as_matmul=True)"
        )
    last_weight = numpy_helper.to_array(init[last.input[1]])
    replaced = {
        conv.input[1]: weight[exact].astype(np.float32),
        conv.input[2]: bias[exact].astype(np.float32),
        last.input[1]: last_weight[exact],
    }
    for name, value in replaced.items():
        graph.initializer.remove(init[name])
        graph.initializer.append(numpy_helper.from_array(value, name))
    fac_last = f"{FUSED}/fac_last.weight"
    graph.initializer.append(numpy_helper.from_array(last_weight[factored], fac_last))
    summed = bias_add.input[0]
    bias_add.input[0] = f"{FUSED}/sum_output"
    path = [
        helper.make_node(
            "Relu", [f"{FUSED}/fac_output"], [f"{FUSED}/fac_relu"], name=f"{FUSED}/fac_relu"
        ),
        *_channels_last_matmul(f"{FUSED}/fac_relu", fac_last, "fac_"),
        helper.make_node(
            "Add",
            [summed, f"{FUSED}/fac_last_matmul"],
            [f"{FUSED}/sum_output"],
            name=f"{FUSED}/sum",
        ),
    ]
    _insert(graph, list(graph.node).index(bias_add), path)
    del graph.value_info[:]  # the shapes of the narrowed conv and last layer changed


def _channels_last_matmul(source: str, weight: str, stem: str) -> list[onnx.NodeProto]:
    """The heads' last layer on ``source`` (N, C, H, W): to channels-last, times ``weight``
    (C, K); nodes and tensors named ``/heads_fused/{stem}to_nhwc``, ``{stem}last``, with
    output ``/heads_fused/{stem}last_matmul`` (N, H, W, K)."""
    nhwc = f"{FUSED}/{stem}relu_nhwc"
    return [
        helper.make_node(
            "Transpose", [source], [nhwc], name=f"{FUSED}/{stem}to_nhwc", perm=[0, 2, 3, 1]
        ),
        helper.make_node(
            "MatMul", [nhwc, weight], [f"{FUSED}/{stem}last_matmul"], name=f"{FUSED}/{stem}last"
        ),
    ]


def final_head_convs(model: onnx.ModelProto) -> list[str]:
    """Names of the unfused heads' last convs (their outputs are the branch regressions)."""
    return [c.last.name for c in find_head_chains(model.graph)]


def calibration_batches(
    image_paths: Sequence[Path], input_size: tuple[int, int], tone: ToneMatch | None = None
) -> Iterator[NDArray[np.uint8]]:
    """Letterboxed (1, 3, H, W) uint8 RGB batches, exactly as the runtime feeds the model
    (tone-matched by the model's ``tone``)."""
    for path in image_paths:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot read calibration image {path}")
        rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
        affine = letterbox_affine((rgb.shape[1], rgb.shape[0]), input_size)
        yield to_network_input(rgb, affine, input_size, tone)


def quantize_int8(
    fp32_path: str | Path,
    out_path: str | Path,
    image_paths: Sequence[Path],
    calibrate_method: str = "minmax",
    fuse: bool = True,
    keep_fp32: Sequence[str] = (),
    head_rank: int | None = None,
    head_exact: Sequence[str] = (),
    reduce_range: bool = False,
) -> None:
    """Static QDQ int8 of the fp32 export ``fp32_path``, calibrated on ``image_paths``.

    With ``fuse`` the heads are fused first and their block-diagonal 1x1 becomes an integer
    GEMM with float output (``fuse_heads(pointwise_as_matmul=True)``); without, each head's
    last conv stays fp32. Either way nothing after the heads' last layer is quantised (nor the
    graph's own ops before the network).
    Nodes whose names match a regular expression of ``keep_fp32`` stay fp32 too.
    ``head_rank`` factors the fused heads' conv to that rank first (``factor_fused_heads``,
    its statistics from the same calibration frames), leaving the channels of the branches
    named in ``head_exact`` exact; it needs ``fuse``. ``reduce_range`` keeps the weights in
    [-64, 64] (7 bits): x86 CPUs without VNNI multiply uint8 by int8 in pairs summed to a
    saturating int16 (``VPMADDUBSW``), which 255 x 64 x 2 cannot overflow, so the file
    computes the same on every x86 CPU, VNNI or not."""
    if head_rank is not None and not fuse:
        raise ValueError("head_rank factors the fused heads: it needs fuse=True")
    if head_exact and head_rank is None:
        raise ValueError("head_exact names branches left out of the factoring: it needs head_rank")
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    model = OnnxModel(fp32_path)  # refuses a non-MonoPair file before any work
    layout, input_name = model.layout, model.input_name
    size = (layout.input_width, layout.input_height)
    tone = model.info.tone_match
    source = onnx.load(str(fp32_path))

    class Reader(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches = calibration_batches(image_paths, size, tone)

        def get_next(self) -> dict[str, NDArray] | None:
            batch = next(self.batches, None)
            return None if batch is None else {input_name: batch}

    methods = {
        "minmax": CalibrationMethod.MinMax,
        "entropy": CalibrationMethod.Entropy,
        "percentile": CalibrationMethod.Percentile,
    }
    extra: dict[str, Any] = {"CalibMovingAverage": False, "CalibTensorRangeSymmetric": False}
    op_types = ["Conv", "Relu", "Add", "Resize"]
    with tempfile.TemporaryDirectory() as tmp:
        graph = Path(tmp) / "graph.onnx"
        prepared = Path(tmp) / "prepared.onnx"
        factored: dict[str, Any] | None = None
        if fuse:
            fused = fuse_heads(source, pointwise_as_matmul=True)
            if head_rank is not None:
                batches = calibration_batches(image_paths, size, tone)
                statistics = fused_conv_statistics(fused, batches)
                by_branch = head_channels(fused, layout)
                unknown = sorted(set(head_exact) - set(by_branch))
                if unknown:
                    raise ValueError(f"no branch {unknown} among {sorted(by_branch)}")
                exact = [int(c) for name in head_exact for c in by_branch[name]]
                fused, kept = factor_fused_heads(fused, head_rank, statistics, exact)
                factored = {
                    "rank": head_rank,
                    "exact_branches": list(head_exact),
                    "variance_kept": round(kept, 6),
                }
            onnx.save(fused, str(graph))
            # MatMul (+ Add, which the pre-processing folds into a Gemm) reads the uint8
            # ReLU output and int8 weights but its float output is never re-quantised
            op_types += ["MatMul", "Gemm"]
            extra["OpTypesToExcludeOutputQuantization"] = ["MatMul", "Gemm"]
            exclude = [f"{FUSED}/last_bias", f"{FUSED}/sum"]
        else:
            onnx.save(source, str(graph))
            exclude = final_head_convs(source)
        quant_pre_process(str(graph), str(prepared), skip_symbolic_shape=True)
        # DeployModel's own ops (top-level names: normalisation, activations, the flip
        # test's averaging, the peaks) act on the outputs: an int8 Add there would give the
        # depth map 256 levels
        exclude += [
            n.name for n in onnx.load(str(prepared)).graph.node if TOP_LEVEL.fullmatch(n.name)
        ]
        if keep_fp32:
            patterns = [re.compile(p) for p in keep_fp32]
            exclude += [
                n.name
                for n in onnx.load(str(prepared)).graph.node
                if any(p.search(n.name) for p in patterns)
            ]
        quantize_static(
            str(prepared),
            str(out_path),
            Reader(),
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=op_types,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=exclude,
            calibrate_method=methods[calibrate_method],
            calibration_providers=["CPUExecutionProvider"],
            extra_options=extra,
            reduce_range=reduce_range,
        )
    quantized = onnx.load(str(out_path))
    del quantized.metadata_props[:]
    for prop in source.metadata_props:  # the layout, its hash and the training facts
        entry = quantized.metadata_props.add()
        entry.key, entry.value = prop.key, prop.value
    provenance = {
        "precision": "int8",
        "quantization": json.dumps(
            {
                "source_sha256": model.info.sha256,
                "format": "QDQ, uint8 activations, int8 per-channel weights",
                "reduce_range": reduce_range,  # weights in [-64, 64]
                "fused_heads": fuse,
                "calibration": {"method": calibrate_method, "frames": len(image_paths)},
                "kept_fp32": list(keep_fp32),
                "factored_heads": factored,
            }
        ),
    }
    for key, value in provenance.items():
        entry = quantized.metadata_props.add()
        entry.key, entry.value = f"monopair.{key}", value
    quantized.producer_name = source.producer_name
    onnx.save(quantized, str(out_path))
    OnnxModel(out_path)  # the result must load and validate like any export


class BranchAgreement(NamedTuple):
    """How closely one branch of a candidate model follows the reference's."""

    error: float  # max |candidate - reference| / peak, the worst batch
    peak: float  # max |reference| over all batches


def output_agreement(
    reference: OnnxModel, candidate: OnnxModel, batches: Sequence[NDArray[np.uint8]]
) -> dict[str, BranchAgreement]:
    """Per branch: max |candidate - reference| over ``batches``, relative to max |reference|
    of that batch, and the reference's peak."""
    worst: dict[str, BranchAgreement] = {}
    for batch in batches:
        ref, got = reference.run(batch), candidate.run(batch)
        for branch in reference.layout.branches:
            a, b = ref[branch.name].astype(np.float64), got[branch.name].astype(np.float64)
            peak = float(np.max(np.abs(a)))
            err = float(np.max(np.abs(a - b)) / max(peak, 1e-12))
            was = worst.get(branch.name, BranchAgreement(0.0, 0.0))
            worst[branch.name] = BranchAgreement(max(was.error, err), max(was.peak, peak))
    return worst


MAX_AP_DROP = 1.0  # AP40 points, Car moderate 3D@0.5: the most int8 may lose to be kept


def accuracy_verdict(
    fp32_report: dict[str, Any], int8_report: dict[str, Any], max_drop: float = MAX_AP_DROP
) -> dict[str, Any]:
    """Compare two ``bench.accuracy --json`` reports of the same frames: Car AP40 3D@0.5
    ("loose") and 3D@0.7 ("strict"), moderate, refinement off and on. int8 is kept when the
    moderate 3D@0.5 drops by less than ``max_drop`` points with refinement off and on."""
    if fp32_report.get("frames") != int8_report.get("frames"):
        raise ValueError(
            f"the reports cover different frames: {fp32_report.get('frames')} vs "
            f"{int8_report.get('frames')}"
        )
    rows = {}
    for refinement in ("refinement_off", "refinement_on"):
        for setting, iou in (("loose", "0.5"), ("strict", "0.7")):
            a = fp32_report[refinement]["Car"][setting]["3d"]["AP40"][1]
            b = int8_report[refinement]["Car"][setting]["3d"]["AP40"][1]
            rows[f"{refinement} 3D@{iou}"] = {"fp32": a, "int8": b, "drop": a - b}
    drops = [rows[f"{r} 3D@0.5"]["drop"] for r in ("refinement_off", "refinement_on")]
    return {"frames": fp32_report["frames"], "rows": rows, "keep": max(drops) < max_drop}


def split_images(root: Path, split: str, count: int) -> list[Path]:
    """The first ``count`` frames of a KITTI-layout split, as image paths."""
    from kitti.dataset import KittiDataset

    ds = KittiDataset(root)
    frames = ds.frames(split)[:count]
    if not frames:
        raise ValueError(f"no frames in split {split!r} under {root}")
    return [ds.image_path(f) for f in frames]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default=None, help="fp32 MonoPair export")
    parser.add_argument("--data", default=None, help="KITTI-layout root (int8 calibration)")
    parser.add_argument("--split", default="train", help="calibration split (never val)")
    parser.add_argument("--frames", type=int, default=200, help="calibration frames")
    parser.add_argument("--method", choices=("minmax", "entropy", "percentile"), default="minmax")
    parser.add_argument("--out-fused", default=None, help="write the fused fp32 model here")
    parser.add_argument("--out-int8", default=None, help="write the int8 model here")
    parser.add_argument(
        "--no-fuse", action="store_true", help="int8 without fusing the heads (slower)"
    )
    parser.add_argument(
        "--keep-fp32",
        action="append",
        default=[],
        metavar="REGEX",
        help="leave nodes whose name matches fp32 (repeatable), e.g. '_depthwise_conv'",
    )
    parser.add_argument(
        "--head-rank",
        type=int,
        default=None,
        metavar="R",
        help="factor the fused heads' conv to rank R before int8 (factor_fused_heads)",
    )
    parser.add_argument(
        "--head-exact",
        action="append",
        default=[],
        metavar="BRANCH",
        help="with --head-rank: leave this branch's channels unfactored (repeatable)",
    )
    parser.add_argument(
        "--reduce-range",
        action="store_true",
        help="7-bit weights: the same results on x86 CPUs with and without VNNI",
    )
    parser.add_argument(
        "--verdict",
        nargs=2,
        metavar=("FP32_JSON", "INT8_JSON"),
        help="compare two bench.accuracy --json reports instead: keep int8 or not",
    )
    args = parser.parse_args(argv)
    if args.verdict:
        fp32, int8 = (json.loads(Path(p).read_text()) for p in args.verdict)
        verdict = accuracy_verdict(fp32, int8)
        print(f"Car AP40 moderate on {verdict['frames']} frames (fp32 -> int8):")
        for name, row in verdict["rows"].items():
            print(f"  {name:22s} {row['fp32']:6.2f} -> {row['int8']:6.2f}  ({-row['drop']:+.2f})")
        print("keep int8" if verdict["keep"] else f"reject int8: 3D@0.5 drops >= {MAX_AP_DROP}")
        return 0 if verdict["keep"] else 1
    if not (args.out_fused or args.out_int8):
        parser.error("give --out-fused and/or --out-int8")
    if not args.model:
        parser.error("--model is required")
    if args.out_int8 and not args.data:
        parser.error("--out-int8 needs --data (calibration frames)")
    if args.head_exact and args.head_rank is None:
        parser.error("--head-exact only applies with --head-rank")

    reference = OnnxModel(args.model)
    if args.out_fused:
        onnx.save(fuse_heads(onnx.load(args.model)), args.out_fused)
    check: list[NDArray[np.uint8]] = []
    if args.data:
        size = (reference.layout.input_width, reference.layout.input_height)
        frames = split_images(Path(args.data), "val", 4)
        check = list(calibration_batches(frames, size, reference.info.tone_match))
    else:
        rng = np.random.default_rng(0)
        shape = (1, 3, reference.layout.input_height, reference.layout.input_width)
        check = [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(2)]
    if args.out_fused:
        err = output_agreement(reference, OnnxModel(args.out_fused), check)
        worst = max(a.error for a in err.values())
        print(f"wrote {args.out_fused}; worst relative error vs fp32 {worst:.1e}")
    if args.out_int8:
        images = split_images(Path(args.data), args.split, args.frames)
        quantize_int8(
            args.model,
            args.out_int8,
            images,
            args.method,
            not args.no_fuse,
            args.keep_fp32,
            args.head_rank,
            args.head_exact,
            args.reduce_range,
        )
        err = output_agreement(reference, OnnxModel(args.out_int8), check)
        print(f"wrote {args.out_int8} ({len(images)} calibration frames, {args.method})")
        for name, a in err.items():
            print(
                f"  {name:16s} max |int8 - fp32| / max |fp32| = {a.error:.3f} (max |fp32| {a.peak:.3g})"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
