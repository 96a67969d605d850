"""The DriveLM question picker: options of a generated key frame (labels, c-tag names, filters, picking)
as plain functions, then the widgets on the tiny backend's tab."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest
from test_panels import backend, ui, wait_for  # noqa: F401  (backend, ui: the panel fixtures)
from test_session import LONG_Q, SHORT_Q, YES_NO_Q

from app.config import resolve_dataset
from app.probes import box_tag, object_question
from app.questions import (
    ALL_CATEGORIES,
    NO_MATCH,
    NO_QUESTIONS,
    PICK_QUESTION,
    PLACEHOLDERS,
    QuestionChoice,
    choice_for,
    dropdown_options,
    filter_choices,
    object_name,
    question_choices,
)
from app.session import DriveLMQuestion
from model.data.drivelm import QA_CATEGORIES, KeyFrame, format_tag, load_drivelm, parse_tags
from model.data.nuscenes import NuScenes
from model.data.sample import Sample
from model.data.world.generate import default_config, generate_split


@dataclass(frozen=True)
class GeneratedFrame:
    sample: Sample
    frame: KeyFrame
    questions: list[DriveLMQuestion]


def _questions(frame: KeyFrame) -> list[DriveLMQuestion]:
    return [DriveLMQuestion(c, item.question, item.answer) for c, item in frame.all_qa()]


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> list[GeneratedFrame]:
    """Every key frame of a tiny generated world (one scene, two key frames), as the generator wrote
    its DriveLM file: the questions the viewer offers for a real split."""
    root: Path = tmp_path_factory.mktemp("picker_world")
    generate_split(root, default_config("demo", scenes=1, seconds=1.0, scale=0.2, workers=1), progress=False)
    paths = resolve_dataset(root, None, None)
    assert paths.drivelm is not None
    dataset = NuScenes(root, paths.version)
    frames = []
    for scene in load_drivelm(paths.drivelm).scenes.values():
        for token, frame in scene.key_frames.items():
            frames.append(GeneratedFrame(dataset.sample(token), frame, _questions(frame)))
    assert frames
    return frames


def _tagged(frames: list[GeneratedFrame]) -> GeneratedFrame:
    """A key frame whose questions name objects by c-tag."""
    for f in frames:
        if any(parse_tags(q.question) for q in f.questions):
            return f
    raise AssertionError("the generated world asks about no object by c-tag")


def _seen_box(sample: Sample):
    """The nearest box some camera sees (it has a c-tag)."""
    for box in sorted(sample.boxes, key=lambda b: b.distance):
        try:
            return box, box_tag(sample, box)
        except ValueError:
            continue
    raise AssertionError("no visible box in the generated key frame")


def test_generated_key_frames_get_unique_whole_labels_in_category_order(generated):
    for f in generated:
        choices = question_choices(f.questions, f.sample)
        assert [c.question for c in choices] == [q.question for q in f.questions]
        labels = [c.label for c in choices]
        assert len(set(labels)) == len(labels) and not set(labels) & set(PLACEHOLDERS)
        # Without their numbers, labels differ exactly where the questions differ: nothing was cut off
        # that told two questions apart.
        texts = [label.split(". ", 1)[1] for label in labels]
        assert len(set(texts)) == len({q.question for q in f.questions})
        assert all(c.label.endswith(c.readable) and "…" not in c.label for c in choices)
        # Grouped: numbered in DriveLM's category order, each label naming its category.
        assert [c.category for c in choices] == sorted((c.category for c in choices), key=QA_CATEGORIES.index)
        assert all(c.label.startswith(f"{i}. {c.category} · ") for i, c in enumerate(choices, start=1))
        # Every c-tag the generator wrote names one of the key frame's boxes.
        assert not any("<c" in c.readable for c in choices)


def test_ctags_read_as_object_camera_and_distance(generated):
    f = _tagged(generated)
    box, tag = _seen_box(f.sample)
    name = f"c1 ({object_name(box)}, {tag.camera}, {box.distance:.0f} m)"
    asked = object_question(0, tag)  # "What is the moving status of object <c1,...>?"
    # The same tag with other decimals still names the box; one where no box is stays a camera; a
    # malformed one is left as written.
    two_decimals = f"Is <c1,{tag.camera},{tag.x:.2f},{tag.y:.2f}> moving?"
    nowhere = f"Is {format_tag(2, 'CAM_BACK', 0.5, 0.5)} parked?"
    malformed = "Is <c3,CAM_NOPE,1,2> parked?"
    questions = [DriveLMQuestion("perception", q, None) for q in (asked, two_decimals, nowhere, malformed)]
    readable = [c.readable for c in question_choices(questions, f.sample)]
    assert readable == [
        f"What is the moving status of object {name}?",
        f"Is {name} moving?",
        "Is c2 (CAM_BACK) parked?",
        malformed,
    ]


def test_category_and_search_filter_the_readable_questions(generated):
    f = _tagged(generated)
    choices = question_choices(f.questions, f.sample)
    assert filter_choices(choices, ALL_CATEGORIES, "") == choices
    for category in QA_CATEGORIES:
        shown = filter_choices(choices, category, "")
        assert [c.question for c in shown] == [item.question for item in f.frame.items(category)]
    # Case and spaces aside, over the readable text: the object's name finds the questions about it,
    # the raw tag's coordinates (no longer shown) find nothing.
    box, tag = _seen_box(f.sample)
    tagged = [c for c in choices if "c1 (" in c.readable]
    assert tagged and filter_choices(choices, ALL_CATEGORIES, "  C1  (") == tagged
    planning = filter_choices(choices, "planning", "c1 (")
    assert planning and all(c.category == "planning" and "c1 (" in c.readable for c in planning)
    first_tag = next(t for q in f.questions for t in parse_tags(q.question))
    assert filter_choices(choices, ALL_CATEGORIES, f"{first_tag.x:.1f},{first_tag.y:.1f}") == []
    # What the dropdown then shows.
    assert dropdown_options(choices, filter_choices(choices, ALL_CATEGORIES, "no such words")) == [NO_MATCH]
    assert dropdown_options([], []) == [NO_QUESTIONS]
    assert dropdown_options(choices, planning) == [PICK_QUESTION] + [c.label for c in planning]


def test_picking_a_label_gives_the_question_as_written(generated):
    f = _tagged(generated)
    choices = question_choices(f.questions, f.sample)
    for c in choices:
        picked = choice_for(choices, c.label)
        assert isinstance(picked, QuestionChoice) and picked.question == c.question
    with_tag = next(c for c in choices if parse_tags(c.question))
    assert "<c" in choice_for(choices, with_tag.label).question and "<c" not in with_tag.label
    assert all(choice_for(choices, p) is None for p in PLACEHOLDERS)
    assert choice_for(choices, "99. perception · another key frame's question?") is None


# ---------------------------------------------------------------------------------------------
# The widgets


def test_the_tab_filters_by_category_and_text_and_picks_the_question(ui):  # noqa: F811
    def questions_shown() -> list[str]:
        # The tiny split's questions have no c-tags: each label ends with its question as written.
        options = ui.drivelm_dropdown.options
        return [q for q in (YES_NO_Q, SHORT_Q, LONG_Q) if any(o.endswith(q) for o in options)]

    assert ui.drivelm_category.options[0] == ALL_CATEGORIES
    assert questions_shown() == [YES_NO_Q, SHORT_Q, LONG_Q]
    ui.drivelm_category.value = "behavior"
    wait_for(lambda: questions_shown() == [LONG_Q])
    ui.drivelm_category.value = ALL_CATEGORIES
    ui.drivelm_search.value = "HOW many"
    wait_for(lambda: questions_shown() == [SHORT_Q])
    ui.drivelm_dropdown.value = ui.drivelm_dropdown.options[1]
    assert ui.question.value == SHORT_Q
    ui.drivelm_search.value = "no such words"
    wait_for(lambda: ui.drivelm_dropdown.options == (NO_MATCH,))
    # Another key frame keeps the filter and offers its own questions.
    ui.drivelm_search.value = "cars"
    ui.sample_slider.value = 2
    wait_for(lambda: ui.session.view().index == 1 and questions_shown() == [YES_NO_Q, SHORT_Q])
