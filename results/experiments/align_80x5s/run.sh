#!/usr/bin/env bash
# The shipped detect stage's BEV (runs/detect of scripts/train_shipped.sh on 20 scenes of 20 s), aligned
# on 80 train scenes of 5 s: as many key frames (800) as the shipped 20 x 20 s, four times the scenes.
# Run from the repository root after scripts/train_shipped.sh has left runs/detect.
set -euo pipefail
export OMP_WAIT_POLICY=PASSIVE MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=68719476736 MALLOC_TOP_PAD_=1073741824
PY=.venv/bin/python
[ -d data/train80/v1.0-train ] || $PY -m model.data.world --out data/train80 --split train --scenes 80 --seconds 5
resume=""; [ -d runs/exp80/align ] && resume="--resume"
$PY -m model.train align --data data/train80 --val data/val --config checkpoints/train_config.json \
  --out runs/exp80/align --init runs/detect $resume
$PY -m model.eval.stage_check runs/exp80/align --train data/train --val data/val > runs/exp80/llm_check.json
