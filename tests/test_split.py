"""A split's QA subsets: seeded, in file order, and (when asked) balanced between Yes and No."""

from __future__ import annotations

import random

from model.data.answers import parse_yes_no
from model.data.split import QAPair, select_qa


def pairs(yes: int, no: int, other: int) -> tuple[QAPair, ...]:
    items = [QAPair("perception", f"Are there cars {i}?", "Yes.") for i in range(yes)]
    items += [QAPair("perception", f"Are there buses {i}?", "No.") for i in range(no)]
    items += [QAPair("perception", f"What is ahead {i}?", "A car.") for i in range(other)]
    random.Random(0).shuffle(items)
    return tuple(items)


def test_unbalanced_subsets_are_seeded_and_keep_file_order():
    qa = pairs(2, 10, 5)
    a = select_qa(qa, 6, seed=0, epoch=3, token="t")
    assert a == select_qa(qa, 6, seed=0, epoch=3, token="t") and len(a) == 6
    assert [qa.index(p) for p in a] == sorted(qa.index(p) for p in a)
    assert select_qa(qa, 6, seed=0, epoch=4, token="t") != a  # a fresh subset each epoch
    assert select_qa(qa, None, seed=0, epoch=0, token="t") == list(qa)


def test_balanced_subsets_hold_as_many_yes_as_no():
    qa = pairs(3, 12, 4)
    for epoch in range(20):
        chosen = select_qa(qa, None, seed=1, epoch=epoch, token="t", balance_yes_no=True)
        answers = [parse_yes_no(p.answer) for p in chosen]
        assert answers.count(True) == answers.count(False) == 3
        assert answers.count(None) == 4  # the other QA all stay
    seen_no = {p for e in range(20) for p in select_qa(qa, None, 1, e, "t", balance_yes_no=True)}
    assert sum(parse_yes_no(p.answer) is False for p in seen_no) > 3  # every epoch leaves out others
    # With a limit the subset is drawn from the balanced pool.
    limited = select_qa(qa, 6, seed=1, epoch=0, token="t", balance_yes_no=True)
    assert len(limited) == 6
    # A sample with only one kind of answer gives no yes/no QA at all when balancing.
    only_no = select_qa(pairs(0, 5, 2), None, seed=1, epoch=0, token="t", balance_yes_no=True)
    assert [parse_yes_no(p.answer) for p in only_no] == [None, None]
