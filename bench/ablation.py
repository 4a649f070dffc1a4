"""The paper's Table 2 ablation from three ``bench.accuracy --json`` reports, one per loss
variant trained with one recipe (``configs/ablation_{baseline,sigma,monopair}.json``):

    python -m bench.ablation --baseline B.json --sigma S.json --monopair M.json [--out T.md]

Rows: Baseline (plain L1 on depth and 3D offset, no pair head), +sigma (the uncertainty-aware
L1), MonoPair trained with the pair head, refinement off and on (the model's recorded solve).
Rendered val on the left; the labelled real frames (``bench.accuracy --real``) on the right,
Car moderate, refinement as in the row.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .accuracy import TABLE2_HEADER, table2_cells

REAL_HEADER = " real 2D@0.7 M | real BEV@0.5 M | real FP/frame |"


def ablation_row(name: str, report: dict, refinement: str) -> str:
    """One Table 2 row: rendered Car AP40 cells, then the real frames' Car cells (blank when
    the report has no real frames)."""
    cells = [f"{v:.2f}" for v in table2_cells(report[f"refinement_{refinement}"])]
    real = report.get("real")
    if real:
        r = real[refinement]
        cells += [
            f"{r['car_2d_ap40_0.7'][1]:.2f}",
            f"{r['car_bev_ap40_0.5'][1]:.2f}",
            f"{r['fp_per_frame']:.2f}",
        ]
    else:
        cells += ["", "", ""]
    return f"| {name} | " + " | ".join(cells) + " |"


def ablation_table(baseline: dict, sigma: dict, monopair: dict) -> str:
    """Table 2 (Car AP40, rendered val E/M/H) with the real frames beside."""
    frames = {r["frames"] for r in (baseline, sigma, monopair)}
    if len(frames) != 1:
        raise ValueError(f"the reports cover different frame counts: {sorted(frames)}")
    lines = [
        TABLE2_HEADER + REAL_HEADER,
        "|---|" + "---|" * 15,
        ablation_row("Baseline", baseline, "off"),
        ablation_row("+sigma", sigma, "off"),
        ablation_row("MonoPair, refinement off", monopair, "off"),
        ablation_row("MonoPair, refinement on", monopair, "on"),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    for variant in ("baseline", "sigma", "monopair"):
        parser.add_argument(
            f"--{variant}", type=Path, required=True, help=f"bench.accuracy JSON of {variant}"
        )
    parser.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = parser.parse_args(argv)
    try:
        reports = [json.loads(p.read_text()) for p in (args.baseline, args.sigma, args.monopair)]
        table = ablation_table(*reports)
    except (OSError, ValueError, KeyError) as exc:
        parser.error(str(exc))
    print(table)
    if args.out:
        args.out.write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
