#!/usr/bin/env bash
# From a training checkpoint to the committed default model, measured (the model card's
# numbers): export (with TONE_MATCH=1 its tone matching), calibrate the sigmas and decide the
# refinement default, int8, the int8 file's own refinement default, its depth scale for
# photographs, accuracy, error budget.
#   bash scripts/build_model.sh runs/effnet_lite0/last.pt data/kitti_synth_v2 REAL_DEV_ROOT RAW_DRIVE
# REAL_DEV_ROOT: labelled real frames reported beside rendered val ("" for none); RAW_DRIVE:
# unlabelled real frames with calib.txt (../shared/kitti_raw/2011_09_26_drive_0052) for the
# depth scale, required unless NO_DEPTH_SCALE=1 (the served file would then read photographs'
# depths ~9% too far: real BEV@0.5 7.22 -> 0.13, model card "Depth scale")
set -euo pipefail
cd "$(dirname "$0")/.."
ckpt=$1 data=$2 real=${3:-} raw=${4:-}
if [ -z "$raw" ] && [ "${NO_DEPTH_SCALE:-0}" != 1 ]; then
    echo "build_model.sh: RAW_DRIVE (4th argument) missing: the served file needs its depth" \
        "scale for photographs (e.g. ../shared/kitti_raw/2011_09_26_drive_0052);" \
        "NO_DEPTH_SCALE=1 builds without one" >&2
    exit 2
fi
fp32=models/weights/monopair_lite.onnx
int8=models/weights/monopair_lite_int8.onnx
py=.venv/bin/python
int8_frames=200  # train frames the int8 activations are calibrated on
real_args=()
if [ -n "$real" ]; then real_args=(--real "$real"); fi
# int8 is calibrated on the first $int8_frames train frames of $data (never val): fail now,
# not after the 20-minute calibration, when a val-only rendering lacks them
$py - "$data" "$int8_frames" <<'EOF_CHECK'
import sys
from pathlib import Path

from bench.quantize import split_images

root, count = Path(sys.argv[1]), int(sys.argv[2])
missing = [p for p in split_images(root, "train", count) if not p.exists()]
if missing:
    raise SystemExit(
        f"{len(missing)} of the {count} int8 calibration frames are missing ({missing[0]}): "
        f"monopair synth {root} --layouts ../shared/kitti --style textured --seed 0 "
        f"--split train --limit {count}"
    )
EOF_CHECK
# The flip test (the image and its mirror in one batch, mirror-invariant maps averaged) is in
# the graph, so everything below is measured on what the service runs
.venv/bin/monopair export "$ckpt" "$fp32" --flip-test
# TONE_MATCH=1: every input's colour histogram moved toward the training renders' (monopair
# adapt-tone; real photographs have 2.5x their grey-level spread), the strength chosen on the
# calibration half of rendered val, the raw drive only reported. Measured on the served
# weights and not adopted (model card, "Tone matching"), so off by default. First, so the
# sigma scales, score, int8 activations and depth scale below are all measured with it
if [ "${TONE_MATCH:-0}" = 1 ]; then
    raw_tone=()
    if [ -n "$raw" ]; then raw_tone=(--real-frames "$raw"); fi
    .venv/bin/monopair adapt-tone "$fp32" --data "$data" \
        --choose-split configs/splits/val_calib.txt "${raw_tone[@]}" --json docs/tone_match.json
fi
# Sigma scales are fitted on one half of val and measured on the other (configs/splits):
# train frames were fitted by the network, and scales fitted there are over-confident on
# unseen frames (sigma_z: 76% raw coverage on train, 53% on val after a train-fitted scale).
# All 1,884 frames of the calibration half: on 400 the choice among the 16 solves was noise
# (stage 5: the solve best there by +5.7 lost 5.9 on the held-out half).
.venv/bin/monopair calibrate "$fp32" --data "$data" --train-split configs/splits/val_calib.txt \
    --val-split configs/splits/val_eval.txt --train-frames 1884 --json docs/calibration.json
# int8 everywhere but the stem and the blocks of strides 2-8 (Lite0's 0-4, Lite1's and
# Lite2's 0-6): blocks 0-2 (the frozen ImageNet layers) cost most of int8's depth error
# (docs/performance.md, "The current model's int8"); with only those fp32, stage 7 lost 1.04
# 3D@0.5 (refinement off), with 0-4 fp32 none.
# The heads' 3x3 conv (35% of inference on a CPU without VNNI) is factored: the six
# branches the boxes and depth come from stay exact, the other five go through 64 whitened
# principal components (docs/performance.md, "Factored heads"; 0.78x of its multiply-adds,
# no AP lost on one CPU)
fp32_blocks=$($py - "$ckpt" <<'EOF_BLOCKS'
import sys

import torch

from models.network import EffNetLiteBackbone, NetworkConfig

state = torch.load(sys.argv[1], map_location="cpu", weights_only=False)
backbone = EffNetLiteBackbone(NetworkConfig.from_dict(state["network"]), pretrained=False)
print("blocks\\.(" + "|".join(str(k) for k in range(backbone.blocks_through_stride(8))) + ")/")
EOF_BLOCKS
)
$py -m bench.quantize --model "$fp32" --data "$data" --frames "$int8_frames" --out-int8 "$int8" \
    --keep-fp32 '/stem/' --keep-fp32 "$fp32_blocks" --head-rank 64 \
    --head-exact heatmap --head-exact box_size --head-exact offset_2d \
    --head-exact depth --head-exact offset_3d --head-exact dimensions
# The served file's refinement default from its own outputs on the held-out half (the rest of
# the calibration stays the fp32 file's): stage 18's fp32 file lost 0.22 there, its int8 file
# gained (model card, "Stage 18")
.venv/bin/monopair calibrate "$int8" --refinement-only --data "$data" \
    --val-split configs/splits/val_eval.txt --json docs/refinement_int8.json
# The depth scale real photographs need, from the camera height on unlabelled real frames
# (monopair adapt-depth; renderings are measured at 1 everywhere below)
if [ -n "$raw" ]; then
    .venv/bin/monopair adapt-depth "$int8" --frames "$raw" --calib "$raw/calib.txt" \
        --rendered "$data" --rendered-split configs/splits/val_calib.txt \
        --json docs/depth_scale_lite_int8.json
fi
# The int8 model is the one served (models.runtime.DEFAULT_MODEL): the full val is its
$py -m bench.accuracy --data "$data" --split val --score-threshold 0.1 "${real_args[@]}" \
    --model "$int8" --json docs/accuracy.json | tee runs/accuracy_int8.md
# Where its 3D error comes from: each part of the boxes from the labels in turn, depth by
# distance, what the refinement moves and how the pair head compares (model card, "Where the
# 3D error comes from")
$py -m bench.error_budget --data "$data" --split val --model "$int8" \
    --json docs/error_budget.json | tee runs/error_budget_int8.md
$py -m bench.accuracy --data "$data" --limit 800 --model "$fp32" --json runs/fp32_800.json > /dev/null
$py -m bench.accuracy --data "$data" --limit 800 --model "$int8" --json runs/int8_800.json > /dev/null
$py -m bench.quantize --verdict runs/fp32_800.json runs/int8_800.json || true
