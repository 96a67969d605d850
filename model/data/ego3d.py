"""Ego3D-Bench style QA items: cross-view spatial questions about a six-camera sample.

The released benchmark (``vbdai/Ego3D-Bench``; evaluation scripts in its GitHub repository) stores one
record per question with ``category``, ``images`` ({view: path}, views like ``Front_Left``),
``question``, ``answer``, ``options`` (list or null) and ``source`` ("nuscenes", "waymo", "argoverse").
Multiple-choice options are spelled ``"A.Front"``; the answer is the letter. The two absolute-distance
categories have numeric answers (``"13.70"``) and no options. This project adds an optional
``sample_token`` so that an item can be fed to the BEV encoder; other unknown keys are kept.
Files are a JSON list (``.json``) or one record per line (``.jsonl``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.data.atomic import atomic_write_text
from model.data.drivelm import json_text, parse_json_text, read_json_file, read_text_file
from model.data.sample import DataError

# The ten question categories of Ego3D-Bench. The BEVLM paper (appendix, Ego3D table) evaluates the
# object-centric ones: Localization, absolute distance (MCQ and numeric) and relative distance.
EGO3D_CATEGORIES: tuple[str, ...] = (
    "Localization",
    "Object_Centric_Absolute_Distance",
    "Object_Centric_Absolute_Distance_MultiChoice",
    "Object_Centric_Relative_Distance",
    "Object_Centric_Motion_Reasoning",
    "Ego_Centric_Absolute_Distance",
    "Ego_Centric_Absolute_Distance_MultiChoice",
    "Ego_Centric_Relative_Distance",
    "Ego_Centric_Motion_Reasoning",
    "Travel_Time",
)
# Answered with a number of metres (the benchmark's "exact_number" questions).
NUMERIC_CATEGORIES: frozenset[str] = frozenset(
    {"Ego_Centric_Absolute_Distance", "Object_Centric_Absolute_Distance"}
)
# Its evaluation prompts these for "yes or no"; they may come with or without options.
YES_NO_CATEGORIES: frozenset[str] = frozenset(
    {"Ego_Centric_Relative_Distance", "Ego_Centric_Motion_Reasoning", "Object_Centric_Motion_Reasoning"}
)
MULTI_CHOICE_CATEGORIES: frozenset[str] = frozenset(EGO3D_CATEGORIES) - NUMERIC_CATEGORIES - YES_NO_CATEGORIES

# nuScenes camera -> Ego3D view key, and the benchmark's image order for nuScenes items.
EGO3D_VIEW_OF_CAMERA: dict[str, str] = {
    "CAM_FRONT_LEFT": "Front_Left",
    "CAM_FRONT": "Front",
    "CAM_FRONT_RIGHT": "Front_Right",
    "CAM_BACK_RIGHT": "Back_Right",
    "CAM_BACK": "Back",
    "CAM_BACK_LEFT": "Back_Left",
}
NUSCENES_VIEW_ORDER: tuple[str, ...] = tuple(EGO3D_VIEW_OF_CAMERA.values())

ITEM_KEYS: tuple[str, ...] = ("category", "images", "question", "answer", "options", "source")
_OPTION_RE = re.compile(r"([A-Z])\.\s*(.+)", re.DOTALL)


def option_letter(index: int) -> str:
    """0 -> "A", 1 -> "B", ..."""
    if not 0 <= index < 26:
        raise ValueError(f"option index must be in [0, 26), got {index}")
    return chr(ord("A") + index)


def format_options(choices: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """["Front", "Back"] -> ("A.Front", "B.Back"), the benchmark's spelling."""
    return tuple(f"{option_letter(i)}.{choice}" for i, choice in enumerate(choices))


def parse_option(option: str) -> tuple[str, str]:
    """ "A.Front" -> ("A", "Front"); also accepts "A. Front" as the paper prints it."""
    match = _OPTION_RE.fullmatch(option.strip())
    if match is None:
        raise DataError(f"malformed option {option!r} (expected 'A.text')")
    return match.group(1), match.group(2).strip()


