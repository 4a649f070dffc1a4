"""Can another pair head read k^v better from a model's features? A CPU-sized probe.

``python -m bench.pair_head_probe --checkpoint runs/recovered.pt --data data/kitti_synth_v2``

The network's stride-4 feature map is computed once (frozen, cached as fp16) for the train
and val frames; candidate pair heads are trained on the train features with the training
loss (the uncertainty-aware L1 on each axis of k^v) and measured at the labelled pair
keypoints of val: median |k^v error| per axis, sigma^k coverage at 1 / 2 / 3 sigma (the raw
sigma, before any calibration scale), by the pair's 2D separation, against the error of the
two members' own centres (depth and 3D offset decoded at their keypoints). That difference
is the bar: a pair constraint that knows k^v worse cannot move a solve (model card, "Where
the 3D error comes from"). Candidates:

- ``served``: the checkpoint's own pair heads, not retrained;
- ``plain``: the network's pair heads (3x3 + 1x1 per branch) trained from scratch here: the
  control for the others, same data, iterations and schedule;
- ``context``: one trunk of dilated 3x3 convs for both pair branches (receptive field
  1 + 2 * sum(dilations) cells), the wider view a pair of cars far apart in the image needs;
- ``ends``: a diagnostic, not the paper's head: an MLP on the features at the pair keypoint
  and at both members' keypoints, i.e. what the features hold about the pair at all.

Train-time tool (needs torch); the features of train frames are the ones the network was
fitted on, so a head can overfit them: val is what is reported.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from kitti.dataset import KittiDataset
from models import geometry
from models.dataset import Frame, load_frames
from models.layout import Layout
from models.losses import gather, uncertainty_l1
from models.network import MonoPairNet, branch_head, normalize
from models.targets import in_front, object_cells, pair_targets
from models.train import load_network

CANDIDATES = ("served", "plain", "context", "ends")
DEFAULT_DILATIONS = (1, 2, 4, 8, 16)
SEPARATION_BINS = (0, 25, 50, 100, 200, 10_000)  # input pixels between the two 2D centres
BATCH = 16


@dataclass(frozen=True)
class PairSet:
    """The labelled pairs of some frames, one row each: the frame, the flat cell index of
    the pair keypoint and of its two members' keypoints, k^v (metres), the 2D separation of
    the members' box centres (input pixels) and their class id."""

    frame: NDArray[np.int64]
    keypoint: NDArray[np.int64]
    members: NDArray[np.int64]  # (M, 2)
    distance: NDArray[np.float64]  # (M, 3)
    separation: NDArray[np.float64]
    cls: NDArray[np.int64]

    def of(self, frame: int) -> NDArray[np.int64]:
        return np.flatnonzero(self.frame == frame)


def frame_pairs(frames: list[Frame], layout: Layout) -> PairSet:
    """Every labelled pair of ``frames`` by the training targets' rule (targets.pair_targets)."""
    W, d = layout.output_width, float(layout.down_ratio)
    cols: dict[str, list] = {k: [] for k in ("frame", "kp", "members", "k", "sep", "cls")}
    for n, f in enumerate(frames):
        cells = object_cells(f.objects, layout)
        pairs = pair_targets(
            f.objects, cells, in_front(*geometry.project(f.P, f.objects.center)), layout
        )
        center_2d, keypoint = cells.center, cells.keypoint
        a, b = pairs.members[:, 0], pairs.members[:, 1]
        cols["frame"].append(np.full(len(a), n))
        cols["kp"].append(pairs.keypoint[:, 1] * W + pairs.keypoint[:, 0])
        flat = keypoint[:, 1] * W + keypoint[:, 0]
        cols["members"].append(np.stack([flat[a], flat[b]], axis=1))
        cols["k"].append(pairs.distance)
        cols["sep"].append(np.linalg.norm(center_2d[a] - center_2d[b], axis=1) * d)
        cols["cls"].append(f.objects.cls[a])
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return PairSet(
        frame=cat["frame"].astype(np.int64),
        keypoint=cat["kp"].astype(np.int64),
        members=cat["members"].astype(np.int64),
        distance=cat["k"],
        separation=cat["sep"],
        cls=cat["cls"].astype(np.int64),
    )


def extract_features(
    net: MonoPairNet, frames: list[Frame], path: Path, progress: bool = True
) -> np.ndarray:
    """The network's feature map for each frame, fp16, written to ``path`` (.npy)."""
    layout = net.layout
    shape = (len(frames), net.cfg.feature_channels, layout.output_height, layout.output_width)
    out = np.lib.format.open_memmap(path, "w+", np.float16, shape)
    starts = range(0, len(frames), BATCH)
    with torch.no_grad():
        for s in tqdm(starts, desc=f"features {path.stem}", unit="batch", disable=not progress):
            batch = np.stack([f.image.transpose(2, 0, 1) for f in frames[s : s + BATCH]])
            feature = net.backbone(normalize(torch.from_numpy(batch), layout))
            out[s : s + len(batch)] = feature.numpy().astype(np.float16)
    out.flush()
    return out


