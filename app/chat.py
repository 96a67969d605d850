"""Conversation state of one browser tab, and its rendering as markdown. Pure logic: no viser here."""

from __future__ import annotations

import enum
import html
import math
import re
from dataclasses import dataclass, field

from app.overlays import CLASS_COLORS, OTHER_COLOR

MAX_QUESTION_CHARS = 2000  # longer input is refused with a message, not sent to the model

# Characters that are never shown: C0/C1 controls (except those str.split() counts as whitespace, which
# stay whitespace), and the bidirectional marks, overrides and isolates, which can make displayed text
# read differently from what it is.
_UNSHOWN = re.compile(r"[\x00-\x08\x0e-\x1b\x7f-\x84\x86-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069]")
_SURROGATE = re.compile(r"[\ud800-\udfff]")  # only as unpaired halves in a str; not encodable as UTF-8
# Markdown syntax characters, backslash-escaped. & < > are HTML-escaped instead (a backslash before an
# entity would show the entity's text), and " ' are harmless outside HTML attributes.
_MARKDOWN_SYNTAX = re.compile(r"([\\`*_{}\[\]()#+\-!|~=$^])")
# viser renders with remark-gfm, which turns bare URLs and e-mail addresses into links *after* parsing,
# so escapes cannot stop it: a word joiner breaks the patterns it looks for (www., scheme://, x@y).
_AUTOLINK = re.compile(r"(?i)(?<=www)(?=\.)|(?<=:)(?=//)|(?<=@)")
_WORD_JOINER = "\u2060"


# What a first-time viewer sees, and what the two models are (phrased from checkpoints/*/MODEL_CARD.md
# and model/train/stages.py).
FIRST_LOOK_MARKDOWN = (
    "_The cameras (top left) and the 3D view show one key frame with its ground-truth boxes; ask a question "
    "here, and **Where it looked** (below the cameras) shows where in the bird's-eye view (BEV) the answer "
    "looked._  \n"
    "_**baseline**: a BEV encoder trained for detection only, with the projector into the frozen LLM "
    "aligned on top. **distilled**: the same encoder trained further through the frozen LLM's answer "
    "loss plus detection (semantic distillation)._"
)


def box_legend_markdown() -> str:
    """One line naming the box classes in their overlay colours (viser's markdown renders inline HTML).
    A coloured square rather than coloured words: light hues are hard to read as text on white."""
    entries = [*CLASS_COLORS.items(), ("other", OTHER_COLOR)]
    chips = [
        f'<span style="color:#{r:02x}{g:02x}{b:02x}">■</span>&nbsp;{name.replace("_", " ")}'
        for name, (r, g, b) in entries
    ]
    return "Boxes: " + " ".join(chips)


class QuestionError(ValueError):
    """A question the model is not asked, with the reason shown to the user."""


def safe_text(text: str) -> str:
    """``text`` as it may be shown anywhere: unpaired surrogates become U+FFFD (so it encodes as UTF-8)
    and control / bidirectional-override characters are dropped. Whitespace is left alone."""
    return _UNSHOWN.sub("", _SURROGATE.sub("\ufffd", text))


def clean_question(text: str | bytes) -> str:
    """Normalise user input to one line of text: bytes must be UTF-8; control characters are dropped and
    whitespace runs (newlines included) become one space. Empty or huge input is refused."""
    if isinstance(text, bytes | bytearray):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError as e:
            raise QuestionError(f"the question is not UTF-8 text (byte {e.start} is invalid)") from None
    if not isinstance(text, str):
        raise QuestionError("the question must be text")
    # One line: a question has no use for layout, and a newline is where markdown blocks start.
    text = " ".join(safe_text(text).split())
    if not text:
        raise QuestionError("type a question first")
    if len(text) > MAX_QUESTION_CHARS:
        raise QuestionError(f"the question is {len(text)} characters; the limit is {MAX_QUESTION_CHARS}")
    return text


def escape_markdown(text: str) -> str:
    """Make arbitrary text safe inline in viser's markdown, which renders raw HTML unsanitised: one line,
    markdown syntax escaped, HTML escaped, no autolinks. It renders as the text itself (whitespace
    collapsed, unshown characters dropped, invisible word joiners added)."""
    text = " ".join(safe_text(text).split())
    text = _MARKDOWN_SYNTAX.sub(r"\\\1", text)
    # "1. x" at the start would be a list item wherever the caller puts this at a line start ("1) x"
    # cannot be: parentheses are escaped above).
    text = re.sub(r"^([0-9]+)\.(?= |$)", r"\1\\.", text)
    text = _AUTOLINK.sub(_WORD_JOINER, text)
    return html.escape(text, quote=False)


class MapVerdict(enum.Enum):
    """Does the where-it-looked map explain the answer?"""

    YES = "yes"
    NO = "no"
    UNCLEAR = "unclear"


MAP_EXPLAINS = "map explains the answer"  # how every faithfulness line of the viewer starts
# Thresholds of :func:`map_verdict` on the knock-out faithfulness score (nats; see its docstring).
MAP_EXPLAINS_FROM = 0.1
MAP_FAILS_AT = 0.0

