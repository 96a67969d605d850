"""Does the BEV see, before the LLM is asked to read it? The existence baselines of one detector artifact.

Between detect and align the question is whether the BEV holds what an existence question asks. The
region-masked probe, the detection rule and the occupancy readout (``model.eval.baselines``) answer it
without an LLM: fitted on training key frames, scored on every val existence question, against the
majority class. An encoder none of whose readouts beats the majority class on val gives the LLM nothing
to read, so align should not start on it.

    python -m model.eval.stage_check runs/detect --train data/train --val data/val [--require]

After align the question is whether the LLM reads it. An artifact with a projector (align, distill, the
shipped checkpoints) is also asked every val existence question through its LLM on the fp32 path, as
the evaluation asks them (greedy, a few new tokens, the first word parsed; an unparsed answer is
wrong): the ``llm`` entry.

Prints one JSON object: per baseline (and the LLM), val accuracy, yes-recall and the 95 % interval of
(baseline − majority), resampling whole key frames. ``--require`` exits 1 unless some readout has an interval
above 0 (the gate ``scripts/train_shipped.sh`` applies before align). Exit 2: bad
arguments or data.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.assemble import DetectorModel, ModelLoadError, load_bevlm, load_detector, saved_llm_name
from model.config import ConfigError
from model.data.answers import parse_yes_no
from model.data.drivelm import load_drivelm
from model.data.sample import DataError
from model.data.split import TrainSplit, spread
from model.eval.baselines import ProbeConfig
from model.eval.detection import detector_bev
from model.eval.existence import ExistenceQuestion, collect_existence_questions
from model.eval.options import Caps
from model.eval.qa_eval import Baseline, SampleFeatures, fit_baselines, predict_baselines, sample_features
from model.eval.tables import paired_difference_ci
from model.lm.bevlm import BevPrefix
from model.lm.checkpoint import CheckpointError, read_checkpoint_info
from model.lm.llm import llm_spec_from_arg, load_llm


@dataclass(frozen=True)
class BaselineScore:
    accuracy: float
    yes_recall: float | None  # None when val has no "yes" question
    ci_vs_majority: tuple[float, float] | None  # None for the majority class itself


@dataclass(frozen=True)
class LlmScore:
    """The artifact's own LLM on the val existence questions."""

    llm: str
    score: BaselineScore
    parsed_share: float  # answers whose first word is a yes or a no


@dataclass(frozen=True)
class StageCheck:
    checkpoint: str
    val_questions: int
    val_frames: int
    val_yes_share: float
    train_questions: int
    train_frames: int
    scores: dict[str, BaselineScore]  # Baseline.value -> its val score
    train_accuracy: dict[str, float]
    llm: LlmScore | None  # None: the artifact has no projector (a detect stage)
    seconds: float

    @property
    def sees(self) -> bool:
        """Some readout (probe, detection rule, occupancy) beats the majority class on val (its interval
        above 0)."""
        return any(
            s.ci_vs_majority is not None and s.ci_vs_majority[0] > 0
            for name, s in self.scores.items()
            if name != Baseline.MAJORITY.value
        )


def _bevs(detector: DetectorModel, split: TrainSplit, tokens: Sequence[str]) -> dict[str, torch.Tensor]:
    """The detector's BEV of each key frame in ``tokens``, encoded once for the baselines and the LLM."""
    bev_of = detector_bev(detector, split)
    by_token = {item.token: item for item in split.items}
    with torch.no_grad():
        return {t: bev_of(by_token[t]) for t in tokens}


def _features(
    detector: DetectorModel, split: TrainSplit, bevs: Mapping[str, torch.Tensor]
) -> dict[str, SampleFeatures]:
    grid = detector.model.encoder.grid
    with torch.no_grad():
        return {t: sample_features(bev, split.sample(t), detector.head, grid) for t, bev in bevs.items()}


def _score(
    guesses: Sequence[bool], questions: Sequence[ExistenceQuestion], majority: Sequence[bool] | None
) -> BaselineScore:
    """``majority``: the majority class's guesses to compare with; None for the majority class itself."""
    truth = np.array([q.answer for q in questions])
    hits = np.array(guesses) == truth
    ci = None
    if majority is not None:
        majority_hits = (np.array(majority) == truth).astype(float)
        units = [q.sample_token for q in questions]
        ci = paired_difference_ci(hits.astype(float), majority_hits, units=units)
    return BaselineScore(
        accuracy=float(hits.mean()),
        yes_recall=float(np.array(guesses)[truth].mean()) if truth.any() else None,
        ci_vs_majority=ci,
    )


