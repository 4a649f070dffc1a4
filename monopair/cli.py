"""``monopair SUBCOMMAND ...``: argument parsing only; each handler is imported lazily, so
``monopair serve`` never imports torch and ``monopair --help`` is instant."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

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
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.set_defaults(handler=_lazy("models.train:run"))


def _export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to ONNX (needs the train extra)")
    p.add_argument("checkpoint", help="a checkpoint written by monopair train (last.pt)")
    p.add_argument("out", help="output .onnx path")
    p.set_defaults(handler=_lazy("models.export:run"))


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_stats, _train, _export]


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
