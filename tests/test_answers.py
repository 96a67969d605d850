"""One yes/no reading for the evaluation (``model.eval.metrics``) and the viewer's right/wrong
(``app.session.judge_answer``): the same answers parse, and to the same thing, in both."""

from __future__ import annotations

import pytest

from app.session import judge_answer
from model.data import answers
from model.eval import existence, qa_eval

# (model answer, its reading): True = yes, False = no, None = neither.
CASES: list[tuple[str, bool | None]] = [
    ("Yes.", True),
    ("No.", False),
    ("yes", True),
    ("NO", False),
    ("Yes!", True),
    ("  Yes.", True),
    ("\nNo.", False),
    ("**Yes**", True),
    ("**No.**", False),
    ("*yes*", True),
    ("_No_", False),
    ("__Yes__, there is one.", True),
    ("`no`", False),
    ('"Yes."', True),
    ("'no'", False),
    ("\u201cYes.\u201d", True),
    ("\u2018No\u2019", False),
    ("Yes, but it is parked.", True),
    ("No, but there is a truck.", False),
    ("yes\u2014there is one", True),
    ("Maybe yes", None),
    ("The answer is yes.", None),
    ("Nope.", None),
    ("Yesterday, a car.", None),
    ("Nobody is there.", None),
    ("Not sure.", None),
    ("", None),
    ("   ", None),
]


def test_the_evaluation_uses_the_shared_parser():
    assert existence.parse_yes_no is answers.parse_yes_no
    assert qa_eval.parse_yes_no is answers.parse_yes_no


@pytest.mark.parametrize(("text", "reading"), CASES)
def test_yes_no_reading(text, reading):
    assert answers.parse_yes_no(text) is reading


@pytest.mark.parametrize(("text", "reading"), CASES)
def test_viewer_judges_as_the_evaluation_reads(text, reading):
    assert judge_answer(text, "Yes.") is (reading is True)
    assert judge_answer(text, "No.") is (reading is False)
    assert judge_answer(text, "**no**") is (reading is False)  # the truth is normalised, too


def test_none_is_no_answer():
    assert answers.parse_yes_no(None) is None
