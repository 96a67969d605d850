"""Reading a model's free-text answer to a yes/no question: one rule for the evaluation and the viewer.

The first word decides, as the paper reads its models' answers: "Yes, there is a truck." is a yes,
"No, but there is a truck." is a no, "Maybe yes" and "Nope" are neither. What a chat model puts around
that word does not hide it: leading whitespace, markdown emphasis (``**Yes**``, ``_No_``), backticks,
straight or typographic quotes (``"Yes."``, ``‘no’``), any case, and whatever punctuation follows. A
word that only starts with those letters ("Yesterday", "Nobody") is not an answer.
"""

from __future__ import annotations

import re

# Whitespace, emphasis and code marks, and quotes before the first word; after it, anything but a letter.
_YES_NO_RE = re.compile(r"[\s*_`\"'\u201c\u201d\u2018\u2019]*(yes|no)(?![a-z])")


def parse_yes_no(text: str | None) -> bool | None:
    """True for a yes, False for a no, None for anything else (or None)."""
    if text is None:
        return None
    match = _YES_NO_RE.match(text.lower())
    return None if match is None else match.group(1) == "yes"
