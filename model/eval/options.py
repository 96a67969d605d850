"""The options of an evaluation run: its caps, its folders, and the models each section evaluates.

Plain data that imports nothing else of ``model.eval``, so every part of the run can read it: ``run``
to compute the sections, ``report`` and ``results_json`` to state the caps beside the numbers. The
model lists are here rather than beside ``run.ModelEntry`` because the tables follow their order too.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

# ---------------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True)
class Caps:
    """Every limit of a run. Selections are seeded by ``seed`` and the same for every model."""

    max_val_frames: int | None = None  # QA sections use the first N key frames of the split (None: all)
    # Sized for a full run (7 QA models, 5 planning models) well under an hour on 2 CPU cores; the
    # generated val split has 320 existence and ~1,600 open-ended QA.
    # Existence questions: None asks all of them, so the yes/no mix is the split's own, as in the paper;
    # a cap draws a subset stratified by class and answer.
    max_existence: int | None = None
    max_open_ended: int = 24  # open-ended QA for the language metrics (stratified by category)
    max_drivelm_frames: int = 6  # key frames of DriveLM's challenge test file
    max_drivelm_qa_per_frame: int | None = None  # None: every QA the test file keeps
    max_ego3d: int = 40  # Ego3D object-centric items (stratified by category)
    max_fit_samples: int = 60  # train key frames (spread over the split) the baselines are fitted on
    max_open_loop_samples: int | None = None  # None: every val sample with a future
    max_closed_loop_models: int | None = None  # None: every planning model (~minutes each)
    closed_loop_seeds: int | None = None  # seeds 0..N-1 (None: ClosedLoopConfig's)
    closed_loop_variants: int | None = None  # variants per scenario type (None: ClosedLoopConfig's)
    yes_no_tokens: int = 3  # new tokens of an existence answer (its first word is parsed)
    open_tokens: int = 40  # new tokens of an open-ended / DriveLM test answer
    ego3d_tokens: int = 8
    meteor: bool = True  # METEOR costs ~15 s of JVM per model
    seed: int = 0

    @staticmethod
    def quick() -> Caps:
        """A smoke run: two key frames, one or two questions per table."""
        return Caps(
            max_val_frames=2,
            max_existence=2,
            max_open_ended=2,
            max_drivelm_frames=1,
            max_drivelm_qa_per_frame=3,
            max_ego3d=2,
            max_fit_samples=2,
            max_open_loop_samples=2,
            max_closed_loop_models=1,
            open_tokens=12,
            meteor=False,
        )


@dataclass(frozen=True)
class EvalOptions:
    checkpoints: Path  # holds baseline/ and distilled/
    ablations: Path  # holds the ablation runs (scripts/train_ablations.sh)
    split: str  # name of the evaluation split ("val")
    data: Path  # the evaluation split's dataroot
    train_data: Path  # the training split (baselines are fitted there)
    out: Path
    quick: bool
    caps: Caps


# ---------------------------------------------------------------------------------------------
# Models


QA_MODELS: tuple[str, ...] = (
    "baseline",
    "distilled",
    "image_tokens",
    "downsample_avg_pool",
    "downsample_concat",
    "downsample_conv",
    "downsample_depthwise_conv",
)
# The models that answer the DriveLM test file and Ego3D (the downsampling variants only need
# existence and the language metrics).
FULL_QA_MODELS: frozenset[str] = frozenset({"baseline", "distilled", "image_tokens"})
# The models the headline compares: their detection heads are scored by nuscenes-devkit (the ablations
# share the baseline's) and their maps play the pointing game.
HEADLINE_MODELS: tuple[str, ...] = ("baseline", "distilled")
PLAN_MODELS: tuple[str, ...] = (
    "baseline",
    "distilled",
    "rand_aux_plan",
    "vqa_perception_prediction_plan",
    "vqa_behavior_planning_plan",
)
