"""The single source of truth for the MonoPair head layout (paper section 3, Figure 1).

Training, export and serving all read this: the branch names, channels and activations,
the class list, the network input size, the down ratio and the image normalization.
The layout is serialised to JSON and hashed; the hash travels in checkpoints and in the
ONNX metadata, and loaders refuse a model whose layout differs from the code's.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist")


@dataclass(frozen=True)
class Branch:
    """One dense output branch: ``channels`` maps of the feature-map size.

    ``activation`` is applied inside the exported graph, so ONNX outputs are in the units
    the decoder expects:
    - ``sigmoid``: heatmap probabilities;
    - ``inverse_sigmoid_depth``: z = 1 / sigmoid(x) - 1, metres (paper section 3.2);
    - ``exp``: positive values (the uncertainty branches, sigma = exp(x));
    - ``identity``: raw regression (sizes and offsets in feature cells, dims and k^v in metres,
      MultiBin scalars).
    """

    name: str
    channels: int
    activation: str
    group: str  # "2d", "3d" or "pair"


# Paper Figure 1: 3 branches for 2D detection, 6 for 3D detection, 2 for pairs.
BRANCHES: tuple[Branch, ...] = (
    Branch("heatmap", len(CLASSES), "sigmoid", "2d"),
    Branch("box_size", 2, "identity", "2d"),  # (w^b, h^b), feature cells
    Branch("offset_2d", 2, "identity", "2d"),  # (delta^u, delta^v), keypoint -> 2D box centre
    Branch("depth", 1, "inverse_sigmoid_depth", "3d"),  # z, metres
    Branch("offset_3d", 2, "identity", "3d"),  # (Delta^u, Delta^v), keypoint -> projected 3D centre
    Branch("dimensions", 3, "identity", "3d"),  # (h, w, l), metres
    Branch("orientation", 8, "identity", "3d"),  # MultiBin, two bins
    Branch("sigma_depth", 1, "exp", "3d"),  # sigma^z, metres
    Branch("sigma_offset_3d", 1, "exp", "3d"),  # sigma^uv, feature cells
    Branch("pair_distance", 3, "identity", "pair"),  # k^v = |R(gamma)(c_i - c_j)|, metres
    Branch("sigma_pair", 3, "exp", "pair"),  # sigma^k per axis of k^v, metres (issue 14)
)

# How a flip-tested model (``monopair export --flip-test``) reads the mirrored image's maps,
# flipped back left-right, as predictions for the image (training flips too, paper section
# 4.1, with u' = W - 1 - u). Scores, sizes, depth, dimensions, the sigmas and k^v
# (|R(gamma)(c_i - c_j)| per axis) do not change under x -> -x. These do:
# - channel 0 of the offsets is an x position in the cell, which the mirror reflects;
MIRROR_X_POSITION = frozenset({"offset_2d", "offset_3d"})
# - alpha -> pi - alpha keeps each MultiBin bin (centres -pi/2, pi/2) and negates its
#   residual: the channels of the residuals' sines change sign (targets.decode_orientation).
MIRROR_NEGATED: dict[str, tuple[int, ...]] = {"orientation": (2, 6)}

# sigma_pair channels a model may have: 3 = one sigma per axis of k^v (the default, since the
# pair head's error along the pair's z axis is ~3x its x error), 1 = the paper's scalar sigma^k.
PAIR_SIGMA_CHANNELS = (1, 3)


def branches_with_pair_sigma(channels: int) -> tuple[Branch, ...]:
    """The branch list with ``channels`` sigma_pair maps (the paper's scalar when 1)."""
    if channels not in PAIR_SIGMA_CHANNELS:
        raise ValueError(f"sigma_pair channels must be one of {PAIR_SIGMA_CHANNELS}")
    return tuple(
        Branch(b.name, channels, b.activation, b.group) if b.name == "sigma_pair" else b
        for b in BRANCHES
    )


ACTIVATIONS = frozenset({"sigmoid", "inverse_sigmoid_depth", "exp", "identity"})


@dataclass(frozen=True)
class Layout:
    """Everything training, export and serving must agree on."""

    input_height: int = 192
    input_width: int = 640
    down_ratio: int = 4
    classes: tuple[str, ...] = CLASSES
    branches: tuple[Branch, ...] = BRANCHES
    # Image normalization applied to RGB in [0, 1]: (x - mean) / std. EfficientNet-Lite's
    # (TensorFlow) convention, (x - 127) / 128 in 0-255 units, which its ImageNet weights expect.
    mean: tuple[float, float, float] = (127 / 255, 127 / 255, 127 / 255)
    std: tuple[float, float, float] = (128 / 255, 128 / 255, 128 / 255)
    max_objects: int = 64  # top-K kept by the in-graph peak extraction
    # 2: TF-Lite normalisation and per-axis sigma_pair (1: ImageNet mean/std, scalar sigma^k)
    schema_version: int = field(default=2)

    def __post_init__(self) -> None:
        if self.input_height % self.down_ratio or self.input_width % self.down_ratio:
            raise ValueError("input size must be a multiple of the down ratio")
        for branch in self.branches:
            if branch.activation not in ACTIVATIONS:
                raise ValueError(f"branch {branch.name}: unknown activation {branch.activation}")

    @property
    def output_height(self) -> int:
        return self.input_height // self.down_ratio

    @property
    def output_width(self) -> int:
        return self.input_width // self.down_ratio

    def branch(self, name: str) -> Branch:
        for branch in self.branches:
            if branch.name == name:
                return branch
        raise KeyError(f"no branch named {name!r}")

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no whitespace): what is hashed and embedded."""
        return json.dumps(asdict(self), sort_keys=True, separators=(",", ":"))

    @property
    def hash(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    @classmethod
    def from_json(cls, text: str) -> Layout:
        raw = json.loads(text)
        raw["classes"] = tuple(raw["classes"])
        raw["branches"] = tuple(Branch(**b) for b in raw["branches"])
        raw["mean"] = tuple(raw["mean"])
        raw["std"] = tuple(raw["std"])
        return cls(**raw)


class LayoutMismatch(ValueError):
    """A model's layout differs from the code's; the message names what differs."""


def layout_differences(expected: Layout, found: Layout) -> list[str]:
    """Human-readable differences between two layouts, branch by branch."""
    diffs: list[str] = []
    exp_branches = {b.name: b for b in expected.branches}
    got_branches = {b.name: b for b in found.branches}
    for name in exp_branches.keys() - got_branches.keys():
        diffs.append(f"branch {name!r} missing from the model")
    for name in got_branches.keys() - exp_branches.keys():
        diffs.append(f"branch {name!r} unknown to the code")
    for name in exp_branches.keys() & got_branches.keys():
        e, g = exp_branches[name], got_branches[name]
        if name == "sigma_pair" and g.channels in PAIR_SIGMA_CHANNELS:
            e = Branch(e.name, g.channels, e.activation, e.group)  # both forms are served
        if e != g:
            diffs.append(
                f"branch {name!r}: code has {e.channels} ch/{e.activation}, "
                f"model has {g.channels} ch/{g.activation}"
            )
    for attr in ("classes", "down_ratio", "mean", "std", "schema_version", "max_objects"):
        if getattr(expected, attr) != getattr(found, attr):
            diffs.append(f"{attr}: code {getattr(expected, attr)}, model {getattr(found, attr)}")
    return diffs


def check_compatible(expected: Layout, found: Layout) -> None:
    """Raise LayoutMismatch naming each difference (input size may differ per model)."""
    diffs = layout_differences(expected, found)
    if diffs:
        raise LayoutMismatch("model layout does not match the code: " + "; ".join(sorted(diffs)))
