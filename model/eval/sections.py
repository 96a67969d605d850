"""What each section of an evaluation run returns: the answers and scores ``model.eval.run`` computes,
as plain data for ``rows``, ``claims``, ``results_json`` and ``report`` to read.

One dataclass per section (``QaResult`` for the answering pass the QA sections share), and ``Sections``
holding them all. Nothing here computes a score.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.data.drivelm import DriveLMFile
from model.data.ego3d import Ego3DItem
from model.data.geometry import BevGrid
from model.drive.planning import ClosedLoopRun, L2Report, NcapOverSeeds
from model.eval.detection import DetectionScores
from model.eval.ego3d_eval import Ego3DScores
from model.eval.existence import ExistenceQuestion, ExistenceSet
from model.eval.language import DriveLMPrediction, DriveLMScores, LanguageScores
from model.eval.metrics import ExistenceReport
from model.eval.options import Caps
from model.eval.pointing import PointingScores
from model.eval.qa_eval import (
    AnswerBook,
    Baseline,
    BaselineFit,
    OpenQuestion,
    Query,
    Section,
    drivelm_queries,
    ego3d_queries,
    existence_queries,
    open_queries,
)
from model.lm.attribution import MapMethod

# ---------------------------------------------------------------------------------------------
# 1. The QA pass


@dataclass(frozen=True)
class QaSelection:
    existence: list[ExistenceQuestion]
    open_ended: list[OpenQuestion]
    drivelm_test: DriveLMFile
    ego3d: list[Ego3DItem]

    def queries(self, caps: Caps, full: bool) -> dict[Section, list[Query]]:
        out = {
            Section.EXISTENCE: existence_queries(self.existence, caps.yes_no_tokens),
            Section.OPEN_ENDED: open_queries(self.open_ended, caps.open_tokens),
        }
        if full:
            out[Section.DRIVELM] = drivelm_queries(self.drivelm_test, caps.open_tokens)
            out[Section.EGO3D] = ego3d_queries(self.ego3d, caps.ego3d_tokens)
        return out


@dataclass(frozen=True)
class ModelFacts:
    """What the tables say about a QA model besides its answers."""

    tokens: int  # visual tokens the LLM reads
    encoder_params: int
    encoder_fingerprint: str
    llm: str


@dataclass(frozen=True, eq=False)  # holds arrays: compare by identity
class ExistenceMaps:
    """One model's maps of the selected existence questions' answers, in question order."""

    grid: BevGrid  # the maps' grid (the model's BEV grid)
    maps: dict[MapMethod, list[np.ndarray]]  # (rows, cols) per question
    faithfulness: dict[MapMethod, list[float]]  # knock-out score per question (NaN: empty answer)
    pointing: dict[MapMethod, PointingScores]  # each method's pointing game on these maps


@dataclass(frozen=True, eq=False)
class QaResult:
    selection: QaSelection
    books: dict[str, AnswerBook]
    facts: dict[str, ModelFacts]
    baselines: dict[Baseline, list[bool]]  # predictions on selection.existence
    fit: BaselineFit | None
    missing: dict[str, str]  # model or "baselines" -> reason
    llm_name: str
    # HEADLINE_MODELS -> sample token -> nuScenes submission boxes, on every val key frame
    detections: dict[str, dict[str, list[dict]]] = field(default_factory=dict)
    # HEADLINE_MODELS -> the maps of the selected existence questions' answers
    existence_maps: dict[str, ExistenceMaps] = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------
# 2. The QA sections


@dataclass(frozen=True)
class ExistenceSection:
    questions: list[ExistenceQuestion]
    reports: dict[str, ExistenceReport]  # model name or Baseline value -> report
    texts: dict[str, list[str]]  # model -> raw answers, in question order
    correct: dict[str, list[bool]]  # model name or Baseline value -> per question, in question order


@dataclass(frozen=True)
class LanguageSection:
    questions: list[OpenQuestion]
    scores: dict[str, LanguageScores]
    texts: dict[str, list[str]]
    meteor: bool


@dataclass(frozen=True)
class DriveLMSection:
    test: DriveLMFile
    scores: dict[str, DriveLMScores]
    predictions: dict[str, list[DriveLMPrediction]]


@dataclass(frozen=True)
class Ego3DSection:
    items: list[Ego3DItem]
    scores: dict[str, Ego3DScores]
    texts: dict[str, list[str]]


@dataclass(frozen=True)
class DetectionSection:
    """nuscenes-devkit's DetectionEval of each model's detection head on the val split."""

    split_name: str  # the custom split in <val>/<version>/splits.json
    scores: dict[str, DetectionScores]  # model -> scores
    ground_truth: DetectionScores | None  # the GT as the prediction: AP 1 for every class present
    submissions: dict[str, dict[str, list[dict]]]  # model -> the scored submission's results
    missing: dict[str, str]  # model or "ground_truth" -> why it has no scores


@dataclass(frozen=True)
class PointingSection:
    """Where the headline models' answers looked, on the existence questions (``model.eval.pointing``)."""

    scores: dict[str, dict[MapMethod, PointingScores]]  # model -> map method -> scores
    missing: dict[str, str]
    default_method: MapMethod = MapMethod.MEAN  # the best-pointing method: the viewer's default
    # model -> map method -> share of the correctly answered existence questions whose map has a
    # faithfulness score > 0 (knocking out its top cells costs the answer more than random cells)
    faithful_share: dict[str, dict[MapMethod, float]] = field(default_factory=dict)

    def default_scores(self) -> dict[str, PointingScores]:
        """model -> the scores of the default method's maps."""
        return {n: by[self.default_method] for n, by in self.scores.items() if self.default_method in by}


# ---------------------------------------------------------------------------------------------
# 3. Planning


@dataclass(frozen=True)
class OpenLoopSection:
    l2: dict[str, L2Report]
    collision_at: dict[str, dict[int, float]]
    collision_average: dict[str, dict[int, float]]
    samples: dict[str, int]
    missing: dict[str, str]
    l2_per_plan: dict[str, dict[str, float]] = field(default_factory=dict)  # model -> OpenLoopResult's


@dataclass(frozen=True)
class ClosedLoopSection:
    summaries: dict[str, NcapOverSeeds]
    runs: dict[str, list[ClosedLoopRun]]
    config: dict[str, Any]  # the ClosedLoopConfig used, as JSON
    missing: dict[str, str]


# ---------------------------------------------------------------------------------------------
# All of them


@dataclass(frozen=True)
class Sections:
    qa: QaResult
    existence: ExistenceSection
    language: LanguageSection
    drivelm: DriveLMSection
    ego3d: Ego3DSection
    detection: DetectionSection
    pointing: PointingSection
    open_loop: OpenLoopSection
    closed_loop: ClosedLoopSection
    projector_note: str
    val_existence: ExistenceSet  # the filter's counts on the whole val file
    frames: int  # val key frames the QA sections used
