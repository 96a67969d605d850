"""The DriveLM question picker: a key frame's questions as dropdown options, grouped and searchable.

viser dropdown options are plain strings and must be unique, so each question gets one label: its
number in the key frame's list (DriveLM's category order, so the number also groups by category), its
category and its whole text with every c-tag written as a name, ``c1 (car, CAM_FRONT, 12 m)``. Nothing
is cut: two options that read the same would leave the user guessing which one they picked. The label
is only what is shown; picking it gives the question exactly as the QA file wrote it, c-tags and all,
since that is what the model was trained on.

Nothing here imports viser or the Session.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from app.chat import safe_text
from app.probes import link_tags
from model.data.drivelm import QA_CATEGORIES, parse_tag
from model.data.sample import Box3D, Sample

if TYPE_CHECKING:
    from app.session import DriveLMQuestion

ALL_CATEGORIES = "all"
CATEGORY_OPTIONS: tuple[str, ...] = (ALL_CATEGORIES, *QA_CATEGORIES)
PICK_QUESTION = "— pick a DriveLM question —"
NO_QUESTIONS = "— no DriveLM questions for this key frame —"
NO_MATCH = "— no question matches —"
PLACEHOLDERS: tuple[str, ...] = (PICK_QUESTION, NO_QUESTIONS, NO_MATCH)
# Anything that starts like a c-tag; parse_tag then decides whether it is one (a malformed one stays raw).
_TAG_CANDIDATE = re.compile(r"<c[0-9]+,[^<>]*>")


@dataclass(frozen=True)
class QuestionChoice:
    """One DriveLM question of the shown key frame as the picker offers it."""

    label: str  # the dropdown option: unique within the key frame, never shortened
    category: str  # perception / prediction / planning / behavior
    question: str  # as the QA file wrote it: what goes into the Question field
    readable: str  # the question with c-tags as names: what the search looks in


def object_name(box: Box3D) -> str:
    """A short class name people read: the detection class, else the last part of the category."""
    name = box.detection_class or box.category.rsplit(".", 1)[-1]
    return name.replace("_", " ")


def readable_question(question: str, boxes_by_tag: dict[str, Box3D | None]) -> str:
    """``question`` on one line with each c-tag as ``c1 (car, CAM_FRONT, 12 m)``, or ``c1 (CAM_FRONT)``
    when it names no box of the key frame. ``boxes_by_tag`` is keyed by the tag as ``str(tag)`` writes
    it, so a tag written with other decimals in the file still finds its box."""

    def name(match: re.Match[str]) -> str:
        try:
            tag = parse_tag(match.group(0))
        except ValueError:
            return match.group(0)
        box = boxes_by_tag.get(str(tag))
        if box is None:
            return f"c{tag.index} ({tag.camera})"
        return f"c{tag.index} ({object_name(box)}, {tag.camera}, {box.distance:.0f} m)"

    return " ".join(_TAG_CANDIDATE.sub(name, safe_text(question)).split())


def question_choices(questions: Sequence[DriveLMQuestion], sample: Sample) -> list[QuestionChoice]:
    """The picker's options for ``sample``'s DriveLM ``questions``, in their order. C-tags are linked
    to ground-truth boxes by the rule the c-tag panel uses (``link_tags``), so both name the same box."""
    links = link_tags([("question", q.question) for q in questions], sample)
    boxes = {box.token: box for box in sample.boxes}
    boxes_by_tag = {
        str(link.tag): boxes.get(link.box_token) if link.box_token is not None else None for link in links
    }
    choices = []
    for number, q in enumerate(questions, start=1):
        readable = readable_question(q.question, boxes_by_tag)
        choices.append(
            QuestionChoice(f"{number}. {q.category} · {readable}", q.category, q.question, readable)
        )
    return choices


def filter_choices(choices: Sequence[QuestionChoice], category: str, search: str) -> list[QuestionChoice]:
    """The choices of ``category`` (ALL_CATEGORIES: every one) whose readable text holds ``search``,
    ignoring case and runs of spaces."""
    needle = " ".join(search.split()).casefold()
    return [
        c for c in choices if category in (ALL_CATEGORIES, c.category) and needle in c.readable.casefold()
    ]


def dropdown_options(choices: Sequence[QuestionChoice], shown: Sequence[QuestionChoice]) -> list[str]:
    """The dropdown's options: a placeholder first (the dropdown always shows its first option, and
    showing a question would look like one was picked), then the labels of ``shown``; a key frame with
    no questions and a filter that matches none each say so."""
    if not choices:
        return [NO_QUESTIONS]
    if not shown:
        return [NO_MATCH]
    return [PICK_QUESTION] + [c.label for c in shown]


def choice_for(choices: Sequence[QuestionChoice], label: str) -> QuestionChoice | None:
    """The choice shown as ``label``; None for a placeholder or a label of another key frame."""
    return next((c for c in choices if c.label == label), None)
