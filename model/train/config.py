"""Typed training configuration: one frozen dataclass tree, JSON in and out, presets in code.

The model's own part is ``model.config.ModelConfig``; this tree adds the stages, data and validation.
A JSON config is applied on top of a preset (``cpu`` unless named) with ``model.config.apply_overrides``:
it may give any subset of the keys, nested the way the dataclasses are, and an unknown key, a wrong type
or a bad enum value is an error that names the file and the key path. The resolved config is written
to ``OUT/config.json`` so a run can be repeated and ``--resume`` can check it continues the same run.

Presets:

- ``tiny``: seconds per stage on a one-scene split with the ``tiny`` LLM (the tests);
- ``cpu``: the shipped checkpoints, sized so detect + align + distill + two plan runs fit in a few hours
  on a 2-core CPU with SmolLM2-135M (``bench/train_speed.py`` measures it).
"""

from __future__ import annotations

import enum
import json
import typing
from dataclasses import dataclass
from pathlib import Path

from model.bev.augment import BevAugmentConfig
from model.bev.backbone import BackboneConfig
from model.bev.detection import DetectionConfig
from model.bev.encoder import BevEncoderConfig
from model.bev.planner import PlannerConfig
from model.config import ConfigError, ModelConfig, apply_overrides
from model.data.drivelm import QA_CATEGORIES
from model.data.geometry import BevGrid
from model.data.split import DataConfig
from model.lm.bevlm import AnswerLoss
from model.lm.projector import Downsample, ProjectorConfig


def _check_categories(name: str, categories: tuple[str, ...]) -> None:
    unknown = [c for c in categories if c not in QA_CATEGORIES]
    if not categories or unknown:
        raise ConfigError(f"{name} must be a non-empty subset of {QA_CATEGORIES}, got {categories}")


def _check_max_qa(name: str, value: int | None) -> None:
    if value is not None and value < 1:
        raise ConfigError(f"{name} must be >= 1 or null, got {value}")


def _check_probability(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"{name} is a probability in [0, 1], got {value}")


def _check_existence_only(name: str, existence_only: bool, categories: tuple[str, ...]) -> None:
    if existence_only and "perception" not in categories:
        raise ConfigError(f"{name}.existence_only needs 'perception' in {name}.categories, got {categories}")


class Schedule(enum.Enum):
    COSINE = "cosine"  # linear warm-up, then cosine decay to ``min_lr_ratio * lr`` (paper: align)
    CONSTANT = "constant"  # linear warm-up, then flat


