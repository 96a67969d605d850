"""The viewer's verdicts in plain words: does the map explain the answer (``app.chat.map_verdict``), and
how well does an open-ended answer match its ground truth (``app.session.rouge_l``)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from test_session import LONG_Q, YES_NO_Q, make_backend, write_tiny_split

from app.chat import (
    FAITHFULNESS_HELP,
    MAP_EXPLAINS_FROM,
    MAP_FAILS_AT,
    Conversation,
    FaithState,
    MapVerdict,
    ModelReply,
    Turn,
    box_legend_markdown,
    faithfulness_line,
    faithfulness_words,
    map_settings_words,
    map_verdict,
)
from app.overlays import CLASS_COLORS
from app.session import Backend, ModelChoice, rouge_l


@pytest.mark.parametrize(
    ("score", "verdict"),
    [
        (0.42, MapVerdict.YES),
        (MAP_EXPLAINS_FROM, MapVerdict.YES),  # the threshold itself counts as yes
        (0.05, MapVerdict.UNCLEAR),  # better than random cells, but by a margin noise can make
        (1e-6, MapVerdict.UNCLEAR),
        (MAP_FAILS_AT, MapVerdict.NO),  # no better than random cells
        (-0.3, MapVerdict.NO),
        (math.nan, MapVerdict.UNCLEAR),
    ],
)
def test_map_verdict_at_the_documented_thresholds(score, verdict):
    assert (MAP_EXPLAINS_FROM, MAP_FAILS_AT) == (0.1, 0.0)  # as map_verdict's docstring explains them
    assert map_verdict(score) is verdict


def test_faithfulness_words_give_the_verdict_and_the_number():
    assert faithfulness_words(0.42) == "map explains the answer: yes (+0.42)"
    assert faithfulness_words(-0.2) == "map explains the answer: no (-0.20)"
    assert faithfulness_words(0.04) == "map explains the answer: unclear (+0.04)"
    assert "log p" not in FAITHFULNESS_HELP and "knocked" not in FAITHFULNESS_HELP


def test_faithfulness_line_names_its_settings_and_says_when_it_is_stale():
    mean = map_settings_words("mean", range(0, 6), None)
    assert mean == "mean, layers 0–5, whole answer"
    assert map_settings_words("mean", range(3, 4), " car") == "mean, layer 3, token “car”"
    assert map_settings_words("rollout", None, " ") == "rollout, token “␣”"
    fresh = faithfulness_line(0.42, mean, FaithState.FRESH)
    assert fresh == "map explains the answer: yes (+0.42) for mean, layers 0–5, whole answer"
    stale = faithfulness_line(0.42, mean, FaithState.STALE)
    # The old number stays, said to be the previous settings' while the new one is computed.
    assert stale.startswith("map explains the answer: yes (+0.42) for the previous settings (mean, layers")
    assert "stale, recomputing" in stale and "stale" not in fresh and "computing" not in fresh
    computing = faithfulness_line(None, mean, FaithState.COMPUTING)
    assert computing == "map explains the answer: computing… for mean, layers 0–5, whole answer"
    assert faithfulness_line(None, mean, FaithState.FRESH).startswith("map explains the answer: n/a for")
    # Token text is escaped: a model's token cannot inject markdown into the panel.
    assert "\\*\\*" in faithfulness_line(0.1, map_settings_words("tam", None, "**x"), FaithState.FRESH)


def _chat(*replies: ModelReply, truth: str | None = "Yes.") -> str:
    conversation = Conversation()
    conversation.add(Turn("Is there a car?", "tok", replies, ground_truth=truth))
    return conversation.to_markdown()


def test_chat_line_shows_plain_words_and_the_number():
    md = _chat(ModelReply("distilled", "Yes.", correct=True, faithfulness=0.42))
    assert "**distilled:** Yes. — **right** · _map explains the answer: yes (+0.42)_" in md
    assert "faithfulness" not in md  # the jargon word is gone from the chat
    assert "map explains" not in _chat(ModelReply("baseline", "No.", correct=False))  # not computed yet


def test_chat_line_shows_rouge_for_open_ended_and_right_wrong_for_yes_no():
    md = _chat(
        ModelReply("distilled", "Going straight.", rouge_l=0.543), truth="The ego vehicle goes straight."
    )
    assert "matches the ground truth: ROUGE-L 0.54" in md and "**right**" not in md
    assert "**wrong**" in _chat(ModelReply("baseline", "No.", correct=False))


def test_rouge_l_is_one_for_the_same_answer_and_lower_for_another():
    truth = "The ego vehicle is going straight. The ego vehicle is driving slowly."
    assert rouge_l(truth, truth) == pytest.approx(1.0)
    assert rouge_l(truth.upper().replace(".", "!"), truth) == pytest.approx(1.0)  # case, punctuation aside
    close = rouge_l("The ego vehicle is going straight and driving fast.", truth)
    assert 0.0 < close < 1.0
    assert rouge_l("Turn left.", truth) < close
    assert rouge_l("", truth) == 0.0


def test_box_legend_names_every_class_in_its_colour():
    legend = box_legend_markdown()
    for name, (r, g, b) in CLASS_COLORS.items():
        assert f'<span style="color:#{r:02x}{g:02x}{b:02x}">■</span>&nbsp;{name.replace("_", " ")}' in legend


@pytest.fixture(scope="module")
def backend(tmp_path_factory) -> Iterator[Backend]:
    b = make_backend(
        write_tiny_split(tmp_path_factory.mktemp("verdict_split"), scenes=1, samples_per_scene=1)
    )
    yield b
    b.close()


def test_asked_answers_carry_their_verdict(backend):
    session = backend.new_session()
    session.open_scene(backend.scene_names()[0])
    session.set_model_choice(ModelChoice.DISTILLED)
    yes_no = session.ask(YES_NO_Q, with_faithfulness=False)
    assert yes_no.ok and yes_no.answers[0].correct is not None and yes_no.answers[0].rouge_l is None
    open_ended = session.ask(LONG_Q, with_faithfulness=False)
    assert open_ended.ok
    answer = open_ended.answers[0]
    assert answer.correct is None
    assert answer.rouge_l == pytest.approx(rouge_l(answer.text, open_ended.ground_truth))
    assert f"ROUGE-L {answer.rouge_l:.2f}" in session.conversation_markdown()
