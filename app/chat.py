"""Conversation state of one browser tab, and its rendering as markdown. Pure logic: no viser here."""

from __future__ import annotations

import html
import re
from dataclasses import dataclass, field

MAX_QUESTION_CHARS = 2000  # longer input is refused with a message, not sent to the model

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")


class QuestionError(ValueError):
    """A question the model is not asked, with the reason shown to the user."""


def clean_question(text: str) -> str:
    """Normalise user input: strip control characters and outer whitespace; refuse empty or huge input."""
    if not isinstance(text, str):
        raise QuestionError("the question must be text")
    text = _CONTROL.sub(" ", text).strip()
    if not text:
        raise QuestionError("type a question first")
    if len(text) > MAX_QUESTION_CHARS:
        raise QuestionError(f"the question is {len(text)} characters; the limit is {MAX_QUESTION_CHARS}")
    return text


def escape_markdown(text: str) -> str:
    """Make arbitrary text safe inside viser's markdown: HTML-escaped and markdown syntax neutralised."""
    text = html.escape(text, quote=True)
    return re.sub(r"([\\`*_{}\[\]()#+\-!|~>])", r"\\\1", text)


@dataclass(frozen=True)
class ModelReply:
    """One model's answer to a turn."""

    model_name: str  # "baseline" or "distilled"
    text: str
    correct: bool | None = None  # None when there is no ground truth to compare with
    faithfulness: float | None = None


@dataclass(frozen=True)
class Turn:
    question: str
    sample_token: str
    replies: tuple[ModelReply, ...]
    ground_truth: str | None = None


@dataclass
class Conversation:
    """The turns of one tab, newest last."""

    turns: list[Turn] = field(default_factory=list)

    def add(self, turn: Turn) -> None:
        self.turns.append(turn)

    def to_markdown(self, pending: str | None = None) -> str:
        """The chat panel's content; ``pending`` shows a question the model is still working on."""
        parts: list[str] = []
        for turn in self.turns:
            parts.append(f"**Q:** {escape_markdown(turn.question)}")
            for reply in turn.replies:
                # Words, not emoji: headless and minimal browsers often lack an emoji font.
                verdict = {None: "", True: " — **right**", False: " — **wrong**"}[reply.correct]
                faith = "" if reply.faithfulness is None else f" _(faithfulness {reply.faithfulness:+.2f})_"
                name, text = escape_markdown(reply.model_name), escape_markdown(reply.text)
                parts.append(f"**{name}:** {text}{verdict}{faith}")
            if turn.ground_truth is not None:
                parts.append(f"_ground truth:_ {escape_markdown(turn.ground_truth)}")
            parts.append("---")
        if pending is not None:
            parts.append(f"**Q:** {escape_markdown(pending)}\n\n_thinking…_")
        return "\n\n".join(parts) if parts else "_Ask a question about this scene._"
