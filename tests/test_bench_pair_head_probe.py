"""bench.pair_head_probe: its pairs are the training targets' pairs, a head trained on features
that carry k^v learns it, the error table counts what it says, and the command runs end to end
(and reuses its feature cache)."""

import json

import numpy as np
import pytest

from models.dataset import load_frames
from models.layout import Layout
from models.targets import encode

torch = pytest.importorskip("torch")

from bench.pair_head_probe import (  # noqa: E402
    PairSet,
    candidate,
    error_table,
    frame_pairs,
    main,
    pair_loss,
    train_head,
)
from models.losses import uncertainty_l1  # noqa: E402
from models.network import MonoPairNet, NetworkConfig  # noqa: E402

LAYOUT = Layout(input_height=64, input_width=192)
TINY = NetworkConfig(
    widths=(8, 8, 16, 16), blocks=(1, 1, 1, 1), feature_channels=8, head_channels=4
)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    from monopair.cli import main as cli

    root = tmp_path_factory.mktemp("probe") / "data"
    args = ["synth", str(root), "--frames", "8", "--seed", "3", "--workers", "1"]
    assert cli([*args, "--val-fraction", "0.5"]) == 0
    return root


@pytest.fixture(scope="module")
def tiny_checkpoint(rendered):
    torch.manual_seed(0)
    net = MonoPairNet(LAYOUT, TINY, pretrained=False)
    path = rendered.parent / "tiny.pt"
    torch.save(
        {"layout": LAYOUT.to_json(), "network": TINY.to_dict(), "model": net.state_dict()}, path
    )
    return path


def test_the_pairs_are_the_training_targets_pairs(rendered):
    frames = load_frames(rendered, None, LAYOUT, progress=False)
    pairs = frame_pairs(frames, LAYOUT)
    assert len(pairs.frame) > 0
    for n, frame in enumerate(frames):
        t = encode(frame.objects, frame.P, LAYOUT)
        rows = pairs.of(n)
        m = int(t["pair_mask"].sum())
        assert len(rows) == m
        assert np.array_equal(pairs.keypoint[rows], t["pair_index"][:m])
        np.testing.assert_allclose(pairs.distance[rows], t["pair_distance"][:m], atol=1e-4)
        # the members' keypoints are the objects' own target cells, and not the pair's
        assert set(pairs.members[rows].ravel()) <= set(t["index"][t["mask"] > 0])


def _pairs(k, frames=None, separation=None, cls=None):
    n = len(k)
    return PairSet(
        frame=np.arange(n) if frames is None else frames, keypoint=np.zeros(n, np.int64),
        members=np.zeros((n, 2), np.int64), distance=np.asarray(k, float),
        separation=np.full(n, 10.0) if separation is None else separation,
        cls=np.zeros(n, np.int64) if cls is None else cls,
    )  # fmt: skip


def test_error_table_compares_the_head_with_the_centres_and_counts_coverage():
    truth = np.array([[1.0, 0.1, 2.0], [2.0, 0.2, 4.0], [3.0, 0.3, 6.0], [0.5, 0.1, 1.0]])
    pairs = _pairs(truth, separation=np.array([10.0, 30.0, 60.0, 10.0]), cls=np.array([0, 0, 0, 1]))
    head = truth + np.array([0.0, 0.0, 1.0])  # z off by 1 m
    own = truth + np.array([0.0, 0.0, 3.0])  # z off by 3 m
    sigma = np.array([[1.0, 1.0, 2.0], [1.0, 1.0, 0.6], [1.0, 1.0, 0.4], [1.0, 1.0, 1.0]])
    table = error_table(head, sigma, own, pairs)
    assert table["pairs"] == 3  # the Cyclist-class row is left out
    assert table["z"]["head_median_abs"] == 1.0 and table["z"]["centres_median_abs"] == 3.0
    assert table["z"]["head_closer_share"] == 1.0
    # |error| 1 within 1 sigma for 2.0 only, within 2 sigma for 2.0 and 0.6, 3 sigma all
    assert table["z"]["coverage_1_2_3"] == [round(1 / 3, 3), round(2 / 3, 3), 1.0]
    assert [b["pairs"] for b in table["z_by_separation"]] == [1, 1, 1]
    assert error_table(head, sigma, own, pairs, cls=2) == {"pairs": 0}


def test_pair_loss_is_the_training_loss():
    rng = np.random.default_rng(1)
    k, truth = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    sigma = rng.uniform(0.2, 3.0, (7, 3))
    expected = uncertainty_l1(
        torch.from_numpy(k)[None], torch.from_numpy(truth)[None],
        torch.log(torch.from_numpy(sigma))[None], torch.ones(1, 7, dtype=torch.float64),
    )  # fmt: skip
    assert pair_loss(k, sigma, truth) == pytest.approx(float(expected))


