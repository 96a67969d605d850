#!/usr/bin/env bash
# Sector counterfactuals (README, "Does an answer read the asked view?"): 60 more align steps from the
# shipped baseline with no counterfactual (ctl), sector knock-out (ko) and sector swap (swap) at
# probability 0.5, and sector swap at probability 1 (swap_all), then python -m model.eval.sector_test on
# each and on the shipped pair.
# Run from the repository root with data/train (80 scenes of 5 s) and data/val as train_shipped.sh makes them.
set -euo pipefail
export OMP_WAIT_POLICY=PASSIVE MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=68719476736 MALLOC_TOP_PAD_=1073741824
PY=.venv/bin/python
E=results/experiments/sector_counterfactuals
# align takes the modules it trains: the shipped baseline without its planner.
[ -f runs/init_noplan/config.json ] || \
  $PY scripts/keep_modules.py checkpoints/baseline runs/init_noplan encoder detection downsampler projector bev_markers
for n in ctl ko swap swap_all; do
  resume=""; [ -d runs/$n/align ] && resume="--resume"
  [ -f runs/$n/align/model.safetensors ] && [ ! -d runs/$n/align/train_state ] || \
    $PY -m model.train align --data data/train --val data/val --config $E/$n/config.json \
      --out runs/$n/align --init runs/init_noplan $resume
  $PY -m model.eval.sector_test runs/$n/align --val data/val --maps mean tam > runs/sector_$n.json
done
for m in baseline distilled; do
  $PY -m model.eval.sector_test checkpoints/$m --val data/val > runs/sector_$m.json
done