FAITHFULNESS_HELP = (
    "_Map explains the answer: yes when hiding the map's brightest 10 % of cells makes the answer clearly "
    "less likely than hiding as many random cells, no when it matters no more than random cells; the "
    "number is the difference in log-probability._"
)


def map_verdict(score: float) -> MapVerdict:
    """Plain verdict on a knock-out faithfulness score (``model.lm.attribution.faithfulness``).

    The score is log p(answer) lost when the map's top 10 % cells are knocked out, minus the mean loss
    for as many random cells (nats, summed over the answer's tokens). Yes from +0.1: the map's cells
    cost the answer at least ~10 % of its probability (e^-0.1 = 0.90) more than random ones, a margin
    chosen to stand clear of the scatter of four random draws (a fixed rule, not a noise level measured
    per answer). No at 0 or below: the map's cells matter no more than random ones, the same line the
    evaluation's "faithful" share draws (score > 0). Between the two, and for a NaN score (an empty
    answer), unclear: a small edge over random that noise can make."""
    if math.isnan(score):
        return MapVerdict.UNCLEAR
    if score >= MAP_EXPLAINS_FROM:
        return MapVerdict.YES
    if score <= MAP_FAILS_AT:
        return MapVerdict.NO
    return MapVerdict.UNCLEAR


def faithfulness_words(score: float) -> str:
    """The verdict with its number, as every faithfulness line of the viewer shows it."""
    return f"{MAP_EXPLAINS}: {map_verdict(score).value} ({score:+.2f})"


class FaithState(enum.Enum):
    """Where the map panel's faithfulness line is with the map settings shown."""

    FRESH = "fresh"  # the score is of the settings shown (None: the answer has no tokens to score)
    COMPUTING = "computing"  # a new answer's map is drawn, its score is not in yet
    STALE = "stale"  # the settings changed: the score shown is of the previous ones, a new one is coming


def layers_words(layers: range) -> str:
    """A map's averaged layers as the viewer and the report name them: "layer 3" or "layers 0–5"."""
    return f"layer {layers.start}" if len(layers) == 1 else f"layers {layers.start}–{layers[-1]}"


def map_settings_words(method: str, layers: range | None, token_text: str | None) -> str:
    """The settings a map (and its score) was computed for, e.g. "mean, layers 0–5, whole answer".
    ``layers`` is None for the methods that always use every layer (rollout, relevancy, TAM)."""
    parts = [method]
    if layers is not None:
        parts.append(layers_words(layers))
    if token_text is None:
        parts.append("whole answer")
    else:  # a whitespace token would otherwise show as empty quotes
        parts.append(f"token “{safe_text(token_text).strip() or '␣'}”")
    return ", ".join(parts)


def faithfulness_line(score: float | None, settings: str, state: FaithState) -> str:
    """The map panel's faithfulness of one model's map, as markdown: the verdict and number with the
    settings (:func:`map_settings_words`) they are of. A stale line says so and that the number belongs
    to the previous settings: a Layers or Method change takes the worker seconds to score, and until
    then the old number must not read as the new settings' score."""
    shown = escape_markdown(settings)
    if state is FaithState.COMPUTING:
        return f"{MAP_EXPLAINS}: computing… for {shown}"
    words = f"{MAP_EXPLAINS}: n/a" if score is None else faithfulness_words(score)
    if state is FaithState.STALE:
        return f"{words} for the previous settings ({shown}) — _stale, recomputing…_"
    return f"{words} for {shown}"


@dataclass(frozen=True)
class ModelReply:
    """One model's answer to a turn."""

    model_name: str  # "baseline" or "distilled"
    text: str
    correct: bool | None = None  # None when there is no ground truth to compare with
    faithfulness: float | None = None
    rouge_l: float | None = None  # against a free-text ground truth, where ``correct`` has no verdict


@dataclass(frozen=True)
class Turn:
    question: str
    sample_token: str
    replies: tuple[ModelReply, ...]
    ground_truth: str | None = None
    where: str = ""  # the scene and key frame asked about, e.g. "scene-0000 · key frame 3"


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
            if turn.where:
                parts.append(f"_{escape_markdown(turn.where)}_")
            parts.append(f"**Q:** {escape_markdown(turn.question)}")
            for reply in turn.replies:
                # Words, not emoji: headless and minimal browsers often lack an emoji font.
                verdict = {None: "", True: " — **right**", False: " — **wrong**"}[reply.correct]
                if reply.rouge_l is not None:  # a free-form truth: a match score, not right / wrong
                    verdict = f" — _matches the ground truth: ROUGE-L {reply.rouge_l:.2f}_"
                faith = "" if reply.faithfulness is None else f" · _{faithfulness_words(reply.faithfulness)}_"
                name, text = escape_markdown(reply.model_name), escape_markdown(reply.text)
                parts.append(f"**{name}:** {text}{verdict}{faith}")
            if turn.ground_truth is not None:
                parts.append(f"_ground truth:_ {escape_markdown(turn.ground_truth)}")
            parts.append("---")
        if pending is not None:
            parts.append(f"**Q:** {escape_markdown(pending)}\n\n_thinking…_")
        return "\n\n".join(parts) if parts else "_Ask a question about this scene._"