def test_a_head_trained_on_features_that_carry_k_learns_it():
    """Features whose channels hold each frame's k^v: the plain head's error must fall far
    below what it starts at (a head that cannot learn fails this)."""
    rng = np.random.default_rng(0)
    n, H, W = 48, 6, 10
    truth = rng.uniform(0.5, 4.0, (n, 3))
    features = np.zeros((n, 8, H, W), np.float32)
    features[:, :3] = truth[:, :, None, None]
    pairs = _pairs(truth)
    net = MonoPairNet(LAYOUT, TINY, pretrained=False)
    model = candidate("plain", net, (1,))

    def error():
        index, members = torch.zeros(n, 1, dtype=torch.long), torch.zeros(n, 1, 2, dtype=torch.long)
        with torch.no_grad():
            k, _ = model(torch.from_numpy(features), index, members)
        return float(np.median(np.abs(k[:, 0].numpy() - truth)))

    before = error()
    losses = train_head(model, features, pairs, iterations=300, lr=1e-2, progress=False)
    assert error() < 0.25 * before
    assert np.mean(losses[-20:]) < np.mean(losses[:20])


def test_candidates_are_what_they_say():
    torch.manual_seed(0)  # its random weights and features, whatever ran before it
    net = MonoPairNet(LAYOUT, TINY, pretrained=False)
    served = candidate("served", net, (1,))
    assert served.distance is net.heads["pair_distance"]  # the checkpoint's own, not a copy
    row = torch.arange(8 * 48, 9 * 48)[None]  # every cell of row 8 as a pair keypoint
    members = torch.stack([row, row], dim=-1)
    blank = torch.zeros(1, 8, 16, 48)
    for name in ("plain", "context", "ends"):
        k, log_sigma = candidate(name, net, (1, 2, 4))(blank, row, members)
        assert k.shape == (1, 48, 3) and log_sigma.shape == (1, 48, 3)
    # the context trunk's receptive field: a point 1 + 2 * (1 + 2 + 4) = 15 cells wide
    context = candidate("context", net, (1, 2, 4))
    for p in context.parameters():
        torch.nn.init.constant_(p, 0.1)
    impulse = blank.clone()
    impulse[0, :, 8, 24] = 1.0
    changed = context(impulse, row, members)[0][0, :, 0] != context(blank, row, members)[0][0, :, 0]
    reach = changed.nonzero()[:, 0]
    assert reach.min() == 24 - 7 and reach.max() == 24 + 7
    # the diagnostic reads both members, symmetrically, far outside any head's view
    ends = candidate("ends", net, (1,))
    for p in ends.parameters():
        torch.nn.init.uniform_(p, -0.5, 0.5)
    far = torch.tensor([[[8 * 48 + 2, 8 * 48 + 45]]])
    mid = torch.tensor([[8 * 48 + 24]])
    feature = torch.randn(1, 8, 16, 48)
    k, _ = ends(feature, mid, far)
    assert torch.allclose(k, ends(feature, mid, far.flip(-1))[0])
    moved = feature.clone()
    moved[0, :, 8, 45] += 1.0  # at member b only
    assert not torch.allclose(k, ends(moved, mid, far)[0])
    with pytest.raises(ValueError, match="unknown candidate"):
        candidate("wide", net, (1,))


def test_the_command_reports_every_candidate_and_reuses_its_cache(
    rendered, tiny_checkpoint, tmp_path, monkeypatch
):
    cache, out = tmp_path / "cache", tmp_path / "probe.json"
    args = ["--checkpoint", str(tiny_checkpoint), "--data", str(rendered), "--iterations", "3",
            "--dilations", "1", "2", "--cache", str(cache), "--json", str(out), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    report = json.loads(out.read_text())
    assert set(report["candidates"]) == {"served", "plain", "context"}
    assert report["train_frames"] == 4 and report["val_frames"] == 4
    for name, row in report["candidates"].items():
        assert ("train_s" in row) == (name != "served")
        assert np.isfinite(row["val_loss"])
        assert row["car"]["pairs"] >= 0
    features = cache / "val_4_features.npy"
    stamp, first = features.stat().st_mtime_ns, report["candidates"]["served"]
    monkeypatch.setattr(
        "bench.pair_head_probe.load_frames", lambda *a, **k: pytest.fail("images read again")
    )
    assert main([*args, "--candidates", "served"]) == 0
    assert features.stat().st_mtime_ns == stamp  # same checkpoint and frames: not recomputed
    again = json.loads(out.read_text())["candidates"]
    assert set(again) == {"served"} and again["served"]["car"] == first["car"]
