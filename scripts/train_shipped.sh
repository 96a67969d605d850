#!/usr/bin/env bash
# Trains the shipped checkpoints/baseline and checkpoints/distilled from scratch on generated data.
# Each stage resumes where it stopped when rerun (--resume), so an interrupted run continues.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
# 80 scenes of 5 s: as many key frames (800) as 20 scenes of 20 s, so every stage costs the same, but four
# times the scenes. On the shipped detect stage's BEV, existence-only align on them answered 82.5 % of the
# val existence questions (+1.9 to +10.0 points over the majority) against 76.2 % (-3.8 to +3.1) on
# 20 x 20 s: consecutive key frames of one scene teach little that the next scene needs. The shipped pair
# was trained with TRAIN_SCENES=20 TRAIN_SECONDS=20.
TRAIN_SCENES=${TRAIN_SCENES:-80}
TRAIN_SECONDS=${TRAIN_SECONDS:-5}
CONFIG=${CONFIG:-checkpoints/train_config.json}
# Where the pair goes: checkpoints/ ships it; SHIP=checkpoints/candidate keeps the evaluated pair beside it.
SHIP=${SHIP:-checkpoints}
export OMP_WAIT_POLICY=PASSIVE
# glibc's default returns freed activations to the kernel after every step and faults them back in on the
# next: in a detect step on 2 cores that was 1.3 M minor faults and about a third of the CPU time in the
# kernel. Keeping up to 32 MB blocks on the heap and not trimming it cut a detect sample from 1.70 s to
# 1.22 s (median of 6, two interleaved pairs; faults 1.34 M -> 0.13 M). The server sets the opposite
# (app/heap.py): it returns memory to the system because it idles between questions.
export MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=68719476736 MALLOC_TOP_PAD_=1073741824
# The pipeline's wall time, summed over its sittings (a rerun after a kill continues the sum), goes to
# $SHIP/distilled/pipeline.json at the end. It is tallied after each step, so a kill loses at
# most the step it interrupted.
mkdir -p runs
WALL=runs/pipeline_wall_s
[ -f $WALL ] || echo 0 > $WALL
SINCE=$(date +%s)
tally() {
  local now; now=$(date +%s)
  echo $(( $(cat $WALL) + now - SINCE )) > $WALL.tmp && mv $WALL.tmp $WALL
  SINCE=$now
}
if [ -d data/train/v1.0-train ]; then
  # A train split generated for another recipe would be trained on silently; say so and stop instead.
  # The generator's own record of the split (model.data.world.generate.read_split_config), compared as
  # numbers: "5", "5.0" and "5.00" are one length.
  if ! have=$($PY - "$TRAIN_SCENES" "$TRAIN_SECONDS" <<'PY'
import sys
from model.data.world.generate import read_split_config
c = read_split_config("data/train", "train")
print("unknown" if c is None else f"{c.scenes} {c.seconds:g}")
sys.exit(c is None or (c.scenes, c.seconds) != (int(sys.argv[1]), float(sys.argv[2])))
PY
  ); then
    echo "data/train holds $have (scenes, seconds); this run wants $TRAIN_SCENES scenes of $TRAIN_SECONDS s:" \
      "move data/train away (it is generated again) or set TRAIN_SCENES and TRAIN_SECONDS" >&2
    exit 2
  fi
else
  $PY -m model.data.world --out data/train --split train --scenes "$TRAIN_SCENES" --seconds "$TRAIN_SECONDS"
fi
# Val: the split's default, four 5 s scenes (every detection class within the devkit's ranges).
[ -d data/val/v1.0-val ] || $PY -m model.data.world --out data/val --split val
tally
D="--data data/train --val data/val --config $CONFIG"
stage() {  # stage NAME OUT INIT: skip when OUT already holds an artifact finished after INIT's
  local name=$1 out=$2 init=$3 args=()
  [ -n "$init" ] && args=(--init "$init")
  if [ -f "$out/model.safetensors" ] && [ ! -d "$out/train_state" ]; then
    if [ -z "$init" ] || [ "$out/model.safetensors" -nt "$init/model.safetensors" ]; then
      echo "$name: $out done"; return
    fi
    # An artifact older than its init (the committed pair in a fresh clone): this run replaces it.
    echo "$name: $out predates $init; training it again"
    rm -rf "$out"
  fi
  resume=""; [ -d "$out" ] && resume="--resume"
  $PY -m model.train "$name" $D --out "$out" $resume "${args[@]}"
  tally
}
stage detect runs/detect ""
# The gate before align: the BEV must already hold what the existence questions ask (the probe, the
# detection rule or the occupancy readout above the majority class on val), or the LLM has nothing to
# read. STAGE_CHECK=warn records the check and goes on.
if [ ! -f runs/detect/stage_check.json ]; then
  rc=0
  $PY -m model.eval.stage_check runs/detect --train data/train --val data/val --require \
    > runs/detect/stage_check.tmp || rc=$?
  # 1: the BEV does not see (warn may go on); anything else: the check itself failed, so stop.
  if [ "$rc" -ne 0 ] && { [ "$rc" -ne 1 ] || [ "${STAGE_CHECK:-require}" != warn ]; }; then
    echo "stopped before align (stage check exit $rc; STAGE_CHECK=warn goes on when the BEV does not see)" >&2
    exit 1
  fi
  mv runs/detect/stage_check.tmp runs/detect/stage_check.json
  tally
fi
stage align runs/align runs/detect
stage distill runs/distill runs/align
stage plan "$SHIP/baseline" runs/align
stage plan "$SHIP/distilled" runs/distill
# The learning curve (devkit mAP / NDS of every snapshot and stage artifact against training time) for
# the model card; it needs nuscenes-devkit's venv (scripts/setup_devkit.sh).
if [ -x .venv-devkit/bin/python ]; then
  $PY scripts/learning_curve.py runs/detect runs/align runs/distill --val data/val \
    --out "$SHIP/distilled/learning_curve.json" --png "$SHIP/distilled/learning_curve.png"
else
  echo "learning curve skipped: run scripts/setup_devkit.sh, then scripts/learning_curve.py" >&2
fi
tally
$PY - "$(cat $WALL)" "$SHIP" <<'PY'
import json, sys
from pathlib import Path
Path(sys.argv[2], "distilled", "pipeline.json").write_text(json.dumps({"wall_s": float(sys.argv[1])}) + "\n")
PY
cp runs/detect/stage_check.json "$SHIP/distilled/stage_check.json"
$PY scripts/model_card.py "$SHIP/baseline" "$SHIP/distilled"
