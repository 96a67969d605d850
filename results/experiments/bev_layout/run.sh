#!/usr/bin/env bash
# The prompt layout by view and the occupancy tokens (README, "Does an answer read the asked view?"):
#   views:            60 more align steps from the shipped baseline with the tokens grouped by view sector;
#   views_occupancy:  the shipped recipe's align (240 steps) from the shipped detect stage, with the view
#                     layout and the detection head's occupancy in every token;
#   occupancy:        the same align with the occupancy tokens alone (raster layout), to separate the two;
#   views_240:        the same align with the views layout alone;
# then python -m model.eval.sector_test on each, and the candidate pair (checkpoints/candidate/) from the latter.
# Run from the repository root with data/train (80 scenes of 5 s) and data/val as train_shipped.sh makes them.
set -euo pipefail
export OMP_WAIT_POLICY=PASSIVE MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=68719476736 MALLOC_TOP_PAD_=1073741824
PY=.venv/bin/python
E=results/experiments/bev_layout
# align takes the modules it trains: the shipped baseline without its planner (views), and without its
# token path too (views_occupancy: the shipped detect stage's encoder and head).
[ -f runs/init_noplan/config.json ] || $PY scripts/keep_modules.py checkpoints/baseline runs/init_noplan encoder detection downsampler projector bev_markers
[ -f runs/detect_only/config.json ] || $PY scripts/keep_modules.py checkpoints/baseline runs/detect_only encoder detection
for spec in views:runs/init_noplan views_occupancy:runs/detect_only occupancy:runs/detect_only views_240:runs/detect_only; do
  n=${spec%%:*}; init=${spec#*:}
  resume=""; [ -d runs/$n/align ] && resume="--resume"
  [ -f runs/$n/align/model.safetensors ] && [ ! -d runs/$n/align/train_state ] || \
    $PY -m model.train align --data data/train --val data/val --config $E/$n/config.json \
      --out runs/$n/align --init $init $resume
  $PY -m model.eval.sector_test runs/$n/align --val data/val --maps mean tam > $E/sector_$n.json
done
# The candidate pair: distill and plan as the shipped recipe, from the views_occupancy align.
C="--data data/train --val data/val --config $E/views_occupancy/config.json"
[ -f runs/vo_distill/model.safetensors ] && [ ! -d runs/vo_distill/train_state ] || \
  $PY -m model.train distill $C --out runs/vo_distill --init runs/views_occupancy/align
$PY -m model.train plan $C --out runs/vo_candidate/baseline --init runs/views_occupancy/align
$PY -m model.train plan $C --out runs/vo_candidate/distilled --init runs/vo_distill
mkdir -p checkpoints/candidate
for n in baseline distilled; do
  rm -rf checkpoints/candidate/$n && cp -r runs/vo_candidate/$n checkpoints/candidate/$n
done
cp checkpoints/distilled/stage_check.json checkpoints/candidate/distilled/  # the same detect stage
$PY scripts/model_card.py checkpoints/candidate/baseline checkpoints/candidate/distilled
$PY -m model.eval.sector_test checkpoints/candidate/distilled --val data/val --maps mean tam > $E/sector_candidate_distilled.json
