"""``monopair average OUT CKPT CKPT [CKPT ...]``: the uniform weight average of fine-tunes
that share one starting point (a "model soup", Wortsman et al., ICML 2022), or of a fine-tune
and the checkpoint it started from (WiSE-FT, Wortsman et al., CVPR 2022: robust to a shift of
appearance).

Fine-tunes of one checkpoint on different renderings stay in one basin of the loss, so their
mean is a network too, usually better than each (measured in the model card). Checkpoints
from different starting points, layouts, networks or training cameras are refused.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from .network import NetworkConfig


def lineage(start: str | Path, loaded: dict[Path, dict] | None = None) -> list[Path]:
    """``start`` and the checkpoints it descends from through ``init_from``, as far as their
    files are on disk: one basin of the loss, all of them. ``loaded``: states already read,
    by resolved path, not read again."""
    loaded = loaded or {}
    chain: list[Path] = []
    path: Path | None = Path(start).resolve()
    while path is not None and path.is_file() and path not in chain:
        chain.append(path)
        state = loaded.get(path) or torch.load(path, map_location="cpu", weights_only=False)
        parent = state["data"].get("init_from")
        path = None if parent is None else Path(parent).resolve()
    return chain or [Path(start).resolve()]


def _check_ingredients(paths: list[Path], states: list[dict]) -> int:
    """Refuse what does not average into a working network; the index of the first fine-tune
    (whose data and training config the average records). An ingredient that another one
    started from is that start (it may be a fine-tune or an average itself: WiSE-FT again);
    the start's own ancestors (``lineage``) may join too."""
    starts = {
        Path(s["data"]["init_from"]).resolve()
        for s in states
        if s["data"].get("init_from") is not None
    }
    tuned = [
        n
        for n, (path, state) in enumerate(zip(paths, states, strict=True))
        if state["data"].get("init_from") is not None and path.resolve() not in starts
    ]
    if not tuned:
        raise ValueError(f"{paths[0]}: no init_from; average fine-tunes of one checkpoint")
    first, name = states[tuned[0]], paths[tuned[0]]
    start = first["data"]["init_from"]
    ancestors = lineage(start, {p.resolve(): s for p, s in zip(paths, states, strict=True)})
    for path, state in zip(paths, states, strict=True):
        if state["layout_hash"] != first["layout_hash"]:
            raise ValueError(f"{path}: layout {state['layout_hash']} differs from {name}'s")
        if NetworkConfig.from_dict(state["network"]) != NetworkConfig.from_dict(first["network"]):
            raise ValueError(f"{path}: network {state['network']} differs from {name}'s")
        own = state["data"].get("init_from")
        if own != start and path.resolve() not in ancestors:
            raise ValueError(
                f"{path}: started from {own}, {name} from {start}: "
                "only fine-tunes of one checkpoint (and that checkpoint, and those it "
                "descends from) average into a working network"
            )
        focal, theirs = first["data"]["training_focal"], state["data"]["training_focal"]
        if abs(theirs - focal) > 1e-6 * focal:
            raise ValueError(f"{path}: training focal {theirs} differs from {name}'s {focal}")
    return tuned[0]


def average_checkpoints(paths: list[str | Path], out: str | Path) -> Path:
    """Write the mean of ``paths``' weights (floating tensors; integer buffers such as
    BatchNorm's batch counter come from the first fine-tune) as a checkpoint at ``out``; its
    ``data`` is the first fine-tune's and records the ingredients."""
    ingredients = [Path(p) for p in paths]
    if len(ingredients) < 2:
        raise ValueError(f"average needs two or more checkpoints, got {len(ingredients)}")
    states = [torch.load(p, map_location="cpu", weights_only=False) for p in ingredients]
    first = states[_check_ingredients(ingredients, states)]
    model = {
        name: torch.stack([s["model"][name] for s in states]).mean(dim=0)
        if value.is_floating_point()
        else value
        for name, value in first["model"].items()
    }
    data = dict(first["data"])
    data["averaged_from"] = [
        {
            "checkpoint": str(path),
            "root": state["data"].get("root"),
            "more_data": [m["root"] for m in state["data"].get("more_data", [])],
            "seed": state["train_config"].get("seed"),
        }
        for path, state in zip(ingredients, states, strict=True)
    ]
    state = dict(first, model=model, optimizer={}, data=data)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(out)
    return out


def run(args: argparse.Namespace) -> int:
    out = average_checkpoints(args.checkpoints, args.out)
    print(f"wrote {out}: the mean of {len(args.checkpoints)} checkpoints")
    return 0
