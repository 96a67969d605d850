#!/usr/bin/env bash
# Trains the ablation models of the paper's tables on the same data and budget as the shipped
# checkpoints (scripts/train_shipped.sh must have run first: it leaves runs/detect, runs/align,
# runs/distill and data/{train,val}). Outputs go under runs/ablations/ (not committed; the evaluation
# writes their figures to results/). Every stage resumes when rerun.
#   - rand-aux: distillation through a randomly initialised decoder of the LLM's shape, then a planner;
#   - VQA subsets: distillation on perception+prediction and on behavior+planning, then a planner;
#   - downsampling: align with avg_pool, concat, conv, depthwise_conv (max_pool is runs/align).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
export OMP_WAIT_POLICY=PASSIVE
A=runs/ablations
C=checkpoints/ablations
D="--data data/train --val data/val"
for need in runs/detect runs/align data/train/v1.0-train data/val/v1.0-val; do
  [ -e "$need" ] || { echo "missing $need: run scripts/train_shipped.sh first" >&2; exit 2; }
done
stage() {  # stage NAME OUT [ARGS...]: skip when OUT already holds a finished artifact
  local name=$1 out=$2; shift 2
  if [ -f "$out/model.safetensors" ] && [ ! -d "$out/train_state" ]; then echo "$name: $out done"; return; fi
  resume=""; [ -d "$out" ] && resume="--resume"
  $PY -m model.train "$name" $D --out "$out" $resume "$@"
}
stage rand-aux $A/rand_aux --init runs/align --config checkpoints/train_config.json
stage plan $A/rand_aux_plan --init $A/rand_aux --config checkpoints/train_config.json
for subset in perception_prediction behavior_planning; do
  stage distill $A/vqa_$subset --init runs/align --config $C/vqa_$subset.json
  stage plan $A/vqa_${subset}_plan --init $A/vqa_$subset --config $C/vqa_$subset.json
done
for d in avg_pool concat conv depthwise_conv; do
  stage align $A/downsample_$d --init runs/detect --config $C/downsample_$d.json
done
# Image tokens: align on the encoder's own six-camera features (the paper's I_UniAD tokens, pooled to
# 3x6 per camera = 108 tokens) instead of BEV tokens.
stage align $A/image_tokens --init runs/detect --config $C/image_tokens.json
