"""Both backbones give stride-4 maps for every branch and export to plain ONNX."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from models.export import DeployModel, output_names  # noqa: E402
from models.layout import Layout  # noqa: E402
from models.network import MonoPairNet, NetworkConfig  # noqa: E402


@pytest.mark.parametrize(
    "cfg",
    [NetworkConfig(backbone="dla34", head_channels=256), NetworkConfig(head_channels=32)],
    ids=["dla34", "lite"],
)
def test_backbone_stride_4_and_plain_onnx(cfg, tmp_path):
    import onnx
    import onnxruntime as ort

    layout = Layout(input_height=64, input_width=192)
    net = MonoPairNet(layout, cfg).eval()
    model = DeployModel(net).eval()
    image = torch.randint(0, 255, (1, 3, 64, 192), dtype=torch.uint8)
    with torch.no_grad():
        raw = net(image.float())
        want = model(image)
    for branch in layout.branches:
        assert tuple(raw[branch.name].shape) == (1, branch.channels, 16, 48)
    path = tmp_path / f"{cfg.backbone}.onnx"
    names = output_names(layout)
    torch.onnx.export(
        model,
        (image,),
        str(path),
        input_names=["image"],
        output_names=names,
        opset_version=17,
        dynamo=False,
    )
    ops = {node.op_type for node in onnx.load(str(path)).graph.node}
    assert "DeformConv" not in ops  # plain convolutions only
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        names, {"image": image.numpy()}
    )
    heat = names.index("heatmap")
    np.testing.assert_allclose(got[heat], want[heat].numpy(), atol=1e-4)
