"""Does an existence answer come from the asked place of the BEV? A counterfactual test of QA checkpoints
on the val split.

    python -m model.eval.sector_test checkpoints/baseline checkpoints/distilled --val data/val

Every val existence question is asked once as the evaluation asks it (greedy, a few new tokens, the first
word parsed). Then each question whose true answer is Yes and that the model answered Yes is asked again
with the LLM tokens of one view replaced, in two ways:

- ``swap``: by the same tokens of another val key frame, from another scene where possible, whose
  annotations answer the same question No. The asked view then shows a real place without such an
  object, so the right answer becomes No. Align's ``sector_swap`` trains the same kind of swap, on train
  frames only: for a model trained with it the val frames are still unseen, the intervention is not.
- ``mean``: by the sample's mean token. This is what align's and distill's ``sector_knockout`` trains, so
  for a model trained with it the mean test is not held out; the swap test is.

Each is done to the asked view and, as the control, to the opposite view (the same donor frame for the
swap). A model that reads the asked view turns many asked answers to No and few opposite ones; a model
that answers from a scene-level cue turns both alike. The figure is the difference of the two No shares,
with its 95 % interval resampling whole key frames.

``--maps`` also plays the pointing game (``model.eval.pointing``) with the named map methods on the
questions whose true answer is Yes, against a uniform-random cell of the asked sector.

Prints one JSON object, per checkpoint. Exit 2: bad arguments, checkpoint or data.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.assemble import LoadedBevLm, ModelLoadError, load_bevlm, saved_llm_name
from model.config import ConfigError
from model.data.answers import parse_yes_no
from model.data.drivelm import load_drivelm
from model.data.existence_query import answer_from_objects
from model.data.sample import DataError
from model.data.split import TrainSplit
from model.data.world.questions import frame_objects, view_sectors
from model.eval.existence import ExistenceQuestion, collect_existence_questions
from model.eval.options import Caps
from model.eval.pointing import OPPOSITE_VIEW
from model.eval.qa_eval import BevStore, Query, answer_maps, existence_queries
from model.eval.run import pointing_by_method
from model.eval.tables import paired_difference_ci
from model.lm.attribution import MapMethod
from model.lm.checkpoint import CheckpointError, read_checkpoint_info
from model.lm.llm import LoadedLlm, llm_spec_from_arg, load_llm
from model.lm.projector import tokens_replaced

SWAP = "swap"
MEAN = "mean"
INTERVENTIONS = (SWAP, MEAN)


@dataclass(frozen=True)
class Replaced:
    """One Yes question asked again with one view's tokens replaced."""

    sample_token: str
    question: str
    intervention: str  # SWAP or MEAN
    asked_no: bool  # the asked view replaced: answered No
    opposite_no: bool  # the opposite view replaced: answered No


@dataclass(frozen=True)
class InterventionScore:
    questions: int  # Yes questions answered Yes that the intervention could be applied to
    asked_no_share: float  # asked view replaced: share answered No (high: the answer read that view)
    opposite_no_share: float  # the control
    difference: float  # asked - opposite
    ci: tuple[float, float] | None  # 95 %, whole key frames resampled; None below two questions


@dataclass(frozen=True)
class PointingFigure:
    hit_rate: float
    random_rate: float
    questions: int
    median_mass_ratio: float
    median_opposite_correlation: float


@dataclass(frozen=True)
class SectorTest:
    checkpoint: str
    questions: int  # val existence questions asked
    frames: int
    accuracy: float  # an unparsed answer is wrong
    yes_recall: float
    answered_yes_correctly: int  # the questions the interventions start from
    interventions: dict[str, InterventionScore]
    pointing: dict[str, PointingFigure]  # per map method (empty without --maps)
    seconds: float


def view_mask(vm: LoadedBevLm, sample_token: str, view: str, split: TrainSplit) -> np.ndarray:
    """(N,) bool: the LLM tokens whose cell centre lies in ``view`` of the sample's rig."""
    return view_sectors(split.sample(sample_token)).sector_mask(vm.token_grid, view).ravel()


def replaced(tokens: torch.Tensor, mask: np.ndarray, source: torch.Tensor | None) -> torch.Tensor:
    """``tokens`` (1, N, hidden) with the ``mask`` (N,) tokens taken from ``source`` (1, N, hidden), or,
    with None, set to the sample's mean token."""
    return tokens_replaced(tokens, mask, tokens.mean(dim=1, keepdim=True) if source is None else source)


def donor_frame(
    question: ExistenceQuestion, frames: Sequence[str], objects: dict[str, list], scene_of: dict[str, str]
) -> str | None:
    """A key frame whose annotations answer ``question`` No: from another scene where one exists (a
    neighbouring frame of one scene shares most of its BEV), the choice seeded by the question."""
    own = question.sample_token
    candidates = [t for t in frames if t != own and answer_from_objects(question.query, objects[t]) is False]
    other_scene = [t for t in candidates if scene_of[t] != scene_of[own]]
    pool = other_scene or candidates
    return random.Random(question.eval_id).choice(pool) if pool else None


def intervention_score(items: Sequence[Replaced]) -> InterventionScore:
    asked = [float(r.asked_no) for r in items]
    opposite = [float(r.opposite_no) for r in items]
    ci = (
        paired_difference_ci(asked, opposite, units=[r.sample_token for r in items])
        if len(items) >= 2
        else None
    )
    a = float(np.mean(asked)) if items else math.nan
    o = float(np.mean(opposite)) if items else math.nan
    return InterventionScore(len(items), a, o, a - o, ci)


