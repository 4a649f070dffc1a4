"""Training smoke run -> ONNX export -> validated runtime: the path that makes the default model."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from models.layout import Layout
from models.runtime import ModelError, OnnxModel

pytest.importorskip("torch")


def train_smoke(data, run, epochs: int, *extra: str) -> int:
    from monopair.cli import main

    args = ["train", "--config", "configs/smoke.json", "--data", str(data), "--out", str(run)]
    return main([*args, "--epochs", str(epochs), *extra])


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """Render a few procedural frames, train the smoke config on them, export."""
    from monopair.cli import main

    root = tmp_path_factory.mktemp("smoke")
    data, run, model = root / "data", root / "run", root / "smoke.onnx"
    assert (
        main(
            [
                "synth",
                str(data),
                "--frames",
                "12",
                "--seed",
                "3",
                "--workers",
                "1",
                "--val-fraction",
                "0.25",
            ]
        )
        == 0
    )
    assert train_smoke(data, run, 2) == 0
    assert main(["export", str(run / "last.pt"), str(model)]) == 0
    return run, model


def test_training_logs_and_checkpoints(smoke_run):
    run, _ = smoke_run
    lines = (run / "log.csv").read_text().splitlines()
    header = lines[0].split(",")
    for term in ("heatmap", "depth", "offset_3d", "pair", "total"):
        assert term in header
    assert len(lines) > 2
    losses = [float(row.split(",")[header.index("total")]) for row in lines[1:]]
    assert all(np.isfinite(losses))
    assert json.loads((run / "config.json").read_text())["variant"] == "monopair"


def test_resume_continues_from_the_last_epoch(smoke_run, tmp_path):

    run, _ = smoke_run
    before = len((run / "log.csv").read_text().splitlines())
    data = run.parent / "data"
    assert train_smoke(data, run, 3, "--resume") == 0
    after = (run / "log.csv").read_text().splitlines()
    assert len(after) > before
    assert {row.split(",")[0] for row in after[before:]} == {"2"}  # only epoch index 2 was trained


def test_a_time_budget_cuts_the_run_and_its_schedule(smoke_run, tmp_path, monkeypatch):
    """``max_minutes``: the run times its first iterations, keeps the ones that fit, and the
    LR drops land at their fractions of the cut run, not of the planned one."""
    import torch

    import models.train
    from models.train import BUDGET_PROBE_ITERS, fitted_iterations
    from monopair.cli import main

    assert fitted_iterations(1000, 30, 60.0, 600.0) == 300  # 2 s each: 270 more fit
    assert fitted_iterations(100, 30, 60.0, 600.0) == 100  # never more than planned
    assert fitted_iterations(100, 30, 60.0, 10.0) == 30  # over budget: stop now
    asked = []

    def sixty(planned, done, elapsed, budget):  # as if 60 iterations fit the budget
        asked.append((planned, done, budget))
        return 60

    monkeypatch.setattr(models.train, "fitted_iterations", sixty)
    config = json.loads(Path("configs/smoke.json").read_text()) | {"max_minutes": 0.5}
    (tmp_path / "c.json").write_text(json.dumps(config))
    run, data = tmp_path / "budget", smoke_run[0].parent / "data"
    args = ["train", "--config", str(tmp_path / "c.json"), "--data", str(data), "--out", str(run)]
    assert main([*args, "--epochs", "50"]) == 0
    planned = asked[0][0]
    assert asked == [(planned, BUDGET_PROBE_ITERS, 30.0)] and planned > 60
    rows = list(csv.DictReader((run / "log.csv").open()))
    assert len(rows) == 60
    budget = torch.load(run / "last.pt", map_location="cpu", weights_only=False)["data"]
    assert budget["time_budget"]["iterations"] == 60
    assert budget["time_budget"]["planned_iterations"] == planned
    lr = [float(r["lr"]) for r in rows]  # drops at 0.65 and 0.85 of 60: iterations 39 and 51
    base = config["lr"]
    assert lr[38] == pytest.approx(base) and lr[39] == pytest.approx(0.1 * base)
    assert lr[50] == pytest.approx(0.1 * base) and lr[51] == pytest.approx(0.01 * base)


def test_a_second_stage_starts_from_the_first_stages_weights(smoke_run, tmp_path):
    import torch

    from models.losses import LossWeights
    from models.network import MonoPairNet, NetworkConfig
    from models.train import TrainConfig, init_weights

    run, _ = smoke_run
    first = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    cfg = TrainConfig.from_file("configs/smoke.json")
    net = MonoPairNet(cfg.layout(), cfg.network)
    init_weights(net, run / "last.pt")
    for name, value in net.state_dict().items():
        assert torch.equal(value, first["model"][name]), name
    wider = MonoPairNet(
        cfg.layout(), NetworkConfig.from_dict(cfg.network.to_dict() | {"head_channels": 16})
    )
    with pytest.raises(ValueError, match="only frozen_blocks may change"):
        init_weights(wider, run / "last.pt")

    config = json.loads((run / "config.json").read_text()) | {
        "init_from": str(run / "last.pt"),
        # the smoke data's own train frames stand in for pseudo-labelled real ones
        "pseudo_labels": str(run.parent / "data"),
        "pseudo_repeat": 2,
        # and for a second rendering of the same layouts
        "more_data": [str(run.parent / "data")],
        "loss_weights": {"pair": 3.0},
    }
    (tmp_path / "stage2.json").write_text(json.dumps(config))
    from monopair.cli import main

    args = ["train", "--config", str(tmp_path / "stage2.json"), "--data", str(run.parent / "data")]
    assert main([*args, "--out", str(tmp_path / "run2"), "--epochs", "1"]) == 0
    second = torch.load(tmp_path / "run2" / "last.pt", map_location="cpu", weights_only=False)
    assert second["data"]["init_from"] == str(run / "last.pt")
    assert second["epoch"] == 0  # a fresh schedule, not a resume
    pseudo = second["data"]["pseudo_labels"]
    assert pseudo["repeat"] == 2 and pseudo["frames"] == second["data"]["frames"]
    assert second["data"]["more_data"] == [
        {"root": str(run.parent / "data"), "frames": second["data"]["frames"]}
    ]
    log = (tmp_path / "run2" / "log.csv").read_text().splitlines()
    rows = log[1:]
    # the data, its second rendering and two pseudo-label copies
    assert len(rows) == 4 * second["data"]["frames"] // config["batch_size"]
    # the config's loss weights are the ones the total was summed with
    assert second["train_config"]["loss_weights"]["pair"] == 3.0
    for row in csv.DictReader(log):
        terms = {
            k: float(v) for k, v in row.items() if k not in ("epoch", "iter", "lr", "img_per_s")
        }
        weights = LossWeights(pair=3.0)
        expected = sum(getattr(weights, k) * terms[k] for k in vars(weights))
        assert terms["total"] == pytest.approx(expected, abs=1e-3)


def test_exported_model_carries_layout_and_runs(smoke_run):
    _, model_path = smoke_run
    model = OnnxModel(model_path)
    layout = Layout(input_height=96, input_width=320)
    assert model.layout == layout and model.info.metadata["layout_hash"] == layout.hash
    assert model.info.variant == "monopair" and model.info.training_focal > 0
    out = model.run(np.zeros((1, 3, 96, 320), np.uint8))
    assert out["heatmap"].shape == (1, 3, 24, 80)
    assert out["peak_indices"].shape == (1, layout.max_objects)
    assert np.all((out["heatmap"] >= 0) & (out["heatmap"] <= 1))
    assert np.all(out["depth"] > 0) and np.all(out["sigma_pair"] > 0)


def test_average_of_fine_tunes_is_their_mean_and_exports(smoke_run, tmp_path):
    """Two fine-tunes of one checkpoint average into one checkpoint whose weights are their
    mean, which exports and records its ingredients; fine-tunes of different starting points
    or a different network are refused with the reason."""
    import torch

    from models.average import average_checkpoints
    from monopair.cli import main

    run, _ = smoke_run
    base = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    paths = []
    for k in range(2):
        generator = torch.Generator().manual_seed(k)
        model = {
            name: value + torch.randn(value.shape, generator=generator)
            if value.is_floating_point()
            else value
            for name, value in base["model"].items()
        }
        data = base["data"] | {"init_from": "stage1.pt", "root": f"data/rendering_{k}"}
        paths.append(tmp_path / f"fine_tune_{k}.pt")
        torch.save(base | {"model": model, "data": data}, paths[-1])
    out = tmp_path / "average.pt"
    assert main(["average", str(out), *map(str, paths)]) == 0
    averaged = torch.load(out, map_location="cpu", weights_only=False)
    ingredients = [torch.load(p, map_location="cpu", weights_only=False)["model"] for p in paths]
    for name, value in averaged["model"].items():
        if value.is_floating_point():
            expected = 0.5 * (ingredients[0][name] + ingredients[1][name])
            torch.testing.assert_close(value, expected, msg=name)
    roots = [entry["root"] for entry in averaged["data"]["averaged_from"]]
    assert roots == ["data/rendering_0", "data/rendering_1"]
    assert main(["export", str(out), str(tmp_path / "average.onnx")]) == 0
    training_data = OnnxModel(tmp_path / "average.onnx").info.metadata["training_data"]
    assert [e["root"] for e in json.loads(training_data)["averaged_from"]] == roots

    other = torch.load(paths[1], map_location="cpu", weights_only=False)
    other["data"]["init_from"] = "another_stage.pt"
    torch.save(other, tmp_path / "other_start.pt")
    with pytest.raises(ValueError, match="only fine-tunes of one checkpoint"):
        average_checkpoints([paths[0], tmp_path / "other_start.pt"], tmp_path / "bad.pt")
    other["data"]["init_from"] = "stage1.pt"
    other["network"] = other["network"] | {"head_channels": 2 * other["network"]["head_channels"]}
    torch.save(other, tmp_path / "other_network.pt")
    with pytest.raises(ValueError, match="network"):
        average_checkpoints([paths[0], tmp_path / "other_network.pt"], tmp_path / "bad.pt")
    assert main(["average", str(tmp_path / "one.pt"), str(paths[0])]) == 2
    assert not (tmp_path / "bad.pt").exists() and not (tmp_path / "one.pt").exists()


def _fine_tune_of(base: dict, start, shift: float, path):
    """``base`` with every floating weight moved by ``shift``, saved as a fine-tune of ``start``."""
    import torch

    tuned = {k: v + shift if v.is_floating_point() else v for k, v in base["model"].items()}
    torch.save(base | {"model": tuned, "data": base["data"] | {"init_from": str(start)}}, path)
    return path


def _shifted_average(path, base: dict, shift: float) -> dict:
    """The checkpoint at ``path``, checked to be ``base`` with every floating weight + ``shift``."""
    import torch

    state = torch.load(path, map_location="cpu", weights_only=False)
    for name, value in state["model"].items():
        if value.is_floating_point():
            torch.testing.assert_close(value, base["model"][name] + shift, msg=name)
    return state


def test_a_fine_tune_averages_with_the_checkpoint_it_started_from(smoke_run, tmp_path):
    """WiSE-FT: a fine-tune and its own start average into their mean, recorded as the
    fine-tune's data; a checkpoint that is neither a fine-tune nor that start is refused."""
    import torch

    from models.average import average_checkpoints

    run, _ = smoke_run
    base = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    start = tmp_path / "start.pt"
    torch.save(base | {"data": {k: v for k, v in base["data"].items() if k != "init_from"}}, start)
    fine_tune = _fine_tune_of(base, start, 1.0, tmp_path / "fine_tune.pt")
    wise = _shifted_average(
        average_checkpoints([start, fine_tune], tmp_path / "wise.pt"), base, 0.5
    )
    assert wise["data"]["init_from"] == str(start)
    assert [e["checkpoint"] for e in wise["data"]["averaged_from"]] == [str(start), str(fine_tune)]

    stranger = tmp_path / "stranger.pt"
    torch.save(torch.load(start, map_location="cpu", weights_only=False), stranger)
    with pytest.raises(ValueError, match="only fine-tunes of one checkpoint"):
        average_checkpoints([stranger, fine_tune], tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="no init_from"):
        average_checkpoints([start, stranger], tmp_path / "bad.pt")