def _llm_score(
    checkpoint: Path,
    val_bevs: Mapping[str, torch.Tensor],
    questions: Sequence[ExistenceQuestion],
    majority: Sequence[bool],
    max_new_tokens: int,
) -> LlmScore | None:
    """The artifact's LLM answering ``questions``, or None when the artifact has no projector."""
    info = read_checkpoint_info(checkpoint)
    if "projector" not in info.modules:
        return None
    vm = load_bevlm("checkpoint", checkpoint, load_llm(llm_spec_from_arg(saved_llm_name(info))))
    prefixes: dict[str, BevPrefix] = {}
    parsed: list[bool | None] = []
    with torch.no_grad():
        for q in questions:
            token = q.sample_token
            if token not in prefixes:
                prefixes[token] = vm.model.prefill(vm.model.tokens(val_bevs[token]))
            reply = vm.model.answer(prefixes[token], q.question, max_new_tokens, capture_attention=False)
            parsed.append(parse_yes_no(reply.text))
    # An unparsed answer is wrong: the guess that is not the truth.
    guesses = [p if p is not None else not q.answer for p, q in zip(parsed, questions, strict=True)]
    share = sum(p is not None for p in parsed) / len(parsed)
    return LlmScore(vm.model.llm_info.name, _score(guesses, questions, majority), share)


def stage_check(
    checkpoint: Path,
    train: TrainSplit,
    val: TrainSplit,
    max_train_frames: int = 60,
    llm_new_tokens: int = Caps().yes_no_tokens,
) -> StageCheck:
    """Fit the baselines on up to ``max_train_frames`` evenly spread training key frames and score them on
    every existence question of ``val``."""
    start = time.perf_counter()
    detector = load_detector(checkpoint)
    if train.drivelm_path is None or val.drivelm_path is None:
        raise DataError(f"{train.root} and {val.root} both need a DriveLM file (*drivelm*.json)")
    train_tokens = [i.token for i in spread(train.items, max_train_frames)]
    kept = set(train_tokens)
    train_all = collect_existence_questions(
        load_drivelm(train.drivelm_path), {i.token: train.sample(i.token) for i in train.items}, "train"
    )
    train_q = tuple(q for q in train_all.questions if q.sample_token in kept)
    val_q = collect_existence_questions(
        load_drivelm(val.drivelm_path), {i.token: val.sample(i.token) for i in val.items}, "val"
    ).questions
    if not train_q or not val_q:
        raise DataError("the stage check needs existence questions in both splits")
    val_tokens = sorted({q.sample_token for q in val_q})
    fit = fit_baselines(
        train_q, _features(detector, train, _bevs(detector, train, train_tokens)), ProbeConfig()
    )
    val_bevs = _bevs(detector, val, val_tokens)
    guesses = predict_baselines(fit, val_q, _features(detector, val, val_bevs))
    majority = guesses[Baseline.MAJORITY]
    return StageCheck(
        checkpoint=str(checkpoint),
        val_questions=len(val_q),
        val_frames=len(val_tokens),
        val_yes_share=float(np.mean([q.answer for q in val_q])),
        train_questions=len(train_q),
        train_frames=len(train_tokens),
        scores={
            b.value: _score(g, val_q, None if b is Baseline.MAJORITY else majority)
            for b, g in guesses.items()
        },
        train_accuracy={b.value: a for b, a in fit.train_accuracy.items()},
        llm=_llm_score(checkpoint, val_bevs, val_q, majority, llm_new_tokens),
        seconds=time.perf_counter() - start,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Existence baselines of one detector artifact on val.")
    parser.add_argument(
        "checkpoint", type=Path, help="a stage's artifact with encoder + detection (and a projector: the LLM)"
    )
    parser.add_argument("--train", type=Path, required=True, help="the split the baselines are fitted on")
    parser.add_argument("--val", type=Path, required=True, help="the split they are scored on")
    parser.add_argument("--max-train-frames", type=int, default=60)
    parser.add_argument("--require", action="store_true", help="exit 1 unless a readout beats majority")
    args = parser.parse_args(argv)
    try:
        check = stage_check(
            args.checkpoint, TrainSplit(args.train), TrainSplit(args.val), args.max_train_frames
        )
    except (CheckpointError, ConfigError, ModelLoadError, DataError, ValueError) as e:
        print(f"stage check: {e}", file=sys.stderr)
        return 2
    print(json.dumps(dataclasses.asdict(check) | {"sees": check.sees}, indent=2))
    if args.require and not check.sees:
        print(
            "stage check: no readout (probe, detection rule, occupancy) beats the majority class on val: "
            "the BEV does not yet hold what the existence questions ask",
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