@dataclass(frozen=True)
class LoopConfig:
    # Passes over the stage's training items (fractions allowed). Paper: align 4, distill 1, plan 20.
    epochs: float = 1.0
    # Optimizer steps, overriding the count from ``epochs`` (the CLI's --steps); the schedule spans it.
    steps: int | None = None
    # Samples (key frames) per optimizer step, summed over all processes: the same global batch gives
    # the same training whatever ``torchrun --nproc_per_node`` is.
    global_batch: int = 4
    # Samples per forward pass on one process; global_batch / (processes * micro_batch) forward passes
    # are accumulated per step. The LLM still sees one sample (its packed QA) per sequence.
    micro_batch: int = 1
    checkpoint_every: int = 50  # optimizer steps between resumable checkpoints
    keep_checkpoints: int = 2  # older ones are deleted once a newer one is complete
    # Every N optimizer steps (a multiple of checkpoint_every), rank 0 also writes the stage's artifact
    # as it stands to OUT/snapshots/step-N: a loadable checkpoint that outlives the run's resumable state
    # (deleted when the stage ends), so a learning curve can be scored afterwards. None: no snapshots.
    snapshot_every: int | None = None
    log_every: int = 1  # optimizer steps between metrics.jsonl records

    def __post_init__(self) -> None:
        if self.epochs <= 0:
            raise ConfigError(f"loop.epochs must be > 0, got {self.epochs}")
        if self.steps is not None and self.steps < 1:
            raise ConfigError(f"loop.steps must be >= 1, got {self.steps}")
        if self.global_batch < 1 or self.micro_batch < 1 or self.global_batch % self.micro_batch:
            raise ConfigError(
                f"loop.global_batch={self.global_batch} must be a positive multiple of "
                f"loop.micro_batch={self.micro_batch}"
            )
        if self.checkpoint_every < 1 or self.keep_checkpoints < 1 or self.log_every < 1:
            raise ConfigError("loop.checkpoint_every, keep_checkpoints and log_every must be >= 1")
        if self.snapshot_every is not None and (
            self.snapshot_every < 1 or self.snapshot_every % self.checkpoint_every
        ):
            raise ConfigError(
                f"loop.snapshot_every={self.snapshot_every} must be a positive multiple of "
                f"loop.checkpoint_every={self.checkpoint_every}"
            )


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with a step-indexed schedule (a pure function of the step, so resuming needs no state)."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: Schedule = Schedule.COSINE
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0  # cosine floor, as a fraction of each group's peak lr
    grad_clip: float | None = 1.0  # global L2 norm over the trained parameters; None: no clipping

    def __post_init__(self) -> None:
        if self.lr <= 0 or self.weight_decay < 0 or self.warmup_steps < 0:
            raise ConfigError("optim: lr must be > 0, weight_decay and warmup_steps >= 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ConfigError(f"optim.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass(frozen=True)
class DetectConfig:
    """Backbone + BEV encoder + detection head from scratch: the stand-in for BEVFormer pretraining."""

    loop: LoopConfig = LoopConfig(epochs=4.0, global_batch=4, checkpoint_every=25)
    optim: OptimConfig = OptimConfig(lr=1e-3, weight_decay=0.01, warmup_steps=20, min_lr_ratio=0.05)
    # Weight of the LiDAR-supervised per-pixel depth and class losses (``model.bev.depth``; BEVDepth's
    # lever), added to the detection loss. Needs ``model.encoder.depth_bins`` > 0; 0: not trained.
    depth_weight: float = 0.0
    # BEV data augmentation (``model.bev.augment``): each training sample is encoded in a randomly
    # rotated and mirrored ego frame, its boxes moved with it; None: every sample in its own frame.
    augment: BevAugmentConfig | None = None

    def __post_init__(self) -> None:
        if self.depth_weight < 0:
            raise ConfigError(f"detect.depth_weight must be >= 0, got {self.depth_weight}")


@dataclass(frozen=True)
class AlignConfig:
    """Projector + <bev>/</bev> rows on the chosen QA categories; encoder and LLM frozen."""

    loop: LoopConfig = LoopConfig(epochs=2.0, global_batch=4, checkpoint_every=10)
    optim: OptimConfig = OptimConfig(lr=1e-3, weight_decay=0.0, warmup_steps=5)  # paper: AdamW 1e-3 cosine
    categories: tuple[str, ...] = ("perception",)
    # QA per sample packed into its sequence (a seeded random subset per epoch); None: all of them.
    # A generated sample has ~25 perception QA (~40 tokens each); 6 keep a step near 450 tokens.
    max_qa_per_sample: int | None = 6
    # The frozen encoder's BEV per sample is computed once and reused every epoch.
    cache_bev: bool = True
    # How the packed QA's cross-entropy is averaged (PER_QA: a "Yes." counts as much as a sentence).
    answer_loss: AnswerLoss = AnswerLoss.PER_TOKEN
    # Among the yes/no QA of a sample's subset, as many "Yes." as "No." where the sample has both, so
    # the projector cannot learn the prior ("No.") instead of the BEV.
    balance_yes_no: bool = False
    # Only the existence questions among the categories' QA ("Are there parked cars to the back left of
    # the ego car?"). Packed six to a sample among the other perception QA, ~2 are existence questions,
    # and the aligned LLM answered them below the majority class; with every existence question of a
    # sample and nothing else, above it (see the README's training section).
    existence_only: bool = False
    # Probability per sample that one view asked about with the answer Yes has its tokens replaced by the
    # sample's mean token and its existence questions trained to "No." (model.train.knockout), so that
    # the answer has to come from the asked view's tokens. 0: never.
    sector_knockout: float = 0.0
    # Probability per sample (where no knock-out was drawn) that such a view takes its tokens from the
    # same view of another scene's key frame without the object, its existence questions answered from
    # that frame's annotations (model.train.knockout.choose_swap). Align only: the donor's BEV comes from
    # the frozen encoder's cache, which distill, training the encoder, does not have. 0: never.
    sector_swap: float = 0.0

    def __post_init__(self) -> None:
        _check_categories("align.categories", self.categories)
        _check_max_qa("align.max_qa_per_sample", self.max_qa_per_sample)
        _check_existence_only("align", self.existence_only, self.categories)
        _check_probability("align.sector_knockout", self.sector_knockout)
        _check_probability("align.sector_swap", self.sector_swap)


@dataclass(frozen=True)
class DistillConfig:
    """The BEV encoder trained through the frozen LLM's cross-entropy plus the detection loss."""

    loop: LoopConfig = LoopConfig(epochs=1.0, global_batch=4, checkpoint_every=10)
    # ``optim.lr`` is the encoder's (with its detection head). Paper: 1e-6 encoder / 1e-5 projector over
    # one epoch of ~380k QA on 8 GPUs (thousands of steps). Our epoch is ~60 steps of 4 samples, in which
    # 1e-6 would leave the encoder where it was; 1e-4 (a tenth of detect's peak) moves it measurably.
    # The projector, already aligned, gets no more than the encoder so that the encoder, not the
    # projector, has to absorb what the LLM's cross-entropy asks for.
    optim: OptimConfig = OptimConfig(lr=1e-4, weight_decay=0.01, warmup_steps=5, min_lr_ratio=0.1)
    projector_lr: float = 1e-4
    vqa_weight: float = 1.0  # paper: equal weights
    detection_weight: float = 1.0
    categories: tuple[str, ...] = QA_CATEGORIES
    max_qa_per_sample: int | None = 8
    answer_loss: AnswerLoss = AnswerLoss.PER_TOKEN  # as AlignConfig.answer_loss
    balance_yes_no: bool = False  # as AlignConfig.balance_yes_no
    existence_only: bool = False  # as AlignConfig.existence_only
    sector_knockout: float = 0.0  # as AlignConfig.sector_knockout

    def __post_init__(self) -> None:
        _check_categories("distill.categories", self.categories)
        _check_max_qa("distill.max_qa_per_sample", self.max_qa_per_sample)
        _check_existence_only("distill", self.existence_only, self.categories)
        _check_probability("distill.sector_knockout", self.sector_knockout)
        if self.projector_lr < 0 or self.vqa_weight < 0 or self.detection_weight < 0:
            raise ConfigError("distill: projector_lr, vqa_weight and detection_weight must be >= 0")


@dataclass(frozen=True)
class RandAuxConfig:
    """The ``rand-aux`` ablation: the distill stage (its ``distill`` settings) with a randomly initialised
    decoder of the LLM's architecture trained in place of the frozen LLM."""

    decoder_lr: float = 1e-4
    # The projector starts afresh (the init's was aligned to the real LLM), so at align's rate.
    projector_lr: float = 1e-3
    # Decoder layers; None: as many as the LLM (the paper's "identical architecture").
    num_layers: int | None = None
    init_seed: int = 0

    def __post_init__(self) -> None:
        bad_layers = self.num_layers is not None and self.num_layers < 1
        if min(self.decoder_lr, self.projector_lr) <= 0 or bad_layers:
            raise ConfigError("rand_aux: decoder_lr and projector_lr must be > 0, num_layers >= 1")


@dataclass(frozen=True)
class PlanConfig:
    """The planning head on the frozen BEV; the same recipe for the baseline and distilled encoders."""

    loop: LoopConfig = LoopConfig(epochs=20.0, global_batch=8, checkpoint_every=50)  # UniAD: 20 epochs
    optim: OptimConfig = OptimConfig(lr=1e-3, weight_decay=0.01, warmup_steps=10, min_lr_ratio=0.05)
    planner: PlannerConfig = PlannerConfig()
    cache_bev: bool = True


@dataclass(frozen=True)
class ValConfig:
    """What each stage measures on ``--val`` at its end (rank 0)."""

    max_samples: int = 16  # validation samples, spread over the split; ~30 s each with SmolLM2
    # Yes/no questions answered greedily per sample for the accuracy figure (align, distill).
    max_yes_no_per_sample: int = 4


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    model: ModelConfig = ModelConfig()
    data: DataConfig = DataConfig()
    detect: DetectConfig = DetectConfig()
    align: AlignConfig = AlignConfig()
    distill: DistillConfig = DistillConfig()
    rand_aux: RandAuxConfig = RandAuxConfig()
    plan: PlanConfig = PlanConfig()
    val: ValConfig = ValConfig()
    # torch threads per process; None leaves torch's default.
    threads: int | None = 2


# ---------------------------------------------------------------------------------------------
# Presets


def cpu_preset() -> TrainConfig:
    """The shipped size (the dataclass defaults): BEV 50x50 x 128 channels, 3 layers, 224x400 input,
    10x10 = 100 BEV tokens into SmolLM2-135M."""
    return TrainConfig()


def tiny_preset() -> TrainConfig:
    """Seconds per stage on a one-scene split at camera scale 0.1 with the ``tiny`` LLM (tests)."""
    grid = BevGrid(rows=8, cols=8)
    encoder = BevEncoderConfig(
        grid=grid,
        embed_dim=16,
        num_layers=1,
        num_heads=2,
        num_z_anchors=2,
        sca_points_per_anchor=1,
        tsa_points=2,
        ffn_dim=32,
        dropout=0.1,
        image_hw=(32, 64),
        backbone=BackboneConfig(
            stem_channels=8, stage_channels=(8, 8, 16, 16), fpn_stages=(2, 3), fpn_channels=16, norm_groups=4
        ),
    )
    loop = LoopConfig(epochs=1.0, global_batch=2, checkpoint_every=2, log_every=1)
    return TrainConfig(
        model=ModelConfig(
            encoder=encoder,
            detection=DetectionConfig(grid=grid, in_channels=16, head_channels=8),
            projector=ProjectorConfig(downsample=Downsample.MAX_POOL, token_grid=(4, 4)),
            llm="tiny",
            history=True,
            image_token_grid=(1, 2),  # the whole coarsest level of 32x64 images
        ),
        detect=DetectConfig(loop=loop, optim=OptimConfig(lr=3e-3, warmup_steps=0)),
        align=AlignConfig(loop=loop, optim=OptimConfig(lr=3e-3), max_qa_per_sample=4),
        distill=DistillConfig(loop=loop, optim=OptimConfig(lr=1e-3), projector_lr=1e-3, max_qa_per_sample=4),
        rand_aux=RandAuxConfig(decoder_lr=1e-3),
        plan=PlanConfig(
            loop=loop, optim=OptimConfig(lr=3e-3), planner=PlannerConfig(in_channels=16, hidden=16)
        ),
        val=ValConfig(max_samples=2, max_yes_no_per_sample=2),
        threads=1,  # models this small gain nothing from a second thread
    )


PRESETS: dict[str, typing.Callable[[], TrainConfig]] = {"cpu": cpu_preset, "tiny": tiny_preset}


def preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()


# ---------------------------------------------------------------------------------------------
# JSON <-> dataclasses


def load_config(path: Path | str | None, base: TrainConfig) -> TrainConfig:
    """``base`` with the keys of the JSON file at ``path`` applied (None: ``base`` itself)."""
    if path is None:
        return base
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from e
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    return apply_overrides(base, data, str(path))