def test_an_average_averages_again_with_its_own_fine_tune(smoke_run, tmp_path):
    """Iterated WiSE-FT: the start may itself be a fine-tune (or an average); the average
    records the new fine-tune's data, and a sibling of the start is still refused."""
    import torch

    from models.average import average_checkpoints

    run, _ = smoke_run
    base = torch.load(run / "last.pt", map_location="cpu", weights_only=False)
    root = tmp_path / "root.pt"
    start = tmp_path / "start.pt"
    torch.save(base | {"data": base["data"] | {"init_from": str(root)}}, start)
    fine_tune = _fine_tune_of(base, start, -2.0, tmp_path / "fine_tune.pt")
    wise = _shifted_average(
        average_checkpoints([start, fine_tune], tmp_path / "wise.pt"), base, -1.0
    )
    assert wise["data"]["init_from"] == str(start)

    sibling = tmp_path / "sibling.pt"
    torch.save(base | {"data": base["data"] | {"init_from": str(root)}}, sibling)
    with pytest.raises(ValueError, match="only fine-tunes of one checkpoint"):
        average_checkpoints([sibling, fine_tune], tmp_path / "bad.pt")
    # the start's own start is in the basin too: a root (base + 4) may join the average
    rooted = {k: v + 4.0 if v.is_floating_point() else v for k, v in base["model"].items()}
    torch.save(base | {"model": rooted, "data": base["data"] | {"init_from": None}}, root)
    grand = _shifted_average(
        average_checkpoints([root, fine_tune], tmp_path / "grand.pt"), base, 1.0
    )
    assert grand["data"]["init_from"] == str(start)