class MapReadout(nn.Module):
    """A pair head on the map, read at the pair keypoint as the decoder does: two branch
    heads (``distance`` and ``sigma``, the network's layout), or one trunk whose maps are
    k^v then log sigma^k (``sigma`` None)."""

    def __init__(self, distance: nn.Module, sigma: nn.Module | None = None):
        super().__init__()
        self.distance, self.sigma = distance, sigma

    def forward(
        self, feature: torch.Tensor, keypoint: torch.Tensor, members: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.sigma is None:
            out = gather(self.distance(feature), keypoint)
            return out[..., :3], out[..., 3:]
        return gather(self.distance(feature), keypoint), gather(self.sigma(feature), keypoint)


def context_trunk(cin: int, mid: int, dilations: tuple[int, ...], cout: int) -> nn.Sequential:
    """3x3 convs of the given dilations, then a 1x1 to ``cout`` maps."""
    layers: list[nn.Module] = []
    for k, dilation in enumerate(dilations):
        conv = nn.Conv2d(cin if k == 0 else mid, mid, 3, padding=dilation, dilation=dilation)
        layers += [conv, nn.ReLU(inplace=True)]
    last = nn.Conv2d(mid, cout, 1)
    nn.init.normal_(last.weight, std=1e-3)
    nn.init.constant_(last.bias, 0.0)
    return nn.Sequential(*layers, last)


class EndsReadout(nn.Module):
    """A diagnostic, not the paper's head: k^v from the features at the pair keypoint *and*
    at both members' keypoints (a shared 3x3 conv, then an MLP on the three cells): what the
    features hold about a pair when the readout may look at both cars."""

    def __init__(self, cin: int, mid: int, sigma_channels: int):
        super().__init__()
        self.local = nn.Sequential(nn.Conv2d(cin, mid, 3, padding=1), nn.ReLU(inplace=True))
        last = nn.Linear(2 * mid, 3 + sigma_channels)
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.constant_(last.bias, 0.0)
        self.mlp = nn.Sequential(nn.Linear(3 * mid, 2 * mid), nn.ReLU(inplace=True), last)

    def forward(
        self, feature: torch.Tensor, keypoint: torch.Tensor, members: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        local = self.local(feature)
        a, b = gather(local, members[..., 0]), gather(local, members[..., 1])
        # symmetric in the two members, as k^v is
        cells = torch.cat([gather(local, keypoint), a + b, torch.abs(a - b)], dim=-1)
        out = self.mlp(cells)
        return out[..., :3], out[..., 3:]


def candidate(name: str, net: MonoPairNet, dilations: tuple[int, ...]) -> nn.Module:
    """A pair head: (feature map, pair keypoints (B, M), members' keypoints (B, M, 2)) ->
    raw (k^v, log sigma^k) per pair, (B, M, 3) and (B, M, sigma channels)."""
    sigma_channels = net.layout.branch("sigma_pair").channels
    cin, mid = net.cfg.feature_channels, net.cfg.head_channels
    if name == "served":
        return MapReadout(net.heads["pair_distance"], net.heads["sigma_pair"])
    if name == "plain":
        return MapReadout(branch_head(cin, mid, 3, 0.0), branch_head(cin, mid, sigma_channels, 0.0))
    if name == "context":
        return MapReadout(context_trunk(cin, mid, dilations, 3 + sigma_channels))
    if name == "ends":
        return EndsReadout(cin, mid, sigma_channels)
    raise ValueError(f"unknown candidate {name!r}; choose from {CANDIDATES}")


def _batch_targets(pairs: PairSet, frames: NDArray[np.int64]):
    rows = [pairs.of(int(f)) for f in frames]
    width = max(1, max(len(r) for r in rows))
    index = torch.zeros(len(frames), width, dtype=torch.long)
    members = torch.zeros(len(frames), width, 2, dtype=torch.long)
    mask = torch.zeros(len(frames), width)
    target = torch.zeros(len(frames), width, 3)
    for b, r in enumerate(rows):
        index[b, : len(r)] = torch.from_numpy(pairs.keypoint[r])
        members[b, : len(r)] = torch.from_numpy(pairs.members[r])
        mask[b, : len(r)] = 1.0
        target[b, : len(r)] = torch.from_numpy(pairs.distance[r]).float()
    return index, members, mask, target


def train_head(
    model: nn.Module,
    features: np.ndarray,
    pairs: PairSet,
    iterations: int,
    lr: float = 5e-4,
    seed: int = 0,
    progress: bool = True,
) -> list[float]:
    """Adam on the pair loss over batches of frames that have pairs, x0.1 at 80%; the
    per-iteration losses."""
    params = list(model.parameters())
    opt = torch.optim.Adam(params, lr=lr)
    with_pairs = np.unique(pairs.frame)
    rng = np.random.default_rng(seed)
    losses: list[float] = []
    model.train()
    bar = tqdm(total=iterations, desc="train pair head", disable=not progress)
    while len(losses) < iterations:
        order = rng.permutation(with_pairs)
        for s in range(0, max(len(order) - BATCH, 0) + 1, BATCH):
            if len(losses) >= iterations:
                break
            frames = np.sort(order[s : s + BATCH])
            for group in opt.param_groups:
                group["lr"] = lr * (0.1 if len(losses) >= 0.8 * iterations else 1.0)
            index, members, mask, target = _batch_targets(pairs, frames)
            feature = torch.from_numpy(features[frames].astype(np.float32))
            k_raw, log_sigma = model(feature, index, members)
            loss = uncertainty_l1(k_raw, target, log_sigma, mask)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            bar.update()
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
    bar.close()
    return losses


def predict(model: nn.Module, features: np.ndarray, pairs: PairSet) -> tuple[NDArray, NDArray]:
    """(k^v, sigma^k) of a pair head for every pair row, in row order."""
    k_all = np.zeros((len(pairs.frame), 3))
    sigma_all = np.zeros((len(pairs.frame), 3))
    model.eval()
    with torch.no_grad():
        for f in np.unique(pairs.frame):
            rows = pairs.of(int(f))
            feature = torch.from_numpy(features[f : f + 1].astype(np.float32))
            index = torch.from_numpy(pairs.keypoint[rows])[None]
            k_raw, log_sigma = model(feature, index, torch.from_numpy(pairs.members[rows])[None])
            k_all[rows] = k_raw[0].numpy()
            sigma_all[rows] = torch.exp(log_sigma)[0].numpy()
    return k_all, sigma_all


def members_distance(net: MonoPairNet, features: np.ndarray, pairs: PairSet, P: NDArray) -> NDArray:
    """k^v of the two members' own centres (the network's depth and 3D offset decoded at
    their keypoints, eq. 2) for every pair row: the bar a pair head must beat."""
    W, d = net.layout.output_width, float(net.layout.down_ratio)
    own = np.zeros((len(pairs.frame), 3))
    with torch.no_grad():
        for f in np.unique(pairs.frame):
            rows = pairs.of(int(f))
            feature = torch.from_numpy(features[f : f + 1].astype(np.float32))
            ends = torch.from_numpy(pairs.members[rows].T.reshape(-1))[None]  # all a, then b
            depth = torch.exp(-gather(net.heads["depth"](feature), ends))[0, :, 0].numpy()
            offset = gather(net.heads["offset_3d"](feature), ends)[0].numpy()
            cells = ends[0].numpy()
            u = (cells % W + offset[:, 0]) * d
            v = (cells // W + offset[:, 1]) * d
            centre = geometry.backproject(P[f], u, v, depth)
            own[rows] = geometry.pair_distance(centre[: len(rows)], centre[len(rows) :])
    return own


def pair_loss(k: NDArray, sigma: NDArray, truth: NDArray) -> float:
    """The training loss (eq. 6 per axis of k^v, averaged) of predictions: train against val
    says how much of a head's fit is memory of the frames it was fitted on."""
    return float(np.mean(np.sqrt(2.0) * np.abs(k - truth) / sigma + np.log(sigma)))


def error_table(k: NDArray, sigma: NDArray, own: NDArray, pairs: PairSet, cls: int = 0) -> dict:
    """Median |error| per axis for the head and the members' own centres, the head's
    sigma^k coverage at 1 / 2 / 3 sigma, and the z errors by 2D separation (class ``cls``)."""
    keep = pairs.cls == cls
    table: dict = {"pairs": int(keep.sum())}
    if not keep.any():
        return table
    err, own_err = np.abs(k - pairs.distance)[keep], np.abs(own - pairs.distance)[keep]
    sig = sigma[keep]
    for axis, name in enumerate("xyz"):
        e, o, s = err[:, axis], own_err[:, axis], sig[:, axis]
        table[name] = {
            "head_median_abs": round(float(np.median(e)), 3),
            "centres_median_abs": round(float(np.median(o)), 3),
            "head_closer_share": round(float(np.mean(e < o)), 3),
            "coverage_1_2_3": [round(float(np.mean(e <= n * s)), 3) for n in (1, 2, 3)],
            "median_sigma": round(float(np.median(s)), 3),
        }
    separation = pairs.separation[keep]
    table["z_by_separation"] = []
    for lo, hi in zip(SEPARATION_BINS[:-1], SEPARATION_BINS[1:], strict=True):
        sel = (separation >= lo) & (separation < hi)
        if sel.any():
            table["z_by_separation"].append({
                "input_px": [lo, hi], "pairs": int(sel.sum()),
                "head_median_abs": round(float(np.median(err[sel, 2])), 3),
                "centres_median_abs": round(float(np.median(own_err[sel, 2])), 3),
            })  # fmt: skip
    return table


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def cached_features(
    net: MonoPairNet, checkpoint: Path, data: Path, split: str, limit: int | None,
    cache: Path, progress: bool,
) -> tuple[np.ndarray, PairSet, NDArray]:  # fmt: skip
    """Frames' features, pairs and projection matrices, from ``cache`` when it holds this
    checkpoint's features of the same frames (then no image is read)."""
    count = len(KittiDataset(data).frames(split, limit))  # the frames load_frames reads
    key = {"checkpoint": _sha(checkpoint), "data": str(data), "split": split, "frames": count}
    name = f"{split}_{count}"
    meta, path = cache / f"{name}.json", cache / f"{name}_features.npy"
    table = cache / f"{name}_pairs.npz"
    if all(p.exists() for p in (meta, path, table)) and json.loads(meta.read_text()) == key:
        with np.load(table) as saved:
            pairs = PairSet(**{f.name: saved[f.name] for f in fields(PairSet)})
            return np.load(path, mmap_mode="r"), pairs, saved["P"]
    frames = load_frames(data, split, net.layout, limit, progress)
    pairs, P = frame_pairs(frames, net.layout), np.stack([f.P for f in frames])
    cache.mkdir(parents=True, exist_ok=True)
    features = extract_features(net, frames, path, progress)
    np.savez(table, P=P, **{f.name: getattr(pairs, f.name) for f in fields(PairSet)})
    meta.write_text(json.dumps(key))
    return features, pairs, P


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="e.g. monopair recover's")
    parser.add_argument("--data", type=Path, required=True, help="labelled KITTI-layout root")
    parser.add_argument("--train-split", default="train")
    parser.add_argument("--val-split", default="val")
    parser.add_argument("--train-frames", type=int, help="first N train frames (default all)")
    parser.add_argument("--val-frames", type=int, default=1000)
    parser.add_argument("--candidates", nargs="+", default=list(CANDIDATES[:3]), choices=CANDIDATES)
    parser.add_argument("--dilations", type=int, nargs="+", default=list(DEFAULT_DILATIONS))
    parser.add_argument("--iterations", type=int, default=800)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", type=Path, default=Path("data/pair_head_probe"))
    parser.add_argument("--json", type=Path, help="write the tables here")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    progress = not args.no_progress
    net, _ = load_network(args.checkpoint)
    for p in net.parameters():
        p.requires_grad_(False)
    common = (net, args.checkpoint, args.data)
    features, pairs, P = cached_features(
        *common, args.val_split, args.val_frames, args.cache, progress
    )
    own = members_distance(net, features, pairs, P)  # the same bar for every candidate
    train = None
    report: dict = {
        "checkpoint": str(args.checkpoint), "data": str(args.data),
        "val_frames": len(P), "iterations": args.iterations, "lr": args.lr,
        "seed": args.seed, "dilations": args.dilations, "candidates": {},
    }  # fmt: skip
    for name in args.candidates:
        torch.manual_seed(args.seed)  # the same initial weights in every run
        model = candidate(name, net, tuple(args.dilations))
        row: dict = {"parameters": sum(p.numel() for p in model.parameters())}
        if name != "served":
            if train is None:
                train = cached_features(
                    *common, args.train_split, args.train_frames, args.cache, progress
                )
                report["train_frames"] = len(train[2])
            tic = time.perf_counter()
            for p in model.parameters():
                p.requires_grad_(True)
            losses = train_head(model, train[0], train[1], args.iterations, args.lr, args.seed,
                                progress)  # fmt: skip
            row["train_s"] = round(time.perf_counter() - tic, 1)
            row["train_loss_last_100"] = round(float(np.mean(losses[-100:])), 4)
        k, sigma = predict(model, features, pairs)
        row["val_loss"] = round(pair_loss(k, sigma, pairs.distance), 4)
        row["car"] = error_table(k, sigma, own, pairs)
        report["candidates"][name] = row
        if "z" not in row["car"]:
            print(f"{name}: no Car pairs among the {len(P)} {args.val_split} frames")
            continue
        z = row["car"]["z"]
        print(f"{name}: car pairs {row['car']['pairs']}, median |k^v_z error| head "
              f"{z['head_median_abs']} m, centres {z['centres_median_abs']} m, "
              f"1-sigma coverage {z['coverage_1_2_3'][0]}")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