@dataclass(frozen=True)
class Ego3DItem:
    category: str
    images: dict[str, str]  # view ("Front_Left", ...) -> image path
    question: str
    answer: str  # an option letter, a number of metres, or yes/no
    options: tuple[str, ...] | None  # ("A.Front", "B.Back", ...) or None
    source: str  # camera-layout family: "nuscenes" (six cameras), "waymo", "argoverse"
    sample_token: str | None = None  # this project's link to the sample; not in the benchmark
    extras: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> None:
        """Raise ``DataError`` (without a file name) if the item breaks the format."""
        if self.category not in EGO3D_CATEGORIES:
            raise DataError(f"unknown category {self.category!r}; expected one of {EGO3D_CATEGORIES}")
        if not self.images or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in self.images.items()
        ):
            raise DataError("'images' must be a non-empty object of view -> path strings")
        if not self.question.strip():
            raise DataError("'question' is empty")
        if not self.source:
            raise DataError("'source' is empty")
        if self.options is not None:
            letters = [parse_option(option)[0] for option in self.options]
            if not letters or letters != [option_letter(i) for i in range(len(letters))]:
                raise DataError(f"options must be lettered A, B, C, ... in order, got {list(self.options)}")
            if self.answer not in letters:
                raise DataError(f"answer {self.answer!r} is not one of the option letters {letters}")
        if self.category in NUMERIC_CATEGORIES:
            if self.options is not None:
                raise DataError(f"{self.category} is answered with a number and takes no options")
            try:
                metres = float(self.answer)
            except ValueError:
                raise DataError(
                    f"{self.category} answer must be a number of metres, got {self.answer!r}"
                ) from None
            if not math.isfinite(metres) or metres < 0:
                raise DataError(f"{self.category} answer must be a finite distance >= 0, got {self.answer!r}")
        elif self.category in MULTI_CHOICE_CATEGORIES and self.options is None:
            raise DataError(f"{self.category} is multiple choice and needs options")
        elif self.options is None and self.answer.strip().lower() not in ("yes", "no"):
            raise DataError(f"{self.category} answer must be yes or no, got {self.answer!r}")

    def answer_text(self) -> str:
        """The chosen option's text for multiple choice ("Back"), else the answer itself."""
        if self.options is None:
            return self.answer
        return dict(parse_option(option) for option in self.options)[self.answer]

    def prompt(self) -> str:
        """Question and options on separate lines, as the benchmark's scripts build the prompt."""
        return "\n".join((self.question, *(self.options or ())))


def item_to_json(item: Ego3DItem) -> dict[str, Any]:
    out: dict[str, Any] = {
        "category": item.category,
        "images": dict(item.images),
        "question": item.question,
        "answer": item.answer,
        "options": None if item.options is None else list(item.options),
        "source": item.source,
    }
    if item.sample_token is not None:
        out["sample_token"] = item.sample_token
    out.update(item.extras)
    return out


def item_from_json(record: Any) -> Ego3DItem:
    """One record -> validated item; raises ``DataError`` without a location (callers add it)."""
    if not isinstance(record, dict):
        raise DataError(f"an item must be a JSON object, got {type(record).__name__}")
    missing = [key for key in ITEM_KEYS if key not in record]
    if missing:
        raise DataError(f"missing keys {missing}")
    for key in ("category", "question", "source"):
        if not isinstance(record[key], str):
            raise DataError(f"{key!r} must be a string, got {type(record[key]).__name__}")
    images = record["images"]
    if not isinstance(images, dict):
        raise DataError(f"'images' must be an object of view -> path, got {type(images).__name__}")
    answer = record["answer"]
    # Numeric answers are strings in the benchmark ("9.68"); a bare JSON number is read as its text.
    if isinstance(answer, int | float) and not isinstance(answer, bool):
        answer = str(answer)
    if not isinstance(answer, str):
        raise DataError(f"'answer' must be a string, got {type(answer).__name__}")
    options = record["options"]
    if options is not None and not (isinstance(options, list) and all(isinstance(o, str) for o in options)):
        raise DataError(f"'options' must be a list of strings or null, got {options!r}")
    sample_token = record.get("sample_token")
    if sample_token is not None and not isinstance(sample_token, str):
        raise DataError(f"'sample_token' must be a string, got {type(sample_token).__name__}")
    item = Ego3DItem(
        category=record["category"],
        images=dict(images),
        question=record["question"],
        answer=answer,
        options=None if options is None else tuple(options),
        source=record["source"],
        sample_token=sample_token,
        extras={k: v for k, v in record.items() if k not in ITEM_KEYS and k != "sample_token"},
    )
    item.validate()
    return item


def load_ego3d(path: Path | str) -> list[Ego3DItem]:
    """Read a JSON list, or JSON lines when the name ends in ``.jsonl``."""
    path = Path(path)
    if path.suffix == ".jsonl":
        text = read_text_file(path)
        records = []
        # JSON lines end at "\n" only: str.splitlines would also cut at U+2028, U+0085, \x1c.., which
        # json_text leaves raw inside strings.
        for line_number, line in enumerate(text.split("\n"), start=1):
            if not line.strip():
                continue
            records.append((f"line {line_number}", parse_json_text(line, f"{path}: line {line_number}")))
    else:
        document = read_json_file(path)
        if not isinstance(document, list):
            raise DataError(
                f"{path}: the top level must be a JSON list of items, got {type(document).__name__}"
            )
        records = [(f"item {i}", record) for i, record in enumerate(document)]
    items = []
    for where, record in records:
        try:
            items.append(item_from_json(record))
        except DataError as e:
            raise DataError(f"{path}: {where}: {e}") from None
    return items


def save_ego3d(items: list[Ego3DItem], path: Path | str) -> None:
    """Validate every item, then write atomically (``indent=2`` JSON, or JSON lines for ``.jsonl``)."""
    path = Path(path)
    for i, item in enumerate(items):
        try:
            item.validate()
        except DataError as e:
            raise DataError(f"{path}: item {i}: {e}") from None
    records = [item_to_json(item) for item in items]
    if path.suffix == ".jsonl":
        text = "".join(json_text(record, indent=None) + "\n" for record in records)
    else:
        text = json_text(records, indent=2) + "\n"
    atomic_write_text(path, text)
