"""``monopair SUBCOMMAND ...``: argument parsing only; each handler is imported lazily, so
``monopair serve`` never imports torch and ``monopair --help`` is instant."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from typing import Any

Handler = Callable[[argparse.Namespace], int]


def _lazy(target: str) -> Handler:
    module, _, func = target.partition(":")

    def run(args: argparse.Namespace) -> int:
        return int(getattr(importlib.import_module(module), func)(args) or 0)

    return run


def _stats(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("stats", help="objects / pairs / paired objects per class (paper Table 1)")
    p.add_argument("data", help="KITTI-layout root (holds training/label_2)")
    p.add_argument("--split", default=None, help="ImageSets name or file (default: all labels)")
    p.set_defaults(handler=_lazy("monopair.commands:stats"))


def _synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a KITTI-layout data set (real layouts or procedural)")
    p.add_argument("out", help="output root (gets training/{image_2,label_2,calib}, ImageSets)")
    p.add_argument("--layouts", default=None, help="KITTI root whose labels + calibs to render")
    p.add_argument("--frames", type=int, default=200, help="procedural frames (without --layouts)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="rendering processes")
    p.add_argument("--limit", type=int, default=None, help="render only the first N layouts")
    p.add_argument(
        "--style", choices=("flat", "textured", "detailed"), default="flat",
        help="render style (synth/style.py): flat = style 1, textured = style 2, "
        "detailed = style 3 (style 2 with real-looking car shapes and contact shadows)",
    )  # fmt: skip
    p.add_argument("--split", default=None, help="with --layouts: only this ImageSets split")
    p.add_argument("--focal", type=float, default=721.5377, help="procedural focal length (px)")
    p.add_argument("--image-size", type=_image_size, default=(1242, 375), help="procedural WxH")
    p.add_argument("--camera-height", type=float, default=1.65, help="procedural, metres")
    p.add_argument("--val-fraction", type=float, default=0.5, help="procedural val share")
    p.set_defaults(handler=_lazy("synth.make:main"))


def _image_size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    try:
        size = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be WxH, got {text!r}") from None
    if min(size) < 16:
        raise argparse.ArgumentTypeError(f"image size too small: {text!r}")
    return size


def _train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train MonoPairNet on a KITTI-layout directory (needs the train extra)"
    )
    p.add_argument("--config", required=True, help="JSON training config (configs/lite.json, ...)")
    p.add_argument("--data", required=True, help="KITTI-layout root with training/image_2")
    p.add_argument("--out", required=True, help="run directory: checkpoints, log.csv, config.json")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument(
        "--max-frames", type=int, default=None, help="use only the first N frames (smoke runs)"
    )
    p.add_argument("--variant", choices=("baseline", "sigma", "monopair"), default=None)
    p.add_argument("--split", default=None, help="ImageSets name or file (default from config)")
    p.add_argument(
        "--init-from",
        default=None,
        help="start from this checkpoint's weights (config's init_from)",
    )
    p.add_argument(
        "--max-minutes",
        type=float,
        default=None,
        help="wall-clock budget of the training loop; the LR schedule is cut to fit (config's)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.set_defaults(handler=_lazy("models.train:run"))


def _export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to ONNX (needs the train extra)")
    p.add_argument("checkpoint", help="a checkpoint written by monopair train (last.pt)")
    p.add_argument("out", help="output .onnx path")
    p.add_argument(
        "--flip-test",
        action="store_true",
        help="average the image's and its mirror's maps inside the graph (2x the inference)",
    )
    p.set_defaults(handler=_lazy("models.export:run"))


def _average(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "average", help="average fine-tunes of one checkpoint into one (needs the train extra)"
    )
    p.add_argument("out", help="output checkpoint (.pt), for monopair export")
    p.add_argument("checkpoints", nargs="+", help="checkpoints written by monopair train")
    p.set_defaults(handler=_lazy("models.average:run"))


def _recover(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "recover",
        help="a training checkpoint from an exported ONNX model (needs the train extra)",
    )
    p.add_argument("model", help="an fp32 ONNX file written by monopair export")
    p.add_argument("--out", required=True, help="output checkpoint (.pt), for init_from")
    p.add_argument(
        "--frames",
        default=None,
        help="folder of training images whose conv outputs give the BatchNorm statistics "
        "(without: identity BatchNorms, exact in eval mode only)",
    )
    p.add_argument("--limit", type=int, default=64, help="use the first N images of --frames")
    p.set_defaults(handler=_lazy("models.recover:run"))


def _detect(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="3D detection on images or a KITTI-layout directory")
    p.add_argument("images", nargs="*", help="JPEG/PNG files (all seen by the same camera)")
    p.add_argument("--calib", help="KITTI calib file for the images")
    p.add_argument("--P2", help="a KITTI 'P2: ...' line or 12 numbers (or 9 for K)")
    p.add_argument("--data", help="KITTI-layout root: each frame with its own calib")
    p.add_argument("--split", default=None, help="with --data: ImageSets name or file")
    p.add_argument(
        "--shard", type=_shard, default=None, metavar="I/N",
        help="with --data: only shard I of N (frames I, I+N, ...), e.g. a Kubernetes "
        "Indexed Job's $JOB_COMPLETION_INDEX/N",
    )  # fmt: skip
    p.add_argument("--video", help="a video file or a folder of frames: write --out OUT.mp4")
    p.add_argument("--fov", type=float, default=None, help="with --video and no calib: degrees")
    p.add_argument("--out", help="directory for NNNNNN.txt / .json, or the --video MP4")
    p.add_argument("--format", choices=("kitti", "json"), default="kitti")
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded one)")
    p.add_argument(
        "--score-threshold", type=float, default=None, help="default: the model's recommendation"
    )
    refine = p.add_mutually_exclusive_group()
    refine.add_argument("--no-refine", action="store_true", help="skip the pair-graph refinement")
    refine.add_argument(
        "--refine", action="store_true", help="force the refinement (default: the model's choice)"
    )
    p.add_argument(
        "--focal-correction", action="store_true", help="scale depth by fx / training fx"
    )
    p.add_argument(
        "--depth-scale", type=float, default=None,
        help="depth x this, 2D box size / this (default: the model's, for real photographs; "
        "1 for renderings)",
    )  # fmt: skip
    p.add_argument(
        "--render", default=None, help="also write drawings (3D boxes + bird's-eye view) here"
    )
    p.set_defaults(handler=_lazy("monopair.commands:detect"))


def _eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="KITTI AP (bbox/bev/3d/aos, AP11 + AP40), devkit rules")
    p.add_argument("--gt", required=True, help="ground-truth label directory (NNNNNN.txt)")
    p.add_argument("--pred", required=True, help="prediction directory (no file: no detections)")
    p.add_argument("--split", default=None, help="file of frame ids (default: every gt file)")
    p.add_argument("--json", default=None, help="also write the AP report (percent) here")
    p.set_defaults(handler=_lazy("kitti.evaluate:eval_command"))


def _adapt_bn(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adapt-bn", help="re-estimate BatchNorm statistics on unlabelled real frames (AdaBN)"
    )
    p.add_argument("checkpoint", help="a checkpoint written by monopair train")
    p.add_argument("--real", required=True, help="folder of unlabelled real frames")
    p.add_argument("--out", required=True, help="the adapted checkpoint")
    p.set_defaults(handler=_lazy("models.adapt:run"))


def _pseudo_label(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pseudo-label",
        help="unlabelled real frames -> a KITTI-layout set of the model's confident "
        "detections, for self-training (TrainConfig.pseudo_labels)",
    )
    p.add_argument("images", help="folder of unlabelled real frames (searched recursively)")
    p.add_argument("--calib", required=True, help="KITTI calib file of the frames")
    p.add_argument("--out", required=True, help="output root (training/, ImageSets/train.txt)")
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded one)")
    p.add_argument("--keep", type=float, default=0.25, help="score of a pseudo label")
    p.add_argument("--ignore", type=float, default=0.1, help="DontCare from here up to --keep")
    p.add_argument("--nms-iou", type=float, default=0.5, help="class-wise 2D NMS IoU")
    p.set_defaults(handler=_lazy("monopair.pseudo_label:main"))


def _adapt_depth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adapt-depth",
        help="measure the depth scale of real photographs from the camera height on unlabelled "
        "frames and write it into the model's metadata",
    )
    p.add_argument("model", help="ONNX model (rewritten unless --out)")
    p.add_argument("--frames", required=True, help="folder of unlabelled real frames")
    p.add_argument("--calib", required=True, help="KITTI calib file of the frames")
    p.add_argument(
        "--camera-height", type=float, default=None,
        help="y (m, down) of car bottoms under the camera at z = 0 (default: KITTI's, 1.639, "
        "fitted on its train labels)",
    )  # fmt: skip
    p.add_argument(
        "--ground-slope", type=float, default=None,
        help="dy/dz of the road ahead (default: KITTI's, 0.0029)",
    )  # fmt: skip
    p.add_argument("--min-score", type=float, default=0.3, help="cars whose bottoms are read")
    p.add_argument("--rendered", default=None, help="KITTI-layout root of renderings: check 1")
    p.add_argument("--rendered-split", default="val")
    p.add_argument("--rendered-limit", type=int, default=400)
    p.add_argument("--out", default=None, help="write the adapted model here instead")
    p.add_argument("--json", default=None, help="also write the report here")
    p.set_defaults(handler=_lazy("monopair.depth_scale:main"))


def _adapt_tone(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "adapt-tone",
        help="match every input's colour histogram to the training renders' (strength chosen "
        "on labelled renders) and write it into the model's metadata",
    )
    p.add_argument("model", help="ONNX model (rewritten unless --out)")
    p.add_argument("--data", required=True, help="KITTI-layout root of the renderings")
    p.add_argument("--target-split", default="train", help="renders the target is taken from")
    p.add_argument("--target-every", type=int, default=12, help="every n-th of those frames")
    p.add_argument(
        "--choose-split", default="configs/splits/val_calib.txt",
        help="labelled renders the strength is chosen on",
    )  # fmt: skip
    p.add_argument("--limit", type=int, default=800, help="frames of --choose-split")
    p.add_argument(
        "--strengths", type=_float_list, default=(0.0, 0.25, 0.5, 0.75, 1.0),
        help="blend strengths to measure (0: off)",
    )  # fmt: skip
    p.add_argument("--real-frames", default=None, help="unlabelled real frames: reported only")
    p.add_argument("--real-calib", default=None, help="their calib (default: FOLDER/calib.txt)")
    p.add_argument("--out", default=None, help="write the adapted model here instead")
    p.add_argument("--json", default=None, help="also write the report here")
    p.set_defaults(handler=_lazy("monopair.tone_match:main"))


def _calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="fit sigma scales on train frames, measure coverage and the refinement on val, "
        "write both into the model's metadata",
    )
    p.add_argument("model", help="ONNX model to calibrate (rewritten unless --out)")
    p.add_argument("--data", required=True, help="KITTI-layout root with labels (rendered)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--val-split", default="val")
    p.add_argument("--train-frames", type=int, default=400, help="random train frames")
    p.add_argument("--val-frames", type=int, default=None, help="first N val frames (all)")
    p.add_argument("--score-threshold", type=float, default=0.1)
    p.add_argument("--out", default=None, help="write the calibrated model here instead")
    p.add_argument("--json", default=None, help="also write the report here")
    p.add_argument(
        "--refinement-only",
        action="store_true",
        help="keep the recorded calibration; measure only the refinement default on --val-split "
        "(for the int8 file of a calibrated export)",
    )
    p.add_argument(
        "--choose-solve",
        action="store_true",
        help="with --refinement-only: choose the solve again on --train-split (and refit the "
        "posterior location scale) from this file's outputs, then measure it on --val-split",
    )
    p.set_defaults(handler=_lazy("monopair.calibrate:main"))


def _serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve", help="HTTP inference service (flags override MONOPAIR_* environment settings)"
    )
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="default 8000")
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded one)")
    p.add_argument("--workers", type=int, default=None, help="detection threads (0: derive)")
    p.add_argument(
        "--intra-op-threads", type=int, default=None, help="ORT threads per run (0: derive)"
    )
    p.add_argument("--queue-limit", type=int, default=None, help="waiting requests, then 503")
    p.add_argument("--request-timeout", type=float, default=None, help="deadline, seconds")
    p.add_argument("--max-upload-bytes", type=int, default=None)
    p.add_argument("--max-pixels", type=int, default=None)
    p.add_argument("--stream-queue-frames", type=int, default=None)
    p.add_argument("--log-level", default=None, choices=("debug", "info", "warning", "error"))
    p.set_defaults(handler=_lazy("service.server:serve"))


def _gallery(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gallery", help="render val frames, refinement off vs on, into docs/gallery.md"
    )
    p.add_argument("--data", default=None, help="KITTI-layout root (default: the rendered set)")
    p.add_argument("--split", default="val", help="ImageSets name or file")
    p.add_argument("--count", type=int, default=6, help="frames to pick from the split")
    p.add_argument("--frames", default=None, help="comma-separated frame ids instead")
    p.add_argument("--model", default=None, help="ONNX model (default: the embedded one)")
    p.add_argument(
        "--score-threshold", type=float, default=None, help="default: the model's recommendation"
    )
    p.add_argument("--out", default="docs/img/gallery", help="image directory")
    p.add_argument("--doc", default="docs/gallery.md", help="markdown file to write")
    p.add_argument("--max-width", type=int, default=2400, help="px, each side-by-side image")
    p.add_argument("--jpeg-quality", type=int, default=80)
    p.set_defaults(handler=_lazy("viz.gallery:main"))


def _loadtest(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "loadtest", help="load a running service (loopback only): throughput, latency, 503s"
    )
    p.add_argument("url", help="service base URL, e.g. http://127.0.0.1:8000")
    p.add_argument(
        "--concurrency", type=_int_list, default=(1, 2, 4, 8, 16), help="default 1,2,4,8,16"
    )
    p.add_argument("--requests", type=int, default=200, help="requests per level at most")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per level at most")
    p.add_argument("--rate", type=float, default=None, help="open loop: arrivals per second")
    p.add_argument("--image", default=None, help="JPEG/PNG frame (default: one made in code)")
    p.add_argument(
        "--frame",
        choices=("scene", "simple"),
        default="scene",
        help="made in code: a rendered street (scene) or a plain drawing (simple, no objects)",
    )
    p.add_argument("--scene-seed", type=int, default=4, help="seed of the rendered street")
    p.add_argument("--calib", default=None, help="KITTI calib file of --image")
    p.add_argument("--timeout", type=float, default=30.0, help="client timeout per request (s)")
    p.add_argument("--warmup", type=int, default=2, help="unreported requests first")
    p.add_argument(
        "--field", action="append", default=None, help="extra form field NAME=VALUE (repeat)"
    )
    p.add_argument(
        "--honor-retry-after", action="store_true", help="after a 503, wait its Retry-After"
    )
    p.add_argument("--allow-remote", action="store_true", help="allow a non-loopback host")
    p.add_argument("--out", required=True, help="directory for loadtest.json + loadtest.png")
    p.set_defaults(handler=_lazy("monopair.loadtest:main"))


def _shard(text: str) -> tuple[int, int]:
    index, sep, count = text.partition("/")
    try:
        i, n = int(index), int(count)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N like 0/4, got {text!r}") from None
    if not sep or n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def _comma_list(text: str, cast: Callable[[str], Any], what: str) -> tuple:
    """``text``'s comma-separated values as ``cast`` reads them; none or a bad one says
    ``what`` was expected."""
    try:
        values = tuple(cast(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def _float_list(text: str) -> tuple[float, ...]:
    return _comma_list(text, float, "numbers like 0,0.5,1")


def _int_list(text: str) -> tuple[int, ...]:
    values = _comma_list(text, int, "integers like 1,2,4")
    if min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _stats,
    _synth,
    _train,
    _export,
    _average,
    _recover,
    _adapt_bn,
    _pseudo_label,
    _adapt_depth,
    _adapt_tone,
    _calibrate,
    _eval,
    _detect,
    _serve,
    _gallery,
    _loadtest,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="monopair", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except (FileNotFoundError, ValueError) as exc:
        print(f"monopair {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