def test_flip_tested_export_says_so_and_is_mirror_symmetric(smoke_run, tmp_path):
    from models.runtime import describe
    from monopair.cli import main

    run, plain_path = smoke_run
    path = tmp_path / "flip.onnx"
    assert main(["export", str(run / "last.pt"), str(path), "--flip-test"]) == 0
    model, plain = OnnxModel(path), OnnxModel(plain_path)
    assert model.info.flip_test and describe(model.info)["flip_test"] is True
    assert not plain.info.flip_test and describe(plain.info)["flip_test"] is False
    image = np.random.default_rng(0).integers(0, 255, (1, 3, 96, 320), dtype=np.uint8)
    heat = model.run(image)["heatmap"]
    heat_of_mirror = model.run(np.ascontiguousarray(image[..., ::-1]))["heatmap"]
    np.testing.assert_allclose(heat_of_mirror, heat[..., ::-1], atol=1e-5)


def _rewrite_layout(src, dst, edit):
    proto = onnx.load(str(src))
    for prop in proto.metadata_props:
        if prop.key == "monopair.layout":
            raw = json.loads(prop.value)
            edit(raw)
            prop.value = json.dumps(raw, sort_keys=True, separators=(",", ":"))
    onnx.save(proto, str(dst))


def test_layout_mismatch_is_refused_naming_the_branch(smoke_run, tmp_path):
    _, model_path = smoke_run

    def shrink_depth(raw):
        next(b for b in raw["branches"] if b["name"] == "depth")["channels"] = 2

    bad = tmp_path / "bad.onnx"
    _rewrite_layout(model_path, bad, shrink_depth)
    with pytest.raises(ModelError, match="branch 'depth'"):
        OnnxModel(bad)


