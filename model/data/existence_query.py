"""What an existence question asks, parsed back from its text: (class, status, view).

The generator (``model.data.world.questions.existence_question``) and the released DriveLM files ask
"Are there {status} {class plural} to the {view} of the ego car?"; the paper quotes the variant
"Is there a moving car in the front left?". ``parse_existence_question`` inverts both, and
``answer_from_objects`` answers a parsed question from a frame's annotations as the generator does. They
live beside the data because training selects and relabels QA by them as well as evaluation.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

from model.data.geometry import VIEW_NAMES
from model.data.world.questions import CLASS_PLURAL, CLASS_SINGULAR, QUESTION_STATUSES, SceneObject

VIEWS: tuple[str, ...] = tuple(VIEW_NAMES.values())  # "front", "front left", ...


@dataclass(frozen=True)
class ExistenceQuery:
    """What an existence question asks: any object of ``cls`` with ``status`` in ``view``."""

    cls: str  # one of DETECTION_CLASSES
    status: str  # the generator's status word ("moving", "with_rider", ...); "" = any status
    view: str  # "front", "front left", ... (geometry.VIEW_NAMES values)


# Nouns, singular and plural, that name each class; a few spellings beyond the generator's own.
_CLASS_NOUNS: dict[str, str] = {
    **{name: cls for cls, name in CLASS_SINGULAR.items()},
    **{name: cls for cls, name in CLASS_PLURAL.items()},
    "cone": "traffic_cone",
    "cones": "traffic_cone",
    "person": "pedestrian",
    "people": "pedestrian",
}
# Statuses a question may ask per class: the generator's, plus "sitting" (a nuScenes pedestrian
# attribute that DriveLM's status answers use).
_ALLOWED_STATUSES: dict[str, frozenset[str]] = {
    cls: frozenset({"", *statuses, *(("sitting",) if cls == "pedestrian" else ())})
    for cls, statuses in QUESTION_STATUSES.items()
}
_STATUS_PREFIXES = ("moving", "parked", "stopped", "standing", "sitting")
_RIDER_SUFFIX_RE = re.compile(r"^(?P<noun>.+?) (?P<with>with|without) (?:a )?riders?$")

_VIEW_ALT = "front left|front right|back left|back right|front|back"
_EGO = r"(?:the )?ego (?:car|vehicle)"
_QUESTION_RE = re.compile(
    rf"^(?:are|is) there (?:any |a |an )?(?P<np>.+?) "
    rf"(?:(?:to|in|on|at) the (?P<view>{_VIEW_ALT})(?: side| view)?(?: of {_EGO})?"
    rf"|(?P<in_front>in front of {_EGO})|(?P<behind>behind {_EGO}))\s*\?$"
)


def _normalize(text: str) -> str:
    text = text.strip().lower().replace("-", " ")
    return re.sub(r"\s+", " ", text)


def _parse_noun_phrase(phrase: str) -> tuple[str, str] | None:
    """ "moving cars" -> ("car", "moving"); "bicycles without riders" -> ("bicycle", "without_rider")."""
    status = ""
    rider = _RIDER_SUFFIX_RE.match(phrase)
    if rider is not None:
        phrase = rider.group("noun")
        status = "with_rider" if rider.group("with") == "with" else "without_rider"
    words = phrase.split(" ", 1)
    if len(words) == 2 and words[0] in _STATUS_PREFIXES:
        if status:
            return None  # "moving bicycles with riders": two statuses
        status, phrase = words[0], words[1]
    cls = _CLASS_NOUNS.get(phrase)
    if cls is None or status not in _ALLOWED_STATUSES[cls]:
        return None
    return cls, status


def parse_existence_question(question: str) -> ExistenceQuery | None:
    """The query of an existence question, or None for any other question.

    Accepts the generator's and DriveLM's "Are there parked trucks to the back left of the ego car?",
    and variants: "Is there a moving car in the front left?", "front-left", "... in front of the ego
    car?" (front) and "... behind the ego car?" (back).
    """
    match = _QUESTION_RE.match(_normalize(question))
    if match is None:
        return None
    parsed = _parse_noun_phrase(match.group("np"))
    if parsed is None:
        return None
    view = "front" if match.group("in_front") else "back" if match.group("behind") else match.group("view")
    return ExistenceQuery(parsed[0], parsed[1], view)


def matching_objects(query: ExistenceQuery, objects: Sequence[SceneObject]) -> list[SceneObject]:
    """The objects ``query`` asks about: its class, its view sector and its status (any for "")."""
    return [
        o
        for o in objects
        if o.cls == query.cls and o.view == query.view and (query.status == "" or o.status == query.status)
    ]


def answer_from_objects(query: ExistenceQuery, objects: Sequence[SceneObject]) -> bool | None:
    """The answer the (already range-filtered) annotations give, or None when they cannot tell.

    Mirrors the generator: an object matches when its class and view match and its status equals the
    asked one (any status for ""); an object of the class and view with unknown status (None) makes a
    "no" uncertain."""
    candidates = [o for o in objects if o.cls == query.cls and o.view == query.view]
    if matching_objects(query, candidates):
        return True
    if any(o.status is None for o in candidates):
        return None
    return False
