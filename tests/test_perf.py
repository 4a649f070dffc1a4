"""Correctness of the speed work: fused heads, int8 QDQ, the latency benchmark's pieces.

No timing is asserted anywhere: these check that the faster paths compute the same thing.
"""

import json
import re
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # bench/ is not an installed package
from bench.latency import (  # noqa: E402
    Frame,
    bench_http,
    conv_flops,
    decode_opencv,
    decode_pil,
    naive_preprocess,
    summarize,
    time_blocks,
    time_round_robin,
)
from bench.quantize import (  # noqa: E402
    TOP_LEVEL,
    BranchAgreement,
    accuracy_verdict,
    calibration_batches,
    factor_fused_heads,
    find_head_chains,
    fuse_heads,
    fused_conv_statistics,
    head_channels,
    output_agreement,
    quantize_int8,
)
from models.layout import Layout  # noqa: E402
from models.preprocess import letterbox_affine, to_network_input  # noqa: E402
from models.runtime import OnnxModel  # noqa: E402
from models.types import Calibration  # noqa: E402
from monopair.images import decode_image  # noqa: E402

KITTI_P2 = (
    "P2: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03\n"
)


def road_scene(seed: int, width: int = 1242, height: int = 375) -> np.ndarray:
    """A BGR frame with structure (gradient sky, road, boxes) and sensor noise."""
    rng = np.random.default_rng(seed)
    img = np.zeros((height, width, 3), np.float32)
    img[: height // 2] = np.linspace(230, 160, height // 2)[:, None, None]
    img[height // 2 :] = 90.0
    for _ in range(6):
        x, y = int(rng.integers(0, width - 120)), int(rng.integers(height // 2, height - 60))
        cv2.rectangle(img, (x, y), (x + 120, y + 50), tuple(rng.uniform(20, 220, 3).tolist()), -1)
    img += rng.normal(0, 5, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """A MonoPair export of a tiny untrained network (32x96 input), through models.export."""
    torch = pytest.importorskip("torch")
    from models.export import export
    from models.network import MonoPairNet, NetworkConfig

    root = tmp_path_factory.mktemp("tiny")
    torch.manual_seed(0)
    layout = Layout(input_height=32, input_width=96)
    cfg = NetworkConfig(
        widths=(8, 8, 16, 16), blocks=(1, 1, 1, 1), feature_channels=8, head_channels=4
    )
    net = MonoPairNet(layout, cfg)
    ckpt = root / "tiny.pt"
    torch.save(
        {"layout": layout.to_json(), "network": cfg.to_dict(), "model": net.state_dict()}, ckpt
    )
    path = root / "tiny.onnx"
    export(ckpt, path)
    return path


@pytest.fixture(scope="module")
def tiny_flip_model(tiny_model):
    """The same tiny network exported with the flip test in the graph."""
    from models.export import export

    path = tiny_model.parent / "tiny_flip.onnx"
    export(tiny_model.parent / "tiny.pt", path, flip_test=True)
    return path


@pytest.fixture(scope="module")
def scene_images(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    paths = []
    for seed in range(4):
        p = root / f"{seed:06d}.png"
        cv2.imwrite(str(p), road_scene(seed))
        paths.append(p)
    return paths


def _batches(model: OnnxModel, n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = (1, 3, model.layout.input_height, model.layout.input_width)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(n)]


# ----------------------------------------------------------------------------- fused heads


def test_fused_heads_give_the_same_outputs_with_fewer_convs(tiny_model, tmp_path):
    original = onnx.load(str(tiny_model))
    assert len(find_head_chains(original.graph)) == 11  # every branch head (paper Fig. 1)
    fused_path = tmp_path / "fused.onnx"
    onnx.save(fuse_heads(original), str(fused_path))
    fused_proto = onnx.load(str(fused_path))
    convs = [sum(n.op_type == "Conv" for n in m.graph.node) for m in (original, fused_proto)]
    assert convs[1] == convs[0] - 2 * 11 + 2

    reference, fused = OnnxModel(tiny_model), OnnxModel(fused_path)  # metadata still valid
    assert fused.layout == reference.layout and fused.outputs == reference.outputs
    for batch in _batches(reference, 3):
        want, got = reference.run(batch), fused.run(batch)
        for name in reference.outputs:
            if name == "peak_indices":
                continue
            np.testing.assert_allclose(got[name], want[name], rtol=1e-5, atol=1e-6, err_msg=name)
        assert set(got["peak_indices"].ravel()) == set(want["peak_indices"].ravel())


def _plain_graph(head: bool) -> onnx.ModelProto:
    """x -> Conv3x3 -> Relu [-> Conv1x1]: one chain at most, so nothing to fuse."""
    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.normal(size=(4, 3, 3, 3)).astype(np.float32), "w")
    w1 = numpy_helper.from_array(rng.normal(size=(2, 4, 1, 1)).astype(np.float32), "w1")
    nodes = [
        helper.make_node("Conv", ["x", "w"], ["c"], kernel_shape=[3, 3], pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["c"], ["r"]),
    ]
    out = "r"
    if head:
        nodes.append(helper.make_node("Conv", ["r", "w1"], ["y"], kernel_shape=[1, 1]))
        out = "y"
    graph = helper.make_graph(
        nodes,
        "plain",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info(out, TensorProto.FLOAT, None)],
        [w, w1] if head else [w],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_fuse_heads_refuses_a_graph_without_a_group_of_heads():
    for head in (False, True):
        with pytest.raises(ValueError, match="no group"):
            fuse_heads(_plain_graph(head))


def _conv_output(model: onnx.ModelProto, batch: np.ndarray) -> np.ndarray:
    """The fused heads' kxk conv output (C, pixels) of ``model`` on ``batch``."""
    import onnxruntime as ort

    probe = onnx.ModelProto()
    probe.CopyFrom(model)
    name = "/heads_fused/conv_output"
    probe.graph.output.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, None))
    session = ort.InferenceSession(probe.SerializeToString(), providers=["CPUExecutionProvider"])
    (y,) = session.run([name], {session.get_inputs()[0].name: batch})
    return np.moveaxis(y, 1, 0).reshape(y.shape[1], -1).astype(np.float64)


def test_factored_heads_keep_the_principal_components_of_the_fused_conv(tiny_model):
    """factor_fused_heads: at full rank the model is the fused one; below it, the conv's
    output loses exactly the variance of the dropped principal components, and each of the
    reduced channels has unit variance (what lets int8 quantise them evenly)."""
    reference = OnnxModel(tiny_model)
    fused = fuse_heads(onnx.load(str(tiny_model)))
    batches = _batches(reference, 6, seed=3)
    stats = fused_conv_statistics(fused, batches)
    channels = len(stats.mean)
    assert channels == 11 * 4 and stats.pixels == 6 * 8 * 24

    full, kept = factor_fused_heads(fused, channels, stats)
    assert kept == pytest.approx(1.0)
    for batch in batches[:2]:
        np.testing.assert_allclose(
            _conv_output(full, batch), _conv_output(fused, batch), rtol=1e-4, atol=1e-4
        )

    rank = 12
    low, kept = factor_fused_heads(fused, rank, stats)
    variances = np.sort(np.linalg.eigvalsh(stats.covariance))[::-1]
    assert kept == pytest.approx(variances[:rank].sum() / variances.sum(), rel=1e-6)
    y = np.concatenate([_conv_output(fused, b) for b in batches], axis=1)
    y_low = np.concatenate([_conv_output(low, b) for b in batches], axis=1)
    lost = ((y - y_low) ** 2).sum(0).mean()
    assert lost == pytest.approx(variances[rank:].sum(), rel=1e-3)
    reduce_node = next(n for n in low.graph.node if n.name == "/heads_fused/reduce")
    reduced = onnx.ModelProto()
    reduced.CopyFrom(low)
    reduced.graph.output.append(
        helper.make_tensor_value_info(reduce_node.output[0], TensorProto.FLOAT, None)
    )
    import onnxruntime as ort

    session = ort.InferenceSession(reduced.SerializeToString(), providers=["CPUExecutionProvider"])
    z = np.concatenate(
        [session.run([reduce_node.output[0]], {reference.input_name: b})[0] for b in batches]
    )
    z = np.moveaxis(z, 1, 0).reshape(rank, -1)
    np.testing.assert_allclose(z.var(1), 1.0, rtol=1e-3)


def test_exact_branches_keep_their_outputs_when_the_rest_is_factored(tiny_model, tmp_path):
    """``exact_channels``: those branches' outputs stay the fused model's at any rank of the
    rest, and at the rest's full rank every branch does."""
    reference = OnnxModel(tiny_model)
    fused = fuse_heads(onnx.load(str(tiny_model)), pointwise_as_matmul=True)
    channels = head_channels(fused, reference.layout)
    assert list(channels) == [b.name for b in reference.layout.branches]
    assert sorted(np.concatenate(list(channels.values())).tolist()) == list(range(44))
    batches = _batches(reference, 6, seed=4)
    stats = fused_conv_statistics(fused, batches)
    exact = np.concatenate([channels["heatmap"], channels["depth"]])
    paths = {}
    for rank in (4, 44 - len(exact)):
        model, _ = factor_fused_heads(fused, rank, stats, exact)
        paths[rank] = tmp_path / f"exact_{rank}.onnx"
        onnx.save(model, str(paths[rank]))
    fused_path = tmp_path / "fused.onnx"
    onnx.save(fused, str(fused_path))
    want = OnnxModel(fused_path).run(batches[0])
    low, full = (OnnxModel(paths[r]).run(batches[0]) for r in sorted(paths))

    def error(name: str) -> float:
        return float(np.max(np.abs(low[name].astype(np.float64) - want[name])))

    kept_error = max(error("heatmap"), error("depth"))
    factored_error = max(error(b.name) for b in reference.layout.branches)
    assert kept_error <= 1e-6 and factored_error > 100 * max(kept_error, 1e-9)
    for branch in reference.layout.branches:
        np.testing.assert_allclose(
            full[branch.name], want[branch.name], rtol=1e-4, atol=1e-4, err_msg=branch.name
        )


def test_factoring_refuses_a_rank_out_of_range_and_an_unfused_graph(tiny_model):
    fused = fuse_heads(onnx.load(str(tiny_model)))
    stats = fused_conv_statistics(fused, _batches(OnnxModel(tiny_model), 2))
    for rank in (0, len(stats.mean) + 1):
        with pytest.raises(ValueError, match="outside"):
            factor_fused_heads(fused, rank, stats)
    with pytest.raises(ValueError, match="fuse_heads first"):
        factor_fused_heads(onnx.load(str(tiny_model)), 4, stats)


# ----------------------------------------------------------------------------- int8


def _upstream(proto: onnx.ModelProto, tensor: str, stop: set[str]) -> list[onnx.NodeProto]:
    """Nodes from the producer of ``tensor`` back to the first node of a ``stop`` type."""
    producers = {o: n for n in proto.graph.node for o in n.output}
    path, node = [], producers.get(tensor)
    while node is not None:
        path.append(node)
        if node.op_type in stop:
            break
        node = producers.get(node.input[0])
    return path


def _with_signal(agreement: dict[str, BranchAgreement]) -> dict[str, float]:
    """The errors of the branches whose fp32 output reaches 0.05 (heatmap, depth and
    dimensions, which have priors). The untrained tiny net's zero-centred regression heads
    output ~1e-5 to 1e-2, below one int8 step of the shared features, so their error relative
    to their own range is noise: 0.2-0.96 under ONNX Runtime 1.24-1.32 alike. 8-bit
    activations keep a branch with signal within a few percent; garbage would not."""
    kept = {name: a.error for name, a in agreement.items() if a.peak >= 0.05}
    assert {"heatmap", "depth", "dimensions"} <= set(kept)
    return kept


@pytest.mark.parametrize("fuse", [True, False], ids=["fused", "unfused"])
def test_int8_quantises_the_convs_but_not_the_regressions(tiny_model, scene_images, tmp_path, fuse):
    int8_path = tmp_path / "int8.onnx"
    quantize_int8(tiny_model, int8_path, scene_images, fuse=fuse)
    model = OnnxModel(int8_path)  # loads and validates as a MonoPair model
    proto = onnx.load(str(int8_path))
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["monopair.precision"] == "int8"
    assert meta["monopair.layout_hash"] == model.layout.hash
    provenance = json.loads(meta["monopair.quantization"])
    assert provenance["source_sha256"] == OnnxModel(tiny_model).info.sha256
    assert provenance["calibration"]["frames"] == len(scene_images)
    assert provenance["fused_heads"] is fuse

    producers = {o: n for n in proto.graph.node for o in n.output}
    inits = {i.name: i for i in proto.graph.initializer}
    # the 3x3 convs are quantised: their weights come through DequantizeLinear of int8
    dq_convs = [
        n
        for n in proto.graph.node
        if n.op_type == "Conv" and producers.get(n.input[1], n).op_type == "DequantizeLinear"
    ]
    assert len(dq_convs) >= (16 if fuse else 26)
    # each branch output is computed in float from the heads' last layer on: no
    # QuantizeLinear between that layer and the output (heatmap -> max-pool included)
    last = {"MatMul", "Gemm", "Conv"}
    for branch in model.layout.branches:
        path = _upstream(proto, branch.name, last)
        assert path and path[-1].op_type in last, branch.name
        assert not [n for n in path if n.op_type == "QuantizeLinear"], branch.name
        layer = path[-1]
        if fuse:  # an integer GEMM: int8 data and weights in, float out
            assert layer.op_type in ("MatMul", "Gemm")
            assert producers[layer.input[0]].op_type == "DequantizeLinear"
            assert producers[layer.input[1]].op_type == "DequantizeLinear"
        else:  # the last conv of each head stays fp32
            assert inits[layer.input[1]].data_type == TensorProto.FLOAT
    assert not [
        n for n in proto.graph.node if n.op_type == "QuantizeLinear" and "heatmap" in n.input
    ]

    size = (model.layout.input_width, model.layout.input_height)
    batches = list(calibration_batches(scene_images, size))
    err = output_agreement(OnnxModel(tiny_model), model, batches)
    assert set(err) == {b.name for b in model.layout.branches}
    assert max(_with_signal(err).values()) < 0.25


@pytest.mark.parametrize("fuse", [True, False], ids=["fused", "unfused"])
def test_int8_keeps_the_graphs_own_ops_float(tiny_flip_model, scene_images, tmp_path, fuse):
    """The ops DeployModel adds around the network (the flip test's averaging of the output
    maps among them) read float: an int8 Add there would quantise the depth map itself."""
    int8_path = tmp_path / "int8_flip.onnx"
    quantize_int8(tiny_flip_model, int8_path, scene_images, fuse=fuse)
    proto = onnx.load(str(int8_path))
    producers = {o: n for n in proto.graph.node for o in n.output}
    own = [n for n in proto.graph.node if TOP_LEVEL.fullmatch(n.name)]
    assert any(n.op_type == "Add" for n in own)  # the flip test's averaging is there
    read_int8 = [
        n.name
        for n in own
        for i in n.input
        if i in producers and producers[i].op_type == "DequantizeLinear"
    ]
    assert not read_int8
    model = OnnxModel(int8_path)
    size = (model.layout.input_width, model.layout.input_height)
    batches = list(calibration_batches(scene_images, size))
    err = output_agreement(OnnxModel(tiny_flip_model), model, batches)
    assert max(_with_signal(err).values()) < 0.25


def test_int8_of_factored_heads_quantises_both_convs_and_says_so(
    tiny_model, scene_images, tmp_path
):
    int8_path = tmp_path / "int8_rank.onnx"
    quantize_int8(tiny_model, int8_path, scene_images, head_rank=20, head_exact=["depth"])
    model = OnnxModel(int8_path)
    proto = onnx.load(str(int8_path))
    producers = {o: n for n in proto.graph.node for o in n.output}
    for name in ("/heads_fused/conv", "/heads_fused/reduce", "/heads_fused/expand"):
        conv = next(n for n in proto.graph.node if n.name == name)
        assert producers[conv.input[1]].op_type == "DequantizeLinear", name  # int8 weights
    total = next(n for n in proto.graph.node if n.name == "/heads_fused/sum")
    assert all(producers[i].op_type != "DequantizeLinear" for i in total.input)  # float sum
    meta = {p.key: p.value for p in proto.metadata_props}
    factored = json.loads(meta["monopair.quantization"])["factored_heads"]
    assert factored["rank"] == 20 and factored["exact_branches"] == ["depth"]
    assert 0.5 < factored["variance_kept"] <= 1.0
    size = (model.layout.input_width, model.layout.input_height)
    err = output_agreement(
        OnnxModel(tiny_model), model, list(calibration_batches(scene_images, size))
    )
    assert max(_with_signal(err).values()) < 0.25
    with pytest.raises(ValueError, match="fuse"):
        quantize_int8(tiny_model, tmp_path / "x.onnx", scene_images, fuse=False, head_rank=20)
    with pytest.raises(ValueError, match="no branch"):
        quantize_int8(tiny_model, tmp_path / "x.onnx", scene_images, head_rank=8, head_exact=["x"])
    with pytest.raises(ValueError, match="needs head_rank"):
        quantize_int8(tiny_model, tmp_path / "x.onnx", scene_images, head_exact=["depth"])


def test_int8_leaves_the_layers_it_is_told_to_keep_fp32(tiny_model, scene_images, tmp_path):
    """EfficientNet-Lite's stem and first blocks lose most to int8 (docs/performance.md):
    ``keep_fp32`` leaves the matching nodes in float, and the file says which."""
    first_conv = next(n.name for n in onnx.load(str(tiny_model)).graph.node if n.op_type == "Conv")
    int8_path = tmp_path / "int8_keep.onnx"
    quantize_int8(tiny_model, int8_path, scene_images, keep_fp32=[re.escape(first_conv) + "$"])
    proto = onnx.load(str(int8_path))
    producers = {o: n for n in proto.graph.node for o in n.output}
    inits = {i.name: i for i in proto.graph.initializer}
    kept = next(n for n in proto.graph.node if n.name == first_conv)
    assert inits[kept.input[1]].data_type == TensorProto.FLOAT  # no int8 weights
    assert producers.get(kept.input[0]) is None or producers[kept.input[0]].op_type != (
        "DequantizeLinear"
    )
    others = [
        n
        for n in proto.graph.node
        if n.op_type == "Conv" and producers.get(n.input[1], n).op_type == "DequantizeLinear"
    ]
    assert others  # the rest is still quantised
    meta = {p.key: p.value for p in proto.metadata_props}
    assert json.loads(meta["monopair.quantization"])["kept_fp32"] == [re.escape(first_conv) + "$"]


def _accuracy_report(frames: int, loose_moderate: tuple[float, float]) -> dict:
    def car(ap: float) -> dict:
        return {
            "Car": {
                "loose": {"3d": {"AP40": [ap + 5, ap, ap - 3]}},
                "strict": {"3d": {"AP40": [ap / 2 + 1, ap / 2, ap / 2 - 1]}},
            }
        }

    off, on = loose_moderate
    return {"frames": frames, "refinement_off": car(off), "refinement_on": car(on)}


def test_int8_verdict_keeps_only_a_drop_under_one_point_with_and_without_refinement():
    fp32 = _accuracy_report(800, (30.0, 32.0))
    kept = accuracy_verdict(fp32, _accuracy_report(800, (29.2, 31.5)))
    assert kept["keep"]
    assert kept["rows"]["refinement_off 3D@0.5"]["drop"] == pytest.approx(0.8)
    assert kept["rows"]["refinement_on 3D@0.7"]["fp32"] == 16.0
    # a 1.0 point drop with refinement on alone is enough to reject
    assert not accuracy_verdict(fp32, _accuracy_report(800, (30.0, 31.0)))["keep"]
    with pytest.raises(ValueError, match="different frames"):
        accuracy_verdict(fp32, _accuracy_report(400, (30.0, 32.0)))


# ----------------------------------------------------------------------------- bench pieces


def test_conv_flops_counts_multiply_adds_of_every_conv():
    model = _plain_graph(head=True)
    # 3x3 conv 3->4 on 16x16 plus 1x1 conv 4->2 on 16x16, two FLOPs per multiply-add
    assert conv_flops(model) == 2 * (16 * 16 * 4 * 3 * 9 + 16 * 16 * 2 * 4)


def test_conv_flops_of_an_int8_file_are_its_fused_fp32_graphs(tiny_model, scene_images, tmp_path):
    """bench.latency --model may be the int8 file: its convs' weights come through
    DequantizeLinear, and it counts what the fused fp32 graph it was quantised from counts."""
    int8_path = tmp_path / "int8_flops.onnx"
    quantize_int8(tiny_model, int8_path, scene_images)
    fused = fuse_heads(onnx.load(str(tiny_model)), pointwise_as_matmul=True)
    assert conv_flops(onnx.load(str(int8_path))) == conv_flops(fused) > 0


def test_conv_flops_sees_through_computed_pads():
    """EfficientNet's exported 'same' padding computes its pads at run time: static shape
    inference leaves the conv's output size unknown, which once counted as 0 FLOPs."""
    w = numpy_helper.from_array(np.ones((4, 3, 3, 3), dtype=np.float32), "w")
    spatial = numpy_helper.from_array(np.array([0, 0, 1, 1, 0, 0, 1, 1], dtype=np.int64), "spatial")
    nodes = [
        helper.make_node("Shape", ["x"], ["shape"]),
        helper.make_node("Concat", ["shape", "shape"], ["both"], axis=0),
        helper.make_node("Div", ["both", "both"], ["ones"]),  # known only at run time
        helper.make_node("Mul", ["ones", "spatial"], ["pads"]),
        helper.make_node("Pad", ["x", "pads"], ["padded"]),  # (1, 3, 18, 18)
        helper.make_node("Conv", ["padded", "w"], ["y"], kernel_shape=[3, 3]),  # (1, 4, 16, 16)
    ]
    graph = helper.make_graph(
        nodes,
        "computed_pads",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [w, spatial],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    assert conv_flops(model) == 2 * 16 * 16 * 4 * 3 * 9


def test_summarize_reports_median_and_p99():
    s = summarize(list(range(1, 101)))
    assert s["median"] == 50.5 and s["n"] == 100
    assert s["p99"] == pytest.approx(99.01)
    assert np.isnan(summarize([])["median"])


def test_round_robin_times_every_call_after_warmup():
    seen: dict[str, list[int]] = {"a": [], "b": []}
    stats = time_round_robin({"a": seen["a"].append, "b": seen["b"].append}, repeats=5, warmup=2)
    assert seen["a"] == seen["b"] == list(range(7))
    assert stats["a"]["n"] == stats["b"]["n"] == 5


def test_decoders_agree_on_a_jpeg():
    ok, jpeg = cv2.imencode(".jpg", road_scene(1), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    ours = decode_image(jpeg.tobytes()).astype(np.int16)
    for other in (decode_opencv(jpeg.tobytes()), decode_pil(jpeg.tobytes())):
        assert other.shape == ours.shape
        assert np.abs(other.astype(np.int16) - ours).mean() < 1.0  # RGB order, same picture


def test_naive_preprocess_is_the_normalised_letterbox():
    layout = Layout()
    rgb = cv2.cvtColor(road_scene(2), cv2.COLOR_BGR2RGB)
    size = (layout.input_width, layout.input_height)
    ours = to_network_input(rgb, letterbox_affine((rgb.shape[1], rgb.shape[0]), size), size)
    mean = np.asarray(layout.mean).reshape(1, 3, 1, 1) * 255
    std = np.asarray(layout.std).reshape(1, 3, 1, 1) * 255
    ours_normalised = (ours.astype(np.float64) - mean) / std
    naive = naive_preprocess(rgb, layout)
    assert naive.shape == ours_normalised.shape
    # the same picture in the same place; bilinear sampling differs by up to half a pixel
    assert np.abs(naive - ours_normalised)[..., 4:-4, 8:-8].mean() < 0.1


def test_http_benchmark_posts_real_requests(tiny_model):
    ok, jpeg = cv2.imencode(".jpg", road_scene(3))
    frame = Frame("000003", jpeg.tobytes(), Calibration.from_K(np.eye(3)), KITTI_P2)
    result = bench_http(str(tiny_model), [frame], requests=3, env={"MONOPAIR_WARMUP_RUNS": "1"})
    assert result.errors == 0
    assert result.round_trip["n"] == 3
    assert {"image_decode", "preprocess", "inference", "head_decode", "total"} <= set(
        result.server_stages
    )
    # the round trip contains the server's own total
    assert result.round_trip["median"] >= result.server_total["median"] > 0
    assert result.peak_rss_mb > 50 and result.rss_mb <= result.peak_rss_mb
    json.dumps(result.__dict__)  # the report is JSON-ready


# ----------------------------------------------------------------------------- runtime


def test_runtime_options_reach_the_session_and_keep_outputs(tiny_model):
    from models.runtime import RuntimeOptions, _session_options

    tuned = RuntimeOptions(
        intra_op_threads=2,
        stop_spinning_after_run=True,
        dynamic_block_base=4,
        denormal_as_zero=True,
    )
    so = _session_options(tuned)
    assert so.get_session_config_entry("session.force_spinning_stop") == "1"
    assert so.get_session_config_entry("session.dynamic_block_base") == "4"
    assert so.get_session_config_entry("session.set_denormal_as_zero") == "1"
    assert so.intra_op_num_threads == 2
    plain = _session_options(RuntimeOptions(allow_spinning=False, stop_spinning_after_run=False))
    assert plain.get_session_config_entry("session.set_denormal_as_zero") == "0"
    assert plain.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    with pytest.raises(RuntimeError, match="does not have configuration"):
        plain.get_session_config_entry("session.force_spinning_stop")

    a, b = OnnxModel(tiny_model), OnnxModel(tiny_model, tuned)
    for batch in _batches(a, 2, seed=5):
        want, got = a.run(batch), b.run(batch)
        for name in ("heatmap", "depth", "dimensions", "pair_distance"):
            np.testing.assert_allclose(got[name], want[name], rtol=1e-5, atol=1e-6)


def test_exact_int8_reaches_the_session_and_changes_outputs_only_where_products_saturate():
    """``exact_int8`` sets ORT's ``session.x64quantprecision``. The served int8 file then gives
    the same outputs on CPUs whose int8 products are exact anyway (VNNI, or not x86), and
    other outputs on x86 CPUs without VNNI, whose u8 x s8 kernels saturate."""
    from models.cpu import int8_products_saturate
    from models.runtime import DEFAULT_MODEL, RuntimeOptions, _session_options

    so = _session_options(RuntimeOptions(exact_int8=True))
    assert so.get_session_config_entry("session.x64quantprecision") == "1"
    native = _session_options(RuntimeOptions(exact_int8=False))
    with pytest.raises(RuntimeError, match="does not have configuration"):
        native.get_session_config_entry("session.x64quantprecision")
    if not DEFAULT_MODEL.exists():
        pytest.skip("default model not present")
    plain = OnnxModel(DEFAULT_MODEL, RuntimeOptions(allow_spinning=False, exact_int8=False))
    exact = OnnxModel(DEFAULT_MODEL, RuntimeOptions(allow_spinning=False, exact_int8=True))
    batch = _batches(plain, 1, seed=3)[0]
    want, got = plain.run(batch), exact.run(batch)
    saturating = int8_products_saturate()
    same = all(np.array_equal(got[n], want[n]) for n in ("heatmap", "depth", "dimensions"))
    assert same != saturating


def test_block_timing_runs_each_variant_in_blocks_of_consecutive_calls():
    calls: list[tuple[str, int]] = []
    stats = time_blocks(
        {"a": lambda k: calls.append(("a", k)), "b": lambda k: calls.append(("b", k))},
        repeats=5,
        block=2,
        pause_s=0.0,
    )
    assert stats["a"]["n"] == stats["b"]["n"] == 5
    names = [n for n, _ in calls]
    # 3 rounds of (1 untimed + up to 2 timed) per variant, variants taking turns
    assert names == ["b"] * 3 + ["a"] * 3 + ["a"] * 3 + ["b"] * 3 + ["b"] * 2 + ["a"] * 2


def test_committed_int8_model_is_quantised_from_the_committed_fp32_model():
    from models.runtime import FP32_MODEL, INT8_MODEL

    if not (FP32_MODEL.is_file() and INT8_MODEL.is_file()):
        pytest.skip("the fp32 or int8 model is not committed")
    fp32, int8 = OnnxModel(FP32_MODEL), OnnxModel(INT8_MODEL)
    provenance = json.loads(int8.info.metadata["quantization"])
    # a retrained fp32 model needs a new int8 one: python -m bench.quantize (docs/performance.md)
    assert provenance["source_sha256"] == fp32.info.sha256
    assert int8.info.metadata["precision"] == "int8"
    assert int8.layout == fp32.layout and int8.outputs == fp32.outputs


def test_paired_rounds_alternate_the_order_and_ratio_each_round():
    """bench.ab: A and B take turns going first, every call of a round is timed, and each
    round's B / A is the ratio of its two medians (a fake clock: B costs twice A)."""
    from bench.ab import paired_rounds

    now, calls = [0.0], []

    def clock() -> float:
        return now[0]

    def make(name: str, cost_s: float):
        def run(k: int) -> None:
            calls.append((name, k))
            now[0] += cost_s

        return run

    timing = paired_rounds(make("a", 0.010), make("b", 0.020), rounds=3, per_round=2, clock=clock)
    firsts = [calls[i][0] for i in range(0, len(calls), 2)]
    assert firsts == ["a", "b", "b", "a", "a", "b"]  # round 0 A first, round 1 B first, ...
    assert [k for _, k in calls[:2]] == [0, 1]
    assert timing.a_ms == pytest.approx([10.0] * 3) and timing.b_ms == pytest.approx([20.0] * 3)
    summary = timing.summary()
    assert summary["ratio_b_over_a_median"] == pytest.approx(2.0)
    assert summary["rounds"] == 3 and summary["b_faster_rounds"] == 0
    with pytest.raises(ValueError, match="rounds and per_round"):
        paired_rounds(make("a", 0.0), make("b", 0.0), rounds=0, per_round=1)


def test_ab_cli_times_two_files_on_rendered_frames(tiny_model, tmp_path):
    """python -m bench.ab A B: a summary JSON of the rounds asked for, on the frames asked
    for."""
    from bench.ab import main as ab_main
    from models.cpu import int8_products_saturate
    from monopair.cli import main as cli_main

    root = tmp_path / "d"
    assert cli_main(["synth", str(root), "--frames", "4", "--seed", "3", "--workers", "1"]) == 0
    out = tmp_path / "ab.json"
    args = [str(tiny_model), str(tiny_model), "--data", str(root), "--frames", "2"]
    assert ab_main([*args, "--rounds", "3", "--per-round", "2", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["rounds"] == 3 and report["frames"] == 2 and report["per_round"] == 2
    assert report["a_median_ms"] > 0 and report["b_median_ms"] > 0
    assert 0 <= report["b_faster_rounds"] <= 3
    saturating = int8_products_saturate()  # auto, both: exact where products saturate
    assert report["exact_int8_a"] is report["exact_int8_b"] is saturating
    assert ab_main([*args, "--rounds", "1", "--per-round", "1", "--exact-int8-a", "off",
                    "--exact-int8-b", "on", "--json", str(out)]) == 0  # fmt: skip
    report = json.loads(out.read_text())
    assert report["exact_int8_a"] is False and report["exact_int8_b"] is True


def _int8_weights(proto: onnx.ModelProto) -> list[np.ndarray]:
    """The int8 initializers that DequantizeLinear nodes read as weights."""
    inits = {i.name: i for i in proto.graph.initializer}
    return [
        numpy_helper.to_array(inits[n.input[0]])
        for n in proto.graph.node
        if n.op_type == "DequantizeLinear"
        and n.input[0] in inits
        and inits[n.input[0]].data_type == TensorProto.INT8
    ]


def test_reduce_range_keeps_every_weight_where_pairs_of_products_cannot_saturate(
    tiny_model, scene_images, tmp_path
):
    """bench.quantize --reduce-range: every int8 weight in [-64, 64], so a uint8 x int8 pair
    summed to int16 (x86 without VNNI) cannot overflow; the file says so, and still follows
    the fp32 outputs. Without it the weights use the full int8 range."""
    full, reduced = tmp_path / "full.onnx", tmp_path / "reduced.onnx"
    quantize_int8(tiny_model, full, scene_images)
    quantize_int8(tiny_model, reduced, scene_images, reduce_range=True)
    full_weights, reduced_weights = (_int8_weights(onnx.load(str(p))) for p in (full, reduced))
    assert len(reduced_weights) == len(full_weights) >= 16
    assert max(int(np.abs(w.astype(np.int16)).max()) for w in full_weights) > 64
    assert all(np.abs(w.astype(np.int16)).max() <= 64 for w in reduced_weights)
    meta = {p.key: p.value for p in onnx.load(str(reduced)).metadata_props}
    assert json.loads(meta["monopair.quantization"])["reduce_range"] is True
    model = OnnxModel(reduced)
    size = (model.layout.input_width, model.layout.input_height)
    err = output_agreement(
        OnnxModel(tiny_model), model, list(calibration_batches(scene_images, size))
    )
    assert max(_with_signal(err).values()) < 0.25