def test_missing_and_corrupt_models_are_refused(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        OnnxModel(tmp_path / "nope.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x01garbage")
    with pytest.raises(ModelError, match="cannot load model"):
        OnnxModel(corrupt)


def test_runtime_and_pipeline_never_import_torch():
    code = "import sys, monopair.pipeline, models.runtime, models.decode, solver.refine; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_recovered_checkpoint_exports_back_to_the_same_model(smoke_run, tmp_path):
    """export -> recover -> export: the shipped file is enough to start a new stage from."""
    import torch

    from models.recover import recover_network
    from models.train import init_weights, load_network
    from monopair.cli import main

    run, plain_path = smoke_run
    flip = tmp_path / "flip.onnx"
    assert main(["export", str(run / "last.pt"), str(flip), "--flip-test"]) == 0
    ckpt, again = tmp_path / "recovered.pt", tmp_path / "again.onnx"
    assert main(["recover", str(flip), "--out", str(ckpt)]) == 0
    assert main(["export", str(ckpt), str(again), "--flip-test"]) == 0
    image = np.random.default_rng(1).integers(0, 255, (1, 3, 96, 320), dtype=np.uint8)
    want, got = OnnxModel(flip).run(image), OnnxModel(again).run(image)
    for branch in Layout(input_height=96, input_width=320).branches:
        np.testing.assert_allclose(got[branch.name], want[branch.name], rtol=1e-4, atol=1e-4)
    assert OnnxModel(again).info.metadata["network"] == OnnxModel(flip).info.metadata["network"]
    net, state = load_network(ckpt)
    assert state["data"]["recovered_from"]["model"] == "flip.onnx"
    with pytest.raises(ValueError, match="without --frames"):
        init_weights(net, ckpt)  # identity BatchNorms would break a training-mode pass
    frames_dir = run.parent / "data" / "training" / "image_2"
    assert main(["recover", str(flip), "--out", str(ckpt), "--frames", str(frames_dir)]) == 0
    init_weights(net, ckpt)  # with statistics, a later stage's init_from accepts it

    # With BatchNorm statistics measured on frames, a training-mode pass over those frames
    # (batch statistics) stays close to the eval output, so training resumes where it was.
    frames = torch.from_numpy(image).repeat(4, 1, 1, 1)
    frames[1:] = torch.from_numpy(np.random.default_rng(2).integers(0, 255, (3, 3, 96, 320)))
    net = recover_network(OnnxModel(plain_path), frames)
    from models.network import normalize

    with torch.no_grad():
        x = normalize(frames, net.layout)
        evaluated = net.eval().backbone(x)
        trained = net.train().backbone(x)
        identity = recover_network(OnnxModel(plain_path))
        untouched = identity.train().backbone(x)
    scale = float(evaluated.abs().max())
    assert float((trained - evaluated).abs().max()) < 1e-3 * scale
    assert float((untouched - evaluated).abs().max()) > 1e-2 * scale  # what the statistics fix


def test_recovery_refuses_a_model_its_metadata_does_not_describe(smoke_run, tmp_path):
    from models.recover import RecoveryError, recover

    _, model_path = smoke_run
    proto = onnx.load(str(model_path))
    for prop in proto.metadata_props:
        if prop.key == "monopair.network":
            network = json.loads(prop.value)
            network["blocks"] = [2, 1, 1, 1]
            prop.value = json.dumps(network)
    bad = tmp_path / "other_network.onnx"
    onnx.save(proto, str(bad))
    with pytest.raises(RecoveryError, match="convs in the graph"):
        recover(bad, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()
