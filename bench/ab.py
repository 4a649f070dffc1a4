"""Two ONNX model files' inference side by side, in paired rounds.

Each round times ``--per-round`` runs of each file on the same frames (which file goes
first alternates between rounds), and the ratio of the two medians, B / A, is one sample.
A shared host's slow minutes move both files of a round together, so the ratios' quartiles
say more than either file's own median: the way to decide whether a rebuilt file is faster.

    OPENBLAS_NUM_THREADS=1 python -m bench.ab models/weights/monopair_lite_int8.onnx \
        runs/candidate.onnx --data data/kitti_synth_v2 --rounds 40
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.environment import EXACT_INT8_CHOICES, add_exact_int8_argument, library_versions
from bench.quantize import calibration_batches, split_images
from models.cpu import cpu_facts
from models.runtime import OnnxModel, RuntimeOptions


@dataclass(frozen=True)
class PairedTiming:
    """Per-round medians (ms) of files A and B, and each round's B / A."""

    a_ms: list[float]
    b_ms: list[float]

    @property
    def ratios(self) -> list[float]:
        return [b / a for a, b in zip(self.a_ms, self.b_ms, strict=True)]

    def summary(self) -> dict[str, float | int]:
        """Medians of the round medians, the ratio's quartiles, rounds where B was faster."""
        q1, median, q3 = (float(v) for v in np.percentile(self.ratios, [25, 50, 75]))
        return {
            "rounds": len(self.a_ms),
            "a_median_ms": float(np.median(self.a_ms)),
            "b_median_ms": float(np.median(self.b_ms)),
            "ratio_b_over_a_q1": q1,
            "ratio_b_over_a_median": median,
            "ratio_b_over_a_q3": q3,
            "b_faster_rounds": sum(r < 1.0 for r in self.ratios),
        }


def paired_rounds(
    run_a: Callable[[int], object],
    run_b: Callable[[int], object],
    rounds: int,
    per_round: int,
    clock: Callable[[], float] = time.perf_counter,
) -> PairedTiming:
    """Time ``per_round`` calls ``run(k)`` (k = 0 .. per_round-1) of each of A and B per
    round, A first in even rounds and B first in odd ones; ``clock`` in seconds."""
    if rounds < 1 or per_round < 1:
        raise ValueError(f"rounds and per_round must be >= 1, got {rounds}, {per_round}")
    medians: dict[str, list[float]] = {"a": [], "b": []}
    for r in range(rounds):
        order = (("a", run_a), ("b", run_b))
        for name, run in order if r % 2 == 0 else order[::-1]:
            samples = []
            for k in range(per_round):
                tic = clock()
                run(k)
                samples.append((clock() - tic) * 1000.0)
            medians[name].append(float(np.median(samples)))
    return PairedTiming(medians["a"], medians["b"])


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model_a", help="ONNX file A (the reference)")
    parser.add_argument("model_b", help="ONNX file B (the candidate)")
    parser.add_argument("--data", default="data/kitti_synth_v2", help="KITTI-layout root")
    parser.add_argument("--split", default="val")
    parser.add_argument("--frames", type=int, default=10, help="distinct frames, cycled")
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--per-round", type=int, default=10, help="timed runs per file a round")
    parser.add_argument("--warmup", type=int, default=3, help="untimed runs per file first")
    # one file twice with --exact-int8-a off --exact-int8-b on: what exact products cost
    add_exact_int8_argument(parser, "--exact-int8-a", "A's")
    add_exact_int8_argument(parser, "--exact-int8-b", "B's")
    parser.add_argument("--json", default=None, help="write the summary here")
    args = parser.parse_args(argv)

    # the service's defaults: no spinning, so neither session's idle threads slow the other
    options = RuntimeOptions(allow_spinning=False)
    models = [
        OnnxModel(path, replace(options, exact_int8=EXACT_INT8_CHOICES[choice]))
        for path, choice in ((args.model_a, args.exact_int8_a), (args.model_b, args.exact_int8_b))
    ]
    layouts = {(m.layout.input_width, m.layout.input_height) for m in models}
    if len(layouts) != 1:
        parser.error(f"the two files take different input sizes: {sorted(layouts)}")
    # letterboxed as the runtime feeds the model (the int8 calibration's own reader)
    images = split_images(Path(args.data), args.split, args.frames)
    batches = list(calibration_batches(images, layouts.pop()))
    runs = [(lambda k, m=m: m.run(batches[k % len(batches)])) for m in models]
    for run in runs:
        for k in range(args.warmup):
            run(k)
    summary = paired_rounds(runs[0], runs[1], args.rounds, args.per_round).summary()
    print(f"A {args.model_a}: median of round medians {summary['a_median_ms']:.2f} ms")
    print(f"B {args.model_b}: median of round medians {summary['b_median_ms']:.2f} ms")
    print(
        f"B / A per round: median {summary['ratio_b_over_a_median']:.3f} (quartiles "
        f"{summary['ratio_b_over_a_q1']:.3f}-{summary['ratio_b_over_a_q3']:.3f}); B faster in "
        f"{summary['b_faster_rounds']} of {summary['rounds']} rounds"
    )
    if args.json:
        report = {"model_a": args.model_a, "model_b": args.model_b, "frames": len(batches),
                  "per_round": args.per_round, "exact_int8_a": models[0].exact_int8,
                  "exact_int8_b": models[1].exact_int8,
                  "libraries": library_versions(), "cpu": cpu_facts()} | summary  # fmt: skip
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