@torch.no_grad()
def sector_test(
    vm: LoadedBevLm,
    split: TrainSplit,
    questions: Sequence[ExistenceQuestion],
    maps: Sequence[MapMethod] = (),
    new_tokens: int = Caps().yes_no_tokens,
) -> SectorTest:
    start = time.perf_counter()
    store = BevStore(split)
    frames = sorted({q.sample_token for q in questions})
    tokens = {t: vm.model.tokens(store.bev(vm, t)) for t in frames}  # (1, N, hidden) each
    objects = {t: frame_objects(split.sample(t), view_sectors(split.sample(t)), {}) for t in frames}
    scene_of = {t: split.sample(t).scene_token for t in frames}

    def says_no(bev_tokens: torch.Tensor, question: str) -> bool:
        return (
            parse_yes_no(vm.model.answer(bev_tokens, question, new_tokens, capture_attention=False).text)
            is False
        )

    answers: dict[ExistenceQuestion, bool | None] = {}  # parsed; None: unparsed
    for t in frames:
        prefix = vm.model.prefill(tokens[t])
        for q in (q for q in questions if q.sample_token == t):
            answers[q] = parse_yes_no(vm.model.answer(prefix, q.question, new_tokens, False).text)
    ordered = [answers[q] for q in questions]
    right = [a == q.answer for a, q in zip(ordered, questions, strict=True)]
    yes = [q for q in questions if q.answer]
    starting = [q for q in yes if answers[q] is True]

    results: list[Replaced] = []
    for q in starting:
        t, view = q.sample_token, q.query.view
        asked_mask = view_mask(vm, t, view, split)
        opposite_mask = view_mask(vm, t, OPPOSITE_VIEW[view], split)
        donor = donor_frame(q, frames, objects, scene_of)
        for intervention in INTERVENTIONS:
            if intervention == SWAP and donor is None:
                continue
            source = tokens[donor] if intervention == SWAP else None
            results.append(
                Replaced(
                    t,
                    q.question,
                    intervention,
                    asked_no=says_no(replaced(tokens[t], asked_mask, source), q.question),
                    opposite_no=says_no(replaced(tokens[t], opposite_mask, source), q.question),
                )
            )

    by_intervention = {
        i: intervention_score([r for r in results if r.intervention == i]) for i in INTERVENTIONS
    }
    pointing: dict[str, PointingFigure] = {}
    if maps:
        queries: list[Query] = existence_queries(yes, new_tokens)
        found = answer_maps(vm, store, queries, tuple(maps))
        heats = {m: [found.maps[m][query] for query in queries] for m in maps}
        for method, scores in pointing_by_method(yes, vm.bev_grid, heats, split).items():
            pointing[method.value] = PointingFigure(
                scores.hit_rate,
                scores.random_rate,
                len(scores.hits),
                scores.median_mass_ratio,
                scores.median_opposite_correlation,
            )
    return SectorTest(
        checkpoint=str(vm.source),
        questions=len(questions),
        frames=len(frames),
        accuracy=float(np.mean(right)),
        yes_recall=float(np.mean([answers[q] is True for q in yes])) if yes else math.nan,
        answered_yes_correctly=len(starting),
        interventions=by_intervention,
        pointing=pointing,
        seconds=time.perf_counter() - start,
    )


def val_questions(split: TrainSplit, max_frames: int | None) -> list[ExistenceQuestion]:
    """Every existence question of ``split`` (the evaluation's filter), on its first ``max_frames`` key
    frames (None: all)."""
    if split.drivelm_path is None:
        raise DataError(f"{split.root} needs a DriveLM file (*drivelm*.json)")
    samples = {i.token: split.sample(i.token) for i in split.items}
    kept = {i.token for i in split.items[:max_frames]}
    found = collect_existence_questions(load_drivelm(split.drivelm_path), samples, str(split.drivelm_path))
    return [q for q in found.questions if q.sample_token in kept]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Do existence answers come from the asked view of the BEV?")
    parser.add_argument("checkpoints", type=Path, nargs="+", help="QA checkpoints (with a projector)")
    parser.add_argument("--val", type=Path, required=True, help="the split the questions come from")
    parser.add_argument("--max-frames", type=int, help="the first N key frames only (default: all)")
    parser.add_argument(
        "--maps",
        nargs="*",
        default=[],
        choices=[m.value for m in MapMethod],
        help="map methods to play the pointing game with (default: none)",
    )
    args = parser.parse_args(argv)
    try:
        split = TrainSplit(args.val)
        questions = val_questions(split, args.max_frames)
        if not questions:
            raise DataError(f"{args.val} holds no existence question")
        llms: dict[str, LoadedLlm] = {}
        out = {}
        for checkpoint in args.checkpoints:
            info = read_checkpoint_info(checkpoint)
            if "projector" not in info.modules:
                raise CheckpointError(f"{checkpoint} has no projector: it cannot answer questions")
            name = saved_llm_name(info)
            if name not in llms:
                llms[name] = load_llm(llm_spec_from_arg(name))
            vm = load_bevlm(checkpoint.name, checkpoint, llms[name])
            result = sector_test(vm, split, questions, [MapMethod(m) for m in args.maps])
            out[str(checkpoint)] = dataclasses.asdict(result)
            print(f"{checkpoint}: {result.seconds:.0f} s", file=sys.stderr, flush=True)
    except (CheckpointError, ConfigError, ModelLoadError, DataError, ValueError) as e:
        print(f"sector test: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
