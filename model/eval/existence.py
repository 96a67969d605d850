"""Object-existence questions of an evaluation split, filtered as the paper does.

Each question is parsed back to (class, status, view) by ``model.data.existence_query``.

The paper's filter (appendix, "DriveLM Dataset"): keep a question only when the ground-truth objects
it refers to lie within the BEV range (|x|, |y| <= 51.2 m), judging it against the 3D annotations
filtered the same way. Here the range-filtered annotations answer the question with the generator's
own rules (``frame_objects``: class, view sector from the calibration, status from attributes or
velocity); a question is kept when that answer exists and equals the file's answer. A "Yes." whose
objects are all beyond 51.2 m, or an answer the annotations contradict, is dropped; so is a question
the annotations cannot settle (an object of the class in the view whose status is unknown).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from model.data.answers import parse_yes_no
from model.data.drivelm import DriveLMFile, iter_qa
from model.data.existence_query import (
    ExistenceQuery,
    answer_from_objects,
    parse_existence_question,
)
from model.data.sample import DataError, Sample
from model.data.world.questions import SceneObject, frame_objects, view_sectors


@dataclass(frozen=True)
class ExistenceQuestion:
    """One existence question of an evaluation split, with its ground-truth answer."""

    eval_id: str  # DriveLM's "<scene>_<frame>_<i>"
    sample_token: str
    question: str
    query: ExistenceQuery
    answer: bool


def answered_correctly(
    predicted: Sequence[bool | None], questions: Sequence[ExistenceQuestion]
) -> list[bool]:
    """Per question, whether the parsed answer is its truth; an unparsed answer (None) is wrong."""
    return [p == q.answer for p, q in zip(predicted, questions, strict=True)]


@dataclass(frozen=True)
class ExistenceSet:
    questions: tuple[ExistenceQuestion, ...]
    parsed: int  # existence questions found (before the filter)
    dropped_contradicted: int  # the range-filtered annotations give the other answer
    dropped_undetermined: int  # the annotations cannot settle it (unknown status)
    filtered: bool  # False when no samples were given and the filter was not applied

    @property
    def kept(self) -> int:
        return len(self.questions)


def collect_existence_questions(
    data: DriveLMFile, samples: Mapping[str, Sample] | None, source: str = "DriveLM file"
) -> ExistenceSet:
    """The perception QA that parse as existence questions, with the paper's filter when ``samples``
    (sample token -> Sample) is given. A parsed question whose answer is not yes/no raises DataError."""
    kept: list[ExistenceQuestion] = []
    parsed = contradicted = undetermined = 0
    objects_by_sample: dict[str, list[SceneObject]] = {}
    for record in iter_qa(data, ("perception",)):
        query = parse_existence_question(record.item.question)
        if query is None:
            continue
        answer = parse_yes_no(record.item.answer)
        if answer is None:
            raise DataError(
                f"{source}: QA {record.eval_id}: existence question {record.item.question!r} has "
                f"answer {record.item.answer!r}, expected yes or no"
            )
        parsed += 1
        if samples is not None:
            sample = samples.get(record.frame_token)
            if sample is None:
                raise DataError(
                    f"{source}: QA {record.eval_id}: no sample for key frame {record.frame_token}"
                )
            if record.frame_token not in objects_by_sample:
                objects_by_sample[record.frame_token] = frame_objects(sample, view_sectors(sample), {})
            truth = answer_from_objects(query, objects_by_sample[record.frame_token])
            if truth is None:
                undetermined += 1
                continue
            if truth != answer:
                contradicted += 1
                continue
        kept.append(
            ExistenceQuestion(record.eval_id, record.frame_token, record.item.question, query, answer)
        )
    return ExistenceSet(tuple(kept), parsed, contradicted, undetermined, filtered=samples is not None)
